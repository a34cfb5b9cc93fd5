"""Unstructured gmsh rectangle with named boundary facet tags (verification and benchmarks).

The rectangle ``[x0, x0 + length] x [z0, z0 + height]`` is meshed with gmsh's Frontal-Delaunay
algorithm at a target size ``h`` and optionally split ``refinements`` times by gmsh's uniform
refinement (each triangle into four), so a sequence of meshes with exactly halving cell sizes is
obtained from one unstructured base mesh — the setting of the manufactured-solution convergence
studies. The four sides carry the facet tags of :data:`FACET_MARKERS`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import gmsh
import numpy as np
from dolfinx import mesh as dmesh
from dolfinx.io import gmsh as gmshio
from mpi4py import MPI

from femseg.errors import require_int, require_positive, require_range

__all__ = ["FACET_MARKERS", "RectangleMesh", "build_rectangle_mesh"]

FACET_MARKERS: dict[str, int] = {"bottom": 1, "right": 2, "top": 3, "left": 4}


@dataclass(frozen=True, slots=True, kw_only=True)
class RectangleMesh:
    """A rectangle mesh and its named boundary tags.

    Attributes:
        mesh: the dolfinx triangle mesh.
        facet_tags: ``bottom`` (1), ``right`` (2), ``top`` (3) and ``left`` (4) sides.
        h: nominal cell size after refinement (``h_base / 2**refinements``).
        facet_markers: name -> facet tag.
    """

    mesh: dmesh.Mesh
    facet_tags: dmesh.MeshTags
    h: float
    facet_markers: dict[str, int] = field(default_factory=lambda: dict(FACET_MARKERS))

    def facets(self, name: str) -> np.ndarray:
        """Local facet indices of the side ``name`` (``bottom``, ``right``, ``top``, ``left``)."""
        return self.facet_tags.find(self.facet_markers[name])


def _build_geometry(x0: float, z0: float, length: float, height: float, h: float) -> None:
    geo = gmsh.model.geo
    corners = [(x0, z0), (x0 + length, z0), (x0 + length, z0 + height), (x0, z0 + height)]
    points = [geo.addPoint(x, z, 0.0, h) for x, z in corners]
    sides = [geo.addLine(points[k], points[(k + 1) % 4]) for k in range(4)]
    surface = geo.addPlaneSurface([geo.addCurveLoop(sides)])
    geo.synchronize()
    model = gmsh.model
    model.addPhysicalGroup(2, [surface], 1, name="domain")
    for name, side in zip(("bottom", "right", "top", "left"), sides, strict=True):
        model.addPhysicalGroup(1, [side], FACET_MARKERS[name], name=name)
    gmsh.option.setNumber("Mesh.Algorithm", 6)
    model.mesh.generate(2)


def build_rectangle_mesh(
    *,
    length: float = 1.0,
    height: float = 1.0,
    h: float = 0.1,
    refinements: int = 0,
    origin: tuple[float, float] = (0.0, 0.0),
    comm: MPI.Comm = MPI.COMM_WORLD,
) -> RectangleMesh:
    """Mesh a rectangle with unstructured triangles and tag its four sides.

    The gmsh model is built (and refined) on rank 0 only and distributed by ``model_to_mesh``.

    Args:
        length: side along x, > 0.
        height: side along z, > 0.
        h: target cell size of the base mesh, in ``(0, min(length, height)]``.
        refinements: number of uniform gmsh refinements (each halves h), in ``[0, 6]``.
        origin: lower-left corner ``(x0, z0)``.
        comm: communicator the mesh is distributed over.

    Returns:
        The mesh with facet tags ``bottom``/``right``/``top``/``left``.
    """
    length = require_positive("length", length)
    height = require_positive("height", height)
    h = require_range("h", h, 0.0, min(length, height), lo_open=True)
    refinements = require_int("refinements", refinements, 0, 6)
    x0, z0 = (float(v) for v in origin)

    started_gmsh = False
    if comm.rank == 0:
        started_gmsh = not gmsh.isInitialized()
        if started_gmsh:
            gmsh.initialize(interruptible=False)
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("rectangle")
        _build_geometry(x0, z0, length, height, h)
        for _ in range(refinements):
            gmsh.model.mesh.refine()
    try:
        data = gmshio.model_to_mesh(gmsh.model, comm, 0, gdim=2)
    finally:
        if comm.rank == 0:
            gmsh.model.remove()
            if started_gmsh:
                gmsh.finalize()
    data.mesh.topology.create_connectivity(1, 2)
    return RectangleMesh(mesh=data.mesh, facet_tags=data.facet_tags, h=h / 2**refinements)
