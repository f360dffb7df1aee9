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

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Sequence

import dolfinx.fem as fem
import dolfinx.fem.petsc as fem_petsc
import numpy as np
import ufl
import ufl.algorithms.analysis as ufl_analysis
from petsc4py import PETSc

from diffuse_fsi.timing import PhaseTimer

DIRECT: dict[str, Any] = {
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
}


@dataclass(frozen=True)
class SystemForms:
    """The compiled forms of one linear solve ``a(u, w) = L(w) + L_step(w)``, and the
    residual ``R = L − a(u, ·)`` of its defect corrections (None when not needed)."""

    a: fem.Form
    L: fem.Form
    L_step: fem.Form | None = None
    R: fem.Form | None = None


def system_forms(
    a: Any, L: Any, u: fem.Function, *, L_step: Any | None = None, residual: bool = False,
    jit_options: dict[str, Any] | None = None,
) -> SystemForms:  # fmt: skip
    """Compile the UFL forms a, L (and L_step, and with ``residual`` R = L − a(u, ·))."""
    return SystemForms(
        fem.form(a, jit_options=jit_options),
        fem.form(L, jit_options=jit_options),
        fem.form(L_step, jit_options=jit_options) if L_step is not None else None,
        fem.form(L - ufl.action(a, u), jit_options=jit_options) if residual else None,
    )


class FormCache:
    """Compiled forms kept for the rebuilds of a problem on other meshes.

    A problem rebuilt on a new mesh (a remesh) writes the same UFL forms over new
    functions, constants and spaces. The first time a key is seen its forms are
    made, rewritten over placeholder coefficients, constants and arguments (so that
    the cache keeps no field alive; the UFL domain of the first mesh, which refers to
    that mesh's topology and geometry, stays) and compiled
    (``fem.compile_form``); every time, :func:`fem.create_form` binds the compiled forms
    to the data at hand. A rebuild then skips UFL's processing of the forms (the
    splitting into ``lhs``/``rhs``, derivative expansion, signatures and the JIT
    lookup: about 1.5 s for the falling ball's four solves, independent of the mesh).

    The data of a call (``data``: the forms or expressions the made forms are built
    from) is matched to that of the first call by the order of creation of its
    coefficients and constants, and checked element by element (and name by name) and
    shape by shape; data that does not match is compiled afresh under the same key.
    """

    def __init__(self, comm: Any, jit_options: dict[str, Any] | None = None) -> None:
        self.comm, self.jit_options = comm, jit_options
        self._entries: dict[str, _CompiledEntry] = {}
        #: calls served from compiled forms (``hits``) and compiled afresh (``misses``)
        self.hits, self.misses = 0, 0

    def system(
        self, key: str, F: Any, u: fem.Function, *, L_step: Any | None = None, residual: bool = False
    ) -> SystemForms:
        """The :class:`SystemForms` of the residual form ``F`` (bilinear in the unknown:
        a = lhs(F), L = rhs(F)) for the solution ``u``."""
        data = (F, u) if L_step is None else (F, u, L_step)

        def make() -> dict[str, Any]:
            a, L = ufl.lhs(F), ufl.rhs(F)
            out = {"a": a, "L": L}
            if L_step is not None:
                out["L_step"] = L_step
            if residual:
                out["R"] = L - ufl.action(a, u)
            return out

        return SystemForms(**self.forms(key, make, data))

    def forms(self, key: str, make: Callable[[], dict[str, Any]], data: Sequence[Any]) -> dict[str, fem.Form]:
        """The forms ``make()`` builds from ``data``, compiled once per key."""
        coefficients, constants, arguments = _terminals(data)
        entry = self._entries.get(key)
        if entry is None or not entry.matches(coefficients, constants):
            entry = self._entries[key] = _CompiledEntry(self.comm, make(), coefficients, constants, self.jit_options)
            self.misses += 1
        else:
            self.hits += 1
        return entry.bind(coefficients, constants, arguments)


