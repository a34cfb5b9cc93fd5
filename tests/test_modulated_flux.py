"""Feed schedules, wedge fronts and the local flux q(x, t) (eqs. 4.4-4.8; MOVING.md sec. 2, 4)."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math

import numpy as np
import pytest
from scipy.special import erf

from femseg.errors import FemsegError
from femseg.kinematics import modulated as mod

W, Q1, Q2 = 690.0, 3500.0, 6500.0  # mm, mm^2/s (fig. 4.6)
C = W**2 / 4.0  # the front reaches the end wall at t = 4 s


def _single_step(q1=Q1, q2=Q2, *, n=100, t_step=1.0):
    feed = mod.CyclicFeed(phases=((q1, t_step), (q2, 1e3)), cycles=1)
    return mod.PropagatingFlux(feed=feed, W=W, A=C / 2, C=C, n_cells=n, t_end=50.0)


def test_eq_4_8_solves_the_diffusion_equation_on_the_growing_interval():
    """q~ of eq. 4.8 solves dq/dt = A d2q/dx2, q~(0) = q2 - q1, q~(x_f) = 0 (finite differences)."""
    front = mod.WedgeFront(q1=Q1, q2=Q2, W=W, C=C)
    t, x = 2.0, np.linspace(20.0, 400.0, 7)
    h, k = 1e-2, 1e-5
    q = lambda xx, tt: front.flux(xx, tt) - Q1 * (1 - xx / W)  # noqa: E731
    dqdt = (q(x, t + k) - q(x, t - k)) / (2 * k)
    d2q = (q(x + h, t) - 2 * q(x, t) + q(x - h, t)) / h**2
    assert np.allclose(dqdt, front.A * d2q, rtol=1e-5, atol=1e-6)
    assert math.isclose(float(q(np.array([0.0]), t)[0]), Q2 - Q1)
    xf = float(front.front(t))
    assert abs(float(q(np.array([xf * (1 - 1e-12)]), t)[0])) < 1e-6
    assert np.allclose(front.flux(np.array([xf + 1.0, W]), t), Q1 * (1 - np.array([xf + 1, W]) / W))


@pytest.mark.parametrize("q2", [Q2, 1200.0])
def test_single_step_matches_eq_4_8_with_rate_two(q2):
    """Behind the front the FE flux converges to eq. 4.8 at rate 2; ahead it is q1 (1 - x/W)."""
    front = mod.WedgeFront(q1=Q1, q2=q2, W=W, C=C)
    x = np.linspace(0.0, W, 1001)
    errors = []
    for n in (25, 50, 100, 200):
        flux = _single_step(q2=q2, n=n)
        err = max(np.abs(flux.flux(x, 1.0 + t) - front.flux(x, t)).max() for t in (0.5, 2.0, 3.9))
        errors.append(err / abs(q2 - Q1))
        ahead = x > front.front(2.0) * (1 + 1e-9)
        assert np.array_equal(flux.flux(x[ahead], 3.0), Q1 * (1 - x[ahead] / W))
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] < 5e-6 and np.all(rates > 1.9), (errors, rates)  # measured: 1.4e-4 -> 2.2e-6


def test_relaxation_after_the_front_reaches_the_wall():
    """After x_f = W: continuous in time, equal to the heat-equation series, -> q2 (1 - x/W)."""
    x = np.linspace(0.0, W, 401)
    front = mod.WedgeFront(q1=Q1, q2=Q2, W=W, C=C)
    t_r = front.reach_time
    lam = 1.0 / math.sqrt(2.0)
    # series from the exact profile at t_r: q~ = dQ (1 - x/W) + sum b_m exp(-A (m pi/W)^2 s) sin
    xi = np.linspace(0.0, 1.0, 8001)
    d = (1 - erf(lam * xi) / erf(lam)) - (1 - xi)
    modes = np.arange(1, 200)
    b = 2 * np.trapezoid(d[None, :] * np.sin(np.pi * modes[:, None] * xi[None, :]), xi, axis=1)
    errors = []
    for n in (50, 100, 200):
        flux = _single_step(n=n)
        for s in (0.0, 0.5, 3.0):
            exact = Q1 * (1 - x / W) + (Q2 - Q1) * ((1 - x / W) + np.sin(
                np.pi * np.outer(x / W, modes)) @ (b * np.exp(-front.A * (np.pi * modes / W)**2
                                                             * s)))
            if s == 3.0:
                errors.append(np.abs(flux.flux(x, 1.0 + t_r + s) - exact).max() / (Q2 - Q1))
        jump = flux.flux(x, 1.0 + t_r * (1 + 1e-12)) - flux.flux(x, 1.0 + t_r * (1 - 1e-12))
        assert np.abs(jump).max() < 1e-6 * Q2
    assert errors[-1] < 1e-5 and errors[0] / errors[-1] > 12.0, errors
    late = _single_step(n=50).flux(x, 500.0)
    assert np.allclose(late, Q2 * (1 - x / W), atol=1e-9 * Q2)


def test_superposed_fronts_return_to_the_first_state_and_keep_the_end_wall_closed():
    feed = mod.CyclicFeed(phases=((2360.0, 5.0), (200.0, 20.0)), cycles=3)
    flux = mod.PropagatingFlux(feed=feed, W=W, A=C / 2, C=C, n_cells=80, t_end=75.0,
                               q_initial=200.0)
    assert flux.fronts[0].t == 0.0 and flux.fronts[0].dq == 2360.0 - 200.0
    assert len(flux.fronts) == 6 and flux.feed_rate(6.0) == 200.0
    x = np.linspace(0.0, W, 301)
    for t in (0.3, 4.0, 5.5, 27.0, 74.0):
        q = flux.flux(x, t)
        assert math.isclose(q[0], float(feed.rate(t)), rel_tol=1e-12)
        assert abs(q[-1]) < 1e-9 and q.min() > -1e-9
    # a fast-to-slow front travels: ahead of it the flux is that of the earlier changes alone
    first = mod.PropagatingFlux(feed=mod.ConstantFeed(q=2360.0), W=W, A=C / 2, C=C, n_cells=80,
                                t_end=75.0, q_initial=200.0)
    q, q_first = flux.flux(x, 6.0), first.flux(x, 6.0)
    x_f = flux.front_positions(6.0)[-1]
    ahead = x > 1.01 * x_f
    assert math.isclose(x_f, math.sqrt(C * 1.0))
    assert np.allclose(q[ahead], q_first[ahead], rtol=1e-12)
    assert np.all(q[~ahead] < q_first[~ahead] + 1e-9)


def test_feed_schedules_and_their_staircases(tmp_path):
    cyc = mod.CyclicFeed(phases=((10.0, 1.0), (2.0, 3.0)), cycles=2)
    assert cyc.period == 4.0 and cyc.rate(0.5) == 10.0 and cyc.rate(1.0) == 2.0
    assert cyc.rate(7.9) == 2.0 and cyc.rate(100.0) == 2.0
    times, rates = cyc.steps(8.0)
    assert np.allclose(times, [0, 1, 4, 5]) and np.allclose(rates, [10, 2, 10, 2])
    ramp = mod.RampFeed(q_start=1.0, q_end=3.0, t_start=1.0, t_end=3.0)
    times, rates = ramp.steps(4.0, dt=0.5)
    assert rates[0] == 1.0 and rates[-1] == 3.0 and np.all(np.diff(rates) > 0)
    # the staircase of a smooth feed is second order: int q dt exact for a linear ramp
    t_fine = np.linspace(0.0, 4.0, 40001)
    stair = rates[np.searchsorted(times, t_fine, side="right") - 1]
    assert abs(np.trapezoid(stair - ramp.rate(t_fine), t_fine)) < 1e-3
    sine = mod.SinusoidalFeed(mean=5.0, amplitude=2.0, period=2.0)
    assert math.isclose(sine.rate(0.5), 7.0)
    path = tmp_path / "trace.csv"
    path.write_text("t,q\n0,1\n1,3\n2,2\n")
    trace = mod.TraceFeed.from_csv(path)
    assert math.isclose(trace.rate(0.5), 2.0) and trace.rate(5.0) == 2.0
    held = mod.TraceFeed.from_csv(path, hold=True)
    times, rates = held.steps(3.0, dt=1.0)
    assert np.allclose(times, [0, 1, 2]) and np.allclose(rates, [1, 3, 2])
    with pytest.raises(FemsegError, match="feed.trace"):
        mod.TraceFeed(t=(0.0, 0.0), q=(1.0, 2.0))
    path.write_text("t,q\n0,a\n")
    with pytest.raises(FemsegError, match="two-column"):
        mod.TraceFeed.from_csv(path)


def test_front_constant_and_bad_wedges():
    """C = 2 (q2 - q1)/(tan a_w - tan a_1) (eq. 4.6); a wedge of the wrong sign is refused."""
    c = mod.front_constant(3500.0, 6500.0, 25.0, 27.0)
    assert math.isclose(c, 6000.0 / (math.tan(math.radians(27)) - math.tan(math.radians(25))))
    with pytest.raises(FemsegError, match="wedge.alpha_w"):
        mod.front_constant(3500.0, 6500.0, 25.0, 24.0)
    front = mod.WedgeFront.from_angles(q1=3500.0, q2=1200.0, W=W, alpha_1=25.0, alpha_w=22.0)
    assert front.C > 0 and math.isclose(front.A, front.C / 2)
    with pytest.raises(FemsegError, match="t"):
        front.flux(np.array([0.0]), 2 * front.reach_time)


def test_layer_kinematics_of_moving_md_section_2():
    """psi' = q (G - 1): u' has depth flux q, w'(0) = 0, w'(-delta) = q'; lab psi = q G(z - h)
    moves the surface at dh/dt = -dq/dx; q = q1 (1 - x/L) gives eq. (E.1)."""
    k, delta, L = 2.3, 12.5, 690.0
    q = lambda x: 3500.0 * (1 - x / L) + 800.0 * np.sin(x / 90.0)  # noqa: E731
    dq = lambda x: -3500.0 / L + 800.0 / 90.0 * np.cos(x / 90.0)  # noqa: E731
    x, z = 200.0, np.linspace(-delta, 0.0, 2001)
    e = 1e-4
    psi = lambda xx, zz: mod.layer_stream_function(q(xx), zz / delta, k=k)  # noqa: E731
    u = (psi(x, z + e) - psi(x, z - e)) / (2 * e)
    w = -(psi(x + e, z) - psi(x - e, z)) / (2 * e)
    assert math.isclose(np.trapezoid(u, z), q(x), rel_tol=1e-6)
    assert abs(w[-1]) < 1e-6 and math.isclose(w[0], dq(x), rel_tol=1e-6)
    assert np.allclose(w, dq(x) * (1 - np.exp(k * z / delta)) / (1 - math.exp(-k)), atol=1e-6)
    assert np.allclose(u / u[-1], np.exp(k * z / delta))
    # lab frame: normal velocity of the material at the surface z = h(x) equals -dq/dx
    h = lambda xx: 0.1 * xx + 3.0 * np.cos(xx / 50.0)  # noqa: E731
    lab = lambda xx, zz: mod.lab_stream_function(q(xx), zz, h(xx), delta=delta, k=k)  # noqa: E731
    along = (lab(x + e, h(x + e)) - lab(x - e, h(x - e))) / (2 * e)
    assert math.isclose(-along, -dq(x), rel_tol=1e-6)
    assert lab(x, h(x) - delta - 1.0) == 0.0
    # steady q1 (1 - x/L) in the layer frame: eq. (E.1)
    q1 = 3500.0
    psi1 = lambda xx, zz: mod.layer_stream_function(q1 * (1 - xx / L), zz / delta, k=k)  # noqa
    w1 = -(psi1(x + e, z) - psi1(x - e, z)) / (2 * e)
    u1 = (psi1(x, z + e) - psi1(x, z - e)) / (2 * e)
    amp = 1.0 / (1 - math.exp(-k))
    assert np.allclose(w1, q1 / L * amp * (np.exp(k * z / delta) - 1), atol=1e-8)
    assert np.allclose(u1, k * q1 / delta * amp * (1 - x / L) * np.exp(k * z / delta))
