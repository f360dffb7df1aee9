"""Example 1 (docs/validation/example1.md): observed rates on cheap levels, and the
same study under MPI.

The full study (levels 0–3, both cases) runs from the CLI:
``diffuse-fsi convergence mms-case1`` / ``mms-case2``.
"""

from __future__ import annotations


import pytest
from conftest import assert_levels_match
from mpi4py import MPI

from diffuse_fsi import load_case
from diffuse_fsi.mms import observed_rates, run_level

#: the paper's two cases, as shipped case files (``[manufactured] solution = "example1"``)
MMS_CASES = {name: load_case(name) for name in ("mms-case1", "mms-case2")}
LEVELS = (0, 1, 2)
KEYS = ("e_v", "e_B", "e_phi")


@pytest.fixture(scope="module")
def serial_results():
    return {name: [run_level(case, lv, MPI.COMM_SELF) for lv in LEVELS] for name, case in MMS_CASES.items()}


@pytest.mark.parametrize("name", sorted(MMS_CASES))
def test_second_order(serial_results, name):
    """Rates between levels 1 and 2 are >= 1.7 for e_v, e_B, e_phi (measured: 1.99-2.02)."""
    results = serial_results[name]
    for key in KEYS:
        rates = observed_rates(results, key)
        assert rates[-1] >= 1.7, f"{name} {key}: rates {rates}"
        assert rates[-1] <= 2.3, f"{name} {key}: rates {rates} (super-convergence would hint at a bug)"
    for r in results:
        assert r.statuses == {"converged": r.steps}, r.statuses


@pytest.mark.parametrize("name", sorted(MMS_CASES))
def test_error_regression(serial_results, name):
    """Level-2 errors against values measured at commit time (rtol 1e-6)."""
    expected = {
        "mms-case1": {"e_v": 3.3879065e-03, "e_B": 2.4732709e-03, "e_phi": 1.5721861e-03},
        "mms-case2": {"e_v": 3.5098482e-03, "e_B": 3.3689370e-03, "e_phi": 1.5576553e-03},
    }[name]
    r = serial_results[name][2]
    for key, value in expected.items():
        assert getattr(r, key) == pytest.approx(value, rel=1e-6), key


def test_capped_quadrature_keeps_the_errors(serial_results):
    """discretisation.quadrature_degree = 4 (the 2p rule of P2; UFL estimates 5-8
    for these integrands): the level-1 and -2 errors of Case 1 move by < 1e-4
    relative (measured levels 1-3: ≤ 6e-6; the step's assembly is 17 % cheaper)."""
    case = load_case("mms-case1", ["discretisation.quadrature_degree=4"])
    assert case.discretisation.quadrature_degree == 4
    for lv in (1, 2):
        capped = run_level(case, lv, MPI.COMM_SELF)
        estimated = serial_results["mms-case1"][lv]
        for key in KEYS:
            assert getattr(capped, key) == pytest.approx(getattr(estimated, key), rel=1e-4), (lv, key)


def _levels_on_ranks(levels: list[int]) -> dict[str, list[dict]]:
    """Both cases' level summaries (run under ``mpiexec`` by the test below)."""
    return {name: [run_level(load_case(name), lv).summary() for lv in levels] for name in ("mms-case1", "mms-case2")}


@pytest.mark.mpi
def test_mpi_matches_serial(serial_results, mpi_runner):
    """The same study on 2 ranks gives the serial errors to relative 1e-8 and the same sub-iteration counts."""
    parallel = mpi_runner(_levels_on_ranks, levels=list(LEVELS))
    assert_levels_match(parallel, serial_results, KEYS)


# --- the same study with every stabilisation on (consistent: the rates stay) -----
from dataclasses import replace  # noqa: E402

from diffuse_fsi.parameters import Stabilisation, SubIterationControl  # noqa: E402

