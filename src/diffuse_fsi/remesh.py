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


class _Interpolator:
    """Non-matching interpolation from ``V_from`` to ``V_to`` (another mesh); the
    point ownership data (the expensive part: locating the nodes of V_to in the old
    mesh) is computed once and reused for every time level."""

    def __init__(self, V_to: fem.FunctionSpace, V_from: fem.FunctionSpace) -> None:
        tdim = V_to.mesh.topology.dim
        imap = V_to.mesh.topology.index_map(tdim)
        self.cells = np.arange(imap.size_local + imap.num_ghosts, dtype=np.int32)
        self.data = fem.create_interpolation_data(V_to, V_from, self.cells, padding=1e-11)

    def __call__(self, dst: fem.Function, src: fem.Function) -> None:
        dst.interpolate_nonmatching(src, self.cells, self.data)
        dst.x.scatter_forward()


def transfer(old: Any, new: Any) -> dict[str, float]:
    """Carry levels n and n−1 of every field from problem ``old`` to problem ``new``
    (on another mesh), restore ∫φ on both levels, copy the scheme's state.

    Returns the ∫φ defect of the bare interpolation (before the correction) per level.
    """
    # (mixed group, dof map of the sub-field, collapsed space of the sub-field)
    fields = [("ch", "map_phi", "V_phi"), ("ch", "map_m", "V_m"), ("ns", "map_v", "V_v"), ("ns", "map_p", "V_p")]
    defects = {}
    for group, map_name, space in fields:
        interpolate = _Interpolator(getattr(new, space), getattr(old, space))
        src = fem.Function(getattr(old, space))
        dst = fem.Function(getattr(new, space))
        for key in ("n", "nm1"):
            src.x.array[:] = getattr(old, group)[key].x.array[getattr(old, map_name)]
            src.x.scatter_forward()
            interpolate(dst, src)
            getattr(new, group)[key].x.array[getattr(new, map_name)] = dst.x.array
    if old.B_solver is not None:
        interpolate = _Interpolator(new.V_B, old.V_B)
        for key in ("n", "nm1"):
            interpolate(new.B[key], old.B[key])
    for levels in (new.ch, new.ns, new.B):
        for key in ("n", "nm1"):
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
