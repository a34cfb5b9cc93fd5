"""Rotating tumbler scene (sec. 3.4, App. F): kinematics on the mesh, conservation, smearing,
steady-state detection, RMSD and checkpoint/resume — small meshes, serial and 2 ranks."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import json
import math

import numpy as np
import pytest
import ufl
from dolfinx import fem, la
from mpi4py import MPI

from femseg import timestepping
from femseg.config import validate
from femseg.errors import FemsegError, RunFailed, RunInterrupted
from femseg.output import OutputDir
from femseg.scenes import tumbler, tumbler_output, tumbler_problem
from femseg.species import PicardOptions
from femseg.timestepping import StepControl, TimeStepper

COARSE = {"h_layer": 0.05, "h_bed": 0.1}
BIDISPERSE = {"distribution": "discrete", "values": [0.5, 1.0]}


def _model(**sections):
    return tumbler_problem.build_model(validate(sections, tumbler_problem.SCHEMA))


def _problem(model, *, h_layer=0.05, h_bed=0.1, scheme="cn", dt=0.05):
    return tumbler_problem.TumblerProblem(model, h_layer=h_layer, h_bed=h_bed, scheme=scheme, dt=dt,
                                          picard=PicardOptions(tol=1e-9))


def test_layer_bottom_on_the_radial_line():
    eps = 0.15
    r = tumbler_output.layer_bottom_on_line(eps)
    x, z = r * math.cos(-math.pi / 4), r * math.sin(-math.pi / 4)
    assert z == pytest.approx(-eps * math.sqrt(1.0 - x**2), rel=1e-12)
    _, points = tumbler_output.radial_line(5)
    assert np.allclose(np.hypot(points[:, 0], points[:, 1]), np.linspace(0.0, 1.0, 5))
    assert np.allclose(points[:, 0], -points[:, 1])


def test_rmsd_counts_only_bed_points():
    r_model = np.linspace(0.0, 1.0, 11)
    a_model = 1.0 + r_model
    r_data = np.array([0.1, 0.5, 0.9])
    a_data = np.array([5.0, 1.5 + 0.3, 1.9 - 0.4])  # the layer point (r = 0.1) is ignored
    assert tumbler_output.rmsd(r_model, a_model, r_data, a_data, r_min=0.2) == pytest.approx(
        math.sqrt((0.3**2 + 0.4**2) / 2)
    )
    with pytest.raises(FemsegError, match="data.r"):
        tumbler_output.rmsd(r_model, a_model, r_data, a_data, r_min=0.95)


def test_velocity_is_discretely_divergence_free_and_matches_F5():
    model = _model(mixture=BIDISPERSE)
    problem = _problem(model)
    kin = model.kinematics
    v = ufl.TestFunction(problem.V)
    weak_div = fem.assemble_vector(fem.form(ufl.dot(problem.velocity, ufl.grad(v)) * ufl.dx))
    weak_div.scatter_reverse(la.InsertMode.add)
    local = np.abs(weak_div.array[: problem.V.dofmap.index_map.size_local]).max(initial=0.0)
    assert problem.comm.allreduce(local, op=MPI.MAX) < 1e-13
    # psi jumps by the layer flux (1 - eps^2)/2 between the surface and the layer tip (0, -eps)
    points = np.array([[0.0, -kin.eps, 0.0], [0.0, -0.6, 0.0], [0.3, -0.05, 0.0]])
    psi = tumbler_output.evaluate_at_points(problem.psi, points)
    assert psi[0] == pytest.approx(-0.5 * (1.0 - kin.eps**2), rel=1e-12)
    assert psi[1] == pytest.approx(0.5 * (0.6**2 - 1.0), rel=1e-12)  # bed: exact quadratic
    exact = kin.layer_shear * (0.5 * 0.05**2 - kin.layer_thickness(0.3) * 0.05)
    assert psi[2] == pytest.approx(exact, rel=0.02)  # P2 interpolant in the layer


def test_evaluate_at_points_is_exact_for_linear_data():
    problem = _problem(_model(mixture=BIDISPERSE))
    f = fem.Function(problem.V)
    f.interpolate(lambda x: 2.0 * x[0] - 3.0 * x[1] + 0.5)
    r, points = tumbler_output.radial_line(17, r_max=0.99)
    values = tumbler_output.evaluate_at_points(f, points)
    assert np.allclose(values, 2.0 * points[:, 0] - 3.0 * points[:, 1] + 0.5, atol=1e-12)
    outside = tumbler_output.evaluate_at_points(f, np.array([[0.0, 0.5, 0.0]]))
    assert np.isnan(outside[0])


def test_conservation_and_sum_over_a_short_run():
    """Closed domain: int c_i dx conserved to 1e-8 relative; sum_i c_i = 1 within 1e-7."""
    model = _model(mixture={"distribution": "uniform", "d_alpha": 0.25})
    problem = _problem(model)
    system = problem.system
    system.set_state(problem.well_mixed())
    mass0 = problem.integrals.mass(system.C)
    TimeStepper(system, StepControl(scheme="cn", dt=0.05)).run(0.1 * 2 * math.pi)
    mass = problem.integrals.mass(system.C_old)
    assert model.n == 4
    assert np.abs(mass - mass0).max() / mass0.min() < 1e-8
    assert system.sum_drift(system.C_old) < 1e-7
    lo, hi = system.bounds(system.C_old)
    assert lo < model.fractions.min() - 0.05  # segregation happened
    assert -0.02 < lo and hi < 1.02


@pytest.mark.parametrize("supg_tau", ["steady", "transient"])
def test_precomputed_split_and_whole_assembly_agree(supg_tau):
    """Three assembly paths of the same discrete problem give the same state to 1e-9."""
    model = _model(mixture={"distribution": "uniform", "d_alpha": 0.25})
    states = []
    for assembly in tumbler_problem.ASSEMBLY_MODES:
        problem = tumbler_problem.TumblerProblem(model, **COARSE, dt=0.05, supg_tau=supg_tau,
                                                 assembly=assembly, picard=PicardOptions(tol=1e-11))
        system = problem.system
        system.set_state(problem.well_mixed())
        TimeStepper(system, StepControl(scheme="cn", dt=0.05)).run(0.5)
        states.append(system.C_old[: system.n_owned].copy())
    spread = MPI.COMM_WORLD.allreduce(np.ptp(states[0], axis=0).max(), op=MPI.MAX)
    worst = MPI.COMM_WORLD.allreduce(max(np.abs(s - states[0]).max() for s in states[1:]),
                                     op=MPI.MAX)
    assert spread > 0.1  # segregated, so agreement is not trivial
    assert worst < 1e-9


def test_one_picard_sweep_is_second_order_and_conservative():
    """Linearly implicit CN (one sweep, w_p from the extrapolated state) vs iterated Picard.

    Per-species volume stays exact (each solve is conservative); the difference from the
    converged run and the sum-c drift are O(dt^2): halving dt divides both by > 3.
    """
    model = _model(mixture={"distribution": "uniform", "d_alpha": 0.25})
    results = {}
    for dt in (0.04, 0.02):
        for sweeps in (None, 1):
            problem = tumbler_problem.TumblerProblem(model, **COARSE, dt=dt, supg_tau="steady",
                                                     picard=PicardOptions(tol=1e-11, sweeps=sweeps))
            system = problem.system
            system.set_state(problem.well_mixed())
            mass0 = problem.integrals.mass(system.C)
            TimeStepper(system, StepControl(scheme="cn", dt=dt)).run(0.8)
            mass = problem.integrals.mass(system.C_old)
            assert np.abs(mass - mass0).max() / mass0.min() < 1e-10
            results[dt, sweeps] = (system.C_old[: system.n_owned].copy(),
                                   system.sum_drift(system.C_old))
    comm = MPI.COMM_WORLD
    gap = {dt: comm.allreduce(np.abs(results[dt, 1][0] - results[dt, None][0]).max(),
                              op=MPI.MAX) for dt in (0.04, 0.02)}
    drift = {dt: results[dt, 1][1] for dt in (0.04, 0.02)}
    assert gap[0.04] > 3.0 * gap[0.02] and gap[0.02] < 1e-3
    assert drift[0.04] > 3.0 * drift[0.02] and drift[0.02] < 1e-3
    assert results[0.02, None][1] < 1e-9  # iterated: sum c = 1 to the Picard tolerance


def test_rotation_smearing_decreases_with_mesh_size():
    coarse = tumbler_problem.rotation_smearing(h_layer=0.05, h_bed=0.1, dt=0.1)
    fine = tumbler_problem.rotation_smearing(h_layer=0.025, h_bed=0.05, dt=0.05)
    # measured 0.212 -> 0.042 (rate ~2.3; the step hardly matters for this steady pattern);
    # the default settings (h = 0.01, dt = 0.001): see benchmarks/results/tumbler.md
    assert fine < 0.3 * coarse
    assert fine < 0.06


def test_rotation_smearing_at_the_default_settings():
    """The scene defaults smear a steady pattern by 0.20 % per rotation (BENCHMARKS.md)."""
    numerics = validate({}, tumbler_problem.SCHEMA).numerics
    smearing = tumbler_problem.rotation_smearing(h_layer=numerics.h_layer, h_bed=numerics.h_bed,
                                                 dt=numerics.dt, scheme=numerics.scheme,
                                                 supg_tau=numerics.supg_tau)
    assert smearing < 0.003


@pytest.mark.parametrize(
    ("sections", "field"),
    [({"numerics": {"h_layer": 0.2, "h_bed": 0.3}}, "numerics.h_layer"),
     ({"tumbler": {"delta0": "40 mm"}}, "tumbler.delta0"),
     ({"mixture": {"distribution": "discrete"}}, "mixture.values"),
     ({"mixture": {"a_min": 2.0, "a_max": 1.0}}, "mixture.a_max")],
)
def test_bad_inputs_name_the_field(sections, field, mpi_tmp_path):
    out = OutputDir.create(mpi_tmp_path / "bad", comm=MPI.COMM_WORLD)
    with pytest.raises(FemsegError) as info:
        tumbler.run(sections, out, comm=MPI.COMM_WORLD, quiet=True)
    assert info.value.field == field


def _layer_centroids(problem):
    """z~ of each species' centre of volume inside the flowing layer."""
    comm, system = problem.comm, problem.system
    chi, z = problem.flow.layer_indicator, ufl.SpatialCoordinate(problem.mesh)[1]
    c = fem.Function(problem.V)
    out = []
    for i in range(system.n):
        c.x.array[:] = system.C_old[:, i]
        num = comm.allreduce(fem.assemble_scalar(fem.form(chi * c * z * ufl.dx)), op=MPI.SUM)
        den = comm.allreduce(fem.assemble_scalar(fem.form(chi * c * ufl.dx)), op=MPI.SUM)
        out.append(num / den)
    return out


