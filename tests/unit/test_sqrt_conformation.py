"""The square-root conformation of (m5), B = b·b (``physics.conformation = "sqrt"``).

* the algebra: the spin a(b, L) solves a b + b a = b Lᵀ − L b (2D: a = w J; 3D:
  a x = ω × x), and (b b)_t from the b equation is the right side of the B equation
  (numpy, random symmetric positive-definite b and random L, to 1e-12); the UFL
  helpers of :mod:`diffuse_fsi.forms.elastic_tensor` agree with it, and the strong
  residual R_b of the b equation satisfies R_b b + b R_b = R_B(b·b) on a field;
* the linearisation of b − b⁻¹ around b_κ (exact at b = b_κ, 2(b − I) at b_κ = I,
  quadratic error);
* uniform fields under a prescribed flow v = L x: the B sub-problem alone is an ODE;
  the discrete b is the implicit-midpoint (half step + extrapolation) map of the b ODE
  to round-off, B = b·b converges at order 2 to the exact B, and so does the B form;
* planar extension with ε̇ Δt > 1: the B form's extrapolated B loses definiteness
  (B22^{n+1} = B22ⁿ (1 − ε̇Δt)/(1 + ε̇Δt)), b·b stays positive semidefinite (2D, 3D);
* the damped extrapolation acts on b as on B.
"""

from __future__ import annotations

import math

from mpi4py import MPI  # noqa: I001  (must precede dolfinx)

import dolfinx.fem as fem
import numpy as np
import pytest
import ufl
from dolfinx import mesh as dmesh

from diffuse_fsi import load_case
from diffuse_fsi.config import ConfigError
from diffuse_fsi.diagnostics import max_trace_B, min_eigenvalue_B
from diffuse_fsi.forms.elastic_tensor import (
    conformation_spin,
    conformation_tensor,
    elastic_tensor_strong_residual,
    principal_sqrt_2d,
    sqrt_conformation_strong_residual,
    sqrt_relaxation,
)
from diffuse_fsi.parameters import Discretisation, ParameterError, Physics, SubIterationControl
from diffuse_fsi.problem import FieldState, FSIProblem, InitialData, VelocityDirichlet
from diffuse_fsi.scheme import CONVERGED, time_steps

RNG = np.random.default_rng(5462011)
SELF = MPI.COMM_SELF


# --- numpy and evaluation helpers ---------------------------------------------
def random_spd(d: int) -> np.ndarray:
    q = RNG.normal(size=(d, d))
    return q @ q.T + 0.3 * np.eye(d)


