"""Hopper discharge kinematics (ch. 5, §5.3, eqs. 5.4-5.5, fig. 5.3, app. G; derived in MOVING.md §3).

Left half of the quasi-2D hopper of fig. 5.1(a), SI units (m, s), ``x`` from the left wall, ``z``
up from the outlet plane, the symmetry line at ``x = W/2``. Three pieces:

**V-shaped surface** (:class:`DischargeGeometry`). Each side of the free surface is straight at
the angle ``eta``, lowest on the centre line, ``z_s(x, t) = z_c(t) + (W/2 - x) tan(eta)``. The
material area below it (per half) is ``A(z_c) = int max(0, z_s - z_bottom) dx``, so
``dA/dz_c = l`` (the horizontal span of the surface inside the material) and ``A`` falls at
``Q/2``: ``dz_c/dt = -Q/(2 l)``. With ``c_o = (W_o/2) tan(beta)`` and ``T = tan(beta) - tan(eta)``:

* vertical section (the surface meets the vertical wall): ``l = W/2``, ``dz_c/dt = -Q/W``,
  ``A = (W/2) z_c + (W/2)^2 tan(eta)/2 - x_1^2 tan(beta)/2`` (``x_1 = (W - W_o)/2``);
* converging section (it meets the inclined wall): ``l = (z_c + c_o)/T``,
  ``A = (z_c + c_o)^2/(2T) - (W_o/2)^2 tan(beta)/2``, i.e. the law
  ``(z_c + c_o)^2 = (z* + c_o)^2 - Q T (t - t*)`` of MOVING.md §3;
* below the outlet plane (``z_c < 0``, the V's tip in the slot): ``A`` gains ``z_c^2/(2 tan eta)``
  and vanishes at ``z_c = -(W_o/2) tan(eta)`` (the hopper is empty).

The switch is at ``z* = H_c - (W/2) tan(eta)`` (the surface meets the wall kink). The initial V
holds the volume of the flat fill ``H = H_v + H_c``: ``z_c(0) = H - (W/4) tan(eta)`` (the seed
starts from "a V-shaped upper surface" of the DEM's repose angle, which it does not print;
this choice keeps ``V_t`` equal to the flat fill's). ``eta`` defaults to 25 deg (a repose angle
of glass beads), ``Q`` to 0.04 m^2/s: with the fig. 5.2 hopper (``V_t = 0.274 m^2``) the surface
reaches the converging section at 5.2 s and the hopper empties at 6.85 s, consistent with the
seed's snapshots (t = 6 s: "even after the free surface reaches the converging section", material
still in the hopper), and Beverloo's 2-D law ``C sqrt(g) (W_o - 1.5 d)^1.5`` gives 0.041 C m^2/s.

**Bulk stream function** (:class:`BulkStreamFunction`). The bulk velocity of eq. (5.4) is solved
once on the whole (fixed, tall enough) half hopper (:func:`femseg.kinematics.hopper.
solve_bulk_velocity`); its flux density ``m = L(z) w`` is bilinear in ``(xi, z)`` on every cell of
the structured mesh, ``xi = (x - x_w(z))/L(z)``. Then

    psi_b(x, z) = -int_{x_w(z)}^{x} w dx' = -int_0^{xi} m(xi', z) dxi'

is piecewise quadratic in ``xi`` and linear in ``z`` inside each cell and is evaluated *exactly*
from the nodal values of ``m`` (no quadrature error): ``psi_b = 0`` on the wall,
``psi_b(W/2, z) = Q/2`` to round-off (the bulk solve's exact section flux), ``w = -d psi_b/dx`` and
``u = d psi_b/dz`` (= ``-b dw/dx`` up to the bulk scheme's O(h): 1.4 % of max |u| on a
10 mm bulk mesh, 0.85 % on 5 mm).

**Layer** (:class:`DischargeKinematics`). The flowing layer is the band ``-delta <= z' <= 0``
below the surface, ``z' = (x - W/2) sin(eta) + (z - z_c) cos(eta)`` the signed normal distance
(``n = (sin eta, cos eta)``). Each line of constant depth ``z'`` runs from the wall, at
``x_L(z')``, to the centre line; ``xi = (x - x_L)/(W/2 - x_L)`` is the fraction along it. With

    psi = A(xi) + B(xi) G(z'),   G(z') = (e^{k z'/delta} - e^{-k})/(1 - e^{-k}),  k = ln 10,
    A(xi) = psi_b at the interface point of fraction xi,   B = psi_surf(xi) - A(xi),
    psi_surf = dz_c/dt (x_corner - x)   on the surface (psi relative to the translating surface
                                         is constant: the surface is an exact streamline of the
                                         flow relative to a mesh that moves with it),

psi is continuous across the interface (``G(-delta) = 0``), 0 on the wall (``A(0) = psi_surf(0)
= 0``, vertical or inclined) and ``Q/2`` on the centre line (``psi_surf(1) = -dz_c/dt l = Q/2``,
both sections), so the P2 field has exact walls, an exact symmetry line and an exactly
divergence-free velocity ``u = (d psi/dz, -d psi/dx)`` (:class:`~femseg.kinematics.base.
StreamFunctionFlow`). Along a line of constant ``xi`` the depth flux is ``B G(z')``: ``B`` is the
layer flux, and in the co-moving frame of the surface ``q(xi) = B + dz_c/dt (x_s - x_i)``
(``x_s``, ``x_i`` the surface and interface points of that line) is the accumulated bulk-layer
exchange of MOVING.md §3, ``dq/ds = u_r . n`` along the interface, bulk -> layer where
``w_r + u_r tan(eta) > 0`` (near the wall) and back where < 0 (near the centre); ``q`` returns to
``Q/2 - psi_b(centre) = 0`` at the centre line (the *exchange identity*, reported by
:meth:`DischargeKinematics.layer_flux`: |q(centre)|/max q = 2e-12 to 6e-12 over the seed's
discharge, the bulk solve's exact section flux).

Where the wall is vertical the lines of constant ``xi`` are verticals, and the horizontal velocity
is exactly the seed's exponential profile ``u = u_s e^{k z'/delta}`` (app. G: ``u = 0.1 u_s`` at
``z' = -delta``, so ``k = ln 10 = 2.3``), the same in the lab and in the co-moving frame (the
frame velocity ``(0, dz_c/dt)`` is vertical); so there the lab-frame and the co-moving
constructions of psi are identical. Along an inclined wall the lines tilt towards the wall and
the two constructions differ by ``dz_c/dt (x_s - x_i) (G - (1 + z'/delta))``; femseg uses the lab
one (exact walls). The tangential component of the frame velocity, ``|dz_c/dt| sin(eta)``, is
what separates a lab-frame from a co-moving reading of a profile along the surface: measured
against the largest surface speed (:meth:`DischargeKinematics.frame_velocity_ratio`, seed case)
0.17 at t = 0, 0.10 at 3 s, 0.08 at 4.5 s (u_s = 0.25, 0.43, 0.56 m/s), 0.12 at 6 s.

Shear rate and diffusion (eq. 5.5): in the layer ``gamma_dot = d u'/d z' = |B| G''(z')``
(MOVING.md §2 with the layer flux), in the bulk the bulk solve's ``gamma_dot``;
``D = C_D gamma_dot d_bar^2`` (C_D = 0.1) in both, as DG1 fields that jump at the interface.
Segregation acts in the layer only (``layer_indicator`` = the layer's DG0 indicator), along
``n``. Diffusion is normal to the surface in the layer and isotropic in the bulk, as the seed
has it (``diffusion = "layer_normal"``: ``K = chi D n n^T + (1 - chi) D I``).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
from dataclasses import dataclass

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.domain import Domain
from femseg.errors import FemsegError, require_positive, require_range
from femseg.kinematics.base import StreamFunctionFlow
from femseg.meshes.hopper import HopperGeometry

__all__ = [
    "ETA_DEFAULT_DEG",
    "LAYER_K",
    "Q_DEFAULT",
    "BulkStreamFunction",
    "DischargeGeometry",
    "DischargeKinematics",
    "LayerFlux",
    "layer_profile",
    "polygon_area",
]

ETA_DEFAULT_DEG = 25.0
"""Default V-surface angle (deg): a repose angle of glass beads (the seed does not print eta)."""

Q_DEFAULT = 0.04
"""Default 2-D discharge rate of the whole hopper (m^2/s), see the module docstring."""

LAYER_K = math.log(10.0)
"""Exponent of the layer profile ``u/u_s = exp(k z'/delta)``: ``u = 0.1 u_s`` at the bottom (2.3)."""

# -- geometry of the descending V --------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class DischargeGeometry:
    """The left half-hopper with a V-shaped surface descending at the discharge rate.

    Attributes:
        hopper: the hopper (its ``H = H_v + H_c`` is the height of the flat fill).
        eta_deg: surface angle from the horizontal, ``0 < eta < beta``.
        Q: 2-D discharge rate of the whole hopper (m^2/s); each half loses ``Q/2``.
        delta: layer thickness normal to the surface (m), ``15 d_bar`` in the seed.
    """

    hopper: HopperGeometry
    eta_deg: float = ETA_DEFAULT_DEG
    Q: float = Q_DEFAULT
    delta: float = 0.0345

    def __post_init__(self) -> None:
        if not isinstance(self.hopper, HopperGeometry):
            raise FemsegError("hopper", f"got {type(self.hopper).__name__}", "a HopperGeometry")
        require_range("eta", self.eta_deg, 0.0, self.hopper.beta_deg, lo_open=True,
                      hi_open=True, units="deg")
        require_positive("Q", self.Q, units="m^2/s")
        require_positive("delta", self.delta, units="m")
        if self.z_c0 <= self.delta / self.cos_eta:
            raise FemsegError("H", f"the fill (V low point at {self.z_c0:.4g} m) is too shallow "
                              f"for a layer {self.delta:.4g} m thick",
                              "H - (W/4) tan(eta) > delta/cos(eta)")

    # -- constants --------------------------------------------------------------------------
    @property
    def eta(self) -> float:
        """Surface angle (rad)."""
        return math.radians(self.eta_deg)

    @property
    def tan_eta(self) -> float:
        return math.tan(self.eta)

    @property
    def cos_eta(self) -> float:
        return math.cos(self.eta)

    @property
    def tan_beta(self) -> float:
        return math.tan(self.hopper.beta)

    @property
    def half_width(self) -> float:
        """``W/2``: the symmetry line."""
        return 0.5 * self.hopper.W

    @property
    def x1(self) -> float:
        """Outlet edge ``(W - W_o)/2`` (the foot of the inclined wall)."""
        return self.hopper.x_outlet[0]

    @property
    def c_o(self) -> float:
        """``(W_o/2) tan(beta)``: depth below the outlet where the inclined walls would meet."""
        return 0.5 * self.hopper.W_o * self.tan_beta

    @property
    def T(self) -> float:
        """``tan(beta) - tan(eta)``."""
        return self.tan_beta - self.tan_eta

    @property
    def normal(self) -> np.ndarray:
        """Upward unit normal of the left surface, ``(sin eta, cos eta)``."""
        return np.array([math.sin(self.eta), math.cos(self.eta)])

    @property
    def kink(self) -> tuple[float, float]:
        """The wall kink ``(0, H_c)`` between the inclined and the vertical wall."""
        return 0.0, self.hopper.H_c

    @property
    def z_c0(self) -> float:
        """Initial low point: the V with the flat fill's volume, ``H - (W/4) tan(eta)``."""
        return self.hopper.H - 0.25 * self.hopper.W * self.tan_eta

    @property
    def z_switch(self) -> float:
        """Low point when the surface meets the wall kink, ``H_c - (W/2) tan(eta)``."""
        return self.hopper.H_c - self.half_width * self.tan_eta

    @property
    def z_empty(self) -> float:
        """Low point when the hopper is empty, ``-(W_o/2) tan(eta)``."""
        return -0.5 * self.hopper.W_o * self.tan_eta

    @property
    def interface_drop(self) -> float:
        """Vertical distance ``delta/cos(eta)`` from the surface down to the interface."""
        return self.delta / self.cos_eta

    @property
    def z_end(self) -> float:
        """Lowest meshable low point: the interface reaches the outlet on the centre line."""
        return self.interface_drop

    @property
    def half_volume(self) -> float:
        """Initial material area of the half hopper (m^2)."""
        return float(self.area(self.z_c0))

    @property
    def total_volume(self) -> float:
        """``V_t``: initial material area of the whole hopper (m^2 per unit depth)."""
        return 2.0 * self.half_volume

    # -- area and span ------------------------------------------------------------------------
    def phase(self, z_c: float) -> str:
        """``"vertical"``, ``"converging"`` or ``"outlet"`` (the V's tip below the outlet)."""
        if z_c >= self.z_switch:
            return "vertical"
        return "converging" if z_c >= 0.0 else "outlet"

    def area(self, z_c) -> np.ndarray:
        """Material area below the surface with low point ``z_c`` (half hopper, m^2)."""
        z = np.asarray(z_c, dtype=float)
        W2, te, tb = self.half_width, self.tan_eta, self.tan_beta
        vertical = W2 * z + 0.5 * W2**2 * te - 0.5 * self.x1**2 * tb
        converging = (z + self.c_o) ** 2 / (2.0 * self.T) - 0.125 * self.hopper.W_o**2 * tb
        outlet = converging + 0.5 * z**2 / te
        out = np.where(z >= self.z_switch, vertical, np.where(z >= 0.0, converging, outlet))
        return np.where(z <= self.z_empty, 0.0, out)

    def span(self, z_c) -> np.ndarray:
        """Horizontal extent ``l = dA/dz_c`` of the surface inside the material (m)."""
        z = np.asarray(z_c, dtype=float)
        conv = (z + self.c_o) / self.T
        span = np.where(z >= self.z_switch, self.half_width, conv)
        return np.where(z >= 0.0, span, conv + z / self.tan_eta)

    def wall_x(self, z_line) -> np.ndarray:
        """``x_L``: where the line parallel to the surface with centre height ``z_line`` meets the wall.

        ``x_L = max(0, W/2 - (z_line + c_o)/T)`` (the inclined wall where that is > 0).
        """
        z = np.asarray(z_line, dtype=float)
        return np.maximum(0.0, self.half_width - (z + self.c_o) / self.T)

    def corner(self, z_c: float) -> tuple[float, float]:
        """Point where the surface meets the wall."""
        x = float(self.wall_x(z_c))
        return x, z_c + (self.half_width - x) * self.tan_eta

    def interface_wall_point(self, z_c: float) -> tuple[float, float]:
        """Point where the layer bottom meets the wall."""
        z_i = z_c - self.interface_drop
        x = float(self.wall_x(z_i))
        return x, z_i + (self.half_width - x) * self.tan_eta

    # -- descent --------------------------------------------------------------------------------
    def time_of(self, z_c: float) -> float:
        """Time at which the low point reaches ``z_c``: ``(A(z_c0) - A(z_c)) / (Q/2)``."""
        return float(self.half_volume - self.area(z_c)) / (0.5 * self.Q)

    @property
    def t_switch(self) -> float:
        """Time the surface enters the converging section."""
        return self.time_of(self.z_switch)

    @property
    def t_empty(self) -> float:
        """Time the hopper is empty, ``V_t/Q``."""
        return self.total_volume / self.Q

    @property
    def t_end(self) -> float:
        """Time the layer bottom reaches the outlet (end of the layer-over-bulk geometry)."""
        return self.time_of(self.z_end)

    @property
    def t_interface_kink(self) -> float | None:
        """Time the layer bottom passes the wall kink (None if it starts below it)."""
        z = self.z_switch + self.interface_drop
        return self.time_of(z) if z <= self.z_c0 else None

    def z_c(self, t) -> np.ndarray:
        """Low point of the V at time ``t`` (closed forms of the three phases)."""
        t = np.asarray(t, dtype=float)
        A = np.maximum(self.half_volume - 0.5 * self.Q * t, 0.0)
        W2, te, tb, T, c_o = self.half_width, self.tan_eta, self.tan_beta, self.T, self.c_o
        a0 = 0.125 * self.hopper.W_o**2 * tb
        vertical = (A - 0.5 * W2**2 * te + 0.5 * self.x1**2 * tb) / W2
        converging = np.sqrt(2.0 * T * np.maximum(A + a0, 0.0)) - c_o
        # outlet phase: (z + c_o)^2/(2T) + z^2/(2 te) = A + a0, the root above z_empty
        qa = 0.5 / T + 0.5 / te
        qb = c_o / T
        qc = 0.5 * c_o**2 / T - (A + a0)
        outlet = (-qb + np.sqrt(np.maximum(qb**2 - 4.0 * qa * qc, 0.0))) / (2.0 * qa)
        A_switch = float(self.area(self.z_switch))
        A_zero = float(self.area(0.0))
        return np.where(A >= A_switch, vertical, np.where(A >= A_zero, converging, outlet))

    def descent_rate(self, t) -> np.ndarray:
        """``dz_c/dt = -(Q/2)/l`` (``-Q/W`` in the vertical section)."""
        return -0.5 * self.Q / self.span(self.z_c(t))

    def discharged(self, t) -> np.ndarray:
        """``V_d(t) = min(Q t, V_t)`` (whole hopper, m^2)."""
        return np.minimum(self.Q * np.asarray(t, dtype=float), self.total_volume)

    # -- polygons -------------------------------------------------------------------------------
    def polygon(self, z_c: float) -> np.ndarray:
        """Vertices of the material region (counter-clockwise, from the outlet's wall end)."""
        x1, W2 = self.x1, self.half_width
        corner = self.corner(z_c)
        if z_c < 0.0:
            if z_c <= self.z_empty:
                raise FemsegError("z_c", f"got {z_c:g}: the hopper is empty",
                                  f"z_c > {self.z_empty:g}")
            return np.array([(x1, 0.0), (W2 + z_c / self.tan_eta, 0.0), corner])
        pts = [(x1, 0.0), (W2, 0.0), (W2, z_c), corner]
        if corner[1] > self.hopper.H_c:
            pts.append(self.kink)
        return np.array(pts)

    def layer_polygon(self, z_c: float) -> np.ndarray:
        """Vertices of the layer band (counter-clockwise) for a low point ``z_c >= z_end``."""
        W2 = self.half_width
        z_i = z_c - self.interface_drop
        if z_i <= 0.0:
            raise FemsegError("z_c", f"got {z_c:g}: the layer bottom is below the outlet",
                              f"z_c > {self.z_end:g}")
        p_i, corner = self.interface_wall_point(z_c), self.corner(z_c)
        pts = [p_i, (W2, z_i), (W2, z_c), corner]
        if corner[1] > self.hopper.H_c > p_i[1]:
            pts.append(self.kink)
        return np.array(pts)


def polygon_area(vertices: np.ndarray) -> float:
    """Shoelace area of a simple polygon (positive if counter-clockwise)."""
    x, z = np.asarray(vertices, dtype=float).T
    return 0.5 * float(np.dot(x, np.roll(z, -1)) - np.dot(np.roll(x, -1), z))


# -- the bulk stream function -------------------------------------------------------------------
class BulkStreamFunction:
    """Exact stream function ``psi_b`` of a computed bulk velocity, evaluated anywhere.

    Built once from :class:`~femseg.kinematics.hopper.BulkVelocity` on a structured
    quadrilateral *half* hopper mesh with degree-1 ``m`` (the defaults of
    :func:`~femseg.meshes.hopper.build_hopper_mesh` and
    :func:`~femseg.kinematics.hopper.solve_bulk_velocity`): the nodal values of ``m = L w`` and of
    the shear rate are gathered on every rank into a grid ``(z_i, xi_j)``; ``psi_b`` follows
    exactly from the bilinear ``m`` (module docstring), ``gamma_dot`` bilinearly. SI units.

    Args:
        bulk: the bulk velocity (its mesh must reach above the highest surface point).

    Raises:
        FemsegError: ``bulk`` if the mesh is not a structured degree-1 half hopper.
    """

    def __init__(self, bulk) -> None:
        g = bulk.domain.geometry
        if not isinstance(g, HopperGeometry):
            raise FemsegError("bulk", f"computed on a {type(g).__name__}", "a HopperGeometry")
        V = bulk.m.function_space
        if V.element.basix_element.degree != 1:
            raise FemsegError("bulk", "m is not of degree 1", "solve_bulk_velocity(degree=1)")
        self.geometry = g
        self.q_half = 0.5 * float(bulk.q_d)
        comm = V.mesh.comm
        n_owned = V.dofmap.index_map.size_local
        xz = V.tabulate_dof_coordinates()[:n_owned, :2]
        data = np.column_stack([xz, bulk.m.x.array[:n_owned], bulk.shear_rate.x.array[:n_owned]])
        data = np.concatenate(comm.allgather(data))
        height = float(data[:, 1].max())
        tol = 1e-9 * max(g.W, height)
        z_rows = np.unique(np.round(data[:, 1] / tol)) * tol
        xi = (data[:, 0] - self._x_wall(data[:, 1])) / self._width(data[:, 1])
        if np.max(xi) > 1.0 + 1e-9 or np.min(xi) < -1e-9:
            raise FemsegError("bulk", "the bulk mesh is not the left half of the hopper",
                              "build_hopper_mesh(half=True)")
        xi_cols = np.unique(np.round(xi / 1e-9)) * 1e-9
        i = np.searchsorted(z_rows, data[:, 1] - 0.5 * tol)
        j = np.searchsorted(xi_cols, xi - 0.5e-9)
        if z_rows.size * xi_cols.size != data.shape[0] or np.any(i >= z_rows.size) \
                or np.any(j >= xi_cols.size):
            raise FemsegError("bulk", "the bulk mesh nodes do not form a (rows x columns) grid",
                              "a structured quadrilateral hopper mesh (cell='quadrilateral')")
        self.z = z_rows
        self.xi = xi_cols
        self.m = np.zeros((z_rows.size, xi_cols.size))
        self.gamma = np.zeros_like(self.m)
        self.m[i, j] = data[:, 2]
        self.gamma[i, j] = data[:, 3]
        dxi = np.diff(self.xi)
        self._cum = np.zeros_like(self.m)  # int_0^{xi_j} m dxi on every row (trapezoid = exact)
        self._cum[:, 1:] = np.cumsum(0.5 * (self.m[:, 1:] + self.m[:, :-1]) * dxi, axis=1)
        self.height = float(self.z[-1])

    # -- mapping --------------------------------------------------------------------------------
    def _x_wall(self, z: np.ndarray) -> np.ndarray:
        g = self.geometry
        return np.maximum(g.x_outlet[0] - z / math.tan(g.beta), 0.0)

    def _width(self, z: np.ndarray) -> np.ndarray:
        return 0.5 * self.geometry.W - self._x_wall(z)

    def _locate(self, x: np.ndarray, z: np.ndarray):
        z = np.clip(z, 0.0, self.height)
        L = self._width(z)
        xi = np.clip((x - self._x_wall(z)) / L, 0.0, 1.0)
        i = np.clip(np.searchsorted(self.z, z, side="right") - 1, 0, self.z.size - 2)
        j = np.clip(np.searchsorted(self.xi, xi, side="right") - 1, 0, self.xi.size - 2)
        s = (z - self.z[i]) / (self.z[i + 1] - self.z[i])
        r = (xi - self.xi[j]) / (self.xi[j + 1] - self.xi[j])
        return z, L, xi, i, j, s, r

    def _row_psi(self, i, j, r):
        """``-int_0^xi m dxi`` on row ``i`` (m linear between the columns j, j + 1)."""
        dxi = self.xi[j + 1] - self.xi[j]
        m0, m1 = self.m[i, j], self.m[i, j + 1]
        return -(self._cum[i, j] + dxi * (m0 * r + 0.5 * (m1 - m0) * r * r))

    # -- evaluation -----------------------------------------------------------------------------
    def psi(self, x, z) -> np.ndarray:
        """``psi_b(x, z)`` (m^2/s): 0 on the wall, ``Q/2`` on the centre line."""
        x, z = np.asarray(x, dtype=float), np.asarray(z, dtype=float)
        _, _, _, i, j, s, r = self._locate(x, z)
        return (1.0 - s) * self._row_psi(i, j, r) + s * self._row_psi(i + 1, j, r)

    def velocity(self, x, z) -> np.ndarray:
        """``(d psi_b/dz, -d psi_b/dx)`` at the points, shape ``(n, 2)`` (m/s)."""
        x, z = np.asarray(x, dtype=float), np.asarray(z, dtype=float)
        zc, L, xi, i, j, s, r = self._locate(x, z)
        m_lo = (1.0 - r) * self.m[i, j] + r * self.m[i, j + 1]
        m_hi = (1.0 - r) * self.m[i + 1, j] + r * self.m[i + 1, j + 1]
        m = (1.0 - s) * m_lo + s * m_hi
        dz = self.z[i + 1] - self.z[i]
        dpsi_dz_xi = (self._row_psi(i + 1, j, r) - self._row_psi(i, j, r)) / dz
        g = self.geometry
        dxw = np.where(zc < g.H_c, -1.0 / math.tan(g.beta), 0.0)
        dxi_dz = dxw * (xi - 1.0) / L
        return np.column_stack([dpsi_dz_xi - m * dxi_dz, m / L])

    def shear_rate(self, x, z) -> np.ndarray:
        """Bulk ``gamma_dot`` (1/s), bilinear in ``(xi, z)`` between the bulk mesh nodes."""
        x, z = np.asarray(x, dtype=float), np.asarray(z, dtype=float)
        _, _, _, i, j, s, r = self._locate(x, z)
        G = self.gamma
        lo = (1.0 - r) * G[i, j] + r * G[i, j + 1]
        hi = (1.0 - r) * G[i + 1, j] + r * G[i + 1, j + 1]
        return (1.0 - s) * lo + s * hi


# -- the layer ------------------------------------------------------------------------------------
def layer_profile(zeta, *, k: float = LAYER_K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``G, dG/dzeta, d2G/dzeta2`` of the exponential depth-flux profile, ``zeta = z'/delta``.

    ``G = (e^{k zeta} - e^{-k})/(1 - e^{-k})``: 0 at the layer bottom, 1 at the surface, so the
    velocity ``dG/dz'`` is ``u_s e^{k z'/delta}`` with depth integral 1 (MOVING.md §2).
    """
    zeta = np.asarray(zeta, dtype=float)
    e = np.exp(k * zeta)
    norm = 1.0 - math.exp(-k)
    return (e - math.exp(-k)) / norm, k * e / norm, k * k * e / norm


@dataclass(frozen=True, slots=True)
class LayerFlux:
    """Layer fluxes along the interface at one instant (per unit depth, m^2/s).

    Attributes:
        xi: fraction along the layer, 0 at the wall, 1 at the centre line.
        x, z: interface points.
        B: lab-frame layer flux ``psi_surf - psi_b(interface)``.
        q: co-moving layer flux ``B + dz_c/dt (x_s - x_i)`` (the accumulated exchange).
        exchange: ``u_r . n`` of the bulk velocity relative to the surface, at the interface.
    """

    xi: np.ndarray
    x: np.ndarray
    z: np.ndarray
    B: np.ndarray
    q: np.ndarray
    exchange: np.ndarray

    @property
    def identity(self) -> float:
        """``|q(centre)| / max |q|``: how well bulk, descent and interface agree (MOVING.md §3)."""
        return float(abs(self.q[-1]) / max(np.max(np.abs(self.q)), 1e-300))


class DischargeKinematics:
    """Velocity, shear rate, layer indicator and diffusivity of hopper discharge (module docstring).

    A :class:`~femseg.kinematics.base.Kinematics` provider on the material domain of
    :mod:`femseg.meshes.hopper_material` (regions ``layer``/``bulk``; boundaries ``free_surface``,
    ``vertical_wall``, ``inclined_wall``, ``symmetry``, ``outlet``), SI units.

    ``update(t, domain)`` evaluates the fields on the domain's *current* node positions. The
    surface is taken from the mesh itself (the low point ``z_c`` through the free-surface nodes),
    so the fields match whatever configuration a scheme assembles on; the descent rate is
    ``dz_c/dt = -(Q/2)/l(z_c)``. On the midpoint configuration of a step (Euler and
    Crank-Nicolson, :mod:`femseg.ale`) this *is* the mesh velocity of the surface nodes,
    ``(z_c^{n+1} - z_c^n)/dt``, exactly: ``A(z_c)`` is quadratic in ``z_c`` in each section, so its
    secant is its slope at the midpoint (a step that straddles the switch by ``e`` seconds is off
    by a relative ``O(e/dt)``). The free surface is then an exact discrete streamline of
    ``u - u_m``.

    Args:
        geometry: the descending V (``delta`` is the layer thickness).
        bulk: the bulk stream function.
        d_bar: mean particle diameter (m), eq. (5.5).
        C_D: constant of eq. (5.5).
        k: layer profile exponent.

    Attributes:
        velocity: ``(d psi/dz, -d psi/dx)`` (UFL).
        shear_rate: DG1 ``gamma_dot`` (layer formula in the layer, the bulk's in the bulk).
        diffusivity: DG1 ``D = C_D gamma_dot d_bar^2``.
        layer_indicator: DG0 indicator of the layer.
        normal: ``(sin eta, cos eta)``.
        diffusion: ``"layer_normal"`` (normal in the layer, isotropic in the bulk).
    """

    diffusion = "layer_normal"

    def __init__(self, geometry: DischargeGeometry, bulk: BulkStreamFunction, *, d_bar: float,
                 C_D: float = 0.1, k: float = LAYER_K) -> None:
        self.geometry = geometry
        self.bulk = bulk
        self.d_bar = require_positive("d_bar", d_bar, units="m")
        self.C_D = require_positive("C_D", C_D)
        self.k = require_positive("k", k)
        top = geometry.corner(geometry.z_c0)[1]
        if bulk.height < top - 1e-9:
            raise FemsegError("bulk", f"the bulk mesh ends at {bulk.height:.4g} m, below the "
                              f"surface's highest point {top:.4g} m", "a taller bulk mesh")
        self.domain: Domain | None = None
        self.t: float | None = None
        self.z_c: float = geometry.z_c0
        self.rate: float = self.descent_rate(geometry.z_c0)

    def descent_rate(self, z_c: float) -> float:
        """``dz_c/dt = -(Q/2)/l(z_c)`` (module docstring)."""
        return -0.5 * self.geometry.Q / float(self.geometry.span(z_c))

    def set_surface(self, z_c: float) -> None:
        """Place the surface at low point ``z_c`` without a mesh (for :meth:`psi`, diagnostics)."""
        self.z_c = float(z_c)
        self.rate = self.descent_rate(self.z_c)

    def surface_low_point(self) -> float:
        """``z_c`` of the free surface of the current mesh (collective)."""
        X = self.flow.dof_coordinates()[self._surface]
        g = self.geometry
        local = np.array([np.sum(X[:, 1] + (X[:, 0] - g.half_width) * g.tan_eta), X.shape[0]])
        total = np.zeros(2)
        self.domain.comm.Allreduce(local, total, op=MPI.SUM)
        if total[1] == 0:
            raise FemsegError("domain", "the domain has no free_surface nodes",
                              "a material domain (femseg.meshes.hopper_material)")
        return float(total[0] / total[1])

    # -- the fields -------------------------------------------------------------------------------
    def _attach(self, domain: Domain) -> None:
        msh = domain.mesh
        self.domain = domain
        self.flow = StreamFunctionFlow(domain)
        self.velocity = self.flow.velocity
        self.layer_indicator = domain.indicator("layer", name="layer")
        D1 = fem.functionspace(msh, ("DG", 1))
        self.shear_rate = fem.Function(D1, name="shear_rate")
        self.diffusivity = fem.Function(D1, name="D")
        self.normal = ufl.as_vector(fem.Constant(msh, self.geometry.normal))
        layer = domain.cells("layer")
        self._psi_layer = np.unique(self.flow.space.dofmap.list[layer].ravel())
        self._dg_layer = D1.dofmap.list[layer].ravel()
        self._walls = self.flow.boundary_dofs(
            *[n for n in ("vertical_wall", "inclined_wall") if n in domain.boundaries])
        self._symmetry = self.flow.boundary_dofs("symmetry")
        self._surface = self.flow.boundary_dofs("free_surface")

    def update(self, t: float, domain: Domain) -> None:
        """Set psi, gamma_dot and D for time ``t`` on ``domain``'s current geometry."""
        if domain is not self.domain:
            self._attach(domain)
        self.t = float(t)
        self.z_c = self.surface_low_point()
        self.rate = self.descent_rate(self.z_c)
        X = self.flow.dof_coordinates()
        psi = self.bulk.psi(X[:, 0], X[:, 1])
        L = self._psi_layer
        psi[L] = self._layer_psi(X[L, 0], X[L, 1])[0]
        x_corner = self.geometry.corner(self.z_c)[0]
        S = self._surface
        psi[S] = self.rate * (x_corner - X[S, 0])
        psi[self._walls] = 0.0
        psi[self._symmetry] = self.bulk.q_half
        self.flow.set(psi)
        Y = self.shear_rate.function_space.tabulate_dof_coordinates()[:, :2]
        gamma = self.bulk.shear_rate(Y[:, 0], Y[:, 1])
        Ld = self._dg_layer
        gamma[Ld] = self._layer_psi(Y[Ld, 0], Y[Ld, 1])[1]
        self.shear_rate.x.array[:] = gamma
        self.diffusivity.x.array[:] = self.C_D * self.d_bar**2 * gamma

    def depth(self, x, z) -> np.ndarray:
        """Signed normal distance ``z'`` from the current surface (negative below it)."""
        g = self.geometry
        s, c = g.normal
        return (np.asarray(x) - g.half_width) * s + (np.asarray(z) - self.z_c) * c

    def psi(self, x, z) -> np.ndarray:
        """The stream function of the current state at points (layer formula where
        ``-delta <= z' <= 0``, ``psi_b`` below), before projection onto the P2 space."""
        x, z = np.asarray(x, dtype=float), np.asarray(z, dtype=float)
        out = self.bulk.psi(x, z)
        inside = self.depth(x, z) >= -self.geometry.delta
        out[inside] = self._layer_psi(x[inside], z[inside])[0]
        return out

    def _layer_points(self, xi, z_line: float) -> tuple[np.ndarray, np.ndarray]:
        g = self.geometry
        x_l = g.wall_x(z_line)
        x = x_l + xi * (g.half_width - x_l)
        return x, z_line + (g.half_width - x) * g.tan_eta

    def _layer_psi(self, x, z) -> tuple[np.ndarray, np.ndarray]:
        """psi and the layer shear rate ``|B| G''`` at layer points."""
        g = self.geometry
        zp = np.minimum(self.depth(x, z), 0.0)
        x_l = g.wall_x(self.z_c + zp / g.cos_eta)
        xi = np.clip((np.asarray(x) - x_l) / (g.half_width - x_l), 0.0, 1.0)
        A = self.bulk.psi(*self._layer_points(xi, self.z_c - g.interface_drop))
        span = g.half_width - float(g.wall_x(self.z_c))
        B = -self.rate * span * xi - A
        G, _, G2 = layer_profile(zp / g.delta, k=self.k)
        return A + B * G, np.abs(B) * G2 / g.delta**2

    # -- diagnostics ------------------------------------------------------------------------------
    def layer_flux(self, *, n: int = 401) -> LayerFlux:
        """Lab and co-moving layer fluxes and the exchange along the interface (current state)."""
        g = self.geometry
        xi = np.linspace(0.0, 1.0, n)
        z_i = self.z_c - g.interface_drop
        xs, _ = self._layer_points(xi, self.z_c)
        xb, zb = self._layer_points(xi, z_i)
        psi_b = self.bulk.psi(xb, zb)
        span = g.half_width - float(g.wall_x(self.z_c))
        B = -self.rate * span * xi - psi_b
        q = B + self.rate * (xs - xb)
        u = self.bulk.velocity(xb, zb)
        nx, nz = g.normal
        exchange = u[:, 0] * nx + (u[:, 1] - self.rate) * nz
        return LayerFlux(xi=xi, x=xb, z=zb, B=B, q=q, exchange=exchange)

    def frame_velocity_ratio(self, *, n: int = 401) -> float:
        """``|dz_c/dt| sin(eta) / max u_s``: the tangential frame velocity against the layer's."""
        flux = self.layer_flux(n=n)
        u_s = np.max(np.abs(flux.B)) * layer_profile(0.0, k=self.k)[1] / self.geometry.delta
        return float(abs(self.rate) * math.sin(self.geometry.eta) / max(u_s, 1e-300))

