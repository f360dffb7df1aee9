"""Navier–Stokes preconditioners on one state of the 3D falling sphere, same matrix,
same process (the Navier–Stokes table of docs/performance.md, "Iterative solvers (3D)").

    .venv/bin/python bench/ns_preconditioners.py --cells 16 --eps 0.0625

One step of the case is run, the next Navier–Stokes system is assembled, and each
variant of the shipped FGMRES + Schur fieldsplit (block-Jacobi ILU(0) on the
velocity, Jacobi on selfp) solves it twice: with its set-up, and again with the
set-up reused (the frozen-operator corrections). Printed: iterations, times, and
the difference from the shipped variant's solution. Wall-clock; compare within
one run.
"""

from __future__ import annotations

import time

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from _sphere_state import sphere_arguments, sphere_system

ILU = {"fieldsplit_u_pc_type": "bjacobi", "fieldsplit_u_sub_pc_type": "ilu"}
VARIANTS = {
    "shipped: u bjacobi/ILU(0)": {},
    "u bjacobi/ILU(1)": {"fieldsplit_u_sub_pc_factor_levels": 1},
    "u GAMG": {"fieldsplit_u_pc_type": "gamg", "fieldsplit_u_sub_pc_type": None},
    "u SOR": {"fieldsplit_u_pc_type": "sor", "fieldsplit_u_sub_pc_type": None},
    "lower Schur factorisation": {"pc_fieldsplit_schur_fact_type": "lower"},
}


def main() -> None:
    args = sphere_arguments(__doc__)
    comm = MPI.COMM_WORLD
    n = args.cells
    case, problem, solver = sphere_system(n, args.eps, "ns_solver", comm)
    A, b = solver.A, solver.b
    n_owned, start = b.getLocalSize(), A.getOwnershipRange()[0]
    def owned(m):
        return PETSc.IS().createGeneral(np.sort(m[m < n_owned]).astype(PETSc.IntType) + start, comm=comm)

    splits = [("u", owned(problem.map_v)), ("p", owned(problem.map_p))]
    base = {**dict(case.solvers.navier_stokes), **ILU}
    reference = None
    if comm.rank == 0:
        print(f"3D sphere {n}^3, eps = {args.eps}: {A.getSize()[0]} Navier-Stokes unknowns", flush=True)
    for k, (label, change) in enumerate(VARIANTS.items()):
        opts = {key: v for key, v in {**base, **change}.items() if v is not None}
        prefix = f"nsbench{k}_"
        db = PETSc.Options()
        for key, value in opts.items():
            db[prefix + key] = value
        ksp = PETSc.KSP().create(comm)
        ksp.setOptionsPrefix(prefix)
        ksp.setOperators(A)
        if solver.nullspace is not None:
            A.setNullSpace(solver.nullspace)
        ksp.getPC().setType("fieldsplit")
        ksp.getPC().setFieldSplitIS(*splits)
        ksp.setFromOptions()
        x = b.duplicate()
        t0 = time.perf_counter()
        ksp.solve(b, x)
        t_first, its_first = time.perf_counter() - t0, ksp.getIterationNumber()
        t0 = time.perf_counter()
        ksp.solve(b, x)
        t_again, its_again = time.perf_counter() - t0, ksp.getIterationNumber()
        if solver.nullspace is not None:
            solver.nullspace.remove(x)
        if reference is None:
            reference = x.copy()
        diff = (x - reference).norm() / reference.norm()
        if comm.rank == 0:
            print(f"{label:28s} reason {ksp.getConvergedReason():3d}  its {its_first:4d}  {t_first:7.2f} s  "
                  f"(set-up reused: its {its_again:4d}  {t_again:7.2f} s)  vs shipped {diff:.1e}", flush=True)  # fmt: skip
        for key in opts:
            del db[prefix + key]
        ksp.destroy()


if __name__ == "__main__":
    main()
