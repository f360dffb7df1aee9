"""Weak forms of the three sub-problems of Algorithm 1, one module each (the B
sub-problem has two: (m5) for B, and for its square root b with
``physics.conformation = "sqrt"``).

Each module exposes a pure function returning a UFL residual form that is
*linear in the unknown* of its sub-problem. The same function is evaluated on
the exact solution to build the manufactured forcing of Example 1
(docs/validation/example1.md), so a term cannot drift between solver and
verification.

The residual functions hold the Galerkin terms of the paper's weak forms only; every
stabilising term and its weight is in :mod:`diffuse_fsi.forms.stabilisation`.
"""

from diffuse_fsi.forms.cahn_hilliard import cahn_hilliard_residual
from diffuse_fsi.forms.elastic_tensor import elastic_tensor_residual, sqrt_conformation_residual
from diffuse_fsi.forms.navier_stokes import navier_stokes_residual

__all__ = ["cahn_hilliard_residual", "elastic_tensor_residual", "navier_stokes_residual", "sqrt_conformation_residual"]
