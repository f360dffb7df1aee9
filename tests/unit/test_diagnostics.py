"""Tests of :mod:`diffuse_fsi.diagnostics`.

Three set-ups on the unit square, 16×16 right-diagonal triangles (h = 1/16),
default discretisation (P2–P1 / P2×P2 / P1), no-slip on all walls:

* a resting tanh disc (geometry, energies at t = 0, against a fine-grid
  quadrature of the exact profile and against the sharp-interface values);
* a heavy ball falling under gravity (5 steps);
* an unforced elliptic body relaxing (energy decay and the discrete balance).

Every tolerance below is a measured value times a safety factor; the measured
value is stated next to it (measured on this machine with DOLFINx 0.11).
"""

from __future__ import annotations

from mpi4py import MPI  # must precede dolfinx

# isort: split
import math
from dataclasses import replace

import numpy as np
import pytest
import ufl
from dolfinx import mesh as dmesh

from diffuse_fsi.diagnostics import Diagnostics, _lattice_neighbour_pairs, max_speed
from diffuse_fsi.parameters import Physics, SubIterationControl
from diffuse_fsi.problem import FSIProblem, InitialData, VelocityDirichlet
from diffuse_fsi.scheme import time_steps

N_CELLS = 16
H = 1.0 / N_CELLS
EPS = 0.04
R = 0.2
CENTRE = (0.5, 0.6)
DELTA = math.sqrt(2.0) * EPS  # tanh profile: φ₀ = tanh((r − R)/(√2 ε))


def _disc(x):
    r = ufl.sqrt((x[0] - CENTRE[0]) ** 2 + (x[1] - CENTRE[1]) ** 2)
    return ufl.tanh((r - R) / DELTA)


def _make_problem(physics: Physics, phi0) -> FSIProblem:
    mesh = dmesh.create_unit_square(MPI.COMM_WORLD, N_CELLS, N_CELLS)
    tdim = mesh.topology.dim
    mesh.topology.create_entities(tdim - 1)
    mesh.topology.create_connectivity(tdim - 1, tdim)
    walls = dmesh.exterior_facet_indices(mesh.topology)
    initial = InitialData(phi=phi0)  # v₀ = 0, B₀ = I
    return FSIProblem(mesh, physics, initial=initial, velocity_bcs=[VelocityDirichlet(walls)])


BALL = Physics(
    rho_F=1.0, rho_S=10.0, mu_F=0.1, mu_S=1.0, G_F=0.0, G_S=1e3, alpha_F=1e2,
    gamma=1e-3, eps=EPS, mobility=1e-3, delta_stab=1e-3, body_force=(0.0, -1000.0),
)  # fmt: skip


def _reference_disc(n: int = 2000) -> dict[str, float]:
    """Integrals of the exact tanh profile over the unit square (midpoint rule on
    an n×n grid; the walls truncate the tanh tails, which shifts the centroid
    by −2.2e−5 and the volume by ~1e−5 relative to the infinite-plane values)."""
    s = (np.arange(n) + 0.5) / n
    X, Y = np.meshgrid(s, s, indexing="ij")
    phi = np.tanh((np.hypot(X - CENTRE[0], Y - CENTRE[1]) - R) / DELTA)
    w = 0.5 * (1.0 - phi)
    a = 1.0 / n**2
    vol = w.sum() * a
    return {
        "structure_volume": vol,
        "centroid_x": (X * w).sum() * a / vol,
        "centroid_y": (Y * w).sum() * a / vol,
        "mass": phi.sum() * a,
    }


@pytest.fixture(scope="module")
def disc_at_rest():
    problem = _make_problem(BALL, _disc)
    diag = Diagnostics(problem)
    return problem, diag, diag(1e-3)


