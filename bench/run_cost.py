"""Wall time of whole runs, from their output directories alone (no computation).

    .venv/bin/python bench/run_cost.py RUN_DIR [RUN_DIR ...] [--json OUT]

For each run directory of ``diffuse-fsi run``: the simulated interval, steps, mean
sub-iterations and cells, step cuts, remeshes, and the wall time, total and per
step (mean and median), split into phases. The per-step numbers come from the
``wall_s`` column of ``timeseries.csv`` (the wall time between two rows: the step,
its diagnostics, and the outputs, checkpoint and remesh of the step before), the
phases and segments from ``timings.json`` (summed over restarts), the remesh cost
from ``remesh.csv``.

Directories written before these columns existed report what they have; a
timeseries.csv whose first rows have no ``wall_s`` (a run continued from an older
version) is reported over the rows that have it, and says so. Segments of a run
that shared the machine with other jobs are slower: compare runs made under the
same load. Nothing here is a test.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
from pathlib import Path
from typing import Any

# the groups that are the time stepping proper; "compile" is excluded everywhere
# because it happens inside setup.build and remesh.build (diffuse_fsi.io.logs.Timings)
# the phases of diffuse_fsi.linalg.LinearSolver: operator assembly, solve with a new
# operator (factorisation), defect-correction residual and its solve with stored factors
LINEAR_PHASES = ("assemble", "solve", "residual", "correct")
STEPPING = ("cahn_hilliard", "elastic_tensor", "navier_stokes", "projection", "scheme", "extrapolation", "mass_correction")


def run_cost(directory: Path) -> dict[str, Any]:
    """The cost summary of one run directory."""
    path = directory / "timeseries.csv"
    if not path.exists():
        raise SystemExit(f"error: {directory} is not a run directory (no timeseries.csv)")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise SystemExit(f"error: {path} has no rows")
    out: dict[str, Any] = {
        "run": str(directory),
        "t_start": float(rows[0]["t"]) - float(rows[0]["dt"]),
        "t_end": float(rows[-1]["t"]),
        "steps": len(rows),
        "subiterations_mean": statistics.fmean(int(r["subiterations"]) for r in rows),
        "cuts": sum(int(r["cuts"]) for r in rows),
    }
    if "cells" in rows[0]:
        out["cells_mean"] = statistics.fmean(float(r["cells"]) for r in rows)
    timed = [float(r["wall_s"]) for r in rows if r.get("wall_s")]
    if timed:
        out["timed_steps"] = len(timed)
        out["step_wall_s_sum"] = sum(timed)
        out["s_per_step_mean"] = statistics.fmean(timed)
        out["s_per_step_median"] = statistics.median(timed)
        sim = sum(float(r["dt"]) for r in rows if r.get("wall_s"))
        wasted = [float(r["wasted_s"]) for r in rows if r.get("wasted_s")]
        out["wasted_s"] = sum(wasted) if wasted else None  # failed attempts (None: not recorded)
        out["wall_s_per_simulated_s"] = sum(timed) / sim if sim else None
    remesh = directory / "remesh.csv"
    if remesh.exists():
        with open(remesh, newline="") as fh:
            rr = list(csv.DictReader(fh))
        if rr:
            cost = [float(r["mesh_s"]) + float(r["build_s"]) + float(r["transfer_s"]) for r in rr]
            out["remeshes"] = len(rr)
            out["remesh_s_mean"] = statistics.fmean(cost)
    tpath = directory / "timings.json"
    if tpath.exists():
        timings = json.loads(tpath.read_text())
        if "segments" in timings:
            out["wall_s"] = timings["wall_s"]
            out["segments"] = [
                {k: s[k] for k in ("from_step", "to_step", "ranks", "setup_s", "wall_s")} for s in timings["segments"]
            ]
            out["phases_s"] = _phase_totals(timings["phases"])
            out["subproblems_s"] = {
                g: {k: v for k, v in timings["phases"][g].items() if k != "compile"}
                for g in STEPPING[:4] if g in timings["phases"]
            }
        else:
            out["phases_s_last_segment_only"] = _phase_totals(timings)
    return out


def _phase_totals(phases: dict[str, dict[str, float]]) -> dict[str, float]:
    """Seconds per top-level phase: assembly, linear solves and other work of the time
    stepping, then setup, remesh and output."""
    tot = {"assemble": 0.0, "solve": 0.0, "residual": 0.0, "correct": 0.0, "stepping_other": 0.0}
    for group in STEPPING:
        for phase, s in phases.get(group, {}).items():
            if phase == "compile":
                continue
            tot[phase if phase in LINEAR_PHASES else "stepping_other"] += s
    for group in ("setup", "remesh", "output"):
        tot[group] = sum(phases.get(group, {}).values())
    return tot


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    results = [run_cost(d) for d in args.runs]
    for r in results:
        print(f"== {r['run']}")
        print(f"  t = {r['t_start']:.6g} .. {r['t_end']:.6g}: {r['steps']} steps, "
              f"{r['subiterations_mean']:.2f} sweeps/step, {r['cuts']} cuts"
              + (f", {r['cells_mean']:.0f} cells on average" if "cells_mean" in r else ""))  # fmt: skip
        if "timed_steps" in r:
            note = "" if r["timed_steps"] == r["steps"] else f" (the last {r['timed_steps']} steps; earlier rows untimed)"
            print(f"  per step: {r['s_per_step_mean']:.3g} s mean, {r['s_per_step_median']:.3g} s median; "
                  f"{r['step_wall_s_sum'] / 60:.1f} min in steps{note}; "
                  f"{r['wall_s_per_simulated_s'] / 3600:.3g} h per simulated second")  # fmt: skip
        if r.get("wasted_s") is not None:
            print(f"  failed attempts (controller waste): {r['wasted_s']:.1f} s")
        if "remeshes" in r:
            print(f"  {r['remeshes']} remeshes, {r['remesh_s_mean']:.2f} s each")
        if "wall_s" in r:
            print(f"  wall time {r['wall_s'] / 60:.1f} min over {len(r['segments'])} segment(s) "
                  f"(ranks {', '.join(str(s['ranks']) for s in r['segments'])})")  # fmt: skip
            total = sum(r["phases_s"].values())
            print("  " + ", ".join(f"{k} {100 * v / total:.0f} %" for k, v in r["phases_s"].items() if total))
            if r["subproblems_s"]:
                print(f"  {'seconds':<16}" + "".join(f"{k:>10}" for k in LINEAR_PHASES))
                for g, ph in r["subproblems_s"].items():
                    print(f"  {g:<16}" + "".join(f"{ph.get(k, 0.0):10.1f}" for k in LINEAR_PHASES))
        elif "phases_s_last_segment_only" in r:
            print("  timings.json of an older version: phases of its last segment only")
    if args.json is not None:
        args.json.write_text(json.dumps(results if len(results) > 1 else results[0], indent=1, default=_fmt))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