@pytest.mark.parametrize(("mixture", "rising"), [
    ({"property": "density", "distribution": "discrete", "values": [1.0, 2.0],
      "rho0": "2500 kg/m^3"}, 0),  # the light species rises, the heavy one sinks (eq. 3.12)
    ({"distribution": "discrete", "values": [0.5, 1.0]}, 1),  # the large species rises (eq. 3.3)
])
def test_segregation_direction_in_the_layer(mixture, rising):
    """From a well-mixed start the rising species' centre of volume in the layer moves up and
    the other's down (measured after t~ = 0.5: 0.0078 apart for density, 0.0135 for size, about
    the mixed centroid -4 eps/(3 pi)). A sign error in S, in its scaling or in n_hat fails."""
    model = _model(mixture=mixture)
    if mixture.get("property") == "density":
        assert model.segregation[0, 1] > 0.0  # w_p is upward-positive: the light species 0 rises
        assert model.a.tolist() == [1.0, 2.0]
    problem = _problem(model)
    problem.system.set_state(problem.well_mixed())
    TimeStepper(problem.system, StepControl(scheme="cn", dt=0.05)).run(0.5)
    z_up, z_down = (_layer_centroids(problem)[k] for k in (rising, 1 - rising))
    mixed = -4.0 * model.kinematics.eps / (3.0 * math.pi)
    assert z_up - z_down > 0.003
    assert z_down < mixed < z_up


