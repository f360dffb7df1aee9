"""Algorithm 1's loops (diffuse_fsi.scheme) driven by cheap fake problems.

A fake implements the CoupledProblem protocol on a few scalars, one per field
("v", "phi", "B"). Per step it solves x' = 1 (so that x^n = t^n when every step is
accepted once); a sweep is the affine contraction

    x_{κ+1} = x* + rate (x_κ − x*),      x* = x^n + Δt,

started from the prediction x_(0) = x^n (+ ``offset``), so the relative increments
|x_{κ+1} − x_κ| / |x_{κ+1}| fall geometrically at ``rate`` (or grow, rate > 1).
A ``floor`` adds an alternating perturbation of that relative size to each sweep
(round-off noise: the increments stagnate there).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import replace

import pytest

from diffuse_fsi.parameters import SubIterationControl
from diffuse_fsi.scheme import (
    CONVERGED,
    DIVERGED,
    MAX_ITER,
    STALLED,
    SubIterationError,
    SweepError,
    fixed_point,
    time_steps,
)


class FakeProblem:
    def __init__(
        self,
        rates: dict[str, float] | Callable[[float], dict[str, float]],
        *,
        offset: float = 0.0,
        floor: float = 0.0,
        x0: float = 1.0,
        relative: bool = True,
        log_calls: bool = False,
    ) -> None:
        self._rates = rates
        self.offset = offset
        self.floor = floor
        self.relative = relative
        self.names = list(rates(1.0) if callable(rates) else rates)
        self.x_n = {k: x0 for k in self.names}
        self.prev = dict(self.x_n)
        self.new = dict(self.x_n)
        self.calls: list[str] = []
        self.log_calls = log_calls
        self.prepared: list[tuple[float, float]] = []
        self.finished = 0
        self.sweep = 0

    def _log(self, what: str) -> None:
        if self.log_calls:
            self.calls.append(what)

    # --- the protocol ---------------------------------------------------------
    def prepare_step(self, t_n: float, dt: float) -> None:
        self._log("prepare_step")
        self.prepared.append((t_n, dt))
        self.dt = dt
        self.rates = self._rates(dt) if callable(self._rates) else self._rates

    def predict(self) -> None:
        self._log("predict")
        self.new = {k: self.x_n[k] + self.offset for k in self.names}
        self.sweep = 0

    def store_iterate(self) -> None:
        self._log("store_iterate")
        self.prev = dict(self.new)

    def substeps(self):
        return [(name, self._solver(name)) for name in self.names]

    def _solver(self, name: str) -> Callable[[], None]:
        def solve() -> None:
            self._log(name)
            target = self.x_n[name] + self.dt
            x = target + self.rates[name] * (self.prev[name] - target)
            if self.floor:
                x += self.floor * (-1) ** self.sweep * (1.0 + 0.3 * math.sin(self.sweep)) * abs(target)
            self.new[name] = x
            if name == self.names[-1]:
                self.sweep += 1

        return solve

    def increments(self) -> dict[str, float]:
        self._log("increments")
        out = {}
        for k in self.names:
            diff = abs(self.new[k] - self.prev[k])
            out[k] = diff / abs(self.new[k]) if self.relative else diff
        return out

    def finish_step(self) -> None:
        self._log("finish_step")
        self.x_n = dict(self.new)
        self.finished += 1


def predicted_sweeps(rate: float, e0: float, x_star: float, tol: float) -> int:
    """First κ ≥ 1 with rate^{κ−1} (1 − rate) e0 / |x*| < tol (the increment of
    sweep κ for x_κ − x* = rate^κ e0, up to |x_κ| ≈ |x*|)."""
    return math.floor(math.log(tol * abs(x_star) / ((1.0 - rate) * e0)) / math.log(rate)) + 2


# --- the sub-iteration loop --------------------------------------------------
def test_protocol_call_order():
    """prepare → predict → (store, CH, B, NS, increments)× κ → finish, once per step."""
    fake = FakeProblem({"phi": 0.0, "B": 0.0, "v": 0.0}, log_calls=True)
    infos = list(time_steps(fake, dt=0.5, t_end=1.0))
    sweep = ["store_iterate", "phi", "B", "v", "increments"]
    one_step = ["prepare_step", "predict", *sweep, *sweep, "finish_step"]
    assert fake.calls == one_step * 2
    assert [i.subiterations for i in infos] == [2, 2]  # exact after 1 sweep, increment 0 after 2
    assert [i.status for i in infos] == [CONVERGED, CONVERGED]


@pytest.mark.parametrize("rate", [0.1, 0.5, 0.8])
def test_contraction_converges_in_predicted_sweeps(rate):
    """The slowest field sets the count, which is log(tol / ((1 − r) e0)) / log r + 2
    within one sweep (≈ log(tol)/log(r) plus a constant)."""
    tol = 1e-8
    control = SubIterationControl(tol=tol, max_iter=200)
    fake = FakeProblem({"v": rate, "phi": rate**2, "B": 0.5 * rate}, x0=1.0)
    dt = 0.5
    infos = list(time_steps(fake, dt=dt, t_end=1.0, control=control))
    expected = predicted_sweeps(rate, e0=dt, x_star=1.0 + dt, tol=tol)
    for info in infos:
        assert info.status == CONVERGED
        assert abs(info.subiterations - expected) <= 1
        assert max(info.increments.values()) < tol
        assert info.increments["v"] == max(info.increments.values())
    # log(tol)/log(rate) = 8.0, 26.6, 82.6 for rate 0.1, 0.5, 0.8 is the leading
    # term; the counts are 9, 25, 72 (the constant log((1 − r) e0/x*)/log(r) + 2)
    assert infos[0].subiterations == pytest.approx(math.log(tol) / math.log(rate), rel=0.15)
    # x' = 1 integrated to t = 1; each step's error is ≈ tol/(1 − rate) · x*
    assert fake.x_n["v"] == pytest.approx(2.0, abs=2e-7)


def test_slow_contraction_is_not_taken_for_a_stall():
    """rate 0.85 passes the stall band (increments ≤ stall_tol for > stall_window
    sweeps) without being classified STALLED: over 6 sweeps it shrinks by
    0.85^6 = 0.38 < 1/2."""
    control = SubIterationControl(tol=1e-10, max_iter=300)
    result = fixed_point(_prepared(FakeProblem({"v": 0.85})), control)
    assert result.status == CONVERGED
    worst = [max(h.values()) for h in result.history]
    assert sum(1e-10 <= w <= control.stall_tol for w in worst) > control.stall_window
    assert worst[-1] < 1e-10


def _prepared(fake: FakeProblem, t: float = 0.0, dt: float = 0.5) -> FakeProblem:
    fake.prepare_step(t, dt)
    return fake


def test_stall_at_round_off_is_accepted_and_reported():
    """Increments stagnating at ~1e-7 (< stall_tol = 1e-6, > tol = 1e-8): status
    STALLED after stall_window sweeps at the floor, and the step is accepted."""
    control = SubIterationControl(tol=1e-8, stall_tol=1e-6, stall_window=6)
    fake = FakeProblem({"v": 0.1, "phi": 0.1, "B": 0.1}, floor=5e-8)
    infos = list(time_steps(fake, dt=0.5, t_end=1.0, control=control))
    assert [i.status for i in infos] == [STALLED, STALLED]
    assert fake.finished == 2
    for info in infos:
        worst = max(info.increments.values())
        assert 1e-8 < worst < 1e-6  # measured 9.1e-8
        # the floor is reached after ~7 sweeps (0.1 per sweep from 0.5/1.5), and
        # stall_window = 6 sweeps at the floor are needed to call it a stall
        # (measured: 14 sweeps)
        assert 7 + 6 <= info.subiterations <= 7 + 6 + 2
    assert fake.x_n["v"] == pytest.approx(2.0, abs=1e-6)


def test_stall_above_stall_tol_is_not_accepted():
    """The same stagnation at 1e-4 (> stall_tol) is not a round-off stall: the
    loop runs to max_iter and the step fails."""
    control = SubIterationControl(tol=1e-8, stall_tol=1e-6, max_iter=30)
    fake = FakeProblem({"v": 0.1}, floor=5e-5)
    with pytest.raises(SubIterationError) as err:
        list(time_steps(fake, dt=0.5, t_end=1.0, control=control))
    assert err.value.result.status == MAX_ITER
    assert err.value.result.iterations == 30
    assert fake.finished == 0


def test_stall_is_rejected_when_accept_stall_is_false():
    control = SubIterationControl(tol=1e-8, stall_tol=1e-6, accept_stall=False)
    fake = FakeProblem({"v": 0.1}, floor=5e-8)
    with pytest.raises(SubIterationError, match="stalled"):
        list(time_steps(fake, dt=0.5, t_end=1.0, control=control))


def test_divergence_raises_naming_step_time_and_increments():
    """A growing iteration (rate 2, prediction off by 1e-3) in the third step:
    relative increments grow from 7e-4 to (rate − 1)/rate = 0.5 and saturate
    there, so the limit (1e3) is never crossed; the rule "no contraction at order
    one over stall_window sweeps" classifies it DIVERGED well before max_iter."""
    control = SubIterationControl(max_iter=50)

    finished = [0]

    def rates(dt: float) -> dict[str, float]:  # grows in the third step only
        return {"v": 2.0 if finished[0] == 2 else 0.1, "phi": 0.1}

    class Fake(FakeProblem):
        def finish_step(self) -> None:
            super().finish_step()
            finished[0] = self.finished

    fake = Fake(rates)
    steps = time_steps(fake, dt=0.1, t_end=1.0, control=control)
    assert [next(steps).step, next(steps).step] == [1, 2]
    fake.offset = 1e-3
    with pytest.raises(SubIterationError) as err:
        next(steps)
    e = err.value
    assert (e.step, e.t, e.dt) == (3, pytest.approx(0.2), 0.1)
    assert e.result.status == DIVERGED
    assert e.result.iterations < 50  # no contraction at order one: detected early
    assert 0.5 <= e.result.last["v"] < 0.6  # approaching (rate − 1)/rate = 0.5 from above
    message = str(e)
    assert message.startswith(
        f"step 3 (t = 0.2 -> 0.3, dt = 0.1): sub-iterations diverged after {e.result.iterations} sweeps"
    )
    assert re.search(r"v=[45]\.\d{3}e-01", message) and re.search(r"phi=\d\.\d{3}e[+-]\d\d", message)
    assert fake.finished == 2


