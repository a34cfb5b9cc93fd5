"""Segregation-length models S(a_i, a_j), eqs. (2.4)/(3.3)/(5.3) and (3.12).

A segregation model maps a 1-D array of species property values (diameters in mm, or densities
in kg/m^3) to the antisymmetric n x n matrix ``S`` (mm) of pairwise segregation lengths.

Sign convention (used everywhere in femseg):
    The percolation velocity of species i, eqs. (2.5)/(3.6)/(5.2),

        w_p,i = gamma_dot * sum_j S[i, j] * c_j,

    is positive UPWARD, i.e. toward the free surface. Hence ``S[i, j] > 0`` means that species i
    rises relative to species j:

    * size, eq. (3.3): ``S = B min(a_i, a_j) ln(a_i / a_j)`` -- large particles rise;
    * density, eq. (3.12): ``S = C_D d ln(rho_j / rho_i)`` -- light particles rise and heavy
      particles sink, as the sentence after eq. (3.12) states (the printed ratio rho_i/rho_j
      would make heavy particles rise under this convention, so femseg orients it explicitly).

    ``S`` is antisymmetric (``S[i, j] = -S[j, i]``, ``S[i, i] = 0``), so that
    ``sum_i w_p,i c_i = 0`` and ``sum_i c_i = 1`` is preserved.

Validity ranges: eq. (3.3) was fitted for size ratios 1/3 <= a_i/a_j <= 3 (B = 0.26) and
eq. (3.12) for density ratios 0.1 <= rho_i/rho_j <= 10 (C_D = 0.081). A mixture whose extreme
pair lies outside the range raises :class:`~femseg.errors.FemsegError` unless
``allow_extrapolation=True`` is passed. The seed itself extrapolates slightly for
0.5 <= a~ <= 2 (ratio 4, ch. 3), so polydisperse callers pass ``allow_extrapolation=True``.

Plug-in point: any object with a ``matrix(values, *, allow_extrapolation=False, field=None)``
method is a :class:`SegregationModel`; :class:`CallableSegregation` wraps a user-supplied
``S(a_i, a_j)`` and :func:`register_segregation_model` makes a new kind available to
:func:`make_segregation_model`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from femseg.errors import FemsegError, require_choice, require_positive

__all__ = [
    "SegregationModel",
    "SizeSegregation",
    "DensitySegregation",
    "CallableSegregation",
    "make_segregation_model",
    "register_segregation_model",
    "segregation_kinds",
    "percolation_velocity",
    "require_distinct",
]

_UNITS = {"size": "mm", "density": "kg/m^3"}
_FIELDS = {"size": "sizes", "density": "densities"}


@runtime_checkable
class SegregationModel(Protocol):
    """Maps species property values to the antisymmetric segregation-length matrix S (mm)."""

    property: str

    def matrix(
        self, values: Any, *, allow_extrapolation: bool = False, field: str | None = None
    ) -> np.ndarray:
        """Return S[i, j] (mm) for the species ``values``."""
        ...


def _check_ratio_range(field: str, ratio_range: Any) -> tuple[float, float] | None:
    if ratio_range is None:
        return None
    try:
        lo, hi = (float(r) for r in ratio_range)
    except (TypeError, ValueError):
        raise FemsegError(field, f"got {ratio_range!r}", "a pair (lo, hi) or None") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo <= 1.0 <= hi):
        raise FemsegError(field, f"got ({lo:g}, {hi:g})", "0 < lo <= 1 <= hi, finite")
    return lo, hi


def require_distinct(field: str, values: np.ndarray, units: str) -> None:
    """Raise naming ``field[j]`` if species ``j`` repeats an earlier species' value.

    Two species with one size (or density) are one species counted twice: S between them is 0
    and every result splits it arbitrarily, so such a mixture is refused (merge the two).
    """
    scale = float(np.abs(values).max(initial=0.0))
    for j in range(1, values.size):
        same = np.flatnonzero(np.abs(values[:j] - values[j]) <= 1e-12 * scale)
        if same.size:
            raise FemsegError(f"{field}[{j}]", f"got {values[j]:g} {units}, the value of "
                              f"{field}[{same[0]}]", "distinct species values (merge "
                              "duplicated species into one, adding their fractions)")


def _species_values(field: str, values: Any, units: str) -> np.ndarray:
    """Validate a non-empty 1-D array of finite, strictly positive, distinct property values."""
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise FemsegError(field, f"expected numbers, got {values!r}",
                          f"positive values in {units}") from None
    if a.ndim != 1 or a.size == 0:
        raise FemsegError(field, f"expected a non-empty list, got shape {a.shape}",
                          f"one or more positive values in {units}")
    for k, v in enumerate(a):
        if not np.isfinite(v) or v <= 0.0:
            raise FemsegError(f"{field}[{k}]", f"got {v:g}", f"a finite value > 0 {units}")
    require_distinct(field, a, units)
    return a


@dataclass(frozen=True, slots=True, kw_only=True)
class _PairwiseModel:
    """Common machinery: validation, ratio-range check and matrix assembly from a pair law."""

    property: str
    ratio_range: tuple[float, float] | None

    def pair(self, a_i: np.ndarray, a_j: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def matrix(
        self, values: Any, *, allow_extrapolation: bool = False, field: str | None = None
    ) -> np.ndarray:
        """Return the antisymmetric matrix S[i, j] (mm) for the species ``values``.

        Args:
            values: species property values (mm for sizes, kg/m^3 for densities).
            allow_extrapolation: accept pair ratios outside ``ratio_range``.
            field: name used in error messages (default ``"sizes"`` / ``"densities"``).

        Raises:
            FemsegError: non-positive/NaN values, or a pair ratio outside ``ratio_range``.
        """
        name = field or _FIELDS.get(self.property, "values")
        units = _UNITS.get(self.property, "")
        a = _species_values(name, values, units)
        if self.ratio_range is not None and not allow_extrapolation:
            lo, hi = self.ratio_range
            largest = float(a.max() / a.min())
            if largest > hi * (1 + 1e-12) or 1.0 / largest < lo * (1 - 1e-12):
                raise FemsegError(
                    name,
                    f"pair ratio {largest:g} (max/min) is outside the fitted range",
                    f"pair ratios a_i/a_j in [{lo:g}, {hi:g}]; pass allow_extrapolation=True "
                    "(CLI: --allow-extrapolation) to extrapolate",
                )
        s = np.asarray(self.pair(a[:, None], a[None, :]), dtype=float)
        if s.shape != (a.size, a.size) or not np.all(np.isfinite(s)):
            raise FemsegError(name, "segregation law returned a non-finite or mis-shaped S",
                              "a finite n x n matrix")
        scale = max(float(np.abs(s).max()), 1e-300)
        if not np.allclose(s, -s.T, rtol=0.0, atol=1e-12 * scale):
            raise FemsegError(name, "segregation law is not antisymmetric",
                              "S(a_i, a_j) = -S(a_j, a_i)")
        s = 0.5 * (s - s.T)
        np.fill_diagonal(s, 0.0)
        return s


@dataclass(frozen=True, slots=True, kw_only=True)
class SizeSegregation(_PairwiseModel):
    """Size segregation length, eq. (3.3): S = B min(a_i, a_j) ln(a_i/a_j) (mm).

    Attributes:
        B: dimensionless constant (0.26 for mm-sized glass spheres, ch. 3).
        ratio_range: fitted size-ratio range (1/3, 3); ``None`` disables the check.
    """

    B: float = 0.26
    property: str = "size"
    ratio_range: tuple[float, float] | None = (1.0 / 3.0, 3.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "B", require_positive("B", self.B))
        object.__setattr__(self, "ratio_range", _check_ratio_range("ratio_range", self.ratio_range))

    def pair(self, a_i: np.ndarray, a_j: np.ndarray) -> np.ndarray:
        """S(a_i, a_j) in mm for diameters in mm, eq. (3.3)."""
        return self.B * np.minimum(a_i, a_j) * (np.log(a_i) - np.log(a_j))  # exactly antisymmetric


@dataclass(frozen=True, slots=True, kw_only=True)
class DensitySegregation(_PairwiseModel):
    """Density segregation length, eq. (3.12), oriented so that light particles rise (mm).

    ``S(rho_i, rho_j) = C_D d ln(rho_j / rho_i)``: positive when species i is lighter.

    Attributes:
        d: common particle diameter (mm).
        C_D: dimensionless constant (0.081 for mm-sized particles, ch. 3).
        ratio_range: fitted density-ratio range (0.1, 10); ``None`` disables the check.
    """

    d: float
    C_D: float = 0.081
    property: str = "density"
    ratio_range: tuple[float, float] | None = (0.1, 10.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "d", require_positive("d", self.d, units="mm"))
        object.__setattr__(self, "C_D", require_positive("C_D", self.C_D))
        object.__setattr__(self, "ratio_range", _check_ratio_range("ratio_range", self.ratio_range))

    def pair(self, a_i: np.ndarray, a_j: np.ndarray) -> np.ndarray:
        """S(rho_i, rho_j) in mm for densities in kg/m^3, eq. (3.12) (light rises)."""
        return self.C_D * self.d * (np.log(a_j) - np.log(a_i))


@dataclass(frozen=True, slots=True, kw_only=True)
class CallableSegregation(_PairwiseModel):
    """User-supplied segregation law ``function(a_i, a_j) -> S`` (mm), the plug-in point.

    ``function`` must broadcast over NumPy arrays (it is called with a column and a row) and be
    antisymmetric; its result is checked. Positive S means species i rises relative to j.

    Attributes:
        function: the pair law S(a_i, a_j).
        property: ``"size"`` or ``"density"`` (selects field names and units in messages).
        ratio_range: optional fitted ratio range; ``None`` (default) disables the check.
    """

    function: Callable[[np.ndarray, np.ndarray], np.ndarray]
    property: str = "size"
    ratio_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not callable(self.function):
            raise FemsegError("function", f"got {self.function!r}", "a callable S(a_i, a_j)")
        require_choice("property", self.property, _UNITS)
        object.__setattr__(self, "ratio_range", _check_ratio_range("ratio_range", self.ratio_range))

    def pair(self, a_i: np.ndarray, a_j: np.ndarray) -> np.ndarray:
        """Evaluate the user's law on broadcast arrays."""
        return self.function(a_i, a_j)


