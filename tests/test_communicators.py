"""MPI communicators in a long process: hundreds of problems built, stepped and dropped.

A communicator lost per problem ends a parallel run after 2048 / (loss per problem) problems
("Too many communicators" in MPICH); before the fix a tumbler problem lost 20 on 2 ranks (mesh
kept alive by the CPython 3.13.0 ``singledispatchmethod`` cache, see
:mod:`femseg.communicators`). Here, on 1 and 2 ranks, in one process:

* the counter itself: ``free_communicators`` sees exactly the duplicates a test holds;
* a UFL derivative expansion (``ufl.lhs``/``ufl.rhs``/``expand_derivatives``) does not keep its
  mesh alive;
* a PETSc object left to petsc4py on a mesh communicator costs nothing once
  ``petsc_garbage_cleanup(mesh.comm)`` runs before the mesh goes (and, on 2 ranks, is lost for
  good without it: the behaviour the module documents);
* 300 tumbler-like systems (new mesh, P2 stream-function velocity, layer indicator, SUPG along the
  bulk velocity, precomputed segregation maps on both sides of the step), each stepped twice, and
  200 remesh cycles (new mesh and spaces, a harmonic-extension solver built through
  ``ufl.system``, a Crank–Nicolson species system (whole-form or split assembly), the state
  moved from the previous mesh by non-matching interpolation) leave the number of free
  communicators where it started once garbage is collected, and never let it fall by more than
  ``PENDING`` (objects in reference cycles awaiting Python's collector) on the way.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import gc
import weakref

import numpy as np
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from dolfinx.fem import petsc as fem_petsc
from mpi4py import MPI

from femseg import communicators
from femseg.communicators import free_communicators, petsc_garbage_cleanup
from femseg.domain import rectangle_domain
from femseg.forms.transport import TransportTerms
from femseg.kinematics.base import StreamFunctionFlow
from femseg.linear import LinearSolver
from femseg.species import PicardOptions, SpeciesSystem

SYSTEMS = 300  # tumbler-like species systems
REMESHES = 200  # remesh cycles
# Communicators allowed in use mid-loop: meshes in reference cycles wait for Python's cyclic
# collector (measured, steady over the loop: 15 (1 rank) / 17 (2 ranks) with these systems, 7 / 9
# in the remesh loop, 9 with 2-rank tumbler problems). A leak of one communicator per problem
# fails the check at 100 problems; the old leak (20 per problem) the first check.
PENDING = 60
CHECK_EVERY = 50
S = np.array([[0.0, 0.6, 1.0], [-0.6, 0.0, 0.5], [-1.0, -0.5, 0.0]])


def _free(comm) -> int:
    """Free communicators of the poorest rank (each rank counts its own pool)."""
    comm.allreduce(0, op=MPI.MIN)  # MPICH makes a sub-communicator at a first reduction, once
    return comm.allreduce(free_communicators(), op=MPI.MIN)


def _settled(comm) -> int:
    petsc_garbage_cleanup()
    return _free(comm)


def _in_use(comm, start: int, k: int) -> None:
    lost = start - _free(comm)
    assert lost <= PENDING, f"{lost} communicators in use after {k} problems"


def test_counter_sees_every_duplicate(comm):
    start = free_communicators()
    held = [comm.Dup() for _ in range(7)]
    assert free_communicators() == start - 7
    assert free_communicators(comm) == start - 7  # collective count over the ranks
    for dup in held:
        dup.Free()
    assert free_communicators() == start
    assert free_communicators(limit=5) == 5


def test_derivative_expansion_frees_the_mesh(comm):
    """CPython 3.13.0's singledispatchmethod cache kept every UFL rule dispatcher (and mesh)."""
    assert not communicators._cache_keeps_instances()  # patched on import of femseg.linear
    msh = dmesh.create_unit_square(comm, 2, 2)
    V = fem.functionspace(msh, ("Lagrange", 1))
    f = fem.Function(V)
    v = ufl.TestFunction(V)
    expanded = ufl.algorithms.expand_derivatives(ufl.derivative(f**2 * v * ufl.dx, f))
    lhs = ufl.lhs((ufl.TrialFunction(V) - f) * v * ufl.dx)
    assert expanded.arguments() and lhs.arguments()
    ref = weakref.ref(msh)
    del msh, V, f, v, expanded, lhs
    gc.collect()
    assert ref() is None


def test_petsc_garbage_on_a_mesh_communicator(comm):
    def dropped_matrix(*, cleanup: bool) -> None:
        msh = dmesh.create_unit_square(comm, 2, 2)
        V = fem.functionspace(msh, ("Lagrange", 1))
        a = fem.form(ufl.TrialFunction(V) * ufl.TestFunction(V) * ufl.dx)
        A = fem_petsc.assemble_matrix(a)  # left to petsc4py, never destroyed
        A.assemble()
        del A
        if cleanup:
            petsc_garbage_cleanup(msh.comm)

    dropped_matrix(cleanup=True)  # compile the form first
    start = _settled(comm)
    for _ in range(5):
        dropped_matrix(cleanup=True)
    assert _settled(comm) == start
    if comm.size > 1:  # petsc4py defers parallel destruction into the mesh communicator
        dropped_matrix(cleanup=False)
        assert _settled(comm) < start  # lost for good (2 measured with MPICH 5, PETSc 3.25)


