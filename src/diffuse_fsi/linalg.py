"""Linear solves through PETSc with reused objects.

A :class:`LinearSolver` compiles its forms once, owns a preallocated matrix and
vectors, and keeps its KSP between solves, so that MUMPS reuses the symbolic
factorisation while the sparsity pattern is unchanged (every sub-iteration and
step re-assembles values only).

With ``frozen=True`` the operator is assembled and factorised only at the first
solve after :meth:`LinearSolver.refresh` (the scheme calls it at the start of every
step attempt); the later solves of the step are *defect corrections*

    u ← u + A₀⁻¹ (b(u) − A(u) u),

with the residual of the *current* forms (one vector assembly) and the stored
factors of A₀. A sweep then costs a vector assembly and a triangular solve instead
of a matrix assembly and a factorisation. The fixed point of the sub-iteration is
unchanged: when the increments u_{κ+1} − u_κ = A₀⁻¹ r vanish, so does the residual of
every sub-problem.

The solver's timer records four phases under its name: ``assemble`` (matrix and
right-hand side), ``solve`` (the solve with a new operator: factorisation and
substitution for a direct solver), ``residual`` (the residual vector of a defect
correction) and ``correct`` (its solve with the stored factors).

With ``row_swap = (a, b)`` the KSP solves the row-permuted system Π A u = Π b, where
row a_i of Π A is −(row b_i of A) and row b_i is row a_i (Π is a signed permutation,
built once). For Cahn–Hilliard with a = the m-dofs and b = the φ-dofs of the same
nodes (away from Dirichlet dofs), this puts the mass matrices of (m4) and (m3) on the
diagonal blocks, so that a fieldsplit/Schur preconditioner sees a mass-dominated
system (see :func:`paired_rows`). The solution is unchanged (columns are not permuted).
"""

from __future__ import annotations

from typing import Any, Sequence

import dolfinx.fem as fem
import dolfinx.fem.petsc as fem_petsc
import numpy as np
import ufl
from petsc4py import PETSc

from diffuse_fsi.timing import PhaseTimer

DIRECT: dict[str, Any] = {
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
}


class LinearSolveError(RuntimeError):
    """A KSP did not converge (the discrete problem reports it to the scheme as a
    failed sweep)."""


