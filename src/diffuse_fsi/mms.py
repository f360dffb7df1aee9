"""Example 1 of the paper (§5.1): convergence by manufactured solutions
(docs/validation/example1.md).

The exact fields are written once, as UFL expressions of x and t; the forcing of
(m1), (m3)–(m4) and (m5) is the residual of the *same* weak forms the solver
discretises, evaluated on them (see :class:`diffuse_fsi.problem.FSIProblem`),
so no hand-derived formula can drift out of sync.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Iterator, Sequence

import dolfinx.fem as fem
import numpy as np
import ufl
from dolfinx import mesh as dmesh
from mpi4py import MPI

from diffuse_fsi.parameters import Discretisation, Physics, Stabilisation, SubIterationControl
from diffuse_fsi.problem import ExactSolution, FSIProblem, VelocityDirichlet
from diffuse_fsi.scheme import StepInfo, time_steps
from diffuse_fsi.timing import PhaseTimer


def v_ref(x: Any, t: Any) -> Any:
    """v_ref = 0.2 sin(πt) [sin(πx) cos(πy), −cos(πx) sin(πy)] (divergence free)."""
    pi = math.pi
    return 0.2 * ufl.sin(pi * t) * ufl.as_vector(
        [ufl.sin(pi * x[0]) * ufl.cos(pi * x[1]), -ufl.cos(pi * x[0]) * ufl.sin(pi * x[1])]
    )


def B_ref(x: Any, t: Any) -> Any:
    """B_ref = 1e−5 sin(πt) (x+10)² (y+10)² [[1, 6], [6, 5]]."""
    s = 1e-5 * ufl.sin(math.pi * t) * (x[0] + 10.0) ** 2 * (x[1] + 10.0) ** 2
    return s * ufl.as_matrix([[1.0, 6.0], [6.0, 5.0]])


def phi_ref(x: Any, t: Any) -> Any:
    """φ_ref = sin(πt) cos(πx) cos(πy)."""
    pi = math.pi
    return ufl.sin(pi * t) * ufl.cos(pi * x[0]) * ufl.cos(pi * x[1])


def p_ref(x: Any, t: Any) -> Any:
    """p_ref = constant (zero, mean-zero normalisation)."""
    return 0.0 * x[0]


EXACT = ExactSolution(v=v_ref, p=p_ref, phi=phi_ref, B=B_ref)


@dataclass(frozen=True)
class MMSCase:
    """A manufactured-solution case: the paper's Table 1 (docs/validation/example1.md,
    "Set-up")."""

    name: str
    description: str
    physics: Physics
    t_end: float = 0.8
    base_cells: int = 5  # level i: 5·2^i cells a side
    base_dt: float = 0.2  # level i: Δt = 0.2/2^i
    eps_over_h: float = 4.0  # ε = 4 Δx
    diagonal: str = "right"
    control: SubIterationControl = field(default_factory=SubIterationControl)
    stabilisation: Stabilisation = field(default_factory=Stabilisation)
    discretisation: Discretisation = field(default_factory=Discretisation)

    def level(self, i: int) -> tuple[int, float, float]:
        """(cells a side, Δt, h) of level i."""
        n = self.base_cells * 2**i
        return n, self.base_dt / 2**i, 1.0 / n


MMS_CASES: dict[str, MMSCase] = {
    "mms-case1": MMSCase(
        "mms-case1",
        "paper Example 1, Case 1: viscoelastic structure (G_F = 0.5, mu_S = 0.5), delta_stab = 0",
        Physics(rho_F=1, rho_S=1, mu_F=1, mu_S=0.5, G_F=0.5, G_S=1, alpha_F=1, gamma=1e-4,
                mobility=1.0, delta_stab=0.0),
    ),  # fmt: skip
    "mms-case2": MMSCase(
        "mms-case2",
        "paper Example 1, Case 2: purely elastic structure (G_F = 0, mu_S = 0), delta_stab = 1e-3",
        Physics(rho_F=1, rho_S=1, mu_F=1, mu_S=0.0, G_F=0.0, G_S=1, alpha_F=1, gamma=1e-4,
                mobility=1.0, delta_stab=1e-3),
    ),  # fmt: skip
}


@dataclass
class LevelResult:
    level: int
    dt: float
    h: float
    e_v: float
    e_B: float
    e_phi: float
    subiterations_mean: float
    steps: int
    statuses: dict[str, int]
    norms: list[dict[str, float]]
    mass_drift: float
    timings: dict[str, dict[str, float]]

    def summary(self) -> dict[str, Any]:
        return {
            "level": self.level,
            "dt": self.dt,
            "h": self.h,
            "e_v": self.e_v,
            "e_B": self.e_B,
            "e_phi": self.e_phi,
            "subiterations_mean": self.subiterations_mean,
        }


def with_overrides(case: MMSCase, overrides: Sequence[str]) -> MMSCase:
    """``case`` with ``stabilisation.KEY=VALUE`` / ``subiterations.KEY=VALUE`` /
    ``physics.KEY=VALUE`` (e.g. ``physics.fraction``; ε is set by the level) /
    ``discretisation.KEY=VALUE`` applied
    (the ``--set`` of ``diffuse-fsi convergence``); bad keys raise ConfigError, bad
    values ParameterError."""
    import dataclasses

    from diffuse_fsi.config import ConfigError, parse_override

    sections = {"stabilisation": "stabilisation", "subiterations": "control", "physics": "physics",
                "discretisation": "discretisation"}  # fmt: skip
    changes: dict[str, dict[str, Any]] = {}
    for text in overrides:
        path, value = parse_override(text)
        if len(path) != 2 or path[0] not in sections:
            raise ConfigError(
                f"--set {text}: only stabilisation.KEY, subiterations.KEY, physics.KEY or "
                "discretisation.KEY apply to convergence"
            )
        target = getattr(case, sections[path[0]])
        if path[1] not in {f.name for f in dataclasses.fields(target)}:
            raise ConfigError(f"--set {text}: unknown key {path[1]!r} in {path[0]}")
        changes.setdefault(path[0], {})[path[1]] = value
    for section, kv in changes.items():
        attr = sections[section]
        case = dataclasses.replace(case, **{attr: dataclasses.replace(getattr(case, attr), **kv)})
    return case


def build_problem(
    case: MMSCase,
    level: int,
    comm: MPI.Comm = MPI.COMM_WORLD,
    *,
    discretisation: Discretisation | None = None,
    timer: PhaseTimer | None = None,
) -> tuple[FSIProblem, float]:
    """The FEM problem of ``case`` at refinement ``level``, initialised at t = 0
    (with ``case.discretisation`` unless ``discretisation`` is given)."""
    if discretisation is None:
        discretisation = case.discretisation
    n, dt, h = case.level(level)
    diagonal = {
        "right": dmesh.DiagonalType.right,
        "left": dmesh.DiagonalType.left,
        "crossed": dmesh.DiagonalType.crossed,
    }[case.diagonal]
    mesh = dmesh.create_unit_square(comm, n, n, dmesh.CellType.triangle, diagonal=diagonal)
    physics = replace(case.physics, eps=case.eps_over_h * h)
    tdim = mesh.topology.dim
    mesh.topology.create_entities(tdim - 1)
    mesh.topology.create_connectivity(tdim - 1, tdim)
    boundary = dmesh.exterior_facet_indices(mesh.topology)
    problem = FSIProblem(
        mesh,
        physics,
        velocity_bcs=[VelocityDirichlet(boundary, v_ref)],
        exact=EXACT,
        discretisation=discretisation,
        timer=timer,
        stabilisation=case.stabilisation,
        frozen_operators=case.control.operators == "frozen",
    )
    problem.set_initial_exact(0.0)
    return problem, dt


class AnalysisNorms:
    """The norms the modelling-error analysis assumes bounded (paper fig. 3):
    ‖∇v‖_{L∞}, ‖D_t φ‖_{L∞} with D_t φ ≈ (φ^{n+1} − φⁿ)/Δt + v^{n+1}·∇φ^{n+1},
    and ‖φ‖⁴_{W^{1,4}} = ∫ φ⁴ + |∇φ|⁴. L∞ norms are maxima over the nodes of a
    discontinuous space of the expression's degree."""

    def __init__(self, problem: FSIProblem) -> None:
        import basix.ufl

        self.problem = problem
        mesh = problem.mesh
        cell = mesh.basix_cell()
        d = problem.dim
        kv = problem.disc.degree_v
        kphi = problem.disc.degree_phi
        v = problem.level("v", "n")
        phi = problem.level("phi", "n")
        phi_old = problem.level("phi", "nm1")
        self.inv_dt = fem.Constant(mesh, np.float64(1.0))
        self.grad_v = fem.Function(fem.functionspace(mesh, basix.ufl.element(
            "DG", cell, max(kv - 1, 0), shape=(d, d))))  # fmt: skip
        self.dphi = fem.Function(fem.functionspace(mesh, basix.ufl.element("DG", cell, kv + kphi - 1)))
        self._grad_v = fem.Expression(ufl.grad(v), self.grad_v.function_space.element.interpolation_points)
        self._dphi = fem.Expression(
            (phi - phi_old) * self.inv_dt + ufl.dot(v, ufl.grad(phi)),
            self.dphi.function_space.element.interpolation_points,
        )
        self._w14 = fem.form((phi**4 + ufl.inner(ufl.grad(phi), ufl.grad(phi)) ** 2) * ufl.dx)

    def __call__(self, dt: float) -> dict[str, float]:
        comm = self.problem.comm
        self.inv_dt.value = 1.0 / dt
        self.grad_v.interpolate(self._grad_v)
        self.dphi.interpolate(self._dphi)
        d = self.problem.dim
        gv = self.grad_v.x.array.reshape(-1, d * d)
        gv_max = float(np.sqrt((gv**2).sum(axis=1)).max(initial=0.0))
        dphi_max = float(np.abs(self.dphi.x.array).max(initial=0.0))
        return {
            "grad_v_Linf": comm.allreduce(gv_max, op=MPI.MAX),
            "Dt_phi_Linf": comm.allreduce(dphi_max, op=MPI.MAX),
            "phi_W14_pow4": comm.allreduce(fem.assemble_scalar(self._w14), op=MPI.SUM),
        }


