"""Each sub-problem of Algorithm 1 against a case with a known answer.

The cases are chosen so that the exact solution lies in the discrete spaces
(uniform fields, polynomial flows representable in P2–P1), so that the only
error left is the one of the time discretisation, or none at all:

* (m5) for uniform B is an ODE; one step of Algorithm 1 on it is the implicit
  midpoint rule (half step of backward Euler + extrapolation), which the
  discrete B must reproduce to round-off and which converges at order 2 to the
  exact solution;
* Cahn–Hilliard with homogeneous Neumann data conserves ∫φ to round-off; with a
  flow the change of ∫φ over a step is exactly −Δt ∫ v_κ·∇φ^{n+1/2};
* the 1D tanh profile is the equilibrium of Cahn–Hilliard;
* Navier–Stokes reproduces polynomial flows (Poiseuille; an accelerating
  sheared suction flow) to round-off;
* a density-stratified body in uniform translation stays in uniform translation
  (the ρ-weighted extrapolation and the (ρv)_t + (v·∇)(ρv) terms are consistent
  with the Cahn–Hilliard transport of ρ(φ)).
"""

from __future__ import annotations

import math
from dataclasses import replace

from mpi4py import MPI  # noqa: I001  (must precede dolfinx)

import dolfinx.fem as fem
import numpy as np
import pytest
import ufl
from dolfinx import mesh as dmesh

from diffuse_fsi.parameters import Physics, Stabilisation
from diffuse_fsi.problem import FSIProblem, InitialData, VelocityDirichlet
from diffuse_fsi.scheme import CONVERGED, SubIterationError, time_steps

COMM = MPI.COMM_WORLD


# --- helpers ----------------------------------------------------------------
def boundary_facets(msh: dmesh.Mesh) -> np.ndarray:
    tdim = msh.topology.dim
    msh.topology.create_entities(tdim - 1)
    msh.topology.create_connectivity(tdim - 1, tdim)
    return dmesh.exterior_facet_indices(msh.topology)


def integrate(expr) -> float:
    return COMM.allreduce(fem.assemble_scalar(fem.form(expr * ufl.dx)), op=MPI.SUM)


def l2(expr) -> float:
    return math.sqrt(max(integrate(ufl.inner(expr, expr)), 0.0))


def constant(msh: dmesh.Mesh, value) -> fem.Constant:
    return fem.Constant(msh, np.asarray(value, dtype=np.float64))


class Restricted:
    """An FSIProblem seen through the CoupledProblem protocol with only some of
    its sub-problems (``substeps``) and only some increments in the stopping rule
    (``increments``); ``None`` keeps all. With ``substeps=("cahn_hilliard",)`` the
    velocity stays at its (zero) initial value, exactly.

    Dropping the v increment is needed where v ≡ 0 up to round-off: the relative
    increment ‖v_{κ+1} − v_κ‖/‖v_{κ+1}‖ of round-off noise is O(1), so the scheme
    never converges on a fluid at rest (a bug in src, see
    ``test_fluid_at_rest_converges``)."""

    def __init__(self, problem: FSIProblem, substeps=None, increments=None) -> None:
        self.p = problem
        self._substeps = substeps
        self._increments = increments

    def prepare_step(self, t_n: float, dt: float) -> None:
        self.p.prepare_step(t_n, dt)

    def predict(self) -> None:
        self.p.predict()

    def store_iterate(self) -> None:
        self.p.store_iterate()

    def substeps(self):
        steps = self.p.substeps()
        if self._substeps is None:
            return steps
        return [(name, solve) for name, solve in steps if name in self._substeps]

    def increments(self) -> dict[str, float]:
        inc = self.p.increments()
        if self._increments is None:
            return inc
        return {k: inc[k] for k in self._increments}

    def finish_step(self) -> None:
        self.p.finish_step()


# --- (a) transport of B: relaxation and upper-convected derivative ------------
def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small
    matrices; accurate to round-off here)."""
    s = max(0, int(math.ceil(math.log2(max(np.abs(a).sum(axis=1).max(), 1e-300)))) + 1)
    b = a / 2**s
    out = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, 30):
        term = term @ b / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def B_ode(grad_v: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, c) of dB/dt = L B + B Lᵀ − λ (B − I) in the unknowns (Bxx, Bxy, Byy)."""
    rows = []
    basis = [np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[0.0, 1.0], [1.0, 0.0]]),
             np.array([[0.0, 0.0], [0.0, 1.0]])]  # fmt: skip
    for E in basis:
        R = grad_v @ E + E @ grad_v.T - lam * E
        rows.append([R[0, 0], R[0, 1], R[1, 1]])
    A = np.array(rows).T
    c = lam * np.array([1.0, 0.0, 1.0])
    return A, c


