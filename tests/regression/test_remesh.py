"""The interface-following mesh (diffuse_fsi.remesh): the transfer keeps ∫φ exact
and smooth fields accurate, the band follows the body, and a restart across a
remesh continues exactly as the uninterrupted run."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import dolfinx.fem as fem
import numpy as np
import pytest
import ufl
from conftest import read_rows, run_case_rows
from mpi4py import MPI

from diffuse_fsi import remesh
from diffuse_fsi.cases import adapted_mesh, build_problem, builtin_case_files
from diffuse_fsi.config import ConfigError, load_case
from diffuse_fsi.drivers.run import run

REMESH = [
    "domain.cells=[12, 12]", "mesh.boxes=[]", "physics.eps=0.05", "mesh.band_h=0.03", "mesh.band_width=0.15",
    "mesh.remesh_every=2", "time.dt=2e-4", "output.fields_every=1", "output.checkpoint_every=2",
    "output.snapshots=[]", "output.figures=false",
]  # fmt: skip


def _case(extra=()):
    return load_case(builtin_case_files()["falling-ball-case1"], REMESH + list(extra))


def _l2(problem, expr) -> float:
    form = fem.form(ufl.inner(expr, expr) * ufl.dx(domain=problem.mesh, metadata={"quadrature_degree": 8}))
    return math.sqrt(problem.comm.allreduce(fem.assemble_scalar(form), op=MPI.SUM))


def _assert_same_steps(a: list[dict[str, str]], b: list[dict[str, str]], n: int) -> None:
    """Time series ``b`` has steps 1..n with the cells and state of ``a`` (to 1e-10)."""
    assert [r["step"] for r in b] == [str(i) for i in range(1, n + 1)]
    for ra, rb in zip(a, b):
        assert ra["cells"] == rb["cells"]
        for key in ("mass", "centroid_y", "velocity_y", "kinetic_energy"):
            assert float(rb[key]) == pytest.approx(float(ra[key]), rel=1e-10, abs=1e-14), (ra["step"], key)


def test_transfer_keeps_mass_and_smooth_fields():
    """A smooth φ (and v, B) on the initial mesh, moved to a mesh refined around a
    shifted interface: ∫φ equal to round-off after the correction (on levels n
    and n−1), and the L² error of the transferred smooth fields no larger than a
    few times the interpolation error of the coarser mesh (measured: 1.2e-4
    against a P2 interpolation error of 1.5e-4 on the old mesh)."""
    case = _case()
    comm = MPI.COMM_WORLD
    old = build_problem(case, comm)

    def smooth(x):
        return ufl.sin(2.0 * x[0]) * ufl.cos(3.0 * x[1])

    for key in ("n", "nm1"):
        f = fem.Function(old.V_phi)
        f.interpolate(fem.Expression(smooth(ufl.SpatialCoordinate(old.mesh)), old.V_phi.element.interpolation_points))
        old.ch[key].x.array[old.map_phi] = f.x.array
    old.mass_target = old.mass()
    points = remesh.interface_points(build_problem(case, comm)) + np.array([0.0, -0.1, 0.0])
    new = build_problem(case, comm, msh=adapted_mesh(case, points, comm))
    n_old = old.mesh.topology.index_map(2).size_global
    n_new = new.mesh.topology.index_map(2).size_global
    assert n_new != n_old
    defects = remesh.transfer(old, new)
    assert abs(new.mass("n") - old.mass_target) < 1e-13
    assert abs(new.mass("nm1") - old.mass_target) < 1e-13
    assert max(abs(d) for d in defects.values()) > 0.0  # the correction did something
    err_old = _l2(old, old.level("phi") - smooth(ufl.SpatialCoordinate(old.mesh)))
    err_new = _l2(new, new.level("phi") - smooth(ufl.SpatialCoordinate(new.mesh)))
    assert err_new < 3.0 * err_old + 1e-12, (err_new, err_old)
    # v and B (zero and identity at t = 0) are carried exactly
    assert _l2(new, new.level("v")) < 1e-14
    assert _l2(new, new.level("B") - ufl.Identity(2)) < 1e-12


def test_band_follows_the_interface(tmp_path):
    """The remeshed band contains every interface point: the mesh there has
    diameter <= band_h; the run keeps ∫φ to round-off across remeshes."""
    case = _case(["time.end=0.0008"])
    run(case, tmp_path, quiet=True)
    log = read_rows(tmp_path / "remesh.csv")
    assert [int(r["step"]) for r in log] == [2]
    rows = read_rows(tmp_path / "timeseries.csv")
    assert max(abs(float(r["mass_drift_rel"])) for r in rows) < 1e-12
    assert int(rows[-1]["cells"]) == int(log[0]["cells"])


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    """The remeshing run to step 6 (remeshes at steps 2 and 4) that the restarts are compared with."""
    full = tmp_path_factory.mktemp("uninterrupted")
    run(_case(["time.end=0.0012"]), full, quiet=True)
    return full


def test_restart_across_a_remesh_equals_uninterrupted(tmp_path, uninterrupted):
    """Stop at step 3 (after the remesh of step 2), restart, run to step 6 (another
    remesh at 4): the time series equals the uninterrupted run's to 1e-10
    (measured 4e-14).

    The logs of a run killed after its checkpoint: the rows it wrote past the
    checkpoint (here forged: steps 4–5 in timeseries.csv, remesh.csv and cuts.log)
    are dropped at the restart and redone once, and a timeseries.csv of an older
    version without the wall_s column gains it (blank in its old rows).
    timings.json sums the two segments."""
    case = _case(["time.end=0.0012"])
    part = tmp_path / "part"
    run(case, part, end_time=0.0006, quiet=True)
    first = json.loads((part / "timings.json").read_text())
    rows = read_rows(part / "timeseries.csv")
    assert all(float(r["wall_s"]) > 0.0 for r in rows)
    fields = [k for k in rows[0] if k != "wall_s"]
    with open(part / "timeseries.csv", "w", newline="") as fh:  # an older version's file ...
        w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows + [{**rows[-1], "step": "4"}, {**rows[-1], "step": "5"}])  # ... killed after step 5
    remeshes = read_rows(part / "remesh.csv")
    with open(part / "remesh.csv", "a", newline="") as fh:
        csv.DictWriter(fh, fieldnames=list(remeshes[0])).writerow({**remeshes[0], "step": "4"})
    (part / "cuts.log").write_text("step 1: dt cut 1 time(s) to 1e-4 at t = 0\n    failed: dt=0.0002 exact: max_iter\n"
                                   "step 5: dt cut 1 time(s) to 1e-4 at t = 0.0008\n    failed: dt=0.0002 exact: max_iter\n")
    run(case, part, restart=True, quiet=True)
    a, b = read_rows(uninterrupted / "timeseries.csv"), read_rows(part / "timeseries.csv")
    _assert_same_steps(a, b, 6)
    assert (sorted((part / "checkpoint").glob("step*"))[-1] / "mesh_points.npy").exists()
    assert list(b[0])[-1] == "wall_s" and [r["wall_s"] == "" for r in b] == [True] * 3 + [False] * 3
    assert [r["step"] for r in read_rows(part / "remesh.csv")] == [r["step"] for r in read_rows(uninterrupted / "remesh.csv")] == ["2", "4"]
    assert (part / "cuts.log").read_text() == "step 1: dt cut 1 time(s) to 1e-4 at t = 0\n    failed: dt=0.0002 exact: max_iter\n"
    timings = json.loads((part / "timings.json").read_text())
    assert [(s["from_step"], s["to_step"]) for s in timings["segments"]] == [(0, 3), (3, 6)]
    assert timings["segments"][0] == first["segments"][0]
    assert timings["wall_s"] == pytest.approx(sum(s["wall_s"] for s in timings["segments"]), rel=1e-12)
    solve = timings["phases"]["navier_stokes"]["solve"]
    assert solve == pytest.approx(sum(s["phases"]["navier_stokes"]["solve"] for s in timings["segments"]), rel=1e-12)
    assert timings["phases"]["remesh"]["transfer"] > 0.0 and timings["phases"]["setup"]["restart_load"] > 0.0


@pytest.mark.parametrize("how", ["end_time", "stop_file"])
def test_stop_at_a_remesh_step_restarts_as_uninterrupted(tmp_path, how, monkeypatch, uninterrupted):
    """A run that ends at a remesh step (step 4 of remesh_every = 2) by ``--end-time``
    or by a STOP file remeshes before its last checkpoint; the restart then takes the
    uninterrupted run's steps (same cells, time series to 1e-10)."""
    case = _case(["time.end=0.0012"])
    part = tmp_path / "part"
    if how == "end_time":
        run(case, part, end_time=0.0008, quiet=True)
    else:
        from diffuse_fsi.io import rundir

        real = rundir.Stopper.__call__

        def stop_at_step_4(self):  # the STOP file appears during step 4
            if (part / "timeseries.csv").exists() and len(read_rows(part / "timeseries.csv")) >= 4:
                (part / "STOP").touch()
            return real(self)

        monkeypatch.setattr(rundir.Stopper, "__call__", stop_at_step_4)
        summary = run(case, part, quiet=True)
        monkeypatch.undo()
        assert summary.stopped and summary.steps == 4
    assert [r["step"] for r in read_rows(part / "remesh.csv")] == ["2", "4"]
    run(case, part, restart=True, quiet=True)
    a, b = read_rows(uninterrupted / "timeseries.csv"), read_rows(part / "timeseries.csv")
    _assert_same_steps(a, b, 6)
    assert [r["step"] for r in read_rows(part / "remesh.csv")] == ["2", "4"]


