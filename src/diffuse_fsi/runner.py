"""``diffuse-fsi run``: a case from its file to fields, time series, figures and
checkpoints. The time loop is the scheme's generator; everything here consumes it.

Output directory layout::

    case.toml            the resolved case (defaults < file < --set), reloadable
    timeseries.csv       one row per step: step, t, dt, subiterations (of the accepted attempt),
                         status, cuts, sweeps_total (of every attempt), exact_retry (frozen
                         operators failed), exact_held (exact sweeps from the start, frozen
                         ones having failed in the steps before), the diagnostics
                         (diffuse_fsi.diagnostics: mass, centroid, gap, energies, ...),
                         cells, max_speed, max_trB, and wall_s (the wall time since the
                         previous row)
    remesh.csv           one row per remesh (cells, cost), appended as it happens
    cuts.log             one line per step whose Δt was cut or that needed exact sweeps
    timings.json         wall time per phase (setup, assembly, solves, remesh, output) and per
                         run segment, summed over restarts; rewritten at every checkpoint
    fields/*.bp          VTX (ParaView) time series of v, p, (φ, m), B on the output cadence
    snapshots/*.npz      φ and v at the snapshot times, per rank (figures are built from these)
    checkpoint/          sets of every time level the scheme needs (n and n−1), the step, time
                         and controller state, with checksums; the newest two are kept
                         (diffuse_fsi.io.checkpoint)
    figures/             PNGs (diffuse-fsi plot DIR rebuilds them from the files alone)
    restarts.log         one line per restart (what changed); case.until_stepN.toml the case
                         that ran before a restart that changed it
    FAILED               why the run stopped, when it failed
    .lock                held while a run writes here (diffuse_fsi.io.rundir)
    STOP                 create this file to end the run cleanly after the current step
"""

from __future__ import annotations

import csv
import gc
import json
import signal
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from mpi4py import MPI

from diffuse_fsi.config import Case, dump_toml, to_dict
from diffuse_fsi.io.checkpoint import CheckpointSet, CheckpointStore
from diffuse_fsi.io.rundir import RunDirectoryError, RunLock, clear_run, refuse_existing
from diffuse_fsi.scheme import ControllerState, SubIterationError, time_steps
from diffuse_fsi.timing import PhaseTimer

FIELD_GROUPS = {
    # name: (function(s) in the problem, unit note)
    "velocity": "v [length/time]",
    "pressure": "p [force/area]",
    "phase": "phi [-], m [energy/volume]",
    "cauchy_green": "B [-]",
}


@dataclass
class RunSummary:
    """What :func:`run` returns: the steps of this segment, the final time, its wall
    time, whether it stopped early (STOP file, SIGINT, ``end_time``), the mean
    sub-iteration count and the relative drift of ∫φ."""

    steps: int
    t: float
    wall_s: float
    stopped: bool
    subiterations_mean: float
    mass_drift_rel: float


class _Stopper:
    """SIGINT or a STOP file ends the run after the current step."""

    def __init__(self, out: Path, comm: MPI.Comm) -> None:
        self.out = out
        self.comm = comm
        self.flag = False
        self._old = None
        if comm.rank == 0:
            try:
                self._old = signal.signal(signal.SIGINT, self._handler)
            except ValueError:  # not in the main thread
                self._old = None

    def _handler(self, signum: int, frame: Any) -> None:
        self.flag = True

    def __call__(self) -> bool:
        local = self.flag or (self.out / "STOP").exists()
        return bool(self.comm.allreduce(local, op=MPI.LOR))

    def restore(self) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


