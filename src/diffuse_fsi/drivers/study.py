"""ε-studies: one case run over a list of interface widths, with the mesh (and anything
else) scaled with ε, and the contact quantities tabulated (docs/validation/example2.md).

    diffuse-fsi study falling-ball-case1 --eps 0.02,0.01,0.005 \\
        --scale mesh.band_h=1.0 --scale mesh.band_width=6.0 --end-time 0.1 --out results/eps-study

For each ε the case is run (``drivers.run.run``) into ``OUT/eps_<ε>/`` with
``physics.eps = ε`` and each ``--scale KEY=c`` setting ``KEY = c·ε``; then
``OUT/study.csv`` / ``study.json`` tabulate, per ε (see :func:`contact_metrics`):
first contact time, lowest centroid height, rebound height, final position, ∫φ drift,
``OUT/eps_convergence.json`` how each of them converges as ε shrinks over the time all
members ran (change per halving, observed order, Richardson limit: :func:`common_window`,
:func:`eps_convergence`), and ``OUT/study.png``
plots centroid height and gap over time. Finished runs are
reused (their ``timeseries.csv`` is read), so an interrupted study continues.
``diffuse-fsi tabulate DIR... --out OUT`` (:func:`tabulate_runs`) builds the same
table and plot from run directories made by hand (say, continued with another Δt).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Sequence

from diffuse_fsi.io.rundir import RunDirectoryError, holds_run


def contact_metrics(rows: Sequence[dict[str, Any]], h_contact: float) -> dict[str, float | None]:
    """Contact quantities of a falling-body time series.

    - ``contact_time``: first t with gap (interpolated, else nodal) below ``h_contact``
      (one local mesh size), None if never;
    - ``lowest_centroid_y`` and its time;
    - ``rebound_height``: the rise of the centroid after its lowest point (max after
      − min), 0 if it never rises; ``rebound_apex_y``: that highest centroid after the
      lowest point, and its time (a position, which converges in ε like the lowest
      centroid, where their small difference, the rise, need not);
    - ``max_fall_speed`` (−min v_y) and its time; ``reversal_time``: the first t after
      it where v_y ≥ 0 (the bounce, or the stop), None if the body is still falling;
      ``min_gap`` and its time. With a φ = 1 wall (no wetting) a film of the profile
      stays between body and wall, so the gap can stay above one mesh size while the
      body has stopped: the reversal is the contact that the gap criterion misses;
    - ``final_centroid_y``, ``final_gap``, ``final_velocity_y``, ``t_end``;
    - ``max_mass_drift_rel``; with the sharp columns, ``max_sharp_area_drift_rel``: the
      largest |A/A₀ − 1| of the φ < 0 area A (the Cahn–Hilliard shrinkage of the body);
    - ``sweeps_per_step``: the mean sub-iterations of the accepted attempts.
    """
    if not rows:
        raise ValueError("empty time series")
    gap_key = "gap_bottom_interp" if "gap_bottom_interp" in rows[0] else "gap_bottom"
    t = [float(r["t"]) for r in rows]
    y = [float(r["centroid_y"]) for r in rows]
    gap = [float(r[gap_key]) for r in rows]
    contact = next((ti for ti, g in zip(t, gap) if g < h_contact), None)
    i_min = min(range(len(y)), key=y.__getitem__)
    i_apex = max(range(i_min, len(y)), key=y.__getitem__)
    rebound = y[i_apex] - y[i_min]
    vy = [float(r["velocity_y"]) for r in rows]
    i_fast = min(range(len(vy)), key=vy.__getitem__)
    reversal = next((ti for ti, v in zip(t[i_fast:], vy[i_fast:]) if v >= 0.0), None) if vy[i_fast] < 0 else None
    i_gap = min(range(len(gap)), key=gap.__getitem__)
    reopened = None
    if contact is not None:
        after = [g for ti, g in zip(t, gap) if ti >= contact]
        reopened = max(after) - h_contact
    return {
        "contact_time": contact,
        "lowest_centroid_y": y[i_min],
        "lowest_time": t[i_min],
        "rebound_height": rebound,
        "rebound_apex_y": y[i_apex],
        "rebound_apex_time": t[i_apex],
        "max_fall_speed": -vy[i_fast],
        "max_fall_speed_time": t[i_fast],
        "reversal_time": reversal,
        "min_gap": gap[i_gap],
        "min_gap_time": t[i_gap],
        "gap_reopening_after_contact": reopened,
        "final_centroid_y": y[-1],
        "final_gap": gap[-1],
        "final_velocity_y": float(rows[-1]["velocity_y"]),
        "t_end": t[-1],
        "max_mass_drift_rel": max(abs(float(r["mass_drift_rel"])) for r in rows),
        "max_sharp_area_drift_rel": _sharp_area_drift(rows),
        "sweeps_per_step": _mean_sweeps(rows),
    }


def _sharp_area_drift(rows: Sequence[dict[str, Any]]) -> float | None:
    if "sharp_area" not in rows[0] or not float(rows[0]["sharp_area"]) > 0:
        return None
    a0 = float(rows[0]["sharp_area"])
    return max(abs(float(r["sharp_area"]) / a0 - 1.0) for r in rows)


def _mean_sweeps(rows: Sequence[dict[str, Any]]) -> float | None:
    steps = [float(r["subiterations"]) for r in rows if "subiterations" in r and int(float(r.get("step", 0))) > 0]
    return sum(steps) / len(steps) if steps else None


def eps_overrides(eps: float, scale: Sequence[tuple[str, float]], overrides: Sequence[str] = ()) -> list[str]:
    """The ``--set`` list of one member of the study: ``physics.eps = ε`` and ``KEY = c·ε``."""
    return list(overrides) + [f"physics.eps={eps!r}"] + [f"{k}={c * eps!r}" for k, c in scale]


def _read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def run_study(
    case_name: str,
    eps_values: Sequence[float],
    out: Path,
    *,
    scale: Sequence[tuple[str, float]] = (),
    overrides: Sequence[str] = (),
    preset: str | None = None,
    end_time: float | None = None,
    quiet: bool = True,
    resume: bool = False,
    overwrite: bool = False,
    comm: Any = None,
) -> list[dict[str, Any]]:
    """Run the study (see the module docstring); returns one row per ε.

    A directory that already holds a study is refused (:class:`RunDirectoryError`)
    unless ``resume`` (finished members are reused, interrupted ones restarted from
    their checkpoints) or ``overwrite`` (every member is run afresh)."""
    from mpi4py import MPI

    from diffuse_fsi.cases import load_builtin_or_file
    from diffuse_fsi.drivers.run import run
    from diffuse_fsi.scheme import SubIterationError

    comm = comm if comm is not None else MPI.COMM_WORLD
    out = Path(out)
    if not (resume or overwrite) and holds_study(out):
        raise RunDirectoryError(
            f"{out} already holds a study: continue it with --continue, or replace it with --overwrite"
        )
    table = []
    for eps in eps_values:
        case = load_builtin_or_file(case_name, eps_overrides(eps, scale, overrides), preset)
        rdir = out / f"eps_{eps:g}"
        t_target = case.time.end if end_time is None else end_time
        status = "finished"
        series = rdir / "timeseries.csv"
        previous = _read(series) if (resume and series.exists()) else []
        if not (previous and float(previous[-1]["t"]) >= t_target - 1e-9 * case.time.dt):
            restart = resume and (rdir / "checkpoint").exists() and series.exists()
            try:
                run(case, rdir, restart=restart, overwrite=not restart, end_time=end_time, quiet=quiet, comm=comm)
            except SubIterationError as exc:
                status = f"failed at t = {exc.t:.6g}"
        table.append(_entry(case, rdir, status))
    if comm.rank == 0:
        write_outputs(out, table)
    return table


def holds_study(out: Path) -> bool:
    """``out`` holds a study's table or one of its member runs."""
    out = Path(out)
    return (out / "study.json").exists() or any(holds_run(d) for d in out.glob("eps_*"))