# every term on: the transient τ_B, τ_φ, τ_M and grad–div are O(Δt), O(h²/ν) and
# O(h|v|/μ) in this viscous regime
STABILISED = Stabilisation(supg_B=1.0, supg_phi=1.0, supg_ns=1.0, grad_div=0.5)


@pytest.fixture(scope="module")
def stabilised_results():
    out = {}
    for name, case in MMS_CASES.items():
        case = replace(case, stabilisation=STABILISED, subiterations=SubIterationControl(acceleration="aitken"))
        out[name] = [run_level(case, lv, MPI.COMM_SELF) for lv in LEVELS]
    return out


@pytest.mark.parametrize("name", sorted(MMS_CASES))
def test_stabilised_scheme_keeps_second_order(serial_results, stabilised_results, name):
    """SUPG of B, of φ and of the momentum equation, grad–div and the elastic
    Jacobian vanish on the exact solution: the rates stay second order (measured 1.99–2.02
    on levels 1–2) and the level-2 errors stay within 5 % of the plain scheme's
    (measured: within 3.6e-4 relative; this flow is viscous-dominated, so every
    term is small); Aitken relaxation converges every step."""
    for key in KEYS:
        rates = observed_rates(stabilised_results[name], key)
        assert 1.7 <= rates[-1] <= 2.3, f"{name} {key}: rates {rates}"
        plain = getattr(serial_results[name][2], key)
        stab = getattr(stabilised_results[name][2], key)
        assert abs(stab - plain) <= 0.05 * plain, f"{name} {key}: {stab} vs {plain}"
    for r in stabilised_results[name]:
        assert r.statuses == {"converged": r.steps}, r.statuses


@pytest.mark.parametrize("name", sorted(MMS_CASES))
def test_damped_B_extrapolation_keeps_second_order(serial_results, name):
    """``B_extrapolation = "damped"`` changes B^{n+1} by O(z²) (z = α Δt/(2G)), except
    where G(φ) → 0 (Case 2 has G_F = 0), where it is the L-stable limit. Measured
    rates on levels 1–2: case 1 2.00 (e_B), case 2 1.96 (e_B); level-2 e_B against
    the paper's extrapolation: case 1 −0.3 %, case 2 +32 % (the fluid part of Case 2,
    G = 0, is where B^{n+1} is no longer the Crank–Nicolson value)."""
    case = replace(MMS_CASES[name], stabilisation=Stabilisation(B_extrapolation="damped"))
    results = [run_level(case, lv, MPI.COMM_SELF) for lv in LEVELS]
    for key in KEYS:
        rates = observed_rates(results, key)
        assert 1.8 <= rates[-1] <= 2.3, f"{name} {key}: rates {rates}"
    plain = getattr(serial_results[name][2], "e_v")
    assert abs(results[2].e_v - plain) <= 0.05 * plain


def test_stress_b_minus_i_keeps_second_order(serial_results):
    """``physics.elastic_stress = "B-I"``: G(φ)(B − I) in (m1), the forcing built with the
    same form (the manufactured pressure is then p − G(φ) of the paper's form, up to its
    mean). Measured rates on levels 1–2: 1.99–2.02, as with G(φ)B; level-2 errors equal to
    the paper's form's to 5e-7 relative (the smooth ∇G(φ) of Example 1 is resolved). Case 1
    (G_F > 0 and G_S > 0); Case 2 measured alike (``diffuse-fsi convergence mms-case2 --set
    physics.elastic_stress='"B-I"'``)."""
    name = "mms-case1"
    case = load_case(name, ['physics.elastic_stress="B-I"'])
    assert case.physics.elastic_stress == "B-I"
    results = [run_level(case, lv, MPI.COMM_SELF) for lv in LEVELS]
    for key in KEYS:
        rates = observed_rates(results, key)
        assert 1.8 <= rates[-1] <= 2.3, f"{name} {key}: rates {rates}"
        plain = getattr(serial_results[name][2], key)
        assert getattr(results[2], key) == pytest.approx(plain, rel=1e-5), key


