"""diffuse-fsi: fully Eulerian diffuse-interface fluid–structure interaction.

Import ``mpi4py.MPI`` before this package (DOLFINx requires MPI initialised first);
this module does so itself.
"""

from mpi4py import MPI  # noqa: F401  (must precede dolfinx)

__version__ = "0.1.0"
