"""The step controller: which Δt and which sweeps each attempt at a step uses.

:class:`StepController` owns every decision of the time loop that is not physics, as
three small state machines driven by the outcomes of the attempts
(:class:`~diffuse_fsi.scheme.subiteration.FixedPointResult`), so that it can be
exercised without a problem:

- **exact retry and hold** (frozen operators): a failed frozen attempt is retried once
  at the same Δt with exact sweeps; after ``exact_after`` consecutive steps on exact
  sweeps the following ``exact_hold`` steps start on them, and the next one probes
  frozen operators again;
- **cuts**: a failed attempt (after the exact retry, if any) is repeated with Δt/2, at
  most ``max_cuts`` times per step (with ``cut_steps``);
- **growth with back-off**: after a cut the controller either returns to the nominal
  Δt (``grow_after = 0``) or keeps the cut Δt and doubles it after ``grow_after``
  easy steps, waiting twice as long after each doubled Δt that failed at once.

Its state between steps is the frozen :class:`ControllerState`, which checkpoints
store key by key; a controller built from a state continues exactly as the one that
produced it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from diffuse_fsi.parameters import SubIterationControl
from diffuse_fsi.scheme.subiteration import MAX_ITER, FixedPointResult


@dataclass(frozen=True)
class ControllerState:
    """The step controller's state after a step: what the next step (and a restart,
    or a remesh) continues with. Checkpointed key by key.

    Attributes:
        next_dt: Δt for the next step before any ``dt_limit`` (None: the nominal Δt).
        easy_steps: consecutive easy steps (no cut, at most ``grow_iterations`` sweeps)
            since the last change of Δt.
        exact_streak: consecutive steps on exact sweeps (retried, held) or slow probes.
        grow_backoff: the next doubling waits ``grow_after · 2**grow_backoff`` easy steps.
        grew: ``next_dt`` was just doubled: the next step tests it.
    """

    next_dt: float | None = None
    easy_steps: int = 0
    exact_streak: int = 0
    grow_backoff: int = 0
    grew: bool = False


@dataclass(frozen=True)
class Attempt:
    """One attempt at a step, as the controller planned it.

    Attributes:
        dt: the step size of this attempt.
        cuts: how many times the step's Δt was halved before this attempt.
        held: the step starts on exact sweeps (the frozen attempt is skipped).
        exact_retry: frozen sweeps failed at this Δt: this attempt (and any cut after
            it) uses exact sweeps.
        warm: start from the last iterate of the previous attempt, not the prediction.
        sweeps: "frozen" (frozen operators) or "exact" (exact sweeps, or operators =
            "current"): how the attempt is reported.
    """

    dt: float
    cuts: int = 0
    held: bool = False
    exact_retry: bool = False
    warm: bool = False
    sweeps: str = "exact"

    @property
    def exact(self) -> bool:
        """The problem is switched to exact sweeps for this attempt (held or retried)."""
        return self.held or self.exact_retry


class StepController:
    """The step-size and operator decisions of :func:`~diffuse_fsi.scheme.time_steps`.

    Per step: ``dt = next_dt(limits…)``, then ``attempt = attempt_plan(dt)``; after each
    attempt that fails, ``attempt = on_failure(result)`` (None: give up, the step
    fails); after the accepted one, ``on_success(result)`` updates the state, read as
    ``state``. The rules (the knobs are ``SubIterationControl``'s):

    Exact retry and hold (only with ``exact_fallback``: frozen operators and a problem
    that can switch to exact sweeps). A failed attempt on frozen sweeps is retried
    once at the same Δt on exact sweeps, from the failed attempt's last iterate if it
    ran out of sweeps (``max_iter``), else from the prediction; the later attempts of
    the step stay exact. ``exact_streak`` counts the steps that ended on exact sweeps
    (retried or held); a step accepted on frozen sweeps within ``grow_iterations``
    sweeps (of its accepted attempt) resets it to 0, a slower one keeps it (and
    extends it once it has reached ``exact_after``: a slow probe continues the hold).
    The streak is counted in any case, but only holds steps with ``exact_fallback``. With ``exact_after > 0`` and a
    streak s ≥ ``exact_after``, a step is held (starts on exact sweeps) unless
    (s − exact_after + 1) is a multiple of ``exact_hold + 1``: ``exact_hold`` held
    steps, then one probe of frozen sweeps.

    Cuts. A failed attempt that is not retried exactly is repeated with Δt/2 (from the
    prediction) while ``cut_steps`` and fewer than ``max_cuts`` cuts were made;
    otherwise the step fails. The cuts are counted per step.

    Growth with back-off (``grow_after = K > 0``). A step that was cut makes its
    accepted Δt the next one and resets the easy steps; a step without cuts whose
    accepted attempt took at most ``grow_iterations`` sweeps is easy, a slower one
    resets the count. After
    K · 2**``grow_backoff`` easy steps a Δt below the nominal one is doubled (at most to
    the nominal Δt) and ``grew`` is set. The step after a doubling tests it: cut, the
    back-off grows by one (at most to ``control.grow_backoff``); not cut, it resets
    to 0. With K = 0 this machine is idle: a cut lasts one step, every step starts
    from the Δt the controller began with (the nominal one unless ``state.next_dt``
    is smaller), and ``state.next_dt`` is the nominal Δt.

    ``dt_limit``-style caps go through ``next_dt`` and never change the state.

    Args:
        control: the sub-iteration control whose step-controller knobs apply.
        dt_nominal: the nominal Δt, never exceeded.
        state: the state to continue from (a checkpoint's, or the default: the nominal
            Δt, no streak, no back-off).
        exact_fallback: whether a failed frozen attempt can be retried on exact sweeps
            (default: ``control.operators == "frozen"``).
    """

    def __init__(
        self,
        control: SubIterationControl,
        dt_nominal: float,
        state: ControllerState = ControllerState(),
        *,
        exact_fallback: bool | None = None,
    ) -> None:
        if dt_nominal <= 0:
            raise ValueError(f"dt must be > 0, got {dt_nominal!r}")
        self.control = control
        self.dt_nominal = dt_nominal
        self.exact_fallback = control.operators == "frozen" if exact_fallback is None else exact_fallback
        # with grow_after = 0 every step starts at the nominal Δt, whatever the state says
        # (a checkpoint of a run that had growth on): as the uninterrupted run does
        keep = state.next_dt is not None and control.grow_after > 0
        self._dt = min(state.next_dt, dt_nominal) if keep else dt_nominal
        self._easy = state.easy_steps
        self._streak = state.exact_streak
        self._backoff = state.grow_backoff
        self._grew = state.grew
        self._attempt: Attempt | None = None

    @property
    def state(self) -> ControllerState:
        """The state after the last accepted step (with K = 0, ``next_dt`` is the nominal Δt)."""
        next_dt = self._dt if self.control.grow_after > 0 else self.dt_nominal
        return ControllerState(next_dt, self._easy, self._streak, self._backoff, self._grew)

    @property
    def attempt(self) -> Attempt | None:
        """The current attempt (None before the first step)."""
        return self._attempt

    def next_dt(self, *limits: float) -> float:
        """The next step's Δt: the controller's, capped by ``limits`` (the time left,
        a Courant limit); the state does not change."""
        return min((self._dt, *limits))

    def attempt_plan(self, dt: float) -> Attempt:
        """Begin a step of size ``dt``: its first attempt (held: on exact sweeps)."""
        held = self._held()
        self._attempt = Attempt(dt, held=held, sweeps=self._sweeps(held))
        return self._attempt

    def on_failure(self, result: FixedPointResult) -> Attempt | None:
        """The next attempt after the current one failed with ``result``: the exact
        retry at the same Δt, else Δt/2; None when the step has failed for good."""
        attempt = self._attempt
        assert attempt is not None, "on_failure before attempt_plan"
        following = self._exact_retry(attempt, result) or self._cut(attempt)
        if following is not None:
            self._attempt = following
        return following

    def on_success(self, result: FixedPointResult) -> None:
        """The current attempt was accepted with ``result``: update the streak and the growth."""
        attempt = self._attempt
        assert attempt is not None, "on_success before attempt_plan"
        self._count_streak(attempt.exact, result.iterations)
        self._grow(attempt.cuts, attempt.dt, result.iterations)

    # --- exact retry and hold ---------------------------------------------------
    def _held(self) -> bool:
        """The step starts on exact sweeps: the streak reached ``exact_after`` and this
        is not the probe (every ``exact_hold + 1``-th step of the hold)."""
        c, s = self.control, self._streak
        if not (self.exact_fallback and c.exact_after > 0 and s >= c.exact_after):
            return False
        return (s - c.exact_after + 1) % (c.exact_hold + 1) != 0

    def _exact_retry(self, attempt: Attempt, result: FixedPointResult) -> Attempt | None:
        """A failed frozen attempt: the same Δt on exact sweeps (None if not frozen).

        It continues from the frozen attempt's last iterate unless that one diverged (the
        fixed point is the same; measured on the paper-ε Case 1 second contact, the frozen
        attempts stop at max_iter with increments of 1.0–1.5e-6 against tol = 1e-6, and
        exact sweeps from the prediction need 10 more)."""
        if not self.exact_fallback or attempt.exact:
            return None
        return replace(attempt, exact_retry=True, warm=result.status == MAX_ITER, sweeps=self._sweeps(True))

    def _count_streak(self, exact: bool, iterations: int) -> None:
        """Extend, keep or end the exact streak after an accepted step.

        A slow frozen step (more than ``grow_iterations`` sweeps) neither ends nor extends
        a streak below ``exact_after`` (measured on the paper-ε Case 1 at Δt = 5e-5:
        frozen attempts failed and converged in 23–25 sweeps on alternate steps, so a
        streak that any converged frozen step ended never reached exact_after, nor Δt
        its doubling); at or above it, it is a slow probe and continues the hold."""
        c = self.control
        if exact:
            self._streak += 1
        elif iterations <= c.grow_iterations:
            self._streak = 0  # frozen sweeps converged easily: the streak ends
        elif self._streak >= c.exact_after:
            self._streak += 1

    def _sweeps(self, exact: bool) -> str:
        return "frozen" if self.control.operators == "frozen" and not exact else "exact"

    # --- cuts -------------------------------------------------------------------
    def _cut(self, attempt: Attempt) -> Attempt | None:
        """Δt/2 from the prediction, or None without ``cut_steps`` or after ``max_cuts``."""
        c = self.control
        if not c.cut_steps or attempt.cuts >= c.max_cuts:
            return None
        return replace(attempt, dt=attempt.dt * 0.5, cuts=attempt.cuts + 1, warm=False)

    # --- growth with back-off ---------------------------------------------------
    def _grow(self, cuts: int, dt: float, iterations: int) -> None:
        """Keep a cut Δt, count easy steps, double Δt after enough of them, back off.

        The back-off was measured on the paper-ε Case 1 at t = 0.092–0.096: without it
        Δt = 1e-4 diverged at every 4th step, each time after 3 easy steps at 5e-5."""
        c = self.control
        if c.grow_after <= 0:
            return
        if self._grew:  # this step tested a doubled Δt
            self._backoff = min(self._backoff + 1, c.grow_backoff) if cuts else 0
            self._grew = False
        if cuts:
            self._dt, self._easy = dt, 0
        elif iterations <= c.grow_iterations:
            self._easy += 1
            if self._easy >= c.grow_after * 2**self._backoff and self._dt < self.dt_nominal:
                self._dt, self._easy, self._grew = min(2.0 * self._dt, self.dt_nominal), 0, True
        else:
            self._easy = 0