def B_exact(b0: np.ndarray, grad_v: np.ndarray, lam: float, t: float) -> np.ndarray:
    A, c = B_ode(grad_v, lam)
    aug = np.zeros((4, 4))
    aug[:3, :3] = A
    aug[:3, 3] = c
    return (expm(aug * t) @ np.append(b0, 1.0))[:3]


def B_midpoint(b0: np.ndarray, grad_v: np.ndarray, lam: float, dt: float, n: int) -> np.ndarray:
    """n steps of backward Euler over Δt/2 followed by z^{n+1} = 2 z^{n+1/2} − z^n."""
    A, c = B_ode(grad_v, lam)
    b = b0.copy()
    for _ in range(n):
        half = np.linalg.solve(np.eye(3) - 0.5 * dt * A, b + 0.5 * dt * c)
        b = 2.0 * half - b
    return b


def sym(b: np.ndarray) -> list[list[float]]:
    return [[b[0], b[1]], [b[1], b[2]]]


def run_uniform_B(
    phi0: float, shear: float, dt: float, t_end: float, physics: Physics, stabilisation: Stabilisation = Stabilisation()
):
    """Uniform φ ≡ phi0, Couette flow v = (shear·y, 0) prescribed on ∂Ω (v = 0 for
    shear = 0), uniform B^0: the discrete B stays uniform and solves the ODE."""
    msh = dmesh.create_unit_square(COMM, 4, 4)

    def v_flow(x, t=None):
        return ufl.as_vector([shear * x[1], constant(msh, 0.0)])

    problem = FSIProblem(
        msh,
        physics,
        velocity_bcs=[VelocityDirichlet(boundary_facets(msh), v_flow if shear else None)],
        initial=InitialData(
            phi=lambda x: constant(msh, phi0),
            v=v_flow if shear else None,
            B=lambda x: constant(msh, sym(B0)),
        ),
        stabilisation=stabilisation,
    )
    # v ≡ 0 (shear = 0) is round-off noise: keep it out of the stopping rule
    driven = problem if shear else Restricted(problem, increments=("phi", "B"))
    infos = list(time_steps(driven, dt=dt, t_end=t_end))
    return problem, infos, msh, v_flow


B0 = np.array([1.3, 0.1, 0.8])  # (Bxx, Bxy, Byy) at t = 0: I + a symmetric perturbation
PHYS_B = Physics(rho_F=1.0, rho_S=2.0, mu_F=1.0, mu_S=2.0, G_F=1.0, G_S=3.0, alpha_F=2.0,
                 gamma=0.0, eps=0.1)  # fmt: skip


@pytest.mark.parametrize(
    "phi0, lam",
    [
        (1.0, 2.0 / 1.0),  # fluid: λ = α_F / G_F
        (0.0, (2.0 / 2) / ((1.0 + 3.0) / 2)),  # φ = 0: λ = α(0)/G(0) = (α_F/2) / ((G_F+G_S)/2)
        (-1.0, 0.0),  # structure: α(−1) = 0, B does not relax
    ],
)
def test_B_relaxes_to_identity_at_rate_alpha_over_G(phi0, lam):
    t_end = 1.0
    errors = []
    for dt in (0.25, 0.125):
        problem, infos, msh, _ = run_uniform_B(phi0, 0.0, dt, t_end, PHYS_B)
        assert [i.status for i in infos] == [CONVERGED] * round(t_end / dt)
        assert infos[-1].t == pytest.approx(t_end, abs=1e-14)
        # v = 0 (no-slip, no forcing, G B uniform: no elastic force)
        assert l2(problem.level("v")) < 1e-13
        # φ stays uniform
        assert l2(problem.level("phi") - phi0) < 1e-13
        B_h = problem.level("B")
        # the discrete B is the implicit-midpoint (Crank–Nicolson) map to round-off:
        # E^{n+1} = (1 − λΔt/2)/(1 + λΔt/2) E^n, E = B − I
        r = (1.0 - 0.5 * lam * dt) / (1.0 + 0.5 * lam * dt)
        E0 = B0 - np.array([1.0, 0.0, 1.0])
        b_cn = np.array([1.0, 0.0, 1.0]) + E0 * r ** len(infos)
        assert np.allclose(b_cn, B_midpoint(B0, np.zeros((2, 2)), lam, dt, len(infos)), atol=1e-15)
        assert l2(B_h - constant(msh, sym(b_cn))) < 1e-13
        # and it converges to the exact exponential decay E(t) = E0 exp(−λ t)
        b_ex = np.array([1.0, 0.0, 1.0]) + E0 * math.exp(-lam * t_end)
        errors.append(l2(B_h - constant(msh, sym(b_ex))) / np.linalg.norm(sym(E0)))
    if lam == 0.0:
        assert max(errors) < 1e-12  # no relaxation in the structure: B^n = B^0
        return
    # measured: φ = 1 (λΔt = 0.5): 5.74e-3, 1.42e-3, rate 2.02;
    #           φ = 0 (λΔt = 0.125): 3.96e-4, 9.88e-5, rate 2.00
    rate = math.log2(errors[0] / errors[1])
    assert errors[0] < {1.0: 6e-3, 0.0: 4.2e-4}[phi0]
    assert 1.8 <= rate <= 2.2


