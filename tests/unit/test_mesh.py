"""Meshes, wall tags, refinement around the interface and the resolution check."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

import ufl
from dolfinx import fem
from dolfinx.mesh import entities_to_geometry

from diffuse_fsi import mesh as M

COMM = MPI.COMM_SELF
BALL = M.ball_distance((0.5, 0.7), 0.2)  # the ball of Example 2 (docs/validation/example2.md)


def _midpoints(msh) -> np.ndarray:
    n = msh.topology.index_map(msh.topology.dim).size_local
    return M._midpoints(msh, n)


def _boundary_measure(msh, tags, tag: int) -> float:
    ds = ufl.Measure("ds", domain=msh, subdomain_data=tags)
    return msh.comm.allreduce(fem.assemble_scalar(fem.form(1.0 * ds(tag))), op=MPI.SUM)


def _diagonals(msh, n: tuple[int, int], lower, upper) -> np.ndarray:
    """'/' (+1) or '\\' (-1) diagonal of each square (i, j), from the triangles' longest edges."""
    x = msh.geometry.x[:, :2]
    dofs = msh.geometry.dofmaps[0]
    size = (np.asarray(upper) - np.asarray(lower)) / np.asarray(n)
    out = np.zeros(n, dtype=int)
    for cell in dofs:
        p = x[cell]
        edges = [(0, 1), (1, 2), (0, 2)]
        a, b = max(edges, key=lambda e: np.linalg.norm(p[e[0]] - p[e[1]]))
        d = p[b] - p[a]
        i, j = ((p.mean(axis=0) - lower) // size).astype(int)
        sign = 1 if d[0] * d[1] > 0 else -1
        assert out[i, j] in (0, sign), "two triangles of a square disagree"
        out[i, j] = sign
    return out


# --------------------------------------------------------------------------- #
# Construction
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize(
    ("diagonal", "per_square"), [("right", 2), ("left", 2), ("union-jack", 2), ("crossed", 4)]
)
def test_rectangle_cell_counts(diagonal: str, per_square: int) -> None:
    msh = M.rectangle(COMM, (0.0, 0.0), (2.0, 1.0), (6, 4), diagonal)
    assert M.num_cells_global(msh) == per_square * 6 * 4
    area = fem.assemble_scalar(fem.form(fem.Constant(msh, 1.0) * ufl.dx))
    assert area == pytest.approx(2.0, rel=1e-12)
    # diameters: hypotenuse of the 1/3 x 1/4 squares, or the square's side for "crossed"
    expected = np.hypot(1 / 3, 1 / 4) if per_square == 2 else 1 / 3
    assert M.cell_sizes(msh).max() == pytest.approx(expected, rel=1e-12)


def test_box_cell_count_and_volume() -> None:
    msh = M.box(COMM, (0.0, 0.0, 0.0), (1.0, 2.0, 0.5), (2, 3, 4))
    assert M.num_cells_global(msh) == 6 * 2 * 3 * 4 == 144
    assert msh.topology.cell_type.name == "tetrahedron"
    vol = fem.assemble_scalar(fem.form(fem.Constant(msh, 1.0) * ufl.dx))
    assert vol == pytest.approx(1.0, rel=1e-12)


def test_diagonal_patterns() -> None:
    lo, up, n = (0.0, 0.0), (1.0, 1.0), (4, 4)
    right = _diagonals(M.rectangle(COMM, lo, up, n, "right"), n, lo, up)
    left = _diagonals(M.rectangle(COMM, lo, up, n, "left"), n, lo, up)
    assert np.all(right == 1) and np.all(left == -1)


def test_union_jack_pattern() -> None:
    """Checkerboard of diagonals: '/' where i + j is even, so the four diagonals of
    every 2x2 block at even (i, j) meet at the block centre (a Union Jack)."""
    lo, up, n = (0.0, 0.0), (1.0, 1.0), (6, 4)
    diag = _diagonals(M.rectangle(COMM, lo, up, n, "union-jack"), n, lo, up)
    i, j = np.meshgrid(np.arange(n[0]), np.arange(n[1]), indexing="ij")
    np.testing.assert_array_equal(diag, np.where((i + j) % 2 == 0, 1, -1))
    # vertex valence: 8 cells at interior vertices with i + j even, 4 at odd
    msh = M.rectangle(COMM, lo, (6.0, 4.0), n, "union-jack")
    msh.topology.create_connectivity(0, 2)
    v2c = msh.topology.connectivity(0, 2)
    vertices = np.arange(msh.topology.index_map(0).size_local, dtype=np.int32)
    nodes = entities_to_geometry(msh, 0, vertices).ravel()  # vertex -> geometry node
    ij = np.rint(msh.geometry.x[nodes, :2]).astype(int)
    valence = {(int(i), int(j)): len(v2c.links(v)) for v, (i, j) in zip(vertices, ij) if 0 < i < 6 and 0 < j < 4}
    assert len(valence) == 5 * 3
    assert {v for (i, j), v in valence.items() if (i + j) % 2 == 0} == {8}
    assert {v for (i, j), v in valence.items() if (i + j) % 2 == 1} == {4}


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (((0.0, 0.0), (1.0, 0.0), (4, 4)), "in y"),
        (((1.0, 0.0), (0.0, 1.0), (4, 4)), "in x"),
        (((0.0, 0.0), (1.0, 1.0), (0, 4)), r"cells\[0\]"),
        (((0.0, 0.0), (1.0, 1.0), (4, -1)), r"cells\[1\]"),
        (((0.0, 0.0), (1.0, 1.0), (4, 2.5)), r"cells\[1\]"),
        (((0.0, 0.0, 0.0), (1.0, 1.0), (4, 4)), "2 coordinates"),
    ],
)
def test_rectangle_bad_input(args, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        M.rectangle(COMM, *args)


def test_bad_diagonal_and_box_input() -> None:
    with pytest.raises(ValueError, match="unknown diagonal 'diamond'"):
        M.rectangle(COMM, (0, 0), (1, 1), (2, 2), "diamond")
    with pytest.raises(ValueError, match="in z"):
        M.box(COMM, (0, 0, 1), (1, 1, 1), (2, 2, 2))
    with pytest.raises(ValueError, match="3 entries"):
        M.box(COMM, (0, 0, 0), (1, 1, 1), (2, 2))


# --------------------------------------------------------------------------- #
# Walls
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("diagonal", ["right", "crossed", "union-jack"])
def test_tag_walls_2d(diagonal: str) -> None:
    lo, up, n = (-1.0, 0.5), (2.0, 2.5), (6, 5)
    msh = M.rectangle(COMM, lo, up, n, diagonal)
    tags = M.tag_walls(msh, lo, up)
    expected = {"left": (n[1], 2.0), "right": (n[1], 2.0), "bottom": (n[0], 3.0), "top": (n[0], 3.0)}
    for name, (count, length) in expected.items():
        assert M.wall_facets(msh, tags, name).size == count
        assert _boundary_measure(msh, tags, M.WALL_TAGS[name]) == pytest.approx(length, rel=1e-12)
    assert tags.indices.size == 2 * (n[0] + n[1])  # every exterior facet tagged once
    assert M.WALL_TAGS == {"left": 1, "right": 2, "bottom": 3, "top": 4, "front": 5, "back": 6}


def test_tag_walls_3d() -> None:
    lo, up, n = (0.0, 0.0, 0.0), (1.0, 2.0, 3.0), (2, 3, 4)
    msh = M.box(COMM, lo, up, n)
    tags = M.tag_walls(msh, lo, up)
    expected = {  # two triangles per square of each face
        "left": (2 * 3 * 4, 6.0), "right": (2 * 3 * 4, 6.0),
        "bottom": (2 * 2 * 4, 3.0), "top": (2 * 2 * 4, 3.0),
        "front": (2 * 2 * 3, 2.0), "back": (2 * 2 * 3, 2.0),
    }  # fmt: skip
    for name, (count, area) in expected.items():
        assert M.wall_facets(msh, tags, name).size == count
        assert _boundary_measure(msh, tags, M.WALL_TAGS[name]) == pytest.approx(area, rel=1e-12)


def test_tag_walls_after_refinement_and_errors() -> None:
    msh = M.refine_band(M.rectangle(COMM, (0, 0), (1, 1), (8, 8)), BALL, 0.05, 0.05)
    tags = M.tag_walls(msh, (0, 0), (1, 1))
    for name in M.WALLS_2D:
        assert _boundary_measure(msh, tags, M.WALL_TAGS[name]) == pytest.approx(1.0, rel=1e-12)
    with pytest.raises(ValueError, match="lie on none of the planes"):
        M.tag_walls(msh, (0, 0), (2, 1))
    partial = M.tag_walls(msh, (0, 0), (2, 1), strict=False)
    assert M.wall_facets(msh, partial, "right").size == 0
    with pytest.raises(ValueError, match="unknown wall 'front'"):
        M.wall_facets(msh, tags, "front")


# --------------------------------------------------------------------------- #
# Refinement
# --------------------------------------------------------------------------- #
def test_refine_band() -> None:
    """Example 2's ball on a 16x16 union jack: 3 rounds take the band to h = h0/8."""
    coarse = M.rectangle(COMM, (0, 0), (1, 1), (16, 16), "union-jack")
    h0 = np.sqrt(2) / 16
    width, h_target = 0.02, 0.02
    fine = M.refine_band(coarse, BALL, width, h_target)
    h = M.cell_sizes(fine)
    dist = np.abs(BALL(_midpoints(fine)))
    band = dist < width
    assert M.num_cells_global(coarse) == 512
    assert M.num_cells_global(fine) == 5174
    assert band.sum() > 500
    assert h[band].max() == pytest.approx(h0 / 8, rel=1e-12) and h0 / 8 <= h_target
    assert M.min_cell_size(fine) == pytest.approx(h0 / 8, rel=1e-12)
    # away from the band (2 coarse cells beyond it) nothing was refined: the same
    # coarse cells are there, all of size h0
    far = dist > width + 2 * h0
    far0 = np.abs(BALL(_midpoints(coarse))) > width + 2 * h0
    assert far.sum() == far0.sum() == 276
    np.testing.assert_allclose(h[far], h0, rtol=1e-12)
    # the area is unchanged
    area = fem.assemble_scalar(fem.form(fem.Constant(fine, 1.0) * ufl.dx))
    assert area == pytest.approx(1.0, rel=1e-12)


def test_refine_band_max_rounds_and_inputs() -> None:
    coarse = M.rectangle(COMM, (0, 0), (1, 1), (16, 16), "union-jack")
    one = M.refine_band(coarse, BALL, 0.02, 0.001, max_rounds=1)
    assert M.min_cell_size(one) == pytest.approx(np.sqrt(2) / 32, rel=1e-12)
    assert M.refine_band(coarse, BALL, 0.02, 1.0) is coarse  # already fine enough
    with pytest.raises(ValueError, match="h_target"):
        M.refine_band(coarse, BALL, 0.02, 0.0)
    with pytest.raises(ValueError, match="width"):
        M.refine_band(coarse, BALL, -1.0, 0.1)
    with pytest.raises(ValueError, match="shape"):
        M.refine_band(coarse, lambda x: np.zeros(3), 0.02, 0.01)


def test_refine_boxes() -> None:
    """The fall path of Example 2's ball, x in (0.3, 0.7), y in (0, 0.9)."""
    coarse = M.rectangle(COMM, (0, 0), (1, 1), (20, 20), "right")
    h0 = np.sqrt(2) / 20
    lo, up = np.array([0.3, 0.0]), np.array([0.7, 0.9])
    fine = M.refine_boxes(coarse, [(lo, up)], h_target=0.02)
    h = M.cell_sizes(fine)
    x = _midpoints(fine)[:2]
    inside = np.all((x > lo[:, None]) & (x < up[:, None]), axis=0)
    assert M.num_cells_global(fine) == 6545
    assert inside.sum() == 4608
    assert h[inside].max() == pytest.approx(h0 / 4, rel=1e-12)  # 2 rounds: 0.0707 -> 0.0177 <= 0.02
    far = (x[0] < lo[0] - 2 * h0) | (x[0] > up[0] + 2 * h0)
    assert far.sum() == 2 * 3 * 20 * 2  # the two outer strips of 3 squares, 2 triangles each
    np.testing.assert_allclose(h[far], h0, rtol=1e-12)
    # several boxes: the union is refined, the rest not
    corners = [((0.0, 0.0), (0.1, 0.1)), ((0.9, 0.9), (1.0, 1.0))]
    two = M.refine_boxes(coarse, corners, h_target=0.05)
    h2, x2 = M.cell_sizes(two), _midpoints(two)[:2]
    dist = M.box_distance(corners, 2)(x2)
    assert h2[dist == 0].max() == pytest.approx(h0 / 2, rel=1e-12)
    np.testing.assert_allclose(h2[dist > 3 * h0], h0, rtol=1e-12)
    with pytest.raises(ValueError, match="at least one"):
        M.refine_boxes(coarse, [], 0.1)


def test_refine_where_modes() -> None:
    coarse = M.rectangle(COMM, (0, 0), (1, 1), (4, 4), "right")
    h0 = np.sqrt(2) / 4
    assert M.refine_where(coarse, lambda x: x[0] < 0.0) is coarse  # nothing marked
    assert M.refine_where(coarse, lambda x: x[0] < 2.0, times=0) is coarse
    uniform = M.refine_where(coarse, lambda x: np.ones(x.shape[1], dtype=bool), times=2)
    assert M.num_cells_global(uniform) == 32 * 16
    np.testing.assert_allclose(M.cell_sizes(uniform), h0 / 4, rtol=1e-12)

    def column_sizes(msh) -> list[set[float]]:
        h, x = M.cell_sizes(msh), _midpoints(msh)[0]
        return [set(np.round(h[(x > a) & (x < a + 0.25)] / h0, 6)) for a in (0.0, 0.25, 0.5, 0.75)]

    # midpoints with x < 0.25: the first column of squares is refined (closure
    # bisects part of the second), the other two are untouched
    mid = M.refine_where(coarse, lambda x: x[0] < 0.25)
    assert M.num_cells_global(mid) == 68
    assert column_sizes(mid) == [{0.5}, {0.5, round(0.25 / h0, 6)}, {1.0}, {1.0}]
    # a vertex with x < 0.26: the vertices at x = 0.25 count, two columns refined
    vert = M.refine_where(coarse, lambda x: x[0] < 0.26, mode="any_vertex")
    assert M.num_cells_global(vert) == 92
    assert column_sizes(vert) == [{0.5}, {0.5}, {0.5, round(0.25 / h0, 6)}, {1.0}]
    with pytest.raises(ValueError, match="mode"):
        M.refine_where(coarse, lambda x: x[0] < 0.25, mode="centroid")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="times"):
        M.refine_where(coarse, lambda x: x[0] < 0.25, times=-1)


