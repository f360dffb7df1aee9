"""Shared by the 3D solver benchmarks: one state of the falling sphere and its next
assembled system."""

from __future__ import annotations

import argparse
from typing import Any


def sphere_arguments(doc: str) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", type=int, default=16, help="cells per side of the box")
    ap.add_argument("--eps", type=float, default=0.0625)
    return ap.parse_args()


def sphere_system(cells: int, eps: float, which: str, comm: Any) -> tuple[Any, Any, Any]:
    """(case, problem, solver): one step of the 3D sphere at ``cells``³ and ``eps``, then
    the next system of sub-problem ``which`` ("ns_solver", "ch_solver") assembled at
    the predicted iterate."""
    from diffuse_fsi.cases import build_problem, load_builtin_or_file
    from diffuse_fsi.scheme import time_steps

    sets = [f"domain.cells=[{cells},{cells},{cells}]", f"physics.eps={eps}"]
    case = load_builtin_or_file("falling-sphere-3d", sets)
    problem = build_problem(case, comm)
    for info in time_steps(problem, dt=case.time.dt, t_end=1.0001 * case.time.dt, control=case.subiterations):
        pass
    solver = getattr(problem, which)
    problem.prepare_step(info.t, case.time.dt)
    problem.predict()
    solver.assemble()
    return case, problem, solver
