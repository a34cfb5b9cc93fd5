"""Centre filling of a quasi-2D hopper: the segregated initial state of the discharge (ch. 5).

The seed's §5.2 and fig. 5.1(c): a well-mixed feed enters at the centre of the hopper over the
width ``W_f`` (0.04 m) at the 2-D rate ``q(t)`` with the outlet closed; two heaps flow from the
centre to the walls, segregate in their flowing layers and deposit as the hopper fills (small
particles near the centre, large near the walls, a mixed column at the centre line). The
heap machinery of ch. 3 (§3.3, eq. 3.9 with the kinematics of eq. E.3,
:func:`femseg.scenes.heap.march_heap`) gives the deposit along each heap; this module maps it
to every point of the hopper. Left half (the right is its mirror image), SI units (m, s), ``x``
from the left wall, ``z`` up from the outlet plane, as :mod:`femseg.kinematics.discharge`.

**Approximations** (all stated in the summary of a run):

1. *Fill surface* (:class:`FillGeometry`): flat over the feed zone ``x_f <= x <= W/2``
   (``x_f = (W - W_f)/2``) at the *stage* height ``z_f``, straight at the repose angle ``phi``
   from ``(x_f, z_f)`` down to the wall (or, at the very start, to the closed outlet), i.e. the
   region below ``min(z_f, z_f - (x_f - x) tan(phi))``. The surface *rises uniformly*
   (translates vertically, as the seed's bounded heaps at a sufficiently high feed rate, §3.3
   and §5.1): ``dz_f/dt = (q/2)/l(z_f)``, ``l = W/2 - x_w(z_f)`` the horizontal span of the
   surface (``x_w`` its wall end), so the stage is a function of the fed volume only.
2. *Feed zone*: what lies below the feed zone is the feed itself (the mixed column at the centre
   line of fig. 5.1c; the seed: "inadequate time to segregate before being deposited").
3. *Quasi-steady heap*: at each stage the flowing layer is the steady bounded heap of ch. 3 with
   the horizontal length ``L_h = x_f - x_w(z_f)`` (the local half-width minus ``W_f/2``; slope
   length ``L = L_h/cos(phi)``), in the converging section as well, where the hopper's inclined
   wall stands in for the heap's vertical end wall. The layer carries the part of the half feed
   that does not stay in the feed zone, ``q_L = (q/2) L_h/l``, and deposits it uniformly along
   the slope (``w~(-1) = -1/2`` of eq. E.3) - the uniform rise of 1. The deposit at the fraction
   ``x~`` along the heap (0 at the feed zone, 1 at the wall) has the composition of the
   layer bottom ``c_i(x~, z~ = -1)`` of the heap march. Quasi-steady: the layer adjusts at once
   to the slowly growing length (its residence time ``delta L/(2 q_L)`` is about a second, the
   fill takes minutes).
4. *Heap groups*: ``Lambda = S L/delta^2`` and ``Pe = 2 q_L delta/(D L)`` (:mod:`femseg.scenes.
   heap`); with ``D`` from eq. (5.5) at the layer-mean shear rate ``k q_L/(2 delta^2)`` the
   Peclet number ``4 delta^3/(C k d_bar^2 L)`` does not depend on ``q_L``, so the deposit
   depends on the stage only through ``L_h``: every stage of the vertical section deposits the
   same profile, and in the converging section the profile is computed at ``K`` heap lengths
   ``L_h = L_top k/K`` (one march each) and interpolated linearly in ``L_h`` between them
   (``L_h = 0`` deposits the feed). ``K`` is a resolution parameter (``fill.heights``).

**Point -> stage** (:meth:`FilledHopper.composition`): the surface passes a point ``(x, z)`` at
the stage ``z_f = z`` in the feed zone and ``z_f = z + (x_f - x) tan(phi)`` on the heap side, at
the fraction ``x~ = (x_f - x)/L_h(z_f)`` along that stage's heap.

**Discrete filled state** (:class:`FilledHopper`): the stage-grid cells - bands between stage
lines (the breakpoints of ``x_w(z_f)`` at the floor, the wall kink and every feed switch are
band edges) times ``n_x`` bins in ``x~`` on the heap side, one feed-zone cell per band. A cell
holds the deposit of its band's mid stage averaged over its bin (the profiles are piecewise
linear in ``x~``). Inside a band the map ``(z_f, x~) -> (x, z)`` is bilinear with Jacobian
``L_h(z_f)`` (linear in ``z_f``), so the straight-edged cells tile the band exactly and every
cell of a band has the same area; each profile's trapezoid integral over ``x~`` is made exactly
the feed fraction (proportional fitting of the resampled march output, defect reported), so
each band holds exactly its fed volume of every species and ``sum_i c_i = 1`` in every cell.

**Hand-over to the discharge** (the seed starts the discharge from a V-shaped surface): the V of
:class:`~femseg.kinematics.discharge.DischargeGeometry` holds the fill's volume. Where it lies
above the final fill surface (near the walls) the filling is *continued* quasi-steadily (the
stage grid extends to the stage of the V's wall corner); the fill above the V (the peak around
the feed zone) is not part of the discharge. So the V holds the fill's total volume but not
each species' fed volume; :meth:`FilledHopper.volumes_below` gives the exact V-state volumes of
the cells (clipped by the V's side) and the summary the change against the fed volumes.

**Modulated feed** (ch. 4 §4.6, beyond the seed): :class:`FillFeed` alternates a fast and a slow
phase at the same mean rate; the stage at which a point was passed fixes the time, hence the
phase. The deposit model (:class:`DepositModel`) is a protocol: the stand-in here,
:class:`QuasiSteadyDeposit`, deposits each phase's *steady* heap (its own ``q``, ``delta``,
``D``), the switching model of ch. 4 in the limit of phases long against the layer's residence
time (``tau_j >> 1``; reported, with the fraction ``~1/tau_j`` of each phase's deposit the
transient would change). The switching model of the modulated-heap scene implements the same
``profile(L_h, t)`` once it can be evaluated for a given heap length.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from mpi4py import MPI
from scipy.optimize import brentq

from femseg import groups
from femseg.config import Params, validate
from femseg.errors import FemsegError, require_positive, require_range
from femseg.kinematics.discharge import polygon_area
from femseg.kinematics.heap import HEAP_K_DEFAULT, BoundedHeapKinematics
from femseg.meshes.hopper import HopperGeometry
from femseg.mixture import Mixture

__all__ = [
    "DELTA_EXPONENT",
    "DepositModel",
    "FillFeed",
    "FillGeometry",
    "FilledHopper",
    "HeapDeposits",
    "HeapPhase",
    "QuasiSteadyDeposit",
    "clip_polygon",
    "fill_hopper",
    "restore_volumes",
]

DELTA_EXPONENT = math.log(math.sqrt(3.71 / 0.65)) / math.log(23.6 / 2.0)
"""``m`` of ``delta ~ q^m`` (0.353): fig. 4.2's ``Lambda_s/Lambda_f = 3.71/0.65`` at one ``S`` and
``L`` is ``(delta_f/delta_s)^2`` at ``q_f/q_s = 23.6/2.0``."""


# -- polygons ----------------------------------------------------------------------------------
def clip_polygon(poly: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """The part of a convex polygon ``(m, 2)`` with ``a x + b z <= c`` (Sutherland-Hodgman)."""
    if poly.shape[0] == 0:
        return poly
    s = poly @ np.array([a, b]) - c
    out = []
    m = poly.shape[0]
    for k in range(m):
        p, q = poly[k], poly[(k + 1) % m]
        sp, sq = s[k], s[(k + 1) % m]
        if sp <= 0.0:
            out.append(p)
        if (sp < 0.0 < sq) or (sq < 0.0 < sp):
            out.append(p + (sp / (sp - sq)) * (q - p))
    return np.array(out).reshape(-1, 2)


# -- geometry of the fill ------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class FillGeometry:
    """The left half hopper filled from the centre (module docstring, approximations 1-3).

    Attributes:
        hopper: the hopper (SI); its walls continue vertically above ``H``.
        W_f: feed-zone width of the whole hopper (m), ``0 < W_f < W``.
        phi_deg: repose angle of the fill heap (deg), ``0 < phi < 90``.
    """

    hopper: HopperGeometry
    W_f: float = 0.04
    phi_deg: float = 25.0

    def __post_init__(self) -> None:
        require_range("W_f", self.W_f, 0.0, self.hopper.W, lo_open=True, hi_open=True, units="m")
        require_range("phi", self.phi_deg, 0.0, 90.0, lo_open=True, hi_open=True, units="deg")

    @property
    def tan_phi(self) -> float:
        return math.tan(math.radians(self.phi_deg))

    @property
    def cos_phi(self) -> float:
        return math.cos(math.radians(self.phi_deg))

    @property
    def tan_beta(self) -> float:
        return math.tan(self.hopper.beta)

    @property
    def half_width(self) -> float:
        return 0.5 * self.hopper.W

    @property
    def x_f(self) -> float:
        """Edge of the feed zone, ``(W - W_f)/2``."""
        return 0.5 * (self.hopper.W - self.W_f)

    @property
    def x1(self) -> float:
        """Outlet edge ``(W - W_o)/2`` (foot of the inclined wall)."""
        return self.hopper.x_outlet[0]

    @property
    def top(self) -> float:
        """Height of the polygon the regions are clipped from (well above any stage)."""
        return 2.0 * (self.hopper.H + self.hopper.W)

    def tall_polygon(self) -> np.ndarray:
        """The half hopper up to :attr:`top` (counter-clockwise)."""
        return np.array([(self.x1, 0.0), (self.half_width, 0.0), (self.half_width, self.top),
                         (0.0, self.top), (0.0, self.hopper.H_c)])

    # -- the surface of a stage ---------------------------------------------------------------
    def wall_end(self, z_f) -> np.ndarray:
        """``x_w``: where the surface of stage ``z_f`` leaves the material on the left."""
        z = np.asarray(z_f, dtype=float)
        tb, tp, x1, xf = self.tan_beta, self.tan_phi, self.x1, self.x_f
        x_incl = (x1 * tb + xf * tp - z) / (tb + tp)
        out = np.where(x_incl > x1, xf - z / tp, x_incl)  # the slope meets the closed outlet
        out = np.maximum(out, 0.0)  # ... or the vertical wall
        no_heap = x_incl >= xf  # the feed zone alone (W_f > W_o, low stages)
        return np.where(no_heap, np.clip(x1 - z / tb, 0.0, None), out)

    def heap_length(self, z_f) -> np.ndarray:
        """Horizontal heap length ``L_h = x_f - x_w`` (0 while the feed zone fills alone)."""
        return np.maximum(self.x_f - self.wall_end(z_f), 0.0)

    def span(self, z_f) -> np.ndarray:
        """``l = W/2 - x_w = dA/dz_f``: horizontal span of the surface inside the material."""
        return self.half_width - self.wall_end(z_f)

    def breakpoints(self) -> list[float]:
        """Stages where ``x_w(z_f)`` changes its linear law (heap start, outlet floor, kink)."""
        tb, tp, x1, xf = self.tan_beta, self.tan_phi, self.x1, self.x_f
        points = [self.hopper.H_c + xf * tp]  # the wall end reaches the kink
        if xf < x1:
            points.append((x1 - xf) * tb)  # the heap starts on the inclined wall
        else:
            points.append((xf - x1) * tp)  # the slope leaves the closed outlet
        return sorted(p for p in points if p > 0.0)

    def polygon(self, z_f: float) -> np.ndarray:
        """Vertices of the material below the surface of stage ``z_f`` (counter-clockwise)."""
        poly = clip_polygon(self.tall_polygon(), 0.0, 1.0, z_f)
        return clip_polygon(poly, -self.tan_phi, 1.0, z_f - self.tan_phi * self.x_f)

    def area(self, z_f) -> np.ndarray:
        """Material area below stage ``z_f`` (half hopper, m^2): exact, vectorised.

        ``A`` is quadratic between :meth:`breakpoints` (``dA/dz_f = l`` is linear there): the
        trapezoid of ``l`` from the breakpoint below, whose area is the polygon's.
        """
        z = np.asarray(z_f, dtype=float)
        knots = np.array([0.0, *self.breakpoints()])
        base = np.array([polygon_area(self.polygon(k)) for k in knots])
        i = np.clip(np.searchsorted(knots, z, side="right") - 1, 0, knots.size - 1)
        zk = knots[i]
        return np.where(z <= 0.0, 0.0, base[i] + 0.5 * (z - zk) * (self.span(zk) + self.span(z)))

    def stage_of_area(self, area: float) -> float:
        """The stage whose material area (half hopper) is ``area``."""
        area = require_positive("area", area, units="m^2")
        return float(brentq(lambda z: float(self.area(z)) - area, 0.0, self.top, xtol=1e-15,
                            rtol=4 * np.finfo(float).eps, maxiter=500))

    def stage(self, x, z) -> np.ndarray:
        """Stage at which the surface passes the points ``(x, z)``."""
        x, z = np.asarray(x, dtype=float), np.asarray(z, dtype=float)
        return np.where(x >= self.x_f, z, z + (self.x_f - x) * self.tan_phi)

    def fraction(self, x, z_f) -> np.ndarray:
        """Fraction ``x~`` along the heap of stage ``z_f`` (0 at the feed zone, 1 at the wall)."""
        L = self.heap_length(z_f)
        with np.errstate(invalid="ignore", divide="ignore"):
            xt = (self.x_f - np.asarray(x, dtype=float)) / L
        return np.clip(np.where(L > 0.0, xt, 0.0), 0.0, 1.0)

    def heap_point(self, z_f: float, xt: np.ndarray) -> np.ndarray:
        """Points at the fractions ``xt`` along the surface of stage ``z_f``, ``(m, 2)``."""
        L = float(self.heap_length(z_f))
        xt = np.asarray(xt, dtype=float)
        return np.column_stack([self.x_f - xt * L, z_f - xt * L * self.tan_phi])


# -- the feed ----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class FillFeed:
    """Feed schedule of the fill: steady, or phases repeated cyclically (whole hopper).

    Attributes:
        rates: 2-D feed rate of each phase (m^2/s).
        durations: duration of each phase (s); ``None`` for a steady feed (one phase).
        names: phase labels.
    """

    rates: tuple[float, ...]
    durations: tuple[float, ...] | None = None
    names: tuple[str, ...] = ("steady",)

    def __post_init__(self) -> None:
        for k, q in enumerate(self.rates):
            require_positive(f"rates[{k}]", q, units="m^2/s")
        if self.durations is None:
            if len(self.rates) != 1:
                raise FemsegError("durations", "a steady feed has one rate", "one rate")
            return
        if len(self.durations) != len(self.rates) or not self.durations:
            raise FemsegError("durations", "one duration per phase", f"{len(self.rates)} values")
        for k, t in enumerate(self.durations):
            require_positive(f"durations[{k}]", t, units="s")

    @classmethod
    def modulated(cls, *, q: float, ratio: float, period: float, duty: float,
                  start: str = "fast") -> FillFeed:
        """Fast/slow phases at the mean rate ``q``: ``q_f = ratio q_s``, ``t_f = duty period``.

        ``duty`` 0 or 1, or ``ratio`` 1, is the steady feed ``q``.
        """
        if duty <= 0.0 or duty >= 1.0 or ratio == 1.0:
            return cls(rates=(q,))
        q_s = q / (1.0 + duty * (ratio - 1.0))
        phases = [("fast", ratio * q_s, duty * period), ("slow", q_s, (1.0 - duty) * period)]
        if start == "slow":
            phases.reverse()
        return cls(rates=tuple(p[1] for p in phases), durations=tuple(p[2] for p in phases),
                   names=tuple(p[0] for p in phases))

    @property
    def steady(self) -> bool:
        return self.durations is None

    @property
    def period(self) -> float:
        return math.inf if self.steady else float(sum(self.durations))

    @property
    def cycle_volume(self) -> float:
        """Volume fed per cycle (m^2; the whole hopper)."""
        return math.inf if self.steady else float(np.dot(self.rates, self.durations))

    @property
    def mean_rate(self) -> float:
        return self.rates[0] if self.steady else self.cycle_volume / self.period

    def _starts(self) -> tuple[np.ndarray, np.ndarray]:
        t = np.concatenate([[0.0], np.cumsum(self.durations)])
        v = np.concatenate([[0.0], np.cumsum(np.multiply(self.rates, self.durations))])
        return t, v

    def volume(self, t) -> np.ndarray:
        """Fed volume ``int_0^t q dt`` (m^2)."""
        t = np.asarray(t, dtype=float)
        if self.steady:
            return self.rates[0] * t
        ts, vs = self._starts()
        cycles, rest = np.divmod(t, self.period)
        return cycles * self.cycle_volume + np.interp(rest, ts, vs)

    def time_of(self, volume) -> np.ndarray:
        """Time at which the fed volume reaches ``volume``."""
        v = np.asarray(volume, dtype=float)
        if self.steady:
            return v / self.rates[0]
        ts, vs = self._starts()
        cycles, rest = np.divmod(v, self.cycle_volume)
        return cycles * self.period + np.interp(rest, vs, ts)

    def phase(self, t) -> np.ndarray:
        """Index of the phase feeding at time ``t``."""
        t = np.asarray(t, dtype=float)
        if self.steady:
            return np.zeros(t.shape, dtype=int)
        ts, _ = self._starts()
        rest = np.mod(t, self.period)
        return np.clip(np.searchsorted(ts, rest, side="right") - 1, 0, len(self.rates) - 1)

    def switches(self, t_end: float) -> list[float]:
        """Times of the phase changes in ``(0, t_end)``."""
        if self.steady:
            return []
        ts, _ = self._starts()
        out, base = [], 0.0
        while base < t_end:
            out += [base + s for s in ts[1:] if 0.0 < base + s < t_end]
            base += self.period
        return out


# -- heap deposits -------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class HeapPhase:
    """The flowing layer of one feed phase (mm and mm^2/s: the units of the heap scene).

    Attributes:
        name: label.
        q: whole-hopper feed rate of the phase (mm^2/s); each heap gets ``q/2`` less the feed
            zone's share.
        delta: layer thickness (mm).
        D: diffusion coefficient (mm^2/s), or None for eq. (5.5) at the layer-mean shear rate.
    """

    name: str
    q: float
    delta: float
    D: float | None = None


class DepositModel(Protocol):
    """What a fill stage deposits along its heap (module docstring)."""

    x: np.ndarray
    """Fractions ``x~`` of the profile nodes (0 at the feed zone, 1 at the wall)."""

    def profiles(self, L_h: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Deposits ``(npts, x.size, n)`` of heaps of horizontal lengths ``L_h`` (m) at fill
        times ``t``: rows sum to 1, each column's trapezoid integral is the feed fraction."""

    def breaks(self, t_end: float) -> list[float]:
        """Times in ``(0, t_end)`` where the deposit changes discontinuously."""


