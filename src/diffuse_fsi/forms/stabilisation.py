"""Every stabilising term of the scheme, in one place (docs/theory/stabilisation.md).

The residual functions of :mod:`diffuse_fsi.forms` hold the Galerkin terms of the
paper's weak forms only; the problem adds the terms below where the
:class:`~diffuse_fsi.parameters.Stabilisation` of the case switches them on. Each
term is *consistent*: it vanishes on the exact solution (for manufactured solutions
the strong forcing is passed as ``source`` and subtracted from the strong residual).

Notation: h the cell diameter, v_κ the lagged velocity,
|v_κ| = (v_κ·v_κ + 10⁻²⁴)^{1/2} (:func:`lagged_speed`), Δt/2 the half step, c the
coefficient of the case.

- SUPG of φ, on (m3): :func:`phase_supg`, weight
  τ_φ = c ((2/(Δt/2))² + (2|v_κ|/h)²)^{−1/2} (:func:`tau_phase`);
- SUPG of B, on (m5): :func:`elastic_supg`, weight
  τ_B = c ((2/(Δt/2))² + (2|v_κ|/h)²)^{−1/2} (:func:`tau_elastic`);
- SUPG of momentum, on (m1): :func:`momentum_supg`, weight
  τ_M = c ((2/(Δt/2))² + (2|v_κ|/h)² + 9 (4ν/h²)²)^{−1/2}, ν = μ(φ)/ρ(φ)
  (:func:`tau_momentum`);
- grad–div, on (m1)–(m2): :func:`grad_div`, weight τ_div = C ρ(φ) h |v_κ|
  (:func:`grad_div_coefficient`);
- the damped extrapolation of B (ex2): nodal weight w = (1 + z)/(1 + z + z²)
  (:func:`damped_extrapolation_weight`).

A new term is a function here plus one line where the problem switches it on
(:mod:`diffuse_fsi.problem.subproblems`).
"""

from __future__ import annotations

from typing import Any

import ufl

from diffuse_fsi.forms.cahn_hilliard import phase_strong_residual
from diffuse_fsi.forms.elastic_tensor import elastic_tensor_strong_residual, sqrt_conformation_strong_residual
from diffuse_fsi.forms.navier_stokes import momentum_strong_residual
from diffuse_fsi.materials import MaterialLaws

# --- weights ---------------------------------------------------------------


def lagged_speed(v: Any) -> Any:
    """|v_κ| = (v_κ·v_κ + 10⁻²⁴)^{1/2}: regularised at rest, where v_κ has no direction."""
    return ufl.sqrt(ufl.dot(v, v) + 1e-24)


def transient_tau(half_dt: Any, speed: Any, h: Any) -> Any:
    """The transient streamline weight ((2/(Δt/2))² + (2|v_κ|/h)²)^{−1/2} of the φ and
    B transports. It keeps the transient term 2/(Δt/2): a purely streamline weight
    h/(2|v|) puts an O(h) weight on the time derivative at rest (departures.md,
    "Tried and removed")."""
    return ((2.0 / half_dt) ** 2 + (2.0 * speed / h) ** 2) ** -0.5


def tau_phase(c: float, half_dt: Any, speed: Any, h: Any) -> Any:
    """τ_φ = c ((2/(Δt/2))² + (2|v_κ|/h)²)^{−1/2}, the weight of the SUPG term of (m3)."""
    return c * transient_tau(half_dt, speed, h)


def tau_elastic(c: float, half_dt: Any, speed: Any, h: Any) -> Any:
    """τ_B = c ((2/(Δt/2))² + (2|v_κ|/h)²)^{−1/2}, the weight of the SUPG term of (m5)."""
    return c * transient_tau(half_dt, speed, h)


