"""The logs of a run directory, each written as it happens so that a run killed at any
point keeps what it had written, and cut back to its checkpoint by a restart::

    timeseries.csv   one row per step (:func:`step_columns` + the diagnostics), :class:`CsvLog`
    remesh.csv       one row per remesh, :class:`CsvLog`
    cuts.log         one entry per step whose Δt was cut or that needed exact sweeps
                     (:func:`cuts_log_entry`), with its failed attempts indented under it
    timings.json     wall time per phase and per run segment (:class:`Timings`)
    restarts.log     one line per restart, and ``case.until_stepN.toml`` the case that ran
                     before a restart that changed it (:func:`record_restart`)
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

from mpi4py import MPI

from diffuse_fsi.config import Case, dump_toml, to_dict
from diffuse_fsi.timing import PhaseTimer


def step_columns(info: Any) -> dict[str, Any]:
    """The scheme's columns of a ``timeseries.csv`` row, from a ``StepInfo``: step, t,
    dt, subiterations (of the accepted attempt), status, cuts, and the cost of failed
    attempts (cut steps, the exact retry of frozen operators): sweeps_total,
    exact_retry, exact_held, wasted_s (their wall time)."""
    return {
        "step": info.step, "t": info.t, "dt": info.dt, "subiterations": info.subiterations,
        "status": info.status, "cuts": info.cuts, "sweeps_total": info.sweeps_total,
        "exact_retry": int(info.exact_retry), "exact_held": int(info.exact_held),
        "wasted_s": info.wasted_s,
    }  # fmt: skip


def cuts_log_entry(info: Any, grow_after: int) -> str | None:
    """The ``cuts.log`` entry of a step (``StepInfo``) whose Δt was cut or whose frozen
    operators failed (None for any other step): ``step N: ...`` and one indented line
    per failed attempt. ``grow_after`` is ``subiterations.grow_after`` (the wait for the
    next doubling of a cut Δt is named when it is > 0)."""
    if not (info.cuts or info.exact_retry):
        return None
    t_start = info.t - info.dt
    msg = f"step {info.step}: " + ("frozen operators failed, exact sweeps; " if info.exact_retry else "")
    msg += f"dt cut {info.cuts} time(s) to {info.dt:.4g}" if info.cuts else f"dt = {info.dt:.4g} kept"
    msg += f" at t = {t_start:.6g} ({info.sweeps_total} sweeps in all)"
    if info.cuts and grow_after > 0:
        wait = grow_after * 2**info.grow_backoff
        msg += f"; the next doubling after {wait} easy steps"
    msg += "".join(f"\n    failed: {f}" for f in info.failures)
    return msg


def append_entry(path: Path, entry: str) -> None:
    """Append ``entry`` and a newline to the text log ``path`` (``cuts.log``)."""
    with open(path, "a") as fh:
        fh.write(entry + "\n")


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for k, v in data.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: data}


def record_restart(out: Path, case: Case, step: int, t: float) -> None:
    """Keep the provenance of a restart: the case that ran up to ``step`` stays as
    ``case.until_step<step>.toml`` when the restart changes it (``--set``), every
    changed key is logged in ``restarts.log``, and ``case.toml`` becomes the new case."""
    import tomllib

    from diffuse_fsi.config import ConfigError, load_case
    from diffuse_fsi.parameters import ParameterError

    path = out / "case.toml"
    new_text = dump_toml(case)
    changes: list[str] = []
    if path.exists():
        old_text = path.read_text()
        if old_text != new_text:
            try:
                old = _flatten(to_dict(load_case(tomllib.loads(old_text))))
            except (ConfigError, ParameterError, tomllib.TOMLDecodeError) as exc:
                # written by a version with other keys: keep it, name why it is not compared
                changes = [f"earlier case.toml not comparable ({exc})"]
            else:
                new = _flatten(to_dict(case))
                changes = [
                    f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)
                ]
            (out / f"case.until_step{step:07d}.toml").write_text(old_text)
    with open(out / "restarts.log", "a") as fh:
        what = "; ".join(changes) if changes else "case unchanged"
        fh.write(f"restart at step {step}, t = {t:.10g}: {what}\n")
    path.write_text(new_text)


def truncate_csv(path: Path, step: int) -> None:
    """Keep the rows of steps ≤ ``step`` (the header too when none is left)."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        fields = list(reader.fieldnames or [])
    keep = [r for r in rows if int(r["step"]) <= step]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(keep)