@pytest.mark.parametrize(
    "phi0, G_F, lam",
    [
        (1.0, 1.0, 2.0),  # fluid, λΔt/2 = 0.25 and 0.125: not stiff
        (1.0, 1e-6, 2.0e6),  # fluid with G(φ) ≈ 0 (G_F = 0 in Example 2): λΔt/2 ~ 1e5
        (-1.0, 1.0, 0.0),  # structure: α = 0, nothing to damp
    ],
)
def test_damped_B_extrapolation_is_L_stable_and_second_order(phi0, G_F, lam):
    """``B_extrapolation = "damped"``: per step E ← E / ((1 + z)(1 + z + z²)),
    z = λΔt/2, λ = α(φ)/G(φ), to round-off. Where the relaxation is stiff the
    paper's extrapolation (Crank–Nicolson) keeps |E| and flips its sign every step;
    the damped one removes E. Not stiff: still second order. In the structure
    (α = 0) both are the same map."""
    phys = replace(PHYS_B, G_F=G_F)
    damped = Stabilisation(B_extrapolation="damped")
    E0 = B0 - np.array([1.0, 0.0, 1.0])
    errors = []
    for dt in (0.25, 0.125):
        t_end = 1.0 if lam < 1e3 else 2 * dt
        problem, infos, msh, _ = run_uniform_B(phi0, 0.0, dt, t_end, phys, damped)
        assert [i.status for i in infos] == [CONVERGED] * round(t_end / dt)
        z = 0.5 * lam * dt
        b_damped = np.array([1.0, 0.0, 1.0]) + E0 * (1.0 / ((1.0 + z) * (1.0 + z + z * z))) ** len(infos)
        assert l2(problem.level("B") - constant(msh, sym(b_damped))) < 1e-12
        if lam >= 1e3:
            # the paper's map: E^{n+1} ≈ −E^n, undamped
            linear, _, msh_lin, _ = run_uniform_B(phi0, 0.0, dt, dt, phys)
            flipped = linear.level("B") - constant(msh_lin, sym(np.array([1.0, 0.0, 1.0]) - E0))
            assert l2(flipped) < 1e-4 * np.linalg.norm(E0)
            assert l2(problem.level("B") - constant(msh, sym(np.array([1.0, 0.0, 1.0])))) < 1e-12
            return
        b_ex = np.array([1.0, 0.0, 1.0]) + E0 * math.exp(-lam * t_end)
        errors.append(l2(problem.level("B") - constant(msh, sym(b_ex))) / np.linalg.norm(sym(E0)))
    if lam == 0.0:
        assert max(errors) < 1e-12
        return
    # measured: 2.69e-3, 6.95e-4, rate 1.95 (Crank–Nicolson: 5.74e-3, 1.42e-3, rate 2.02)
    rate = math.log2(errors[0] / errors[1])
    assert 1.8 <= rate <= 2.2, errors


