"""The convergence study of Example 1 (docs/validation/example1.md): levels, table,
JSON, CSV, figures."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Callable, Sequence

from mpi4py import MPI

from diffuse_fsi.config import Case, dump_toml, to_dict
from diffuse_fsi.mms import LevelResult, observed_rates, run_level

ERROR_KEYS = ("e_v", "e_B", "e_phi", "e_p")
#: with the square-root conformation (physics.conformation = "sqrt") also the error of b
SQRT_ERROR_KEYS = (*ERROR_KEYS, "e_b")


def _error_keys(case: Case) -> tuple[str, ...]:
    return SQRT_ERROR_KEYS if case.physics.conformation == "sqrt" else ERROR_KEYS


def study(
    case: Case,
    levels: Sequence[int],
    comm: MPI.Comm = MPI.COMM_WORLD,
    progress: Callable[[int, Any], None] | None = None,
) -> tuple[list[LevelResult], dict[str, list[float]]]:
    """Run ``levels`` of ``case``; return per-level results and observed rates."""
    results = [run_level(case, level, comm, progress=progress) for level in levels]
    rates = {key: observed_rates(results, key) for key in _error_keys(case)}
    return results, rates


def format_table(case: Case, results: list[LevelResult], rates: dict[str, list[float]]) -> str:
    keys = _error_keys(case)
    columns = (f"{key:>10} {'rate':>5}" for key in keys)
    head = " ".join([f"{'level':>5} {'dt':>9} {'h':>9}", *columns, f"{'subit':>6}"])
    lines = [f"case {case.case.name}: {case.case.description}", head]
    for i, r in enumerate(results):
        cols = [f"{r.level:>5d} {r.dt:>9.4g} {r.h:>9.4g}"]
        for key in keys:
            rate = f"{rates[key][i - 1]:5.2f}" if i > 0 else f"{'-':>5}"
            cols.append(f"{getattr(r, key):>10.3e} {rate}")
        cols.append(f"{r.subiterations_mean:>6.2f}")
        lines.append(" ".join(cols))
    stalls = sum(r.statuses.get("stalled", 0) for r in results)
    if stalls:
        lines.append(f"note: {stalls} step(s) ended in a stall at round-off (accepted; see convergence.json)")
    return "\n".join(lines)


def write_outputs(out: Path, case: Case, results: list[LevelResult], rates: dict[str, list[float]]) -> None:
    """convergence.json, norms.csv, timings, the resolved case, and the two figures (rank 0)."""
    from diffuse_fsi.io.figures import plot_convergence, plot_norms

    out.mkdir(parents=True, exist_ok=True)
    data = {
        "case": case.case.name,
        "levels": [r.summary() for r in results],
        "rates": rates,
        "details": [
            {"level": r.level, "steps": r.steps, "statuses": r.statuses, "mass_drift": r.mass_drift,
             "timings_s": r.timings}
            for r in results
        ],
        "resolved_case": to_dict(case),
    }  # fmt: skip
    (out / "convergence.json").write_text(json.dumps(data, indent=2))
    (out / "case.toml").write_text(dump_toml(case))  # level 0; level i divides h, dt, eps by 2^i
    keys = ["level", "t", "subiterations", "grad_v_Linf", "Dt_phi_Linf", "phi_W14_pow4"]
    with open(out / "norms.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in results:
            for row in r.norms:
                w.writerow({"level": r.level, **{k: row[k] for k in keys[1:]}})
    plot_convergence(out)
    plot_norms(out)


__all__ = ["study", "format_table", "write_outputs"]
