"""The step controller (diffuse_fsi.scheme.StepController) alone, without a problem.

Each test plays the time loop's part by hand: ``attempt_plan(next_dt(...))`` begins a
step, ``on_failure(result)`` answers a failed attempt with the next one (or None),
``on_success(result)`` ends the step. The results are bare FixedPointResult records:
only their status and sweep count matter to the controller.
"""

from __future__ import annotations

import math
import random

import pytest

from diffuse_fsi.parameters import SubIterationControl
from diffuse_fsi.scheme import (
    CONVERGED,
    DIVERGED,
    MAX_ITER,
    Attempt,
    ControllerState,
    FixedPointResult,
    StepController,
)


def result(status: str = CONVERGED, sweeps: int = 3) -> FixedPointResult:
    return FixedPointResult(status, sweeps)


def step(ctl: StepController, *failures: str, sweeps: int = 3, limit: float = math.inf) -> list[Attempt]:
    """One step whose attempts fail with ``failures`` (in order) and whose next attempt
    converges in ``sweeps`` sweeps; every attempt made."""
    attempts = [ctl.attempt_plan(ctl.next_dt(limit))]
    for status in failures:
        following = ctl.on_failure(result(status, 12))
        assert following is not None, f"the controller gave up after {attempts}"
        attempts.append(following)
    ctl.on_success(result(CONVERGED, sweeps))
    return attempts


CUTS = SubIterationControl(cut_steps=True, max_cuts=3)


def test_a_fresh_controller_is_at_the_nominal_dt():
    ctl = StepController(CUTS, 0.1)
    assert ctl.state == ControllerState(0.1, 0, 0, 0, False)
    assert ctl.next_dt() == 0.1 and ctl.attempt is None


@pytest.mark.parametrize("dt", [0.0, -1.0])
def test_a_non_positive_dt_is_rejected(dt):
    with pytest.raises(ValueError, match="dt must be > 0"):
        StepController(CUTS, dt)


# --- cuts ------------------------------------------------------------------------
def test_a_cut_halves_dt_and_is_counted():
    ctl = StepController(CUTS, 0.1)
    first = ctl.attempt_plan(0.1)
    assert (first.dt, first.cuts, first.exact, first.warm, first.sweeps) == (0.1, 0, False, False, "exact")
    half = ctl.on_failure(result(MAX_ITER, 50))
    quarter = ctl.on_failure(result(DIVERGED, 7))
    assert (half.dt, half.cuts) == (0.05, 1) and (quarter.dt, quarter.cuts) == (0.025, 2)
    assert not half.warm and not quarter.warm  # a cut starts from the prediction
    assert ctl.attempt is quarter
    # grow_after = 0: the cut lasts one step
    ctl.on_success(result())
    assert ctl.next_dt() == 0.1 and ctl.state.next_dt == 0.1
    assert step(ctl)[0].cuts == 0  # the cuts are counted per step


def test_max_cuts_exhausted_fails_the_step():
    ctl = StepController(SubIterationControl(cut_steps=True, max_cuts=2), 0.1)
    attempts = step(ctl, DIVERGED, DIVERGED)
    assert [a.dt for a in attempts] == [0.1, 0.05, 0.025]
    ctl.attempt_plan(0.1)
    ctl.on_failure(result(DIVERGED))
    ctl.on_failure(result(DIVERGED))
    assert ctl.on_failure(result(DIVERGED)) is None  # the third cut is not made
    assert ctl.attempt.dt == 0.025 and ctl.attempt.cuts == 2  # the attempt that failed last
    # without cut_steps the first failure fails the step
    plain = StepController(SubIterationControl(cut_steps=False), 0.1)
    plain.attempt_plan(0.1)
    assert plain.on_failure(result(MAX_ITER)) is None


# --- growth with back-off ----------------------------------------------------------
GROW = SubIterationControl(cut_steps=True, grow_after=2, grow_iterations=8, grow_backoff=0)


def test_a_cut_dt_is_kept_and_grows_back_after_K_easy_steps_never_beyond_nominal():
    ctl = StepController(GROW, 0.1)
    step(ctl, DIVERGED, DIVERGED)  # accepted at 0.025
    assert ctl.state == ControllerState(0.025, 0, 0, 0, False)
    dts, grew = [], []
    for _ in range(10):
        dts.append(step(ctl)[0].dt)
        grew.append(ctl.state.grew)
    # two easy steps at each level, then the doubling (tested by the next step)
    assert dts == [0.025, 0.025, 0.05, 0.05] + [0.1] * 6
    assert grew == [False, True, False, True] + [False] * 6
    assert ctl.state.next_dt == 0.1 and ctl.state.easy_steps == 6  # counted, but nothing to grow
    # a 0.075 start doubles to the nominal 0.1, not to 0.15
    odd = StepController(GROW, 0.1, ControllerState(next_dt=0.075))
    assert [step(odd)[0].dt for _ in range(4)] == [0.075, 0.075, 0.1, 0.1]


