"""The linear sub-problems of Algorithm 1 (docs/theory/scheme.md,
docs/theory/weak-forms.md), one object each: Cahn–Hilliard (m3)–(m4), the transport
of B (m5), Navier–Stokes (m1)–(m2), and the ρ-weighted L² projection of the
extrapolated momentum (ex1); and their Dirichlet data.

Each object builds its form from the Galerkin residual of :mod:`diffuse_fsi.forms`
plus the stabilisation terms of :mod:`diffuse_fsi.forms.stabilisation` that the
case switches on (one ``if`` each), with the manufactured forcing of
:mod:`diffuse_fsi.problem.manufactured` when an exact solution is given, and owns
the :class:`~diffuse_fsi.linalg.LinearSolver` of the form.

(~420 lines: four sub-problem classes and their Dirichlet data, each short.)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import dolfinx.fem as fem
import numpy as np
import ufl
from dolfinx import mesh as dmesh
from mpi4py import MPI

from diffuse_fsi.forms import (
    cahn_hilliard_residual,
    elastic_tensor_residual,
    navier_stokes_residual,
    sqrt_conformation_residual,
)
from diffuse_fsi.forms import stabilisation as st
from diffuse_fsi.linalg import (
    FormCache,
    LinearSolveError,
    LinearSolver,
    SystemForms,
    paired_rows,
    system_forms,
)
from diffuse_fsi.parameters import SolverOptions, Stabilisation
from diffuse_fsi.problem import manufactured as mf
from diffuse_fsi.problem.state import FieldState, SpaceTimeExpr, owned_size
from diffuse_fsi.scheme import SweepError
from diffuse_fsi.timing import PhaseTimer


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


class DirichletData:
    """The Dirichlet conditions on the problem's spaces: v at t^{n+1/2} (Navier–Stokes,
    ``ns``), v at t^{n+1} (the projection, ``projection``) and φ (Cahn–Hilliard,
    ``phase``). Time-dependent values are interpolated at the state's time ``t`` by
    :meth:`update`."""

    def __init__(
        self,
        state: FieldState,
        velocity_bcs: Sequence[VelocityDirichlet],
        phase_bcs: Sequence[PhaseDirichlet],
    ) -> None:
        mesh, x, t = state.mesh, state.x, state.t
        self.mesh = mesh
        fdim = mesh.topology.dim - 1
        mesh.topology.create_connectivity(fdim, mesh.topology.dim)
        self._velocity_data: list[tuple[fem.Function, fem.Expression | None, str]] = []
        self.ns: list[fem.DirichletBC] = []
        self.projection: list[fem.DirichletBC] = []
        #: (spec, value at t^{n+1/2}) per velocity condition, for other solvers
        self.velocity_half_values: list[tuple[VelocityDirichlet, fem.Function]] = []
        W_v, V_v = state.W_ns.sub(0), state.V_v
        for bc in velocity_bcs:
            c = bc.component
            W_sub = W_v if c is None else W_v.sub(c)
            V_sub = V_v if c is None else V_v.sub(c)
            V_val = V_sub.collapse()[0] if c is not None else V_v
            for target in ("half", "full"):
                g = fem.Function(V_val)
                expr = None
                if bc.value is not None:
                    expr = fem.Expression(bc.value(x, t), V_val.element.interpolation_points)
                self._velocity_data.append((g, expr, target))
                if target == "half":
                    self.velocity_half_values.append((bc, g))
                    dofs = fem.locate_dofs_topological((W_sub, V_val), fdim, bc.facets)
                    self.ns.append(fem.dirichletbc(g, dofs, W_sub))
                elif c is None:
                    dofs = fem.locate_dofs_topological(V_v, fdim, bc.facets)
                    self.projection.append(fem.dirichletbc(g, dofs))
                else:
                    dofs = fem.locate_dofs_topological((V_sub, V_val), fdim, bc.facets)
                    self.projection.append(fem.dirichletbc(g, dofs, V_sub))
        self.phase: list[fem.DirichletBC] = []
        #: (dofs in W_ch, value) of each φ condition
        self.phase_dofs: list[tuple[np.ndarray, float]] = []
        self.phase_specs = list(phase_bcs)
        W_phi = state.W_ch.sub(0)
        for bc in phase_bcs:
            g = fem.Function(state.V_phi)
            g.x.array[:] = bc.value
            dofs = fem.locate_dofs_topological((W_phi, state.V_phi), fdim, bc.facets)
            self.phase.append(fem.dirichletbc(g, dofs, W_phi))
            self.phase_dofs.append((np.asarray(dofs[0]), bc.value))
        self._velocity_facets = [bc.facets for bc in velocity_bcs]

    def update(self, target: str) -> None:
        """Interpolate the velocity data of ``target`` ("half": Navier–Stokes, "full":
        the projection) at the state's current time."""
        for g, expr, tgt in self._velocity_data:
            if tgt == target and expr is not None:
                g.interpolate(expr)

    def velocity_covers_boundary(self) -> bool:
        """Whether v is prescribed on all of ∂Ω (then p is determined up to a constant)."""
        boundary = dmesh.exterior_facet_indices(self.mesh.topology)
        sets = self._velocity_facets
        covered = np.unique(np.concatenate(sets)) if sets else np.empty(0, np.int32)
        missing = np.setdiff1d(boundary, covered).size
        return self.mesh.comm.allreduce(missing, op=MPI.SUM) == 0


