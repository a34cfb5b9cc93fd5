"""Moving-mesh (ALE) sanity of the species operator with :class:`femseg.ale.MeshMotion`.

* The displacement space's dofs are the geometry nodes, and assembly after a motion sees the
  moved geometry without recompiling (the area of a stretched square).
* Pure mesh motion (u = 0) on a deforming mesh whose boundary moves leaves a uniform concentration
  uniform to solver tolerance: the ALE term -u_m . grad(c) vanishes for uniform c.
* A Lagrangian frame (mesh velocity = material velocity u, the moving left/right sides declared
  ``outflow`` so their boundary flux is (u_m . n) c, see ``femseg/ale.py``) reproduces the
  fixed-mesh Eulerian solution at material points up to the two discretisation errors.
  Crank–Nicolson is used in both frames: with backward Euler at Courant number 1 the Eulerian
  run's numerical diffusion U^2 dt / 2 = 5 D swamps the comparison (relative differences 0.44,
  0.31, 0.20 at h = dt = 1/20, 1/40, 1/80). With CN the relative L2 difference is 0.074, 0.020,
  0.0094: it must stay below 0.03 at h = dt = 1/40 and shrink by > 2.5x from h = dt = 1/20.
* Non-conservation of the ALE form on a deforming mesh with fixed boundary (a GCL error): the
  relative mass change over t in [0, 0.5] is 1.6e-4, 8.1e-5, 4.0e-5 for dt = 0.1, 0.05, 0.025
  (first order), asserted small and halving with dt.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femseg.ale import MeshMotion
from femseg.errors import FemsegError
from femseg.forms.transport import TransportTerms
from femseg.meshes.square import FACET_MARKERS, build_rectangle_mesh
from femseg.species import PicardOptions, SpeciesSystem

NORMAL = ufl.as_vector([0.0, 1.0])


def global_integral(expr, msh) -> float:
    """int expr dx over the whole (distributed) mesh."""
    form = fem.form(expr * ufl.dx(domain=msh, metadata={"quadrature_degree": 4}))
    return msh.comm.allreduce(fem.assemble_scalar(form), op=MPI.SUM)


def test_motion_moves_nodes_and_assembly_follows():
    """Stretching x by 1.5 moves every node, sets u_m = d/dt and changes a compiled area form."""
    msh = build_rectangle_mesh(h=0.2).mesh
    motion = MeshMotion(msh)
    area = fem.form(fem.Constant(msh, 1.0) * ufl.dx(domain=msh))
    assert msh.comm.allreduce(fem.assemble_scalar(area), op=MPI.SUM) == pytest.approx(1.0)
    x0 = motion.node_coordinates()
    motion.set_displacement(lambda x: np.vstack([0.5 * x[0], np.zeros_like(x[1])]))
    motion.move(0.25)
    assert np.allclose(motion.node_coordinates()[:, 0], 1.5 * x0[:, 0])
    assert np.allclose(motion.V.tabulate_dof_coordinates()[:, :2], motion.node_coordinates())
    assert np.allclose(motion.velocity.x.array.reshape(-1, 2)[:, 0], 2.0 * x0[:, 0])
    assert msh.comm.allreduce(fem.assemble_scalar(area), op=MPI.SUM) == pytest.approx(1.5)


def test_harmonic_extension_reproduces_affine_motion():
    """A boundary motion that is affine extends to the same affine motion of every interior node."""
    msh = build_rectangle_mesh(h=0.1).mesh
    motion = MeshMotion(msh)
    x0 = motion.node_coordinates()

    def affine(x):
        return np.vstack([0.2 * x[0] + 0.1 * x[1], -0.15 * x[1] + 0.05])

    for _ in range(2):  # the second call re-uses the compiled solver on the moved mesh
        x_before = motion.node_coordinates()
        motion.extend_from_boundary(affine)
        expected = affine(x_before.T).T
        assert np.allclose(motion.displacement.x.array.reshape(-1, 2), expected, atol=1e-9)
        motion.move(0.1)
    assert not np.allclose(motion.node_coordinates(), x0)


def test_motion_rejects_bad_input():
    """Wrong displacement shape, NaN and dt <= 0 raise FemsegError naming the field."""
    motion = MeshMotion(dmesh.create_unit_square(MPI.COMM_WORLD, 2, 2))
    with pytest.raises(FemsegError, match="displacement"):
        motion.set_displacement(np.zeros((3, 2)))
    with pytest.raises(FemsegError, match="displacement"):
        motion.set_displacement(lambda x: np.full_like(x, np.nan))
    with pytest.raises(FemsegError, match="dt"):
        motion.move(0.0)


def deforming_map(X: np.ndarray, t: float, *, boundary_moves: bool) -> np.ndarray:
    """Node positions at time t of the reference nodes X (shape (n, 2))."""
    bump = np.sin(np.pi * X[:, 0]) * np.sin(np.pi * X[:, 1])
    x = X.copy()
    x[:, 0] += 0.1 * np.sin(2.0 * t) * bump
    x[:, 1] += 0.1 * np.sin(3.0 * t) * bump * (X[:, 0] - 0.5)
    if boundary_moves:
        x[:, 0] *= 1.0 + 0.3 * t
        x[:, 1] *= 1.0 + 0.2 * np.sin(t)
    return x


def deforming_system(msh, motion, *, diffusivity: float, dt: float) -> SpeciesSystem:
    """Two species, no flow, no segregation, isotropic diffusion, ALE mesh velocity."""
    terms = TransportTerms(
        velocity=ufl.as_vector([0.0, 0.0]), shear_rate=0.0, normal=NORMAL,
        diffusivity=fem.Constant(msh, diffusivity), mesh_velocity=motion.velocity,
        dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh), supg="full",
    )
    V = fem.functionspace(msh, ("Lagrange", 1))
    return SpeciesSystem(V, terms, segregation=np.array([[0.0, -1.0], [1.0, 0.0]]),
                         scheme="euler", dt=fem.Constant(msh, dt),
                         picard=PicardOptions(tol=1e-12), prefix="ale_deform")


def run_deforming(msh, system, motion, *, steps: int, dt: float, boundary_moves: bool):
    """Step the deforming mesh from t = 0 to steps * dt."""
    X_ref = motion.node_coordinates()
    for k in range(steps):
        x_now = deforming_map(X_ref, k * dt, boundary_moves=boundary_moves)
        x_new = deforming_map(X_ref, (k + 1) * dt, boundary_moves=boundary_moves)
        motion.set_displacement(x_new - x_now)
        motion.move(dt)
        system.solve()
        system.advance()


def test_pure_motion_keeps_uniform_state():
    """u = 0 on a mesh stretched by 30 % with moving boundary: c stays (0.3, 0.7) to 1e-10."""
    msh = build_rectangle_mesh(h=0.1).mesh
    motion = MeshMotion(msh)
    system = deforming_system(msh, motion, diffusivity=0.01, dt=0.1)
    C0 = np.tile([0.3, 0.7], (system.n_local, 1))
    system.set_state(C0)
    run_deforming(msh, system, motion, steps=10, dt=0.1, boundary_moves=True)
    owned = system.n_owned
    change = msh.comm.allreduce(np.abs(system.C[:owned] - C0[:owned]).max(), op=MPI.MAX)
    assert change < 1e-10
    area = global_integral(fem.Constant(msh, 1.0), msh)
    assert area == pytest.approx(1.3 * (1 + 0.2 * np.sin(1.0)))


def gcl_mass_error(dt: float) -> float:
    """Relative change of int c dx over t in [0, 0.5] with interior mesh motion, fixed boundary."""
    msh = build_rectangle_mesh(h=0.1).mesh
    motion = MeshMotion(msh)
    system = deforming_system(msh, motion, diffusivity=0.01, dt=dt)
    x = system.V.tabulate_dof_coordinates()
    c1 = 0.5 + 0.3 * np.cos(np.pi * x[:, 0]) * np.cos(np.pi * x[:, 1])
    system.set_state(np.column_stack([c1, 1.0 - c1]))
    mass0 = global_integral(system.species_function(0), msh)
    run_deforming(msh, system, motion, steps=round(0.5 / dt), dt=dt, boundary_moves=False)
    return abs(global_integral(system.species_function(0), msh) - mass0) / mass0


def test_deforming_mesh_mass_error_is_first_order():
    """The non-conservative ALE form loses O(dt) mass on a deforming mesh (measured, bounded)."""
    errors = np.array([gcl_mass_error(dt) for dt in (0.1, 0.05)])
    assert errors[0] < 1e-3
    assert 1.6 < errors[0] / errors[1] < 2.5, errors


def blob(x: np.ndarray) -> np.ndarray:
    """Initial (c_1, c_2): a Gaussian blob of species 1 in pure species 2."""
    c1 = 0.8 * np.exp(-((x[0] - 0.5) ** 2 + (x[1] - 0.5) ** 2) / 0.1**2)
    return np.vstack([c1, 1.0 - c1])


def translated_blob(n: int, dt: float, *, lagrangian: bool):
    """Advect, segregate and diffuse the blob for t in [0, 0.5] with u = (1, 0) (Crank–Nicolson).

    Eulerian: fixed mesh on [0, 2] x [0, 1], inflow (c_in = (0, 1)) on the left, outflow on the
    right. Lagrangian: the same mesh translated with u (u_m = u), both moving sides ``outflow``.
    """
    msh = dmesh.create_rectangle(MPI.COMM_WORLD, [[0.0, 0.0], [2.0, 1.0]], [2 * n, n])
    fdim = msh.topology.dim - 1
    msh.topology.create_connectivity(fdim, msh.topology.dim)
    sides = {"left": lambda x: np.isclose(x[0], 0.0), "right": lambda x: np.isclose(x[0], 2.0)}
    facets = [dmesh.locate_entities_boundary(msh, fdim, f) for f in sides.values()]
    values = [np.full(f.size, FACET_MARKERS[k], np.int32)
              for f, k in zip(facets, sides, strict=True)]
    order = np.argsort(np.concatenate(facets))
    tags = dmesh.meshtags(msh, fdim, np.concatenate(facets)[order], np.concatenate(values)[order])
    left, right = FACET_MARKERS["left"], FACET_MARKERS["right"]
    motion = MeshMotion(msh) if lagrangian else None
    terms = TransportTerms(
        velocity=ufl.as_vector([1.0, 0.0]), shear_rate=1.0, normal=NORMAL,
        diffusivity=fem.Constant(msh, 0.005),
        mesh_velocity=motion.velocity if lagrangian else None,
        dx=ufl.dx(domain=msh), ds=ufl.Measure("ds", domain=msh, subdomain_data=tags),
        outflow=(left, right) if lagrangian else (right,), inflow=() if lagrangian else (left,),
        supg="full",
    )
    V = fem.functionspace(msh, ("Lagrange", 1))
    system = SpeciesSystem(V, terms, segregation=0.3 * np.array([[0.0, -1.0], [1.0, 0.0]]),
                           scheme="cn", dt=fem.Constant(msh, dt), with_inflow=not lagrangian,
                           picard=PicardOptions(tol=1e-10), prefix="ale_blob")
    if not lagrangian:
        system.inflow[:, 1] = 1.0
    system.set_state(system.interpolate_state(blob))
    for _ in range(round(0.5 / dt)):
        if lagrangian:
            motion.set_displacement(np.tile([dt, 0.0], (system.n_local, 1)))
            motion.move(dt)
        system.solve()
        system.advance()
    return system


def lagrangian_difference(n: int, dt: float) -> float:
    """Relative L2 difference of species 1 between the frames, on the Lagrangian mesh."""
    eul = translated_blob(n, dt, lagrangian=False)
    lag = translated_blob(n, dt, lagrangian=True)
    V_lag = lag.V
    msh = V_lag.mesh
    cells = np.arange(msh.topology.index_map(2).size_local, dtype=np.int32)
    on_lag = fem.Function(V_lag)
    on_lag.interpolate_nonmatching(
        eul.species_function(0), cells, fem.create_interpolation_data(V_lag, eul.V, cells))
    c_lag = lag.species_function(0)
    return np.sqrt(global_integral((c_lag - on_lag) ** 2, msh) / global_integral(c_lag**2, msh))


def test_lagrangian_frame_matches_eulerian():
    """Relative L2 difference below 0.03 at h = dt = 1/40, shrinking > 2.5x from h = dt = 1/20."""
    coarse = lagrangian_difference(20, 0.05)
    fine = lagrangian_difference(40, 0.025)
    assert fine < 0.03
    assert coarse / fine > 2.5, (coarse, fine)
