"""A falling elastic ball from Python, with a time loop of your own.

Loads the paper's Example 2, Case 1 (the quick preset), doubles the fluid viscosity,
advances 20 steps with :func:`diffuse_fsi.time_steps` and plots the ball's vertical
velocity. Run it serially or under MPI::

    .venv/bin/python examples/falling_ball.py --out results/example
    .venv/bin/mpiexec -n 2 .venv/bin/python examples/falling_ball.py --out results/example

It writes ``OUT/velocity.png`` and ``OUT/velocity.csv``. The same file opens as a
notebook (``examples/falling_ball.ipynb``, paired with this script by jupytext).
"""

# %%
from __future__ import annotations

import argparse
import csv
import dataclasses
from pathlib import Path

from mpi4py import MPI

import diffuse_fsi as dfsi
from diffuse_fsi.diagnostics import Diagnostics

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", type=Path, default=Path("results/example"))
parser.add_argument("--steps", type=int, default=20)
args, _ = parser.parse_known_args()  # (a notebook kernel passes its own arguments)

# %% [markdown]
# Load a built-in case with a preset, then change a parameter: a case is a frozen
# dataclass, so a variant is a `dataclasses.replace` (or a `--set`-style override
# string passed to `load_case`).

# %%
case = dfsi.load_case("falling-ball-case1", preset="quick")
case = dataclasses.replace(case, physics=dataclasses.replace(case.physics, mu_F=2 * case.physics.mu_F))
print(f"mu_F = {case.physics.mu_F}, eps = {case.physics.eps}, dt = {case.time.dt}")

# %% [markdown]
# Build the discrete problem and advance it with the scheme's generator: each item is
# one accepted step (its time, step size, sub-iterations); the diagnostics read the
# problem's fields after it.

# %%
problem = dfsi.build_problem(case, MPI.COMM_WORLD)
diagnostics = Diagnostics(problem)
rows = []
steps = dfsi.time_steps(problem, dt=case.time.dt, t_end=args.steps * case.time.dt, control=case.subiterations)
for info in steps:
    d = diagnostics(info.dt)
    rows.append({"step": info.step, "t": info.t, "sweeps": info.subiterations,
                 "velocity_y": d["velocity_y"], "centroid_y": d["centroid_y"]})  # fmt: skip

# %% [markdown]
# Plot one quantity (rank 0 only under MPI).

# %%
if MPI.COMM_WORLD.rank == 0:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "velocity.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot([r["t"] for r in rows], [r["velocity_y"] for r in rows], "o-")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("ball velocity $v_y$ [cm/s]")
    ax.set_title(f"falling ball, mu_F = {case.physics.mu_F:g}")
    fig.tight_layout()
    fig.savefig(args.out / "velocity.png", dpi=120)
    print(f"{len(rows)} steps, v_y(t = {rows[-1]['t']:.4g}) = {rows[-1]['velocity_y']:.4g} cm/s; wrote {args.out}")
