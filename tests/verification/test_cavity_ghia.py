"""Validation: the pure-fluid lid-driven cavity at Re = 100 against Ghia, Ghia &
Shin (1982), J. Comput. Phys. 48, 387–411 — Table I (u on the vertical centreline
x = 0.5) and Table II (v on the horizontal centreline y = 0.5), data in
:mod:`diffuse_fsi.reference`.

The shipped ``lid-driven-cavity`` case (φ ≡ 1, no elasticity, μ = 0.01, lid
u = tanh(2t)) with its ``coarse`` preset: 16 × 16 crossed cells, P2/P1, Δt = 0.2
to t = 12 (60 steps, ~9 s). Measured maximum absolute deviations from Ghia at the
17 + 17 table points (serial, this code, 2026-12):

    mesh                        max |u − u_Ghia|   max |v − v_Ghia|
    16 × 16, Δt 0.2,  t = 12        0.0205             0.0154     (this test)
    16 × 16, Δt 0.2,  t = 30        0.0202             0.0149     (closer to steady)
    16 × 16, Δt 0.05, t = 12        0.0205             0.0154     (Δt-independent)
    32 × 32, Δt 0.05, t = 12        0.0091             0.0056     (the shipped case, bench/cavity_ghia.py)
    64 × 64, Δt 0.05, t = 12        0.0046             0.0047

The tolerances are 1.5 × the coarse-mesh values. They are discriminating: with the
viscosity doubled (Re = 50) the coarse mesh gives 0.040 / 0.046, halved (Re = 200)
0.080 / 0.058; both fail. Steady state: the relative rate of change
‖vⁿ⁺¹ − vⁿ‖_L² / (‖vⁿ⁺¹‖_L² Δt) at t = 12 is 8.9e-4 per unit time (Re = 200 at
t = 12: 9.1e-3). A guard checks that φ stays 1 (with mobility 0 the φ transport is
unstable at the lid corners and φ overflows although v is unaffected for a while).
"""

from __future__ import annotations

import numpy as np
import pytest
from mpi4py import MPI

from diffuse_fsi.cases import builtin_case_files
from diffuse_fsi.config import load_case
from diffuse_fsi.reference import GHIA_RE100_U, GHIA_RE100_V
from diffuse_fsi.validation import run_cavity

U_TOL = 0.03  # 1.5 × 0.0205 measured on 16 × 16
V_TOL = 0.023  # 1.5 × 0.0154 measured on 16 × 16
RATE_TOL = 2e-3  # per unit time; measured 8.9e-4 at t = 12
PHI_TOL = 1e-8  # measured ~1e-13


@pytest.fixture(scope="module")
def cavity():
    case = load_case(builtin_case_files()["lid-driven-cavity"], preset="coarse")
    assert case.domain.cells == (16, 16) and case.discretisation.degree_v == 2
    assert case.physics.mu_F == pytest.approx(0.01)  # Re = U L / ν = 100
    return run_cavity(case, MPI.COMM_WORLD)


def test_reference_table():
    assert GHIA_RE100_U.shape == (17, 2) and GHIA_RE100_V.shape == (17, 2)
    assert np.all(np.diff(GHIA_RE100_U[:, 0]) > 0) and np.all(np.diff(GHIA_RE100_V[:, 0]) > 0)
    assert GHIA_RE100_U[[0, -1], 1].tolist() == [0.0, 1.0]  # no slip, lid
    assert GHIA_RE100_U[:, 1].min() == pytest.approx(-0.21090)  # the primary vortex, y = 0.4531


def test_steady_state(cavity):
    assert cavity.t == pytest.approx(12.0)
    assert cavity.final_rate < RATE_TOL, cavity.rates[-10:]
    # and stays small over the last 3 time units: no undamped period-2 oscillation of vⁿ
    # (an impulsive lid start gives ~1 per unit time)
    last = cavity.rates[cavity.times > cavity.t - 3.0]
    assert last.max() < 5 * RATE_TOL, last
    assert cavity.phi_deviation < PHI_TOL, cavity.phi_deviation


def test_u_vertical_centreline_ghia(cavity):
    err = np.abs(cavity.u_error)
    assert err.max() < U_TOL, np.column_stack([cavity.y, GHIA_RE100_U[:, 1], cavity.u]).round(5)
    # the walls are exact (no slip at y = 0, the lid u(t=12) = tanh(24) at y = 1)
    assert abs(cavity.u[0]) < 1e-12 and cavity.u[-1] == pytest.approx(1.0, abs=1e-12)


def test_v_horizontal_centreline_ghia(cavity):
    err = np.abs(cavity.v_error)
    assert err.max() < V_TOL, np.column_stack([cavity.x, GHIA_RE100_V[:, 1], cavity.v]).round(5)


def _probes_on_ranks() -> dict:
    """A P2 field evaluated on the two centrelines (run under ``mpiexec`` by the test
    below): the largest error, the largest difference between ranks, the shape."""
    import dolfinx.fem as fem
    from dolfinx import mesh as dmesh

    from diffuse_fsi.probes import evaluate

    comm = MPI.COMM_WORLD
    msh = dmesh.create_unit_square(comm, 7, 5, diagonal=dmesh.DiagonalType.crossed)
    u = fem.Function(fem.functionspace(msh, ("Lagrange", 2, (2,))))
    u.interpolate(lambda x: np.vstack([x[0] ** 2 + 2 * x[1], x[0] * x[1] - 1]))
    s = np.linspace(0.0, 1.0, 41)
    pts = np.vstack([np.column_stack([np.full_like(s, 0.5), s]), np.column_stack([s, np.full_like(s, 0.5)])])
    val = evaluate(u, pts)
    same = comm.allreduce(float(np.abs(val - comm.bcast(val, root=0)).max()), op=MPI.MAX)
    exact = np.column_stack([pts[:, 0] ** 2 + 2 * pts[:, 1], pts[:, 0] * pts[:, 1] - 1])
    return {"err": float(np.abs(val - exact).max()), "same": same, "shape": list(val.shape)}


@pytest.mark.mpi
def test_probes_under_mpi(mpi_runner):
    """Point values on 2 ranks (points on partition boundaries and on ∂Ω): exact for a
    P2 field, identical on every rank."""
    out = mpi_runner(_probes_on_ranks)
    assert out["shape"] == [82, 2]
    assert out["err"] < 1e-12 and out["same"] == 0.0, out
