"""Navier–Stokes sub-problem: paper eqs. (m1)–(m2), weak form
(diffuse-weak-form), Algorithm 1 "Navier–Stokes problem".

Find (v, p) in P2ᵈ × P1 (Taylor–Hood, p ∈ L²₀ where v is prescribed on all of
∂Ω) such that for all (z, q)::

    ( (ρv)_t, z ) + ( (v_κ·∇)(ρ(φ) v), z ) + ((ρ_F−ρ_S)/2) ( M(φ) (∇m·∇) v, z )
      + ( 2 μ(φ) D(v), D(z) ) − ( p, ∇·z ) − ( q, ∇·v )
      + ( G(φ) B, ∇z ) − γ ε ( ∇φ ⊗ ∇φ, ∇z ) − ( ρ(φ) f, z )            = ⟨f_v, z⟩

with φ = φ_{κ+1}, m = m_{κ+1}, B = B_{κ+1} (Picard: the convecting velocity
v_κ is lagged), (ρv)_t given by the caller (in the half step
(ρ(φ_{κ+1}) v − ρ(φⁿ) vⁿ)/(Δt/2)), D(v) = ½(∇v + ∇vᵀ). The elastic stress
∇·(G B) and the capillary stress −γε∇·(∇φ⊗∇φ) are integrated by parts; their
boundary terms vanish where z = 0. The continuity equation is tested with −q so
that the saddle-point matrix is symmetric in its pressure blocks.

With ``elastic_stress = "B-I"`` the stress is G(φ)(B − I) instead of the paper's
G(φ)B. The two differ by ∇·(G(φ)I) = ∇G(φ), a gradient, which the pressure absorbs
(p − G(φ) is the pressure of that form): in the continuum the velocity is the same.
Discretely ∇G(φ) — of size G_S/ε across the interface — is not in the gradient space
of the P1 pressure, and what the pressure cannot balance drives spurious currents
at the interface even where B = I (docs/theory/departures.md, "The elastic stress
G(φ)(B − I)").

The strong momentum residual, :func:`momentum_strong_residual`, is what the
streamline stabilisation tests (:func:`diffuse_fsi.forms.stabilisation.momentum_supg`;
grad–div: :func:`diffuse_fsi.forms.stabilisation.grad_div`).
"""

from __future__ import annotations

from typing import Any

import ufl

from diffuse_fsi.materials import MaterialLaws


def symgrad(v: Any) -> Any:
    """D(v) = ½ (∇v + ∇vᵀ)."""
    return ufl.sym(ufl.grad(v))


def elastic_stress_tensor(B: Any, elastic_stress: str) -> Any:
    """The tensor that G(φ) multiplies in the elastic stress of (m1): B (``"B"``, the
    paper) or B − I (``"B-I"``)."""
    if elastic_stress == "B-I":
        return B - ufl.Identity(ufl.shape(B)[0])
    if elastic_stress != "B":
        raise ValueError(f"elastic_stress must be 'B' or 'B-I', got {elastic_stress!r}")
    return B


def navier_stokes_residual(
    v: Any,
    p: Any,
    z: Any,
    q: Any,
    *,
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
    dx: ufl.Measure = ufl.dx,
) -> ufl.Form:
    """The Galerkin residual of (m1)–(m2), linear in (v, p).

    Args:
        v, p: the unknowns (trial functions) or the exact fields.
        z, q: test functions (velocity, pressure).
        rho_v_t: the time derivative of ρv.
        v_conv: the convecting velocity v_κ.
        phi, m, B: φ_{κ+1}, m_{κ+1}, B_{κ+1}.
        materials: the material laws.
        gamma, eps: γ and ε of the capillary stress.
        body_force: f (acceleration; the force density is ρ(φ) f).
        elastic_stress: "B", the paper's stress G(φ)B, or "B-I", G(φ)(B − I)
            (:func:`elastic_stress_tensor`).
        dx: the cell measure.
    """
    rho = materials.rho(phi)
    F = ufl.inner(rho_v_t, z) * dx
    # (v_κ·∇)(ρ v): the gradient of ρv contracted with the convecting velocity
    F += ufl.inner(ufl.dot(ufl.grad(rho * v), v_conv), z) * dx
    # ((ρ_F − ρ_S)/2) (M ∇m · ∇) v: the relative mass flux of the two phases
    F += materials.drho * ufl.inner(ufl.dot(ufl.grad(v), materials.M(phi) * ufl.grad(m)), z) * dx
    # −∇·(2μ D(v)) + ∇p, and ∇·v = 0
    F += 2.0 * materials.mu(phi) * ufl.inner(symgrad(v), symgrad(z)) * dx
    F -= p * ufl.div(z) * dx
    F -= q * ufl.div(v) * dx
    # −∇·(G B): elastic stress (or −∇·(G (B − I)))
    F += materials.G(phi) * ufl.inner(elastic_stress_tensor(B, elastic_stress), ufl.grad(z)) * dx
    # + γ ε ∇·(∇φ ⊗ ∇φ) on the left: capillary stress
    F -= gamma * eps * ufl.inner(ufl.outer(ufl.grad(phi), ufl.grad(phi)), ufl.grad(z)) * dx
    # − ρ(φ) f: body force
    F -= ufl.inner(rho * body_force, z) * dx
    return F


def momentum_strong_residual(
    v: Any,
    p: Any,
    *,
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
) -> Any:
    """The strong form of (m1) matching the weak form term by term::

        (ρv)_t + (v_κ·∇)(ρv) + ((ρ_F−ρ_S)/2)(M∇m·∇)v − ∇·(2μD(v)) + ∇p
          − ∇·(G B) + γε ∇·(∇φ⊗∇φ) − ρ f

    (cell-wise; second derivatives of P1 fields vanish there).
    """
    rho = materials.rho(phi)
    R = rho_v_t + ufl.dot(ufl.grad(rho * v), v_conv)
    R += materials.drho * ufl.dot(ufl.grad(v), materials.M(phi) * ufl.grad(m))
    R -= ufl.div(2.0 * materials.mu(phi) * symgrad(v))
    if ufl.domain.extract_domains(p):  # (a constant, e.g. a simplified zero, has no gradient)
        R += ufl.grad(p)
    R -= ufl.div(materials.G(phi) * elastic_stress_tensor(B, elastic_stress))
    R += gamma * eps * ufl.div(ufl.outer(ufl.grad(phi), ufl.grad(phi)))
    R -= rho * body_force
    return R
