"""Tests of :mod:`diffuse_fsi.sharp` (sub-cell accurate measures of {φ < 0}).

Set-ups (tanh profile φ = tanh((r − R)/(√2 ε)) interpolated into P2, P2 velocity,
both in mixed spaces laid out as in :class:`FSIProblem`, held by a minimal
stand-in, ``_Fields``):

* a disc R = 0.2 at (0.45, 0.55), ε = 0.02, on the unit square, 96×96
  right-diagonal triangles (h = 1/96; ε = 1.9 h);
* a ball R = 0.25 at the centre of the unit cube, ε = 0.04, 16³ cubes of 6
  tetrahedra (h = 1/16; ε = 0.64 h);
* two discs of radii 0.15 and 0.1, and the composition in :class:`Diagnostics`
  with a real :class:`FSIProblem` (16×16).

Every tolerance is a measured value times a safety factor; the measured value is
stated next to it (this machine, DOLFINx 0.11).

Why 96×96 and not 64×64 for the disc: on 64×64 (ε = 1.28 h) the P2 interpolant
of the tanh profile itself has a wavy zero contour; with s = 2 the errors are
area −5.4e−5, perimeter +3.0e−5, centroid 2.8e−6, but circularity −1.14e−4, and
s = 3 does not improve the circularity (−1.11e−4; the area goes to −1.9e−7), so the
limit is φ_h, not the sub-cell cut.
"""

from __future__ import annotations

from mpi4py import MPI  # must precede dolfinx

# isort: split
import math

import basix.ufl
import numpy as np
import pytest
from dolfinx import fem
from dolfinx import mesh as dmesh

from diffuse_fsi.sharp import SharpDiagnostics, cut_simplices, reference_lattice

EPS = 0.02
R = 0.2
CENTRE = (0.45, 0.55)
U = (0.3, -0.7)


class _Fields:
    """What :class:`SharpDiagnostics` reads of an FSIProblem: the mesh, the collapsed
    φ and v spaces with their maps into the mixed (φ, m) and (v, p) functions, and
    those functions at level "n"."""

    def __init__(self, mesh, phi, v, degree_phi: int = 2, degree_v: int = 2) -> None:
        self.mesh = mesh
        self.comm = mesh.comm
        self.dim = d = mesh.geometry.dim
        cell = mesh.basix_cell()
        e_phi = basix.ufl.element("Lagrange", cell, degree_phi)
        e_v = basix.ufl.element("Lagrange", cell, degree_v, shape=(d,))
        e_p = basix.ufl.element("Lagrange", cell, degree_v - 1)
        W_ch = fem.functionspace(mesh, basix.ufl.mixed_element([e_phi, e_phi]))
        W_ns = fem.functionspace(mesh, basix.ufl.mixed_element([e_v, e_p]))
        self.V_phi, map_phi = W_ch.sub(0).collapse()
        self.V_v, map_v = W_ns.sub(0).collapse()
        self.map_phi = np.asarray(map_phi).ravel()
        self.map_v = np.asarray(map_v).ravel()
        self.ch = {"n": fem.Function(W_ch)}
        self.ns = {"n": fem.Function(W_ns)}
        self.set(phi, v)

    def set(self, phi, v) -> None:
        f = fem.Function(self.V_phi)
        f.interpolate(phi)
        self.ch["n"].x.array[self.map_phi] = f.x.array
        g = fem.Function(self.V_v)
        g.interpolate(v)
        self.ns["n"].x.array[self.map_v] = g.x.array


def _tanh_disc(centre, radius, eps=EPS):
    def phi(x):
        r = np.sqrt(sum((x[i] - c) ** 2 for i, c in enumerate(centre)))
        return np.tanh((r - radius) / (math.sqrt(2.0) * eps))

    return phi


def _uniform(u):
    return lambda x: np.vstack([np.full(x.shape[1], ui) for ui in u])