def test_B_upper_convected_derivative_in_shear_flow():
    """Couette flow v = (s y, 0), uniform φ ≡ 0 and B: dB/dt = L B + B Lᵀ − λ(B − I)
    with L = ∇v = [[0, s], [0, 0]] ((∇v)_ij = ∂v_i/∂x_j). The discrete B must be the
    implicit-midpoint solution of this ODE to round-off and converge to its exact
    solution at order 2; with Lᵀ in place of L the answer would differ at O(1)."""
    shear = 1.5
    lam = (2.0 / 2) / ((1.0 + 3.0) / 2)
    L = np.array([[0.0, shear], [0.0, 0.0]])
    t_end = 1.0
    b_ex = B_exact(B0, L, lam, t_end)
    # the exponential helper against the scalar decay (L = 0)
    assert np.allclose(B_exact(B0, np.zeros((2, 2)), lam, t_end),
                       [1.0, 0.0, 1.0] + (B0 - [1.0, 0.0, 1.0]) * math.exp(-lam * t_end),
                       rtol=0, atol=1e-14)  # fmt: skip
    b_wrong = B_exact(B0, L.T, lam, t_end)
    assert np.linalg.norm(b_ex - b_wrong) > 0.5  # the test tells the conventions apart
    errors = []
    for dt in (0.25, 0.125):
        problem, infos, msh, v_flow = run_uniform_B(0.0, shear, dt, t_end, PHYS_B)
        x = ufl.SpatialCoordinate(msh)
        # Couette flow is kept exactly (G B uniform: no elastic force)
        assert l2(problem.level("v") - v_flow(x)) < 1e-12
        B_h = problem.level("B")
        b_mp = B_midpoint(B0, L, lam, dt, len(infos))
        assert l2(B_h - constant(msh, sym(b_mp))) < 1e-12
        errors.append(l2(B_h - constant(msh, sym(b_ex))) / np.linalg.norm(sym(b_ex)))
    # measured: 2.46e-3, 6.15e-4, rate 2.00
    rate = math.log2(errors[0] / errors[1])
    assert errors[0] < 2.6e-3
    assert 1.8 <= rate <= 2.2


# --- (b) Cahn–Hilliard: mass conservation and the tanh equilibrium ------------
def ellipse_phase(x):
    """A tanh-profiled elliptic body (φ = −1 inside), not an equilibrium: it relaxes."""
    r = ufl.sqrt(((x[0] - 0.5) / 1.4) ** 2 + ((x[1] - 0.5) / 0.8) ** 2)
    return ufl.tanh((r - 0.25) / (math.sqrt(2) * 0.1))


PHYS_CH = Physics(G_F=1.0, G_S=1.0, gamma=1e-2, eps=0.1, mobility=1e-2)


def test_cahn_hilliard_conserves_mass_without_flow():
    """Homogeneous Neumann data, v ≡ 0 (only the CH sub-problem is solved, so v
    stays at its initial 0 exactly): ∫φ is conserved to round-off although φ
    changes by 2.3 %."""
    msh = dmesh.create_unit_square(COMM, 8, 8)
    problem = FSIProblem(
        msh, PHYS_CH, velocity_bcs=[VelocityDirichlet(boundary_facets(msh))],
        initial=InitialData(phi=ellipse_phase, B=lambda x: constant(msh, sym([1.0, 0.0, 1.0]))),
    )  # fmt: skip
    x = ufl.SpatialCoordinate(msh)
    mass0 = problem.mass()
    assert mass0 > 0.4  # measured 0.477
    ch_only = Restricted(problem, substeps=("cahn_hilliard",), increments=("phi",))
    infos = list(time_steps(ch_only, dt=0.05, t_end=0.5))
    assert len(infos) == 10 and all(i.status == CONVERGED for i in infos)
    assert l2(problem.level("v")) == 0.0
    change = l2(problem.level("phi") - ellipse_phase(x)) / l2(ellipse_phase(x))
    drift = abs(problem.mass() - mass0) / abs(mass0)
    # measured: change 2.3e-2, drift 1.8e-14
    assert change > 1e-2
    assert drift < 1e-12


def test_mass_balance_with_flow_is_the_flux_of_v():
    """The full sweep (capillary stress drives a flow, v ≠ 0): testing (m3) with
    κ = 1 gives ∫φ^{n+1} − ∫φ^n = −Δt ∫ v_κ·∇φ^{n+1/2} exactly (the only source
    of mass drift is ∫φ ∇·v, not zero for Taylor–Hood; docs/theory/departures.md,
    "Mass of φ and the mass correction"). Checked per step to
    round-off; the drift itself is not round-off."""
    msh = dmesh.create_unit_square(COMM, 8, 8)
    problem = FSIProblem(
        msh, PHYS_CH, velocity_bcs=[VelocityDirichlet(boundary_facets(msh))],
        initial=InitialData(phi=ellipse_phase, B=lambda x: constant(msh, sym([1.0, 0.0, 1.0]))),
    )  # fmt: skip
    mass0 = mass_prev = problem.mass()
    residuals, drifts = [], []
    for info in time_steps(problem, dt=0.05, t_end=0.25):
        assert info.status == CONVERGED
        # after finish_step, "prev" holds v_κ and "new" φ^{n+1/2} of the last sweep
        flux = integrate(ufl.dot(problem.level("v", "prev"), ufl.grad(problem.level("phi", "new"))))
        mass = problem.mass()
        residuals.append(abs(mass - mass_prev + info.dt * flux) / abs(mass0))
        drifts.append(abs(mass - mass_prev) / abs(mass0))
        mass_prev = mass
    # measured: residuals <= 2.2e-15; drifts 1.8e-7 .. 3.7e-7 per step (1.2e-6 in
    # 5 steps), ‖v‖ = 2.2e-4
    assert l2(problem.level("v")) > 1e-5  # there is a flow
    assert max(residuals) < 1e-13
    assert min(drifts) > 5e-8


