"""Material laws of the diffuse-interface model (paper §2.2; docs/theory/model.md,
"Material laws").

All laws are linear interpolations in the phase field φ (φ = 1 fluid, φ = −1
structure)::

    ρ(φ) = ρ_F (1+φ)/2 + ρ_S (1−φ)/2      μ(φ) = μ_F (1+φ)/2 + μ_S (1−φ)/2
    G(φ) = G_F (1+φ)/2 + G_S (1−φ)/2      α(φ) = α_F (1+φ)/2

Cahn–Hilliard has no maximum principle, so the discrete φ leaves [−1, 1]
slightly. With the falling-ball viscosity ratio μ_S/μ_F = 4e5 an overshoot of
φ gives a *negative* viscosity. The coefficients are therefore evaluated at φ
clipped to [−1, 1] (switchable), so that no material coefficient changes sign
(docs/theory/departures.md, "Clipping of φ in the coefficients").

``fraction = "smoothstep"`` (an option, not the paper) replaces the fluid
fraction (1+φ)/2 in μ, G and α by h(φ) = (2 + 3φ − φ³)/4, which has h' = 0 at
φ = ±1. Same values at ±1 and 0, same sharp-interface limit; but a small
deviation δ of φ from 1 in the fluid-side tail of the profile changes the
structure fraction by 3δ²/4 instead of δ/2. With μ_S/μ_F = 4e5 the linear law
makes μ > 2μ_F up to ≈ 9ε into the fluid (the viscous halo: on the tanh profile
μ − μ_F ≈ μ_S exp(−√2 d/ε) at a distance d from φ = 0), and a tail wiggle of
φ of 1e-3 changes μ there by a factor of 400; the smoothstep halo ends at ≈ 5ε
(docs/theory/departures.md, "Example 2: departures for the stiff ball").
ρ stays linear in φ (the (M∇m·∇)v term of (m1) relies on it).

``relaxation = "switch"`` (an option, not the paper) replaces the fluid fraction in
α by the C¹ switch s(φ) = t²(3 − 2t), t = clamp(φ + ½, 0, 1): α = 0 wherever
φ ≤ −½ and α = α_F wherever φ ≥ ½. The relaxation time λ(φ) = G(φ)/α(φ) is then
infinite in the structure half of the profile (a purely elastic solid, as at
φ = −1 in the paper) and at most G(½)/α_F in the fluid half, which a large α_F
makes a small fraction of a step (with G_F = 0, α_F sets no physics of the pure
fluid, where B = I whatever its value). The paper's linear α gives
λ = (G_S/α_F)(1−φ)/(1+φ) instead, smooth through the interface: a Maxwell rim
of the solid and an Oldroyd-B skin of the fluid at any finite ε. Same values at
φ = ±1, so the sharp-interface limit is the paper's (docs/theory/model.md,
"Material laws"). The switch spans φ ∈ [−½, ½], about 1.6ε of the tanh profile,
so the mesh resolves it where h ≤ ε; G is not switched (a jump of G within a cell
drives B off I in the fluid, docs/theory/departures.md, "Tried and removed").

The functions here take and return UFL expressions; the parameters are UFL
constants (``dolfinx.fem.Constant``) so that the compiled kernels do not depend
on their values and are reused across cases and refinement levels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import ufl


def clip(phi: Any) -> Any:
    """φ clipped to [−1, 1] (a UFL expression)."""
    return ufl.max_value(ufl.min_value(phi, 1.0), -1.0)


def fluid_fraction(phi: Any) -> Any:
    """(1+φ)/2: 1 in the fluid, 0 in the structure."""
    return 0.5 * (1.0 + phi)


def solid_fraction(phi: Any) -> Any:
    """(1−φ)/2: 0 in the fluid, 1 in the structure."""
    return 0.5 * (1.0 - phi)


def double_well_derivative(phi: Any) -> Any:
    """W'(φ) = φ³ − φ for W(φ) = (φ² − 1)²/4."""
    return phi**3 - phi


def double_well(phi: Any) -> Any:
    """W(φ) = (φ² − 1)²/4."""
    return 0.25 * (phi**2 - 1.0) ** 2