@dataclass(frozen=True)
class SubproblemSetup:
    """What every sub-problem is built from."""

    state: FieldState
    stabilisation: Stabilisation
    #: the exact fields and their time derivatives (manufactured.exact_fields), or None
    exact: dict[str, Any] | None
    solver_options: SolverOptions
    timer: PhaseTimer
    frozen: bool
    #: the quadrature degree of the manufactured forcing
    forcing_degree: int = 8
    #: the compiled forms, kept across rebuilds on new meshes (None: compiled here)
    forms: FormCache | None = None

    def system(self, name: str, F: Any, u: fem.Function, L_step: Any | None = None) -> SystemForms:
        """The compiled forms of sub-problem ``name`` with residual form ``F`` (a = lhs F,
        L = rhs F) and, with frozen operators, the residual of its defect corrections."""
        with self.timer(name, "compile"):
            if self.forms is None:
                return system_forms(ufl.lhs(F), ufl.rhs(F), u, L_step=L_step, residual=self.frozen)
            return self.forms.system(name, F, u, L_step=L_step, residual=self.frozen)

    def dx(self, degree: int = 0) -> ufl.Measure:
        """The cell measure, with ``degree`` the quadrature degree (0: UFL's estimate)."""
        mesh = self.state.mesh
        return ufl.dx(domain=mesh, metadata={"quadrature_degree": degree}) if degree else ufl.dx(domain=mesh)

    @property
    def dx_galerkin(self) -> ufl.Measure:
        """The measure of the Galerkin terms (``Discretisation.quadrature_degree``)."""
        return self.dx(self.state.disc.quadrature_degree)

    @property
    def dx_sqrt_conformation(self) -> ufl.Measure:
        """The measure of the Galerkin terms of the square-root form of (m5): its spin
        and relaxation are rational in b_κ (b_κ⁻¹, 1/tr b_κ), for which UFL's estimate
        (10 for the default degrees) is no measure of accuracy; k_φ + 4 k_B (6 for P2 φ
        and P1 b: b_κ⁻¹ counted as degree k_B) unless ``quadrature_degree`` is set."""
        d = self.state.disc
        return self.dx(d.quadrature_degree or d.degree_phi + 4 * d.degree_B)

    def dx_stabilisation(self, subproblem: str) -> ufl.Measure:
        """The measure of the stabilisation terms of ``subproblem``."""
        d = self.state.disc
        degrees = st.quadrature_degrees(
            self.stabilisation.quadrature_degree,
            degree_v=d.degree_v,
            degree_phi=d.degree_phi,
            degree_B=d.degree_B,
        )
        return self.dx(degrees[subproblem])

    def options(self, name: str) -> dict[str, Any]:
        """A copy of the PETSc options of sub-problem ``name``."""
        return dict(getattr(self.solver_options, name))

    def lagged(self) -> tuple[Any, Any, Any]:
        """(v_κ, |v_κ|, h): the convecting velocity, its regularised speed and the cell
        diameter, which the streamline weights depend on."""
        v_k = self.state.level("v", "prev")
        return v_k, st.lagged_speed(v_k), ufl.CellDiameter(self.state.mesh)