def truncate_cuts_log(path: Path, step: int) -> None:
    """Drop the entries of steps N > ``step``: a line ``step N: ...`` and the indented
    lines under it (its failed attempts)."""
    if not path.exists():
        return
    keep, current = [], 0
    for line in path.read_text().splitlines(keepends=True):
        if line.startswith("step "):
            current = int(line[5:].split(":")[0])
        if current <= step:
            keep.append(line)
    path.write_text("".join(keep))


class CsvLog:
    """A CSV file that grows one row at a time, flushed at once, so that a run killed
    at any point keeps every row it had written. Appending to the file of an earlier
    run segment whose header lacks columns of the new rows (written by an older
    version) rewrites it once with the union of the columns, blank where unknown."""

    def __init__(self, path: Path, *, fresh: bool) -> None:
        self.path = path
        self.fresh = fresh or not path.exists() or path.stat().st_size == 0
        self._fh: Any = None
        self._writer: csv.DictWriter | None = None

    def append(self, row: dict[str, Any]) -> None:
        if self._writer is None:
            fields = list(row)
            if not self.fresh:
                with open(self.path, newline="") as fh:
                    reader = csv.DictReader(fh)
                    old_fields = list(reader.fieldnames or [])
                    old_rows = list(reader)
                fields = old_fields + [k for k in row if k not in old_fields]
                if fields != old_fields:
                    with open(self.path, "w", newline="") as fh:
                        w = csv.DictWriter(fh, fieldnames=fields, restval="")
                        w.writeheader()
                        w.writerows(old_rows)
            self._fh = open(self.path, "w" if self.fresh else "a", newline="")
            self._writer = csv.DictWriter(self._fh, fieldnames=fields, restval="")
            if self.fresh:
                self._writer.writeheader()
        self._writer.writerow(row)
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class Timings:
    """``timings.json``: the wall time of a run, per phase (rank 0's clock) and per
    segment (each start or restart), summed over the segments. Written with every
    checkpoint, so that it covers exactly the steps a restart keeps::

        {"wall_s": ..., "steps": ..., "phases": {group: {phase: s}},
         "segments": [{"from_step", "to_step", "ranks", "setup_s", "wall_s", "phases"}, ...]}

    The groups are the sub-problems (assemble / solve / other), ``scheme``,
    ``extrapolation``, ``mass_correction``, ``setup`` (build, restart_load),
    ``remesh`` (mesh, build, transfer) and ``output`` (diagnostics, fields,
    checkpoint). The form compilation, listed as ``compile`` per sub-problem, happens
    inside ``setup.build`` and ``remesh.build``; the mass correction of a transfer
    inside ``remesh.transfer``. A ``timings.json`` of an older version (the phases of
    its last segment only) is kept under ``"earlier_unsummed"``, not added in."""

    def __init__(self, path: Path, timer: PhaseTimer, comm: MPI.Comm, step0: int, t_wall: float, *, carry: bool) -> None:
        self.path = path
        self.timer = timer
        self.root = comm.rank == 0
        self.ranks = comm.size
        self.step0 = step0
        self.t_wall = t_wall
        self.segments: list[dict[str, Any]] = []
        self.earlier: dict[str, Any] | None = None
        if carry and self.root and path.exists():
            try:
                old = json.loads(path.read_text())
            except json.JSONDecodeError:
                old = {}
            if "segments" in old:
                # the segments up to the checkpoint this restart continues from
                self.segments = [s for s in old["segments"] if s["to_step"] <= step0]
                self.earlier = old.get("earlier_unsummed")
            elif old:
                self.earlier = old

    def write(self, step: int) -> None:
        if not self.root:
            return
        phases = self.timer.as_dict()
        segment = {"from_step": self.step0, "to_step": step, "ranks": self.ranks,
                   "setup_s": sum(phases.get("setup", {}).values()),
                   "wall_s": time.perf_counter() - self.t_wall, "phases": phases}  # fmt: skip
        segments = [*self.segments, segment]
        data: dict[str, Any] = {"wall_s": sum(s["wall_s"] for s in segments), "steps": step,
                                "phases": _sum_phases(s["phases"] for s in segments), "segments": segments}  # fmt: skip
        if self.earlier is not None:
            data["earlier_unsummed"] = self.earlier
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=1))
        tmp.replace(self.path)


def _sum_phases(items: Any) -> dict[str, dict[str, float]]:
    total: dict[str, dict[str, float]] = {}
    for phases in items:
        for group, d in phases.items():
            for phase, s in d.items():
                total.setdefault(group, {})[phase] = total.get(group, {}).get(phase, 0.0) + s
    return total
