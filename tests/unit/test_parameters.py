"""Every rejection path of the parameter sets, and the valid special cases.

Each bad value must raise ParameterError (a ValueError) whose message names the
parameter, before any compute.
"""

from __future__ import annotations

import dataclasses
import math
import re

import pytest

from diffuse_fsi.parameters import (
    Discretisation,
    ParameterError,
    Physics,
    SolverOptions,
    SubIterationControl,
)

NAN, INF = float("nan"), float("inf")

PHYSICS_FLOATS = [f.name for f in dataclasses.fields(Physics) if f.type in ("float", float)]
CONTROL_FLOATS = ["tol", "stall_tol", "divergence_limit"]


def names(name: str) -> str:
    """A regex matching the parameter name as a word."""
    return rf"(?<![A-Za-z_]){re.escape(name)}(?![A-Za-z_])"


def test_physics_float_fields_are_all_covered():
    assert PHYSICS_FLOATS == [
        "rho_F", "rho_S", "mu_F", "mu_S", "G_F", "G_S", "alpha_F", "gamma", "eps",
        "mobility", "delta_stab",
    ]  # fmt: skip


# --- Physics -------------------------------------------------------------------
@pytest.mark.parametrize("value", [NAN, INF, -INF])
@pytest.mark.parametrize("name", PHYSICS_FLOATS)
def test_physics_rejects_non_finite(name, value):
    with pytest.raises(ParameterError, match=names(f"Physics.{name}") + " must be finite"):
        Physics(**{name: value})


@pytest.mark.parametrize("name", ["rho_F", "rho_S", "eps"])
@pytest.mark.parametrize("value", [0.0, -1.0, -1e-300])
def test_physics_rejects_non_positive(name, value):
    with pytest.raises(ParameterError, match=names(name) + " must be > 0"):
        Physics(**{name: value})


@pytest.mark.parametrize(
    "name", ["mu_F", "mu_S", "G_F", "G_S", "alpha_F", "gamma", "mobility", "delta_stab"]
)
def test_physics_rejects_negative(name):
    with pytest.raises(ParameterError, match=names(name) + " must be >= 0"):
        Physics(**{name: -1e-3})


@pytest.mark.parametrize("kind", ["Constant", "degenerated", "", "linear"])
def test_physics_rejects_unknown_mobility_kind(kind):
    with pytest.raises(ParameterError, match=names("mobility_kind")):
        Physics(mobility_kind=kind)


@pytest.mark.parametrize("force", [(0.0, NAN), (INF, 0.0), (0.0, 0.0, -INF)])
def test_physics_rejects_non_finite_body_force(force):
    with pytest.raises(ParameterError, match=names("body_force")):
        Physics(body_force=force)


def test_physics_rejects_elastic_fluid_without_elastic_structure():
    """G_S = 0 with G_F > 0: (m5) is void in the structure (G = α = 0 at φ = −1)."""
    with pytest.raises(ParameterError, match=names("G_S") + " must be > 0 when G_F > 0"):
        Physics(G_F=0.5, G_S=0.0)


def test_physics_rejects_void_B_equation_in_the_fluid():
    """G_F = α_F = 0 with G_S > 0: G = α = 0 at φ = 1."""
    with pytest.raises(ParameterError, match=names("G_F") + " and " + names("alpha_F")):
        Physics(G_F=0.0, G_S=1.0, alpha_F=0.0)


def test_bad_input_is_a_value_error():
    assert issubclass(ParameterError, ValueError)


# --- valid special cases ----------------------------------------------------------
def test_physics_defaults():
    p = Physics()
    assert p.elastic
    assert (p.G_F, p.G_S, p.alpha_F, p.mobility_kind, p.clip_phi, p.trace_term) == (
        0.0, 1.0, 1.0, "constant", True, False,
    )  # fmt: skip


@pytest.mark.parametrize("alpha_F", [0.0, 1.0])
def test_no_elasticity_is_accepted(alpha_F):
    """G_F = G_S = 0: two-phase flow, no B equation, whatever α_F."""
    p = Physics(G_F=0.0, G_S=0.0, alpha_F=alpha_F)
    assert p.elastic is False


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(G_F=0.0, G_S=1.0, alpha_F=1.0),  # purely elastic structure, relaxing fluid (Case 2)
        dict(G_F=0.5, G_S=1.0, alpha_F=0.0),  # viscoelastic fluid without relaxation
        dict(mu_S=0.0, mu_F=0.0, gamma=0.0, mobility=0.0, delta_stab=0.0),  # zeros allowed
        dict(mobility_kind="degenerate"),
        dict(rho_F=1e-300, eps=1e-12),  # tiny but positive
        dict(body_force=(0.0, -981.0, 0.0)),
        dict(rho_F=1, rho_S=2),  # ints
    ],
)
def test_valid_physics_is_accepted(kwargs):
    p = Physics(**kwargs)
    assert p.elastic is True
    for k, v in kwargs.items():
        assert getattr(p, k) == v


def test_physics_is_frozen():
    p = Physics()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.rho_F = 2.0  # type: ignore[misc]
    # replace() re-validates
    with pytest.raises(ParameterError, match=names("rho_S")):
        dataclasses.replace(p, rho_S=-1.0)


