"""Point evaluation of finite element functions (probes), MPI-safe.

Every rank locates the points in its *owned* cells (``bb_tree`` ->
``compute_collisions_points`` -> ``compute_colliding_cells``) and evaluates
there; the values are then combined over the ranks, a point found by several
ranks (on a partition boundary) taking the value of the lowest such rank. All
ranks return the same array. A point outside the mesh is an error.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from mpi4py import MPI


def evaluate(u: Any, points: np.ndarray, *, padding: float = 1e-10) -> np.ndarray:
    """Values of the ``dolfinx.fem.Function`` ``u`` at ``points``.

    ``points`` has shape (N, gdim) or (N, 3); the result has shape (N, value_size)
    and is the same on every rank of ``u``'s mesh communicator (collective call).
    """
    import dolfinx.geometry as geometry

    msh = u.function_space.mesh
    comm = msh.comm
    pts = np.asarray(points, dtype=msh.geometry.x.dtype)
    if pts.ndim != 2:
        raise ValueError(f"points: expected shape (N, gdim), got {pts.shape}")
    if pts.shape[1] < 3:
        pts = np.hstack([pts, np.zeros((pts.shape[0], 3 - pts.shape[1]), dtype=pts.dtype)])
    pts = np.ascontiguousarray(pts)
    tdim = msh.topology.dim
    n_owned = msh.topology.index_map(tdim).size_local
    tree = geometry.bb_tree(msh, tdim, padding=padding, entities=np.arange(n_owned, dtype=np.int32))
    candidates = geometry.compute_collisions_points(tree, pts)
    colliding = geometry.compute_colliding_cells(msh, candidates, pts)
    cells = np.full(pts.shape[0], -1, dtype=np.int32)
    for i in range(pts.shape[0]):
        links = colliding.links(i)
        if len(links) > 0:
            cells[i] = links[0]
    found = cells >= 0
    value_size = u.function_space.value_size
    local = np.zeros((pts.shape[0], value_size), dtype=u.x.array.dtype)
    if found.any():
        local[found] = u.eval(pts[found], cells[found]).reshape(int(found.sum()), value_size)
    # the lowest rank that found a point owns it (buffer collectives: the
    # object-based comm.allreduce cannot take MPI.MIN of arrays)
    candidate = np.where(found, comm.rank, comm.size).astype(np.int32)
    owner = np.empty_like(candidate)
    comm.Allreduce(candidate, owner, op=MPI.MIN)
    mine = np.ascontiguousarray(np.where((owner == comm.rank)[:, None], local, 0.0))
    values = np.empty_like(mine)
    comm.Allreduce(mine, values, op=MPI.SUM)
    if np.any(owner == comm.size):  # the same on every rank: all raise
        missing = pts[owner == comm.size][:, : msh.geometry.dim]
        raise ValueError(f"points outside the mesh: {missing.tolist()}")
    return values
