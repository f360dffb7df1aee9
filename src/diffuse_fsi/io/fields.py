"""The fields of a run: VTX (ADIOS2) time series for ParaView (``fields/*.bp``) and the
per-rank snapshots of φ and v the figures are built from (``snapshots/*.npz``).

:data:`OUTPUT_FIELDS` is the one table of what ``fields/`` holds: per field its name
in the file, how it is taken from the problem's level n, the space it is written on,
its unit and its file. Fields that share a file are written into it together, files
and fields in table order::

    fields/velocity.bp       v    [length/time]    the velocity of the mixed NS level n
    fields/pressure.bp       p    [force/area]     the pressure of the mixed NS level n
    fields/phase.bp          phi  [-]              φ of the mixed CH level n
                             m    [energy/volume]  the chemical potential of the CH level n
    fields/cauchy_green.bp   B    [-]              Bⁿ interpolated into the full d×d tensor space
                                                   (b·b with the square-root conformation)

A new output field is one row of the table.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

#: (problem, function) -> refresh(): fills the function from the problem's level n
Source = Callable[[Any, Any], Callable[[], None]]


@dataclass(frozen=True)
class OutputField:
    """One output field: ``name`` in ``fields/<file><suffix>.bp``, on the space
    ``space(problem)``, filled by ``source(problem, function)()`` before each write."""

    name: str
    file: str
    unit: str
    space: Callable[[Any], Any]
    source: Source


def _space(attr: str) -> Callable[[Any], Any]:
    """The problem's own (collapsed) space ``problem.<attr>``."""
    return lambda problem: getattr(problem, attr)


def _full_tensor(problem: Any) -> Any:
    """Lagrange of B's degree on the full d×d tensor (B is stored symmetric)."""
    import basix.ufl
    import dolfinx.fem as fem

    msh = problem.mesh
    d = problem.dim
    return fem.functionspace(msh, basix.ufl.element("Lagrange", msh.basix_cell(), problem.disc.degree_B, shape=(d, d)))


def _component(level: str, dofs: str) -> Source:
    """A sub-function of the mixed function ``problem.<level>["n"]``, copied through the
    map ``problem.<dofs>`` of its collapsed space."""

    def source(problem: Any, f: Any) -> Callable[[], None]:
        def refresh() -> None:
            f.x.array[:] = getattr(problem, level)["n"].x.array[getattr(problem, dofs)]

        return refresh

    return source


def _conformation(problem: Any, f: Any) -> Callable[[], None]:
    """B at level n (``problem.conformation("n")``: b·b with the square-root
    conformation) interpolated into the field's space."""
    import dolfinx.fem as fem

    expr = fem.Expression(problem.conformation("n"), f.function_space.element.interpolation_points)
    return lambda: f.interpolate(expr)


OUTPUT_FIELDS: tuple[OutputField, ...] = (
    OutputField("v", "velocity", "length/time", _space("V_v"), _component("ns", "map_v")),
    OutputField("p", "pressure", "force/area", _space("V_p"), _component("ns", "map_p")),
    OutputField("phi", "phase", "-", _space("V_phi"), _component("ch", "map_phi")),
    OutputField("m", "phase", "energy/volume", _space("V_m"), _component("ch", "map_m")),
    OutputField("B", "cauchy_green", "-", _full_tensor, _conformation),
)


class FieldWriter:
    """VTX (ADIOS2) time series of ``fields`` (:data:`OUTPUT_FIELDS`), one
    ``<file><suffix>.bp`` per file of the table, in ``directory``."""

    def __init__(
        self, problem: Any, directory: Path, suffix: str = "", fields: Sequence[OutputField] = OUTPUT_FIELDS
    ) -> None:
        import dolfinx.fem as fem
        from dolfinx.io import VTXWriter

        self.problem = problem
        directory.mkdir(parents=True, exist_ok=True)
        self.functions: dict[str, Any] = {}
        self._refresh: list[Callable[[], None]] = []
        files: dict[str, list[Any]] = {}
        for field in fields:
            f = fem.Function(field.space(problem), name=field.name)
            self.functions[field.name] = f
            self._refresh.append(field.source(problem, f))
            files.setdefault(field.file, []).append(f)
        self.writers = [
            VTXWriter(problem.comm, directory / f"{file}{suffix}.bp", functions, engine="BP4")
            for file, functions in files.items()
        ]

    def write(self, t: float) -> None:
        for refresh in self._refresh:
            refresh()
        for w in self.writers:
            w.write(t)

    def close(self) -> None:
        for w in self.writers:
            w.close()


def write_snapshot(problem: Any, directory: Path, t: float, step: int) -> None:
    """φ and v at the mesh vertices of the owned cells of this rank (2D figures)."""
    directory.mkdir(parents=True, exist_ok=True)
    import dolfinx.fem as fem
    import ufl

    msh = problem.mesh
    tdim = msh.topology.dim
    n_owned = msh.topology.index_map(tdim).size_local
    cells = msh.geometry.dofmaps[0][:n_owned, : tdim + 1]
    x = msh.geometry.x
    V1 = fem.functionspace(msh, ("Lagrange", 1))
    V1v = fem.functionspace(msh, ("Lagrange", 1, (problem.dim,)))
    phi1 = fem.Function(V1)
    v1 = fem.Function(V1v)
    phi1.interpolate(fem.Expression(ufl.split(problem.ch["n"])[0], V1.element.interpolation_points))
    v1.interpolate(fem.Expression(ufl.split(problem.ns["n"])[0], V1v.element.interpolation_points))
    # geometry nodes -> P1 dofs: evaluate through the cell-wise dof maps
    cell_dofs = V1.dofmap.list[:n_owned]
    phi_c = phi1.x.array[cell_dofs]
    v_c = v1.x.array.reshape(-1, problem.dim)[cell_dofs]
    pts = x[cells][:, :, :2]
    np.savez_compressed(
        directory / f"snap_{step:07d}_rank{msh.comm.rank:04d}.npz",
        t=t, step=step, points=pts, phi=phi_c, v=v_c,
    )  # fmt: skip
