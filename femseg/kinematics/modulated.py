"""Feed schedules, wedge fronts and the local flux q(x, t) of a bounded heap (ch. 4, eqs. 4.4-4.8).

A quasi-2D bounded heap of width W fed at its upstream end (x = 0) at the 2-D rate q_feed(t)
carries in its flowing layer the local flux q(x, t) (volume per unit time and unit gap width),
with q(0, t) = q_feed(t) and q(W, t) = 0 at the end wall. Mass balance per unit width gives the
surface rise (derived in MOVING.md, sec. 2 and 4)

    dh/dt = -dq/dx.

Steady feed q_1: q = q_1 (1 - x/W) and the heap rises uniformly at q_1/W (eqs. 4.4, E.1).

**One step** q_1 -> q_2 at t = 0 (Xiao et al., sec. 4.5): a wedge whose front sits at
x_f = sqrt(C t) (eq. 4.6), C = 2 (q_2 - q_1)/(tan a_w - tan a_1); behind it
q = q_1 (1 - x/W) + q~ with q~ the solution of the diffusion equation (4.7)
dq~/dt = A d2q~/dx2 on [0, x_f(t)], q~(0) = q_2 - q_1, q~(x_f) = 0:

    q~ = (q_2 - q_1) [1 - erf(x / sqrt(4 A t)) / erf(x_f / sqrt(4 A t))]             (4.8)

(x_f/sqrt(4 A t) = sqrt(C/(4A)) is constant, so 4.8 solves 4.7 exactly on the growing interval);
ahead of it q = q_1 (1 - x/W) (the seed's "q = q_1" ahead of the front read as the undisturbed
q_1 state, MOVING.md sec. 4). A is a fitting parameter in the seed. femseg's default is the
linearised flux-slope relation q_2 - q_1 = A (tan a_w - tan a_1), i.e. A = C/2: then one
constant describes every step, up or down, and C = 2 A for all of them.

**Any schedule** (beyond the seed, its open question of sec. 4.6): eq. 4.7 is linear, so
:class:`PropagatingFlux` superposes one such front per feed change. Feed change k at t_k by
dQ_k launches x_f,k = sqrt(C (t - t_k)) and a part q~_k that solves 4.7 on [0, x_f,k] with
q~_k(0) = dQ_k, q~_k(x_f,k) = 0 (zero ahead of its front); once x_f,k reaches W (after
W^2/C) the part relaxes on [0, W] with q~_k(W) = 0, towards dQ_k (1 - x/W). Then

    q(x, t) = q_0 (1 - x/W) + sum_k q~_k(x, t).

Each part is a 1-D P1 finite-element solution with ``n_cells`` elements, integrated *exactly* in
time: on the growing interval, in xi = x/x_f and s = ln(t - t_k), 4.7 reads
dq/ds - (xi/2) dq/dxi = (A/C) d2q/dxi2 with autonomous coefficients, and a part launched from a
zero-length interval is its steady (similarity) solution, the discrete profile P_h(xi) of
(A/C) K p - N p = 0 (K stiffness, N_ij = int (xi/2) phi_j' phi_i); on [0, W] the semi-discrete
system M p' + A K p = 0 (after lifting the linear Dirichlet part, which is discrete-harmonic) is
integrated in its generalised eigenbasis. The only error is the spatial one (rate 2 in the mesh
size, ``tests/test_modulated_flux.py``). A continuous feed (ramp, sinusoid, measured trace) is
replaced by a staircase of steps of width ``dt_feed`` centred on its samples (O(dt_feed^2) for
smooth feeds).

Layer kinematics from a local flux (MOVING.md sec. 2, checked in the tests): with the exponential
profile u/u_s = e^{k z'/delta} (eq. 4.4; delta is the depth where u = u_s/10, k = ln 10 ~ 2.3)
the stream function in the frame of the local surface (z' = 0 at the surface, -delta at the layer
bottom) is psi' = -q(x) (1 - e^{k z'/delta})/(1 - e^{-k}), so u' = d psi'/dz' has depth flux q and
w' = -d psi'/dx = q'(x) (1 - e^{k z'/delta})/(1 - e^{-k}) (zero at the surface, q'(x) at the layer
bottom: deposition where q' < 0). In the lab frame psi = q(x, t) G(z - h(x, t)) with
G(z') = (e^{k z'/delta} - e^{-k})/(1 - e^{-k}), zero in the static bed. For q = q_1 (1 - x/W) these
are eqs. 4.4/E.1 (layer frame rising with the heap).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import ufl
from mpi4py import MPI
from scipy import linalg
from scipy.special import erf

from femseg.errors import FemsegError, require_int, require_positive, require_range
from femseg.kinematics.heap import HEAP_K_DEFAULT

__all__ = [
    "ConstantFeed",
    "CyclicFeed",
    "FeedSchedule",
    "PropagatingFlux",
    "RampFeed",
    "SinusoidalFeed",
    "SwitchingFlux",
    "TraceFeed",
    "WedgeFront",
    "WedgeKinematics",
    "front_constant",
    "lab_stream_function",
    "layer_profile",
    "layer_stream_function",
]


# -- feed schedules -------------------------------------------------------------------------------
@runtime_checkable
class FeedSchedule(Protocol):
    """A 2-D feed rate q_feed(t) (mm^2/s) for t >= 0."""

    def rate(self, t: float | np.ndarray) -> float | np.ndarray:
        """q_feed at time(s) t (s)."""
        ...

    def steps(self, t_end: float, *, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Piecewise-constant approximation on [0, t_end]: ``(times, rates)``.

        ``rates[0]`` holds from t = 0 (the initial steady state); ``rates[k]`` from
        ``times[k]`` (``times[0] = 0``). Exact for piecewise-constant feeds; continuous feeds are
        sampled every ``dt`` (steps at the mid-times between samples).
        """
        ...


