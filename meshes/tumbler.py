"""Half-full circular tumbler mesh with a conforming flowing-layer interface (sec. 3.4, App. F).

The domain is the lower half of the unit disk (lengths scaled by ``R``, eq. 3.10). The bottom of
the flowing layer, ``z~ = -eps sqrt(1 - x~^2)`` (eq. F.3), is the lower half of an ellipse with
semi-axes 1 and ``eps``; it is built as two exact OCC ellipse arcs sharing their end points
``(+-1, 0)`` with the wall and the free surface, so mesh edges follow it and a velocity that jumps
across it (eqs. F.1-F.2) can live in a DG space without smearing.

At ``(+-1, 0)`` the ellipse touches the wall tangentially: the bed has a zero-angle cusp there.
A triangle with a vertex at the cusp and sides of length ``h`` along the wall and the ellipse has
an angle of about ``h (1/eps^2 - 1)/2`` radians at the cusp, so the smallest angle of the mesh is
set by the cusp and *decreases* with refinement (about 6 degrees for ``eps = 0.15``,
``h_layer = 0.005``); see :func:`min_angle`.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math

import gmsh
import numpy as np
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femseg.domain import Domain, gmsh_domain
from femseg.errors import require_range

__all__ = ["build_tumbler_mesh", "min_angle"]


def _build(eps: float, h_bed: float, h_layer: float) -> None:
    occ = gmsh.model.occ
    left = occ.addPoint(-1.0, 0.0, 0.0)
    right = occ.addPoint(1.0, 0.0, 0.0)
    centre = occ.addPoint(0.0, 0.0, 0.0)
    bottom = occ.addPoint(0.0, -1.0, 0.0)
    layer_tip = occ.addPoint(0.0, -eps, 0.0)

    surface = occ.addLine(left, right)
    wall = [occ.addCircleArc(right, centre, bottom), occ.addCircleArc(bottom, centre, left)]
    interface = [
        occ.addEllipseArc(right, centre, right, layer_tip),
        occ.addEllipseArc(layer_tip, centre, right, left),
    ]
    layer_loop = occ.addCurveLoop([surface, *interface])
    bed_loop = occ.addCurveLoop([-interface[1], -interface[0], *wall])
    layer = occ.addPlaneSurface([layer_loop])
    bed = occ.addPlaneSurface([bed_loop])
    occ.remove([(0, centre)])
    occ.synchronize()

    model = gmsh.model
    model.addPhysicalGroup(2, [layer], name="layer")
    model.addPhysicalGroup(2, [bed], name="bed")
    model.addPhysicalGroup(1, [surface], name="free_surface")
    model.addPhysicalGroup(1, wall, name="wall")
    model.addPhysicalGroup(1, interface, name="layer_bottom")

    fields = model.mesh.field
    distance = fields.add("Distance")
    fields.setNumbers(distance, "CurvesList", interface)
    fields.setNumber(distance, "Sampling", 400)
    grading = fields.add("Threshold")
    fields.setNumber(grading, "InField", distance)
    fields.setNumber(grading, "SizeMin", h_layer)
    fields.setNumber(grading, "SizeMax", h_bed)
    fields.setNumber(grading, "DistMin", 0.0)
    fields.setNumber(grading, "DistMax", 5.0 * h_bed)
    in_layer = fields.add("Constant")
    fields.setNumbers(in_layer, "SurfacesList", [layer])
    fields.setNumber(in_layer, "VIn", h_layer)
    fields.setNumber(in_layer, "VOut", h_bed)
    fields.setNumber(in_layer, "IncludeBoundary", 1)
    size = fields.add("Min")
    fields.setNumbers(size, "FieldsList", [grading, in_layer])
    fields.setAsBackgroundMesh(size)
    model.mesh.generate(2)


def build_tumbler_mesh(
    *,
    eps: float = 0.15,
    h_bed: float = 0.02,
    h_layer: float = 0.005,
    comm: MPI.Comm = MPI.COMM_WORLD,
) -> Domain:
    """Mesh the unit lower half disk with the flowing layer as a tagged, conforming region.

    The gmsh model is built on rank 0 only (:func:`~femseg.domain.gmsh_domain`: a gmsh failure
    is raised on every rank).

    Args:
        eps: layer thickness ratio ``delta0/R`` in ``(0, 1)``.
        h_bed: target cell size far from the layer, in ``[h_layer, 0.5]``.
        h_layer: target cell size in the layer and along its bottom, in ``(0, eps]``.
        comm: communicator the mesh is distributed over.

    Returns:
        The domain: regions ``layer`` and ``bed``, boundaries ``free_surface`` (``z~ = 0``) and
        ``wall`` (the arc), interface ``layer_bottom`` (``z~ = -eps sqrt(1 - x~^2)``, interior
        facets); ``attrs = {"eps": eps, "h_layer": h_layer, "h_bed": h_bed}``.

    Raises:
        FemsegError: naming ``eps``, ``h_layer`` or ``h_bed`` if out of range (before gmsh is
            touched), or ``mesh`` if gmsh fails.
    """
    eps = require_range("eps", eps, 0.0, 1.0, lo_open=True, hi_open=True)
    h_layer = require_range("h_layer", h_layer, 0.0, eps, lo_open=True)
    h_bed = require_range("h_bed", h_bed, h_layer, 0.5)
    return gmsh_domain(lambda: _build(eps, h_bed, h_layer), comm=comm, model_name="tumbler",
                       attrs={"eps": eps, "h_layer": h_layer, "h_bed": h_bed})


def min_angle(mesh: dmesh.Mesh) -> float:
    """Smallest interior angle, in degrees, over the triangles of ``mesh`` (all ranks).

    Args:
        mesh: a mesh of affine triangles.
    """
    num_owned = mesh.topology.index_map(mesh.topology.dim).size_local
    nodes = mesh.geometry.dofmaps[0][:num_owned]
    corners = mesh.geometry.x[nodes][:, :, :2]
    smallest = math.inf
    for i in range(3):
        a = corners[:, (i + 1) % 3] - corners[:, i]
        b = corners[:, (i + 2) % 3] - corners[:, i]
        cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        if cos.size:
            smallest = min(smallest, float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).min()))
    return mesh.comm.allreduce(smallest, op=MPI.MIN)
