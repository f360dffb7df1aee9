"""LinearSolver: the frozen operator and its defect corrections (diffuse_fsi.linalg)."""

from __future__ import annotations

import numpy as np
import pytest
import ufl
from mpi4py import MPI

import dolfinx.fem as fem
import dolfinx.mesh as dmesh
from diffuse_fsi.linalg import LinearSolver


def _poisson(frozen: bool):
    """-∇·(k∇u) + u = f on the unit square, u = x on the boundary; k a Constant."""
    msh = dmesh.create_unit_square(MPI.COMM_WORLD, 12, 12)
    V = fem.functionspace(msh, ("Lagrange", 2))
    u, w = ufl.TrialFunction(V), ufl.TestFunction(V)
    k = fem.Constant(msh, 1.0)
    x = ufl.SpatialCoordinate(msh)
    uh = fem.Function(V)
    g = fem.Function(V)
    g.interpolate(lambda X: X[0])
    msh.topology.create_connectivity(1, 2)
    facets = dmesh.exterior_facet_indices(msh.topology)
    bc = fem.dirichletbc(g, fem.locate_dofs_topological(V, 1, facets))
    a = k * ufl.inner(ufl.grad(u), ufl.grad(w)) * ufl.dx + u * w * ufl.dx
    L = ufl.sin(3.0 * x[0]) * ufl.cos(2.0 * x[1]) * w * ufl.dx
    return LinearSolver("poisson", a, L, uh, [bc], frozen=frozen), k, uh


def test_defect_corrections_converge_to_the_current_operator():
    """With A₀ = K + M (k = 1) factorised, solves at k = 1.25 (A = A₀ + K/4) contract
    the error by the spectral radius of I − A₀⁻¹A = −A₀⁻¹K/4, below 1/4 (measured
    0.2433–0.2437), and converge to the exact solve at k = 1.25."""
    frozen, k, uh = _poisson(True)
    exact, k_ex, u_ex = _poisson(False)
    frozen.solve()  # factorises A(k = 1)
    k.value = k_ex.value = 1.25
    exact.solve()
    errors = []
    for _ in range(14):
        frozen.solve()
        errors.append(np.linalg.norm(uh.x.array - u_ex.x.array) / np.linalg.norm(u_ex.x.array))
    assert frozen.counts == {"exact": 1, "corrections": 14}
    rates = np.array(errors[1:6]) / np.array(errors[:5])
    assert np.all((rates > 0.2) & (rates < 0.25)), rates
    assert errors[-1] < 1e-10
    # boundary values are kept exactly by every correction
    assert np.abs(uh.x.array[exact.bcs[0].dof_indices()[0]] - u_ex.x.array[exact.bcs[0].dof_indices()[0]]).max() < 1e-14


def test_refresh_refactorises_and_solves_exactly():
    frozen, k, uh = _poisson(True)
    exact, k_ex, u_ex = _poisson(False)
    frozen.solve()
    k.value = k_ex.value = 2.0
    frozen.refresh()
    frozen.solve()
    exact.solve()
    assert frozen.counts == {"exact": 2, "corrections": 0}
    assert np.allclose(uh.x.array, u_ex.x.array, rtol=0, atol=1e-12)


@pytest.mark.parametrize("frozen", [False, True])
def test_exact_solver_never_corrects(frozen):
    solver, k, _ = _poisson(frozen)
    for _ in range(3):
        solver.solve()
    assert solver.counts["exact"] == (1 if frozen else 3)