def tau_momentum(c: float, half_dt: Any, speed: Any, h: Any, nu: Any) -> Any:
    """τ_M = c ((2/(Δt/2))² + (2|v_κ|/h)² + 9 (4ν/h²)²)^{−1/2}, ν = μ(φ)/ρ(φ): the
    standard weight of the SUPG term of (m1). Through its transient term it vanishes
    as Δt is cut."""
    return c * ((2.0 / half_dt) ** 2 + (2.0 * speed / h) ** 2 + 9.0 * (4.0 * nu / h**2) ** 2) ** -0.5


def grad_div_coefficient(c: float, rho: Any, h: Any, speed: Any) -> Any:
    """τ_div = C ρ(φ) h |v_κ|, the weight of the grad–div term of (m1)–(m2)."""
    return c * rho * h * speed


def damped_extrapolation_weight(G: Any, alpha_half_dt: Any) -> Any:
    """The nodal weight w = (1 + z)/(1 + z + z²), z = α(φ)(Δt/2)/G(φ), of the damped
    extrapolation B^{n+1} = B^{n+1/2} + w (B^{n+1/2} − Bⁿ) (ex2, ``B_extrapolation =
    "damped"``; see :class:`~diffuse_fsi.parameters.Stabilisation`): amplification
    1/((1 + z)(1 + z + z²)) of the relaxation α(B − I), second order and L-stable.
    Written as (G² + Gα' + tiny)/(G² + Gα' + α'² + tiny), α' = α Δt/2, so that w = 1
    where G = α = 0 (no relaxation to damp)."""
    g, a = G, alpha_half_dt
    tiny = 1e-30
    return (g * g + g * a + tiny) / (g * g + g * a + a * a + tiny)


# --- terms -------------------------------------------------------------------


def phase_supg(
    phi: Any,
    m: Any,
    kappa: Any,
    *,
    tau: Any,
    phi_t: Any,
    v: Any,
    phi_lagged: Any,
    materials: MaterialLaws,
    source: Any | None = None,
    dx: ufl.Measure = ufl.dx,
) -> ufl.Form:
    """SUPG of (m3): τ_φ (R, v_κ·∇κ) with the strong residual
    R = φ_t + v_κ·∇φ − ∇·(M(φ_κ)∇m) − f_φ
    (:func:`~diffuse_fsi.forms.cahn_hilliard.phase_strong_residual`).
    A constant κ does not see it, so the discrete mass balance of (m3) is unchanged.

    Args:
        phi, m: the unknowns of the Cahn–Hilliard problem.
        kappa: the test function of the m-space (the (m3) rows).
        tau: τ_φ (:func:`tau_phase`).
        phi_t, v, phi_lagged, materials: as in
            :func:`~diffuse_fsi.forms.cahn_hilliard.cahn_hilliard_residual`.
        source: the strong forcing f_φ (manufactured solutions; ``None``: none).
        dx: the measure of the term.
    """
    R = phase_strong_residual(phi, m, phi_t=phi_t, v=v, phi_lagged=phi_lagged, materials=materials)
    if source is not None:
        R -= source
    return tau * R * ufl.dot(v, ufl.grad(kappa)) * dx


