"""The sub-iteration loop of one step: sweeps CH → B → NS until the stopping rule decides.

:func:`fixed_point` drives any :class:`CoupledProblem` from the extrapolated initial
guess (or a warm iterate) and returns a :class:`FixedPointResult` whose status is one
of :data:`CONVERGED`, :data:`STALLED`, :data:`DIVERGED` or :data:`MAX_ITER`. The sweep
may be accelerated by :class:`Aitken` relaxation or :class:`Anderson` mixing
(``SubIterationControl.acceleration``), and with frozen operators the loop asks the
problem to re-factorise after a slow sweep.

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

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


class Aitken:
    """Aitken's dynamic relaxation factor in the Irons–Tuck form.

    The first sweep takes ω_0 = ``omega0`` (unclipped); each later one
    ω_κ = −ω_{κ−1} ⟨r_{κ−1}, r_κ − r_{κ−1}⟩ / ‖r_κ − r_{κ−1}‖² (the previous factor
    kept when r_κ = r_{κ−1}), clipped to [``omega_min``, ``omega_max``]. For an affine
    sweep of one rate q it is 1/(1 − q) from the second sweep on, the exact fixed point.
    """

    def __init__(
        self, omega0: float, omega_min: float, omega_max: float, inner: Callable[[Any, Any], float]
    ) -> None:
        self.omega = omega0
        self.omega_min = omega_min
        self.omega_max = omega_max
        self.inner = inner
        self.omegas: list[float] = []  # every factor returned, in order
        self.r_prev: Any = None

    def factor(self, r: Any) -> float:
        """The factor ω_κ for the sweep residual r = r_κ (recorded in ``omegas``)."""
        if self.r_prev is not None:
            dr = r - self.r_prev
            denom = self.inner(dr, dr)
            if denom > 0.0:
                self.omega = -self.omega * self.inner(self.r_prev, dr) / denom
            self.omega = min(max(self.omega, self.omega_min), self.omega_max)
        self.omegas.append(self.omega)
        self.r_prev = r
        return self.omega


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
        for c, dg in zip(gamma, self.dG, strict=True):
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
    """The outcome of one attempt at a step: status, sweeps and each sweep's increments."""

    status: str
    iterations: int
    history: list[dict[str, float]] = field(default_factory=list)
    accept_stall: bool = True
    omegas: list[float] = field(default_factory=list)  # Aitken factors used

    @property
    def accepted(self) -> bool:
        """Converged, or stalled at round-off with ``accept_stall``."""
        return self.status == CONVERGED or (self.status == STALLED and self.accept_stall)

    @property
    def last(self) -> dict[str, float]:
        """The last sweep's relative increments (empty before any sweep)."""
        return self.history[-1] if self.history else {}


def _classify(history: list[float], control: SubIterationControl) -> str | None:
    """The outcome so far from the largest increment of each sweep, or None to keep iterating."""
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


def fixed_point(
    problem: CoupledProblem, control: SubIterationControl, *, warm: bool = False
) -> FixedPointResult:
    """Sub-iterate the sweep CH → B → NS until the stopping rule decides.

    Each sweep stores the iterate, runs the sub-problem solves in order and reads the
    relative increments. With r the largest increment of the sweep, and "before" /
    "recent" the smallest r before / within the last ``stall_window`` sweeps, the rule
    (the knobs are ``SubIterationControl``'s) is, in this order:

    - diverged: r is not finite or exceeds ``divergence_limit``, or a solve raised
      :class:`SweepError` (reported as the increment ``solve_failed = inf``);
    - converged: r < ``tol``;
    - stalled: r ≤ ``stall_tol`` and recent > 0.8 · before (the last window gained
      less than 20 %: a round-off floor);
    - diverged: recent ≥ 0.5 and recent ≥ before (no contraction at order one);
    - after ``max_iter`` sweeps: diverged if recent > 2 · before, else max_iter.

    Between sweeps, with ``operators = "frozen"`` (and ``refresh_ratio > 0``), a sweep
    whose r exceeds ``refresh_ratio`` times the previous one's is followed by
    ``problem.refresh_operators()``; then Aitken relaxation or Anderson mixing
    (``acceleration``) updates the iterate. The deciding sweep is neither refreshed
    after nor accelerated.

    Args:
        problem: the problem to sweep; :class:`RelaxableProblem` for Aitken,
            :class:`AcceleratedProblem` for Anderson.
        control: the stopping rule, acceleration and operator refresh.
        warm: start from the problem's current iterate instead of the extrapolated
            initial guess (``problem.predict()``).

    Returns:
        The status, the number of sweeps, each sweep's increments and the Aitken factors.
    """
    if not warm:
        problem.predict()
    history: list[dict[str, float]] = []
    worst: list[float] = []
    aitken = anderson = None
    if control.acceleration == "aitken":
        aitken = Aitken(control.omega0, control.omega_min, control.omega_max, problem.inner)  # type: ignore[attr-defined]
    elif control.acceleration == "anderson":
        anderson = Anderson(control.anderson_depth, problem.inner)  # type: ignore[attr-defined]
    omegas = aitken.omegas if aitken is not None else []
    frozen = control.operators == "frozen" and control.refresh_ratio > 0.0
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
        if aitken is not None:
            problem.relax(aitken.factor(problem.sweep_residual()))  # type: ignore[attr-defined]
        elif anderson is not None:
            problem.set_iterate(anderson.update(*problem.iterate_pair()))  # type: ignore[attr-defined]
