"""Shared test helpers.

Tests marked ``mpi`` run their body under ``mpiexec -n 2`` through
:func:`run_mpi`, which executes a Python snippet on 2 ranks and returns what
rank 0 printed as JSON on its last line.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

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


def run_mpi(code: str, nprocs: int = 2, timeout: float = 900.0) -> object:
    """Run ``code`` under ``mpiexec -n nprocs``; return the JSON printed last by rank 0."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [mpiexec(), "-n", str(nprocs), sys.executable, "-c", code],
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