# --- geometry of the resting disc -------------------------------------------------
def test_centroid(disc_at_rest):
    _, _, out = disc_at_rest
    ref = _reference_disc()
    # measured: |Δx| = 2.1e-12, |Δy| = 1.3e-6 against the fine-grid reference;
    # the reference itself lies 2.2e-5 below 0.6 (tails cut by the walls)
    assert abs(out["centroid_x"] - ref["centroid_x"]) < 1e-5
    assert abs(out["centroid_y"] - ref["centroid_y"]) < 1e-5
    assert abs(out["centroid_x"] - CENTRE[0]) < 1e-4
    assert abs(out["centroid_y"] - CENTRE[1]) < 1e-4


def test_structure_volume_and_mass(disc_at_rest):
    _, _, out = disc_at_rest
    ref = _reference_disc()
    # measured: relative difference 2.4e-6 (volume) and 8.7e-7 (mass) against the
    # quadrature of the exact profile
    assert out["structure_volume"] == pytest.approx(ref["structure_volume"], rel=1e-5)
    assert out["mass"] == pytest.approx(ref["mass"], rel=1e-5)
    # against the sharp disc: the tanh profile adds π³ε²/6 (Sommerfeld expansion
    # of ∫ 2πr (1 − tanh((r−R)/δ))/2 dr = πR² + π³δ²/12 with δ = √2ε): 6.6 % here
    sharp = math.pi * R**2
    diffuse = sharp + math.pi**3 * EPS**2 / 6.0
    assert out["structure_volume"] == pytest.approx(diffuse, rel=5e-4)  # measured 8.8e-5
    assert out["structure_volume"] == pytest.approx(sharp, rel=0.08)  # measured 6.57e-2
    assert out["mass"] == pytest.approx(1.0 - 2.0 * out["structure_volume"], rel=1e-5)


def test_gap_bottom(disc_at_rest):
    _, diag, out = disc_at_rest
    # the disc's lowest point is at y = 0.6 − 0.2 = 0.4
    # nodal: the lowest P2 node with φ ≤ 0 is at y = 13/32 = 0.40625 (+h/10)
    assert out["gap_bottom"] == pytest.approx(13 / 32, abs=1e-12)
    assert abs(out["gap_bottom"] - 0.4) <= H / 2
    # sub-cell (linear on the P2 lattice): measured 0.399704, error 3.0e-4
    assert abs(out["gap_bottom_interp"] - 0.4) < 1e-3
    assert out["gap_bottom_interp"] <= out["gap_bottom"]
    # the nearest wall is the top one: 1 − 0.8 = 0.2; nodal 1 − 25/32 = 0.21875
    assert abs(out["gap_wall"] - 0.2) <= H / 2
    # no structure: nan
    nodal, interp = diag.gap(np.ones_like(diag._phi_nodal()))
    assert math.isnan(nodal) and math.isnan(interp)
    assert math.isnan(diag.gap_to_box(np.ones_like(diag._phi_nodal())))


def test_phi_extrema(disc_at_rest):
    _, _, out = disc_at_rest
    # the farthest node, the corner (1, 0): 1 − tanh((0.781 − 0.2)/δ) = 2.4e-9
    assert 1.0 - 1e-8 < out["phi_max"] <= 1.0
    # the nearest node to the centre has r = 0.0125: tanh((0.0125 − 0.2)/δ) = −0.99788
    assert -1.0 <= out["phi_min"] < -0.997


# --- energies of the resting disc --------------------------------------------------
def test_energies_at_rest(disc_at_rest):
    problem, _, out = disc_at_rest
    assert out["kinetic_energy"] == 0.0
    assert out["velocity_x"] == 0.0 and out["velocity_y"] == 0.0
    # B = I, G_F = 0: ½ ∫ G(φ̂) tr I = ∫ G(φ̂) = G_S ∫ (1 − φ̂)/2 = G_S · structure_volume
    assert out["elastic_energy"] == pytest.approx(BALL.G_S * out["structure_volume"], rel=1e-12)
    # ½ ∫ α (tr B − d) = 0 at B = I; (d/2) ∫ α(φ̂) = α_F ∫ (1 + φ̂)/2 = α_F (|Ω| − vol)
    assert abs(out["relaxation_net"]) < 1e-12
    assert out["relaxation_source"] == pytest.approx(
        BALL.alpha_F * (1.0 - out["structure_volume"]), rel=1e-12
    )
    assert out["relaxation_dissipation"] == pytest.approx(out["relaxation_source"], rel=1e-12)
    assert out["total_energy"] == pytest.approx(
        out["kinetic_energy"] + out["elastic_energy"] + out["interface_energy"], rel=1e-15
    )


