"""Cost of the parts of a remesh on the meshes of a case: the mesh, the problem built
on it with and without the compiled forms of the first mesh (``FormCache``), and the
transfer of the fields, by the nodal transfer of :mod:`diffuse_fsi.remesh` (the owned
nodes located once per node set) and by DOLFINx's non-matching interpolation (the
interpolation points of every cell, located once per element type).

    .venv/bin/python bench/remesh_cost.py [--case falling-ball-case1] [--preset medium] [--shift 0.006]
    .venv/bin/mpiexec -n 2 .venv/bin/python bench/remesh_cost.py

The old mesh is the case's initial one, the new one is refined around the interface
points moved down by ``--shift``. Both transfers carry levels n and n−1 of φ, m, v, p and
B; the script prints the times (the slower rank's) and the largest difference of the
two transfers' results. Nothing here is a test; run it on an idle machine.
"""

from __future__ import annotations

import argparse
import time

from mpi4py import MPI  # noqa: I001  (MPI before dolfinx: it loads the MPI library)

import dolfinx.fem as fem
import numpy as np

from diffuse_fsi import remesh
from diffuse_fsi.cases import adapted_mesh, build_problem, builtin_case_files
from diffuse_fsi.config import load_case

FIELDS = [("ch", "map_phi", "V_phi"), ("ch", "map_m", "V_m"), ("ns", "map_v", "V_v"), ("ns", "map_p", "V_p")]


def _sources(problem) -> list[tuple[str, fem.Function]]:
    """(space name, field) for levels n and n−1 of every transferred field."""
    out = []
    for group, map_name, space in FIELDS:
        for key in ("n", "nm1"):
            f = fem.Function(getattr(problem, space))
            f.x.array[:] = getattr(problem, group)[key].x.array[getattr(problem, map_name)]
            f.x.scatter_forward()
            out.append((space, f))
    out += [("V_B", problem.B[key]) for key in ("n", "nm1")]
    return out


def nonmatching(old, new, sources) -> list[np.ndarray]:
    tdim = new.mesh.topology.dim
    imap = new.mesh.topology.index_map(tdim)
    cells = np.arange(imap.size_local + imap.num_ghosts, dtype=np.int32)
    made, out = {}, []
    for space, src in sources:
        V_to = getattr(new, space)
        key = V_to.element.interpolation_points.tobytes()
        if key not in made:
            made[key] = fem.create_interpolation_data(V_to, getattr(old, space), cells, padding=remesh.PADDING)
        dst = fem.Function(V_to)
        dst.interpolate_nonmatching(src, cells, made[key])
        dst.x.scatter_forward()
        out.append(dst.x.array.copy())
    return out


def nodal(old, new, sources) -> list[np.ndarray]:
    located: list[remesh.NodeLocation] = []
    out = []
    for space, src in sources:
        V_to = getattr(new, space)
        dst = fem.Function(V_to)
        remesh.nodal_interpolator(V_to, old.mesh, located)(dst, src)
        out.append(dst.x.array.copy())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="falling-ball-case1")
    ap.add_argument("--preset", default=None)
    ap.add_argument("--shift", type=float, default=0.006, help="downward shift of the interface points")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    case = load_case(builtin_case_files()[args.case], ["output.figures=false"], preset=args.preset)
    old = build_problem(case, comm)
    points = remesh.interface_points(old)
    points[:, 1] -= args.shift
    t0 = time.perf_counter()
    msh = adapted_mesh(case, points, comm)
    t_mesh = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    builds = {}
    for label, cache in (("compiled afresh", None), ("compiled forms reused", old.form_cache)):
        comm.Barrier()
        t0 = time.perf_counter()
        new = build_problem(case, comm, msh=msh, form_cache=cache)
        builds[label] = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    sources = _sources(old)
    cells = [p.mesh.topology.index_map(p.mesh.topology.dim).size_global for p in (old, new)]
    if comm.rank == 0:
        print(f"{args.case} {args.preset or ''}: {cells[0]} -> {cells[1]} cells, {comm.size} rank(s)")
        print(f"  mesh {t_mesh:.2f} s; build: " + ", ".join(f"{k} {v:.2f} s" for k, v in builds.items()))
    for _ in range(args.repeat):
        times, results = {}, {}
        for name, method in (("non-matching", nonmatching), ("nodal", nodal)):
            comm.Barrier()
            t0 = time.perf_counter()
            results[name] = method(old, new, sources)
            times[name] = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
        diff = max(float(np.abs(a - b).max(initial=0.0)) for a, b in zip(results["nodal"], results["non-matching"]))
        diff = comm.allreduce(diff, op=MPI.MAX)
        if comm.rank == 0:
            print(f"  transfer: non-matching {times['non-matching']:.2f} s, nodal {times['nodal']:.2f} s "
                  f"({times['non-matching'] / times['nodal']:.2f}x), largest difference {diff:.1e}")  # fmt: skip


if __name__ == "__main__":
    main()
