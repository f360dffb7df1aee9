"""The drivers: the commands' workflows over the library, each a consumer of the
scheme's time steps.

- :mod:`diffuse_fsi.drivers.run`: ``diffuse-fsi run``, a case into a run directory;
- :mod:`diffuse_fsi.drivers.study`: ``diffuse-fsi study`` / ``tabulate``, ε-studies;
- :mod:`diffuse_fsi.drivers.convergence`: ``diffuse-fsi convergence``, Example 1.

Nothing is re-exported here: ``diffuse_fsi.drivers.run`` stays the module (the
function is :func:`diffuse_fsi.run`, or ``diffuse_fsi.drivers.run.run``).
"""
