"""A mesh that follows the interface (issue 5): rebuild the mesh refined in a band
around φ = 0, carry every time level the scheme needs to it, keep ∫φ exact.

The new mesh is always a refinement of the case's *base* mesh (the structured
mesh of ``[domain]`` plus any ``mesh.boxes``), refined by
:func:`diffuse_fsi.mesh.refine_band` to ``mesh.band_h`` where the distance to the
interface is below ``mesh.band_width``. The interface is represented by the
*interface points*: the coordinates of the φ nodes with |φⁿ| < 1/2 (within
≈ 0.78 ε of φ = 0), gathered on every rank. The distance of a point to the
interface is its distance to the nearest interface point, so the band is
accurate to about one node spacing — fine for a band of several ε.

The mesh is a deterministic function of (base mesh, interface points, rank
count); checkpoints store the points, so a restart rebuilds the same mesh.

Transfer (:func:`transfer`): levels n and n−1 of (φ, m), B and (v, p) are
interpolated node-wise onto the new spaces (``Function.interpolate_nonmatching``,
parallel), then the mass correction of SPEC §6.7 restores ∫φ on both levels.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import dolfinx.fem as fem
import numpy as np
from mpi4py import MPI

from diffuse_fsi import mesh as meshing

#: |φ| below which a φ node counts as an interface point (|d| ≲ 0.78 ε for tanh)
INTERFACE_LEVEL = 0.5


def interface_points(problem: Any, key: str = "n") -> np.ndarray:
    """Coordinates (N, 3) of the φ nodes with |φ| < 1/2, gathered on all ranks."""
    V = problem.V_phi
    n_owned = V.dofmap.index_map.size_local
    phi = problem.ch[key].x.array[problem.map_phi][:n_owned]
    x = V.tabulate_dof_coordinates()[:n_owned]
    local = x[np.abs(phi) < INTERFACE_LEVEL]
    gathered = problem.comm.allgather(local)
    return np.concatenate(gathered) if gathered else np.empty((0, 3))


def distance_to_points(points: np.ndarray, chunk: int = 2048) -> Any:
    """x (3, M) -> distance (M,) to the nearest of ``points`` (N, 3), brute force in chunks."""
    pts = np.asarray(points, dtype=np.float64)

    def distance(x: np.ndarray) -> np.ndarray:
        xt = np.asarray(x, dtype=np.float64).T  # (M, 3)
        out = np.full(xt.shape[0], np.inf)
        if pts.size == 0:
            return out
        for i in range(0, xt.shape[0], chunk):
            block = xt[i : i + chunk]
            d2 = ((block[:, None, :] - pts[None, :, :]) ** 2).sum(axis=2)
            out[i : i + chunk] = np.sqrt(d2.min(axis=1))
        return out

    return distance


def base_case(case: Any) -> Any:
    """The case without its initial-interface band (the base of every remesh)."""
    return dataclasses.replace(case, mesh=dataclasses.replace(case.mesh, band_h=0.0))


def adapted_mesh(case: Any, points: np.ndarray, comm: MPI.Comm) -> Any:
    """The base mesh refined to ``mesh.band_h`` within ``mesh.band_width`` of ``points``."""
    from diffuse_fsi.cases import build_mesh

    base = build_mesh(base_case(case), comm)
    m = case.mesh
    return meshing.refine_band(base, distance_to_points(points), m.band_width, m.band_h, max_rounds=m.max_rounds)


def _interpolate(dst: fem.Function, src: fem.Function) -> None:
    V_to = dst.function_space
    tdim = V_to.mesh.topology.dim
    n_cells = V_to.mesh.topology.index_map(tdim).size_local + V_to.mesh.topology.index_map(tdim).num_ghosts
    cells = np.arange(n_cells, dtype=np.int32)
    data = fem.create_interpolation_data(V_to, src.function_space, cells, padding=1e-11)
    dst.interpolate_nonmatching(src, cells, data)
    dst.x.scatter_forward()


def transfer(old: Any, new: Any) -> dict[str, float]:
    """Carry levels n and n−1 of every field from problem ``old`` to problem ``new``
    (on another mesh), restore ∫φ on both levels, copy the scheme's state.

    Returns the ∫φ defect of the bare interpolation (before the correction) per level.
    """
    sub = {"ch": [("map_phi", "V_phi"), ("map_m", "V_m")], "ns": [("map_v", "V_v"), ("map_p", "V_p")]}
    defects = {}
    for key in ("n", "nm1"):
        for group in ("ch", "ns"):
            for map_name, space in sub[group]:
                src = fem.Function(getattr(old, space))
                src.x.array[:] = getattr(old, group)[key].x.array[getattr(old, map_name)]
                src.x.scatter_forward()
                dst = fem.Function(getattr(new, space))
                _interpolate(dst, src)
                getattr(new, group)[key].x.array[getattr(new, map_name)] = dst.x.array
        if old.B_solver is not None:
            _interpolate(new.B[key], old.B[key])
        for levels in (new.ch, new.ns, new.B):
            levels[key].x.scatter_forward()
    for levels in (new.ch, new.ns, new.B):
        levels["prev"].x.array[:] = levels["n"].x.array
        levels["new"].x.array[:] = levels["n"].x.array
    new.dt_prev = old.dt_prev
    new.mass_target = old.mass_target
    if new.mass_target is not None:
        for key in ("n", "nm1"):
            defects[key] = new.mass(key) - new.mass_target
            new.correct_mass(key)
    return defects
