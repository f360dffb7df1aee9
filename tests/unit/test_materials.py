"""Material laws (docs/theory/model.md, "Material laws"): the paper's linear phase
fraction and the smoothstep option; values, clipping of φ to [−1, 1] in the
coefficients and the fluid-side tail."""

from __future__ import annotations

from mpi4py import MPI  # noqa: I001  (must precede dolfinx)

import dolfinx.fem as fem
import pytest
import ufl
from dolfinx import mesh as dmesh

from diffuse_fsi.materials import MaterialLaws
from diffuse_fsi.parameters import ParameterError, Physics

MSH = dmesh.create_unit_square(MPI.COMM_SELF, 1, 1)
BALL = dict(rho_F=1.0, rho_S=10.0, mu_F=5e-4, mu_S=200.0, G_F=0.0, G_S=5e5, alpha_F=5e4, mobility=1e-2)


def value(expr) -> float:
    """An expression of constants, evaluated (the unit square has area 1)."""
    return fem.assemble_scalar(fem.form(expr * ufl.dx(domain=MSH)))


def laws(fraction: str) -> MaterialLaws:
    return MaterialLaws(**BALL, fraction=fraction)


@pytest.mark.parametrize("fraction", ["linear", "smoothstep"])
@pytest.mark.parametrize("phi, mu, G, alpha", [(1.0, 5e-4, 0.0, 5e4), (-1.0, 200.0, 5e5, 0.0), (0.0, 100.00025, 2.5e5, 2.5e4)])
def test_pure_phases_and_midpoint(fraction, phi, mu, G, alpha):
    """Both fractions agree at φ = ±1 and 0 (h(0) = 1/2)."""
    m = laws(fraction)
    p = fem.Constant(MSH, phi)
    assert value(m.mu(p)) == pytest.approx(mu, rel=1e-12)
    assert value(m.G(p)) == pytest.approx(G, rel=1e-12, abs=1e-9)
    assert value(m.alpha(p)) == pytest.approx(alpha, rel=1e-12, abs=1e-9)


@pytest.mark.parametrize("fraction", ["linear", "smoothstep"])
def test_clipping_keeps_coefficients_in_range(fraction):
    """φ = ±1.05 (Cahn–Hilliard overshoot) gives the pure-phase values: the
    coefficients are evaluated at φ clipped to [−1, 1]."""
    m = laws(fraction)
    assert value(m.mu(fem.Constant(MSH, 1.05))) == pytest.approx(5e-4, rel=1e-12)
    assert value(m.G(fem.Constant(MSH, -1.05))) == pytest.approx(5e5, rel=1e-12)


def test_smoothstep_tail_is_quadratic():
    """φ = 1 − δ: structure fraction δ/2 (linear) against 3δ²/4 − δ³/4 (smoothstep).
    For δ = 1e-3 the linear μ is 400 μ_F, the smoothstep one 1.3 μ_F."""
    delta = 1e-3
    p = fem.Constant(MSH, 1.0 - delta)
    s_lin = delta / 2
    s_ss = 0.75 * delta**2 - 0.25 * delta**3
    assert value(laws("linear").mu(p)) == pytest.approx(5e-4 * (1 - s_lin) + 200.0 * s_lin, rel=1e-10)
    assert value(laws("smoothstep").mu(p)) == pytest.approx(5e-4 * (1 - s_ss) + 200.0 * s_ss, rel=1e-10)
    assert value(laws("smoothstep").mu(p)) < 1.4 * 5e-4
    # ρ stays linear in both
    for f in ("linear", "smoothstep"):
        assert value(laws(f).rho(p)) == pytest.approx(1.0 * (1 - s_lin) + 10.0 * s_lin, rel=1e-12)


def test_fraction_rejections():
    with pytest.raises(ParameterError, match="fraction"):
        Physics(fraction="cubic")
    with pytest.raises(ParameterError, match="trace_term"):
        Physics(fraction="smoothstep", trace_term=True)




def switch_laws(fraction: str, alpha_F: float) -> MaterialLaws:
    return MaterialLaws(**{**BALL, "alpha_F": alpha_F}, fraction=fraction, relaxation="switch")


@pytest.mark.parametrize("fraction", ["linear", "smoothstep"])
def test_switch_relaxation_time_bounds(fraction):
    """relaxation = "switch": λ = G/α is infinite (α = 0) wherever φ ≤ −½ and at most
    G(½)/α_F wherever φ ≥ ½; with the falling ball's G_S = 5e5 and α_F = 1e10 that is
    λ ≤ 1.25e-5 s, an eighth of Δt = 1e-4, while the solid half is exactly elastic
    (λ ≥ 100 T for any run time T). The paper's linear α has λ(−½) = 3 G_S/α_F and
    λ(½) = G_S/(3 α_F) instead."""
    alpha_F = 1e10
    m = switch_laws(fraction, alpha_F)
    G_half = value(m.G(fem.Constant(MSH, 0.5)))
    for phi in (-1.05, -1.0, -0.9, -0.7, -0.5):
        assert value(m.alpha(fem.Constant(MSH, phi))) == 0.0
        assert value(m.G(fem.Constant(MSH, phi))) > 0.7 * 5e5
    for phi in (0.5, 0.6, 0.8, 1.0, 1.05):
        a = value(m.alpha(fem.Constant(MSH, phi)))
        assert a == pytest.approx(alpha_F, rel=1e-12)
        lam = value(m.G(fem.Constant(MSH, phi))) / a
        assert lam <= G_half / alpha_F * (1 + 1e-12)
    assert G_half / alpha_F <= 1.25e-5 * (1 + 1e-12)
    # monotone and C¹ across the switch: s(0) = ½, s'(±½) = 0 (one-sided differences)
    assert value(m.alpha(fem.Constant(MSH, 0.0))) == pytest.approx(alpha_F / 2, rel=1e-12)
    d = 1e-4
    for edge in (-0.5, 0.5):
        inside = edge - d if edge > 0 else edge + d
        ds = abs(value(m.alpha(fem.Constant(MSH, inside))) - value(m.alpha(fem.Constant(MSH, edge)))) / alpha_F
        assert ds < 1e-7  # s ≈ 3 d² near the edges: no kink
    samples = [value(m.alpha(fem.Constant(MSH, -0.5 + k / 20))) for k in range(21)]
    assert all(b > a for a, b in zip(samples, samples[1:], strict=False))


def test_paper_relaxation_time_is_smooth():
    """The paper's law for comparison: λ(φ) = (G_S/α_F)(1−φ)/(1+φ), finite in the
    solid half and long in the fluid half."""
    m = laws("linear")
    for phi, expected in ((-0.5, 3.0 * 5e5 / 5e4), (0.5, 5e5 / (3.0 * 5e4))):
        p = fem.Constant(MSH, phi)
        assert value(m.G(p)) / value(m.alpha(p)) == pytest.approx(expected, rel=1e-12)


def test_relaxation_rejection():
    with pytest.raises(ParameterError, match="relaxation"):
        Physics(relaxation="steep")