def cross(w: np.ndarray) -> np.ndarray:
    """[ω]×: [ω]× x = ω × x."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def sylvester(b: np.ndarray, M: np.ndarray) -> np.ndarray:
    """The unique X with b X + X b = M (b positive definite), by vectorisation."""
    d = b.shape[0]
    eye = np.eye(d)
    op = np.kron(eye, b) + np.kron(b.T, eye)  # column-major vec
    return np.linalg.solve(op, M.flatten(order="F")).reshape((d, d), order="F")


_MESHES: dict[int, dmesh.Mesh] = {}


def one_cell(d: int) -> dmesh.Mesh:
    if d not in _MESHES:
        _MESHES[d] = dmesh.create_unit_square(SELF, 1, 1) if d == 2 else dmesh.create_unit_cube(SELF, 1, 1, 1)
    return _MESHES[d]


def evaluate(expr, msh: dmesh.Mesh, points: np.ndarray | None = None) -> np.ndarray:
    """``expr`` at reference points of cell 0 (default one point), shape (points, *value)."""
    if points is None:
        points = np.full((1, msh.topology.dim), 0.2)
    return fem.Expression(expr, points).eval(msh, np.array([0], dtype=np.int32))[0]


def const(msh: dmesh.Mesh, value) -> fem.Constant:
    return fem.Constant(msh, np.asarray(value, dtype=np.float64))


def spin(b: np.ndarray, L: np.ndarray) -> np.ndarray:
    """a(b, L) through the UFL helper."""
    msh = one_cell(b.shape[0])
    return evaluate(conformation_spin(const(msh, b), const(msh, L)), msh)[0]


# --- (1) the algebra -------------------------------------------------------------
@pytest.mark.parametrize("d", [2, 3])
def test_the_spin_makes_L_b_plus_b_a_symmetric(d):
    """a b + b a = M := b Lᵀ − L b, a antisymmetric, L b + b a symmetric; a equals the
    unique solution of the Sylvester equation; and the identity behind the closed form
    (2D: b J + J b = (tr b) J; 3D: b[ω]× + [ω]× b = [((tr b) I − b) ω]×)."""
    for _ in range(6):
        b, L = random_spd(d), RNG.normal(size=(d, d))
        scale = np.linalg.norm(b) * np.linalg.norm(L)
        M = b @ L.T - L @ b
        assert np.abs(M + M.T).max() <= 1e-14 * scale
        if d == 2:
            J = np.array([[0.0, 1.0], [-1.0, 0.0]])
            assert np.abs(b @ J + J @ b - np.trace(b) * J).max() <= 1e-14 * np.linalg.norm(b)
        else:
            w = RNG.normal(size=3)
            lhs = b @ cross(w) + cross(w) @ b
            assert np.abs(lhs - cross((np.trace(b) * np.eye(3) - b) @ w)).max() <= 1e-13 * np.linalg.norm(b)
        a = spin(b, L)
        assert np.abs(a + a.T).max() <= 1e-12 * scale
        assert np.abs(a @ b + b @ a - M).max() <= 1e-12 * scale
        S = L @ b + b @ a
        assert np.abs(S - S.T).max() <= 1e-12 * scale
        assert np.abs(a - sylvester(b, M)).max() <= 1e-12 * np.linalg.norm(a)
        # without the spin L b is not symmetric: the test can fail
        assert np.abs(L @ b - (L @ b).T).max() > 1e-3 * scale


@pytest.mark.parametrize("d", [2, 3])
def test_the_b_equation_squares_to_m5(d):
    """With b_t = L b + b a − (α/2G)(b − b⁻¹) (the b equation without advection),
    (b b)_t = b_t b + b b_t = L B + B Lᵀ − (α/G)(B − I), B = b b (to 1e-12)."""
    msh = one_cell(d)
    I = np.eye(d)  # noqa: E741
    for _ in range(6):
        b, L = random_spd(d), RNG.normal(size=(d, d))
        G, alpha = RNG.uniform(0.5, 2.0), RNG.uniform(0.1, 3.0)
        relax = evaluate(sqrt_relaxation(const(msh, b)), msh)[0]
        exact = b - np.linalg.inv(b)
        assert np.abs(relax - exact).max() <= 1e-12 * np.linalg.norm(exact)
        b_t = L @ b + b @ spin(b, L) - alpha / (2 * G) * relax
        assert np.abs(b_t - b_t.T).max() <= 1e-12 * np.linalg.norm(b_t)
        B = evaluate(conformation_tensor(const(msh, b), "sqrt"), msh)[0]
        assert np.allclose(B, b @ b, rtol=0, atol=1e-14 * np.linalg.norm(B))
        B_t = b_t @ b + b @ b_t
        rhs = L @ B + B @ L.T - alpha / G * (B - I)
        assert np.abs(B_t - rhs).max() <= 1e-12 * np.linalg.norm(rhs)
        # the B form keeps B itself
        assert np.array_equal(evaluate(conformation_tensor(const(msh, B), "B"), msh)[0], B)


def _field(x, d):
    """A symmetric positive-definite b(x), a symmetric b_t(x), a flow v(x), φ(x)."""
    if d == 2:
        P = ufl.as_matrix([[x[0], x[0] * x[1]], [x[0] * x[1], x[1] ** 2]])
        v = ufl.as_vector([ufl.sin(x[1]) + x[0] ** 2, x[0] * x[1] - 0.3])
        b_t = ufl.as_matrix([[x[1], 0.2 + x[0]], [0.2 + x[0], -x[0] * x[1]]])
    else:
        P = ufl.as_matrix([[x[0], x[0] * x[1], x[2]], [x[0] * x[1], x[1] ** 2, 0.3 * x[1]],
                           [x[2], 0.3 * x[1], x[2] ** 2 + x[0]]])  # fmt: skip
        v = ufl.as_vector([ufl.sin(x[1]) + x[0] ** 2, x[0] * x[2] - 0.3, x[1] * x[2]])
        b_t = ufl.sym(ufl.as_matrix([[x[1], 0.2 + x[0], x[2]], [x[0], -x[0] * x[1], x[1]],
                                     [0.5, x[2], x[0]]]))  # fmt: skip
    b = ufl.Identity(d) + 0.4 * ufl.dot(P, P.T)
    phi = 0.3 * ufl.sin(3 * x[0]) - 0.2
    return b, b_t, v, phi


@pytest.mark.parametrize("d", [2, 3])
def test_the_strong_residuals_of_b_and_B_agree(d):
    """On fields varying in space (advection and ∇v included): R_b b + b R_b = R_B,
    R_b the strong residual of the b equation at b_κ = b, R_B that of (m5) at B = b b,
    B_t = b_t b + b b_t, with G(φ), α(φ) of the material laws."""
    msh = one_cell(d)
    physics = Physics(G_F=0.7, G_S=2.0, alpha_F=1.5, body_force=(0.0,) * d)
    problem_laws = FieldState(msh, physics, Discretisation()).materials
    x = ufl.SpatialCoordinate(msh)
    b, b_t, v, phi = _field(x, d)
    common = dict(v=v, phi=phi, materials=problem_laws, delta_stab=0.0)
    R_b = sqrt_conformation_strong_residual(b, b_t=b_t, b_lagged=b, **common)
    B = ufl.dot(b, b)
    R_B = elastic_tensor_strong_residual(B, B_t=ufl.dot(b_t, b) + ufl.dot(b, b_t), **common)
    points = RNG.uniform(0.05, 0.3, size=(5, d))
    lhs = evaluate(ufl.dot(R_b, b) + ufl.dot(b, R_b), msh, points)
    rhs = evaluate(R_B, msh, points)
    assert np.abs(rhs).max() > 0.1  # not trivially zero
    assert np.abs(lhs - rhs).max() <= 1e-12 * np.abs(rhs).max()
    # the spin matters: without it the identity fails
    R_wrong = R_b + problem_laws.G(phi) * ufl.dot(b, conformation_spin(b, ufl.grad(v)))
    wrong = evaluate(ufl.dot(R_wrong, b) + ufl.dot(b, R_wrong), msh, points)
    assert np.abs(wrong - rhs).max() > 1e-3 * np.abs(rhs).max()


@pytest.mark.parametrize("d", [2, 3])
def test_newton_linearisation_of_the_relaxation(d):
    """b + b_κ⁻¹ b b_κ⁻¹ − 2 b_κ⁻¹: = b − b⁻¹ at b = b_κ, = 2(b − I) at b_κ = I, and
    its error against b − b⁻¹ is quadratic in b − b_κ (halving the perturbation
    divides it by 4)."""
    msh = one_cell(d)
    b_k, E = random_spd(d), RNG.normal(size=(d, d))
    E = 0.1 * (E + E.T)

    def lin(b, bk):
        return evaluate(sqrt_relaxation(const(msh, b), const(msh, bk)), msh)[0]

    exact = b_k - np.linalg.inv(b_k)
    assert np.abs(lin(b_k, b_k) - exact).max() <= 1e-12 * np.linalg.norm(exact)
    b = random_spd(d)
    assert np.abs(lin(b, np.eye(d)) - 2 * (b - np.eye(d))).max() <= 1e-13 * np.linalg.norm(b)
    errors = []
    for h in (1.0, 0.5, 0.25):
        bh = b_k + h * E
        errors.append(np.linalg.norm(lin(bh, b_k) - (bh - np.linalg.inv(bh))))
    ratios = [errors[i] / errors[i + 1] for i in range(2)]
    assert all(3.5 < r < 4.6 for r in ratios), ratios


def test_principal_sqrt_2d():
    """(B + s I)/√(tr B + 2s), s = √det B, is the symmetric positive square root."""
    msh = one_cell(2)
    for _ in range(5):
        B = random_spd(2)
        b = evaluate(principal_sqrt_2d(const(msh, B)), msh)[0]
        lam, Q = np.linalg.eigh(B)
        assert np.abs(b - (Q * np.sqrt(lam)) @ Q.T).max() <= 1e-13 * np.linalg.norm(b)
        assert np.abs(b @ b - B).max() <= 1e-13 * np.linalg.norm(B)
    with pytest.raises(ValueError, match="2×2"):
        principal_sqrt_2d(ufl.Identity(3))


def test_the_conformation_key_is_checked():
    with pytest.raises(ParameterError, match="conformation must be 'B' or 'sqrt', got 'root'"):
        Physics(conformation="root")
    assert Physics().conformation == "B"
    with pytest.raises(ConfigError, match="physics: conformation must be 'B' or 'sqrt'"):
        load_case("mms-case1", ["physics.conformation=root"])
    # Example 1's B is indefinite (and 0 at t = 0): no square root
    with pytest.raises(ConfigError, match="indefinite B"):
        load_case("mms-case1", ["physics.conformation=sqrt"])
    case = load_case("mms-case1", ["physics.conformation=sqrt", "manufactured.solution=example1-spd"])
    assert case.physics.conformation == "sqrt"
    with pytest.raises(ConfigError, match="monolithic supports physics.conformation = 'B' only"):
        load_case("mms-case1", ["physics.conformation=sqrt", "manufactured.solution=example1-spd",
                                "numerics.scheme=monolithic"])  # fmt: skip


# --- (2) uniform fields: the B sub-problem alone is an ODE ------------------------
def sym_unknowns(d: int) -> list[np.ndarray]:
    """A basis of the symmetric d×d matrices."""
    out = []
    for i in range(d):
        for j in range(i, d):
            E = np.zeros((d, d))
            E[i, j] = E[j, i] = 1.0
            out.append(E)
    return out


def solve_symmetric(residual, d: int) -> np.ndarray:
    """The symmetric X with sym(residual(X)) = 0, residual affine in X."""
    basis = sym_unknowns(d)

    def vec(R):
        S = 0.5 * (R + R.T)
        return np.array([S[i, j] for i in range(d) for j in range(i, d)])

    r0 = vec(residual(np.zeros((d, d))))
    A = np.column_stack([vec(residual(E)) - r0 for E in basis])
    c = np.linalg.solve(A, -r0)
    return sum(ci * E for ci, E in zip(c, basis))


def scheme_b(b0, L, G, alpha, dt, n):
    """The discrete scheme for uniform b: per step the half step of the sub-problem
    (lagged spin, here from the Sylvester equation; Newton-linearised relaxation)
    iterated to its fixed point, then b^{n+1} = 2 b^{n+1/2} − bⁿ."""
    d = b0.shape[0]
    b = b0.copy()
    for _ in range(n):
        bk = b.copy()
        for _ in range(200):
            a, K = sylvester(bk, bk @ L.T - L @ bk), np.linalg.inv(bk)

            def res(X, a=a, K=K):
                return G * ((X - b) / (0.5 * dt) - L @ X - X @ a) + 0.5 * alpha * (X + K @ X @ K - 2 * K)

            new = solve_symmetric(res, d)
            done = np.abs(new - bk).max() <= 1e-15 * np.abs(new).max()
            bk = new
            if done:
                break
        b = 2.0 * bk - b
    return b


def scheme_B(B0, L, G, alpha, dt, n):
    """The discrete scheme for uniform B (linear): half step + extrapolation."""
    d = B0.shape[0]
    B = B0.copy()
    for _ in range(n):
        half = solve_symmetric(
            lambda X, B=B: G * ((X - B) / (0.5 * dt) - L @ X - X @ L.T) + alpha * (X - np.eye(d)), d
        )
        B = 2.0 * half - B
    return B


def exact_B(B0, L, lam, t, steps=2000):
    """dB/dt = L B + B Lᵀ − λ(B − I) by classical RK4 with ``steps`` steps."""
    d = B0.shape[0]

    def f(B):
        return L @ B + B @ L.T - lam * (B - np.eye(d))

    h, B = t / steps, B0.copy()
    for _ in range(steps):
        k1 = f(B)
        k2 = f(B + 0.5 * h * k1)
        k3 = f(B + 0.5 * h * k2)
        k4 = f(B + h * k3)
        B = B + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return B


def uniform_problem(msh, physics, L, phi0, B0, comm=SELF):
    """Uniform φ ≡ phi0 and B⁰ = B0, v = L x prescribed at every level (and on ∂Ω)."""
    d = msh.topology.dim
    msh.topology.create_entities(d - 1)
    msh.topology.create_connectivity(d - 1, d)
    facets = dmesh.exterior_facet_indices(msh.topology)

    def v_flow(x, t=None):
        return ufl.dot(const(msh, L), x)

    problem = FSIProblem(
        msh, physics, velocity_bcs=[VelocityDirichlet(facets, v_flow)],
        initial=InitialData(phi=lambda x: const(msh, phi0), v=v_flow,
                            B=None if B0 is None else (lambda x: const(msh, B0))),
    )  # fmt: skip
    return problem


class ElasticOnly:
    """The problem with only the B sub-problem in the sweep and B's increment in the
    stopping rule: v = L x and φ stay as prescribed, exactly."""

    def __init__(self, problem):
        self.p = problem

    def __getattr__(self, name):
        return getattr(self.p, name)

    def substeps(self):
        return [(n, s) for n, s in self.p.substeps() if n == "elastic_tensor"]

    def increments(self):
        return {"B": self.p.increments()["B"]}


def uniform_value(problem, d, rtol=1e-9):
    """B = b·b (or B) at the nodes: all equal, to round-off (amplified by the Galerkin
    transport from the inflow boundary, where B has natural conditions: measured ≤ 1e-10
    after 3 steps of planar extension); their mean."""
    B = problem.state.nodal_conformation("n")
    assert np.abs(B - B[0]).max() <= rtol * np.abs(B[0]).max()
    return B.mean(axis=0)


def evaluate_law(problem, law, phi0):
    msh = problem.mesh
    return float(evaluate(law(const(msh, phi0)) + 0 * ufl.SpatialCoordinate(msh)[0], msh)[0])


ODE_L = {2: np.array([[0.3, 0.9], [-0.6, -0.3]]),  # rotation and stretching
         3: np.array([[0.3, 0.9, 0.1], [-0.6, -0.3, 0.4], [0.2, -0.5, 0.0]])}
ODE_B0 = {2: np.array([[1.3, 0.1], [0.1, 0.8]]),
          3: np.array([[1.3, 0.1, -0.2], [0.1, 0.8, 0.15], [-0.2, 0.15, 1.1]])}
ODE_PHYSICS = dict(rho_F=1.0, rho_S=2.0, mu_F=1.0, mu_S=2.0, G_F=1.0, G_S=3.0, alpha_F=2.0, gamma=0.0,
                   eps=0.1)  # fmt: skip
TIGHT = SubIterationControl(tol=1e-13, stall_tol=1e-11, max_iter=60)
#: measured relative errors of B at t = 1 for Δt = 0.1, 0.05 (rate 2.00 each)
ODE_ERRORS = {("sqrt", 2): (6.83e-4, 1.71e-4), ("B", 2): (6.71e-4, 1.68e-4),
              ("sqrt", 3): (4.57e-4, 1.14e-4), ("B", 3): (3.96e-4, 9.92e-5)}


def sym_values(m: np.ndarray) -> list[float]:
    """The components of a symmetric matrix in the storage order of the symmetric
    Lagrange element (row-major lower triangle; :func:`test_symmetric_storage_order`)."""
    d = m.shape[0]
    return [m[i, j] for i in range(d) for j in range(i + 1)]


@pytest.mark.parametrize("d", [2, 3])
def test_symmetric_storage_order(d):
    """The nodal conversions of the state (full matrices ↔ the dof array) follow the
    element's storage: a constant with distinct entries interpolated by DOLFINx."""
    from diffuse_fsi.problem.state import full_to_symmetric, symmetric_to_full

    msh = one_cell(d)
    state = FieldState(msh, Physics(body_force=(0.0,) * d), Discretisation())
    M = np.arange(1.0, d * d + 1).reshape(d, d)
    M = M + M.T + np.diag(np.arange(d) * 10.0)
    f = state.B["n"]
    state.interpolate(f, const(msh, M))
    nodes = len(f.x.array) // len(sym_values(M))
    assert np.array_equal(symmetric_to_full(f.x.array, d), np.broadcast_to(M, (nodes, d, d)))
    assert np.array_equal(full_to_symmetric(symmetric_to_full(f.x.array, d)), f.x.array)
    assert np.array_equal(f.x.array[: d * (d + 1) // 2], sym_values(M))


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("conformation", ["sqrt", "B"])
def test_uniform_flow_is_the_midpoint_map_and_second_order(conformation, d):
    """v = L x (rotation + stretching), φ ≡ −0.5 (G and α both > 0), uniform B⁰: the
    discrete b (B) is the scheme's map of the ODE to round-off, and B = b·b converges
    to the exact solution of dB/dt = L B + B Lᵀ − (α/G)(B − I) (RK4, 2000 steps) at
    order 2. Measured: :data:`ODE_ERRORS`."""
    t_end, phi0 = 1.0, -0.5
    L, B0 = ODE_L[d], ODE_B0[d]
    physics = Physics(**ODE_PHYSICS, conformation=conformation, body_force=(0.0,) * d)
    lam0, Q = np.linalg.eigh(B0)
    b0 = (Q * np.sqrt(lam0)) @ Q.T
    errors = []
    for dt in (0.1, 0.05):
        msh = dmesh.create_unit_square(SELF, 2, 2) if d == 2 else dmesh.create_unit_cube(SELF, 1, 1, 1)
        problem = uniform_problem(msh, physics, L, phi0, B0)
        G = evaluate_law(problem, problem.materials.G, phi0)
        alpha = evaluate_law(problem, problem.materials.alpha, phi0)
        assert G > 0 and alpha > 0
        stored = problem.B["n"].x.array.reshape(-1, d * (d + 1) // 2)
        if conformation == "sqrt":  # the initial b is the square root of B⁰
            assert np.abs(stored - sym_values(b0)).max() < 1e-14
        infos = list(time_steps(ElasticOnly(problem), dt=dt, t_end=t_end, control=TIGHT))
        n = round(t_end / dt)
        assert len(infos) == n and all(i.status in (CONVERGED, "stalled") for i in infos)
        B_h = uniform_value(problem, d)
        stored = problem.B["n"].x.array.reshape(-1, d * (d + 1) // 2)[0]
        if conformation == "sqrt":
            assert np.abs(stored - sym_values(scheme_b(b0, L, G, alpha, dt, n))).max() <= 1e-10
        else:
            assert np.abs(stored - sym_values(scheme_B(B0, L, G, alpha, dt, n))).max() <= 1e-10
        B_ex = exact_B(B0, L, alpha / G, t_end)
        errors.append(np.linalg.norm(B_h - B_ex) / np.linalg.norm(B_ex))
    rate = math.log2(errors[0] / errors[1])
    assert 1.9 <= rate <= 2.1, errors
    assert errors == pytest.approx(ODE_ERRORS[(conformation, d)], rel=0.01)


# --- (3) planar extension with ε̇ Δt > 1 ---------------------------------------------
STRETCH_PHYSICS = dict(rho_F=1.0, rho_S=1.0, mu_F=1.0, mu_S=1.0, G_F=0.0, G_S=1.0, alpha_F=1.0, gamma=0.0,
                       eps=0.1)  # fmt: skip
#: the default stopping rule (relative increments 1e-8). A tighter one does not stop:
#: the inflow boundary (v·n < 0 on y = 1, natural conditions for B) lets the
#: Galerkin transport amplify non-uniform round-off of b12 through the lagged spin,
#: by ≈ 3 per sweep at ε̇Δt = 1.5 (the uniform b12 contracts by −(ε̇Δt/2)·0.75)
STRETCH_CONTROL = SubIterationControl()


@pytest.mark.parametrize("conformation", ["B", "sqrt"])
def test_planar_extension_with_a_large_step(conformation):
    """v = (ε̇ x, −ε̇ y), ε̇ Δt = 1.5, φ ≡ −1 (α = 0, G = G_S): the B form's half step
    and extrapolation give B22^{n+1} = B22ⁿ (1 − ε̇Δt)/(1 + ε̇Δt) < 0 (and
    B11^{n+1} = B11ⁿ (1 + ε̇Δt)/(1 − ε̇Δt) < 0): B is not positive semidefinite. The
    square root gives b22 ← b22 (1 − ε̇Δt/2)/(1 + ε̇Δt/2), b11 alike, and b·b is
    positive semidefinite at every node after every step."""
    rate, dt, steps = 2.0, 0.75, 3
    msh = dmesh.create_unit_square(SELF, 3, 3)
    L = np.diag([rate, -rate])
    problem = uniform_problem(msh, Physics(**STRETCH_PHYSICS, conformation=conformation), L, -1.0, None)
    z = rate * dt
    B_prev = np.eye(2)
    k = -1
    steps_ = time_steps(ElasticOnly(problem), dt=dt, t_end=steps * dt, control=STRETCH_CONTROL)
    for k, info in enumerate(steps_):
        assert info.status == CONVERGED
        B = uniform_value(problem, 2)
        lowest = min_eigenvalue_B(problem)
        if conformation == "B":
            assert B[1, 1] == pytest.approx(B_prev[1, 1] * (1 - z) / (1 + z), rel=1e-10)
            assert B[0, 0] == pytest.approx(B_prev[0, 0] * (1 + z) / (1 - z), rel=1e-10)
            assert (lowest < -1e-3) if k % 2 == 0 else (lowest > 0)  # the sign flips every step
        else:
            n = k + 1
            assert B[1, 1] == pytest.approx(((1 - z / 2) / (1 + z / 2)) ** (2 * n), rel=1e-10)
            assert B[0, 0] == pytest.approx(((1 + z / 2) / (1 - z / 2)) ** (2 * n), rel=1e-10)
            assert lowest >= 0.0
            assert np.linalg.eigvalsh(problem.state.nodal_conformation("n")).min() >= 0.0
        assert max_trace_B(problem) == pytest.approx(np.trace(B), rel=1e-12)
        B_prev = B
    assert k == steps - 1


def test_planar_extension_3d_square_root():
    """The same flow on a unit cube (one cube, six cells), v = (ε̇x, −ε̇y, 0), from
    b = I: b is the scheme's map of the b ODE (to round-off amplified by the inflow
    boundary: 2e-11 relative after 3 steps), b·b is positive semidefinite at every
    node, where the B form's extrapolation is not (B22 < 0 after one step)."""
    rate, dt, steps = 2.0, 0.75, 3
    L = np.diag([rate, -rate, 0.0])
    phys = dict(STRETCH_PHYSICS, body_force=(0.0, 0.0, 0.0))
    results = {}
    for conformation in ("sqrt", "B"):
        msh = dmesh.create_unit_cube(SELF, 1, 1, 1)
        problem = uniform_problem(msh, Physics(**phys, conformation=conformation), L, -1.0, None)
        lows = []
        for info in time_steps(ElasticOnly(problem), dt=dt, t_end=steps * dt, control=STRETCH_CONTROL):
            assert info.status == CONVERGED
            lows.append(min_eigenvalue_B(problem))
        assert len(lows) == steps
        results[conformation] = (uniform_value(problem, 3), lows, problem)
    B_sqrt, lows, problem = results["sqrt"]
    # tr B from the nodal B of the 3D symmetric storage (xx, yx, yy, zx, zy, zz)
    assert max_trace_B(problem) == pytest.approx(np.trace(B_sqrt), rel=1e-12)
    b_ref = scheme_b(np.eye(3), L, 1.0, 0.0, dt, steps)
    b_h = problem.state.B["n"].x.array.reshape(-1, 6)[0]
    assert np.abs(b_h - sym_values(b_ref)).max() <= 1e-9 * np.abs(b_ref).max()
    assert np.abs(B_sqrt - b_ref @ b_ref).max() <= 1e-9 * np.abs(B_sqrt).max()
    assert min(lows) >= 0.0
    B_B, lows_B, _ = results["B"]
    assert np.abs(B_B - scheme_B(np.eye(3), L, 1.0, 0.0, dt, steps)).max() <= 1e-10 * np.abs(B_B).max()
    assert lows_B[0] < -0.1 and lows_B[2] < -1e-3


def test_damped_extrapolation_of_the_square_root():
    """``stabilisation.B_extrapolation = "damped"`` applies its nodal weight to b: in a
    fluid with stiff relaxation (G_F = 1e-6, α_F Δt/(2 G_F) = 1e5) b^{n+1} ≈ b^{n+1/2} ≈ I,
    so B = b·b = I to 1e-9 after a step, where the paper's extrapolation gives
    b^{n+1} ≈ 2I − bⁿ (B⁰ = diag(1.69, 0.64): b⁰ = diag(1.3, 0.8), b¹ = diag(0.7, 1.2))."""
    from diffuse_fsi.parameters import Stabilisation

    physics = Physics(**dict(ODE_PHYSICS, G_F=1e-6), conformation="sqrt")
    B0 = np.diag([1.69, 0.64])
    out = {}
    for kind in ("damped", "linear"):
        msh = dmesh.create_unit_square(SELF, 2, 2)
        d = msh.topology.dim
        msh.topology.create_connectivity(d - 1, d)
        facets = dmesh.exterior_facet_indices(msh.topology)
        problem = FSIProblem(
            msh, physics, velocity_bcs=[VelocityDirichlet(facets)],
            initial=InitialData(phi=lambda x: const(msh, 1.0), B=lambda x: const(msh, B0)),
            stabilisation=Stabilisation(B_extrapolation=kind),
        )  # fmt: skip
        infos = list(time_steps(ElasticOnly(problem), dt=0.1, t_end=0.1))
        assert [i.status for i in infos] == [CONVERGED]
        out[kind] = uniform_value(problem, 2)
    assert np.abs(out["damped"] - np.eye(2)).max() < 1e-9
    assert np.abs(out["linear"] - np.diag([0.49, 1.44])).max() < 1e-4
