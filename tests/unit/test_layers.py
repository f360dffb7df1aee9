"""Dependencies point down: every import of a diffuse_fsi module (also those inside
functions and under TYPE_CHECKING) goes to a module of the same or a lower layer
(docs/architecture.md). A new module must be placed in a layer here."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / "src" / "diffuse_fsi"

#: the layers, lowest first: module names relative to the package (a package name
#: covers its submodules)
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("parameters and laws", ("_threads", "parameters", "materials", "expressions", "timing", "reference", "solver_options")),
    ("the case schema", ("config",)),
    ("weak forms, linear algebra, meshes", ("forms", "linalg", "mesh")),
    ("the scheme (Algorithm 1)", ("scheme",)),
    ("the discrete problem", ("problem", "monolithic", "probes", "remesh", "sharp", "solutions")),
    ("case building, diagnostics", ("cases", "diagnostics", "mms")),
    ("input and output", ("io",)),
    ("drivers", ("drivers", "validation")),
    ("interface", ("cli", "")),  # "" is the package itself (diffuse_fsi/__init__.py)
]


def layer_of(module: str) -> int:
    """The layer of ``diffuse_fsi.<module>`` (longest matching name)."""
    best, index = -1, None
    for i, (_, names) in enumerate(LAYERS):
        for name in names:
            if module == name or module.startswith(name + ".") or (name == "" and module == ""):
                if len(name) > best:
                    best, index = len(name), i
    if index is None:
        raise KeyError(module)
    return index


def module_name(path: Path) -> str:
    rel = path.relative_to(SRC).with_suffix("")
    parts = [p for p in rel.parts if p != "__init__"]
    return ".".join(parts)


def imports_of(path: Path, source: str | None = None) -> list[tuple[int, str]]:
    """(line, module relative to diffuse_fsi) of every diffuse_fsi import in ``path``
    (or in ``source``, read as if it were that file)."""
    tree = ast.parse(path.read_text() if source is None else source, filename=str(path))
    own = module_name(path)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == "diffuse_fsi" or alias.name.startswith("diffuse_fsi."):
                    out.append((node.lineno, alias.name.removeprefix("diffuse_fsi").lstrip(".")))
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the containing package
                base = package.split(".") if package else []
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                target = ".".join([*base, *(node.module.split(".") if node.module else [])])
            elif node.module and (node.module == "diffuse_fsi" or node.module.startswith("diffuse_fsi.")):
                target = node.module.removeprefix("diffuse_fsi").lstrip(".")
            else:
                continue
            for alias in node.names:
                # `from diffuse_fsi import mesh` imports the module diffuse_fsi.mesh
                sub = f"{target}.{alias.name}" if target else alias.name
                is_module = (SRC / sub.replace(".", "/")).with_suffix(".py").exists() or (
                    SRC / sub.replace(".", "/")
                ).is_dir()
                out.append((node.lineno, sub if is_module else target))
    return out


MODULES = sorted(p for p in SRC.rglob("*.py"))


def test_every_module_has_a_layer():
    for path in MODULES:
        layer_of(module_name(path))  # raises KeyError naming the module


def upward_imports(path: Path, source: str | None = None) -> list[str]:
    own = module_name(path)
    mine = layer_of(own)
    return [
        f"line {line}: {own or 'diffuse_fsi'} ({LAYERS[mine][0]}) imports {target or 'diffuse_fsi'} "
        f"({LAYERS[layer_of(target)][0]})"
        for line, target in imports_of(path, source)
        if layer_of(target) > mine
    ]


@pytest.mark.parametrize("path", MODULES, ids=[module_name(p) or "diffuse_fsi" for p in MODULES])
def test_imports_point_down(path):
    upward = upward_imports(path)
    assert not upward, "\n".join(upward)


def test_the_check_sees_upward_imports():
    """The check can fail: the scheme imported by the linear algebra, the case builder
    by the remesher (inside a function), the run driver by a form."""
    assert upward_imports(SRC / "linalg.py", "from diffuse_fsi.scheme import SweepError\n") == [
        "line 1: linalg (weak forms, linear algebra, meshes) imports scheme (the scheme (Algorithm 1))"
    ]
    source = "def f():\n    from diffuse_fsi.cases import build_mesh\n"
    assert len(upward_imports(SRC / "remesh.py", source)) == 1
    assert len(upward_imports(SRC / "forms" / "navier_stokes.py", "from diffuse_fsi import drivers\n")) == 1
    assert upward_imports(SRC / "problem.py", "from diffuse_fsi.scheme import SweepError\n") == []
