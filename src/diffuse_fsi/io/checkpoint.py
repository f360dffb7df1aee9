"""Checkpoints: every time level the scheme needs, written so that a kill at any
instant loses nothing.

Layout of ``DIR/checkpoint/``::

    step000000120/            one complete set per checkpointed step (the newest two are kept)
      manifest.json           step, t, ranks, the SHA-256 of every file of the set
      rank0000_of_0002.npz    per rank: the local arrays (a restart on the same rank count is exact)
      portable_rank0000_of_0002.npz
                              per rank: owned values with partition-independent dof keys
                              (a restart on another rank count matches them by key)
      mesh_points.npy         the interface points the mesh was built from (remeshing runs)
    .step000000140.partial/   a set being written (never read)

A set is written into its ``.partial`` directory, every file flushed to disk; when
all ranks have written theirs, rank 0 writes the manifest with the checksums and
renames the directory to its final name (an atomic rename), then removes the sets
older than the two newest. A restart reads the newest set whose manifest is present
and whose files match their checksums; a damaged set is reported and the older one
used.
"""

from __future__ import annotations

import hashlib
import io
import itertools
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
from mpi4py import MPI

#: how many complete sets are kept
KEEP = 2


class CheckpointError(RuntimeError):
    """No usable checkpoint (one line, names the directory)."""


def _write_file(path: Path, data: bytes) -> str:
    """Write ``data`` to ``path``, flushed to disk; its SHA-256."""
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    return hashlib.sha256(data).hexdigest()


def _npz_bytes(**arrays: Any) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover (platforms without directory handles)
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_GROUPS = (("ch", "W_ch"), ("B", "V_B"), ("ns", "W_ns"))


def _subspaces(problem: Any, group: str) -> list[tuple[int, Any, np.ndarray]]:
    """(index, collapsed space, dofs in the group's space) of each field of a group:
    the problem's own collapsed sub-spaces and maps."""
    if group == "ch":
        return [(0, problem.V_phi, problem.map_phi), (1, problem.V_m, problem.map_m)]
    if group == "ns":
        return [(0, problem.V_v, problem.map_v), (1, problem.V_p, problem.map_p)]
    imap, bs = problem.V_B.dofmap.index_map, problem.V_B.dofmap.index_map_bs
    return [(0, problem.V_B, np.arange((imap.size_local + imap.num_ghosts) * bs))]


