"""Cost of a time step, split into assembly, solve and everything else per sub-problem.

    .venv/bin/python bench/step_cost.py --case falling-ball-case1 --preset quick --steps 50 --json OUT
    .venv/bin/python bench/step_cost.py --case mms-case1 --level 3 --steps 16 --json OUT
    .venv/bin/python bench/step_cost.py --case falling-ball-case1 --preset quick --steps 20 \\
        --set subiterations.acceleration=none          # compare: without Aitken
    .venv/bin/mpiexec -n 2 .venv/bin/python bench/step_cost.py ...   # on 2 ranks

Set-up (mesh, form compilation, first assembly) is excluded: the clock starts
after the first step, whose cost is reported separately. "other" is the step
time not inside any assembly or linear solve (increments, extrapolation, mass
correction, Python of the loop). Timings are wall-clock on a noisy machine:
compare within one run; nothing here is a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import time
from collections import defaultdict
from pathlib import Path

from mpi4py import MPI

from diffuse_fsi.scheme import time_steps
from diffuse_fsi.timing import PhaseTimer


def build(args: argparse.Namespace, timer: PhaseTimer):
    """(problem, dt, control, description) of a run case or a manufactured level."""
    comm = MPI.COMM_WORLD
    from diffuse_fsi.cases import build_problem, load_builtin_or_file

    case = load_builtin_or_file(args.case, args.set, args.preset)
    if case.manufactured.solution:
        from diffuse_fsi.mms import build_level_problem

        problem, dt = build_level_problem(case, args.level, comm, timer=timer)
        return problem, dt, case.subiterations, f"{args.case} level {args.level}"
    problem = build_problem(case, comm, timer=timer)
    return problem, case.time.dt, case.subiterations, f"{args.case} preset {args.preset}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", required=True, help="a run case (name or .toml) or mms-case1/mms-case2")
    ap.add_argument("--preset", default=None)
    ap.add_argument("--level", type=int, default=3, help="manufactured level (default 3, the finest of the study)")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    timer = PhaseTimer()
    t0 = time.perf_counter()
    problem, dt, control, what = build(args, timer)
    setup_s = time.perf_counter() - t0
    control = dataclasses.replace(control, cut_steps=True)
    steps = time_steps(problem, dt=dt, t_end=1e30, control=control)
    t1 = time.perf_counter()
    first = next(steps)
    first_s = time.perf_counter() - t1
    timer.reset()
    counts0 = {s.name: dict(s.counts) for s in problem.solvers()}
    iters, cuts = [], 0
    t2 = time.perf_counter()
    for _ in range(args.steps):
        info = next(steps)
        iters.append(info.subiterations)
        cuts += info.cuts
    wall = time.perf_counter() - t2
    phases: dict[str, dict[str, float]] = defaultdict(dict)
    for group, ph in timer.as_dict().items():
        for phase, s in ph.items():
            phases[group][phase] = s / args.steps
    # exact solves (assembly + factorisation) and defect corrections per step
    solves = {
        s.name: {k: (s.counts[k] - counts0[s.name][k]) / args.steps for k in s.counts} for s in problem.solvers()
    }
    # operator solves and defect corrections; operator and residual assemblies
    solve = (timer.total("solve") + timer.total("correct")) / args.steps
    assemble = (timer.total("assemble") + timer.total("residual")) / args.steps
    per_step = wall / args.steps
    out = {
        "case": what,
        "ranks": comm.size,
        "steps": args.steps,
        "dt": dt,
        "overrides": args.set,
        "setup_s": setup_s,
        "first_step_s": first_s,
        "first_step_subiterations": first.subiterations,
        "time_per_step_s": per_step,
        "time_per_subiteration_s": per_step / (sum(iters) / len(iters)),
        "fraction_solve": solve / per_step,
        "fraction_assemble": assemble / per_step,
        "fraction_other": 1.0 - (solve + assemble) / per_step,
        "subiterations_mean": sum(iters) / len(iters),
        "cuts": cuts,
        "phases": dict(phases),
        "solves_per_step": solves,
        # peak resident memory of each rank (ru_maxrss is in KiB on Linux)
        "max_rss_mb_per_rank": [m / 1024.0 for m in comm.allgather(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)],
        "unknowns": {
            "navier_stokes": problem.W_ns.dofmap.index_map.size_global * problem.W_ns.dofmap.index_map_bs,
            "cahn_hilliard": problem.W_ch.dofmap.index_map.size_global * problem.W_ch.dofmap.index_map_bs,
            "B": problem.V_B.dofmap.index_map.size_global * problem.V_B.dofmap.index_map_bs,
        },
    }
    if comm.rank == 0:
        print(f"{what}: {args.steps} steps after the first, {comm.size} rank(s), dt = {dt:g}")
        print(f"  unknowns: {out['unknowns']}")
        print(f"  peak memory per rank: {', '.join(f'{m:.0f} MB' for m in out['max_rss_mb_per_rank'])}")
        print(f"  set-up {setup_s:.2f} s, first step {first_s:.2f} s ({first.subiterations} sub-iterations)")
        print(f"  {per_step:.3f} s per step, {out['subiterations_mean']:.2f} sub-iterations per step "
              f"({out['time_per_subiteration_s']:.3f} s each), {cuts} cuts")  # fmt: skip
        print(f"  solve {out['fraction_solve']:.1%}  assemble {out['fraction_assemble']:.1%}  "
              f"other {out['fraction_other']:.1%}")  # fmt: skip
        cols = ("assemble", "solve", "residual", "correct")
        print(f"  {'sub-problem':<16}" + "".join(f"{c:>10}" for c in cols) + f"{'other':>10}   (s per step)")
        for group in sorted(phases):
            ph = phases[group]
            print(f"  {group:<16}" + "".join(f"{ph.get(c, 0):10.4f}" for c in cols)
                  + f"{ph.get('other', 0) + ph.get('increments', 0):10.4f}")  # fmt: skip
        print("  solves per step: " + ", ".join(
            f"{name} {c['exact']:.2f} exact + {c['corrections']:.2f} corrections" for name, c in solves.items()
        ))  # fmt: skip
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(out, indent=2))
            print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