def test_interface_energy_of_tanh_disc(disc_at_rest):
    """For W = (φ²−1)²/4 and φ = tanh(s/(√2ε)) across a flat interface,
    (γ/ε) W + (γε/2) |φ'|² = (γ/(2ε)) sech⁴(s/(√2ε)), whose integral over s is
    (γ/(2ε)) √2 ε ∫ sech⁴ = (γ/(2ε)) √2 ε · 4/3 = γ 2√2/3 per unit length of
    interface (= the physical surface tension γ̃, the paper's γ = 3γ̃/(2√2)).
    For a disc the curvature correction vanishes (sech⁴ is even), so the energy
    is γ (2√2/3) 2πR up to exponentially small terms (2e-7 relative here)."""
    _, _, out = disc_at_rest
    sharp = BALL.gamma * (2.0 * math.sqrt(2.0) / 3.0) * 2.0 * math.pi * R
    # measured relative error 2.57e-3 (16×16), 1.9e-4 (32×32): discretisation
    assert out["interface_energy"] == pytest.approx(sharp, rel=5e-3)


# --- falling ball ------------------------------------------------------------------
@pytest.fixture(scope="module")
def falling_ball():
    problem = _make_problem(BALL, _disc)
    diag = Diagnostics(problem)
    start = diag(1e-3)
    rows = []
    for info in time_steps(problem, dt=1e-3, t_end=5e-3 * (1 + 1e-12), control=SubIterationControl()):
        rows.append((info, diag(info.dt)))
    return start, rows


def test_falling_ball_moves_down(falling_ball):
    start, rows = falling_ball
    assert len(rows) == 5
    cy = [start["centroid_y"]] + [o["centroid_y"] for _, o in rows]
    gap = [start["gap_bottom_interp"]] + [o["gap_bottom_interp"] for _, o in rows]
    vy = [o["velocity_y"] for _, o in rows]
    assert all(b < a for a, b in zip(cy, cy[1:]))  # measured drop 7.9e-3 after 5 ms
    assert all(b < a for a, b in zip(gap, gap[1:]))
    assert all(b < a < 0.0 for a, b in zip(vy, vy[1:]))  # measured vy(5 ms) = −3.13
    for info, o in rows:
        # buoyancy and drag only slow the ball: 0 > v_y > −(1 − ρ_F/ρ_S) g t
        assert o["velocity_y"] > -(1.0 - BALL.rho_F / BALL.rho_S) * 1000.0 * info.t
        # the set-up is symmetric in x, the right-diagonal mesh is not: measured drift ≤ 2.6e-6
        assert abs(o["centroid_x"] - 0.5) < 1e-5
        assert o["kinetic_energy"] > 0.0
        assert o["body_force_power"] > 0.0
        assert o["viscous_dissipation"] > 0.0 and o["ch_dissipation"] > 0.0


def test_falling_ball_energy_balance(falling_ball):
    _, rows = falling_ball
    for info, o in rows:
        dE = o["energy_change"]
        assert dE > 0.0  # gravity does more work than is dissipated
        # continuum law: measured residual / ΔE = −8.3, −5.7, −3.4, −2.2, −1.5 %,
        # almost all of it the ∇·v ≠ 0 terms (elastic_divergence_power: the ball's
        # volume shrinks as ∫φ drifts through ∫φ ∇·v, which costs G_S · Δvol)
        assert abs(o["energy_balance_residual"]) < 0.15 * abs(dE)
        # with them: measured |residual| / ΔE ≤ 9.3e-4 (grows from 1.6e-5 at step 1;
        # per-step residual halves with Δt at fixed t, so it is not a time error)
        assert abs(o["energy_balance_residual_discrete"]) < 3e-3 * abs(dE)