def relative_errors(problem: FSIProblem, t: float, quadrature_degree: int = 8) -> dict[str, float]:
    """Relative L² errors of v, B, φ at time t against the exact solution."""
    mesh = problem.mesh
    x = ufl.SpatialCoordinate(mesh)
    tc = fem.Constant(mesh, np.float64(t))
    dx = ufl.dx(domain=mesh, metadata={"quadrature_degree": quadrature_degree})
    out = {}
    for name, exact in (("v", v_ref), ("B", B_ref), ("phi", phi_ref)):
        uh = problem.level(name, "n")
        ue = exact(x, tc)
        err = fem.form(ufl.inner(uh - ue, uh - ue) * dx)
        ref = fem.form(ufl.inner(ue, ue) * dx)
        e2 = problem.comm.allreduce(fem.assemble_scalar(err), op=MPI.SUM)
        r2 = problem.comm.allreduce(fem.assemble_scalar(ref), op=MPI.SUM)
        out[f"e_{name}"] = math.sqrt(e2 / r2)
    return out


def run_level(
    case: MMSCase,
    level: int,
    comm: MPI.Comm = MPI.COMM_WORLD,
    *,
    discretisation: Discretisation | None = None,
    progress: Any = None,
    scheme: str = "partitioned",
) -> LevelResult:
    """run(level) -> errors: one level of the convergence study."""
    timer = PhaseTimer()
    problem, dt = build_problem(case, level, comm, discretisation=discretisation, timer=timer)
    norms = AnalysisNorms(problem)
    mass0 = problem.mass()
    iters: list[int] = []
    statuses: dict[str, int] = {}
    series: list[dict[str, float]] = []
    driver: Any = problem
    if scheme == "monolithic":
        from diffuse_fsi.monolithic import MonolithicProblem

        driver = MonolithicProblem(problem)
    elif scheme != "partitioned":
        raise ValueError(f"scheme must be 'partitioned' or 'monolithic', got {scheme!r}")
    steps: Iterator[StepInfo] = time_steps(driver, dt=dt, t_end=case.t_end, control=case.control)
    info = None
    for info in steps:
        iters.append(info.subiterations)
        statuses[info.status] = statuses.get(info.status, 0) + 1
        row = {"t": info.t, "subiterations": info.subiterations, **norms(info.dt)}
        series.append(row)
        if progress is not None:
            progress(level, info)
    assert info is not None
    errors = relative_errors(problem, info.t)
    n, dt, h = case.level(level)
    return LevelResult(
        level=level,
        dt=dt,
        h=h,
        e_v=errors["e_v"],
        e_B=errors["e_B"],
        e_phi=errors["e_phi"],
        subiterations_mean=float(np.mean(iters)),
        steps=len(iters),
        statuses=statuses,
        norms=series,
        mass_drift=problem.mass() - mass0,
        timings=timer.as_dict(),
    )


def observed_rates(results: list[LevelResult], key: str) -> list[float]:
    """log2 of error ratios between consecutive levels (levels halve h and Δt)."""
    out = []
    for a, b in zip(results, results[1:]):
        ea, eb = getattr(a, key), getattr(b, key)
        out.append(math.log(ea / eb) / math.log(a.h / b.h))
    return out
