"""Bounded-heap scene (ch. 3): budgets, path agreement, deposition order, conservation identity."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import dataclasses
import json

import numpy as np
import pytest
from mpi4py import MPI

from femseg.config import validate
from femseg.errors import FemsegError
from femseg.output import OutputDir
from femseg.scenes import heap, heap_output

# nx_2d = 32: the thirds of the heap cut bottom facets (their integrals must still be exact).
COARSE = {"n_z": 40, "dx": 1.0 / 32.0, "nx_2d": 32, "nz_2d": 30, "picard_tol": 1e-9}


def _params(mixture=None, heap_section=None, numerics=None, outputs=None):
    raw = {"mixture": {"d_alpha": 0.15, **(mixture or {})},
           "heap": {"delta": 12.0, **(heap_section or {})},
           "numerics": {**COARSE, **(numerics or {})}}
    if outputs is not None:
        raw["outputs"] = outputs
    return validate(raw, heap.SCHEMA)


@pytest.fixture(scope="module")
def lognormal():
    p = _params()
    model = heap.build_model(p)
    return model, heap.march_heap(model, p.numerics), heap.solve_heap_2d(
        model, p.numerics, comm=MPI.COMM_WORLD)


@pytest.fixture(scope="module")
def density():
    p = _params(mixture={"property": "density", "distribution": "uniform", "a_min": 2.5,
                         "a_max": 7.5, "d_alpha": 0.5},
                heap_section={"q": 1700.0, "delta": 15.0},
                numerics={"n_z": 60, "dx": 0.02})
    model = heap.build_model(p)
    return model, heap.march_heap(model, p.numerics)


def test_dimensionless_groups_follow_eq_4_3():
    """Lambda = S L / delta^2 and Pe = 2 q delta / (D L), with D from eq. (5.5)."""
    model = heap.build_model(_params(heap_section={"D": 3.0, "L": 700.0}))
    g = model.groups
    assert g["L_mm"] == 700.0 and g["D_mm2_s"] == 3.0
    assert np.isclose(model.Pe, 2 * 1600.0 * 12.0 / (3.0 * 700.0))
    a = model.values
    S_ls = 0.26 * a.min() * np.log(a.max() / a.min())
    assert np.isclose(model.Lambda[-1, 0], S_ls * 700.0 / 144.0)
    raw = {"mixture": {"d_alpha": 0.15}}
    default = heap.build_model(validate(raw, heap.SCHEMA))
    d_bar = default.groups["d_bar_mm"]
    assert np.isclose(default.groups["delta_mm"], 10.0 * d_bar)
    gamma_bar = 2.3 * 1600.0 / (2.0 * default.groups["delta_mm"] ** 2)
    assert np.isclose(default.groups["D_mm2_s"], 0.1 * gamma_bar * d_bar**2)


def test_budget_closes_per_species_both_paths(lognormal):
    _, march, twod = lognormal
    for sol in (march, twod):
        assert sol.budget_error().max() <= 1e-6, sol.path
        assert np.all(sol.feed_flux > 0.0)
    assert march.budget_error().max() < 1e-12  # marching: telescoping sum, exact


def test_sum_of_concentrations_stays_one(lognormal):
    """Exact kinematics keep d(u~)/dx~ + d(w~)/dz~ = 0, so sum c = 1 up to the Picard tolerance."""
    _, march, twod = lognormal
    assert march.stats["sum_drift"] < 1e-8
    assert twod.stats["sum_drift"] < 1e-8


def test_without_segregation_the_feed_is_an_exact_solution():
    """Lambda = 0: c_i = feed fraction everywhere solves the discrete equations (continuity)."""
    p = _params(numerics={"n_z": 20, "dx": 0.1})
    model = dataclasses.replace(heap.build_model(p), Lambda=np.zeros((10, 10)))
    sol = heap.march_heap(model, p.numerics)
    assert np.abs(sol.c_bottom - model.feed).max() < 1e-10


def _path_difference(model, march, twod):
    """RMS and max difference of the bottom mean size between the two paths."""
    m = np.interp(twod.x_bottom, march.x_bottom, heap_output._mean(model, march.c_bottom))
    d = np.abs(m - heap_output._mean(model, twod.c_bottom))
    return np.sqrt(np.mean(d**2)), d.max()


def test_marching_and_2d_agree_at_coarse_resolution(lognormal):
    model, march, twod = lognormal
    spread = np.ptp(heap_output._mean(model, march.c_bottom))
    rms, worst = _path_difference(model, march, twod)
    assert rms < 0.06 * spread and worst < 0.15 * spread
    assert heap_output.compare_paths(model, march, twod)["deposited_pdf_max_rel_diff"] < 0.08


def test_path_difference_shrinks_with_refinement():
    """Both paths converge to one solution: the difference falls ~linearly with h and dx."""
    rms = []
    for n in (15, 30):
        p = _params(mixture={"d_alpha": 0.3},
                    numerics={"n_z": 30, "dx": 1.0 / n, "nx_2d": n, "nz_2d": 30})
        model = heap.build_model(p)
        march = heap.march_heap(model, p.numerics)
        rms.append(_path_difference(model, march, heap.solve_heap_2d(model, p.numerics,
                                                                     comm=MPI.COMM_WORLD))[0])
    assert rms[1] < 0.7 * rms[0], rms


def test_marching_is_first_order_in_dx():
    """Backward Euler in x~: halving dx halves the error of the bottom curve."""
    def bottom(dx):
        p = _params(mixture={"d_alpha": 0.3}, numerics={"n_z": 40, "dx": dx, "scheme": "euler"})
        model = heap.build_model(p)
        sol = heap.march_heap(model, p.numerics)
        return np.interp(np.linspace(0.1, 1.0, 10), sol.x_bottom,
                         heap_output._mean(model, sol.c_bottom))

    ref = bottom(1.0 / 640.0)
    errors = [np.abs(bottom(dx) - ref).max() for dx in (1.0 / 20.0, 1.0 / 40.0, 1.0 / 80.0)]
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((rates > 0.8) & (rates < 1.3)), rates


def test_crank_nicolson_marching_is_second_order_and_conservative():
    """CN (gamma~ at the step midpoint, Euler start-up): deposited pdfs converge at second order."""
    def pdfs(dx):
        p = _params(mixture={"d_alpha": 0.3}, numerics={"n_z": 40, "dx": dx, "scheme": "cn"})
        model = heap.build_model(p)
        sol = heap.march_heap(model, p.numerics)
        assert sol.budget_error().max() < 1e-12 and sol.stats["sum_drift"] < 1e-8
        dist = heap_output.deposited_distributions(model, sol)
        return np.array([dist[t] for t in heap_output.THIRDS])

    ref = pdfs(1.0 / 320.0)
    errors = [np.abs(pdfs(dx) - ref).max() for dx in (1.0 / 20.0, 1.0 / 40.0, 1.0 / 80.0)]
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(rates > 1.7), rates


def test_larger_particles_deposit_further_downstream(lognormal):
    model, march, twod = lognormal
    for sol in (march, twod):
        means = heap_output._summarise(model, sol)["deposited_mean"]
        assert means["upstream"] < means["midstream"] < means["downstream"]
        curve = heap_output._mean(model, sol.c_bottom)
        start = int(np.argmin(curve))  # after the inlet transient the bottom mean only rises
        assert sol.x_bottom[start] < 0.5
        assert np.all(np.diff(curve[start:]) > 0.0)
        assert curve[-1] > model.groups["feed_mean"] > curve[start]


def test_deposited_thirds_have_ordered_medians(lognormal):
    """Upstream deposits are finer than midstream, midstream finer than downstream (fig. 3.4).

    (Not stochastically ordered: large particles that start low in the layer deposit upstream.)
    """
    model, march, twod = lognormal
    for sol in (march, twod):
        dist = heap_output.deposited_distributions(model, sol)
        medians = [np.interp(0.5, np.cumsum(dist[t] * model.weights), model.a)
                   for t in heap_output.THIRDS]
        assert medians[0] < medians[1] < medians[2]


def test_flux_weighted_deposits_reproduce_the_feed(lognormal):
    """Everything fed deposits (x_end = 1): sum_T share_T p_T = feed fractions."""
    model, march, twod = lognormal
    for sol in (march, twod):
        dist = heap_output.deposited_distributions(model, sol)
        mixed = sum(share * dist[t] for share, t in zip(dist["share"], heap_output.THIRDS))
        assert np.allclose(mixed, dist["feed"], rtol=1e-6, atol=0.0), sol.path
        assert np.isclose(np.dot(dist["feed"], model.weights), 1.0)


def test_density_heavy_particles_deposit_upstream(density):
    model, sol = density
    means = heap_output._summarise(model, sol)["deposited_mean"]
    assert means["upstream"] > means["midstream"] > means["downstream"]
    assert sol.budget_error().max() < 1e-12
    assert np.isclose(model.groups["d_bar_mm"], 3.0)


def test_gauss_species_rule_matches_midpoint_curve():
    """A few Gauss species reproduce the many-species midpoint bottom curve."""
    curves = []
    x = np.linspace(0.0, 1.0, 21)
    for mixture in ({"d_alpha": 0.03}, {"rule": "gauss", "n_nodes": 8}):
        p = _params(mixture=mixture, numerics={"n_z": 40, "dx": 0.05})
        model = heap.build_model(p)
        sol = heap.march_heap(model, p.numerics)  # adaptive steps: compare on one grid
        curves.append(np.interp(x, sol.x_bottom, heap_output._mean(model, sol.c_bottom)))
    assert np.abs(curves[0] - curves[1]).max() / curves[0].mean() < 0.01


@pytest.mark.parametrize(
    ("section", "key", "value", "field"),
    [
        ("mixture", "distribution", "gamma", "mixture.distribution"),
        ("mixture", "a_min", 2.0, "mixture.a_max"),
        ("mixture", "d_alpha", 1.0, "mixture.d_alpha"),
        ("numerics", "path", "3d", "numerics.path"),
        ("heap", "W_F", 700, "heap.W_F"),  # bare lengths are mm (W = 690 mm)
        ("mixture", "sigma", -0.3, "mixture.sigma"),
    ],
)
def test_bad_inputs_name_the_key(section, key, value, field):
    raw = {"mixture": {}, "heap": {}, "numerics": {}}
    raw[section][key] = value
    with pytest.raises(FemsegError) as info:
        heap.build_model(validate(raw, heap.SCHEMA))
    assert info.value.field == field
    assert info.value.allowed


def test_under_resolved_layer_is_refused():
    """The Galerkin z~-direction needs a segregation cell Peclet number <= 1."""
    p = _params(numerics={"n_z": 4, "nz_2d": 4})
    model = heap.build_model(p)
    with pytest.raises(FemsegError) as info:
        heap.march_heap(model, p.numerics)
    assert info.value.field == "numerics.n_z" and "cells" in info.value.allowed
    with pytest.raises(FemsegError) as info:
        heap.solve_heap_2d(model, p.numerics, comm=MPI.COMM_WORLD)
    assert info.value.field == "numerics.nz_2d"


def test_run_writes_summary_and_profiles(mpi_tmp_path):
    p = _params(numerics={"path": "both", "n_z": 30, "dx": 0.05, "nx_2d": 15, "nz_2d": 30},
                mixture={"d_alpha": 0.3})
    out = OutputDir.create(mpi_tmp_path / "run", comm=MPI.COMM_WORLD)
    summary = heap.run(p, out, comm=MPI.COMM_WORLD, quiet=True)
    assert summary["status"] == "complete"
    assert summary["conservation_worst_relative_error"] <= 1e-6
    MPI.COMM_WORLD.barrier()
    written = json.loads((out.path / "summary.json").read_text())
    for key in ("inputs", "groups", "ranks", "species", "march", "2d", "comparison",
                "wall_time_s"):
        assert key in written
    for path in ("march", "2d"):
        stats = written[path]
        assert stats["budget"]["worst_relative_error"] <= 1e-6
        assert stats["dofs_total"] > 0 and stats["picard_iterations_total"] > 0
        csv = np.loadtxt(out.path / f"bottom_{path}.csv", delimiter=",", skiprows=1)
        assert csv.shape[1] == 3 and np.all(np.diff(csv[:, 0]) > 0)
        assert (out.path / f"fields/heap_{path}.bp").is_dir()
    assert (out.path / "deposited.png").is_file()
