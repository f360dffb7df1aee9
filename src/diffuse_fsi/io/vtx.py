"""Read a run's VTX fields (``fields/*.bp``) back into numpy, for post-processing in
Python without ParaView.

The fields are written with ADIOS2 (BP4) by DOLFINx's ``VTXWriter``: per step the
node coordinates, the cell connectivity and the nodal values, one block per rank
(ghost nodes flagged). :func:`read_vtx` returns every step of one file with the
blocks joined and ghost nodes dropped; :func:`read_series` joins the files of one
field group in time order (a remeshing run starts a new file on each mesh,
``velocity_mesh0000040.bp``; a restart one from its step, ``velocity_from0000100.bp``).

Needs the ``adios2`` package (``pip install 'diffuse-fsi[post]'``)::

    from diffuse_fsi.io.vtx import read_series
    for step in read_series("results/falling-ball-case1-quick/fields", "velocity"):
        speed = np.linalg.norm(step.values["v"], axis=1)
        print(step.t, speed.max())
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: the mesh data of a VTX file; every other variable is a field
_MESH_VARIABLES = {"NumberOfEntities", "NumberOfNodes", "connectivity", "geometry", "step", "types",
                   "vtkGhostType", "vtkOriginalPointIds"}  # fmt: skip


@dataclass
class VTXStep:
    """One output time: ``points`` (N × 3 node coordinates) and ``values``
    (name → N × k nodal values; vectors and tensors by component)."""

    t: float
    points: np.ndarray
    values: dict[str, np.ndarray] = field(default_factory=dict)


def _blocks(reader: Any, name: str, step: int) -> list[np.ndarray]:
    info = reader.all_blocks_info(name)[step]
    return [np.asarray(reader.read(name, block_id=b, step_selection=[step, 1])) for b in range(len(info))]


def read_vtx(path: str | Path) -> list[VTXStep]:
    """Every step of the VTX file ``path`` (a ``.bp`` directory)."""
    import adios2

    out = []
    with adios2.FileReader(str(path)) as reader:
        names = sorted(set(reader.available_variables()) - _MESH_VARIABLES)
        steps = int(reader.available_variables()["step"]["AvailableStepsCount"])
        for s in range(steps):
            t = float(np.asarray(reader.read("step", step_selection=[s, 1])).ravel()[0])
            ghost = _blocks(reader, "vtkGhostType", s)
            keep = [np.asarray(g).ravel() == 0 for g in ghost]
            points = np.concatenate([x.reshape(-1, 3)[k] for x, k in zip(_blocks(reader, "geometry", s), keep)])
            values = {}
            for name in names:
                parts = [v.reshape(len(k), -1)[k] for v, k in zip(_blocks(reader, name, s), keep)]
                values[name] = np.concatenate(parts)
            out.append(VTXStep(t, points, values))
    return out


def read_series(fields_dir: str | Path, group: str) -> list[VTXStep]:
    """The steps of one field group (``velocity``, ``pressure``, ``phase``,
    ``cauchy_green``) over all the run's files, by time; a step written twice (the
    first step of a file that continues another) is kept once."""
    files = sorted(Path(fields_dir).glob(f"{group}*.bp"))
    if not files:
        raise FileNotFoundError(f"no {group}*.bp in {fields_dir}")
    steps = {}
    for f in files:
        for st in read_vtx(f):
            steps.setdefault(st.t, st)
    return [steps[t] for t in sorted(steps)]
