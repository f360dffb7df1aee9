"""Meshes of boxes, wall tags and refinement around the diffuse interface.

The diffuse interface has width ~ε, and the model error decreases with ε only
if the mesh resolves it (docs/theory/remeshing.md): a uniform mesh fine enough for the
paper's ε = 2.5e−3 is far too expensive, so meshes are refined *locally*,
around the zero level set of a signed distance (:func:`refine_band`) or over
axis-aligned boxes such as the path of a falling body (:func:`refine_boxes`).
:func:`check_resolves` is the input check that rejects a mesh which cannot
resolve ε.

Conventions
-----------
* Marker and distance callables receive points ``x`` of shape ``(3, N)`` (the
  DOLFINx convention; the third row is 0 for a 2D mesh) and return an array of
  shape ``(N,)``.
* A cell's *size* ``h`` is its diameter, the largest distance between two of
  its vertices (``dolfinx.mesh.Mesh.h``, the same as ``ufl.CellDiameter`` for
  affine simplices). On a structured triangulation with square side ``s`` it is
  ``√2 s`` for the "right"/"left"/"union-jack" patterns and ``s`` for "crossed";
  ``measure="min_edge"`` gives ``s`` for the first three and ``s/√2`` for
  "crossed".
* Everything is collective under MPI: functions that return a global number
  reduce over the communicator, arrays are process-local (owned cells unless
  stated otherwise).
* Refinement is DOLFINx's Plaza algorithm on marked edges. Under MPI the
  refined mesh is repartitioned after each round (``redistribute=True``, the
  default) so that the cells stay balanced over the processes.

(~600 lines: the mesh constructors, the two refinements, the wall tags and the
resolution check share the conventions above; each function is short.)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from mpi4py import MPI

import dolfinx.mesh as dmesh

__all__ = [
    "DIAGONALS",
    "WALLS_2D",
    "WALLS_3D",
    "WALL_TAGS",
    "MeshError",
    "ball_distance",
    "box",
    "box_distance",
    "cell_sizes",
    "check_resolves",
    "min_cell_size",
    "num_cells_global",
    "read_gmsh",
    "rectangle",
    "refine_band",
    "refine_boxes",
    "refine_where",
    "tag_walls",
    "wall_facets",
]

WALLS_2D: tuple[str, ...] = ("left", "right", "bottom", "top")
"""Walls of a rectangle: x min, x max, y min, y max."""
WALLS_3D: tuple[str, ...] = WALLS_2D + ("front", "back")
"""Walls of a box: as :data:`WALLS_2D`, then z min ("front"), z max ("back")."""
WALL_TAGS: dict[str, int] = {name: i + 1 for i, name in enumerate(WALLS_3D)}
"""Facet tag of each wall: left 1, right 2, bottom 3, top 4, front 5, back 6."""

DIAGONALS: dict[str, dmesh.DiagonalType] = {
    "right": dmesh.DiagonalType.right,
    "left": dmesh.DiagonalType.left,
    "crossed": dmesh.DiagonalType.crossed,
    # Checked by tests/unit/test_mesh.py: with ``left_right`` the square (i, j)
    # has the "/" diagonal when i + j is even and "\" when odd, so every 2x2
    # block of squares starting at even (i, j) has its four diagonals meeting
    # at the block centre (the Union Jack). ``right_left`` is the same
    # checkerboard with the opposite parity (the 2x2 blocks at even (i, j) then
    # form diamonds; the union jacks are offset by one square).
    "union-jack": dmesh.DiagonalType.left_right,
}
"""Triangulation patterns of :func:`rectangle` and the DOLFINx diagonal of each."""

Marker = Callable[[np.ndarray], np.ndarray]
Point = Sequence[float]
Measure = Literal["diameter", "min_edge"]


class MeshError(ValueError):
    """Bad mesh input, or a mesh unfit for the problem; the message says which."""


# --------------------------------------------------------------------------- #
# Input checks
# --------------------------------------------------------------------------- #
def _check_bounds(lower: Point, upper: Point, dim: int) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(lower, dtype=np.float64)
    up = np.asarray(upper, dtype=np.float64)
    if lo.shape != (dim,) or up.shape != (dim,):
        raise MeshError(f"lower and upper must have {dim} coordinates, got {tuple(lower)!r}, {tuple(upper)!r}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(up))):
        raise MeshError(f"lower and upper must be finite, got {tuple(lower)!r}, {tuple(upper)!r}")
    bad = [i for i in range(dim) if not up[i] > lo[i]]
    if bad:
        axis = "xyz"[bad[0]]
        raise MeshError(
            f"upper must exceed lower in every coordinate; in {axis}: "
            f"lower = {lo[bad[0]]!r}, upper = {up[bad[0]]!r}"
        )
    return lo, up


def _check_cells(cells: Sequence[int], dim: int) -> list[int]:
    if len(cells) != dim:
        raise MeshError(f"cells must have {dim} entries, got {tuple(cells)!r}")
    out = []
    for i, n in enumerate(cells):
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise MeshError(f"cell counts must be positive integers; cells[{i}] = {n!r}")
        out.append(int(n))
    return out


def _check_positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not np.isfinite(value) or not value > 0:
        raise MeshError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def _check_simplex(mesh: dmesh.Mesh) -> None:
    ct = mesh.topology.cell_type
    if ct not in (dmesh.CellType.interval, dmesh.CellType.triangle, dmesh.CellType.tetrahedron):
        raise MeshError(f"refinement needs a simplex mesh (interval/triangle/tetrahedron), got {ct.name}")


# --------------------------------------------------------------------------- #
# Construction
# --------------------------------------------------------------------------- #
def rectangle(
    comm: MPI.Comm,
    lower: tuple[float, float],
    upper: tuple[float, float],
    cells: tuple[int, int],
    diagonal: str = "right",
) -> dmesh.Mesh:
    """Structured triangle mesh of ``[lower, upper]`` with ``cells`` squares a side.

    Args:
        comm: MPI communicator.
        lower: ``(x0, y0)``, lower-left corner.
        upper: ``(x1, y1)``, upper-right corner.
        cells: ``(n_x, n_y)``, number of (rectangular) squares in x and y.
        diagonal: how each square is split (see :data:`DIAGONALS`):
            ``"right"`` — the "/" diagonal, 2 triangles;
            ``"left"`` — the "\\" diagonal, 2 triangles;
            ``"crossed"`` — both diagonals and a centre vertex, 4 triangles;
            ``"union-jack"`` — alternating "/" and "\\" in a checkerboard
            (DOLFINx ``DiagonalType.left_right``), 2 triangles, every 2x2 block of
            squares from the lower-left corner forms a Union Jack (the paper's
            criss-cross mesh). With even ``n_x``, ``n_y`` the domain's own
            diagonals are mesh lines.

    Returns:
        The mesh: ``2 n_x n_y`` triangles, ``4 n_x n_y`` for ``"crossed"``.

    Raises:
        MeshError: upper <= lower, non-positive cell counts or unknown diagonal.
    """
    lo, up = _check_bounds(lower, upper, 2)
    n = _check_cells(cells, 2)
    if diagonal not in DIAGONALS:
        raise MeshError(f"unknown diagonal {diagonal!r}; choose one of {sorted(DIAGONALS)}")
    return dmesh.create_rectangle(
        comm, [lo, up], n, cell_type=dmesh.CellType.triangle, diagonal=DIAGONALS[diagonal]
    )


def box(
    comm: MPI.Comm,
    lower: tuple[float, float, float],
    upper: tuple[float, float, float],
    cells: tuple[int, int, int],
) -> dmesh.Mesh:
    """Structured tetrahedral mesh of ``[lower, upper]``: 6 tetrahedra per hexahedron.

    Raises:
        MeshError: upper <= lower or non-positive cell counts.
    """
    lo, up = _check_bounds(lower, upper, 3)
    n = _check_cells(cells, 3)
    return dmesh.create_box(comm, [lo, up], n, cell_type=dmesh.CellType.tetrahedron)


def read_gmsh(
    path: str | Path, comm: MPI.Comm, gdim: int, rank: int = 0
) -> tuple[dmesh.Mesh, dmesh.MeshTags | None, dmesh.MeshTags | None]:
    """Read a Gmsh ``.msh`` file with :func:`dolfinx.io.gmsh.read_from_msh`.

    The file is read on ``rank`` and the mesh distributed over ``comm``. Cell and
    facet tags are the file's physical groups (``None`` if it has none).

    Note:
        DOLFINx 0.11 reads ``.msh`` files only through the ``gmsh`` Python module,
        which is not a dependency of this package.

    Raises:
        FileNotFoundError: ``path`` does not exist (checked on ``rank``).
        ImportError: the ``gmsh`` Python module is not installed.
        MeshError: ``gdim`` is not 1, 2 or 3.
    """
    if gdim not in (1, 2, 3):
        raise MeshError(f"gdim must be 1, 2 or 3, got {gdim!r}")
    path = Path(path)
    exists = comm.bcast(path.is_file() if comm.rank == rank else None, root=rank)
    if not exists:
        raise FileNotFoundError(f"Gmsh file not found: {path}")
    try:
        import gmsh  # noqa: F401
    except ImportError as err:
        raise ImportError(
            "read_gmsh needs the 'gmsh' Python package (DOLFINx 0.11 reads .msh files "
            "through it), and it is not installed; install it (pip install gmsh) or "
            "build the mesh with rectangle()/box()",
            name="gmsh",
        ) from err
    from dolfinx.io import gmsh as dgmsh

    data = dgmsh.read_from_msh(path, comm, rank=rank, gdim=gdim)
    return data.mesh, data.cell_tags, data.facet_tags


# --------------------------------------------------------------------------- #
# Sizes
# --------------------------------------------------------------------------- #
def _num_owned_cells(mesh: dmesh.Mesh) -> int:
    return mesh.topology.index_map(mesh.topology.dim).size_local


def num_cells_global(mesh: dmesh.Mesh) -> int:
    """Number of cells of the mesh over all processes."""
    return int(mesh.topology.index_map(mesh.topology.dim).size_global)


def cell_sizes(mesh: dmesh.Mesh, measure: Measure = "diameter", include_ghosts: bool = False) -> np.ndarray:
    """Size of each local cell, in local cell order.

    Args:
        mesh: the mesh.
        measure: ``"diameter"`` (largest vertex distance, the default and the
            measure refinement targets use) or ``"min_edge"`` (shortest edge).
        include_ghosts: include the ghost cells after the owned ones.
    """
    tdim = mesh.topology.dim
    imap = mesh.topology.index_map(tdim)
    n = imap.size_local + (imap.num_ghosts if include_ghosts else 0)
    cells = np.arange(n, dtype=np.int32)
    if measure == "diameter":
        return np.asarray(mesh.h(tdim, cells), dtype=np.float64)
    if measure == "min_edge":
        if tdim == 1:
            return np.asarray(mesh.h(1, cells), dtype=np.float64)
        mesh.topology.create_entities(1)
        mesh.topology.create_connectivity(tdim, 1)
        mesh.topology.create_connectivity(1, tdim)  # Mesh.h(1, ...) needs edge -> cell
        c2e = mesh.topology.connectivity(tdim, 1)
        nedges = mesh.topology.index_map(1)
        lengths = np.asarray(
            mesh.h(1, np.arange(nedges.size_local + nedges.num_ghosts, dtype=np.int32)), dtype=np.float64
        )
        per_cell = np.diff(c2e.offsets)[0] if n > 0 else 1
        edges = c2e.array[: n * per_cell].reshape(n, per_cell)
        return lengths[edges].min(axis=1)
    raise MeshError(f"unknown measure {measure!r}; choose 'diameter' or 'min_edge'")


def min_cell_size(mesh: dmesh.Mesh, measure: Measure = "diameter") -> float:
    """Smallest cell size over all processes (see :func:`cell_sizes`)."""
    h = cell_sizes(mesh, measure)
    local = float(h.min()) if h.size else np.inf
    return float(mesh.comm.allreduce(local, op=MPI.MIN))


def _midpoints(mesh: dmesh.Mesh, n: int) -> np.ndarray:
    """Midpoints of the first ``n`` local cells, shape ``(3, n)``."""
    tdim = mesh.topology.dim
    return np.ascontiguousarray(dmesh.compute_midpoints(mesh, tdim, np.arange(n, dtype=np.int32)).T)


def _evaluate(fn: Marker, x: np.ndarray, what: str, dtype: type) -> np.ndarray:
    if x.shape[1] == 0:
        return np.zeros(0, dtype=dtype)
    value = np.asarray(fn(x))
    if value.shape != (x.shape[1],):
        raise MeshError(f"{what} must return an array of shape (N,) for x of shape (3, N); got {value.shape}")
    return value.astype(dtype, copy=False)


# --------------------------------------------------------------------------- #
# Refinement
# --------------------------------------------------------------------------- #
def _refine_cells(mesh: dmesh.Mesh, cells: np.ndarray, redistribute: bool) -> dmesh.Mesh:
    """Plaza refinement of all edges of the given owned ``cells`` (collective).

    Marks on edges shared with other processes are exchanged by DOLFINx, so
    marking from owned cells only gives a conforming mesh in parallel.
    """
    tdim = mesh.topology.dim
    mesh.topology.create_entities(1)
    mesh.topology.create_connectivity(tdim, 1)
    edges = dmesh.compute_incident_entities(mesh.topology, cells.astype(np.int32), tdim, 1)
    if redistribute and mesh.comm.size > 1:
        partitioner = dmesh.create_cell_partitioner(dmesh.GhostMode.shared_facet, 2)
    else:
        # The default (identity) partitioner keeps children on the parent's
        # process and rebuilds the ghost layer.
        partitioner = dmesh.IdentityPartitionerPlaceholder()
    # RefinementOption.none raises "Identity partitioner relies on parent cell
    # computation" in DOLFINx 0.11, so ask for the parent cells (unused).
    refined, _, _ = dmesh.refine(mesh, edges, partitioner, option=dmesh.RefinementOption.parent_cell)
    return refined


def _any_global(comm: MPI.Comm, local: bool) -> bool:
    return bool(comm.allreduce(int(local), op=MPI.MAX))


def refine_where(
    mesh: dmesh.Mesh,
    marker: Marker,
    times: int = 1,
    mode: Literal["midpoint", "any_vertex"] = "midpoint",
    *,
    redistribute: bool = True,
) -> dmesh.Mesh:
    """Refine the cells selected by ``marker``, ``times`` rounds.

    In each round the cells whose midpoint (``mode="midpoint"``) or at least one
    vertex (``mode="any_vertex"``) satisfies ``marker`` have all their edges
    marked, and the mesh is refined by Plaza bisection (which also bisects some
    neighbouring cells to keep the mesh conforming). The marker is evaluated
    again on the refined mesh in the next round. A round in which no process
    marks a cell stops the loop.

    Args:
        mesh: simplex mesh.
        marker: ``x`` of shape ``(3, N)`` -> boolean array of shape ``(N,)``.
        times: number of rounds, >= 0.
        mode: ``"midpoint"`` or ``"any_vertex"``.
        redistribute: repartition the mesh over the processes after each round
            (graph partitioner, shared-facet ghosts; the default). With ``False``
            refined cells stay on their parent's process (DOLFINx's default), which
            unbalances the load when the refined region lies on few processes
            (measured: 292 / 4882 cells on 2 processes for the Example 2 ball).
            No effect in serial.

    Returns:
        The refined mesh (``mesh`` itself if ``times == 0`` or nothing is marked).
    """
    _check_simplex(mesh)
    if isinstance(times, bool) or int(times) != times or times < 0:
        raise MeshError(f"times must be a non-negative integer, got {times!r}")
    if mode not in ("midpoint", "any_vertex"):
        raise MeshError(f"unknown mode {mode!r}; choose 'midpoint' or 'any_vertex'")

    def select(mesh: dmesh.Mesh) -> np.ndarray:
        n = _num_owned_cells(mesh)
        if mode == "midpoint":
            return np.flatnonzero(_evaluate(marker, _midpoints(mesh, n), "marker", bool)).astype(np.int32)
        tdim = mesh.topology.dim
        mesh.topology.create_connectivity(0, tdim)
        vertices = dmesh.locate_entities(mesh, 0, marker)
        cells = dmesh.compute_incident_entities(mesh.topology, vertices, 0, tdim)
        return cells[cells < n]

    return _refine_rounds(mesh, select, int(times), redistribute)


def _refine_rounds(
    mesh: dmesh.Mesh, select: Callable[[dmesh.Mesh], np.ndarray], rounds: int, redistribute: bool
) -> dmesh.Mesh:
    """Up to ``rounds`` rounds of refining the owned cells ``select(mesh)``; a round in
    which no process selects a cell ends the loop."""
    for _ in range(rounds):
        cells = select(mesh)
        if not _any_global(mesh.comm, cells.size > 0):
            break
        mesh = _refine_cells(mesh, cells, redistribute)
    return mesh


def _refine_until(
    mesh: dmesh.Mesh,
    region: Callable[[np.ndarray, np.ndarray], np.ndarray],
    h_target: float,
    max_rounds: int,
    redistribute: bool,
) -> dmesh.Mesh:
    """Refine cells with ``region(midpoints, h)`` true and ``h > h_target``, until none."""
    _check_simplex(mesh)
    h_target = _check_positive("h_target", h_target)
    if isinstance(max_rounds, bool) or int(max_rounds) != max_rounds or max_rounds < 0:
        raise MeshError(f"max_rounds must be a non-negative integer, got {max_rounds!r}")

    def select(mesh: dmesh.Mesh) -> np.ndarray:
        h = cell_sizes(mesh)
        mask = (h > h_target) & region(_midpoints(mesh, _num_owned_cells(mesh)), h)
        return np.flatnonzero(mask).astype(np.int32)

    return _refine_rounds(mesh, select, int(max_rounds), redistribute)


def refine_band(
    mesh: dmesh.Mesh,
    distance: Marker,
    width: float,
    h_target: float,
    max_rounds: int = 8,
    *,
    redistribute: bool = True,
) -> dmesh.Mesh:
    """Refine around the zero level set of ``distance`` to cell size ``h_target``.

    A round refines every cell with diameter ``h > h_target`` and
    ``|distance(midpoint)| < width + h``; for a signed distance (1-Lipschitz)
    this catches every cell that meets the band ``|distance| < width``. Rounds
    repeat until no such cell is left or ``max_rounds`` rounds were made (then
    some band cells may still be coarser than ``h_target``: check with
    :func:`check_resolves`). Each round about halves the diameter of the
    refined cells.

    Args:
        mesh: simplex mesh.
        distance: signed distance, ``x`` of shape ``(3, N)`` -> shape ``(N,)``,
            e.g. :func:`ball_distance`.
        width: half-width of the band, >= 0 (a few ε for a diffuse interface).
        h_target: cell diameter to reach in the band, > 0.
        max_rounds: most refinement rounds.
        redistribute: repartition after each round, see :func:`refine_where`.
    """
    width = float(width)
    if not np.isfinite(width) or width < 0:
        raise MeshError(f"width must be a non-negative finite number, got {width!r}")

    def region(x: np.ndarray, h: np.ndarray) -> np.ndarray:
        return np.abs(_evaluate(distance, x, "distance", np.float64)) < width + h

    return _refine_until(mesh, region, h_target, max_rounds, redistribute)


def refine_boxes(
    mesh: dmesh.Mesh,
    boxes: Sequence[tuple[Point, Point]],
    h_target: float,
    max_rounds: int = 8,
    *,
    redistribute: bool = True,
) -> dmesh.Mesh:
    """Refine every cell meeting one of the axis-aligned ``boxes`` to size ``h_target``.

    As :func:`refine_band` with the region "midpoint within ``h`` of a box"
    (which contains every cell meeting the box). Boxes have as many coordinates
    as the mesh has dimensions, e.g. ``[((0.3, 0.0), (0.7, 0.9))]`` for the path
    of the falling ball of Example 2.
    """
    dist = box_distance(boxes, mesh.topology.dim)

    def region(x: np.ndarray, h: np.ndarray) -> np.ndarray:
        return dist(x) < h

    return _refine_until(mesh, region, h_target, max_rounds, redistribute)


def ball_distance(center: Point, radius: float) -> Marker:
    """Signed distance to the sphere ``|x - center| = radius`` (negative inside).

    ``center`` has 2 or 3 coordinates; missing ones are 0.
    """
    radius = _check_positive("radius", radius)
    c = np.zeros(3)
    c[: len(center)] = np.asarray(center, dtype=np.float64)

    def distance(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(x - c[:, None], axis=0) - radius

    return distance


def box_distance(boxes: Sequence[tuple[Point, Point]], dim: int) -> Marker:
    """Euclidean distance to the union of axis-aligned ``boxes`` (0 inside)."""
    if len(boxes) == 0:
        raise MeshError("boxes must contain at least one (lower, upper) pair")
    bounds = [_check_bounds(lo, up, dim) for lo, up in boxes]

    def distance(x: np.ndarray) -> np.ndarray:
        out = np.full(x.shape[1], np.inf)
        for lo, up in bounds:
            gap = np.maximum(np.maximum(lo[:, None] - x[:dim], x[:dim] - up[:, None]), 0.0)
            out = np.minimum(out, np.linalg.norm(gap, axis=0))
        return out

    return distance


# --------------------------------------------------------------------------- #
# Walls
# --------------------------------------------------------------------------- #
def tag_walls(
    mesh: dmesh.Mesh, lower: Point, upper: Point, tol: float = 1e-10, strict: bool = True
) -> dmesh.MeshTags:
    """Tag the exterior facets of a rectangle/box mesh with :data:`WALL_TAGS`.

    A facet gets the tag of the bounding plane ``x_i = lower_i`` or
    ``x_i = upper_i`` its midpoint lies on (within the absolute ``tol``). Only
    owned facets are tagged, so that a ``ds`` integral over a tag counts each
    facet once in parallel. The tags are valid for this mesh only: tag the
    refined mesh again after refinement.

    Args:
        mesh: mesh of ``[lower, upper]`` (2D or 3D).
        lower, upper: the box corners (as many coordinates as the mesh dimension).
        tol: absolute tolerance of the plane test.
        strict: raise if some exterior facet lies on no bounding plane (the mesh
            is not the box ``[lower, upper]``); otherwise leave it untagged.

    Raises:
        MeshError: bad bounds, or (``strict``) exterior facets off the bounding planes.
    """
    tdim = mesh.topology.dim
    if tdim not in (2, 3):
        raise MeshError(f"tag_walls needs a 2D or 3D mesh, got topological dimension {tdim}")
    lo, up = _check_bounds(lower, upper, tdim)
    mesh.topology.create_entities(tdim - 1)
    mesh.topology.create_connectivity(tdim - 1, tdim)
    facets = dmesh.exterior_facet_indices(mesh.topology)
    x = dmesh.compute_midpoints(mesh, tdim - 1, facets).T if facets.size else np.zeros((3, 0))
    values = np.zeros(facets.size, dtype=np.int32)
    names = WALLS_3D if tdim == 3 else WALLS_2D
    for k, name in enumerate(names):
        axis, bound = k // 2, (lo, up)[k % 2][k // 2]
        values[(values == 0) & (np.abs(x[axis] - bound) <= tol)] = WALL_TAGS[name]
    untagged = int(mesh.comm.allreduce(int(np.count_nonzero(values == 0)), op=MPI.SUM))
    if strict and untagged:
        raise MeshError(
            f"{untagged} exterior facets lie on none of the planes of the box "
            f"{tuple(lo)}–{tuple(up)} (tol {tol:g}): wrong bounds, or not a box mesh "
            "(pass strict=False to leave them untagged)"
        )
    keep = values > 0
    tags = dmesh.meshtags(mesh, tdim - 1, facets[keep].astype(np.int32), values[keep])
    tags.name = "walls"
    return tags


def wall_facets(mesh: dmesh.Mesh, tags: dmesh.MeshTags, name: str) -> np.ndarray:
    """Local indices of the facets of wall ``name`` in ``tags`` (from :func:`tag_walls`)."""
    names = WALLS_3D if mesh.topology.dim == 3 else WALLS_2D
    if name not in names:
        raise MeshError(f"unknown wall {name!r} for a {mesh.topology.dim}D mesh; choose one of {names}")
    if tags.dim != mesh.topology.dim - 1:
        raise MeshError(f"tags must be facet tags (dimension {mesh.topology.dim - 1}), got dimension {tags.dim}")
    return np.asarray(tags.find(WALL_TAGS[name]), dtype=np.int32)


# --------------------------------------------------------------------------- #
# Resolution check
# --------------------------------------------------------------------------- #
def check_resolves(
    mesh: dmesh.Mesh,
    eps: float,
    cells_per_eps: float = 1.0,
    where: Marker | None = None,
    measure: Measure = "diameter",
) -> float:
    """Check that the mesh resolves the interface width ``eps``.

    The cells of the interface region (those whose midpoint satisfies
    ``where``; all cells if ``where`` is None) must have size
    ``h <= eps / cells_per_eps``.

    Args:
        mesh: the mesh.
        eps: interface width ε, > 0.
        cells_per_eps: cells required across one ε, > 0.
        where: marker of the interface region, ``x`` of shape ``(3, N)`` ->
            boolean ``(N,)``; e.g. ``lambda x: abs(d(x)) < 5 * eps``.
        measure: cell size measure, see :func:`cell_sizes`.

    Returns:
        The largest cell size in the region (over all processes).

    Raises:
        MeshError (a ValueError): some region cell is too coarse (the message gives
            the largest h, the allowed h, and how many cells fail), the region is
            empty, or bad arguments.
    """
    eps = _check_positive("eps", eps)
    cells_per_eps = _check_positive("cells_per_eps", cells_per_eps)
    h = cell_sizes(mesh, measure)
    if where is not None:
        mask = _evaluate(where, _midpoints(mesh, h.size), "where", bool)
        h = h[mask]
    comm = mesh.comm
    n_region = int(comm.allreduce(int(h.size), op=MPI.SUM))
    if n_region == 0:
        raise MeshError("check_resolves: the interface region `where` contains no cell midpoint")
    h_allowed = eps / cells_per_eps
    h_max = float(comm.allreduce(float(h.max()) if h.size else 0.0, op=MPI.MAX))
    n_bad = int(comm.allreduce(int(np.count_nonzero(h > h_allowed * (1.0 + 1e-9))), op=MPI.SUM))
    if n_bad:
        region = "the interface region" if where is not None else "the mesh"
        raise MeshError(
            f"mesh cannot resolve eps = {eps:g}: cell size ({measure}) up to h = {h_max:.4g} in "
            f"{region}, but {cells_per_eps:g} cell(s) per eps needs h <= {h_allowed:.4g} "
            f"({n_bad} of {n_region} cells too coarse); refine there (refine_band) or increase eps"
        )
    return h_max

