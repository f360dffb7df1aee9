"""Sharp-interface diagnostics: the region {φ < 0} (the structure) measured with
sub-cell accuracy from the finite-element φ, beside the diffuse-weighted
quantities of :mod:`diffuse_fsi.diagnostics`.

Method (exact for a piecewise-linear φ on the sub-triangulation):

1. every owned cell is split into a uniform lattice of n^d sub-simplices,
   n = 2^s (s = ``subdivisions``: 4^s triangles in 2D, 8^s tetrahedra in 3D; the
   Freudenthal–Kuhn subdivision, i.e. s times the red refinement — Bey's in 3D);
2. φ (and v) are evaluated *exactly* at the lattice points from the cell's
   coefficients, with the basis functions tabulated once at the reference
   lattice (a dense product ``coefficients @ tabulation``; P1 geometry, so the
   cell map is affine);
3. on each sub-simplex φ is replaced by its linear interpolant; the part with
   φ < 0 is a simplex corner (1 vertex negative, or d negative by complement),
   or in 3D a wedge (2 negative, split into 3 tetrahedra); its volume, its first
   moments and ∫ v (v linear between the lattice values, so exact for the
   interpolant) follow in closed form, and the zero level set inside the
   sub-simplex is a segment (2D), a triangle or a planar quadrilateral (3D);
4. everything is a sum over owned cells, ``allreduce``-d over ``problem.comm``.

Error: {φ_h < 0} is replaced by {I φ_h < 0}, I the piecewise-linear interpolant
on the lattice, which is second order in the lattice spacing ℓ = h/n (a polygon
inscribed in a contour of curvature κ misses ~ℓ²κ/12 of area per unit length);
φ_h itself differs from the exact profile by its interpolation error, which
limits the perimeter and circularity on coarse meshes. Measured
(tests/unit/test_sharp.py): a tanh disc R = 0.2, ε = 0.02, 96×96 mesh, s = 2:
area −3.3e−5, perimeter +1.5e−7 (relative), centroid 2.3e−6; a ball R = 0.25,
ε = 0.04, 16³×6 tetrahedra: volume −2.4e−3 (s = 2), −8.0e−4 (s = 3).

Cost: all cells at once in numpy (no per-cell Python loop). A bound of the
lattice values by the cell's coefficients skips the cells surely φ > 0 and counts
the cells surely φ < 0 whole, so only cells near the interface are evaluated on
the lattice and only the sub-simplices there are cut (measured: 20–40 ms per
call on 60k triangles, s = 2).

Several bodies: the φ < 0 pieces are grouped by the cell's nearest body centre
(Voronoi cells of the centroids of the previous call; the first call uses the
seeds ``centers``). Body 0 gives the unsuffixed columns, body k ≥ 1 the columns
with suffix ``_k``. This is meant for bodies separated by more than the distance
they move per call; touching or very unequal bodies can be mis-assigned near the
Voronoi boundary.

Columns (per body; ``nan`` for a body with no φ < 0):

======================================  ============================================
``sharp_area``                          |{φ < 0}|: area (2D) / volume (3D)
``sharp_centroid_x|y|z``                ∫_{φ<0} x / sharp_area
``sharp_velocity_x|y|z``                ∫_{φ<0} v / sharp_area
``sharp_perimeter``                     length (2D) / area (3D) of {φ = 0}
``sharp_circularity``                   2D 4π A/P², 3D sphericity π^{1/3}(6V)^{2/3}/S
======================================  ============================================

Needs a simplex mesh with affine (degree-1) geometry and Lagrange φ, v spaces
whose cell dofs are in the reference order (DOLFINx Lagrange: always, the
dofmap is permuted at build time); :meth:`SharpDiagnostics.supported` checks it.

(~480 lines: the reference sub-simplices, the exact linear cuts in 2D and 3D and
their vectorised sums belong together.)
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from mpi4py import MPI

_AXES = ("x", "y", "z")
_SIMPLEX = {"triangle": 2, "tetrahedron": 3}


# --------------------------------------------------------------------------
# reference lattice
# --------------------------------------------------------------------------
def reference_lattice(dim: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Points and simplices of the uniform subdivision of the reference simplex
    into n^dim sub-simplices.

    The reference simplex {ξ ≥ 0, Σξ ≤ 1} is the affine image of the Kuhn
    simplex {1 ≥ u₁ ≥ u₂ ≥ … ≥ u_d ≥ 0} (ξ_i = u_i − u_{i+1}, ξ_d = u_d);
    the Freudenthal triangulation of the n^d lattice cubes (d! simplices each)
    restricted to it is the uniform subdivision.

    Returns:
        points: (npts, dim) reference coordinates of the lattice points;
        simplices: (n^dim, dim + 1) indices into ``points``.
    """
    lattice = [u for u in itertools.product(range(n + 1), repeat=dim)
               if all(u[i] >= u[i + 1] for i in range(dim - 1)) and u[-1] >= 0]  # fmt: skip
    index = {u: k for k, u in enumerate(lattice)}
    simplices = []
    for base in itertools.product(range(n), repeat=dim):
        for perm in itertools.permutations(range(dim)):
            u = list(base)
            verts = [tuple(u)]
            for axis in perm:
                u[axis] += 1
                verts.append(tuple(u))
            if all(v in index for v in verts):
                simplices.append([index[v] for v in verts])
    U = np.array(lattice, dtype=np.float64)
    points = np.empty_like(U)
    points[:, :-1] = U[:, :-1] - U[:, 1:]
    points[:, -1] = U[:, -1]
    points /= n
    simplices = np.array(simplices, dtype=np.int64)
    if len(simplices) != n**dim:  # pragma: no cover - construction invariant
        raise AssertionError(f"lattice has {len(simplices)} simplices, expected {n**dim}")
    return points, simplices