_REGISTRY: dict[str, Callable[..., SegregationModel]] = {
    "size": SizeSegregation,
    "density": DensitySegregation,
}


def register_segregation_model(kind: str, factory: Callable[..., SegregationModel]) -> None:
    """Make ``make_segregation_model(kind, **params)`` build ``factory(**params)``."""
    if not isinstance(kind, str) or not kind:
        raise FemsegError("kind", f"got {kind!r}", "a non-empty string")
    if not callable(factory):
        raise FemsegError("factory", f"got {factory!r}", "a callable returning a model")
    _REGISTRY[kind] = factory


def segregation_kinds() -> tuple[str, ...]:
    """Registered model kinds (``"size"``, ``"density"`` and any plug-ins)."""
    return tuple(_REGISTRY)


def make_segregation_model(kind: str, **params: Any) -> SegregationModel:
    """Build a registered segregation model.

    Args:
        kind: ``"size"`` (eq. 3.3), ``"density"`` (eq. 3.12) or a registered plug-in kind.
        **params: keyword parameters of the model, e.g. ``B=0.26`` or ``d=3.0, C_D=0.081``.

    Raises:
        FemsegError: unknown kind or invalid/missing parameters.
    """
    require_choice("segregation.kind", kind, _REGISTRY)
    try:
        return _REGISTRY[kind](**params)
    except TypeError as exc:
        raise FemsegError(f"segregation.{kind}", f"bad parameters {sorted(params)}: {exc}",
                          "the model's keyword parameters") from None


def percolation_velocity(S: Any, c: Any, gamma_dot: Any = 1.0) -> np.ndarray:
    """Percolation velocity, eqs. (2.5)/(3.6): w_p,i = gamma_dot sum_j S_ij c_j (upward > 0).

    Args:
        S: (n, n) segregation lengths (mm).
        c: (n,) or (n, m) species concentrations (m points).
        gamma_dot: shear rate (1/s), scalar or broadcastable to (m,).

    Returns:
        w_p with the shape of ``c`` (mm/s).
    """
    s = np.asarray(S, dtype=float)
    conc = np.asarray(c, dtype=float)
    if s.ndim != 2 or s.shape[0] != s.shape[1] or conc.shape[0] != s.shape[0]:
        raise FemsegError("c", f"shape {conc.shape} does not match S {s.shape}",
                          "c with first dimension n for an (n, n) S")
    return np.asarray(gamma_dot, dtype=float) * (s @ conc)
