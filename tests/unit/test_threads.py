"""Importing diffuse_fsi first leaves NumPy's OpenBLAS with one thread per process
(2 ranks on 2 cores were twice as slow with a thread per core in each rank), and
keeps a thread count the environment sets."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

PROBE = """
import ctypes, glob, os
import diffuse_fsi
import numpy
libs = glob.glob(os.path.join(os.path.dirname(numpy.__file__), "..", "numpy.libs", "libscipy_openblas64_*.so*"))
print(ctypes.CDLL(libs[0]).scipy_openblas_get_num_threads64_() if libs else -1)
"""


def _threads(env_value: str | None) -> int:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    if env_value is not None:
        env["OPENBLAS_NUM_THREADS"] = env_value
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: OpenBLAS starts one thread anyway")
def test_one_blas_thread_unless_the_environment_sets_it():
    n = _threads(None)
    if n == -1:
        pytest.skip("NumPy without its bundled OpenBLAS")
    assert n == 1
    assert _threads("2") == 2
