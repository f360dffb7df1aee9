"""A monolithic baseline: the same discretisation, the half step solved as one
coupled nonlinear system by Newton's method (PETSc SNES, MUMPS); measured against
the partitioned scheme in docs/theory/scheme.md, "Monolithic baseline".

The partitioned scheme's fixed point is the solution of the half-step system in
which every lagged quantity (v_κ in the transport terms and in the convection,
φ_κ in W'_lin and in the mobility, ...) equals the current one. This module
writes exactly that system, from the *same* residual functions of
:mod:`diffuse_fsi.forms` with the lagged arguments set to the unknowns, on one
mixed space (φ, m, B, v, p), and lets SNES solve it; the Jacobian is UFL's exact
derivative. Time levels, extrapolation (ex1)–(ex3), the mass correction and
every diagnostic are those of the wrapped :class:`~diffuse_fsi.problem.FSIProblem`,
so the two schemes differ only in how the half-step system is solved.

Implements the :class:`~diffuse_fsi.scheme.CoupledProblem` protocol with a single
"sweep" (the Newton solve) and no increments: ``fixed_point`` accepts after it.
Galerkin only (the stabilisation terms of the partitioned scheme are not
included). B is a full d×d tensor here (its antisymmetric part solves a
homogeneous equation: zero), φ's Dirichlet values, v's Dirichlet data and, where
v is prescribed on all of ∂Ω, one pinned pressure value (the mean is removed
afterwards) are imposed as Dirichlet conditions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import basix.ufl
import dolfinx.fem as fem
import dolfinx.fem.petsc as fem_petsc
import numpy as np
import ufl

from diffuse_fsi.forms import cahn_hilliard_residual, elastic_tensor_residual, navier_stokes_residual
from diffuse_fsi.parameters import ParameterError
from diffuse_fsi.problem import FSIProblem
from diffuse_fsi.problem import manufactured as mf

SNES_OPTIONS = {
    "snes_type": "newtonls",
    "snes_linesearch_type": "bt",
    "snes_rtol": 1e-12,
    "snes_atol": 1e-12,
    "snes_stol": 0.0,
    "snes_max_it": 25,
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
}


class MonolithicProblem:
    """Newton on the coupled half-step system, around an :class:`FSIProblem`."""

    def __init__(self, problem: FSIProblem, snes_options: dict[str, Any] | None = None) -> None:
        """The mixed space, the coupled residual of (m1)–(m5) and its SNES, written out
        in one place (~65 lines) so that the baseline can be read against the
        partitioned sub-problems term by term."""
        if problem.physics.conformation != "B":
            raise ParameterError("numerics.scheme = monolithic supports physics.conformation = 'B' only")
        self.p = problem
        msh = problem.mesh
        d = problem.dim
        disc = problem.disc
        cell = msh.basix_cell()
        e_phi = basix.ufl.element("Lagrange", cell, disc.degree_phi)
        e_B = basix.ufl.element("Lagrange", cell, disc.degree_B, shape=(d, d))
        e_v = basix.ufl.element("Lagrange", cell, disc.degree_v, shape=(d,))
        e_p = basix.ufl.element("Lagrange", cell, disc.degree_p)
        self.W = fem.functionspace(msh, basix.ufl.mixed_element([e_phi, e_phi, e_B, e_v, e_p]))
        self.U = fem.Function(self.W, name="monolithic")
        self.maps = []
        self.sub_spaces = []
        for i in range(5):
            V, dofs = self.W.sub(i).collapse()
            self.sub_spaces.append(V)
            self.maps.append(np.asarray(dofs).ravel())
        self.V_Bfull = self.sub_spaces[2]
        self._B_full = fem.Function(self.V_Bfull)
        self._B_sym_expr = fem.Expression(ufl.sym(self._B_full), problem.V_B.element.interpolation_points)
        self._B_full_expr = fem.Expression(problem.B["new"], self.V_Bfull.element.interpolation_points)
        self._B_sym = fem.Function(problem.V_B)

        phi, m, B, v, pr = ufl.split(self.U)
        psi, kappa, A, z, q = ufl.TestFunctions(self.W)
        mat = problem.materials
        hdt = problem.half_dt
        phi_n = ufl.split(problem.ch["n"])[0]
        v_n = ufl.split(problem.ns["n"])[0]
        B_n = problem.B["n"]
        dx = ufl.dx(domain=msh)
        F = cahn_hilliard_residual(
            phi, m, psi, kappa, phi_t=(phi - phi_n) / hdt, v=v, phi_lagged=phi, materials=mat,
            gamma=problem.gamma, eps=problem.eps, dx=dx,
        )  # fmt: skip
        elastic = problem.physics.elastic
        if elastic:
            F += elastic_tensor_residual(
                B, A, B_t=(B - B_n) / hdt, v=v, phi=phi, materials=mat, delta_stab=problem.delta_stab, dx=dx,
            )  # fmt: skip
        else:
            F += ufl.inner(B - ufl.Identity(d), A) * dx
        F += navier_stokes_residual(
            v, pr, z, q, rho_v_t=(mat.rho(phi) * v - mat.rho(phi_n) * v_n) / hdt, v_conv=v, phi=phi, m=m,
            B=B if elastic else ufl.Identity(d), materials=mat, gamma=problem.gamma, eps=problem.eps,
            body_force=problem.body_force, elastic_stress=problem.physics.elastic_stress, dx=dx,
        )  # fmt: skip
        if problem.exact is not None:
            ex = problem.exact_fields()
            dxq = ufl.dx(domain=msh, metadata={"quadrature_degree": 8})
            consts = dict(materials=mat, gamma=problem.gamma, eps=problem.eps)
            f = mf.cahn_hilliard_forcing(ex, psi, kappa, **consts, trace_term=False, dx=dxq)
            if elastic:
                f += mf.elastic_tensor_forcing(ex, A, materials=mat, delta_stab=problem.delta_stab, dx=dxq)
            bf = problem.body_force
            f += mf.navier_stokes_forcing(ex, z, q, **consts, body_force=bf, elastic=elastic,
                                          elastic_stress=problem.physics.elastic_stress, dx=dxq)  # fmt: skip
            F -= f
        self.bcs = self._boundary_conditions()
        options = dict(SNES_OPTIONS)
        options.update(snes_options or {})
        self.nonlinear = fem_petsc.NonlinearProblem(
            F, self.U, bcs=self.bcs, petsc_options_prefix=f"dfsi_mono_{id(self)}_", petsc_options=options,
        )  # fmt: skip
        self.newton_iterations: list[int] = []
        self._failed = False

    def _boundary_conditions(self) -> list[fem.DirichletBC]:
        """The partitioned problem's Dirichlet data on the monolithic sub-spaces
        (values copied from the partitioned ones in :meth:`prepare_step`)."""
        p = self.p
        fdim = p.mesh.topology.dim - 1
        bcs = []
        self._bc_values: list[tuple[fem.Function, fem.Function]] = []
        for spec in p.phase_bc_specs:
            V = self.sub_spaces[0]
            g = fem.Function(V)
            g.x.array[:] = spec.value
            dofs = fem.locate_dofs_topological((self.W.sub(0), V), fdim, spec.facets)
            bcs.append(fem.dirichletbc(g, dofs, self.W.sub(0)))
        for spec, g_old in p.velocity_half_values:
            W_sub = self.W.sub(3) if spec.component is None else self.W.sub(3).sub(spec.component)
            V = W_sub.collapse()[0]
            g = fem.Function(V)
            self._bc_values.append((g_old, g))
            dofs = fem.locate_dofs_topological((W_sub, V), fdim, spec.facets)
            bcs.append(fem.dirichletbc(g, dofs, W_sub))
        if p.pressure_nullspace:
            n_owned = self.W.dofmap.index_map.size_local * self.W.dofmap.index_map_bs
            owned = self.maps[4][self.maps[4] < n_owned]
            first = p.comm.allgather(int(owned[0]) if owned.size else -1)
            rank = next(r for r, g in enumerate(first) if g >= 0)
            V = self.sub_spaces[4]
            inverse = {int(gl): i for i, gl in enumerate(self.maps[4])}
            dofs_sub = np.array([inverse[first[rank]]] if p.comm.rank == rank else [], dtype=np.int32)
            dofs_mixed = np.array([first[rank]] if p.comm.rank == rank else [], dtype=np.int32)
            bcs.append(fem.dirichletbc(fem.Function(V), [dofs_mixed, dofs_sub], self.W.sub(4)))
        return bcs

    # --- the CoupledProblem protocol -------------------------------------
    def prepare_step(self, t_n: float, dt: float) -> None:
        self.p.prepare_step(t_n, dt)
        for g_old, g in self._bc_values:
            g.interpolate(g_old)

    def predict(self) -> None:
        self.p.predict()

    def store_iterate(self) -> None:
        self.p.store_iterate()

    def substeps(self) -> list[tuple[str, Callable[[], None]]]:
        return [("monolithic", self.solve)]

    def increments(self) -> dict[str, float]:
        # one converged Newton solve is the half step; a failed one reads as a
        # divergence, so that the step controller can cut the step
        return {"newton": math.inf} if self._failed else {}

    def finish_step(self) -> None:
        self.p.finish_step()

    def solve(self) -> None:
        p = self.p
        with p.timer("monolithic", "other"):
            self._gather()
        with p.timer("monolithic", "solve"):
            self.nonlinear.solve()
        snes = self.nonlinear.solver
        self._failed = snes.getConvergedReason() <= 0
        self.newton_iterations.append(snes.getIterationNumber())
        with p.timer("monolithic", "other"):
            self._scatter()

    def _gather(self) -> None:
        """Predicted iterates of the partitioned problem -> U."""
        p = self.p
        a = self.U.x.array
        ch, ns = p.ch["new"].x.array, p.ns["new"].x.array
        a[self.maps[0]] = ch[p.map_phi]
        a[self.maps[1]] = ch[p.map_m]
        self._B_full.interpolate(self._B_full_expr)
        a[self.maps[2]] = self._B_full.x.array
        a[self.maps[3]] = ns[p.map_v]
        a[self.maps[4]] = ns[p.map_p]

    def _scatter(self) -> None:
        """U -> the partitioned problem's iterate κ+1 (pressure to mean zero)."""
        p = self.p
        a = self.U.x.array
        ch, ns = p.ch["new"].x.array, p.ns["new"].x.array
        ch[p.map_phi] = a[self.maps[0]]
        ch[p.map_m] = a[self.maps[1]]
        self._B_full.x.array[:] = a[self.maps[2]]
        self._B_sym.interpolate(self._B_sym_expr)
        p.B["new"].x.array[:] = self._B_sym.x.array
        ns[p.map_v] = a[self.maps[3]]
        ns[p.map_p] = a[self.maps[4]]
        p.navier_stokes.normalise_pressure()
