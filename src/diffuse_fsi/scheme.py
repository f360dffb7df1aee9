"""Algorithm 1: half steps, strongly coupled sub-iterations, extrapolation.

The scheme owns the loops and knows no physics: it drives any object that
implements :class:`CoupledProblem` (the FEM problem, or a cheap fake in the unit
tests). Time stepping is a generator yielding :class:`StepInfo`; writers,
diagnostics, progress bars and tests are its consumers.

Per step (docs/theory/scheme.md)::

    prepare_step(tⁿ, Δt)          # Δt/2, data at t^{n+1/2}
    predict()                     # z_(0) = 3/2 zⁿ − 1/2 z^{n−1}
    repeat κ = 0, 1, …:
        store_iterate()           # z_κ ← z_{κ+1}
        CH, then B, then NS       # substeps()
        increments()              # ‖z_{κ+1} − z_κ‖ / ‖z_{κ+1}‖ for v, φ, B
        [relax(ω_κ)]              # Aitken: z_{κ+1} ← z_κ + ω_κ (z̃_{κ+1} − z_κ)
        [set_iterate(…)]          # Anderson: z_{κ+1} ← z̃_{κ+1} − ΔG γ_κ
    until all < tol               # or stall at round-off / divergence / max_iter
                                  # [frozen operators: re-factorise on a slow sweep]
    finish_step()                 # extrapolate to t^{n+1}, shift levels

Aitken's Δ² in the Irons–Tuck form (as in partitioned FSI, Küttler & Wall 2008):
with the sweep residual r_κ = z̃_{κ+1} − z_κ (scaled per field by the problem),
ω_κ = −ω_{κ−1} ⟨r_{κ−1}, r_κ − r_{κ−1}⟩ / ‖r_κ − r_{κ−1}‖², clipped to
[omega_min, omega_max]; ω_0 = omega0.

Anderson acceleration (type II, Walker & Ni 2011, SIAM J. Numer. Anal. 49:1715) of
depth m: with x_κ = z_κ, g_κ = z̃_{κ+1} (the sweep's output) and f_κ = g_κ − x_κ in
the problem's scaled coordinates, γ_κ minimises ‖f_κ − ΔF γ‖ over the last m
differences ΔF = [f_{j+1} − f_j], and z_{κ+1} = g_κ − ΔG γ_κ with ΔG = [g_{j+1} − g_j].
For an affine sweep in n ≤ m unknowns it is exact after n + 1 mixed sweeps (it is
equivalent to GMRES there), where Aitken's single factor treats every error mode alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Protocol, Sequence

from diffuse_fsi.parameters import SubIterationControl


class CoupledProblem(Protocol):
    """What the scheme needs of a problem."""

    def prepare_step(self, t_n: float, dt: float) -> None: ...
    def predict(self) -> None: ...
    def store_iterate(self) -> None: ...
    def substeps(self) -> Sequence[tuple[str, Callable[[], None]]]: ...
    def increments(self) -> dict[str, float]: ...
    def finish_step(self) -> None: ...


class RelaxableProblem(CoupledProblem, Protocol):
    """What Aitken relaxation needs in addition (``acceleration = "aitken"``)."""

    def sweep_residual(self) -> Any: ...  # r = z̃_{κ+1} − z_κ, scaled, local part
    def inner(self, a: Any, b: Any) -> float: ...  # global inner product
    def relax(self, omega: float) -> None: ...  # z_{κ+1} ← z_κ + ω (z̃_{κ+1} − z_κ)


class AcceleratedProblem(CoupledProblem, Protocol):
    """What Anderson acceleration needs in addition (``acceleration = "anderson"``)."""

    def iterate_pair(self) -> tuple[Any, Any]: ...  # (z_κ, z̃_{κ+1}), scaled, local part
    def inner(self, a: Any, b: Any) -> float: ...  # global inner product
    def set_iterate(self, z: Any) -> None: ...  # z_{κ+1} ← z (scaled, local part)


class Anderson:
    """Type-II Anderson mixing of depth ``depth`` on global vectors (local parts),
    restarted when the residual jumps.

    Safeguard: a sweep whose residual f = g − x is more than ``RESTART_GROWTH`` = 4
    times the previous sweep's (in ``inner``) clears the history and takes the plain
    sweep, g. Measured without it on the paper-ε Case 2 (t = 0.0147, frozen
    operators): v and φ converged to 1e-7 and 1e-15, then B's increment jumped from
    1e-5 to 1.5e-3 and locked into a two-cycle, 1.4e-3 / 1.5e-4, for 26 sweeps; with
    the restart the step converges in 6 sweeps (Aitken: 4, no acceleration: 9). A
    smaller threshold is wrong where the plain sweep diverges: on the paper-ε Case 1
    contact step the mixed residual grows by up to 1.8× between sweeps on its way to
    convergence (26 sweeps, with or without this safeguard), and restarting at every
    growth leaves the divergent plain sweep to blow up. The restart is taken at most
    once per step, which is all the Case 2 two-cycle needs, so that a divergent plain
    sweep cannot be restarted into repeatedly (a non-finite defect correction ended
    the paper-ε Case 1 run at its second contact with repeated restarts allowed; that
    they caused it is not established). ``restart = False`` turns the safeguard off.
    """

    RESTART_GROWTH = 4.0

    def __init__(self, depth: int, inner: Callable[[Any, Any], float], *, restart: bool = True) -> None:
        self.depth = depth
        self.inner = inner
        self.restart = restart
        self.restarts = 0
        self.dF: list[Any] = []
        self.dG: list[Any] = []
        self.f_prev: Any = None
        self.g_prev: Any = None
        self._f_prev_sq = 0.0

    def update(self, x: Any, g: Any) -> Any:
        """The next iterate from the sweep's input x and output g."""
        import numpy as np

        f = g - x
        f_sq = self.inner(f, f)
        jump = self.f_prev is not None and f_sq > self.RESTART_GROWTH**2 * self._f_prev_sq
        if self.restart and not self.restarts and jump:
            self.dF.clear()
            self.dG.clear()
            self.f_prev = None
            self.restarts += 1
        if self.f_prev is not None:
            self.dF.append(f - self.f_prev)
            self.dG.append(g - self.g_prev)
            if len(self.dF) > self.depth:
                self.dF.pop(0)
                self.dG.pop(0)
        self.f_prev, self.g_prev, self._f_prev_sq = f, g, f_sq
        m = len(self.dF)
        if m == 0:
            return g
        gram = np.array([[self.inner(a, b) for b in self.dF] for a in self.dF])
        rhs = np.array([self.inner(a, f) for a in self.dF])
        # Tikhonov-regularised normal equations: the columns can be nearly dependent
        # once the loop has nearly converged
        gram += 1e-12 * max(np.trace(gram), np.finfo(float).tiny) * np.eye(m)
        gamma = np.linalg.solve(gram, rhs)
        out = g.copy()
        for c, dg in zip(gamma, self.dG):
            out -= c * dg
        return out


