"""The material region of a discharging half hopper: layer band over bulk (ch. 5, fig. 5.3).

At a low point ``z_c`` of the V-shaped surface (:class:`femseg.kinematics.discharge.
DischargeGeometry`), the material fills the left half hopper below the surface. It is meshed by
gmsh (rank 0) as two regions that share the interface:

* ``layer`` — the band between the surface and the parallel line ``delta`` (normal distance)
  below it, from the wall to the symmetry line;
* ``bulk`` — the rest, down to the outlet.

Boundaries: ``free_surface``, ``vertical_wall`` and ``inclined_wall`` (the wall kink at
``(0, H_c)`` is a mesh node whenever it lies on the material's boundary), ``outlet`` (``z = 0``,
``(W - W_o)/2 <= x <= W/2``), ``symmetry`` (``x = W/2``); interface ``layer_bottom``. Sizes:
``h_layer`` in the layer, growing linearly from the layer bottom to ``h_bulk`` over
``grading * h_bulk``, and ``h_centre`` in a band along the symmetry line (where the large
particles collected at the V's low point descend to the outlet). Every boundary piece is a straight segment, so a mesh moved with sliding
walls (:mod:`femseg.motion`) keeps the exact polygon. The same builder rebuilds the mesh when the
discharge remeshes (``generation`` counts the rebuilds).

Lengths in m (SI), like the discharge kinematics.

Passing the wall kink. The kink is a fixed node while it is on the boundary, so the two moving
corners of the layer cannot slide through it; the discharge remeshes around it:

* the layer bottom's wall end (an interface node, anywhere on the wall without changing the
  material polygon) skips a window of ``kink_gap`` on either side of the kink: while its exact
  position is inside the window it is placed ``kink_gap`` down the inclined wall
  (:func:`interface_wall_node`); the run remeshes when it enters the window;
* the surface's corner (on the exterior boundary, so it must stay exact) is merged with the kink
  when it is closer than ``snap`` (a step ending just before the switch remeshes there).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import itertools
import math

import gmsh
from mpi4py import MPI

from femseg.domain import Domain, gmsh_domain
from femseg.errors import require_positive, require_range
from femseg.kinematics.discharge import DischargeGeometry

__all__ = ["build_material_domain", "interface_wall_node", "kink_window", "material_outline"]

Point = tuple[float, float]


def _close(a: Point, b: Point, tol: float) -> bool:
    return abs(a[0] - b[0]) <= tol and abs(a[1] - b[1]) <= tol


def kink_window(geometry: DischargeGeometry, gap: float) -> tuple[float, float]:
    """Low points ``(z_lo, z_hi)`` between which the layer bottom's wall end is within ``gap``
    of the kink (``gap`` below it on the inclined wall, ``gap`` above it on the vertical wall)."""
    g = geometry
    beta = g.hopper.beta
    x, z = gap * math.cos(beta), g.hopper.H_c - gap * math.sin(beta)
    z_lo = z - (g.half_width - x) * g.tan_eta + g.interface_drop
    z_hi = g.z_switch + g.interface_drop + gap
    return z_lo, z_hi


def interface_wall_node(geometry: DischargeGeometry, z_c: float, gap: float, *,
                        closed: bool = True) -> Point:
    """Mesh position of the layer bottom's wall end at low point ``z_c``.

    The exact point (:meth:`DischargeGeometry.interface_wall_point`), except inside the
    :func:`kink_window` (upper end included if ``closed``, as the builder does at the window's
    entry; excluded for the motion up to it), where it is ``gap`` down the inclined wall.
    """
    z_lo, z_hi = kink_window(geometry, gap)
    tol = 1e-9 * geometry.hopper.W
    inside = z_lo < z_c <= z_hi + tol if closed else z_lo < z_c < z_hi - tol
    if gap > 0.0 and inside:
        beta = geometry.hopper.beta
        return gap * math.cos(beta), geometry.hopper.H_c - gap * math.sin(beta)
    return geometry.interface_wall_point(z_c)


def material_outline(geometry: DischargeGeometry, z_c: float, *, kink_gap: float = 0.0,
                     snap: float | None = None) -> dict[str, list[list[Point]]]:
    """The straight pieces of the material's boundary and interface at low point ``z_c``.

    Args:
        geometry: the discharging hopper.
        z_c: low point of the V.
        kink_gap: window of the layer bottom's wall end around the kink (module docstring).
        snap: distance below which the surface's corner is merged with the kink (default
            ``1e-7 W``).

    Returns:
        name -> list of polylines (each a list of points); names ``outlet``, ``symmetry_bulk``,
        ``symmetry_layer``, ``layer_bottom``, ``free_surface``, ``wall_bulk`` and ``wall_layer``
        (the wall from the outlet up to the layer bottom, and on up to the surface; each a
        polyline through the kink where it passes it).

    Raises:
        FemsegError: ``z_c`` if the layer bottom is not above the outlet, or the surface above
            the fill's initial position.
    """
    g = geometry
    snap = 1e-7 * g.hopper.W if snap is None else snap
    require_range("z_c", z_c, g.z_end, g.z_c0 + snap, lo_open=True, units="m")
    W2, kink = g.half_width, g.kink
    z_i = z_c - g.interface_drop
    corner = g.corner(z_c)
    p_i = interface_wall_node(g, z_c, kink_gap)
    if _close(corner, kink, snap):
        corner = kink
    wall: list[Point] = [(g.x1, 0.0)]
    if corner[1] > kink[1] and corner != kink:
        wall.append(kink)
    wall.append(corner)
    # split the wall polyline at the layer bottom's wall end
    if p_i in wall:
        k = wall.index(p_i)
        lower, upper = wall[: k + 1], wall[k:]
    else:
        k = 1 if len(wall) == 3 and p_i[1] > kink[1] else 0
        lower, upper = wall[: k + 1] + [p_i], [p_i] + wall[k + 1:]
    return {
        "outlet": [[(g.x1, 0.0), (W2, 0.0)]],
        "symmetry_bulk": [[(W2, 0.0), (W2, z_i)]],
        "layer_bottom": [[(W2, z_i), p_i]],
        "symmetry_layer": [[(W2, z_i), (W2, z_c)]],
        "free_surface": [[(W2, z_c), corner]],
        "wall_bulk": [lower],
        "wall_layer": [upper],
    }


def build_material_domain(geometry: DischargeGeometry, z_c: float, *, h_layer: float,
                          h_bulk: float, grading: float = 3.0, h_centre: float | None = None,
                          centre_width: float | None = None, kink_gap: float | None = None,
                          snap: float | None = None,
                          comm: MPI.Comm = MPI.COMM_WORLD, generation: int = 0) -> Domain:
    """Mesh of the material region at low point ``z_c`` (see the module docstring).

    Args:
        geometry: the discharging hopper.
        z_c: low point of the V (m), ``z_end < z_c <= z_c0``.
        h_layer: cell size in the layer (m), at most ``delta/2``.
        h_bulk: cell size in the bulk far from the layer (m), ``>= h_layer``.
        grading: the size grows from ``h_layer`` to ``h_bulk`` over ``grading * h_bulk`` below
            the layer bottom (and from ``h_centre`` beside the centre band).
        h_centre: cell size within ``centre_width`` of the symmetry line (m, default
            ``h_layer``): the band below the V's low point where the segregated material
            descends to the outlet.
        centre_width: half-width of that band (m, default ``delta``).
        kink_gap: window of the layer bottom's wall end around the kink (m, default
            ``h_layer/4``; module docstring).
        snap: distance below which the surface's corner is merged with the wall kink (m).
        comm: communicator the mesh is distributed over.
        generation: 0 for the initial mesh, +1 for every remesh.

    Returns:
        The :class:`~femseg.domain.Domain` (``geometry`` = the :class:`DischargeGeometry`,
        ``attrs`` = ``z_c``, ``h_layer``, ``h_bulk``, ``grading``).

    Raises:
        FemsegError: naming ``h_layer``, ``h_bulk``, ``grading`` or ``z_c`` when out of range.
    """
    g = geometry
    require_range("h_layer", h_layer, 0.0, 0.5 * g.delta, lo_open=True, units="m")
    require_range("h_bulk", h_bulk, h_layer, 0.5 * g.half_width, units="m")
    require_positive("grading", grading)
    h_centre = h_layer if h_centre is None else h_centre
    centre_width = g.delta if centre_width is None else centre_width
    require_range("h_centre", h_centre, 0.0, h_bulk, lo_open=True, units="m")
    require_range("centre_width", centre_width, 0.0, g.half_width, units="m")
    kink_gap = 0.25 * h_layer if kink_gap is None else kink_gap
    require_range("kink_gap", kink_gap, 0.0, h_layer, units="m")
    outline = material_outline(g, z_c, kink_gap=kink_gap, snap=snap)

    def build() -> None:
        geo = gmsh.model.geo
        points: dict[Point, int] = {}

        def point(p: Point) -> int:
            if p not in points:
                points[p] = geo.addPoint(p[0], p[1], 0.0)
            return points[p]

        lines: dict[str, list[int]] = {}
        for name, polylines in outline.items():
            for poly in polylines:
                for a, b in itertools.pairwise(poly):
                    lines.setdefault(name, []).append(geo.addLine(point(a), point(b)))
        # loops: bulk = outlet, symmetry up, interface to the wall, wall down (reversed)
        bulk_loop = geo.addCurveLoop(lines["outlet"] + lines["symmetry_bulk"]
                                     + lines["layer_bottom"]
                                     + [-c for c in reversed(lines["wall_bulk"])])
        layer_loop = geo.addCurveLoop([-c for c in lines["layer_bottom"]]
                                      + lines["symmetry_layer"] + lines["free_surface"]
                                      + [-c for c in reversed(lines["wall_layer"])])
        bulk = geo.addPlaneSurface([bulk_loop])
        layer = geo.addPlaneSurface([layer_loop])
        geo.synchronize()
        walls: dict[str, list[int]] = {}
        for name in ("wall_bulk", "wall_layer"):
            for poly in outline[name]:
                for (a, b), line in zip(itertools.pairwise(poly), lines[name], strict=True):
                    kind = "vertical_wall" if max(abs(a[0]), abs(b[0])) <= 1e-12 else \
                        "inclined_wall"
                    walls.setdefault(kind, []).append(line)
        groups = {"free_surface": lines["free_surface"], "outlet": lines["outlet"],
                  "symmetry": lines["symmetry_bulk"] + lines["symmetry_layer"],
                  "layer_bottom": lines["layer_bottom"], **walls}
        gmsh.model.addPhysicalGroup(2, [layer], name="layer")
        gmsh.model.addPhysicalGroup(2, [bulk], name="bulk")
        for name, tags in groups.items():
            gmsh.model.addPhysicalGroup(1, tags, name=name)
        field = gmsh.model.mesh.field
        dist = field.add("Distance")
        field.setNumbers(dist, "CurvesList", lines["layer_bottom"])
        field.setNumber(dist, "Sampling", 200)
        ramp = field.add("Threshold")
        field.setNumber(ramp, "InField", dist)
        field.setNumber(ramp, "SizeMin", h_layer)
        field.setNumber(ramp, "SizeMax", h_bulk)
        field.setNumber(ramp, "DistMin", 0.0)
        field.setNumber(ramp, "DistMax", grading * h_bulk)
        fine = field.add("Constant")
        field.setNumber(fine, "VIn", h_layer)
        field.setNumber(fine, "VOut", 1e22)
        field.setNumbers(fine, "SurfacesList", [layer])
        field.setNumber(fine, "IncludeBoundary", 1)
        centre = field.add("Distance")
        field.setNumbers(centre, "CurvesList", lines["symmetry_bulk"])
        field.setNumber(centre, "Sampling", 200)
        band = field.add("Threshold")
        field.setNumber(band, "InField", centre)
        field.setNumber(band, "SizeMin", h_centre)
        field.setNumber(band, "SizeMax", h_bulk)
        field.setNumber(band, "DistMin", centre_width)
        field.setNumber(band, "DistMax", centre_width + grading * h_bulk)
        both = field.add("Min")
        field.setNumbers(both, "FieldsList", [ramp, fine, band])
        field.setAsBackgroundMesh(both)
        gmsh.model.mesh.generate(2)

    options = {"Mesh.Algorithm": 6, "Mesh.MeshSizeMax": h_bulk, "Mesh.MeshSizeMin": 0.0}
    return gmsh_domain(build, comm=comm, model_name="femseg_hopper_material", options=options,
                       geometry=g, attrs={"z_c": float(z_c), "h_layer": float(h_layer),
                                          "h_bulk": float(h_bulk), "grading": float(grading),
                                          "h_centre": float(h_centre),
                                          "centre_width": float(centre_width),
                                          "kink_gap": float(kink_gap)},
                       generation=generation)

