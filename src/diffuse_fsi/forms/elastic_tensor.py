"""Transport of the left Cauchy–Green tensor B: paper eq. (m5), weak form
(diffuse-weak-form), Algorithm 1 "Transport of the left Cauchy–Green
deformation tensor".

Find B (symmetric d×d, P1 per component) such that for all symmetric A::

    ( G(φ) [ B_t + (v_κ·∇)B − (∇v_κ)B − B(∇v_κ)ᵀ ], A )
        + ( α(φ) (B − I), A ) + δ_stab ( ∇B, ∇A )            = ⟨f_B, A⟩

with φ = φ_{κ+1} (the fresh Cahn–Hilliard iterate), B_t given by the caller
(in the half step (B − Bⁿ)/(Δt/2)), and (∇v)_ij = ∂v_i/∂x_j.

Streamline stabilisation (optional; docs/theory/stabilisation.md): the strong residual
R(B) = G [B_t + (v·∇)B − (∇v)B − B(∇v)ᵀ] + α (B − I) − δ_stab ΔB − f_B is also
tested with τ_B (w·∇)A, w the lagged velocity. It vanishes on the exact solution
(pass f_B as ``source`` for manufactured solutions), so the method stays consistent.

Lumping (optional): G(φ) varies over orders of magnitude between neighbouring
nodes of the interface tail (G_S = 5e5 against G_F = 0). With exact (consistent)
quadrature a node where G ≈ 0 still sees G (B_t + …) of its neighbours through the
element integrals, which dominate its α (B − I) by G/(α Δt/2) ~ 1e4: B leaves I in
the fluid, oscillates and loses positive definiteness. The vertex rule (the
trapezoidal rule, second order for P1) makes those terms nodal.

The paper writes "+ δ_stab ΔB" on the left, which taken literally is
anti-diffusion; the intended, diffusive, term is + δ_stab (∇B, ∇A)
(docs/theory/departures.md, "Sign of the B stabilisation"). B has natural
(homogeneous Neumann) boundary conditions.
"""

from __future__ import annotations

from typing import Any

import ufl

from diffuse_fsi.materials import MaterialLaws


def elastic_tensor_residual(
    B: Any,
    A: Any,
    *,
    B_t: Any,
    v: Any,
    phi: Any,
    materials: MaterialLaws,
    delta_stab: Any,
    dx: ufl.Measure = ufl.dx,
    supg_tau: Any | None = None,
    supg_velocity: Any | None = None,
    source: Any | None = None,
    dx_stab: ufl.Measure | None = None,
) -> ufl.Form:
    """Residual of (m5) with diffusive stabilisation, linear in B.

    Args:
        B: the unknown (trial function) or the exact field.
        A: the (symmetric) test function.
        B_t: the time derivative of B, e.g. ``(B - B_n) / (dt/2)``.
        v: the velocity v_κ.
        phi: the phase field φ_{κ+1} at which G and α are evaluated.
        materials: the material laws.
        delta_stab: the stabilisation coefficient δ_stab ≥ 0.
        dx: the cell measure.
        supg_tau: τ_B of the streamline term (``None``: no stabilisation).
        supg_velocity: the streamline direction w (default ``v``).
        source: the strong right-hand side f_B in the streamline term.
        dx_stab: the measure of the streamline term (default ``dx``).
    """
    I = ufl.Identity(len(v))  # noqa: E741
    G = materials.G(phi)
    F = G * ufl.inner(B_t, A) * dx
    F += G * ufl.inner(upper_convected_transport(B, v), A) * dx
    F += materials.alpha(phi) * ufl.inner(B - I, A) * dx
    F += delta_stab * ufl.inner(ufl.grad(B), ufl.grad(A)) * dx
    if supg_tau is not None:
        w = v if supg_velocity is None else supg_velocity
        R = elastic_tensor_strong_residual(B, B_t=B_t, v=v, phi=phi, materials=materials, delta_stab=delta_stab)
        if source is not None:
            R -= source
        F += supg_tau * ufl.inner(R, ufl.dot(ufl.grad(A), w)) * (dx if dx_stab is None else dx_stab)
    return F


def upper_convected_derivative(B: Any, B_t: Any, v: Any) -> Any:
    """B_t + (v·∇)B − (∇v)B − B(∇v)ᵀ."""
    return B_t + upper_convected_transport(B, v)


def upper_convected_transport(B: Any, v: Any) -> Any:
    """(v·∇)B − (∇v)B − B(∇v)ᵀ: the upper-convected derivative without B_t."""
    grad_v = ufl.grad(v)
    return ufl.dot(ufl.grad(B), v) - grad_v * B - B * grad_v.T


def elastic_tensor_strong_residual(
    B: Any, *, B_t: Any, v: Any, phi: Any, materials: MaterialLaws, delta_stab: Any
) -> Any:
    """The strong form of (m5) matching the weak form term by term::

        G(φ) [B_t + (v·∇)B − (∇v)B − B(∇v)ᵀ] + α(φ) (B − I) − δ_stab ΔB

    (cell-wise; ΔB of a P1 field vanishes there). On the exact fields it is the
    strong forcing f_B of manufactured solutions.
    """
    I = ufl.Identity(len(v))  # noqa: E741
    R = materials.G(phi) * upper_convected_derivative(B, B_t, v) + materials.alpha(phi) * (B - I)
    return R - delta_stab * ufl.div(ufl.grad(B))
