"""Per-sweep increments of one time step from a run's checkpoint, under variants of
the sub-iteration control (the contact-step measurements of docs/performance.md).

    .venv/bin/python bench/sweep_history.py RUN_DIR base acceleration=aitken \\
        acceleration=anderson,refresh_ratio=0.0 acceleration=none,operators=current
    .venv/bin/python bench/sweep_history.py RUN_DIR base --dt-scale 0.5
    .venv/bin/python bench/sweep_history.py RUN_DIR base --set stabilisation.supg_phi=1.0
    .venv/bin/python bench/sweep_history.py RUN_DIR held=true \
        held=true,exact_subproblems=elastic_tensor+navier_stokes held=true,exact_subproblems=navier_stokes

Each variant (``base``: the run's own control; else ``key=value,...`` of
``[subiterations]``, lists joined by ``+``; ``held=true``: the step starts with exact
sweeps of ``exact_subproblems``, the others frozen, as a held step of the run does)
starts from the same checkpointed state and the run's next
Δt (its step controller state, capped by its Courant condition), and prints the
relative increments of v, φ, B per sweep, the Aitken factors, the outcome and the
wall time. Run it on the rank count that wrote the checkpoint. Nothing is written
to RUN_DIR. Timings are wall-clock on a possibly busy machine; the first variant
also pays the form compilation.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from mpi4py import MPI

from diffuse_fsi.cases import build_problem
from diffuse_fsi.config import load_case
from diffuse_fsi.drivers.run import controller_from
from diffuse_fsi.io.checkpoint import CheckpointSet, CheckpointStore
from diffuse_fsi.scheme import fixed_point


def parse_variant(text: str, control):
    """(control, held) of a variant."""
    if text == "base":
        return control, False
    changes = {}
    held = False
    for item in text.split(","):
        key, value = item.split("=", 1)
        if key == "held":
            held = value.lower() == "true"
            continue
        current = getattr(control, key)  # AttributeError names an unknown key
        if isinstance(current, bool):
            changes[key] = value.lower() == "true"
        elif isinstance(current, tuple):
            changes[key] = tuple(value.split("+"))
        else:
            changes[key] = type(current)(value)
    return dataclasses.replace(control, **changes), held


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("variants", nargs="+")
    ap.add_argument("--set", action="append", default=[], help="case override (rebuilds the forms)")
    ap.add_argument("--dt-scale", type=float, default=1.0)
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    case = load_case(args.run_dir / "case.toml", args.set)
    ckpt = CheckpointSet(CheckpointStore(args.run_dir / "checkpoint", comm).select(), comm)
    points = ckpt.load_points() if case.mesh.remesh_every else None
    if points is not None:
        from diffuse_fsi.cases import adapted_mesh

        problem = build_problem(case, comm, msh=adapted_mesh(case, points, comm))
    else:
        problem = build_problem(case, comm)
    problem.mesh_points = points
    meta = ckpt.load(problem)
    step, t0, controller = int(meta["step"]), float(meta["t"]), controller_from(meta)
    dt = controller.next_dt or case.time.dt
    if case.time.cfl > 0:
        dt = min(dt, problem.convective_dt(case.time.cfl, case.time.cfl_where))
    dt *= args.dt_scale
    root = comm.rank == 0
    if root:
        print(f"{args.run_dir}: step {step}, t = {t0:.6g}, dt = {dt:.4g}", flush=True)
    for text in args.variants:
        control, held = parse_variant(text, case.subiterations)
        problem.use_frozen_operators(control.operators == "frozen")
        problem.refresh_operators()
        ckpt.load(problem)
        wall = time.perf_counter()
        problem.prepare_step(t0, dt)
        if held:
            problem.use_frozen_operators(False, control.exact_subproblems)
        result = fixed_point(problem, control)
        wall = time.perf_counter() - wall
        if root:
            print(f"== {text}: {result.status} after {result.iterations} sweeps, {wall:.1f} s", flush=True)
            for i, inc in enumerate(result.history):
                omega = f" omega={result.omegas[i]:.3f}" if i < len(result.omegas) else ""
                print(f"  {i:2d} " + " ".join(f"{k}={x:.2e}" for k, x in inc.items()) + omega, flush=True)


if __name__ == "__main__":
    main()
