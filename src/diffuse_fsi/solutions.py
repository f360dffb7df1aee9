"""Exact solutions that a case can name (``[manufactured] solution = "NAME"``).

A manufactured case adds to (m1), (m3) and (m5) the forcing that makes the named
fields an exact solution: the residual of the *same* weak forms the solver
discretises, evaluated on them (:mod:`diffuse_fsi.problem.manufactured`), so no
hand-derived formula can drift out of sync. Walls then take v = v_ref, φ keeps
homogeneous Neumann conditions, and the initial data are the exact fields at t = 0.

``example1`` is the paper's Example 1 (§5.1; docs/validation/example1.md)::

    v_ref = 0.2 sin(πt) [sin(πx) cos(πy), −cos(πx) sin(πy)]
    B_ref = 1e−5 sin(πt) (x+10)² (y+10)² [[1, 6], [6, 5]]
    φ_ref = sin(πt) cos(πx) cos(πy),    p_ref = 0 (mean zero)

B_ref is indefinite ([[1, 6], [6, 5]] has det −31) and vanishes at t = 0, so it has no
square root: the square-root conformation (``physics.conformation = "sqrt"``) is
verified on ``example1-spd``, the same fields with B = I + B_ref, positive definite
for t ∈ [0, 1] on the unit square (smallest eigenvalue ≥ 1 − 0.147 (√40 − 3) > 0.51).
Its elastic stress G(φ)(B − I) is that of ``example1``.
"""

from __future__ import annotations

import math
from typing import Any

import ufl

from diffuse_fsi.problem import ExactSolution


def v_ref(x: Any, t: Any) -> Any:
    """0.2 sin(πt) [sin(πx) cos(πy), −cos(πx) sin(πy)] (divergence free)."""
    pi = math.pi
    return 0.2 * ufl.sin(pi * t) * ufl.as_vector(
        [ufl.sin(pi * x[0]) * ufl.cos(pi * x[1]), -ufl.cos(pi * x[0]) * ufl.sin(pi * x[1])]
    )


def B_ref(x: Any, t: Any) -> Any:
    """1e−5 sin(πt) (x+10)² (y+10)² [[1, 6], [6, 5]]."""
    s = 1e-5 * ufl.sin(math.pi * t) * (x[0] + 10.0) ** 2 * (x[1] + 10.0) ** 2
    return s * ufl.as_matrix([[1.0, 6.0], [6.0, 5.0]])


def B_spd(x: Any, t: Any) -> Any:
    """I + B_ref: positive definite for t ∈ [0, 1] on the unit square."""
    return ufl.Identity(2) + B_ref(x, t)


def phi_ref(x: Any, t: Any) -> Any:
    """sin(πt) cos(πx) cos(πy)."""
    pi = math.pi
    return ufl.sin(pi * t) * ufl.cos(pi * x[0]) * ufl.cos(pi * x[1])


def p_ref(x: Any, t: Any) -> Any:
    """Zero (the mean-zero normalisation of a constant pressure)."""
    return 0.0 * x[0]


#: name -> (exact solution, the space dimension it is written for)
SOLUTIONS: dict[str, tuple[ExactSolution, int]] = {
    "example1": (ExactSolution(v=v_ref, p=p_ref, phi=phi_ref, B=B_ref), 2),
    "example1-spd": (ExactSolution(v=v_ref, p=p_ref, phi=phi_ref, B=B_spd), 2),
}
