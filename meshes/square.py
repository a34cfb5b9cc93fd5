"""Unstructured gmsh rectangle with named sides (verification and benchmarks).

The rectangle ``[x0, x0 + length] x [z0, z0 + height]`` is meshed with gmsh's Frontal-Delaunay
algorithm at a target size ``h`` and optionally split ``refinements`` times by gmsh's uniform
refinement (each triangle into four), so a sequence of meshes with exactly halving cell sizes is
obtained from one unstructured base mesh — the setting of the manufactured-solution convergence
studies. The result is a :class:`~femseg.domain.Domain` with one region ``domain`` and the
boundaries ``bottom``, ``right``, ``top`` and ``left`` (use ``domain.boundaries["left"]`` or
``domain.boundary_ids("left")`` for a tag value); ``domain.attrs["h"]`` is the nominal cell size
after refinement.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import gmsh
from mpi4py import MPI

from femseg.domain import Domain, gmsh_domain
from femseg.errors import require_int, require_positive, require_range

__all__ = ["build_rectangle_mesh"]

_SIDES = ("bottom", "right", "top", "left")

# Cell sizes come from the corner points (gmsh's defaults, which domain.GMSH_OPTIONS switches off).
_OPTIONS = {"Mesh.MeshSizeFromPoints": 1, "Mesh.MeshSizeExtendFromBoundary": 1,
            "Mesh.Algorithm": 6}


def _build(x0: float, z0: float, length: float, height: float, h: float,
           refinements: int) -> None:
    geo = gmsh.model.geo
    corners = [(x0, z0), (x0 + length, z0), (x0 + length, z0 + height), (x0, z0 + height)]
    points = [geo.addPoint(x, z, 0.0, h) for x, z in corners]
    sides = [geo.addLine(points[k], points[(k + 1) % 4]) for k in range(4)]
    surface = geo.addPlaneSurface([geo.addCurveLoop(sides)])
    geo.synchronize()
    model = gmsh.model
    model.addPhysicalGroup(2, [surface], name="domain")
    for name, side in zip(_SIDES, sides, strict=True):
        model.addPhysicalGroup(1, [side], name=name)
    model.mesh.generate(2)
    for _ in range(refinements):
        model.mesh.refine()


def build_rectangle_mesh(
    *,
    length: float = 1.0,
    height: float = 1.0,
    h: float = 0.1,
    refinements: int = 0,
    origin: tuple[float, float] = (0.0, 0.0),
    comm: MPI.Comm = MPI.COMM_WORLD,
) -> Domain:
    """Mesh a rectangle with unstructured triangles and name its four sides.

    The gmsh model is built (and refined) on rank 0 only (:func:`~femseg.domain.gmsh_domain`).

    Args:
        length: side along x, > 0.
        height: side along z, > 0.
        h: target cell size of the base mesh, in ``(0, min(length, height)]``.
        refinements: number of uniform gmsh refinements (each halves h), in ``[0, 6]``.
        origin: lower-left corner ``(x0, z0)``.
        comm: communicator the mesh is distributed over.

    Returns:
        The domain: region ``domain``, boundaries ``bottom``/``right``/``top``/``left``,
        ``attrs = {"h": h / 2**refinements}``.

    Raises:
        FemsegError: naming ``length``, ``height``, ``h`` or ``refinements`` if out of range, or
            ``mesh`` (on every rank) if gmsh fails.
    """
    length = require_positive("length", length)
    height = require_positive("height", height)
    h = require_range("h", h, 0.0, min(length, height), lo_open=True)
    refinements = require_int("refinements", refinements, 0, 6)
    x0, z0 = (float(v) for v in origin)
    return gmsh_domain(lambda: _build(x0, z0, length, height, h, refinements), comm=comm,
                       model_name="rectangle", options=_OPTIONS,
                       attrs={"h": h / 2**refinements})
