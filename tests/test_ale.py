"""Geometry levels of :class:`femseg.ale.AleGeometry` and the ALE forms' input checks.

* Placement and velocities (1-D interval and 2-D square, non-affine node maps): u_m and u_m_prev
  equal the displacement of every velocity dof's own node over the step divided by dt (the
  node-for-node map checked against ``tabulate_dof_coordinates`` before and after), the mesh sits
  on the midpoint for euler/cn and on x^{n+1} for bdf2, a compiled area form follows the mesh;
  end_step / cancel_step / snapshot / restore / reset keep the levels x^{n-1}, x^n.
* Bad input raises :class:`FemsegError` naming the field.
* A Lagrangian frame (the mesh translated with the material, u_m = u = (1, 0); the translated
  sides need no declaration since (u - u_m).n = 0) reproduces the fixed-mesh Eulerian solution at
  material points up to the two discretisation errors. Crank–Nicolson is used in both frames: with
  backward Euler at Courant number 1 the Eulerian run's numerical diffusion U^2 dt / 2 = 5 D swamps
  the comparison. Relative L2 difference 0.074, 0.020 at h = dt = 1/20, 1/40 (unchanged from the
  non-conservative form: for a translation both forms coincide): it must stay below 0.03 at
  h = dt = 1/40 and shrink by > 2.5x from h = dt = 1/20.

Budgets, the discrete GCL and convergence rates on moving meshes: ``tests/test_ale_conservation.py``
and ``tests/test_ale_mms.py``.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femseg.ale import AleGeometry
from femseg.errors import FemsegError
from femseg.forms.transport import SpeciesData, TransportTerms, species_step_form
from femseg.meshes.square import FACET_MARKERS
from femseg.species import PicardOptions, SpeciesSystem

NORMAL = ufl.as_vector([0.0, 1.0])


def global_integral(expr, msh) -> float:
    """int expr dx over the whole (distributed) mesh."""
    form = fem.form(expr * ufl.dx(domain=msh, metadata={"quadrature_degree": 4}))
    return msh.comm.allreduce(fem.assemble_scalar(form), op=MPI.SUM)


def node_map(X: np.ndarray, t: float) -> np.ndarray:
    """A non-affine motion: stretch plus an interior bump (any dimension)."""
    bump = np.prod(np.sin(np.pi * X), axis=1) * np.sin(3.0 * t)
    x = X * (1.0 + 0.2 * t) + 0.05 * bump[:, None]
    x[:, 0] += 0.03 * np.sin(2.0 * np.pi * X[:, 0]) * t
    return x


def make_mesh(kind: str) -> dmesh.Mesh:
    """A small interval or unit square on the world communicator."""
    if kind == "interval":
        return dmesh.create_unit_interval(MPI.COMM_WORLD, 7)
    return dmesh.create_unit_square(MPI.COMM_WORLD, 4, 3)


@pytest.mark.parametrize("kind", ["interval", "square"])
def test_levels_placement_and_velocities(kind):
    """u_m, u_m_prev node for node; mesh on the assembly configuration; levels kept."""
    msh = make_mesh(kind)
    ale = AleGeometry(msh)
    gdim = ale.gdim
    area = fem.form(fem.Constant(msh, 1.0) * ufl.dx(domain=msh))  # compiled once

    def dof_x() -> np.ndarray:
        return ale.V.tabulate_dof_coordinates()[:, :gdim]

    def measure() -> float:
        return msh.comm.allreduce(fem.assemble_scalar(area), op=MPI.SUM)

    X, X_older = ale.positions()
    assert np.array_equal(X, msh.geometry.x[:, :gdim]) and ale.n_nodes == X.shape[0]
    assert np.array_equal(X_older, X)  # a new geometry is at rest
    dt = 0.25
    x1, x2, x3 = (node_map(X, k * dt) for k in (1, 2, 3))

    at_0 = dof_x()
    ale.begin_step(x1, dt, "cn")
    assert ale.pending and np.allclose(msh.geometry.x[:, :gdim], 0.5 * (X + x1))
    assert np.allclose(ale.positions().old, X)  # the accepted level is still x^n
    at_mid = dof_x()
    ale.end_step()
    at_1 = dof_x()
    velocity = ale.velocity.x.array.reshape(-1, gdim)
    assert np.allclose(velocity, (at_1 - at_0) / dt, rtol=0, atol=1e-13)
    assert np.allclose(at_mid, 0.5 * (at_0 + at_1), rtol=0, atol=1e-13)
    assert np.allclose(msh.geometry.x[:, :gdim], x1)
    assert np.allclose(ale.positions().old, x1) and np.allclose(ale.positions().older, X)
    assert np.abs(velocity).max() > 0.1
    assert measure() == pytest.approx((1.0 + 0.2 * dt) ** gdim)  # boundary nodes slide

    ale.begin_step(x2, dt, "bdf2")  # the mesh assembles on x^{n+1}
    assert np.allclose(msh.geometry.x[:, :gdim], x2)
    assert measure() == pytest.approx((1.0 + 0.4 * dt) ** gdim)
    at_2 = dof_x()
    assert np.allclose(ale.velocity.x.array.reshape(-1, gdim), (at_2 - at_1) / dt, atol=1e-13)
    assert np.allclose(ale.velocity_prev.x.array.reshape(-1, gdim), (at_1 - at_0) / dt,
                       atol=1e-13)
    ale.cancel_step()  # rejected: back at x^n, levels unchanged
    assert not ale.pending and np.allclose(msh.geometry.x[:, :gdim], x1)

    snap = ale.snapshot()
    ale.begin_step(x2, dt, "euler")
    ale.end_step()
    ale.begin_step(x3, dt, "euler")
    ale.end_step()
    ale.restore(snap)  # back to levels (X, x1)
    assert np.allclose(msh.geometry.x[:, :gdim], x1)
    ale.begin_step(x2, 0.5 * dt, "bdf2")  # u_m_prev uses the current dt
    assert np.allclose(ale.velocity_prev.x.array.reshape(-1, gdim), (at_1 - at_0) / (0.5 * dt),
                       atol=1e-12)
    ale.reset(x2)  # at rest at x2
    assert np.allclose(msh.geometry.x[:, :gdim], x2) and not ale.pending
    assert not ale.velocity.x.array.any() and not ale.velocity_prev.x.array.any()
    ale.begin_step(x3, dt, "bdf2")
    assert not ale.velocity_prev.x.array.any()
    ale.reset(x2, x_older=x1)  # a resumed run: both levels given
    ale.begin_step(x3, dt, "bdf2")
    assert np.allclose(ale.velocity_prev.x.array.reshape(-1, gdim), (at_2 - at_1) / dt,
                       atol=1e-12)


def test_bad_input_names_the_field():
    """Wrong shape, NaN, dt <= 0, a steady scheme, end_step without a step, inconsistent terms."""
    msh = dmesh.create_unit_square(MPI.COMM_WORLD, 2, 2)
    ale = AleGeometry(msh)
    X = ale.positions().old
    with pytest.raises(FemsegError, match="mesh.positions"):
        ale.begin_step(np.zeros((X.shape[0] + 1, 2)), 0.1, "cn")
    with pytest.raises(FemsegError, match="mesh.positions"):
        ale.begin_step(np.full_like(X, np.nan), 0.1, "cn")
    with pytest.raises(FemsegError, match="dt"):
        ale.begin_step(X, 0.0, "cn")
    with pytest.raises(FemsegError, match="numerics.scheme"):
        ale.begin_step(X, 0.1, "steady")
    with pytest.raises(FemsegError, match="ale"):
        ale.end_step()
    common = {"velocity": ufl.as_vector([0.0, 0.0]), "shear_rate": 0.0, "normal": NORMAL,
              "diffusivity": fem.Constant(msh, 0.1), "dx": ufl.dx(domain=msh),
              "ds": ufl.ds(domain=msh)}
    with pytest.raises(FemsegError, match="mesh_velocity_prev"):
        TransportTerms(mesh_velocity_prev=ale.velocity_prev, **common)
    V = fem.functionspace(msh, ("Lagrange", 1))
    data = SpeciesData(seg=fem.Function(V), c_old=fem.Function(V), c_older=fem.Function(V))
    dt = fem.Constant(msh, 0.1)
    terms = TransportTerms(mesh_velocity=ale.velocity, **common)
    with pytest.raises(FemsegError, match="mesh_velocity_prev"):
        species_step_form(V, terms, data, scheme="bdf2", dt=dt)
    with pytest.raises(FemsegError, match="numerics.scheme"):
        species_step_form(V, terms, data, scheme="steady")
    species_step_form(V, terms, data, scheme="cn", dt=dt)  # the theta forms need no u_m_prev


def blob(x: np.ndarray) -> np.ndarray:
    """Initial (c_1, c_2): a Gaussian blob of species 1 in pure species 2."""
    c1 = 0.8 * np.exp(-((x[0] - 0.5) ** 2 + (x[1] - 0.5) ** 2) / 0.1**2)
    return np.vstack([c1, 1.0 - c1])


def translated_blob(n: int, dt: float, *, lagrangian: bool):
    """Advect, segregate and diffuse the blob for t in [0, 0.5] with u = (1, 0) (Crank–Nicolson).

    Eulerian: fixed mesh on [0, 2] x [0, 1], inflow (c_in = (0, 1)) on the left, outflow on the
    right. Lagrangian: the same mesh translated with u (u_m = u), no declared boundaries.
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
    ale = AleGeometry(msh) if lagrangian else None
    terms = TransportTerms(
        velocity=ufl.as_vector([1.0, 0.0]), shear_rate=1.0, normal=NORMAL,
        diffusivity=fem.Constant(msh, 0.005),
        mesh_velocity=ale.velocity if lagrangian else None,
        dx=ufl.dx(domain=msh), ds=ufl.Measure("ds", domain=msh, subdomain_data=tags),
        outflow=() if lagrangian else (right,), inflow=() if lagrangian else (left,),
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
            ale.begin_step(ale.positions().old + np.array([dt, 0.0]), dt, "cn")
        system.solve()
        if lagrangian:
            ale.end_step()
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
    print(f"Lagrangian vs Eulerian: {coarse:.4f}, {fine:.4f}")
    assert fine < 0.03
    assert coarse / fine > 2.5, (coarse, fine)
