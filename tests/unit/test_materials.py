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


