"""Fully developed chute-flow kinematics, chapter 2.

Coordinates and scales follow eq. (2.8): ``x~ = x/L``, ``z~ = z/delta`` with ``z~ = 0`` the chute
bottom and ``z~ = 1`` the free surface, ``u~ = u/(2q/delta)`` and ``gamma~ = gamma/(2q/delta^2)``.
Every profile carries the same flux, ``int_0^1 u~ dz~ = 1/2`` (i.e. ``int_0^delta u dz = q``), the
normal velocity is zero (fig. 2.3(c)), and the shear rate is ``gamma~ = du~/dz~``.

Each profile offers NumPy functions of ``z~`` alone (:meth:`streamwise`, :meth:`normal`,
:meth:`shear`), the 2-D interface shared by all kinematics (:meth:`velocity`, :meth:`shear_rate`,
:meth:`ufl_velocity`, :meth:`ufl_shear_rate`, with ``X = ufl.SpatialCoordinate(mesh)`` and ``X[1]``
the depth coordinate) and UFL functions of a scalar depth expression (:meth:`ufl_streamwise`,
:meth:`ufl_shear`) for x-marching on a 1-D mesh in ``z~`` (pass ``X[0]`` there).

Formulas are written once against an array namespace (``numpy`` or ``ufl``), so the NumPy and UFL
versions cannot drift apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
import ufl

from femseg.errors import FemsegError, require_choice, require_range

__all__ = [
    "CHUTE_PROFILES",
    "ChuteProfile",
    "Exponential",
    "LinearProfile",
    "RelaxedBagnold",
    "make_chute_profile",
]


class ChuteProfile:
    """Shared interface of the chute velocity profiles (subclasses define ``_u`` and ``_dudz``)."""

    __slots__ = ()

    def _u(self, z: Any, xp: ModuleType) -> Any:
        raise NotImplementedError

    def _dudz(self, z: Any, xp: ModuleType) -> Any:
        raise NotImplementedError

    def streamwise(self, z: np.ndarray) -> np.ndarray:
        """Dimensionless streamwise velocity ``u~(z~)``."""
        z = np.asarray(z, dtype=float)
        return np.broadcast_to(self._u(z, np), z.shape).astype(float)

    def normal(self, z: np.ndarray) -> np.ndarray:
        """Dimensionless normal velocity, identically zero in fully developed chute flow."""
        return np.zeros_like(np.asarray(z, dtype=float))

    def shear(self, z: np.ndarray) -> np.ndarray:
        """Dimensionless shear rate ``gamma~ = du~/dz~`` (scale ``2q/delta^2``, eq. 2.8)."""
        z = np.asarray(z, dtype=float)
        return np.broadcast_to(self._dudz(z, np), z.shape).astype(float)

    @property
    def surface_velocity(self) -> float:
        """``u~(1)``, the free-surface velocity in units of ``2q/delta``."""
        return float(self.streamwise(np.array(1.0)))

    @property
    def slip_fraction(self) -> float:
        """Basal slip ``u~(0)/u~(1)`` as a fraction of the surface velocity (sec. 2.4.3)."""
        return float(self.streamwise(np.array(0.0))) / self.surface_velocity

    @property
    def mean_shear(self) -> float:
        """Depth-averaged shear rate ``<gamma~> = u~(1) - u~(0)`` (used in eq. 2.11)."""
        return self.surface_velocity - float(self.streamwise(np.array(0.0)))

    def velocity(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(u~, w~)`` at points ``(x~, z~)``; independent of ``x~`` (fully developed)."""
        x, z = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(z, dtype=float))
        return self.streamwise(z), self.normal(z)

    def shear_rate(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``|du~/dz~|`` at points ``(x~, z~)``."""
        x, z = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(z, dtype=float))
        return np.abs(self.shear(z))

    def ufl_streamwise(self, z: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL ``u~(z~)`` for a scalar depth expression (e.g. ``X[0]`` on a 1-D mesh)."""
        return ufl.as_ufl(self._u(z, ufl))

    def ufl_shear(self, z: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL ``gamma~(z~)`` for a scalar depth expression (non-negative for all profiles).

        For the linear profile this is the constant 1 (an expression without a domain).
        """
        return ufl.as_ufl(self._dudz(z, ufl))

    def ufl_velocity(self, X: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL 2-vector ``(u~, 0)`` from ``X = ufl.SpatialCoordinate(mesh)`` (``X[1] = z~``)."""
        return ufl.as_vector((self.ufl_streamwise(X[1]), 0.0))

    def ufl_shear_rate(self, X: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL shear rate ``gamma~(X[1])``."""
        return self.ufl_shear(X[1])


@dataclass(frozen=True, slots=True, kw_only=True)
class LinearProfile(ChuteProfile):
    """No-slip linear profile ``u~ = z~`` (figs. 2.5-2.7); constant shear rate ``gamma~ = 1``."""

    def _u(self, z: Any, xp: ModuleType) -> Any:
        return z

    def _dudz(self, z: Any, xp: ModuleType) -> Any:
        return 1.0 + 0.0 * z


@dataclass(frozen=True, slots=True, kw_only=True)
class RelaxedBagnold(ChuteProfile):
    """Relaxed Bagnold profile, eq. (2.20): ``u~ = (beta+1)/(2 beta) [1 - (1 - z~)^beta]``.

    ``beta = 1.37`` fits the DEM data of fig. 2.3; ``beta = 1.5`` is the classic Bagnold profile.
    The shear rate ``gamma~ = (beta+1)/2 (1 - z~)^(beta-1)`` vanishes at the free surface for
    ``beta > 1`` and would be singular there for ``beta < 1``, so ``beta >= 1`` is required
    (``beta = 1`` is the linear profile).

    Attributes:
        beta: exponent of the profile, ``>= 1``.
    """

    beta: float = 1.37

    def __post_init__(self) -> None:
        object.__setattr__(self, "beta", require_range("beta", self.beta, 1.0, None))

    def _u(self, z: Any, xp: ModuleType) -> Any:
        b = self.beta
        return (b + 1.0) / (2.0 * b) * (1.0 - (1.0 - z) ** b)

    def _dudz(self, z: Any, xp: ModuleType) -> Any:
        b = self.beta
        if b == 1.0:
            return 1.0 + 0.0 * z
        return (b + 1.0) / 2.0 * (1.0 - z) ** (b - 1.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class Exponential(ChuteProfile):
    """Exponential profile with basal slip, eq. (2.22): ``u~ = k/(2(e^k - 1)) e^(k z~)``.

    The basal slip is ``u~(0)/u~(1) = e^-k`` (sec. 2.4.3: k = 3, 2.3, 1.61 for 5%, 10%, 20% slip).
    The shear rate ``gamma~ = k u~`` is largest at the free surface.

    Attributes:
        k: decay constant, ``> 0``.
    """

    k: float = 2.3

    def __post_init__(self) -> None:
        object.__setattr__(self, "k", require_range("k", self.k, 0.0, None, lo_open=True))

    @classmethod
    def from_slip(cls, fraction: float) -> Exponential:
        """Profile with basal slip ``u~(0)/u~(1) = fraction``, i.e. ``k = -ln(fraction)``.

        Args:
            fraction: slip fraction ``u~(0)/u~(1)`` in ``(0, 1)``.
        """
        f = require_range("slip", fraction, 0.0, 1.0, lo_open=True, hi_open=True)
        return cls(k=-math.log(f))

    def _u(self, z: Any, xp: ModuleType) -> Any:
        k = self.k
        return k / (2.0 * math.expm1(k)) * xp.exp(k * z)

    def _dudz(self, z: Any, xp: ModuleType) -> Any:
        return self.k * self._u(z, xp)


CHUTE_PROFILES: dict[str, type[ChuteProfile]] = {
    "linear": LinearProfile,
    "bagnold": RelaxedBagnold,
    "exponential": Exponential,
}

_PARAMETERS: dict[str, tuple[str, ...]] = {
    "linear": (),
    "bagnold": ("beta",),
    "exponential": ("k", "slip"),
}


def make_chute_profile(name: str, **params: float) -> ChuteProfile:
    """Build a chute profile by name.

    Args:
        name: ``"linear"``, ``"bagnold"`` (relaxed Bagnold, eq. 2.20) or ``"exponential"``
            (eq. 2.22).
        **params: ``beta`` for ``"bagnold"``; ``k`` or ``slip`` (a fraction in (0, 1)) for
            ``"exponential"``; nothing for ``"linear"``.

    Raises:
        FemsegError: unknown name, unknown parameter or a parameter out of range.
    """
    require_choice("profile", name, CHUTE_PROFILES)
    allowed = _PARAMETERS[name]
    for key in params:
        if key not in allowed:
            raise FemsegError(
                key,
                f"not a parameter of the {name!r} profile",
                ", ".join(allowed) if allowed else "no parameters",
            )
    if name == "exponential" and "slip" in params:
        if "k" in params:
            raise FemsegError("slip", "give either k or slip, not both", "k or slip")
        return Exponential.from_slip(params["slip"])
    return CHUTE_PROFILES[name](**params)
