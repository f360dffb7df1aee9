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
interpolated node-wise onto the new spaces (the old fields evaluated at the new
Lagrange nodes, in parallel), then the mass correction
(:meth:`FSIProblem.correct_mass`) restores ∫φ on both levels.
"""

from __future__ import annotations

from typing import Any

import dolfinx.fem as fem
import dolfinx.geometry as geometry
import numpy as np
from mpi4py import MPI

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


#: absolute padding of the old cells' bounding boxes when the new nodes are located
PADDING = 1e-11


class NodeLocation:
    """Where the owned nodes of a Lagrange space on a new mesh lie in an old mesh, and
    the exchange that brings values at them to their owners.

    The owned nodes (one point per node, not per cell: a third of the points of
    ``fem.create_interpolation_data`` for P2 triangles, a sixth for P1) are located by
    :func:`dolfinx.geometry.determine_point_ownership`; each rank then evaluates the
    old fields at the points it was sent, in its own cells, and returns the values
    with one ``Alltoallv``. A located point set serves every space whose owned nodes
    are the same points (φ, m and v; p and B): :meth:`permutation` maps them.
    """

    def __init__(self, V_to: fem.FunctionSpace, mesh_from: Any) -> None:
        self.comm = V_to.mesh.comm
        self.x = owned_nodes(V_to)
        own = geometry.determine_point_ownership(mesh_from, self.x, PADDING)
        src = np.asarray(own.src_owner)
        lost = int(self.comm.allreduce(int(np.count_nonzero(src < 0)), op=MPI.SUM))
        if lost:
            raise RuntimeError(f"{lost} nodes of the new mesh lie outside the old one")
        size = self.comm.size
        #: the points this rank evaluates for others (and itself), and its cells there
        self.points = np.asarray(own.dest_points, dtype=np.float64).reshape(-1, 3)
        self.cells = np.asarray(own.dest_cells, dtype=np.int32)
        self.send_counts = np.bincount(np.asarray(own.dest_owner), minlength=size)
        self.recv_counts = np.bincount(src, minlength=size)
        # values arrive grouped by the evaluating rank, in the order the nodes were sent
        self.order = np.argsort(src, kind="stable")

    def permutation(self, V_to: fem.FunctionSpace) -> np.ndarray | None:
        """``perm`` with node ``perm[k]`` of ``V_to`` at located point k, or None (on
        every rank alike) if on some rank the owned nodes of ``V_to`` are other points."""
        x = owned_nodes(V_to)
        perm = None
        if x.shape == self.x.shape:
            if np.array_equal(x, self.x):
                perm = np.arange(len(x))
            else:
                mine, theirs = np.lexsort(self.x.T[::-1]), np.lexsort(x.T[::-1])
                if np.array_equal(x[theirs], self.x[mine]):
                    perm = np.empty(len(x), dtype=np.int64)
                    perm[mine] = theirs
        # a new location is collective: decide together
        return perm if self.comm.allreduce(perm is not None, op=MPI.LAND) else None

    def values(self, src: fem.Function) -> np.ndarray:
        """``src`` at the located points, shape (owned nodes, value size), in the
        order of the points."""
        width = int(np.prod(src.function_space.value_shape, dtype=int))
        local = src.eval(self.points, self.cells).reshape(len(self.points), width)
        out = np.empty((len(self.x), width), dtype=np.float64)
        self.comm.Alltoallv(
            [np.ascontiguousarray(local), (self.send_counts * width, None), MPI.DOUBLE],
            [out, (self.recv_counts * width, None), MPI.DOUBLE],
        )
        result = np.empty_like(out)
        result[self.order] = out
        return result


def owned_nodes(V: fem.FunctionSpace) -> np.ndarray:
    """The coordinates (n, 3) of the owned nodes of a Lagrange space."""
    return V.tabulate_dof_coordinates()[: V.dofmap.index_map.size_local]


def block_components(V: fem.FunctionSpace) -> np.ndarray:
    """For each component of a node's block of ``V``, its index in the flattened value
    (row-major): the identity, except for symmetric tensors, whose block holds
    d(d+1)/2 components of the d × d value."""
    bs, shape = V.dofmap.index_map_bs, tuple(V.value_shape)
    width = int(np.prod(shape, dtype=int))
    if bs == width:
        return np.arange(bs)
    # a field whose entry (i, j) is the code of the unordered pair {i, j}
    d = shape[0]
    code = np.array([[min(i, j) * d + max(i, j) for j in range(d)] for i in range(d)], dtype=np.float64)
    probe = fem.Function(V)
    probe.interpolate(lambda x: np.tile(code.reshape(-1, 1), (1, x.shape[1])))
    if probe.x.array.size < bs:  # no node on this rank: nothing to map
        return np.arange(bs)
    pairs = np.rint(probe.x.array[:bs]).astype(int)
    return (pairs // d) * d + pairs % d


class _Interpolator:
    """Nodal interpolation from ``V_from`` to ``V_to`` (Lagrange spaces, another mesh):
    the new owned nodes' values are the old field at their points (exact for the
    nodal interpolant), through a shared :class:`NodeLocation`."""

    def __init__(self, V_to: fem.FunctionSpace, location: NodeLocation, perm: np.ndarray) -> None:
        self.location, self.perm = location, perm
        self.bs = V_to.dofmap.index_map_bs
        self.components = block_components(V_to)

    def __call__(self, dst: fem.Function, src: fem.Function) -> None:
        values = self.location.values(src)[:, self.components]
        blocks = dst.x.array.reshape(-1, self.bs)
        blocks[self.perm] = values
        dst.x.scatter_forward()


def nodal_interpolator(V_to: fem.FunctionSpace, mesh_from: Any, located: list[NodeLocation]) -> _Interpolator:
    """The nodal interpolation onto ``V_to`` from ``mesh_from``, through a location in
    ``located`` on the same nodes, or a new one (appended)."""
    for location in located:
        perm = location.permutation(V_to)
        if perm is not None:
            return _Interpolator(V_to, location, perm)
    located.append(NodeLocation(V_to, mesh_from))
    return _Interpolator(V_to, located[-1], np.arange(len(located[-1].x)))


def transfer(old: Any, new: Any) -> dict[str, float]:
    """Carry levels n and n−1 of every field from problem ``old`` to problem ``new``
    (on another mesh), restore ∫φ on both levels, copy the scheme's state.

    Returns the ∫φ defect of the bare interpolation (before the correction) per level.
    """
    # (mixed group, dof map of the sub-field, collapsed space of the sub-field)
    fields = [("ch", "map_phi", "V_phi"), ("ch", "map_m", "V_m"), ("ns", "map_v", "V_v"), ("ns", "map_p", "V_p")]
    defects = {}
    # one location per set of owned nodes (P2: φ, m, v; P1: p, B), all in the old mesh
    located: list[NodeLocation] = []

    def interpolator(V_to: fem.FunctionSpace, V_from: fem.FunctionSpace) -> _Interpolator:
        return nodal_interpolator(V_to, V_from.mesh, located)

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
