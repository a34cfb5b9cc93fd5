"""Hopper scene with a [fill] section: centre filling, hand-over to the V, discharge (small)."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import numpy as np
import pytest
from mpi4py import MPI

from femseg.errors import FemsegError
from femseg.output import OutputDir
from femseg.scenes import hopper
from test_discharge_scene import mini

# the small hopper of test_discharge_scene (W = 120 mm, H = 150 mm, 1 and 2 mm... 4 mm sizes)
# filled at the centre over 12 mm by heaps 18-54 mm long (3 sampled lengths, a coarse march)
FILL = {"W_f": 12.0, "delta": 6.0, "heights": 3, "n_z": 30, "dx": 0.02, "dz": 3.0, "n_x": 40}


def fill_config(**sections):
    return mini(fill=dict(FILL), **sections)


def test_mixed_feed_without_segregation_fills_and_discharges_at_the_feed(mpi_tmp_path):
    """Segregation off: both stages and the hand-over create no false segregation; the filled
    cells hold the fed volumes; the discharge keeps the feed PSD."""
    comm = MPI.COMM_WORLD
    out = OutputDir.create(mpi_tmp_path / "off", comm=comm)
    s = hopper.run(fill_config(segregation={"enabled": False}), out, comm=comm, quiet=True)
    assert s["status"] == "complete"
    f = s["fill"]
    assert f["budget"]["worst"] < 1e-6  # measured 1.9e-15
    assert f["sum_drift"] < 1e-12  # measured 0
    assert np.max(np.abs(np.asarray(f["handover"]["change_vs_fed"]))) < 1e-12  # 6.6e-16
    assert f["handover"]["p1"]["p1_defect_worst"] < 1e-12  # measured 8e-16
    ratio = np.asarray(s["discharge"]["a_d_over_a_t"])
    assert np.max(np.abs(ratio - 1.0)) < 1e-6  # measured 2.2e-16
    assert s["discharge"]["a_t"] == pytest.approx(3.0, rel=1e-12)  # the feed's mean (mm)
    assert s["budget"]["worst"] < 1e-6


def test_centre_filled_discharge_small_first_large_at_the_end(mpi_tmp_path):
    """Segregation on: fines near the centre, coarse at the walls (the filled map); the
    discharge releases small particles first (a_d/a_t < 1) and large ones at the end; the
    crossover is reported (measured V_d/V_t = 0.81 at this size; the experiment: ~0.5)."""
    comm = MPI.COMM_WORLD
    out = OutputDir.create(mpi_tmp_path / "on", comm=comm)
    s = hopper.run(fill_config(), out, comm=comm, quiet=True)
    assert s["status"] == "complete"
    f = s["fill"]
    assert f["budget"]["worst"] < 1e-6  # measured 3.3e-15
    assert f["sum_drift"] < 1e-12
    assert f["mean"]["cell_min"] < 2.7 and f["mean"]["cell_max"] > 3.6  # 2.60, 3.69 mm
    # the V adds continued (coarse) fill near the walls and leaves out the peak: measured +-3.8 %
    change = np.asarray(f["handover"]["change_vs_fed"])
    assert change[0] < -0.01 < 0.01 < change[1]
    assert f["handover"]["p1"]["p1_defect_worst"] < 2e-3  # P1 on the mesh: measured 7.9e-4
    d = s["discharge"]
    ratio, frac = np.asarray(d["a_d_over_a_t"]), np.asarray(d["V_d_over_V_t"])
    assert np.all(ratio[(frac > 0.05) & (frac < 0.6)] < 0.995)  # measured 0.96 - 0.99
    assert ratio[-1] > 1.05  # measured 1.126
    assert 0.3 < d["crossover"] < 0.95  # measured 0.805
    samples = np.asarray(s["samples"]["mean_over_a_t"])
    assert samples.size == 9 and samples[0] < 1.0 < samples[-1]
    assert s["budget"]["worst"] < 1e-6
    if comm.rank == 0:
        with np.load(out.path / "fill" / "state_filled.npz") as state:  # a state file
            assert state["C"].shape == (f["cells_filled"], 2)
        data = np.genfromtxt(out.path / "fill" / "deposits.csv", delimiter=",", names=True)
        assert data.size == FILL["n_x"] + 1


def test_modulated_fill_alternates_its_deposit(mpi_tmp_path):
    """A modulated feed (fast/slow at the same mean rate): the fill holds the fed volumes, the
    bands of the phases deposit different heaps (the thicker fast layer, Lambda ~ 1/delta^2,
    carries its fines further down the heap)."""
    comm = MPI.COMM_WORLD
    out = OutputDir.create(mpi_tmp_path / "mod", comm=comm)
    config = fill_config(run={"t_end": 0.1, "times": [0.0], "layer_times": [0.05]})
    config["fill"]["modulation"] = {"ratio": 6.0, "period": 2.0, "duty": 0.3}
    s = hopper.run(config, out, comm=comm, quiet=True)
    assert s["status"] == "complete"
    f = s["fill"]
    assert f["budget"]["worst"] < 1e-6
    assert not f["feed"]["steady"] and f["feed"]["mean_rate_mm2_s"] == pytest.approx(1600.0)
    fast, slow = ([h for h in f["heaps"] if h["phase"] == n][-1] for n in ("fast", "slow"))
    assert fast["delta_mm"] > 6.0 > slow["delta_mm"]
    assert fast["Lambda_max"] < slow["Lambda_max"]
    # the fast layer's fines reach mid-heap (measured mean a~ there 1.37 against 1.46 slow)
    assert fast["bottom_mean"][1] < slow["bottom_mean"][1] - 0.03
    assert fast["tau"] > 0.0 and slow["tau"] > 0.0


@pytest.mark.parametrize(("section", "values", "field"), [
    ("fill", {"W_f": 130.0}, "fill.W_f"),
    ("fill", {"heap_numerics": {"n_cells": 4}}, "fill.heap_numerics.n_cells"),
    ("initial", {"state": "file", "file": "x.npz"}, "initial.state"),
])
def test_bad_fill_inputs_name_the_field(section, values, field, mpi_tmp_path):
    comm = MPI.COMM_WORLD
    config = fill_config()
    config.setdefault(section, {}).update(values)
    out = OutputDir.create(mpi_tmp_path / "bad", comm=comm)
    with pytest.raises(FemsegError, match=f"^{field.replace('.', '[.]')}"):
        hopper.run(config, out, comm=comm, quiet=True)


def _fill_only(config):
    """The fill stage of a hopper scene file alone (no discharge)."""
    from femseg.config import validate
    from femseg.scenes.hopper_fill import compute_fill
    from femseg.scenes.mixture_input import build_mixture

    p = validate(config, hopper.SCHEMA)
    model = hopper.build_model(p)
    return compute_fill(p, geometry=model.geometry, mixture=build_mixture(p.mixture),
                        segregation_mm=model.segregation * 1e3, d_bar_mm=model.d_bar * 1e3,
                        comm=MPI.COMM_WORLD).report


def test_modulated_fill_is_layered_with_the_feed_period_the_steady_fill_is_not():
    """Along a vertical line through the heaps of the vertical section the steady fill deposits
    one profile (constant mean size); a modulated feed alternates its phases' deposits with the
    period q period/W in height (the surface rises at q/W). Both hold the fed volumes, which
    fill the V exactly."""
    tall = {"H": 200.0}  # a vertical section above the kink stage: 83 mm of the line
    steady = _fill_only(fill_config(hopper=tall))
    config = fill_config(hopper=tall)
    config["fill"]["modulation"] = {"ratio": 6.0, "period": 0.5, "duty": 0.3}
    modulated = _fill_only(config)
    assert steady["stratification"]["amplitude"] < 1e-12  # measured 0
    assert steady["stratification"]["period_mm"] is None
    layers = modulated["stratification"]
    assert layers["amplitude"] > 0.03  # measured 0.073 of the mean size
    assert layers["expected_period_mm"] == pytest.approx(1600.0 * 0.5 / 120.0)
    assert layers["period_mm"] == pytest.approx(layers["expected_period_mm"], rel=0.01)  # 2e-4
    for f in (steady, modulated):
        assert f["budget"]["worst"] < 1e-9  # every species' fed volume in the cells: ~1e-15
        assert f["budget"]["area"] == pytest.approx(f["budget"]["area_exact"], rel=1e-12)
        assert f["handover"]["v_area"] == pytest.approx(f["handover"]["v_area_exact"], rel=1e-9)
    assert modulated["feed"]["mean_rate_mm2_s"] == pytest.approx(1600.0, rel=1e-12)


def _demo_table():
    """``demos/hopper_fill_modulated.py``'s sweep table at its CI size (the seed's hopper)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "demos" / "hopper_fill_modulated.py"
    spec = importlib.util.spec_from_file_location("hopper_fill_modulated", path)
    demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(demo)
    return demo.sweep_table(ci=True)


def test_ci_size_modulated_fill_discharges_complete_within_bounds(mpi_tmp_path):
    """The demo's modulated case at CI size (4 species, coarse meshes, 1 s of discharge): the
    fill is layered with the feed period (100 mm), holds its fed volumes, and the discharge
    ends complete within [-1e-3, 1 + 1e-3]."""
    comm = MPI.COMM_WORLD
    raw = _demo_table()
    raw.pop("sweep")
    raw.pop("scene")
    raw["fill"]["modulation"]["duty"] = 0.5
    raw["outputs"]["figures"] = False
    out = OutputDir.create(mpi_tmp_path / "ci", comm=comm)
    s = hopper.run(raw, out, comm=comm, quiet=True)
    assert s["status"] == "complete"
    assert -1e-3 <= s["concentration"]["min"] and s["concentration"]["max"] <= 1.0 + 1e-3
    f = s["fill"]
    assert f["budget"]["worst"] < 1e-9
    layers = f["stratification"]
    assert layers["expected_period_mm"] == pytest.approx(1600.0 * 25.0 / 400.0)
    assert layers["period_mm"] == pytest.approx(layers["expected_period_mm"], rel=0.01)
    assert layers["amplitude"] > 0.01
    assert s["budget"]["worst"] < 1e-6