def test_geometric_divergence_is_called_diverged():
    """rate 3 from a poor prediction: the iterate grows like 3^κ (7e23 after 50
    sweeps) but the relative increments are 2/3 from the first sweep on."""
    result = fixed_point(_prepared(FakeProblem({"v": 3.0}), dt=0.3), SubIterationControl())
    assert abs(result.last["v"] - 2.0 / 3.0) < 1e-12
    assert result.status == DIVERGED


@pytest.mark.parametrize("increment, iterations", [(float("nan"), 3), (float("inf"), 3), (5e3, 3)])
def test_divergence_is_detected_at_once(increment, iterations):
    """A non-finite increment, or one above divergence_limit = 1e3, stops the loop
    in the sweep where it appears."""
    control = SubIterationControl()

    class Blowup(FakeProblem):
        def increments(self):
            out = super().increments()
            if self.sweep >= iterations:
                out["v"] = increment
            return out

    fake = Blowup({"v": 0.5, "phi": 0.5})
    result = fixed_point(_prepared(fake), control)
    assert result.status == DIVERGED
    assert result.iterations == iterations
    assert not result.accepted


def test_oscillation_runs_to_max_iter():
    """rate −1: the iterate flips between two values, increments stay at the same
    level (neither contracting nor growing): MAX_ITER, not DIVERGED."""
    control = SubIterationControl(max_iter=20)
    result = fixed_point(_prepared(FakeProblem({"v": -1.0}, offset=0.1)), control)
    assert result.status == MAX_ITER
    assert result.iterations == 20
    with pytest.raises(SubIterationError, match=r"sub-iterations max_iter after 20 sweeps"):
        list(time_steps(FakeProblem({"v": -1.0}, offset=0.1), dt=0.5, t_end=1.0, control=control))


