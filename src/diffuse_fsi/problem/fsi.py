""":class:`FSIProblem`: Algorithm 1 on a fixed mesh, composed of the state
(:mod:`~diffuse_fsi.problem.state`) and the sub-problems
(:mod:`~diffuse_fsi.problem.subproblems`). It implements the
:class:`diffuse_fsi.scheme.CoupledProblem` protocol (and the relaxable/accelerated
ones); :mod:`diffuse_fsi.scheme` owns the loops and knows no physics.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from dolfinx import mesh as dmesh
from mpi4py import MPI

from diffuse_fsi.linalg import FormCache, LinearSolver
from diffuse_fsi.mesh import cell_sizes
from diffuse_fsi.parameters import Discretisation, Physics, SolverOptions, Stabilisation, SubIterationControl
from diffuse_fsi.problem.manufactured import ExactSolution, exact_fields
from diffuse_fsi.problem.state import FieldState, InitialData, Iterates, SpaceTimeExpr
from diffuse_fsi.problem.subproblems import (
    DirichletData,
    PhaseDirichlet,
    Subproblems,
    SubproblemSetup,
    VelocityDirichlet,
)
from diffuse_fsi.timing import PhaseTimer


class FSIProblem:
    """Algorithm 1's sub-problems on a fixed mesh (docs/theory/scheme.md,
    docs/theory/weak-forms.md).

    The state's spaces, levels and constants are also attributes of the problem
    (``problem.ch``, ``problem.map_v``, ``problem.V_B``, ``problem.materials``, ...), as
    are the solvers of the sub-problems (``ch_solver``, ``B_solver`` (None without
    elasticity), ``ns_solver``, ``proj_solver``)."""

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
        form_cache: FormCache | None = None,
    ) -> None:
        self.frozen_operators, self.stabilisation, self.exact = frozen_operators, stabilisation, exact
        #: the compiled forms; a problem rebuilt on a new mesh (a remesh) shares its
        #: predecessor's (:class:`~diffuse_fsi.linalg.FormCache`)
        self.form_cache = form_cache if form_cache is not None else FormCache(mesh.comm)
        self.solver_options, self.mass_correction = solver_options, mass_correction
        self.timer = timer if timer is not None else PhaseTimer()
        self._expose_state(FieldState(mesh, physics, discretisation, body_force))
        bcs = self.dirichlet = DirichletData(self.state, velocity_bcs, phase_bcs)
        self.bcs_ns, self.bcs_proj, self.bcs_ch = bcs.ns, bcs.projection, bcs.phase
        self.velocity_half_values, self.phase_bc_specs = bcs.velocity_half_values, bcs.phase_specs
        # p is determined up to a constant iff v is prescribed on all of ∂Ω
        if pressure_nullspace is None:
            pressure_nullspace = bcs.velocity_covers_boundary()
        self.pressure_nullspace = pressure_nullspace
        setup = SubproblemSetup(
            self.state, stabilisation, self.exact_fields() if exact is not None else None, solver_options,
            self.timer, frozen_operators, forcing_quadrature_degree, self.form_cache,
        )  # fmt: skip
        self._expose_subproblems(Subproblems(setup, bcs, pressure_nullspace))
        self.iterates = Iterates(self.state)

        self.increment_floor = SubIterationControl().increment_floor
        self.mass_target: float | None = None
        #: the interface points this mesh was refined around (diffuse_fsi.remesh;
        #: None for the case's own mesh), kept in checkpoints to rebuild it
        self.mesh_points: np.ndarray | None = None
        self.dt_prev: float | None = None
        self._t_n: float = 0.0  # t^n of the step being prepared
        self._dt: float | None = None  # Δt of the step being prepared
        self._cell_sizes: np.ndarray | None = None  # h_K of the owned cells (convective_dt)
        if initial is not None:
            self.set_initial(initial)

    def _expose_state(self, s: FieldState) -> None:
        """The state's spaces, levels and constants, as attributes of the problem
        (read by io, remesh, diagnostics, monolithic, ...)."""
        self.state = s
        self.mesh, self.comm, self.dim, self.physics, self.disc = s.mesh, s.comm, s.dim, s.physics, s.disc
        self.W_ch, self.W_ns, self.V_B = s.W_ch, s.W_ns, s.V_B
        self.V_phi, self.V_m, self.V_v, self.V_p = s.V_phi, s.V_m, s.V_v, s.V_p
        self.map_phi, self.map_m, self.map_v, self.map_p = s.map_phi, s.map_m, s.map_v, s.map_p
        self.ch, self.B, self.ns = s.ch, s.B, s.ns
        self.t, self.half_dt, self.x, self.body_force = s.t, s.half_dt, s.x, s.body_force
        self.materials, self.gamma, self.eps, self.delta_stab = s.materials, s.gamma, s.eps, s.delta_stab

    def _expose_subproblems(self, sub: Subproblems) -> None:
        """The sub-problems, their solvers and the projection's φ^{n+1}, v^{n+1}."""
        self.subproblems = sub
        self.cahn_hilliard, self.elastic_tensor = sub.cahn_hilliard, sub.elastic_tensor
        self.navier_stokes, self.projection = sub.navier_stokes, sub.projection
        self.ch_solver, self.ns_solver = sub.cahn_hilliard.solver, sub.navier_stokes.solver
        self.B_solver: LinearSolver | None = sub.elastic_tensor.solver if sub.elastic_tensor else None
        self.proj_solver = sub.projection.solver
        self.phi_np1, self.v_np1 = sub.projection.phi_np1, sub.projection.v_np1

    # --- state ---------------------------------------------------------------
    def set_initial(self, initial: InitialData) -> None:
        """Set levels n and n−1 (and the iterates) from UFL expressions of x."""
        self.state.set_initial(initial, self.dirichlet.phase_dofs)
        self.dt_prev = None
        self.mass_target = self.mass()

    def set_initial_exact(self, t0: float = 0.0) -> None:
        """Set levels n and n−1 from the exact solution at ``t0`` (n = 0: z^{−1} = z^0)."""
        assert self.exact is not None
        self.set_initial(self.state.exact_initial(self.exact, t0))

    def exact_fields(self) -> dict[str, Any]:
        """The exact fields at the (variable) time t and their time derivatives
        (:func:`~diffuse_fsi.problem.manufactured.exact_fields`)."""
        assert self.exact is not None
        s = self.state
        consts = dict(materials=s.materials, gamma=s.gamma, eps=s.eps)
        return exact_fields(
            self.exact, s.x, s.t, **consts, trace_term=s.physics.trace_term,
            conformation=s.physics.conformation,
        )  # fmt: skip

    def level(self, name: str, key: str = "n") -> Any:
        """A UFL view of field ``name`` ('v', 'p', 'phi', 'm', 'B') at level ``key``."""
        return self.state.level(name, key)

    def conformation(self, key: str = "n") -> Any:
        """B at level ``key`` as UFL (b·b with ``physics.conformation = "sqrt"``;
        :meth:`FieldState.conformation`)."""
        return self.state.conformation(key)

    def mass(self, key: str = "n") -> float:
        """∫ φ dx at level ``key`` ("n" or "nm1")."""
        return self.state.mass(key)

    # --- solvers ---------------------------------------------------------------
    def solvers(self) -> list[LinearSolver]:
        """The solvers of the sweep's sub-problems (CH, B if elastic, NS)."""
        return self.subproblems.solvers()

    def destroy(self) -> None:
        """Free the PETSc objects (matrices, MUMPS factors, KSPs) now, not when the
        garbage collector reaches this problem's reference cycles: a remesh replaces
        the problem every few steps, and the factors of a 270k-unknown system are
        hundreds of MB."""
        self.subproblems.destroy()

    def use_frozen_operators(self, flag: bool, subproblems: Sequence[str] | None = None) -> None:
        """Switch the sub-problem solvers between frozen operators and exact sweeps
        (the scheme retries a failed frozen step with exact sweeps): all of them, or
        those named in ``subproblems`` (the others keep their factors)."""
        self.subproblems.use_frozen(flag, subproblems)

    def refresh_operators(self) -> None:
        """Re-assemble and re-factorise every sub-problem at the next sweep (frozen operators)."""
        self.subproblems.refresh()

    # --- the CoupledProblem protocol -------------------------------------
    def prepare_step(self, t_n: float, dt: float) -> None:
        """Set Δt/2 and t^{n+1/2}; update the data evaluated there."""
        self.half_dt.value = 0.5 * dt
        self._t_n, self._dt = t_n, dt
        self._set_time(t_n + 0.5 * dt, "half")
        self.iterates.scales = None  # Anderson's per-field scales, fixed within a step
        self.refresh_operators()  # frozen operators: factorised at the first sweep of each step
        for solver in self.solvers():
            solver.update_step_terms()

    def _set_time(self, t: float, target: str) -> None:
        self.t.value = t
        self.dirichlet.update(target)

    def predict(self) -> None:
        """Initial guesses z_(0) = z^n + r (z^n − z^{n−1}), r = (Δt/2)/Δt_prev
        (r = ½: the paper's 3/2 z^n − 1/2 z^{n−1}); n = 0: z^{−1} = z^0."""
        self.state.predict(0.5 * self._dt / self.dt_prev if self.dt_prev and self._dt else 0.0)

    def substeps(self) -> list[tuple[str, Callable[[], None]]]:
        """The sweep CH → B → NS of Algorithm 1; a linear solve that fails ends the
        sweep as a :class:`~diffuse_fsi.scheme.SweepError` (a diverged attempt)."""
        return self.subproblems.sweep()

    def store_iterate(self) -> None:
        """iterate κ ← iterate κ+1."""
        self.state.store_iterate()

    def increments(self) -> dict[str, float]:
        """Relative L² increments ‖z_{κ+1} − z_κ‖ / ‖z_{κ+1}‖ of v, φ, B."""
        with self.timer("scheme", "increments"):
            return self.iterates.increments(self.increment_floor)

    def finish_step(self) -> None:
        """Extrapolate to t^{n+1} (eqs. ex1–ex3) and shift the time levels."""
        with self.timer("extrapolation", "other"):
            # (ex3) φ^{n+1} = 2 φ^{n+1/2} − φ^n (m alike, for output)
            ch_np1 = 2.0 * self.ch["new"].x.array - self.ch["n"].x.array
            self.phi_np1.x.array[:] = ch_np1[self.map_phi]
            # (ex1) the ρ-weighted projection, with v^{n+1} = v_D(t^{n+1})
        assert self._dt is not None, "prepare_step first"
        self._set_time(self._t_n + self._dt, "full")
        self.projection.solve()
        with self.timer("extrapolation", "other"):
            # the pressure is not a time level of the scheme: p^{n+1} is reported as
            # p^{n+1/2} (the extrapolation 2p^{n+1/2} − p^n oscillates undamped)
            ns_np1 = self.ns["new"].x.array.copy()
            ns_np1[self.map_v] = self.v_np1.x.array
            # (ex2) B^{n+1} = 2 B^{n+1/2} − B^n (b alike for the square root), or damped
            # where the relaxation is stiff
            if self.elastic_tensor is not None:
                B_np1 = self.elastic_tensor.extrapolate()
            else:
                B_np1 = 2.0 * self.B["new"].x.array - self.B["n"].x.array
            self.state.shift_levels({"ch": ch_np1, "B": B_np1, "ns": ns_np1})
        if self.mass_correction:
            self.correct_mass()
        self.dt_prev = self._dt

    # --- Aitken / Anderson acceleration (scheme.RelaxableProblem, AcceleratedProblem)
    def sweep_residual(self) -> np.ndarray:
        """r = z̃_{κ+1} − z_κ of φ, m, B, v, scaled per field (:meth:`Iterates.residual`)."""
        return self.iterates.residual(self.increment_floor)

    def inner(self, a: np.ndarray, b: np.ndarray) -> float:
        return float(self.comm.allreduce(float(a @ b), op=MPI.SUM))

    def relax(self, omega: float) -> None:
        """z_{κ+1} ← z_κ + ω (z̃_{κ+1} − z_κ) for φ, m, B and v (ghosts updated)."""
        self.iterates.relax(omega)

    def iterate_pair(self) -> tuple[np.ndarray, np.ndarray]:
        """(z_κ, z̃_{κ+1}) of φ, m, B, v, scaled per field as at the first sweep of the
        step (:meth:`Iterates.pair`)."""
        return self.iterates.pair(self.increment_floor)

    def set_iterate(self, z: np.ndarray) -> None:
        """z_{κ+1} ← z (scaled as in :meth:`iterate_pair`) for φ, m, B and v (ghosts updated)."""
        self.iterates.set(z)

    # --- mass and time-step limits ------------------------------------------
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
            return self.state.add_interface_mass(self.mass_target - self.mass(key), key)

    def convective_dt(self, cfl: float, where: str = "everywhere") -> float:
        """The Courant step ``cfl · min_K h_K / |vⁿ(x_K)|`` (cell diameter, speed at the
        cell midpoint; ∞ at rest) over all cells, or (``where = "interface"``) over the
        cells where the profile is diffuse, |φⁿ(x_K)| < 0.9: the transport that the
        sub-iterations couple. The same on every rank."""
        if self._cell_sizes is None:
            self._cell_sizes = cell_sizes(self.mesh)  # diameters of the owned cells
        ratio = np.linalg.norm(self.state.midpoint_values("v"), axis=1) / self._cell_sizes
        if where == "interface":
            ratio = ratio[np.abs(self.state.midpoint_values("phi")) < 0.9]
        rate = float(self.comm.allreduce(float(np.max(ratio, initial=0.0)), op=MPI.MAX))
        return cfl / rate if rate > 0.0 else math.inf
