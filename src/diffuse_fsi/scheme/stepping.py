"""Time stepping: :func:`time_steps`, a generator of :class:`StepInfo` records.

Each step asks the :class:`~diffuse_fsi.scheme.controller.StepController` for its Δt
and its attempts, runs :func:`~diffuse_fsi.scheme.subiteration.fixed_point` for each,
switches the problem between frozen operators and exact sweeps as the attempts say,
and extrapolates the accepted one (``problem.finish_step()``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from diffuse_fsi.parameters import SubIterationControl
from diffuse_fsi.scheme.controller import Attempt, ControllerState, StepController
from diffuse_fsi.scheme.subiteration import CoupledProblem, FixedPointResult, fixed_point


class SubIterationError(RuntimeError):
    """A step failed to converge; the message names step, time, outcome and increments.

    Attributes:
        step: the failed step's number, n + 1.
        t: its start time tⁿ.
        dt: the Δt of its last attempt.
        result: the last attempt's outcome.
    """

    def __init__(self, step: int, t: float, dt: float, result: FixedPointResult) -> None:
        incs = ", ".join(f"{k}={v:.3e}" for k, v in result.last.items())
        super().__init__(
            f"step {step} (t = {t:.6g} -> {t + dt:.6g}, dt = {dt:.3g}): sub-iterations "
            f"{result.status} after {result.iterations} sweeps; last relative increments: {incs}"
        )
        self.step = step
        self.t = t
        self.dt = dt
        self.result = result


@dataclass
class StepInfo:
    """One accepted step.

    Attributes:
        step: n + 1.
        t: t^{n+1}.
        dt: the accepted Δt.
        subiterations: the sweeps of the accepted attempt.
        status: "converged" or "stalled".
        increments: the last sweep's relative increments.
        cuts: how many times Δt was halved in this step.
        sweeps_total: the sweeps of every attempt of the step (failed ones and retries too).
        exact_retry: frozen operators failed at this Δt and exact sweeps were used.
        exact_held: exact sweeps from the start: frozen ones failed in the steps before.
        failures: each failed attempt: Δt, operators, outcome, sweeps, last increments.
        wasted_s: the wall time of the failed attempts (the controller's waste).
        controller: the step controller's state after this step (a restart continues
            with it).
    """

    step: int
    t: float
    dt: float
    subiterations: int
    status: str
    increments: dict[str, float]
    cuts: int = 0
    sweeps_total: int = 0
    exact_retry: bool = False
    exact_held: bool = False
    failures: tuple[str, ...] = ()
    controller: ControllerState = ControllerState()
    wasted_s: float = 0.0

    @property
    def next_dt(self) -> float | None:
        """Δt for the next step (``controller.next_dt``)."""
        return self.controller.next_dt

    @property
    def easy_steps(self) -> int:
        """Easy steps since the last change of Δt (``controller.easy_steps``)."""
        return self.controller.easy_steps

    @property
    def exact_streak(self) -> int:
        """The held-exact streak (``controller.exact_streak``)."""
        return self.controller.exact_streak

    @property
    def grow_backoff(self) -> int:
        """The growth's back-off (``controller.grow_backoff``)."""
        return self.controller.grow_backoff

    @property
    def grew(self) -> bool:
        """Whether ``next_dt`` was just doubled (``controller.grew``)."""
        return self.controller.grew


