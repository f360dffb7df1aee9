"""The discrete diffuse-interface FSI problem: spaces, fields, the three linear
sub-problems of Algorithm 1 and the extrapolation to t^{n+1}.

:class:`FSIProblem` implements the :class:`diffuse_fsi.scheme.CoupledProblem`
protocol; :mod:`diffuse_fsi.scheme` owns the loops and knows no physics.

Fields and time levels (each a ``dolfinx.fem.Function``):

==========  ============================  =====================================
name        space                         levels held
==========  ============================  =====================================
``ch``      P_k × P_k  (φ, m)             iterate κ+1, iterate κ, n, n−1
``B``       symmetric d×d P_k             iterate κ+1, iterate κ, n, n−1
``ns``      P_k^d × P_{k−1}  (v, p)       iterate κ+1, iterate κ, n, n−1
==========  ============================  =====================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import basix.ufl
import dolfinx.fem as fem
import numpy as np
import ufl
from dolfinx import mesh as dmesh
from mpi4py import MPI

from diffuse_fsi.forms import (
    cahn_hilliard_residual,
    elastic_tensor_residual,
    navier_stokes_residual,
)
from diffuse_fsi.linalg import LinearSolveError, LinearSolver, paired_rows
from diffuse_fsi.materials import MaterialLaws
from diffuse_fsi.mesh import cell_sizes
from diffuse_fsi.forms.cahn_hilliard import phase_strong_residual
from diffuse_fsi.forms.elastic_tensor import elastic_tensor_strong_residual
from diffuse_fsi.forms.navier_stokes import momentum_strong_residual
from diffuse_fsi.parameters import (
    Discretisation,
    Physics,
    SolverOptions,
    Stabilisation,
    SubIterationControl,
)
from diffuse_fsi.scheme import SweepError
from diffuse_fsi.timing import PhaseTimer

#: A field given as a UFL expression of the spatial coordinate x and time t.
SpaceTimeExpr = Callable[[Any, Any], Any]


@dataclass(frozen=True)
class VelocityDirichlet:
    """v = ``value(x, t)`` on the facets ``facets`` (``value=None``: no-slip).

    With ``component`` set, only that velocity component is prescribed (the
    value is then a scalar expression); e.g. free slip on an axis-aligned wall
    prescribes the normal component v·n = 0 and leaves the tangential traction free.
    """

    facets: np.ndarray
    value: SpaceTimeExpr | None = None
    component: int | None = None


@dataclass(frozen=True)
class PhaseDirichlet:
    """φ = ``value`` on ``facets`` (the paper's no-wetting contact: φ = 1)."""

    facets: np.ndarray
    value: float = 1.0


@dataclass(frozen=True)
class ExactSolution:
    """Exact fields for manufactured solutions, as UFL of (x, t).

    ``t`` is passed as a ``ufl.Variable`` so time derivatives are taken
    symbolically. ``m`` may be omitted: it then follows from (m4).
    """

    v: SpaceTimeExpr
    p: SpaceTimeExpr
    phi: SpaceTimeExpr
    B: SpaceTimeExpr
    m: SpaceTimeExpr | None = None


@dataclass
class InitialData:
    """Initial fields as UFL expressions of x (``None``: v = 0, B = I)."""

    phi: Callable[[Any], Any]
    v: Callable[[Any], Any] | None = None
    B: Callable[[Any], Any] | None = None


class FSIProblem:
    """Algorithm 1's sub-problems on a fixed mesh (docs/theory/scheme.md,
    docs/theory/weak-forms.md)."""

    field_names = ("v", "phi", "B")

    def __init__(
        self,
        mesh: dmesh.Mesh,
        physics: Physics,
        *,
        initial: InitialData | None = None,
        velocity_bcs: Sequence[VelocityDirichlet] = (),
        phase_bcs: Sequence[PhaseDirichlet] = (),
        exact: ExactSolution | None = None,
        discretisation: Discretisation = Discretisation(),
        solver_options: SolverOptions = SolverOptions(),
        body_force: SpaceTimeExpr | None = None,
        pressure_nullspace: bool | None = None,
        timer: PhaseTimer | None = None,
        forcing_quadrature_degree: int = 8,
        mass_correction: bool = False,
        stabilisation: Stabilisation = Stabilisation(),
        frozen_operators: bool = False,
    ) -> None:
        self.mesh = mesh
        self.frozen_operators = frozen_operators
        self._dt: float | None = None  # Δt of the step being prepared
        self._cfl_data: tuple[np.ndarray, fem.Function, fem.Function] | None = None  # h_K, v and φ at midpoints (time.cfl)
        self.stabilisation = stabilisation
        self.comm = mesh.comm
        self.physics = physics
        self.disc = discretisation
        self.timer = timer if timer is not None else PhaseTimer()
        self.exact = exact
        self.solver_options = solver_options
        d = mesh.geometry.dim
        self.dim = d
        cell = mesh.basix_cell()

        # --- spaces -------------------------------------------------------
        e_phi = basix.ufl.element("Lagrange", cell, discretisation.degree_phi)
        e_v = basix.ufl.element("Lagrange", cell, discretisation.degree_v, shape=(d,))
        e_p = basix.ufl.element("Lagrange", cell, discretisation.degree_p)
        e_B = basix.ufl.element(
            "Lagrange", cell, discretisation.degree_B, shape=(d, d), symmetry=True
        )
        self.W_ch = fem.functionspace(mesh, basix.ufl.mixed_element([e_phi, e_phi]))
        self.W_ns = fem.functionspace(mesh, basix.ufl.mixed_element([e_v, e_p]))
        self.V_B = fem.functionspace(mesh, e_B)
        self.V_phi, self.map_phi = self.W_ch.sub(0).collapse()
        self.V_m, self.map_m = self.W_ch.sub(1).collapse()
        self.V_v, self.map_v = self.W_ns.sub(0).collapse()
        self.V_p, self.map_p = self.W_ns.sub(1).collapse()
        self.map_phi = np.asarray(self.map_phi).ravel()
        self.map_m = np.asarray(self.map_m).ravel()
        self.map_v = np.asarray(self.map_v).ravel()
        self.map_p = np.asarray(self.map_p).ravel()

        # --- fields: iterate κ+1, iterate κ, level n, level n−1 -------------
        def levels(V: fem.FunctionSpace, name: str) -> dict[str, fem.Function]:
            return {k: fem.Function(V, name=f"{name}_{k}") for k in ("new", "prev", "n", "nm1")}

        self.ch = levels(self.W_ch, "ch")
        self.B = levels(self.V_B, "B")
        self.ns = levels(self.W_ns, "ns")

        # --- constants: parameters are UFL constants (kernels reused) ------
        def const(value: float) -> fem.Constant:
            return fem.Constant(mesh, np.float64(value))

        p = physics
        self.t = const(0.0)  # the time at which data and forcing are evaluated
        self.half_dt = const(1.0)  # Δt/2
        self.materials = MaterialLaws(
            rho_F=const(p.rho_F),
            rho_S=const(p.rho_S),
            mu_F=const(p.mu_F),
            mu_S=const(p.mu_S),
            G_F=const(p.G_F),
            G_S=const(p.G_S),
            alpha_F=const(p.alpha_F),
            mobility=const(p.mobility),
            mobility_kind=p.mobility_kind,
            clip_phi=p.clip_phi,
            fraction=p.fraction,
        )
        self.gamma = const(p.gamma)
        self.eps = const(p.eps)
        self.delta_stab = const(p.delta_stab)
        x = ufl.SpatialCoordinate(mesh)
        self.x = x
        if body_force is not None:
            self.body_force = body_force(x, self.t)
        else:
            bf = tuple(p.body_force) + (0.0,) * (d - len(p.body_force))
            self.body_force = fem.Constant(mesh, np.array(bf[:d], dtype=np.float64))

        # --- boundary conditions -------------------------------------------
        fdim = mesh.topology.dim - 1
        mesh.topology.create_connectivity(fdim, mesh.topology.dim)
        self._velocity_data: list[tuple[fem.Function, fem.Expression | None, str]] = []
        self.bcs_ns: list[fem.DirichletBC] = []
        #: (spec, value at t^{n+1/2}) per velocity condition, for other solvers
        self.velocity_half_values: list[tuple[VelocityDirichlet, fem.Function]] = []
        self.bcs_proj: list[fem.DirichletBC] = []
        for bc in velocity_bcs:
            c = bc.component
            W_sub = self.W_ns.sub(0) if c is None else self.W_ns.sub(0).sub(c)
            V_sub = self.V_v if c is None else self.V_v.sub(c)
            V_val = V_sub.collapse()[0] if c is not None else self.V_v
            for target, bc_list in (("half", self.bcs_ns), ("full", self.bcs_proj)):
                g = fem.Function(V_val)
                expr = None
                if bc.value is not None:
                    expr = fem.Expression(bc.value(x, self.t), V_val.element.interpolation_points)
                self._velocity_data.append((g, expr, target))
                if target == "half":
                    self.velocity_half_values.append((bc, g))
                    dofs = fem.locate_dofs_topological((W_sub, V_val), fdim, bc.facets)
                    bc_list.append(fem.dirichletbc(g, dofs, W_sub))
                elif c is None:
                    dofs = fem.locate_dofs_topological(self.V_v, fdim, bc.facets)
                    bc_list.append(fem.dirichletbc(g, dofs))
                else:
                    dofs = fem.locate_dofs_topological((V_sub, V_val), fdim, bc.facets)
                    bc_list.append(fem.dirichletbc(g, dofs, V_sub))
        self.bcs_ch: list[fem.DirichletBC] = []
        self._phase_bc_dofs: list[tuple[np.ndarray, float]] = []
        self.phase_bc_specs = list(phase_bcs)
        for bc in phase_bcs:
            g = fem.Function(self.V_phi)
            g.x.array[:] = bc.value
            dofs = fem.locate_dofs_topological((self.W_ch.sub(0), self.V_phi), fdim, bc.facets)
            self.bcs_ch.append(fem.dirichletbc(g, dofs, self.W_ch.sub(0)))
            self._phase_bc_dofs.append((np.asarray(dofs[0]), bc.value))
        if pressure_nullspace is None:
            # p is determined up to a constant iff v is prescribed on all of ∂Ω
            pressure_nullspace = self._covers_boundary([bc.facets for bc in velocity_bcs])
        self.pressure_nullspace = pressure_nullspace

        self.mass_correction = mass_correction
        self.mass_target: float | None = None
        #: the interface points this mesh was refined around (diffuse_fsi.remesh;
        #: None for the case's own mesh), kept in checkpoints to rebuild it
        self.mesh_points: np.ndarray | None = None
        self.increment_floor = SubIterationControl().increment_floor
        self._build_forms(forcing_quadrature_degree)
        self._build_relaxation()
        self._build_diagnostics()
        if initial is not None:
            self.set_initial(initial)
        self.dt_prev: float | None = None

    # ------------------------------------------------------------------
    def _covers_boundary(self, facet_sets: list[np.ndarray]) -> bool:
        boundary = dmesh.exterior_facet_indices(self.mesh.topology)
        covered = np.unique(np.concatenate(facet_sets)) if facet_sets else np.empty(0, np.int32)
        missing = np.setdiff1d(boundary, covered).size
        return self.comm.allreduce(missing, op=MPI.SUM) == 0

    def _build_forms(self, qdeg: int) -> None:
        mat = self.materials
        hdt = self.half_dt
        dx = ufl.dx(domain=self.mesh)
        dx_exact = ufl.dx(domain=self.mesh, metadata={"quadrature_degree": qdeg})
        # the Galerkin terms of the three sub-problems (discretisation.quadrature_degree)
        q_gal = self.disc.quadrature_degree
        dx_gal = ufl.dx(domain=self.mesh, metadata={"quadrature_degree": q_gal}) if q_gal else dx
        trace_term = self.physics.trace_term

        phi_n, _ = ufl.split(self.ch["n"])
        phi_k, _ = ufl.split(self.ch["prev"])
        phi_new, m_new = ufl.split(self.ch["new"])
        v_n, _ = ufl.split(self.ns["n"])
        v_k, _ = ufl.split(self.ns["prev"])
        B_n, B_k, B_new = self.B["n"], self.B["prev"], self.B["new"]
        if not self.physics.elastic:
            B_new = ufl.Identity(self.dim)

        exact = self._exact_fields() if self.exact is not None else None
        # stabilisation (docs/theory/stabilisation.md): cell size and the regularised lagged speed
        stab = self.stabilisation
        h = ufl.CellDiameter(self.mesh)
        speed = ufl.sqrt(ufl.dot(v_k, v_k) + 1e-24)
        # the transient streamline weight of the φ and B transports: c ((2/(Δt/2))² + (2|v_κ|/h)²)^(−1/2)
        tau_transient = ((2.0 / hdt) ** 2 + (2.0 * speed / h) ** 2) ** -0.5
        qd = self.disc
        q_ns = stab.quadrature_degree or 2 * qd.degree_v
        q_B = stab.quadrature_degree or qd.degree_B + qd.degree_v
        dx_ns = ufl.dx(domain=self.mesh, metadata={"quadrature_degree": q_ns})
        dx_B = ufl.dx(domain=self.mesh, metadata={"quadrature_degree": q_B})
        q_ch = stab.quadrature_degree or qd.degree_phi + qd.degree_v
        dx_ch = ufl.dx(domain=self.mesh, metadata={"quadrature_degree": q_ch})

        # --- Cahn–Hilliard (m3)–(m4) ---------------------------------------
        phi, m = ufl.TrialFunctions(self.W_ch)
        psi, kappa = ufl.TestFunctions(self.W_ch)
        tau_phi, source_phi = None, None
        if stab.supg_phi > 0:
            tau_phi = stab.supg_phi * tau_transient
            if exact is not None:
                source_phi = phase_strong_residual(
                    exact["phi"], exact["m"], phi_t=exact["phi_t"], v=exact["v"], phi_lagged=exact["phi"],
                    materials=mat,
                )  # fmt: skip
        F = cahn_hilliard_residual(
            phi, m, psi, kappa,
            phi_t=(phi - phi_n) / hdt, v=v_k, phi_lagged=phi_k, materials=mat,
            gamma=self.gamma, eps=self.eps,
            B_lagged=B_k if (trace_term and self.physics.elastic) else None, dx=dx_gal,
            supg_tau=tau_phi, source=source_phi, dx_stab=dx_ch,
        )  # fmt: skip
        L_step = None
        if exact is not None:
            L_step = cahn_hilliard_residual(
                exact["phi"], exact["m"], psi, kappa,
                phi_t=exact["phi_t"], v=exact["v"], phi_lagged=exact["phi"], materials=mat,
                gamma=self.gamma, eps=self.eps,
                B_lagged=exact["B"] if trace_term else None, dx=dx_exact,
            )  # fmt: skip
        ch_opts = self._opts("cahn_hilliard")
        # swap_rows: (m4) and (m3) rows exchanged node-wise, so that the diagonal blocks
        # are mass matrices (for fieldsplit/Schur preconditioners; linalg.paired_rows)
        row_swap = None
        if ch_opts.pop("swap_rows", False):
            n_owned = self.W_ch.dofmap.index_map.size_local * self.W_ch.dofmap.index_map_bs
            row_swap = paired_rows(self.map_m, self.map_phi, n_owned, self.bcs_ch)
        self.ch_solver = LinearSolver(
            "cahn_hilliard", ufl.lhs(F), ufl.rhs(F), self.ch["new"], self.bcs_ch,
            L_step=L_step, petsc_options=ch_opts,
            fields=[("phi", self.map_phi), ("m", self.map_m)], timer=self.timer,
            frozen=self.frozen_operators, row_swap=row_swap,
        )  # fmt: skip

        # --- transport of B (m5) -------------------------------------------
        if self.physics.elastic:
            Bt = ufl.TrialFunction(self.V_B)
            A = ufl.TestFunction(self.V_B)
            tau_B, source_B = None, None
            if stab.supg_B > 0:
                tau_B = stab.supg_B * tau_transient
                if exact is not None:
                    source_B = elastic_tensor_strong_residual(
                        exact["B"], B_t=exact["B_t"], v=exact["v"], phi=exact["phi"], materials=mat,
                        delta_stab=self.delta_stab,
                    )  # fmt: skip
            F = elastic_tensor_residual(
                Bt, A, B_t=(Bt - B_n) / hdt, v=v_k, phi=phi_new, materials=mat,
                delta_stab=self.delta_stab, dx=dx_gal, supg_tau=tau_B, source=source_B, dx_stab=dx_B,
            )  # fmt: skip
            L_step = None
            if exact is not None:
                L_step = elastic_tensor_residual(
                    exact["B"], A, B_t=exact["B_t"], v=exact["v"], phi=exact["phi"],
                    materials=mat, delta_stab=self.delta_stab, dx=dx_exact,
                )  # fmt: skip
            self.B_solver: LinearSolver | None = LinearSolver(
                "elastic_tensor", ufl.lhs(F), ufl.rhs(F), self.B["new"], [],
                L_step=L_step, petsc_options=self._opts("elastic_tensor"), timer=self.timer,
                frozen=self.frozen_operators,
            )  # fmt: skip
            self._B_damping: tuple[fem.Function, fem.Expression, np.ndarray, int] | None = None
            if stab.B_extrapolation == "damped":
                # nodal weight w(z) of the damped extrapolation (Stabilisation.B_extrapolation)
                V_w, to_B = self.B["new"].function_space.sub(0).collapse()
                g = mat.G(phi_new)
                a = mat.alpha(phi_new) * hdt
                tiny = 1e-30  # w = 1 where G = α = 0 (no relaxation to damp)
                w_expr = (g * g + g * a + tiny) / (g * g + g * a + a * a + tiny)
                w_fun = fem.Function(V_w)
                bs = self.B["new"].function_space.dofmap.index_map_bs
                node = np.asarray(to_B) // bs  # the B node of each scalar dof
                self._B_damping = (w_fun, fem.Expression(w_expr, V_w.element.interpolation_points), node, bs)
        else:
            self.B_solver = None
            self._B_damping = None
            for f in self.B.values():
                self._interpolate(f, ufl.Identity(self.dim))

        # --- Navier–Stokes (m1)–(m2) ---------------------------------------
        v, pr = ufl.TrialFunctions(self.W_ns)
        z, q = ufl.TestFunctions(self.W_ns)
        tau_M, grad_div, source_v = None, None, None
        if stab.supg_ns > 0:
            nu = mat.mu(phi_new) / mat.rho(phi_new)
            tau_M = stab.supg_ns * ((2.0 / hdt) ** 2 + (2.0 * speed / h) ** 2 + 9.0 * (4.0 * nu / h**2) ** 2) ** -0.5
            if exact is not None:
                source_v = momentum_strong_residual(
                    exact["v"], exact["p"], rho_v_t=exact["rho_v_t"], v_conv=exact["v"],
                    phi=exact["phi"], m=exact["m"],
                    B=exact["B"] if self.physics.elastic else ufl.Identity(self.dim),
                    materials=mat, gamma=self.gamma, eps=self.eps, body_force=self.body_force,
                )  # fmt: skip
        if stab.grad_div > 0:
            grad_div = stab.grad_div * mat.rho(phi_new) * h * speed
        F = navier_stokes_residual(
            v, pr, z, q,
            rho_v_t=(mat.rho(phi_new) * v - mat.rho(phi_n) * v_n) / hdt, v_conv=v_k,
            phi=phi_new, m=m_new, B=B_new, materials=mat, gamma=self.gamma, eps=self.eps,
            body_force=self.body_force, dx=dx_gal, supg_tau=tau_M, grad_div=grad_div, source=source_v,
            dx_stab=dx_ns,
        )  # fmt: skip
        L_step = None
        if exact is not None:
            L_step = navier_stokes_residual(
                exact["v"], exact["p"], z, q,
                rho_v_t=exact["rho_v_t"], v_conv=exact["v"], phi=exact["phi"], m=exact["m"],
                B=exact["B"] if self.physics.elastic else ufl.Identity(self.dim),
                materials=mat, gamma=self.gamma, eps=self.eps,
                body_force=self.body_force, dx=dx_exact,
            )  # fmt: skip
        self.ns_solver = LinearSolver(
            "navier_stokes", ufl.lhs(F), ufl.rhs(F), self.ns["new"], self.bcs_ns,
            L_step=L_step, petsc_options=self._opts("navier_stokes"),
            nullspace_dofs=self.map_p if self.pressure_nullspace else None,
            fields=[("u", self.map_v), ("p", self.map_p)], timer=self.timer,
            frozen=self.frozen_operators,
        )  # fmt: skip
        self._p_mean = fem.form(ufl.split(self.ns["new"])[1] * dx)
        self._volume = self.comm.allreduce(
            fem.assemble_scalar(fem.form(fem.Constant(self.mesh, 1.0) * dx)), op=MPI.SUM
        )

        # --- ρ-weighted L² projection of the extrapolated momentum (ex1) ----
        self.phi_np1 = fem.Function(self.V_phi, name="phi_np1")
        self.v_np1 = fem.Function(self.V_v, name="v_np1")
        u = ufl.TrialFunction(self.V_v)
        w = ufl.TestFunction(self.V_v)
        a = mat.rho(self.phi_np1) * ufl.inner(u, w) * dx
        L = ufl.inner(2.0 * mat.rho(phi_new) * ufl.split(self.ns["new"])[0] - mat.rho(phi_n) * v_n, w) * dx
        self.proj_solver = LinearSolver(
            "projection", a, L, self.v_np1, self.bcs_proj,
            petsc_options=self._opts("projection"), timer=self.timer,
        )  # fmt: skip

        # --- increments and norms of the sub-iteration -----------------------
        v_new = ufl.split(self.ns["new"])[0]

        def sq(e: Any) -> fem.Form:
            return fem.form(ufl.inner(e, e) * dx)

        self._increment_forms = {"v": (sq(v_new - v_k), sq(v_new)), "phi": (sq(phi_new - phi_k), sq(phi_new))}
        if self.physics.elastic:
            self._increment_forms["B"] = (sq(self.B["new"] - B_k), sq(self.B["new"]))

    def _opts(self, name: str) -> dict[str, Any]:
        return dict(getattr(self.solver_options, name))

    def _exact_fields(self) -> dict[str, Any]:
        """Exact fields at the (variable) time t, and their time derivatives."""
        assert self.exact is not None
        x = self.x
        tv = ufl.variable(self.t)
        ex = self.exact
        mat = self.materials
        phi = ex.phi(x, tv)
        v = ex.v(x, tv)
        B = ex.B(x, tv)
        p = ex.p(x, tv)
        if ex.m is not None:
            m = ex.m(x, tv)
        else:  # (m4) in strong form
            from diffuse_fsi.materials import double_well_derivative

            m = self.gamma * (
                double_well_derivative(phi) / self.eps - self.eps * ufl.div(ufl.grad(phi))
            )
            if self.physics.trace_term:
                m = m + 0.5 * mat.dG_dphi() * ufl.tr(B)
        return {
            "phi": phi,
            "v": v,
            "B": B,
            "p": p,
            "m": m,
            "phi_t": ufl.diff(phi, tv),
            "B_t": ufl.diff(B, tv),
            "rho_v_t": ufl.diff(mat.rho(phi) * v, tv),
        }

    def _build_diagnostics(self) -> None:
        dx = ufl.dx(domain=self.mesh)
        self._mass_forms = {key: fem.form(ufl.split(self.ch[key])[0] * dx) for key in ("n", "nm1")}
        self._weight = fem.Function(self.V_phi)
        self._weight_form = fem.form(self._weight * dx)

    # ------------------------------------------------------------------
    def _interpolate(self, f: fem.Function, expr: Any) -> None:
        if not ufl.domain.extract_domains(expr):
            # a constant expression (e.g. B = I): attach the mesh through a zero Constant
            expr = expr + fem.Constant(self.mesh, 0.0) * expr
        e = fem.Expression(expr, f.function_space.element.interpolation_points)
        f.interpolate(e)

    def _assign_sub(self, target: fem.Function, dof_map: np.ndarray, source: fem.Function) -> None:
        target.x.array[dof_map] = source.x.array

    def set_initial(self, initial: InitialData) -> None:
        """Set levels n and n−1 (and the iterates) from UFL expressions of x."""
        x = self.x
        phi0 = fem.Function(self.V_phi)
        self._interpolate(phi0, initial.phi(x))
        for dofs, value in self._phase_bc_dofs:
            # the no-wetting value holds from t = 0 on the Dirichlet facets
            phi0.x.array[self._collapsed(dofs, self.map_phi)] = value
        v0 = fem.Function(self.V_v)
        if initial.v is not None:
            self._interpolate(v0, initial.v(x))
        B0 = initial.B(x) if initial.B is not None else ufl.Identity(self.dim)
        for key in ("n", "nm1", "prev", "new"):
            self._assign_sub(self.ch[key], self.map_phi, phi0)
            self.ns[key].x.array[:] = 0.0
            self._assign_sub(self.ns[key], self.map_v, v0)
            self._interpolate(self.B[key], B0)
        # m at t = 0 is not needed by the scheme (it is an unknown of every
        # half step); it is left zero until the first step.
        self.dt_prev = None
        self.mass_target = self.mass()

    def set_initial_exact(self, t0: float = 0.0) -> None:
        """Set levels n and n−1 from the exact solution at ``t0`` (n = 0: z^{−1} = z^0)."""
        assert self.exact is not None
        ex = self.exact
        tc = fem.Constant(self.mesh, np.float64(t0))
        self.set_initial(
            InitialData(
                phi=lambda x: ex.phi(x, tc),
                v=lambda x: ex.v(x, tc),
                B=lambda x: ex.B(x, tc),
            )
        )

    def _collapsed(self, dofs_in_mixed: np.ndarray, dof_map: np.ndarray) -> np.ndarray:
        """Map indices of a mixed space to the collapsed sub-space."""
        inverse = np.full(max(int(dof_map.max(initial=-1)) + 1, 1), -1, dtype=np.int64)
        inverse[dof_map] = np.arange(dof_map.size)
        return inverse[dofs_in_mixed]

    # --- the CoupledProblem protocol -------------------------------------
    def prepare_step(self, t_n: float, dt: float) -> None:
        """Set Δt/2 and t^{n+1/2}; update the data evaluated there."""
        self.half_dt.value = 0.5 * dt
        self._t_n = t_n
        self._dt = dt
        self._set_time(t_n + 0.5 * dt, "half")
        self._iterate_scales = None  # Anderson's per-field scales, fixed within a step
        self.refresh_operators()  # frozen operators: factorised at the first sweep of each step
        for solver in self.solvers():
            solver.update_step_terms()

    def destroy(self) -> None:
        """Free the PETSc objects (matrices, MUMPS factors, KSPs) now, not when the
        garbage collector reaches this problem's reference cycles: a remesh replaces
        the problem every few steps, and the factors of a 270k-unknown system are
        hundreds of MB."""
        for solver in (*self.solvers(), self.proj_solver):
            solver.destroy()

    def use_frozen_operators(self, flag: bool, subproblems: Sequence[str] | None = None) -> None:
        """Switch the sub-problem solvers between frozen operators and exact sweeps
        (the scheme retries a failed frozen step with exact sweeps): all of them, or
        those named in ``subproblems`` (the others keep their factors)."""
        for solver in self.solvers():
            if subproblems is not None and solver.name not in subproblems:
                continue
            solver.frozen = flag and solver.R is not None  # R: built for frozen operators
            solver.refresh()

    def refresh_operators(self) -> None:
        """Re-assemble and re-factorise every sub-problem at the next sweep (frozen operators)."""
        for solver in self.solvers():
            solver.refresh()

    def _set_time(self, t: float, target: str) -> None:
        self.t.value = t
        for g, expr, tgt in self._velocity_data:
            if tgt == target and expr is not None:
                g.interpolate(expr)

    def solvers(self) -> list[LinearSolver]:
        return [s for s in (self.ch_solver, self.B_solver, self.ns_solver) if s is not None]

    def predict(self) -> None:
        """Initial guesses z_(0) = z^n + r (z^n − z^{n−1}), r = (Δt/2)/Δt_prev
        (r = ½: the paper's 3/2 z^n − 1/2 z^{n−1}); n = 0: z^{−1} = z^0."""
        r = 0.5 * self._dt / self.dt_prev if self.dt_prev else 0.0
        for levels in (self.ch, self.B, self.ns):
            prev, n, nm1 = levels["prev"].x.array, levels["n"].x.array, levels["nm1"].x.array
            prev[:] = (1.0 + r) * n - r * nm1
            levels["new"].x.array[:] = prev

    def substeps(self) -> list[tuple[str, Callable[[], None]]]:
        """The sweep CH → B → NS of Algorithm 1; a linear solve that fails ends the
        sweep as a :class:`~diffuse_fsi.scheme.SweepError` (a diverged attempt)."""
        steps: list[tuple[str, Callable[[], None]]] = [("cahn_hilliard", self.solve_cahn_hilliard)]
        if self.B_solver is not None:
            steps.append(("elastic_tensor", self.solve_elastic_tensor))
        steps.append(("navier_stokes", self.solve_navier_stokes))
        return [(name, _reported_as_sweep_error(solve)) for name, solve in steps]

    def solve_cahn_hilliard(self) -> None:
        self.ch_solver.solve()

    def solve_elastic_tensor(self) -> None:
        assert self.B_solver is not None
        self.B_solver.solve()

    def solve_navier_stokes(self) -> None:
        self.ns_solver.solve()
        if self.pressure_nullspace:
            with self.timer("navier_stokes", "other"):
                mean = self.comm.allreduce(fem.assemble_scalar(self._p_mean), op=MPI.SUM) / self._volume
                self.ns["new"].x.array[self.map_p] -= mean

    def store_iterate(self) -> None:
        """iterate κ ← iterate κ+1."""
        for levels in (self.ch, self.B, self.ns):
            levels["prev"].x.array[:] = levels["new"].x.array

    def increments(self) -> dict[str, float]:
        """Relative L² increments ‖z_{κ+1} − z_κ‖ / ‖z_{κ+1}‖ of v, φ, B."""
        with self.timer("scheme", "increments"):
            local = np.array(
                [fem.assemble_scalar(f) for pair in self._increment_forms.values() for f in pair]
            )
            total = self.comm.allreduce(local, op=MPI.SUM)
        out = {}
        for i, name in enumerate(self._increment_forms):
            diff, norm = np.sqrt(max(total[2 * i], 0.0)), np.sqrt(max(total[2 * i + 1], 0.0))
            # relative, with an absolute floor so that a field at rest (v ~ 1e-17 of
            # round-off) does not read as an O(1) relative change
            out[name] = float(diff / max(norm, self.increment_floor))
        return out

    # --- Aitken / Anderson acceleration (scheme.RelaxableProblem, AcceleratedProblem)
    def _build_relaxation(self) -> None:
        """(levels, owned dof indices) of the unknowns the acceleration acts on: φ and m,
        B, v (not p, which is not an input of the sweep)."""
        self._iterate_scales: list[float] | None = None  # Anderson's, fixed within a step

        def owned(V: fem.FunctionSpace) -> int:
            return V.dofmap.index_map.size_local * V.dofmap.index_map_bs

        self._relax_blocks = [(self.ch, np.arange(owned(self.W_ch)))]
        if self.B_solver is not None:
            self._relax_blocks.append((self.B, np.arange(owned(self.V_B))))
        n_ns = owned(self.W_ns)
        self._relax_blocks.append((self.ns, np.sort(self.map_v[self.map_v < n_ns])))

    def _block_scales(self) -> list[float]:
        """1/‖z̃_{κ+1}‖ (ℓ², with the increment floor) of each relaxed field."""
        scales = []
        for levels, idx in self._relax_blocks:
            new = levels["new"].x.array[idx]
            norm = np.sqrt(self.comm.allreduce(float(new @ new), op=MPI.SUM))
            scales.append(1.0 / max(norm, self.increment_floor))
        return scales

    def sweep_residual(self) -> np.ndarray:
        """r = z̃_{κ+1} − z_κ on owned dofs, each field scaled by 1/‖z̃_{κ+1}‖ (ℓ²)."""
        blocks = zip(self._relax_blocks, self._block_scales())
        return np.concatenate([(lv["new"].x.array[i] - lv["prev"].x.array[i]) * c for (lv, i), c in blocks])

    def inner(self, a: np.ndarray, b: np.ndarray) -> float:
        return float(self.comm.allreduce(float(a @ b), op=MPI.SUM))

    def relax(self, omega: float) -> None:
        """z_{κ+1} ← z_κ + ω (z̃_{κ+1} − z_κ) for φ, m, B and v (ghosts updated)."""
        for levels, idx in self._relax_blocks:
            new, prev = levels["new"].x.array, levels["prev"].x.array
            new[idx] = prev[idx] + omega * (new[idx] - prev[idx])
        for levels in (self.ch, self.B, self.ns):
            levels["new"].x.scatter_forward()

    def iterate_pair(self) -> tuple[np.ndarray, np.ndarray]:
        """(z_κ, z̃_{κ+1}) on the owned dofs of φ, m, B and v, each field scaled by
        1/‖z̃‖ (ℓ²) of the first sweep of the step (fixed within the step, so that
        Anderson mixes differences in one set of coordinates)."""
        if self._iterate_scales is None:
            self._iterate_scales = self._block_scales()
        blocks = list(zip(self._relax_blocks, self._iterate_scales))
        prev = [levels["prev"].x.array[idx] * c for (levels, idx), c in blocks]
        new = [levels["new"].x.array[idx] * c for (levels, idx), c in blocks]
        return np.concatenate(prev), np.concatenate(new)

    def set_iterate(self, z: np.ndarray) -> None:
        """z_{κ+1} ← z (scaled as in :meth:`iterate_pair`) for φ, m, B and v (ghosts updated)."""
        start = 0
        for (levels, idx), c in zip(self._relax_blocks, self._iterate_scales):
            levels["new"].x.array[idx] = z[start : start + idx.size] / c
            start += idx.size
        for levels in (self.ch, self.B, self.ns):
            levels["new"].x.scatter_forward()

    def finish_step(self) -> None:
        """Extrapolate to t^{n+1} (eqs. ex1–ex3) and shift the time levels."""
        with self.timer("extrapolation", "other"):
            ch, B, ns = self.ch, self.B, self.ns
            # (ex3) φ^{n+1} = 2 φ^{n+1/2} − φ^n (m alike, for output)
            ch_np1 = 2.0 * ch["new"].x.array - ch["n"].x.array
            self.phi_np1.x.array[:] = ch_np1[self.map_phi]
            # (ex1) ρ(φ^{n+1}) v^{n+1} = 2 ρ(φ^{n+1/2}) v^{n+1/2} − ρ(φ^n) v^n,
            # an L² projection weighted by ρ(φ^{n+1}), with v^{n+1} = v_D(t^{n+1})
        self._set_time(self._t_n + self._dt, "full")
        self.proj_solver.solve()
        with self.timer("extrapolation", "other"):
            # the pressure is not a time level of the scheme: p^{n+1} is reported as
            # p^{n+1/2} (the extrapolation 2p^{n+1/2} − p^n oscillates undamped)
            ns_np1 = ns["new"].x.array.copy()
            ns_np1[self.map_v] = self.v_np1.x.array
            # (ex2) B^{n+1} = 2 B^{n+1/2} − B^n, or damped where the relaxation is stiff
            B_np1 = self._extrapolate_B()
            for levels, new in ((ch, ch_np1), (B, B_np1), (ns, ns_np1)):
                levels["nm1"].x.array[:] = levels["n"].x.array
                levels["n"].x.array[:] = new
        if self.mass_correction:
            self.correct_mass()
        self.dt_prev = self._dt

    def _extrapolate_B(self) -> np.ndarray:
        """B^{n+1} = B^{n+1/2} + w (B^{n+1/2} − Bⁿ): w ≡ 1 (eq. ex2, Crank–Nicolson) or,
        with ``B_extrapolation = "damped"``, w = (1 + z)/(1 + z + z²) at each node,
        z = α(φ^{n+1/2}) (Δt/2) / G(φ^{n+1/2}) (see Stabilisation)."""
        half, old = self.B["new"].x.array, self.B["n"].x.array
        if self._B_damping is None:
            return 2.0 * half - old
        w_fun, w_expr, node, bs = self._B_damping
        w_fun.interpolate(w_expr)
        w = np.empty(len(half) // bs)
        w[node] = w_fun.x.array
        return half + np.repeat(w, bs) * (half - old)

    def correct_mass(self, key: str = "n") -> float:
        """Restore ∫φⁿ to its initial value (docs/theory/departures.md, "Mass of φ
        and the mass correction"): φⁿ += c·w with the
        interface-localised weight w = (1 − φⁿ²)₊ (interpolated nodally, zero in the
        pure phases and on φ = ±1 Dirichlet walls) and c = (∫φ⁰ − ∫φⁿ) / ∫w.
        Returns c. The source is the ∫φ ∇·v defect of the weakly
        divergence-free Taylor–Hood velocity."""
        with self.timer("mass_correction", "other"):
            if self.mass_target is None:
                raise RuntimeError("mass_target unset: call set_initial first")
            phi = self.ch[key].x.array[self.map_phi]
            w = np.clip(1.0 - phi * phi, 0.0, None)
            self._weight.x.array[:] = w
            integral = self.comm.allreduce(fem.assemble_scalar(self._weight_form), op=MPI.SUM)
            if integral <= 0.0:
                return 0.0
            c = (self.mass_target - self.mass(key)) / integral
            self.ch[key].x.array[self.map_phi] += c * w
            return c

    def convective_dt(self, cfl: float, where: str = "everywhere") -> float:
        """The Courant step ``cfl · min_K h_K / |vⁿ(x_K)|`` (cell diameter, speed at the
        cell midpoint; ∞ at rest) over all cells, or (``where = "interface"``) over the
        cells where the profile is diffuse, |φⁿ(x_K)| < 0.9: the transport that the
        sub-iterations couple. The same on every rank."""
        if self._cfl_data is None:
            h = cell_sizes(self.mesh)  # diameters of the owned cells
            v_mid = fem.Function(fem.functionspace(self.mesh, ("DG", 0, (self.dim,))))
            phi_mid = fem.Function(fem.functionspace(self.mesh, ("DG", 0)))
            self._cfl_data = (h, v_mid, phi_mid)
        h, v_mid, phi_mid = self._cfl_data
        cells = slice(0, h.size)
        v_mid.interpolate(self.ns["n"].sub(0))
        v_cell = v_mid.x.array.reshape(-1, self.dim)[v_mid.function_space.dofmap.list[cells, 0]]
        ratio = np.linalg.norm(v_cell, axis=1) / h
        if where == "interface":
            phi_mid.interpolate(self.ch["n"].sub(0))
            ratio = ratio[np.abs(phi_mid.x.array[phi_mid.function_space.dofmap.list[cells, 0]]) < 0.9]
        rate = float(self.comm.allreduce(float(np.max(ratio, initial=0.0)), op=MPI.MAX))
        return cfl / rate if rate > 0.0 else math.inf

    # --- views -------------------------------------------------------------
    def mass(self, key: str = "n") -> float:
        """∫ φ dx at level ``key`` ("n" or "nm1")."""
        return float(self.comm.allreduce(fem.assemble_scalar(self._mass_forms[key]), op=MPI.SUM))

    def level(self, name: str, key: str = "n") -> Any:
        """A UFL view of field ``name`` ('v', 'p', 'phi', 'm', 'B') at level ``key``."""
        if name in ("phi", "m"):
            return ufl.split(self.ch[key])[("phi", "m").index(name)]
        if name in ("v", "p"):
            return ufl.split(self.ns[key])[("v", "p").index(name)]
        if name == "B":
            return self.B[key]
        raise KeyError(name)


def _reported_as_sweep_error(solve: Callable[[], None]) -> Callable[[], None]:
    def run() -> None:
        try:
            solve()
        except LinearSolveError as exc:
            raise SweepError(str(exc)) from exc

    return run