def test_refine_3d_band() -> None:
    coarse = M.box(COMM, (0, 0, 0), (1, 1, 1), (3, 3, 3))
    ball = M.ball_distance((0.5, 0.5, 0.5), 0.3)
    fine = M.refine_band(coarse, ball, 0.05, 0.2)
    h = M.cell_sizes(fine)
    band = np.abs(ball(_midpoints(fine))) < 0.05
    assert band.any() and h[band].max() <= 0.2
    assert M.num_cells_global(fine) > M.num_cells_global(coarse) == 162
    vol = fem.assemble_scalar(fem.form(fem.Constant(fine, 1.0) * ufl.dx))
    assert vol == pytest.approx(1.0, rel=1e-12)


# --------------------------------------------------------------------------- #
# Sizes and the resolution check
# --------------------------------------------------------------------------- #
def test_cell_size_measures() -> None:
    right = M.rectangle(COMM, (0, 0), (1, 1), (5, 5), "right")
    crossed = M.rectangle(COMM, (0, 0), (1, 1), (5, 5), "crossed")
    np.testing.assert_allclose(M.cell_sizes(right), np.sqrt(2) / 5, rtol=1e-12)
    np.testing.assert_allclose(M.cell_sizes(right, "min_edge"), 0.2, rtol=1e-12)
    np.testing.assert_allclose(M.cell_sizes(crossed), 0.2, rtol=1e-12)
    np.testing.assert_allclose(M.cell_sizes(crossed, "min_edge"), np.sqrt(2) / 10, rtol=1e-12)
    assert M.min_cell_size(right, "min_edge") == pytest.approx(0.2, rel=1e-12)
    with pytest.raises(ValueError, match="measure"):
        M.cell_sizes(right, "volume")  # type: ignore[arg-type]


