"""diffuse-fsi: fully Eulerian diffuse-interface fluid–structure interaction on DOLFINx.

The public Python API::

    import diffuse_fsi as dfsi

    case = dfsi.load_case("falling-ball-case1", ["physics.mu_F=1e-3"], preset="quick")
    summary = dfsi.run(case, "results/my-run")          # the whole run, as `diffuse-fsi run`

    problem = dfsi.build_problem(case)                  # or step by step, your own loop
    for info in dfsi.time_steps(problem, dt=case.time.dt, t_end=0.004,
                                control=case.subiterations):
        print(info.step, info.t, info.subiterations)

A case is a frozen :class:`Case` (TOML mirrored by dataclasses); change a value with
``dataclasses.replace`` or pass ``--set``-style overrides to :func:`load_case`.
This package imports ``mpi4py.MPI`` first (DOLFINx needs MPI initialised before it).

Importing it sets ``OPENBLAS_NUM_THREADS=1`` unless the environment sets it: NumPy's
OpenBLAS otherwise runs a thread per core in every MPI rank, and on 2 ranks of a
2-core machine the oversubscribed cores made the medium Case 1 twice as slow
(docs/parallel.md). A script that imports NumPy or DOLFINx first sets it itself.
"""

from __future__ import annotations

from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from mpi4py import MPI

from diffuse_fsi import _threads  # noqa: F401  (before anything loads NumPy's OpenBLAS)
from diffuse_fsi.config import Body, Case, ConfigError, Domain, MeshRefinement, Output, Time, Wall, dump_toml
from diffuse_fsi.drivers.run import NonFiniteStateError, RunSummary, run
from diffuse_fsi.parameters import (
    Discretisation,
    ParameterError,
    Physics,
    Stabilisation,
    SubIterationControl,
)
from diffuse_fsi.scheme import StepInfo, SubIterationError, time_steps

if TYPE_CHECKING:
    from diffuse_fsi.problem import FSIProblem

try:
    __version__ = metadata.version("diffuse-fsi")
except metadata.PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "Body", "Case", "ConfigError", "Discretisation", "Domain", "MeshRefinement", "NonFiniteStateError",
    "Output", "ParameterError", "Physics", "RunSummary", "Stabilisation", "StepInfo", "SubIterationControl",
    "SubIterationError", "Time", "Wall", "__version__", "build_problem", "builtin_cases", "dump_toml",
    "load_case", "run", "time_steps",
]  # fmt: skip


def load_case(source: str | Path | dict[str, Any], overrides: Sequence[str] = (), preset: str | None = None) -> Case:
    """Load and validate a case.

    Args:
        source: a built-in case name (see :func:`builtin_cases`), a path to a ``.toml``
            case file, or an already parsed dict of the same tables.
        overrides: ``"key=value"`` strings as for ``--set`` (dotted keys, TOML values),
            applied after the preset.
        preset: the name of a ``[presets.NAME]`` table of the case.

    Returns:
        The frozen, validated :class:`Case`. Every check runs here, before any mesh is
        built; a bad value raises :class:`ConfigError` naming the key.
    """
    from diffuse_fsi import config

    if isinstance(source, dict):
        return config.load_case(source, list(overrides), preset)
    from diffuse_fsi.cases import resolve_case_path

    return config.load_case(resolve_case_path(str(source)), list(overrides), preset)


def builtin_cases() -> dict[str, Path]:
    """The shipped case files: name -> path (copy one to start a new case)."""
    from diffuse_fsi.cases import builtin_case_files

    return builtin_case_files()


def build_problem(case: Case, comm: MPI.Comm = MPI.COMM_WORLD) -> FSIProblem:
    """The mesh, boundary conditions and initial data of ``case`` as a ready problem:
    the object :func:`time_steps` advances (its fields ``problem.ns``, ``problem.ch``,
    ``problem.B`` hold the time levels ``"n"`` and ``"nm1"`` — ``problem.B`` the square
    root b of B with ``physics.conformation = "sqrt"``, ``problem.conformation(level)``
    B itself; ``problem.mass()``, ``problem.mesh``). The mesh resolution check of
    ``diffuse-fsi run`` applies."""
    from diffuse_fsi.cases import build_problem as _build

    return _build(case, comm)
