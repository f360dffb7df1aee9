"""The discrete diffuse-interface FSI problem: spaces, fields, the three linear
sub-problems of Algorithm 1 and the extrapolation to t^{n+1}.

:class:`FSIProblem` implements the :class:`diffuse_fsi.scheme.CoupledProblem`
protocol; :mod:`diffuse_fsi.scheme` owns the loops and knows no physics. It is
composed of

- :mod:`~diffuse_fsi.problem.state`: spaces, time levels and iterates, the field
  table, the shared UFL constants, the initial data;
- :mod:`~diffuse_fsi.problem.subproblems`: one object per linear sub-problem
  (Cahn–Hilliard, B transport, Navier–Stokes, the ρ-weighted projection) and the
  Dirichlet data;
- :mod:`~diffuse_fsi.problem.manufactured`: the exact fields of manufactured
  solutions and the forcing they induce;
- :mod:`~diffuse_fsi.problem.fsi`: :class:`FSIProblem`, the scheme's protocol,
  extrapolation, mass correction and the Courant limit.

The weak forms are in :mod:`diffuse_fsi.forms`, every stabilisation term in
:mod:`diffuse_fsi.forms.stabilisation`.
"""

from diffuse_fsi.problem.fsi import FSIProblem
from diffuse_fsi.problem.manufactured import ExactSolution
from diffuse_fsi.problem.state import FieldState, InitialData, SpaceTimeExpr
from diffuse_fsi.problem.subproblems import PhaseDirichlet, VelocityDirichlet

__all__ = [
    "ExactSolution",
    "FSIProblem",
    "FieldState",
    "InitialData",
    "PhaseDirichlet",
    "SpaceTimeExpr",
    "VelocityDirichlet",
]