class FieldWriter:
    """VTX (ADIOS2) time series of v, p, (φ, m), B on collapsed spaces."""

    def __init__(self, problem: Any, directory: Path, suffix: str = "") -> None:
        import basix.ufl
        import dolfinx.fem as fem
        from dolfinx.io import VTXWriter

        self.problem = problem
        directory.mkdir(parents=True, exist_ok=True)
        p = problem
        d = p.dim
        self.v = fem.Function(p.V_v, name="v")
        self.p = fem.Function(p.V_p, name="p")
        self.phi = fem.Function(p.V_phi, name="phi")
        self.m = fem.Function(p.V_m, name="m")
        V_Bfull = fem.functionspace(p.mesh, basix.ufl.element("Lagrange", p.mesh.basix_cell(), p.disc.degree_B, shape=(d, d)))
        self.B = fem.Function(V_Bfull, name="B")
        self._B_expr = fem.Expression(p.B["n"], V_Bfull.element.interpolation_points)
        comm = p.comm
        self.writers = [
            VTXWriter(comm, directory / f"velocity{suffix}.bp", [self.v], engine="BP4"),
            VTXWriter(comm, directory / f"pressure{suffix}.bp", [self.p], engine="BP4"),
            VTXWriter(comm, directory / f"phase{suffix}.bp", [self.phi, self.m], engine="BP4"),
            VTXWriter(comm, directory / f"cauchy_green{suffix}.bp", [self.B], engine="BP4"),
        ]

    def write(self, t: float) -> None:
        p = self.problem
        self.v.x.array[:] = p.ns["n"].x.array[p.map_v]
        self.p.x.array[:] = p.ns["n"].x.array[p.map_p]
        self.phi.x.array[:] = p.ch["n"].x.array[p.map_phi]
        self.m.x.array[:] = p.ch["n"].x.array[p.map_m]
        self.B.interpolate(self._B_expr)
        for w in self.writers:
            w.write(t)

    def close(self) -> None:
        for w in self.writers:
            w.close()


def write_snapshot(problem: Any, directory: Path, t: float, step: int) -> None:
    """φ and v at the mesh vertices of the owned cells of this rank (2D figures)."""
    directory.mkdir(parents=True, exist_ok=True)
    import dolfinx.fem as fem
    import ufl

    msh = problem.mesh
    tdim = msh.topology.dim
    n_owned = msh.topology.index_map(tdim).size_local
    cells = msh.geometry.dofmaps[0][:n_owned, : tdim + 1]
    x = msh.geometry.x
    V1 = fem.functionspace(msh, ("Lagrange", 1))
    V1v = fem.functionspace(msh, ("Lagrange", 1, (problem.dim,)))
    phi1 = fem.Function(V1)
    v1 = fem.Function(V1v)
    phi1.interpolate(fem.Expression(ufl.split(problem.ch["n"])[0], V1.element.interpolation_points))
    v1.interpolate(fem.Expression(ufl.split(problem.ns["n"])[0], V1v.element.interpolation_points))
    # geometry nodes -> P1 dofs: evaluate through the cell-wise dof maps
    cell_dofs = V1.dofmap.list[:n_owned]
    phi_c = phi1.x.array[cell_dofs]
    v_c = v1.x.array.reshape(-1, problem.dim)[cell_dofs]
    pts = x[cells][:, :, :2]
    np.savez_compressed(
        directory / f"snap_{step:07d}_rank{msh.comm.rank:04d}.npz",
        t=t, step=step, points=pts, phi=phi_c, v=v_c,
    )  # fmt: skip


class NonFiniteStateError(RuntimeError):
    """An accepted step produced NaN or Inf; the message names step, time, field and
    the last good checkpoint."""


def run(
    case: Case,
    out: Path,
    *,
    restart: bool = False,
    overwrite: bool = False,
    end_time: float | None = None,
    quiet: bool = False,
    comm: MPI.Comm = MPI.COMM_WORLD,
) -> RunSummary:
    """Run ``case`` into ``out`` (continuing from its checkpoint with ``restart``).

    A directory that already holds a run is refused (:class:`RunDirectoryError`)
    unless ``restart`` (continue it) or ``overwrite`` (delete its outputs first);
    while the run writes there it holds the directory's lock."""
    out = Path(out)
    with RunLock(out, comm):
        error = None
        if comm.rank == 0 and not restart:
            if overwrite:
                clear_run(out)
            else:
                try:
                    refuse_existing(out)
                except RunDirectoryError as exc:
                    error = str(exc)
        error = comm.bcast(error, root=0)
        if error is not None:
            raise RunDirectoryError(error)
        return _run(case, out, restart=restart, end_time=end_time, quiet=quiet, comm=comm)


