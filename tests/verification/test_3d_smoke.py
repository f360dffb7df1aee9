"""3D smoke run: a coarse cube, a heavy elastic sphere under gravity, a few steps of
all three sub-problems from the same dimension-independent forms.

Checks: every step converges; the discrete (m3) balance
∫φ^{n+1} − ∫φ^n = −Δt ∫ v_κ·∇φ^{n+1/2} holds to round-off (the only non-conserved
part of ∫φ is the ∫φ ∇·v term of the weakly divergence-free Taylor–Hood
velocity), the drift itself is small, the sphere starts to fall, B stays symmetric.
"""

from __future__ import annotations

import math

import dolfinx.fem as fem
import numpy as np
import pytest
import ufl
from conftest import run_case_rows
from dolfinx import mesh as dmesh
from mpi4py import MPI

from diffuse_fsi.parameters import Physics
from diffuse_fsi.problem import FSIProblem, InitialData, PhaseDirichlet, VelocityDirichlet
from diffuse_fsi.scheme import time_steps


def test_falling_sphere_3d():
    comm = MPI.COMM_WORLD
    n = 6
    mesh = dmesh.create_unit_cube(comm, n, n, n)
    mesh.topology.create_entities(2)
    mesh.topology.create_connectivity(2, 3)
    walls = dmesh.exterior_facet_indices(mesh.topology)
    eps = 1.0 / n
    physics = Physics(rho_F=1, rho_S=5, mu_F=0.05, mu_S=1.0, G_F=0.0, G_S=10.0, alpha_F=10.0,
                      gamma=1e-3, eps=eps, mobility=1e-3, delta_stab=1e-3, body_force=(0.0, 0.0, -10.0))  # fmt: skip

    def phi0(x):
        r = ufl.sqrt((x[0] - 0.5) ** 2 + (x[1] - 0.5) ** 2 + (x[2] - 0.55) ** 2)
        return ufl.tanh((r - 0.25) / (math.sqrt(2) * eps))

    problem = FSIProblem(
        mesh, physics,
        initial=InitialData(phi=phi0),
        velocity_bcs=[VelocityDirichlet(walls)],
        phase_bcs=[PhaseDirichlet(walls, 1.0)],
    )  # fmt: skip
    assert problem.dim == 3 and problem.B_solver is not None
    phi_half = ufl.split(problem.ch["new"])[0]
    v_used = ufl.split(problem.ns["prev"])[0]  # v_κ of the last CH solve
    conv = fem.form(ufl.dot(v_used, ufl.grad(phi_half)) * ufl.dx)
    vz = fem.form(ufl.split(problem.ns["n"])[0][2] * (1 - ufl.split(problem.ch["n"])[0]) * ufl.dx)

    mass0 = problem.mass()
    dt = 2e-3
    mass = mass0
    for info in time_steps(problem, dt=dt, t_end=4 * dt):
        assert info.status == "converged", info
        # after the loop ch["new"] is φ^{n+1/2} and ns["prev"] the v_κ of the last CH solve
        flux = comm.allreduce(fem.assemble_scalar(conv), op=MPI.SUM)
        new_mass = problem.mass()
        assert new_mass - mass == pytest.approx(-dt * flux, abs=1e-13 + 1e-10 * abs(dt * flux))
        mass = new_mass
    drift = abs(mass - mass0) / abs(mass0)
    assert drift < 1e-3, drift
    # the sphere accelerates downwards
    assert comm.allreduce(fem.assemble_scalar(vz), op=MPI.SUM) < 0.0
    assert np.all(np.isfinite(problem.B["n"].x.array))
    # B^n = I + O(dt): the structure has barely deformed after 4 steps
    Bn = problem.B["n"]
    dev = comm.allreduce(fem.assemble_scalar(fem.form(ufl.inner(Bn - ufl.Identity(3), Bn - ufl.Identity(3)) * ufl.dx)), op=MPI.SUM)
    assert math.sqrt(dev) < 1e-2, math.sqrt(dev)


@pytest.mark.parametrize("velocity_pc", ["bjacobi", "gamg"])
def test_iterative_solver_path_matches_direct_on_the_3d_sphere(tmp_path, velocity_pc):
    """The shipped 3D case (tiny preset): Navier–Stokes by FGMRES + fieldsplit/Schur
    (block-Jacobi ILU as shipped, or GAMG, on the velocity; Jacobi on selfp), B by
    GMRES + block-Jacobi ILU and Cahn–Hilliard by FGMRES on the row-swapped system +
    fieldsplit/Schur give the direct (MUMPS) time series to 1e-8 (measured 8e-11 in
    the velocity with GAMG)."""
    import csv
    import tomllib

    from diffuse_fsi.cases import builtin_case_files
    from diffuse_fsi.config import load_case
    from diffuse_fsi.drivers.run import run

    path = builtin_case_files()["falling-sphere-3d"]
    data = tomllib.loads(path.read_text())
    ns = data["solvers"]["navier_stokes"]
    if velocity_pc != ns["fieldsplit_u_pc_type"]:
        ns["fieldsplit_u_pc_type"] = velocity_pc
        ns.pop("fieldsplit_u_sub_pc_type")  # (an option GAMG would leave unused)
    iterative = load_case(data, ["output.figures=false"], preset="tiny")
    assert iterative.solvers.navier_stokes["pc_type"] == "fieldsplit"
    assert iterative.solvers.navier_stokes["fieldsplit_u_pc_type"] == velocity_pc
    assert iterative.solvers.cahn_hilliard["swap_rows"] is True
    lu = '{pc_type="lu", ksp_type="preonly"}'
    direct = load_case(path, ["output.figures=false"] + [f"solvers.{s}={lu}" for s in ("navier_stokes", "elastic_tensor", "cahn_hilliard")],
                       preset="tiny")  # fmt: skip
    rows = {}
    for label, case in (("iterative", iterative), ("direct", direct)):
        run(case, tmp_path / label, quiet=True)
        with open(tmp_path / label / "timeseries.csv", newline="") as fh:
            rows[label] = list(csv.DictReader(fh))
    assert len(rows["direct"]) == len(rows["iterative"]) == 3
    for ri, rd in zip(rows["iterative"], rows["direct"]):
        assert ri["status"] == "converged"
        for key in ("velocity_z", "kinetic_energy", "centroid_z", "mass"):
            assert float(ri[key]) == pytest.approx(float(rd[key]), rel=1e-8, abs=1e-14), key
    assert float(rows["iterative"][-1]["velocity_z"]) < 0.0


@pytest.mark.mpi
def test_iterative_3d_sphere_on_two_ranks_matches_serial_direct(tmp_path, mpi_runner):
    """The fully iterative 3D case on 2 ranks (its block-Jacobi ILU blocks now split
    across ranks) gives the serial MUMPS time series to 1e-8."""
    lu = '{pc_type="lu", ksp_type="preonly"}'
    direct = ["output.figures=false"] + [f"solvers.{s}={lu}" for s in ("navier_stokes", "elastic_tensor", "cahn_hilliard")]
    serial = run_case_rows("falling-sphere-3d", direct, tmp_path / "direct", preset="tiny")
    parallel = mpi_runner(run_case_rows, name="falling-sphere-3d", sets=["output.figures=false"],
                          out=str(tmp_path / "mpi"), preset="tiny")  # fmt: skip
    assert len(parallel) == len(serial) == 3
    for rp, rs in zip(parallel, serial):
        assert rp["status"] == "converged"
        for key in ("velocity_z", "kinetic_energy", "centroid_z", "mass"):
            assert float(rp[key]) == pytest.approx(float(rs[key]), rel=1e-8, abs=1e-14), key