def _terminals(data: Sequence[Any]) -> tuple[list[Any], list[Any], dict[int, Any]]:
    """The coefficients and constants of ``data`` in order of creation, and its
    arguments by number."""
    coefficients: dict[int, Any] = {}
    constants: dict[int, Any] = {}
    arguments: dict[int, Any] = {}
    for item in data:
        for c in ufl_analysis.extract_coefficients(item):
            coefficients[c.count()] = c
        for k in ufl_analysis.extract_constants(item):
            constants[k.count()] = k
        for arg in ufl_analysis.extract_arguments(item):
            arguments[arg.number()] = arg
    return ([coefficients[i] for i in sorted(coefficients)], [constants[i] for i in sorted(constants)], arguments)


class _CompiledEntry:
    """Forms compiled over placeholders of their coefficients, constants and arguments."""

    def __init__(
        self, comm: Any, forms: dict[str, Any], coefficients: list[Any], constants: list[Any],
        jit_options: dict[str, Any] | None,
    ) -> None:  # fmt: skip
        self.signature = _data_signature(coefficients, constants)
        # placeholders: the compiled forms keep no reference to this problem's fields
        self.coefficients = [ufl.Coefficient(_abstract_space(c.ufl_function_space())) for c in coefficients]
        self.constants = [ufl.Constant(k.ufl_domain(), shape=k.ufl_shape) for k in constants]
        mapping: dict[Any, Any] = dict(zip(coefficients, self.coefficients, strict=True))
        mapping.update(zip(constants, self.constants, strict=True))
        _, _, arguments = _terminals(list(forms.values()))
        for number, arg in arguments.items():
            mapping[arg] = ufl.Argument(_abstract_space(arg.ufl_function_space()), number, arg.part())
        self.forms = {name: ufl.replace(f, mapping) for name, f in forms.items()}
        self.compiled = {name: fem.compile_form(comm, f, jit_options=jit_options) for name, f in self.forms.items()}

    def matches(self, coefficients: list[Any], constants: list[Any]) -> bool:
        return _data_signature(coefficients, constants) == self.signature

    def bind(self, coefficients: list[Any], constants: list[Any], arguments: dict[int, Any]) -> dict[str, fem.Form]:
        """The compiled forms bound to this call's data."""
        cmap = dict(zip(self.coefficients, coefficients, strict=True))
        kmap = dict(zip(self.constants, constants, strict=True))
        mesh = next(iter(arguments.values())).ufl_function_space().mesh
        out = {}
        for name, f in self.forms.items():
            spaces = [arguments[arg.number()].ufl_function_space() for arg in f.arguments()]
            out[name] = fem.create_form(
                self.compiled[name], spaces, mesh, {},
                {c: cmap[c] for c in f.coefficients()}, {k: kmap[k] for k in f.constants()},
            )  # fmt: skip
        return out


def _data_signature(coefficients: list[Any], constants: list[Any]) -> tuple[list[Any], list[Any]]:
    """What a call's data must share with the first call's, in order: each coefficient's
    element and name, each constant's shape."""
    return ([(c.ufl_element(), getattr(c, "name", None)) for c in coefficients], [k.ufl_shape for k in constants])


def _abstract_space(V: Any) -> ufl.FunctionSpace:
    """A UFL function space with the element and domain of ``V`` and no dof data."""
    return ufl.FunctionSpace(V.mesh.ufl_domain(), V.ufl_element())


class LinearSolveError(RuntimeError):
    """A KSP did not converge (the discrete problem reports it to the scheme as a
    failed sweep)."""


class LinearSolver:
    """Solve ``a(u, w) = L(w) + L_step(w)`` for ``u`` with Dirichlet ``bcs``, from the
    compiled ``system`` (:func:`system_forms` or :meth:`FormCache.system`).

    ``L_step`` (optional) is a linear form that changes only between time steps
    (manufactured forcing, say): it is assembled by :meth:`update_step_terms`
    and added to every solve of the step. ``frozen`` solvers need the residual
    ``system.R``.
    """

    def __init__(
        self,
        name: str,
        system: SystemForms,
        u: fem.Function,
        bcs: Sequence[fem.DirichletBC] = (),
        *,
        petsc_options: dict[str, Any] | None = None,
        nullspace_dofs: np.ndarray | None = None,
        fields: Sequence[tuple[str, np.ndarray]] = (),
        timer: PhaseTimer | None = None,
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
        if frozen and system.R is None:
            raise ValueError(f"{name}: frozen operators need the residual form R")
        self.a, self.L, self.L_step, self.R = system.a, system.L, system.L_step, system.R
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