def _run(case: Case, out: Path, *, restart: bool, end_time: float | None, quiet: bool, comm: MPI.Comm) -> RunSummary:
    from diffuse_fsi.cases import build_problem
    from diffuse_fsi.diagnostics import Diagnostics

    root = comm.rank == 0
    if root:
        if not restart:
            (out / "case.toml").write_text(dump_toml(case))
        stop_file = out / "STOP"
        if stop_file.exists():
            stop_file.unlink()
    comm.Barrier()
    timer = PhaseTimer()
    t_wall = time.perf_counter()
    store = CheckpointStore(out / "checkpoint", comm)
    # the set a restart continues from: the newest one that is complete and intact
    chosen = CheckpointSet(store.select(), comm) if restart else None
    remesh_every = case.mesh.remesh_every
    with timer("setup", "build"):
        points = chosen.load_points() if (chosen is not None and remesh_every) else None
        if points is not None:
            from diffuse_fsi import remesh

            problem = build_problem(case, comm, msh=remesh.adapted_mesh(case, points, comm), timer=timer)
        else:
            problem = build_problem(case, comm, timer=timer)
        problem.mesh_points = points
        diagnostics = Diagnostics(problem)
    step0, t0 = 0, 0.0
    controller = ControllerState()  # step controller state, kept across restarts and remeshes
    csv_path = out / "timeseries.csv"
    if restart:
        with timer("setup", "restart_load"):
            meta = chosen.load(problem)
        step0, t0, controller = int(meta["step"]), float(meta["t"]), controller_from(meta)
        if root:
            _record_restart(out, case, step0, t0)
            # the logs continue from the checkpoint: what a stopped or killed run wrote
            # after it is redone
            for path in (csv_path, out / "remesh.csv"):
                if path.exists():
                    _truncate_csv(path, step0)
            _truncate_cuts_log(out / "cuts.log", step0)
    t_end = case.time.end if end_time is None else end_time
    timings = _Timings(out / "timings.json", timer, comm, step0, t_wall, carry=restart)

    saved: list[tuple[int, Path]] = []  # the last checkpoint written: (step, set)

    def save_checkpoint() -> None:
        with timer("output", "checkpoint"):
            saved[:] = [(step, store.save(problem, step, t, asdict(controller)))]
        # a restart from here factorises its operators afresh; so does the run that
        # goes on, so that both continue identically (frozen operators reused over
        # several steps, subiterations.refresh_every)
        problem.refresh_operators()
        timings.write(step)

    def field_writer(step: int) -> FieldWriter | None:
        if not case.output.fields:
            return None
        suffix = "" if step == 0 else (f"_mesh{step:07d}" if remesh_every else f"_from{step0:07d}")
        return FieldWriter(problem, out / "fields", suffix=suffix)

    writer = field_writer(step0)
    snapshots = sorted(case.output.snapshots)
    snap_done = {s for s in snapshots if s < t0 - 1e-12}
    stopper = _Stopper(out, comm)
    series = _CsvLog(csv_path, fresh=step0 == 0) if root else None
    remesh_log = _CsvLog(out / "remesh.csv", fresh=step0 == 0) if root else None
    bar = None
    iters: list[int] = []
    mass0 = problem.mass_target
    if step0 == 0:
        with timer("output", "fields"):
            if writer is not None:
                writer.write(0.0)
            if 0.0 in snapshots:
                write_snapshot(problem, out / "snapshots", 0.0, 0)
                snap_done.add(0.0)
    if root and not quiet:
        from tqdm import tqdm

        bar = tqdm(total=max(int(round((t_end - t0) / case.time.dt)), 0), unit="step", desc=case.case.name)
    step, t = step0, t0
    stopped = False
    t_row = time.perf_counter()  # wall_s of a row: the time since the previous row
    # the Courant cap (time.cfl); reads the current problem, which a remesh replaces
    cfl_limit = (lambda: problem.convective_dt(case.time.cfl, case.time.cfl_where)) if case.time.cfl > 0 else None
    if step0 == 0:
        save_checkpoint()  # from here on, a run killed at any moment can be continued
    try:
        while True:
            remesh_now = False
            driver = problem
            if case.numerics.scheme == "monolithic":
                from diffuse_fsi.monolithic import MonolithicProblem

                driver = MonolithicProblem(problem)
            for info in time_steps(driver, dt=case.time.dt, t_end=t_end, t0=t, step0=step,
                                   control=case.subiterations, should_stop=stopper,
                                   controller=controller, dt_limit=cfl_limit):  # fmt: skip
                step, t, controller = info.step, info.t, info.controller
                bad = _non_finite_fields(problem)
                if bad:
                    k, where = saved[0]
                    raise NonFiniteStateError(
                        f"step {step} (t = {t:.6g}) produced non-finite values of {', '.join(bad)}; "
                        f"the last good checkpoint is {where} (step {k})"
                    )
                iters.append(info.subiterations)
                row = {"step": info.step, "t": info.t, "dt": info.dt, "subiterations": info.subiterations,
                       "status": info.status, "cuts": info.cuts}  # fmt: skip
                # the cost of failed attempts (cut steps, the exact retry of frozen operators)
                row["sweeps_total"] = info.sweeps_total
                row["exact_retry"] = int(info.exact_retry)
                row["exact_held"] = int(info.exact_held)
                with timer("output", "diagnostics"):
                    row.update(diagnostics(info.dt))
                    row["mass_drift_rel"] = (row["mass"] - mass0) / abs(mass0) if mass0 else row["mass"] - mass0
                    row["cells"] = problem.mesh.topology.index_map(problem.mesh.topology.dim).size_global
                    row["max_speed"] = _max_speed(problem)
                    row["max_trB"] = _max_trace_B(problem)
                now = time.perf_counter()
                row["wall_s"], t_row = now - t_row, now
                if (info.cuts or info.exact_retry) and root:
                    # every cut and retry is logged (and is in the dt/cuts/exact_retry columns of timeseries.csv)
                    t_start = info.t - info.dt
                    msg = f"step {info.step}: " + ("frozen operators failed, exact sweeps; " if info.exact_retry else "")
                    msg += f"dt cut {info.cuts} time(s) to {info.dt:.4g}" if info.cuts else f"dt = {info.dt:.4g} kept"
                    msg += f" at t = {t_start:.6g} ({info.sweeps_total} sweeps in all)"
                    if info.cuts and case.subiterations.grow_after > 0:
                        wait = case.subiterations.grow_after * 2**info.grow_backoff
                        msg += f"; the next doubling after {wait} easy steps"
                    msg += "".join(f"\n    failed: {f}" for f in info.failures)
                    with open(out / "cuts.log", "a") as fh:
                        fh.write(msg + "\n")
                    if bar is not None:
                        bar.write(msg)
                if series is not None:
                    series.append(row)
                with timer("output", "fields"):
                    if writer is not None and case.output.fields_every and step % case.output.fields_every == 0:
                        writer.write(t)
                    for s in snapshots:
                        if s not in snap_done and t >= s - 0.5 * info.dt:
                            write_snapshot(problem, out / "snapshots", t, step)
                            snap_done.add(s)
                remesh_now = bool(remesh_every) and step % remesh_every == 0 and t < t_end - 1e-9 * case.time.dt
                if remesh_now:
                    # the checkpoint of this step is written on the new mesh, after the transfer
                    break
                if case.output.checkpoint_every and step % case.output.checkpoint_every == 0:
                    save_checkpoint()
                if bar is not None:
                    bar.set_postfix(t=f"{t:.4g}", subit=info.subiterations, gap=f"{row.get('gap_bottom', float('nan')):.3g}")
                    bar.update(1)
            if not remesh_now or stopper():
                if remesh_now and bar is not None:
                    bar.update(1)
                if remesh_now:
                    save_checkpoint()
                    stopped = True
                break
            problem, entry = _remesh(case, problem, comm, timer)
            entry.update(step=step, t=t)
            if remesh_log is not None:
                remesh_log.append(entry)
            with timer("remesh", "build"):
                diagnostics = Diagnostics(problem)
            with timer("output", "fields"):
                if writer is not None:
                    writer.close()
                    writer = field_writer(step)
            if case.output.checkpoint_every and step % case.output.checkpoint_every == 0:
                save_checkpoint()
            if bar is not None:
                bar.set_postfix(t=f"{t:.4g}", cells=entry["cells"])
                bar.update(1)
        stopped = stopped or stopper.flag or t < t_end - 1e-9 * case.time.dt
    except SubIterationError as exc:
        save_checkpoint()  # the last accepted state
        if root:
            (out / "FAILED").write_text(str(exc) + "\n")
        raise
    except NonFiniteStateError as exc:  # the state is not saved: the last checkpoint stays the newest
        if root:
            (out / "FAILED").write_text(str(exc) + "\n")
        raise
    finally:
        stopper.restore()
        if bar is not None:
            bar.close()
        for log in (series, remesh_log):
            if log is not None:
                log.close()
        if writer is not None:
            writer.close()
    save_checkpoint()
    if case.output.figures and root and problem.dim == 2:
        from diffuse_fsi.io.figures import plot_run

        plot_run(out)
    mass = problem.mass()
    return RunSummary(
        steps=step - step0,
        t=t,
        wall_s=time.perf_counter() - t_wall,
        stopped=stopped,
        subiterations_mean=float(np.mean(iters)) if iters else 0.0,
        mass_drift_rel=(mass - mass0) / abs(mass0) if mass0 else mass - mass0,
    )


