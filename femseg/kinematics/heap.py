"""Bounded-heap flowing-layer kinematics, appendix E, eqs. (E.1)-(E.3) (= eqs. 4.4-4.5 of ch. 4).

Coordinates (eq. E.2), in the frame rising with the heap surface: ``x~ = x/L`` in ``[0, 1]`` from
the feed (``x~ = 0``) to the end wall (``x~ = 1``); ``z~ = z/delta`` in ``[-1, 0]`` with ``z~ = 0``
the free surface and ``z~ = -1`` the bottom of the flowing layer, where material deposits.
Velocity scales: ``u~ = u/(2q/delta)``, ``w~ = w/(2q/L)``; shear-rate scale ``2q/delta^2``.

With these scalings the dimensional divergence is ``(2q/(delta L)) (du~/dx~ + dw~/dz~)`` and the
field (E.3) is exactly solenoidal. The inflow ``int_{-1}^0 u~(0, z~) dz~ = 1/2`` (flux ``q``) leaves
through the layer bottom, where ``w~(-1) = -1/2`` (rise velocity ``v_r = q/L``) at every ``x~``.

For chapter 4's modulated feed, the same dimensionless field applies with ``q = q(t)`` in the
scales (eq. 4.5); the wedge model (4.6)-(4.8) is not part of this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
import ufl

from femseg.errors import require_range

__all__ = ["HEAP_K_DEFAULT", "BoundedHeapKinematics"]

HEAP_K_DEFAULT = 2.3
"""Default profile constant: App. E does not print k; App. G quotes k = 2.3 for heap-type surface
flows (refs. [115, 27]), which is also the 10%-slip value of ch. 2."""


@dataclass(frozen=True, slots=True, kw_only=True)
class BoundedHeapKinematics:
    """Exponential flowing-layer velocity of a quasi-2D bounded heap, eq. (E.3).

    ``u~ = k/(2(1-e^-k)) (1 - x~) e^(k z~)``, ``w~ = (e^(k z~) - 1)/(2(1-e^-k))`` and the shear rate
    ``gamma~ = du~/dz~ = k u~`` (units ``2q/delta^2``; ``gamma~ >= 0`` on the whole layer).

    Attributes:
        k: profile constant of ``u/u_s = e^(k z/delta)``, ``> 0`` (default 2.3, see
            :data:`HEAP_K_DEFAULT`).
    """

    k: float = HEAP_K_DEFAULT

    def __post_init__(self) -> None:
        object.__setattr__(self, "k", require_range("k", self.k, 0.0, None, lo_open=True))

    @property
    def _amplitude(self) -> float:
        return 1.0 / (2.0 * -math.expm1(-self.k))

    def _profile(self, z: Any, xp: ModuleType) -> Any:
        return self.k * self._amplitude * xp.exp(self.k * z)

    def _w(self, z: Any, xp: ModuleType) -> Any:
        return self._amplitude * (xp.exp(self.k * z) - 1.0)

    def streamwise(self, z: np.ndarray, *, x: float | np.ndarray) -> np.ndarray:
        """``u~(x~, z~)`` as a function of depth at streamwise position(s) ``x``."""
        z = np.asarray(z, dtype=float)
        return (1.0 - np.asarray(x, dtype=float)) * self._profile(z, np)

    def normal(self, z: np.ndarray) -> np.ndarray:
        """``w~(z~)``; independent of ``x~``, zero at the surface and ``-1/2`` at ``z~ = -1``."""
        return self._w(np.asarray(z, dtype=float), np)

    def shear(self, z: np.ndarray, *, x: float | np.ndarray) -> np.ndarray:
        """``gamma~ = k u~`` as a function of depth at streamwise position(s) ``x``."""
        return self.k * self.streamwise(z, x=x)

    def velocity(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(u~, w~)`` at points ``(x~, z~)``, eq. (E.3)."""
        x, z = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(z, dtype=float))
        return self.streamwise(z, x=x), self.normal(z)

    def shear_rate(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``|du~/dz~|`` at points ``(x~, z~)`` (``x~ <= 1`` makes it ``k u~``)."""
        x, z = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(z, dtype=float))
        return np.abs(self.shear(z, x=x))

    def ufl_streamwise(self, z: ufl.core.expr.Expr, x: Any) -> ufl.core.expr.Expr:
        """UFL ``u~`` for a depth expression ``z`` and a streamwise position ``x`` (float or
        ``Constant``, e.g. the marching coordinate on a 1-D mesh in ``z~``)."""
        return (1.0 - x) * self._profile(z, ufl)

    def ufl_normal(self, z: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL ``w~(z~)``."""
        return self._w(z, ufl)

    def ufl_shear(self, z: ufl.core.expr.Expr, x: Any) -> ufl.core.expr.Expr:
        """UFL ``gamma~ = k u~``."""
        return self.k * self.ufl_streamwise(z, x)

    def ufl_velocity(self, X: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL 2-vector ``(u~, w~)`` from ``X = ufl.SpatialCoordinate(mesh)``."""
        return ufl.as_vector((self.ufl_streamwise(X[1], X[0]), self.ufl_normal(X[1])))

    def ufl_shear_rate(self, X: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL shear rate ``k u~(X)`` (non-negative for ``X[0] <= 1``)."""
        return self.ufl_shear(X[1], X[0])
