"""Faults lose nothing: a run killed at any moment (SIGKILL, also in the middle of a
checkpoint write) continues from its newest intact checkpoint and ends as the
uninterrupted run; a damaged checkpoint is detected and the older set used; a
run directory is never overwritten without ``overwrite`` and is written by one
process at a time; a non-finite state stops the run naming step, field and the
last good checkpoint."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import read_rows
from mpi4py import MPI

from diffuse_fsi.cases import builtin_case_files
from diffuse_fsi.cli import main
from diffuse_fsi.config import load_case
from diffuse_fsi.drivers import run as runner
from diffuse_fsi.drivers.run import NonFiniteStateError, run
from diffuse_fsi.io.checkpoint import CheckpointError, CheckpointStore
from diffuse_fsi.io.rundir import RunDirectoryError, RunLock

ROOT = Path(__file__).resolve().parents[2]
SETS = [
    "domain.cells=[12, 12]", "mesh.boxes=[]", "mesh.band_h=0", "mesh.remesh_every=0", "physics.eps=0.1",
    "time.dt=2e-4", "time.end=0.0024", "output.fields=false", "output.figures=false", "output.snapshots=[]",
    "output.checkpoint_every=1",
]  # fmt: skip
KEYS = ("mass", "centroid_y", "velocity_y", "kinetic_energy", "gap_bottom")

CHILD = """
import os, signal, sys
from mpi4py import MPI
from diffuse_fsi.cases import builtin_case_files
from diffuse_fsi.config import load_case
from diffuse_fsi.io import checkpoint
from diffuse_fsi.drivers.run import run
SETS, OUT, RESTART, OVERWRITE, KILL_AT_WRITE = {args!r}
if KILL_AT_WRITE:
    write, count = checkpoint._write_file, [0]
    def dying(path, data):
        count[0] += 1
        if count[0] == KILL_AT_WRITE:  # half a file on disk, then the process is gone
            with open(path, "wb") as fh:
                fh.write(data[: len(data) // 2])
            os.kill(os.getpid(), signal.SIGKILL)
        return write(path, data)
    checkpoint._write_file = dying
run(load_case(builtin_case_files()["falling-ball-case1"], SETS), OUT, restart=RESTART, overwrite=OVERWRITE, quiet=True)
"""


def _case(extra=()):
    return load_case(builtin_case_files()["falling-ball-case1"], SETS + list(extra))


def _newest_arrays(out: Path) -> dict[str, np.ndarray]:
    newest = CheckpointStore(out / "checkpoint", MPI.COMM_SELF).sets()[0]
    with np.load(newest / "rank0000_of_0001.npz") as data:
        return {k: data[k] for k in data.files if k != "meta"}


def _assert_same_run(out: Path, ref: Path) -> None:
    a, b = read_rows(ref / "timeseries.csv"), read_rows(out / "timeseries.csv")
    assert [r["step"] for r in b] == [r["step"] for r in a]
    for ra, rb in zip(a, b, strict=True):
        for key in KEYS:
            assert float(rb[key]) == pytest.approx(float(ra[key]), rel=1e-10, abs=1e-14), (ra["step"], key)
    x, y = _newest_arrays(ref), _newest_arrays(out)
    assert sorted(x) == sorted(y)
    for k in x:
        assert np.abs(y[k] - x[k]).max() <= 1e-10 * max(1.0, np.abs(x[k]).max()), k


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "reference"
    summary = run(_case(), out, quiet=True)
    assert summary.steps == 12
    return out


def _steps_done(out: Path) -> int:
    try:
        return max((out / "timeseries.csv").read_text().count("\n") - 1, 0)
    except FileNotFoundError:
        return 0


def _child(out: Path, *, kill_at_write: int | None = None, kill_at_step: int | None = None, delay: float = 0.0) -> int:
    """One process on ``out``: a restart if it holds a complete checkpoint, else a fresh
    run (over the remains of one killed before its first checkpoint); SIGKILLed in its
    ``kill_at_write``-th checkpoint file write, or ``delay`` seconds after the time
    series reached ``kill_at_step`` rows."""
    restart = bool(CheckpointStore(out / "checkpoint", MPI.COMM_SELF).sets())
    code = CHILD.format(args=(SETS, str(out), restart, not restart, kill_at_write))
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, stderr=subprocess.PIPE,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))  # fmt: skip
    if kill_at_step is not None:
        while proc.poll() is None and _steps_done(out) < kill_at_step:
            time.sleep(0.01)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode in (0, -signal.SIGKILL), err.decode()[-2000:]
    return proc.returncode


def test_killed_at_random_moments_ends_as_uninterrupted(tmp_path, reference):
    """Kills in the middle of a checkpoint's files (the first set, a manifest, a rank
    file) and at random moments within random steps; each time the run is continued.
    The end state equals the uninterrupted run to 1e-10."""
    rng = random.Random(20261217)
    out = tmp_path / "killed"
    # 3 files a set (rank, portable, manifest): the 2nd write of a fresh run is in its
    # step-0 set, before any set is complete; the 6th is the manifest of step 1; after
    # a restart the 10th is the rank file of the 4th set it writes
    assert _child(out, kill_at_write=2) == -signal.SIGKILL
    assert _child(out, kill_at_write=6) == -signal.SIGKILL
    assert [s.name for s in CheckpointStore(out / "checkpoint", MPI.COMM_SELF).sets()] == ["step000000000"]
    assert _child(out, kill_at_step=rng.randint(2, 5), delay=rng.uniform(0.0, 0.3)) == -signal.SIGKILL
    assert _child(out, kill_at_write=10) == -signal.SIGKILL
    for _ in range(2):  # random moments: at start-up, in a step, in a checkpoint, or after the end
        if _steps_done(out) < 12:
            _child(out, kill_at_step=rng.randint(_steps_done(out), 11), delay=rng.uniform(0.0, 0.3))
    for _ in range(3):
        if _child(out) == 0:
            break
    _assert_same_run(out, reference)
    assert not list((out / "checkpoint").glob(".step*.partial"))
    assert len(CheckpointStore(out / "checkpoint", MPI.COMM_SELF).sets()) == 2


def test_damaged_checkpoint_falls_back_to_the_older_set(tmp_path, reference, capfd):
    out = tmp_path / "damaged"
    run(_case(), out, end_time=0.0012, quiet=True)
    store = CheckpointStore(out / "checkpoint", MPI.COMM_SELF)
    newest, older = store.sets()
    assert (newest.name, older.name) == ("step000000006", "step000000005")
    f = newest / "rank0000_of_0001.npz"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    assert store.damage(newest) == "rank0000_of_0001.npz does not match its checksum"
    run(_case(), out, restart=True, quiet=True)
    err = capfd.readouterr().err
    assert "step000000006: rank0000_of_0001.npz does not match its checksum; using step000000005" in err
    _assert_same_run(out, reference)
    # none intact: one line, naming the directory and why
    for s in store.sets():
        (s / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match=r"no valid checkpoint in .*checkpoint \(step000000012: no manifest"):
        run(_case(), out, restart=True, quiet=True)


def test_a_run_directory_is_not_overwritten_and_is_locked(tmp_path, capsys):
    out = tmp_path / "r"
    run(_case(["time.end=0.0004"]), out, quiet=True)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(RunDirectoryError, match="already holds a run: continue it with --restart"):
        run(_case(["time.end=0.0004"]), out, quiet=True)
    args = ["run", "falling-ball-case1", "--out", str(out), "--quiet", *sum((["--set", s] for s in SETS), [])]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--overwrite" in err
    assert len(read_rows(out / "timeseries.csv")) == 2
    # --overwrite replaces the run's outputs and nothing else
    run(_case(["time.end=0.0002"]), out, overwrite=True, quiet=True)
    assert len(read_rows(out / "timeseries.csv")) == 1 and (out / "notes.txt").read_text() == "mine"
    # a second process on the directory is refused while the first holds it ...
    with RunLock(out):
        with pytest.raises(RunDirectoryError, match=f"is in use by process {os.getpid()}"):
            run(_case(), out, restart=True, quiet=True)
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from diffuse_fsi.io.rundir import RunLock
        with RunLock({str(out)!r}):
            print("locked", flush=True)
            time.sleep(600)
        """)], cwd=ROOT, stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(RunDirectoryError, match=f"in use by process {holder.pid} on"):
        run(_case(), out, restart=True, quiet=True)
    # ... and the lock of a killed process is stale: the run goes on
    holder.kill()
    holder.wait()
    assert f"process {holder.pid}" in (out / ".lock").read_text()
    assert run(_case(["time.end=0.0004"]), out, restart=True, quiet=True).steps == 1


def test_non_finite_state_stops_the_run(tmp_path, monkeypatch):
    """A NaN in an accepted state (forged here after step 3) stops the run before the
    state is written; the message names the step, the field and the last good set."""
    steps = runner.time_steps

    def poisoned(problem, **kw):
        for info in steps(problem, **kw):
            if info.step == 3:
                problem.ns["n"].x.array[problem.map_v[5]] = np.nan
            yield info

    monkeypatch.setattr(runner, "time_steps", poisoned)
    out = tmp_path / "nan"
    with pytest.raises(NonFiniteStateError) as exc:
        run(_case(), out, quiet=True)
    newest = CheckpointStore(out / "checkpoint", MPI.COMM_SELF).sets()[0]
    assert str(exc.value) == (
        f"step 3 (t = 0.0006) produced non-finite values of v; the last good checkpoint is {newest} (step 2)"
    )
    assert newest.name == "step000000002"
    assert (out / "FAILED").read_text().startswith("step 3 (t = 0.0006) produced non-finite")
