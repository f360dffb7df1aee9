"""Case files: every rejection path names its key, before any compute; round trip."""

from __future__ import annotations

import tomllib

import pytest

from diffuse_fsi.cases import builtin_case_files, resolve_case_path
from diffuse_fsi.config import ConfigError, dump_toml, load_case, parse_override

BALL = builtin_case_files()["falling-ball-case1"]


@pytest.mark.parametrize("name", sorted(builtin_case_files()))
def test_builtin_cases_round_trip(name):
    case = load_case(builtin_case_files()[name])
    assert load_case(tomllib.loads(dump_toml(case))) == case
    for preset in case.presets:
        p = load_case(builtin_case_files()[name], preset=preset)
        assert load_case(tomllib.loads(dump_toml(p))) == p


def test_precedence_defaults_file_set():
    case = load_case(BALL)
    assert case.physics.mu_F == 5e-4  # file over default (1.0)
    assert case.subiterations.max_iter == 50
    quick = load_case(BALL, preset="quick")
    assert quick.physics.eps == 0.015 and quick.time.dt == 3e-4 and quick.physics.fraction == "smoothstep"
    over = load_case(BALL, ["physics.eps=0.03", "time.end=0.01"], preset="quick")
    assert over.physics.eps == 0.03 and over.time.end == 0.01  # --set over preset over file


@pytest.mark.parametrize(
    "override, key",
    [
        ("physics.mu_F=-1.0", "mu_F"),
        ("physics.rho_S=0.0", "rho_S"),
        ("physics.eps=-0.1", "eps"),
        ("physics.gamma=-1e-3", "gamma"),
        ("physics.mobility=-1.0", "mobility"),
        ("physics.G_S=-5.0", "G_S"),
        ("physics.colour=1", "physics.colour"),
        ("physics.mu_F=\"false\"", "physics.mu_F"),
        ("time.dt=0.0", "time.dt"),
        ("time.dt=-1e-4", "time.dt"),
        ("time.cfl=-0.5", "time.cfl"),
        ("domain.cells=[0, 4]", "domain.cells"),
        ("domain.diagonal=\"zigzag\"", "domain.diagonal"),
        ("domain.upper=[1.0]", "domain.upper"),
        ("bodies=[{shape=\"circle\", center=[0.5, 0.95], radius=0.2}]", "bodies[0]"),
        ("bodies=[{shape=\"hexagon\", center=[0.5, 0.5], radius=0.2}]", "bodies[0].shape"),
        ("boundary.roof.velocity=\"no-slip\"", "boundary.roof"),
        ("boundary.top.velocity=\"sticky\"", "boundary.top.velocity"),
        ("boundary.top.velocity=[1.0]", "boundary.top.velocity"),
        ("boundary.top.phi=\"robin\"", "boundary.top.phi"),
        ("subiterations.max_iter=0", "max_iter"),
        ("subiterations.tol=-1.0", "tol"),
        ("subiterations.cut_steps=\"yes\"", "subiterations.cut_steps"),
        ("physics.body_force=[0.0, -1.0, 0.0]", "physics.body_force"),
        ("mesh.band_width=0.0", "mesh.band_width"),
        ("discretisation.degree_v=1", "degree_v"),
        ("output.fields_every=-1", "output.fields_every"),
    ],
)
def test_rejections_name_the_key(override, key):
    with pytest.raises(ConfigError) as err:
        load_case(BALL, [override])
    assert key in str(err.value), str(err.value)


def test_unknown_section_and_preset_and_file():
    with pytest.raises(ConfigError, match="unknown key solver"):
        load_case({"solver": {}})
    with pytest.raises(ConfigError, match="unknown preset 'fast'"):
        load_case(BALL, preset="fast")
    with pytest.raises(ConfigError, match="case file not found"):
        load_case("/nonexistent/case.toml")
    with pytest.raises(ConfigError, match="unknown case 'nope'"):
        resolve_case_path("nope")