def run_tanh_profile(width: float):
    eps = 0.05
    msh = dmesh.create_rectangle(COMM, [np.array([0.0, 0.0]), np.array([1.0, 0.1])], [40, 2])
    physics = Physics(G_F=1.0, G_S=1.0, gamma=1e-2, eps=eps, mobility=1.0)

    def profile(x):
        return ufl.tanh((x[0] - 0.5) / (math.sqrt(2) * eps * width))

    problem = FSIProblem(
        msh, physics, velocity_bcs=[VelocityDirichlet(boundary_facets(msh))],
        initial=InitialData(phi=profile, B=lambda x: constant(msh, sym([1.0, 0.0, 1.0]))),
    )  # fmt: skip
    ch_only = Restricted(problem, substeps=("cahn_hilliard",), increments=("phi",))
    infos = list(time_steps(ch_only, dt=0.01, t_end=0.1))
    assert all(i.status == CONVERGED for i in infos)
    x = ufl.SpatialCoordinate(msh)
    equilibrium = profile(x) if width == 1.0 else ufl.tanh((x[0] - 0.5) / (math.sqrt(2) * eps))
    return {
        "change": l2(problem.level("phi") - profile(x)) / l2(profile(x)),
        "distance0": l2(profile(x) - equilibrium) / l2(equilibrium),
        "distance": l2(problem.level("phi") - equilibrium) / l2(equilibrium),
        "m": l2(problem.level("m", "new")) / (physics.gamma / eps),
    }


def test_tanh_profile_is_stationary():
    """φ = tanh((x − ½)/(√2 ε)) is the equilibrium of CH with W = (φ² − 1)²/4
    (m = 0). On a P2 mesh with h = ε/2, over 10 steps (t = 0.1, M γ t/ε² = 0.4) it
    moves by 1.3e-4 (relative L²), and m stays at 1e-6 of γ/ε; a profile of twice
    the width moves by 0.15, towards the equilibrium."""
    eq = run_tanh_profile(1.0)
    wide = run_tanh_profile(2.0)
    # measured: eq change 1.28e-4, m 1.05e-6; wide change 0.147, m 2.18e-2,
    # distance to the equilibrium profile 0.153 -> 0.040
    assert eq["change"] < 2e-4
    assert eq["m"] < 1e-5
    assert wide["change"] > 0.1
    assert wide["m"] > 1e-2
    assert wide["distance"] < 0.5 * wide["distance0"]


# --- (c) Navier–Stokes: polynomial flows that P2–P1 represents exactly --------
RHO_F, MU_F = 1.5, 0.3
PHYS_NS = Physics(rho_F=RHO_F, rho_S=4.0, mu_F=MU_F, mu_S=5.0, G_F=0.0, G_S=0.0,
                  gamma=1e-2, eps=0.1)  # fmt: skip  (φ ≡ 1: the solid values must not matter)
U, SHEAR, SUCTION, ACCEL = 0.8, 0.7, 0.4, (0.6, -0.3)


def poiseuille(x, t):
    """v = (4U y(1 − y), 0), p = −8 μ_F U (x − 1): viscous and pressure terms
    ((v·∇)v = 0)."""
    return ufl.as_vector([4.0 * U * x[1] * (1.0 - x[1]), 0.0 * x[0]])


def poiseuille_p(x, t):
    return -8.0 * MU_F * U * (x[0] - 1.0)


def sheared_suction(x, t):
    """v = (s y + a₁ t, c + a₂ t): uniform acceleration a, shear s, suction c;
    (v·∇)v = (c + a₂ t)(s, 0), Δv = 0, and the pressure
    p = −ρ_F [(a₁ + (c + a₂ t) s)(x − 1) + a₂ (y − ½)] balances ρ_F(∂_t v + (v·∇)v).
    Linear in t, so the extrapolation z^{n+1} = 2 z^{n+1/2} − z^n is exact too."""
    return ufl.as_vector([SHEAR * x[1] + ACCEL[0] * t, SUCTION + ACCEL[1] * t])


def sheared_suction_p(x, t):
    return -RHO_F * ((ACCEL[0] + (SUCTION + ACCEL[1] * t) * SHEAR) * (x[0] - 1.0)
                     + ACCEL[1] * (x[1] - 0.5))  # fmt: skip


