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

**The square-root conformation** (``physics.conformation = "sqrt"``; Balci,
Thomases, Renardy & Doering, J. Non-Newtonian Fluid Mech. 166 (2011) 546–553):
the unknown is the symmetric b with B = b·b (:func:`conformation_tensor`), so B is
positive semidefinite by construction. With L = ∇v, (m5) is equivalent to::

    G(φ) [ b_t + (v·∇)b − L b − b a(b, L) ] + (α(φ)/2) (b − b⁻¹) − δ_stab Δb = f_b

where the antisymmetric a(b, L) (:func:`conformation_spin`) solves
a b + b a = b Lᵀ − L b, which makes L b + b a symmetric; then
(b b)_t = b_t b + b b_t = L B + B Lᵀ − (α/G)(B − I) (for the transport terms alike).
Its Galerkin form, :func:`sqrt_conformation_residual`, is linear in b with the
previous iterate b_κ lagged: a = a(b_κ, ∇v_κ), and b − b⁻¹ linearised by Newton
around b_κ (:func:`sqrt_relaxation`), both exact at the fixed point b = b_κ.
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


# --- the square-root conformation b, B = b·b -----------------------------------------


def conformation_tensor(c: Any, conformation: str) -> Any:
    """B from the stored variable ``c`` of (m5): ``c`` itself (``conformation = "B"``)
    or c·c (``"sqrt"``: c is the symmetric square root b of B)."""
    if conformation == "sqrt":
        return ufl.dot(c, c)
    if conformation != "B":
        raise ValueError(f"conformation must be 'B' or 'sqrt', got {conformation!r}")
    return c


def conformation_spin(b: Any, grad_v: Any) -> Any:
    """The antisymmetric a(b, L), L = ``grad_v``, with a b + b a = M := b Lᵀ − L b
    (M is antisymmetric for symmetric b), so that L b + b a is symmetric.

    2D: a = w J, J = [[0, 1], [−1, 0]], w = M₁₂ / tr b (b J + J b = (tr b) J for
    symmetric 2×2 b). 3D: a x = ω × x with ω = ((tr b) I − b)⁻¹ axial(M), from
    b[ω]× + [ω]× b = [((tr b) I − b) ω]×; (tr b) I − b is positive definite when b
    is.
    """
    M = ufl.dot(b, grad_v.T) - ufl.dot(grad_v, b)
    d = ufl.shape(b)[0]
    if d == 2:
        w = M[0, 1] / ufl.tr(b)
        return ufl.as_matrix([[0 * w, w], [-w, 0 * w]])
    if d == 3:
        mu = ufl.as_vector([M[2, 1], M[0, 2], M[1, 0]])  # [μ]× = M
        om = ufl.dot(ufl.inv(ufl.tr(b) * ufl.Identity(3) - b), mu)
        zero = 0 * om[0]
        return ufl.as_matrix([[zero, -om[2], om[1]], [om[2], zero, -om[0]], [-om[1], om[0], zero]])
    raise ValueError(f"conformation_spin: dimension {d} is not 2 or 3")


def sqrt_relaxation(b: Any, b_lagged: Any | None = None) -> Any:
    """b − b⁻¹, the relaxation of the square root (times α(φ)/2); with ``b_lagged``
    = b_κ its Newton linearisation around b_κ, linear in b:
    b + b_κ⁻¹ b b_κ⁻¹ − 2 b_κ⁻¹ (= b − b⁻¹ at b = b_κ; = 2(b − I) at b_κ = I)."""
    if b_lagged is None:
        return b - ufl.inv(b)
    b_inv = ufl.inv(b_lagged)
    return b + ufl.dot(ufl.dot(b_inv, b), b_inv) - 2.0 * b_inv


def sqrt_conformation_transport(b: Any, v: Any, b_lagged: Any) -> Any:
    """(v·∇)b − L b − b a(b_κ, L), L = ∇v: the transport of the square root without
    b_t, with the spin a of :func:`conformation_spin` at the lagged b_κ."""
    grad_v = ufl.grad(v)
    return ufl.dot(ufl.grad(b), v) - ufl.dot(grad_v, b) - ufl.dot(b, conformation_spin(b_lagged, grad_v))


def sqrt_conformation_residual(
    b: Any,
    A: Any,
    *,
    b_t: Any,
    v: Any,
    b_lagged: Any,
    phi: Any,
    materials: MaterialLaws,
    delta_stab: Any,
    dx: ufl.Measure = ufl.dx,
) -> ufl.Form:
    """The Galerkin residual of (m5) for the square root b of B (B = b·b), linear in b::

        ( G(φ) [ b_t + (v_κ·∇)b − (∇v_κ) b − b a(b_κ, ∇v_κ) ], A )
            + ( (α(φ)/2) (b + b_κ⁻¹ b b_κ⁻¹ − 2 b_κ⁻¹), A )
            + δ_stab ( ∇b, ∇A )                                      = ⟨f_b, A⟩

    At the fixed point b = b_κ it is (m5) written for b (module docstring); the
    symmetric test function A sees the symmetric part of each term.

    Args:
        b: the unknown (trial function) or the exact field.
        A: the (symmetric) test function.
        b_t: the time derivative of b, e.g. ``(b - b_n) / (dt/2)``.
        v: the velocity v_κ.
        b_lagged: the previous iterate b_κ (the exact b for the forcing).
        phi: the phase field φ_{κ+1} at which G and α are evaluated.
        materials: the material laws.
        delta_stab: the stabilisation coefficient δ_stab ≥ 0.
        dx: the cell measure.
    """
    G = materials.G(phi)
    F = G * ufl.inner(b_t, A) * dx
    F += G * ufl.inner(sqrt_conformation_transport(b, v, b_lagged), A) * dx
    F += 0.5 * materials.alpha(phi) * ufl.inner(sqrt_relaxation(b, b_lagged), A) * dx
    F += delta_stab * ufl.inner(ufl.grad(b), ufl.grad(A)) * dx
    return F


def sqrt_conformation_strong_residual(
    b: Any, *, b_t: Any, v: Any, b_lagged: Any, phi: Any, materials: MaterialLaws, delta_stab: Any
) -> Any:
    """The strong form of the square-root (m5) matching :func:`sqrt_conformation_residual`
    term by term::

        G(φ) [b_t + (v·∇)b − (∇v) b − b a(b_κ, ∇v)]
            + (α(φ)/2)(b + b_κ⁻¹ b b_κ⁻¹ − 2 b_κ⁻¹) − δ_stab Δb

    (cell-wise); on the exact fields (b_κ = b) it is the strong forcing f_b."""
    R = materials.G(phi) * (b_t + sqrt_conformation_transport(b, v, b_lagged))
    R += 0.5 * materials.alpha(phi) * sqrt_relaxation(b, b_lagged)
    return R - delta_stab * ufl.div(ufl.grad(b))


def principal_sqrt_2d(B: Any) -> Any:
    """The symmetric positive square root of a symmetric positive-definite 2×2 B, in
    closed form: (B + s I)/√(tr B + 2s), s = √det B (UFL; differentiable, e.g. in t)."""
    if ufl.shape(B) != (2, 2):
        raise ValueError(f"principal_sqrt_2d: a 2×2 tensor expected, got shape {ufl.shape(B)}")
    s = ufl.sqrt(ufl.det(B))
    return (B + s * ufl.Identity(2)) / ufl.sqrt(ufl.tr(B) + 2.0 * s)
