"""The ε-study command: metrics from a time series, and a tiny study end to end."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import pytest

from diffuse_fsi.drivers.study import common_window, contact_metrics, eps_convergence, format_convergence


def _rows(ts, ys, gaps, vys=None):
    vys = vys if vys is not None else [0.0] * len(ts)
    return [{"t": t, "centroid_y": y, "gap_bottom_interp": g, "velocity_y": v, "mass_drift_rel": 1e-15}
            for t, y, g, v in zip(ts, ys, gaps, vys)]  # fmt: skip


def test_contact_metrics_of_a_bounce():
    """Falls, touches at t = 3, bottoms out at t = 4, rebounds by 0.2, settles."""
    ts = [0, 1, 2, 3, 4, 5, 6, 7]
    ys = [1.0, 0.8, 0.5, 0.3, 0.25, 0.45, 0.35, 0.3]
    gaps = [0.8, 0.6, 0.3, 0.05, 0.01, 0.2, 0.1, 0.05]
    vys = [0.0, -0.25, -0.3, -0.1, 0.05, 0.1, -0.05, 0.0]
    m = contact_metrics(_rows(ts, ys, gaps, vys), h_contact=0.1)
    assert m["contact_time"] == 3
    assert m["max_fall_speed"] == 0.3 and m["max_fall_speed_time"] == 2
    assert m["reversal_time"] == 4  # v_y >= 0 first after the fastest fall
    assert m["min_gap"] == 0.01 and m["min_gap_time"] == 4
    assert m["lowest_centroid_y"] == 0.25 and m["lowest_time"] == 4
    assert m["rebound_height"] == pytest.approx(0.2)
    assert m["rebound_apex_y"] == 0.45 and m["rebound_apex_time"] == 5
    assert m["gap_reopening_after_contact"] == pytest.approx(0.1)
    assert m["final_centroid_y"] == 0.3


def test_sharp_area_drift_and_sweeps():
    """The largest |A/A₀ − 1| of the φ < 0 area and the mean sweeps of steps ≥ 1."""
    rows = _rows([0, 1, 2, 3], [1.0, 0.9, 0.8, 0.7], [0.8, 0.7, 0.6, 0.5])
    for r, a, k, n in zip(rows, [0.2, 0.199, 0.1996, 0.2002], [0, 1, 2, 3], [0, 4, 6, 8], strict=True):
        r.update(sharp_area=a, step=k, subiterations=n)
    m = contact_metrics(rows, h_contact=0.1)
    assert m["max_sharp_area_drift_rel"] == pytest.approx(0.005)
    assert m["sweeps_per_step"] == pytest.approx(6.0)
    assert contact_metrics(_rows([0, 1], [1.0, 0.9], [0.8, 0.7]), 0.1)["max_sharp_area_drift_rel"] is None


def test_contact_metrics_without_contact():
    m = contact_metrics(_rows([0, 1, 2], [1.0, 0.9, 0.7], [0.8, 0.7, 0.5]), h_contact=0.1)
    assert m["contact_time"] is None and m["gap_reopening_after_contact"] is None
    assert m["rebound_height"] == 0.0
    assert m["reversal_time"] is None  # at rest throughout: no fall, no reversal


def test_reversal_is_the_contact_when_a_film_keeps_the_gap_open():
    """The body stops and bounces 0.05 above the wall (a φ = 1 film): no gap contact at
    h = 0.02, but the reversal time and the smallest gap report it."""
    ts = [0, 1, 2, 3, 4]
    m = contact_metrics(_rows(ts, [1.0, 0.7, 0.45, 0.4, 0.42], [0.6, 0.3, 0.06, 0.05, 0.07],
                              [-0.1, -0.3, -0.1, 0.02, 0.01]), h_contact=0.02)  # fmt: skip
    assert m["contact_time"] is None
    assert m["reversal_time"] == 3 and m["min_gap"] == 0.05
    assert m["rebound_height"] == pytest.approx(0.02)


def test_eps_convergence_recovers_order_and_limit():
    """Q(ε) = Q₀ + C εᵖ on ε = 0.02, 0.01, 0.005 (given in another order): the changes per
    halving, the differences to the finest, the order p and the limit Q₀ exactly; an
    observable whose differences change sign has no order; a missing value is skipped."""
    def q(e, q0, c, p):
        return q0 + c * e**p

    table = [{"eps": e, "max_fall_speed": q(e, 25.0, -200.0, 1.0), "reversal_time": q(e, 0.037, 8.0, 2.0),
              "rebound_height": {0.02: 0.0, 0.01: 0.0103, 0.005: 0.0156}[e], "min_gap": None if e == 0.005 else e}
             for e in (0.01, 0.005, 0.02)]  # fmt: skip
    conv = {c["observable"]: c for c in eps_convergence(table, ["max_fall_speed", "reversal_time", "rebound_height", "min_gap"])}
    fall = conv["max_fall_speed"]
    assert fall["eps"] == [0.02, 0.01, 0.005]
    assert fall["changes"] == pytest.approx([(23.0 - 21.0) / 21.0, (24.0 - 23.0) / 23.0])
    assert fall["to_finest"] == pytest.approx([(21.0 - 24.0) / 24.0, (23.0 - 24.0) / 24.0, 0.0])
    assert fall["order"] == pytest.approx(1.0) and fall["limit"] == pytest.approx(25.0)
    rev = conv["reversal_time"]
    assert rev["order"] == pytest.approx(2.0) and rev["limit"] == pytest.approx(0.037)
    rise = conv["rebound_height"]  # grows by 0.0103, then by 0.0053: order 0.96, limit 0.0213
    assert rise["changes"][0] is None and rise["changes"][1] == pytest.approx(0.0053 / 0.0103)
    assert rise["order"] == pytest.approx(math.log2(0.0103 / 0.0053))
    assert conv["min_gap"]["eps"] == [0.02, 0.01] and conv["min_gap"]["order"] is None
    bounce = eps_convergence([{"eps": 0.02, "q": 1.0}, {"eps": 0.01, "q": 2.0}, {"eps": 0.005, "q": 1.5}], ["q"])[0]
    assert bounce["order"] is None and bounce["limit"] is None
    text = format_convergence(eps_convergence(table, ["max_fall_speed"]))
    assert "21 / 23 / 24" in text and "+9.5 %, +4.3 %" in text and "order 1.00, limit 25" in text


def test_members_are_compared_over_the_time_all_ran(tmp_path):
    """A member stopped at t = 2 is compared with one that ran to t = 4 over t <= 2: the
    other's lowest point, rebound and final state up to t = 2, not at its end."""
    table = []
    for name, n, eps in (("full", 5, 0.02), ("part", 3, 0.01)):
        rows = _rows([0, 1, 2, 3, 4][:n], [1.0, 0.5, 0.6, 0.2, 0.3][:n], [0.8, 0.3, 0.4, 0.05, 0.1][:n],
                     [0.0, -0.5, 0.1, -0.4, 0.0][:n])  # fmt: skip
        (tmp_path / name).mkdir()
        with open(tmp_path / name / "timeseries.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        table.append({"eps": eps, "h_contact": 0.01, "dir": str(tmp_path / name), **contact_metrics(rows, 0.01)})
    assert table[0]["lowest_centroid_y"] == 0.2 and table[0]["final_centroid_y"] == 0.3
    full, part = common_window(table)
    assert full["t_end"] == part["t_end"] == 2
    assert full["lowest_centroid_y"] == 0.5 and full["rebound_height"] == pytest.approx(0.1)
    assert full["final_centroid_y"] == 0.6 and part == table[1]


def test_study_cli_end_to_end(tmp_path):
    """Two ε on a coarse mesh, two steps each: a table row per ε, the mesh scaled with ε."""
    out = tmp_path / "study"
    sets = ["domain.cells=[12, 12]", "mesh.band_h=0", "mesh.remesh_every=0", "time.dt=2e-4",
            "output.fields=false", "output.figures=false", "output.snapshots=[]", "output.checkpoint_every=0"]  # fmt: skip
    cmd = [sys.executable, "-m", "diffuse_fsi.cli", "study", "falling-ball-case1", "--eps", "0.12,0.09",
           "--scale", "mesh.band_width=2.0", "--end-time", "0.0004", "--out", str(out), "--quiet"]  # fmt: skip
    for s in sets:
        cmd += ["--set", s]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    table = json.loads((out / "study.json").read_text())
    assert [row["eps"] for row in table] == [0.12, 0.09]
    assert all(row["status"] == "finished" and row["t_end"] == pytest.approx(0.0004) for row in table)
    for row in table:
        with open(f"{row['dir']}/case.toml") as fh:
            text = fh.read()
        assert f"band_width = {2.0 * row['eps']!r}" in text
    assert (out / "study.png").exists()
    conv = json.loads((out / "eps_convergence.json").read_text())
    assert conv["t_window"] == pytest.approx(0.0004)
    fall = next(c for c in conv["observables"] if c["observable"] == "max_fall_speed")
    assert fall["values"] == [row["max_fall_speed"] for row in table] and len(fall["changes"]) == 1
    assert "max_fall_speed:" in proc.stdout
    with open(out / "study.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 2
    # the same table from the run directories (listed in another order), as for runs
    # continued by hand: the same metrics; short of time.end, so "stopped"
    tab = subprocess.run([sys.executable, "-m", "diffuse_fsi.cli", "tabulate", table[1]["dir"], table[0]["dir"],
                          "--out", str(tmp_path / "tab")], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert tab.returncode == 0, tab.stderr[-2000:]
    again = json.loads((tmp_path / "tab" / "study.json").read_text())
    assert [row["eps"] for row in again] == [0.12, 0.09]
    for a, b in zip(again, table):
        assert a["status"] == "stopped at t = 0.0004"
        assert {k: v for k, v in a.items() if k != "status"} == {k: v for k, v in b.items() if k != "status"}
    missing = subprocess.run([sys.executable, "-m", "diffuse_fsi.cli", "tabulate", str(tmp_path), "--out", str(out)],
                             capture_output=True, text=True, timeout=120)  # fmt: skip
    assert missing.returncode == 2 and "not a run directory" in missing.stderr
    # bad input: one line, exit 2
    bad = subprocess.run([sys.executable, "-m", "diffuse_fsi.cli", "study", "falling-ball-case1", "--eps", "0.1,-1"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert bad.returncode == 2 and "--eps" in bad.stderr
