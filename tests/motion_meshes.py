"""Small gmsh domains for the mesh-motion and remeshing tests (helper module, not a test file)."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math

import gmsh
import numpy as np
from mpi4py import MPI

from femseg.domain import Domain, gmsh_domain
from femseg.motion import Sliding

BETA = math.radians(65.0)
"""Inclination of the trapezoid's walls from the horizontal (the seed's hopper, fig. 5.1)."""
X0 = 0.3
"""Half the difference of the trapezoid's top (width 1) and outlet (width 1 - 2 X0) widths."""
HEIGHT = X0 * math.tan(BETA)

LEFT_WALL = Sliding((X0, 0.0), (-math.cos(BETA), math.sin(BETA)))
RIGHT_WALL = Sliding((1.0 - X0, 0.0), (math.cos(BETA), math.sin(BETA)))


def wall_x(wall: Sliding, z: float) -> float:
    """``x`` where a wall line reaches height ``z``."""
    return wall.point[0] + wall.direction[0] * (z - wall.point[1]) / wall.direction[1]


def trapezoid_area(top: float) -> float:
    """Exact area of the converging section cut at height ``top``."""
    outlet = 1.0 - 2.0 * X0
    return 0.5 * (outlet + (wall_x(RIGHT_WALL, top) - wall_x(LEFT_WALL, top))) * top


def _polygon(points, names, h: float, algorithm: int = 6) -> None:
    """A plane polygon with one physical group per side name (equal names share a group)."""
    geo = gmsh.model.geo
    tags = [geo.addPoint(x, z, 0.0) for x, z in points]
    lines = [geo.addLine(tags[k], tags[(k + 1) % len(tags)]) for k in range(len(tags))]
    surface = geo.addPlaneSurface([geo.addCurveLoop(lines)])
    geo.synchronize()
    gmsh.model.addPhysicalGroup(2, [surface], 1, name="material")
    groups: dict[str, list[int]] = {}
    for name, line in zip(names, lines, strict=True):
        groups.setdefault(name, []).append(line)
    for tag, (name, group) in enumerate(groups.items(), start=1):
        gmsh.model.addPhysicalGroup(1, group, tag, name=name)
    gmsh.option.setNumber("Mesh.MeshSizeMax", h)
    gmsh.option.setNumber("Mesh.Algorithm", algorithm)
    gmsh.model.mesh.generate(2)


def trapezoid(comm: MPI.Comm, h: float = 0.08, *, top: float = HEIGHT) -> Domain:
    """A hopper's converging section: outlet at z = 0, walls at 65 deg, top at height ``top``."""
    points = [(X0, 0.0), (1.0 - X0, 0.0), (wall_x(RIGHT_WALL, top), top),
              (wall_x(LEFT_WALL, top), top)]
    return gmsh_domain(lambda: _polygon(points, ["outlet", "right_wall", "top", "left_wall"], h),
                       comm=comm)


def pentagon(comm: MPI.Comm, h: float, algorithm: int) -> Domain:
    """A convex pentagon (a box with one corner cut), meshed by gmsh ``algorithm``."""
    points = [(0.0, 0.0), (1.0, 0.0), (1.0, 0.4), (0.6, 0.7), (0.0, 0.7)]
    return gmsh_domain(lambda: _polygon(points, ["wall"] * 5, h, algorithm), comm=comm)


def disk(comm: MPI.Comm, h: float) -> Domain:
    """The unit disk (its polygonal meshes differ, so new boundary nodes lie outside old cells)."""
    def build() -> None:
        surface = gmsh.model.occ.addDisk(0.0, 0.0, 0.0, 1.0, 1.0)
        gmsh.model.occ.synchronize()
        gmsh.model.addPhysicalGroup(2, [surface], 1, name="material")
        curves = [c for _, c in gmsh.model.getBoundary([(2, surface)], oriented=False)]
        gmsh.model.addPhysicalGroup(1, curves, 2, name="rim")
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        gmsh.model.mesh.generate(2)

    return gmsh_domain(build, comm=comm)


def two_layers(comm: MPI.Comm, h: float = 0.1) -> Domain:
    """Unit square: ``bulk`` below z = 0.6, ``layer`` above, interface ``layer_bottom``."""
    def build() -> None:
        occ = gmsh.model.occ
        lower = occ.addRectangle(0.0, 0.0, 0.0, 1.0, 0.6)
        upper = occ.addRectangle(0.0, 0.6, 0.0, 1.0, 0.4)
        occ.fragment([(2, lower)], [(2, upper)])
        occ.synchronize()
        surfaces = sorted(gmsh.model.getEntities(2), key=lambda e: occ.getCenterOfMass(*e)[1])
        gmsh.model.addPhysicalGroup(2, [surfaces[0][1]], 1, name="bulk")
        gmsh.model.addPhysicalGroup(2, [surfaces[1][1]], 2, name="layer")
        interface, outer = [], []
        for dim, curve in gmsh.model.getEntities(1):
            x, z, _ = occ.getCenterOfMass(dim, curve)
            (interface if abs(z - 0.6) < 1e-9 and 0.0 < x < 1.0 else outer).append(curve)
        gmsh.model.addPhysicalGroup(1, interface, 7, name="layer_bottom")
        gmsh.model.addPhysicalGroup(1, outer, 8, name="outer")
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        gmsh.model.mesh.generate(2)

    return gmsh_domain(build, comm=comm)


def global_max(comm: MPI.Comm, values: np.ndarray) -> float:
    """Max over all ranks of ``|values|`` (0 for empty arrays)."""
    return comm.allreduce(float(np.abs(values).max(initial=0.0)), op=MPI.MAX)


def move(domain: Domain, positions: np.ndarray) -> None:
    """Place the mesh nodes at ``positions`` (what AleGeometry does at the end of a step)."""
    domain.mesh.geometry.x[:, :2] = positions
