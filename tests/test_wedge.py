"""Wedge front on a moving mesh (figs. 4.6-4.7): mesh, kinematics of MOVING.md sec. 2 and
eq. E.1, exact surface streamline relative to the mesh, budgets with erosion, front position,
resume; small meshes, serial and 2 ranks."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.ale import AleGeometry
from femseg.config import validate
from femseg.errors import RunFailed
from femseg.kinematics.modulated import ConstantFeed, PropagatingFlux, WedgeKinematics
from femseg.meshes.wedge import WedgeGeometry, build_wedge_mesh
from femseg.output import OutputDir
from femseg.scenes import modulated_heap as mh
from femseg.timestepping import StepControl, TimeStepper

GEOMETRY = WedgeGeometry(W=690.0, delta=12.5, bed=50.0, nx=23, n_layer=8, n_bed=4, bump=0.3)
NO_OUTPUTS = {"fields": False, "profiles": False, "figures": False}


def _scene(q2=1200.0, times=(0.0, 0.2, 0.4), **wedge):
    raw = {"phase": [{"q": 3500.0, "t": 1.0}], "run": {"model": "wedge", "checkpoint_every": 8},
           "wedge": {"q1": 3500.0, "q2": q2, "times": list(times), "nx": 23, "n_layer": 8,
                     "n_bed": 4, "dt": 0.025, "march_nz": 60, **wedge},
           "outputs": NO_OUTPUTS}
    return validate(raw, mh.SCHEMA)


def _integral(form):
    return MPI.COMM_WORLD.allreduce(fem.assemble_scalar(fem.form(form)), op=MPI.SUM)


def test_mesh_parts_and_vertical_node_motion():
    g = GEOMETRY
    d = build_wedge_mesh(g)
    assert set(d.regions) == {"layer", "bed"} and set(d.interfaces) == {"layer_bottom"}
    assert d.num_cells == 2 * g.nx * (g.n_layer + g.n_bed)
    x = d.mesh.geometry.x
    nodes = g.nodes(x)
    assert np.allclose(g.positions(nodes, np.full(g.nx + 1, g.h0)), x[:, 1], atol=1e-12)
    h = 3.0 * np.sin(g.x_columns / 100.0) + 10.0
    z = g.positions(nodes, h)
    top = nodes.in_layer & (nodes.fraction == 0.0)
    bottom = nodes.in_layer & (nodes.fraction == 1.0)
    assert np.allclose(z[top], h[nodes.column[top]]) and np.allclose(
        z[bottom], h[nodes.column[bottom]] - g.delta)
    band = ~nodes.in_layer & (nodes.fraction == 0.0)
    assert np.allclose(z[band], g.z_bottom)  # the band bottom stays put
    length = _integral(1.0 * d.ds(degree=1)(d.boundary_ids("surface")[0]))
    assert math.isclose(length, g.W, rel_tol=1e-12)


def _kinematics(flux, ale_step=None):
    g = GEOMETRY
    d = build_wedge_mesh(g)
    kin = WedgeKinematics(flux, g, diffusivity=4.0)
    kin.update(0.0, d)
    return d, kin


def test_constant_feed_gives_eq_E1_and_a_uniform_rise():
    """q = q1 (1 - x/W): dh/dt = q1/W at every column, Q_h = q exactly, and psi at every P2 dof
    is the lab-frame stream function of eq. (E.1), q1 (1 - x/W) G((z - h)/delta)."""
    q1, g = 3500.0, GEOMETRY
    flux = PropagatingFlux(feed=ConstantFeed(q=q1), W=g.W, A=1e4, n_cells=20)
    d, kin = _kinematics(flux.flux)
    assert np.allclose(kin.rise_rate(0.3), q1 / g.W, rtol=1e-12)
    x = np.linspace(0.0, g.W, 77)
    assert np.allclose(kin.column_flux(0.3, x), q1 * (1 - x / g.W), rtol=0, atol=1e-9)
    xz = kin.flow.dof_coordinates()
    k = 2.3
    zeta = (xz[:, 1] - g.h0) / g.delta
    inside = zeta >= -1.0
    exact = np.where(inside, q1 * (1 - xz[:, 0] / g.W) * (np.exp(k * np.clip(zeta, -1, 0))
                                                          - math.exp(-k)) / (1 - math.exp(-k)),
                     0.0)
    assert np.abs(kin.flow.psi.x.array - exact).max() < 1e-9 * q1
    # inflow q1 through x = 0 in the layer, no flow in the bed
    n = ufl.FacetNormal(d.mesh)
    ds = d.ds(degree=2)
    inflow = -_integral(ufl.dot(kin.velocity, n) * ds(d.boundary_ids("inlet_layer")[0]))
    assert math.isclose(inflow, q1, rel_tol=1e-12)
    bed_speed = _integral(ufl.dot(kin.velocity, kin.velocity) * (1 - kin.layer_indicator)
                          * d.dx(degree=2))
    assert bed_speed < 1e-20


@pytest.mark.parametrize("q2", [6500.0, 1200.0])
def test_surface_is_an_exact_streamline_relative_to_the_mesh(q2):
    """On the midpoint configuration of a step, (u - u_m).n = 0 on every surface facet (to round
    off), the end wall carries no flow, and the layer bottom carries the deposition rate:
    int (u - u_m).n over the interface = q(0, t) - (surface uptake) = 0 in total balance."""
    g = GEOMETRY
    flux = PropagatingFlux(feed=ConstantFeed(q=q2), W=g.W, A=5e4, n_cells=40, t_end=1.0,
                           q_initial=3500.0)
    d, kin = _kinematics(flux.flux)
    ale = AleGeometry(d.mesh)
    t, dt = 0.1, 0.02
    x_new = d.mesh.geometry.x[:, :2].copy()
    x_new[:, 1] = g.positions(kin.nodes, kin.surface(d) + dt * kin.rise_rate(t + dt / 2))
    ale.begin_step(x_new, dt, "cn")
    kin.update(t + dt / 2, d)
    n = ufl.FacetNormal(d.mesh)
    rel = ufl.dot(kin.velocity - ale.velocity, n)
    ds = d.ds(degree=4)
    leak = _integral(rel**2 * ds(d.boundary_ids("surface")[0]))
    uptake = _integral(ufl.dot(ale.velocity, n) * ds(d.boundary_ids("surface")[0]))
    assert leak < 1e-24 * q2**2 and math.isclose(uptake, q2, rel_tol=1e-10)
    wall = _integral(ufl.dot(kin.velocity, n)**2 * ds(d.boundary_ids("end_layer")[0]))
    assert wall < 1e-20 * q2**2
    # MOVING.md sec. 2: deposition where the surface rises, erosion where it falls
    rate = kin.rise_rate(t + dt / 2)
    assert (rate[0] > 0) == (q2 > 3500.0) and np.all(np.isfinite(rate))


def test_wedge_budget_with_erosion_sum_and_front():
    """Fast -> slow (fig. 4.7 direction): the surface near the feed falls (erosion), the volume
    ledger closes per species to 1e-8 with the feed booked at c_in, sum c = 1, and the measured
    front stays within one column of sqrt(C t)."""
    p = _scene(scheme="cn")
    model = mh.build_model(p)
    run = mh.build_wedge_problem(p, model, comm=MPI.COMM_WORLD)
    problem, kin, g = run.problem, run.kinematics, run.geometry
    initial = mh.steady_heap_state(model, run.setup, n_z=60, comm=MPI.COMM_WORLD)
    problem.system.set_state(mh._wedge_initial(problem.system, problem.domain, run.setup,
                                               initial, g))
    problem.start_ledger()
    h0 = kin.surface(problem.domain)
    fronts = []

    def on_step(stepper):
        h = kin.surface(problem.domain)
        dev = np.abs(h - (g.h0 + 3500.0 * stepper.t / g.W))
        moved = np.flatnonzero(dev > 1e-6 * dev.max() + 1e-9)
        fronts.append((stepper.t, g.x_columns[moved[-1]]))

    TimeStepper(problem, StepControl(scheme="cn", dt=0.025)).run(0.4, on_step=on_step)
    budget = problem.budget_error()
    assert budget.max() < 1e-8, budget
    assert problem.system.sum_drift() < 1e-14
    h = kin.surface(problem.domain)
    assert h[0] < h0[0] - 0.5  # the negative wedge erodes the deposit near the feed (0.84 mm)
    fed = -problem.ledger.outflow["feed"]
    assert np.allclose(fed, 1200.0 * 0.4 * model.fractions, rtol=1e-12)
    dx = g.W / g.nx
    for t, x_f in fronts:
        assert abs(x_f - min(math.sqrt(run.setup.C * t), g.W)) <= dx + 1e-9


@pytest.mark.parametrize("n_z", [60, 200])
def test_initial_bed_is_the_march_deposit(n_z):
    """The bed starts as the steady heap's deposit c(x~, -1) at the march's own bottom samples
    (the demos' march_nz = 200 takes steps that are not the grid stations: a mismatch there
    failed figs. 4.6-4.7 before they started); the layer as the steady field; sum c = 1."""
    p = _scene()
    model = mh.build_model(p)
    run = mh.build_wedge_problem(p, model, comm=MPI.COMM_WORLD)
    system, g = run.problem.system, run.geometry
    initial = mh.steady_heap_state(model, run.setup, n_z=n_z, comm=MPI.COMM_WORLD)
    x_bottom, c_bottom = initial[3]
    C = mh._wedge_initial(system, run.problem.domain, run.setup, initial, g)
    xz = system.V.tabulate_dof_coordinates()[:, :2]
    bed = (xz[:, 1] - g.h0) / g.delta < -1.0 - 1e-6
    comm = MPI.COMM_WORLD
    xt = np.clip(xz[bed, 0] / g.W, 0.0, 1.0)
    small, large = (np.interp(xt, x_bottom, c_bottom[:, i]) for i in (0, 1))
    assert comm.allreduce(int(bed.sum())) > 0
    error = np.abs(C[bed, 0] - small / (small + large)).max(initial=0.0)
    assert comm.allreduce(float(error), op=MPI.MAX) < 1e-12
    assert np.abs(C.sum(axis=1) - 1.0).max(initial=0.0) < 1e-12
    lo = comm.allreduce(float(C[bed, 0].min(initial=np.inf)), op=MPI.MIN)
    hi = comm.allreduce(float(C[bed, 0].max(initial=-np.inf)), op=MPI.MAX)
    assert hi - lo > 0.5  # the deposit is segregated along x


def test_wedge_scene_resume_matches_uninterrupted(mpi_tmp_path, monkeypatch):
    comm = MPI.COMM_WORLD
    # the smallest size found within the bounds check (8 layer rows leave c in [-0.14, 1.14])
    p = _scene(q2=6500.0, times=(0.0, 0.3), nx=69, n_layer=48, n_bed=8, dt=0.01)
    straight = OutputDir.create(mpi_tmp_path / "straight", comm=comm)
    summary = mh.run(p, straight, comm=comm, quiet=True)
    assert summary["status"] == "complete", summary.get("error")
    assert summary["budget"]["worst"] < 1e-8

    class Kill(Exception):
        pass

    from femseg import timestepping

    original = timestepping.TimeStepper._checkpoint

    def checkpoint_then_die(self):
        original(self)
        if self.checkpoints_written == 1:
            raise Kill

    monkeypatch.setattr(timestepping.TimeStepper, "_checkpoint", checkpoint_then_die)
    killed = OutputDir.create(mpi_tmp_path / "killed", comm=comm)
    with pytest.raises(RunFailed, match="Kill"):  # SceneRun ends the run "failed"
        mh.run(p, killed, comm=comm, quiet=True)
    monkeypatch.undo()
    resumed = mh.run(p, OutputDir(killed.path, comm), comm=comm, quiet=True, resume=True)
    assert resumed["solver"]["resumed_from"] is not None
    a = np.asarray(summary["budget"]["in_domain"])
    b = np.asarray(resumed["budget"]["in_domain"])
    assert np.abs(a - b).max() < 1e-10 * a.max()
    sa = summary["snapshots"]["t0.3s"]["surface"]
    sb = resumed["snapshots"]["t0.3s"]["surface"]
    assert np.abs(np.subtract(sa, sb)).max() < 1e-10


def test_bed_upwind_diffusivity_is_first_order_upwind_of_the_band_motion():
    """D_up = beta |w_m| dz / 2 per bed cell: with a uniform rise r the band node at fraction f
    moves with f r, so a cell's D_up is beta r (z_centroid - z_bottom) / (2 n_bed) on uniform
    rows (computed here from the centroid, independently of the vertex fractions); no rise, none."""
    q1, g = 3500.0, GEOMETRY
    flux = PropagatingFlux(feed=ConstantFeed(q=q1), W=g.W, A=1e4, n_cells=20)
    d = build_wedge_mesh(g)
    kin = WedgeKinematics(flux.flux, g, diffusivity=4.0, bed_upwind=0.7)
    kin.update(0.0, d)
    bed = d.cells("bed")
    owned = int(np.count_nonzero(bed < d.mesh.topology.index_map(2).size_local))
    assert MPI.COMM_WORLD.allreduce(owned) == 2 * g.nx * g.n_bed
    x = d.mesh.geometry.x
    z_centroid = x[d.mesh.geometry.dofmaps[0][bed], 1].mean(axis=1)
    expected = 0.7 * (q1 / g.W) * (z_centroid - g.z_bottom) / (2.0 * g.n_bed)
    D = kin.diffusivity.x.array
    dofs = kin.diffusivity.function_space.dofmap.list[bed, 0]
    assert np.allclose(D[dofs], expected, rtol=1e-10, atol=0.0)
    layer = kin.diffusivity.function_space.dofmap.list[d.cells("layer"), 0]
    assert np.allclose(D[layer], 4.0)  # the layer keeps its D
    still = WedgeKinematics(lambda x, t: np.zeros_like(x), g, diffusivity=4.0, bed_upwind=1.0)
    still.update(0.0, build_wedge_mesh(g))
    assert np.all(still.diffusivity.x.array[dofs] == 0.0)


def _band_excursion(scheme: str, bed_upwind: float) -> float:
    """Largest excursion of the bed's c_small outside [0, 1] while a smooth small-particle
    deposit boundary moves through the stretching band (see the test below)."""
    p = _scene(q2=3500.35, times=(0.0, 1.0), n_bed=20, scheme=scheme, bed_upwind=bed_upwind)
    model = mh.build_model(p)
    run = mh.build_wedge_problem(p, model, comm=MPI.COMM_WORLD)
    problem, g = run.problem, run.geometry
    system = problem.system
    xz = system.V.tabulate_dof_coordinates()[:, :2]
    ramp = 6.0 * g.bed / 20  # c_small rises from 0 at the interface to 1 over six band rows
    s = np.clip((g.h0 - g.delta - xz[:, 1]) / ramp, 0.0, 1.0)
    C = np.column_stack([0.5 - 0.5 * np.cos(np.pi * s), 0.5 + 0.5 * np.cos(np.pi * s)])
    system.set_state(C)
    problem.start_ledger()
    in_bed = ~g.nodes(xz).in_layer  # classification as built
    worst = [0.0]

    def on_step(stepper):
        c = system.C_old[in_bed, 0]
        worst[0] = max(worst[0], float(-c.min(initial=0.0)), float(c.max(initial=1.0)) - 1.0)

    TimeStepper(problem, StepControl(scheme=scheme, dt=0.025)).run(1.0, on_step=on_step)
    assert problem.budget_error().max() < 1e-8
    return MPI.COMM_WORLD.allreduce(worst[0], op=MPI.MAX)


@pytest.mark.parametrize("scheme", ["euler", "cn"])
def test_band_upwinding_removes_the_dispersive_excursions(scheme):
    """The heap rises uniformly (q ~ q1) and the band stretches under it: the bed's deposit
    boundary (c_small 0 -> 1 over six rows) moves through the band's rows at Courant ~0.05.
    Galerkin advection of it (bed_upwind = 0) leaves [0, 1] by 5-7 % (measured: Euler 0.048,
    CN 0.068); D_up (beta = 1) cuts that at least tenfold (measured 0.0018, 0.0036: what is left
    is the consistent mass matrix's, at a Courant number this small)."""
    without, with_up = _band_excursion(scheme, 0.0), _band_excursion(scheme, 1.0)
    assert without > 0.02
    assert with_up < 0.1 * without, (without, with_up)


@pytest.mark.parametrize("key, wedge_key", [("dt", "wedge.dt"), ("scheme", "wedge.scheme"),
                                            ("nz", "wedge.n_layer")])
def test_layer_model_numerics_in_a_wedge_run_name_the_wedge_key(key, wedge_key):
    from femseg.errors import FemsegError

    value = {"dt": 0.01, "scheme": "cn", "nz": 30}[key]
    raw = {"phase": [{"q": 3500.0, "t": 1.0}], "run": {"model": "wedge"},
           "numerics": {key: value}, "outputs": NO_OUTPUTS}
    p = validate(raw, mh.SCHEMA)
    with pytest.raises(FemsegError, match=wedge_key) as err:
        mh.build_wedge_problem(p, mh.build_model(p), comm=MPI.COMM_WORLD)
    assert err.value.field == f"numerics.{key}"