@pytest.mark.parametrize("stress", ["B", "B-I"])
def test_resting_stiff_ball_and_the_isotropic_stress(stress):
    """An elastic ball at rest (no gravity, B = I): G(φ)B puts the force ∇G(φ), of size
    G_S/ε across the interface, on the flow, and what the P1 pressure cannot balance of it
    moves the fluid (measured max |v| after 2 steps: 0.91); G(φ)(B − I) has no such force
    (measured 7.2e-5: the capillary stress's own spurious current)."""
    physics = replace(BALL, body_force=(0.0, 0.0), elastic_stress=stress)
    problem = _make_problem(physics, _disc)
    steps = list(time_steps(problem, dt=1e-3, t_end=2e-3 * (1 + 1e-12), control=SubIterationControl()))
    assert [info.status for info in steps] == ["converged", "converged"]
    speed = max_speed(problem)
    if stress == "B":
        assert speed > 0.3
    else:
        assert speed < 1e-3


def test_falling_ball_energy_balance_with_the_stress_b_minus_i():
    """With G(φ)(B − I) the flow does not receive the work of G(φ)I. The continuum balance
    then closes to 8.2e-5 of ΔE (with G B: 3–8 %, the work G_S Δvol of the isotropic part
    as ∫φ drifts); the discrete one, with ∫ G ∇·v in elastic_divergence_power, to 7e-6
    (measured; without that term 3.8e-5)."""
    problem = _make_problem(replace(BALL, elastic_stress="B-I"), _disc)
    diag = Diagnostics(problem)
    diag(1e-3)
    for info in time_steps(problem, dt=1e-3, t_end=3e-3 * (1 + 1e-12), control=SubIterationControl()):
        o = diag(info.dt)
        dE = o["energy_change"]
        assert abs(o["energy_balance_residual"]) < 2e-4 * abs(dE)
        assert abs(o["energy_balance_residual_discrete"]) < 1.5e-5 * abs(dE)


# --- unforced relaxation: energy decay ---------------------------------------------
RELAX = Physics(
    rho_F=1.0, rho_S=2.0, mu_F=0.01, mu_S=0.01, G_F=0.0, G_S=1.0, alpha_F=1.0,
    gamma=0.05, eps=EPS, mobility=1e-3, delta_stab=1e-3, body_force=(0.0, 0.0),
)  # fmt: skip


def _ellipse(x, a=0.28, b=0.14):
    r = ufl.sqrt(((x[0] - 0.5) / a) ** 2 + ((x[1] - 0.5) / b) ** 2)
    return ufl.tanh((r - 1.0) * math.sqrt(a * b) / DELTA)


@pytest.fixture(scope="module")
def relaxing_ellipse():
    problem = _make_problem(RELAX, _ellipse)
    diag = Diagnostics(problem)
    start = diag(1e-2)
    rows = [diag(info.dt) for info in time_steps(
        problem, dt=1e-2, t_end=4e-2 * (1 + 1e-12), control=SubIterationControl(tol=1e-10))]  # fmt: skip
    return start, rows


def test_relaxation_energy_decreases(relaxing_ellipse):
    start, rows = relaxing_ellipse
    assert len(rows) == 4
    energies = [start["total_energy"]] + [o["total_energy"] for o in rows]
    # measured ΔE = −4.7e-5, −1.8e-4, −2.4e-4, −2.4e-4 against E = 0.197
    assert all(b < a for a, b in zip(energies, energies[1:]))
    for o in rows:
        assert o["body_force_power"] == 0.0
        assert o["dissipation"] > 0.0
        assert o["trace_exchange_power"] != 0.0  # ½G'(φ) tr B is off in (m4)