class SweepError(RuntimeError):
    """A sub-problem solve failed within a sweep (e.g. a Krylov solve diverged on a
    non-finite residual). The loop counts the attempt as diverged, so that the step
    controller retries it (exact sweeps, then a cut Δt) instead of ending the run."""


#: outcomes of the sub-iteration loop
CONVERGED = "converged"
STALLED = "stalled"  # increments stagnate at a small level (round-off floor)
DIVERGED = "diverged"  # increments grow past the limit, or are not finite
MAX_ITER = "max_iter"  # still contracting (or oscillating) when the count ran out


@dataclass
class FixedPointResult:
    status: str
    iterations: int
    history: list[dict[str, float]] = field(default_factory=list)
    accept_stall: bool = True
    omegas: list[float] = field(default_factory=list)  # Aitken factors used

    @property
    def accepted(self) -> bool:
        return self.status == CONVERGED or (self.status == STALLED and self.accept_stall)

    @property
    def last(self) -> dict[str, float]:
        return self.history[-1] if self.history else {}


class SubIterationError(RuntimeError):
    """A step failed to converge; the message names step, time, outcome and increments."""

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


def _classify(history: list[float], control: SubIterationControl) -> str | None:
    """The outcome so far, or None to keep iterating."""
    r = history[-1]
    if not math.isfinite(r) or r > control.divergence_limit:
        return DIVERGED
    if r < control.tol:
        return CONVERGED
    w = control.stall_window
    if len(history) > w:
        before = min(history[:-w])
        recent = min(history[-w:])
        # stagnation at a small level: the last w sweeps gained less than 20 % on
        # the best increment seen before them (a contraction of rate 0.9 gains 47 %)
        if r <= control.stall_tol and recent > 0.8 * before:
            return STALLED
        # no contraction at order one: relative increments of a geometric blow-up
        # saturate near (q − 1)/q < 1, far below the divergence limit
        if min(history[-w:]) >= 0.5 and recent >= before:
            return DIVERGED
    if len(history) >= control.max_iter:
        if len(history) > w and min(history[-w:]) > 2.0 * min(history[: len(history) - w]):
            return DIVERGED
        return MAX_ITER
    return None