def _fit_profile(P: np.ndarray, w: np.ndarray, target: np.ndarray, *, tol: float = 1e-14,
                 max_iterations: int = 200) -> np.ndarray:
    """Proportional fitting of ``P`` (rows sum 1) to column integrals ``w @ P = target``."""
    P = np.clip(P, 0.0, None)
    P /= P.sum(axis=1, keepdims=True)
    scale = np.maximum(target, np.finfo(float).tiny)
    for _ in range(max_iterations):
        V = w @ P
        if np.max(np.abs(V - target) / scale) <= tol:
            break
        P *= np.where(V > 0.0, target / np.where(V > 0.0, V, 1.0), 0.0)
        P /= P.sum(axis=1, keepdims=True)
    return P


def _heap_error(err: FemsegError, prefix: str) -> FemsegError:
    """A heap-scene error on ``numerics.<key>`` as the fill's key (``fill.n_z``, ...)."""
    key = err.field.split(".")[-1]
    path = f"{prefix}.{key}" if key in FILL_HEAP_KEYS else f"{prefix}.heap_numerics.{key}"
    message = str(err).split(": ", 1)[-1].split(" (allowed:")[0]
    return FemsegError(path, message, err.allowed)


FILL_HEAP_KEYS = ("n_z", "dx")
"""Keys of the heap scene's ``[numerics]`` the fill section has as its own keys."""