def _rigid(u, omega, origin):
    """v = u + ω e_z × (x − origin) (2D)."""
    return lambda x: np.vstack([u[0] - omega * (x[1] - origin[1]), u[1] + omega * (x[0] - origin[0])])


def disc_fields(n: int = 96, comm=MPI.COMM_WORLD, v=None) -> _Fields:
    mesh = dmesh.create_unit_square(comm, n, n)
    return _Fields(mesh, _tanh_disc(CENTRE, R), v if v is not None else _uniform(U))


@pytest.fixture(scope="module")
def disc():
    fields = disc_fields()
    return fields, {s: SharpDiagnostics(fields, subdivisions=s)() for s in (0, 1, 2)}


# --- building blocks ---------------------------------------------------------------
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("n", [1, 2, 4])
def test_reference_lattice(dim, n):
    points, simplices = reference_lattice(dim, n)
    assert len(simplices) == n**dim
    assert len(points) == math.comb(n + dim, dim)
    assert points.min() >= 0.0 and points.sum(axis=1).max() <= 1.0 + 1e-15
    # equal volumes, summing to the reference simplex
    edges = points[simplices[:, 1:]] - points[simplices[:, :1]]
    vols = np.abs(np.linalg.det(edges)) / math.factorial(dim)
    assert np.allclose(vols, 1.0 / (math.factorial(dim) * n**dim), rtol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_cut_negative_plus_positive_is_whole(dim):
    """{f < 0} and {−f < 0} tile the simplex: fractions sum to 1 and ∫λ_k to
    1/(d+1) (measured ≤ 4.4e-16), for every sign pattern (corner, complement,
    wedge). Both signs are computed by the same code with other vertex roles."""
    rng = np.random.default_rng(7)
    f = rng.normal(size=(4000, dim + 1))
    nneg = (f < 0).sum(axis=1)
    f = f[(nneg > 0) & (nneg < dim + 1)]

    def neg_part(g):
        order = np.argsort(~(g < 0), axis=1, kind="stable")
        frac, mbar, pieces = cut_simplices(np.take_along_axis(g, order, axis=1))
        out = np.empty_like(mbar)
        np.put_along_axis(out, order, mbar, axis=1)
        return frac, out, pieces

    fa, ma, pieces = neg_part(f)
    fb, mb, _ = neg_part(-f)
    assert np.abs(fa + fb - 1.0).max() < 1e-14
    assert np.abs(ma + mb - 1.0 / (dim + 1)).max() < 1e-14
    assert fa.min() > 0.0 and fa.max() < 1.0
    # every row has one zero-set polygon, its corners on φ = 0 (measured 4e-16)
    assert sum(len(rows) for rows, _ in pieces) == len(f)
    for rows, bary in pieces:
        order = np.argsort(~(f[rows] < 0), axis=1, kind="stable")
        fs = np.take_along_axis(f[rows], order, axis=1)
        assert np.abs(np.einsum("kqv,kv->kq", bary, fs)).max() < 1e-14


@pytest.mark.parametrize("dim", [2, 3])
def test_cut_volume_closed_form(dim):
    """Volume fractions against the closed form: with λ uniform on the simplex,
    Σ λ_i f_i has the B-spline distribution of knots f_i, so
    |{f < 0}| / |S| = Σ_{f_i < 0} (−f_i)^d / Π_{j≠i} (f_j − f_i)
    (measured ≤ 1.0e-13 over ~1000 random simplices; it checks the wedge, whose
    complement test above is symmetric in the roles of the vertices)."""
    rng = np.random.default_rng(3)
    f = rng.uniform(-1.0, 1.0, size=(2000, dim + 1))
    nneg = (f < 0).sum(axis=1)
    f = np.sort(f[(nneg > 0) & (nneg < dim + 1)], axis=1)  # negative vertices first
    frac, _, _ = cut_simplices(f)
    exact = np.zeros(len(f))
    for i in range(dim + 1):
        den = np.prod([f[:, j] - f[:, i] for j in range(dim + 1) if j != i], axis=0)
        exact += np.where(f[:, i] < 0.0, (-f[:, i]) ** dim / den, 0.0)
    # knots closer than 1e-3 make the closed form ill-conditioned; they are rare
    gap = np.diff(f, axis=1).min(axis=1)
    good = gap > 1e-3
    assert good.sum() > 0.9 * len(f)
    assert np.abs(frac[good] - exact[good]).max() < 1e-11


# --- the disc ------------------------------------------------------------------------
def test_disc_area_perimeter_centroid(disc):
    """96×96, s = 2 (default). Measured: area −3.32e-5 (relative), perimeter
    +1.5e-7, centroid (−2.30e-6, +2.30e-6), circularity −3.35e-5."""
    _, res = disc
    out = res[2]
    assert out["sharp_area"] == pytest.approx(math.pi * R**2, rel=1e-4)
    assert out["sharp_perimeter"] == pytest.approx(2.0 * math.pi * R, rel=1e-4)
    assert abs(out["sharp_centroid_x"] - CENTRE[0]) < 1e-5
    assert abs(out["sharp_centroid_y"] - CENTRE[1]) < 1e-5
    assert out["sharp_circularity"] == pytest.approx(1.0, abs=1e-4)
    # the columns of one 2D body
    assert sorted(out) == sorted(
        ["sharp_area", "sharp_centroid_x", "sharp_centroid_y", "sharp_velocity_x",
         "sharp_velocity_y", "sharp_perimeter", "sharp_circularity"]
    )  # fmt: skip


def test_disc_uniform_velocity(disc):
    """∫_{φ<0} v / |{φ<0}| of a uniform v is v (measured 5e-15)."""
    _, res = disc
    for out in res.values():
        assert abs(out["sharp_velocity_x"] - U[0]) < 1e-10
        assert abs(out["sharp_velocity_y"] - U[1]) < 1e-10


def test_disc_rigid_velocity():
    """A rigid motion v = u + ω × (x − o) is linear, so exact in P2 and on the
    lattice: its mean over {φ < 0} is u + ω × (centroid − o), with the sharp
    centroid, to round-off (measured 4.6e-15). With o = 0 the two components differ,
    which checks the blocked dof layout of v."""
    u, omega = (0.3, -0.7), 2.5
    fields = disc_fields(48, v=_rigid(u, omega, (0.0, 0.0)))
    out = SharpDiagnostics(fields)()
    cx, cy = out["sharp_centroid_x"], out["sharp_centroid_y"]
    assert out["sharp_velocity_x"] == pytest.approx(u[0] - omega * cy, abs=1e-12)
    assert out["sharp_velocity_y"] == pytest.approx(u[1] + omega * cx, abs=1e-12)
    assert abs(out["sharp_velocity_x"] - out["sharp_velocity_y"]) > 1.0


def test_area_converges_with_subdivisions(disc):
    """Area error of s = 0, 1, 2 on 96×96: −4.45e-4, −1.19e-4, −3.32e-5 (second
    order in the lattice spacing: ratios 3.7, 3.6); perimeter −5.5e-5, −2.8e-5,
    +1.5e-7; circularity −3.4e-4, −6.2e-5, −3.4e-5."""
    _, res = disc
    area = math.pi * R**2
    err = [abs(res[s]["sharp_area"] / area - 1.0) for s in (0, 1, 2)]
    assert err[0] > 3.0 * err[1] > 9.0 * err[2]
    assert err[0] < 1e-3 and err[2] < 5e-5
    circ = [abs(res[s]["sharp_circularity"] - 1.0) for s in (0, 1, 2)]
    assert circ[0] > circ[1] > circ[2]


def test_empty_and_full():
    """No φ < 0: zero area and perimeter, nan centroid; φ < 0 everywhere: the
    whole square (to round-off), centroid (1/2, 1/2), no interface."""
    fields = disc_fields(8)
    fields.set(lambda x: np.ones(x.shape[1]), _uniform(U))
    out = SharpDiagnostics(fields)()
    assert out["sharp_area"] == 0.0 and out["sharp_perimeter"] == 0.0
    assert math.isnan(out["sharp_centroid_x"]) and math.isnan(out["sharp_circularity"])
    fields.set(lambda x: -np.ones(x.shape[1]), _uniform(U))
    out = SharpDiagnostics(fields)()
    assert out["sharp_area"] == pytest.approx(1.0, rel=1e-14)
    assert out["sharp_centroid_x"] == pytest.approx(0.5, abs=1e-14)
    assert out["sharp_centroid_y"] == pytest.approx(0.5, abs=1e-14)
    assert out["sharp_perimeter"] == 0.0


def test_sub_node_dip_is_seen():
    """A P2 field positive at every node and negative inside the cells:
    φ = (1 − x)(1 − 2x) + 1/20 on the 1×1 mesh (nodes x ∈ {0, ½, 1}: φ = 1.05,
    0.05, 0.05) is negative on (3 ∓ √0.6)/4, a strip of width 0.387. s = 0, 1
    evaluate φ at the nodes only and see nothing (area exactly 0); s = 2, 3 add
    x = ¾ (φ = −0.075) and x = ⅝, ⅞ (φ = −0.04375): φ depending on x alone, the
    piecewise-linear cut is the strip between the linear zeros, widths 3/10 and
    11/30 (measured errors ≤ 4.4e-16), centroid (¾, ½), two unit zero lines."""
    mesh = dmesh.create_unit_square(MPI.COMM_WORLD, 1, 1)
    fields = _Fields(mesh, lambda x: (1.0 - x[0]) * (1.0 - 2.0 * x[0]) + 0.05, _uniform(U))
    for s in (0, 1):
        assert SharpDiagnostics(fields, subdivisions=s)()["sharp_area"] == 0.0
    for s, width in ((2, 3.0 / 10.0), (3, 11.0 / 30.0)):
        out = SharpDiagnostics(fields, subdivisions=s)()
        assert out["sharp_area"] == pytest.approx(width, abs=1e-14)
        assert out["sharp_centroid_x"] == pytest.approx(0.75, abs=1e-14)
        assert out["sharp_centroid_y"] == pytest.approx(0.5, abs=1e-14)
        assert out["sharp_perimeter"] == pytest.approx(2.0, abs=1e-14)
    assert 11.0 / 30.0 < math.sqrt(0.6) / 2.0  # converging to the exact width from below


# --- a ball --------------------------------------------------------------------------
def test_ball_3d():
    """R = 0.25 at the centre of the unit cube, ε = 0.04, 16³ × 6 tetrahedra, P2.
    Measured, s = 2: volume −2.36e-3, surface +5.3e-4, centroid ≤ 2.7e-6,
    sphericity −2.1e-3; s = 3: volume −8.0e-4, surface +8.8e-4, centroid ≤ 8.4e-7,
    sphericity −1.4e-3. The s = 2 volume is just above 2e-3 (the inscribed
    polyhedron of lattice spacing h/4: ~(h/4)²/R² · 0.6), so s = 3 is tested."""
    c = (0.5, 0.5, 0.5)
    rad = 0.25
    u = (0.3, -0.7, 0.1)
    mesh = dmesh.create_unit_cube(MPI.COMM_WORLD, 16, 16, 16)
    fields = _Fields(mesh, _tanh_disc(c, rad, eps=0.04), _uniform(u))
    vol, surf = 4.0 / 3.0 * math.pi * rad**3, 4.0 * math.pi * rad**2
    res = {s: SharpDiagnostics(fields, subdivisions=s)() for s in (2, 3)}
    out = res[3]
    assert out["sharp_area"] == pytest.approx(vol, rel=2e-3)
    assert out["sharp_perimeter"] == pytest.approx(surf, rel=2e-3)
    for i, a in enumerate("xyz"):
        assert abs(out[f"sharp_centroid_{a}"] - c[i]) < 1e-5
        assert abs(out[f"sharp_velocity_{a}"] - u[i]) < 1e-10
    assert out["sharp_circularity"] == pytest.approx(1.0, abs=3e-3)
    assert abs(res[2]["sharp_area"] / vol - 1.0) < 3e-3
    assert abs(res[2]["sharp_area"] / vol - 1.0) > 2.0 * abs(out["sharp_area"] / vol - 1.0)
    assert "sharp_centroid_z" in out and "sharp_velocity_z" in out


# --- two bodies ----------------------------------------------------------------------
TWO = (((0.3, 0.3), 0.15), ((0.72, 0.68), 0.1))


def _two_discs(x):
    d = [np.hypot(x[0] - c[0], x[1] - c[1]) - r for c, r in TWO]
    return np.tanh(np.minimum(*d) / (math.sqrt(2.0) * EPS))


def test_two_bodies():
    """Two discs (R = 0.15 at (0.3, 0.3), R = 0.1 at (0.72, 0.68)), 96×96, seeds
    near but not at the centres. Measured: areas −7.5e-5, −1.30e-4 (relative; the
    smaller disc has R = 5 ε), perimeters −1.3e-5, −3.1e-5, centroids ≤ 3.8e-6,
    circularities −5.0e-5, −6.8e-5; the two areas add up to the one-body area to
    round-off (6e-15, the summation order)."""
    mesh = dmesh.create_unit_square(MPI.COMM_WORLD, 96, 96)
    fields = _Fields(mesh, _two_discs, _uniform(U))
    sharp = SharpDiagnostics(fields, centers=[(0.25, 0.35), (0.8, 0.6)])
    first = sharp()
    second = sharp()  # the centres are now the centroids of the first call
    one = SharpDiagnostics(fields)()
    for out in (first, second):
        for k, ((cx, cy), r) in enumerate(TWO):
            sfx = "" if k == 0 else f"_{k}"
            assert out[f"sharp_area{sfx}"] == pytest.approx(math.pi * r**2, rel=2e-4)
            assert out[f"sharp_perimeter{sfx}"] == pytest.approx(2.0 * math.pi * r, rel=1e-4)
            assert abs(out[f"sharp_centroid_x{sfx}"] - cx) < 5e-5
            assert abs(out[f"sharp_centroid_y{sfx}"] - cy) < 5e-5
            assert abs(out[f"sharp_velocity_x{sfx}"] - U[0]) < 1e-10
            assert out[f"sharp_circularity{sfx}"] == pytest.approx(1.0, abs=3e-4)
        assert out["sharp_area"] + out["sharp_area_1"] == pytest.approx(one["sharp_area"], rel=1e-13)
        assert "sharp_area_2" not in out
    assert second == first
    assert np.allclose(sharp.centers, [c for c, _ in TWO], atol=5e-5)
    # seeds in the other order: the bodies swap names
    swapped = SharpDiagnostics(fields, centers=[(0.8, 0.6), (0.25, 0.35)])()
    assert swapped["sharp_area"] == first["sharp_area_1"]
    assert swapped["sharp_area_1"] == first["sharp_area"]


# --- composition in Diagnostics -------------------------------------------------------
def test_columns_in_diagnostics():
    """A real FSIProblem (16×16, tanh disc ε = 0.04): Diagnostics carries the sharp
    columns, equal to a SharpDiagnostics of the same problem, beside the diffuse ones;
    the sharp area is below the diffuse structure volume (the tanh tail adds
    π³ε²/6 there) and close to πR² (measured: area −1.3e-3, perimeter −1.1e-4,
    centroid (4.5e-5, 1.5e-4) at h = 1/16, ε = 0.64 h)."""
    import ufl

    from diffuse_fsi.diagnostics import Diagnostics
    from diffuse_fsi.parameters import Physics
    from diffuse_fsi.problem import FSIProblem, InitialData, VelocityDirichlet

    eps, rad, c = 0.04, 0.2, (0.5, 0.6)

    def phi0(x):
        return ufl.tanh((ufl.sqrt((x[0] - c[0]) ** 2 + (x[1] - c[1]) ** 2) - rad) / (math.sqrt(2.0) * eps))

    mesh = dmesh.create_unit_square(MPI.COMM_WORLD, 16, 16)
    mesh.topology.create_entities(1)
    mesh.topology.create_connectivity(1, 2)
    walls = dmesh.exterior_facet_indices(mesh.topology)
    physics = Physics(
        rho_F=1.0, rho_S=10.0, mu_F=0.1, mu_S=1.0, G_F=0.0, G_S=1e3, alpha_F=1e2,
        gamma=1e-3, eps=eps, mobility=1e-3, delta_stab=1e-3, body_force=(0.0, -1000.0),
    )  # fmt: skip
    problem = FSIProblem(
        mesh, physics, initial=InitialData(phi=phi0), velocity_bcs=[VelocityDirichlet(walls)]
    )
    diag = Diagnostics(problem)
    out = diag(1e-3)
    alone = SharpDiagnostics(problem)()
    for key, value in alone.items():
        assert out[key] == value
    assert out["sharp_velocity_x"] == 0.0 and out["sharp_velocity_y"] == 0.0
    assert out["sharp_area"] < out["structure_volume"]
    assert out["sharp_area"] == pytest.approx(math.pi * rad**2, rel=5e-3)
    assert abs(out["sharp_centroid_y"] - c[1]) < 1e-3
    assert "structure_volume" in out and "energy_balance_residual_discrete" in out
    assert "sharp_area" not in Diagnostics(problem, sharp_subdivisions=None)(1e-3)


# --- parallel -------------------------------------------------------------------------
def _sharp_on_ranks() -> dict:
    """The disc (s = 0 and 2) and the two bodies (two calls), run under ``mpiexec`` by
    the test below: the outputs and whether every rank has the same."""
    fields = disc_fields(96)
    outs = [SharpDiagnostics(fields, subdivisions=s)() for s in (0, 2)]
    fields = _Fields(dmesh.create_unit_square(MPI.COMM_WORLD, 96, 96), _two_discs, _uniform(U))
    sharp = SharpDiagnostics(fields, centers=[(0.25, 0.35), (0.8, 0.6)])
    outs += [sharp(), sharp()]
    per_rank = MPI.COMM_WORLD.allgather(outs)
    return {"same_on_ranks": all(r == per_rank[0] for r in per_rank), "outs": outs}


@pytest.mark.mpi
def test_mpi_matches_serial(mpi_runner, disc):
    """2 ranks against serial, the disc (s = 0 and 2) and the two bodies (two calls):
    every column to 1e-12 (measured: ≤ 2.6e-14 relative, 1.4e-14 absolute, the
    summation order; the largest in the velocities), identical on both ranks."""
    result = mpi_runner(_sharp_on_ranks)
    assert result["same_on_ranks"]
    fields, res = disc
    mesh = dmesh.create_unit_square(MPI.COMM_WORLD, 96, 96)
    two = SharpDiagnostics(_Fields(mesh, _two_discs, _uniform(U)), centers=[(0.25, 0.35), (0.8, 0.6)])
    serial = [res[0], res[2], two(), two()]
    for par, ser in zip(result["outs"], serial, strict=True):
        assert par.keys() == ser.keys()
        for key in ser:
            assert par[key] == pytest.approx(ser[key], rel=1e-12, abs=1e-15)