def _scene_config(**run):
    return {"mixture": BIDISPERSE, "numerics": {**COARSE, "dt": 0.1, "picard_sweeps": 0},
            "run": {"rotations": [0.0, 0.25], "until_steady": False, "checkpoint_every": 5,
                    "line_points": 21, **run},
            "outputs": {"fields": False, "figures": False},
            "data": [{"rotation": 0.25, "r": [0.5, 0.8], "value": [0.7, 0.8]}]}


def _final_state(directory):
    with np.load(sorted((directory / "checkpoint").glob("step_*.npz"))[-1]) as data:
        return data["C_old"]


def test_scene_resume_matches_uninterrupted_run(mpi_tmp_path, monkeypatch):
    comm = MPI.COMM_WORLD
    straight = OutputDir.create(mpi_tmp_path / "straight", comm=comm)
    summary = tumbler.run(_scene_config(), straight, comm=comm, quiet=True)
    assert summary["status"] == "complete"
    assert summary["conservation"]["worst"] < 1e-8
    assert summary["sum_drift"] < 1e-7
    assert len(summary["rmsd"]) == 1 and 0.0 < summary["rmsd"][0]["rmsd_bed"] < 0.5

    killed = OutputDir.create(mpi_tmp_path / "killed", comm=comm)
    original = timestepping.TimeStepper._checkpoint

    def checkpoint_then_die(self):
        original(self)
        if self.checkpoints_written == 2:
            raise KeyboardInterrupt  # Ctrl-C after the second checkpoint

    monkeypatch.setattr(timestepping.TimeStepper, "_checkpoint", checkpoint_then_die)
    with pytest.raises(RunInterrupted):
        tumbler.run(_scene_config(), killed, comm=comm, quiet=True)
    monkeypatch.undo()
    resumed = tumbler.run(_scene_config(), OutputDir(killed.path, comm), comm=comm, quiet=True,
                          resume=True)
    assert resumed["resumed"] and resumed["solver"]["steps"] == summary["solver"]["steps"]
    for got, want in zip(resumed["rmsd"], summary["rmsd"], strict=True):
        assert got["rotation"] == want["rotation"]
        assert abs(got["rmsd_bed"] - want["rmsd_bed"]) < 1e-10
    if comm.rank == 0:
        assert np.abs(_final_state(killed.path) - _final_state(straight.path)).max() < 1e-10
        line = "profiles/line_rot_0.25.csv"
        got = np.loadtxt(killed.path / line, delimiter=",", skiprows=1)
        want = np.loadtxt(straight.path / line, delimiter=",", skiprows=1)
        assert np.abs(got - want).max() < 1e-10
    with pytest.raises(FemsegError, match="(another|different) configuration"):
        tumbler.run(_scene_config(line_points=11, rotations=[0.0, 0.3]),
                    OutputDir(killed.path, comm), comm=comm, quiet=True, resume=True)


