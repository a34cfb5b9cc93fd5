"""MPI communicator hygiene for long parallel processes (many meshes, forms and solvers).

MPICH gives a process 2048 communicators. Every DOLFINx mesh duplicates its communicator (for the
mesh, topology, geometry and index maps), so a mesh that is never freed costs communicators for
the rest of the process; a remeshing run or a test session creates hundreds of meshes.

Two mechanisms keep communicators alive, both measured on 2 ranks (``tests/test_communicators.py``):

1. CPython 3.13 before the fix of gh-127750 (3.13.0 here, the pyenv build the bootstrap picks):
   ``functools.singledispatchmethod`` caches the bound method of every instance in a
   ``WeakKeyDictionary`` whose value (a closure over the instance) keeps the key alive, so no
   instance that ever called such a method is freed. UFL's DAG traversers are such instances
   (``ufl.algorithms.apply_derivatives.DerivativeRuleDispatcher``, run by ``ufl.lhs``/``ufl.rhs``/
   ``ufl.system``, ``expand_derivatives`` and form compilation on a JIT cache miss); each
   keeps its memo of UFL expressions, hence the Arguments, FunctionSpaces and the DOLFINx mesh
   they belong to, forever. Measured on 2 ranks: a tumbler problem built, stepped and dropped
   cost 20 communicators on the precomputed path and 21 on the whole-form path (about 100
   problems to exhaustion); none on Python 3.12.1 or with :func:`patch_singledispatchmethod_cache`.
   Importing :mod:`femseg.linear` applies the patch (so every species system has it).
2. petsc4py defers the destruction of a parallel PETSc object dropped without ``destroy()`` into a
   garbage list kept on its communicator, emptied only by ``PETSc.garbage_cleanup(comm)``. An
   object created on a DOLFINx mesh communicator (``dolfinx.fem.petsc.create_matrix``,
   ``assemble_vector``, ``PETSc.Mat().create(mesh.comm)``, ...) therefore pins PETSc's inner
   duplicate of that communicator once the mesh is gone: one or two communicators per mesh
   (measured), for good
   (``PETSc.garbage_cleanup(MPI.COMM_WORLD)`` does not reach it). Destroy such objects explicitly
   (femseg's solvers do, :func:`femseg.linear.destroy_petsc_objects`), or call
   :func:`petsc_garbage_cleanup` with the mesh communicator before the mesh is dropped.
"""

from __future__ import annotations

# No MPI, DOLFINx or PETSc import at module level: ``patch_singledispatchmethod_cache`` is meant
# to be applied as early as ``import femseg`` at no cost.

import functools
import gc
import weakref
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mpi4py import MPI

__all__ = ["free_communicators", "patch_singledispatchmethod_cache", "petsc_garbage_cleanup"]


def _cache_keeps_instances() -> bool:
    """True if a ``singledispatchmethod`` keeps an instance alive after its last reference."""

    class _Probe:
        @functools.singledispatchmethod
        def method(self, arg: object) -> object:
            return arg

    probe = _Probe()
    probe.method(0)
    ref = weakref.ref(probe)
    del probe  # no reference cycle: freed at once unless the method cache holds it
    alive = ref() is not None
    vars(_Probe)["method"]._method_cache = None  # release the probe itself
    return alive


def patch_singledispatchmethod_cache() -> bool:
    """Stop ``functools.singledispatchmethod`` from keeping its instances alive (gh-127750).

    On interpreters whose cache keeps instances alive (tested, not assumed from the version) the
    descriptor's cache is switched off on every access, which is the behaviour of Python 3.12:
    each access builds its small dispatch closure again (measured: 44 instead of 42 ms of CPU to
    build and step a small species system), and equal-comparing instances no longer share a
    cached method (the other half of gh-127750). Entries cached before the patch are released on
    the next access. Elsewhere nothing is changed. Idempotent; safe to call at import time.

    Returns:
        True if the patch is in effect, False if the interpreter does not need it.

    Raises:
        RuntimeError: if the interpreter leaks and the patch does not stop it (an unknown
            ``singledispatchmethod`` implementation).
    """
    get = functools.singledispatchmethod.__get__
    if getattr(get, "_femseg_uncached", False):
        return True
    if not _cache_keeps_instances():
        return False

    @functools.wraps(get)
    def uncached_get(self, obj, cls=None):
        self._method_cache = None  # the leaking implementation skips its cache when None
        return get(self, obj, cls)

    uncached_get._femseg_uncached = True
    functools.singledispatchmethod.__get__ = uncached_get
    if _cache_keeps_instances():
        functools.singledispatchmethod.__get__ = get
        raise RuntimeError("functools.singledispatchmethod keeps instances alive and the femseg "
                           "patch does not stop it: use Python 3.12 or a fixed 3.13 release")
    return True


def free_communicators(comm: MPI.Comm | None = None, *, limit: int = 4096) -> int:
    """Number of communicators this process can still create (at start-up 2046 with MPICH 5).

    Duplicates ``comm`` until MPI refuses (or ``limit`` is reached), then frees the duplicates.
    MPICH's communicator (context id) pool is per process, so the default ``MPI.COMM_SELF``
    measures it locally, without communication, in about 0.03 s at MPICH's limit; with a
    parallel ``comm`` the call is collective and gives the smallest count over its ranks.
    MPICH creates one sub-communicator at the first reduction on a communicator (kept until it is
    freed): compare counts taken after one.

    Args:
        comm: communicator to duplicate (default ``MPI.COMM_SELF``).
        limit: stop after this many duplicates (MPI implementations with a large pool).
    """
    import dolfinx_solver  # noqa: F401  (must precede mpi4py's first use here)
    from mpi4py import MPI

    comm = MPI.COMM_SELF if comm is None else comm
    handler = comm.Get_errhandler()
    comm.Set_errhandler(MPI.ERRORS_RETURN)
    duplicates = []
    try:
        while len(duplicates) < limit:
            try:
                duplicates.append(comm.Dup())
            except MPI.Exception:
                break
    finally:
        for dup in duplicates:
            dup.Free()
        comm.Set_errhandler(handler)
    return len(duplicates)


def petsc_garbage_cleanup(*comms: MPI.Comm) -> None:
    """Collect Python garbage, then destroy PETSc's deferred objects on ``comms`` and the world.

    Collective on every communicator given. Call it with a mesh's communicator after dropping
    PETSc objects built on that mesh and before dropping the mesh itself (see the module
    docstring, mechanism 2).
    """
    import dolfinx_solver  # noqa: F401  (must precede petsc4py)
    from mpi4py import MPI
    from petsc4py import PETSc

    gc.collect()
    for comm in (*comms, MPI.COMM_WORLD):
        PETSc.garbage_cleanup(comm)
