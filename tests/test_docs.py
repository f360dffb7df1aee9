"""The documentation: the MkDocs site builds in strict mode (so a broken link, a
missing anchor or a page left out of the nav fails), and no tracked file points
users to a path outside the repository."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: references to files that exist only outside the repository (spelled in pieces, so that
#: this file does not match itself)
OUTSIDE = ("../" + "shared", "SPEC" + ".md", "SPEC" + " §")


def test_docs_build_strict(tmp_path: Path) -> None:
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    assert (tmp_path / "site" / "index.html").exists()


def test_no_reference_outside_the_repository() -> None:
    git = shutil.which("git")
    if git is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    args = [git, "grep", "-n", "-I", "-F"]
    for pattern in OUTSIDE:
        args += ["-e", pattern]
    args += ["--", ".", f":(exclude){Path(__file__).relative_to(ROOT).as_posix()}"]
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    # git grep: 0 = matches, 1 = none, > 1 = an error
    assert proc.returncode in (0, 1), proc.stderr
    hits = proc.stdout.strip()
    assert not hits, f"tracked files refer to paths outside the repository ({', '.join(OUTSIDE)}):\n{hits}"