def test_malformed_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[physics\nmu_F = 1\n")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_case(bad)


def test_parse_override_types():
    assert parse_override("a.b=1") == (["a", "b"], 1)
    assert parse_override("a=1e-3") == (["a"], 1e-3)
    assert parse_override("a=false") == (["a"], False)
    assert parse_override("a=[1, 2]") == (["a"], [1, 2])
    assert parse_override("a=union-jack") == (["a"], "union-jack")  # bare word -> string
    with pytest.raises(ConfigError):
        parse_override("novalue")


# --- case files are data: expressions, PETSc options, names --------------------------


@pytest.fixture
def no_mesh(monkeypatch):
    """Fail if a mesh is built: the checks below run when the case is loaded."""
    import diffuse_fsi.cases as cases

    def refuse(*args, **kwargs):
        raise AssertionError("a mesh was built before the case was refused")

    monkeypatch.setattr(cases, "build_mesh", refuse)
    monkeypatch.setattr(cases.meshing, "rectangle", refuse)


@pytest.mark.parametrize(
    "phi, what",
    [
        ("tanhh(x)", "unknown function 'tanhh' at column 1"),
        ("().__class__.__base__.__subclasses__()", "attribute access '.__subclasses__'"),
        ("__import__('os').system('true')", "attribute access '.system'"),
        ("x + z", "unknown name 'z' at column 5"),  # 2D
        ("tanh((x - 0.5)/eps", "syntax error"),
    ],
)
def test_bad_initial_phi_is_refused_on_load(phi, what, no_mesh):
    with pytest.raises(ConfigError) as err:
        load_case({"initial": {"phi": phi}})
    assert str(err.value).startswith(f"initial.phi: {what}"), str(err.value)


def test_initial_phi_and_lid_expressions_are_accepted():
    phi = "0.5*(1 - tanh((sqrt((x-0.5)**2+(y-0.7)**2)-0.2)/(sqrt(2)*eps)))"
    assert load_case({"initial": {"phi": phi}}).initial.phi == phi
    case = load_case(builtin_case_files()["lid-driven-cavity"])
    assert case.boundary["top"].velocity == ("tanh(2*t)", 0.0)
    three = {"domain": {"lower": [0, 0, 0], "upper": [1, 1, 1], "cells": [2, 2, 2]},
             "physics": {"body_force": [0, 0, 0]}, "initial": {"phi": "z - 0.5 if x < 0.5 else t"},
             "boundary": {"top": {"velocity": ["z*(1 - z)", 0, "sin(pi*x)"]}}}  # fmt: skip
    assert load_case(three).boundary["top"].velocity[2] == "sin(pi*x)"


@pytest.mark.parametrize(
    "velocity, key, what",
    [
        ('["tanhh(2*t)", 0.0]', "boundary.top.velocity[0]", "unknown function 'tanhh'"),
        ('[0.0, "open(\'x\')"]', "boundary.top.velocity[1]", "unknown function 'open'"),
        ('[0.0, "x.real"]', "boundary.top.velocity[1]", "attribute access '.real'"),
        ("[inf, 0.0]", "boundary.top.velocity[0]", "must be finite"),
    ],
)
def test_bad_lid_expression_names_the_component(velocity, key, what, no_mesh):
    with pytest.raises(ConfigError) as err:
        load_case(builtin_case_files()["lid-driven-cavity"], [f"boundary.top.velocity={velocity}"])
    assert str(err.value).startswith((f"{key}: {what}", f"{key} {what}")), str(err.value)


@pytest.mark.parametrize(
    "table, option, value",
    [
        ("navier_stokes", "options_file", "opts"),
        ("navier_stokes", "log_view", True),
        ("navier_stokes", "ksp_view", True),
        ("elastic_tensor", "ksp_monitor", True),
        ("navier_stokes", "fieldsplit_u_ksp_view", True),
        ("cahn_hilliard", "pc_python_type", "mod.PC"),
        ("navier_stokes", "foo_bar", 1),
        ("navier_stokes", "ksp_converged_reason", True),
        ("navier_stokes", "pc_mg_dump_matlab", True),
        ("navier_stokes", "mat_mumps_icntl_22", 1),  # out-of-core: temporary files
        ("navier_stokes", "viewer_binary_filename", "x"),
        ("navier_stokes", "-ksp_type", "cg"),
        ("navier_stokes", "ksp_type=cg -log_view", True),
        ("navier_stokes", "swap_rows", True),  # cahn_hilliard only
    ],
)
def test_refused_petsc_options_name_the_key(table, option, value):
    with pytest.raises(ConfigError) as err:
        load_case({"solvers": {table: {option: value}}})
    assert str(err.value).startswith(f"solvers.{table}.{option}: "), str(err.value)
    with pytest.raises(ConfigError, match=rf"^solvers\.{table}\."):  # the same through --set
        load_case(BALL, [f"solvers.{table}={{{tomllib_key(option)} = {toml_value(value)}}}"])


def tomllib_key(name: str) -> str:
    return name if name.replace("_", "a").isalnum() else f'"{name}"'


def toml_value(value: object) -> str:
    return ("true" if value else "false") if isinstance(value, bool) else repr(value).replace("'", '"')


@pytest.mark.parametrize(
    "value", ['"/tmp/x"', '"ascii:out.txt"', '"a b"', '"python"', "[1, 2]", '{a = 1}']
)
def test_refused_petsc_option_values(value):
    with pytest.raises(ConfigError) as err:
        load_case(BALL, [f"solvers.navier_stokes.pc_type={value}"])
    assert str(err.value).startswith("solvers.navier_stokes.pc_type: "), str(err.value)


def test_refused_petsc_option_from_a_file(tmp_path):
    text = BALL.read_text() + '\n[solvers.navier_stokes]\nksp_type = "gmres"\nksp_view = "ascii:/tmp/x"\n'
    path = tmp_path / "case.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"^solvers\.navier_stokes\.ksp_view: not an allowed PETSc option"):
        load_case(path)


def test_accepted_petsc_options():
    options = {
        "ksp_type": "fgmres", "ksp_rtol": 1e-10, "ksp_max_it": 200, "ksp_initial_guess_nonzero": True,
        "pc_type": "fieldsplit", "pc_fieldsplit_type": "schur", "pc_fieldsplit_schur_fact_type": "full",
        "fieldsplit_u_ksp_type": "preonly", "fieldsplit_u_pc_type": "gamg",
        "fieldsplit_u_pc_gamg_threshold": 0.02,
        "fieldsplit_u_mg_levels_ksp_type": "chebyshev", "fieldsplit_u_mg_levels_pc_type": "jacobi",
        "fieldsplit_p_sub_pc_type": "ilu", "sub_pc_factor_levels": 1, "pc_factor_mat_solver_type": "mumps",
        "mat_mumps_icntl_14": 80, "mat_mumps_cntl_1": 0.01, "mg_coarse_pc_type": "lu",
    }  # fmt: skip
    case = load_case({"solvers": {"navier_stokes": options, "cahn_hilliard": {"swap_rows": True}}})
    assert case.solvers.navier_stokes == options
    for name, path in builtin_case_files().items():  # every shipped case and preset
        case = load_case(path)
        for preset in case.presets:
            load_case(path, preset=preset)


@pytest.mark.parametrize("name", ["../x", "a/b", ".hidden", "", "..", "a b", "x\\y", "/abs", "ü"])
def test_case_name_refused(name):
    with pytest.raises(ConfigError, match=r"^case\.name"):
        load_case({"case": {"name": name}})


@pytest.mark.parametrize("name", ["falling-ball-case1", "run_2.b", "case", "-x", "A1"])
def test_case_name_accepted(name):
    assert load_case({"case": {"name": name}}).case.name == name


@pytest.mark.parametrize(
    "section, key",
    [('[initial]\nphi = "tanhh(x)"\n', "initial.phi"),
     ('[boundary.top]\nvelocity = ["tanh(2*t).real", 0.0]\n', "boundary.top.velocity[0]"),
     ('[solvers.navier_stokes]\noptions_file = "x"\n', "solvers.navier_stokes.options_file"),
     ('[case]\nname = "../escape"\n', "case.name")],
)  # fmt: skip
def test_cli_run_refuses_a_bad_case_in_one_line(section, key, tmp_path, capsys, no_mesh):
    from diffuse_fsi.cli import main

    path = tmp_path / "bad.toml"
    path.write_text(section)
    out = tmp_path / "o"
    assert main(["run", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"diffuse-fsi: error: {key}"), err
    assert not out.exists()
