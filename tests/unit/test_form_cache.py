"""Compiled forms kept across meshes (diffuse_fsi.linalg.FormCache): a problem rebuilt
on another mesh with its predecessor's cache assembles the same operators and vectors as
one compiled afresh on that mesh, without compiling again."""

from __future__ import annotations

import dolfinx.fem.petsc as fem_petsc
import numpy as np
import pytest
from mpi4py import MPI

from diffuse_fsi import remesh
from diffuse_fsi.cases import adapted_mesh, build_problem, builtin_case_files
from diffuse_fsi.config import load_case
from diffuse_fsi.linalg import FormCache

SETS = [
    "domain.cells=[12, 12]", "physics.eps=0.05", "mesh.band_h=0.03", "mesh.band_width=0.15",
    "mesh.remesh_every=2", "output.figures=false", "stabilisation.supg_phi=1.0",
]  # fmt: skip


def _assembled(problem) -> dict[str, tuple[float, float, np.ndarray]]:
    """Per solver (the sweep's and the projection): its operator, right-hand side and
    (frozen operators) defect-correction residual, assembled at the problem's data."""
    out = {}
    for solver in [*problem.solvers(), problem.proj_solver]:
        A = fem_petsc.assemble_matrix(solver.a, bcs=solver.bcs)
        A.assemble()
        b = fem_petsc.assemble_vector(solver.L)
        r = fem_petsc.assemble_vector(solver.R) if solver.R is not None else None
        out[solver.name] = (A, b, r)
    return out


@pytest.mark.parametrize("operators", ["frozen", "current"])
def test_rebuilt_problem_reuses_the_compiled_forms(operators):
    case = load_case(builtin_case_files()["falling-ball-case1"], SETS + [f"subiterations.operators={operators}"])
    comm = MPI.COMM_WORLD
    old = build_problem(case, comm)
    cache = old.form_cache
    misses = cache.misses
    assert cache.hits == 0 and misses == 4  # CH, B, NS, projection
    points = remesh.interface_points(old)
    points[:, 1] -= 0.04
    msh = adapted_mesh(case, points, comm)
    rebuilt = build_problem(case, comm, msh=msh, form_cache=cache)
    assert (cache.hits, cache.misses) == (4, misses)
    fresh = build_problem(case, comm, msh=msh)
    assert fresh.form_cache is not cache and fresh.form_cache.misses == 4
    for p in (rebuilt, fresh):  # the same, non-trivial data on both
        remesh.transfer(old, p)
    got, want = _assembled(rebuilt), _assembled(fresh)
    assert got.keys() == want.keys() == {"cahn_hilliard", "elastic_tensor", "navier_stokes", "projection"}
    for name in want:
        (A1, b1, r1), (A2, b2, r2) = got[name], want[name]
        scale = A2.norm()
        A1.axpy(-1.0, A2)
        assert A1.norm() <= 1e-14 * scale, name
        assert (b1 - b2).norm() <= 1e-14 * max(b2.norm(), 1.0), name
        assert (r1 is None) == (r2 is None) == (operators == "current" or name == "projection"), name
        if r1 is not None:
            assert (r1 - r2).norm() <= 1e-14 * max(r2.norm(), 1.0), name


def test_other_data_is_compiled_afresh():
    """Data whose elements differ from the first call's (another degree) is not bound to
    the compiled forms but compiled under the same key."""
    import dolfinx.fem as fem
    import ufl
    from dolfinx import mesh as dmesh

    msh = dmesh.create_unit_square(MPI.COMM_WORLD, 4, 4)
    cache = FormCache(msh.comm)
    for degree, expected in ((1, (0, 1)), (1, (1, 1)), (2, (1, 2))):
        V = fem.functionspace(msh, ("Lagrange", degree))
        u, w, f = ufl.TrialFunction(V), ufl.TestFunction(V), fem.Function(V)
        f.x.array[:] = 2.0
        F = ufl.inner(ufl.grad(u), ufl.grad(w)) * ufl.dx + f * u * w * ufl.dx - w * ufl.dx
        system = cache.system("poisson", F, fem.Function(V))
        assert (cache.hits, cache.misses) == expected
        A = fem_petsc.assemble_matrix(system.a)
        A.assemble()
        # (grad u, grad w) + 2 (u, w): the row sums are 2 ∫ w
        ones = A.createVecRight()
        ones.set(1.0)
        rows = A.createVecLeft()
        A.mult(ones, rows)
        mass = fem_petsc.assemble_vector(fem.form(w * ufl.dx))
        assert np.allclose(rows.array, 2.0 * mass.array)
