"""Manufactured-solution convergence studies (the paper's Example 1;
docs/validation/example1.md) of any case with ``[manufactured] solution``.

Level i of a case divides its cell size, ``time.dt`` and ``physics.eps`` by 2^i
(the paper: 5·2^i cells a side, Δt = 0.2/2^i, ε = 4Δx): :func:`level_case`. Each
level is built by the one case builder (:func:`diffuse_fsi.cases.build_problem`),
run to ``time.end`` with the scheme's generator, and measured against the exact
solution (:func:`relative_errors`) and the norms the analysis assumes bounded
(:class:`AnalysisNorms`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Iterator

import dolfinx.fem as fem
import numpy as np
import ufl
from mpi4py import MPI

from diffuse_fsi.cases import build_problem
from diffuse_fsi.config import Case
from diffuse_fsi.forms.elastic_tensor import principal_sqrt_2d
from diffuse_fsi.problem import FSIProblem
from diffuse_fsi.scheme import StepInfo, time_steps
from diffuse_fsi.timing import PhaseTimer


def level_case(case: Case, level: int) -> Case:
    """``case`` at refinement ``level``: cells × 2^level, Δt and ε / 2^level."""
    k = 2**level
    return replace(
        case,
        domain=replace(case.domain, cells=tuple(n * k for n in case.domain.cells)),
        time=replace(case.time, dt=case.time.dt / k),
        physics=replace(case.physics, eps=case.physics.eps / k),
    )


def level_size(case: Case, level: int) -> tuple[float, float]:
    """(Δt, h) of ``level``: h is the cell size along x."""
    c = level_case(case, level)
    return c.time.dt, (c.domain.upper[0] - c.domain.lower[0]) / c.domain.cells[0]


def build_level_problem(
    case: Case, level: int, comm: MPI.Comm = MPI.COMM_WORLD, *, timer: PhaseTimer | None = None
) -> tuple[FSIProblem, float]:
    """The initialised problem of ``case`` at ``level`` and its Δt."""
    if not case.manufactured.solution:
        raise ValueError(f"case {case.case.name!r} has no [manufactured] solution")
    c = level_case(case, level)
    return build_problem(c, comm, timer=timer), c.time.dt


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
    #: the L² error of p (absolute: the exact p of Example 1 is 0)
    e_p: float = math.nan
    #: the relative L² error of b, the square root of B (square-root conformation; else nan)
    e_b: float = math.nan

    def summary(self) -> dict[str, Any]:
        out = {
            "level": self.level,
            "dt": self.dt,
            "h": self.h,
            "e_v": self.e_v,
            "e_B": self.e_B,
            "e_phi": self.e_phi,
            "e_p": self.e_p,
            "subiterations_mean": self.subiterations_mean,
        }
        if math.isfinite(self.e_b):
            out["e_b"] = self.e_b
        return out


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
    """L² errors of v, B, φ, p at time t against the problem's exact solution, relative
    to the exact field's norm (absolute where that is 0: p of Example 1). With the
    square-root conformation ``e_B`` is the error of B = b·b (comparable with the B
    form's), and ``e_b`` that of b against the square root of the exact B."""
    assert problem.exact is not None
    mesh = problem.mesh
    x = ufl.SpatialCoordinate(mesh)
    tc = fem.Constant(mesh, np.float64(t))
    dx = ufl.dx(domain=mesh, metadata={"quadrature_degree": quadrature_degree})
    out = {}
    pairs = [
        ("v", problem.level("v", "n"), problem.exact.v(x, tc)),
        ("B", problem.conformation("n"), problem.exact.B(x, tc)),
        ("phi", problem.level("phi", "n"), problem.exact.phi(x, tc)),
        ("p", problem.level("p", "n"), problem.exact.p(x, tc)),
    ]
    if problem.physics.conformation == "sqrt":
        pairs.append(("b", problem.level("B", "n"), principal_sqrt_2d(problem.exact.B(x, tc))))
    for name, uh, ue in pairs:
        err = fem.form(ufl.inner(uh - ue, uh - ue) * dx)
        e2 = problem.comm.allreduce(fem.assemble_scalar(err), op=MPI.SUM)
        r2 = 0.0
        if not isinstance(ue, ufl.constantvalue.Zero):  # (an empty form does not compile)
            r2 = problem.comm.allreduce(fem.assemble_scalar(fem.form(ufl.inner(ue, ue) * dx)), op=MPI.SUM)
        out[f"e_{name}"] = math.sqrt(e2 / r2) if r2 > 0.0 else math.sqrt(e2)
    return out


def run_level(case: Case, level: int, comm: MPI.Comm = MPI.COMM_WORLD, *, progress: Any = None) -> LevelResult:
    """run(level) -> errors: one level of the convergence study (``numerics.scheme``
    chooses Algorithm 1 or the monolithic Newton solve of the same system)."""
    timer = PhaseTimer()
    problem, dt = build_level_problem(case, level, comm, timer=timer)
    norms = AnalysisNorms(problem)
    mass0 = problem.mass()
    iters: list[int] = []
    statuses: dict[str, int] = {}
    series: list[dict[str, float]] = []
    driver: Any = problem
    if case.numerics.scheme == "monolithic":
        from diffuse_fsi.monolithic import MonolithicProblem

        driver = MonolithicProblem(problem)
    steps: Iterator[StepInfo] = time_steps(driver, dt=dt, t_end=case.time.end, control=case.subiterations)
    info = None
    for info in steps:
        iters.append(info.subiterations)
        statuses[info.status] = statuses.get(info.status, 0) + 1
        series.append({"t": info.t, "subiterations": info.subiterations, **norms(info.dt)})
        if progress is not None:
            progress(level, info)
    assert info is not None
    errors = relative_errors(problem, info.t)
    dt, h = level_size(case, level)
    return LevelResult(
        level=level, dt=dt, h=h, e_v=errors["e_v"], e_B=errors["e_B"], e_phi=errors["e_phi"],
        subiterations_mean=float(np.mean(iters)), steps=len(iters), statuses=statuses, norms=series,
        mass_drift=problem.mass() - mass0, timings=timer.as_dict(), e_p=errors["e_p"],
        e_b=errors.get("e_b", math.nan),
    )  # fmt: skip


def observed_rates(results: list[LevelResult], key: str) -> list[float]:
    """log2 of error ratios between consecutive levels (levels halve h and Δt)."""
    out = []
    for a, b in zip(results, results[1:]):
        ea, eb = getattr(a, key), getattr(b, key)
        out.append(math.log(ea / eb) / math.log(a.h / b.h))
    return out
