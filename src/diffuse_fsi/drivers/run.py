"""``diffuse-fsi run``: a case from its file to fields, time series, figures and
checkpoints. The time loop is the scheme's generator; everything here consumes it.

A run is a :class:`RunState` set up once (:func:`_setup`), then segments of
``time_steps`` on one mesh each (:func:`_advance`), a segment ending at the end time,
at a stop, or at a remesh step, after which :func:`_remesh_now` carries the state to
the new mesh and the next segment starts from there. (The module is longer than
most, ~460 lines, a third of it this docstring: the steps of one loop over one
RunState stay together.)

Output directory layout::

    case.toml            the resolved case (defaults < file < --set), reloadable
    timeseries.csv       one row per step: step, t, dt, subiterations (of the accepted attempt),
                         status, cuts, sweeps_total (of every attempt), exact_retry (frozen
                         operators failed), exact_held (exact sweeps from the start, frozen
                         ones having failed in the steps before), wasted_s (the wall time of
                         the failed attempts), the diagnostics
                         (diffuse_fsi.diagnostics: mass, centroid, gap, energies, ...),
                         cells, max_speed, max_trB, and wall_s (the wall time since the
                         previous row)
    remesh.csv           one row per remesh (cells, cost), appended as it happens
    cuts.log             one line per step whose Δt was cut or that needed exact sweeps
    timings.json         wall time per phase (setup, assembly, solves, remesh, output) and per
                         run segment, summed over restarts; rewritten at every checkpoint
                         (diffuse_fsi.io.logs)
    fields/*.bp          VTX (ParaView) time series of v, p, (φ, m), B on the output cadence
                         (diffuse_fsi.io.fields)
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

import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
from mpi4py import MPI

from diffuse_fsi.cases import rebuild_on_interface
from diffuse_fsi.config import Case, dump_toml
from diffuse_fsi.diagnostics import max_speed, max_trace_B, non_finite_fields
from diffuse_fsi.io.checkpoint import CheckpointSet, CheckpointStore
from diffuse_fsi.io.fields import FieldWriter, write_snapshot
from diffuse_fsi.io.logs import (
    CsvLog,
    Timings,
    append_entry,
    cuts_log_entry,
    record_restart,
    step_columns,
    truncate_csv,
    truncate_cuts_log,
)
from diffuse_fsi.io.rundir import RunDirectoryError, RunLock, Stopper, clear_run, refuse_existing
from diffuse_fsi.scheme import ControllerState, SubIterationError, time_steps
from diffuse_fsi.timing import PhaseTimer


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


class NonFiniteStateError(RuntimeError):
    """An accepted step produced NaN or Inf; the message names step, time, field and
    the last good checkpoint."""


def controller_from(meta: dict[str, Any]) -> ControllerState:
    """The step controller's state stored in a checkpoint's meta (a checkpoint of an
    older version lacks the later keys: their defaults)."""
    return ControllerState(**{f.name: meta[f.name] for f in fields(ControllerState) if f.name in meta})


@dataclass
class RunState:
    """A run in progress: the case and its directory, the current problem (a remesh
    replaces it) with its diagnostics and outputs, the last accepted step, and what
    the summary needs."""

    case: Case
    out: Path
    comm: MPI.Comm
    timer: PhaseTimer
    t_wall: float  # when the run started (perf_counter)
    store: CheckpointStore
    timings: Timings
    problem: Any
    diagnostics: Any
    step0: int  # where this run segment started (0, or the checkpoint of a restart)
    t0: float
    t_end: float
    controller: ControllerState  # the step controller's, kept across restarts and remeshes
    stopper: Stopper
    mass0: float
    step: int = 0  # the last accepted step
    t: float = 0.0
    writer: FieldWriter | None = None
    series: CsvLog | None = None  # timeseries.csv (rank 0)
    remesh_log: CsvLog | None = None  # remesh.csv (rank 0)
    bar: Any = None  # the progress bar (rank 0, unless quiet)
    snapshots: list[float] = field(default_factory=list)
    snap_done: set[float] = field(default_factory=set)
    saved: tuple[int, Path] | None = None  # the last checkpoint written: (step, set)
    iters: list[int] = field(default_factory=list)  # sub-iterations per step
    t_row: float = 0.0  # wall_s of a row: the time since the previous row
    stopped: bool = False
    remesh_due: bool = False  # the last step is a remesh step

    @property
    def root(self) -> bool:
        return self.comm.rank == 0

    def save_checkpoint(self) -> None:
        with self.timer("output", "checkpoint"):
            self.saved = (self.step, self.store.save(self.problem, self.step, self.t, asdict(self.controller)))
        self.timings.write(self.step)

    def field_writer(self, step: int) -> FieldWriter | None:
        """The writer of the fields from ``step`` on (None with ``output.fields`` off):
        ``fields/NAME.bp`` from step 0; on the mesh of a remesh (or of a remeshing
        run's restart) at step N ``NAME_meshN.bp``, else after a restart at N
        ``NAME_fromN.bp``."""
        if not self.case.output.fields:
            return None
        suffix = "" if step == 0 else (f"_mesh{step:07d}" if self.case.mesh.remesh_every else f"_from{self.step0:07d}")
        return FieldWriter(self.problem, self.out / "fields", suffix=suffix)

    def close(self) -> None:
        self.stopper.restore()
        if self.bar is not None:
            self.bar.close()
        for log in (self.series, self.remesh_log):
            if log is not None:
                log.close()
        if self.writer is not None:
            self.writer.close()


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
    state = _setup(case, out, restart=restart, end_time=end_time, quiet=quiet, comm=comm)
    try:
        _start(state)
        while _advance(state):
            _remesh_now(state)
            if _stop_after_remesh(state):
                break
        state.stopped = state.stopped or state.stopper.flag or state.t < state.t_end - 1e-9 * case.time.dt
    except SubIterationError as exc:
        state.save_checkpoint()  # the last accepted state
        _record_failure(state, exc)
        raise
    except NonFiniteStateError as exc:  # the state is not saved: the last checkpoint stays the newest
        _record_failure(state, exc)
        raise
    finally:
        state.close()
    return _finish(state)


def _setup(case: Case, out: Path, *, restart: bool, end_time: float | None, quiet: bool, comm: MPI.Comm) -> RunState:
    """The directory prepared (``case.toml`` written, a STOP file of before removed),
    the problem built and, with ``restart``, continued from the newest intact
    checkpoint; the outputs open."""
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
    problem, diagnostics = _build(case, comm, chosen, timer)
    step0, t0, controller = 0, 0.0, ControllerState()
    if chosen is not None:
        step0, t0, controller = _continue_from(chosen, case, out, problem, timer)
    state = RunState(
        case=case, out=out, comm=comm, timer=timer, t_wall=t_wall, store=store,
        timings=Timings(out / "timings.json", timer, comm, step0, t_wall, carry=restart),
        problem=problem, diagnostics=diagnostics, step0=step0, t0=t0, step=step0, t=t0,
        t_end=case.time.end if end_time is None else end_time, controller=controller,
        stopper=Stopper(out, comm), mass0=problem.mass_target,
    )  # fmt: skip
    if chosen is not None:
        state.saved = (step0, chosen.dir)  # the last good checkpoint until this run writes one
    state.writer = state.field_writer(step0)
    state.snapshots = sorted(case.output.snapshots)
    state.snap_done = {s for s in state.snapshots if s < t0 - 1e-12}
    if root:
        state.series = CsvLog(out / "timeseries.csv", fresh=step0 == 0)
        state.remesh_log = CsvLog(out / "remesh.csv", fresh=step0 == 0)
        if not quiet:
            from tqdm import tqdm

            state.bar = tqdm(total=max(int(round((state.t_end - t0) / case.time.dt)), 0), unit="step",
                             desc=case.case.name)  # fmt: skip
    return state


def _build(case: Case, comm: MPI.Comm, chosen: CheckpointSet | None, timer: PhaseTimer) -> tuple[Any, Any]:
    """The problem and its diagnostics; a remeshing run's restart rebuilds the mesh
    from the interface points of its checkpoint."""
    from diffuse_fsi.cases import adapted_mesh, build_problem
    from diffuse_fsi.diagnostics import Diagnostics

    with timer("setup", "build"):
        points = chosen.load_points() if (chosen is not None and case.mesh.remesh_every) else None
        if points is not None:
            problem = build_problem(case, comm, msh=adapted_mesh(case, points, comm), timer=timer)
        else:
            problem = build_problem(case, comm, timer=timer)
        problem.mesh_points = points
        # several bodies: the sharp columns per body, grouped around the bodies' centres
        seeds = [b.center for b in case.bodies] if len(case.bodies) > 1 else None
        diagnostics = Diagnostics(problem, sharp_centers=seeds)
    return problem, diagnostics


def _continue_from(
    chosen: CheckpointSet, case: Case, out: Path, problem: Any, timer: PhaseTimer
) -> tuple[int, float, ControllerState]:
    """A restart: the state loaded from ``chosen``, its provenance recorded and the logs
    cut back to it (what a stopped or killed run wrote after it is redone); the step,
    time and controller state to continue with."""
    with timer("setup", "restart_load"):
        meta = chosen.load(problem)
    step0, t0 = int(meta["step"]), float(meta["t"])
    if problem.comm.rank == 0:
        record_restart(out, case, step0, t0)
        for path in (out / "timeseries.csv", out / "remesh.csv"):
            if path.exists():
                truncate_csv(path, step0)
        truncate_cuts_log(out / "cuts.log", step0)
    return step0, t0, controller_from(meta)


def _start(state: RunState) -> None:
    """A fresh run writes the fields and snapshot of t = 0 and checkpoints step 0: from
    here on, a run killed at any moment can be continued."""
    if state.step0 == 0:
        with state.timer("output", "fields"):
            if state.writer is not None:
                state.writer.write(0.0)
            if 0.0 in state.snapshots:
                write_snapshot(state.problem, state.out / "snapshots", 0.0, 0)
                state.snap_done.add(0.0)
    state.t_row = time.perf_counter()
    if state.step0 == 0:
        state.save_checkpoint()


def _advance(state: RunState) -> bool:
    """One segment of ``time_steps`` on the current mesh, from the last accepted step
    to the end time, a stop, or a remesh step; True when it ended at a remesh step."""
    case = state.case
    driver = state.problem
    if case.numerics.scheme == "monolithic":
        from diffuse_fsi.monolithic import MonolithicProblem

        driver = MonolithicProblem(state.problem)
    state.remesh_due = False
    # should_stop is polled after each recorded step: a remesh step ends the segment
    # (without asking the stopper, which _stop_after_remesh asks after the remesh)
    steps = time_steps(driver, dt=case.time.dt, t_end=state.t_end, t0=state.t, step0=state.step,
                       control=case.subiterations, should_stop=lambda: state.remesh_due or state.stopper(),
                       controller=state.controller, dt_limit=_courant_cap(case, state.problem))  # fmt: skip
    for info in steps:
        _after_step(state, info)
    return state.remesh_due


def _courant_cap(case: Case, problem: Any) -> Callable[[], float] | None:
    """The Courant cap of ``time.cfl`` on ``problem`` (None when off)."""
    if case.time.cfl > 0:
        return lambda: problem.convective_dt(case.time.cfl, case.time.cfl_where)
    return None


def _after_step(state: RunState, info: Any) -> None:
    """Record an accepted step: the state checked for NaN/Inf, its row, its cuts.log
    entry, the fields and snapshots due; then its checkpoint and progress, unless it is
    a remesh step (``state.remesh_due``; its checkpoint is written on the new mesh,
    after the transfer)."""
    case = state.case
    state.step, state.t, state.controller = info.step, info.t, info.controller
    _check_finite(state)
    state.iters.append(info.subiterations)
    row = _step_row(state, info)
    _log_cuts(state, info)
    if state.series is not None:
        state.series.append(row)
    _write_fields(state, info.dt)
    state.remesh_due = _remesh_due(state)
    if state.remesh_due:
        return
    if case.output.checkpoint_every and state.step % case.output.checkpoint_every == 0:
        state.save_checkpoint()
    if state.bar is not None:
        gap = row.get("gap_bottom", float("nan"))
        state.bar.set_postfix(t=f"{state.t:.4g}", subit=info.subiterations, gap=f"{gap:.3g}")
        state.bar.update(1)


def _remesh_due(state: RunState) -> bool:
    """A remesh after this step: every ``mesh.remesh_every`` steps, and with
    ``mesh.remesh_distance`` only once the interface has moved that far from where the
    band was built. Not at the case's end time; at an earlier ``--end-time`` it is
    done, so that a restart from there continues as the uninterrupted run."""
    m = state.case.mesh
    t_end = max(state.t_end, state.case.time.end) - 1e-9 * state.case.time.dt
    if not m.remesh_every or state.step % m.remesh_every or state.t >= t_end:
        return False
    if m.remesh_distance <= 0:
        return True
    from diffuse_fsi.cases import band_displacement

    with state.timer("remesh", "check"):
        return band_displacement(state.case, state.problem) > m.remesh_distance


def _check_finite(state: RunState) -> None:
    bad = non_finite_fields(state.problem)
    if bad:
        k, where = state.saved  # type: ignore[misc]
        raise NonFiniteStateError(
            f"step {state.step} (t = {state.t:.6g}) produced non-finite values of {', '.join(bad)}; "
            f"the last good checkpoint is {where} (step {k})"
        )


def _step_row(state: RunState, info: Any) -> dict[str, Any]:
    """The ``timeseries.csv`` row of a step: the scheme's columns, the diagnostics,
    the ∫φ drift, cells, max |v|, max tr B and the wall time since the previous row."""
    problem, mass0 = state.problem, state.mass0
    row = step_columns(info)
    with state.timer("output", "diagnostics"):
        row.update(state.diagnostics(info.dt))
        row["mass_drift_rel"] = (row["mass"] - mass0) / abs(mass0) if mass0 else row["mass"] - mass0
        row["cells"] = problem.mesh.topology.index_map(problem.mesh.topology.dim).size_global
        row["max_speed"] = max_speed(problem)
        row["max_trB"] = max_trace_B(problem)
    now = time.perf_counter()
    row["wall_s"], state.t_row = now - state.t_row, now
    return row


def _log_cuts(state: RunState, info: Any) -> None:
    """Every cut and retry is logged in cuts.log (and is in the dt/cuts/exact_retry
    columns of timeseries.csv), and shown above the progress bar."""
    entry = cuts_log_entry(info, state.case.subiterations.grow_after) if state.root else None
    if entry is None:
        return
    append_entry(state.out / "cuts.log", entry)
    if state.bar is not None:
        state.bar.write(entry)


def _write_fields(state: RunState, dt: float) -> None:
    """The fields on their cadence (``output.fields_every``), the snapshots whose time
    this step reached (within half a step)."""
    with state.timer("output", "fields"):
        every = state.case.output.fields_every
        if state.writer is not None and every and state.step % every == 0:
            state.writer.write(state.t)
        for s in state.snapshots:
            if s not in state.snap_done and state.t >= s - 0.5 * dt:
                write_snapshot(state.problem, state.out / "snapshots", state.t, state.step)
                state.snap_done.add(s)


def _stop_after_remesh(state: RunState) -> bool:
    """At a remesh step a stop (STOP file, SIGINT) ends the run after the remesh: the
    final checkpoint is on the new mesh, so a restart continues as the uninterrupted
    run does."""
    if not state.stopper():
        return False
    state.stopped = True
    return True


def _remesh_now(state: RunState) -> None:
    """The remesh at the last step: the state carried to a new mesh (logged in
    remesh.csv), the diagnostics and the field files for it, the step's checkpoint."""
    case = state.case
    state.problem, entry = rebuild_on_interface(case, state.problem, state.comm, state.timer)
    entry.update(step=state.step, t=state.t)
    if state.remesh_log is not None:
        state.remesh_log.append(entry)
    from diffuse_fsi.diagnostics import Diagnostics

    with state.timer("remesh", "build"):
        # the bodies are grouped around their last centroids on the old mesh
        sharp = getattr(state.diagnostics, "sharp", None)
        seeds = None if sharp is None or sharp.centers is None else sharp.centers.tolist()
        state.diagnostics = Diagnostics(state.problem, sharp_centers=seeds)
    with state.timer("output", "fields"):
        if state.writer is not None:
            state.writer.close()
            state.writer = state.field_writer(state.step)
    if case.output.checkpoint_every and state.step % case.output.checkpoint_every == 0:
        state.save_checkpoint()
    if state.bar is not None:
        state.bar.set_postfix(t=f"{state.t:.4g}", cells=entry["cells"])
        state.bar.update(1)


def _record_failure(state: RunState, exc: Exception) -> None:
    if state.root:
        (state.out / "FAILED").write_text(str(exc) + "\n")


def _finish(state: RunState) -> RunSummary:
    """The final checkpoint, the figures (2D), the summary."""
    state.save_checkpoint()
    if state.case.output.figures and state.root and state.problem.dim == 2:
        from diffuse_fsi.io.figures import plot_run

        plot_run(state.out)
    mass, mass0 = state.problem.mass(), state.mass0
    return RunSummary(
        steps=state.step - state.step0,
        t=state.t,
        wall_s=time.perf_counter() - state.t_wall,
        stopped=state.stopped,
        subiterations_mean=float(np.mean(state.iters)) if state.iters else 0.0,
        mass_drift_rel=(mass - mass0) / abs(mass0) if mass0 else mass - mass0,
    )