def fixed_point(problem: CoupledProblem, control: SubIterationControl, *, warm: bool = False) -> FixedPointResult:
    """Sub-iterate the sweep CH → B → NS until the stopping rule decides: from the
    extrapolated initial guess, or (``warm``) from the problem's current iterate."""
    if not warm:
        problem.predict()
    history: list[dict[str, float]] = []
    worst: list[float] = []
    omegas: list[float] = []
    aitken = control.acceleration == "aitken"
    anderson = None
    if control.acceleration == "anderson":
        anderson = Anderson(control.anderson_depth, problem.inner)  # type: ignore[attr-defined]
    frozen = control.operators == "frozen" and control.refresh_ratio > 0.0
    r_prev = None
    omega = control.omega0
    while True:
        problem.store_iterate()
        try:
            for _name, solve in problem.substeps():
                solve()
        except SweepError:
            history.append({"solve_failed": math.inf})
            return FixedPointResult(DIVERGED, len(history), history, control.accept_stall, omegas)
        inc = problem.increments()
        history.append(inc)
        worst.append(max(inc.values()) if inc else 0.0)
        status = _classify(worst, control)
        if status is not None:
            return FixedPointResult(status, len(history), history, control.accept_stall, omegas)
        if frozen and len(worst) >= 2 and worst[-1] > control.refresh_ratio * worst[-2]:
            # the frozen operators no longer contract the sweep well: re-factorise
            problem.refresh_operators()  # type: ignore[attr-defined]
        if aitken:
            relaxable: Any = problem
            r = relaxable.sweep_residual()
            if r_prev is not None:
                dr = r - r_prev
                denom = relaxable.inner(dr, dr)
                if denom > 0.0:
                    omega = -omega * relaxable.inner(r_prev, dr) / denom
                omega = min(max(omega, control.omega_min), control.omega_max)
            relaxable.relax(omega)
            omegas.append(omega)
            r_prev = r
        elif anderson is not None:
            accelerated: Any = problem
            accelerated.set_iterate(anderson.update(*accelerated.iterate_pair()))


@dataclass(frozen=True)
class ControllerState:
    """The step controller's state after a step: what the next step (and a restart,
    or a remesh) continues with. Checkpointed key by key."""

    next_dt: float | None = None  # Δt for the next step (None: the nominal Δt)
    easy_steps: int = 0  # easy steps since the last change of Δt
    exact_streak: int = 0  # consecutive steps on exact sweeps (retried, held) or slow probes
    grow_backoff: int = 0  # the next doubling waits grow_after · 2**grow_backoff easy steps
    grew: bool = False  # next_dt was just doubled: the next step tests it


@dataclass
class StepInfo:
    """One accepted step."""

    step: int  # n + 1
    t: float  # t^{n+1}
    dt: float
    subiterations: int
    status: str  # converged | stalled
    increments: dict[str, float]
    cuts: int = 0
    next_dt: float = 0.0  # the step controller's state (ControllerState): Δt for the next step,
    easy_steps: int = 0  # and the count of easy steps since the last change
    sweeps_total: int = 0  # sweeps of every attempt of the step (failed ones and retries too)
    exact_retry: bool = False  # frozen operators failed at this Δt and exact sweeps were used
    failures: tuple[str, ...] = ()  # each failed attempt: Δt, operators, outcome, sweeps, last increments
    exact_held: bool = False  # exact sweeps from the start: frozen ones failed in the steps before
    exact_streak: int = 0  # the held-exact streak,
    grow_backoff: int = 0  # the growth's back-off,
    grew: bool = False  # and whether next_dt was just doubled

    @property
    def controller(self) -> ControllerState:
        """The step controller's state after this step."""
        return ControllerState(self.next_dt, self.easy_steps, self.exact_streak, self.grow_backoff, self.grew)