def relaxation_switch(phi: Any) -> Any:
    """s(φ) = t²(3 − 2t) with t = clamp(φ + ½, 0, 1): 0 for φ ≤ −½, 1 for φ ≥ ½, C¹."""
    t = ufl.max_value(ufl.min_value(phi + 0.5, 1.0), 0.0)
    return t * t * (3.0 - 2.0 * t)


def double_well_derivative_linearised(phi: Any, phi_lagged: Any) -> Any:
    """The paper's linearisation W'_lin(φ_κ, φ_{κ+1}) = φ_{κ+1} φ_κ² − φ_{κ+1}
    (§5, "In this section, we use the double-well potential ..."); it is linear in
    ``phi`` (the unknown φ_{κ+1}) and equals W'(φ) when ``phi_lagged == phi``."""
    return phi * phi_lagged**2 - phi


@dataclass(frozen=True)
class MaterialLaws:
    """ρ, μ, G, α as functions of φ, and the mobility M(φ).

    Attributes are UFL constants (or floats). ``clip_phi`` selects the clipping of
    φ to [−1, 1] in the coefficients (module docstring). ``mobility_kind`` is
    ``"constant"`` (M = M₀) or ``"degenerate"`` (M = M₀ (1 − φ²), evaluated at
    clipped φ so that M ≥ 0). ``relaxation`` is ``"fraction"`` (α follows the fluid
    fraction) or ``"switch"`` (module docstring).
    """

    rho_F: Any
    rho_S: Any
    mu_F: Any
    mu_S: Any
    G_F: Any
    G_S: Any
    alpha_F: Any
    mobility: Any
    mobility_kind: str = "constant"
    clip_phi: bool = True
    fraction: str = "linear"
    relaxation: str = "fraction"

    def _phi(self, phi: Any) -> Any:
        return clip(phi) if self.clip_phi else phi

    def _fluid(self, phi: Any) -> Any:
        """The fluid fraction used by μ, G, α: (1+φ)/2 or the smoothstep h(φ)."""
        p = self._phi(phi)
        if self.fraction == "smoothstep":
            return 0.25 * (2.0 + 3.0 * p - p**3)
        return fluid_fraction(p)

    def _interp(self, phi: Any, fluid: Any, solid: Any) -> Any:
        f = self._fluid(phi)
        return fluid * f + solid * (1.0 - f)

    def rho(self, phi: Any) -> Any:
        """Density ρ(φ) [g/cm³ in CGS], always linear in φ."""
        p = self._phi(phi)
        return self.rho_F * fluid_fraction(p) + self.rho_S * solid_fraction(p)

    def mu(self, phi: Any) -> Any:
        """Dynamic viscosity μ(φ) [poise], interpolated by the fluid fraction."""
        return self._interp(phi, self.mu_F, self.mu_S)

    def G(self, phi: Any) -> Any:
        """Shear modulus G(φ) [dyne/cm²], interpolated by the fluid fraction."""
        return self._interp(phi, self.G_F, self.G_S)

    def dG_dphi(self) -> Any:
        """G'(φ) = (G_F − G_S)/2 (constant: G is linear in φ)."""
        return 0.5 * (self.G_F - self.G_S)

    def alpha(self, phi: Any) -> Any:
        """Relaxation coefficient [dyne/(cm² s)]: α_F times the fluid fraction (the paper:
        α_F (1+φ)/2), or α_F s(φ) with ``relaxation = "switch"``."""
        if self.relaxation == "switch":
            return self.alpha_F * relaxation_switch(phi)
        return self.alpha_F * self._fluid(phi)

    def M(self, phi: Any) -> Any:
        """Mobility M(φ)."""
        if self.mobility_kind == "constant":
            return self.mobility
        if self.mobility_kind == "degenerate":
            p = clip(phi)
            return self.mobility * (1.0 - p * p)
        raise ValueError(f"unknown mobility kind {self.mobility_kind!r}")

    @property
    def drho(self) -> Any:
        """(ρ_F − ρ_S)/2, the coefficient of the (M∇m·∇)v term of (m1)."""
        return 0.5 * (self.rho_F - self.rho_S)
