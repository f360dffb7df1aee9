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
    assert quick.physics.eps == 0.025 and quick.time.dt == 2e-4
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