@pytest.mark.parametrize("name", sorted(MMS_CASES))
def test_frozen_operators_reach_the_same_fixed_point(serial_results, name):
    """``subiterations.operators = "frozen"``: operators factorised once per step, the
    later sweeps defect corrections with the current residual. The converged steps
    solve the same equations (to the stopping tolerance 1e-8), so the errors agree
    with the plain scheme's; measured: to ≤ 6e-10 relative on levels 1–3 with the
    same mean sweep counts, at 2.7× less cost per step at level 2 (bench/step_cost.py)."""
    case = MMS_CASES[name]
    case = replace(case, subiterations=replace(case.subiterations, operators="frozen"))
    for lv, plain in zip(LEVELS, serial_results[name]):
        r = run_level(case, lv, MPI.COMM_SELF)
        assert r.statuses == {"converged": r.steps}, r.statuses
        for key in KEYS:
            assert getattr(r, key) == pytest.approx(getattr(plain, key), rel=1e-7), (lv, key)
        assert abs(r.subiterations_mean - plain.subiterations_mean) <= 0.5, (lv, r.subiterations_mean)


def test_exact_sweeps_of_some_subproblems_keep_the_others_frozen():
    """``use_frozen_operators(False, ["navier_stokes"])`` (the scheme's exact retry with
    ``exact_subproblems``): Navier–Stokes is assembled and factorised at every sweep,
    Cahn–Hilliard and B keep the factors of the step's first sweep; the step converges
    to the same fixed point as with every operator exact."""
    from diffuse_fsi.mms import build_level_problem
    from diffuse_fsi.scheme import fixed_point

    base = MMS_CASES["mms-case1"]
    control = replace(base.subiterations, operators="frozen", refresh_ratio=0.0)
    results = {}
    for exact in (["navier_stokes"], None):
        problem, dt = build_level_problem(replace(base, subiterations=control), 0, MPI.COMM_SELF)
        problem.prepare_step(0.0, dt)
        problem.use_frozen_operators(False, exact)
        result = fixed_point(problem, control)
        assert result.status == "converged"
        counts = {s.name: s.counts["exact"] for s in problem.solvers()}
        if exact is None:
            assert set(counts.values()) == {result.iterations}, counts
        else:
            assert counts == {"cahn_hilliard": 1, "elastic_tensor": 1, "navier_stokes": result.iterations}, counts
        problem.use_frozen_operators(True, exact)
        assert all(s.frozen for s in problem.solvers())
        results[repr(exact)] = problem.ns["new"].x.array.copy()
    a, b = results.values()
    assert abs(a - b).max() <= 1e-6 * abs(b).max()


def test_one_path_from_a_manufactured_case_to_its_levels():
    """Example 1 is case data: the shipped files name the exact solution, every key of
    the case reaches the level problems (here the increment floor and the mesh), and
    the names a case may use are the solutions that exist."""
    from diffuse_fsi.config import MANUFACTURED_SOLUTIONS, ConfigError
    from diffuse_fsi.mms import build_level_problem, level_case
    from diffuse_fsi.solutions import SOLUTIONS

    assert set(MANUFACTURED_SOLUTIONS) == set(SOLUTIONS)
    case = load_case("mms-case1", ["subiterations.increment_floor=1e-3"])
    lv2 = level_case(case, 2)
    assert (lv2.domain.cells, lv2.time.dt, lv2.physics.eps) == ((20, 20), 0.05, 0.2)
    problem, dt = build_level_problem(case, 1, MPI.COMM_SELF)
    assert (dt, problem.increment_floor, problem.mesh.topology.index_map(2).size_global) == (0.1, 1e-3, 200)
    with pytest.raises(ConfigError, match="manufactured.solution: unknown solution 'example9'"):
        load_case("mms-case1", ["manufactured.solution=example9"])
    with pytest.raises(ConfigError, match="every wall takes v = v_ref"):
        load_case("mms-case1", ["boundary.top.velocity=[1.0, 0.0]"])