def test_check_resolves() -> None:
    coarse = M.rectangle(COMM, (0, 0), (1, 1), (16, 16), "union-jack")
    fine = M.refine_band(coarse, BALL, 0.02, 0.02)
    interface = lambda x: np.abs(BALL(x)) < 0.02  # noqa: E731
    h_band = np.sqrt(2) / 128  # 0.01105
    # the band is resolved at eps = 0.0125 (one cell per eps) ...
    assert M.check_resolves(fine, 0.0125, where=interface) == pytest.approx(h_band, rel=1e-12)
    # ... not at the paper's eps = 2.5e-3, nor with 2 cells per eps at 0.0125
    with pytest.raises(ValueError, match=r"cannot resolve eps = 0.0025: .*h = 0.01105.*h <= 0.0025"):
        M.check_resolves(fine, 2.5e-3, where=interface)
    with pytest.raises(ValueError, match=r"h <= 0.00625"):
        M.check_resolves(fine, 0.0125, cells_per_eps=2.0, where=interface)
    # the whole mesh is coarser than the band
    with pytest.raises(ValueError, match=r"in the mesh, .*\(\d+ of 5174 cells too coarse\)"):
        M.check_resolves(fine, 0.0125)
    assert M.check_resolves(fine, 0.0125, measure="min_edge", where=interface) == pytest.approx(1 / 128)
    with pytest.raises(ValueError, match="contains no cell"):
        M.check_resolves(fine, 0.0125, where=lambda x: x[0] > 2.0)
    with pytest.raises(ValueError, match="eps must be"):
        M.check_resolves(fine, 0.0)
    with pytest.raises(ValueError, match="cells_per_eps must be"):
        M.check_resolves(fine, 0.01, cells_per_eps=-1.0)


