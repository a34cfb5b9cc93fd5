"""Structured mesh of a heap's flowing layer over a band of its deposited bed (figs. 4.6-4.7).

Coordinates along (x) and normal (z) to the mean heap slope, x in [0, W] from the feed to the end
wall, the free surface at z = h0: the flowing layer h0 - delta <= z <= h0 over a bed band
h0 - delta - b <= z <= h0 - delta. Both are transfinite gmsh surfaces sharing the layer-bottom
line, so the mesh conforms to the layer-bed interface: ``nx`` columns of cells of width W/nx,
``n_layer`` rows across the layer (optionally clustered towards its surface and bottom) and
``n_bed`` across the band, every quadrilateral split into two triangles (alternating
diagonals). Built on rank 0 (:func:`femseg.domain.gmsh_domain`).

Named parts (:class:`~femseg.domain.Domain`): regions ``layer``, ``bed``; boundaries ``surface``,
``inlet_layer`` and ``inlet_bed`` (x = 0), ``end_layer`` and ``end_bed`` (x = W), ``bottom``;
interface ``layer_bottom``. The wedge scene moves the nodes vertically only (each column keeps its
x, the layer keeps its thickness), so :class:`WedgeGeometry` also classifies the nodes of a built
mesh by column and by their fraction of the layer or of the band (:meth:`WedgeGeometry.nodes`).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

from dataclasses import dataclass

import gmsh
import numpy as np
from mpi4py import MPI

from femseg.domain import Domain, gmsh_domain
from femseg.errors import require_int, require_positive

__all__ = ["WedgeGeometry", "WedgeNodes", "build_wedge_mesh"]


@dataclass(frozen=True, slots=True, kw_only=True)
class WedgeNodes:
    """Classification of the local geometry nodes of a wedge mesh as built.

    Attributes:
        column: column index 0..nx of every node (x = column W/nx).
        in_layer: True for nodes of the layer (the layer bottom included).
        fraction: depth below the surface in units of delta (layer nodes, 0..1), or height above
            the band bottom in units of the band thickness (bed nodes, 0..1).
    """

    column: np.ndarray
    in_layer: np.ndarray
    fraction: np.ndarray


@dataclass(frozen=True, slots=True, kw_only=True)
class WedgeGeometry:
    """Dimensions and cell counts of the wedge mesh (lengths in any consistent unit, mm here).

    Attributes:
        W: heap width (x extent).
        delta: flowing layer thickness.
        bed: thickness of the bed band below the layer.
        nx, n_layer, n_bed: cells along x, across the layer and across the band.
        h0: initial surface height.
        bump: gmsh "Bump" coefficient of the layer's vertical lines (< 1 clusters the rows
            towards the surface and the layer bottom, where the segregation boundary layers
            are; None: uniform rows).
        bed_ratio: geometric growth of the band's rows away from the layer bottom (1: uniform),
            so the band's first rows match the fine bottom rows of the layer where the freshly
            deposited (sharp) material enters the bed.
    """

    W: float
    delta: float
    bed: float
    nx: int
    n_layer: int
    n_bed: int
    h0: float = 0.0
    bump: float | None = None
    bed_ratio: float = 1.0

    def __post_init__(self) -> None:
        require_positive("heap.W", self.W)
        require_positive("wedge.delta", self.delta)
        require_positive("wedge.bed_depth", self.bed)
        require_int("wedge.nx", self.nx, 1)
        require_int("wedge.n_layer", self.n_layer, 1)
        require_int("wedge.n_bed", self.n_bed, 1)
        require_positive("wedge.bed_ratio", self.bed_ratio)

    @property
    def z_bottom(self) -> float:
        """Height of the band's (fixed) bottom."""
        return self.h0 - self.delta - self.bed

    @property
    def x_columns(self) -> np.ndarray:
        """The nx + 1 column positions."""
        return np.linspace(0.0, self.W, self.nx + 1)

    def nodes(self, x: np.ndarray) -> WedgeNodes:
        """Classify node positions ``x`` (n, >= 2) of the mesh *as built* (surface at h0)."""
        col = np.rint(x[:, 0] / self.W * self.nx).astype(np.int64)
        depth = (self.h0 - x[:, 1]) / self.delta
        tol = 1e-9
        in_layer = depth <= 1.0 + tol
        fraction = np.where(in_layer, np.clip(depth, 0.0, 1.0),
                            np.clip((x[:, 1] - self.z_bottom) / self.bed, 0.0, 1.0))
        return WedgeNodes(column=col, in_layer=in_layer, fraction=fraction)

    def positions(self, nodes: WedgeNodes, h: np.ndarray) -> np.ndarray:
        """Node z for the surface heights ``h`` (per column): the layer rigid under the surface,
        the band stretched linearly between its fixed bottom and the layer bottom."""
        top = h[nodes.column]
        bed_top = top - self.delta
        return np.where(nodes.in_layer, top - self.delta * nodes.fraction,
                        self.z_bottom + nodes.fraction * (bed_top - self.z_bottom))


