"""Shared pytest fixtures and the ``skip_in_parallel`` marker (run on 1 and 2 MPI ranks)."""

import femseg  # noqa: F401  (first: pins BLAS/OpenMP to one thread before NumPy loads)
import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import gc
import shutil
import tempfile
from pathlib import Path

import pytest
from mpi4py import MPI
from petsc4py import PETSc


def pytest_collection_modifyitems(config, items):
    """Skip tests marked ``skip_in_parallel`` when running on more than one rank."""
    if MPI.COMM_WORLD.size == 1:
        return
    for item in items:
        marker = item.get_closest_marker("skip_in_parallel")
        if marker is not None:
            why = marker.kwargs.get("reason") or (marker.args[0] if marker.args else "one rank")
            item.add_marker(pytest.mark.skip(reason=f"serial by nature: {why}"))


@pytest.fixture(autouse=True)
def _collect_and_sync():
    """Free DOLFINx/PETSc objects and synchronise ranks after every test.

    petsc4py defers the destruction of parallel objects found by the garbage collector;
    ``garbage_cleanup(COMM_WORLD)`` destroys those created on the world communicator. Objects
    created on a mesh's own communicator are reached only by ``garbage_cleanup(mesh.comm)``
    (:func:`femseg.communicators.petsc_garbage_cleanup`): tests destroy such PETSc objects
    explicitly (``.copy()``, ``fem.petsc.assemble_*`` results), as femseg's solvers do.
    """
    yield
    gc.collect()
    PETSc.garbage_cleanup(MPI.COMM_WORLD)
    MPI.COMM_WORLD.barrier()


@pytest.fixture
def comm():
    """The world communicator."""
    return MPI.COMM_WORLD


@pytest.fixture
def mpi_tmp_path():
    """A fresh temporary directory shared by all ranks (rank 0 creates and removes it)."""
    world = MPI.COMM_WORLD
    path = tempfile.mkdtemp(prefix="femseg-") if world.rank == 0 else None
    path = Path(world.bcast(path, root=0))
    yield path
    world.barrier()
    if world.rank == 0:
        shutil.rmtree(path, ignore_errors=True)
