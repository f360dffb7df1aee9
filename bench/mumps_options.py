"""MUMPS factorisation time under ordering and compression options, on the
Navier–Stokes and Cahn–Hilliard matrices of the first step of a case.

    .venv/bin/python bench/mumps_options.py [--case falling-ball-case1] [--preset medium] [--variants default,METIS]

For each variant: the first set-up (analysis + factorisation), a numerical
re-factorisation of the same matrix, one solve and its relative residual. Nothing
here is a test; run it on an idle machine.
"""

from __future__ import annotations

import argparse
import time

from mpi4py import MPI
from petsc4py import PETSc

from diffuse_fsi import cases

VARIANTS: dict[str, dict[str, object]] = {
    "default": {},
    "METIS": {"mat_mumps_icntl_7": 5},
    "AMD": {"mat_mumps_icntl_7": 0},
    "SCOTCH": {"mat_mumps_icntl_7": 3},
    "BLR 1e-8": {"mat_mumps_icntl_35": 2, "mat_mumps_cntl_7": 1e-8},
    "BLR 1e-6": {"mat_mumps_icntl_35": 2, "mat_mumps_cntl_7": 1e-6},
    "no scaling": {"mat_mumps_icntl_8": 0},
    "no MC64": {"mat_mumps_icntl_6": 0},
    "PETSc LU (nd)": {"pc_factor_mat_solver_type": "petsc", "pc_factor_mat_ordering_type": "nd"},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="falling-ball-case1")
    ap.add_argument("--preset", default="medium")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated labels of VARIANTS to run")
    args = ap.parse_args()
    chosen = {label: VARIANTS[label] for label in args.variants.split(",")}
    case = cases.load_builtin_or_file(args.case, [], preset=args.preset)
    problem = cases.build_problem(case)
    problem.prepare_step(0.0, case.time.dt)
    problem.predict()
    for solver in problem.solvers():
        if solver.name not in ("navier_stokes", "cahn_hilliard"):
            continue
        solver.assemble()
        A = solver.P if solver.P is not None else solver.A  # the pinned copy of a singular operator
        print(f"{solver.name}: {A.getSize()[0]} unknowns, {A.getInfo()['nz_used']:.0f} non-zeros")
        b = solver.b.duplicate()
        b.setRandom()
        x, r = b.duplicate(), b.duplicate()
        for i, (label, extra) in enumerate(chosen.items()):
            prefix = f"mumps_bench_{solver.name}_{i}_"
            opts = PETSc.Options()
            for key, value in {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps", **extra}.items():
                opts[prefix + key] = value
            ksp = PETSc.KSP().create(MPI.COMM_WORLD)
            ksp.setOptionsPrefix(prefix)
            ksp.setOperators(A)
            ksp.setFromOptions()
            t0 = time.perf_counter()
            ksp.setUp()
            t1 = time.perf_counter()
            A.assemble()  # the same pattern with new values: a numerical re-factorisation
            ksp.setOperators(A)
            t2 = time.perf_counter()
            ksp.setUp()
            t3 = time.perf_counter()
            ksp.solve(b, x)
            t4 = time.perf_counter()
            A.mult(x, r)
            r.axpy(-1.0, b)
            print(f"  {label:<14} first {t1 - t0:6.3f} s  re-factorise {t3 - t2:6.3f} s  "
                  f"solve {t4 - t3:7.4f} s  relative residual {r.norm() / b.norm():.1e}")  # fmt: skip
            ksp.destroy()


if __name__ == "__main__":
    main()
