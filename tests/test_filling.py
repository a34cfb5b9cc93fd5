"""Centre filling (femseg/filling.py): geometry, feed schedules, the stage grid, heap deposits."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import math

import numpy as np
import pytest
from mpi4py import MPI

from femseg.errors import FemsegError
from femseg.filling import (
    FilledHopper, FillFeed, FillGeometry, HeapDeposits, HeapPhase, QuasiSteadyDeposit,
    fill_hopper, heap_numerics,
)
from femseg.kinematics.discharge import DischargeGeometry, polygon_area
from femseg.meshes.hopper import HopperGeometry
from femseg.mixture import Mixture

SEED = HopperGeometry(W=0.4, W_o=0.06, beta_deg=65.0,
                      H_v=0.8 - 0.17 * math.tan(math.radians(65.0)))


class Wavy:
    """A synthetic deposit: rows sum to 1, each column's trapezoid integral is the feed's,
    different in the two phases of a feed."""

    def __init__(self, fractions, feed=None, n_x=20):
        self.x = np.linspace(0.0, 1.0, n_x + 1)
        self.f, self.feed = np.asarray(fractions), feed
        self.shape = np.cos(np.pi * self.x)  # trapezoid integral 0 on a symmetric grid

    def profiles(self, L_h, t):
        L = np.atleast_1d(np.asarray(L_h, dtype=float))
        sign = 1.0 if self.feed is None else 1.0 - 2.0 * self.feed.phase(t)
        amp = (0.2 * np.minimum(L / 0.1, 1.0) * np.broadcast_to(sign, L.shape))[:, None]
        c0 = self.f[0] + amp * self.shape[None, :]
        return np.stack([c0, 1.0 - c0], axis=-1)

    def breaks(self, t_end):
        return [] if self.feed is None else self.feed.switches(t_end)


def _fill(geometry, feed, deposit, *, dz=0.004):
    g = DischargeGeometry(hopper=geometry.hopper, eta_deg=25.0, delta=0.04)
    corner = g.corner(g.z_c0)
    fill = fill_hopper(geometry=geometry, feed=feed, deposit_factory=lambda L: deposit,
                       fractions=deposit.f, volume=g.half_volume,
                       z_top=float(geometry.stage(*corner)), dz=dz)
    return g, fill


@pytest.mark.parametrize("W_f", [0.04, 0.1])  # the feed zone inside / wider than the outlet
def test_fill_area_is_the_polygon_and_the_stage_grid_tiles_it(W_f):
    """A(z_f) (closed form) = the clipped polygon; dA/dz_f = span; the cells of the stage grid
    tile the filled region exactly (across the floor, the heap start and the kink) and hold the
    fed volumes; the continued grid covers the discharge's V exactly."""
    geo = FillGeometry(hopper=SEED, W_f=W_f, phi_deg=25.0)
    z = np.linspace(0.0, 1.0, 1001)
    exact = np.array([polygon_area(geo.polygon(v)) for v in z])
    assert np.max(np.abs(geo.area(z) - exact)) < 1e-15  # measured 8e-17
    h = 1e-7
    for v in (0.002, 0.03, 0.2, 0.6, 0.9):
        slope = (polygon_area(geo.polygon(v + h)) - polygon_area(geo.polygon(v - h))) / (2 * h)
        assert slope == pytest.approx(float(geo.span(v)), rel=1e-6)
    feed = FillFeed(rates=(1.6e-3,))
    g, fill = _fill(geo, feed, Wavy([0.3, 0.7]))
    assert fill.area[fill.filled].sum() == pytest.approx(g.half_volume, rel=1e-13)
    fed = np.array([0.3, 0.7]) * 0.5 * float(feed.volume(fill.t_end))
    assert np.max(np.abs(fill.volumes() / fed - 1.0)) < 1e-12  # measured 2e-15
    assert np.max(np.abs(fill.C.sum(axis=1) - 1.0)) < 1e-14
    _, area = fill.volumes_below(g.tan_eta, 1.0, g.z_c0 + g.half_width * g.tan_eta)
    assert area == pytest.approx(g.half_volume, rel=1e-12)  # measured 2e-16
    assert fill.feed_zone.any() and (~fill.filled).any()


