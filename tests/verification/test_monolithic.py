"""The monolithic baseline (Newton on the coupled half-step system) solves the
same discrete equations as the converged partitioned scheme: on Example 1 the
errors agree far inside the issue's 1 % (measured ≤ 4e-8 relative at levels 1 and
3; the difference is the sub-iteration tolerance 1e-8)."""

from __future__ import annotations

import pytest
from mpi4py import MPI

from diffuse_fsi.config import ConfigError, load_case
from diffuse_fsi.cases import builtin_case_files
from diffuse_fsi.mms import run_level


@pytest.mark.parametrize("name", ["mms-case1", "mms-case2"])
def test_monolithic_matches_partitioned_errors(name):
    case = load_case(builtin_case_files()[name])
    part = run_level(case, 1, MPI.COMM_SELF)
    mono = run_level(load_case(builtin_case_files()[name], ["numerics.scheme=monolithic"]), 1, MPI.COMM_SELF)
    for key in ("e_v", "e_B", "e_phi"):
        a, b = getattr(part, key), getattr(mono, key)
        assert b == pytest.approx(a, rel=1e-6), key
    assert mono.statuses == {"converged": mono.steps}
    assert mono.subiterations_mean == 1.0  # one Newton solve per half step


def test_monolithic_rejects_stabilisation():
    with pytest.raises(ConfigError, match="monolithic"):
        load_case(builtin_case_files()["falling-ball-case1"], ["numerics.scheme=monolithic"])
    with pytest.raises(ConfigError, match="numerics.scheme"):
        load_case(builtin_case_files()["falling-ball-case1"], ["numerics.scheme=newton"])
