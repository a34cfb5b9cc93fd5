"""Mesh motion for moving-domain scenes: boundary kinds, harmonic extension, mesh quality.

A moving-layer scene (modulated heap, hopper discharge; derived in MOVING.md §1 and §3) knows
how its free surface and layer-bottom interface move; the rest of the mesh has to follow without
tangling. :class:`MeshMotion` turns the boundary motion into new positions of every node:

* :class:`Fixed` nodes stay where they are (an outlet, a floor);
* :class:`Sliding` nodes move along a straight wall line (a hopper's inclined and vertical walls,
  a symmetry line): the tangential displacement is free, the normal displacement is zero, and the
  nodes end exactly on the line;
* :class:`Prescribed` nodes take positions given to every :meth:`MeshMotion.solve` (the free
  surface; an *interface* such as the layer bottom; a named node set);
* interior nodes follow the harmonic (Laplace) extension of the boundary displacement.

Priorities where kinds meet at a node: prescribed > fixed > sliding > interior. A node on two
sliding walls along different lines (a corner) is fixed; a prescribed node that is also on a
sliding wall must be given a position on that wall (it is then snapped exactly onto the line).
Exterior facets that no kind names are fixed.

Sliding by rotation of the nodal basis. The vector Laplace problem ``int grad d : grad w dx = 0``
is assembled on the current geometry (compiled once; assembly reads ``mesh.geometry.x``), and the
displacement at each sliding node is written in the local basis (tangent t, normal n) of its wall:
``A' = R^T A R`` with ``R`` the block-diagonal rotation (identity away from the walls). The normal
component is then an ordinary Dirichlet value (zero) of the rotated system, imposed with
symmetric row-and-column elimination, and the tangential component is an unknown whose natural
condition is ``dd_t/dn = 0``. Compared with a penalty or Nitsche term this is exact (the normal
displacement is zero to round-off, not to a penalty error), keeps the operator symmetric positive
definite, and needs no parameter; the final positions of sliding nodes are additionally projected
onto their line, so round-off does not accumulate over thousands of steps. The system is solved
by LU (MUMPS; the sparsity never changes, so the product ``R^T A R`` and the symbolic
factorisation are reused from step to step), so affine motions are reproduced to round-off: an
affine displacement is discrete harmonic on triangles and parallelogram cells, and on a sliding
wall it satisfies the natural condition whenever the affine map keeps the wall line (e.g. a
scaling about the point where two walls meet).

Node arrays are in the order of the local geometry nodes, ``mesh.geometry.x[:, :gdim]`` (owned
and ghost). Internally the displacement lives in the vector P1 space of the coordinate element,
whose dofs coincide with the geometry nodes (the node-for-node map is built and checked on
construction). Ghost nodes always receive their owner's values, so all ranks agree.

Quality. :func:`quality` reports the smallest corner angle, the largest aspect ratio (the area
of an equilateral triangle / square with the cell's longest edge over the cell's area: 1 for
ideal cells), the smallest ratio of a cell's area to its area when the mesh was built (recorded
by :func:`record_reference`; MeshMotion and :class:`~femseg.remesh.Remesher` record it), and
whether any cell is inverted (a corner turned against the cell's orientation at construction).
A motion that would invert a cell raises ``FemsegError("mesh", ...)`` with the hint to remesh
or take a smaller step.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import itertools
import math
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import ufl
from dolfinx import fem, la
from dolfinx import mesh as dmesh
from dolfinx.fem import petsc as fem_petsc
from mpi4py import MPI
from petsc4py import PETSc

from femseg.domain import Domain
from femseg.errors import FemsegError, require_finite
from femseg.linear import destroy_petsc_objects

__all__ = [
    "Fixed",
    "MeshMotion",
    "Prescribed",
    "Sliding",
    "cell_areas",
    "quality",
    "record_reference",
    "reference_areas",
]

_prefix = itertools.count()
_DIRECT = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}

INTERIOR, FIXED, SLIDING, PRESCRIBED = 0, 1, 2, 3
"""Node kinds reported by :meth:`MeshMotion.node_kinds`."""

Positions = Callable[[np.ndarray], np.ndarray] | np.ndarray
"""New positions: ``fn(x) -> x_new`` on arrays ``(gdim, n)``, or an array ``(n, gdim)``."""


# -- boundary kinds ------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Fixed:
    """Nodes that do not move."""


@dataclass(frozen=True, slots=True)
class Prescribed:
    """Nodes whose new positions are given to every :meth:`MeshMotion.solve`."""


@dataclass(frozen=True, slots=True)
class Sliding:
    """Nodes that slide along the straight line through ``point`` along ``direction``.

    Attributes:
        point: a point of the wall line.
        direction: a nonzero vector along the line (normalised on construction).
    """

    point: tuple[float, float]
    direction: tuple[float, float]

    def __post_init__(self) -> None:
        p = tuple(require_finite("motion.sliding.point", v) for v in self.point)
        t = np.array([require_finite("motion.sliding.direction", v) for v in self.direction])
        if len(p) != 2 or t.size != 2 or not np.linalg.norm(t) > 0.0:
            raise FemsegError("motion.sliding", f"got point {self.point}, direction "
                              f"{self.direction}", "a 2-D point and a nonzero 2-D direction")
        t = t / np.linalg.norm(t)
        object.__setattr__(self, "point", p)
        object.__setattr__(self, "direction", (float(t[0]), float(t[1])))

    @property
    def tangent(self) -> np.ndarray:
        """Unit tangent of the line."""
        return np.array(self.direction)

    @property
    def normal(self) -> np.ndarray:
        """Unit normal of the line (the tangent turned by +90 degrees)."""
        t = self.direction
        return np.array([-t[1], t[0]])

    def distance(self, x: np.ndarray) -> np.ndarray:
        """Unsigned distance of points ``x`` (shape ``(n, 2)``) to the line."""
        return np.abs((np.asarray(x) - np.array(self.point)) @ self.normal)

    def project(self, x: np.ndarray) -> np.ndarray:
        """Orthogonal projection of points ``x`` (shape ``(n, 2)``) onto the line."""
        p, t = np.array(self.point), self.tangent
        return p + np.outer((np.asarray(x) - p) @ t, t)

    def same_line(self, other: Sliding, tol: float) -> bool:
        """Whether ``other`` describes the same line (parallel and through a common point)."""
        cross = self.direction[0] * other.direction[1] - self.direction[1] * other.direction[0]
        return abs(cross) <= 1e-12 and float(self.distance(np.array([other.point]))[0]) <= tol

    def intersection(self, other: Sliding) -> np.ndarray:
        """The point where two non-parallel lines meet."""
        t1, t2 = self.tangent, other.tangent
        s = np.linalg.solve(np.column_stack([t1, -t2]), np.array(other.point) - self.point)
        return np.array(self.point) + s[0] * t1


Kind = Fixed | Sliding | Prescribed


# -- cell geometry and quality -------------------------------------------------------------------
def _cell_vertices(mesh: dmesh.Mesh) -> np.ndarray:
    """Geometry nodes of the vertices of every local cell, in cyclic order (triangles, quads)."""
    nodes = mesh.geometry.dofmaps[0]
    if mesh.topology.cell_type == dmesh.CellType.quadrilateral:
        return nodes[:, [0, 1, 3, 2]]
    if mesh.topology.cell_type == dmesh.CellType.triangle:
        return nodes[:, :3]
    raise FemsegError("mesh", f"cell type {mesh.topology.cell_name()}",
                      "triangles or quadrilaterals")


def _corners(x: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, ...]:
    """Signed area, corner cross products, corner angles and longest squared edge per cell."""
    P = x[vertices]  # (cells, nv, 2)
    a = np.roll(P, -1, axis=1) - P  # edge to the next vertex
    b = np.roll(P, 1, axis=1) - P  # edge to the previous vertex
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = np.einsum("cvk,cvk->cv", a, b)
    angle = np.arctan2(np.abs(cross), dot)
    nxt = np.roll(P, -1, axis=1)
    area = 0.5 * np.sum(P[..., 0] * nxt[..., 1] - nxt[..., 0] * P[..., 1], axis=1)
    longest = np.max(np.einsum("cvk,cvk->cv", a, a), axis=1)
    return area, cross, angle, longest


def _mesh_of(domain: Domain | dmesh.Mesh) -> dmesh.Mesh:
    return domain.mesh if isinstance(domain, Domain) else domain


def _reduce(comm: MPI.Comm, values, op: MPI.Op) -> np.ndarray:
    """Element-wise reduction of a float array over all ranks."""
    local = np.ascontiguousarray(values, dtype=float)
    out = np.empty_like(local)
    comm.Allreduce(local, out, op=op)
    return out


def _diameter(mesh: dmesh.Mesh) -> float:
    """Diameter of the bounding box of the whole mesh (collective)."""
    x = mesh.geometry.x[:, :2]
    lo = _reduce(mesh.comm, x.min(axis=0, initial=np.inf), MPI.MIN)
    hi = _reduce(mesh.comm, x.max(axis=0, initial=-np.inf), MPI.MAX)
    return float(np.linalg.norm(hi - lo))


def cell_areas(domain: Domain | dmesh.Mesh, *, positions: np.ndarray | None = None) -> np.ndarray:
    """Signed areas of all local cells (owned and ghost) at the current or given node positions.

    The sign is the orientation of the cell's vertex order; it is fixed by the mesh builder and
    only a change of sign is meaningful (an inverted cell).
    """
    mesh = _mesh_of(domain)
    x = mesh.geometry.x[:, :2] if positions is None else np.asarray(positions)[:, :2]
    return _corners(x, _cell_vertices(mesh))[0]


_REFERENCE: weakref.WeakKeyDictionary[dmesh.Mesh, np.ndarray] = weakref.WeakKeyDictionary()


def record_reference(domain: Domain | dmesh.Mesh) -> np.ndarray:
    """Record the current cell areas as the mesh's reference ("at construction") and return them."""
    mesh = _mesh_of(domain)
    areas = cell_areas(mesh)
    _REFERENCE[mesh] = areas
    return areas


