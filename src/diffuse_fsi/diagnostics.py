"""Per-step diagnostics: body geometry and motion, gap to the bottom wall, mass of
φ, and the terms of the paper's diffuse-interface energy law (the columns of
``timeseries.csv``: docs/outputs.md, "Energy law").

:class:`Diagnostics` compiles every form once (in ``__init__``); a call costs a
handful of scalar assemblies, one ``allreduce`` and a few numpy vector
operations. It is meant to be called right after each step, i.e. after
:meth:`FSIProblem.finish_step`, when

* level ``"n"``   holds z^{n+1} (the new time level t^{n+1}),
* level ``"nm1"`` holds z^n   (the previous time level t^n),
* level ``"new"`` still holds the converged half-step iterate z^{n+1/2} that
  produced the step.

All values are MPI-reduced: every rank gets the same dict.

The energy law (paper §2.2.1, Theorem "energy estimate for the diffuse
interface model", proof with z = v, q = p, κ = m, ψ = D_t φ, A = ½ I)::

    d/dt [ ∫ ρ(φ)|v|²/2  +  ½ ‖G(φ) tr B‖_*  +  (γ/ε) ∫ W(φ)  +  (γε/2) ∫ |∇φ|² ]
        + ∫ 2μ(φ)|D(v)|²  +  ∫ M(φ)|∇m|²  +  ½ ‖α(φ) tr B‖_*
      = (α_F d/4) |Ω|  +  (α_F d/4) ∫ φ₀  +  ∫ ρ(φ) f · v

with the paper's trace functional (eq. ``eq:trace-functional``, defined for
symmetric positive-definite B)::

    ‖B‖_{*,Ω} := ∫_Ω tr B,    so   ½ ‖G(φ) tr B‖_* = ½ ∫ G(φ) tr B,
                                   ½ ‖α(φ) tr B‖_* = ½ ∫ α(φ) tr B

(the paper writes the weight inside the "norm"; it is the weighted integral of
tr B, not a norm, and no log det term appears). The paper's statement prints
the body-force power as ``∫ ρ(φ) f``; its proof makes it ∫ ρ(φ) f · v.

The source (α_F d/4)(|Ω| + ∫φ₀) comes from ½ ∫ α(φ)(tr B − d) with
(d/2)∫α(φ) = (α_F d/4) ∫ (1+φ) and conservation of ∫φ. Here it is evaluated
as (d/2) ∫ α(φ^{n+1/2}), which is that value at the current ∫φ (and at φ
clipped to [−1, 1] when the material laws clip, ``clip_phi``).

**The ½ G'(φ) tr B term of (m4)** is what cancels the exchange term
−½ ∫ G'(φ) tr B D_t φ that comes out of d/dt ½∫G(φ) tr B. It is off by default,
as in the paper's numerics (docs/theory/departures.md, "The ½ G′(φ) tr B term
of (m4)"); then the law acquires the extra power (using (m3) and M∇m·n = 0)::

    trace_exchange_power = ½ ∫ G'(φ) tr B  D_t φ = −½ G' ∫ M(φ) ∇(tr B) · ∇m,

G' = (G_F − G_S)/2, which is reported (and is 0 when the term is on, or
without elasticity). The stabilisation δ_stab (∇B, ∇A) contributes nothing
(A = ½ I has ∇A = 0).

**Discrete balance.** Algorithm 1 is a midpoint rule: half step to t^{n+1/2},
linear extrapolation to t^{n+1}. With energies E at the full levels and rates
at the converged half step z^{n+1/2}, one checks::

    E^{n+1} − E^n  ≈  Δt · energy_rate,
    energy_rate = − (viscous + ch + relaxation) + (body force + source + trace exchange)
                = − viscous − ch − ½∫α(φ)(tr B − d) + body force + trace exchange

(the second line subtracts relaxation and source without cancellation);
``energy_balance_residual`` is the left side minus the right side.

It is not small on coarse meshes, and the reason is identified: the continuum
proof uses ∇·v = 0 pointwise, while the Taylor–Hood velocity is only weakly
divergence-free (∫ q ∇·v = 0 for q in the pressure space). Repeating the proof
with the discrete test functions (κ = m^{n+1/2} and ψ = (φ^{n+1} − φ^n)/Δt in the
Cahn–Hilliard system, A = ½ I in (m5), z = v^{n+1/2} in (m1)) leaves two powers
that vanish for ∇·v = 0:

* ``capillary_mismatch_power`` = γε ∫ (∇φ⊗∇φ) : ∇v − ∫ m v·∇φ: the work of the
  capillary stress on the flow minus the interface energy the flow removes by
  advection (continuum: their difference is (γ/ε)∫W ∇·v + (γε/2)∫|∇φ|² ∇·v);
* ``elastic_divergence_power`` = ½ ∫ G(φ) tr B ∇·v (from ∫ G (v·∇) tr B; in the
  structure it is G_S times the rate of change of the structure volume, i.e.
  the drift of ∫φ seen in the energy); with the stress G(φ)(B − I)
  (``physics.elastic_stress = "B-I"``) ∫ G(φ)(½ tr B + 1) ∇·v, the work of the
  isotropic part G(φ)I, which the paper's stress has and this one does not.

``divergence_power`` is their sum, and ``energy_balance_residual_discrete`` =
``energy_balance_residual`` − Δt · ``divergence_power``. Measured (unit square,
16×16, ε = 0.04; tests/unit/test_diagnostics.py): for a relaxing ellipse the
continuum residual is 60–85 % of Δt · energy_rate and the discrete one ≲ 1 %;
for a falling ball, 1.5–8 % and ≲ 0.1 % of the energy change. What remains is
the time discretisation (linearised W', ρ-weighted projection of the momentum),
the kinetic-energy terms that also use ∇·v = 0 (not reported), clipping of the
coefficients and the sub-iteration tolerance. A moving wall (non-zero velocity
Dirichlet data) does work that is not counted; the law assumes v = 0 on ∂Ω.

With ``FSIProblem(mass_correction=True)`` φ^{n+1} is modified after the
extrapolation; the energy that correction adds or removes is not in the rates
and shows up in both residuals.

The call before the first step (level "new" = the initial data, "nm1" = "n")
gives valid energies and geometry; its rates and balance are not meaningful.

Keys returned by :meth:`Diagnostics.__call__` (energies and geometry at level
``"n"`` = t^{n+1} unless stated):

====================================  ===============================================
``mass``                              ∫ φ
``structure_volume``                  ∫ (1 − φ̂)/2,  φ̂ = φ clipped to [−1, 1]
``centroid_x|y|z``                    ∫ x (1 − φ̂)/2 / structure_volume
``velocity_x|y|z``                    ∫ v (1 − φ̂)/2 / structure_volume
``gap_bottom``                        nodal: min{x_vert(a) : φ(a) ≤ 0} − min x_vert
``gap_bottom_interp``                 sub-cell estimate (see :meth:`Diagnostics.gap`)
``gap_wall``                          nodal distance of the structure to the mesh's
                                      bounding box (an axis-aligned box domain)
``phi_min``, ``phi_max``              nodal extrema of φ
``kinetic_energy``                    ∫ ρ(φ)|v|²/2
``elastic_energy``                    ½ ‖G(φ) tr B‖_* = ½ ∫ G(φ) tr B
``interface_energy``                  (γ/ε) ∫ W(φ) + (γε/2) ∫ |∇φ|²,  W = (φ²−1)²/4
``total_energy``                      kinetic + elastic + interface
``total_energy_prev``                 the same at level ``"nm1"`` (t^n)
``viscous_dissipation``               ∫ 2μ(φ)|D(v)|²                   (half step)
``ch_dissipation``                    ∫ M(φ)|∇m|²                      (half step)
``relaxation_dissipation``            ½ ‖α(φ) tr B‖_* = ½ ∫ α(φ) tr B  (half step)
``relaxation_source``                 (d/2) ∫ α(φ) ≈ (α_F d/4)(|Ω| + ∫φ₀)  (half step)
``relaxation_net``                    ½ ∫ α(φ)(tr B − d) (= the two above, subtracted
                                      without cancellation)             (half step)
``body_force_power``                  ∫ ρ(φ) f · v  (f at t^{n+1/2})    (half step)
``trace_exchange_power``              −½ G' ∫ M(φ) ∇tr B · ∇m          (half step)
``capillary_mismatch_power``          γε ∫ (∇φ⊗∇φ):∇v − ∫ m v·∇φ       (half step)
``elastic_divergence_power``          ½ ∫ G(φ) tr B ∇·v (+ ∫ G ∇·v)    (half step)
``divergence_power``                  the sum of the two above
``phi_div_v``                         ∫ φ ∇·v, the source of the ∫φ drift (half step)
``dissipation``                       viscous + ch + relaxation_dissipation
``energy_rate``                       body force + trace exchange − viscous − ch
                                      − relaxation_net
``energy_change``                     total_energy − total_energy_prev
``energy_balance_residual``           energy_change − Δt · energy_rate
``energy_balance_residual_discrete``  energy_balance_residual − Δt · divergence_power
``sharp_area``                        sub-cell accurate measures of {φ < 0} at level
``sharp_centroid_x|y|z``              ``"n"`` (:mod:`diffuse_fsi.sharp`): area/volume,
``sharp_velocity_x|y|z``              centroid, mean velocity, length/area of φ = 0,
``sharp_perimeter``                   circularity (2D) / sphericity (3D); with
``sharp_circularity``                 several bodies also ``*_1``, ``*_2``, …
====================================  ===============================================

"Vertical" is the last coordinate: y in 2D, z in 3D.

The ``sharp_*`` columns come from a :class:`~diffuse_fsi.sharp.SharpDiagnostics`
(``sharp_subdivisions``, ``sharp_centers``); they are left out on meshes it does not
handle (non-simplex cells or curved geometry) and with ``sharp_subdivisions=None``.

(~460 lines, a third of them this account of the energy law and its columns.)
"""