@pytest.mark.parametrize("measure", ["mean", "snapshot"])
def test_steady_state_is_detected(mpi_tmp_path, measure):
    """A diffusive bidisperse case (D = 10 mm^2/s: c stays in [0.14, 0.86] on the coarse mesh)
    becomes steady within 6 rotations by either measure; the run stops there."""
    comm = MPI.COMM_WORLD
    out = OutputDir.create(mpi_tmp_path / "steady", comm=comm)
    config = _scene_config(rotations=[0.0, 1.0], until_steady=True, max_rotations=6,
                           steady_tol=0.05, checkpoint_every=1000, steady_measure=measure)
    config["numerics"]["dt"] = 0.2
    config["diffusion"] = {"D": 10.0}
    del config["data"]  # compared at rotation 0.25, not an output here (refused as bad input)
    summary = tumbler.run(config, out, comm=comm, quiet=True)
    key = {"mean": "change", "snapshot": "snapshot"}[measure]
    changes = [c[key] for c in summary["steady"]["rotations"]]
    assert summary["steady"]["detected"]
    assert changes[-1] < 0.05 <= changes[0]
    assert summary["time"]["rotations"] == pytest.approx(summary["steady"]["rotation"])
    if comm.rank == 0:
        on_disk = json.loads((out.path / "summary.json").read_text())
        assert on_disk["status"] == "complete"