def test_a_slow_step_resets_the_easy_count():
    ctl = StepController(GROW, 0.1, ControllerState(next_dt=0.025))
    step(ctl)
    assert ctl.state.easy_steps == 1
    step(ctl, sweeps=GROW.grow_iterations + 1)
    assert ctl.state.easy_steps == 0 and ctl.next_dt() == 0.025
    step(ctl, sweeps=GROW.grow_iterations)  # at most grow_iterations: easy
    assert ctl.state.easy_steps == 1


def test_backoff_doubles_the_wait_after_a_doubled_dt_is_cut_and_resets_when_it_passes():
    control = SubIterationControl(cut_steps=True, grow_after=1, grow_iterations=8, grow_backoff=2)
    ctl = StepController(control, 0.1, ControllerState(next_dt=0.025))
    waits = []
    for _ in range(3):  # each doubled Δt is cut at its first step
        easy = 0
        while not ctl.state.grew:
            step(ctl)
            easy += 1
        waits.append(easy)
        assert ctl.next_dt() == 0.05
        attempts = step(ctl, DIVERGED)
        assert attempts[-1].dt == 0.025 and ctl.next_dt() == 0.025
    assert waits == [1, 2, 4]  # grow_after · 2**backoff
    assert ctl.state.grow_backoff == 2  # capped at control.grow_backoff (a third cut: still 2)
    for _ in range(4):
        step(ctl)
    assert ctl.state.grew and ctl.next_dt() == 0.05
    step(ctl)  # the doubled Δt passes: the wait resets, and this easy step is the one
    assert ctl.state.grow_backoff == 0  # (grow_after · 2**0) that doubles it again
    assert ctl.state.grew and ctl.next_dt() == 0.1


# --- exact retry and hold -------------------------------------------------------------
FROZEN = SubIterationControl(
    cut_steps=True, operators="frozen", exact_after=2, exact_hold=3, grow_iterations=8
)


def test_a_failed_frozen_attempt_is_retried_exactly_at_the_same_dt():
    ctl = StepController(FROZEN, 0.1)
    first = ctl.attempt_plan(0.1)
    assert first.sweeps == "frozen" and not first.exact
    retry = ctl.on_failure(result(MAX_ITER, 50))
    assert (retry.dt, retry.cuts, retry.exact_retry, retry.exact, retry.sweeps) == (
        0.1,
        0,
        True,
        True,
        "exact",
    )
    assert retry.warm  # a frozen attempt that ran out of sweeps is continued from its last iterate
    cut = ctl.on_failure(result(MAX_ITER, 50))  # the exact retry failed too: now Δt is cut
    assert (cut.dt, cut.cuts, cut.exact, cut.warm, cut.sweeps) == (0.05, 1, True, False, "exact")
    ctl.on_success(result())
    assert ctl.state.exact_streak == 1
    # a diverged frozen attempt is retried from the prediction
    ctl.attempt_plan(0.1)
    assert not ctl.on_failure(result(DIVERGED)).warm
    # without the problem's switch (or with current operators) there is no retry: a cut
    for no_switch in (StepController(FROZEN, 0.1, exact_fallback=False),
                      StepController(SubIterationControl(cut_steps=True), 0.1)):  # fmt: skip
        no_switch.attempt_plan(0.1)
        following = no_switch.on_failure(result(MAX_ITER))
        assert following.dt == 0.05 and not following.exact


def test_exact_sweeps_are_held_after_exact_after_steps_and_probed_every_exact_hold_plus_one():
    """exact_after = 2, exact_hold = 3: two retried steps, then three held, one probe
    (which fails and is retried), three held, one probe, ..."""
    ctl = StepController(FROZEN, 0.1)
    held, streaks = [], []
    for _ in range(10):
        first = ctl.attempt_plan(0.1)
        held.append(first.held)
        if not first.held:  # frozen sweeps fail, the exact retry converges
            assert ctl.on_failure(result(DIVERGED)).exact_retry
        else:
            assert first.exact and first.sweeps == "exact"
        ctl.on_success(result())
        streaks.append(ctl.state.exact_streak)
    assert held == [False, False, True, True, True, False, True, True, True, False]
    assert streaks == list(range(1, 11))
    # a held step that fails is cut at once (it is exact already)
    assert ctl.attempt_plan(0.1).held
    cut = ctl.on_failure(result(MAX_ITER))
    assert (cut.dt, cut.held, cut.exact_retry) == (0.05, True, False)
    # a probe converging easily on frozen sweeps ends the streak
    ctl.on_success(result())
    while ctl.attempt_plan(0.1).held:
        ctl.on_success(result())
    ctl.on_success(result(sweeps=FROZEN.grow_iterations))
    assert ctl.state.exact_streak == 0 and not ctl.attempt_plan(0.1).held
    # exact_after = 0: never held
    never = StepController(
        SubIterationControl(operators="frozen", exact_after=0), 0.1, ControllerState(exact_streak=9)
    )
    assert not never.attempt_plan(0.1).held


