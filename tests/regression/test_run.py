"""The run command on a coarse falling ball: CLI smoke test, restart equivalence,
mass conservation with the mass correction, the resolution check."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import read_rows, run_case_rows

from diffuse_fsi.cases import builtin_case_files
from diffuse_fsi.config import load_case
from diffuse_fsi.drivers.run import run
from diffuse_fsi.io.checkpoint import CheckpointError

COARSE = [
    "domain.cells=[12, 12]", "mesh.boxes=[]", "mesh.band_h=0", "mesh.remesh_every=0", "physics.eps=0.1", "time.dt=2e-4",
    "output.fields_every=2", "output.checkpoint_every=2", "output.snapshots=[0.0, 0.0008]",
    "output.figures=false",
]  # fmt: skip


def test_restart_equals_uninterrupted(tmp_path):
    """To round-off: the restarted run re-factorises its frozen operators at its first
    step, as the uninterrupted run does at every step."""
    case = load_case(builtin_case_files()["falling-ball-case1"], COARSE + ["time.end=0.0008"])
    full = run(case, tmp_path / "full", quiet=True)
    assert full.steps == 4
    part = tmp_path / "part"
    run(case, part, end_time=0.0004, quiet=True)
    run(case, part, restart=True, quiet=True)
    a, b = read_rows(tmp_path / "full" / "timeseries.csv"), read_rows(part / "timeseries.csv")
    assert [r["step"] for r in b] == ["1", "2", "3", "4"]
    for ra, rb in zip(a, b):
        for key in ("mass", "centroid_y", "velocity_y", "kinetic_energy", "gap_bottom"):
            va, vb = float(ra[key]), float(rb[key])
            assert vb == pytest.approx(va, rel=1e-13, abs=1e-15), (ra["step"], key)
    # the ball falls; ∫φ is held by the mass correction to round-off
    assert float(a[-1]["velocity_y"]) < 0.0
    assert max(abs(float(r["mass_drift_rel"])) for r in a) < 1e-12
    assert (part / "case.toml").exists()
    # the step controller's state is checkpointed: Δt, easy steps, the held-exact
    # streak, the growth's back-off
    newest = sorted((part / "checkpoint").glob("step*"))[-1]
    assert newest.name == "step000000004"
    with np.load(newest / "rank0000_of_0001.npz") as data:
        meta = json.loads(str(data["meta"]))
    assert (meta["step"], meta["next_dt"], meta["exact_streak"]) == (4, 2e-4, 0)
    assert (meta["grow_backoff"], meta["grew"]) == (0, False)
    assert [r["exact_held"] for r in b] == ["0"] * 4
    # an unchanged restart is logged as such and keeps no second case file
    assert (part / "restarts.log").read_text() == "restart at step 2, t = 0.0004: case unchanged\n"
    assert not list(part.glob("case.until_step*.toml"))


def test_restart_with_changed_settings_keeps_the_earlier_case(tmp_path):
    """Provenance: a restart with --set logs each changed key, keeps the case that
    ran the first steps, and the new steps run with the new Δt."""
    case = load_case(builtin_case_files()["falling-ball-case1"], COARSE + ["time.end=0.0008"])
    run(case, tmp_path, end_time=0.0004, quiet=True)
    changed = load_case(tmp_path / "case.toml", ["time.dt=1e-4", "subiterations.acceleration='aitken'"])
    run(changed, tmp_path, restart=True, quiet=True)
    log = (tmp_path / "restarts.log").read_text().splitlines()
    assert log == [
        "restart at step 2, t = 0.0004: subiterations.acceleration: 'anderson' -> 'aitken'; time.dt: 0.0002 -> 0.0001"
    ]
    before = load_case(tmp_path / "case.until_step0000002.toml")
    after = load_case(tmp_path / "case.toml")
    assert (before.time.dt, after.time.dt) == (2e-4, 1e-4)
    dts = [float(r["dt"]) for r in read_rows(tmp_path / "timeseries.csv")]
    assert dts == pytest.approx([2e-4] * 2 + [1e-4] * 4)
    # an earlier case.toml this version cannot read (another version's keys) is kept, not compared
    (tmp_path / "case.toml").write_text((tmp_path / "case.toml").read_text() + "\n[retired]\nkey = 1\n")
    run(changed, tmp_path, restart=True, quiet=True)
    last = (tmp_path / "restarts.log").read_text().splitlines()[-1]
    assert last.startswith("restart at step 6, t = 0.0008: earlier case.toml not comparable (")
    assert "retired" in last
    assert "[retired]" in (tmp_path / "case.until_step0000006.toml").read_text()


def test_cli_smoke_and_errors(tmp_path):
    exe = [sys.executable, "-m", "diffuse_fsi.cli"]
    out = tmp_path / "cli"
    sets = sum((["--set", s] for s in COARSE), [])
    proc = subprocess.run(exe + ["run", "falling-ball-case1", "--out", str(out), "--end-time", "0.0004", "--quiet",
                                 *sets, "--set", "output.figures=true"],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert len(read_rows(out / "timeseries.csv")) == 2
    assert (out / "figures" / "phi_snapshots.png").exists()
    assert (out / "fields" / "velocity.bp").exists()
    # the run's cost from its files (bench/run_cost.py): every step timed, within the run's wall time
    bench = Path(__file__).resolve().parents[2] / "bench" / "run_cost.py"
    proc = subprocess.run([sys.executable, str(bench), str(out), "--json", str(tmp_path / "cost.json")],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    cost = json.loads((tmp_path / "cost.json").read_text())
    assert cost["steps"] == cost["timed_steps"] == 2 and cost["t_end"] == pytest.approx(0.0004)
    assert 0.0 < cost["step_wall_s_sum"] < cost["wall_s"]
    assert [(s["from_step"], s["to_step"], s["ranks"]) for s in cost["segments"]] == [(0, 2, 1)]
    assert cost["phases_s"]["solve"] > 0.0 and cost["phases_s"]["setup"] > 0.0
    # bad input: one line, exit 2, nothing computed
    (tmp_path / "held").mkdir()
    (tmp_path / "held" / "convergence.json").write_text("{}")  # a finished Example 1 study
    for args, needle in (
        (["run", "no-such-case"], "unknown case"),
        (["run", "falling-ball-case1", "--set", "physics.mu_S=-1"], "mu_S"),
        (["run", "falling-ball-case1", "--set", "domain.cells=[8, 8]", "--set", "mesh.band_h=0", "--set", "mesh.remesh_every=0"], "cannot resolve"),
        (["convergence", "mms-case9"], "unknown case"),
        (["convergence", "mms-case1", "--levels", "2,1"], "--levels"),
        (["convergence", "mms-case1", "--out", str(tmp_path / "held")], "already holds a convergence study"),
    ):
        proc = subprocess.run(exe + args + ["--out", str(tmp_path / "x")] if args[0] == "run" else exe + args,
                              capture_output=True, text=True, timeout=120)  # fmt: skip
        assert proc.returncode == 2, (args, proc.stderr)
        assert needle in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr


@pytest.mark.mpi
def test_run_under_mpi_matches_serial(tmp_path, mpi_runner):
    """The same run on 2 ranks: same sub-iteration counts, diagnostics to 1e-10 (measured 1e-13)."""
    sets = COARSE + ["time.end=0.0008"]
    serial = run_case_rows("falling-ball-case1", sets, tmp_path / "serial")
    parallel = mpi_runner(run_case_rows, name="falling-ball-case1", sets=sets, out=str(tmp_path / "mpi"))
    assert len(parallel) == len(serial) == 4
    for rp, rs in zip(parallel, serial):
        assert rp["subiterations"] == rs["subiterations"]
        for key in ("mass", "centroid_y", "velocity_y", "kinetic_energy", "gap_bottom", "interface_energy"):
            assert float(rp[key]) == pytest.approx(float(rs[key]), rel=1e-10, abs=1e-14), key


def test_restart_on_a_changed_mesh_is_refused(tmp_path):
    """A checkpoint is per mesh: restarting it with another resolution names the mismatch."""
    case = load_case(builtin_case_files()["falling-ball-case1"], COARSE + ["time.end=0.0004"])
    run(case, tmp_path / "r", quiet=True)
    finer = load_case(builtin_case_files()["falling-ball-case1"],
                      COARSE + ["time.end=0.0008", "domain.cells=[14, 14]"])  # fmt: skip
    with pytest.raises(CheckpointError, match="does not match this mesh"):
        run(finer, tmp_path / "r", restart=True, quiet=True)


def test_restart_that_changes_the_conformation_is_refused(tmp_path):
    """A checkpoint holds B or its square root b (the same arrays): a restart with the
    other ``physics.conformation`` would read one as the other, so it is refused, and
    the message names the key."""
    case = load_case(builtin_case_files()["falling-ball-case1"], COARSE + ["time.end=0.0004"])
    run(case, tmp_path / "r", quiet=True)
    other = load_case(builtin_case_files()["falling-ball-case1"],
                      COARSE + ["time.end=0.0008", 'physics.conformation="sqrt"'])  # fmt: skip
    with pytest.raises(CheckpointError, match=r"physics.conformation: .* holds 'B', the case asks for 'sqrt'"):
        run(other, tmp_path / "r", restart=True, quiet=True)


def test_courant_cap_limits_the_step(tmp_path):
    """time.cfl: each step is min(time.dt, cfl · min_K h_K/|vⁿ(x_K)|) of the state
    before it; the first step (at rest) takes time.dt. On the 12 × 12 mesh (h_K = √2/12)
    a cap of 1e-4 holds the step below 2e-4 as soon as the ball moves."""
    import math

    from diffuse_fsi.cases import build_problem

    case = load_case(builtin_case_files()["falling-ball-case1"], COARSE + ["time.end=0.0012", "time.cfl=1e-4"])
    run(case, tmp_path / "cfl", quiet=True)
    rows = read_rows(tmp_path / "cfl" / "timeseries.csv")
    dts = [float(r["dt"]) for r in rows]
    assert dts[0] == pytest.approx(2e-4)
    assert all(d < 2e-4 for d in dts[1:]) and len(dts) > 6
    assert float(rows[-1]["t"]) == pytest.approx(0.0012, abs=1e-14)
    # the cap of one state, computed by hand: a uniform velocity (3, -4) of speed 5
    problem = build_problem(case)
    v = problem.ns["n"].x.array
    v[problem.map_v.reshape(-1, 2)[:, 0]] = 3.0
    v[problem.map_v.reshape(-1, 2)[:, 1]] = -4.0
    h = math.sqrt(2.0) / 12.0
    assert problem.convective_dt(0.5) == pytest.approx(0.5 * h / 5.0, rel=1e-12)
    assert problem.convective_dt(0.5, "interface") == pytest.approx(0.5 * h / 5.0, rel=1e-12)
    # only the fluid far from the ball moves: the interface cap does not see it
    # (nodes below y = 0.1: every cell touching them is ≥ 0.3 from the ball, |φ| > 0.97)
    y = problem.V_v.tabulate_dof_coordinates()[:, 1]  # one row per velocity node
    far = problem.map_v.reshape(-1, 2)[y < 0.1]
    v[:] = 0.0
    v[far[:, 0]] = 10.0
    assert problem.convective_dt(0.5, "interface") == math.inf
    assert problem.convective_dt(0.5) == pytest.approx(0.5 * h / 10.0, rel=1e-12)


def test_portable_keys_match_across_a_rounding_boundary():
    """Dof coordinates computed on another partition can differ by an ulp; where that
    straddles a quantum the key rounds to the neighbouring one, and the ±1 neighbour
    search still pairs each dof with its own saved value (and no other)."""
    import numpy as np

    from diffuse_fsi.io.checkpoint import _keys, _match

    rng = np.random.default_rng(1)
    quantum = 1e-9
    coords = np.column_stack([rng.integers(0, 10**6, 500) * 1e-6, rng.integers(0, 10**6, 500) * 1e-6, np.zeros(500)])
    ids = np.column_stack([rng.integers(0, 2, 500), rng.integers(0, 3, 500)])
    saved = _keys(ids, coords, [0.0, 0.0, 0.0], quantum, np.int32)
    order = rng.permutation(500)  # another partition: another order
    local = saved[order].copy()
    local[:40, 2] += 1  # x rounded to the next quantum up
    local[40:80, 3] -= 1  # y to the one below
    local[80:90, 2:4] += 1  # both
    index, ok = _match(saved, local)
    assert ok.all()
    assert (index == order).all()
    # a dof that is not in the checkpoint is reported, not matched to a neighbour's value
    far = local.copy()
    far[0, 2] += 5
    assert not _match(saved, far)[1][0]


def test_two_bodies_get_sharp_columns_each(tmp_path):
    """Several bodies: the sharp φ < 0 columns per body (grouped around the bodies'
    centres), each area near πR² of its tanh disc and each centroid at its body."""
    import math

    bodies = ('bodies=[{shape = "circle", center = [0.3, 0.6], radius = 0.15}, '
              '{shape = "circle", center = [0.72, 0.55], radius = 0.1}]')  # fmt: skip
    sets = COARSE + ["domain.cells=[24, 24]", "physics.eps=0.05", "time.end=0.0004", bodies]
    run(load_case(builtin_case_files()["falling-ball-case1"], sets), tmp_path, quiet=True)
    row = read_rows(tmp_path / "timeseries.csv")[-1]
    a0, a1 = float(row["sharp_area"]), float(row["sharp_area_1"])
    assert a0 == pytest.approx(math.pi * 0.15**2, rel=0.03) and a1 == pytest.approx(math.pi * 0.1**2, rel=0.05)
    assert float(row["sharp_centroid_x"]) == pytest.approx(0.3, abs=2e-3)
    assert float(row["sharp_centroid_x_1"]) == pytest.approx(0.72, abs=2e-3)