from __future__ import annotations

import math
from typing import Any

import dolfinx.fem as fem
import numpy as np
import ufl
from mpi4py import MPI

from diffuse_fsi.forms.navier_stokes import symgrad
from diffuse_fsi.materials import clip, double_well, solid_fraction
from diffuse_fsi.problem import FSIProblem
from diffuse_fsi.sharp import SharpDiagnostics

_AXES = ("x", "y", "z")


def _lattice_neighbour_pairs(points: np.ndarray, degree: int, simplex: bool) -> np.ndarray:
    """Pairs (i, j), i < j, of reference dof points that are neighbours on the
    degree-k lattice: the edges of the standard subdivision of the cell into
    k^d small cells (for simplices: barycentric coordinates differ by ±1/k in
    exactly two entries; for tensor cells: one coordinate differs by 1/k)."""
    if simplex:
        bary = np.column_stack([1.0 - points.sum(axis=1), points])
    else:
        bary = points
    idx = np.rint(bary * degree).astype(np.int64)
    diff = np.abs(idx[:, None, :] - idx[None, :, :]).sum(axis=2)
    want = 2 if simplex else 1
    i, j = np.nonzero(np.triu(diff == want, k=1))
    return np.column_stack([i, j])


class Diagnostics:
    """Time-series diagnostics of an :class:`FSIProblem` (see the module docstring).

    Args:
        problem: the problem (its fields are read, never written).
        quadrature_degree: fixed quadrature degree for every form; ``None``
            lets UFL estimate it per integrand (W(φ) with P2 φ: degree 8).
        sharp_subdivisions: ``subdivisions`` of the sharp-interface columns
            (:class:`~diffuse_fsi.sharp.SharpDiagnostics`); ``None``: no such columns.
        sharp_centers: seeds of the body centres for them (``None``: one body).
    """

    def __init__(
        self,
        problem: FSIProblem,
        *,
        quadrature_degree: int | None = None,
        sharp_subdivisions: int | None = 2,
        sharp_centers: Any = None,
    ) -> None:
        self.problem = problem
        self.comm = problem.comm
        d = problem.dim
        self.dim = d
        self.vertical = d - 1
        md = {} if quadrature_degree is None else {"quadrature_degree": quadrature_degree}
        dx = ufl.dx(domain=problem.mesh, metadata=md)
        self.trace_exchange = problem.physics.elastic and not problem.physics.trace_term
        integrands: dict[str, Any] = {}
        # level n (t^{n+1}): mass, geometry, motion, energies
        integrands.update(self._motion_integrands())
        integrands.update(self._energy_integrands("n"))
        # level nm1 (t^n): energies for the balance
        integrands.update({f"{k}_prev": e for k, e in self._energy_integrands("nm1").items()})
        # half step (t^{n+1/2}): dissipation and power
        integrands.update(self._half_step_integrands())
        self._names = list(integrands)
        self._forms = [fem.form(e * dx) for e in integrands.values()]
        # sharp-interface measures of {φ < 0} (diffuse_fsi.sharp)
        self.sharp: SharpDiagnostics | None = None
        if sharp_subdivisions is not None and SharpDiagnostics.supported(problem):
            self.sharp = SharpDiagnostics(problem, subdivisions=sharp_subdivisions, centers=sharp_centers)
        self._setup_nodal()

    # --- the integrands (built once) -----------------------------------------------
    def _fields(self, key: str) -> tuple[Any, Any, Any, Any]:
        """(φ, m, v, B) of the problem's level ``key`` (B = b·b with the square-root
        conformation)."""
        p = self.problem
        return p.level("phi", key), p.level("m", key), p.level("v", key), p.conformation(key)

    def _motion_integrands(self) -> dict[str, Any]:
        """Level n: ∫φ, the structure volume, its first moments and momentum (per axis)."""
        phi, _m, v, _B = self._fields("n")
        x = ufl.SpatialCoordinate(self.problem.mesh)
        w = solid_fraction(clip(phi))
        out: dict[str, Any] = {"mass": phi, "structure_volume": w}
        for i in range(self.dim):
            out[f"_first_moment_{_AXES[i]}"] = x[i] * w
            out[f"_momentum_{_AXES[i]}"] = v[i] * w
        return out

    def _energy_integrands(self, key: str) -> dict[str, Any]:
        """The kinetic, elastic and interface energy densities at level ``key``."""
        phi, _m, v, B = self._fields(key)
        mat, gamma, eps = self.problem.materials, self.problem.gamma, self.problem.eps
        return {
            "kinetic_energy": 0.5 * mat.rho(phi) * ufl.inner(v, v),
            "elastic_energy": 0.5 * mat.G(phi) * ufl.tr(B),
            "interface_energy": (gamma / eps) * double_well(phi)
            + 0.5 * gamma * eps * ufl.inner(ufl.grad(phi), ufl.grad(phi)),
        }

    def _half_step_integrands(self) -> dict[str, Any]:
        """The dissipation and power densities at the half step (level "new")."""
        problem, d = self.problem, self.dim
        mat, gamma, eps = problem.materials, problem.gamma, problem.eps
        phi, m, v, B = self._fields("new")
        alpha = mat.alpha(phi)
        I = ufl.Identity(d)  # noqa: E741
        out: dict[str, Any] = {
            "viscous_dissipation": 2.0 * mat.mu(phi) * ufl.inner(symgrad(v), symgrad(v)),
            "ch_dissipation": mat.M(phi) * ufl.inner(ufl.grad(m), ufl.grad(m)),
            "relaxation_dissipation": 0.5 * alpha * ufl.tr(B),
            "relaxation_source": 0.5 * d * alpha,
            "relaxation_net": 0.5 * alpha * ufl.tr(B - I),
            "body_force_power": mat.rho(phi) * ufl.inner(problem.body_force, v),
        }
        # terms that vanish for ∇·v = 0 but not for the weakly divergence-free
        # Taylor–Hood velocity (see the module docstring, "Discrete balance")
        out["capillary_mismatch_power"] = gamma * eps * ufl.inner(
            ufl.outer(ufl.grad(phi), ufl.grad(phi)), ufl.grad(v)
        ) - m * ufl.inner(v, ufl.grad(phi))
        # with the stress G(B − I) the flow receives ∫ G ∇·v more than with G B
        shift = 1.0 if problem.physics.elastic_stress == "B-I" else 0.0
        out["elastic_divergence_power"] = mat.G(phi) * (0.5 * ufl.tr(B) + shift) * ufl.div(v)
        out["phi_div_v"] = phi * ufl.div(v)
        if self.trace_exchange:
            out["trace_exchange_power"] = (
                -0.5 * mat.dG_dphi() * mat.M(phi) * ufl.inner(ufl.grad(ufl.tr(B)), ufl.grad(m))
            )
        return out

    def _setup_nodal(self) -> None:
        """Nodal data of φ for extrema and gaps: dof coordinates, the mesh's bounding
        box, and the lattice-neighbour dof pairs of the sub-cell gap."""
        problem, d = self.problem, self.dim
        mesh, V_phi = problem.mesh, problem.V_phi
        # (the collapse map of DOLFINx 0.11 is a list of one array: map_phi has shape (1, N))
        self._map_phi = np.asarray(problem.map_phi).reshape(-1)
        self._coords = V_phi.tabulate_dof_coordinates()[:, :d].copy()
        gx = mesh.geometry.x[:, :d]
        lo = gx.min(axis=0) if gx.size else np.full(d, np.inf)
        hi = gx.max(axis=0) if gx.size else np.full(d, -np.inf)
        self.box_min = np.array([self.comm.allreduce(float(a), op=MPI.MIN) for a in lo])
        self.box_max = np.array([self.comm.allreduce(float(a), op=MPI.MAX) for a in hi])
        self.ymin = float(self.box_min[self.vertical])
        # sub-cell gap: pairs of lattice-neighbour dofs of each cell, P1 and P2
        # only (there every entity carries at most one dof, so the cell-local
        # dof order is the reference order; for k >= 3 an edge carries several
        # dofs whose order was not checked, and only the nodal estimate is used)
        ufl_el = V_phi.ufl_element()
        degree = ufl_el.embedded_superdegree
        self._cell_dofs = V_phi.dofmap.list
        self._pairs: np.ndarray | None = None
        if degree <= 2 and hasattr(ufl_el, "basix_element"):
            simplex = mesh.topology.cell_name() in ("interval", "triangle", "tetrahedron")
            self._pairs = _lattice_neighbour_pairs(
                np.asarray(ufl_el.basix_element.points), degree, simplex
            )

    # ------------------------------------------------------------------
    def _phi_nodal(self) -> np.ndarray:
        return self.problem.ch["n"].x.array[self._map_phi]

    def gap(self, phi: np.ndarray | None = None) -> tuple[float, float]:
        """(nodal, sub-cell) distance from the bottom wall to the structure.

        Nodal: min of the vertical dof coordinate over the dofs of φ with
        φ ≤ 0, minus the mesh's min vertical coordinate. Sub-cell: the same
        minimum over those dofs *and* the points where φ, linearly interpolated
        between two lattice-neighbour dofs of a cell, changes sign — the lowest
        point of {I_h φ ≤ 0} for I_h the piecewise-linear interpolant on the
        subdivision of each cell into k^d small cells (in 2D exactly; in 3D
        the octahedron diagonals of the P2 subdivision are not searched).
        ``nan`` where no dof has φ ≤ 0 (on no rank).
        """
        if phi is None:
            phi = self._phi_nodal()
        vert = self._coords[:, self.vertical]
        solid = phi <= 0.0
        nodal = float(vert[solid].min()) if solid.any() else math.inf
        interp = nodal
        if self._pairs is not None and self._cell_dofs.size:
            cell_phi = phi[self._cell_dofs]
            crossing = (cell_phi.min(axis=1) <= 0.0) & (cell_phi.max(axis=1) > 0.0)
            dofs = self._cell_dofs[crossing]
            if dofs.size:
                a = dofs[:, self._pairs[:, 0]].ravel()
                b = dofs[:, self._pairs[:, 1]].ravel()
                pa, pb = phi[a], phi[b]
                sel = (pa <= 0.0) != (pb <= 0.0)
                a, b, pa, pb = a[sel], b[sel], pa[sel], pb[sel]
                if a.size:
                    s = pa / (pa - pb)  # in [0, 1]: the zero of the linear interpolant
                    yc = vert[a] + s * (vert[b] - vert[a])
                    interp = min(interp, float(yc.min()))
        nodal = self.comm.allreduce(nodal, op=MPI.MIN)
        interp = self.comm.allreduce(interp, op=MPI.MIN)
        if not math.isfinite(nodal):
            return math.nan, math.nan
        return nodal - self.ymin, interp - self.ymin

    def gap_to_box(self, phi: np.ndarray | None = None) -> float:
        """Nodal distance of the structure (dofs with φ ≤ 0) to the nearest face of
        the mesh's bounding box (the walls of a box domain); ``nan`` if none."""
        if phi is None:
            phi = self._phi_nodal()
        solid = phi <= 0.0
        g = math.inf
        if solid.any():
            c = self._coords[solid]
            g = float(min((c - self.box_min).min(), (self.box_max - c).min()))
        g = self.comm.allreduce(g, op=MPI.MIN)
        return g if math.isfinite(g) else math.nan

    def __call__(self, dt: float) -> dict[str, float]:
        """The columns of the module docstring's table, in that order (collective)."""
        val = self._assemble(dt)
        out: dict[str, float] = {"mass": val["mass"], "structure_volume": val["structure_volume"]}
        vol = val["structure_volume"]
        for prefix, integral in (("centroid", "_first_moment"), ("velocity", "_momentum")):
            for i in range(self.dim):
                a = _AXES[i]
                out[f"{prefix}_{a}"] = val[f"{integral}_{a}"] / vol if vol > 0 else math.nan
        out.update(self._nodal_columns())
        out.update(self._energy_columns(val, dt))
        if self.sharp is not None:
            out.update(self.sharp())
        return out

    def _assemble(self, dt: float) -> dict[str, float]:
        """Every integral, summed over the ranks, with f at t^{n+1/2} (after
        finish_step the problem's time is t^{n+1}; it is restored)."""
        problem = self.problem
        t_full = float(problem.t.value)
        problem.t.value = t_full - 0.5 * dt
        try:
            local = np.array([fem.assemble_scalar(f) for f in self._forms], dtype=np.float64)
        finally:
            problem.t.value = t_full
        total = self.comm.allreduce(local, op=MPI.SUM)
        return dict(zip(self._names, (float(a) for a in total)))

    def _nodal_columns(self) -> dict[str, float]:
        """The gaps and the nodal extrema of φ at level n."""
        out: dict[str, float] = {}
        phi = self._phi_nodal()
        out["gap_bottom"], out["gap_bottom_interp"] = self.gap(phi)
        out["gap_wall"] = self.gap_to_box(phi)
        pmin = float(phi.min()) if phi.size else math.inf
        pmax = float(phi.max()) if phi.size else -math.inf
        out["phi_min"] = self.comm.allreduce(pmin, op=MPI.MIN)
        out["phi_max"] = self.comm.allreduce(pmax, op=MPI.MAX)
        return out

    @staticmethod
    def _energy_columns(val: dict[str, float], dt: float) -> dict[str, float]:
        """Energies, rates and the balance residuals from the integrals ``val``."""
        out: dict[str, float] = {}
        for key in ("kinetic_energy", "elastic_energy", "interface_energy"):
            out[key] = val[key]
        out["total_energy"] = out["kinetic_energy"] + out["elastic_energy"] + out["interface_energy"]
        out["total_energy_prev"] = (
            val["kinetic_energy_prev"] + val["elastic_energy_prev"] + val["interface_energy_prev"]
        )
        for key in ("viscous_dissipation", "ch_dissipation", "relaxation_dissipation",
                    "relaxation_source", "relaxation_net", "body_force_power"):  # fmt: skip
            out[key] = val[key]
        out["trace_exchange_power"] = val.get("trace_exchange_power", 0.0)
        for key in ("capillary_mismatch_power", "elastic_divergence_power", "phi_div_v"):
            out[key] = val[key]
        out["divergence_power"] = out["capillary_mismatch_power"] + out["elastic_divergence_power"]
        out["dissipation"] = (
            out["viscous_dissipation"] + out["ch_dissipation"] + out["relaxation_dissipation"]
        )
        out["energy_rate"] = (
            out["body_force_power"]
            + out["trace_exchange_power"]
            - out["viscous_dissipation"]
            - out["ch_dissipation"]
            - out["relaxation_net"]
        )
        out["energy_change"] = out["total_energy"] - out["total_energy_prev"]
        out["energy_balance_residual"] = out["energy_change"] - dt * out["energy_rate"]
        out["energy_balance_residual_discrete"] = (
            out["energy_balance_residual"] - dt * out["divergence_power"]
        )
        return out


