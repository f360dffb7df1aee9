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

The package, from the bottom up (each module imports only those below it and
:mod:`diffuse_fsi.parameters`):

- ``fixed_point``: the protocols, Aitken and Anderson acceleration, the loop of one
  attempt (:func:`fixed_point`) and its stopping rule;
- ``controller``: :class:`StepController`, the Δt and operator decisions between
  attempts and steps (exact retry and hold, cuts, growth with back-off), and its
  checkpointed :class:`ControllerState`;
- ``stepping``: :func:`time_steps`, which runs the attempts the controller plans and
  yields :class:`StepInfo`.
"""

from diffuse_fsi.scheme.controller import Attempt, ControllerState, StepController
from diffuse_fsi.scheme.subiteration import (
    CONVERGED,
    DIVERGED,
    MAX_ITER,
    STALLED,
    AcceleratedProblem,
    Aitken,
    Anderson,
    CoupledProblem,
    FixedPointResult,
    RelaxableProblem,
    SweepError,
    fixed_point,
)
from diffuse_fsi.scheme.stepping import StepInfo, SubIterationError, time_steps

__all__ = [
    "CONVERGED", "DIVERGED", "MAX_ITER", "STALLED", "AcceleratedProblem", "Aitken", "Anderson", "Attempt",
    "ControllerState", "CoupledProblem", "FixedPointResult", "RelaxableProblem", "StepController", "StepInfo",
    "SubIterationError", "SweepError", "fixed_point", "time_steps",
]  # fmt: skip
