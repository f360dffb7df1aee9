"""The discrete state: spaces, fields and their time levels, the UFL constants every
form shares, the iterate vectors of the sub-iteration, and the initial data.

Fields and time levels (each a ``dolfinx.fem.Function``):

==========  ============================  =====================================
group       space                         levels held
==========  ============================  =====================================
``ch``      P_k × P_k  (φ, m)             iterate κ+1, iterate κ, n, n−1
``B``       symmetric d×d P_k             iterate κ+1, iterate κ, n, n−1
``ns``      P_k^d × P_{k−1}  (v, p)       iterate κ+1, iterate κ, n, n−1
==========  ============================  =====================================

The keys of a group are the time *levels* ``"n"``, ``"nm1"`` (:data:`LEVELS`) and
the *iterates* ``"new"`` (κ+1), ``"prev"`` (κ) of the step being solved
(:data:`ITERATES`). :attr:`FieldState.fields` is the one table of the fields
φ, m, B, v, p: its group, the field's collapsed space and its dofs in the group's space.

The group ``B`` holds the variable of (m5): B itself, or with
``physics.conformation = "sqrt"`` its symmetric square root b (B = b·b). Whatever
uses B as a tensor (the elastic stress, the trace term, diagnostics, output) takes it
from :meth:`FieldState.conformation` (UFL) or :meth:`FieldState.nodal_conformation`
(nodal values); level ``"B"`` of :meth:`FieldState.level` is the stored variable.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import basix.ufl
import dolfinx.fem as fem
import numpy as np
import ufl
from dolfinx import mesh as dmesh
from mpi4py import MPI

from diffuse_fsi.forms.elastic_tensor import conformation_tensor
from diffuse_fsi.materials import MaterialLaws
from diffuse_fsi.parameters import Discretisation, Physics

if TYPE_CHECKING:
    from diffuse_fsi.problem.manufactured import ExactSolution

#: A field given as a UFL expression of the spatial coordinate x and time t.
SpaceTimeExpr = Callable[[Any, Any], Any]

#: the time levels of the scheme (n, n−1) and the iterates (κ+1, κ) of a step
LEVELS = ("n", "nm1")
ITERATES = ("new", "prev")
GROUPS = ("ch", "B", "ns")


@dataclass
class InitialData:
    """Initial fields as UFL expressions of x (``None``: v = 0, B = I)."""

    phi: Callable[[Any], Any]
    v: Callable[[Any], Any] | None = None
    B: Callable[[Any], Any] | None = None


@dataclass(frozen=True)
class FieldEntry:
    """One field of :attr:`FieldState.fields`."""

    group: str  # "ch", "B" or "ns": the attribute holding the field's levels
    index: int | None  # the field's sub-space of the group's mixed space (None: all of it)
    space: fem.FunctionSpace  # the collapsed space of the field
    dofs: np.ndarray  # the field's dofs in the group's space (local, with ghosts)


def owned_size(V: fem.FunctionSpace) -> int:
    """The number of owned (unrolled) dofs of V."""
    return V.dofmap.index_map.size_local * V.dofmap.index_map_bs


class FieldState:
    """Spaces, time levels and the shared UFL constants of the problem on ``mesh``."""

    def __init__(
        self,
        mesh: dmesh.Mesh,
        physics: Physics,
        disc: Discretisation,
        body_force: SpaceTimeExpr | None = None,
    ) -> None:
        self.mesh = mesh
        self.comm = mesh.comm
        self.physics = physics
        self.disc = disc
        d = self.dim = mesh.geometry.dim
        self._build_spaces()

        # --- fields: iterate κ+1, iterate κ, level n, level n−1 -------------
        def levels(V: fem.FunctionSpace, name: str) -> dict[str, fem.Function]:
            return {k: fem.Function(V, name=f"{name}_{k}") for k in (*ITERATES, *LEVELS)}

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
            rho_F=const(p.rho_F), rho_S=const(p.rho_S), mu_F=const(p.mu_F), mu_S=const(p.mu_S),
            G_F=const(p.G_F), G_S=const(p.G_S), alpha_F=const(p.alpha_F), mobility=const(p.mobility),
            mobility_kind=p.mobility_kind, clip_phi=p.clip_phi, fraction=p.fraction,
            relaxation=p.relaxation,
        )  # fmt: skip
        self.gamma = const(p.gamma)
        self.eps = const(p.eps)
        self.delta_stab = const(p.delta_stab)
        self.x = ufl.SpatialCoordinate(mesh)
        if body_force is not None:
            self.body_force = body_force(self.x, self.t)
        else:
            bf = tuple(p.body_force) + (0.0,) * (d - len(p.body_force))
            self.body_force = fem.Constant(mesh, np.array(bf[:d], dtype=np.float64))

        self._midpoints: dict[str, fem.Function] = {}  # DG0 fields of midpoint_values
        dx = ufl.dx(domain=mesh)
        self._mass_forms = {key: fem.form(self.level("phi", key) * dx) for key in LEVELS}
        self._weight = fem.Function(self.V_phi)  # the weight of add_interface_mass
        self._weight_form = fem.form(self._weight * dx)
        if not physics.elastic:
            for f in self.B.values():
                self.interpolate(f, ufl.Identity(d))

    def _build_spaces(self) -> None:
        """The mixed spaces of (φ, m) and (v, p), B's space, their collapsed sub-spaces
        and maps, and the field table."""
        disc, d, cell = self.disc, self.dim, self.mesh.basix_cell()
        e_phi = basix.ufl.element("Lagrange", cell, disc.degree_phi)
        e_v = basix.ufl.element("Lagrange", cell, disc.degree_v, shape=(d,))
        e_p = basix.ufl.element("Lagrange", cell, disc.degree_p)
        e_B = basix.ufl.element("Lagrange", cell, disc.degree_B, shape=(d, d), symmetry=True)
        self.W_ch = fem.functionspace(self.mesh, basix.ufl.mixed_element([e_phi, e_phi]))
        self.W_ns = fem.functionspace(self.mesh, basix.ufl.mixed_element([e_v, e_p]))
        self.V_B = fem.functionspace(self.mesh, e_B)

        def collapse(W: fem.FunctionSpace, i: int) -> tuple[fem.FunctionSpace, np.ndarray]:
            V, dofs = W.sub(i).collapse()
            return V, np.asarray(dofs).ravel()

        self.V_phi, self.map_phi = collapse(self.W_ch, 0)
        self.V_m, self.map_m = collapse(self.W_ch, 1)
        self.V_v, self.map_v = collapse(self.W_ns, 0)
        self.V_p, self.map_p = collapse(self.W_ns, 1)
        imap = self.V_B.dofmap.index_map
        all_B = np.arange((imap.size_local + imap.num_ghosts) * self.V_B.dofmap.index_map_bs)
        self.fields: dict[str, FieldEntry] = {
            "phi": FieldEntry("ch", 0, self.V_phi, self.map_phi),
            "m": FieldEntry("ch", 1, self.V_m, self.map_m),
            "B": FieldEntry("B", None, self.V_B, all_B),
            "v": FieldEntry("ns", 0, self.V_v, self.map_v),
            "p": FieldEntry("ns", 1, self.V_p, self.map_p),
        }

    # --- views -------------------------------------------------------------
    @property
    def groups(self) -> dict[str, dict[str, fem.Function]]:
        """``{"ch": self.ch, "B": self.B, "ns": self.ns}``."""
        return {"ch": self.ch, "B": self.B, "ns": self.ns}

    def level(self, name: str, key: str = "n") -> Any:
        """A UFL view of field ``name`` ('v', 'p', 'phi', 'm', 'B') at level ``key``."""
        entry = self.fields[name]
        f = self.groups[entry.group][key]
        return f if entry.index is None else ufl.split(f)[entry.index]

    def conformation(self, key: str = "n") -> Any:
        """B at level ``key`` as UFL: the stored field, or b·b with the square-root
        conformation (``physics.conformation = "sqrt"``)."""
        return conformation_tensor(self.B[key], self.physics.conformation)

    def nodal_conformation(self, key: str = "n") -> np.ndarray:
        """B at the nodes of its space (local, with ghosts) as full d×d matrices,
        shape (nodes, d, d): the stored B, or b·b node by node (square root)."""
        c = symmetric_to_full(self.B[key].x.array, self.dim)
        return c @ c if self.physics.conformation == "sqrt" else c

    def values(self, name: str, key: str = "n") -> np.ndarray:
        """The dof values of field ``name`` at level ``key`` in its collapsed space (a copy)."""
        entry = self.fields[name]
        return self.groups[entry.group][key].x.array[entry.dofs]

    def mass(self, key: str = "n") -> float:
        """∫ φ dx at level ``key`` ("n" or "nm1")."""
        return float(self.comm.allreduce(fem.assemble_scalar(self._mass_forms[key]), op=MPI.SUM))

    def add_interface_mass(self, defect: float, key: str = "n") -> float:
        """φ ← φ + c w at level ``key``, with the nodal interface weight w = (1 − φ²)₊
        and c = ``defect`` / ∫w (so that ∫φ grows by ``defect``). Returns c (0 where
        ∫w = 0: no interface)."""
        phi = self.values("phi", key)
        w = np.clip(1.0 - phi * phi, 0.0, None)
        self._weight.x.array[:] = w
        integral = self.comm.allreduce(fem.assemble_scalar(self._weight_form), op=MPI.SUM)
        if integral <= 0.0:
            return 0.0
        c = defect / integral
        self.ch[key].x.array[self.map_phi] += c * w
        return c

    def midpoint_values(self, name: str, key: str = "n") -> np.ndarray:
        """Field ``name`` ("v" or "phi") at level ``key`` at the midpoints of the owned
        cells (DG0 interpolation): shape (cells, d) or (cells,)."""
        entry = self.fields[name]
        shape = tuple(entry.space.value_shape)
        if name not in self._midpoints:
            self._midpoints[name] = fem.Function(fem.functionspace(self.mesh, ("DG", 0, shape)))
        f = self._midpoints[name]
        source = self.groups[entry.group][key]
        f.interpolate(source if entry.index is None else source.sub(entry.index))
        n_cells = self.mesh.topology.index_map(self.mesh.topology.dim).size_local
        cells = f.function_space.dofmap.list[:n_cells, 0]
        values = f.x.array.reshape(-1, f.function_space.dofmap.index_map_bs)[cells]
        return values if shape else values[:, 0]

    # --- levels and iterates -------------------------------------------------
    def predict(self, r: float) -> None:
        """Iterates κ and κ+1 ← z^n + r (z^n − z^{n−1})."""
        for levels in self.groups.values():
            prev, n, nm1 = levels["prev"].x.array, levels["n"].x.array, levels["nm1"].x.array
            prev[:] = (1.0 + r) * n - r * nm1
            levels["new"].x.array[:] = prev

    def store_iterate(self) -> None:
        """iterate κ ← iterate κ+1."""
        for levels in self.groups.values():
            levels["prev"].x.array[:] = levels["new"].x.array

    def shift_levels(self, new: dict[str, np.ndarray]) -> None:
        """n−1 ← n, n ← ``new[group]`` for each group."""
        for group, levels in self.groups.items():
            levels["nm1"].x.array[:] = levels["n"].x.array
            levels["n"].x.array[:] = new[group]

    def scatter_iterates(self) -> None:
        """Update the ghosts of iterate κ+1 after a change of its owned values."""
        for levels in self.groups.values():
            levels["new"].x.scatter_forward()

    # --- initial data --------------------------------------------------------
    def interpolate(self, f: fem.Function, expr: Any) -> None:
        """f ← the interpolant of the UFL expression ``expr``."""
        if not ufl.domain.extract_domains(expr):
            # a constant expression (e.g. B = I): attach the mesh through a zero Constant
            expr = expr + fem.Constant(self.mesh, 0.0) * expr
        e = fem.Expression(expr, f.function_space.element.interpolation_points)
        f.interpolate(e)

    def set_initial(self, initial: InitialData, fixed_phi: Sequence[tuple[np.ndarray, float]] = ()) -> None:
        """Set levels n and n−1 (and the iterates) from UFL expressions of x; φ takes
        the values of ``fixed_phi`` ((dofs in W_ch, value): its Dirichlet data) from
        t = 0 on. m is left zero: it is an unknown of every half step."""
        x = self.x
        phi0 = fem.Function(self.V_phi)
        self.interpolate(phi0, initial.phi(x))
        for dofs, value in fixed_phi:
            phi0.x.array[_collapsed(dofs, self.map_phi)] = value
        v0 = fem.Function(self.V_v)
        if initial.v is not None:
            self.interpolate(v0, initial.v(x))
        B0 = initial.B(x) if initial.B is not None else ufl.Identity(self.dim)
        for key in (*LEVELS, *ITERATES):
            self.ch[key].x.array[self.map_phi] = phi0.x.array
            self.ns[key].x.array[:] = 0.0
            self.ns[key].x.array[self.map_v] = v0.x.array
            self.interpolate(self.B[key], B0)
            if self.physics.conformation == "sqrt" and initial.B is not None:
                # b = the nodal principal square root of the interpolated B
                self.B[key].x.array[:], lowest = nodal_sqrt(self.B[key].x.array, self.dim)
                lowest = self.comm.allreduce(lowest, op=MPI.MIN)
                if not lowest > 0.0:  # the relaxation (α/2)(b − b⁻¹) needs b invertible
                    raise ValueError(
                        "physics.conformation = 'sqrt' needs a positive definite initial B; "
                        f"its smallest nodal eigenvalue is {lowest:.3g}"
                    )

    def exact_initial(self, exact: ExactSolution, t0: float = 0.0) -> InitialData:
        """The initial data of the exact solution at ``t0``."""
        tc = fem.Constant(self.mesh, np.float64(t0))
        return InitialData(
            phi=lambda x: exact.phi(x, tc), v=lambda x: exact.v(x, tc), B=lambda x: exact.B(x, tc)
        )


def _symmetric_indices(d: int) -> list[tuple[int, int]]:
    """(i, j) of the components of a symmetric d×d tensor in the storage order of the
    symmetric Lagrange element (the row-major lower triangle: xx, yx, yy in 2D;
    xx, yx, yy, zx, zy, zz in 3D)."""
    return [(i, j) for i in range(d) for j in range(i + 1)]


def symmetric_to_full(values: np.ndarray, d: int) -> np.ndarray:
    """The dof array of a symmetric tensor field as full matrices, shape (nodes, d, d)."""
    idx = _symmetric_indices(d)
    sym = values.reshape(-1, len(idx))
    out = np.empty((sym.shape[0], d, d))
    for k, (i, j) in enumerate(idx):
        out[:, i, j] = out[:, j, i] = sym[:, k]
    return out


def full_to_symmetric(matrices: np.ndarray) -> np.ndarray:
    """The inverse of :func:`symmetric_to_full` (the symmetric part's upper triangle), flat."""
    d = matrices.shape[-1]
    return np.stack([matrices[:, i, j] for i, j in _symmetric_indices(d)], axis=1).ravel()


def nodal_sqrt(values: np.ndarray, d: int) -> tuple[np.ndarray, float]:
    """The principal square root of each nodal matrix of a symmetric tensor field (the
    dof array; negative eigenvalues clipped to 0) and the smallest eigenvalue found."""
    lam, Q = np.linalg.eigh(symmetric_to_full(values, d))
    root = (Q * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]) @ np.swapaxes(Q, 1, 2)
    return full_to_symmetric(root), float(lam.min(initial=np.inf))