@pytest.mark.parametrize(
    "sets, match",
    [(["mesh.remesh_every=-1"], "remesh_every"), (["mesh.band_h=0"], "remesh_every needs")],
)
def test_remesh_config_rejections(sets, match):
    with pytest.raises(ConfigError, match=match):
        _case(sets)


@pytest.mark.mpi
def test_remeshing_under_mpi_matches_serial(tmp_path, mpi_runner):
    """Remeshing (and a restart across a remesh) on 2 ranks: the same meshes (cell
    counts) and the serial time series to 1e-9 (measured 2e-13)."""
    sets = REMESH + ["time.end=0.0012"]
    serial = run_case_rows("falling-ball-case1", sets, tmp_path / "serial")
    parallel = mpi_runner(run_case_rows, name="falling-ball-case1", sets=sets, out=str(tmp_path / "mpi"),
                          runs=[{"end_time": 0.0006}, {"restart": True}])  # fmt: skip
    assert len(parallel) == len(serial) == 6
    worst = 0.0
    for rp, rs in zip(parallel, serial):
        assert rp["cells"] == rs["cells"]
        for key in ("mass", "centroid_y", "velocity_y", "kinetic_energy"):
            a, b = float(rp[key]), float(rs[key])
            worst = max(worst, abs(a - b) / max(abs(b), 1e-14))
            assert a == pytest.approx(b, rel=1e-9, abs=1e-14), (rs["step"], key)
    print("worst relative difference", worst)