def _entry(case: Any, rdir: Path, status: str, rows: list[dict[str, str]] | None = None) -> dict[str, Any]:
    """One row of the table: ε, the contact mesh size, status, and :func:`contact_metrics`
    (of ``rows``, else of the run's ``timeseries.csv``)."""
    if rows is None:
        series = rdir / "timeseries.csv"
        rows = _read(series) if series.exists() else []
    # contact: the gap below one local mesh size, the band's h (else the base mesh's)
    h = case.mesh.band_h if case.mesh.band_h > 0 else min(
        (u - lo) / n for lo, u, n in zip(case.domain.lower, case.domain.upper, case.domain.cells)
    )  # fmt: skip
    entry: dict[str, Any] = {"eps": case.physics.eps, "h_contact": h, "status": status, "dir": str(rdir)}
    if rows:
        entry.update(contact_metrics(rows, h))
    return entry


def tabulate_runs(dirs: Sequence[Path], out: Path) -> list[dict[str, Any]]:
    """The study's table and plot from existing run directories (each with its resolved
    ``case.toml`` and ``timeseries.csv``), e.g. runs continued by hand with other
    settings; rows by decreasing ε. A run short of its case's end time is reported as
    ``stopped at t = …``."""
    from diffuse_fsi.config import load_case

    table = []
    for rdir in map(Path, dirs):
        if not (rdir / "case.toml").exists() or not (rdir / "timeseries.csv").exists():
            raise FileNotFoundError(f"{rdir}: not a run directory (needs case.toml and timeseries.csv)")
        case = load_case(rdir / "case.toml")
        rows = _read(rdir / "timeseries.csv")
        t_end = float(rows[-1]["t"]) if rows else 0.0
        done = t_end >= case.time.end - 1e-9 * case.time.dt
        table.append(_entry(case, rdir, "finished" if done else f"stopped at t = {t_end:.6g}", rows))
    table.sort(key=lambda row: -row["eps"])
    write_outputs(Path(out), table)
    return table