# --- time stepping -------------------------------------------------------------
def converges_if_small(dt_crit: float) -> Callable[[float], dict[str, float]]:
    """Contracts (rate 0.2) only for Δt ≤ dt_crit, else grows (rate 1.5)."""
    return lambda dt: {"v": 0.2 if dt <= dt_crit * (1 + 1e-12) else 1.5, "phi": 0.2}


def test_step_cutting_halves_until_convergence_and_reaches_t_end():
    control = SubIterationControl(max_iter=12, cut_steps=True, max_cuts=6)
    fake = FakeProblem(converges_if_small(0.03), offset=1e-2, log_calls=True)
    infos = list(time_steps(fake, dt=0.1, t_end=0.2, control=control))
    # sweeps_total counts the sweeps of the failed attempts too: all the loop did
    assert sum(i.sweeps_total for i in infos) == fake.calls.count("increments")
    assert [i.sweeps_total > i.subiterations for i in infos] == [bool(i.cuts) for i in infos]
    assert not any(i.exact_retry for i in infos)
    assert [len(i.failures) for i in infos] == [i.cuts for i in infos]
    assert infos[0].failures[0].startswith("dt=0.1 exact: ")
    # every step starts again from min(dt, t_end − t) and is halved until it is
    # <= 0.03: 0.1 -> 0.05 -> 0.025 five times (t = 0 .. 0.125), then
    # 0.075 -> 0.0375 -> 0.01875, 0.05625 -> 0.028125, and the rest, 0.028125, as is
    assert [i.cuts for i in infos] == [2] * 5 + [2, 1, 0]
    assert [i.dt for i in infos] == pytest.approx([0.025] * 5 + [0.01875, 0.028125, 0.028125], abs=1e-15)
    assert [i.step for i in infos] == list(range(1, 9))
    assert infos[-1].t == pytest.approx(0.2, abs=1e-14)
    assert sum(i.dt for i in infos) == pytest.approx(0.2, abs=1e-14)
    assert all(i.status == CONVERGED for i in infos)
    assert fake.prepared[:4] == [(0.0, 0.1), (0.0, 0.05), (0.0, 0.025), (0.025, 0.1)]
    assert len(fake.prepared) == 6 * 3 + 2 + 1
    assert fake.finished == 8  # a failed attempt is never extrapolated
    assert fake.x_n["v"] == pytest.approx(1.2, abs=1e-7)  # x' = 1 from x = 1 to t = 0.2 (to ~tol per step)


def test_step_cutting_gives_up_after_max_cuts():
    control = SubIterationControl(max_iter=12, cut_steps=True, max_cuts=2)
    fake = FakeProblem(converges_if_small(1e-3), offset=1e-2)
    with pytest.raises(SubIterationError) as err:
        list(time_steps(fake, dt=0.1, t_end=0.2, control=control))
    assert [dt for _, dt in fake.prepared] == [0.1, 0.05, 0.025]
    assert err.value.dt == 0.025 and err.value.step == 1
    assert "dt = 0.025" in str(err.value)