STAB_NS = Stabilisation(supg_ns=1.0, grad_div=0.5)


@pytest.mark.parametrize("stab", [Stabilisation(), STAB_NS], ids=["galerkin", "supg+grad-div"])
@pytest.mark.parametrize("flow, pressure", [(poiseuille, poiseuille_p), (sheared_suction, sheared_suction_p)])
def test_navier_stokes_reproduces_polynomial_flow(flow, pressure, stab):
    """φ ≡ 1, G = 0 (no B sub-problem), v prescribed on all of ∂Ω from the exact
    flow and v^0 exact: v^n and the half-step pressure p^{n+1/2} must be exact to
    round-off in every step (pressure in L²₀, channel [0, 2] × [0, 1]). Measured:
    v errors <= 1.2e-13, pressure errors <= 1.9e-13. The same with momentum SUPG
    and grad–div on: both vanish on the exact solution (consistency)."""
    msh = dmesh.create_rectangle(COMM, [np.array([0.0, 0.0]), np.array([2.0, 1.0])], [8, 4])
    x = ufl.SpatialCoordinate(msh)
    zero = constant(msh, 0.0)
    problem = FSIProblem(
        msh, PHYS_NS, velocity_bcs=[VelocityDirichlet(boundary_facets(msh), flow)],
        initial=InitialData(phi=lambda x: constant(msh, 1.0), v=lambda x: flow(x, zero)),
        stabilisation=stab,
    )  # fmt: skip
    assert problem.B_solver is None and problem.pressure_nullspace
    dt = 0.1
    t_half = constant(msh, 0.0)
    errors = []
    for info in time_steps(problem, dt=dt, t_end=0.5):
        t = constant(msh, info.t)
        t_half.value = info.t - 0.5 * dt
        v_ex, p_ex = flow(x, t), pressure(x, t_half)
        errors.append((
            l2(problem.level("v") - v_ex) / l2(v_ex),
            l2(problem.level("v", "new") - flow(x, t_half)) / l2(v_ex),
            l2(problem.level("p", "new") - p_ex) / l2(p_ex),
            info.subiterations,
        ))  # fmt: skip
    assert max(e[0] for e in errors) < 1e-12
    assert max(e[1] for e in errors) < 1e-12
    assert max(e[2] for e in errors) < 1e-10
    # the predictor is exact for flows linear in t: one sweep (two in step 1, n = 0)
    assert max(e[3] for e in errors) <= 2


def divergence_free_B(x, t):
    """B(x, t) = B₀(x − U t), B₀ = [[1 + 0.3 y, 0], [0, 1.2 + 0.4 x]]: symmetric,
    ∇·B = 0 (no elastic force), linear in x and t."""
    y0 = x[1] - TRANSLATION[1] * t
    x0 = x[0] - TRANSLATION[0] * t
    return ufl.as_matrix([[1.0 + 0.3 * y0, 0.0 * x0], [0.0 * x0, 1.2 + 0.4 * x0]])


@pytest.mark.parametrize(
    "stab",
    [Stabilisation(), Stabilisation(supg_B=1.0), Stabilisation(supg_B=1.0, supg_ns=1.0, grad_div=0.5)],
    ids=["galerkin", "supg", "all"],
)  # fmt: skip
def test_stabilised_B_transport_is_exact_on_a_representable_solution(stab):
    """A solid (φ ≡ −1, α = 0) in uniform translation v ≡ U carrying a divergence-free
    B linear in x and t: B = B₀(x − U t) solves (m5) and lies in P1 × (midpoint in
    time), so every consistent method reproduces it to round-off; an inconsistent
    streamline term would not: dropping B_t from its residual gives B errors of
    6.6e-3. Measured: B error <= 1.9e-13,
    v error <= 8e-14."""
    msh = dmesh.create_unit_square(COMM, 6, 6)
    physics = Physics(rho_F=1.0, rho_S=2.0, mu_F=1.0, mu_S=0.5, G_F=0.0, G_S=3.0, alpha_F=1.0,
                      gamma=0.0, eps=0.1, mobility=0.0)  # fmt: skip
    U_vec = constant(msh, TRANSLATION)
    zero = constant(msh, 0.0)
    problem = FSIProblem(
        msh, physics, velocity_bcs=[VelocityDirichlet(boundary_facets(msh), lambda x, t: U_vec)],
        initial=InitialData(phi=lambda x: constant(msh, -1.0), v=lambda x: U_vec,
                            B=lambda x: divergence_free_B(x, zero)),
        stabilisation=stab,
    )  # fmt: skip
    x = ufl.SpatialCoordinate(msh)
    errors = []
    for info in time_steps(problem, dt=0.05, t_end=0.2):
        B_ex = divergence_free_B(x, constant(msh, info.t))
        errors.append((l2(problem.level("B") - B_ex) / l2(B_ex), l2(problem.level("v") - U_vec)))
    assert max(e[0] for e in errors) < 1e-11
    assert max(e[1] for e in errors) < 1e-11


