"""Shared test helpers.

Tests marked ``mpi`` run their parallel part under ``mpiexec -n 2`` through
:func:`run_mpi`, which calls a module-level function of the test module (or of this
file) on every rank and returns rank 0's result, passed through JSON.
"""

from __future__ import annotations

import csv
import inspect
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from mpi4py import MPI  # noqa: F401  (MPI must be initialised before any dolfinx import)

ROOT = Path(__file__).resolve().parents[1]


def mpiexec() -> str:
    exe = Path(sys.executable).parent / "mpiexec"
    if exe.exists():
        return str(exe)
    found = shutil.which("mpiexec")
    if found is None:
        pytest.fail("mpiexec not found next to the Python interpreter or on PATH")
    return found


def run_mpi(func: Callable[..., Any], /, nprocs: int = 2, timeout: float = 900.0, **kwargs: Any) -> Any:
    """Call ``func(**kwargs)`` on every rank of ``mpiexec -n nprocs``; return what it
    returned on rank 0. ``func`` is a module-level function of a test module or of this
    file; ``kwargs`` and the result pass through JSON (tests/on_ranks.py)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    source = inspect.getsourcefile(func)
    assert source is not None and func.__qualname__ == func.__name__, "a module-level function"
    runner = str(ROOT / "tests" / "on_ranks.py")
    proc = subprocess.run(
        [mpiexec(), "-n", str(nprocs), sys.executable, runner, source, func.__name__, json.dumps(kwargs)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=ROOT,
    )
    if proc.returncode != 0:
        pytest.fail(f"mpiexec run failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    return json.loads(lines[-1])


def read_rows(path: str | Path) -> list[dict[str, str]]:
    """The rows of a CSV file (a run's ``timeseries.csv``), values as strings."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def run_case_rows(
    name: str, sets: list[str], out: str | Path, runs: list[dict[str, Any]] | None = None, preset: str | None = None
) -> list[dict[str, str]]:
    """Run the built-in case ``name`` with the overrides ``sets`` into ``out``, once per
    dict of :func:`~diffuse_fsi.drivers.run.run` keywords in ``runs`` (default: one
    plain run), and return the rows of its ``timeseries.csv``; on every rank alike, so
    that a test can call it in-process and through :func:`run_mpi`."""
    from diffuse_fsi.cases import builtin_case_files
    from diffuse_fsi.config import load_case
    from diffuse_fsi.drivers.run import run

    case = load_case(builtin_case_files()[name], sets, preset=preset)
    for keywords in runs if runs is not None else [{}]:
        run(case, out, quiet=True, **keywords)
    return read_rows(Path(out) / "timeseries.csv")


@pytest.fixture
def mpi_runner():
    return run_mpi


def assert_levels_match(parallel: dict, serial: dict, keys, rel: float = 1e-8) -> None:
    """Convergence-level summaries from ``mpiexec`` (``parallel``: case -> list of dicts)
    equal the serial results (case -> list of ``LevelResult``): every error in ``keys`` to
    ``rel`` and the mean sweeps to 0.5."""
    for name, levels in parallel.items():
        for r_par, r_ser in zip(levels, serial[name], strict=False):
            for key in keys:
                assert r_par[key] == pytest.approx(getattr(r_ser, key), rel=rel), (name, r_par["level"], key)
            assert r_par["subiterations_mean"] == pytest.approx(r_ser.subiterations_mean, abs=0.5)