def build_wedge_mesh(geometry: WedgeGeometry, *, comm: MPI.Comm = MPI.COMM_WORLD,
                     generation: int = 0) -> Domain:
    """Mesh the layer and bed band of ``geometry`` (see the module docstring)."""
    g = geometry

    def build() -> None:
        geo = gmsh.model.geo
        zb, zi, zs = g.z_bottom, g.h0 - g.delta, g.h0
        p = [geo.addPoint(x, z, 0.0) for x, z in ((0.0, zb), (g.W, zb), (g.W, zi), (0.0, zi),
                                                  (g.W, zs), (0.0, zs))]
        bottom = geo.addLine(p[0], p[1])
        end_bed = geo.addLine(p[1], p[2])
        interface = geo.addLine(p[2], p[3])
        inlet_bed = geo.addLine(p[3], p[0])
        end_layer = geo.addLine(p[2], p[4])
        surface = geo.addLine(p[4], p[5])
        inlet_layer = geo.addLine(p[5], p[3])
        bed = geo.addPlaneSurface([geo.addCurveLoop([bottom, end_bed, interface, inlet_bed])])
        layer = geo.addPlaneSurface([geo.addCurveLoop([-interface, end_layer, surface,
                                                       inlet_layer])])
        for line in (bottom, interface, surface):
            geo.mesh.setTransfiniteCurve(line, g.nx + 1)
        # end_bed runs bottom -> interface, inlet_bed interface -> bottom
        geo.mesh.setTransfiniteCurve(end_bed, g.n_bed + 1, "Progression", 1.0 / g.bed_ratio)
        geo.mesh.setTransfiniteCurve(inlet_bed, g.n_bed + 1, "Progression", g.bed_ratio)
        for line in (end_layer, inlet_layer):
            if g.bump is None:
                geo.mesh.setTransfiniteCurve(line, g.n_layer + 1)
            else:
                geo.mesh.setTransfiniteCurve(line, g.n_layer + 1, "Bump", g.bump)
        geo.mesh.setTransfiniteSurface(bed, "Alternate", [p[0], p[1], p[2], p[3]])
        geo.mesh.setTransfiniteSurface(layer, "Alternate", [p[3], p[2], p[4], p[5]])
        geo.synchronize()
        model = gmsh.model
        model.addPhysicalGroup(2, [layer], 1, name="layer")
        model.addPhysicalGroup(2, [bed], 2, name="bed")
        for tag, (name, line) in enumerate((("surface", surface), ("inlet_layer", inlet_layer),
                                            ("inlet_bed", inlet_bed), ("end_layer", end_layer),
                                            ("end_bed", end_bed), ("bottom", bottom),
                                            ("layer_bottom", interface)), start=1):
            model.addPhysicalGroup(1, [line], tag, name=name)
        model.mesh.generate(2)

    return gmsh_domain(build, comm=comm, model_name="wedge", geometry=geometry,
                       generation=generation)