def time_steps(
    problem: CoupledProblem,
    *,
    dt: float,
    t_end: float,
    t0: float = 0.0,
    step0: int = 0,
    control: SubIterationControl = SubIterationControl(),  # noqa: B008 (frozen)
    should_stop: Callable[[], bool] | None = None,
    controller: ControllerState = ControllerState(),  # noqa: B008 (frozen)
    dt_limit: Callable[[], float] | None = None,
) -> Iterator[StepInfo]:
    """Advance from ``t0`` to ``t_end`` with steps ``dt``; yield after each step.

    A step whose sub-iterations do not converge raises :class:`SubIterationError`,
    or, with ``control.cut_steps``, is retried with Δt/2 (up to ``max_cuts``
    times). With frozen operators the failed step is first retried once at the same
    Δt with exact sweeps (if the problem offers ``use_frozen_operators``). After
    ``control.exact_after`` consecutive steps on exact sweeps, the next
    ``control.exact_hold`` steps skip the frozen attempt that would fail anyway, and
    the step after them tries frozen operators again (a step that converges with
    them in at most ``control.grow_iterations`` sweeps ends the streak; a slower one
    does not, and a slow probe continues the hold). The step controller then
    (``control.grow_after = 0``) returns to ``dt`` at the next step, or
    (``grow_after = K > 0``) keeps the cut step and doubles it after K consecutive
    steps converging in at most ``control.grow_iterations`` sweeps, never beyond
    ``dt``; a doubled Δt cut at its first step makes the next doubling wait twice as
    many easy steps (up to ``control.grow_backoff`` times), one that passes resets
    the wait. The last step is shortened to land on ``t_end``. The rules in full are
    those of :class:`~diffuse_fsi.scheme.controller.StepController`.

    Args:
        problem: the problem to advance.
        dt: the nominal Δt (> 0), never exceeded.
        t_end: the end time.
        t0: the start time.
        step0: the number of the step before the first one (the first yields
            ``step0 + 1``).
        control: the sub-iterations' stopping rule and the step controller's knobs.
        should_stop: polled after each step; True ends the generator.
        controller: the controller's state to begin with (a restart continues with
            ``StepInfo.controller`` of the last step; its ``next_dt`` defaults to ``dt``).
        dt_limit: polled before each step (a Courant condition, say); caps the step
            without changing the controller's state.

    Yields:
        A record per accepted step (its outcome, and the controller's state after it).

    Raises:
        ValueError: ``dt`` is not positive.
        SubIterationError: a step failed with every attempt the controller allows.
    """
    # the problem's switch between frozen operators and exact sweeps (none: no exact retry)
    switch = getattr(problem, "use_frozen_operators", None) if control.operators == "frozen" else None
    ctl = StepController(control, dt, controller, exact_fallback=switch is not None)
    t, n, tiny = t0, step0, 1e-9 * dt
    while t < t_end - tiny:
        step_dt = ctl.next_dt(t_end - t) if dt_limit is None else ctl.next_dt(dt_limit(), t_end - t)
        first = ctl.attempt_plan(step_dt)
        result, attempt, sweeps, failures, wasted = _attempts(problem, t, n + 1, ctl, first, switch)
        problem.finish_step()
        t += attempt.dt
        n += 1
        ctl.on_success(result)
        yield StepInfo(n, t, attempt.dt, result.iterations, result.status, result.last, cuts=attempt.cuts,
                       sweeps_total=sweeps, exact_retry=attempt.exact_retry, exact_held=attempt.held,
                       failures=failures, controller=ctl.state, wasted_s=wasted)  # fmt: skip
        if should_stop is not None and should_stop():
            return


def _attempts(
    problem: CoupledProblem, t: float, step: int, ctl: StepController, attempt: Attempt, switch: Any
) -> tuple[FixedPointResult, Attempt, int, tuple[str, ...], float]:
    """Run the attempts of one step, from ``attempt``, until one is accepted.

    Returns the accepted result and attempt, the sweeps of all attempts, a line per
    failed one and the wall time of the failed ones; raises :class:`SubIterationError` when the controller gives up. The
    problem is on exact sweeps (``switch(False, …)``) for the exact attempts and back on
    frozen operators when the step ends, accepted or not.
    """
    control = ctl.control
    sweeps, failures, wasted = 0, [], 0.0
    try:
        if attempt.exact:
            switch(False, control.exact_subproblems)
        while True:
            t0 = time.perf_counter()
            problem.prepare_step(t, attempt.dt)
            result = fixed_point(problem, control, warm=attempt.warm)
            sweeps += result.iterations
            if result.accepted:
                return result, attempt, sweeps, tuple(failures), wasted
            wasted += time.perf_counter() - t0
            incs = " ".join(f"{k}={v:.2e}" for k, v in result.last.items())
            failures.append(
                f"dt={attempt.dt:.4g} {attempt.sweeps}: {result.status} after {result.iterations} sweeps ({incs})"
            )
            following = ctl.on_failure(result)
            if following is None:
                raise SubIterationError(step, t, attempt.dt, result)
            switched, attempt = following.exact and not attempt.exact, following
            if switched:
                switch(False, control.exact_subproblems)
    finally:
        if attempt.exact:
            switch(True, control.exact_subproblems)
