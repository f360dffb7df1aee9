"""The example script runs as documented, and its notebook holds the same code."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "falling_ball.py"


def test_falling_ball_example_runs_and_the_ball_falls(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--out", str(tmp_path)], capture_output=True, text=True,
                          timeout=900, cwd=ROOT)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "velocity.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(tmp_path / "velocity.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == list(range(1, 21))
    vy = [float(r["velocity_y"]) for r in rows]
    # from rest the ball accelerates downwards at every step (regression value: the
    # quick preset with mu_F doubled, t = 0.006)
    assert all(b < a for a, b in zip(vy, vy[1:]))
    assert vy[-1] == pytest.approx(-3.9522, rel=2e-3)


def _code_cells(cells: list[str]) -> list[str]:
    return [c.strip() for c in cells if c.strip()]


def test_notebook_matches_the_script():
    """examples/falling_ball.ipynb is the script paired by jupytext (percent format):
    the same code cells in the same order."""
    nb = json.loads(SCRIPT.with_suffix(".ipynb").read_text())
    nb_code = _code_cells("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code")
    chunks = SCRIPT.read_text().split("# %%")
    script_code = _code_cells(c for c in chunks if not c.startswith(" [markdown]"))
    assert nb_code == script_code
