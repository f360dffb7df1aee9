"""From a :class:`~diffuse_fsi.config.Case` to a ready :class:`~diffuse_fsi.problem.FSIProblem`:
mesh, walls, initial phase field, boundary conditions, materials.

Built-in cases are TOML files shipped in ``diffuse_fsi/case_files/`` (copy and edit).
"""

from __future__ import annotations

import dataclasses
import gc
import math
import time
from importlib import resources
from pathlib import Path
from typing import Any, Sequence

import dolfinx.fem as fem
import numpy as np
import ufl
from mpi4py import MPI

from diffuse_fsi import config
from diffuse_fsi import mesh as meshing
from diffuse_fsi import remesh
from diffuse_fsi.config import Case, ConfigError, load_case, velocity_value
from diffuse_fsi.expressions import Expression, to_ufl
from diffuse_fsi.problem import FSIProblem, InitialData, PhaseDirichlet, VelocityDirichlet


def builtin_case_files() -> dict[str, Path]:
    """name -> path of the shipped case files."""
    root = resources.files("diffuse_fsi") / "case_files"
    return {Path(str(p)).stem: Path(str(p)) for p in root.iterdir() if str(p).endswith(".toml")}


def resolve_case_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            raise ConfigError(f"case file not found: {p}")
        return p
    files = builtin_case_files()
    if name_or_path not in files:
        raise ConfigError(f"unknown case {name_or_path!r}; built-in: {', '.join(sorted(files))} (or a .toml path)")
    return files[name_or_path]


def parse_expression(text: str, x: Any, t: Any, eps: float, key: str = "expression") -> Any:
    """A UFL expression from a string of x, y (, z), t, eps, the constants pi and e and
    the functions of :mod:`diffuse_fsi.expressions` (parsed and checked, never
    executed); a refused string raises ConfigError naming ``key``."""
    return to_ufl(config.parse_expression(text, key, len(x)), x, t, eps)


def signed_distance_ufl(case: Case, x: Any) -> Any:
    """Signed distance (negative inside) to the union of the bodies (ellipses: scaled radius)."""
    d = None
    for body in case.bodies:
        c = body.center
        if body.shape in ("circle", "sphere"):
            r = ufl.sqrt(sum((x[i] - c[i]) ** 2 for i in range(len(c))))
            di = r - body.radius
        else:
            a = body.semi_axes
            rho = ufl.sqrt(sum(((x[i] - c[i]) / a[i]) ** 2 for i in range(len(c))))
            di = (rho - 1.0) * min(a)
        d = di if d is None else ufl.min_value(d, di)
    return d


def signed_distance_numpy(case: Case, x: np.ndarray) -> np.ndarray:
    """The same on points x of shape (3, N)."""
    d = np.full(x.shape[1], np.inf)
    for body in case.bodies:
        c = np.asarray(body.center)
        k = len(c)
        if body.shape in ("circle", "sphere"):
            di = np.sqrt(((x[:k] - c[:, None]) ** 2).sum(axis=0)) - body.radius
        else:
            a = np.asarray(body.semi_axes)
            di = (np.sqrt((((x[:k] - c[:, None]) / a[:, None]) ** 2).sum(axis=0)) - 1.0) * a.min()
        d = np.minimum(d, di)
    return d


def build_mesh(case: Case, comm: MPI.Comm = MPI.COMM_WORLD) -> Any:
    dom = case.domain
    if dom.dim == 2:
        msh = meshing.rectangle(comm, dom.lower, dom.upper, dom.cells, diagonal=dom.diagonal)
    else:
        msh = meshing.box(comm, dom.lower, dom.upper, dom.cells)
    m = case.mesh
    if m.boxes:
        boxes = [(b.lower, b.upper) for b in m.boxes]
        msh = meshing.refine_boxes(msh, boxes, min(b.h for b in m.boxes), max_rounds=m.max_rounds)
    if m.band_h > 0 and case.bodies:
        msh = meshing.refine_band(
            msh, lambda x: signed_distance_numpy(case, x), m.band_width, m.band_h, max_rounds=m.max_rounds
        )
    return msh


def check_resolution(case: Case, msh: Any) -> float:
    """The mesh must resolve ε in the initial interface region (h ≤ ε / cells_per_eps)."""
    eps = case.physics.eps
    where = None
    if case.bodies:
        width = max(2.0 * eps, case.mesh.band_width)
        where = lambda x: np.abs(signed_distance_numpy(case, x)) < width  # noqa: E731
    try:
        return meshing.check_resolves(
            msh, eps, cells_per_eps=case.mesh.cells_per_eps, where=where, measure="min_edge"
        )
    except ValueError as exc:
        raise ConfigError(f"physics.eps: {exc}") from None


