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

What the species forms use is :class:`TumblerFlow`, the provider of the
:class:`~femseg.kinematics.base.Kinematics` protocol on a tumbler domain. The analytic (F.5)
interpolated into a DG space is not divergence-free, and with the conservative species form
sum_i c_i then drifts by O(1) within a fraction of a rotation (measured: 1.5 after t~ = 0.2 on
h = 0.05). The provider therefore writes the velocity as the curl of a stream function
(:class:`~femseg.kinematics.base.StreamFunctionFlow`),

    u~ = (d psi/dz~, -d psi/dx~),   psi = A (z~^2/2 + delta~ z~) in the layer,
                                    psi = (x~^2 + z~^2 - 1)/2 in the bed,    A = (1-eps^2)/eps^2,

which reproduces (F.5) and (F.1-F.2) exactly; psi is continuous across the layer bottom (its
kink is the tangential velocity jump) and zero on the free surface and the wall. psi is
interpolated into P2 per region on the conforming mesh and set to 0 on all boundary dofs, so the
discrete velocity is piecewise linear, divergence-free in every cell, has a continuous normal
component across every edge and u.n = 0 on the discrete boundary: constants are transported
exactly and the closed-domain budget int c_i dx is conserved to round-off.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

from dataclasses import dataclass

import numpy as np
import ufl
from dolfinx import fem

from femseg.domain import Domain
from femseg.errors import FemsegError, require_choice, require_positive, require_range
from femseg.kinematics.base import StreamFunctionFlow

__all__ = ["TUMBLER_EPS_DEFAULT", "TumblerFlow", "TumblerKinematics", "froude_number"]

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


class TumblerFlow:
    """Tumbler kinematics on a tumbler domain: the :class:`~femseg.kinematics.base.Kinematics`
    provider of sec. 3.4 (dimensionless, eq. 3.10: lengths in R, time in 1/omega).

    The velocity is the curl of the P2 stream function of the module docstring (eqs. F.1-F.5,
    discretely divergence-free); the shear rate is the layer value ``(1-eps^2)/eps^2`` (eq. F.1),
    acting where the layer indicator is 1; percolation is along the free-surface normal
    ``(0, 1)``; the diffusivity is ``D~ = D/(omega R^2)`` in the layer and 0 in the bed (eq. 3.11).
    The flow is steady: :meth:`update` only re-evaluates psi on the domain's current geometry, or
    rebuilds every Function on a new domain.

    Args:
        domain: a tumbler domain (:func:`femseg.meshes.tumbler.build_tumbler_mesh`: regions
            ``layer``/``bed``, boundaries ``free_surface``/``wall``), built with ``eps`` of
            ``kinematics``.
        kinematics: the analytic field of eqs. (F.1)-(F.5).
        diffusivity: ``D~`` in the layer, >= 0.
        diffusion: ``"normal"`` (K = D~ n n^T, eq. 3.11) or ``"isotropic"``.

    Attributes:
        kinematics: the analytic field.
        flow: the :class:`~femseg.kinematics.base.StreamFunctionFlow` holding psi.
        psi: the P2 stream function.
        velocity: ``(d psi/dz~, -d psi/dx~)`` (UFL).
        shear_rate: Constant ``(1-eps^2)/eps^2``.
        normal: ``(0, 1)`` (UFL).
        layer_indicator: DG0 indicator chi of the layer region.
        diffusivity: DG0 ``D~ chi``.
        diffusion: ``"normal"`` or ``"isotropic"``.

    Raises:
        FemsegError: ``eps`` if the domain was built for another layer thickness, ``diffusion`` or
            ``diffusivity`` for invalid values.
    """

    def __init__(self, domain: Domain, *, kinematics: TumblerKinematics, diffusivity: float,
                 diffusion: str = "normal") -> None:
        self.kinematics = kinematics
        self.diffusion = require_choice("diffusion", diffusion, ("normal", "isotropic"))
        self._diffusivity = require_range("diffusivity", diffusivity, 0.0, None)
        self.normal = ufl.as_vector((0.0, 1.0))
        self.domain: Domain | None = None
        self.update(0.0, domain)

    def _build(self, domain: Domain) -> None:
        built_for = domain.attrs.get("eps")
        if built_for is None or abs(built_for - self.kinematics.eps) > 1e-12:
            raise FemsegError("eps", f"the domain was built for eps = {built_for}, the "
                              f"kinematics have eps = {self.kinematics.eps:g}",
                              "a tumbler domain with the same eps")
        self.domain = domain
        self.flow = StreamFunctionFlow(domain)
        self.psi = self.flow.psi
        self.velocity = self.flow.velocity
        self.shear_rate = fem.Constant(domain.mesh, self.kinematics.layer_shear)
        self.layer_indicator = domain.indicator("layer")
        self.diffusivity = fem.Function(self.layer_indicator.function_space, name="D")
        self.diffusivity.x.array[:] = self._diffusivity * self.layer_indicator.x.array
        V = self.flow.space
        self._dofs = {region: np.unique(V.dofmap.list[domain.cells(region)])
                      for region in ("bed", "layer")}
        self._boundary = self.flow.boundary_dofs("free_surface", "wall")

    def update(self, t: float, domain: Domain) -> None:
        """Set psi on ``domain``'s current geometry (the flow does not depend on ``t``).

        Bed dofs take the bed branch, then every dof of a layer cell the layer branch (the
        branches agree on the layer bottom), and the boundary dofs 0.
        """
        if domain is not self.domain:
            self._build(domain)
        eps, A = self.kinematics.eps, self.kinematics.layer_shear

        def bed(xz: np.ndarray) -> np.ndarray:
            return 0.5 * (xz[:, 0] ** 2 + xz[:, 1] ** 2 - 1.0)

        def layer(xz: np.ndarray) -> np.ndarray:
            root = np.sqrt(np.clip(1.0 - xz[:, 0] ** 2, 0.0, None))
            return A * (0.5 * xz[:, 1] ** 2 + eps * root * xz[:, 1])

        self.flow.set(bed, dofs=self._dofs["bed"])
        self.flow.set(layer, dofs=self._dofs["layer"])
        self.flow.set(np.zeros(self._boundary.size), dofs=self._boundary)
        self.psi.x.scatter_forward()
