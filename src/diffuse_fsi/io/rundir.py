"""A run directory: never overwritten by accident, written by one run at a time.

- :func:`holds_run`: the directory holds the outputs of a run (its resolved case,
  checkpoints or time series). ``diffuse-fsi run`` into such a directory refuses
  unless told ``--restart DIR`` (continue) or ``--overwrite`` (replace).
- :func:`clear_run`: with ``--overwrite``, the outputs a run writes are removed (and
  nothing else the directory holds).
- :class:`RunLock`: while a run writes into a directory it holds an exclusive lock
  on ``DIR/.lock`` (``fcntl.flock``: the kernel releases it when the process ends,
  however it ends); a second process is refused, naming the holder. The lock file
  of a process that died stays behind and is recognised as stale: its lock is free.
- :class:`Stopper`: a ``DIR/STOP`` file or SIGINT ends the run after the current step.
"""

from __future__ import annotations

import fcntl
import os
import signal
import shutil
import socket
from pathlib import Path
from typing import Any

from mpi4py import MPI

#: what a run writes into its directory (the outputs --overwrite removes)
RUN_OUTPUTS = (
    "case.toml", "timeseries.csv", "remesh.csv", "cuts.log", "timings.json", "restarts.log", "FAILED", "STOP",
    "checkpoint", "fields", "snapshots", "figures",
)  # fmt: skip
#: the files whose presence marks a run
_MARKERS = ("case.toml", "timeseries.csv", "checkpoint")


class RunDirectoryError(RuntimeError):
    """The directory holds a run, or another process is writing into it (one line)."""


def holds_run(path: Path) -> bool:
    path = Path(path)
    return any((path / name).exists() for name in _MARKERS)


def refuse_existing(path: Path, *, what: str = "a run") -> None:
    """Raise :class:`RunDirectoryError` when ``path`` already holds a run."""
    if holds_run(path):
        raise RunDirectoryError(
            f"{path} already holds {what}: continue it with --restart {path}, "
            "or replace it with --overwrite (its results are deleted)"
        )


def clear_run(path: Path) -> None:
    """Remove the outputs of a run from ``path`` (``case.until_step*.toml`` too)."""
    path = Path(path)
    for name in RUN_OUTPUTS:
        p = path / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
    for p in path.glob("case.until_step*.toml"):
        p.unlink()


class RunLock:
    """An exclusive lock on ``DIR/.lock``, taken by rank 0 for every rank of ``comm``.

    Use as a context manager; refused (:class:`RunDirectoryError`) on every rank when
    another process holds it."""

    def __init__(self, path: Path, comm: MPI.Comm = MPI.COMM_WORLD) -> None:
        self.path = Path(path)
        self.comm = comm
        self._fh: Any = None

    def acquire(self) -> None:
        error = None
        if self.comm.rank == 0:
            self.path.mkdir(parents=True, exist_ok=True)
            fh = open(self.path / ".lock", "a+")
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.seek(0)
                holder = fh.read().strip() or "another process"
                fh.close()
                error = f"{self.path} is in use by {holder}: a run is writing there (wait for it, or stop it with {self.path}/STOP)"
            else:
                fh.seek(0)
                fh.truncate()
                fh.write(f"process {os.getpid()} on {socket.gethostname()}\n")
                fh.flush()
                self._fh = fh
        error = self.comm.bcast(error, root=0)
        if error is not None:
            raise RunDirectoryError(error)

    def release(self) -> None:
        if self._fh is not None:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


class Stopper:
    """SIGINT or a STOP file ends the run after the current step. Calling it is
    collective (every rank learns of a stop seen on any)."""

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