# --- (d) momentum consistency of the ρ-weighted extrapolation -----------------
TRANSLATION = (1.0, 0.5)


def run_translation(clip_phi: bool):
    """A disc of density ρ_S = 3 ρ_F in uniform translation v ≡ U (prescribed on
    ∂Ω), γ = 0 (m = 0: pure transport of φ, no capillary stress), G_F = G_S
    (G B = G I is uniform: no elastic force). (ρv)_t + (v·∇)(ρv) = U (ρ_t + U·∇ρ) is
    (ρ_F − ρ_S)/2 times the CH residual tested with U·z, which vanishes for
    z ∈ P2, as U·z is in the m-space (P2); and ρ(φ^{n+1}) U = 2ρ(φ^{n+1/2}) U − ρ(φ^n) U when ρ is
    linear in φ. So v ≡ U exactly."""
    msh = dmesh.create_unit_square(COMM, 8, 8)
    physics = Physics(rho_F=1.0, rho_S=3.0, mu_F=1.0, mu_S=10.0, G_F=1.0, G_S=1.0,
                      gamma=0.0, eps=0.08, clip_phi=clip_phi)  # fmt: skip
    U_vec = constant(msh, TRANSLATION)

    def disc(x):
        r = ufl.sqrt((x[0] - 0.35) ** 2 + (x[1] - 0.4) ** 2)
        return ufl.tanh((r - 0.2) / (math.sqrt(2) * 0.08))

    problem = FSIProblem(
        msh, physics, velocity_bcs=[VelocityDirichlet(boundary_facets(msh), lambda x, t: U_vec)],
        initial=InitialData(phi=disc, v=lambda x: U_vec, B=lambda x: constant(msh, sym([1.0, 0.0, 1.0]))),
    )  # fmt: skip
    x = ufl.SpatialCoordinate(msh)
    errors = []
    for info in time_steps(problem, dt=0.04, t_end=0.2):
        errors.append(l2(problem.level("v") - U_vec) / l2(U_vec))
    phi = problem.level("phi")
    return {
        "v_error": max(errors),
        "phi_max": COMM.allreduce(float(problem.ch["n"].x.array[problem.map_phi].max()), op=MPI.MAX),
        "moved": l2(phi - disc(x)) / l2(disc(x)),
        "p": l2(problem.level("p", "new")),
    }


def test_uniform_translation_of_a_dense_body_is_exact():
    """Without coefficient clipping v ≡ U and p ≡ 0 to round-off (measured 9.9e-14
    and 3.8e-13) while the body moves by U t = (0.2, 0.1). With the default
    clipping of φ to [−1, 1] in the coefficients, φ overshoots 1 (P2 transport of an under-resolved
    profile, h > ε), ρ(clip φ) is not linear in φ there and uniform translation
    is lost at the level of the overshoot (measured 1.2e-3, p 6.5e-4)."""
    exact = run_translation(clip_phi=False)
    assert exact["moved"] > 0.5  # measured 0.63
    assert exact["v_error"] < 1e-12
    assert exact["p"] < 1e-11
    clipped = run_translation(clip_phi=True)
    assert clipped["phi_max"] > 1.0
    assert clipped["v_error"] < 3e-3


# --- construction without B, and a known bug (strict xfail) --------------------
@pytest.mark.parametrize("physics", [Physics(G_F=0.0, G_S=0.0), Physics()], ids=["non-elastic", "B-None"])
def test_problem_builds_with_identity_B(physics):
    """Physics with G_F = G_S = 0 (B_solver is None, B ≡ I) and the default
    InitialData.B = None (B = I) build; B is the identity at every level. (At
    commit 824ecee both raised "Could not extract MPI communicator for Expression."
    from FieldState.interpolate on the mesh-less ufl.Identity.)"""
    msh = dmesh.create_unit_square(COMM, 4, 4)
    problem = FSIProblem(msh, physics, initial=InitialData(phi=lambda x: ufl.cos(x[0])))
    assert (problem.B_solver is None) == (not physics.elastic)
    assert [name for name, _ in problem.substeps()] == (
        ["cahn_hilliard", "elastic_tensor", "navier_stokes"] if physics.elastic
        else ["cahn_hilliard", "navier_stokes"]
    )  # fmt: skip
    for key in ("new", "prev", "n", "nm1"):
        assert l2(problem.level("B", key) - ufl.Identity(2)) < 1e-14