class LinearSolver:
    """Solve ``a(u, w) = L(w) + L_step(w)`` for ``u`` with Dirichlet ``bcs``.

    ``L_step`` (optional) is a linear form that changes only between time steps
    (manufactured forcing, say): it is assembled by :meth:`update_step_terms`
    and added to every solve of the step.
    """

    def __init__(
        self,
        name: str,
        a: Any,
        L: Any,
        u: fem.Function,
        bcs: Sequence[fem.DirichletBC] = (),
        *,
        L_step: Any | None = None,
        petsc_options: dict[str, Any] | None = None,
        nullspace_dofs: np.ndarray | None = None,
        fields: Sequence[tuple[str, np.ndarray]] = (),
        timer: PhaseTimer | None = None,
        jit_options: dict[str, Any] | None = None,
        frozen: bool = False,
        row_swap: tuple[np.ndarray, np.ndarray] | None = None,
        warm_start: bool = False,
    ) -> None:
        self.name = name
        #: start the Krylov method from the current ``u`` (the caller sets it to a guess)
        self.warm_start = warm_start
        self.u = u
        self.bcs = list(bcs)
        self.timer = timer if timer is not None else PhaseTimer()
        self._compile(a, L, L_step, jit_options, frozen)
        self.frozen = frozen
        self._stale = True  # the operator must be assembled (and factorised) at the next solve
        self.counts = {"exact": 0, "corrections": 0}  # solves of each kind so far
        self.A = fem_petsc.create_matrix(self.a)
        self.b = fem_petsc.create_vector(fem.extract_function_spaces([self.L])[0])
        self.x = self.b.duplicate()
        self.b_step = self.b.duplicate() if self.L_step is not None else None
        comm = u.function_space.mesh.comm
        # direct: MUMPS LU (the default); otherwise the Krylov method and
        # preconditioner of the options, e.g. fieldsplit/Schur with GAMG (the split
        # index sets come from ``fields``), with the null space projected out
        self.direct = {**DIRECT, **(petsc_options or {})}.get("pc_type") == "lu"
        self._setup_nullspace(nullspace_dofs, comm)
        options = self._options(petsc_options, nullspace_dofs is not None)
        self._create_ksp(options, comm, fields, row_swap, nullspace_dofs is not None)
        self.iterations = 0

    def _compile(self, a: Any, L: Any, L_step: Any | None, jit_options: dict[str, Any] | None, frozen: bool) -> None:
        """Compile the forms: a, L, L_step and (``frozen``) the residual R = L − a(u, ·)."""
        with self.timer(self.name, "compile"):
            self.a = fem.form(a, jit_options=jit_options)
            self.L = fem.form(L, jit_options=jit_options)
            self.L_step = fem.form(L_step, jit_options=jit_options) if L_step is not None else None
            # the residual b − A u of the current forms at the current u (defect correction)
            self.R = fem.form(L - ufl.action(a, self.u), jit_options=jit_options) if frozen else None

    def _setup_nullspace(self, nullspace_dofs: np.ndarray | None, comm: Any) -> None:
        """The constant null space on ``nullspace_dofs`` (if any), and for a direct
        solve the pinned pressure row of the preconditioning matrix P.

        A singular operator (v prescribed on all of ∂Ω: p up to a constant) is
        solved in L²₀ by a Krylov method that projects out the null space,
        preconditioned by an exact LU of the operator with one pressure row and
        column pinned. (MUMPS' null-pivot detection on the singular matrix
        returns a wrong solution: relative residual 1.5 in the manufactured
        Case 2 at h = 0.2.) The pressure mean is fixed by the caller afterwards
        (docs/theory/departures.md, "Mean-zero pressure").
        """
        self.nullspace = None
        self.P = None
        self._pin: list[int] = []
        if nullspace_dofs is None:
            return
        ns = self.b.duplicate()
        ns.set(0.0)
        n_owned = ns.getLocalSize()
        owned = nullspace_dofs[nullspace_dofs < n_owned]
        ns.array_w[owned] = 1.0
        ns.normalize()
        self.nullspace = PETSc.NullSpace().create(vectors=[ns], comm=comm)
        self.A.setNullSpace(self.nullspace)
        if self.direct:
            first = comm.allgather(int(owned[0]) + self.A.getOwnershipRange()[0] if owned.size else -1)
            pin_rank = next(r for r, g in enumerate(first) if g >= 0)
            self._pin = [first[pin_rank]] if comm.rank == pin_rank else []
            # the pressure block has no diagonal entries: the pinned one is added to
            # the pattern of A as an explicit zero at the first assembly, and P is a
            # same-pattern copy (inserting into an assembled-empty matrix instead
            # costs a reallocation per row: 500 s at 1e5 unknowns)
            self.A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)

    def _options(self, petsc_options: dict[str, Any] | None, singular: bool) -> dict[str, Any]:
        """The PETSc options: DIRECT, GMRES around it for a ``singular`` operator,
        then the caller's; the MUMPS solver type only for LU or when asked for."""
        options = dict(DIRECT)
        if singular:
            options.update({"ksp_type": "gmres", "ksp_rtol": 1e-13, "ksp_atol": 1e-50, "ksp_max_it": 50})
        options.update(petsc_options or {})
        if not self.direct and "pc_factor_mat_solver_type" not in (petsc_options or {}):
            del options["pc_factor_mat_solver_type"]
        return options

    def _create_ksp(
        self,
        options: dict[str, Any],
        comm: Any,
        fields: Sequence[tuple[str, np.ndarray]],
        row_swap: tuple[np.ndarray, np.ndarray] | None,
        singular: bool,
    ) -> None:
        """The KSP under a prefix of its own, with the row swap Π (``row_swap``), the
        fieldsplit index sets (``fields``) and ``options`` (removed from the options
        database afterwards, except for fieldsplit)."""
        self.prefix = f"dfsi_{self.name}_{id(self)}_"
        opts = PETSc.Options()
        for key, value in options.items():
            opts[self.prefix + key] = value
        self.ksp = PETSc.KSP().create(comm)
        self.ksp.setOptionsPrefix(self.prefix)
        self.Pi = self.PiA = self.rhs = None
        if row_swap is not None:
            if singular:
                raise ValueError(f"{self.name}: row_swap with a null space is not supported")
            self.Pi = _signed_swap(self.b, *row_swap)
            self.rhs = self.b.duplicate()
        self.ksp.setOperators(self.A, self.P if self.P is not None else self.A)
        if options.get("pc_type") == "fieldsplit" and fields:
            self._set_fieldsplit(fields, comm)
        self.ksp.setFromOptions()
        if self.warm_start and not self.direct:
            self.ksp.setInitialGuessNonzero(True)
        self.A.setOptionsPrefix(self.prefix)
        self.A.setFromOptions()
        self.b.setOptionsPrefix(self.prefix)
        self.b.setFromOptions()
        if options.get("pc_type") != "fieldsplit":
            # (fieldsplit keeps its options: the sub-solvers read theirs at the
            # first set-up, after the first assembly)
            for key in options:
                del opts[self.prefix + key]

    def _set_fieldsplit(self, fields: Sequence[tuple[str, np.ndarray]], comm: Any) -> None:
        """A fieldsplit PC with one index set per (name, local dofs) of ``fields`` (owned dofs)."""
        start = self.A.getOwnershipRange()[0]
        n_owned = self.b.getLocalSize()
        pc = self.ksp.getPC()
        pc.setType("fieldsplit")
        pc.setFieldSplitIS(*[
            (fname, PETSc.IS().createGeneral(np.sort(idx[idx < n_owned]).astype(PETSc.IntType) + start, comm=comm))
            for fname, idx in fields
        ])  # fmt: skip

    def update_step_terms(self) -> None:
        """Assemble ``L_step`` (call once per time step, after its data change)."""
        if self.L_step is None:
            return
        with self.timer(self.name, "assemble"):
            with self.b_step.localForm() as loc:
                loc.set(0.0)
            fem_petsc.assemble_vector(self.b_step, self.L_step)
            self.b_step.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)

    def assemble(self) -> None:
        with self.timer(self.name, "assemble"):
            self.A.zeroEntries()
            fem_petsc.assemble_matrix(self.A, self.a, bcs=self.bcs)
            for g in self._pin:
                self.A.setValue(g, g, 0.0, addv=PETSc.InsertMode.INSERT_VALUES)
            self.A.assemble()
            if self.nullspace is not None and self.direct:
                if self.P is None:
                    self.P = self.A.duplicate(copy=True)
                    self.ksp.setOperators(self.A, self.P)
                else:
                    self.A.copy(self.P, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
                self.P.assemble()
                self.P.zeroRowsColumns(self._pin, diag=1.0)
            if self.Pi is not None:
                first = self.PiA is None
                self.PiA = self.Pi.matMult(self.A, result=self.PiA)
                if first:
                    self.ksp.setOperators(self.PiA)
            with self.b.localForm() as loc:
                loc.set(0.0)
            fem_petsc.assemble_vector(self.b, self.L)
            fem_petsc.apply_lifting(self.b, [self.a], bcs=[self.bcs])
            self.b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
            if self.b_step is not None:
                self.b.axpy(1.0, self.b_step)
            fem_petsc.set_bc(self.b, self.bcs)
            if self.nullspace is not None:
                self.nullspace.remove(self.b)

    def refresh(self) -> None:
        """Assemble and factorise the operator at the next solve (``frozen`` solvers)."""
        self._stale = True

    def solve(self) -> fem.Function:
        if self.frozen and not self._stale:
            return self._correct()
        self._stale = False
        self.counts["exact"] += 1
        self.assemble()
        if self.warm_start and not self.direct:
            self.u.x.petsc_vec.copy(self.x)
        self._ksp_solve(self.b, "", "solve")
        with self.timer(self.name, "other"):
            self.x.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
            fem_petsc.assign(self.x, self.u)
        return self.u

    def _ksp_solve(self, rhs: PETSc.Vec, what: str, phase: str) -> None:
        with self.timer(self.name, phase):
            if self.Pi is not None:
                self.Pi.mult(rhs, self.rhs)
                rhs = self.rhs
            self.ksp.solve(rhs, self.x)
        reason = self.ksp.getConvergedReason()
        if reason < 0:
            raise LinearSolveError(f"{self.name}: KSP diverged{what} (reason {reason})")
        self.iterations = self.ksp.getIterationNumber()

    def _correct(self) -> fem.Function:
        """u ← u + A₀⁻¹ (b − A u): the residual of the current forms, the stored factors."""
        r = self.b  # the right-hand side of the last exact solve is not needed again
        with self.timer(self.name, "residual"):
            with r.localForm() as loc:
                loc.set(0.0)
            fem_petsc.assemble_vector(r, self.R)
            r.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
            if self.b_step is not None:
                r.axpy(1.0, self.b_step)
            # Dirichlet rows: g − u (zero while u keeps the step's boundary values)
            fem_petsc.set_bc(r, self.bcs, x0=self.u.x.petsc_vec, alpha=1.0)
            if self.nullspace is not None:
                self.nullspace.remove(r)
        self._ksp_solve(r, " in a defect correction", "correct")
        self.counts["corrections"] += 1
        with self.timer(self.name, "other"):
            self.u.x.petsc_vec.axpy(1.0, self.x)
            self.u.x.scatter_forward()
        return self.u

    def destroy(self) -> None:
        for obj in (self.ksp, self.A, self.P, self.b, self.x, self.b_step, self.nullspace, self.Pi, self.PiA, self.rhs):
            if obj is not None:
                obj.destroy()


def paired_rows(
    map_a: np.ndarray, map_b: np.ndarray, n_owned: int, bcs: Sequence[fem.DirichletBC] = ()
) -> tuple[np.ndarray, np.ndarray]:
    """The owned dof pairs (a_i, b_i) of two collapsed sub-spaces of one element type
    (the same node), without the nodes where either dof carries a Dirichlet
    condition: the ``row_swap`` of :class:`LinearSolver`.

    For Cahn–Hilliard (a = m, b = φ) the swapped system has the blocks::

        m-rows   (−(m4)):  M m − (γε K + (γ/ε) W″ M) φ
        φ-rows   ((m3)):   (M/τ + C(v)) φ + K_M m

    so both diagonal blocks are mass-like, and the Schur complement on φ is
    M/τ + C + K_M M⁻¹ (γε K + (γ/ε) W″ M), mass-dominated when M γ ε τ / h⁴ and
    M γ τ / (ε h²) are small. Dirichlet rows (φ = 1 on a wall) stay where they are,
    with their partners: the identity row belongs to the φ-block.
    """
    owned = map_a < n_owned
    if not np.array_equal(owned, map_b < n_owned):
        raise ValueError("paired dofs of one node are owned by different ranks")
    a, b = map_a[owned], map_b[owned]
    fixed = np.zeros(n_owned, dtype=bool)
    for bc in bcs:
        dofs = bc.dof_indices()[0]
        fixed[dofs[dofs < n_owned]] = True
    keep = ~(fixed[a] | fixed[b])
    return a[keep], b[keep]


def _signed_swap(like: PETSc.Vec, a: np.ndarray, b: np.ndarray) -> PETSc.Mat:
    """Π with (Π A) row a_i = −(A row b_i), row b_i = A row a_i, other rows kept."""
    n = like.getLocalSize()
    start = like.getOwnershipRange()[0]
    cols = np.arange(n, dtype=PETSc.IntType)
    vals = np.ones(n, dtype=PETSc.ScalarType)
    cols[a], cols[b] = b, a
    vals[a] = -1.0
    indptr = np.arange(n + 1, dtype=PETSc.IntType)
    Pi = PETSc.Mat().createAIJ(((n, None), (n, None)), csr=(indptr, cols + start, vals), comm=like.getComm())
    Pi.assemble()
    return Pi
