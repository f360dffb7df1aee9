"""LinearSolver: the frozen operator and its defect corrections (diffuse_fsi.linalg)."""

from __future__ import annotations

import numpy as np
import pytest
import ufl
from mpi4py import MPI

import dolfinx.fem as fem
import dolfinx.mesh as dmesh
from diffuse_fsi.linalg import LinearSolver, system_forms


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
    return LinearSolver("poisson", system_forms(a, L, uh, residual=frozen), uh, [bc], frozen=frozen), k, uh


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


def _ch_problem(extra=()):
    """A coarse falling-ball Case 1 problem (φ = 1 on every wall), after one step."""
    from diffuse_fsi.cases import build_problem, load_builtin_or_file
    from diffuse_fsi.scheme import time_steps

    case = load_builtin_or_file(
        "falling-ball-case1", ["domain.cells=[12,12]", "physics.eps=0.09", "mesh.band_h=0.0", "mesh.remesh_every=0",
                               "time.dt=1e-3", *extra])  # fmt: skip
    problem = build_problem(case, MPI.COMM_WORLD)
    steps = list(time_steps(problem, dt=case.time.dt, t_end=1.5 * case.time.dt, control=case.subiterations))
    assert len(steps) == 2 and all(s.status == "converged" for s in steps)
    return problem


SWAPPED_SCHUR = [
    "solvers.cahn_hilliard.swap_rows=true", "solvers.cahn_hilliard.ksp_type=fgmres",
    "solvers.cahn_hilliard.ksp_rtol=1e-13", "solvers.cahn_hilliard.ksp_atol=1e-30",
    "solvers.cahn_hilliard.ksp_max_it=300", "solvers.cahn_hilliard.pc_type=fieldsplit",
    "solvers.cahn_hilliard.pc_fieldsplit_type=schur", "solvers.cahn_hilliard.pc_fieldsplit_schur_fact_type=full",
    "solvers.cahn_hilliard.pc_fieldsplit_schur_precondition=selfp",
    "solvers.cahn_hilliard.fieldsplit_m_ksp_type=preonly", "solvers.cahn_hilliard.fieldsplit_m_pc_type=jacobi",
    "solvers.cahn_hilliard.fieldsplit_phi_ksp_type=preonly", "solvers.cahn_hilliard.fieldsplit_phi_pc_type=bjacobi",
    "solvers.cahn_hilliard.fieldsplit_phi_sub_pc_type=ilu",
]  # fmt: skip


def test_paired_rows_are_one_node_and_skip_dirichlet_dofs():
    from diffuse_fsi.linalg import paired_rows

    problem = _ch_problem()
    W = problem.W_ch
    n_owned = W.dofmap.index_map.size_local * W.dofmap.index_map_bs
    a, b = paired_rows(problem.map_m, problem.map_phi, n_owned, problem.bcs_ch)
    # the collapsed index of each W dof, then its coordinates: m and φ dofs of one node
    where_m = {int(w): i for i, w in enumerate(problem.map_m)}
    where_phi = {int(w): i for i, w in enumerate(problem.map_phi)}
    Xm = problem.V_m.tabulate_dof_coordinates()[[where_m[int(w)] for w in a]]
    Xphi = problem.V_phi.tabulate_dof_coordinates()[[where_phi[int(w)] for w in b]]
    np.testing.assert_array_equal(Xm, Xphi)
    fixed = np.unique(np.concatenate([bc.dof_indices()[0] for bc in problem.bcs_ch]))  # walls share corners
    assert fixed.size > 0 and not np.isin(b, fixed).any() and not np.isin(a, fixed).any()
    owned_nodes = int(np.count_nonzero(problem.map_phi < n_owned))
    # every owned node is paired except the wall nodes of φ = 1
    assert a.size == owned_nodes - int(np.count_nonzero(fixed < n_owned))


def test_swapped_rows_with_a_schur_fieldsplit_solve_cahn_hilliard():
    """(m4)/(m3) rows swapped node-wise: FGMRES + Schur fieldsplit (Jacobi on the m mass
    block, ILU on selfp) reproduces the MUMPS step to 1e-9 in a few dozen iterations;
    on the unswapped system the same preconditioner has no mass on its m block."""
    direct = _ch_problem()
    swapped = _ch_problem(SWAPPED_SCHUR)
    assert swapped.ch_solver.Pi is not None and direct.ch_solver.Pi is None
    assert 0 < swapped.ch_solver.iterations < 100
    ref = direct.ch["n"].x.array
    err = np.linalg.norm(swapped.ch["n"].x.array - ref) / np.linalg.norm(ref)
    assert err < 1e-9, err
