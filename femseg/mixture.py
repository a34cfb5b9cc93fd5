"""Discrete mixtures and continuous property distributions (table 3.1, table 5.1, eq. 3.5).

A :class:`Mixture` is a set of n species (property values and volume fractions). A continuous
distribution c(a~) of the dimensionless property a~ = a/d0 on [a_min, a_max] (eq. 3.4) is turned
into species by :func:`discretise`, which replaces the integral of eq. (3.6) by a quadrature:

* ``"midpoint"`` -- the seed's rule (ch. 3, 5): classes of width d_alpha, species at the class
  midpoints, fraction proportional to pdf(mid) * d_alpha, renormalised;
* ``"class_integral"`` -- same classes, fraction = exact integral of the pdf over the class;
* ``"gauss"`` -- Gauss-Legendre with n nodes on [a_min, a_max], fraction = weight * pdf,
  normalised (spectrally accurate for smooth pdfs);
* ``"composite_gauss"`` -- n Gauss nodes on every piece between the pdf's kinks or jumps (the
  triangular mode, sieve-class edges), which restores the fast convergence there;
* ``"classes"`` -- for sieve classes (:class:`SieveClasses`) only: one species per class.

If ``(a_max - a_min) / d_alpha`` is not an integer, the number of classes is rounded to the
nearest integer (at least 1) and d_alpha is adjusted to fit the range exactly; the class edges
actually used are stored in :attr:`Mixture.bounds`.

Moments are raw volume-weighted moments, <a~^k> = integral a~^k c(a~) da~ (table 3.1).
"""

from __future__ import annotations

import builtins
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import ndtr

from femseg.errors import (
    FemsegError,
    require_choice,
    require_finite,
    require_int,
    require_positive,
    require_range,
)
from femseg.segregation import require_distinct

__all__ = [
    "Mixture",
    "Distribution",
    "Uniform",
    "Triangular",
    "LogNormal",
    "SieveClasses",
    "make_distribution",
    "discretise",
    "RULES",
]

PROPERTIES = ("size", "density")
UNITS = {"size": "mm", "density": "kg/m^3"}
RULES = ("midpoint", "class_integral", "gauss", "composite_gauss", "classes")
_SUM_TOL = 1e-8


def _as_vector(field: str, values: Any) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise FemsegError(field, f"expected numbers, got {values!r}", "a list of numbers") from None
    if a.ndim != 1 or a.size == 0:
        raise FemsegError(field, f"expected a non-empty list, got shape {a.shape}",
                          "a non-empty 1-D list of numbers")
    for k, v in enumerate(a):
        require_finite(f"{field}[{k}]", v)
    return a


