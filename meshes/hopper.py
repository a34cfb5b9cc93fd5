"""Quasi-2D hopper and flat-bottomed bin meshes with horizontal node rows, §5.3.1 and fig. 5.1(a).

Coordinates follow the seed: origin at the lower-left corner, ``x`` horizontal, ``z`` vertical, the
outlet of width ``W_o`` at ``z = 0`` centred at ``x = W/2``. The converging walls rise at ``beta``
from the horizontal over ``H_c = (W - W_o) tan(beta) / 2``; the vertical section above is ``H_v``
tall. The left half (``0 <= x <= W/2``) ends at the symmetry line ``x = W/2``.

Every mesh is a union of transfinite (structured) gmsh patches whose vertical edges share one node
distribution, so the nodes lie on horizontal rows and, inside the converging section, on straight
columns from the outlet to the top of the section. Quadrilateral cells (the default) are bilinear
in the patch coordinates ``(xi, z)``, which is what lets :mod:`femseg.kinematics.hopper` conserve
the discharge on every horizontal line. Grading refines geometrically towards the outlet (rows)
and the centre line (columns).

Every builder returns a :class:`~femseg.domain.Domain` (gmsh on rank 0, a failure raised on every
rank). Boundaries: ``outlet``, ``inclined_wall``, ``vertical_wall``, ``top``, ``symmetry`` (half
domains) and, for the bin, ``floor``; interface: ``centre_line`` (interior facets of full
domains); regions: ``converging`` and ``vertical`` (hopper), ``bin`` (bin). Only the parts a mesh
has are named. ``domain.geometry`` is the :class:`HopperGeometry` or :class:`BinGeometry`;
``domain.attrs`` holds ``half`` (the left half only) and ``x_max`` (``W/2`` or ``W``), see
:func:`is_half`. Lengths in m (SI), as the kinematics of :mod:`femseg.kinematics.hopper`.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import math
from dataclasses import dataclass

import gmsh
import numpy as np
from mpi4py import MPI

from femseg.domain import Domain, gmsh_domain
from femseg.errors import FemsegError, require_choice, require_positive, require_range

__all__ = [
    "BinGeometry",
    "HopperGeometry",
    "build_bin_mesh",
    "build_hopper_mesh",
    "is_half",
]


@dataclass(frozen=True, slots=True, kw_only=True)
class HopperGeometry:
    """Quasi-2D hopper of fig. 5.1(a) (SI units: m, degrees for ``beta_deg``).

    Attributes:
        W: inlet (vertical-section) width.
        W_o: outlet width, ``0 < W_o < W``.
        beta_deg: wall inclination from the horizontal, ``0 < beta < 90``.
        H_v: height of the vertical section, ``>= 0``.
    """

    W: float = 0.4
    W_o: float = 0.06
    beta_deg: float = 65.0
    H_v: float = 0.84 - 0.17 * math.tan(math.radians(65.0))

    def __post_init__(self) -> None:
        require_positive("W", self.W, units="m")
        require_range("W_o", self.W_o, 0.0, self.W, lo_open=True, hi_open=True, units="m")
        require_range("beta_deg", self.beta_deg, 0.0, 90.0, lo_open=True, hi_open=True,
                      units="deg")
        require_range("H_v", self.H_v, 0.0, None, units="m")

    @classmethod
    def seed(cls, *, total_height: float = 0.84) -> HopperGeometry:
        """The seed's hopper: W = 0.4 m, W_o = 0.06 m, beta = 65 deg, H_v + H_c = total_height."""
        H_c = 0.5 * (0.4 - 0.06) * math.tan(math.radians(65.0))
        require_range("total_height", total_height, H_c, None, units="m")
        return cls(H_v=total_height - H_c)

    @property
    def beta(self) -> float:
        """Wall inclination in radians."""
        return math.radians(self.beta_deg)

    @property
    def H_c(self) -> float:
        """Converging-section height ``H_c = (W - W_o) tan(beta) / 2`` (§5.3.1)."""
        return 0.5 * (self.W - self.W_o) * math.tan(self.beta)

    @property
    def H(self) -> float:
        """Total height ``H_c + H_v``."""
        return self.H_c + self.H_v

    @property
    def x_outlet(self) -> tuple[float, float]:
        """Outlet edges ``((W - W_o)/2, (W + W_o)/2)``."""
        return 0.5 * (self.W - self.W_o), 0.5 * (self.W + self.W_o)

    def width(self, z: np.ndarray | float) -> np.ndarray:
        """Full width of the horizontal section at height ``z`` (0 <= z <= H)."""
        z = np.asarray(z, dtype=float)
        return np.where(z < self.H_c, self.W_o + 2.0 * z / math.tan(self.beta), self.W)

    def left_wall(self, z: np.ndarray | float) -> np.ndarray:
        """``x`` of the left wall at height ``z``."""
        return 0.5 * (self.W - self.width(z))


