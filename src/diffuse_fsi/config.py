"""A case is data: typed, frozen dataclasses mirrored by TOML.

Precedence: defaults < case file < ``--set key=value`` (dotted keys, values in
TOML syntax: ``--set physics.mu_F=0.01``, ``--set boundary.top.velocity=[1.0, 0.0]``).
Unknown keys and wrong types are errors naming the key; values are converted by
the declared field type (a TOML string "false" is not a bool). Every range check
runs here, before any compute; so do the checks that keep a case file data:
expressions are parsed by :mod:`diffuse_fsi.expressions` (never executed), PETSc
options pass an allow-list (:func:`check_solver_options`) and ``case.name`` is a
plain directory name. The resolved case is written next to the results
(:func:`dump_toml`) and can be loaded again unchanged.

See ``docs/cases.md`` for the key-by-key reference.

(~590 lines: the schema dataclasses, conversion by declared type, loading with
presets and --set, the per-section validation and the TOML dump of one case
description.)
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from diffuse_fsi import expressions, solver_options
from diffuse_fsi.parameters import (
    Discretisation,
    ParameterError,
    Physics,
    SolverOptions,
    Stabilisation,
    SubIterationControl,
)
from diffuse_fsi.solver_options import (  # noqa: F401  (re-exported: the allow-list lives there)
    KSP_OPTIONS,
    OWN_OPTIONS,
    PC_FAMILIES,
    PC_OPTIONS,
    REFUSED_WORDS,
    SolverOptionError,
    petsc_option_allowed,
)


class ConfigError(ValueError):
    """An invalid case description; the message names the key."""


# --- sections ----------------------------------------------------------------


@dataclass(frozen=True)
class CaseInfo:
    name: str = "case"
    description: str = ""


@dataclass(frozen=True)
class Domain:
    """An axis-aligned rectangle (2D) or box (3D) with a structured base mesh."""

    lower: tuple[float, ...] = (0.0, 0.0)
    upper: tuple[float, ...] = (1.0, 1.0)
    cells: tuple[int, ...] = (32, 32)
    diagonal: str = "right"  # right | left | crossed | union-jack (2D only)

    @property
    def dim(self) -> int:
        return len(self.lower)


@dataclass(frozen=True)
class RefineBox:
    lower: tuple[float, ...] = ()
    upper: tuple[float, ...] = ()
    h: float = 0.0


@dataclass(frozen=True)
class MeshRefinement:
    """Refinement: a band of ``band_width`` around the interface refined to cell
    size ``band_h`` (0: off), and boxes refined to their ``h``. With
    ``remesh_every = K > 0`` the band follows the interface: every K steps the
    mesh is rebuilt from the base mesh around the current φ = 0
    (:mod:`diffuse_fsi.remesh`); otherwise the band is the initial interface's. With
    ``remesh_distance = D > 0`` the rebuild at such a step happens only if the
    interface has moved more than D from where the band was built
    (:func:`diffuse_fsi.cases.band_displacement`)."""

    band_h: float = 0.0
    band_width: float = 0.0
    boxes: tuple[RefineBox, ...] = ()
    max_rounds: int = 8
    cells_per_eps: float = 1.0  # the interface region must have h <= eps / cells_per_eps
    remesh_every: int = 0
    remesh_distance: float = 0.0


@dataclass(frozen=True)
class Body:
    """A structure: ``circle``/``sphere`` (radius) or ``ellipse``/``ellipsoid`` (semi_axes)."""

    shape: str = "circle"
    center: tuple[float, ...] = (0.5, 0.5)
    radius: float = 0.0
    semi_axes: tuple[float, ...] = ()


@dataclass(frozen=True)
class Initial:
    """φ₀ from the bodies (``profile`` sharp step or tanh of width ε), or from an
    expression ``phi`` of x, y, z, eps (overrides the bodies); v₀ = 0, B₀ = I."""

    profile: str = "tanh"  # tanh | sharp
    phi: str = ""


@dataclass(frozen=True)
class Wall:
    """Boundary condition of one wall.

    ``velocity``: "no-slip" | "free-slip" | "do-nothing" | a list of d numbers or
    expression strings of x, y, z, t (a moving lid, a parabolic inflow).
    ``phi``: "neumann" (∇φ·n = 0) | "dirichlet" (φ = ``phi_value``, the paper's
    no-wetting contact with 1).
    """

    velocity: str | tuple[float | str, ...] = "no-slip"
    phi: str = "neumann"
    phi_value: float = 1.0


@dataclass(frozen=True)
class Time:
    """``cfl > 0`` caps each step at ``cfl · min_K h_K / |vⁿ(x_K)|`` (cell sizes and
    midpoint speeds, :meth:`FSIProblem.convective_dt`) over the cells of ``cfl_where``:
    "interface" (|φⁿ(x_K)| < 0.9) or "everywhere"; ``dt`` stays the largest step."""

    dt: float = 1e-3
    end: float = 0.1
    cfl: float = 0.0
    cfl_where: str = "interface"


@dataclass(frozen=True)
class Output:
    """Cadences in steps; ``snapshots`` are times of the φ / streamline figures."""

    fields_every: int = 10
    checkpoint_every: int = 50
    snapshots: tuple[float, ...] = ()
    fields: bool = True
    figures: bool = True


@dataclass(frozen=True)
class Numerics:
    """``mass_correction``: after each step add c·(1 − φ²)₊ to φ with c chosen so
    that ∫φ equals its initial value (docs/theory/departures.md, "Mass of φ and
    the mass correction"). ``scheme``: "partitioned"
    (Algorithm 1) or "monolithic" (the same half-step system by Newton, SNES;
    :mod:`diffuse_fsi.monolithic`; Galerkin terms only)."""

    mass_correction: bool = True
    scheme: str = "partitioned"


#: the exact solutions a case can name (diffuse_fsi.solutions.SOLUTIONS, checked by a test)
MANUFACTURED_SOLUTIONS: tuple[str, ...] = ("example1", "example1-spd")
#: those whose B is positive definite (it has a square root: physics.conformation = "sqrt")
POSITIVE_DEFINITE_SOLUTIONS: tuple[str, ...] = ("example1-spd",)


@dataclass(frozen=True)
class Manufactured:
    """``solution``: the name of an exact solution (:mod:`diffuse_fsi.solutions`;
    ``"example1"``: the paper's Example 1), or "" (none). A manufactured case adds the
    forcing that makes it exact, takes v = v_ref on every wall and the exact fields
    as initial data; ``diffuse-fsi convergence`` refines it level by level."""

    solution: str = ""


@dataclass(frozen=True)
class Case:
    """A whole case, one field per TOML table (``[case]``, ``[domain]``, ``[mesh]``,
    ``[[bodies]]``, ``[initial]``, ``[physics]``, ``[boundary.WALL]``, ``[time]``,
    ``[subiterations]``, ``[discretisation]``, ``[numerics]``, ``[stabilisation]``,
    ``[output]``, ``[solvers.*]``, ``[presets.NAME]``); see docs/cases.md. Frozen:
    derive a variant with ``dataclasses.replace`` or ``load_case(..., overrides)``."""

    case: CaseInfo = field(default_factory=CaseInfo)
    domain: Domain = field(default_factory=Domain)
    mesh: MeshRefinement = field(default_factory=MeshRefinement)
    bodies: tuple[Body, ...] = ()
    initial: Initial = field(default_factory=Initial)
    physics: Physics = field(default_factory=Physics)
    boundary: dict[str, Wall] = field(default_factory=dict)
    time: Time = field(default_factory=Time)
    subiterations: SubIterationControl = field(default_factory=SubIterationControl)
    discretisation: Discretisation = field(default_factory=Discretisation)
    numerics: Numerics = field(default_factory=Numerics)
    manufactured: Manufactured = field(default_factory=Manufactured)
    stabilisation: Stabilisation = field(default_factory=Stabilisation)
    output: Output = field(default_factory=Output)
    solvers: SolverOptions = field(default_factory=SolverOptions)
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)


WALLS = {2: ("left", "right", "bottom", "top"), 3: ("left", "right", "bottom", "top", "front", "back")}
VELOCITY_KEYWORDS = ("no-slip", "free-slip", "do-nothing")


# --- conversion ----------------------------------------------------------------


def _convert(tp: Any, value: Any, key: str) -> Any:
    """Convert a TOML value to the declared type ``tp``; raise naming ``key``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {type(value).__name__}")
        return _build(tp, value, key)
    if origin in (types.UnionType, typing.Union):
        errors = []
        for alt in args:
            try:
                return _convert(alt, value, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{key}: {value!r} fits none of the allowed forms ({'; '.join(errors)})")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        elem = args[0] if args else Any
        return tuple(_convert(elem, v, f"{key}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {value!r}")
        vt = args[1] if len(args) == 2 else Any
        return {str(k): _convert(vt, v, f"{key}.{k}") for k, v in value.items()}
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {tp!r}")  # pragma: no cover


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"[{prefix}]" if prefix else "top level"
        raise ConfigError(
            f"unknown key {prefix + '.' if prefix else ''}{unknown[0]} in {where}; allowed: {', '.join(sorted(names))}"
        )
    kwargs = {k: _convert(hints[k], v, f"{prefix}.{k}" if prefix else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ParameterError as exc:
        raise ConfigError(f"{prefix}: {exc}" if prefix else str(exc)) from None


# --- loading ---------------------------------------------------------------------


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b.c=value`` -> (["a", "b", "c"], value); value in TOML syntax, bare words as strings."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: bad key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def _set_path(data: dict[str, Any], path: list[str], value: Any) -> None:
    node = data
    for part in path[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{'.'.join(path)}: {part} is not a table")
        node = child
    node[path[-1]] = value


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def load_case(
    source: str | Path | dict[str, Any],
    overrides: list[str] = (),  # type: ignore[assignment]
    preset: str | None = None,
) -> Case:
    """Load and validate a case: a TOML path or an already parsed dict, then the
    preset's overrides, then ``--set`` overrides."""
    if isinstance(source, dict):
        data = dict(source)
    else:
        path = Path(source)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"case file not found: {path}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: malformed TOML: {exc}") from None
    if preset is not None:
        presets = data.get("presets", {})
        if preset not in presets:
            raise ConfigError(f"unknown preset {preset!r}; this case has: {', '.join(presets) or 'none'}")
        for dotted, value in presets[preset].items():
            _set_path(data, dotted.split("."), value)
    for text in overrides:
        path_, value = parse_override(text)
        _set_path(data, path_, value)
    return validate(_build(Case, data, ""))


def validate(case: Case) -> Case:
    """Cross-section checks (each message names the key), one section after the
    other: case name, domain, time, bodies, initial data, boundary, mesh, numerics,
    output, solvers, manufactured solution."""
    check_name(case.case.name)
    _validate_domain(case)
    _validate_time(case.time)
    _validate_bodies(case)
    _validate_initial(case)
    _validate_boundary(case)
    _validate_mesh(case)
    _validate_numerics(case)
    _validate_output(case.output)
    for f in dataclasses.fields(SolverOptions):
        check_solver_options(f.name, getattr(case.solvers, f.name))
    _check_manufactured(case)
    return case


def _validate_domain(case: Case) -> None:
    """``domain.*`` (dimension, extents, cells, diagonal) and the size of ``physics.body_force``."""
    dom = case.domain
    d = dom.dim
    if d not in (2, 3):
        raise ConfigError(f"domain.lower: 2 or 3 coordinates expected, got {d}")
    for name in ("upper", "cells"):
        if len(getattr(dom, name)) != d:
            raise ConfigError(f"domain.{name}: {d} entries expected (as domain.lower), got {getattr(dom, name)!r}")
    if any(u <= lo for lo, u in zip(dom.lower, dom.upper)):
        raise ConfigError(f"domain.upper must exceed domain.lower in every coordinate, got {dom.lower} / {dom.upper}")
    if any(c < 1 for c in dom.cells):
        raise ConfigError(f"domain.cells must be >= 1, got {dom.cells!r}")
    if dom.diagonal not in ("right", "left", "crossed", "union-jack"):
        raise ConfigError(f"domain.diagonal must be right, left, crossed or union-jack, got {dom.diagonal!r}")
    if len(case.physics.body_force) != d:
        raise ConfigError(f"physics.body_force: {d} components expected, got {case.physics.body_force!r}")


def _validate_time(t: Time) -> None:
    """``time.*``: positive finite dt and end, cfl >= 0, cfl_where."""
    if not (t.dt > 0 and math.isfinite(t.dt)):
        raise ConfigError(f"time.dt must be > 0, got {t.dt!r}")
    if not (t.end > 0 and math.isfinite(t.end)):
        raise ConfigError(f"time.end must be > 0, got {t.end!r}")
    if not (t.cfl >= 0 and math.isfinite(t.cfl)):
        raise ConfigError(f"time.cfl must be >= 0 (0: off), got {t.cfl!r}")
    if t.cfl_where not in ("interface", "everywhere"):
        raise ConfigError(f"time.cfl_where must be interface or everywhere, got {t.cfl_where!r}")


def _validate_bodies(case: Case) -> None:
    """``bodies[i]``: shape, centre, radius or semi-axes, and inside the domain."""
    dom = case.domain
    d = dom.dim
    for i, body in enumerate(case.bodies):
        key = f"bodies[{i}]"
        if body.shape not in ("circle", "sphere", "ellipse", "ellipsoid"):
            raise ConfigError(f"{key}.shape must be circle, sphere, ellipse or ellipsoid, got {body.shape!r}")
        if len(body.center) != d:
            raise ConfigError(f"{key}.center: {d} coordinates expected, got {body.center!r}")
        if body.shape in ("circle", "sphere"):
            if not body.radius > 0:
                raise ConfigError(f"{key}.radius must be > 0, got {body.radius!r}")
            axes = (body.radius,) * d
        else:
            if len(body.semi_axes) != d or any(a <= 0 for a in body.semi_axes):
                raise ConfigError(f"{key}.semi_axes: {d} positive numbers expected, got {body.semi_axes!r}")
            axes = body.semi_axes
        for c, a, lo, up in zip(body.center, axes, dom.lower, dom.upper):
            if c - a <= lo or c + a >= up:
                raise ConfigError(f"{key} lies (partly) outside the domain: center {body.center}, extent {axes}")


def _validate_initial(case: Case) -> None:
    """``initial.profile`` and the expression ``initial.phi``."""
    if case.initial.profile not in ("tanh", "sharp"):
        raise ConfigError(f"initial.profile must be tanh or sharp, got {case.initial.profile!r}")
    if case.initial.phi:
        parse_expression(case.initial.phi, "initial.phi", case.domain.dim)


def _validate_boundary(case: Case) -> None:
    """``boundary.WALL``: known walls, velocity keywords or d values/expressions, φ condition."""
    d = case.domain.dim
    for wall, bc in case.boundary.items():
        if wall not in WALLS[d]:
            raise ConfigError(f"boundary.{wall}: unknown wall; walls are {', '.join(WALLS[d])}")
        if isinstance(bc.velocity, str):
            if bc.velocity not in VELOCITY_KEYWORDS:
                raise ConfigError(
                    f"boundary.{wall}.velocity must be one of {', '.join(VELOCITY_KEYWORDS)} or a list of {d} values"
                )
        elif len(bc.velocity) != d:
            raise ConfigError(f"boundary.{wall}.velocity: {d} components expected, got {bc.velocity!r}")
        else:
            for j, comp in enumerate(bc.velocity):
                key = f"boundary.{wall}.velocity[{j}]"
                if isinstance(comp, str):
                    parse_expression(comp, key, d)
                elif not math.isfinite(comp):
                    raise ConfigError(f"{key} must be finite, got {comp!r}")
        if bc.phi not in ("neumann", "dirichlet"):
            raise ConfigError(f"boundary.{wall}.phi must be neumann or dirichlet, got {bc.phi!r}")


def _validate_mesh(case: Case) -> None:
    """``mesh.*``: the refinement band, remeshing (needs a band and an interface), boxes."""
    d = case.domain.dim
    m = case.mesh
    if m.band_h < 0 or m.band_width < 0:
        raise ConfigError("mesh.band_h and mesh.band_width must be >= 0")
    if m.band_h > 0 and m.band_width <= 0:
        raise ConfigError("mesh.band_width must be > 0 when mesh.band_h is set")
    if m.remesh_every < 0:
        raise ConfigError(f"mesh.remesh_every must be >= 0 (0: off), got {m.remesh_every!r}")
    if m.remesh_every > 0 and not (m.band_h > 0 and (case.bodies or case.initial.phi)):
        raise ConfigError("mesh.remesh_every needs mesh.band_h > 0, mesh.band_width > 0 and an interface (bodies or initial.phi)")
    if m.remesh_distance < 0 or (m.remesh_distance > 0 and m.remesh_distance >= m.band_width):
        raise ConfigError(
            f"mesh.remesh_distance must be >= 0 and below mesh.band_width (0: off), got {m.remesh_distance!r}"
        )
    if m.remesh_distance > 0 and m.remesh_every <= 0:
        raise ConfigError("mesh.remesh_distance needs mesh.remesh_every > 0 (the steps at which it is checked)")
    for i, box in enumerate(m.boxes):
        if len(box.lower) != d or len(box.upper) != d or not box.h > 0:
            raise ConfigError(f"mesh.boxes[{i}]: lower/upper with {d} coordinates and h > 0 expected")


def _validate_numerics(case: Case) -> None:
    """``numerics.scheme``: partitioned or monolithic (the latter without stabilisation)."""
    if case.numerics.scheme not in ("partitioned", "monolithic"):
        raise ConfigError(f"numerics.scheme must be partitioned or monolithic, got {case.numerics.scheme!r}")
    if case.numerics.scheme == "monolithic" and case.stabilisation.active:
        raise ConfigError("numerics.scheme = monolithic has no stabilisation terms: set the stabilisation.* keys to 0")
    if case.numerics.scheme == "monolithic" and case.physics.conformation != "B":
        raise ConfigError("numerics.scheme = monolithic supports physics.conformation = 'B' only")


def _validate_output(o: Output) -> None:
    """``output.*``: non-negative cadences."""
    if o.fields_every < 0 or o.checkpoint_every < 0:
        raise ConfigError("output.fields_every and output.checkpoint_every must be >= 0 (0: off)")


def _check_manufactured(case: Case) -> None:
    name = case.manufactured.solution
    if not name:
        return
    if name not in MANUFACTURED_SOLUTIONS:
        raise ConfigError(
            f"manufactured.solution: unknown solution {name!r}; known: {', '.join(MANUFACTURED_SOLUTIONS)}"
        )
    if case.domain.dim != 2:
        raise ConfigError(f"manufactured.solution = {name!r} is written for 2D domains")
    if case.physics.conformation == "sqrt" and name not in POSITIVE_DEFINITE_SOLUTIONS:
        raise ConfigError(
            f"manufactured.solution = {name!r} has an indefinite B, without a square root "
            f"(physics.conformation = 'sqrt'); use one of: {', '.join(POSITIVE_DEFINITE_SOLUTIONS)}"
        )
    if case.bodies or case.initial.phi:
        raise ConfigError("manufactured.solution: the initial data are the exact fields; remove [[bodies]] and initial.phi")
    if case.boundary:
        raise ConfigError("manufactured.solution: every wall takes v = v_ref; remove the [boundary.*] tables")
    if case.mesh.remesh_every:
        raise ConfigError("manufactured.solution: mesh.remesh_every must be 0")


# --- data, not code ----------------------------------------------------------------

#: ``case.name`` names the default output directory ``results/NAME``
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")


def check_name(name: str) -> None:
    """``case.name``: letters, digits, ``-``, ``_`` and ``.`` (not first): one plain
    directory name, no path separators, no ``..``, not hidden."""
    if not NAME_PATTERN.fullmatch(name):
        raise ConfigError(
            f"case.name must be letters, digits, '-', '_' and '.' (not first), e.g. my-case_2, got {name!r}"
        )


def parse_expression(text: str, key: str, dim: int) -> expressions.Expression:
    """Parse and check the expression ``text`` of ``key`` (variables x, y (, z), t, eps
    in ``dim`` dimensions); a refused one raises ConfigError naming the key."""
    try:
        return expressions.parse(text, key, names=expressions.case_variables(dim))
    except expressions.ExpressionError as exc:
        raise ConfigError(str(exc)) from None


def check_solver_options(table: str, options: dict[str, Any]) -> None:
    """The PETSc options of ``solvers.<table>`` pass the allow-list of
    :mod:`diffuse_fsi.solver_options`; a refused one raises ConfigError naming the key."""
    solver_options.check_solver_options(table, options, error=ConfigError)


def velocity_value(wall: Wall) -> tuple[str, ...] | None:
    """The prescribed velocity components as strings, or None for a keyword condition."""
    if isinstance(wall.velocity, str):
        return None
    return tuple(str(c) for c in wall.velocity)


# --- writing -------------------------------------------------------------------


def to_dict(case: Case) -> dict[str, Any]:
    def conv(obj: Any) -> Any:
        if dataclasses.is_dataclass(obj):
            return {f.name: conv(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
        if isinstance(obj, (list, tuple)):
            return [conv(v) for v in obj]
        if isinstance(obj, dict):
            return {k: conv(v) for k, v in obj.items()}
        return obj

    return conv(case)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f'"{k}" = {_toml_value(x)}' for k, x in v.items()) + " }"
    raise TypeError(type(v))


def dump_toml(case: Case) -> str:
    """The resolved case as TOML (loads back to an equal :class:`Case`)."""
    data = to_dict(case)
    lines: list[str] = []
    for section, body in data.items():
        if section == "bodies":
            for b in body:
                lines.append("[[bodies]]")
                lines += [f"{k} = {_toml_value(v)}" for k, v in b.items()]
                lines.append("")
            continue
        if section in ("boundary", "presets", "solvers"):
            for name, table in body.items():
                lines.append(f'[{section}."{name}"]')
                lines += [f'"{k}" = {_toml_value(v)}' for k, v in table.items()]
                lines.append("")
            continue
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in body.items()]
        lines.append("")
    return "\n".join(lines)
