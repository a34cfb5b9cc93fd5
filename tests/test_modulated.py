"""Modulated heap (ch. 4): switching and propagating layer models — steady limit against the heap
scene, budgets with erosion, sum c and bounds, layer spacing, interpenetration, resume; small
meshes, serial and 2 ranks."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import json
import math

import numpy as np
import pytest
from mpi4py import MPI

from femseg.config import validate
from femseg.errors import FemsegError, RunFailed
from femseg.mixture import Mixture
from femseg.output import OutputDir
from femseg.scenes import heap
from femseg.scenes import modulated_heap as mh
from femseg.timestepping import StepControl, TimeStepper

FIG42 = [{"name": "fast", "Lambda": 0.65, "Pe": 28.0, "tau": 2.0, "q": 2360.0, "t": 5.0},
         {"name": "slow", "Lambda": 3.71, "Pe": 5.9, "tau": 1.6, "q": 200.0, "t": 20.0}]
MILD = [{"name": "fast", "Lambda": 0.5, "Pe": 5.0, "tau": 1.2, "q": 2000.0, "t": 3.0},
        {"name": "slow", "Lambda": 1.5, "Pe": 4.0, "tau": 1.0, "q": 400.0, "t": 8.0}]
"""Groups whose layer a 24 x 12 mesh resolves (fig. 4.2's need 100 x 40: demos/modulated_fig42)."""
MILD_SPACING = (2000.0 * 3.0 + 400.0 * 8.0) / 690.0
SMALL = {"nx": 24, "nz": 12, "dt": 0.05}
NO_OUTPUTS = {"fields": False, "profiles": False, "figures": False}


def _params(phases=FIG42, numerics=None, **sections):
    raw = {"phase": phases, "numerics": {**SMALL, **(numerics or {})}, **sections}
    return validate(raw, mh.SCHEMA)


def _switching(p):
    problem = mh.LayerProblem(mh.build_model(p), mh.LayerNumerics.from_params(p.numerics))
    problem.ledger = mh.DepositLedger(problem.x_bottom, problem.n)
    return problem


def test_groups_of_physical_phases_and_the_printed_fig_4_2_groups():
    """Lambda = S L/delta^2, Pe = 2 q delta/(D L), tau = 2 q t/(delta L) (eq. 4.3); the printed
    fig. 4.2 groups imply one L (to 0.8 %) but D_f/D_s = 5.96, not eq. 5.5's 2.08."""
    p = _params(phases=[{"q": 2360.0, "t": 5.0}, {"q": 200.0, "t": 20.0, "delta": 6.0,
                                                      "D": 0.4}])
    model = mh.build_model(p)
    S = 0.26 * 0.5 * math.log(4.0)
    fast, slow = model.phases
    assert math.isclose(model.S_ls, S) and model.d_bar == 1.25 and model.L == 690.0
    assert fast.delta == 12.5 and math.isclose(fast.Lambda, S * 690.0 / 12.5**2)
    D_f = 0.1 * (2.3 * 2360.0 / (2 * 12.5**2)) * 1.25**2  # eq. 5.5, layer-mean shear
    assert math.isclose(fast.D, D_f) and math.isclose(fast.Pe, 2 * 2360 * 12.5 / (D_f * 690))
    assert math.isclose(slow.tau, 20.0 * 2 * 200.0 / (6.0 * 690.0)) and slow.D == 0.4
    assert math.isclose(model.spacing(), (2360 * 5 + 200 * 20) / 690.0)
    check = mh.check_printed_groups(mh.build_model(_params()))
    L = [r["L_mm"] for r in check["phases"]]
    assert 790 < L[0] < 800 and 798 < L[1] < 805 and check["L_spread"] < 0.01
    D = [r["D_mm2_s"] for r in check["phases"]]
    D55 = [r["D_eq_5_5_mm2_s"] for r in check["phases"]]
    assert 5.5 < D[0] / D[1] < 6.5 and 1.9 < D55[0] / D55[1] < 2.3


def test_bad_phases_name_their_key():
    with pytest.raises(FemsegError, match=r"phase\[0\].Pe"):
        mh.build_model(_params(phases=[{"Lambda": 1.0, "tau": 1.0}]))
    with pytest.raises(FemsegError, match=r"phase\[1\].t"):
        mh.build_model(_params(phases=[{"q": 100.0, "t": 1.0}, {"q": 10.0}]))
    with pytest.raises(FemsegError, match="phase"):
        mh.build_model(_params(phases=[]))
    p = _params(phases=[{"Lambda": 1.0, "Pe": 5.0, "tau": 1.0}], run={"model": "propagating"})
    with pytest.raises(FemsegError, match=r"phase\[0\].q"):
        mh.build_feed(p, mh.build_model(p))


@pytest.mark.parametrize("model", ["switching", "propagating", "wedge"])
def test_a_relaxed_bounds_check_is_refused(model):
    """numerics.bounds_tol above 1e-3 is bad input naming the field and the allowed range (a run
    that leaves [-1e-3, 1 + 1e-3] must end failed, not be relaxed into complete); 1e-3 is
    accepted."""
    phases = [{"q": 2360.0, "t": 1.2}, {"q": 400.0, "t": 3.0}]
    raw = {"phase": phases, "numerics": {**SMALL, "bounds_tol": 2e-3},
           "run": {"model": model, "cycles": 1}, "outputs": NO_OUTPUTS}
    with pytest.raises(FemsegError, match=r"0\.001") as err:
        validate(raw, mh.SCHEMA)
    assert err.value.field == "numerics.bounds_tol"
    numerics = _params(numerics={"bounds_tol": 1e-3}).numerics
    assert mh.LayerNumerics.from_params(numerics).nx == SMALL["nx"]


def test_a_too_coarse_switching_run_fails_on_its_bounds_and_keeps_its_outputs(mpi_tmp_path):
    """Fig. 4.2's groups on 40 x 20 cells (dt 0.05) undershoot by 2.5e-2 at the feed corner in
    the slow phase (measured): the run ends failed, names the bounds check and what to change,
    and keeps its summary, deposits and heap."""
    comm = MPI.COMM_WORLD
    raw = {"phase": FIG42, "numerics": {"nx": 40, "nz": 20, "dt": 0.05}, "run": {"cycles": 1},
           "outputs": {**NO_OUTPUTS, "profiles": True}}
    out = OutputDir.create(mpi_tmp_path / "coarse", comm=comm)
    with pytest.raises(RunFailed, match="bounds") as err:
        mh.run(validate(raw, mh.SCHEMA), out, comm=comm, quiet=True)
    assert err.value.checks == ("bounds",) and "numerics.nx" in err.value.hint
    summary = json.loads((out.path / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["failed_checks"] == ["bounds"]
    assert summary["concentration"]["min"] < -1e-2 and summary["checks"]["sum_c"]["ok"]
    assert (out.path / "deposits.npz").is_file() and (out.path / "heap.csv").is_file()


def test_the_default_nx_bounds_fig_4_2s_slow_layer():
    """The steady slow layer of fig. 4.2 (Lambda 3.71, Pe 5.9) on 40 graded cells across: the
    old default nx = 80 undershoots by 8.6e-4 at the feed corner (inside the bounds by a hair;
    with the switch transients of ten cycles -9.9e-4), the new default 100 is bounded (+2e-6,
    measured)."""
    assert mh.LayerNumerics().nx == 100 and validate({}, mh.SCHEMA).numerics.nx == 100
    lows = {}
    for nx in (80, 100):
        problem = _switching(_params(phases=[FIG42[1]], numerics={"nx": nx, "nz": 40}))
        problem.steady_state(0)
        lows[nx] = problem.bounds(problem.C_old)[0]
    assert lows[80] < -5e-4 and lows[100] > -1e-5, lows


def test_constant_feed_reproduces_the_steady_heap_scene():
    """One phase forever: the transient deposit converges to its steady state (for x~ <= 0.9:
    along the layer bottom, u~ = 0.13 (1 - x~), material needs ~18 time units to get there), and
    the steady deposit matches the heap scene's converged x~-march (eq. 3.9) to 1e-3 for
    x~ >= 0.1 (at the inlet corner the 2-D paths impose the feed weakly: the heap scene's own 2-D
    path differs from its march by 0.028 there, and by 7.9e-4 beyond x~ = 0.1)."""
    phase = [{"Lambda": 1.0, "Pe": 8.0, "tau": 3.0}]
    p = _params(phases=phase, numerics={"nx": 64, "nz": 24, "dt": 0.05, "steady_tol": 1e-9})
    problem = _switching(p)
    problem.steady_state(0)
    steady = problem.bottom_values(problem.C)[:, 0].copy()
    problem.set_state(problem.mixed())
    TimeStepper(problem, StepControl(scheme="cn", dt=0.25)).run(45.0)
    dep = problem.ledger.deposit[-1]
    transient = dep[:, 0] / dep.sum(axis=1)
    inner = problem.x_bottom <= 0.9
    assert np.abs(transient - steady)[inner].max() < 1e-4
    # the heap scene's march on the same groups (two species 0.5 and 2 mm, kappa from eq. 3.3)
    model = mh.build_model(p)
    mix = Mixture.discrete(model.sizes, model.fractions, property="size", d0=2.0)
    hm = heap.HeapModel(mixture=mix, a=model.a, weights=np.ones(2),
                        kinematics=heap.BoundedHeapKinematics(k=model.k),
                        Lambda=1.0 * model.kappa, Pe=8.0, groups={})
    numerics = validate({"numerics": {"n_z": 400, "dx": 0.0025, "scheme": "cn"}},
                        heap.SCHEMA).numerics
    march = heap.march_heap(hm, numerics)
    ref = np.interp(problem.x_bottom, march.x_bottom, march.c_bottom[:, 0])
    error = np.abs(steady - ref)[problem.x_bottom >= 0.1].max()
    assert error < 1e-3, error  # measured 8.5e-4 at 64 x 24


@pytest.fixture(scope="module")
def cycled():
    """Six fast/slow cycles on a small mesh, from the steady slow state."""
    p = _params(phases=MILD)
    problem = _switching(p)
    problem.steady_state(1)
    mass0 = problem.masses(problem.C_old)
    bounds = []
    stepper = TimeStepper(problem, StepControl(scheme="cn", dt=SMALL["dt"]))
    stepper.run(6 * 2.2, outputs=problem.switch_times(6)[:-1],
                on_step=lambda s: bounds.append(problem.bounds(problem.C_old)))
    return problem, mass0, np.array(bounds)


def test_switching_budget_sum_and_bounds(cycled):
    problem, mass0, bounds = cycled
    b = problem.budget
    held = problem.masses(problem.C_old) - mass0
    error = np.abs(held - (b["fed"] - b["deposited"] + b["eroded"])) / b["fed"]
    assert error.max() < 1e-10 and np.all(b["eroded"] == 0.0)
    assert problem.sum_drift(problem.C_old) < 1e-14  # eliminated closure (eq. 2.16)
    assert bounds[:, 0].min() > -1e-3 and bounds[:, 1].max() < 1 + 1e-3
    thick = np.array([d.sum(axis=1) for d in problem.ledger.deposit])
    rise = np.array([problem.model.phases[r["phase"]].rise * r["dt"] for r in problem.ledger.rows])
    assert np.allclose(thick, rise[:, None], rtol=1e-12)  # uniform rise q/L in every phase


def test_layer_spacing_is_the_mass_conservation_value(cycled):
    """Delta H from the computed heap's columns = (q_f t_f + q_s t_s)/L within one deposit cell
    (fig. 4.4); the heap alternates and Delta x is the same for every periodic cycle."""
    problem, _, _ = cycled
    model = problem.model
    spacing = mh.layer_spacing(problem.ledger, stations=[0.2, 0.4, 0.6], skip=model.spacing())
    expected = MILD_SPACING
    assert math.isclose(model.spacing(), expected)
    assert all(p is not None for p in spacing["periods"])
    assert abs(spacing["mean"] - expected) < spacing["cell"] and spacing["cell"] < 0.5
    pen = mh.interpenetration(problem.ledger, period=2.2)
    dx = pen["delta_x"]
    assert dx.size == 6 and np.all(dx[1:] > 0.05) and np.ptp(dx[2:]) < 1e-3  # periodic
    H, x, image = mh.stratified_heap(problem.ledger, rows=200)
    assert image.shape == (200, SMALL["nx"] + 1) and np.isfinite(image).all()
    assert math.isclose(H[-1] + 0.5 * (H[1] - H[0]), 6 * expected, rel_tol=1e-9)
    upstream, downstream = np.nanmean(image[:, :4]), np.nanmean(image[:, -4:])
    assert upstream > 0.55 and downstream < 0.25  # small deposit upstream, large downstream


def test_heap_csv_is_empty_above_an_eroded_column(mpi_tmp_path):
    """Uneven column tops (erosion of a non-cyclic feed) leave NaN in the heap image above the
    shorter column; heap.csv gets empty cells there (read back as NaN), finite values elsewhere."""
    ledger = mh.DepositLedger(np.linspace(0.0, 1.0, 3), 2)
    layer = np.array([[0.3, 0.7], [0.5, 0.5], [0.1, 0.1]])
    for erosion in (np.zeros((3, 2)), np.array([[0.0, 0.0], [0.0, 0.0], [0.15, 0.0]])):
        ledger.record(t=1.0, dt=1.0, phase=0, t_phys=1.0, deposit=layer, erosion=erosion)
    H, _, image = mh.stratified_heap(ledger, rows=20)
    assert np.isnan(image[:, 2]).any() and np.isfinite(image[:, :2]).all()
    out = OutputDir.create(mpi_tmp_path / "heap", comm=MPI.COMM_WORLD)
    if out.comm.rank == 0:
        out.write_csv("heap.csv", ["H", "x0", "x1", "x2"], mh.heap_table(H, image))
    out.comm.barrier()
    back = np.genfromtxt(out.path / "heap.csv", delimiter=",", skip_header=1)
    assert np.array_equal(np.isnan(back[:, 1:]), np.isnan(image))
    assert np.allclose(back[:, 1:][np.isfinite(image)], image[np.isfinite(image)], rtol=1e-15)


def test_signal_period_and_boundary_position():
    dh = 0.01
    H = np.arange(0.0, 30.0, dh)
    signal = 0.5 + 0.3 * np.sign(np.sin(2 * np.pi * H / 2.345)) + 0.05 * np.sin(7 * H)
    assert abs(mh.signal_period(signal, dh) - 2.345) < dh
    assert mh.signal_period(np.ones(100), dh) is None
    x = np.linspace(0.0, 1.0, 11)
    c = np.array([0.4, 0.9, 0.8, 0.6, 0.4, 0.2, 0.1, 0.0, 0.0, 0.0, 0.0])
    assert math.isclose(mh.boundary_position(x, c, 0.5), 0.35)
    assert mh.boundary_position(x, np.full(11, 0.3), 0.5) == 0.0
    assert mh.boundary_position(x, np.full(11, 0.8), 0.5) == 1.0


@pytest.fixture(scope="module")
def propagating():
    """A slow -> fast -> slow feed with propagating fronts: deposition behind the positive
    wedge, erosion behind the negative one (A = C/2, the front reaches W in 1 s)."""
    p = _params(phases=[{"q": 2360.0, "t": 1.2}, {"q": 400.0, "t": 3.0}],
                numerics={"nx": 24, "nz": 16, "dt": 0.1}, run={"model": "propagating",
                                                              "cycles": 1, "bed_depth": 20.0},
                front={"t_reach": 1.0})
    model = mh.build_model(p)
    setup = mh._setup_propagating(p, model, MPI.COMM_WORLD)
    problem = setup.problem
    problem.steady_state(0)
    comp = problem.bottom_values(problem.C_old)
    problem.ledger = mh.DepositLedger(problem.x_bottom, problem.n,
                                      bed=(20.0 * problem.delta, comp / comp.sum(1, keepdims=True)))
    mass0 = problem.masses(problem.C_old)
    stepper = TimeStepper(problem, StepControl(scheme="cn", dt=0.1))
    stepper.run(setup.t_end, outputs=setup.switches)
    return problem, setup, mass0


def test_propagating_budget_with_erosion(propagating):
    """fed = deposited - eroded + change held in the layer, per species, to 1e-8 (measured
    ~1e-14); erosion happens behind the fast -> slow front; sum c = 1."""
    problem, setup, mass0 = propagating
    b = problem.budget
    held = problem.masses(problem.C_old) - mass0
    error = np.abs(held - (b["fed"] - b["deposited"] + b["eroded"])) / b["fed"]
    assert error.max() < 1e-8
    assert b["eroded"].sum() > 0.05 * b["fed"].sum()
    assert problem.sum_drift(problem.C_old) < 1e-14
    eroding = [k for k, e in enumerate(problem.ledger.erosion) if e.sum() > 0]
    t_switch = setup.switches[0]
    assert eroding and min(problem.ledger.rows[k]["t"] for k in eroding) > t_switch


def test_propagating_heap_surface_follows_the_flux(propagating):
    """The ledger's net thickness at each node is int -dq/dx dt of the imposed flux (to the
    discretisation of dq/dx on the P2 stream function), and the total equals the feed."""
    problem, setup, _ = propagating
    model = problem.model
    net = sum(d.sum(axis=1) - e.sum(axis=1) for d, e in zip(problem.ledger.deposit,
                                                            problem.ledger.erosion, strict=True))
    length = problem.length
    fed_volume = float(np.sum(net * length)) * model.L  # mm^2 (x~ -> x)
    feed = 2360.0 * 1.2 + 400.0 * 3.0
    held = problem.masses(problem.C_old).sum() - problem.masses(np.tile(
        [0.5, 0.5], (problem.n_local, 1))).sum()
    assert math.isclose(fed_volume + held * problem.delta * model.L, feed, rel_tol=1e-6)


def test_scene_run_and_resume_match(mpi_tmp_path, monkeypatch):
    """The CLI path: complete with all checks; a run killed after its second checkpoint and
    resumed gives the uninterrupted ledger and state to 1e-10."""
    comm = MPI.COMM_WORLD
    raw = {"phase": MILD, "numerics": {**SMALL}, "run": {"cycles": 2, "checkpoint_every": 30,
                                                          "snapshots": [1.0]},
           "outputs": {**NO_OUTPUTS, "profiles": True}, "analysis": {"stations": [0.2]}}
    straight = OutputDir.create(mpi_tmp_path / "straight", comm=comm)
    summary = mh.run(validate(raw, mh.SCHEMA), straight, comm=comm, quiet=True)
    assert summary["status"] == "complete", summary.get("error")
    assert all(c["ok"] for c in summary["checks"].values())

    class Kill(Exception):
        pass

    original = mh.LayerProblem.accept
    count = {"n": 0}

    def accept_then_die(self, t_new, *, final=True):
        original(self, t_new, final=final)
        count["n"] += 1
        if count["n"] == 70:
            raise Kill

    monkeypatch.setattr(mh.LayerProblem, "accept", accept_then_die)
    killed = OutputDir.create(mpi_tmp_path / "killed", comm=comm)
    with pytest.raises(RunFailed, match="Kill"):  # SceneRun ends the run "failed"
        mh.run(validate(raw, mh.SCHEMA), killed, comm=comm, quiet=True)
    monkeypatch.undo()
    resumed = mh.run(validate(raw, mh.SCHEMA), OutputDir(killed.path, comm), comm=comm,
                     quiet=True, resume=True)
    assert resumed["solver"]["resumed_from"] is not None
    assert resumed["solver"]["steps"] == summary["solver"]["steps"]
    a = np.load(straight.path / "deposits.npz")
    b = np.load(killed.path / "deposits.npz")
    assert a["deposit"].shape == b["deposit"].shape
    assert np.abs(a["deposit"] - b["deposit"]).max() < 1e-10
    assert np.abs(np.asarray(resumed["budget"]["held"]) - np.asarray(summary["budget"]["held"])
                  ).max() < 1e-10