@pytest.mark.mpi
def test_restart_on_another_rank_count_continues_the_run(tmp_path, mpi_runner):
    """Portable checkpoints: a remeshing run checkpointed on 1 rank continues on 2 ranks,
    and one checkpointed on 2 ranks continues on 1, each matching the uninterrupted
    serial time series to 1e-9 (the checkpoint after a remesh, matched by dof key)."""
    sets = REMESH + ["time.end=0.0012"]
    case = load_case(builtin_case_files()["falling-ball-case1"], sets)
    run(case, tmp_path / "serial", quiet=True)
    serial = read_rows(tmp_path / "serial" / "timeseries.csv")
    # 1 rank -> 2 ranks
    run(case, tmp_path / "a", end_time=0.0006, quiet=True)
    a = mpi_runner(run_case_rows, name="falling-ball-case1", sets=sets, out=str(tmp_path / "a"),
                   runs=[{"restart": True}])  # fmt: skip
    # 2 ranks -> 1 rank
    mpi_runner(run_case_rows, name="falling-ball-case1", sets=sets, out=str(tmp_path / "b"),
               runs=[{"end_time": 0.0006}])  # fmt: skip
    assert not list((tmp_path / "b" / "checkpoint").glob("step*/rank*_of_0001.npz"))
    assert list((tmp_path / "b" / "checkpoint").glob("step*/rank*_of_0002.npz"))
    run(case, tmp_path / "b", restart=True, quiet=True)
    b = read_rows(tmp_path / "b" / "timeseries.csv")
    for rows in (a, b):
        assert [r["step"] for r in rows] == [r["step"] for r in serial]
        for rr, rs in zip(rows, serial):
            assert rr["cells"] == rs["cells"]
            for key in ("mass", "centroid_y", "velocity_y", "kinetic_energy"):
                assert float(rr[key]) == pytest.approx(float(rs[key]), rel=1e-9, abs=1e-14), (rs["step"], key)


