"""Validation runs against published data (:mod:`diffuse_fsi.reference`).

:func:`run_cavity` runs a lid-driven cavity case (e.g. the shipped
``lid-driven-cavity``) in memory — no output files — and returns the velocity
profiles on the two centrelines at the Ghia, Ghia & Shin (1982) points, the
deviations from them and the history of the relative rate of change of v per
unit time, ‖vⁿ⁺¹ − vⁿ‖_L² / (‖vⁿ⁺¹‖_L² Δt), which goes to zero at a steady state.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from mpi4py import MPI

from diffuse_fsi.config import Case
from diffuse_fsi.reference import GHIA_RE100_U, GHIA_RE100_V


@dataclass
class CavityResult:
    """Centreline profiles of the last time level (same on every rank)."""

    t: float
    steps: int
    wall_s: float
    y: np.ndarray  # Ghia Table I points on x = 0.5
    u: np.ndarray  # computed u(0.5, y)
    x: np.ndarray  # Ghia Table II points on y = 0.5
    v: np.ndarray  # computed v(x, 0.5)
    times: np.ndarray  # t of every step
    rates: np.ndarray  # ‖vⁿ⁺¹ − vⁿ‖ / (‖vⁿ⁺¹‖ Δt) of every step
    subiterations: np.ndarray
    phi_deviation: float  # max |φⁿ − 1| over the mesh (a pure fluid keeps φ ≡ 1)
    dense: dict[str, np.ndarray] = field(default_factory=dict)  # "s", "u", "v" on a fine line

    @property
    def u_error(self) -> np.ndarray:
        return self.u - GHIA_RE100_U[:, 1]

    @property
    def v_error(self) -> np.ndarray:
        return self.v - GHIA_RE100_V[:, 1]

    @property
    def max_u_error(self) -> float:
        return float(np.abs(self.u_error).max())

    @property
    def max_v_error(self) -> float:
        return float(np.abs(self.v_error).max())

    @property
    def final_rate(self) -> float:
        return float(self.rates[-1])


def run_cavity(
    case: Case,
    comm: MPI.Comm = MPI.COMM_WORLD,
    *,
    dense: int = 0,
    progress: Callable[[Any, float], None] | None = None,
) -> CavityResult:
    """Run ``case`` (on the unit square) from rest to ``case.time.end``; sample the centreline velocities
    (``dense`` > 0: also on that many equispaced points of each centreline).
    ``progress(step_info, rate)`` is called after every step."""
    import dolfinx.fem as fem
    import ufl

    from diffuse_fsi.cases import build_problem
    from diffuse_fsi.probes import evaluate
    from diffuse_fsi.scheme import time_steps

    if tuple(case.domain.lower) != (0.0, 0.0) or tuple(case.domain.upper) != (1.0, 1.0):
        raise ValueError(f"the Ghia data are for the unit square, got {case.domain.lower} .. {case.domain.upper}")
    t_wall = time.perf_counter()
    problem = build_problem(case, comm)
    v_new = fem.Function(problem.V_v)
    v_old = fem.Function(problem.V_v)
    diff_form = fem.form(ufl.inner(v_new - v_old, v_new - v_old) * ufl.dx)
    norm_form = fem.form(ufl.inner(v_new, v_new) * ufl.dx)
    v_old.x.array[:] = problem.ns["n"].x.array[problem.map_v]
    times, rates, subits = [], [], []
    t, steps = 0.0, 0
    for info in time_steps(problem, dt=case.time.dt, t_end=case.time.end, control=case.subiterations):
        v_new.x.array[:] = problem.ns["n"].x.array[problem.map_v]
        diff, norm = comm.allreduce(
            np.array([fem.assemble_scalar(diff_form), fem.assemble_scalar(norm_form)]), op=MPI.SUM
        )
        times.append(info.t)
        rates.append(math.sqrt(max(diff, 0.0)) / max(math.sqrt(max(norm, 0.0)), 1e-300) / info.dt)
        subits.append(info.subiterations)
        if progress is not None:
            progress(info, rates[-1])
        v_old.x.array[:] = v_new.x.array
        t, steps = info.t, info.step
    phi = problem.ch["n"].x.array[problem.map_phi]
    phi_dev = comm.allreduce(float(np.abs(phi - 1.0).max()) if phi.size else 0.0, op=MPI.MAX)
    y = GHIA_RE100_U[:, 0]
    x = GHIA_RE100_V[:, 0]
    u = evaluate(v_new, np.column_stack([np.full_like(y, 0.5), y]))[:, 0]
    v = evaluate(v_new, np.column_stack([x, np.full_like(x, 0.5)]))[:, 1]
    extra: dict[str, np.ndarray] = {}
    if dense > 0:
        s = np.linspace(0.0, 1.0, dense)
        extra["s"] = s
        extra["u"] = evaluate(v_new, np.column_stack([np.full_like(s, 0.5), s]))[:, 0]
        extra["v"] = evaluate(v_new, np.column_stack([s, np.full_like(s, 0.5)]))[:, 1]
    return CavityResult(
        t=t, steps=steps, wall_s=time.perf_counter() - t_wall, y=y, u=u, x=x, v=v,
        times=np.array(times), rates=np.array(rates), subiterations=np.array(subits), phi_deviation=phi_dev, dense=extra,
    )  # fmt: skip
