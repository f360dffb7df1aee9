"""Cahn–Hilliard sub-problem: paper eqs. (m3)–(m4), weak form (ch-weak-form),
Algorithm 1 "Cahn–Hilliard problem".

Find (φ, m) in P_k × P_k such that for all (ψ, κ)::

    (m3, tested with κ in the m-space)
      ( D_t φ, κ ) + ( M(φ_κ) ∇m, ∇κ )                                   = ⟨f_φ, κ⟩
    (m4, tested with ψ in the φ-space)
      (γ/ε) ( W'_lin(φ_κ, φ), ψ ) + γ ε ( ∇φ, ∇ψ ) − ( m, ψ )
        [ + ½ ( G'(φ) tr B_κ, ψ ) ]                                       = ⟨f_m, ψ⟩

with D_t φ = φ_t + v_κ·∇φ, the time derivative φ_t given by the caller (in the
half step (φ − φⁿ)/(Δt/2)), W'_lin(φ_κ, φ) = φ φ_κ² − φ, and the bracket the
optional trace term (off by default, as in the paper's numerics;
docs/theory/departures.md, "The ½ G′(φ) tr B term of (m4)").

The strong form of (m3), :func:`phase_strong_residual`, is what the streamline
stabilisation tests (:func:`diffuse_fsi.forms.stabilisation.phase_supg`). At the
falling-ball Péclet number (|v| h / (M γ/ε) ≈ 100) Galerkin advection of the tanh
profile leaves over- and undershoots of φ ahead of and behind the body.

Because (m3) is tested in the m-space and (m4) in the φ-space, a Dirichlet
condition on φ (no-wetting, φ = 1) replaces rows of (m4) and leaves the mass
balance of (m3) intact (docs/theory/departures.md, "Test spaces of (m3) and (m4)").
"""

from __future__ import annotations

from typing import Any

import ufl

from diffuse_fsi.materials import MaterialLaws, double_well_derivative_linearised


def cahn_hilliard_residual(
    phi: Any,
    m: Any,
    psi: Any,
    kappa: Any,
    *,
    phi_t: Any,
    v: Any,
    phi_lagged: Any,
    materials: MaterialLaws,
    gamma: Any,
    eps: Any,
    B_lagged: Any | None = None,
    dx: ufl.Measure = ufl.dx,
) -> ufl.Form:
    """The Galerkin residual of (m3)–(m4), linear in (φ, m).

    Args:
        phi, m: the unknowns (trial functions) or, for manufactured forcing, the
            exact fields.
        psi, kappa: test functions of the φ-space and of the m-space.
        phi_t: the time derivative of φ, e.g. ``(phi - phi_n) / (dt/2)``.
        v: the convecting velocity v_κ.
        phi_lagged: φ_κ, used in W'_lin and in the mobility.
        materials: the material laws (for M(φ) and G'(φ)).
        gamma, eps: γ (scaled surface tension) and ε (interface width).
        B_lagged: B_κ for the optional ½ G'(φ) tr B term; ``None`` omits it.
        dx: the cell measure (a quadrature degree may be attached).
    """
    # (m3): D_t φ = ∇·(M ∇m), tested with κ; the flux term is integrated by
    # parts with M ∇m·n = 0 on ∂Ω (m8).
    F = (phi_t + ufl.dot(v, ufl.grad(phi))) * kappa * dx
    F += materials.M(phi_lagged) * ufl.dot(ufl.grad(m), ufl.grad(kappa)) * dx
    # (m4): m = γ (W'(φ)/ε − ε Δφ) [+ ½ G'(φ) tr B], tested with ψ; the Laplacian
    # integrated by parts with ∇φ·n = 0 (m7) or with ψ = 0 where φ is prescribed.
    F += (gamma / eps) * double_well_derivative_linearised(phi, phi_lagged) * psi * dx
    F += gamma * eps * ufl.dot(ufl.grad(phi), ufl.grad(psi)) * dx
    F -= m * psi * dx
    if B_lagged is not None:
        F += 0.5 * materials.dG_dphi() * ufl.tr(B_lagged) * psi * dx
    return F


def phase_strong_residual(phi: Any, m: Any, *, phi_t: Any, v: Any, phi_lagged: Any, materials: MaterialLaws) -> Any:
    """The strong form of (m3), cell-wise: φ_t + v·∇φ − ∇·(M(φ_κ) ∇m). On the
    exact fields it is the manufactured forcing f_φ."""
    return phi_t + ufl.dot(v, ufl.grad(phi)) - ufl.div(materials.M(phi_lagged) * ufl.grad(m))