def test_fluid_at_rest_converges():
    """Fluid at rest (φ ≡ 1, B = I, no-slip, no forcing): v = 0 is the answer, the
    sub-iteration must converge in a couple of sweeps."""
    msh = dmesh.create_unit_square(COMM, 4, 4)
    problem = FSIProblem(
        msh, Physics(G_F=1.0, G_S=1.0), velocity_bcs=[VelocityDirichlet(boundary_facets(msh))],
        initial=InitialData(phi=lambda x: constant(msh, 1.0), B=lambda x: constant(msh, sym([1.0, 0.0, 1.0]))),
    )  # fmt: skip
    infos = list(time_steps(problem, dt=0.1, t_end=0.1))
    assert infos[-1].subiterations <= 3
    assert l2(problem.level("v")) < 1e-14


def test_B_leaves_identity_next_to_a_sharp_structure():
    """A structure (φ = −1, x < 1/2) beside a fluid with G_F = 0 (x > 1/2), v⁰ = 0,
    B⁰ = I + E everywhere. The exact B is B⁰ in the structure (α = 0) and I in the
    fluid at the half step (G = 0: α(B − I) = 0). With consistent quadrature, fluid
    nodes next to the structure see G B_t of their neighbours through the element
    integrals, ~G/(α Δt/2) times their own relaxation: B leaves I there (measured
    |B − I| = 0.025, 8 % of |E|, next to the structure): the finite-ε rim that a
    sharper law has to resolve on the mesh."""
    msh = dmesh.create_unit_square(COMM, 8, 8)
    phys = Physics(rho_F=1.0, rho_S=1.0, mu_F=1.0, mu_S=1.0, G_F=0.0, G_S=1.0, alpha_F=1.0,
                   gamma=0.0, eps=0.1, mobility=0.0)  # fmt: skip
    problem = FSIProblem(
        msh,
        phys,
        velocity_bcs=[VelocityDirichlet(boundary_facets(msh), None)],
        initial=InitialData(
            phi=lambda x: ufl.conditional(ufl.lt(x[0], 0.5 - 1e-9), -1.0, 1.0),
            B=lambda x: constant(msh, sym(B0)),
        ),
    )
    infos = list(time_steps(Restricted(problem, increments=("phi", "B")), dt=0.01, t_end=0.01))
    assert [i.status for i in infos] == [CONVERGED]
    X = problem.V_B.tabulate_dof_coordinates()[:, 0]
    # the half-step value B^{n+1/2} (B^{n+1} = 2B^{n+1/2} − Bⁿ flips E in the fluid,
    # see test_damped_B_extrapolation_is_L_stable_and_second_order)
    B = problem.B["new"].x.array.reshape(len(X), -1)
    E = np.abs(B - np.array([1.0, 0.0, 1.0]))
    fluid = X > 0.5 + 1e-9
    assert E[fluid].max() > 1e-2 * np.abs(B0 - np.array([1.0, 0.0, 1.0])).max()


def test_a_failed_linear_solve_is_a_sweep_error(monkeypatch):
    """The linear-algebra layer knows nothing of the scheme: a KSP that does not
    converge raises LinearSolveError, and the problem's sweep reports it to the
    scheme as a SweepError (a diverged attempt: retried exactly, or Δt cut)."""
    from diffuse_fsi.linalg import LinearSolveError
    from diffuse_fsi.scheme import SweepError

    assert not issubclass(LinearSolveError, SweepError)
    msh = dmesh.create_rectangle(COMM, [np.array([0.0, 0.0]), np.array([2.0, 1.0])], [4, 2])
    problem = FSIProblem(msh, PHYS_NS, velocity_bcs=[VelocityDirichlet(boundary_facets(msh), None)],
                         initial=InitialData(phi=lambda x: constant(msh, 1.0)))  # fmt: skip

    def broken() -> None:
        raise LinearSolveError("navier_stokes: KSP diverged (reason -9)")

    monkeypatch.setattr(problem.ns_solver, "solve", broken)
    problem.prepare_step(0.0, 0.1)
    problem.predict()
    steps = dict(problem.substeps())
    steps["cahn_hilliard"]()
    with pytest.raises(SweepError, match="KSP diverged") as exc:
        steps["navier_stokes"]()
    assert isinstance(exc.value.__cause__, LinearSolveError)