class CahnHilliard:
    """(m3)–(m4) for (φ, m)_{κ+1} with v_κ, φ_κ (and B_κ for the trace term) lagged."""

    name = "cahn_hilliard"

    def __init__(self, setup: SubproblemSetup, bcs: list[fem.DirichletBC]) -> None:
        s, stab, ex = setup.state, setup.stabilisation, setup.exact
        mat, hdt = s.materials, s.half_dt
        v_k, speed, h = setup.lagged()
        phi, m = ufl.TrialFunctions(s.W_ch)
        psi, kappa = ufl.TestFunctions(s.W_ch)
        trace_term = s.physics.trace_term
        phi_t = (phi - s.level("phi", "n")) / hdt
        transport = dict(phi_t=phi_t, v=v_k, phi_lagged=s.level("phi", "prev"), materials=mat)
        F = cahn_hilliard_residual(
            phi, m, psi, kappa, **transport, gamma=s.gamma, eps=s.eps,
            B_lagged=s.conformation("prev") if (trace_term and s.physics.elastic) else None,
            dx=setup.dx_galerkin,
        )  # fmt: skip
        if stab.supg_phi > 0:
            F += st.phase_supg(
                phi, m, kappa, tau=st.tau_phase(stab.supg_phi, hdt, speed, h), **transport,
                source=mf.phase_source(ex, mat) if ex is not None else None,
                dx=setup.dx_stabilisation(self.name),
            )  # fmt: skip
        L_step = None
        if ex is not None:
            L_step = mf.cahn_hilliard_forcing(
                ex, psi, kappa, materials=mat, gamma=s.gamma, eps=s.eps, trace_term=trace_term,
                dx=setup.dx(setup.forcing_degree),
            )  # fmt: skip
        opts = setup.options(self.name)
        # swap_rows: (m4) and (m3) rows exchanged node-wise, so that the diagonal blocks
        # are mass matrices (for fieldsplit/Schur preconditioners; linalg.paired_rows)
        row_swap = None
        if opts.pop("swap_rows", False):
            row_swap = paired_rows(s.map_m, s.map_phi, owned_size(s.W_ch), bcs)
        self.solver = LinearSolver(
            self.name, setup.system(self.name, F, s.ch["new"], L_step), s.ch["new"], bcs,
            petsc_options=opts, fields=[("phi", s.map_phi), ("m", s.map_m)],
            timer=setup.timer, frozen=setup.frozen, row_swap=row_swap,
        )  # fmt: skip

    def solve(self) -> None:
        self.solver.solve()


