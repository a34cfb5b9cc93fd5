"""Rank-independent checkpoints of P1 state arrays in NumPy ``.npz`` files.

A checkpoint holds named per-dof arrays (e.g. the concentration levels ``C_old``, ``C_older`` of
:class:`femseg.species.SpeciesSystem`, shape ``(n_local_dofs, k)``) plus a JSON-able metadata
dict (time, step, controller state, a hash of the configuration). adios4dolfinx is not usable in
this environment (no ``adios2`` Python module), so the format is plain ``.npz``.

Ordering: dofs are keyed by the *original input index* of the mesh node they sit on
(``mesh.geometry.input_global_indices``, the gmsh node order), reached through the geometry
dofmap. That key does not depend on the partition, so a checkpoint written on 2 ranks can be
resumed on 1 rank and vice versa, provided the mesh is regenerated identically (gmsh is
deterministic on rank 0). Only P1 spaces on affine (degree-1 geometry) meshes are supported.

Rank 0 gathers the owned values, sorts them by key and writes ``<name>.npz`` atomically (a
temporary file in the same directory, then :func:`os.replace`), so a killed run never leaves a
half-written checkpoint. Every rank reads the whole file on load and picks its own (owned and
ghost) dofs, so no ghost update is needed.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
from dolfinx import fem
from mpi4py import MPI

from femseg.errors import FemsegError
from femseg.output import atomic_write_bytes

__all__ = ["DofKeys", "latest_checkpoint", "load_checkpoint", "read_checkpoint_meta",
           "save_checkpoint"]

_META = "__meta__"


class DofKeys:
    """Partition-independent keys (input node indices) of the local dofs of a P1 space.

    Args:
        V: a scalar P1 Lagrange space on a mesh with degree-1 geometry.

    Attributes:
        keys: (n_local_dofs,) int64 keys of owned and ghost dofs.
        n_owned: number of owned dofs.
        comm: the mesh communicator.
    """

    def __init__(self, V: fem.FunctionSpace) -> None:
        mesh = V.mesh
        element = V.element.basix_element
        if element.degree != 1 or V.dofmap.bs != 1 or mesh.geometry.cmaps[0].degree != 1:
            raise FemsegError("checkpoint", "unsupported space", "scalar P1 on an affine mesh")
        tdim = mesh.topology.dim
        num_cells = mesh.topology.index_map(tdim).size_local
        num_cells += mesh.topology.index_map(tdim).num_ghosts
        index_map = V.dofmap.index_map
        n_local = index_map.size_local + index_map.num_ghosts
        dofs = V.dofmap.list[:num_cells].ravel()
        nodes = mesh.geometry.dofmaps[0][:num_cells].ravel()
        keys = np.full(n_local, -1, dtype=np.int64)
        keys[dofs] = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)[nodes]
        if np.any(keys < 0):
            raise FemsegError("checkpoint", "a dof without a mesh node", "P1 on an affine mesh")
        self.keys = keys
        self.n_owned = index_map.size_local
        self.comm = mesh.comm


def _atomic_save(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def save_checkpoint(
    path: str | Path, keys: DofKeys, arrays: dict[str, np.ndarray], meta: dict[str, Any]
) -> Path:
    """Write a checkpoint (collective on ``keys.comm``; rank 0 writes).

    Args:
        path: target file (``.npz``).
        keys: dof keys of the space the arrays live on.
        arrays: name -> array of shape ``(n_local_dofs,)`` or ``(n_local_dofs, k)``.
        meta: JSON-able metadata (time, step, config hash, ...).

    Returns:
        The path written.
    """
    path = Path(path)
    comm = keys.comm
    own_keys = comm.gather(keys.keys[: keys.n_owned], root=0)
    gathered = {
        name: comm.gather(np.asarray(a)[: keys.n_owned], root=0) for name, a in arrays.items()
    }
    if comm.rank == 0:
        all_keys = np.concatenate(own_keys)
        order = np.argsort(all_keys, kind="stable")
        out = {"keys": all_keys[order]}
        for name, parts in gathered.items():
            out[name] = np.concatenate(parts, axis=0)[order]
        out[_META] = np.array(json.dumps(meta, allow_nan=False))
        _atomic_save(path, out)
    comm.barrier()
    return path


def load_checkpoint(path: str | Path, keys: DofKeys) -> tuple[dict[str, np.ndarray], dict]:
    """Read a checkpoint written by :func:`save_checkpoint`, on any number of ranks.

    Args:
        path: the ``.npz`` file.
        keys: dof keys of the (identically regenerated) space on this partition.

    Returns:
        ``(arrays, meta)`` with arrays of shape ``(n_local_dofs, ...)`` (owned and ghost dofs).

    Raises:
        FemsegError: unreadable file, or a mesh whose nodes do not match the checkpoint.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            stored = {name: data[name] for name in data.files}
    except (OSError, ValueError) as err:
        raise FemsegError("resume", f"cannot read checkpoint {str(path)!r}: {err}") from None
    file_keys = stored.pop("keys")
    meta = json.loads(str(stored.pop(_META)))
    position = np.searchsorted(file_keys, keys.keys)
    position = np.clip(position, 0, max(file_keys.size - 1, 0))
    ok = file_keys.size > 0 and bool(np.all(file_keys[position] == keys.keys))
    if not keys.comm.allreduce(ok, op=MPI.LAND):
        raise FemsegError("resume", f"checkpoint {str(path)!r} was written on a different mesh",
                          "the mesh settings of the interrupted run")
    return {name: a[position] for name, a in stored.items()}, meta


def read_checkpoint_meta(path: str | Path, *, comm: MPI.Comm) -> dict[str, Any]:
    """The metadata of a checkpoint only (rank 0 reads, all ranks receive it).

    A resume reads it first: it names the mesh generation the arrays live on, which must be
    rebuilt before :func:`load_checkpoint` can match the dof keys.
    """
    meta, message = None, None
    if comm.rank == 0:
        try:
            with np.load(Path(path), allow_pickle=False) as data:
                meta = json.loads(str(data[_META]))
        except (OSError, ValueError, KeyError) as err:
            message = f"cannot read checkpoint {str(path)!r}: {err}"
    meta, message = comm.bcast((meta, message), root=0)
    if message is not None:
        raise FemsegError("resume", message)
    return meta


def latest_checkpoint(directory: str | Path, *, comm: MPI.Comm) -> Path | None:
    """The newest ``step_*.npz`` in ``directory`` (by step number), or ``None`` (rank 0 decides)."""
    found = None
    if comm.rank == 0:
        files = sorted(Path(directory).glob("step_*.npz"), key=lambda p: int(p.stem[5:]))
        found = str(files[-1]) if files else None
    found = comm.bcast(found, root=0)
    return None if found is None else Path(found)
