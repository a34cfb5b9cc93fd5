"""Hopper discharge scene on a small hopper: no false segregation, budgets, the seed's pattern."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import copy
import io

import numpy as np
import pytest
from mpi4py import MPI

from femseg.config import validate
from femseg.errors import FemsegError
from femseg.output import OutputDir, atomic_write_bytes
from femseg.scenes import hopper

# a small hopper (W = 120 mm, H = 150 mm, delta = 18 mm) emptied at 4000 mm^2/s in ~2.3 s
MINI = {
    "hopper": {"W": 120.0, "W_o": 24.0, "H": 150.0, "Q": 4000.0, "delta": 6.0},
    "mixture": {"distribution": "discrete", "values": [1.0, 2.0], "d0": 2.0},
    "numerics": {"h_layer": 5.0, "h_bulk": 12.0, "h_kinematics": 6.0, "dt": 0.05},
    "run": {"times": [0.0, 2.4], "layer_times": [1.0], "heights": [20.0, 40.0],
            "line_points": 41, "checkpoint_every": 10},
    "outputs": {"fields": False, "figures": False},
}


def mini(**sections):
    """MINI with sections updated, e.g. ``mini(segregation={"enabled": False})``."""
    config = copy.deepcopy(MINI)
    for name, values in sections.items():
        config.setdefault(name, {}).update(values)
    return config


def _width_profile(path, column):
    data = np.genfromtxt(path, delimiter=",", names=True)
    return data[f"x_mm_{column}"], data[f"abar_{column}"]


@pytest.mark.parametrize(("section", "values", "field"), [
    ("hopper", {"H": 90.0}, "hopper.H"),
    ("hopper", {"eta": 70.0}, "hopper.eta"),
    ("hopper", {"W_o": 130.0}, "hopper.W_o"),
    ("numerics", {"h_layer": 12.0}, "numerics.h_layer"),
    ("initial", {"state": "file"}, "initial.file"),
])
def test_bad_inputs_name_the_field(section, values, field, mpi_tmp_path):
    out = OutputDir.create(mpi_tmp_path / "bad", comm=MPI.COMM_WORLD)
    with pytest.raises(FemsegError, match=f"^{field.replace('.', '[.]')}"):
        hopper.run(mini(**{section: values}), out, comm=MPI.COMM_WORLD, quiet=True)


def test_no_false_segregation_through_motion_and_remeshing(mpi_tmp_path):
    """Segregation off, mixed start: the discharge keeps the feed PSD, budgets close."""
    out = OutputDir.create(mpi_tmp_path / "off", comm=MPI.COMM_WORLD)
    s = hopper.run(mini(segregation={"enabled": False}), out, comm=MPI.COMM_WORLD, quiet=True)
    assert s["status"] == "complete"
    assert s["remesh"]["count"] >= 3  # measured 12 (quality, the kink window, the switch)
    ratio = np.asarray(s["discharge"]["a_d_over_a_t"])
    assert np.max(np.abs(ratio - 1.0)) < 1e-6  # measured 4e-16
    assert s["budget"]["worst"] < 1e-6  # measured 5e-13
    assert s["time"]["V_d_over_V_t"] > 0.9  # measured 0.907: layer bottom at the outlet
    # a constant stays constant (exact discrete GCL, exact streamlines) up to the merge of the
    # corner with the wall kink just before the switch: measured 3e-10
    lo, hi = s["concentration"]["min"], s["concentration"]["max"]
    assert abs(lo - 0.5) < 1e-8 and abs(hi - 0.5) < 1e-8


def test_mixed_start_segregates_along_the_centre_line(mpi_tmp_path):
    """Segregation on: a_d/a_t stays within a few percent of 1, large particles collect along
    the centre line below the V's low point (the seed's fig. 5.2), budgets close."""
    comm = MPI.COMM_WORLD
    out = OutputDir.create(mpi_tmp_path / "on", comm=comm)
    s = hopper.run(mini(), out, comm=comm, quiet=True)
    assert s["status"] == "complete"
    ratio = np.asarray(s["discharge"]["a_d_over_a_t"])
    assert 1e-3 < np.max(np.abs(ratio - 1.0)) < 0.05  # measured 6.3e-3
    assert s["budget"]["worst"] < 1e-6  # measured 4e-13
    assert s["sum_drift"] < 1e-3  # one Picard sweep: O(dt^2); measured 5e-4 (1:2 sizes)
    assert max(e["identity"] for e in s["exchange_identity"]) < 1e-10
    for d in s["descent"]:  # the mesh follows the V of MOVING §3
        assert d["z_c_mesh"] == pytest.approx(d["z_c"], abs=1e-12)
        assert d["area_mesh"] == pytest.approx(d["area"], rel=1e-12)
    if comm.rank == 0:
        _, a = _width_profile(out.path / "profiles" / "width_t2.4.csv", "40")
        centre, side = a[-1], np.nanmean(a[: len(a) // 2])
        assert centre > 1.05 * side  # measured 3.33 mm against 2.97 mm (mean 3 mm)


def test_initial_state_from_a_file(mpi_tmp_path):
    """A state file (node coordinates in mm, concentrations) sets the initial field: a field
    linear in z is interpolated exactly, so the initial volumes are its exact integrals."""
    comm = MPI.COMM_WORLD
    path = mpi_tmp_path / "state.npz"
    x, z = np.meshgrid(np.linspace(-1.0, 121.0, 31), np.linspace(-1.0, 201.0, 51))
    c0 = z.ravel() / 200.0
    if comm.rank == 0:
        buffer = io.BytesIO()
        np.savez(buffer, x_mm=x.ravel(), z_mm=z.ravel(), C=np.column_stack([c0, 1.0 - c0]))
        atomic_write_bytes(path, buffer.getvalue())
    comm.barrier()
    out = OutputDir.create(mpi_tmp_path / "file", comm=comm)
    s = hopper.run(mini(initial={"state": "file", "file": str(path)},
                        run={"t_end": 0.1, "times": [0.0]}), out, comm=comm, quiet=True)
    g = hopper.build_model(hopper.validate(mini(), hopper.SCHEMA)).geometry
    vertices = g.polygon(g.z_c0)  # int z dA by the shoelace first moment, in m^3
    xv, zv = vertices.T
    cross = xv * np.roll(zv, -1) - np.roll(xv, -1) * zv
    moment = np.sum((zv + np.roll(zv, -1)) * cross) / 6.0
    initial = np.asarray(s["budget"]["initial"])
    assert initial[0] == pytest.approx(moment / 0.2, rel=1e-10)
    assert initial.sum() == pytest.approx(g.half_volume, rel=1e-12)


@pytest.mark.parametrize("numerics", [{}, {"dt": 0.005, "picard_sweeps": 2}],
                         ids=["dt0.05", "dt0.005"])
def test_corner_window_one_step_no_sliver_backward_euler(numerics, mpi_tmp_path, monkeypatch):
    """Up to the switch the cells between the surface's corner and the wall kink collapse. The
    run remeshes as the corner enters the last kink_gap above the kink, builds no mesh with the
    corner inside that window (a sliver: fig. 5.7's fill had a quality remesh 0.065 mm above, and
    the collapsing step left c = -0.30), crosses the window in one step whatever dt (at dt = 0.005
    the window is 7.5 steps of dt: taken in steps of dt, c reached [-1.63, 2.33]), and takes the
    steps from h_layer above the kink to the switch by backward Euler (Crank-Nicolson rang there:
    c = -0.087 in fig. 5.7's fill)."""
    comm = MPI.COMM_WORLD
    built, steps = [], []
    build, prepare = hopper.HopperDischarge.build, hopper._TimedProblem.prepare

    def recording_build(self, recipe, generation):
        built.append(float(recipe["z_c"]))
        return build(self, recipe, generation)

    def recording_prepare(self, t, h, scheme):  # what the step is really taken with
        steps.append((t, h, scheme))
        return prepare(self, t, h, scheme)

    monkeypatch.setattr(hopper.HopperDischarge, "build", recording_build)
    monkeypatch.setattr(hopper._TimedProblem, "prepare", recording_prepare)
    config = mini(run={"times": [0.0, 2.0], "layer_times": [1.0], "heights": [20.0]},
                  numerics=numerics)
    s = hopper.run(config, OutputDir.create(mpi_tmp_path / "window", comm=comm), comm=comm,
                   quiet=True)
    assert s["status"] == "complete"
    g = hopper.build_model(validate(config, hopper.SCHEMA)).geometry
    gap = 0.25 * 5.0e-3  # kink_gap = h_layer / 4
    above = [z - g.z_switch for z in built]
    assert not [a for a in above if 1e-9 < a < gap * (1.0 - 1e-9)]  # no sliver
    assert any(abs(a - gap) < 1e-12 for a in above)  # the window's entry
    entry, switch = g.time_of(g.z_switch + gap), g.t_switch
    inside = [(t, h) for t, h, _ in steps if entry - 1e-9 <= t < switch - 1e-9]
    assert len(inside) == 1 and inside[0][0] + inside[0][1] == pytest.approx(switch, abs=1e-9)
    euler_from = g.time_of(g.z_switch + 5.0e-3)  # h_layer above the kink
    near = [sch for t, h, sch in steps if t < switch and t + h > euler_from]
    assert near and set(near) == {"euler"}
    assert {sch for t, h, sch in steps if not (t < switch and t + h > euler_from)} == {"cn"}
