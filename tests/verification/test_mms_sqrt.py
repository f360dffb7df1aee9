"""Example 1 with the square-root conformation (``physics.conformation = "sqrt"``,
B = b·b): the shipped cases ``mms-case1`` and ``mms-case2`` run through
:mod:`diffuse_fsi.mms` as in ``test_mms_rates.py``.

Example 1's B_ref is indefinite and vanishes at t = 0, so it has no square root; the
runs use ``manufactured.solution = "example1-spd"``, the same fields with
B = I + B_ref (positive definite for t ∈ [0, 1]; the elastic stress G(φ)(B − I) is
Example 1's). On this solution the purely elastic Case 2 (μ_S = 0, G ≈ I) couples v
and B far more strongly than on B_ref ≈ 0: at level 2 the plain fixed point reaches
``max_iter`` = 50 at step 10 *in either form*; Aitken relaxation converges every step
(6.3 sweeps per step, both forms), so Case 2 runs with it.

e_B is the relative L² error of B = b·b (comparable with the B form), e_b that of b,
e_p the absolute L² error of p (p_ref = 0).
"""

from __future__ import annotations

import pytest
from conftest import assert_levels_match
from mpi4py import MPI

from diffuse_fsi import load_case
from diffuse_fsi.mms import observed_rates, run_level

SQRT = ["physics.conformation=sqrt", "manufactured.solution=example1-spd"]
EXTRA = {"mms-case1": [], "mms-case2": ["subiterations.acceleration=aitken"]}
SQRT_CASES = {name: load_case(name, SQRT + extra) for name, extra in EXTRA.items()}
KEYS = ("e_v", "e_B", "e_phi", "e_p", "e_b")


@pytest.fixture(scope="module")
def sqrt_results():
    return {name: [run_level(case, lv, MPI.COMM_SELF) for lv in (1, 2)] for name, case in SQRT_CASES.items()}


#: measured level-2 errors (serial, MUMPS)
LEVEL2 = {
    "mms-case1": {"e_v": 3.358960e-03, "e_B": 8.786179e-04, "e_phi": 1.562344e-03, "e_p": 4.696904e-04,
                  "e_b": 4.456331e-04},
    "mms-case2": {"e_v": 3.494513e-03, "e_B": 1.344476e-03, "e_phi": 1.532994e-03, "e_p": 7.635622e-04,
                  "e_b": 6.611825e-04},
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(SQRT_CASES))
def test_sqrt_conformation_is_second_order(sqrt_results, name):
    """Rates between levels 1 and 2 ≥ 1.9 for v, B = b·b, φ, p and b (measured
    1.99–2.08), every step converged, and the level-2 errors as measured."""
    results = sqrt_results[name]
    for key in KEYS:
        rate = observed_rates(results, key)[-1]
        assert 1.9 <= rate <= 2.3, f"{name} {key}: rate {rate}"
    for r in results:
        assert r.statuses == {"converged": r.steps}, r.statuses
    for key, value in LEVEL2[name].items():
        assert getattr(results[1], key) == pytest.approx(value, rel=1e-5), key


@pytest.mark.parametrize("name", sorted(SQRT_CASES))
def test_sqrt_and_B_forms_agree(sqrt_results, name):
    """The B form on the same solution, level 1: the errors of v and φ agree to 2 %
    (measured ≤ 0.6 %), of p to 15 % (measured: the square root's is 5.5 % (Case 1) and
    11 % (Case 2) larger); e_B of the square root is 12 % (Case 1) and 2.5 % (Case 2)
    smaller; the sweeps per step: 6.88 in both forms (Case 1), 6.75 against 7.25 (Case 2)."""
    case = load_case(name, ["manufactured.solution=example1-spd", *EXTRA[name]])
    assert case.physics.conformation == "B"
    B_form = run_level(case, 1, MPI.COMM_SELF)
    root = sqrt_results[name][0]
    for key, rel in (("e_v", 0.02), ("e_phi", 0.02), ("e_p", 0.15)):
        assert getattr(root, key) == pytest.approx(getattr(B_form, key), rel=rel), key
    assert 0.8 * B_form.e_B < root.e_B < B_form.e_B
    assert root.subiterations_mean <= B_form.subiterations_mean + 0.25


def test_streamline_stabilisation_of_the_square_root_is_consistent(sqrt_results):
    """``stabilisation.supg_B = 1`` (the shipped cases use it) tests the strong
    residual of the b equation minus f_b: the rates stay ≥ 1.9 on levels 1–2 and the
    level-2 errors within 1e-3 relative of the plain square-root form's (measured
    ≤ 3e-5). (With the B form's f_B in its place the level-2 e_B triples and its rate
    drops to 1.2.)"""
    case = load_case("mms-case1", SQRT + ["stabilisation.supg_B=1.0"])
    results = [run_level(case, lv, MPI.COMM_SELF) for lv in (1, 2)]
    for key in KEYS:
        rate = observed_rates(results, key)[-1]
        assert 1.9 <= rate <= 2.3, f"{key}: rate {rate}"
        plain = getattr(sqrt_results["mms-case1"][1], key)
        assert abs(getattr(results[1], key) - plain) <= 1e-3 * plain, key


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SQRT_CASES))
def test_sqrt_conformation_rates_on_levels_2_and_3(name):
    """Levels 2 → 3 (40×40 cells, 32 steps; 1.5–2 min per case): rates ≥ 1.9 for every
    field (measured 1.99–2.08; docs/validation/example1.md)."""
    results = [run_level(SQRT_CASES[name], lv, MPI.COMM_SELF) for lv in (2, 3)]
    for key in KEYS:
        rate = observed_rates(results, key)[-1]
        assert 1.9 <= rate <= 2.3, f"{name} {key}: rate {rate}"
    for r in results:
        assert r.statuses == {"converged": r.steps}, r.statuses


def _level1_on_ranks() -> dict[str, list[dict]]:
    """Level 1 of both cases with the square root (run under ``mpiexec`` by the test below)."""
    return {name: [run_level(load_case(name, SQRT + EXTRA[name]), 1).summary()] for name in EXTRA}


@pytest.mark.mpi
def test_sqrt_conformation_mpi_matches_serial(sqrt_results, mpi_runner):
    """Level 1 of both cases on 2 ranks: the serial errors to relative 1e-8, the same sweeps."""
    parallel = mpi_runner(_level1_on_ranks)
    assert_levels_match(parallel, sqrt_results, KEYS)