def test_relaxation_energy_balance(relaxing_ellipse):
    _, rows = relaxing_ellipse
    dt = 1e-2
    for o in rows:
        predicted = dt * o["energy_rate"]  # < 0: −Δt (viscous + ch + ½∫α(tr B − d)) + trace exchange
        assert predicted < 0.0
        # the continuum law E^{n+1} − E^n = Δt · energy_rate misses on this mesh
        # (ε = 0.64 h): measured residual / |Δt · energy_rate| = 0.83, 0.69, 0.62, 0.60
        # (0.15-0.35 with ε = 0.08); the energy falls less than the law predicts
        assert 0.0 < o["energy_balance_residual"] < 1.0 * abs(predicted)
        # it is the work of the weakly divergence-free velocity: with the two
        # ∇·v terms the balance closes to measured |res| / |Δt · rate| ≤ 9e-3
        assert abs(o["energy_balance_residual_discrete"]) < 3e-2 * abs(predicted)
        # ... so that work is what separates the two residuals (measured to ≤ 1.5 %)
        assert o["energy_balance_residual"] == pytest.approx(dt * o["divergence_power"], rel=0.05)


def test_two_phase_flow_without_elasticity():
    """G_F = G_S = 0: B ≡ I is not solved for; no elastic energy, no trace exchange,
    the relaxation terms cancel (½ ∫ α (tr I − d) = 0)."""
    from dataclasses import replace

    problem = _make_problem(replace(BALL, G_S=0.0), _disc)
    out = Diagnostics(problem)(1e-3)
    assert out["elastic_energy"] == 0.0
    assert out["trace_exchange_power"] == 0.0
    assert abs(out["relaxation_net"]) < 1e-12


def test_lattice_neighbour_pairs():
    import basix

    for cell, degree, expected in (
        (basix.CellType.triangle, 1, 3),  # the three edges
        (basix.CellType.triangle, 2, 9),  # the edges of 4 sub-triangles
        (basix.CellType.tetrahedron, 2, 24),  # 12 vertex–midpoint + 12 octahedron edges
        (basix.CellType.quadrilateral, 2, 12),  # the edges of a 2×2 grid
    ):
        pts = basix.create_element(basix.ElementFamily.P, cell, degree).points
        simplex = cell in (basix.CellType.triangle, basix.CellType.tetrahedron)
        pairs = _lattice_neighbour_pairs(np.asarray(pts), degree, simplex)
        assert len(pairs) == expected
        # neighbours are a lattice step apart
        dist = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
        assert dist.max() <= math.sqrt(2.0) / degree + 1e-12


def _diagnostics_on_ranks() -> dict:
    """The falling ball's diagnostics at the start and after 2 steps, run under
    ``mpiexec`` by the test below: the rows and whether every rank has the same."""
    problem = _make_problem(BALL, _disc)
    diag = Diagnostics(problem)
    rows = [diag(1e-3)]
    for info in time_steps(problem, dt=1e-3, t_end=2e-3 * (1 + 1e-12), control=SubIterationControl()):
        rows.append(diag(info.dt))
    per_rank = MPI.COMM_WORLD.allgather(rows)
    return {"same_on_ranks": all(r == per_rank[0] for r in per_rank), "rows": rows}


@pytest.mark.mpi
def test_mpi_matches_serial(mpi_runner, falling_ball):
    """Under ``mpiexec -n 2`` every rank gets the same dict, equal to the serial one
    (measured: relative differences ≤ 1e-10 except the small differences of large
    numbers: energy_balance_residual_discrete 6e-9 — from the parallel solves within
    the sub-iteration tolerance; the gaps agree exactly)."""
    result = mpi_runner(_diagnostics_on_ranks)
    assert result["same_on_ranks"]
    start, rows = falling_ball
    serial = [start] + [o for _, o in rows[:2]]
    for par, ser in zip(result["rows"], serial, strict=True):
        assert par.keys() == ser.keys()
        for key in ("gap_bottom", "gap_bottom_interp", "gap_wall"):
            assert par[key] == pytest.approx(ser[key], rel=1e-12)
        floor = 1e-9 * max(1.0, abs(ser["total_energy"]))
        for key in ser:
            assert par[key] == pytest.approx(ser[key], rel=1e-7, abs=floor)