# --- Discretisation ------------------------------------------------------------
@pytest.mark.parametrize("name", ["degree_v", "degree_p", "degree_phi", "degree_B"])
@pytest.mark.parametrize("value", [0, -1])
def test_discretisation_rejects_degree_below_one(name, value):
    kwargs = {name: value}
    if name == "degree_p":
        kwargs["degree_v"] = 2
    with pytest.raises(ParameterError, match=names(name) + " must be >= 1"):
        Discretisation(**kwargs)


def test_discretisation_rejects_a_negative_quadrature_degree():
    with pytest.raises(ParameterError, match="quadrature_degree must be >= 0"):
        Discretisation(quadrature_degree=-1)
    assert Discretisation().quadrature_degree == 0  # UFL's estimate


@pytest.mark.parametrize("v, p", [(1, 1), (2, 2), (2, 3)])
def test_discretisation_rejects_unstable_pair(v, p):
    with pytest.raises(ParameterError, match=names("degree_v") + " must exceed " + names("degree_p")):
        Discretisation(degree_v=v, degree_p=p)


@pytest.mark.parametrize("kwargs", [{}, dict(degree_v=3, degree_p=2, degree_phi=1, degree_B=2), dict(degree_v=3)])
def test_valid_discretisation_is_accepted(kwargs):
    d = Discretisation(**kwargs)
    assert d.degree_v > d.degree_p >= 1
    assert (Discretisation().degree_v, Discretisation().degree_p, Discretisation().degree_phi,
            Discretisation().degree_B) == (2, 1, 2, 1)  # fmt: skip


# --- SubIterationControl ----------------------------------------------------------
@pytest.mark.parametrize("value", [NAN, INF])
@pytest.mark.parametrize("name", CONTROL_FLOATS)
def test_control_rejects_non_finite(name, value):
    with pytest.raises(ParameterError, match=names(f"SubIterationControl.{name}") + " must be finite"):
        SubIterationControl(**{name: value})


@pytest.mark.parametrize("name", ["tol", "divergence_limit"])
@pytest.mark.parametrize("value", [0.0, -1e-8])
def test_control_rejects_non_positive(name, value):
    with pytest.raises(ParameterError, match=names(name) + " must be > 0"):
        SubIterationControl(**{name: value})


def test_control_rejects_negative_stall_tol():
    with pytest.raises(ParameterError, match=names("stall_tol") + " must be >= 0"):
        SubIterationControl(stall_tol=-1e-6)


@pytest.mark.parametrize("value", [0, -5])
def test_control_rejects_max_iter_below_one(value):
    with pytest.raises(ParameterError, match=names("max_iter") + " must be >= 1"):
        SubIterationControl(max_iter=value)


@pytest.mark.parametrize("value", [1, 0, -1])
def test_control_rejects_stall_window_below_two(value):
    with pytest.raises(ParameterError, match=names("stall_window") + " must be >= 2"):
        SubIterationControl(stall_window=value)


def test_control_defaults_and_valid_values():
    c = SubIterationControl()
    assert (c.tol, c.max_iter, c.cut_steps) == (1e-8, 50, False)  # the documented defaults (docs/cases.md)
    SubIterationControl(tol=1e-14, max_iter=1, stall_tol=0.0, stall_window=2, cut_steps=True, max_cuts=0)
    assert math.isfinite(SubIterationControl(divergence_limit=1e300).divergence_limit)


def test_solver_options_are_independent_copies():
    a, b = SolverOptions(), SolverOptions()
    a.navier_stokes["ksp_type"] = "gmres"
    assert b.navier_stokes == {}
    assert a.projection["ksp_rtol"] == 1e-13 and a.projection is not b.projection


# --- stabilisation, acceleration ----------------------------------
from diffuse_fsi.parameters import Stabilisation  # noqa: E402


@pytest.mark.parametrize("name", ["supg_B", "supg_phi", "supg_ns", "grad_div", "quadrature_degree"])
def test_stabilisation_rejects_negative(name):
    with pytest.raises(ParameterError, match=name):
        Stabilisation(**{name: -1})


def test_stabilisation_defaults_off():
    assert not Stabilisation().active
    assert Stabilisation(grad_div=0.5).active


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"acceleration": "broyden"}, "acceleration"),
        ({"acceleration": "anderson", "anderson_depth": 0}, "anderson_depth"),
        ({"omega0": 0.0}, "omega"),
        ({"omega_min": 0.5, "omega0": 0.4}, "omega"),
        ({"omega_max": 0.9}, "omega"),
        ({"operators": "lagged"}, "operators"),
        ({"refresh_ratio": 1.0}, "refresh_ratio"),
        ({"refresh_ratio": -0.1}, "refresh_ratio"),
        ({"exact_after": -1}, "exact_after"),
        ({"exact_hold": 0}, "exact_hold"),
        ({"exact_subproblems": ("navier_stokes", "stokes")}, "exact_subproblems"),
        ({"exact_subproblems": ()}, "exact_subproblems"),
    ],
)
def test_subiteration_acceleration_rejections(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        SubIterationControl(**kwargs)


@pytest.mark.parametrize("kwargs", [{"grow_after": -1}, {"grow_iterations": 0}, {"grow_backoff": -1}])
def test_step_controller_rejections(kwargs):
    with pytest.raises(ParameterError, match="grow"):
        SubIterationControl(**kwargs)


@pytest.mark.parametrize(
    "kwargs, match", [({"B_extrapolation": "cubic"}, "B_extrapolation")]
)
def test_stabilisation_choice_rejections(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        Stabilisation(**kwargs)