def test_modulated_feed_keeps_the_mean_rate():
    feed = FillFeed.modulated(q=1.6e-3, ratio=11.8, period=25.0, duty=0.2)
    assert feed.mean_rate == pytest.approx(1.6e-3, rel=1e-14)
    assert feed.rates[0] / feed.rates[1] == pytest.approx(11.8)
    assert feed.durations == pytest.approx((5.0, 20.0))
    t = np.array([0.0, 3.0, 5.0 + 1e-9, 24.9, 25.0 + 1e-9, 61.0])
    assert feed.phase(t).tolist() == [0, 0, 1, 1, 0, 1]
    v = np.linspace(0.0, 0.3, 301)
    assert np.max(np.abs(feed.volume(feed.time_of(v)) - v)) < 1e-15
    assert feed.switches(51.0) == pytest.approx([5.0, 25.0, 30.0, 50.0])
    assert FillFeed.modulated(q=1.6e-3, ratio=11.8, period=25.0, duty=0.0).steady
    assert FillFeed.modulated(q=1.6e-3, ratio=1.0, period=25.0, duty=0.3).steady


def test_points_take_their_stage_composition():
    """A point's composition is its cell's (feed zone: the feed); with a modulated feed the
    bands of the two phases alternate and still hold the fed volumes."""
    geo = FillGeometry(hopper=SEED, W_f=0.04, phi_deg=25.0)
    feed = FillFeed.modulated(q=1.6e-3, ratio=5.0, period=40.0, duty=0.5)
    deposit = Wavy([0.4, 0.6], feed)
    _, fill = _fill(geo, feed, deposit)
    fed = np.array([0.4, 0.6]) * 0.5 * float(feed.volume(fill.t_end))
    assert np.max(np.abs(fill.volumes() / fed - 1.0)) < 1e-12
    heap = ~fill.feed_zone & fill.filled
    centres = np.array([c.mean(axis=0) for c in fill.cells])
    at = fill.composition(centres)
    # the cell is the bin average at the band's mid stage: a centroid differs by O(dx, dz)
    assert np.max(np.abs(at[heap] - fill.C[heap])) < 0.02  # measured 1.4e-2
    assert np.max(np.abs(at[fill.feed_zone] - [0.4, 0.6])) < 1e-15
    phase = feed.phase(fill.stage_time(fill.stage))
    near_wall = heap & (centres[:, 0] < 0.03) & (centres[:, 1] > 0.4)
    assert np.unique(phase[near_wall]).size == 2
    c = fill.C[near_wall, 0]
    assert np.all(c[phase[near_wall] == 0] < 0.4) and np.all(c[phase[near_wall] == 1] > 0.4)


def _heaps(heights, *, comm=MPI.COMM_SELF, S=None, phases=None):
    mix = Mixture.discrete([2.0, 4.0], [0.5, 0.5], d0=2.0)
    S = np.array([[0.0, -0.36], [0.36, 0.0]]) if S is None else S  # eq. 5.3, B = 0.26 (mm)
    geo = FillGeometry(hopper=SEED, W_f=0.04, phi_deg=25.0)
    return HeapDeposits(mixture=mix, a=mix.normalised_values(), weights=np.ones(2),
                        segregation=S, d_bar=3.0, geometry=geo,
                        phases=phases or [HeapPhase(name="steady", q=1600.0, delta=12.0)],
                        L_top=0.18,
                        heights=heights, n_x=50, numerics={"n_z": 30, "dx": 0.02}, comm=comm)