def _collapsed(dofs_in_mixed: np.ndarray, dof_map: np.ndarray) -> np.ndarray:
    """Map indices of a mixed space to the collapsed sub-space."""
    inverse = np.full(max(int(dof_map.max(initial=-1)) + 1, 1), -1, dtype=np.int64)
    inverse[dof_map] = np.arange(dof_map.size)
    return inverse[dofs_in_mixed]


class Iterates:
    """The unknowns the acceleration acts on (φ and m, B, v; not p, which is not an
    input of the sweep), as (levels, owned dof indices) blocks, and the increments of
    the sub-iteration (scheme.RelaxableProblem, scheme.AcceleratedProblem)."""

    def __init__(self, state: FieldState) -> None:
        self.comm = state.comm
        self._groups = state.groups
        self.blocks = [(state.ch, np.arange(owned_size(state.W_ch)))]
        if state.physics.elastic:
            self.blocks.append((state.B, np.arange(owned_size(state.V_B))))
        n_ns = owned_size(state.W_ns)
        self.blocks.append((state.ns, np.sort(state.map_v[state.map_v < n_ns])))
        self.scales: list[float] | None = None  # Anderson's, fixed within a step

        dx = ufl.dx(domain=state.mesh)

        def sq(e: Any) -> fem.Form:
            return fem.form(ufl.inner(e, e) * dx)

        names = ("v", "phi", "B") if state.physics.elastic else ("v", "phi")
        self._increment_forms = {
            name: (sq(state.level(name, "new") - state.level(name, "prev")), sq(state.level(name, "new")))
            for name in names
        }

    def increments(self, floor: float) -> dict[str, float]:
        """Relative L² increments ‖z_{κ+1} − z_κ‖ / max(‖z_{κ+1}‖, floor) of v, φ, B (of
        the stored variable: b with the square-root conformation):
        the absolute floor keeps a field at rest (v ~ 1e-17 of round-off) from reading
        as an O(1) relative change."""
        local = np.array([fem.assemble_scalar(f) for pair in self._increment_forms.values() for f in pair])
        total = self.comm.allreduce(local, op=MPI.SUM)
        out = {}
        for i, name in enumerate(self._increment_forms):
            diff, norm = np.sqrt(max(total[2 * i], 0.0)), np.sqrt(max(total[2 * i + 1], 0.0))
            out[name] = float(diff / max(norm, floor))
        return out

    def block_scales(self, floor: float) -> list[float]:
        """1/‖z̃_{κ+1}‖ (ℓ², with the increment floor) of each relaxed field."""
        scales = []
        for levels, idx in self.blocks:
            new = levels["new"].x.array[idx]
            norm = np.sqrt(self.comm.allreduce(float(new @ new), op=MPI.SUM))
            scales.append(1.0 / max(norm, floor))
        return scales

    def residual(self, floor: float) -> np.ndarray:
        """r = z̃_{κ+1} − z_κ on owned dofs, each field scaled by 1/‖z̃_{κ+1}‖ (ℓ²)."""
        blocks = zip(self.blocks, self.block_scales(floor), strict=True)
        return np.concatenate([(lv["new"].x.array[i] - lv["prev"].x.array[i]) * c for (lv, i), c in blocks])

    def relax(self, omega: float) -> None:
        """z_{κ+1} ← z_κ + ω (z̃_{κ+1} − z_κ) (ghosts updated)."""
        for levels, idx in self.blocks:
            new, prev = levels["new"].x.array, levels["prev"].x.array
            new[idx] = prev[idx] + omega * (new[idx] - prev[idx])
        self._scatter()

    def pair(self, floor: float) -> tuple[np.ndarray, np.ndarray]:
        """(z_κ, z̃_{κ+1}), each field scaled by 1/‖z̃‖ (ℓ²) of the first call since
        :attr:`scales` was reset (the first sweep of the step: Anderson mixes
        differences in one set of coordinates)."""
        if self.scales is None:
            self.scales = self.block_scales(floor)
        blocks = list(zip(self.blocks, self.scales, strict=True))
        prev = [levels["prev"].x.array[idx] * c for (levels, idx), c in blocks]
        new = [levels["new"].x.array[idx] * c for (levels, idx), c in blocks]
        return np.concatenate(prev), np.concatenate(new)

    def set(self, z: np.ndarray) -> None:
        """z_{κ+1} ← z (scaled as in :meth:`pair`; ghosts updated)."""
        assert self.scales is not None
        start = 0
        for (levels, idx), c in zip(self.blocks, self.scales, strict=True):
            levels["new"].x.array[idx] = z[start : start + idx.size] / c
            start += idx.size
        self._scatter()

    def _scatter(self) -> None:
        for levels in self._groups.values():
            levels["new"].x.scatter_forward()
