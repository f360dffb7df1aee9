"""A mesh that follows the interface: rebuild the mesh refined in a band around
φ = 0, carry every time level the scheme needs to it, keep ∫φ exact
(docs/theory/remeshing.md).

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
parallel), then the mass correction (:meth:`FSIProblem.correct_mass`) restores
∫φ on both levels.
"""

from __future__ import annotations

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


def decimate(points: np.ndarray, spacing: float) -> np.ndarray:
    """One point per cell of a grid of ``spacing``: the lexicographically smallest, so
    the result depends on the point set only (not on its order, i.e. the rank count).
    The distance to the kept points exceeds the distance to all points by at most
    spacing·√3."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.size == 0 or spacing <= 0:
        return pts
    pts = pts[np.lexsort(pts.T[::-1])]
    keys = np.floor(pts / spacing).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return pts[np.sort(first)]


def distance_to_points(points: np.ndarray, chunk: int = 4096, cutoff: float = np.inf) -> Any:
    """x (3, M) -> distance (M,) to the nearest of ``points`` (N, 3): exact where it
    is below ``cutoff``, ``cutoff`` (a lower bound) elsewhere; exact everywhere if
    ``cutoff`` is infinite. With a finite cutoff the points are binned in a grid of
    that spacing and each x is compared with the points of its 3^d neighbouring bins
    only; the comparisons are |x|² − 2 x·p + |p|², in chunks."""
    pts = np.asarray(points, dtype=np.float64)

    def nearest(xt: np.ndarray, p: np.ndarray) -> np.ndarray:
        out = np.full(xt.shape[0], np.inf)
        if p.size == 0:
            return out
        p2 = (p * p).sum(axis=1)
        for i in range(0, xt.shape[0], chunk):
            block = xt[i : i + chunk]
            d2 = (block * block).sum(axis=1)[:, None] - 2.0 * (block @ p.T) + p2[None, :]
            out[i : i + chunk] = np.sqrt(np.clip(d2.min(axis=1), 0.0, None))
        return out

    if not np.isfinite(cutoff) or pts.size == 0:
        return lambda x: nearest(np.asarray(x, dtype=np.float64).T, pts)
    bins: dict[tuple[int, ...], list[int]] = {}
    for i, key in enumerate(map(tuple, np.floor(pts / cutoff).astype(np.int64))):
        bins.setdefault(key, []).append(i)
    offsets = np.array(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij")).reshape(3, -1).T

    def distance(x: np.ndarray) -> np.ndarray:
        xt = np.asarray(x, dtype=np.float64).T  # (M, 3)
        out = np.full(xt.shape[0], cutoff)
        keys = np.floor(xt / cutoff).astype(np.int64)
        uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
        order = np.argsort(inverse.ravel(), kind="stable")
        starts = np.searchsorted(inverse.ravel()[order], np.arange(len(uniq) + 1))
        for b, key in enumerate(uniq):
            near = [i for off in offsets for i in bins.get(tuple(key + off), ())]
            if near:
                idx = order[starts[b] : starts[b + 1]]
                out[idx] = np.minimum(nearest(xt[idx], pts[near]), cutoff)
        return out

    return distance


class _Interpolator:
    """Non-matching interpolation from ``V_from`` to ``V_to`` (another mesh); the
    point ownership data (the expensive part: locating the nodes of V_to in the old
    mesh) is computed once and reused for every time level (and, in :func:`transfer`,
    for every target space with the same interpolation points)."""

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
    # one set-up per set of interpolation points (P2: φ, m, v; P1: p, B), all on the old mesh
    made: dict[bytes, _Interpolator] = {}

    def interpolator(V_to: fem.FunctionSpace, V_from: fem.FunctionSpace) -> _Interpolator:
        key = V_to.element.interpolation_points.tobytes()
        if key not in made:
            made[key] = _Interpolator(V_to, V_from)
        return made[key]

    for group, map_name, space in fields:
        interpolate = interpolator(getattr(new, space), getattr(old, space))
        src = fem.Function(getattr(old, space))
        dst = fem.Function(getattr(new, space))
        for key in ("n", "nm1"):
            src.x.array[:] = getattr(old, group)[key].x.array[getattr(old, map_name)]
            src.x.scatter_forward()
            interpolate(dst, src)
            getattr(new, group)[key].x.array[getattr(new, map_name)] = dst.x.array
    if old.B_solver is not None:
        interpolate = interpolator(new.V_B, old.V_B)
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
