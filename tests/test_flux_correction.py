"""FEM-FCT of one implicit species step (femseg.flux_correction): bounds, exact mass conservation,
accuracy against the low-order scheme on 1-D Galerkin advection; the layer problem of the
modulated heap (eq. 4.3) with ``numerics.limiter``: bounds, ranks, bad input."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spl
from mpi4py import MPI

import femseg.flux_correction as fc
from femseg.config import validate
from femseg.errors import FemsegError
from femseg.flux_correction import fct_step, scipy_stencil, scipy_values, source_excess
from femseg.scenes import modulated_heap as mh

serial = pytest.mark.skipif(
    MPI.COMM_WORLD.size > 1,
    reason="checks the limiter algebra on 1-D SciPy matrices held by one process (nothing is "
           "distributed); the parallel path runs on every rank in "
           "test_limited_steps_equal_on_all_ranks_and_serially")


def _advection(N: int) -> tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray]:
    """P1 Galerkin on [0, 1], u = 1: consistent mass M, K with the inflow (x = 0) weakly imposed
    and the outflow term at x = 1 (zero column sums but at the outflow), lumped mass m."""
    h, n = 1.0 / N, N + 1
    M = sp.diags([np.full(n - 1, h / 6), np.r_[h / 3, np.full(n - 2, 2 * h / 3), h / 3],
                  np.full(n - 1, h / 6)], [-1, 0, 1]).tocsr()
    K = sp.diags([np.full(n - 1, -0.5), np.r_[0.5, np.zeros(n - 2), 0.5], np.full(n - 1, 0.5)],
                 [-1, 0, 1]).tocsr()
    return M, K, np.r_[h / 2, np.full(n - 2, h), h / 2]


def _march(N: int, profile, *, theta: float = 0.5, cfl: float = 0.25, T: float = 0.4):
    """Crank–Nicolson (theta = 0.5) steps of the high-order, limited and low-order schemes.

    Returns x, (high, limited, low) at T and the FctStep list of the limited run."""
    M, K, m = _advection(N)
    dt = cfl / N
    x = np.linspace(0.0, 1.0, N + 1)
    A = (M / dt + theta * K).tocsr()
    B = (M / dt - (1.0 - theta) * K).tocsr()
    st = scipy_stencil(A)
    a, b_old, m_c = scipy_values(A, st), scipy_values(B, st), scipy_values(M, st)
    g = np.zeros(N + 1)
    g[0] = profile(0.0)  # the inflow value (u = 1)
    high, limited, low = profile(x), profile(x), profile(x)
    steps = []
    for _ in range(int(round(T / dt))):
        high = spl.spsolve(A.tocsc(), B @ high + g)
        b = B @ limited + g
        step = fct_step(st, a, b_old, m_c, m, dt, limited, spl.spsolve(A.tocsc(), b), b)
        A_low = sp.csr_matrix((step.a_low, st.cols, st.indptr), shape=A.shape).tocsc()
        limited = spl.spsolve(A_low, step.rhs)
        b = B @ low + g
        plain = fct_step(st, a, b_old, m_c, m, dt, low, low, b)
        low = spl.spsolve(A_low, plain.rhs - plain.correction)  # alpha = 0
        steps.append((step, m))
    return x, (high, limited, low), steps


def _step_profile(x):
    return (np.asarray(x) < 0.2).astype(float)


def _gauss(x):
    return np.exp(-((np.asarray(x) - 0.3) / 0.08) ** 2)


@serial
def test_limited_step_stays_in_bounds_where_galerkin_crank_nicolson_does_not():
    """(a) A step advected by CN Galerkin over- and undershoots (measured 1.20, -7.9e-3); the
    limited scheme stays in [0, 1] to round-off (measured within 1e-15), also at CFL 4."""
    _, (high, limited, _), _ = _march(100, _step_profile)
    assert high.max() > 1.1 and high.min() < -1e-3
    assert limited.min() > -1e-12 and limited.max() < 1.0 + 1e-12
    _, (_, limited4, _), _ = _march(100, _step_profile, cfl=4.0)
    assert limited4.min() > -1e-12 and limited4.max() < 1.0 + 1e-12


@serial
def test_correction_is_antisymmetric_and_alpha_one_recovers_the_high_order_step():
    """(b) sum_i of the limited correction is zero (mass moves between nodes only), the limiter
    acted (some alpha < 1), the inflow source meets the bounds' source condition, and with the
    unlimited fluxes the low-order solve is the high-order solution (the splitting is exact)."""
    N = 60
    M, K, m = _advection(N)
    dt = 0.5 / N
    x = np.linspace(0.0, 1.0, N + 1)
    A, B = (M / dt + 0.5 * K).tocsr(), (M / dt - 0.5 * K).tocsr()
    st = scipy_stencil(A)
    c_old = _step_profile(x)
    b = B @ c_old + np.r_[1.0, np.zeros(N)]
    c_high = spl.spsolve(A.tocsc(), b)
    step = fct_step(st, scipy_values(A, st), scipy_values(B, st), scipy_values(M, st), m, dt,
                    c_old, c_high, b)
    assert step.alpha.min() < 0.5
    assert source_excess(step) < 1e-12  # the inflow datum 1 satisfies the source condition
    scale = np.abs(step.unlimited).sum()
    assert abs(step.correction.sum()) < 1e-14 * scale and abs(step.unlimited.sum()) < 1e-14 * scale
    assert abs(np.dot(m, step.c_hat) - dt * np.sum(step.rhs - step.correction - step.s)) < 1e-13
    A_low = sp.csr_matrix((step.a_low, st.cols, st.indptr), shape=A.shape).tocsc()
    exact = spl.spsolve(A_low, step.rhs - step.correction + step.unlimited)
    assert np.abs(exact - c_high).max() < 1e-12


@serial
def test_limited_scheme_is_more_accurate_than_the_low_order_one():
    """(c) L1 error of an advected Gaussian (CN, CFL 0.5, T = 0.4), measured: limited 9.1e-3,
    2.5e-3 at N = 100, 200 (rate 1.9); low order 7.1e-2, 4.5e-2 (rate 0.65)."""
    errors = {}
    for N in (100, 200):
        x, (_, limited, low), steps = _march(N, _gauss, cfl=0.5)
        m = steps[0][1]
        exact = _gauss(x - 0.4)
        errors[N] = (np.dot(m, np.abs(limited - exact)), np.dot(m, np.abs(low - exact)))
    for fct, low in errors.values():
        assert fct < 0.25 * low
    rate_fct = np.log2(errors[100][0] / errors[200][0])
    rate_low = np.log2(errors[100][1] / errors[200][1])
    assert rate_fct > 1.5 and rate_low < 1.0


# -- the layer problem of the modulated heap ------------------------------------------------------
FIG43_FAST = [{"name": "fast", "Lambda": 2.0, "Pe": 60.0, "tau": 1.0},
              {"name": "slow", "Lambda": 0.067, "Pe": 60.0, "tau": 1.0}]


def _layer(limiter: str, *, nx: int = 32, nz: int = 24, comm=MPI.COMM_WORLD) -> mh.LayerProblem:
    p = validate({"phase": FIG43_FAST, "numerics": {"nx": nx, "nz": nz, "dt": 0.05,
                                                    "limiter": limiter,
                                                    "preconditioner": "lu"}}, mh.SCHEMA)
    problem = mh.LayerProblem(mh.build_model(p), mh.LayerNumerics.from_params(p.numerics),
                              comm=comm)
    problem.ledger = mh.DepositLedger(problem.x_bottom, problem.n)
    return problem


def test_steady_fig43_layer_is_bounded_with_fct_only():
    """(e) The steady layer of fig. 4.3's Lambda = 2, Pe = 60 phase at 32 x 24: SUPG leaves
    [0, 1] (measured c in [-0.234, 1.234]); the limited one stays within 1e-3 (measured
    [2.7e-11, 1 - 2.7e-11]), with sum c = 1 exact."""
    plain = _layer("none")
    plain.steady_state(0, dt=0.05)
    lo, hi = plain.bounds()
    assert lo < -0.1 and hi > 1.1
    limited = _layer("fct")
    limited.steady_state(0, dt=0.05)
    lo, hi = limited.bounds()
    assert lo > -1e-3 and hi < 1.0 + 1e-3
    assert limited.sum_drift() < 1e-12


def _owned_by_coordinates(problem: mh.LayerProblem) -> tuple[np.ndarray, np.ndarray]:
    own = problem.n_owned
    xz = problem.V.tabulate_dof_coordinates()[:own, :2]
    xz = np.concatenate(problem.comm.allgather(xz))
    c = np.concatenate(problem.comm.allgather(problem.C[:own, 0]))
    key = np.round(xz, 10)  # the coordinates carry round-off (x = +-1e-18 for 0)
    order = np.lexsort((key[:, 1], key[:, 0]))
    return key[order], c[order]


def test_limited_steps_equal_on_all_ranks_and_serially():
    """(d) Five limited CN steps from the mixed state on COMM_WORLD equal those on one rank
    (COMM_SELF) to round-off, and the limiter acted (some alpha < 1)."""
    results = []
    acted = False
    for comm in (MPI.COMM_SELF, MPI.COMM_WORLD):
        problem = _layer("fct", nx=16, nz=12, comm=comm)
        problem.set_state(problem.mixed())
        for k in range(5):
            problem.prepare(k * 0.05, 0.05, "cn")
            problem.solve()
            problem.accept((k + 1) * 0.05)
        acted = acted or problem.comm.allreduce(float(problem._fct.last.alpha.min()),
                                                op=MPI.MIN) < 0.99
        results.append(_owned_by_coordinates(problem))
    (xz_self, c_self), (xz_world, c_world) = results
    assert acted
    assert np.array_equal(xz_self, xz_world)
    assert np.abs(c_self - c_world).max() < 1e-9


def test_unknown_limiter_names_the_field():
    """(f) numerics.limiter = "foo" is refused with the field named."""
    with pytest.raises(FemsegError) as err:
        validate({"phase": FIG43_FAST, "numerics": {"limiter": "foo"}}, mh.SCHEMA)
    assert err.value.field == "numerics.limiter"
    assert "fct" in str(err.value)


def _limited_steps(problem: mh.LayerProblem, steps: int, phase_dt: float = 0.05) -> None:
    problem.set_state(problem.mixed())
    for k in range(steps):
        problem.prepare(k * phase_dt, phase_dt, "cn")
        problem.solve()
        problem.accept((k + 1) * phase_dt)


def test_limited_steps_close_the_layer_budget():
    """Mass held by the layer = fed - deposited + eroded after limited CN steps (the
    correction is antisymmetric and the low-order solve keeps the booked outflow): measured
    residual 1e-16 relative to the fed volume; the limiter acted."""
    problem = _layer("fct", nx=16, nz=12)
    m0 = problem.masses(problem.mixed())
    _limited_steps(problem, 8)
    b = problem.budget
    residual = problem.masses(problem.C_old) - m0 - (b["fed"] - b["deposited"] + b["eroded"])
    assert np.abs(residual).max() < 1e-10 * np.abs(b["fed"]).max()
    assert problem.comm.allreduce(float(problem._fct.last.alpha.min()), op=MPI.MIN) < 0.99


def test_limited_step_is_near_the_high_order_step_where_that_is_bounded(monkeypatch):
    """fig. 4.3's slow phase (Lambda = 0.067, Pe = 60) from the mixed state: the unlimited
    SUPG steps stay in [0, 1]; the limited steps stay nearer to them than the low-order steps
    (alpha = 0). Measured at 16 x 12: max |fct - SUPG| = 0.010, max |low - SUPG| = 0.026 (the
    limiter is diffusive where it acts: README, Known limitations)."""
    def run(limiter: str) -> tuple[np.ndarray, MPI.Comm]:
        problem = _layer(limiter, nx=16, nz=12)
        problem.set_state(problem.mixed())
        for k in range(6):
            t = 1.0 + k * 0.05  # the slow phase of the cycle (tau_f = 1)
            problem.prepare(t, 0.05, "cn")
            problem.solve()
            problem.accept(t + 0.05)
        return problem.C[: problem.n_owned, 0].copy(), problem.comm

    supg, comm = run("none")
    fct, _ = run("fct")
    monkeypatch.setattr(fc, "zalesak", lambda f, *args, **kwargs: np.zeros_like(f))
    low, _ = run("fct")
    d_fct = comm.allreduce(float(np.abs(fct - supg).max(initial=0.0)), op=MPI.MAX)
    d_low = comm.allreduce(float(np.abs(low - supg).max(initial=0.0)), op=MPI.MAX)
    assert d_low > 1e-3
    assert d_fct < 0.5 * d_low


def test_limited_crank_nicolson_step_has_the_backward_euler_predictor():
    """With the limiter the layer's deposit (bottom outflow) is implicit, so the old-level
    low-order operator is B_L = M_L/dt at every node (the bounds' precondition; with a
    Crank-Nicolson outflow dt (B_L)_i/m_i was -1.95 at fig. 4.2's bottom nodes)."""
    problem = _layer("fct", nx=16, nz=12)
    _limited_steps(problem, 6)  # the first startup_steps = 4 are backward Euler
    assert problem._step_info["scheme"] == "cn"
    step, stencil = problem._fct.last, problem._fct.stencil
    b_low = stencil.row_sum(step.a_low) - step.bound_rows  # B_L 1 = A_L 1 - (A_L - B_L) 1
    ratio = b_low * float(problem.dt.value) / problem._m_lumped
    worst = problem.comm.allreduce(float(np.abs(ratio - 1.0).max(initial=0.0)), op=MPI.MAX)
    assert worst < 1e-9
