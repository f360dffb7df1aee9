"""The run's VTX fields read back in Python (diffuse_fsi.io.vtx, adios2): every
output time, and at each the largest nodal speed equal to the max_speed column the
run computed from its own arrays."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from diffuse_fsi.cases import builtin_case_files
from diffuse_fsi.config import load_case
from diffuse_fsi.drivers.run import run

pytest.importorskip("adios2")

COARSE = [
    "domain.cells=[12, 12]", "mesh.boxes=[]", "mesh.band_h=0", "mesh.remesh_every=0", "physics.eps=0.1",
    "time.dt=2e-4", "time.end=0.0006", "output.fields_every=1", "output.figures=false", "output.snapshots=[]",
]  # fmt: skip


def test_fields_read_back_match_the_time_series(tmp_path):
    from diffuse_fsi.io.vtx import read_series

    run(load_case(builtin_case_files()["falling-ball-case1"], COARSE), tmp_path, quiet=True)
    with open(tmp_path / "timeseries.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    steps = read_series(tmp_path / "fields", "velocity")
    assert [s.t for s in steps] == pytest.approx([0.0, 2e-4, 4e-4, 6e-4], abs=1e-15)
    assert np.all((steps[0].points >= -1e-12) & (steps[0].points <= 1.0 + 1e-12))
    for step, row in zip(steps[1:], rows, strict=True):
        speed = np.linalg.norm(step.values["v"], axis=1).max()
        assert speed == pytest.approx(float(row["max_speed"]), rel=1e-12)
    phase = read_series(tmp_path / "fields", "phase")
    assert set(phase[-1].values) == {"phi", "m"} and phase[-1].values["phi"].shape[0] == phase[-1].points.shape[0]
    # the ball (phi -> -1 at its centre, eps = 0.1 on this coarse mesh) in the fluid (phi = 1 at the walls)
    assert phase[0].values["phi"].min() < -0.8 and phase[0].values["phi"].max() == pytest.approx(1.0, abs=1e-12)