def time_steps(
    problem: CoupledProblem,
    *,
    dt: float,
    t_end: float,
    t0: float = 0.0,
    step0: int = 0,
    control: SubIterationControl = SubIterationControl(),
    should_stop: Callable[[], bool] | None = None,
    controller: ControllerState = ControllerState(),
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
    the wait. The last step is shortened to land on ``t_end``. ``should_stop`` is
    polled after each step. ``controller`` is the controller's state to begin with
    (a restart continues with ``StepInfo.controller`` of the last step; its
    ``next_dt`` defaults to ``dt``).
    ``dt_limit`` (a Courant condition, say) is polled before each step and caps it
    without changing the controller's state.
    """
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    t = t0
    n = step0
    tiny = 1e-9 * dt
    current = dt if controller.next_dt is None else min(controller.next_dt, dt)
    easy = controller.easy_steps
    # with frozen operators, a failed attempt is retried once with exact sweeps
    # (problem.use_frozen_operators(False, control.exact_subproblems)) before Δt is cut
    fallback = getattr(problem, "use_frozen_operators", None) if control.operators == "frozen" else None
    streak, backoff, grew = controller.exact_streak, controller.grow_backoff, controller.grew
    while t < t_end - tiny:
        step_dt = min(current, t_end - t) if dt_limit is None else min(current, dt_limit(), t_end - t)
        cuts = 0
        exact_retry = False
        sweeps_total = 0
        failures: list[str] = []
        warm = False
        # held: frozen sweeps failed in the last exact_after steps; every
        # (exact_hold + 1)-th step of the streak tries them again
        held = (fallback is not None and control.exact_after > 0 and streak >= control.exact_after
                and (streak - control.exact_after + 1) % (control.exact_hold + 1) != 0)  # fmt: skip
        try:
            if held:
                fallback(False, control.exact_subproblems)  # type: ignore[misc]
            while True:
                problem.prepare_step(t, step_dt)
                result = fixed_point(problem, control, warm=warm)
                warm = False
                sweeps_total += result.iterations
                if result.accepted:
                    break
                kind = "frozen" if control.operators == "frozen" and not (exact_retry or held) else "exact"
                incs = " ".join(f"{k}={v:.2e}" for k, v in result.last.items())
                failures.append(f"dt={step_dt:.4g} {kind}: {result.status} after {result.iterations} sweeps ({incs})")
                if fallback is not None and not (exact_retry or held):
                    # frozen operators failed: retry this Δt with exact sweeps before cutting,
                    # from the frozen attempt's last iterate unless it diverged (the fixed
                    # point is the same; measured on the paper-ε Case 1 second contact, the
                    # frozen attempts stop at max_iter with increments of 1.0–1.5e-6
                    # against tol = 1e-6, and exact sweeps from the prediction need 10 more)
                    exact_retry = True
                    fallback(False, control.exact_subproblems)
                    warm = result.status == MAX_ITER
                    continue
                if not control.cut_steps or cuts >= control.max_cuts:
                    raise SubIterationError(n + 1, t, step_dt, result)
                cuts += 1
                step_dt *= 0.5
        finally:
            exact = exact_retry or held  # the step ended on exact sweeps
            if exact:
                fallback(True, control.exact_subproblems)  # type: ignore[misc]
        problem.finish_step()
        t += step_dt
        n += 1
        if exact:
            streak += 1
        elif result.iterations <= control.grow_iterations:
            streak = 0  # frozen sweeps converged easily: the streak ends
        elif streak >= control.exact_after:
            streak += 1  # a probe that converged slowly keeps the hold
        # else: a slow frozen step neither ends nor extends a streak below exact_after
        # (measured on the paper-ε Case 1 at Δt = 5e-5: frozen attempts failed and
        # converged in 23–25 sweeps on alternate steps, so a streak that any converged
        # frozen step ended never reached exact_after, nor Δt its doubling)
        if control.grow_after > 0:
            if grew:  # this step tested a doubled Δt
                # (measured on the paper-ε Case 1 at t = 0.092-0.096: Δt = 1e-4 diverged at
                # every 4th step, each time after 3 easy steps at 5e-5)
                backoff = min(backoff + 1, control.grow_backoff) if cuts else 0
                grew = False
            if cuts:
                current, easy = step_dt, 0
            elif result.iterations <= control.grow_iterations:
                easy += 1
                if easy >= control.grow_after * 2**backoff and current < dt:
                    current, easy, grew = min(2.0 * current, dt), 0, True
            else:
                easy = 0
        next_dt = current if control.grow_after > 0 else dt
        yield StepInfo(n, t, step_dt, result.iterations, result.status, result.last, cuts, next_dt, easy,
                       sweeps_total, exact_retry, tuple(failures), held, streak, backoff, grew)  # fmt: skip
        if should_stop is not None and should_stop():
            return