# --------------------------------------------------------------------------
# linear cuts of a simplex, in barycentric coordinates
# --------------------------------------------------------------------------
def _corner(f: np.ndarray, a: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The corner of the simplices at vertex ``a`` cut off by the zero of the
    linear interpolant of the vertex values ``f`` (K, d+1), where f[:, a] has the
    sign opposite to all the others.

    Returns (frac, mbar, cut): frac (K,) = |corner| / |S|; mbar (K, d+1) =
    ∫_corner λ_k / |S|; cut (K, d, d+1): barycentric coordinates of the d points
    where the edges from ``a`` cross zero (the zero level set in S is their hull).
    """
    K, m = f.shape
    others = [k for k in range(m) if k != a]
    fa = f[:, a]
    t = fa[:, None] / (fa[:, None] - f[:, others])  # (K, d) in (0, 1]
    frac = np.prod(t, axis=1)
    lam = np.empty((K, m))
    lam[:, a] = (1.0 + (1.0 - t).sum(axis=1)) / m
    lam[:, others] = t / m
    cut = np.zeros((K, m - 1, m))
    cut[:, :, a] = 1.0 - t
    for j, k in enumerate(others):
        cut[:, j, k] = t[:, j]
    return frac, frac[:, None] * lam, cut


def _wedge(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tetrahedra with f[:, 0], f[:, 1] < 0 ≤ f[:, 2], f[:, 3]: the negative part is
    the wedge (a, p_ac, p_ad | b, p_bc, p_bd), split into 3 tetrahedra.

    Returns (frac, mbar, quad): as :func:`_corner`; quad (K, 4, 4) the cut points
    in cyclic order p_ac, p_ad, p_bd, p_bc.
    """
    K = f.shape[0]
    eye = np.eye(4)

    def crossing(i: int, j: int) -> np.ndarray:
        t = f[:, i] / (f[:, i] - f[:, j])
        return (1.0 - t)[:, None] * eye[i] + t[:, None] * eye[j]

    a = np.broadcast_to(eye[0], (K, 4))
    b = np.broadcast_to(eye[1], (K, 4))
    p_ac, p_ad, p_bc, p_bd = crossing(0, 2), crossing(0, 3), crossing(1, 2), crossing(1, 3)
    prism = np.stack([a, p_ac, p_ad, b, p_bc, p_bd], axis=1)  # 0↔3, 1↔4, 2↔5
    frac = np.zeros(K)
    mbar = np.zeros((K, 4))
    for tet in ((0, 1, 2, 5), (0, 1, 5, 4), (0, 4, 5, 3)):
        P = prism[:, tet, :]  # (K, 4 points, 4 barycentric)
        # |det P| (rows sum to 1): the determinant of three edge vectors in 3 of the coordinates
        E = P[:, 1:, :3] - P[:, :1, :3]
        vol = np.abs((E[:, 0] * np.cross(E[:, 1], E[:, 2])).sum(axis=1))
        frac += vol
        mbar += vol[:, None] * P.mean(axis=1)
    quad = np.stack([p_ac, p_ad, p_bd, p_bc], axis=1)
    return frac, mbar, quad


def cut_simplices(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """The negative part of simplices with linear φ given by vertex values.

    Args:
        f: (K, d+1) vertex values, each row with both signs (some < 0, some ≥ 0),
            the negative vertices first.

    Returns:
        frac (K,): |{φ < 0} ∩ S| / |S|;
        mbar (K, d+1): ∫_{φ<0 ∩ S} λ_k / |S| (λ_k the barycentric coordinates);
        pieces: list of (rows, points) with points (len(rows), np, d+1) the
        barycentric coordinates of the zero level set polygon of those rows
        (np = 2: segment; 3: triangle; 4: planar quadrilateral, cyclic order).
    """
    K, m = f.shape
    d = m - 1
    nneg = (f < 0.0).sum(axis=1)
    frac = np.empty(K)
    mbar = np.empty((K, m))
    pieces: list[tuple[np.ndarray, np.ndarray]] = []
    # one negative vertex (vertex 0): its corner
    rows = np.nonzero(nneg == 1)[0]
    if rows.size:
        fr, mb, cut = _corner(f[rows], 0)
        frac[rows], mbar[rows] = fr, mb
        pieces.append((rows, cut))
    # d negative vertices: the whole minus the corner of the positive vertex d
    rows = np.nonzero(nneg == d)[0] if d > 1 else np.zeros(0, dtype=np.int64)
    if rows.size:
        fr, mb, cut = _corner(f[rows], d)
        frac[rows], mbar[rows] = 1.0 - fr, 1.0 / m - mb
        pieces.append((rows, cut))
    # tetrahedra with two negative vertices: a wedge
    if d == 3:
        rows = np.nonzero(nneg == 2)[0]
        if rows.size:
            fr, mb, quad = _wedge(f[rows])
            frac[rows], mbar[rows] = fr, mb
            pieces.append((rows, quad))
    return frac, mbar, pieces


def _polygon_measure(P: np.ndarray) -> np.ndarray:
    """Length (2 points, any dim), or area (3 or 4 coplanar points in cyclic order,
    3D) of each polygon P (K, np, dim)."""
    npts = P.shape[1]
    if npts == 2:
        return np.linalg.norm(P[:, 1] - P[:, 0], axis=1)
    if npts == 3:
        return 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    if npts == 4:  # planar quadrilateral: half the cross product of the diagonals
        return 0.5 * np.linalg.norm(np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 1]), axis=1)
    raise ValueError(npts)


