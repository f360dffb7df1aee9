"""The nodal transfer between meshes of the remesh (diffuse_fsi.remesh.NodeLocation):
the old field at the new Lagrange nodes, serially and on 2 ranks, for the spaces the
problem carries (P2 scalar and vector, P1 and P1 symmetric tensors, 2D and 3D)."""

from __future__ import annotations

from functools import partial

import basix.ufl
import dolfinx.fem as fem
import numpy as np
import pytest
from dolfinx import mesh as dmesh
from mpi4py import MPI

from diffuse_fsi.remesh import NodeLocation, _Interpolator, block_components


def _meshes(dim: int, comm):
    if dim == 2:
        return (dmesh.create_unit_square(comm, 9, 7, diagonal=dmesh.DiagonalType.right),
                dmesh.create_unit_square(comm, 11, 10, diagonal=dmesh.DiagonalType.left))  # fmt: skip
    return dmesh.create_unit_cube(comm, 3, 4, 3), dmesh.create_unit_cube(comm, 4, 3, 5)


def _field(x: np.ndarray, shape: tuple[int, ...], degree: int) -> np.ndarray:
    """A polynomial of ``degree`` per component (symmetric for square shapes)."""
    width = int(np.prod(shape, dtype=int)) if shape else 1
    d = len(x) if shape else 1
    out = np.empty((width, x.shape[1]))
    for k in range(width):
        i, j = (divmod(k, shape[1]) if len(shape) == 2 else (k, k))
        i, j = min(i, j), max(i, j)
        out[k] = (1.0 + i + 2 * j) * x[0] ** degree - 0.5 * x[1] ** (degree - 1) * (j + 1) + 0.25 * x[d - 1] * i
    return out if shape else out[0]


SPACES = [(2, 2, ()), (2, 2, (2,)), (2, 1, ()), (2, 1, (2, 2)), (3, 2, (3,)), (3, 1, (3, 3))]


def _transfer_errors() -> list[dict]:
    """For each space of SPACES: the largest difference of the nodal transfer from the
    exact polynomial and from ``interpolate_nonmatching``, on MPI.COMM_WORLD."""
    comm = MPI.COMM_WORLD
    out = []
    for dim, degree, shape in SPACES:
        old, new = _meshes(dim, comm)
        symmetric = len(shape) == 2
        spaces = []
        for msh in (old, new):
            e = basix.ufl.element("Lagrange", msh.basix_cell(), degree, shape=shape or None, symmetry=symmetric or None)
            spaces.append(fem.functionspace(msh, e))
        V_old, V_new = spaces
        src = fem.Function(V_old)
        field = partial(_field, shape=shape, degree=degree)
        src.interpolate(field)
        exact = fem.Function(V_new)
        exact.interpolate(field)
        location = NodeLocation(V_new, old)
        dst = fem.Function(V_new)
        _Interpolator(V_new, location, np.arange(len(location.x)))(dst, src)
        imap = V_new.mesh.topology.index_map(V_new.mesh.topology.dim)
        cells = np.arange(imap.size_local + imap.num_ghosts, dtype=np.int32)
        reference = fem.Function(V_new)
        reference.interpolate_nonmatching(src, cells, fem.create_interpolation_data(V_new, V_old, cells, 1e-11))
        reference.x.scatter_forward()
        err = comm.allreduce(float(np.abs(dst.x.array - exact.x.array).max(initial=0.0)), op=MPI.MAX)
        diff = comm.allreduce(float(np.abs(dst.x.array - reference.x.array).max(initial=0.0)), op=MPI.MAX)
        out.append({"space": f"{dim}D P{degree} {shape}", "exact": err, "nonmatching": diff})
    return out


def test_nodal_transfer_is_exact_and_equals_nonmatching_interpolation():
    """A polynomial of the space's degree comes across exactly (1e-12), ghosts
    included, and equal to DOLFINx's non-matching interpolation."""
    for row in _transfer_errors():
        assert row["exact"] < 1e-12 and row["nonmatching"] < 1e-12, row


@pytest.mark.mpi
def test_nodal_transfer_on_two_ranks(mpi_runner):
    """The same on 2 ranks, where most new nodes lie in cells of the other rank."""
    for row in mpi_runner(_transfer_errors):
        assert row["exact"] < 1e-12 and row["nonmatching"] < 1e-12, row


def test_one_location_serves_spaces_on_the_same_nodes():
    """The collapsed φ and v spaces of the mixed spaces have their nodes at the same
    points, in another order or the same: one location serves both; a P1 space does not
    share it."""
    msh = dmesh.create_unit_square(MPI.COMM_WORLD, 6, 5)
    old = dmesh.create_unit_square(MPI.COMM_WORLD, 4, 7)
    cell = msh.basix_cell()
    e2, v2, e1 = (basix.ufl.element("Lagrange", cell, 2), basix.ufl.element("Lagrange", cell, 2, shape=(2,)),
                  basix.ufl.element("Lagrange", cell, 1))  # fmt: skip
    V_phi = fem.functionspace(msh, basix.ufl.mixed_element([e2, e2])).sub(0).collapse()[0]
    V_v = fem.functionspace(msh, basix.ufl.mixed_element([v2, e1])).sub(0).collapse()[0]
    V_p = fem.functionspace(msh, e1)
    location = NodeLocation(V_phi, old)
    perm = location.permutation(V_v)
    assert perm is not None and sorted(perm) == list(range(len(location.x)))
    assert np.array_equal(V_v.tabulate_dof_coordinates()[perm], location.x)
    assert location.permutation(V_p) is None
    # and the blocked vector values land on the right nodes
    src = fem.Function(fem.functionspace(old, ("Lagrange", 2, (2,))))
    src.interpolate(lambda x: np.vstack([x[0] ** 2, x[0] * x[1]]))
    dst = fem.Function(V_v)
    _Interpolator(V_v, location, perm)(dst, src)
    exact = fem.Function(V_v)
    exact.interpolate(lambda x: np.vstack([x[0] ** 2, x[0] * x[1]]))
    assert np.abs(dst.x.array - exact.x.array).max() < 1e-12


def test_block_components_of_symmetric_tensors():
    """The block of a symmetric tensor node holds (0,0), (0,1), (1,1) [, (0,2), (1,2),
    (2,2)]: their row-major indices in the full value."""
    got = {}
    for dim, msh in ((2, dmesh.create_unit_square(MPI.COMM_SELF, 1, 1)), (3, dmesh.create_unit_cube(MPI.COMM_SELF, 1, 1, 1))):
        e = basix.ufl.element("Lagrange", msh.basix_cell(), 1, shape=(dim, dim), symmetry=True)
        got[dim] = list(block_components(fem.functionspace(msh, e)))
    assert got == {2: [0, 1, 3], 3: [0, 1, 4, 2, 5, 8]}