class ElasticTensor:
    """(m5) for B_{κ+1} with v_κ lagged and φ = φ_{κ+1}, or (``physics.conformation =
    "sqrt"``) for its square root b_{κ+1} with v_κ and b_κ lagged; and the
    extrapolation (ex2)."""

    name = "elastic_tensor"

    def __init__(self, setup: SubproblemSetup) -> None:
        s, stab, ex = setup.state, setup.stabilisation, setup.exact
        mat, hdt = s.materials, s.half_dt
        self.state = s
        v_k, speed, h = setup.lagged()
        phi_new = s.level("phi", "new")
        conformation = s.physics.conformation
        Bt = ufl.TrialFunction(s.V_B)
        A = ufl.TestFunction(s.V_B)
        B_t = (Bt - s.B["n"]) / hdt
        transport = dict(v=v_k, phi=phi_new, materials=mat, delta_stab=s.delta_stab)
        # the square root b: the spin a(b_κ, ∇v_κ) and the linearised relaxation at b_κ
        lagged = {"b_lagged": s.B["prev"]} if conformation == "sqrt" else {}
        if lagged:
            dx = setup.dx_sqrt_conformation
            F = sqrt_conformation_residual(Bt, A, b_t=B_t, **transport, **lagged, dx=dx)
        else:
            F = elastic_tensor_residual(Bt, A, B_t=B_t, **transport, dx=setup.dx_galerkin)
        if stab.supg_B > 0:
            F += st.elastic_supg(
                Bt, A, tau=st.tau_elastic(stab.supg_B, hdt, speed, h), B_t=B_t, **transport, **lagged,
                source=mf.elastic_source(ex, mat, s.delta_stab, conformation) if ex is not None else None,
                dx=setup.dx_stabilisation(self.name),
            )  # fmt: skip
        L_step = None
        if ex is not None:
            L_step = mf.elastic_tensor_forcing(
                ex, A, materials=mat, delta_stab=s.delta_stab, dx=setup.dx(setup.forcing_degree),
                conformation=conformation,
            )  # fmt: skip
        self.solver = LinearSolver(
            self.name, setup.system(self.name, F, s.B["new"], L_step), s.B["new"], [],
            petsc_options=setup.options(self.name), timer=setup.timer, frozen=setup.frozen,
        )  # fmt: skip
        #: (weight, its expression, the B node of each scalar dof, block size) of the damped extrapolation
        self.damping: tuple[fem.Function, fem.Expression, np.ndarray, int] | None = None
        if stab.B_extrapolation == "damped":
            V_w, to_B = s.V_B.sub(0).collapse()
            w_expr = st.damped_extrapolation_weight(mat.G(phi_new), mat.alpha(phi_new) * hdt)
            bs = s.V_B.dofmap.index_map_bs
            node = np.asarray(to_B) // bs
            w_interpolation = fem.Expression(w_expr, V_w.element.interpolation_points)
            self.damping = (fem.Function(V_w), w_interpolation, node, bs)

    def solve(self) -> None:
        self.solver.solve()

    def extrapolate(self) -> np.ndarray:
        """B^{n+1} = B^{n+1/2} + w (B^{n+1/2} − Bⁿ): w ≡ 1 (eq. ex2, Crank–Nicolson) or,
        with ``B_extrapolation = "damped"``, the nodal weight of
        :func:`~diffuse_fsi.forms.stabilisation.damped_extrapolation_weight`; the
        square root b is extrapolated alike."""
        half, old = self.state.B["new"].x.array, self.state.B["n"].x.array
        if self.damping is None:
            return 2.0 * half - old
        w_fun, w_expr, node, bs = self.damping
        w_fun.interpolate(w_expr)
        w = np.empty(len(half) // bs)
        w[node] = w_fun.x.array
        return half + np.repeat(w, bs) * (half - old)


class NavierStokes:
    """(m1)–(m2) for (v, p)_{κ+1} with v_κ convecting and φ, m, B at κ+1 (p in L²₀
    when v is prescribed on all of ∂Ω: ``pressure_nullspace``)."""

    name = "navier_stokes"

    def __init__(self, setup: SubproblemSetup, bcs: list[fem.DirichletBC], pressure_nullspace: bool) -> None:
        s, stab, ex = setup.state, setup.stabilisation, setup.exact
        mat, hdt = s.materials, s.half_dt
        self.state, self.timer, self.pressure_nullspace = s, setup.timer, pressure_nullspace
        v_k, speed, h = setup.lagged()
        phi_new = s.level("phi", "new")
        v, pr = ufl.TrialFunctions(s.W_ns)
        z, q = ufl.TestFunctions(s.W_ns)
        elastic = s.physics.elastic
        rho_v_t = (mat.rho(phi_new) * v - mat.rho(s.level("phi", "n")) * s.level("v", "n")) / hdt
        momentum = dict(
            rho_v_t=rho_v_t, v_conv=v_k, phi=phi_new, m=s.level("m", "new"),
            B=s.conformation("new") if elastic else ufl.Identity(s.dim), materials=mat, gamma=s.gamma,
            eps=s.eps, body_force=s.body_force, elastic_stress=s.physics.elastic_stress,
        )  # fmt: skip
        F = navier_stokes_residual(v, pr, z, q, **momentum, dx=setup.dx_galerkin)
        dx_stab = setup.dx_stabilisation(self.name)
        if stab.supg_ns > 0:
            tau = st.tau_momentum(stab.supg_ns, hdt, speed, h, mat.mu(phi_new) / mat.rho(phi_new))
            source = None
            if ex is not None:
                source = mf.momentum_source(
                    ex, materials=mat, gamma=s.gamma, eps=s.eps, body_force=s.body_force, elastic=elastic,
                    elastic_stress=s.physics.elastic_stress,
                )
            F += st.momentum_supg(v, pr, z, tau=tau, **momentum, source=source, dx=dx_stab)
        if stab.grad_div > 0:
            tau_div = st.grad_div_coefficient(stab.grad_div, mat.rho(phi_new), h, speed)
            F += st.grad_div(v, z, coefficient=tau_div, dx=dx_stab)
        L_step = None
        if ex is not None:
            L_step = mf.navier_stokes_forcing(
                ex, z, q, materials=mat, gamma=s.gamma, eps=s.eps, body_force=s.body_force, elastic=elastic,
                elastic_stress=s.physics.elastic_stress, dx=setup.dx(setup.forcing_degree),
            )  # fmt: skip
        self.solver = LinearSolver(
            self.name, setup.system(self.name, F, s.ns["new"], L_step), s.ns["new"], bcs,
            petsc_options=setup.options(self.name),
            nullspace_dofs=s.map_p if pressure_nullspace else None,
            fields=[("u", s.map_v), ("p", s.map_p)], timer=setup.timer, frozen=setup.frozen,
        )  # fmt: skip
        dx = ufl.dx(domain=s.mesh)
        self._p_mean = fem.form(s.level("p", "new") * dx)
        volume = fem.assemble_scalar(fem.form(fem.Constant(s.mesh, 1.0) * dx))
        self._volume = s.comm.allreduce(volume, op=MPI.SUM)

    def solve(self) -> None:
        self.solver.solve()
        if self.pressure_nullspace:
            with self.timer(self.name, "other"):
                self.normalise_pressure()

    def normalise_pressure(self) -> None:
        """p_{κ+1} ← p_{κ+1} − its mean (with ``pressure_nullspace``; otherwise nothing)."""
        if self.pressure_nullspace:
            s = self.state
            mean = s.comm.allreduce(fem.assemble_scalar(self._p_mean), op=MPI.SUM) / self._volume
            s.ns["new"].x.array[s.map_p] -= mean


class Projection:
    """(ex1): ρ(φ^{n+1}) v^{n+1} = 2 ρ(φ^{n+1/2}) v^{n+1/2} − ρ(φⁿ) vⁿ as an L²
    projection weighted by ρ(φ^{n+1}), with v^{n+1} = v_D(t^{n+1}) on the Dirichlet
    facets."""

    name = "projection"

    def __init__(self, setup: SubproblemSetup, bcs: list[fem.DirichletBC]) -> None:
        s, mat = setup.state, setup.state.materials
        self.phi_np1 = fem.Function(s.V_phi, name="phi_np1")
        self.v_np1 = fem.Function(s.V_v, name="v_np1")
        u = ufl.TrialFunction(s.V_v)
        w = ufl.TestFunction(s.V_v)
        dx = ufl.dx(domain=s.mesh)
        a = mat.rho(self.phi_np1) * ufl.inner(u, w) * dx
        phi_half, phi_n = s.level("phi", "new"), s.level("phi", "n")
        momentum = 2.0 * mat.rho(phi_half) * s.level("v", "new") - mat.rho(phi_n) * s.level("v", "n")
        L = ufl.inner(momentum, w) * dx
        with setup.timer(self.name, "compile"):
            if setup.forms is None:
                system = system_forms(a, L, self.v_np1)
            else:
                system = SystemForms(**setup.forms.forms(self.name, lambda: {"a": a, "L": L}, (a, L)))
        self.solver = LinearSolver(
            self.name, system, self.v_np1, bcs, petsc_options=setup.options(self.name), timer=setup.timer,
            warm_start=True,
        )  # fmt: skip
        self._ns_half, self._ns_n, self._map_v = s.ns["new"], s.ns["n"], s.map_v

    def solve(self) -> None:
        """v^{n+1} (into :attr:`v_np1`) for φ^{n+1} set in :attr:`phi_np1`. An iterative
        solve starts from 2 v^{n+1/2} − vⁿ, the extrapolation without the ρ weights
        (exact where ρ does not change over the step)."""
        half, old = self._ns_half.x.array[self._map_v], self._ns_n.x.array[self._map_v]
        self.v_np1.x.array[:] = 2.0 * half - old
        self.solver.solve()


class Subproblems:
    """The sub-problems of a sweep, CH → B → NS (B only with elasticity), and the
    projection, built from one setup and the Dirichlet data."""

    def __init__(self, setup: SubproblemSetup, dirichlet: DirichletData, pressure_nullspace: bool) -> None:
        self.cahn_hilliard = CahnHilliard(setup, dirichlet.phase)
        self.elastic_tensor = ElasticTensor(setup) if setup.state.physics.elastic else None
        self.navier_stokes = NavierStokes(setup, dirichlet.ns, pressure_nullspace)
        self.projection = Projection(setup, dirichlet.projection)

    def sweep(self) -> list[tuple[str, Callable[[], None]]]:
        """(name, solve) of each sub-problem of a sweep, in order; a linear solve that
        fails raises :class:`~diffuse_fsi.scheme.SweepError` (a diverged attempt)."""
        steps = (self.cahn_hilliard, self.elastic_tensor, self.navier_stokes)
        return [(sub.name, _reported_as_sweep_error(sub.solve)) for sub in steps if sub is not None]

    def solvers(self) -> list[LinearSolver]:
        """The solvers of the sweep's sub-problems (not the projection's)."""
        steps = (self.cahn_hilliard, self.elastic_tensor, self.navier_stokes)
        return [sub.solver for sub in steps if sub is not None]

    def use_frozen(self, flag: bool, names: Sequence[str] | None = None) -> None:
        """Frozen operators (``flag``) or exact sweeps for all sub-problems of the sweep,
        or those named in ``names`` (the others keep their factors)."""
        for solver in self.solvers():
            if names is not None and solver.name not in names:
                continue
            solver.frozen = flag and solver.R is not None  # R: built for frozen operators
            solver.refresh()

    def refresh(self) -> None:
        """Re-assemble and re-factorise every sub-problem of the sweep at its next solve."""
        for solver in self.solvers():
            solver.refresh()

    def destroy(self) -> None:
        """Free the PETSc objects of every solver, the projection's included."""
        for solver in (*self.solvers(), self.projection.solver):
            solver.destroy()


def _reported_as_sweep_error(solve: Callable[[], None]) -> Callable[[], None]:
    def run() -> None:
        try:
            solve()
        except LinearSolveError as exc:
            raise SweepError(str(exc)) from exc

    return run