def controller_from(meta: dict[str, Any]) -> ControllerState:
    """The step controller's state stored in a checkpoint's meta (a checkpoint of an
    older version lacks the later keys: their defaults)."""
    return ControllerState(**{f.name: meta[f.name] for f in fields(ControllerState) if f.name in meta})


def _non_finite_fields(problem: Any) -> list[str]:
    """The fields of level n holding NaN or Inf on any rank (collective)."""
    parts = (("phi", problem.ch["n"], problem.map_phi), ("m", problem.ch["n"], problem.map_m),
             ("B", problem.B["n"], slice(None)), ("v", problem.ns["n"], problem.map_v),
             ("p", problem.ns["n"], problem.map_p))  # fmt: skip
    local = [not np.isfinite(f.x.array[where]).all() for _, f, where in parts]
    flags = problem.comm.allreduce(np.array(local, dtype=np.int32), op=MPI.MAX)
    return [name for (name, _, _), flag in zip(parts, flags, strict=True) if flag]


def _max_speed(problem: Any) -> float:
    """max |vⁿ| over the velocity nodes (a local spike shows here long before the
    mean velocity notices)."""
    v = problem.ns["n"].x.array[problem.map_v].reshape(-1, problem.dim)
    local = float(np.sqrt((v * v).sum(axis=1)).max(initial=0.0))
    return float(problem.comm.allreduce(local, op=MPI.MAX))