def test_heap_deposits_fines_first_and_converge_in_the_heights():
    """The marched deposit: feed at x~ = 0, fines just downstream, coarse at the wall; each
    profile holds the feed exactly; the deposit converges at second order as the sampled
    heights double: RMS difference to K = 16 weighted by the filled area per unit length
    (~ L dL in the converging section) measured 1.4e-2, 4.1e-3, 1.0e-3 for K = 2, 4, 8. (The
    largest pointwise difference sits in the first interval, near the wall end, where the
    deposit of even a short heap is coarse: u -> 0 at x~ = 1; 0.12, 0.09, 0.05.)"""
    comm = MPI.COMM_WORLD
    heaps = {K: _heaps(K, comm=comm) for K in (2, 4, 8, 16)}
    h = heaps[4]
    mean = h.profiles[0] @ h.a
    # the feed at x~ = 0, up to the fitting of the resampled march (dx = 0.02: measured 5.6e-3)
    assert mean[1:, 0] == pytest.approx(1.5, abs=1e-2)
    assert max(s["normalisation_defect"] for s in h.samples) < 2e-2
    assert np.all(mean[1:, 5] < 1.5) and np.all(mean[1:, -1] > 1.7)
    w = np.full(h.x.size, 1.0 / 50)
    w[[0, -1]] *= 0.5
    assert np.max(np.abs(w @ h.profiles[0, 1:] - 0.5)) < 1e-13
    assert max(s["budget"] for s in h.samples) < 1e-10
    gathered = comm.allgather(h.profiles)  # the marches ran on different ranks
    assert all(np.array_equal(g, h.profiles) for g in gathered)
    L = np.linspace(0.0, 0.18, 181)
    fine = heaps[16].profile(0, L)
    errors = [math.sqrt(np.sum(np.mean((heaps[K].profile(0, L) - fine) ** 2, axis=(1, 2)) * L)
                        / np.sum(L)) for K in (2, 4, 8)]
    assert errors[0] / errors[1] > 2.8 and errors[1] / errors[2] > 3.3  # measured 3.4, 4.1
    assert errors[2] < 2e-3


def test_segregation_off_deposits_the_feed():
    h = _heaps(2, S=np.zeros((2, 2)))
    assert np.max(np.abs(h.profiles - 0.5)) < 1e-12


def test_a_heap_failing_on_one_rank_is_raised_on_every_rank(monkeypatch):
    """The sampled heaps are shared out between ranks: a march that fails on one rank (here
    rank 0's jobs) must end every rank with that error, not leave the others in allgather."""
    comm = MPI.COMM_WORLD
    solve = HeapDeposits._solve

    def fail_on_rank_0(self, phase, L_h):
        if comm.rank == 0:
            raise FemsegError("fill.n_z", "too coarse for this Peclet number", ">= 154")
        return solve(self, phase, L_h)

    monkeypatch.setattr(HeapDeposits, "_solve", fail_on_rank_0)
    with pytest.raises(FemsegError, match=r"^fill\.n_z: too coarse .*\(allowed: >= 154\)"):
        _heaps(2, comm=comm)


def test_bad_heap_numerics_are_named():
    with pytest.raises(FemsegError, match=r"^fill\.heap_numerics\.n_cells"):
        heap_numerics({"n_cells": 3})
    with pytest.raises(FemsegError, match=r"^fill\.n_z"):
        heap_numerics({"n_z": 2})
    with pytest.raises(FemsegError, match=r"^W_f"):
        FillGeometry(hopper=SEED, W_f=0.5)


def test_the_deposit_model_is_a_protocol():
    """QuasiSteadyDeposit maps a time to its phase's heap; a FilledHopper works with any
    object with ``x``, ``profiles`` and ``breaks``."""
    feed = FillFeed.modulated(q=1.6e-3, ratio=4.0, period=10.0, duty=0.5)
    layers = zip(feed.names, feed.rates, (16.0, 10.0), strict=True)
    heaps = _heaps(1, phases=[HeapPhase(name=n, q=r * 1e6, delta=d) for n, r, d in layers])
    dep = QuasiSteadyDeposit(heaps, feed)
    P = dep.profiles(np.array([0.18, 0.18, 0.18]), np.array([1.0, 6.0, 11.0]))
    assert P.shape == (3, 51, 2)
    assert np.array_equal(P[0], heaps.profiles[0, 1]) and np.array_equal(P[2], P[0])
    assert np.array_equal(P[1], heaps.profiles[1, 1])
    # the thinner slow layer (Lambda ~ 1/delta^2) segregates more: finer just downstream
    assert (P[1] @ heaps.a)[5] < (P[0] @ heaps.a)[5]
    assert dep.breaks(21.0) == pytest.approx([5.0, 10.0, 15.0, 20.0])
    assert isinstance(_fill(FillGeometry(hopper=SEED), FillFeed(rates=(1.6e-3,)),
                            Wavy([0.5, 0.5]))[1], FilledHopper)
