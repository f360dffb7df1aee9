"""Lid-driven cavity at Re = 100 against Ghia, Ghia & Shin (1982), Tables I and II.

Runs the shipped ``lid-driven-cavity`` case (in memory, no output files) on each
requested mesh, prints the centreline tables (point, Ghia, computed, deviation),
the maximum absolute deviations and the final rate of change of v, and draws
``docs/figures/cavity_ghia.png`` (computed profiles against the Ghia markers).

    .venv/bin/python bench/cavity_ghia.py                    # 32 x 32 (the case as shipped)
    .venv/bin/python bench/cavity_ghia.py --cells 16,32,64   # several meshes (the committed figure;
                                                             # ~25 s + 95 s + 520 s serial)
    .venv/bin/python bench/cavity_ghia.py --set time.dt=0.1  # any case override
    .venv/bin/mpiexec -n 2 .venv/bin/python bench/cavity_ghia.py
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mpi4py import MPI

from diffuse_fsi.cases import builtin_case_files
from diffuse_fsi.config import load_case
from diffuse_fsi.reference import GHIA_RE100_U, GHIA_RE100_V
from diffuse_fsi.validation import CavityResult, run_cavity

ROOT = Path(__file__).resolve().parents[1]


def table(result: CavityResult) -> str:
    lines = [f"{'y':>7} {'Ghia u':>9} {'u(0.5,y)':>9} {'dev':>9}   {'x':>7} {'Ghia v':>9} {'v(x,0.5)':>9} {'dev':>9}"]
    for i in range(len(result.y)):
        lines.append(
            f"{result.y[i]:7.4f} {GHIA_RE100_U[i, 1]:9.5f} {result.u[i]:9.5f} {result.u_error[i]:+9.5f}   "
            f"{result.x[i]:7.4f} {GHIA_RE100_V[i, 1]:9.5f} {result.v[i]:9.5f} {result.v_error[i]:+9.5f}"
        )
    return "\n".join(lines)


def figure(results: dict[int, CavityResult], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_u, ax_v) = plt.subplots(1, 2, figsize=(10, 4.2))
    for n, r in results.items():
        label = f"{n}×{n} (max |Δu| {r.max_u_error:.3f}, |Δv| {r.max_v_error:.3f})"
        ax_u.plot(r.dense["u"], r.dense["s"], "-", label=label)
        ax_v.plot(r.dense["s"], r.dense["v"], "-", label=f"{n}×{n}")
    ax_u.plot(GHIA_RE100_U[:, 1], GHIA_RE100_U[:, 0], "ks", mfc="none", label="Ghia et al. (1982)")
    ax_v.plot(GHIA_RE100_V[:, 0], GHIA_RE100_V[:, 1], "ks", mfc="none", label="Ghia et al. (1982)")
    ax_u.set_xlabel("u(0.5, y)")
    ax_u.set_ylabel("y")
    ax_u.set_title("u on the vertical centreline")
    ax_v.set_xlabel("x")
    ax_v.set_ylabel("v(x, 0.5)")
    ax_v.set_title("v on the horizontal centreline")
    for ax in (ax_u, ax_v):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Lid-driven cavity, Re = 100, P2/P1, crossed mesh")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="32", help="comma-separated cells per side (default 32)")
    ap.add_argument("--preset", default=None, help="a preset of the case file")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="case override, repeatable")
    ap.add_argument("--figure", default=str(ROOT / "docs" / "figures" / "cavity_ghia.png"))
    ap.add_argument("--no-figure", action="store_true")
    ap.add_argument("--progress", type=float, default=0.0, help="print the state every this much time (0: off)")
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    root = comm.rank == 0
    results: dict[int, CavityResult] = {}
    for n in (int(s) for s in args.cells.split(",")):
        case = load_case(builtin_case_files()["lid-driven-cavity"], args.set + [f"domain.cells=[{n}, {n}]"], args.preset)
        every = max(1, round(args.progress / case.time.dt)) if args.progress > 0 else 0

        def progress(info, rate, every=every):
            if root and every and info.step % every == 0:
                print(f"  t = {info.t:7.3f}  sub-iterations {info.subiterations:2d}  rate {rate:.2e}", flush=True)

        r = run_cavity(case, comm, dense=201, progress=progress)
        results[n] = r
        if root:
            print(
                f"\n== {n}x{n} {case.domain.diagonal}, dt = {case.time.dt:g}, t = {r.t:g} ({r.steps} steps, "
                f"mean sub-iterations {r.subiterations.mean():.1f}), {r.wall_s:.1f} s on {comm.size} rank(s)"
            )
            print(table(r))
            print(f"max |u - u_Ghia| = {r.max_u_error:.5f}   max |v - v_Ghia| = {r.max_v_error:.5f}")
            print(f"rate of change at the end: |v^n+1 - v^n| / (|v^n+1| dt) = {r.final_rate:.2e} per unit time")
            print(f"max |phi - 1| = {r.phi_deviation:.2e}")
    if root and len(results) > 1:
        print("\ncells  max|du|    max|dv|    final rate")
        for n, r in results.items():
            print(f"{n:5d}  {r.max_u_error:.5f}    {r.max_v_error:.5f}    {r.final_rate:.2e}")
    if root and not args.no_figure:
        figure(results, Path(args.figure))
        print(f"figure: {args.figure}")


if __name__ == "__main__":
    main()