def test_without_cut_steps_the_first_failure_raises():
    control = SubIterationControl(max_iter=12, cut_steps=False)
    fake = FakeProblem(converges_if_small(0.03), offset=1e-2)
    with pytest.raises(SubIterationError):
        list(time_steps(fake, dt=0.1, t_end=0.2, control=control))
    assert [dt for _, dt in fake.prepared] == [0.1]


@pytest.mark.parametrize(
    "dt, t_end, dts",
    [
        (0.3, 1.0, [0.3, 0.3, 0.3, 0.1]),
        (0.25, 0.6, [0.25, 0.25, 0.1]),
        (0.1, 0.3, [0.1, 0.1, 0.1]),  # 0.1+0.1+0.1 = 0.30000000000000004: no sliver step
        (0.7, 0.5, [0.5]),
    ],
)
def test_last_step_lands_on_t_end(dt, t_end, dts):
    fake = FakeProblem({"v": 0.1})
    infos = list(time_steps(fake, dt=dt, t_end=t_end))
    assert [i.dt for i in infos] == pytest.approx(dts, abs=1e-15)
    assert infos[-1].t == pytest.approx(t_end, abs=1e-15)
    assert [t for t, _ in fake.prepared] == pytest.approx([0.0, *[i.t for i in infos[:-1]]], abs=1e-15)


def test_restart_offsets_and_should_stop():
    fake = FakeProblem({"v": 0.1})
    calls = []

    def should_stop() -> bool:
        calls.append(1)
        return len(calls) == 2

    infos = list(time_steps(fake, dt=0.1, t_end=2.0, t0=0.5, step0=10, should_stop=should_stop))
    assert [(i.step, round(i.t, 12)) for i in infos] == [(11, 0.6), (12, 0.7)]
    assert fake.finished == 2


def test_dt_limit_caps_steps_without_changing_the_controller():
    """A Courant cap polled before each step: steps follow min(dt, limit); when the
    cap lifts, the step returns to dt at once (no growth phase)."""
    fake = FakeProblem({"v": 0.1})
    limits = iter([0.05, 0.03, 1.0, 1.0, 1.0])
    infos = list(time_steps(fake, dt=0.1, t_end=0.28, dt_limit=lambda: next(limits),
                            control=SubIterationControl(grow_after=3)))  # fmt: skip
    assert [i.dt for i in infos] == pytest.approx([0.05, 0.03, 0.1, 0.1], abs=1e-15)
    assert all(i.cuts == 0 and i.next_dt == 0.1 for i in infos)
    assert infos[-1].t == pytest.approx(0.28, abs=1e-15)


@pytest.mark.parametrize("dt", [0.0, -0.1])
def test_non_positive_dt_is_rejected(dt):
    with pytest.raises(ValueError, match="dt must be > 0"):
        next(time_steps(FakeProblem({"v": 0.1}), dt=dt, t_end=1.0))


# --- Aitken relaxation ---------------------------------------------------------
class RelaxableFake(FakeProblem):
    """The fake with the RelaxableProblem methods (residual on the scalars)."""

    def sweep_residual(self):
        import numpy as np

        return np.array([self.new[k] - self.prev[k] for k in self.names])

    def inner(self, a, b) -> float:
        return float(a @ b)

    def relax(self, omega: float) -> None:
        for k in self.names:
            self.new[k] = self.prev[k] + omega * (self.new[k] - self.prev[k])


@pytest.mark.parametrize("rate", [0.9, -0.95, 0.99])
def test_aitken_accelerates_a_slow_contraction(rate):
    """For an affine map of one rate q, Aitken's factor becomes 1/(1 − q) after one
    relaxed sweep, the exact fixed point: convergence in ≤ 4 sweeps where the
    plain loop needs ~log(tol)/log|q| (measured: q = 0.9 → 4 vs 191 sweeps)."""
    plain_control = SubIterationControl(tol=1e-10, max_iter=2000, stall_tol=0.0)
    aitken_control = SubIterationControl(tol=1e-10, max_iter=2000, stall_tol=0.0, acceleration="aitken",
                                         omega_max=200.0)  # fmt: skip
    rates = {"v": rate, "phi": rate, "B": rate}
    plain = RelaxableFake(rates, offset=0.5)
    plain.prepare_step(0.0, 0.1)
    r_plain = fixed_point(plain, plain_control)
    fast = RelaxableFake(rates, offset=0.5)
    fast.prepare_step(0.0, 0.1)
    r_fast = fixed_point(fast, aitken_control)
    assert r_plain.status == CONVERGED and r_fast.status == CONVERGED
    assert r_fast.iterations <= 4
    assert r_plain.iterations >= 100
    # the factor converges to 1/(1 − q)
    assert r_fast.omegas[-1] == pytest.approx(1.0 / (1.0 - rate), rel=1e-6)
    assert fast.new["v"] == pytest.approx(1.1, abs=1e-9)  # x* = x^n + Δt


def test_aitken_factor_is_clipped():
    """With a factor bound below 1/(1 − q), the factor sits on the bound."""
    control = SubIterationControl(tol=1e-10, max_iter=500, stall_tol=0.0, acceleration="aitken", omega_max=1.5)
    fake = RelaxableFake({"v": 0.9, "phi": 0.9}, offset=0.5)
    fake.prepare_step(0.0, 0.1)
    result = fixed_point(fake, control)
    assert result.status == CONVERGED
    assert max(result.omegas) == pytest.approx(1.5)
    assert min(result.omegas) >= control.omega_min


