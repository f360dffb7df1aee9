"""Published reference data for validation.

Lid-driven cavity at Re = U L / ν = 100 (unit square, lid y = 1 moving with
u = 1, no slip elsewhere), steady state:

    U. Ghia, K. N. Ghia, C. T. Shin, "High-Re solutions for incompressible flow
    using the Navier-Stokes equations and a multigrid method",
    J. Comput. Phys. 48 (1982) 387–411, doi:10.1016/0021-9991(82)90058-4.

* Table I, column Re = 100: the horizontal velocity u along the vertical
  centreline x = 0.5 (:data:`GHIA_RE100_U`, points ``(y, u)``);
* Table II, column Re = 100: the vertical velocity v along the horizontal
  centreline y = 0.5 (:data:`GHIA_RE100_V`, points ``(x, v)``).

Ghia et al. computed on a uniform 129 × 129 grid (vorticity–stream function,
second-order finite differences); the values are given to 5 decimals. Points
are listed in increasing coordinate order (the paper lists them from the lid /
the right wall downwards).
"""

from __future__ import annotations

import numpy as np

#: Re = U L / ν of the tables below
GHIA_RE = 100.0

#: Table I, Re = 100: y and u(0.5, y)
GHIA_RE100_U = np.array(
    [
        (0.0000, 0.00000),
        (0.0547, -0.03717),
        (0.0625, -0.04192),
        (0.0703, -0.04775),
        (0.1016, -0.06434),
        (0.1719, -0.10150),
        (0.2813, -0.15662),
        (0.4531, -0.21090),
        (0.5000, -0.20581),
        (0.6172, -0.13641),
        (0.7344, 0.00332),
        (0.8516, 0.23151),
        (0.9531, 0.68717),
        (0.9609, 0.73722),
        (0.9688, 0.78871),
        (0.9766, 0.84123),
        (1.0000, 1.00000),
    ]
)

#: Table II, Re = 100: x and v(x, 0.5)
GHIA_RE100_V = np.array(
    [
        (0.0000, 0.00000),
        (0.0625, 0.09233),
        (0.0703, 0.10091),
        (0.0781, 0.10890),
        (0.0938, 0.12317),
        (0.1563, 0.16077),
        (0.2266, 0.17507),
        (0.2344, 0.17527),
        (0.5000, 0.05454),
        (0.8047, -0.24533),
        (0.8594, -0.22445),
        (0.9063, -0.16914),
        (0.9453, -0.10313),
        (0.9531, -0.08864),
        (0.9609, -0.07391),
        (0.9688, -0.05906),
        (1.0000, 0.00000),
    ]
)