@dataclass(frozen=True, slots=True, kw_only=True)
class BinGeometry:
    """Flat-bottomed bin of width ``W`` and height ``H`` with a centred slot of width ``W_o``.

    The ``beta = 0`` limit of the hopper, used to verify the kinematic model against its exact
    Fourier-series solution.
    """

    W: float = 0.4
    W_o: float = 0.06
    H: float = 0.4

    def __post_init__(self) -> None:
        require_positive("W", self.W, units="m")
        require_range("W_o", self.W_o, 0.0, self.W, lo_open=True, hi_open=True, units="m")
        require_positive("H", self.H, units="m")

    @property
    def x_outlet(self) -> tuple[float, float]:
        """Slot edges ``((W - W_o)/2, (W + W_o)/2)``."""
        return 0.5 * (self.W - self.W_o), 0.5 * (self.W + self.W_o)

    def width(self, z: np.ndarray | float) -> np.ndarray:
        """Full width ``W`` at every height."""
        return np.full_like(np.asarray(z, dtype=float), self.W)

    def left_wall(self, z: np.ndarray | float) -> np.ndarray:
        """``x = 0`` at every height."""
        return np.zeros_like(np.asarray(z, dtype=float))


def is_half(domain: Domain) -> bool:
    """True if ``domain`` is the left half ``0 <= x <= W/2`` of a hopper or bin."""
    return bool(domain.attrs.get("half", False))


def _graded_count(length: float, h: float, ratio: float) -> tuple[int, float]:
    """Element count and gmsh progression for sizes growing from ``h/ratio`` to about ``h``."""
    if ratio <= 1.0 + 1e-12 or length <= h:
        return max(1, math.ceil(length / h)), 1.0
    h_min = h / ratio
    r = (length - h_min) / max(length - h, 1e-300)
    n = max(1, math.ceil(1.0 + math.log(ratio) / math.log(r)))
    return n, ratio ** (1.0 / max(n - 1, 1))


def _even(n: int) -> int:
    """Round a column count up to an even number (>= 2), for symmetric alternating diagonals."""
    return max(2, n + n % 2)