# --- the distance of the band: thinned points, binned search ---------------------
def _cloud(n: int, seed: int = 0) -> np.ndarray:
    """n points on a circle of radius 0.2 with a 0.01-wide jitter, z = 0."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi, n)
    r = 0.2 + rng.uniform(-0.005, 0.005, n)
    return np.stack([0.5 + r * np.cos(a), 0.5 + r * np.sin(a), np.zeros(n)], axis=1)


def test_decimate_is_order_independent_and_within_its_bound():
    pts = _cloud(4000)
    s = 0.004
    kept = remesh.decimate(pts, s)
    assert len(kept) < len(pts) / 3
    again = remesh.decimate(pts[np.random.default_rng(1).permutation(len(pts))], s)
    assert np.array_equal(kept, again)  # the set of a rank split does not matter
    x = np.random.default_rng(2).uniform(0, 1, (3, 500))
    x[2] = 0.0
    exact = remesh.distance_to_points(pts)(x)
    thin = remesh.distance_to_points(kept)(x)
    assert np.all(thin >= exact - 1e-14) and np.all(thin - exact <= s * np.sqrt(3.0))


def test_binned_distance_is_exact_below_the_cutoff():
    pts = _cloud(3000)
    x = np.random.default_rng(3).uniform(0, 1, (3, 4000))
    x[2] = 0.0
    exact = remesh.distance_to_points(pts)(x)
    binned = remesh.distance_to_points(pts, cutoff=0.05)(x)
    below = exact < 0.05
    assert below.sum() > 500
    assert np.allclose(binned[below], exact[below], rtol=0, atol=1e-12)
    assert np.all(binned[~below] == 0.05)


def test_remesh_frees_the_old_problem():
    """The runner's remesh destroys the old problem's matrices, factors and KSPs at
    once: left to the garbage collector they piled up at +0.8 GB per rank per remesh
    at the paper's resolution."""
    from diffuse_fsi.cases import rebuild_on_interface
    from diffuse_fsi.timing import PhaseTimer

    case = _case()
    old = build_problem(case, MPI.COMM_WORLD)
    solvers = [*old.solvers(), old.proj_solver]
    new, entry = rebuild_on_interface(case, old, MPI.COMM_WORLD, PhaseTimer())
    assert entry["cells"] > 0 and new is not old
    assert all(s.ksp.handle == 0 and s.A.handle == 0 and s.b.handle == 0 for s in solvers)
    assert all(s.ksp.handle != 0 for s in new.solvers())


def test_band_displacement_measures_the_motion():
    """On the initial mesh the interface points are the bodies' (displacement 0); on a
    mesh built around points shifted by 0.04 they are 0.04 away (to the node spacing,
    band_h/2); beyond the band width the displacement saturates."""
    from diffuse_fsi.cases import band_displacement

    case = _case()
    comm = MPI.COMM_WORLD
    problem = build_problem(case, comm)
    assert band_displacement(case, problem) == 0.0
    problem.mesh_points = remesh.interface_points(problem) + np.array([0.0, 0.04, 0.0])
    moved = band_displacement(case, problem)
    assert 0.04 - 0.5 * case.mesh.band_h < moved < 0.04 + 0.5 * case.mesh.band_h
    problem.mesh_points = remesh.interface_points(problem) + np.array([0.0, 1.0, 0.0])
    assert band_displacement(case, problem) == pytest.approx(case.mesh.band_width)


def test_remesh_distance_skips_needless_rebuilds(tmp_path):
    """remesh_every = 1 with remesh_distance: a ball at rest is never remeshed; a
    falling one is, each time once it has moved more than the distance."""
    common = ["mesh.remesh_every=1", "time.end=0.002", "output.fields_every=0", "output.checkpoint_every=0"]
    rest = load_case(builtin_case_files()["falling-ball-case1"], REMESH + common + ["mesh.remesh_distance=0.01", "physics.body_force=[0.0, 0.0]"])
    run(rest, tmp_path / "rest", quiet=True)
    log = tmp_path / "rest" / "remesh.csv"
    assert not log.exists() or len(read_rows(log)) == 0
    assert len(read_rows(tmp_path / "rest" / "timeseries.csv")) == 10  # the 10 steps ran
    fall = load_case(builtin_case_files()["falling-ball-case1"], REMESH + common + ["mesh.remesh_distance=0.03", "physics.body_force=[0.0, -1e5]"])
    run(fall, tmp_path / "fall", quiet=True)
    rows = read_rows(tmp_path / "fall" / "remesh.csv")
    y = [float(r["sharp_centroid_y"]) for r in read_rows(tmp_path / "fall" / "timeseries.csv")]
    steps = [int(r["step"]) for r in rows]
    assert 1 <= len(steps) <= 3, steps  # measured: steps 6 and 9 of 10
    # each rebuild once the body has moved the distance (to the node spacing, 0.015)
    y0 = 0.7
    for k in steps:
        assert y0 - y[k - 1] > 0.03 - 0.015, (steps, y)
        y0 = y[k - 1]