def _max_trace_B(problem: Any) -> float:
    """max tr Bⁿ over the B nodes (tr I = d; growth in the fluid-side tail of the
    interface, where G(φ) is small but not zero, is the high-Weissenberg signature)."""
    B = problem.B["n"].x.array.reshape(-1, problem.B["n"].function_space.dofmap.index_map_bs)
    d = problem.dim
    diag = [i * (d + 1) - i * (i + 1) // 2 for i in range(d)]  # symmetric storage: row-major upper triangle
    local = float(B[:, diag].sum(axis=1).max(initial=-np.inf)) if B.size else -np.inf
    return float(problem.comm.allreduce(local, op=MPI.MAX))


def _remesh(case: Case, problem: Any, comm: MPI.Comm, timer: PhaseTimer) -> tuple[Any, dict[str, float]]:
    """A new problem on a mesh refined around the current interface, with every
    time level carried over (diffuse_fsi.remesh)."""
    from diffuse_fsi import remesh
    from diffuse_fsi.cases import build_problem

    t0 = time.perf_counter()
    with timer("remesh", "mesh"):
        points = remesh.interface_points(problem)
        msh = remesh.adapted_mesh(case, points, comm)
    t1 = time.perf_counter()
    with timer("remesh", "build"):
        new = build_problem(case, comm, msh=msh, timer=timer)
    t2 = time.perf_counter()
    with timer("remesh", "transfer"):
        defects = remesh.transfer(problem, new)
        # free the old mesh's factors and fields now: left to the garbage collector, the
        # old problems' reference cycles outlive many remeshes (measured at the paper's
        # resolution on 2 ranks: +0.8 GB per rank per remesh)
        problem.destroy()
        gc.collect()
        new.mesh_points = points
    t3 = time.perf_counter()
    tdim = msh.topology.dim
    return new, {
        "cells": msh.topology.index_map(tdim).size_global,
        "cells_before": problem.mesh.topology.index_map(tdim).size_global,
        "interface_points": len(points),
        "mesh_s": t1 - t0,
        "build_s": t2 - t1,
        "transfer_s": t3 - t2,
        "mass_defect_n": defects.get("n", 0.0),
        "mass_defect_nm1": defects.get("nm1", 0.0),
    }


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for k, v in data.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: data}


def _record_restart(out: Path, case: Case, step: int, t: float) -> None:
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


def _truncate_csv(path: Path, step: int) -> None:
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


def _truncate_cuts_log(path: Path, step: int) -> None:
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


class _CsvLog:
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


class _Timings:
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