def _structured_patches(
    corners: list[list[tuple[float, float]]],
    columns: list[tuple[int, float, bool]],
    rows: list[tuple[int, float]],
    boundary: dict[tuple[str, int, int], str],
    cell_names: list[str],
    quadrilateral: bool,
) -> None:
    """Add a grid of transfinite quadrilateral patches to the current gmsh model (rank 0).

    Args:
        corners: ``corners[i][j]`` is the corner at column line ``i`` and row line ``j``.
        columns: per patch column: (elements, progression, fine at the right end).
        rows: per patch row: (elements, progression), fine at the bottom.
        boundary: ``("h", i, j)`` (horizontal line from ``corners[i][j]`` to ``corners[i+1][j]``)
            or ``("v", i, j)`` (vertical-ish line ``corners[i][j]`` to ``corners[i][j+1]``) -> name.
        cell_names: cell tag name per patch row.
        quadrilateral: recombine into quadrilaterals (else triangles, alternating diagonals).
    """
    geo = gmsh.model.geo
    pts = [[geo.addPoint(x, z, 0.0) for (x, z) in col] for col in corners]
    n_col, n_row = len(columns), len(rows)
    hor: dict[tuple[int, int], int] = {}
    ver: dict[tuple[int, int], int] = {}
    for i, (n, r, fine_right) in enumerate(columns):
        for j in range(n_row + 1):
            a, b = pts[i][j], pts[i + 1][j]
            line = geo.addLine(b, a) if fine_right else geo.addLine(a, b)
            hor[i, j] = line if not fine_right else -line
            geo.mesh.setTransfiniteCurve(abs(line), n + 1, "Progression", r)
    for j, (n, r) in enumerate(rows):
        for i in range(n_col + 1):
            line = geo.addLine(pts[i][j], pts[i][j + 1])
            ver[i, j] = line
            geo.mesh.setTransfiniteCurve(line, n + 1, "Progression", r)
    surfaces: dict[str, list[int]] = {}
    for i in range(n_col):
        for j in range(n_row):
            loop = geo.addCurveLoop([hor[i, j], ver[i + 1, j], -hor[i, j + 1], -ver[i, j]])
            surf = geo.addPlaneSurface([loop])
            geo.mesh.setTransfiniteSurface(surf, "Alternate")
            if quadrilateral:
                geo.mesh.setRecombine(2, surf)
            surfaces.setdefault(cell_names[j], []).append(surf)
    geo.synchronize()
    for name, surfs in surfaces.items():
        gmsh.model.addPhysicalGroup(2, surfs, name=name)
    groups: dict[str, list[int]] = {}
    for (kind, i, j), name in boundary.items():
        line = hor[i, j] if kind == "h" else ver[i, j]
        groups.setdefault(name, []).append(abs(line))
    for name, lines in groups.items():
        gmsh.model.addPhysicalGroup(1, lines, name=name)
    gmsh.model.mesh.generate(2)


def _domain(comm: MPI.Comm, build, geometry: HopperGeometry | BinGeometry, half: bool) -> Domain:
    """Run the patch builder on rank 0 and distribute the mesh (:func:`gmsh_domain`)."""
    return gmsh_domain(build, comm=comm, model_name="femseg_hopper", geometry=geometry,
                       attrs={"half": half, "x_max": 0.5 * geometry.W if half else geometry.W})


def _check_mesh_options(h: float, grading_outlet: float, grading_centre: float, cell: str) -> None:
    require_choice("cell", cell, ("quadrilateral", "triangle"))
    require_positive("h", h, units="m")
    require_range("grading_outlet", grading_outlet, 1.0, 100.0)
    require_range("grading_centre", grading_centre, 1.0, 100.0)


