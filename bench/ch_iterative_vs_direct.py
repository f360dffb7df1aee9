"""Cahn–Hilliard on one state of the 3D falling sphere: the shipped row-swapped Schur
fieldsplit (FGMRES) against MUMPS LU, same matrix, same process (the Cahn–Hilliard
table of docs/performance.md, "Iterative solvers (3D)").

    .venv/bin/python bench/ch_iterative_vs_direct.py --cells 16 --eps 0.0625

Prints one JSON line: unknowns, iterations, iterative solve times (two repeats),
LU factorise + solve and solve-only times, their relative difference, peak RSS.
"""

from __future__ import annotations

import json
import resource
import time

from mpi4py import MPI
from petsc4py import PETSc

from _sphere_state import sphere_arguments, sphere_system


def main() -> None:
    args = sphere_arguments(__doc__)
    n = args.cells
    comm = MPI.COMM_WORLD
    _, _, solver = sphere_system(n, args.eps, "ch_solver", comm)
    out: dict = {"cells": n, "eps": args.eps, "unknowns": solver.A.getSize()[0], "iterative_s": []}
    for _ in range(2):
        t0 = time.perf_counter()
        solver._ksp_solve(solver.b, "")
        out["iterative_s"].append(time.perf_counter() - t0)
    x_it = solver.x.copy()
    out["iterations"] = solver.iterations
    ksp = PETSc.KSP().create(comm)
    ksp.setOperators(solver.A)
    ksp.setType("preonly")
    ksp.getPC().setType("lu")
    ksp.getPC().setFactorSolverType("mumps")
    x = solver.b.duplicate()
    t0 = time.perf_counter()
    ksp.solve(solver.b, x)
    out["lu_factor_solve_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ksp.solve(solver.b, x)
    out["lu_solve_only_s"] = time.perf_counter() - t0
    out["rel_diff"] = (x - x_it).norm() / x.norm()
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if comm.rank == 0:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