# --------------------------------------------------------------------------
class SharpDiagnostics:
    """Sub-cell accurate measures of {φ < 0} (see the module docstring).

    Args:
        problem: an :class:`~diffuse_fsi.problem.FSIProblem`, or any object with
            ``mesh``, ``comm``, ``dim``, ``V_phi``, ``map_phi``, ``ch`` (a dict of
            Functions of the mixed (φ, m) space), ``V_v``, ``map_v``, ``ns`` (the
            mixed (v, p) space); ``V_v``/``map_v``/``ns`` may be absent (no
            velocity columns then).
        subdivisions: s; each cell is split into 2^{s d} sub-simplices.
        centers: seeds of the body centres for the first call (one per body);
            ``None``: one body, no grouping.
        level: the time level read (``problem.ch[level]``, ``problem.ns[level]``).
    """

    def __init__(
        self,
        problem: Any,
        *,
        subdivisions: int = 2,
        centers: Sequence[Sequence[float]] | None = None,
        level: str = "n",
    ) -> None:
        if subdivisions < 0:
            raise ValueError(f"subdivisions must be >= 0, got {subdivisions}")
        reason = self.unsupported_reason(problem)
        if reason:
            raise NotImplementedError(f"SharpDiagnostics: {reason}")
        self.problem = problem
        self.comm = problem.comm
        self.dim = int(problem.dim)
        self.subdivisions = int(subdivisions)
        self.level = level
        if centers is None:
            self.centers: np.ndarray | None = None
        else:
            c = np.asarray(centers, dtype=np.float64).reshape(len(centers), -1)
            if c.shape[1] != self.dim:
                raise ValueError(f"centers must have {self.dim} coordinates each, got {c.shape[1]}")
            self.centers = c
        self.num_bodies = 1 if self.centers is None else len(self.centers)
        self.has_velocity = all(hasattr(problem, a) for a in ("V_v", "map_v", "ns"))
        self._cache_key: tuple[int, ...] | None = None
        self._setup()

    # ------------------------------------------------------------------
    @staticmethod
    def unsupported_reason(problem: Any) -> str:
        """Why the method does not apply to ``problem`` ('' if it does)."""
        mesh = problem.mesh
        name = mesh.topology.cell_name()
        if name not in _SIMPLEX:
            return f"needs a triangle or tetrahedron mesh, got {name}"
        if _SIMPLEX[name] != problem.dim or mesh.geometry.dim < problem.dim:
            return "needs a mesh of full dimension (no manifolds)"
        if mesh.geometry.cmaps[0].degree != 1:
            return f"needs affine (degree-1) geometry, got degree {mesh.geometry.cmaps[0].degree}"
        spaces = [problem.V_phi] + ([problem.V_v] if hasattr(problem, "V_v") else [])
        for V in spaces:
            if V.element.needs_dof_transformations:
                return "needs an element without dof transformations (Lagrange)"
        return ""

    @classmethod
    def supported(cls, problem: Any) -> bool:
        return not cls.unsupported_reason(problem)

    def _key(self) -> tuple[int, ...]:
        p = self.problem
        key = (id(p.mesh), id(p.V_phi))
        return key + ((id(p.V_v),) if self.has_velocity else ())

    def _setup(self) -> None:
        """Tabulations, dof indices and cell geometry of the owned cells (cached;
        rebuilt if the problem's mesh or spaces are replaced)."""
        p = self.problem
        d = self.dim
        mesh = p.mesh
        tdim = mesh.topology.dim
        nown = mesh.topology.index_map(tdim).size_local
        n = 2**self.subdivisions
        self.points, self.simplices = reference_lattice(d, n)
        npts, nsub = len(self.points), len(self.simplices)
        self.sub_volume = 1.0 / (math.factorial(d) * n**d)  # reference volume of a sub-simplex
        # incidence: sub-simplex → lattice point (for the uncut negative ones)
        inc = np.zeros((nsub, npts))
        np.put_along_axis(inc, self.simplices, 1.0, axis=1)
        self._incidence = inc * (self.sub_volume / (d + 1))

        # φ: cell dofs as indices into the mixed function's array
        map_phi = np.asarray(p.map_phi).reshape(-1)
        be = p.V_phi.element.basix_element
        self._tab_phi = be.tabulate(0, self.points)[0, :, :, 0].T.copy()  # (ndofs, npts)
        self._idx_phi = map_phi[p.V_phi.dofmap.list[:nown]]

        if self.has_velocity:
            V = p.V_v
            bs = V.dofmap.bs
            map_v = np.asarray(p.map_v).reshape(-1)
            be_v = V.element.basix_element  # the scalar element of the blocked space
            self._tab_v = be_v.tabulate(0, self.points)[0, :, :, 0].T.copy()  # (ndofs_v, npts)
            blocks = V.dofmap.list[:nown]
            self._idx_v = map_v[blocks[:, :, None] * bs + np.arange(d)[None, None, :]]

        # affine geometry x = x0 + J ξ
        gdofs = mesh.geometry.dofmaps[0][:nown]
        X = mesh.geometry.x[:, :d][gdofs]  # (nown, d+1, d)
        self._x0 = X[:, 0, :].copy()
        self._J = np.transpose(X[:, 1:, :] - X[:, :1, :], (0, 2, 1)).copy()  # J[c, i, j] = ∂x_i/∂ξ_j
        self._detJ = np.abs(np.linalg.det(self._J)) if nown else np.zeros(0)
        self._mid = self._x0 + np.einsum("cij,j->ci", self._J, np.full(d, 1.0 / (d + 1)))
        self._nown = nown
        # lattice weights of a cell entirely in φ < 0, and the bound of the lattice
        # values by the coefficients (local_sums)
        self._w_cell = np.ones(nsub) @ self._incidence  # (npts,)
        lebesgue = float(np.abs(self._tab_phi).sum(axis=0).max())
        self._kappa = 0.5 * max(lebesgue - 1.0, 0.0) + 1e-12
        self._chunk = 2_000_000  # sub-simplices per vectorised chunk
        self._cache_key = self._key()

    # ------------------------------------------------------------------
    def _labels(self, cells: np.ndarray) -> np.ndarray:
        """The body of each cell: the nearest centre to its midpoint."""
        if self.centers is None or self.num_bodies == 1:
            return np.zeros(cells.size, dtype=np.int64)
        dist = ((self._mid[cells, None, :] - self.centers[None, :, :]) ** 2).sum(axis=2)
        return np.argmin(dist, axis=1)

    def _mixed_cells(self, Phi: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weights and interface measure of cells whose lattice values have both
        signs: W (nc, npts) with W[c, p] = ∫_{φ<0 in c} (hat of lattice point p)
        in the reference measure; surf (nc,) the physical measure of {φ = 0}."""
        d = self.dim
        nc, npts = Phi.shape
        F = Phi[:, self.simplices]  # (nc, nsub, d+1)
        neg = F < 0.0
        nneg = neg[..., 0].astype(np.int8)
        for k in range(1, d + 1):
            nneg += neg[..., k]
        full = nneg == d + 1
        W = full.astype(np.float64) @ self._incidence  # the uncut negative sub-simplices
        surf = np.zeros(nc)
        cc, ss = np.nonzero((nneg > 0) & ~full)
        if cc.size == 0:
            return W, surf
        order = np.argsort(~neg[cc, ss], axis=1, kind="stable")  # negative vertices first
        f = np.take_along_axis(F[cc, ss], order, axis=1)  # (K, d+1)
        verts = np.take_along_axis(self.simplices[ss], order, axis=1)  # lattice indices
        _, mbar, pieces = cut_simplices(f)
        flat = (cc[:, None] * npts + verts).ravel()
        W += np.bincount(flat, weights=(mbar * self.sub_volume).ravel(), minlength=nc * npts).reshape(
            nc, npts
        )
        # the zero level set: barycentric → physical (x0 cancels in the measure)
        ref = self.points[verts]  # (K, d+1, d) reference coordinates of the vertices
        Jt = self._J[cells[cc]]  # (K, d, d)
        X = ref @ Jt.transpose(0, 2, 1)  # (K, d+1, d): J ξ of the vertices
        for rows, bary in pieces:
            x = bary @ X[rows]  # (k, np, d): the polygon's corners
            surf += np.bincount(cc[rows], weights=_polygon_measure(x), minlength=nc)
        return W, surf

    def local_sums(self) -> np.ndarray:
        """This rank's sums over its owned cells, per body: (num_bodies, 2 + 2d)
        rows [volume, ∫x (d), ∫v (d), interface measure].

        Cells are sorted cheaply first: with c the cell's φ coefficients and Λ the
        largest Σ_j |N_j| over the lattice points (N_j the basis), every lattice
        value lies in [min c − κ r, max c + κ r], r = max c − min c, κ = (Λ − 1)/2;
        cells surely ≥ 0 are skipped, cells surely < 0 count whole, and only the
        rest are evaluated at the lattice (the sub-simplex cuts only in the band
        whose lattice values have both signs).
        """
        if self._cache_key != self._key():
            self._setup()
        p = self.problem
        d = self.dim
        nb = self.num_bodies
        out = np.zeros((nb, 2 + 2 * d))
        if self._nown == 0:
            return out
        C = p.ch[self.level].x.array[self._idx_phi]  # (nown, ndofs) φ coefficients
        lo, hi = C.min(axis=1), C.max(axis=1)
        pad = self._kappa * (hi - lo)
        sure_neg = hi + pad < 0.0
        maybe = np.nonzero((lo - pad < 0.0) & ~sure_neg)[0]
        Phi = C[maybe] @ self._tab_phi  # (nmaybe, npts): φ at the lattice points
        pmin, pmax = Phi.min(axis=1), Phi.max(axis=1)
        whole = np.concatenate([np.nonzero(sure_neg)[0], maybe[pmax < 0.0]])
        mixed_rows = np.nonzero((pmin < 0.0) & (pmax >= 0.0))[0]
        mixed = maybe[mixed_rows]
        cells = np.concatenate([whole, mixed])
        if cells.size == 0:
            return out
        nw = whole.size
        npts = len(self.points)
        W = np.empty((cells.size, npts))
        surf = np.zeros(cells.size)
        W[:nw] = self._w_cell
        step = max(1, self._chunk // len(self.simplices))
        for i in range(0, mixed.size, step):  # chunks bound the memory, not a per-cell loop
            rows, chunk = mixed_rows[i : i + step], mixed[i : i + step]
            dest = slice(nw + i, nw + i + chunk.size)
            W[dest], surf[dest] = self._mixed_cells(Phi[rows], chunk)
        detJ = self._detJ[cells]
        J = self._J[cells]
        vol_ref = W.sum(axis=1)
        mom_ref = W @ self.points  # (nc, d)
        vol = detJ * vol_ref
        mom = detJ[:, None] * (vol_ref[:, None] * self._x0[cells] + (J @ mom_ref[:, :, None])[:, :, 0])
        if self.has_velocity:
            coef = p.ns[self.level].x.array[self._idx_v[cells]]  # (nc, ndofs_v, d)
            Wv = W @ self._tab_v.T  # (nc, ndofs_v)
            mv = detJ[:, None] * (Wv[:, None, :] @ coef)[:, 0, :]
        else:
            mv = np.zeros((cells.size, d))
        per_cell = np.hstack([vol[:, None], mom, mv, surf[:, None]])
        if nb == 1:
            out[0] = per_cell.sum(axis=0)
        else:
            labels = self._labels(cells)
            for k in range(nb):
                out[k] = per_cell[labels == k].sum(axis=0)
        return out

    def __call__(self) -> dict[str, float]:
        d = self.dim
        total = self.comm.allreduce(self.local_sums(), op=MPI.SUM)
        out: dict[str, float] = {}
        new_centers = []
        for k in range(self.num_bodies):
            vol, mom, mv, surf = total[k, 0], total[k, 1 : 1 + d], total[k, 1 + d : 1 + 2 * d], total[k, -1]
            sfx = "" if k == 0 else f"_{k}"
            ok = vol > 0.0
            out[f"sharp_area{sfx}"] = float(vol)
            for i in range(d):
                out[f"sharp_centroid_{_AXES[i]}{sfx}"] = float(mom[i] / vol) if ok else math.nan
            if self.has_velocity:
                for i in range(d):
                    out[f"sharp_velocity_{_AXES[i]}{sfx}"] = float(mv[i] / vol) if ok else math.nan
            out[f"sharp_perimeter{sfx}"] = float(surf)
            if ok and surf > 0.0:
                if d == 2:
                    circ = 4.0 * math.pi * vol / surf**2
                else:
                    circ = math.pi ** (1.0 / 3.0) * (6.0 * vol) ** (2.0 / 3.0) / surf
            else:
                circ = math.nan
            out[f"sharp_circularity{sfx}"] = float(circ)
            if self.centers is not None:
                new_centers.append(mom / vol if ok else self.centers[k])
        if self.centers is not None:
            self.centers = np.array(new_centers)
        return out