def write_outputs(out: Path, table: list[dict[str, Any]]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.json").write_text(json.dumps(table, indent=2))
    window = common_window(table)
    conv = {"t_window": min((row["t_end"] for row in window), default=None), "observables": eps_convergence(window)}
    (out / "eps_convergence.json").write_text(json.dumps(conv, indent=2))
    keys = sorted({k for row in table for k in row}, key=lambda k: (k != "eps", k))
    with open(out / "study.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(table)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for row in table:
        series = Path(row["dir"]) / "timeseries.csv"
        if not series.exists():
            continue
        rows = _read(series)
        t = [float(r["t"]) for r in rows]
        gap_key = "gap_bottom_interp" if "gap_bottom_interp" in rows[0] else "gap_bottom"
        axes[0].plot(t, [float(r["centroid_y"]) for r in rows], label=f"ε = {row['eps']:g}")
        axes[1].plot(t, [float(r[gap_key]) for r in rows], label=f"ε = {row['eps']:g}")
    axes[0].set_title("structure centroid y")
    axes[1].set_title("gap to the bottom wall")
    for ax in axes:
        ax.set_xlabel("t")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "study.png", dpi=130)
    plt.close(fig)


#: the observables whose convergence in ε the study reports
CONVERGENCE_KEYS = ("max_fall_speed", "reversal_time", "lowest_centroid_y", "min_gap", "rebound_height",
                    "rebound_apex_y", "final_centroid_y")  # fmt: skip


def eps_convergence(table: Sequence[dict[str, Any]], keys: Sequence[str] = CONVERGENCE_KEYS) -> list[dict[str, Any]]:
    """How each observable converges as ε shrinks, from the members of a study.

    With the members ordered by decreasing ε, per observable Q: the relative change
    from each member to the next (``changes``, (Q(ε_{i+1}) − Q(ε_i))/|Q(ε_i)|), and the
    relative difference of each member from the finest (``to_finest``). With three
    members or more, from the last three: the observed order p of Q(ε) = Q₀ + C εᵖ,
    p = log(d₁/d₂)/log(r) for the two last differences d₁, d₂ of one sign at the common
    ratio r of the widths, and the Richardson estimate Q₀ = Q_finest + d₂/(rᵖ − 1)
    (``order`` and ``limit`` None where the differences change sign or shrink by
    nothing). A member without the observable (a run stopped before it) is left out."""
    rows = sorted(table, key=lambda row: -row["eps"])
    out = []
    for key in keys:
        pts = [(row["eps"], row[key]) for row in rows if row.get(key) is not None]
        entry: dict[str, Any] = {"observable": key, "eps": [e for e, _ in pts], "values": [q for _, q in pts]}
        entry["changes"] = [(b - a) / abs(a) if a else None for (_, a), (_, b) in zip(pts, pts[1:])]
        finest = pts[-1][1] if pts else None
        entry["to_finest"] = [(q - finest) / abs(finest) if finest else None for _, q in pts]
        entry["order"], entry["limit"] = _richardson(pts[-3:]) if len(pts) >= 3 else (None, None)
        out.append(entry)
    return out


def common_window(table: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The members' metrics over the time they all ran, [0, the earliest ``t_end``]: a
    member stopped early (say at t = 0.042) is compared with the others up to there,
    not with their final state. Members without a time series are left out."""
    rows = {row["dir"]: _read(Path(row["dir"]) / "timeseries.csv") for row in table if "t_end" in row}
    if not rows:
        return []
    t_common = min(row["t_end"] for row in table if row["dir"] in rows)
    out = []
    for row in table:
        if row["dir"] not in rows:
            continue
        if row["t_end"] <= t_common:
            out.append(dict(row))
            continue
        kept = [r for r in rows[row["dir"]] if float(r["t"]) <= t_common * (1.0 + 1e-9)]
        out.append({**row, **contact_metrics(kept, row["h_contact"])})
    return out


def _richardson(pts: Sequence[tuple[float, float]]) -> tuple[float | None, float | None]:
    (e0, q0), (e1, q1), (e2, q2) = pts
    r = e0 / e1
    d1, d2 = q1 - q0, q2 - q1
    if abs(r - e1 / e2) > 1e-6 * r or r <= 1.0 or d1 * d2 <= 0 or abs(d2) >= abs(d1):
        return None, None
    p = math.log(d1 / d2) / math.log(r)
    return p, q2 + d2 / (r**p - 1.0)


def format_convergence(conv: Sequence[dict[str, Any]]) -> str:
    """The per-observable convergence of :func:`eps_convergence` as text: the values by
    decreasing ε, the change per step in ε, the observed order and the limit."""

    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100.0 * v:+.1f} %"

    lines = []
    for c in conv:
        if not c["values"]:
            continue
        values = " / ".join(f"{q:.4g}" for q in c["values"])
        changes = ", ".join(pct(d) for d in c["changes"]) or "-"
        tail = "" if c["order"] is None else f"; order {c['order']:.2f}, limit {c['limit']:.4g}"
        lines.append(f"{c['observable']:>18}: {values} (change per step in eps: {changes}{tail})")
    return "\n".join(lines)


def print_convergence(out: Path) -> None:
    """Print ``OUT/eps_convergence.json`` (as :func:`write_outputs` wrote it)."""
    conv = json.loads((Path(out) / "eps_convergence.json").read_text())
    if conv["t_window"] is not None:
        print(f"convergence in eps over t <= {conv['t_window']:.4g}:")
        print(format_convergence(conv["observables"]))


def format_table(table: list[dict[str, Any]]) -> str:
    def f(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}" if math.isfinite(v) else str(v)
        return str(v)

    cols = ["eps", "contact_time", "reversal_time", "min_gap", "max_fall_speed", "lowest_centroid_y",
            "rebound_height", "final_centroid_y", "t_end",
            "max_mass_drift_rel", "max_sharp_area_drift_rel", "sweeps_per_step", "status"]  # fmt: skip
    lines = ["  ".join(f"{c:>18}" for c in cols)]
    for row in table:
        lines.append("  ".join(f"{f(row.get(c)):>18}" for c in cols))
    return "\n".join(lines)
