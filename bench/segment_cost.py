"""Cost of a run segment from a checkpoint, per step and per phase, under variants.

    .venv/bin/diffuse-fsi run falling-ball-case1 --preset medium --end-time 0.04 --out R
    .venv/bin/python bench/segment_cost.py R --end-time 0.045 --out S/base
    .venv/bin/python bench/segment_cost.py R --end-time 0.045 --out S/q4 \\
        --set discretisation.quadrature_degree=4
    .venv/bin/python bench/segment_cost.py R --end-time 0.045 --out S/np2 --ranks 2

Copies the run's case, logs and newest checkpoint set into OUT (which must not
exist), continues it there with ``diffuse-fsi run --restart OUT --end-time T`` and
the ``--set`` overrides (on ``--ranks`` ranks), and prints the segment's wall time,
sweeps per step, and per step the seconds of each linear phase of each sub-problem
(assemble, solve = factorise, residual, correct), remeshing, diagnostics and what no
phase timer covers. The source run is not touched. Run variants back to back on an
idle machine; nothing here is a test.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

SUBPROBLEMS = ("navier_stokes", "cahn_hilliard", "elastic_tensor", "projection")
LINEAR = ("assemble", "solve", "residual", "correct")


def copy_run(src: Path, out: Path) -> int:
    """OUT with the case, logs and newest checkpoint set of SRC; returns its step."""
    sets = sorted((src / "checkpoint").glob("step*"))
    if not sets:
        raise SystemExit(f"error: {src} has no checkpoint set")
    if out.exists():
        raise SystemExit(f"error: {out} exists")
    (out / "checkpoint").mkdir(parents=True)
    for name in ("case.toml", "timeseries.csv", "remesh.csv", "timings.json"):
        if (src / name).exists():
            shutil.copy2(src / name, out / name)
    shutil.copytree(sets[-1], out / "checkpoint" / sets[-1].name)
    return int(sets[-1].name.removeprefix("step"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a run directory with a checkpoint")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--end-time", type=float, required=True)
    ap.add_argument("--ranks", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    step0 = copy_run(args.run, args.out)
    bindir = Path(sys.executable).parent
    cmd = [str(bindir / "diffuse-fsi"), "run", "--restart", str(args.out), "--end-time", str(args.end_time), "--quiet"]
    cmd += [a for kv in args.set for a in ("--set", kv)]
    if args.ranks > 1:
        cmd = [str(bindir / "mpiexec"), "-n", str(args.ranks), *cmd]
    subprocess.run(cmd, check=True)
    seg = json.loads((args.out / "timings.json").read_text())["segments"][-1]
    with open(args.out / "timeseries.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["step"]) > step0]
    n = len(rows)
    ph = seg["phases"]
    sweeps = sum(int(r["subiterations"]) for r in rows) / n
    print(f"{args.out}: steps {step0 + 1}..{step0 + n} on {seg['ranks']} rank(s), {sweeps:.2f} sweeps/step, "
          f"{sum(int(r['cuts']) for r in rows)} cuts, segment {seg['wall_s']:.1f} s")  # fmt: skip
    print(f"  {'s per step':<16}" + "".join(f"{k:>10}" for k in LINEAR))
    timed = 0.0
    for g in SUBPROBLEMS:
        p = ph.get(g, {})
        timed += sum(v for k, v in p.items() if k != "compile")
        print(f"  {g:<16}" + "".join(f"{p.get(k, 0.0) / n:10.3f}" for k in LINEAR))
    rest = {"remesh": sum(ph.get("remesh", {}).values()), "output": sum(ph.get("output", {}).values()),
            "increments": ph.get("scheme", {}).get("increments", 0.0)}  # fmt: skip
    untimed = seg["wall_s"] - timed - sum(rest.values()) - sum(ph.get("setup", {}).values())
    print("  " + ", ".join(f"{k} {v / n:.3f}" for k, v in {**rest, "untimed": untimed}.items()))


if __name__ == "__main__":
    main()
