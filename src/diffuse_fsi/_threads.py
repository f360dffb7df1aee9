"""One BLAS thread per MPI rank unless the environment says otherwise.

NumPy's bundled OpenBLAS is multithreaded: it starts a thread per core in every
process and runs the large vector products of the sub-iterations (Anderson's inner
products, the increments) on all of them, its threads spinning between calls. Under
``mpiexec -n 2`` on a 2-core machine the two ranks' threads then compete for the
cores: 25 contact steps of the medium falling-ball Case 1 took 147 s on 2 ranks
against 71 s with one BLAS thread per rank (100 s on 1 rank, where the thread count
made no difference). PETSc's own OpenBLAS is sequential.

OpenBLAS reads ``OPENBLAS_NUM_THREADS`` when it is loaded, so this module is imported
by :mod:`diffuse_fsi` before anything imports NumPy; a script that imports NumPy (or
DOLFINx) first sets the variable itself.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