@dataclass(slots=True, kw_only=True)
class Mixture:
    """n discrete species: property values and volume fractions (eq. 3.5).

    Attributes:
        property: ``"size"`` (values in mm) or ``"density"`` (values in kg/m^3).
        values: (n,) species property values, all > 0 and distinct.
        fractions: (n,) volume fractions, >= 0, summing to 1.
        d0: reference value for a~ = a/d0 (mm or kg/m^3), or ``None``.
        bounds: (n+1,) class edges (same units as ``values``) if built from classes, else ``None``.
    """

    property: str = "size"
    values: np.ndarray
    fractions: np.ndarray
    d0: float | None = None
    bounds: np.ndarray | None = None

    def __post_init__(self) -> None:
        require_choice("property", self.property, PROPERTIES)
        units = UNITS[self.property]
        self.values = _as_vector("values", self.values)
        for k, v in enumerate(self.values):
            require_positive(f"values[{k}]", v, units=units)
        require_distinct("values", self.values, units)
        self.fractions = _as_vector("fractions", self.fractions)
        if self.fractions.size != self.values.size:
            raise FemsegError("fractions", f"got {self.fractions.size} for "
                              f"{self.values.size} species", f"{self.values.size} fractions")
        for k, f in enumerate(self.fractions):
            require_range(f"fractions[{k}]", f, 0.0, 1.0)
        total = float(self.fractions.sum())
        if abs(total - 1.0) > _SUM_TOL:
            raise FemsegError("fractions", f"sum to {total:.12g}", "fractions summing to 1")
        if self.d0 is not None:
            self.d0 = require_positive("d0", self.d0, units=units)
        if self.bounds is not None:
            self.bounds = _as_vector("bounds", self.bounds)
            if self.bounds.size != self.values.size + 1 or np.any(np.diff(self.bounds) <= 0):
                raise FemsegError("bounds", f"got {self.bounds.size} edges",
                                  f"{self.values.size + 1} strictly increasing class edges")

    @classmethod
    def discrete(
        cls,
        values: Sequence[float] | np.ndarray,
        fractions: Sequence[float] | np.ndarray | None = None,
        *,
        property: str = "size",
        d0: float | None = None,
    ) -> Mixture:
        """A discrete mixture; equal volume fractions when ``fractions`` is ``None``."""
        a = _as_vector("values", values)
        f = np.full(a.size, 1.0 / a.size) if fractions is None else fractions
        return cls(property=property, values=a, fractions=f, d0=d0)

    @builtins.property
    def n(self) -> int:
        """Number of species."""
        return int(self.values.size)

    @builtins.property
    def units(self) -> str:
        """Units of ``values``."""
        return UNITS[self.property]

    def normalised_values(self) -> np.ndarray:
        """Dimensionless a~ = a/d0 (raises if ``d0`` is not set)."""
        if self.d0 is None:
            raise FemsegError("d0", "not set; a~ = a/d0 needs a reference value",
                              f"a positive d0 in {self.units}")
        return self.values / self.d0

    def moment(self, k: float, *, normalised: bool = False) -> float:
        """Raw volume-weighted moment sum_i f_i a_i^k (of a~ if ``normalised``)."""
        k = require_finite("k", k)
        a = self.normalised_values() if normalised else self.values
        return float(np.dot(self.fractions, a**k))

    def mean(self, *, normalised: bool = False) -> float:
        """Volume-weighted mean property (first moment)."""
        return self.moment(1, normalised=normalised)

    def report(self) -> dict[str, Any]:
        """Species values, fractions and first/second moments (of a~ if ``d0`` is set)."""
        normalised = self.d0 is not None
        out: dict[str, Any] = {
            "property": self.property,
            "units": self.units,
            "n_species": self.n,
            "values": self.values.tolist(),
            "fractions": self.fractions.tolist(),
            "d0": self.d0,
            "moment_basis": "a/d0" if normalised else f"a [{self.units}]",
            "first_moment": self.moment(1, normalised=normalised),
            "second_moment": self.moment(2, normalised=normalised),
        }
        if normalised:
            out["normalised_values"] = self.normalised_values().tolist()
        if self.bounds is not None:
            out["bounds"] = self.bounds.tolist()
            out["class_widths"] = np.diff(self.bounds).tolist()
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class Distribution:
    """A pdf c(a~) of the dimensionless property a~ = a/d0, normalised on [a_min, a_max].

    Subclasses implement ``_density`` (unnormalised pdf) and ``_primitive`` (its antiderivative)
    and may list ``breakpoints`` (kinks or jumps inside the range).
    """

    a_min: float
    a_max: float
    d0: float = 1.0
    property: str = "size"

    def __post_init__(self) -> None:
        require_choice("property", self.property, PROPERTIES)
        lo = require_positive("a_min", self.a_min)
        hi = require_finite("a_max", self.a_max)
        if hi <= lo:
            raise FemsegError("a_max", f"got {hi:g} <= a_min = {lo:g}", f"a_max > {lo:g}")
        object.__setattr__(self, "a_min", lo)
        object.__setattr__(self, "a_max", hi)
        object.__setattr__(self, "d0", require_positive("d0", self.d0, units=UNITS[self.property]))

    @builtins.property
    def breakpoints(self) -> tuple[float, ...]:
        """Interior points where the pdf has a kink or a jump."""
        return ()

    def _density(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _primitive(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _norm(self) -> float:
        return float(self._primitive(np.array(self.a_max)) - self._primitive(np.array(self.a_min)))

    def pdf(self, x: Any) -> np.ndarray:
        """Normalised pdf c(a~); zero outside [a_min, a_max]."""
        x = np.asarray(x, dtype=float)
        inside = (x >= self.a_min) & (x <= self.a_max)
        xc = np.clip(x, self.a_min, self.a_max)
        return np.where(inside, self._density(xc) / self._norm(), 0.0)

    def cdf(self, x: Any) -> np.ndarray:
        """Cumulative distribution on [a_min, a_max] (0 below, 1 above)."""
        xc = np.clip(np.asarray(x, dtype=float), self.a_min, self.a_max)
        return (self._primitive(xc) - self._primitive(np.array(self.a_min))) / self._norm()

    def pieces(self) -> np.ndarray:
        """Edges of the smooth pieces: a_min, breakpoints, a_max."""
        inner = [b for b in self.breakpoints if self.a_min < b < self.a_max]
        return np.array([self.a_min, *inner, self.a_max])

    def moment(self, k: float) -> float:
        """Raw moment <a~^k> by 40-point Gauss-Legendre on each smooth piece."""
        k = require_finite("k", k)
        nodes, weights = _composite_gauss(self.pieces(), 40)
        return float(np.dot(weights * self.pdf(nodes), nodes**k))


@dataclass(frozen=True, slots=True, kw_only=True)
class Uniform(Distribution):
    """Uniform pdf on [a_min, a_max] (table 3.1: 2/3 on 0.5..2)."""

    def _density(self, x: np.ndarray) -> np.ndarray:
        return np.ones_like(x)

    def _primitive(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=float)

    def moment(self, k: float) -> float:
        """Exact raw moment (b^(k+1) - a^(k+1)) / ((k+1)(b - a))."""
        k = require_finite("k", k)
        a, b = self.a_min, self.a_max
        if k == -1:
            return math.log(b / a) / (b - a)
        return (b ** (k + 1) - a ** (k + 1)) / ((k + 1) * (b - a))


@dataclass(frozen=True, slots=True, kw_only=True)
class Triangular(Distribution):
    """Triangular pdf with peak at ``mode`` (table 3.1: 0.5..2, mode 1.25 -> 16/9 slopes).

    ``mode=None`` places the peak at the middle of the range.
    """

    mode: float | None = None

    def __post_init__(self) -> None:
        Distribution.__post_init__(self)
        mode = 0.5 * (self.a_min + self.a_max) if self.mode is None else self.mode
        object.__setattr__(self, "mode", require_range("mode", mode, self.a_min, self.a_max))

    @builtins.property
    def breakpoints(self) -> tuple[float, ...]:
        return (self.mode,)

    def _density(self, x: np.ndarray) -> np.ndarray:
        a, b, m = self.a_min, self.a_max, self.mode
        up = (x - a) / (m - a) if m > a else np.ones_like(x)
        down = (b - x) / (b - m) if b > m else np.ones_like(x)
        return np.where(x <= m, up, down)

    def _primitive(self, x: np.ndarray) -> np.ndarray:
        a, b, m = self.a_min, self.a_max, self.mode
        left = 0.5 * (x - a) ** 2 / (m - a) if m > a else np.zeros_like(x)
        right = 0.5 * (m - a) + (b - m) * 0.5 - 0.5 * (b - x) ** 2 / (b - m) if b > m else left
        return np.where(x <= m, left, right)


@dataclass(frozen=True, slots=True, kw_only=True)
class LogNormal(Distribution):
    """Log-normal pdf of a~ truncated to [a_min, a_max] (table 3.1; ch. 5 uses mu = 0.27).

    Attributes:
        mu: mean of ln a~.
        sigma: standard deviation of ln a~ (> 0).
    """

    mu: float = 0.0
    sigma: float = 0.3

    def __post_init__(self) -> None:
        Distribution.__post_init__(self)
        object.__setattr__(self, "mu", require_finite("mu", self.mu))
        object.__setattr__(self, "sigma", require_positive("sigma", self.sigma))

    def _z(self, x: np.ndarray) -> np.ndarray:
        return (np.log(x) - self.mu) / self.sigma

    def _density(self, x: np.ndarray) -> np.ndarray:
        return np.exp(-0.5 * self._z(x) ** 2) / (x * self.sigma * math.sqrt(2.0 * math.pi))

    def _primitive(self, x: np.ndarray) -> np.ndarray:
        return ndtr(self._z(x))

    def moment(self, k: float) -> float:
        """Exact truncated moment exp(k mu + k^2 sigma^2/2) [Phi(b - k s) - Phi(a - k s)] / Z."""
        k = require_finite("k", k)
        za, zb = self._z(np.array(self.a_min)), self._z(np.array(self.a_max))
        ks = k * self.sigma
        scale = math.exp(k * self.mu + 0.5 * ks**2)
        return float(scale * (ndtr(zb - ks) - ndtr(za - ks)) / (ndtr(zb) - ndtr(za)))


@dataclass(frozen=True, slots=True, kw_only=True)
class SieveClasses(Distribution):
    """Piecewise-uniform pdf from sieve classes (table 5.1), gaps between classes allowed.

    Build with :meth:`from_ranges`; ``edges`` hold (lo, hi) pairs of a~ = a/d0.

    Attributes:
        edges: ((lo, hi), ...) class ranges in a~, sorted and non-overlapping.
        weights: volume fraction of each class (sums to 1).
    """

    edges: tuple[tuple[float, float], ...] = ()
    weights: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        Distribution.__post_init__(self)
        if not self.edges or len(self.edges) != len(self.weights):
            raise FemsegError("edges", "no classes or a weight count mismatch",
                              "build with SieveClasses.from_ranges(ranges, fractions)")

    @classmethod
    def from_ranges(
        cls,
        ranges: Sequence[Sequence[float]],
        fractions: Sequence[float] | None = None,
        *,
        d0: float = 1.0,
        property: str = "size",
    ) -> SieveClasses:
        """Classes from (lo, hi) ranges in mm (or kg/m^3); equal volumes unless ``fractions``."""
        d0 = require_positive("d0", d0)
        try:
            pairs = [(float(lo), float(hi)) for lo, hi in ranges]
        except (TypeError, ValueError):
            raise FemsegError("ranges", f"got {ranges!r}", "a list of (lo, hi) pairs") from None
        if not pairs:
            raise FemsegError("ranges", "empty", "one or more (lo, hi) pairs")
        for k, (lo, hi) in enumerate(pairs):
            require_positive(f"ranges[{k}].lo", lo)
            if not math.isfinite(hi) or hi <= lo:
                raise FemsegError(f"ranges[{k}].hi", f"got {hi:g}", f"a finite value > {lo:g}")
            if k and lo < pairs[k - 1][1]:
                raise FemsegError(f"ranges[{k}].lo", f"got {lo:g}, overlapping the previous class",
                                  f"sorted, non-overlapping classes (lo >= {pairs[k - 1][1]:g})")
        mix = Mixture.discrete([0.5 * (lo + hi) for lo, hi in pairs], fractions, property=property)
        return cls(
            a_min=pairs[0][0] / d0,
            a_max=pairs[-1][1] / d0,
            d0=d0,
            property=property,
            edges=tuple((lo / d0, hi / d0) for lo, hi in pairs),
            weights=tuple(mix.fractions.tolist()),
        )

    @builtins.property
    def breakpoints(self) -> tuple[float, ...]:
        return tuple(sorted({x for pair in self.edges for x in pair}))[1:-1]

    def _density(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros_like(x, dtype=float)
        for (lo, hi), w in zip(self.edges, self.weights, strict=True):
            out = out + np.where((x >= lo) & (x < hi), w / (hi - lo), 0.0)
        return np.where(x == self.a_max, self.weights[-1] / np.diff(self.edges[-1])[0], out)

    def _primitive(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros_like(np.asarray(x, dtype=float))
        for (lo, hi), w in zip(self.edges, self.weights, strict=True):
            out = out + w * np.clip((x - lo) / (hi - lo), 0.0, 1.0)
        return out


_DISTRIBUTIONS = {
    "uniform": Uniform,
    "triangular": Triangular,
    "lognormal": LogNormal,
    "tabulated": SieveClasses.from_ranges,
}


def make_distribution(kind: str, **params: Any) -> Distribution:
    """Build a distribution by name: uniform, triangular, lognormal or tabulated (sieve classes).

    ``tabulated`` takes ``ranges`` (mm) and optional ``fractions`` and ``d0``; the others take
    ``a_min``, ``a_max`` (dimensionless), ``d0`` and their shape parameters.
    """
    require_choice("distribution", kind, _DISTRIBUTIONS)
    try:
        return _DISTRIBUTIONS[kind](**params)
    except TypeError as exc:
        raise FemsegError(f"distribution.{kind}", f"bad parameters {sorted(params)}: {exc}",
                          "the distribution's keyword parameters") from None


def _gauss(lo: float, hi: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    half = 0.5 * (hi - lo)
    return lo + half * (x + 1.0), half * w


def _composite_gauss(edges: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    parts = [_gauss(lo, hi, n) for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _class_edges(dist: Distribution, d_alpha: Any) -> np.ndarray:
    width = dist.a_max - dist.a_min
    step = require_range("d_alpha", d_alpha, 0.0, width, lo_open=True)
    n_classes = max(1, round(width / step))
    return np.linspace(dist.a_min, dist.a_max, n_classes + 1)


def discretise(
    dist: Distribution, *, rule: str = "midpoint", d_alpha: float = 0.03, n: int = 8
) -> Mixture:
    """Discretise a distribution into species (eqs. 3.5-3.6), see the module docstring.

    Args:
        dist: the distribution of a~.
        rule: ``"midpoint"`` (seed), ``"class_integral"``, ``"gauss"``, ``"composite_gauss"``
            or ``"classes"`` (sieve classes only).
        d_alpha: class width in a~ for the class rules, in (0, a_max - a_min]; adjusted to fit
            the range with an integer number of classes.
        n: Gauss nodes (``"gauss"``: in total; ``"composite_gauss"``: per smooth piece), 1..200.

    Returns:
        A :class:`Mixture` with values a~ * d0 (mm or kg/m^3), fractions summing to 1,
        ``d0`` set, and ``bounds`` for the class rules.
    """
    if not isinstance(dist, Distribution):
        raise FemsegError("distribution", f"got {type(dist).__name__}", "a femseg Distribution")
    require_choice("rule", rule, RULES)
    bounds = None
    if rule in ("midpoint", "class_integral"):
        edges = _class_edges(dist, d_alpha)
        nodes = 0.5 * (edges[:-1] + edges[1:])
        if rule == "midpoint":
            weights = dist.pdf(nodes) * np.diff(edges)
        else:
            weights = np.diff(dist.cdf(edges))
        bounds = edges * dist.d0
    elif rule in ("gauss", "composite_gauss"):
        n = require_int("n", n, 1, 200)
        edges = np.array([dist.a_min, dist.a_max]) if rule == "gauss" else dist.pieces()
        nodes, w = _composite_gauss(edges, n)
        weights = w * dist.pdf(nodes)
    else:
        if not isinstance(dist, SieveClasses):
            raise FemsegError("rule", "'classes' needs sieve classes (kind 'tabulated')",
                              "midpoint, class_integral, gauss, composite_gauss")
        nodes = np.array([0.5 * (lo + hi) for lo, hi in dist.edges])
        weights = np.array(dist.weights)
    total = float(weights.sum())
    if not total > 0.0:
        raise FemsegError("rule", f"{rule!r} puts no mass on any species", "a finer rule")
    return Mixture(property=dist.property, values=nodes * dist.d0, fractions=weights / total,
                   d0=dist.d0, bounds=bounds)