def _dof_places(problem: Any, group: str, space: str) -> tuple[np.ndarray, np.ndarray]:
    """Where each local dof (unrolled, owned and ghost) of a group's space sits,
    independently of the partition: (sub-space, component) as int rows, and its
    coordinates; computed once per problem (mesh)."""
    cache = problem.__dict__.setdefault("_dof_places", {})
    if group not in cache:
        V = getattr(problem, space)
        size = (V.dofmap.index_map.size_local + V.dofmap.index_map.num_ghosts) * V.dofmap.index_map_bs
        ids = np.zeros((size, 2), dtype=np.int64)
        coords = np.zeros((size, 3))
        for i, Vi, dofs in _subspaces(problem, group):
            bs = Vi.dofmap.index_map_bs
            j = np.arange(dofs.size)
            ids[dofs] = np.column_stack([np.full(j.size, i), j % bs])
            coords[dofs] = Vi.tabulate_dof_coordinates()[j // bs]
        cache[group] = (ids, coords)
    return cache[group]


def _quantisation(problem: Any) -> tuple[list[float], float]:
    """(origin, quantum) of the dof keys: the mesh's lower corner and 1e-9 of its extent
    (keys fit in int32; dofs of one mesh are ≥ 1e-5 of the extent apart)."""
    x = problem.mesh.geometry.x
    comm = problem.comm
    lo_local = x.min(axis=0) if x.size else np.full(3, np.inf)
    hi_local = x.max(axis=0) if x.size else np.full(3, -np.inf)
    lo = [comm.allreduce(float(v), op=MPI.MIN) for v in lo_local]
    hi = [comm.allreduce(float(v), op=MPI.MAX) for v in hi_local]
    return lo, 1e-9 * (max(h - low for h, low in zip(hi, lo)) or 1.0)


def _keys(ids: np.ndarray, coords: np.ndarray, origin: Any, quantum: float, dtype: Any) -> np.ndarray:
    q = np.round((coords - np.asarray(origin)) / quantum)
    return np.ascontiguousarray(np.column_stack([ids, q]).astype(dtype))


def _as_rows(keys: np.ndarray) -> np.ndarray:
    """Key rows as one comparable item each (for sorting and searching)."""
    keys = np.ascontiguousarray(keys)
    return keys.view(np.dtype((np.void, keys.dtype.itemsize * keys.shape[1]))).ravel()


def _match(saved: np.ndarray, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each local key row, its index in ``saved`` and whether one was found; a
    coordinate that rounded to a neighbouring quantum on the other partition (an
    ulp apart) is found by trying the ±1 neighbours of the unmatched rows."""
    rows = _as_rows(saved)
    order = np.argsort(rows)
    sorted_rows = rows[order]

    def lookup(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = _as_rows(keys)
        pos = np.minimum(np.searchsorted(sorted_rows, r), rows.size - 1)
        return order[pos], sorted_rows[pos] == r

    index, ok = lookup(local)
    if not ok.all():
        for offset in itertools.product((-1, 0, 1), repeat=local.shape[1] - 2):
            todo = np.flatnonzero(~ok)
            if todo.size == 0:
                break
            trial = local[todo].copy()
            trial[:, 2:] += np.asarray(offset, dtype=local.dtype)
            idx, hit = lookup(trial)
            index[todo[hit]] = idx[hit]
            ok[todo[hit]] = True
    return index, ok



class CheckpointSet:
    """One checkpoint set (a directory). Two forms of the same levels: per rank
    (``rank*_of_N.npz``, the local arrays: a restart on the same N is exact), and
    portable (``portable_rank*_of_N.npz``, the owned values with partition-independent
    dof keys: a restart on another rank count matches them by key). A restart prefers
    the exact form."""

    def __init__(self, directory: Path, comm: MPI.Comm) -> None:
        self.dir = directory
        self.comm = comm

    def _file(self) -> Path:
        return self.dir / f"rank{self.comm.rank:04d}_of_{self.comm.size:04d}.npz"

    def _portable(self, rank: int, size: int) -> Path:
        return self.dir / f"portable_rank{rank:04d}_of_{size:04d}.npz"

    def save(self, problem: Any, step: int, t: float, meta: dict[str, Any]) -> dict[str, str]:
        """Write this rank's files (and rank 0 the mesh points) into the set's
        directory; ``meta`` (JSON-able: the step controller's state) is stored with
        the levels. Returns ``{file name: SHA-256}`` of the files written here."""
        arrays = {}
        portable = {}
        origin, quantum = _quantisation(problem)
        for group, space in _GROUPS:
            levels = getattr(problem, group)
            V = getattr(problem, space)
            n_owned = V.dofmap.index_map.size_local * V.dofmap.index_map_bs
            ids, coords = _dof_places(problem, group, space)
            portable[f"keys_{group}"] = _keys(ids[:n_owned], coords[:n_owned], origin, quantum, np.int32)
            for key in ("n", "nm1"):
                arrays[f"{group}_{key}"] = levels[key].x.array
                portable[f"{group}_{key}"] = levels[key].x.array[:n_owned]
        meta = {"step": step, "t": t, "dt_prev": problem.dt_prev, "mass_target": problem.mass_target,
                "conformation": problem.state.physics.conformation,
                **meta, "key_origin": origin, "key_quantum": quantum}  # fmt: skip
        written = {}
        points = problem.mesh_points
        if points is not None and self.comm.rank == 0:
            # the interface points the current mesh was built from (diffuse_fsi.remesh)
            buf = io.BytesIO()
            np.save(buf, points)
            written["mesh_points.npy"] = _write_file(self.dir / "mesh_points.npy", buf.getvalue())
        for target, data in ((self._file(), arrays), (self._portable(self.comm.rank, self.comm.size), portable)):
            written[target.name] = _write_file(target, _npz_bytes(meta=json.dumps(meta), **data))
        return written

    def load_points(self) -> np.ndarray | None:
        """The interface points of the checkpointed mesh (None: the case's own mesh)."""
        path = self.dir / "mesh_points.npy"
        return np.load(path) if path.exists() else None

    @staticmethod
    def _step_of(path: Path) -> int:
        with np.load(path) as data:
            return int(json.loads(str(data["meta"]))["step"])

    def _candidates(self) -> list[tuple[int, int, str]]:
        """(step, preference, kind) of every complete checkpoint set in the directory."""
        out = []
        exact = [self.dir / f"rank{r:04d}_of_{self.comm.size:04d}.npz" for r in range(self.comm.size)]
        if all(p.exists() for p in exact):
            out.append((min(self._step_of(p) for p in exact), 1, f"exact:{self.comm.size}"))
        sizes = {int(p.stem.split("_of_")[1]) for p in self.dir.glob("portable_rank*_of_*.npz")}
        for size in sizes:
            files = [self._portable(r, size) for r in range(size)]
            if all(p.exists() for p in files):
                steps = {self._step_of(p) for p in files}
                if len(steps) == 1:  # (a set interrupted while written is not used)
                    out.append((steps.pop(), 0, f"portable:{size}"))
        return out

    def load(self, problem: Any) -> dict[str, Any]:
        """Read the levels into ``problem``; the stored meta (step, t, controller state)."""
        choice = max(self._candidates(), default=None) if self.comm.rank == 0 else None
        choice = self.comm.bcast(choice, root=0)
        if choice is None:
            raise CheckpointError(f"no checkpoint files in {self.dir}")
        kind, size = choice[2].split(":")
        self._check_variable(problem, self._file() if kind == "exact" else self._portable(0, int(size)))
        if kind == "exact":
            meta = self._load_exact(problem)
        else:
            meta = self._load_portable(problem, int(size))
        problem.dt_prev = meta["dt_prev"]
        problem.mass_target = meta["mass_target"]
        return meta

    def _check_variable(self, problem: Any, path: Path) -> None:
        """Refuse a checkpoint of the other variable of (m5): B, or its square root b
        (``physics.conformation``; checkpoints of older versions do not say)."""
        with np.load(path) as data:
            saved = json.loads(str(data["meta"])).get("conformation")
        wanted = problem.state.physics.conformation
        if saved is not None and saved != wanted:
            raise CheckpointError(
                f"physics.conformation: the checkpoint in {self.dir} holds {saved!r}, the case asks for "
                f"{wanted!r}; a restart cannot change the variable of (m5)"
            )

    def _mismatch(self, what: str) -> CheckpointError:
        return CheckpointError(
            f"checkpoint in {self.dir} does not match this mesh ({what}): was the case changed, "
            "or was the checkpoint written by a version that meshed differently?"
        )

    def _load_exact(self, problem: Any) -> dict[str, Any]:
        data = np.load(self._file())
        for group, _ in _GROUPS:
            levels = getattr(problem, group)
            for key in ("n", "nm1"):
                arr = data[f"{group}_{key}"]
                if arr.shape != levels[key].x.array.shape:
                    raise self._mismatch(
                        f"{group} level {key}: {arr.shape[0]} values, the mesh has {levels[key].x.array.shape[0]}"
                    )
                levels[key].x.array[:] = arr
        return json.loads(str(data["meta"]))

    def _load_portable(self, problem: Any, size: int) -> dict[str, Any]:
        """Values written on ``size`` ranks, matched to this partition by dof key."""
        files = [np.load(self._portable(r, size)) for r in range(size)]
        meta = json.loads(str(files[0]["meta"]))
        if "key_quantum" in meta:
            origin, quantum = meta["key_origin"], meta["key_quantum"]
        else:  # the first portable checkpoints: origin 0, 1e-10 of the extent, int64
            origin, quantum = [0.0, 0.0, 0.0], 0.1 * _quantisation(problem)[1]
        for group, space in _GROUPS:
            levels = getattr(problem, group)
            saved = np.concatenate([f[f"keys_{group}"] for f in files])
            ids, coords = _dof_places(problem, group, space)
            found, ok = _match(saved, _keys(ids, coords, origin, quantum, saved.dtype))
            missing = int(self.comm.allreduce(int(np.count_nonzero(~ok)), op=MPI.SUM))
            imap = getattr(problem, space).dofmap.index_map
            n_global = imap.size_global * getattr(problem, space).dofmap.index_map_bs
            if missing or saved.shape[0] != n_global:
                raise self._mismatch(f"{group}: {saved.shape[0]} values saved, {n_global} dofs here, {missing} unmatched")
            for key in ("n", "nm1"):
                values = np.concatenate([f[f"{group}_{key}"] for f in files])
                levels[key].x.array[:] = values[found]
        return meta


class CheckpointStore:
    """The checkpoint sets of a run directory (see the module docstring)."""

    def __init__(self, root: Path, comm: MPI.Comm) -> None:
        self.root = Path(root)
        self.comm = comm

    def sets(self) -> list[Path]:
        """The complete (renamed) sets, newest first."""
        if not self.root.is_dir():
            return []
        found = [p for p in self.root.glob("step*") if p.is_dir() and p.name[4:].isdigit()]
        return sorted(found, key=lambda p: int(p.name[4:]), reverse=True)

    def save(self, problem: Any, step: int, t: float, meta: dict[str, Any]) -> Path:
        """Write the set of ``step`` (collective); the final directory."""
        final = self.root / f"step{step:09d}"
        partial = self.root / f".step{step:09d}.partial"
        root = self.comm.rank == 0
        if root:
            self.root.mkdir(parents=True, exist_ok=True)
            if partial.exists():
                shutil.rmtree(partial)
            partial.mkdir()
        self.comm.Barrier()
        written = CheckpointSet(partial, self.comm).save(problem, step, t, meta)
        every = self.comm.gather(written, root=0)
        if root:
            files = {name: sha for part in every for name, sha in part.items()}
            manifest = {"step": step, "t": t, "ranks": self.comm.size, "files": files}
            _write_file(partial / "manifest.json", json.dumps(manifest, indent=1).encode())
            _fsync_dir(partial)
            if final.exists():  # the same step again (the last checkpoint of a run on its cadence)
                shutil.rmtree(final)
            os.replace(partial, final)
            _fsync_dir(self.root)
            for old in self.sets()[KEEP:]:
                shutil.rmtree(old, ignore_errors=True)
            for stale in self.root.glob(".step*.partial"):
                shutil.rmtree(stale, ignore_errors=True)
        self.comm.Barrier()
        return final

    @staticmethod
    def damage(path: Path) -> str | None:
        """Why the set at ``path`` cannot be used (None: complete, checksums match)."""
        manifest = path / "manifest.json"
        try:
            files = json.loads(manifest.read_text())["files"]
        except FileNotFoundError:
            return "no manifest"
        except (ValueError, KeyError) as exc:
            return f"unreadable manifest ({exc})"
        for name, sha in files.items():
            f = path / name
            if not f.exists():
                return f"{name} missing"
            if _sha256(f) != sha:
                return f"{name} does not match its checksum"
        if not CheckpointSet(path, MPI.COMM_SELF)._candidates():
            return "no complete set of rank files"
        return None

    def select(self) -> Path:
        """The newest usable set (collective). A damaged newer set is reported on
        stderr and skipped; none usable: :class:`CheckpointError`. A checkpoint of the
        earlier flat layout (rank files directly in ``checkpoint/``, no checksums) is
        used when no set exists."""
        choice, notes = None, []
        if self.comm.rank == 0:
            for path in self.sets():
                why = self.damage(path)
                if why is None:
                    choice = str(path)
                    break
                notes.append(f"{path.name}: {why}")
            if choice is None and not self.sets() and CheckpointSet(self.root, MPI.COMM_SELF)._candidates():
                choice = str(self.root)
            for note in notes:
                if choice is not None:
                    print(f"diffuse-fsi: warning: checkpoint {note}; using {Path(choice).name}", file=sys.stderr)
        choice, notes = self.comm.bcast((choice, notes), root=0)
        if choice is None:
            detail = f" ({'; '.join(notes)})" if notes else ""
            raise CheckpointError(f"no valid checkpoint in {self.root}{detail}")
        return Path(choice)
