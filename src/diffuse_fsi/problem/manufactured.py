"""Manufactured solutions (Example 1, docs/validation/example1.md): the exact fields,
their time derivatives and the forcing they induce.

The forcing of each sub-problem is its own residual function of
:mod:`diffuse_fsi.forms` evaluated on the exact fields (``*_forcing``: the weak
right-hand side), and the strong residual of the equation on them (``*_source``: the
strong forcing the stabilisation terms subtract), so no hand-derived formula can
drift out of sync with the discretisation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import ufl

from diffuse_fsi.forms import cahn_hilliard_residual, elastic_tensor_residual, navier_stokes_residual
from diffuse_fsi.forms.cahn_hilliard import phase_strong_residual
from diffuse_fsi.forms.elastic_tensor import (
    elastic_tensor_strong_residual,
    principal_sqrt_2d,
    sqrt_conformation_residual,
    sqrt_conformation_strong_residual,
)
from diffuse_fsi.forms.navier_stokes import momentum_strong_residual
from diffuse_fsi.materials import MaterialLaws, double_well_derivative
from diffuse_fsi.problem.state import SpaceTimeExpr


@dataclass(frozen=True)
class ExactSolution:
    """Exact fields for manufactured solutions, as UFL of (x, t).

    ``t`` is passed as a ``ufl.Variable`` so time derivatives are taken
    symbolically. ``m`` may be omitted: it then follows from (m4).
    """

    v: SpaceTimeExpr
    p: SpaceTimeExpr
    phi: SpaceTimeExpr
    B: SpaceTimeExpr
    m: SpaceTimeExpr | None = None


def exact_fields(
    exact: ExactSolution, x: Any, t: Any, *, materials: MaterialLaws, gamma: Any, eps: Any, trace_term: bool,
    conformation: str = "B",
) -> dict[str, Any]:  # fmt: skip
    """The exact fields at the (variable) time ``t`` and their time derivatives:
    ``phi, v, B, p, m`` and ``phi_t, B_t, rho_v_t`` = ∂(ρ(φ) v)/∂t. Without
    ``exact.m``, m = γ (W'(φ)/ε − ε Δφ) [+ ½ G'(φ) tr B with ``trace_term``], (m4) in
    strong form. With ``conformation = "sqrt"`` also ``b`` = the principal square root
    of B (closed form, 2D only: B must be positive definite) and ``b_t``."""
    tv = ufl.variable(t)
    phi = exact.phi(x, tv)
    v = exact.v(x, tv)
    B = exact.B(x, tv)
    p = exact.p(x, tv)
    if exact.m is not None:
        m = exact.m(x, tv)
    else:  # (m4) in strong form
        m = gamma * (double_well_derivative(phi) / eps - eps * ufl.div(ufl.grad(phi)))
        if trace_term:
            m = m + 0.5 * materials.dG_dphi() * ufl.tr(B)
    out = {
        "phi": phi,
        "v": v,
        "B": B,
        "p": p,
        "m": m,
        "phi_t": ufl.diff(phi, tv),
        "B_t": ufl.diff(B, tv),
        "rho_v_t": ufl.diff(materials.rho(phi) * v, tv),
    }
    if conformation == "sqrt":
        if len(v) != 2:
            raise ValueError(
                "physics.conformation = 'sqrt' with a manufactured solution is implemented in 2D only "
                "(the closed-form square root of B)"
            )
        b = principal_sqrt_2d(B)
        out.update(b=b, b_t=ufl.diff(b, tv))
    return out


def _stress_tensor(ex: dict[str, Any], elastic: bool) -> Any:
    """B in the momentum equation: the exact B, or I without elasticity."""
    return ex["B"] if elastic else ufl.Identity(len(ex["v"]))


# --- the weak forcing: the Galerkin residuals on the exact fields ---------------


def cahn_hilliard_forcing(
    ex: dict[str, Any], psi: Any, kappa: Any, *, materials: MaterialLaws, gamma: Any, eps: Any,
    trace_term: bool, dx: ufl.Measure,
) -> ufl.Form:  # fmt: skip
    """⟨f_φ, κ⟩ + ⟨f_m, ψ⟩: the residual of (m3)–(m4) on the exact fields."""
    return cahn_hilliard_residual(
        ex["phi"], ex["m"], psi, kappa,
        phi_t=ex["phi_t"], v=ex["v"], phi_lagged=ex["phi"], materials=materials,
        gamma=gamma, eps=eps, B_lagged=ex["B"] if trace_term else None, dx=dx,
    )  # fmt: skip


def elastic_tensor_forcing(
    ex: dict[str, Any], A: Any, *, materials: MaterialLaws, delta_stab: Any, dx: ufl.Measure,
    conformation: str = "B",
) -> ufl.Form:  # fmt: skip
    """⟨f_B, A⟩: the residual of (m5) on the exact fields (with ``conformation =
    "sqrt"``: ⟨f_b, A⟩, the residual of the b equation on them, b_κ = b)."""
    if conformation == "sqrt":
        return sqrt_conformation_residual(
            ex["b"], A, b_t=ex["b_t"], v=ex["v"], b_lagged=ex["b"], phi=ex["phi"], materials=materials,
            delta_stab=delta_stab, dx=dx,
        )  # fmt: skip
    return elastic_tensor_residual(
        ex["B"], A, B_t=ex["B_t"], v=ex["v"], phi=ex["phi"], materials=materials, delta_stab=delta_stab,
        dx=dx,
    )  # fmt: skip


def navier_stokes_forcing(
    ex: dict[str, Any], z: Any, q: Any, *, materials: MaterialLaws, gamma: Any, eps: Any, body_force: Any,
    elastic: bool, dx: ufl.Measure, elastic_stress: str = "B",
) -> ufl.Form:  # fmt: skip
    """⟨f_v, z⟩ (+ the continuity defect, zero): the residual of (m1)–(m2) on the exact fields."""
    return navier_stokes_residual(
        ex["v"], ex["p"], z, q,
        rho_v_t=ex["rho_v_t"], v_conv=ex["v"], phi=ex["phi"], m=ex["m"], B=_stress_tensor(ex, elastic),
        materials=materials, gamma=gamma, eps=eps, body_force=body_force, elastic_stress=elastic_stress, dx=dx,
    )  # fmt: skip


# --- the strong forcing of the stabilisation terms ------------------------------


def phase_source(ex: dict[str, Any], materials: MaterialLaws) -> Any:
    """f_φ: the strong form of (m3) on the exact fields."""
    return phase_strong_residual(
        ex["phi"], ex["m"], phi_t=ex["phi_t"], v=ex["v"], phi_lagged=ex["phi"], materials=materials
    )


def elastic_source(
    ex: dict[str, Any], materials: MaterialLaws, delta_stab: Any, conformation: str = "B"
) -> Any:
    """f_B: the strong form of (m5) on the exact fields (f_b with ``conformation = "sqrt"``)."""
    if conformation == "sqrt":
        return sqrt_conformation_strong_residual(
            ex["b"], b_t=ex["b_t"], v=ex["v"], b_lagged=ex["b"], phi=ex["phi"], materials=materials,
            delta_stab=delta_stab,
        )  # fmt: skip
    return elastic_tensor_strong_residual(
        ex["B"], B_t=ex["B_t"], v=ex["v"], phi=ex["phi"], materials=materials, delta_stab=delta_stab
    )


def momentum_source(
    ex: dict[str, Any], *, materials: MaterialLaws, gamma: Any, eps: Any, body_force: Any, elastic: bool,
    elastic_stress: str = "B",
) -> Any:
    """f_v: the strong form of (m1) on the exact fields."""
    return momentum_strong_residual(
        ex["v"], ex["p"], rho_v_t=ex["rho_v_t"], v_conv=ex["v"], phi=ex["phi"], m=ex["m"],
        B=_stress_tensor(ex, elastic), materials=materials, gamma=gamma, eps=eps, body_force=body_force,
        elastic_stress=elastic_stress,
    )  # fmt: skip