def heap_numerics(values: dict[str, Any], *, field: str = "fill") -> Params:
    """The heap scene's ``[numerics]`` with ``values`` (``x_end = 1``: the heap reaches the wall).

    Raises:
        FemsegError: an unknown or invalid key, named under ``field``.
    """
    from femseg.scenes import heap

    section = next(e for e in heap.SCHEMA.entries if e.name == "numerics")
    known = [e.name for e in section.entries]
    for key in values:
        if key not in known or key == "x_end":
            raise FemsegError(f"{field}.heap_numerics.{key}", "not a key of the heap scene's "
                              "[numerics] (x_end is 1)", ", ".join(k for k in known
                                                                    if k != "x_end"))
    try:
        return validate({"numerics": {**values, "x_end": 1.0}}, heap.SCHEMA).numerics
    except FemsegError as err:
        raise _heap_error(err, field) from None


class HeapDeposits:
    """Deposit profiles of the quasi-steady heaps, one march per (phase, sampled length).

    Args:
        mixture: the species (values in mm or kg/m^3, feed fractions).
        a: dimensionless species values (``values/d0``).
        weights: species quadrature weights in a~ (for the heap's PSD outputs only).
        segregation: (n, n) segregation lengths S_ij (mm), eq. 5.3 / 3.12 (zero: none).
        d_bar: mean particle diameter (mm), eq. (5.5).
        geometry: the fill geometry.
        phases: the feed phases.
        L_top: the largest horizontal heap length needed (m).
        heights: number ``K`` of sampled heap lengths ``L_top k/K``, ``k = 1..K``.
        n_x: profile intervals in ``x~``.
        k: velocity profile constant (eq. E.1).
        C_diffusion: constant of eq. (5.5).
        numerics: keys of the heap scene's ``[numerics]`` (``n_z``, ``dx``, ...).
        field: key prefix of errors (``"fill"``).
        comm: the marches are spread over its ranks (each one is serial) and gathered.

    Attributes:
        lengths: ``(K + 1,)`` sampled horizontal lengths (m), the first 0.
        profiles: ``(n_phases, K + 1, n_x + 1, n)``.
        samples: per (phase, length) march report (groups, budget, normalisation defect, time).
    """

    def __init__(self, *, mixture: Mixture, a: np.ndarray, weights: np.ndarray,
                 segregation: np.ndarray, d_bar: float, geometry: FillGeometry,
                 phases: Sequence[HeapPhase], L_top: float, heights: int, n_x: int,
                 k: float = HEAP_K_DEFAULT, C_diffusion: float = 0.1,
                 numerics: dict[str, Any] | None = None, field: str = "fill",
                 comm: MPI.Comm = MPI.COMM_SELF) -> None:
        from femseg.scenes import heap

        self.mixture, self.a, self.weights = mixture, np.asarray(a), np.asarray(weights)
        self.S = np.asarray(segregation, dtype=float)
        self.d_bar, self.geometry, self.phases = float(d_bar), geometry, tuple(phases)
        self.k, self.C_diffusion, self.field = float(k), float(C_diffusion), field
        self.n_x = int(n_x)
        self.x = np.linspace(0.0, 1.0, self.n_x + 1)
        self._w = np.full(self.x.size, 1.0 / self.n_x)
        self._w[[0, -1]] *= 0.5
        self.lengths = L_top * np.arange(heights + 1) / heights
        self._numerics = heap_numerics(numerics or {}, field=field)
        self._march, self._model_class = heap.march_heap, heap.HeapModel
        feed = np.tile(mixture.fractions, (self.x.size, 1))
        jobs = [(j, i) for j in range(len(self.phases)) for i in range(1, heights + 1)]
        mine: dict[tuple[int, int], Any] = {}
        for n, (j, i) in enumerate(jobs):
            if n % comm.size == comm.rank:
                try:
                    mine[(j, i)] = self._solve(self.phases[j], float(self.lengths[i]))
                except FemsegError as err:  # raised on every rank below, not on this one alone
                    mine[(j, i)] = err
                    break
        results = {key: value for part in comm.allgather(mine) for key, value in part.items()}
        failed = [results[key] for key in sorted(results) if isinstance(results[key], Exception)]
        if failed:
            raise failed[0]
        self.profiles = np.zeros((len(self.phases), heights + 1) + feed.shape)
        self.profiles[:, 0] = feed
        self.samples: list[dict[str, Any]] = []
        for (j, i) in jobs:
            profile, report = results[(j, i)]
            self.profiles[j, i] = profile
            self.samples.append({"phase": self.phases[j].name, **report})

    def groups(self, phase: HeapPhase, L_h: float) -> dict[str, float]:
        """Layer flux, slope length, D, Lambda_max, Pe and residence time of a heap (mm, s)."""
        g = self.geometry
        L_h_mm = 1e3 * L_h
        L = L_h_mm / g.cos_phi
        q_L = 0.5 * phase.q * L_h / (L_h + 0.5 * g.W_f)  # l = L_h + W_f/2
        gamma_bar = self.k * q_L / (2.0 * phase.delta**2)
        D = phase.D if phase.D is not None else groups.diffusion_from_shear(
            gamma_bar, self.d_bar, C_D=self.C_diffusion)
        return {"L_h_mm": L_h_mm, "L_mm": L, "q_layer_mm2_s": q_L, "delta_mm": phase.delta,
                "D_mm2_s": D, "Pe": groups.peclet_heap(q_L, phase.delta, D, L),
                "Lambda_max": float(self.S.max()) * L / phase.delta**2,
                "residence_time_s": groups.residence_time(phase.delta, L, q_L)}

    def _solve(self, phase: HeapPhase, L_h: float) -> tuple[np.ndarray, dict[str, Any]]:
        start = time.process_time()
        info = self.groups(phase, L_h)
        model = self._model_class(
            mixture=self.mixture, a=self.a, weights=self.weights,
            kinematics=BoundedHeapKinematics(k=self.k),
            Lambda=self.S * info["L_mm"] / phase.delta**2, Pe=info["Pe"],
            groups={"L_mm": info["L_mm"], "delta_mm": phase.delta})
        try:
            sol = self._march(model, self._numerics)
        except FemsegError as err:
            raise _heap_error(err, self.field) from None
        raw = np.column_stack([np.interp(self.x, sol.x_bottom, c) for c in sol.c_bottom.T])
        raw /= raw.sum(axis=1, keepdims=True)
        feed = self.mixture.fractions
        defect = float(np.max(np.abs(self._w @ raw - feed) / np.maximum(feed, 1e-300)))
        profile = _fit_profile(raw, self._w, feed)
        info.update(stations=int(sol.x_bottom.size), budget=float(sol.budget_error().max()),
                    normalisation_defect=defect, cpu_s=time.process_time() - start,
                    bottom_mean=[float(v) for v in (profile @ self.a)[[0, self.n_x // 2, -1]]])
        return profile, info

    def profile(self, phase: int, L_h) -> np.ndarray:
        """Deposit profiles for heap lengths ``L_h`` (m), linear between the samples:
        ``(x.size, n)`` for a scalar, ``(npts, x.size, n)`` for an array."""
        L = np.clip(np.asarray(L_h, dtype=float), 0.0, self.lengths[-1])
        i = np.clip(np.searchsorted(self.lengths, L, side="right") - 1, 0,
                    self.lengths.size - 2)
        w = (L - self.lengths[i]) / (self.lengths[i + 1] - self.lengths[i])
        P = self.profiles[phase]
        w = np.asarray(w)[..., None, None]
        return (1.0 - w) * P[i] + w * P[i + 1]


class QuasiSteadyDeposit:
    """Each feed phase deposits its own steady heap (the switching model for ``tau_j >> 1``).

    Args:
        heaps: the per-phase profiles.
        feed: the schedule (which phase feeds at time ``t``).
    """

    def __init__(self, heaps: HeapDeposits, feed: FillFeed) -> None:
        self.heaps, self.feed, self.x = heaps, feed, heaps.x

    def profiles(self, L_h: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`profile`: ``(npts, x.size, n)``."""
        phase = self.feed.phase(t)
        out = np.empty((np.size(L_h), self.x.size, self.heaps.mixture.n))
        for j in np.unique(phase):
            sel = phase == j
            out[sel] = self.heaps.profile(int(j), np.asarray(L_h)[sel])
        return out

    def breaks(self, t_end: float) -> list[float]:
        return self.feed.switches(t_end)


# -- the filled hopper ----------------------------------------------------------------------------
@dataclass(slots=True, kw_only=True)
class FilledHopper:
    """The stage-grid cells of a centre-filled half hopper (module docstring).

    Attributes:
        geometry: the fill geometry.
        feed: the feed schedule.
        deposit: the deposit model.
        fractions: feed volume fractions.
        z_end: final fill stage (the filled area equals the target volume).
        t_end: fill time (s).
        cells: vertices of each cell (list of ``(m, 2)`` arrays, counter-clockwise).
        area: cell areas (m^2).
        C: cell compositions ``(n_cells, n)``.
        stage: mid stage of each cell's band.
        feed_zone: cell lies in the feed zone.
        filled: cell lies below the final fill surface (else: continued filling).
    """

    geometry: FillGeometry
    feed: FillFeed
    deposit: Any
    fractions: np.ndarray
    z_end: float
    t_end: float
    cells: list[np.ndarray] = field(default_factory=list)
    area: np.ndarray = field(default_factory=lambda: np.zeros(0))
    C: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    stage: np.ndarray = field(default_factory=lambda: np.zeros(0))
    feed_zone: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    filled: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def stage_time(self, z_f) -> np.ndarray:
        """Fill time at which the surface reaches stage ``z_f`` (the schedule's, continued)."""
        return self.feed.time_of(2.0 * self.geometry.area(z_f))

    def composition(self, points: np.ndarray) -> np.ndarray:
        """Deposit composition at points ``(npts, 2)`` (m): ``(npts, n)``, linear in ``x~``
        between the profile nodes and in the heap length between the sampled heaps."""
        g = self.geometry
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        x, z = pts[:, 0], pts[:, 1]
        out = np.tile(self.fractions, (pts.shape[0], 1))
        z_f = np.maximum(g.stage(x, z), 0.0)
        L = g.heap_length(z_f)
        heap = (x < g.x_f) & (L > 0.0)
        if np.any(heap):
            xt = g.fraction(x[heap], z_f[heap])
            P = self.deposit.profiles(L[heap], self.stage_time(z_f[heap]))
            n_x = self.deposit.x.size - 1
            j = np.clip(np.floor(xt * n_x).astype(int), 0, n_x - 1)
            r = (xt * n_x - j)[:, None]
            rows = np.arange(j.size)
            out[heap] = (1.0 - r) * P[rows, j] + r * P[rows, j + 1]
        return out

    def volumes(self, *, filled_only: bool = True) -> np.ndarray:
        """Species volumes of the cells (half hopper, m^2)."""
        sel = self.filled if filled_only else np.ones_like(self.filled)
        return self.area[sel] @ self.C[sel]

    def volumes_below(self, a: float, b: float, c: float) -> tuple[np.ndarray, float]:
        """Species volumes and area of the cells clipped to ``a x + b z <= c`` (e.g. below the
        discharge's V side): exact for the cell compositions."""
        corners = np.concatenate(self.cells) @ np.array([a, b]) - c
        counts = np.array([len(p) for p in self.cells])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        hi = np.maximum.reduceat(corners, starts)
        lo = np.minimum.reduceat(corners, starts)
        area = np.where(hi <= 0.0, self.area, 0.0)
        for k in np.flatnonzero((hi > 0.0) & (lo < 0.0)):
            area[k] = polygon_area(clip_polygon(self.cells[k], a, b, c))
        return area @ self.C, float(area.sum())

    def mean(self, values: np.ndarray) -> np.ndarray:
        """Volume mean of ``values`` in every cell."""
        return self.C @ values


def _band_edges(knots: Sequence[float], dz: float) -> np.ndarray:
    """Band edges: every knot, intervals between knots cut into bands of at most ``dz``."""
    knots = np.unique(np.asarray(knots, dtype=float))
    edges = [knots[:1]]
    for lo, hi in itertools.pairwise(knots):
        m = max(1, math.ceil((hi - lo) / dz - 1e-9))
        edges.append(np.linspace(lo, hi, m + 1)[1:])
    return np.concatenate(edges)


def _stage_of_time(geometry: FillGeometry, feed: FillFeed, t: float) -> float:
    return geometry.stage_of_area(0.5 * float(feed.volume(t)))


def fill_hopper(*, geometry: FillGeometry, feed: FillFeed, deposit_factory: Callable,
                fractions: np.ndarray, volume: float, z_top: float, dz: float
                ) -> FilledHopper:
    """Fill the half hopper to ``volume`` and build the stage grid up to ``z_top``.

    Args:
        geometry: the fill geometry.
        feed: the feed schedule.
        deposit_factory: ``f(L_top) -> DepositModel`` for heaps up to ``L_top`` (m) long.
        fractions: feed volume fractions.
        volume: material area to fill (half hopper, m^2).
        z_top: highest stage the grid must reach (continued filling above the final surface,
            e.g. the stage of the discharge V's wall corner); at least the final stage.
        dz: largest band height (m).

    Returns:
        The :class:`FilledHopper`.
    """
    z_end = geometry.stage_of_area(volume)
    t_end = float(feed.time_of(2.0 * volume))
    z_top = max(float(z_top), z_end)
    deposit = deposit_factory(float(geometry.heap_length(z_top)))
    t_top = float(feed.time_of(2.0 * float(geometry.area(z_top))))
    knots = [0.0, z_end, z_top, *(b for b in geometry.breakpoints() if b < z_top)]
    knots += [_stage_of_time(geometry, feed, t) for t in deposit.breaks(t_top)]
    edges = _band_edges(knots, dz)
    fill = FilledHopper(geometry=geometry, feed=feed, deposit=deposit,
                        fractions=np.asarray(fractions, dtype=float), z_end=z_end, t_end=t_end)
    lo, hi = edges[:-1], edges[1:]
    mid = 0.5 * (lo + hi)
    profiles = deposit.profiles(geometry.heap_length(mid), fill.stage_time(mid))
    xt = deposit.x
    cells, area, C, stage, zone, filled = [], [], [], [], [], []
    tall = geometry.tall_polygon()
    for b, (za, zb) in enumerate(zip(lo, hi, strict=True)):
        inside = zb <= z_end * (1.0 + 1e-14)
        poly = clip_polygon(clip_polygon(tall, 0.0, 1.0, zb), 0.0, -1.0, -za)
        poly = clip_polygon(poly, -1.0, 0.0, -geometry.x_f)
        if poly.shape[0] >= 3:
            cells.append(poly)
            area.append(polygon_area(poly))
            C.append(fill.fractions)
            stage.append(mid[b])
            zone.append(True)
            filled.append(inside)
        if max(geometry.heap_length(za), geometry.heap_length(zb)) <= 0.0:
            continue
        pa, pb = geometry.heap_point(za, xt), geometry.heap_point(zb, xt)
        quads = np.stack([pa[:-1], pa[1:], pb[1:], pb[:-1]], axis=1)  # (n_x, 4, 2)
        xq, zq = quads[..., 0], quads[..., 1]
        areas = 0.5 * np.abs(np.sum(xq * np.roll(zq, -1, axis=1) - np.roll(xq, -1, axis=1) * zq,
                                    axis=1))
        P = profiles[b]
        cells += list(quads[:, ::-1])  # counter-clockwise
        area += areas.tolist()
        C += list(0.5 * (P[:-1] + P[1:]))
        stage += [mid[b]] * areas.size
        zone += [False] * areas.size
        filled += [inside] * areas.size
    fill.cells, fill.area, fill.C = cells, np.asarray(area), np.asarray(C)
    fill.stage, fill.feed_zone = np.asarray(stage), np.asarray(zone, dtype=bool)
    fill.filled = np.asarray(filled, dtype=bool)
    return fill


def restore_volumes(C: np.ndarray, m: np.ndarray, target: np.ndarray, *, n_owned: int,
                    comm: MPI.Comm, tol: float = 1e-13, max_iterations: int = 200
                    ) -> tuple[np.ndarray, int, np.ndarray]:
    """Proportional fitting of P1 values ``C`` to species volumes ``sum_j m_j c_ij = target``
    with ``sum_i c_ij = 1`` (every rank applies the same global factors, ghosts stay equal).

    Returns:
        ``(C, iterations, defect before fitting)``.
    """
    def volumes(C):
        local = np.ascontiguousarray(m[:n_owned] @ C[:n_owned])
        total = np.empty_like(local)
        comm.Allreduce(local, total, op=MPI.SUM)
        return total

    C = np.clip(C, 0.0, None)
    C /= C.sum(axis=1, keepdims=True)
    first = (volumes(C) - target) / target
    for iteration in range(max_iterations + 1):
        V = volumes(C)
        if np.max(np.abs(V - target) / target) <= tol:
            return C, iteration, first
        C *= target / V
        C /= C.sum(axis=1, keepdims=True)
    raise FemsegError("fill.restore_volume", f"volumes not restored to {tol:g}",
                      "a finer discharge mesh, or fill.restore_volume = false")