def test_a_slow_frozen_step_does_not_end_the_streak():
    """A frozen step that converges in more than grow_iterations sweeps keeps a streak
    below exact_after (does not extend it), and continues the hold as a probe."""
    control = SubIterationControl(
        cut_steps=True, operators="frozen", exact_after=2, exact_hold=2, grow_iterations=8
    )
    ctl = StepController(control, 0.1)
    slow = control.grow_iterations + 1
    step(ctl, DIVERGED)  # retried exactly
    step(ctl, sweeps=slow)  # frozen, slow: the streak stays at 1
    assert ctl.state.exact_streak == 1
    step(ctl, DIVERGED)
    assert ctl.state.exact_streak == 2
    assert step(ctl)[0].held and step(ctl)[0].held  # exact_hold = 2 held steps
    probe = step(ctl, sweeps=slow)[0]  # the probe converges slowly on frozen sweeps
    assert not probe.held and ctl.state.exact_streak == 5  # and keeps the hold
    assert step(ctl)[0].held and step(ctl)[0].held
    probe = step(ctl, sweeps=control.grow_iterations)[0]  # this probe converges easily
    assert not probe.held and ctl.state.exact_streak == 0
    # a fast frozen step below exact_after ends the streak too
    step(ctl, DIVERGED)
    step(ctl, sweeps=3)
    assert ctl.state.exact_streak == 0


# --- state and caps --------------------------------------------------------------------
def scripted(ctl: StepController, k: int, rng_seed: int) -> tuple:
    """Step k of a fixed script: frozen attempts fail on some steps, Δt above a
    step-dependent threshold fails, sweep counts vary (easy or slow)."""
    rng = random.Random(rng_seed * 1000 + k)
    frozen_bad, dt_ok, sweeps = (
        rng.random() < 0.4,
        rng.choice([0.1, 0.05, 0.03, 0.01]),
        rng.choice([3, 8, 9, 20]),
    )
    attempt = ctl.attempt_plan(ctl.next_dt(rng.choice([math.inf] * 4 + [0.04])))
    trace = [attempt]
    while (attempt.sweeps == "frozen" and frozen_bad) or attempt.dt > dt_ok * (1 + 1e-12):
        attempt = ctl.on_failure(result(rng.choice([MAX_ITER, DIVERGED])))
        if attempt is None:
            return tuple(trace), "failed", ctl.state
        trace.append(attempt)
    ctl.on_success(result(CONVERGED, sweeps))
    return tuple(trace), "accepted", ctl.state


@pytest.mark.parametrize("seed", range(4))
def test_a_controller_built_from_the_state_continues_identically(seed):
    """Restarting from ``state`` after any step gives the uninterrupted sequence of
    attempts and states (what checkpoints, restarts and remeshes rely on)."""
    control = SubIterationControl(cut_steps=True, max_cuts=6, grow_after=2, grow_iterations=8, grow_backoff=3,
                                  operators="frozen", exact_after=2, exact_hold=3)  # fmt: skip
    steps = 60
    ctl = StepController(control, 0.1)
    full, states = [], []
    for k in range(steps):
        full.append(scripted(ctl, k, seed))
        states.append(ctl.state)
    assert {a.held for trace, _, _ in full for a in trace} == {True, False}  # the script exercises
    assert any(s.grew for s in states) and any(s.grow_backoff for s in states)  # every machine
    for k in (0, 7, 23, 41):
        again = StepController(control, 0.1, states[k])
        assert again.state == states[k]
        assert [scripted(again, j, seed) for j in range(k + 1, steps)] == full[k + 1 :]


def test_dt_limit_caps_the_step_without_changing_the_state():
    ctl = StepController(GROW, 0.1, ControllerState(next_dt=0.05, easy_steps=1))
    before = ctl.state
    assert ctl.next_dt(0.03) == 0.03 and ctl.next_dt(1.0) == 0.05 and ctl.next_dt(1.0, 0.02) == 0.02
    assert ctl.state == before
    attempt = step(ctl, limit=0.03)[0]  # an easy step at the capped Δt
    assert attempt.dt == 0.03
    # the cap did not become the controller's Δt: the count goes on and 0.05 doubles
    assert ctl.state == ControllerState(0.1, 0, 0, 0, True)


def test_without_growth_a_restart_starts_at_the_nominal_dt():
    """grow_after = 0 returns to the nominal Δt after a cut; a controller built from a
    state whose next_dt is smaller (a checkpoint of a run with growth on) starts there
    too, as the uninterrupted run would."""
    ctl = StepController(CUTS, 0.1, ControllerState(next_dt=0.025, easy_steps=2))
    assert ctl.next_dt() == 0.1
    assert [a.dt for a in step(ctl, DIVERGED)] == [0.1, 0.05]
    assert ctl.next_dt() == 0.1 and ctl.state.next_dt == 0.1
    grow = SubIterationControl(cut_steps=True, max_cuts=3, grow_after=2)
    assert StepController(grow, 0.1, ControllerState(next_dt=0.025)).next_dt() == 0.025