def elastic_supg(
    B: Any,
    A: Any,
    *,
    tau: Any,
    B_t: Any,
    v: Any,
    phi: Any,
    materials: MaterialLaws,
    delta_stab: Any,
    source: Any | None = None,
    streamline: Any | None = None,
    b_lagged: Any | None = None,
    dx: ufl.Measure = ufl.dx,
) -> ufl.Form:
    """SUPG of (m5): τ_B (R, (w·∇)A) with the strong residual
    R = G [B_t + (v·∇)B − (∇v)B − B(∇v)ᵀ] + α (B − I) − δ_stab ΔB − f_B
    (:func:`~diffuse_fsi.forms.elastic_tensor.elastic_tensor_strong_residual`) and the
    streamline direction w (default the lagged velocity v). In the structure (α = 0)
    the transport of B is pure advection, where Galerkin P1 oscillates.

    With ``b_lagged`` (the square-root conformation, B = b·b) the unknown ``B`` is b,
    ``B_t`` its time derivative, and R is the strong residual of the b equation
    (:func:`~diffuse_fsi.forms.elastic_tensor.sqrt_conformation_strong_residual`)
    minus f_b.

    Args:
        B, A: the unknown and the (symmetric) test function.
        tau: τ_B (:func:`tau_elastic`).
        B_t, v, phi, materials, delta_stab: as in
            :func:`~diffuse_fsi.forms.elastic_tensor.elastic_tensor_residual`.
        source: the strong forcing f_B (manufactured solutions; ``None``: none).
        streamline: w (default ``v``).
        b_lagged: the previous iterate b_κ of the square-root form (``None``: the B form).
        dx: the measure of the term.
    """
    w = v if streamline is None else streamline
    terms = dict(v=v, phi=phi, materials=materials, delta_stab=delta_stab)
    if b_lagged is None:
        R = elastic_tensor_strong_residual(B, B_t=B_t, **terms)
    else:
        R = sqrt_conformation_strong_residual(B, b_t=B_t, b_lagged=b_lagged, **terms)
    if source is not None:
        R -= source
    return tau * ufl.inner(R, ufl.dot(ufl.grad(A), w)) * dx


def momentum_supg(
    v: Any,
    p: Any,
    z: Any,
    *,
    tau: Any,
    rho_v_t: Any,
    v_conv: Any,
    phi: Any,
    m: Any,
    B: Any,
    materials: MaterialLaws,
    gamma: Any,
    eps: Any,
    body_force: Any,
    elastic_stress: str = "B",
    source: Any | None = None,
    dx: ufl.Measure = ufl.dx,
) -> ufl.Form:
    """SUPG of (m1), without PSPG (it spoils the weak divergence constraint of
    Taylor–Hood): τ_M (R_M, (v_κ·∇)z) with the strong momentum residual R_M − f_v
    (:func:`~diffuse_fsi.forms.navier_stokes.momentum_strong_residual`).

    Args:
        v, p: the unknowns of the Navier–Stokes problem.
        z: the velocity test function.
        tau: τ_M (:func:`tau_momentum`).
        rho_v_t, v_conv, phi, m, B, materials, gamma, eps, body_force: as in
            :func:`~diffuse_fsi.forms.navier_stokes.navier_stokes_residual`.
        source: the strong momentum forcing f_v (manufactured solutions; ``None``: none).
        dx: the measure of the term.
    """
    R = momentum_strong_residual(
        v, p, rho_v_t=rho_v_t, v_conv=v_conv, phi=phi, m=m, B=B, materials=materials,
        gamma=gamma, eps=eps, body_force=body_force, elastic_stress=elastic_stress,
    )  # fmt: skip
    if source is not None:
        R -= source
    return tau * ufl.inner(R, ufl.dot(ufl.grad(z), v_conv)) * dx


def grad_div(v: Any, z: Any, *, coefficient: Any, dx: ufl.Measure = ufl.dx) -> ufl.Form:
    """grad–div of (m1)–(m2): τ_div (∇·v, ∇·z), which penalises the divergence defect
    of the Taylor–Hood velocity (the source of the ∫φ drift and of the energy-law
    defect); τ_div from :func:`grad_div_coefficient`."""
    return coefficient * ufl.div(v) * ufl.div(z) * dx


def quadrature_degrees(
    quadrature_degree: int, *, degree_v: int, degree_phi: int, degree_B: int
) -> dict[str, int]:
    """The quadrature degree of the stabilisation terms of each sub-problem:
    ``quadrature_degree`` if set, otherwise 2 k_v (Navier–Stokes), k_φ + k_v
    (Cahn–Hilliard), k_B + k_v (B). Their coefficients (τ, μ(φ), ...) are not
    polynomials, and UFL's degree estimate makes assembly about ten times dearer."""
    return {
        "cahn_hilliard": quadrature_degree or degree_phi + degree_v,
        "elastic_tensor": quadrature_degree or degree_B + degree_v,
        "navier_stokes": quadrature_degree or 2 * degree_v,
    }