def build_hopper_mesh(
    geometry: HopperGeometry,
    *,
    half: bool = True,
    h: float = 0.01,
    grading_outlet: float = 1.0,
    grading_centre: float = 1.0,
    cell: str = "quadrilateral",
    comm: MPI.Comm = MPI.COMM_WORLD,
) -> Domain:
    """Structured mesh of the hopper (left half by default), §5.3.1.

    Args:
        geometry: the hopper.
        half: mesh ``0 <= x <= W/2`` with a ``symmetry`` line (else the full hopper, with its centre
            line tagged ``centre_line`` as interior facets).
        h: row spacing in the vertical section and column spacing at the walls (m).
        grading_outlet: ratio of the row spacing at ``z = H_c`` to that at the outlet (>= 1).
        grading_centre: ratio of the column spacing at the walls to that at the centre line.
        cell: ``"quadrilateral"`` (default; exact section-flux conservation) or ``"triangle"``
            (alternating diagonals; the flux is then conserved to ``O(h^2)`` only).
        comm: communicator the mesh is distributed on.

    Raises:
        FemsegError: naming ``h``, ``grading_outlet`` or ``grading_centre`` if out of range.
    """
    if not isinstance(geometry, HopperGeometry):
        raise FemsegError("geometry", f"expected a HopperGeometry, got {type(geometry).__name__}",
                          "HopperGeometry")
    _check_mesh_options(h, grading_outlet, grading_centre, cell)
    g = geometry
    x1, x2 = g.x_outlet
    n_x, r_x = _graded_count(0.5 * g.W, h, grading_centre)
    n_x = _even(n_x)
    rows = [_graded_count(g.H_c, h, grading_outlet)]
    names = ["converging"]
    levels = [0.0, g.H_c]
    if g.H_v > 1e-12 * g.W:
        rows.append((max(1, math.ceil(g.H_v / h)), 1.0))
        names.append("vertical")
        levels.append(g.H)
    last = len(levels) - 1

    def column(x_wall_bottom: float, x_wall: float) -> list[tuple[float, float]]:
        return [(x_wall_bottom, 0.0)] + [(x_wall, z) for z in levels[1:]]

    centre = [(0.5 * g.W, z) for z in levels]
    left = column(x1, 0.0)
    if half:
        corners, columns = [left, centre], [(n_x, r_x, True)]
        walls = [0]
    else:
        corners = [left, centre, column(x2, g.W)]
        columns = [(n_x, r_x, True), (n_x, r_x, False)]
        walls = [0, 2]
    boundary: dict[tuple[str, int, int], str] = {}
    for i in range(len(columns)):
        boundary["h", i, 0] = "outlet"
        boundary["h", i, last] = "top"
    for i in walls:
        boundary["v", i, 0] = "inclined_wall"
        for j in range(1, last):
            boundary["v", i, j] = "vertical_wall"
    for j in range(last):
        boundary["v", 1, j] = "symmetry" if half else "centre_line"
    return _domain(comm, lambda: _structured_patches(corners, columns, rows, boundary, names,
                                                     cell == "quadrilateral"),
                   g, half)


def build_bin_mesh(
    geometry: BinGeometry,
    *,
    half: bool = True,
    h: float = 0.01,
    grading_outlet: float = 1.0,
    cell: str = "quadrilateral",
    comm: MPI.Comm = MPI.COMM_WORLD,
) -> Domain:
    """Structured mesh of the flat-bottomed bin; the slot edges are mesh nodes.

    Args:
        geometry: the bin.
        half: mesh ``0 <= x <= W/2`` with a ``symmetry`` line.
        h: target spacing (m); columns are uniform inside the floor and inside the slot.
        grading_outlet: ratio of the row spacing at the top to that at the floor (>= 1).
        cell: ``"quadrilateral"`` or ``"triangle"``.
        comm: communicator the mesh is distributed on.
    """
    if not isinstance(geometry, BinGeometry):
        raise FemsegError("geometry", f"expected a BinGeometry, got {type(geometry).__name__}",
                          "BinGeometry")
    _check_mesh_options(h, grading_outlet, 1.0, cell)
    g = geometry
    x1, x2 = g.x_outlet
    breaks = [0.0, x1, 0.5 * g.W] if half else [0.0, x1, 0.5 * g.W, x2, g.W]
    corners = [[(x, 0.0), (x, g.H)] for x in breaks]
    columns = [(_even(math.ceil((b - a) / h)), 1.0, False) for a, b in zip(breaks, breaks[1:])]
    rows = [_graded_count(g.H, h, grading_outlet)]
    boundary: dict[tuple[str, int, int], str] = {}
    for i in range(len(columns)):
        on_slot = x1 - 1e-12 <= 0.5 * (breaks[i] + breaks[i + 1]) <= x2 + 1e-12
        boundary["h", i, 0] = "outlet" if on_slot else "floor"
        boundary["h", i, 1] = "top"
    boundary["v", 0, 0] = "vertical_wall"
    if half:
        boundary["v", 2, 0] = "symmetry"
    else:
        boundary["v", 4, 0] = "vertical_wall"
        boundary["v", 2, 0] = "centre_line"
    return _domain(comm, lambda: _structured_patches(corners, columns, rows, boundary, ["bin"],
                                                     cell == "quadrilateral"),
                   g, half)