class HardPhaseFake(FakeProblem):
    """Sweeps contract only for Δt ≤ 0.03 while t < 0.3 (a hard phase), for any Δt after."""

    def prepare_step(self, t_n: float, dt: float) -> None:
        super().prepare_step(t_n, dt)
        hard = t_n < 0.3 - 1e-12 and dt > 0.03 * (1 + 1e-12)
        self.rates = {"v": 1.5 if hard else 0.2, "phi": 0.2}


def test_step_controller_keeps_the_cut_step_and_grows_it_back():
    """grow_after = 2: after the cut to 0.025 the controller stays there, tries 0.05
    after two easy steps (fails and is cut in the hard phase), and once the hard
    phase is over grows back to the nominal 0.1 and stays there (without back-off)."""
    control = SubIterationControl(max_iter=12, cut_steps=True, max_cuts=6, grow_after=2, grow_iterations=20,
                                  grow_backoff=0)  # fmt: skip
    fake = HardPhaseFake({"v": 0.2, "phi": 0.2}, offset=1e-2)
    infos = list(time_steps(fake, dt=0.1, t_end=1.0, control=control))
    assert infos[-1].t == pytest.approx(1.0, abs=1e-12)
    dts = [i.dt for i in infos]
    assert max(d for i, d in zip(infos, dts) if i.t <= 0.3 + 1e-12) <= 0.03
    assert dts[-1] == pytest.approx(0.1) and dts[-2] == pytest.approx(0.1)
    assert max(dts) <= 0.1 + 1e-15
    # fewer failed attempts than returning to 0.1 after every step
    legacy = HardPhaseFake({"v": 0.2, "phi": 0.2}, offset=1e-2)
    list(time_steps(legacy, dt=0.1, t_end=1.0, control=SubIterationControl(max_iter=12, cut_steps=True)))
    attempts = len(fake.prepared) - len(infos)
    attempts_legacy = len(legacy.prepared) - legacy.finished
    assert attempts < attempts_legacy, (attempts, attempts_legacy)
    # every cut is reported on its step
    assert sum(i.cuts for i in infos) == attempts


def test_growth_backs_off_after_a_doubled_step_is_cut():
    """grow_backoff: a doubled Δt cut at its first step doubles the easy steps the
    next doubling waits for (2, then 4, then 8); a doubled Δt that passes resets the
    wait. In the hard phase this saves failed attempts."""
    control = SubIterationControl(max_iter=12, cut_steps=True, max_cuts=6, grow_after=2, grow_iterations=20)
    assert control.grow_backoff == 4
    fake = HardPhaseFake({"v": 0.2, "phi": 0.2}, offset=1e-2)
    infos = list(time_steps(fake, dt=0.1, t_end=1.0, control=control))
    cut_at = [round(i.t, 6) for i in infos if i.cuts]
    # the first cut is the nominal step; then doubled steps fail after 2 and 4 easy steps
    assert cut_at == [0.025, 0.1, 0.225]
    assert [i.grow_backoff for i in infos if i.cuts] == [0, 1, 2]
    # after 8 easy steps the doubling (at t = 0.425, past the hard phase) passes: the wait resets
    first_grown = next(i for i in infos if i.dt > 0.03)
    assert first_grown.t == pytest.approx(0.475) and first_grown.grow_backoff == 0
    assert [i.dt for i in infos[-4:-1]] == pytest.approx([0.1, 0.1, 0.1])
    plain = HardPhaseFake({"v": 0.2, "phi": 0.2}, offset=1e-2)
    plain_infos = list(time_steps(plain, dt=0.1, t_end=1.0, control=replace(control, grow_backoff=0)))
    assert len(fake.prepared) - len(infos) == 4 < len(plain.prepared) - len(plain_infos) == 5


def test_step_controller_state_carries_over_a_restart():
    """Stopping after step k and continuing with controller = the state of step k gives the
    uninterrupted sequence of step sizes (restarts and remeshes do this)."""
    control = SubIterationControl(max_iter=12, cut_steps=True, grow_after=2, grow_iterations=20)
    full = [i.dt for i in time_steps(HardPhaseFake({"v": 0.2, "phi": 0.2}, offset=1e-2), dt=0.1, t_end=1.0,
                                     control=control)]  # fmt: skip
    fake = HardPhaseFake({"v": 0.2, "phi": 0.2}, offset=1e-2)
    first = []
    for info in time_steps(fake, dt=0.1, t_end=1.0, control=control):
        first.append(info)
        if info.grew and info.grow_backoff == 1:  # the back-off state mid-way
            break
    last = first[-1]
    assert last.grew and last.grow_backoff == 1 and len(first) < len(full)
    rest = [i.dt for i in time_steps(fake, dt=0.1, t_end=1.0, t0=last.t, step0=last.step, control=control,
                                     controller=last.controller)]  # fmt: skip
    assert [i.dt for i in first] + rest == pytest.approx(full, abs=1e-15)