def _tumbler_like(comm, *, assembly: str, scheme: str, n: int = 3,
                  picard: PicardOptions = PicardOptions(sweeps=1)) -> SpeciesSystem:
    """A closed square with a top layer: stream-function flow, segregation only in the layer."""
    domain = rectangle_domain(comm, [[0.0, 0.0], [1.0, 1.0]], [n, n])
    msh = domain.mesh
    flow = StreamFunctionFlow(domain)
    flow.set(lambda xz: (xz[:, 0] * (1 - xz[:, 0]) * xz[:, 1] * (1 - xz[:, 1])))  # psi = 0 on edges
    Q = fem.functionspace(msh, ("DG", 0))
    chi = fem.Function(Q)
    chi.interpolate(lambda x: (x[1] > 0.6).astype(float))
    D = fem.Function(Q)
    D.x.array[:] = 0.1 * chi.x.array  # layer Peclet number w_p h / (2 D) < 1
    terms = TransportTerms(velocity=flow.velocity, shear_rate=fem.Constant(msh, 1.0),
                           normal=ufl.as_vector((0.0, 1.0)), diffusivity=D, diffusion="normal",
                           layer_indicator=chi, dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh),
                           supg="bulk", supg_time_term=False)
    return SpeciesSystem(fem.functionspace(msh, ("Lagrange", 1)), terms, segregation=S,
                         scheme=scheme, dt=fem.Constant(msh, 0.05), picard=picard,
                         quadrature_degree=2, split=assembly != "whole",
                         precompute_segregation=assembly == "precomputed",
                         precondition_with_base=True)


def _step_twice(system: SpeciesSystem, C0: np.ndarray) -> None:
    system.set_state(C0)
    for _ in range(2):
        system.solve()
        system.advance()


def test_many_precomputed_tumbler_like_systems(comm):
    fractions = np.array([0.2, 0.3, 0.5])
    system = _tumbler_like(comm, assembly="precomputed", scheme="euler")
    _step_twice(system, np.tile(fractions, (system.n_local, 1)))  # compile every form once
    del system
    start = _settled(comm)
    for k in range(1, SYSTEMS + 1):
        system = _tumbler_like(comm, assembly="precomputed", scheme="euler")
        _step_twice(system, np.tile(fractions, (system.n_local, 1)))
        if k == SYSTEMS:  # it really stepped (one sweep: sum c = 1 to O(dt^2), 0.012 measured)
            assert 0.05 < np.abs(system.C - fractions).max() and system.sum_drift() < 0.05
        del system
        if k % CHECK_EVERY == 0:
            _in_use(comm, start, k)
    assert _settled(comm) == start


def _remesh_cycle(comm, k: int, previous: fem.Function | None) -> tuple[fem.Function, float]:
    """One remesh: new mesh and spaces, mesh-motion solver, species system, state transfer.

    Returns the first species on the new mesh and the sum-c drift of its step.
    """
    n = 3 + k % 2  # the mesh changes every cycle; whole-form and split assembly alternate
    system = _tumbler_like(comm, assembly=("whole", "split")[k % 2], scheme="cn", n=n,
                           picard=PicardOptions(tol=1e-11))
    V = system.V
    msh = V.mesh
    # harmonic extension of a boundary displacement, forms built through ufl.system
    W = fem.functionspace(msh, ("Lagrange", 1, (2,)))
    d, w = ufl.TrialFunction(W), ufl.TestFunction(W)
    a, L = ufl.system(ufl.inner(ufl.grad(d), ufl.grad(w)) * ufl.dx
                      - ufl.inner(ufl.as_vector((0.0, 1e-3)), w) * ufl.dx)
    boundary = dmesh.exterior_facet_indices(msh.topology)
    zero = fem.Function(W)
    bc = fem.dirichletbc(zero, fem.locate_dofs_topological(W, 1, boundary))
    displacement = fem.Function(W)
    LinearSolver(a, L, bcs=[bc], prefix="remesh_extension").solve(displacement)
    # the state of the previous mesh, moved to the new one
    c = fem.Function(V)
    if previous is None:
        c.x.array[:] = 0.2
    else:
        cells = np.arange(msh.topology.index_map(2).size_local, dtype=np.int32)
        data = fem.create_interpolation_data(V, previous.function_space, cells, padding=1e-10)
        c.interpolate_nonmatching(previous, cells, data)
    C0 = np.column_stack([c.x.array, np.full_like(c.x.array, 0.3), 0.7 - c.x.array])
    system.set_state(C0)
    system.solve()
    c.x.array[:] = system.C[:, 0]
    return c, system.sum_drift()


def test_many_remesh_cycles(comm):
    state, _ = _remesh_cycle(comm, 0, None)  # compile every form, including those of the
    state, _ = _remesh_cycle(comm, 1, state)  # non-matching interpolation
    del state
    start = _settled(comm)
    state, drifts = None, []
    for k in range(1, REMESHES + 1):
        state, drift = _remesh_cycle(comm, k, state)
        drifts.append(drift)
        if k % CHECK_EVERY == 0:
            _in_use(comm, start, k)
    # the state crossed every mesh: sum c = 1 is exact after a transfer (linear interpolation
    # of species that sum to 1) and kept by Picard to its tolerance 1e-11 (x 100 for rounding)
    assert max(drifts) < 1e-9
    del state
    assert _settled(comm) == start
