"""A short regression of falling-ball Case 1 with the shipped numerics (stabilisation
and Anderson or Aitken on): 20 steps on a coarse mesh, values stored at commit time.

The run is far from the paper's resolution (ε = 0.07, h = 1/16: the viscous halo
of μ(φ), μ > 2μ_F up to ≈ 9ε into the fluid, holds the ball nearly still); it guards the discretisation, the
coupling loop and the diagnostics against unintended change, not the physics.
"""

from __future__ import annotations

import csv

import pytest

from diffuse_fsi.cases import builtin_case_files
from diffuse_fsi.config import load_case
from diffuse_fsi.drivers.run import run

REGRESSION = [
    "domain.cells=[16, 16]", "mesh.boxes=[]", "mesh.band_h=0", "mesh.remesh_every=0", "physics.eps=0.07", "time.dt=5e-4", "time.end=0.01",
    "subiterations.tol=1e-8", "output.fields_every=0", "output.checkpoint_every=0",
    "output.snapshots=[]", "output.figures=false",
]  # fmt: skip

# measured at commit time (serial, MUMPS); sub-iteration tolerance 1e-8, so the
# velocity-like quantities are trusted to ~1e-6 relative, positions to ~1e-9
EXPECTED = {
    "centroid_y": (0.6928974234975629, 1e-7),
    "velocity_y": (-0.036028880092373275, 1e-4),
    "kinetic_energy": (0.27589873225140316, 1e-4),
    "elastic_energy": (73858.98469871869, 1e-7),
}


@pytest.mark.parametrize("acceleration", ["anderson", "aitken"])
def test_case1_short_regression(tmp_path, acceleration):
    """The shipped Anderson mixing and Aitken reach the same fixed point (the stored
    values were measured with Aitken; Anderson agrees to 1e-10, same sweep count)."""
    sets = REGRESSION + [f"subiterations.acceleration={acceleration!r}"]
    case = load_case(builtin_case_files()["falling-ball-case1"], sets)
    assert case.stabilisation.supg_B > 0 and case.subiterations.acceleration == acceleration
    summary = run(case, tmp_path, quiet=True)
    assert summary.steps == 20
    with open(tmp_path / "timeseries.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    last = rows[-1]
    for key, (value, rtol) in EXPECTED.items():
        assert float(last[key]) == pytest.approx(value, rel=rtol), key
    assert all(r["status"] == "converged" and r["cuts"] == "0" for r in rows)
    # Aitken or Anderson + stabilisation: 11 sweeps per step here (24–26 without, measured)
    assert max(int(r["subiterations"]) for r in rows) <= 14
    assert max(abs(float(r["mass_drift_rel"])) for r in rows) < 1e-12