# --- checks of the state after a step (collective) ---------------------------------


def non_finite_fields(problem: Any) -> list[str]:
    """The fields of level n holding NaN or Inf on any rank (collective)."""
    parts = (("phi", problem.ch["n"], problem.map_phi), ("m", problem.ch["n"], problem.map_m),
             ("B", problem.B["n"], slice(None)), ("v", problem.ns["n"], problem.map_v),
             ("p", problem.ns["n"], problem.map_p))  # fmt: skip
    local = np.array([not np.isfinite(f.x.array[where]).all() for _, f, where in parts], dtype=np.int32)
    # a buffer reduction: the pickled allreduce applies max() to whole arrays (ValueError)
    flags = np.zeros_like(local)
    problem.comm.Allreduce(local, flags, op=MPI.MAX)
    return [name for (name, _, _), flag in zip(parts, flags, strict=True) if flag]


def max_speed(problem: Any) -> float:
    """max |vⁿ| over the velocity nodes (a local spike shows here long before the
    mean velocity notices)."""
    v = problem.ns["n"].x.array[problem.map_v].reshape(-1, problem.dim)
    local = float(np.sqrt((v * v).sum(axis=1)).max(initial=0.0))
    return float(problem.comm.allreduce(local, op=MPI.MAX))


def max_trace_B(problem: Any) -> float:
    """max tr Bⁿ over the B nodes (tr I = d; growth in the fluid-side tail of the
    interface, where G(φ) is small but not zero, is the high-Weissenberg signature;
    B = b·b node by node with the square-root conformation)."""
    B = problem.state.nodal_conformation("n")
    local = float(np.trace(B, axis1=1, axis2=2).max(initial=-np.inf)) if B.size else -np.inf
    return float(problem.comm.allreduce(local, op=MPI.MAX))


def min_eigenvalue_B(problem: Any, key: str = "n") -> float:
    """The smallest eigenvalue of B at level ``key`` over the B nodes: < 0 where B has
    lost positive definiteness (≥ 0 by construction with the square-root conformation,
    B = b·b)."""
    B = problem.state.nodal_conformation(key)
    local = float(np.linalg.eigvalsh(B).min(initial=np.inf)) if B.size else np.inf
    return float(problem.comm.allreduce(local, op=MPI.MIN))
