"""Call one function of a test module on every rank: the body of an ``mpi`` test.

    mpiexec -n 2 python tests/on_ranks.py FILE FUNCTION KWARGS

imports FILE (a test module or ``conftest.py``, with its directory and ``tests/`` on
the path), calls ``FUNCTION(**KWARGS)`` (KWARGS a JSON object) on every rank and
prints rank 0's return value as JSON on the last line (:func:`conftest.run_mpi`).
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

from mpi4py import MPI  # before any dolfinx import


def main(argv: list[str]) -> None:
    path, name, kwargs = Path(argv[1]).resolve(), argv[2], json.loads(argv[3])
    sys.path[:0] = [str(path.parent), str(Path(__file__).resolve().parent)]
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module
    spec.loader.exec_module(module)
    result = getattr(module, name)(**kwargs)
    if MPI.COMM_WORLD.rank == 0:
        print(json.dumps(result))


if __name__ == "__main__":
    main(sys.argv)
