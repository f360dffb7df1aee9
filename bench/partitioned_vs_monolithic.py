"""Partitioned (Algorithm 1) vs monolithic (Newton on the same half-step system) on a
manufactured case: same mesh, same Δt, one run each, errors and cost per step.

    .venv/bin/python bench/partitioned_vs_monolithic.py [--case mms-case1] [--level 3] --json OUT
    .venv/bin/mpiexec -n 2 .venv/bin/python bench/partitioned_vs_monolithic.py --json OUT

Cost per step is wall time of the time loop divided by the steps (set-up and form
compilation excluded). Wall-clock on a noisy machine: compare within one run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from mpi4py import MPI

from diffuse_fsi import load_case
from diffuse_fsi.mms import build_level_problem, relative_errors
from diffuse_fsi.monolithic import MonolithicProblem
from diffuse_fsi.scheme import time_steps
from diffuse_fsi.timing import PhaseTimer


def run(case, level: int, scheme: str) -> dict:
    timer = PhaseTimer()
    problem, dt = build_level_problem(case, level, MPI.COMM_WORLD, timer=timer)
    driver = MonolithicProblem(problem) if scheme == "monolithic" else problem
    timer.reset()
    steps, sweeps = 0, 0
    t0 = time.perf_counter()
    for info in time_steps(driver, dt=dt, t_end=case.time.end, control=case.subiterations):
        steps += 1
        sweeps += info.subiterations
    wall = time.perf_counter() - t0
    out = {
        "s_per_step": wall / steps,
        "steps": steps,
        "errors": {k: v for k, v in relative_errors(problem, info.t).items()},
        "phases_s": timer.as_dict(),
    }
    if scheme == "monolithic":
        its = driver.newton_iterations
        out["newton_iterations_mean"] = sum(its) / len(its)
    else:
        out["subiterations_mean"] = sweeps / steps
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="mms-case1", help="a manufactured case (mms-case1, mms-case2, a .toml)")
    ap.add_argument("--level", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    case = load_case(args.case)
    part = run(case, args.level, "partitioned")
    mono = run(case, args.level, "monolithic")
    rel = {k: abs(mono["errors"][k] - part["errors"][k]) / part["errors"][k] for k in part["errors"]}
    result = {
        "case": args.case,
        "level": args.level,
        "ranks": MPI.COMM_WORLD.size,
        "partitioned_s_per_step": part["s_per_step"],
        "monolithic_s_per_step": mono["s_per_step"],
        "ratio_monolithic_over_partitioned": mono["s_per_step"] / part["s_per_step"],
        "errors_partitioned": part["errors"],
        "errors_monolithic": mono["errors"],
        "errors_relative_difference": rel,
        "partitioned": part,
        "monolithic": mono,
    }
    if MPI.COMM_WORLD.rank == 0:
        print(f"{args.case} level {args.level} on {result['ranks']} rank(s):")
        print(f"  partitioned {part['s_per_step']:.3f} s/step ({part['subiterations_mean']:.2f} sweeps/step)")
        print(f"  monolithic  {mono['s_per_step']:.3f} s/step ({mono['newton_iterations_mean']:.2f} Newton its/half step)")
        print(f"  ratio monolithic/partitioned {result['ratio_monolithic_over_partitioned']:.2f}")
        for k in part["errors"]:
            print(f"  {k}: {part['errors'][k]:.6e} vs {mono['errors'][k]:.6e} (relative difference {rel[k]:.1e})")
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(result, indent=2))
            print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
