"""PETSc objects of a dropped owner are destroyed collectively, never from one rank's collection.

The garbage collector runs at different points on different ranks; a destructor that destroyed a
parallel KSP at once entered a collective the other rank never joined there (measured: a 2-rank
test session hung in ``KSPDestroy`` -> MUMPS). These tests drop an owner on one rank only.
"""

import femseg  # noqa: F401  (first: one BLAS thread)
import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import gc

import pytest
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI

from femseg.linear import LinearSolver
from femseg import release
from femseg.release import release_pending


@pytest.fixture
def collector_off():
    """Collections only where the test asks for them."""
    gc.disable()
    yield
    gc.enable()


def _solver(comm: MPI.Comm) -> LinearSolver:
    """A small mass-matrix solve, owned in a reference cycle (freed only by a collection)."""
    msh = mesh.create_unit_interval(comm, 16)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    solver = LinearSolver(u * v * ufl.dx, v * ufl.dx)
    solver.cycle = solver
    return solver


def _drop_on(ranks: set[int], comm: MPI.Comm, holder: dict, name: str) -> None:
    """Drop ``holder[name]`` (if still held) and collect on ``ranks`` only."""
    if comm.rank in ranks:
        holder.pop(name, None)
        gc.collect()
    comm.barrier()


def test_one_rank_collecting_destroys_nothing_until_every_rank_has(collector_off):
    comm = MPI.COMM_WORLD
    holder = {"s": _solver(comm)}
    ksp = holder["s"].ksp
    _drop_on({0}, comm, holder, "s")
    if comm.size == 1:
        assert ksp.handle == 0  # one rank: destroyed by the collection itself
        return
    assert ksp.handle != 0  # rank 0 queued it; rank 1 still owns it
    assert release_pending(comm) == 0  # nobody destroys what one rank still holds
    assert ksp.handle != 0
    _drop_on(set(range(comm.size)), comm, holder, "s")
    assert release_pending(comm) == 1
    assert ksp.handle == 0


def test_owners_dropped_in_different_orders_are_released_together(collector_off):
    comm = MPI.COMM_WORLD
    holder = {"a": _solver(comm), "b": _solver(comm)}
    ksps = holder["a"].ksp, holder["b"].ksp
    first, second = ("a", "b") if comm.rank == 0 else ("b", "a")
    _drop_on(set(range(comm.size)), comm, holder, first)
    if comm.size > 1:
        assert release_pending(comm) == 0  # a on rank 0, b on rank 1: no common owner yet
        assert all(k.handle != 0 for k in ksps)
    _drop_on(set(range(comm.size)), comm, holder, second)
    release_pending(comm)
    assert all(k.handle == 0 for k in ksps)


def test_explicit_destroy_is_immediate_and_not_repeated(collector_off):
    comm = MPI.COMM_WORLD
    solver = _solver(comm)
    ksp = solver.ksp
    solver.destroy()
    assert ksp.handle == 0
    del solver
    gc.collect()
    assert release_pending(comm) == 0  # the finaliser was detached: nothing queued


def test_unequal_registrations_are_refused_on_every_rank(collector_off):
    """If the ranks' registration counts differ, keys would name different owners on different
    ranks: release_pending raises on every rank instead of destroying mismatched objects."""
    comm = MPI.COMM_WORLD
    if comm.size == 1:
        pytest.skip("one rank cannot disagree with itself: runs in the 2-rank suite of make test")
    group = release._group_key(comm)
    saved = release._registered.get(group, 0)
    if comm.rank == 0:
        release._registered[group] = saved + 1
    try:
        with pytest.raises(RuntimeError, match="registration must be collective"):
            release_pending(comm)
    finally:
        release._registered[group] = saved