def reference_areas(domain: Domain | dmesh.Mesh) -> np.ndarray:
    """Reference cell areas of the mesh, recorded now if the mesh was never seen before."""
    mesh = _mesh_of(domain)
    if mesh not in _REFERENCE:
        return record_reference(mesh)
    return _REFERENCE[mesh]


def quality(domain: Domain | dmesh.Mesh, *, positions: np.ndarray | None = None,
            reference: np.ndarray | None = None) -> dict[str, float | int | bool]:
    """Mesh quality over all ranks (collective), at the current or at proposed node positions.

    Args:
        domain: the domain (or its mesh).
        positions: node positions ``(n_nodes_local, gdim)`` to evaluate instead of the current
            geometry (e.g. the result of :meth:`MeshMotion.solve` before the mesh is moved).
        reference: signed reference areas of the local cells (default: :func:`reference_areas`).

    Returns:
        ``min_angle_deg`` (smallest corner angle), ``max_aspect`` (1 for an equilateral triangle
        or a square, large for a squashed cell), ``min_area_ratio`` (smallest cell area over its
        reference area, negative for an inverted cell), ``inverted`` (any corner turned against
        the reference orientation) and ``inverted_cells`` (how many), ``cells`` (global count).
    """
    mesh = _mesh_of(domain)
    comm = mesh.comm
    n_owned = mesh.topology.index_map(mesh.topology.dim).size_local
    x = mesh.geometry.x[:, :2] if positions is None else np.asarray(positions)[:, :2]
    vertices = _cell_vertices(mesh)[:n_owned]
    area, cross, angle, longest = _corners(x, vertices)
    ref = (reference_areas(mesh) if reference is None else np.asarray(reference))[:n_owned]
    sign = np.where(ref < 0.0, -1.0, 1.0)
    bad = np.any(cross * sign[:, None] <= 0.0, axis=1)
    ideal = math.sqrt(3.0) / 4.0 if vertices.shape[1] == 3 else 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        aspect = np.where(bad, np.inf, ideal * longest / np.abs(area))
        ratio = area * sign / np.abs(ref)
    lows = _reduce(comm, [np.degrees(angle.min(initial=np.inf)), ratio.min(initial=np.inf),
                          -aspect.max(initial=0.0)], MPI.MIN)
    counts = _reduce(comm, [np.count_nonzero(bad), n_owned], MPI.SUM)
    return {
        "min_angle_deg": float(lows[0]),
        "max_aspect": float(-lows[2]),
        "min_area_ratio": float(lows[1]),
        "inverted": bool(counts[0] > 0),
        "inverted_cells": int(counts[0]),
        "cells": int(counts[1]),
    }


