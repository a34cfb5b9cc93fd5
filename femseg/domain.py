"""Domains: a mesh with named regions, boundaries and interfaces (DESIGN.md, "Domain").

Every mesh builder of femseg returns a :class:`Domain`: the DOLFINx mesh, its cell and facet
tags, and the *names* of the tagged parts, so scene code never hard-codes a tag id:

* ``regions`` — cell tags (``layer``, ``bulk``, ``bed``, ...);
* ``boundaries`` — exterior facet tags (``outlet``, ``wall``, ``free_surface``, ...);
* ``interfaces`` — interior facet tags between two regions (``layer_bottom``).

Measures come with an explicit quadrature degree (ENVIRONMENT.md: UFL's estimated degree made one
SUPG assembly 50x slower), e.g. ``domain.dx(degree=2)``, ``domain.ds(degree=2)(ids)``.

Two constructors cover every builder:

* :func:`gmsh_domain` runs a gmsh model builder on rank 0 only, distributes the mesh with
  ``model_to_mesh`` on all ranks (ghost mode ``shared_facet``, so interface integrals ``dS``
  work in parallel, as for DOLFINx's own ``create_rectangle``) and names the parts from gmsh's
  physical groups. A failure inside
  the builder on rank 0 is broadcast, so every rank raises the same :class:`FemsegError` instead of
  waiting in a collective call;
* :func:`native_domain` wraps a DOLFINx mesh (``create_interval``/``create_rectangle``) and tags
  its exterior facets by midpoint predicates with :func:`tag_facets` (one tagger for all scenes).

``generation`` counts rebuilds: 0 is the mesh built from the configuration, each remesh returns a
new domain with ``generation + 1`` (checkpoints record it).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import ufl
from dolfinx import fem, graph
from dolfinx import mesh as dmesh
from dolfinx.io import gmsh as gmshio
from mpi4py import MPI

from femseg.errors import FemsegError, require_int

__all__ = [
    "GMSH_OPTIONS",
    "Domain",
    "gmsh_domain",
    "native_domain",
    "interval_domain",
    "rectangle_domain",
    "tag_facets",
]

GMSH_OPTIONS: dict[str, float] = {
    "General.Terminal": 0,
    "Mesh.MeshSizeFromPoints": 0,
    "Mesh.MeshSizeFromCurvature": 0,
    "Mesh.MeshSizeExtendFromBoundary": 0,
}
"""gmsh options set by :func:`gmsh_domain` (and restored afterwards); builders may override."""

FacetRule = Callable[[np.ndarray], np.ndarray]
"""Predicate on facet midpoints ``x`` of shape ``(3, n)`` returning a boolean array ``(n,)``."""


@dataclass(slots=True, kw_only=True, eq=False)
class Domain:
    """A mesh with named regions (cells), boundaries and interfaces (facets).

    Attributes:
        mesh: the DOLFINx mesh.
        cell_tags: region tags, or None for a one-region domain.
        facet_tags: boundary and interface tags, or None.
        regions: region name -> cell tag value.
        boundaries: exterior boundary name -> facet tag value.
        interfaces: interior interface name -> facet tag value.
        geometry: the builder's geometry description (e.g. a ``HopperGeometry``), for kinematics.
        attrs: builder options a consumer may need (``{"half": True}``, ``{"eps": 0.15}``).
        generation: 0 as built from the configuration, +1 for every remesh.
    """

    mesh: dmesh.Mesh
    cell_tags: dmesh.MeshTags | None = None
    facet_tags: dmesh.MeshTags | None = None
    regions: dict[str, int] = field(default_factory=dict)
    boundaries: dict[str, int] = field(default_factory=dict)
    interfaces: dict[str, int] = field(default_factory=dict)
    geometry: Any = None
    attrs: dict[str, Any] = field(default_factory=dict)
    generation: int = 0

    # -- sizes ----------------------------------------------------------------------------------
    @property
    def comm(self) -> MPI.Comm:
        """Communicator of the mesh."""
        return self.mesh.comm

    @property
    def tdim(self) -> int:
        """Topological dimension."""
        return self.mesh.topology.dim

    @property
    def gdim(self) -> int:
        """Geometric dimension."""
        return self.mesh.geometry.dim

    @property
    def num_cells(self) -> int:
        """Global number of cells."""
        return self.mesh.topology.index_map(self.tdim).size_global

    def num_local_cells(self, *, ghosts: bool = True) -> int:
        """Number of cells on this rank (owned, plus ghosts unless ``ghosts=False``)."""
        imap = self.mesh.topology.index_map(self.tdim)
        return imap.size_local + (imap.num_ghosts if ghosts else 0)

    # -- named parts ----------------------------------------------------------------------------
    def _tag(self, kind: str, table: dict[str, int], name: str) -> int:
        if name not in table:
            raise FemsegError(kind, f"this domain has no {kind} {name!r}",
                              ", ".join(table) or "(none)")
        return table[name]

    def cells(self, region: str) -> np.ndarray:
        """Local (owned and ghost) cells of ``region``."""
        tag = self._tag("region", self.regions, region)
        return self.cell_tags.find(tag)

    def facets(self, name: str) -> np.ndarray:
        """Local facets of the boundary or interface ``name``."""
        table = {**self.boundaries, **self.interfaces}
        tag = self._tag("boundary", table, name)
        return self.facet_tags.find(tag)

    def boundary_ids(self, *names: str) -> tuple[int, ...]:
        """Facet tag values of the named boundaries (for ``TransportTerms(outflow=...)``)."""
        return tuple(self._tag("boundary", self.boundaries, n) for n in names)

    def indicator(self, region: str, *, name: str | None = None) -> fem.Function:
        """DG0 Function equal to 1 on ``region`` and 0 elsewhere (e.g. the layer indicator chi)."""
        Q = fem.functionspace(self.mesh, ("DG", 0))
        chi = fem.Function(Q, name=name or region)
        chi.x.array[Q.dofmap.list[self.cells(region), 0]] = 1.0
        return chi

    # -- measures -------------------------------------------------------------------------------
    def dx(self, *, degree: int) -> ufl.Measure:
        """Cell measure with the region tags and an explicit quadrature degree."""
        return ufl.Measure("dx", domain=self.mesh, subdomain_data=self.cell_tags,
                           metadata={"quadrature_degree": require_int("degree", degree, 0)})

    def ds(self, *, degree: int) -> ufl.Measure:
        """Exterior facet measure with the facet tags and an explicit quadrature degree."""
        return ufl.Measure("ds", domain=self.mesh, subdomain_data=self.facet_tags,
                           metadata={"quadrature_degree": require_int("degree", degree, 0)})

    def dS(self, *, degree: int) -> ufl.Measure:
        """Interior facet measure with the facet tags and an explicit quadrature degree."""
        return ufl.Measure("dS", domain=self.mesh, subdomain_data=self.facet_tags,
                           metadata={"quadrature_degree": require_int("degree", degree, 0)})


# -- facet tagging -------------------------------------------------------------------------------
def tag_facets(mesh: dmesh.Mesh, rules: Mapping[str, FacetRule]) -> tuple[dmesh.MeshTags,
                                                                         dict[str, int]]:
    """Tag the exterior facets of ``mesh`` by midpoint predicates (first matching rule wins).

    Args:
        mesh: any DOLFINx mesh.
        rules: boundary name -> predicate on facet midpoints (``x`` of shape ``(3, n)``). Tag
            values are 1, 2, ... in the order of ``rules``; facets no rule matches stay untagged.

    Returns:
        ``(facet_tags, {name: tag})``.
    """
    fdim = mesh.topology.dim - 1
    mesh.topology.create_connectivity(fdim, mesh.topology.dim)
    facets = dmesh.exterior_facet_indices(mesh.topology)
    mid = dmesh.compute_midpoints(mesh, fdim, facets).T if facets.size else np.zeros((3, 0))
    values = np.zeros(facets.size, dtype=np.int32)
    ids: dict[str, int] = {}
    for tag, (name, rule) in enumerate(rules.items(), start=1):
        ids[name] = tag
        hit = np.asarray(rule(mid), dtype=bool) & (values == 0)
        values[hit] = tag
    keep = values > 0
    order = np.argsort(facets[keep])
    tags = dmesh.meshtags(mesh, fdim, facets[keep][order].astype(np.int32), values[keep][order])
    return tags, ids


def native_domain(mesh: dmesh.Mesh, boundaries: Mapping[str, FacetRule] | None = None, *,
                  geometry: Any = None, attrs: Mapping[str, Any] | None = None) -> Domain:
    """A one-region :class:`Domain` around a DOLFINx mesh, boundaries tagged by predicates."""
    tags, ids = tag_facets(mesh, boundaries or {})
    return Domain(mesh=mesh, facet_tags=tags, boundaries=ids, geometry=geometry,
                  attrs=dict(attrs or {}))


def interval_domain(comm: MPI.Comm, n: int, bounds: Sequence[float], *,
                    names: tuple[str, str] = ("bottom", "top")) -> Domain:
    """P1-ready interval ``[a, b]`` with ``n`` cells and its two end points named ``names``."""
    a, b = (float(v) for v in bounds)
    mesh = dmesh.create_interval(comm, require_int("n", n, 1), [a, b])
    tol = 1e-12 * max(1.0, abs(b - a))
    return native_domain(mesh, {names[0]: lambda x: np.abs(x[0] - a) < tol,
                                names[1]: lambda x: np.abs(x[0] - b) < tol})


def rectangle_domain(comm: MPI.Comm, corners: Sequence[Sequence[float]], n: Sequence[int], *,
                     cell_type: dmesh.CellType = dmesh.CellType.triangle,
                     names: tuple[str, str, str, str] = ("bottom", "right", "top", "left"),
                     diagonal: dmesh.DiagonalType = dmesh.DiagonalType.right) -> Domain:
    """Structured rectangle ``[x0, x1] x [z0, z1]`` with sides named ``(bottom, right, top, left)``.

    Corner facets belong to the first matching side in that order (bottom and top win).
    """
    (x0, z0), (x1, z1) = ((float(a), float(b)) for a, b in corners)
    nx, nz = (require_int("n", v, 1) for v in n)
    mesh = dmesh.create_rectangle(comm, [[x0, z0], [x1, z1]], [nx, nz], cell_type=cell_type,
                                  diagonal=diagonal)
    tol = 1e-12 * max(1.0, abs(x1 - x0), abs(z1 - z0))
    bottom, right, top, left = names
    return native_domain(mesh, {
        bottom: lambda x: np.abs(x[1] - z0) < tol,
        top: lambda x: np.abs(x[1] - z1) < tol,
        right: lambda x: np.abs(x[0] - x1) < tol,
        left: lambda x: np.abs(x[0] - x0) < tol,
    })


# -- gmsh ----------------------------------------------------------------------------------------
def _physical_names() -> dict[int, dict[str, int]]:
    import gmsh

    names: dict[int, dict[str, int]] = {}
    for dim, tag in gmsh.model.getPhysicalGroups():
        name = gmsh.model.getPhysicalName(dim, tag) or f"tag_{tag}"
        names.setdefault(dim, {})[name] = tag
    return names


def _split_facet_names(mesh: dmesh.Mesh, facet_tags: dmesh.MeshTags | None,
                       names: dict[str, int]) -> tuple[dict[str, int], dict[str, int]]:
    """Sort facet groups into exterior boundaries and interior interfaces (globally agreed)."""
    if facet_tags is None or not names:
        return {}, {}
    fdim = mesh.topology.dim - 1
    mesh.topology.create_connectivity(fdim, mesh.topology.dim)
    exterior = np.zeros(mesh.topology.index_map(fdim).size_local
                        + mesh.topology.index_map(fdim).num_ghosts, dtype=bool)
    exterior[dmesh.exterior_facet_indices(mesh.topology)] = True
    counts = np.array([[np.count_nonzero(exterior[facet_tags.find(tag)]),
                        np.count_nonzero(~exterior[facet_tags.find(tag)])]
                       for tag in names.values()], dtype=np.int64)
    total = np.zeros_like(counts)
    mesh.comm.Allreduce(counts, total, op=MPI.SUM)
    boundaries, interfaces = {}, {}
    for (name, tag), (n_ext, n_int) in zip(names.items(), total, strict=True):
        (interfaces if n_int > n_ext else boundaries)[name] = tag
    return boundaries, interfaces


def gmsh_domain(build: Callable[[], None], *, comm: MPI.Comm, gdim: int = 2,
                model_name: str = "femseg", options: Mapping[str, float] | None = None,
                geometry: Any = None, attrs: Mapping[str, Any] | None = None,
                generation: int = 0) -> Domain:
    """Build a gmsh model on rank 0 and return it as a distributed :class:`Domain`.

    Args:
        build: adds the geometry and named physical groups to the current gmsh model and
            generates the mesh (called on rank 0 only, inside an initialised gmsh session).
        comm: communicator the mesh is distributed over.
        gdim: geometric dimension.
        model_name: gmsh model name.
        options: gmsh options merged over :data:`GMSH_OPTIONS` (restored afterwards, so a
            caller's own gmsh session is left as it was).
        geometry, attrs, generation: stored on the domain.

    Raises:
        FemsegError: ``mesh`` on every rank, if the builder failed on rank 0.
    """
    import gmsh  # imported on use: scenes on DOLFINx's own meshes never load it

    message = None
    started = False
    saved: dict[str, float] = {}
    names: dict[int, dict[str, int]] = {}
    if comm.rank == 0:
        try:
            started = not gmsh.isInitialized()
            if started:
                gmsh.initialize(interruptible=False)
            for key, value in {**GMSH_OPTIONS, **dict(options or {})}.items():
                saved[key] = gmsh.option.getNumber(key)
                gmsh.option.setNumber(key, value)
            gmsh.model.add(model_name)
            build()
            names = _physical_names()
        except Exception as err:  # noqa: BLE001  (reported on every rank below)
            message = f"gmsh could not build the {model_name!r} mesh: {err}"
    message = comm.bcast(message, root=0)
    try:
        if message is not None:
            raise FemsegError("mesh", message, "valid geometry and mesh sizes")
        partitioner = dmesh.create_cell_partitioner(graph.partitioner(),
                                                    dmesh.GhostMode.shared_facet, 2)
        data = gmshio.model_to_mesh(gmsh.model, comm, 0, gdim=gdim, partitioner=partitioner)
    finally:
        if comm.rank == 0 and gmsh.isInitialized():
            if gmsh.model.getCurrent() == model_name:
                gmsh.model.remove()
            for key, value in saved.items():
                gmsh.option.setNumber(key, value)
            if started:
                gmsh.finalize()
    names = comm.bcast(names, root=0)
    mesh = data.mesh
    mesh.topology.create_connectivity(mesh.topology.dim - 1, mesh.topology.dim)
    boundaries, interfaces = _split_facet_names(mesh, data.facet_tags,
                                                names.get(mesh.topology.dim - 1, {}))
    return Domain(mesh=mesh, cell_tags=data.cell_tags, facet_tags=data.facet_tags,
                  regions=dict(names.get(mesh.topology.dim, {})), boundaries=boundaries,
                  interfaces=interfaces, geometry=geometry, attrs=dict(attrs or {}),
                  generation=generation)