class RefreshingProblem(FakeProblem):
    """A fake with frozen operators: counts the re-factorisations the loop asks for."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.refreshes: list[int] = []

    def refresh_operators(self) -> None:
        self.refreshes.append(self.sweep)


@pytest.mark.parametrize("rate, expected", [(0.3, []), (0.8, list(range(2, 200)))])
def test_frozen_operators_refresh_on_slow_sweeps(rate, expected):
    """With ``operators = "frozen"`` the loop re-factorises after every sweep that cuts
    the largest increment by less than ``refresh_ratio`` (0.7), never after a fast one;
    with the default ``operators = "current"`` it never asks."""
    control = SubIterationControl(tol=1e-10, max_iter=200, stall_tol=0.0, operators="frozen")
    fake = RefreshingProblem({"phi": rate, "v": rate})
    fake.prepare_step(0.0, 0.5)
    result = fixed_point(fake, control)
    assert result.status == CONVERGED
    assert fake.refreshes == expected[: max(result.iterations - 2, 0)]
    plain = RefreshingProblem({"phi": rate, "v": rate})
    plain.prepare_step(0.0, 0.5)
    fixed_point(plain, SubIterationControl(tol=1e-10, max_iter=200, stall_tol=0.0))
    assert plain.refreshes == []


class FrozenFake(RefreshingProblem):
    """Frozen sweeps that fail (rate 1.5, or ``frozen_rate``) and exact sweeps that
    converge (rate 0.1)."""

    def __init__(self, frozen_rate: float = 1.5, **kwargs) -> None:
        self.frozen = True
        self.frozen_rate_now = frozen_rate
        super().__init__(lambda dt: {"phi": 0.1 if not self.frozen else self.frozen_rate_now}, log_calls=True,
                         **kwargs)  # fmt: skip
        self.switches: list[bool] = []

    def use_frozen_operators(self, flag: bool, subproblems=None) -> None:
        self.frozen = flag
        self.switches.append(flag)
        self.subproblems = subproblems


def test_failed_attempts_report_their_wall_time(monkeypatch):
    """``StepInfo.wasted_s`` is the clock time of the step's failed attempts only (a
    clock that advances by 1 per reading: one failed attempt per step costs 1)."""
    import itertools

    import diffuse_fsi.scheme.stepping as stepping

    ticks = itertools.count()
    monkeypatch.setattr(stepping.time, "perf_counter", lambda: float(next(ticks)))
    control = SubIterationControl(tol=1e-8, max_iter=20, cut_steps=True, operators="frozen")
    infos = list(time_steps(FrozenFake(), dt=0.5, t_end=1.0, control=control))
    assert [i.wasted_s for i in infos] == [1.0, 1.0]
    clean = list(time_steps(FrozenFake(frozen_rate=0.1), dt=0.5, t_end=1.0, control=control))
    assert [i.wasted_s for i in clean] == [0.0, 0.0] and not any(i.failures for i in clean)


def test_failed_frozen_step_is_retried_exactly_before_a_cut():
    """A step whose frozen sweeps diverge is retried once at the same Δt with exact
    sweeps (no cut), and frozen operators are restored for the next step."""
    fake = FrozenFake()
    control = SubIterationControl(tol=1e-8, max_iter=20, cut_steps=True, operators="frozen")
    infos = list(time_steps(fake, dt=0.5, t_end=1.0, control=control))
    assert [i.cuts for i in infos] == [0, 0]
    assert [dt for _, dt in fake.prepared] == [0.5, 0.5, 0.5, 0.5]  # each step: frozen, then exact
    assert fake.switches == [False, True, False, True]
    assert [i.exact_retry for i in infos] == [True, True]
    # the frozen attempts ran out of sweeps (max_iter): the exact ones continue from
    # their last iterate, without a new prediction
    assert fake.calls.count("predict") == 2
    assert [len(i.failures) for i in infos] == [1, 1] and infos[0].failures[0].startswith("dt=0.5 frozen: max_iter after 20 sweeps")
    assert all(i.sweeps_total > i.subiterations for i in infos)  # the failed frozen sweeps count
    # a frozen attempt that diverged is retried from the prediction
    wild = FrozenFake(frozen_rate=50.0, relative=False)
    infos = list(time_steps(wild, dt=0.5, t_end=1.0, control=control))
    assert [i.failures[0].split(": ")[1].split()[0] for i in infos] == ["diverged", "diverged"]
    assert [i.exact_retry for i in infos] == [True, True] and wild.calls.count("predict") == 4
    # without frozen operators there is no retry: the failure cuts the step
    plain = FrozenFake()
    with pytest.raises(SubIterationError):
        list(time_steps(plain, dt=0.5, t_end=1.0, control=SubIterationControl(tol=1e-8, max_iter=20)))


def test_exact_sweeps_are_held_after_repeated_frozen_failures():
    """After exact_after (2) steps whose frozen sweeps failed, the next exact_hold (3)
    steps start with exact sweeps (no failed frozen attempt), then one step tries
    frozen operators again; when they converge again the streak ends."""
    fake = FrozenFake()
    control = SubIterationControl(tol=1e-8, max_iter=20, cut_steps=True, operators="frozen",
                                  exact_after=2, exact_hold=3)  # fmt: skip
    infos = []
    for info in time_steps(fake, dt=0.1, t_end=1.0, control=control):
        infos.append(info)
        if info.step == 7:
            fake.frozen_rate_now = 0.1  # the frozen sweeps work again from step 8
    assert [i.exact_retry for i in infos] == [True, True, False, False, False, True, False, False, False, False]
    assert [i.exact_held for i in infos] == [False, False, True, True, True, False, True, True, True, False]
    assert [i.exact_streak for i in infos] == [1, 2, 3, 4, 5, 6, 7, 8, 9, 0]
    # a held step makes one attempt only, the sweeps of the converging exact one
    assert all(i.sweeps_total == i.subiterations and not i.failures for i in infos if i.exact_held)
    assert all(i.sweeps_total > i.subiterations for i in infos if i.exact_retry)
    # frozen operators are restored after every exact step (held or retried); the
    # sub-problems to make exact are the control's
    assert fake.frozen and fake.subproblems == ("cahn_hilliard", "elastic_tensor", "navier_stokes")
    # exact_after = 0: every step tries frozen first
    never = FrozenFake()
    infos = list(time_steps(never, dt=0.25, t_end=1.0, control=replace(control, exact_after=0)))
    assert all(i.exact_retry and not i.exact_held for i in infos)


def test_slow_frozen_steps_do_not_end_the_streak():
    """Frozen sweeps that fail and converge slowly (> grow_iterations) on alternate
    steps (the paper-ε Case 1 at Δt = 5e-5): the slow steps neither end nor extend
    the streak, so it reaches exact_after and the following steps are held; a probe
    that converges slowly keeps the hold, a probe that converges easily ends it."""
    fake = FrozenFake()
    control = SubIterationControl(tol=1e-8, max_iter=60, cut_steps=True, operators="frozen",
                                  exact_after=2, exact_hold=2, grow_iterations=8)  # fmt: skip
    infos = []
    for info in time_steps(fake, dt=0.1, t_end=1.0, control=control):
        infos.append(info)
        if info.step <= 2:
            fake.frozen_rate_now = 0.5 if info.step == 1 else 1.5  # step 2 slow, step 3 fails
        elif info.step == 5:
            fake.frozen_rate_now = 0.5  # the probe at step 6 converges slowly
        elif info.step == 8:
            fake.frozen_rate_now = 0.1  # the probe at step 9 converges easily
    assert infos[1].subiterations > 8 and not infos[1].exact_retry  # slow, converged frozen
    assert [i.exact_retry for i in infos] == [True, False, True] + [False] * 7
    assert [i.exact_held for i in infos] == [False, False, False, True, True, False, True, True, False, False]
    assert [i.exact_streak for i in infos] == [1, 1, 2, 3, 4, 5, 6, 7, 0, 0]
    assert infos[5].subiterations > 8 and infos[8].subiterations <= 8


def test_exact_hold_state_carries_over_a_restart():
    """Continuing with the controller state of the last step (its exact_streak) gives the
    uninterrupted sequence of held and retried steps."""
    control = SubIterationControl(tol=1e-8, max_iter=20, cut_steps=True, operators="frozen",
                                  exact_after=2, exact_hold=3)  # fmt: skip
    full = [(i.exact_retry, i.exact_held) for i in time_steps(FrozenFake(), dt=0.1, t_end=1.0, control=control)]
    first = []
    for info in time_steps(FrozenFake(), dt=0.1, t_end=1.0, control=control):
        first.append((info.exact_retry, info.exact_held))
        if info.step == 4:
            break
    rest = [(i.exact_retry, i.exact_held)
            for i in time_steps(FrozenFake(), dt=0.1, t_end=1.0, t0=info.t, step0=info.step, control=control,
                                controller=info.controller)]  # fmt: skip
    assert first + rest == full
    assert full.count((False, True)) == 6  # steps 3-5 and 7-9 held, 1, 2, 6, 10 retried


# --- Anderson acceleration -------------------------------------------------------
class CoupledFake(FakeProblem):
    """Fields coupled by a non-normal affine sweep x_{κ+1} = x* + A (x_κ − x*): the
    error modes contract at different rates, which one Aitken factor cannot match."""

    A = [[0.95, 0.30, 0.0], [0.0, -0.60, 0.40], [0.10, 0.0, 0.80]]

    def substeps(self):
        return [("sweep", self._sweep)]

    def _sweep(self) -> None:
        import numpy as np

        target = np.array([self.x_n[k] + self.dt for k in self.names])
        x = np.array([self.prev[k] for k in self.names])
        y = target + np.array(self.A) @ (x - target)
        self.new = dict(zip(self.names, y))

    def iterate_pair(self):
        import numpy as np

        return np.array([self.prev[k] for k in self.names]), np.array([self.new[k] for k in self.names])

    def inner(self, a, b) -> float:
        return float(a @ b)

    def set_iterate(self, z) -> None:
        self.new = dict(zip(self.names, (float(c) for c in z)))

    sweep_residual = RelaxableFake.sweep_residual
    relax = RelaxableFake.relax


def _sweeps(acceleration: str, **kw) -> tuple[str, int, float]:
    control = SubIterationControl(tol=1e-11, max_iter=3000, stall_tol=0.0, acceleration=acceleration, **kw)
    fake = CoupledFake({"v": 0.0, "phi": 0.0, "B": 0.0}, offset=0.5)
    fake.prepare_step(0.0, 0.1)
    result = fixed_point(fake, control)
    return result.status, result.iterations, fake.new["phi"]


def test_anderson_solves_a_coupled_affine_sweep_in_dimension_plus_two_sweeps():
    """Depth ≥ 3 on a 3-dimensional affine sweep: exact (GMRES-equivalent) after
    n + 1 = 4 mixed sweeps. Measured: plain 1946, Aitken 269, Anderson 6 sweeps."""
    import numpy as np

    assert max(abs(np.linalg.eigvals(np.array(CoupledFake.A)))) > 0.9  # a slow plain loop
    plain = _sweeps("none")
    aitken = _sweeps("aitken", omega_max=20.0)
    anderson = _sweeps("anderson", anderson_depth=3)
    assert plain[0] == aitken[0] == anderson[0] == CONVERGED
    assert anderson[1] <= 6
    assert plain[1] >= 100 and aitken[1] > 2 * anderson[1]
    assert anderson[2] == pytest.approx(1.1, abs=1e-9)  # the fixed point x* = x^n + Δt


@pytest.mark.parametrize("depth, most", [(2, 15), (5, 6)])
def test_anderson_depth_below_and_above_the_dimension(depth, most):
    """A shallower history than the dimension still accelerates by two orders
    (measured: depth 2 → 11 sweeps); a deeper one keeps the n + 2 bound."""
    status, n, x = _sweeps("anderson", anderson_depth=depth)
    assert status == CONVERGED and n <= most
    assert x == pytest.approx(1.1, abs=1e-9)


def test_anderson_restarts_when_the_residual_grows():
    """The safeguard: a sweep whose residual jumps (more than 4×) clears the history
    and returns the plain sweep g; one whose residual shrinks, or grows less, is
    mixed (not g). Without it, the same sequence is mixed throughout."""
    import numpy as np

    from diffuse_fsi.scheme import Anderson

    def inner(a, b):
        return float(a @ b)

    x = [np.array([1.0, 0.0]), np.array([0.5, 0.2]), np.array([0.4, 0.1]), np.array([0.1, 0.3])]
    g = [np.array([0.5, 0.2]), np.array([0.3, 0.15]), np.array([0.3, 0.2]), np.array([0.0, 0.9])]
    # residuals |g - x|: 0.54, 0.21, 0.14, 0.61 (a 4.3-fold jump at the last sweep)
    guarded, plain = Anderson(3, inner), Anderson(3, inner, restart=False)
    out = [(guarded.update(xi, gi), plain.update(xi, gi)) for xi, gi in zip(x, g)]
    assert np.array_equal(out[0][0], g[0]) and np.array_equal(out[0][1], g[0])  # no history yet
    for k in (1, 2):  # shrinking residuals: mixed, alike
        assert not np.allclose(out[k][0], g[k]) and np.allclose(out[k][0], out[k][1])
    assert np.array_equal(out[3][0], g[3]) and not np.allclose(out[3][1], g[3])  # the jump: restart
    assert guarded.restarts == 1 and plain.restarts == 0
    assert guarded.dF == [] and len(plain.dF) == 3
    # a growth below the threshold is mixed
    mild = Anderson(3, inner)
    for xi, gi in zip(x[:2] + [np.array([0.4, 0.1])], g[:2] + [np.array([0.4, 0.5])]):  # 0.54, 0.21, 0.40
        last = mild.update(xi, gi)
    assert mild.restarts == 0 and not np.allclose(last, np.array([0.4, 0.5]))


class BrokenSolveFake(FrozenFake):
    """Frozen sweeps whose solve fails outright (a Krylov solve on a non-finite residual)."""

    def _solver(self, name):
        inner = super()._solver(name)

        def solve():
            if self.frozen and self.sweep >= 2:
                raise SweepError("navier_stokes: KSP diverged in a defect correction (reason -9)")
            inner()

        return solve


def test_a_failed_solve_is_a_diverged_attempt_not_the_end_of_the_run():
    """A solve that raises SweepError (as the problem reports a failed linear solve,
    tests/unit/test_subproblems.py) ends the attempt as
    diverged: with frozen operators the step is retried with exact sweeps, otherwise
    Δt is cut; the run goes on either way."""
    fake = BrokenSolveFake(frozen_rate=0.1)
    control = SubIterationControl(tol=1e-8, max_iter=20, cut_steps=True, operators="frozen")
    infos = list(time_steps(fake, dt=0.5, t_end=1.0, control=control))
    assert [i.exact_retry for i in infos] == [True, True] and [i.cuts for i in infos] == [0, 0]
    assert all("frozen: diverged after 3 sweeps (solve_failed=inf)" in i.failures[0] for i in infos)
    assert fake.calls.count("predict") == 4  # a failed solve leaves no iterate to continue from