# -- mesh motion ---------------------------------------------------------------------------------
class MeshMotion:
    """New node positions from the boundary motion: fixed, sliding, prescribed, harmonic interior.

    Args:
        domain: a 2-D domain with an affine (degree-1) geometry of triangles or quadrilaterals.
        kinds: boundary, interface or node-set name -> :class:`Fixed`, :class:`Sliding` or
            :class:`Prescribed`. Exterior facets no name covers are fixed.
        nodes: named node sets (local geometry node indices, owned or ghost; a node listed on
            any rank belongs to the set) that ``kinds`` may name, e.g. a single probe node.
        extension: how interior nodes follow: ``"harmonic"`` (Laplace extension).
        petsc_options: KSP options merged over MUMPS LU.
        tol: relative tolerance (of the domain's diameter) for "on the wall line".

    Raises:
        FemsegError: ``motion.kinds`` for unknown names or kinds, ``motion.<name>`` when a
            sliding group's nodes are not on its line, ``mesh`` for an unsupported mesh.

    Attributes:
        domain: the domain moved (the mesh itself is never moved by this class).
        V: vector P1 space whose dofs coincide with the geometry nodes.
        prescribed_nodes: local geometry nodes of all prescribed groups, ascending.
        reference: cell areas at construction (see :func:`quality`).
        last_quality: :func:`quality` of the positions returned by the last :meth:`solve`.
    """

    def __init__(self, domain: Domain, kinds: Mapping[str, Kind], *,
                 nodes: Mapping[str, np.ndarray] | None = None, extension: str = "harmonic",
                 petsc_options: Mapping[str, object] | None = None, tol: float = 1e-9) -> None:
        if not isinstance(domain, Domain):
            raise FemsegError("domain", f"expected a Domain, got {type(domain).__name__}",
                              "a femseg.domain.Domain")
        mesh = domain.mesh
        if mesh.geometry.dim != 2 or mesh.topology.dim != 2 or mesh.geometry.cmaps[0].degree != 1:
            raise FemsegError("mesh", "mesh motion needs a 2-D mesh with an affine geometry",
                              "2-D triangles or quadrilaterals of geometry degree 1")
        if extension != "harmonic":
            raise FemsegError("motion.extension", f"got {extension!r}", "'harmonic'")
        self.domain, self.kinds = domain, dict(kinds)
        self._node_sets = {k: np.asarray(v, dtype=np.int64).ravel() for k, v in
                           (nodes or {}).items()}
        self._check_names()
        self.V = fem.functionspace(mesh, ("Lagrange", 1, (2,)))
        self._node_of_dof = self._dof_to_node()
        self._dof_of_node = np.empty_like(self._node_of_dof)
        self._dof_of_node[self._node_of_dof] = np.arange(self._node_of_dof.size)
        self.reference = reference_areas(domain)
        self._tol_rel = float(tol)
        self.tol = self._tol_rel * _diameter(mesh)
        self._classify()
        self.prescribed_nodes = np.sort(self._node_of_dof[self._prescribed])
        self.last_quality: dict | None = None
        self._setup_solver(petsc_options)

    # -- set-up ---------------------------------------------------------------------------------
    def _check_names(self) -> None:
        d = self.domain
        known = {**{n: "boundary" for n in d.boundaries}, **{n: "interface" for n in d.interfaces}}
        for name in self._node_sets:
            if name in known:
                raise FemsegError("motion.nodes", f"node set {name!r} has the name of a "
                                  f"{known[name]}", "names not used by the domain")
            known[name] = "node set"
        allowed = ", ".join(known) or "(none)"
        for name, kind in self.kinds.items():
            if name not in known:
                raise FemsegError("motion.kinds", f"unknown part {name!r}", allowed)
            if not isinstance(kind, Fixed | Sliding | Prescribed):
                raise FemsegError(f"motion.kinds.{name}", f"got {kind!r}",
                                  "Fixed(), Sliding(point, direction) or Prescribed()")

    def _dof_to_node(self) -> np.ndarray:
        """Geometry node of every owned and ghost dof of ``V``, checked coordinate by coordinate."""
        mesh = self.domain.mesh
        imap = self.V.dofmap.index_map
        n_dofs = imap.size_local + imap.num_ghosts
        node_of_dof = np.full(n_dofs, -1, dtype=np.int64)
        node_of_dof[self.V.dofmap.list.ravel()] = mesh.geometry.dofmaps[0].ravel()
        ok = (n_dofs == mesh.geometry.x.shape[0] and np.all(node_of_dof >= 0)
              and np.unique(node_of_dof).size == n_dofs)
        if ok:
            x_dof = self.V.tabulate_dof_coordinates()[:, :2]
            ok = np.allclose(x_dof, mesh.geometry.x[node_of_dof, :2], rtol=0.0, atol=1e-12)
        if not mesh.comm.allreduce(bool(ok), op=MPI.LAND):
            raise FemsegError("mesh", "P1 dofs do not coincide with the geometry nodes",
                              "an affine Lagrange mesh")
        return node_of_dof

    def _group_dofs(self, name: str) -> np.ndarray:
        """Local dofs this rank knows to belong to a facet group or node set (before agreement)."""
        if name in self._node_sets:
            nodes = self._node_sets[name]
            n_nodes = self._node_of_dof.size
            if nodes.size and (nodes.min() < 0 or nodes.max() >= n_nodes):
                raise FemsegError(f"motion.nodes.{name}", "node index out of range",
                                  f"local geometry nodes 0..{n_nodes - 1}")
            return self._dof_of_node[nodes]
        fdim = self.domain.tdim - 1
        return fem.locate_dofs_topological(self.V, fdim, self.domain.facets(name))

    def _unlisted_exterior(self) -> np.ndarray:
        """Owned exterior facets that no facet group in ``kinds`` covers (they are fixed)."""
        topology = self.domain.mesh.topology
        fdim = topology.dim - 1
        topology.create_connectivity(fdim, topology.dim)
        exterior = dmesh.exterior_facet_indices(topology)  # owned facets only
        listed = [self.domain.facets(n) for n in self.kinds if n not in self._node_sets]
        listed = np.concatenate(listed) if listed else np.zeros(0, dtype=np.int32)
        return np.setdiff1d(exterior, listed).astype(np.int32)

    def _classify(self) -> None:
        """Kind of every dof, agreed over all ranks, and the wall line of every sliding dof."""
        names = list(self.kinds)
        groups = len(names) + 1
        n_dofs = self._node_of_dof.size
        marks = la.vector(self.V.dofmap.index_map, bs=groups)
        flags = marks.array.reshape(n_dofs, groups)
        flags[:] = 0.0
        for g, name in enumerate(names):
            flags[self._group_dofs(name), g] = 1.0
        fdim = self.domain.tdim - 1
        flags[fem.locate_dofs_topological(self.V, fdim, self._unlisted_exterior()), -1] = 1.0
        marks.scatter_reverse(la.InsertMode.add)
        marks.scatter_forward()
        member = marks.array.reshape(n_dofs, groups) > 0.5
        self._members = {name: np.flatnonzero(member[:, g]) for g, name in enumerate(names)}

        def any_of(kind: type) -> np.ndarray:
            cols = [g for g, n in enumerate(names) if isinstance(self.kinds[n], kind)]
            return member[:, cols].any(axis=1) if cols else np.zeros(n_dofs, dtype=bool)

        code = np.full(n_dofs, INTERIOR, dtype=np.int8)
        line = np.full(n_dofs, -1, dtype=np.int64)
        walls = [n for n in names if isinstance(self.kinds[n], Sliding)]
        self._walls = [self.kinds[n] for n in walls]
        # distinct wall lines (colinear groups share one) and the lines of every dof
        self._line_of_wall = []
        for wall in self._walls:
            same = [k for k, w in enumerate(self._walls[: len(self._line_of_wall)])
                    if w.same_line(wall, self.tol)]
            self._line_of_wall.append(self._line_of_wall[same[0]] if same else
                                      len(self._line_of_wall))
        self._lines_at = [[] for _ in range(n_dofs)]
        for k, name in enumerate(walls):
            for dof in self._members[name]:
                if self._line_of_wall[k] not in [self._line_of_wall[j] for j in
                                                 self._lines_at[dof]]:
                    self._lines_at[dof].append(k)
        self._check_on_walls(walls)
        n_lines = np.array([len(v) for v in self._lines_at])
        code[n_lines == 1] = SLIDING
        line[n_lines == 1] = [v[0] for v in self._lines_at if len(v) == 1]
        code[(n_lines >= 2) | any_of(Fixed) | member[:, -1]] = FIXED
        code[any_of(Prescribed)] = PRESCRIBED
        line[code != SLIDING] = -1
        self._code, self._line = code, line
        self._prescribed = np.flatnonzero(code == PRESCRIBED)

    def _check_on_walls(self, walls: list[str]) -> None:
        x = self.domain.mesh.geometry.x[self._node_of_dof, :2]
        worst = np.zeros(len(walls))
        for k, name in enumerate(walls):
            worst[k] = self._walls[k].distance(x[self._members[name]]).max(initial=0.0)
        worst = _reduce(self.domain.comm, worst, MPI.MAX)
        for k, name in enumerate(walls):
            if worst[k] > self.tol:
                w = self._walls[k]
                raise FemsegError(f"motion.{name}", f"a node is {worst[k]:.3g} off the line "
                                  f"through {w.point} along {w.direction}",
                                  f"a straight boundary (distance <= {self.tol:.3g})")

    def _setup_solver(self, petsc_options: Mapping[str, object] | None) -> None:
        """Compile the vector Laplace form once; build the rotation and the constrained rows."""
        mesh = self.domain.mesh
        d, w = ufl.TrialFunction(self.V), ufl.TestFunction(self.V)
        degree = 0 if mesh.topology.cell_type == dmesh.CellType.triangle else 2
        dx = ufl.Measure("dx", domain=mesh, metadata={"quadrature_degree": degree})
        self._a = fem.form(ufl.inner(ufl.grad(d), ufl.grad(w)) * dx)
        self._A = fem_petsc.create_matrix(self._a)
        imap = self.V.dofmap.index_map
        n_owned, first = imap.size_local, imap.local_range[0]
        # R: block-diagonal, columns (t, n) at sliding nodes, the identity elsewhere
        block = np.tile(np.eye(2), (n_owned, 1, 1))
        sliding = self._code[:n_owned] == SLIDING
        for k, wall in enumerate(self._walls):
            block[sliding & (self._line[:n_owned] == k)] = np.column_stack([wall.tangent,
                                                                            wall.normal])
        columns = 2 * (first + np.arange(n_owned))
        indices = np.repeat(np.column_stack([columns, columns + 1]), 2, axis=0).ravel()
        indptr = np.arange(0, 4 * n_owned + 1, 2)
        self._R = PETSc.Mat().createAIJ(self._A.getSizes(), bsize=2, comm=mesh.comm, csr=(
            indptr.astype(PETSc.IntType), indices.astype(PETSc.IntType), block.ravel()))
        self._R.assemble()
        code = self._code[:n_owned]
        both = np.flatnonzero((code == FIXED) | (code == PRESCRIBED)) + first
        normal = np.flatnonzero(code == SLIDING) + first
        self._rows = np.sort(np.concatenate([2 * both, 2 * both + 1, 2 * normal + 1])).astype(
            PETSc.IntType)
        self._bc = fem.Function(self.V, name="boundary_displacement")
        self._y = fem.Function(self.V, name="rotated_displacement")
        self._d = fem.Function(self.V, name="mesh_displacement")
        self._pos = fem.Function(self.V, name="mesh_positions")
        self._rhs = self._y.x.petsc_vec.duplicate()
        self._C: list[PETSc.Mat] = []
        self.ksp = PETSc.KSP().create(mesh.comm)
        self._options_prefix = f"femseg_motion_{next(_prefix)}_"
        self.ksp.setOptionsPrefix(self._options_prefix)
        options = PETSc.Options()
        merged = {**_DIRECT, **dict(petsc_options or {})}
        for key, value in merged.items():
            options[self._options_prefix + key] = value
        self.ksp.setFromOptions()
        for key in merged:
            del options[self._options_prefix + key]
        self._finalizer = weakref.finalize(self, destroy_petsc_objects, self.ksp, self._A,
                                           self._R, self._rhs, self._C)

    # -- queries --------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        """Current positions of the local geometry nodes, shape ``(n_nodes_local, 2)``."""
        return self.domain.mesh.geometry.x[:, :2].copy()

    def nodes(self, name: str) -> np.ndarray:
        """Local geometry nodes (owned and ghost, ascending) of a group named in ``kinds``."""
        if name not in self._members:
            raise FemsegError("motion.kinds", f"no group {name!r}", ", ".join(self._members))
        return np.sort(self._node_of_dof[self._members[name]])

    def node_kinds(self) -> np.ndarray:
        """Kind of every local geometry node: INTERIOR, FIXED, SLIDING or PRESCRIBED (0..3)."""
        return self._code[self._dof_of_node].copy()

    def rebuilt(self, domain: Domain, *, nodes: Mapping[str, np.ndarray] | None = None,
                petsc_options: Mapping[str, object] | None = None) -> MeshMotion:
        """The same boundary kinds on another domain (after a remesh); re-give the node sets."""
        missing = [n for n in self._node_sets if n in self.kinds and n not in (nodes or {})]
        if missing:
            raise FemsegError("motion.nodes", f"node sets {missing} of the old mesh mean "
                              "nothing on the new one", "node sets of the new domain")
        return MeshMotion(domain, self.kinds, nodes=nodes, petsc_options=petsc_options,
                          tol=self._tol_rel)

    # -- solve ----------------------------------------------------------------------------------
    def _targets(self, prescribed: Positions | Mapping[str, Positions] | None,
                 x: np.ndarray) -> np.ndarray:
        """New positions of the prescribed dofs (in the order of ``self._prescribed``)."""
        dofs = self._prescribed
        if prescribed is None:
            if self.domain.comm.allreduce(dofs.size, op=MPI.SUM):
                raise FemsegError("motion.prescribed", "no positions given for the prescribed "
                                  "nodes", "a callable, an array or {name: ...}")
            return np.zeros((0, 2))
        if not isinstance(prescribed, Mapping):
            order = np.argsort(self._node_of_dof[dofs])  # dofs in prescribed_nodes order
            out = np.empty((dofs.size, 2))
            out[order] = self._evaluate("motion.prescribed", prescribed, x[dofs[order]])
            return out
        names = [n for n, k in self.kinds.items() if isinstance(k, Prescribed)]
        unknown = sorted(set(prescribed) - set(names))
        if unknown or set(names) - set(prescribed):
            raise FemsegError("motion.prescribed", f"got groups {sorted(prescribed)}",
                              f"positions for exactly the prescribed groups {names}")
        value = np.full((x.shape[0], 2), np.nan)
        conflict = 0.0
        for name in names:
            group = self._members[name]
            group = group[np.argsort(self._node_of_dof[group])]  # nodes(name) order
            new = self._evaluate(f"motion.prescribed.{name}", prescribed[name], x[group])
            seen = ~np.isnan(value[group, 0])
            conflict = max(conflict, float(np.abs(value[group][seen] - new[seen]).max(
                initial=0.0)))
            value[group] = new
        if self.domain.comm.allreduce(conflict, op=MPI.MAX) > self.tol:
            raise FemsegError("motion.prescribed", "a node shared by two prescribed groups is "
                              "given two different positions", "agreeing positions")
        return value[dofs]

    def _evaluate(self, field: str, value: Positions, x: np.ndarray) -> np.ndarray:
        if callable(value):
            new = np.asarray(value(x.T.copy()), dtype=float)
            if new.shape != (2, x.shape[0]):
                raise FemsegError(field, f"the callable returned shape {new.shape}",
                                  f"shape (2, {x.shape[0]}) like its argument")
            new = new.T
        else:
            new = np.asarray(value, dtype=float)
            if new.shape != x.shape:
                raise FemsegError(field, f"got shape {new.shape}", f"shape {x.shape}")
        if not np.all(np.isfinite(new)):
            raise FemsegError(field, "contains NaN or inf", "finite positions")
        return new

    def _onto_walls(self, target: np.ndarray) -> np.ndarray:
        """Snap prescribed nodes that are also on sliding walls exactly onto their wall lines."""
        worst = 0.0
        for i, dof in enumerate(self._prescribed):
            lines = self._lines_at[dof]
            if not lines:
                continue
            walls = [self._walls[k] for k in lines]
            worst = max(worst, max(float(w.distance(target[i:i + 1])[0]) for w in walls))
            target[i] = (walls[0].project(target[i:i + 1])[0] if len(walls) == 1
                         else walls[0].intersection(walls[1]))
        if self.domain.comm.allreduce(worst, op=MPI.MAX) > self.tol:
            raise FemsegError("motion.prescribed", f"a prescribed node on a sliding wall is "
                              f"given a position {worst:.3g} off the wall",
                              "positions on the wall line for nodes shared with a Sliding wall")
        return target

    def solve(self, prescribed: Positions | Mapping[str, Positions] | None = None) -> np.ndarray:
        """New positions of all local geometry nodes; the mesh itself is not moved.

        The Laplace operator is re-assembled on the current geometry; fixed nodes keep their
        positions, prescribed nodes take the given ones, sliding nodes move along their walls and
        end exactly on them, interior nodes follow the harmonic extension.

        Args:
            prescribed: new positions of the prescribed nodes: a callable ``fn(x) -> x_new`` on
                arrays ``(2, n)`` of their current coordinates, an array ``(n, 2)`` in the order
                of :attr:`prescribed_nodes`, or ``{group name: callable or array}`` (arrays in
                the order of :meth:`nodes`) with one entry per prescribed group.

        Returns:
            Positions ``(n_nodes_local, 2)`` in the order of ``mesh.geometry.x`` (owned and
            ghost nodes; ghosts carry their owner's values).

        Raises:
            FemsegError: ``motion.prescribed`` for missing or malformed positions, ``mesh`` if the
                motion would invert a cell (hint: remesh or a smaller step),
                ``numerics.linear_solver`` if the extension solve fails.
        """
        x = self.domain.mesh.geometry.x[self._node_of_dof, :2]
        target = self._onto_walls(self._targets(prescribed, x))
        d_bc = np.zeros_like(x)
        d_bc[self._prescribed] = target - x[self._prescribed]
        self._A.zeroEntries()
        fem_petsc.assemble_matrix(self._A, self._a)
        self._A.assemble()
        if self._C:  # same sparsity every step: reuse the product and the symbolic factorisation
            self._A.PtAP(self._R, result=self._C[0])
        else:
            self._C.append(self._A.PtAP(self._R))
        C = self._C[0]
        self._bc.x.array[:] = d_bc.ravel()
        with self._rhs.localForm() as local:
            local.set(0.0)
        C.zeroRowsColumns(self._rows, 1.0, x=self._bc.x.petsc_vec, b=self._rhs)
        self.ksp.setOperators(C)
        self.ksp.solve(self._rhs, self._y.x.petsc_vec)
        reason = self.ksp.getConvergedReason()
        if reason <= 0:
            raise FemsegError("numerics.linear_solver", f"the mesh-motion solve failed (KSP "
                              f"reason {reason})", "a converging KSP, e.g. pc_type=lu")
        self._R.mult(self._y.x.petsc_vec, self._d.x.petsc_vec)
        new = x + self._d.x.array.reshape(-1, 2)  # ghost entries are set by the scatter below
        code = self._code
        new[code == FIXED] = x[code == FIXED]
        new[self._prescribed] = target
        for k, wall in enumerate(self._walls):
            on = (code == SLIDING) & (self._line == k)
            new[on] = wall.project(new[on])
        self._pos.x.array[:] = new.ravel()
        self._pos.x.scatter_forward()  # every copy of a node takes its owner's value
        out = self._pos.x.array.reshape(-1, 2)[self._dof_of_node].copy()
        self.last_quality = quality(self.domain, positions=out, reference=self.reference)
        if self.last_quality["inverted"]:
            raise FemsegError("mesh", f"the mesh motion would invert "
                              f"{self.last_quality['inverted_cells']} cells",
                              "remesh or a smaller step")
        return out
