"""Wall time of the full Example 1 study (both cases, levels 0-3) with a per-phase
breakdown (compile / assemble / solve / other, per sub-problem).

    .venv/bin/python bench/convergence_study.py [--levels 0,1,2,3] [--json OUT]
    .venv/bin/mpiexec -n 2 .venv/bin/python bench/convergence_study.py

Timings are wall-clock on a noisy shared machine: compare within one run.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict

from mpi4py import MPI

from diffuse_fsi import load_case
from diffuse_fsi.mms import run_level


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--levels", default="0,1,2,3")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    levels = [int(s) for s in args.levels.split(",")]
    comm = MPI.COMM_WORLD
    out: dict = {"ranks": comm.size, "cases": {}}
    t_all = time.perf_counter()
    for name in ("mms-case1", "mms-case2"):
        case = load_case(name)
        t0 = time.perf_counter()
        phases: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        per_level = []
        for lv in levels:
            t1 = time.perf_counter()
            r = run_level(case, lv, comm)
            wall = time.perf_counter() - t1
            for group, d in r.timings.items():
                for phase, s in d.items():
                    phases[group][phase] += s
            per_level.append({"level": lv, "wall_s": wall, "steps": r.steps, "subiterations_mean": r.subiterations_mean})
        wall = time.perf_counter() - t0
        accounted = sum(s for d in phases.values() for s in d.values())
        out["cases"][name] = {
            "wall_s": wall,
            "levels": per_level,
            "phases_s": {g: dict(d) for g, d in phases.items()},
            "unaccounted_s": wall - accounted,
        }
    out["total_wall_s"] = time.perf_counter() - t_all
    if comm.rank == 0:
        for name, c in out["cases"].items():
            print(f"{name}: {c['wall_s']:.1f} s")
            for g, d in sorted(c["phases_s"].items()):
                print("   " + f"{g:<16}" + "  ".join(f"{p} {s:7.2f}s" for p, s in sorted(d.items())))
            print(f"   {'unaccounted':<16}{c['unaccounted_s']:7.2f}s (mesh, spaces, JIT of diagnostics, errors)")
        print(f"total {out['total_wall_s']:.1f} s on {comm.size} rank(s)")
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