# --------------------------------------------------------------------------- #
# Gmsh
# --------------------------------------------------------------------------- #
def test_read_gmsh_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nothere.msh"):
        M.read_gmsh(tmp_path / "nothere.msh", COMM, 2)


def test_read_gmsh_without_gmsh(tmp_path: Path) -> None:
    import importlib.util

    pytest.importorskip("dolfinx.io.gmsh")
    if importlib.util.find_spec("gmsh") is not None:
        pytest.skip("gmsh is installed")
    path = tmp_path / "square.msh"
    path.write_text("$MeshFormat\n4.1 0 8\n$EndMeshFormat\n")
    with pytest.raises(ImportError, match="'gmsh' Python package") as err:
        M.read_gmsh(path, COMM, 2)
    assert err.value.name == "gmsh"


# --------------------------------------------------------------------------- #
# MPI
# --------------------------------------------------------------------------- #
_MPI_SCRIPT = textwrap.dedent(
    """
    from mpi4py import MPI
    import numpy as np
    from diffuse_fsi import mesh as M
    comm = MPI.COMM_WORLD
    ball = M.ball_distance((0.5, 0.7), 0.2)
    coarse = M.rectangle(comm, (0, 0), (1, 1), (16, 16), "union-jack")
    out = []
    for redistribute in (False, True):
        fine = M.refine_band(coarse, ball, 0.02, 0.02, redistribute=redistribute)
        h = M.check_resolves(fine, 0.0111, where=lambda x: np.abs(ball(x)) < 0.02)
        owned = comm.allgather(fine.topology.index_map(2).size_local)
        out.append((M.num_cells_global(fine), round(h, 6), min(owned)))
    if comm.rank == 0:
        print(out)
    """
)


@pytest.mark.mpi
def test_refine_band_parallel(tmp_path: Path) -> None:
    """refine_band under ``mpiexec -n 2`` gives the serial global cell count (5174);
    with ``redistribute`` each process owns close to half of the cells."""
    mpiexec = Path(sys.executable).with_name("mpiexec")
    if not mpiexec.exists():
        pytest.skip("no mpiexec next to the interpreter")
    script = tmp_path / "band.py"
    script.write_text(_MPI_SCRIPT)
    res = subprocess.run(
        [str(mpiexec), "-n", "2", sys.executable, str(script)],
        capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    (n_keep, h_keep, min_keep), (n_red, h_red, min_red) = eval(res.stdout.strip().splitlines()[-1])
    assert n_keep == n_red == 5174
    assert h_keep == h_red == round(np.sqrt(2) / 128, 6)
    assert min_red > 0.45 * 5174  # balanced ...
    assert min_keep < min_red  # ... unlike refinement in place
