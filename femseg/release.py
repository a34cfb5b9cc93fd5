"""Destruction of PETSc objects that is safe when the garbage collector drops their owner.

Destroying a parallel PETSc object is collective: ``KSPDestroy`` of an LU preconditioner on 2 ranks
calls MUMPS (``JOB = -2``), which duplicates a communicator. Python's cyclic garbage collector runs
when a rank's allocation count crosses a threshold, so an owner in a reference cycle is collected at
different points of the program on different ranks. A destructor that destroys right away then
enters a collective that the other ranks never join at that point: measured on 2 ranks, rank 0 in
``KSPDestroy`` -> ``MatDestroy_MUMPS`` -> ``MPI_Comm_dup`` from a finaliser run by a collection
inside UFL, rank 1 in the broadcast of DOLFINx's JIT; the process hung until killed.

:func:`release_when_dropped` therefore defers: when the owner is dropped, its objects are queued
under a key that is the same on every rank (the registration count of the communicator's group:
owners are created by collective code, in the same order on every rank). :func:`release_pending`
destroys, collectively, the queued objects whose key every rank of the communicator has queued, in
key order. It runs at every registration (collective by construction), so the queue stays short;
tests also call it after each test. It checks that every rank has registered the same number of
owners on the group (else a key would name different objects on different ranks) and raises.
Objects on a one-rank communicator are destroyed at once.
An explicit :meth:`Release.now` (collective, called on every rank) destroys at once as well.

Left to petsc4py instead, a dropped parallel object goes to a deferred list on its communicator
that only ``PETSc.garbage_cleanup(comm)`` empties, and nothing can call that once the mesh that
owned the communicator is gone (:mod:`femseg.communicators`, mechanism 2).
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np
from mpi4py import MPI

__all__ = ["Release", "destroy_petsc_objects", "release_pending", "release_when_dropped"]

_registered: dict[tuple[int, ...], int] = {}  # owners registered per group (the next key)
_pending: dict[tuple[int, ...], dict[int, tuple[Any, ...]]] = {}
_NONE = np.iinfo(np.int64).max  # "no key queued" in the reductions of release_pending


def destroy_petsc_objects(*objects: Any) -> None:
    """Destroy PETSc objects; a list argument is emptied, ``None`` entries are skipped."""
    for obj in objects:
        if isinstance(obj, list):
            while obj:
                obj.pop().destroy()
        elif obj is not None:
            obj.destroy()


def _group_key(comm: MPI.Comm) -> tuple[int, ...]:
    """The world ranks of ``comm``'s group: equal on its ranks, for any duplicate of it."""
    group, world = comm.Get_group(), MPI.COMM_WORLD.Get_group()
    try:
        return tuple(MPI.Group.Translate_ranks(group, list(range(group.Get_size())), world))
    finally:
        group.Free()
        world.Free()


class Release:
    """The PETSc objects of one owner: destroyed now (collective) or queued when it is dropped."""

    def __init__(self, owner: object, comm: MPI.Comm, objects: tuple[Any, ...]) -> None:
        self._objects = objects
        self._group = _group_key(comm) if comm.Get_size() > 1 else None
        if self._group is not None:
            release_pending(comm, group=self._group)
            self._key = _registered.get(self._group, 0)
            _registered[self._group] = self._key + 1
        self._finalizer = weakref.finalize(owner, self._queue)
        self._finalizer.atexit = False  # PETSc's own finalisation frees what is left at exit

    def now(self) -> None:
        """Destroy the objects at once (collective on the owner's communicator)."""
        if self._finalizer.detach() is not None:
            destroy_petsc_objects(*self._objects)

    def _queue(self) -> None:
        if self._group is None:
            destroy_petsc_objects(*self._objects)
        else:
            _pending.setdefault(self._group, {})[self._key] = self._objects


def release_when_dropped(owner: object, comm: MPI.Comm, *objects: Any) -> Release:
    """Register ``objects`` (PETSc objects or lists of them) to be freed with ``owner``.

    Collective on ``comm`` (the communicator the objects live on). Returns the handle whose
    :meth:`Release.now` destroys them explicitly.
    """
    return Release(owner, comm, objects)


def release_pending(comm: MPI.Comm, *, group: tuple[int, ...] | None = None) -> int:
    """Destroy the queued objects of ``comm``'s group that every one of its ranks has queued.

    Collective on ``comm``. Returns the number of owners released.
    """
    if comm.Get_size() == 1:
        return 0
    group = _group_key(comm) if group is None else group
    queued = _pending.get(group, {})
    keys = np.fromiter(queued, dtype=np.int64, count=len(queued))
    # Buffer collectives only: a pickle-based one (allgather) attaches mpi4py's lock table to a
    # mesh communicator, and mpi4py 4.1 leaves its global lock held when such a communicator is
    # freed while a Python exception is being raised (every later pickle collective hangs).
    count = _registered.get(group, 0)
    span = np.array([keys.min(), -keys.max()] if keys.size else [_NONE, _NONE], dtype=np.int64)
    span = np.append(span, [count, -count])
    comm.Allreduce(MPI.IN_PLACE, span, op=MPI.MIN)
    if span[2] != -span[3]:  # a key would name different owners on different ranks
        raise RuntimeError(
            f"femseg.release: the ranks of communicator group {group} registered between "
            f"{span[2]} and {-span[3]} PETSc owners (registration must be collective)")
    lo, hi = int(span[0]), -int(span[1])
    if lo > hi:
        return 0
    held = np.zeros(hi - lo + 1, dtype=np.int32)
    inside = keys[(keys >= lo) & (keys <= hi)]
    held[inside - lo] = 1
    comm.Allreduce(MPI.IN_PLACE, held, op=MPI.MIN)
    ready = lo + np.flatnonzero(held)
    for key in ready.tolist():
        destroy_petsc_objects(*queued.pop(key))
    return int(ready.size)