def _sampled_steps(feed: FeedSchedule, t_end: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Staircase of a continuous feed: q(k dt) on [(k - 1/2) dt, (k + 1/2) dt)."""
    dt = require_positive("feed.dt", dt, units="s")
    n = max(1, math.ceil(t_end / dt - 1e-12))
    samples = np.asarray(feed.rate(dt * np.arange(n + 1)), dtype=float)
    times = np.concatenate([[0.0], dt * (np.arange(1, n + 1) - 0.5)])
    return _merge(times, samples)


def _merge(times: np.ndarray, rates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop steps that do not change the rate."""
    keep = np.concatenate([[True], np.diff(rates) != 0.0])
    return np.asarray(times[keep], float), np.asarray(rates[keep], float)


def _check_rates(field_name: str, rates: Sequence[float]) -> np.ndarray:
    r = np.asarray(rates, dtype=float)
    if r.ndim != 1 or r.size == 0 or not np.all(np.isfinite(r)) or np.any(r < 0.0):
        raise FemsegError(field_name, f"got {rates!r}", "finite feed rates >= 0 mm^2/s")
    return r


@dataclass(frozen=True, slots=True, kw_only=True)
class ConstantFeed:
    """A feed that never changes (the steady heap of ch. 3)."""

    q: float

    def __post_init__(self) -> None:
        require_positive("feed.q", self.q, units="mm^2/s")

    def rate(self, t):
        return np.full_like(np.asarray(t, dtype=float), self.q) if np.ndim(t) else self.q

    def steps(self, t_end: float, *, dt: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        return np.array([0.0]), np.array([self.q])


@dataclass(frozen=True, slots=True, kw_only=True)
class CyclicFeed:
    """Phases ``(q_j, t_j)`` repeated in order: the fast/slow modulation of figs. 4.1-4.4.

    Attributes:
        phases: ``((q_1, t_1), (q_2, t_2), ...)`` rates (mm^2/s) and durations (s).
        cycles: number of cycles (None: forever).
    """

    phases: tuple[tuple[float, float], ...]
    cycles: int | None = None

    def __post_init__(self) -> None:
        if len(self.phases) < 1:
            raise FemsegError("feed.phases", "no phases", "at least one (q, t) phase")
        for j, (q, t) in enumerate(self.phases):
            require_range(f"phase[{j}].q", q, 0.0, None, units="mm^2/s")
            require_positive(f"phase[{j}].t", t, units="s")
        if self.cycles is not None:
            require_int("run.cycles", self.cycles, 1)

    @property
    def period(self) -> float:
        """Duration of one cycle (s)."""
        return float(sum(t for _, t in self.phases))

    def phase_at(self, t: float) -> int:
        """Index of the phase running at time t (the later one at a switch)."""
        running = self.cycles is None or t < self.cycles * self.period
        local = t % self.period if running else self.period  # after the last cycle: last phase
        edges = np.cumsum([0.0] + [d for _, d in self.phases])
        return int(min(np.searchsorted(edges, local, side="right") - 1, len(self.phases) - 1))

    def rate(self, t):
        rates = np.array([q for q, _ in self.phases])
        if np.ndim(t):
            return rates[[self.phase_at(float(s)) for s in np.ravel(t)]].reshape(np.shape(t))
        return float(rates[self.phase_at(float(t))])

    def steps(self, t_end: float, *, dt: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        times, rates, t, j = [0.0], [self.phases[0][0]], 0.0, 0
        n_phases = len(self.phases) * (self.cycles or math.ceil(t_end / self.period) + 1)
        for k in range(1, n_phases):
            t += self.phases[j][1]
            j = k % len(self.phases)
            if t >= t_end:
                break
            times.append(t)
            rates.append(self.phases[j][0])
        return _merge(np.array(times), np.array(rates))


@dataclass(frozen=True, slots=True, kw_only=True)
class RampFeed:
    """Linear ramp from ``q_start`` to ``q_end`` over ``[t_start, t_end]``, constant outside."""

    q_start: float
    q_end: float
    t_start: float
    t_end: float

    def __post_init__(self) -> None:
        _check_rates("feed.q", [self.q_start, self.q_end])
        require_range("feed.t_start", self.t_start, 0.0, None, units="s")
        require_range("feed.t_end", self.t_end, self.t_start, None, lo_open=True, units="s")

    def rate(self, t):
        s = np.clip((np.asarray(t, float) - self.t_start) / (self.t_end - self.t_start), 0, 1)
        out = self.q_start + (self.q_end - self.q_start) * s
        return out if np.ndim(t) else float(out)

    def steps(self, t_end: float, *, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return _sampled_steps(self, t_end, dt)


@dataclass(frozen=True, slots=True, kw_only=True)
class SinusoidalFeed:
    """q = mean + amplitude sin(2 pi t / period) (amplitude <= mean keeps q >= 0)."""

    mean: float
    amplitude: float
    period: float

    def __post_init__(self) -> None:
        require_positive("feed.mean", self.mean, units="mm^2/s")
        require_range("feed.amplitude", self.amplitude, 0.0, self.mean, units="mm^2/s")
        require_positive("feed.period", self.period, units="s")

    def rate(self, t):
        out = self.mean + self.amplitude * np.sin(2.0 * np.pi * np.asarray(t, float) / self.period)
        return out if np.ndim(t) else float(out)

    def steps(self, t_end: float, *, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return _sampled_steps(self, t_end, dt)


@dataclass(frozen=True, slots=True, kw_only=True)
class TraceFeed:
    """A measured feed trace ``(t_i, q_i)``: piecewise linear (or held, ``hold=True``).

    Before ``t_0`` the rate is ``q_0``, after the last sample the last rate.
    """

    t: tuple[float, ...]
    q: tuple[float, ...]
    hold: bool = False

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        q = _check_rates("feed.trace", self.q)
        if t.shape != q.shape or t.size < 1 or not np.all(np.isfinite(t)) or np.any(t < 0.0):
            raise FemsegError("feed.trace", f"{t.size} times for {q.size} rates",
                              "equally many times >= 0 s and rates")
        if np.any(np.diff(t) <= 0.0):
            raise FemsegError("feed.trace", "times are not strictly increasing", "t_0 < t_1 < ...")

    @classmethod
    def from_csv(cls, path: str | Path, *, hold: bool = False) -> TraceFeed:
        """Read a CSV with a header and two columns ``t`` (s), ``q`` (mm^2/s)."""
        try:
            with open(path, newline="", encoding="utf-8") as fh:
                rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
        except OSError as err:
            raise FemsegError("feed.trace", f"cannot read {str(path)!r}: {err.strerror}",
                              "an existing CSV file with columns t (s), q (mm^2/s), its path "
                              "relative to the working directory") from None
        try:
            data = np.array([[float(a), float(b)] for a, b, *_ in rows[1:]])
        except (ValueError, TypeError):
            raise FemsegError("feed.trace", f"{str(path)!r} is not a two-column numeric CSV",
                              "header 't,q' then rows of numbers") from None
        if data.size == 0:
            raise FemsegError("feed.trace", f"{str(path)!r} has no data rows", "rows t, q")
        return cls(t=tuple(data[:, 0]), q=tuple(data[:, 1]), hold=hold)

    def rate(self, t):
        t_s, q_s = np.asarray(self.t), np.asarray(self.q)
        tt = np.asarray(t, dtype=float)
        if self.hold:
            out = q_s[np.clip(np.searchsorted(t_s, tt, side="right") - 1, 0, None)]
        else:
            out = np.interp(tt, t_s, q_s)
        return out if np.ndim(t) else float(out)

    def steps(self, t_end: float, *, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self.hold:
            t_s = np.asarray(self.t)
            inside = (t_s > 0.0) & (t_s < t_end)
            times = np.concatenate([[0.0], t_s[inside]])
            return _merge(times, np.asarray(self.rate(times), dtype=float))
        return _sampled_steps(self, t_end, dt)


# -- one step: eqs. 4.6 and 4.8 -------------------------------------------------------------------
def front_constant(q1: float, q2: float, alpha_1: float, alpha_w: float) -> float:
    """C = 2 (q_2 - q_1)/(tan a_w - tan a_1) of eq. (4.6), mm^2/s (angles in degrees).

    Raises:
        FemsegError: if the wedge is not steeper for a rise (shallower for a fall), i.e. C <= 0.
    """
    dtan = math.tan(math.radians(alpha_w)) - math.tan(math.radians(alpha_1))
    if dtan == 0.0 or (q2 - q1) / dtan <= 0.0:
        raise FemsegError("wedge.alpha_w", f"a_w = {alpha_w:g} deg with a_1 = {alpha_1:g} deg "
                          f"and q {q1:g} -> {q2:g} mm^2/s gives C <= 0",
                          "a_w > a_1 for a rising feed, a_w < a_1 for a falling one")
    return 2.0 * (q2 - q1) / dtan


@dataclass(frozen=True, slots=True, kw_only=True)
class WedgeFront:
    """The wedge after one feed step q_1 -> q_2 at t = 0 (eqs. 4.6-4.8), valid while x_f <= W.

    Attributes:
        q1, q2: feed rates before and after the step (mm^2/s).
        W: heap width (mm).
        C: front constant of eq. (4.6) (mm^2/s).
        A: diffusivity of the flux, eq. (4.7) (mm^2/s); default C/2 (linearised flux-slope).
    """

    q1: float
    q2: float
    W: float
    C: float
    A: float | None = None

    def __post_init__(self) -> None:
        _check_rates("wedge.q", [self.q1, self.q2])
        require_positive("heap.W", self.W, units="mm")
        require_positive("wedge.C", self.C, units="mm^2/s")
        if self.A is None:
            object.__setattr__(self, "A", 0.5 * self.C)
        require_positive("wedge.A", self.A, units="mm^2/s")

    @classmethod
    def from_angles(cls, *, q1: float, q2: float, W: float, alpha_1: float, alpha_w: float,
                    A: float | None = None) -> WedgeFront:
        """C from the mean surface angles (eq. 4.6), A default C/2."""
        return cls(q1=q1, q2=q2, W=W, C=front_constant(q1, q2, alpha_1, alpha_w), A=A)

    @property
    def reach_time(self) -> float:
        """Time at which the front reaches the end wall, W^2/C (s)."""
        return self.W**2 / self.C

    def front(self, t: float | np.ndarray) -> float | np.ndarray:
        """x_f = sqrt(C t), eq. (4.6)."""
        return np.sqrt(self.C * np.asarray(t, dtype=float))

    def flux(self, x: np.ndarray, t: float) -> np.ndarray:
        """q(x, t): eq. (4.8) behind the front, q_1 (1 - x/W) ahead (t in (0, reach_time])."""
        x = np.asarray(x, dtype=float)
        base = self.q1 * (1.0 - x / self.W)
        if t <= 0.0:
            return base
        if t > self.reach_time * (1.0 + 1e-12):
            raise FemsegError("t", f"t = {t:g} s is after the front reached the end wall",
                              f"(0, {self.reach_time:g}] s (use PropagatingFlux beyond)")
        scale = math.sqrt(4.0 * self.A * t)
        xf = float(self.front(t))
        tilde = (self.q2 - self.q1) * (1.0 - erf(x / scale) / erf(xf / scale))
        return base + np.where(x < xf, tilde, 0.0)


# -- any schedule: superposed fronts (1-D P1 FE, exact in time) ------------------------------------
def _p1_matrices(nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense P1 mass M, stiffness K and N_ij = int (xi/2) phi_j' phi_i on a 1-D mesh."""
    n = nodes.size
    M, K, N = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    for e in range(n - 1):
        a, b = nodes[e], nodes[e + 1]
        h = b - a
        idx = np.array([e, e + 1])
        M[np.ix_(idx, idx)] += h / 6.0 * np.array([[2.0, 1.0], [1.0, 2.0]])
        K[np.ix_(idx, idx)] += np.array([[1.0, -1.0], [-1.0, 1.0]]) / h
        moments = h * np.array([2 * a + b, a + 2 * b]) / 6.0  # int xi phi_i over the element
        slopes = np.array([-1.0, 1.0]) / h
        N[np.ix_(idx, idx)] += 0.5 * np.outer(moments, slopes)
    return M, K, N


@dataclass(slots=True)
class _Front:
    t: float  # launch time
    dq: float  # rate change


@dataclass(slots=True, kw_only=True)
class PropagatingFlux:
    """q(x, t) on [0, W] for any feed schedule: superposed fronts of eqs. (4.6)-(4.8).

    See the module docstring for the model and its discretisation.

    Args:
        feed: the feed schedule.
        W: heap width (mm).
        A: diffusivity of the flux in eq. (4.7) (mm^2/s).
        C: front constant, x_f = sqrt(C (t - t_k)) (mm^2/s); default 2 A (linearised
            flux-slope relation).
        n_cells: P1 elements on [0, W] (and on the similarity interval [0, 1]).
        t_end: last time the flux will be asked for (s).
        dt_feed: sampling step of a continuous feed (s).
        q_initial: the steady feed before t = 0 (default: the feed at t = 0); a different
            feed at t = 0 launches a front then.
    """

    feed: FeedSchedule
    W: float
    A: float
    C: float | None = None
    n_cells: int = 200
    t_end: float = 0.0
    dt_feed: float = 0.1
    q_initial: float | None = None
    fronts: list[_Front] = field(init=False)
    q0: float = field(init=False)
    xi: np.ndarray = field(init=False, repr=False)
    profile: np.ndarray = field(init=False, repr=False)
    _rates: np.ndarray = field(init=False, repr=False)
    _modes: np.ndarray = field(init=False, repr=False)
    _coeff: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        require_positive("heap.W", self.W, units="mm")
        require_positive("wedge.A", self.A, units="mm^2/s")
        self.C = 2.0 * self.A if self.C is None else require_positive("wedge.C", self.C,
                                                                        units="mm^2/s")
        require_int("wedge.n_cells", self.n_cells, 2)
        times, rates = self.feed.steps(max(self.t_end, 0.0), dt=self.dt_feed)
        if self.q_initial is not None and self.q_initial != rates[0]:
            require_positive("feed.q_initial", self.q_initial, units="mm^2/s")
            times, rates = np.concatenate([[0.0], times]), np.concatenate([[self.q_initial],
                                                                           rates])
        self.q0 = float(rates[0])
        self.fronts = [_Front(t=float(t), dq=float(d))
                       for t, d in zip(times[1:], np.diff(rates), strict=True)]
        self.xi = np.linspace(0.0, 1.0, self.n_cells + 1)
        M, K, N = _p1_matrices(self.xi)
        # discrete similarity profile: (A/C) K p - N p = 0, p(0) = 1, p(1) = 0
        S = (self.A / self.C) * K - N
        inner = slice(1, -1)
        p = np.zeros(self.xi.size)
        p[0] = 1.0
        p[inner] = np.linalg.solve(S[inner, inner], -S[inner, 0])
        self.profile = p
        # relaxation on [0, W] (x = W xi): M_x = W M, K_x = K / W; d = p - linear part
        lin = 1.0 - self.xi
        mu, V = linalg.eigh(K[inner, inner] / self.W, self.W * M[inner, inner])
        self._rates = self.A * mu  # decay rates of the modes (1/s)
        self._modes = V  # M-orthonormal
        self._coeff = V.T @ (self.W * M[inner, inner]) @ (p - lin)[inner]

    @property
    def reach_time(self) -> float:
        """Time a front needs to reach the end wall, W^2/C (s)."""
        return self.W**2 / self.C

    @property
    def similarity(self) -> float:
        """lambda = x_f / sqrt(4 A (t - t_k)) = sqrt(C/(4A)) (1/sqrt(2) for C = 2A)."""
        return math.sqrt(self.C / (4.0 * self.A))

    def feed_rate(self, t: float) -> float:
        """q(0, t) of the step approximation (the rate the layer is fed at)."""
        return self.q0 + sum(f.dq for f in self.fronts if f.t <= t)

    @property
    def change_times(self) -> np.ndarray:
        """Times of the feed changes (s), each launching a front."""
        return np.array([f.t for f in self.fronts])

    def front_positions(self, t: float) -> np.ndarray:
        """Positions (mm) of the fronts still travelling at time t."""
        age = np.array([t - f.t for f in self.fronts if 0.0 <= t - f.t < self.reach_time])
        return np.sqrt(self.C * age)

    def flux(self, x: np.ndarray, t: float) -> np.ndarray:
        """q(x, t) (mm^2/s) at positions x (mm), 0 <= x <= W."""
        x = np.asarray(x, dtype=float)
        xi = x / self.W
        out = self.q0 * (1.0 - xi)
        relaxing = 0.0
        decay = np.zeros(self._rates.size)
        for f in self.fronts:
            age = t - f.t
            if age <= 0.0:
                continue
            if age < self.reach_time:
                xf = math.sqrt(self.C * age)
                out = out + f.dq * np.interp(x / xf, self.xi, self.profile, right=0.0)
            else:
                relaxing += f.dq
                decay += f.dq * np.exp(-self._rates * (age - self.reach_time))
        if relaxing != 0.0 or decay.any():
            nodal = np.zeros(self.xi.size)
            nodal[1:-1] = self._modes @ (self._coeff * decay)
            out = out + relaxing * (1.0 - xi) + np.interp(xi, self.xi, nodal)
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class SwitchingFlux:
    """The switching model's flux (sec. 4.3): q(x, t) = q_feed(t) (1 - x/W) everywhere at once."""

    feed: FeedSchedule
    W: float

    def flux(self, x: np.ndarray, t: float) -> np.ndarray:
        """q(x, t) (mm^2/s)."""
        return float(self.feed.rate(t)) * (1.0 - np.asarray(x, dtype=float) / self.W)


# -- layer kinematics from a local flux (MOVING.md sec. 2) ----------------------------------------
def layer_profile(zeta: np.ndarray, *, k: float = HEAP_K_DEFAULT) -> np.ndarray:
    """G(z') = (e^{k z'/delta} - e^{-k})/(1 - e^{-k}) at zeta = z'/delta in [-1, 0].

    G(0) = 1, G(-1) = 0; q G is the flux between the layer bottom and depth z'.
    """
    return (np.exp(k * np.asarray(zeta, dtype=float)) - math.exp(-k)) / -math.expm1(-k)


def layer_stream_function(q: np.ndarray, zeta: np.ndarray, *,
                          k: float = HEAP_K_DEFAULT) -> np.ndarray:
    """psi' = q (G(zeta) - 1) in the frame of the local surface: psi' = 0 on the surface.

    u' = d psi'/dz' (depth flux q), w' = -d psi'/dx = q'(x)(1 - G): zero at the surface, q' at
    the layer bottom (MOVING.md sec. 2). In units of q: pass q/q_ref and divide lengths by the
    reference scales to get the dimensionless field of eq. (E.3) (times 2: u~ = u/(2 q/delta)).
    """
    return np.asarray(q, dtype=float) * (layer_profile(zeta, k=k) - 1.0)


def lab_stream_function(q: np.ndarray, z: np.ndarray, h: np.ndarray, *, delta: float,
                        k: float = HEAP_K_DEFAULT) -> np.ndarray:
    """Lab-frame psi = q(x) G((z - h(x))/delta) in the layer h - delta <= z <= h, 0 below.

    The surface is a material line moving at dh/dt = -dq/dx, the static bed has psi = 0.
    """
    zeta = (np.asarray(z, dtype=float) - np.asarray(h, dtype=float)) / delta
    inside = zeta >= -1.0
    return np.where(inside, np.asarray(q, float) * layer_profile(np.clip(zeta, -1.0, 0.0), k=k),
                    0.0)


# -- the wedge on a moving mesh (figs. 4.6-4.7) ---------------------------------------------------
class WedgeKinematics:
    """Lab-frame flow of a flowing layer over a static bed with a local flux q(x, t).

    Implements :class:`femseg.kinematics.base.Kinematics` on a wedge mesh
    (:mod:`femseg.meshes.wedge`): nodes move vertically, ``nx + 1`` columns at x_a = a W/nx.

    * Surface rise (MOVING.md sec. 4, dh/dt = -dq/dx): the P1 rise rate hdot_h is the lumped L2
      projection of -dq_I/dx, q_I the P1 interpolant of q(., t) on the columns:
      hdot_a |phi_a| = -(q_{a+1} - q_{a-1})/2 (one-sided at the ends), so
      int_0^W hdot_h dx = q(0, t) - q(W, t) = q(0, t) exactly: the surface takes up the feed.
      The scene's mesh motion moves the surface nodes with this rate (:meth:`rise_rate`).
    * Stream function, one continuous P2 field (MOVING.md sec. 2):
      psi = Q_h(x) G((z - h_h(x))/delta) in the layer, 0 in the bed, with
      Q_h(x) = q(0, t) - int_0^x hdot_h (quadratic on each column interval, exact in P2) and
      h_h the current (P1) surface. On the surface psi = Q_h, so the velocity's normal flux
      through every surface facet, -d psi/ds, equals the mesh's, hdot_h dx: the surface is an
      exact discrete streamline *relative to the mesh* (no volume leaks through it); Q_h(W) = 0,
      so the end wall is a streamline; G(-1) = 0 makes the layer bottom and the bed psi = 0
      (static bed), and the inflow through x = 0 in the layer is q(0, t).
    * Shear rate gamma_dot = d u/dz = Q_h (k/delta)^2 e^{k (z - h)/delta}/(1 - e^{-k}) in the layer
      (Q_h, h as P1 nodal fields), segregation along n = (0, 1) (normal to the mean slope), normal
      diffusion D in the layer, none in the bed (``diffusion = "normal"``, D chi).
    * The bed is static, but its nodes move with the interface (the band stretches between its
      fixed bottom and the layer bottom): relative to the mesh the deposit moves with -u_m, and
      Galerkin/CN carries the sharp old-deposit/new-deposit boundary with dispersive
      over/undershoots. ``bed_upwind`` = beta adds, in the bed only, the vertical diffusivity of a
      first-order upwind scheme for that relative motion, D_up = beta |w_m| dz / 2 per cell
      (w_m the nodes' vertical velocity, dz the cell's row height): zero where the mesh does not
      move, conservative and the same for every species (sum c = 1 kept), first order in the
      relative displacement (it smears a deposit boundary over ~sqrt(beta dz s) after the
      nodes have moved a distance s past it).

    For q = q_1 (1 - x/W) the rise is uniform, hdot = q_1/W, Q_h = q and psi is eq. (E.1)'s stream
    function in the lab frame: relative to the mesh the layer velocity is eq. (4.4).

    Args:
        flux: ``flux(x, t)`` of the local flux (:class:`PropagatingFlux`, mm^2/s).
        geometry: the wedge geometry (:class:`femseg.meshes.wedge.WedgeGeometry`).
        k: velocity profile constant.
        diffusivity: D in the layer (mm^2/s).
        bed_diffusivity: D in the bed (mm^2/s; default 0, the static deposit).
        bed_upwind: beta of the bed's upwind diffusivity D_up (0: none; 1, the default:
            first-order upwind, as the scene's ``wedge.bed_upwind``).
    """

    diffusion = "normal"

    def __init__(self, flux, geometry, *, k: float = HEAP_K_DEFAULT, diffusivity: float,
                 bed_diffusivity: float = 0.0, bed_upwind: float = 1.0) -> None:
        self.flux = flux
        self.geometry = geometry
        self.k = float(k)
        self.D = require_positive("heap.D", diffusivity, units="mm^2/s")
        self.D_bed = require_range("wedge.bed_diffusion", bed_diffusivity, 0.0, None,
                                   units="mm^2/s")
        self.bed_upwind = require_range("wedge.bed_upwind", bed_upwind, 0.0, None)
        self._mesh = None
        self.x = geometry.x_columns
        self.dx = geometry.W / geometry.nx

    # -- the rise rate, shared with the mesh motion -------------------------------------------
    def rise_rate(self, t: float) -> np.ndarray:
        """Nodal dh/dt of the columns at time t (lumped projection of -dq/dx)."""
        q = self.flux(self.x, t)
        rate = np.empty_like(q)
        rate[1:-1] = -(q[2:] - q[:-2]) / (2.0 * self.dx)
        rate[0] = -(q[1] - q[0]) / self.dx
        rate[-1] = -(q[-1] - q[-2]) / self.dx
        return rate

    def column_flux(self, t: float, x: np.ndarray) -> np.ndarray:
        """Q_h(x) = q(0, t) - int_0^x hdot_h at positions x (exact for the P1 rate)."""
        rate = self.rise_rate(t)
        q0 = float(self.flux(np.array([0.0]), t)[0])
        cumulative = np.concatenate([[0.0], np.cumsum(0.5 * self.dx * (rate[1:] + rate[:-1]))])
        a = np.clip(np.floor(x / self.dx).astype(np.int64), 0, self.geometry.nx - 1)
        s = x / self.dx - a
        inner = self.dx * (rate[a] * s + 0.5 * (rate[a + 1] - rate[a]) * s**2)
        return q0 - cumulative[a] - inner

    @property
    def nodes(self):
        """Column and layer/bed fractions of the local geometry nodes (as built)."""
        return self._nodes

    def surface(self, domain) -> np.ndarray:
        """Current surface height of every column (all ranks), from the mesh geometry."""
        x = domain.mesh.geometry.x
        nodes = self._nodes
        top = nodes.in_layer & (nodes.fraction < 1e-9)
        h = np.full(self.x.size, -np.inf)
        np.maximum.at(h, nodes.column[top], x[top, 1])
        out = np.empty_like(h)
        domain.comm.Allreduce(h, out, op=MPI.MAX)
        return out

    # -- the Kinematics protocol ----------------------------------------------------------------
    def _build(self, domain) -> None:
        from dolfinx import fem

        from femseg.kinematics.base import StreamFunctionFlow

        self._mesh = domain.mesh
        self._nodes = self.geometry.nodes(domain.mesh.geometry.x)
        self.flow = StreamFunctionFlow(domain)
        self.velocity = self.flow.velocity
        V1 = fem.functionspace(domain.mesh, ("Lagrange", 1))
        self._Q = fem.Function(V1, name="Q_h")
        self._h = fem.Function(V1, name="h_h")
        self.layer_indicator = domain.indicator("layer")
        D = fem.Function(self.layer_indicator.function_space, name="D")
        chi = self.layer_indicator.x.array
        D.x.array[:] = self.D * chi + self.D_bed * (1.0 - chi)
        self.diffusivity = D
        self._bed_cells(domain, D.function_space)
        self.normal = ufl.as_vector((0.0, 1.0))
        X = ufl.SpatialCoordinate(domain.mesh)
        k, delta = self.k, self.geometry.delta
        self.shear_rate = self.layer_indicator * ufl.max_value(self._Q, 0.0) * (
            (k / delta) ** 2 / -math.expm1(-k)) * ufl.exp(k * ufl.min_value(
                X[1] - self._h, 0.0) / delta)
        bed = domain.cells("bed")
        P2 = self.flow.space
        self._bed_dofs = np.unique(P2.dofmap.list[bed].ravel())
        self._layer_dofs = np.setdiff1d(np.unique(P2.dofmap.list[domain.cells("layer")].ravel()),
                                        self._bed_dofs)
        x1 = V1.tabulate_dof_coordinates()[:, 0]
        self._col1 = np.rint(x1 / self.dx).astype(np.int64)

    def _bed_cells(self, domain, Q) -> None:
        """Columns and band fractions of the vertices of every local bed cell (for D_up)."""
        bed = domain.cells("bed")
        vertices = domain.mesh.geometry.dofmaps[0][bed]
        self._bed_q = Q.dofmap.list[bed, 0]
        self._bed_column = self._nodes.column[vertices]
        self._bed_fraction = self._nodes.fraction[vertices]

    def upwind_diffusivity(self, t: float, h: np.ndarray) -> np.ndarray:
        """D_up = beta |w_m| dz / 2 of the local bed cells at time t for surface heights h.

        A bed node at band fraction f moves with w_m = f dh/dt of its column (the band stretches
        linearly, :meth:`femseg.meshes.wedge.WedgeGeometry.positions`); dz = (f_max - f_min) times
        the band thickness h - delta - z_bottom, averaged over the cell's columns.
        """
        g = self.geometry
        rate = np.abs(self.rise_rate(t))[self._bed_column]
        speed = (self._bed_fraction * rate).mean(axis=1)
        thickness = (h - g.delta - g.z_bottom)[self._bed_column].mean(axis=1)
        dz = (self._bed_fraction.max(axis=1) - self._bed_fraction.min(axis=1)) * thickness
        return 0.5 * self.bed_upwind * speed * dz

    def update(self, t: float, domain) -> None:
        """Set psi, Q_h, h_h (and the bed's D_up) for time t on the domain's current geometry."""
        if domain.mesh is not self._mesh:
            self._build(domain)
        h = self.surface(domain)
        if self.bed_upwind > 0.0:
            self.diffusivity.x.array[self._bed_q] = self.D_bed + self.upwind_diffusivity(t, h)
        xz = self.flow.dof_coordinates()
        psi = np.zeros(xz.shape[0])
        d = self._layer_dofs
        x, z = xz[d, 0], xz[d, 1]
        h_at = np.interp(x, self.x, h)
        zeta = np.clip((z - h_at) / self.geometry.delta, -1.0, 0.0)
        psi[d] = self.column_flux(t, x) * layer_profile(zeta, k=self.k)
        self.flow.set(psi)
        self.flow.psi.x.scatter_forward()
        self._Q.x.array[:] = self.column_flux(t, self.x[self._col1])
        self._h.x.array[:] = h[self._col1]