def build_problem(
    case: Case, comm: MPI.Comm = MPI.COMM_WORLD, msh: Any = None, timer: Any = None, form_cache: Any = None
) -> FSIProblem:
    """Mesh, boundary conditions and initial data of ``case`` -> an initialised FSIProblem
    (with ``form_cache``, a previous problem's compiled forms: a rebuild on another mesh)."""
    if msh is None:
        msh = build_mesh(case, comm)
        check_resolution(case, msh)
    dom = case.domain
    d = dom.dim
    tags = meshing.tag_walls(msh, dom.lower, dom.upper)
    fdim = msh.topology.dim - 1
    msh.topology.create_connectivity(fdim, msh.topology.dim)
    eps = case.physics.eps
    walls = meshing.WALLS_2D if d == 2 else meshing.WALLS_3D
    if case.manufactured.solution:
        return _manufactured_problem(case, msh, tags, walls, timer)
    velocity_bcs: list[VelocityDirichlet] = []
    phase_bcs: list[PhaseDirichlet] = []
    for i, wall in enumerate(walls):
        bc = case.boundary.get(wall)
        # owned facets of the wall; locate_dofs_topological shares the dofs with other ranks
        facets = meshing.wall_facets(msh, tags, wall)
        kind = "no-slip" if bc is None else bc.velocity
        comps = velocity_value(bc) if bc is not None else None
        if comps is not None:
            # a zero Constant on the mesh: UFL folds ``c + 0.0 * x[0]`` to the number c,
            # and an expression without a domain cannot be compiled (a constant lid)
            zero = fem.Constant(msh, 0.0)
            exprs = tuple(
                config.parse_expression(c, f"boundary.{wall}.velocity[{j}]", d) for j, c in enumerate(comps)
            )

            def value(x: Any, t: Any, exprs: tuple[Expression, ...] = exprs, zero: Any = zero) -> Any:
                return ufl.as_vector([to_ufl(e, x, t, eps) + zero for e in exprs])

            velocity_bcs.append(VelocityDirichlet(facets, value))
        elif kind == "no-slip":
            velocity_bcs.append(VelocityDirichlet(facets))
        elif kind == "free-slip":
            velocity_bcs.append(VelocityDirichlet(facets, component=i // 2))
        if bc is not None and bc.phi == "dirichlet":
            phase_bcs.append(PhaseDirichlet(facets, bc.phi_value))

    if case.initial.phi:
        phi_expr = config.parse_expression(case.initial.phi, "initial.phi", d)
        phi0 = lambda x: to_ufl(phi_expr, x, 0.0, eps) + 0.0 * x[0]  # noqa: E731
    elif case.bodies:
        if case.initial.profile == "tanh":
            phi0 = lambda x: ufl.tanh(signed_distance_ufl(case, x) / (math.sqrt(2.0) * eps))  # noqa: E731
        else:
            phi0 = lambda x: ufl.conditional(ufl.le(signed_distance_ufl(case, x), 0.0), -1.0, 1.0)  # noqa: E731
    else:
        phi0 = lambda x: 1.0 + 0.0 * x[0]  # noqa: E731  pure fluid
    problem = FSIProblem(
        msh, case.physics, initial=InitialData(phi=phi0), velocity_bcs=velocity_bcs, phase_bcs=phase_bcs,
        mass_correction=case.numerics.mass_correction and bool(case.bodies or case.initial.phi),
        timer=timer, form_cache=form_cache, **_numerics(case),
    )  # fmt: skip
    problem.increment_floor = case.subiterations.increment_floor
    return problem


def _numerics(case: Case) -> dict[str, Any]:
    """The FSIProblem arguments every case sets the same way."""
    return {
        "discretisation": case.discretisation,
        "solver_options": case.solvers,
        "stabilisation": case.stabilisation,
        "frozen_operators": case.subiterations.operators == "frozen",
    }  # fmt: skip


def _manufactured_problem(case: Case, msh: Any, tags: Any, walls: Sequence[str], timer: Any) -> FSIProblem:
    """A case with ``[manufactured] solution``: v = v_ref on every wall, φ with
    homogeneous Neumann conditions, the exact fields at t = 0 as initial data and
    the forcing that makes them exact (diffuse_fsi.solutions)."""
    from diffuse_fsi.solutions import SOLUTIONS

    exact, _ = SOLUTIONS[case.manufactured.solution]
    facets = np.unique(np.concatenate([meshing.wall_facets(msh, tags, wall) for wall in walls]))
    problem = FSIProblem(
        msh, case.physics, velocity_bcs=[VelocityDirichlet(facets, exact.v)], exact=exact, timer=timer,
        **_numerics(case),
    )  # fmt: skip
    problem.increment_floor = case.subiterations.increment_floor
    problem.set_initial_exact(0.0)
    return problem


def load_builtin_or_file(name_or_path: str, overrides: list[str] = (), preset: str | None = None) -> Case:  # type: ignore[assignment]
    return load_case(resolve_case_path(name_or_path), list(overrides), preset)


# --- the moving band (mesh.remesh_every) -------------------------------------------


def base_case(case: Any) -> Any:
    """The case without its initial-interface band (the base of every remesh)."""
    return dataclasses.replace(case, mesh=dataclasses.replace(case.mesh, band_h=0.0))


def adapted_mesh(case: Any, points: np.ndarray, comm: MPI.Comm) -> Any:
    """The base mesh refined to ``mesh.band_h`` within ``mesh.band_width`` of ``points``."""
    base = build_mesh(base_case(case), comm)
    m = case.mesh
    # the band is only as sharp as the node spacing of the points: thin them to h/2
    pts = remesh.decimate(points, 0.5 * m.band_h)
    # refine_band asks whether the distance is below width + h (h ≤ the base cell's
    # diameter): beyond that, a lower bound does
    dom = case.domain
    h_base = np.sqrt(dom.dim) * max((u - lo) / n for lo, u, n in zip(dom.lower, dom.upper, dom.cells))
    distance = remesh.distance_to_points(pts, cutoff=m.band_width + 1.01 * h_base)
    return meshing.refine_band(base, distance, m.band_width, m.band_h, max_rounds=m.max_rounds)


def band_displacement(case: Case, problem: Any) -> float:
    """How far the interface has moved from where the mesh's band was built: the largest
    distance of a current interface point (|φⁿ| < ½, :func:`diffuse_fsi.remesh.interface_points`)
    to the points the mesh was built from (``problem.mesh_points``), or, on the initial
    mesh, to the bodies' interface points (|signed distance| < 0.777 ε, where
    |tanh(d/(√2 ε))| < ½); at most ``mesh.band_width`` (a lower bound beyond). Accurate
    to about the spacing of the points (``band_h``/2); the same on every rank."""
    points = remesh.interface_points(problem)
    if len(points) == 0:
        return 0.0
    width = case.mesh.band_width
    if problem.mesh_points is not None:
        reference = remesh.decimate(problem.mesh_points, 0.5 * case.mesh.band_h)
        moved = remesh.distance_to_points(reference, cutoff=width)(points.T)
    else:
        half = math.sqrt(2.0) * math.atanh(remesh.INTERFACE_LEVEL) * case.physics.eps
        moved = np.clip(np.abs(signed_distance_numpy(case, points.T)) - half, 0.0, width)
    return float(moved.max())


def rebuild_on_interface(case: Case, problem: Any, comm: MPI.Comm, timer: Any) -> tuple[FSIProblem, dict[str, float]]:
    """A new problem on a mesh refined around the current interface, with every
    time level carried over (diffuse_fsi.remesh), and its ``remesh.csv`` entry; the
    old problem is destroyed."""
    t0 = time.perf_counter()
    with timer("remesh", "mesh"):
        points = remesh.interface_points(problem)
        msh = adapted_mesh(case, points, comm)
    t1 = time.perf_counter()
    with timer("remesh", "build"):
        new = build_problem(case, comm, msh=msh, timer=timer, form_cache=problem.form_cache)
    t2 = time.perf_counter()
    with timer("remesh", "transfer"):
        defects = remesh.transfer(problem, new)
        # free the old mesh's factors and fields now: left to the garbage collector, the
        # old problems' reference cycles outlive many remeshes (measured at the paper's
        # resolution on 2 ranks: +0.8 GB per rank per remesh)
        problem.destroy()
        gc.collect()
        new.mesh_points = points
    t3 = time.perf_counter()
    tdim = msh.topology.dim
    return new, {
        "cells": msh.topology.index_map(tdim).size_global,
        "cells_before": problem.mesh.topology.index_map(tdim).size_global,
        "interface_points": len(points),
        "mesh_s": t1 - t0,
        "build_s": t2 - t1,
        "transfer_s": t3 - t2,
        "mass_defect_n": defects.get("n", 0.0),
        "mass_defect_nm1": defects.get("nm1", 0.0),
    }
