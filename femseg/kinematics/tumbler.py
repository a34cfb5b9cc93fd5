"""Half-full rotating-tumbler kinematics, appendix F, eqs. (F.1)-(F.5), and eq. (3.10).

Coordinates are scaled by the radius ``R`` and time by ``1/omega`` (eq. 3.10): ``x~`` in
``[-1, 1]`` along the flat free surface ``z~ = 0`` and ``z~`` in ``[-1, 0]`` below it, inside the
unit half disk. The lens-shaped flowing layer is ``-delta~(x~) < z~ <= 0`` with
``delta~(x~) = eps sqrt(1 - x~^2)`` (eq. F.3) and ``eps = delta0/R``; below it lies the bed.

Velocity (eq. F.5, the nondimensional form of F.1-F.2, checked term by term):

* layer: ``u~ = (1-eps^2)/eps^2 (z~ + delta~)``, ``w~ = (1-eps^2)/eps x~ z~ / sqrt(1-x~^2)``;
* bed: solid-body rotation ``u~ = z~``, ``w~ = -x~``.

Rotation sense: ``(u~, w~) = (z~, -x~)`` is a *clockwise* rotation with ``x~`` to the right and
``z~`` up. The bed rises on the left (``x~ < 0``) and sinks on the right; the layer flows in
``+x~``, from the upper end ``x~ = -1`` down the free surface (inclined at the dynamic angle of
repose in the lab frame) to ``x~ = +1``. Material enters the layer through its curved bottom on
the upstream half ``x~ < 0`` and is deposited back into the bed on the downstream half
``x~ > 0``, at the rate ``-(1-eps^2) x~`` per unit ``x~`` (:meth:`TumblerKinematics.bottom_flux`).

Both branches are solenoidal, the normal velocity is continuous across the layer bottom (only the
tangential velocity jumps, the "discontinuity" the seed mentions under F.3), the flux through the
layer at any section equals minus the bed flux below it (``(1-eps^2)/2`` at ``x~ = 0``), and the
bed velocity is tangential to the wall. The field is nonetheless only a model of the DEM flow.

The shear rate is ``(1-eps^2)/eps^2`` (units ``omega``) in the layer and zero in the bed.

UFL versions use ``ufl.conditional`` and are exact at quadrature points. To interpolate into a
DG space, use the branch expressions (:meth:`ufl_layer_velocity`, :meth:`ufl_bed_velocity`) on the
layer and bed cells of a mesh whose cell edges follow the layer bottom (``meshes/tumbler.py``),
e.g. ``f.interpolate(expr_layer, cells0=layer_cells)``; on interface nodes the conditional is
decided by round-off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import ufl

from femseg.errors import require_positive, require_range

__all__ = ["TUMBLER_EPS_DEFAULT", "TumblerKinematics", "froude_number"]

TUMBLER_EPS_DEFAULT = 0.15
"""Default ``eps = delta0/R``: the seed does not print ``delta0`` for fig. 3.6 (it is measured
from DEM, App. F); 0.15 is a typical value for half-full quasi-2D tumblers."""

_TINY = 1e-300


def froude_number(*, omega: float, radius: float, g: float = 9.81) -> float:
    """Froude number ``Fr = omega^2 R / g`` (sec. 3.4); continuous flow for ``1e-4 < Fr < 1e-2``.

    Args:
        omega: rotation rate in rad/s.
        radius: tumbler radius in m.
        g: gravitational acceleration in m/s^2.
    """
    omega = require_positive("omega", omega, units="rad/s")
    radius = require_positive("radius", radius, units="m")
    g = require_positive("g", g, units="m/s^2")
    return omega**2 * radius / g


@dataclass(frozen=True, slots=True, kw_only=True)
class TumblerKinematics:
    """Constant-shear flowing layer over a solid-body-rotating bed, eqs. (F.1)-(F.5).

    Attributes:
        eps: maximum layer thickness over the radius, ``delta0/R``, in ``(0, 1)``.
    """

    eps: float = TUMBLER_EPS_DEFAULT

    def __post_init__(self) -> None:
        eps = require_range("eps", self.eps, 0.0, 1.0, lo_open=True, hi_open=True)
        object.__setattr__(self, "eps", eps)

    @property
    def layer_shear(self) -> float:
        """Dimensionless layer shear rate ``du~/dz~ = (1-eps^2)/eps^2`` (units ``omega``)."""
        return (1.0 - self.eps**2) / self.eps**2

    @property
    def layer_area(self) -> float:
        """Dimensionless layer area, a half ellipse with semi-axes 1 and ``eps``: ``pi eps/2``."""
        return 0.5 * np.pi * self.eps

    def mean_shear_rate(self, *, omega: float) -> float:
        """Mean shear rate of (F.1) in 1/s, used for the diffusion coefficient (App. F, eq. 5.5).

        Averaged over the layer area; the layer shear rate is uniform, so the mean is
        ``omega (R^2/delta0^2 - 1)``. (Averaging over the whole half disk would multiply this by
        the area fraction ``eps``, since the bed does not shear.)

        Args:
            omega: rotation rate in rad/s.
        """
        return require_positive("omega", omega, units="rad/s") * self.layer_shear

    def layer_thickness(self, x: np.ndarray) -> np.ndarray:
        """``delta~(x~) = eps sqrt(1 - x~^2)``, eq. (F.3); zero for ``|x~| >= 1``."""
        x = np.asarray(x, dtype=float)
        return self.eps * np.sqrt(np.clip(1.0 - x**2, 0.0, None))

    def surface_velocity(self, x: np.ndarray) -> np.ndarray:
        """``u~(x~, 0) = (1-eps^2)/eps sqrt(1 - x~^2)``, the dimensionless form of eq. (F.4)."""
        return self.layer_shear * self.layer_thickness(x)

    def in_layer(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Boolean mask of the flowing layer ``z~ > -delta~(x~)`` (strict, as in F.1)."""
        x, z = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(z, dtype=float))
        return z > -self.layer_thickness(x)

    def bottom_flux(self, x: np.ndarray) -> np.ndarray:
        """Volume flux from the bed into the layer through its bottom, per unit ``x~``.

        ``u.n ds = (w~ - u~ d(-delta~)/dx~) dx~`` on ``z~ = -delta~(x~)`` equals ``-(1-eps^2) x~``
        from either side: entry (positive) for ``x~ < 0``, deposition for ``x~ > 0``.
        """
        return -(1.0 - self.eps**2) * np.asarray(x, dtype=float)

    def layer_velocity(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Layer branch of (F.5), evaluated everywhere with ``|x~| < 1``."""
        x, z = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(z, dtype=float))
        root = np.sqrt(np.clip(1.0 - x**2, _TINY, None))
        u = self.layer_shear * (z + self.eps * root)
        w = (1.0 - self.eps**2) / self.eps * x * z / root
        return u, w

    @staticmethod
    def bed_velocity(x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bed branch of (F.1)-(F.2): solid-body rotation ``(z~, -x~)``."""
        x, z = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(z, dtype=float))
        return z.copy(), -x

    def velocity(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(u~, w~)`` at points ``(x~, z~)`` of the half disk, eqs. (F.1), (F.2), (F.5)."""
        layer = self.in_layer(x, z)
        u_layer, w_layer = self.layer_velocity(x, z)
        u_bed, w_bed = self.bed_velocity(x, z)
        return np.where(layer, u_layer, u_bed), np.where(layer, w_layer, w_bed)

    def shear_rate(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``|du~/dz~|``: ``(1-eps^2)/eps^2`` in the layer, 0 in the bed."""
        return np.where(self.in_layer(x, z), self.layer_shear, 0.0)

    def _ufl_root(self, X: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        return ufl.sqrt(ufl.max_value(1.0 - X[0] ** 2, _TINY))

    def _ufl_in_layer(self, X: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        return ufl.gt(X[1], -self.eps * self._ufl_root(X))

    def ufl_layer_velocity(self, X: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL layer branch ``(u~, w~)`` of (F.5) from ``X = ufl.SpatialCoordinate(mesh)``."""
        root = self._ufl_root(X)
        u = self.layer_shear * (X[1] + self.eps * root)
        w = (1.0 - self.eps**2) / self.eps * X[0] * X[1] / root
        return ufl.as_vector((u, w))

    @staticmethod
    def ufl_bed_velocity(X: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL bed branch ``(z~, -x~)``."""
        return ufl.as_vector((X[1], -X[0]))

    def ufl_velocity(self, X: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL ``(u~, w~)`` switching between the branches with ``ufl.conditional``."""
        layer = self._ufl_in_layer(X)
        u_layer = self.ufl_layer_velocity(X)
        u_bed = self.ufl_bed_velocity(X)
        return ufl.as_vector(tuple(ufl.conditional(layer, u_layer[i], u_bed[i]) for i in range(2)))

    def ufl_shear_rate(self, X: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
        """UFL shear rate: ``(1-eps^2)/eps^2`` in the layer, 0 in the bed."""
        return ufl.conditional(self._ufl_in_layer(X), self.layer_shear, 0.0)