def test_adaptive_step_grows_with_step_independent_tau(mpi_tmp_path):
    """With ``supg_tau = "steady"`` the step-doubling controller can grow dt on the tumbler.

    Measured: 17 steps, dt 0.01 -> 0.23, 0.5 s. With the transient tau (2/dt in tau) the spatial
    scheme changes with dt and the step-doubling estimate sees that change: at tol = 1e-3 the same
    quarter rotation did not finish in 500 s.
    """
    cfg = {"mixture": BIDISPERSE,
           "numerics": {**COARSE, "dt": 0.01, "adaptive": True, "tol": 1e-2, "supg_tau": "steady"},
           "run": {"rotations": [0.0, 0.25], "until_steady": False, "line_points": 21},
           "outputs": {"fields": False, "figures": False}}
    out = OutputDir.create(mpi_tmp_path / "adaptive", comm=MPI.COMM_WORLD)
    summary = tumbler.run(cfg, out, comm=MPI.COMM_WORLD, quiet=True)
    solver = summary["solver"]
    assert solver["dt_used_max"] > 10 * cfg["numerics"]["dt"]
    assert solver["steps"] < 60
    assert solver["error_max"] <= cfg["numerics"]["tol"]
    assert np.isclose(solver["t"], 0.5 * math.pi)


def test_one_sweep_scene_iterates_its_start_up(mpi_tmp_path):
    """From the well-mixed start w_p switches on at t = 0: one linearly implicit sweep per step
    drifts sum c by 3.3e-3 in the first steps here (h 0.025:0.05, dt 0.02); the scene iterates
    the steps before t~ = STARTUP and drifts 8.7e-4, within its stated 20 dt^2 tolerance."""
    comm = MPI.COMM_WORLD
    mix = {"distribution": "discrete", "values": [0.5, 1.0]}
    numerics = {"h_layer": 0.025, "h_bed": 0.05, "dt": 0.02}
    problem = tumbler_problem.TumblerProblem(_model(mixture=mix), **numerics,
                                             picard=PicardOptions(sweeps=1))
    system = problem.system
    system.set_state(problem.well_mixed())
    drift = []
    TimeStepper(system, StepControl(scheme="cn", dt=0.02)).run(
        0.3, on_step=lambda stepper: drift.append(system.sum_drift(system.C_old)))
    config = {"mixture": mix, "numerics": {**numerics, "picard_sweeps": 1},
              "run": {"rotations": [0.0, 0.3 / (2 * math.pi)], "until_steady": False,
                      "line_points": 5},
              "outputs": {"fields": False, "figures": False, "profiles": False}}
    summary = tumbler.run(config, OutputDir.create(mpi_tmp_path / "s", comm=comm), comm=comm,
                          quiet=True)
    assert summary["solver"]["picard"] > summary["solver"]["steps"]  # the start-up iterated
    assert summary["sum_drift"] < 0.4 * max(drift)
    limit = tumbler.sum_tolerance(picard_sweeps=1, picard_tol=1e-8, dt=0.02)
    assert summary["checks"]["sum_c"]["limit"] == pytest.approx(limit) == 1e-6 + 20 * 0.02**2
    assert summary["sum_drift"] < limit


def test_garbage_ends_as_failed_and_keeps_outputs(mpi_tmp_path):
    """Issue 14: dt = 1.0 leaves [-1e-3, 1 + 1e-3] (and drifts sum c): the run fails its checks
    (RunFailed, exit status 3) instead of reporting success, and its outputs are kept."""
    comm = MPI.COMM_WORLD
    out = OutputDir.create(mpi_tmp_path / "garbage", comm=comm)
    config = {"mixture": BIDISPERSE, "numerics": {**COARSE, "dt": 1.0},
              "run": {"rotations": [0.0, 1.0], "until_steady": False, "line_points": 11},
              "outputs": {"fields": False}}
    with pytest.raises(RunFailed) as info:
        tumbler.run(config, out, comm=comm, quiet=True)
    assert "bounds" in info.value.checks
    if comm.rank == 0:
        summary = json.loads((out.path / "summary.json").read_text())
        assert summary["status"] == "failed"
        assert not summary["checks"]["bounds"]["ok"] and summary["checks"]["volume"]["ok"]
        lo, hi = summary["checks"]["bounds"]["value"]
        assert lo < -1e-3 or hi > 1 + 1e-3
        assert (out.path / "maps.png").stat().st_size > 0
