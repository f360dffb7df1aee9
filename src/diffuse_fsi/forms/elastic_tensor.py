"""Transport of the left Cauchy–Green tensor B: paper eq. (m5), weak form
(diffuse-weak-form), Algorithm 1 "Transport of the left Cauchy–Green
deformation tensor".

Find B (symmetric d×d, P1 per component) such that for all symmetric A::

    ( G(φ) [ B_t + (v_κ·∇)B − (∇v_κ)B − B(∇v_κ)ᵀ ], A )
        + ( α(φ) (B − I), A ) + δ_stab ( ∇B, ∇A )            = ⟨f_B, A⟩

with φ = φ_{κ+1} (the fresh Cahn–Hilliard iterate), B_t given by the caller
(in the half step (B − Bⁿ)/(Δt/2)), and (∇v)_ij = ∂v_i/∂x_j.

The strong form of (m5), :func:`elastic_tensor_strong_residual`, is what the
streamline stabilisation tests (:func:`diffuse_fsi.forms.stabilisation.elastic_supg`).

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
) -> ufl.Form:
    """The Galerkin residual of (m5) with the paper's diffusive term, linear in B.

    Args:
        B: the unknown (trial function) or the exact field.
        A: the (symmetric) test function.
        B_t: the time derivative of B, e.g. ``(B - B_n) / (dt/2)``.
        v: the velocity v_κ.
        phi: the phase field φ_{κ+1} at which G and α are evaluated.
        materials: the material laws.
        delta_stab: the stabilisation coefficient δ_stab ≥ 0.
        dx: the cell measure.
    """
    I = ufl.Identity(len(v))  # noqa: E741
    G = materials.G(phi)
    F = G * ufl.inner(B_t, A) * dx
    F += G * ufl.inner(upper_convected_transport(B, v), A) * dx
    F += materials.alpha(phi) * ufl.inner(B - I, A) * dx
    F += delta_stab * ufl.inner(ufl.grad(B), ufl.grad(A)) * dx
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
