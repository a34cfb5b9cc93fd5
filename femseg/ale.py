"""Arbitrary Lagrangian–Eulerian (ALE) mesh motion for moving-boundary scenes (heap, hopper).

The species form (``forms/transport.py``) is written in ALE form,

    dc/dt|_mesh + div(b c) - u_m . grad(c) - div(K grad c) = f,

so a scene whose domain deforms moves the mesh nodes and supplies the mesh velocity u_m. A step
t_n -> t_{n+1} with a node displacement d is taken as: ``set_displacement(d)``, ``move(dt)``
(nodes x <- x + d, u_m = d / dt), then the species solve on the new configuration. Concentration
dofs stay attached to the moving nodes, so ``c_old`` is the previous level *at the moved nodes*,
exactly what the mesh-frame time derivative needs. Assembly reads the geometry on every call, so
nothing is recompiled after a motion.

The ALE term -u_m . grad(c) is non-conservative: the mesh-frame time derivative is not written as
d(int c dx)/dt, so on a deforming mesh int c dx is conserved only up to a discrete geometric
conservation law (GCL) error of order dt (measured in ``tests/test_ale.py``).

On a boundary that moves with the material (u_m . n = u . n) the physical condition is zero flux
relative to the boundary; with the form's conservative integration by parts that boundary must be
declared ``outflow`` so that its boundary term (u . n) c = (u_m . n) c is kept.

The displacement and mesh velocity live in the vector P1 space of the (affine) coordinate element,
whose dofs coincide with the geometry nodes; the node-for-node map is built and verified on
construction. When only the boundary motion is known (a rising heap surface, a draining hopper),
:meth:`MeshMotion.extend_from_boundary` spreads it into the interior by a harmonic (Laplace)
extension, which reproduces affine motions exactly.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

from collections.abc import Callable

import numpy as np
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh

from femseg.errors import FemsegError, require_positive
from femseg.linear import LinearSolver

__all__ = ["MeshMotion"]


class MeshMotion:
    """Move a P1 mesh's nodes in place and provide the mesh velocity u_m for the ALE term.

    Args:
        mesh: an affine (degree-1 geometry) mesh; it is moved in place.

    Attributes:
        V: vector P1 space whose dofs coincide with the geometry nodes.
        displacement: node displacement d of the pending step (Function on ``V``).
        velocity: mesh velocity u_m = d / dt of the last step; pass it as
            ``TransportTerms(mesh_velocity=motion.velocity)``.
    """

    def __init__(self, mesh: dmesh.Mesh) -> None:
        if mesh.geometry.cmaps[0].degree != 1:
            raise FemsegError("mesh", "ALE motion needs an affine mesh", "geometry degree 1")
        self.mesh = mesh
        self.gdim = mesh.geometry.dim
        self.V = fem.functionspace(mesh, ("Lagrange", 1, (self.gdim,)))
        self.displacement = fem.Function(self.V, name="mesh_displacement")
        self.velocity = fem.Function(self.V, name="mesh_velocity")
        self._node = self._dof_to_node()
        self._extension: LinearSolver | None = None
        self._boundary_value = fem.Function(self.V, name="boundary_displacement")

    def _dof_to_node(self) -> np.ndarray:
        """Geometry node of every owned and ghost dof of ``V``, checked coordinate by coordinate."""
        dofs = self.V.dofmap.list
        nodes = self.mesh.geometry.dofmaps[0]
        node_of_dof = np.full(self.V.dofmap.index_map.size_local
                              + self.V.dofmap.index_map.num_ghosts, -1, dtype=np.int64)
        node_of_dof[dofs.ravel()] = nodes.ravel()
        x_dof = self.V.tabulate_dof_coordinates()[:, : self.gdim]
        x_node = self.mesh.geometry.x[node_of_dof, : self.gdim]
        if np.any(node_of_dof < 0) or not np.allclose(x_dof, x_node, rtol=0.0, atol=1e-12):
            raise FemsegError("mesh", "P1 dofs do not coincide with the geometry nodes",
                              "an affine Lagrange mesh")
        return node_of_dof

    def node_coordinates(self) -> np.ndarray:
        """Current coordinates of the dofs of ``V`` (owned and ghost), shape ``(ndofs, gdim)``."""
        return self.mesh.geometry.x[self._node, : self.gdim].copy()

    def set_displacement(self, value: Callable[[np.ndarray], np.ndarray] | np.ndarray) -> None:
        """Set the displacement of the next :meth:`move`.

        Args:
            value: either ``fn(x) -> (gdim, npoints)`` evaluated at the current node coordinates
                ``x`` of shape ``(gdim, npoints)``, or an array ``(ndofs, gdim)`` in the dof order
                of ``V`` (owned and ghost dofs; see :meth:`node_coordinates`).
        """
        if callable(value):
            d = np.asarray(value(self.node_coordinates().T), dtype=float).T
        else:
            d = np.asarray(value, dtype=float)
        expected = (self._node.size, self.gdim)
        if d.shape != expected:
            raise FemsegError("displacement", f"got shape {d.shape}", f"shape {expected}")
        if not np.all(np.isfinite(d)):
            raise FemsegError("displacement", "contains NaN or inf", "finite values")
        self.displacement.x.array[:] = d.ravel()

    def extend_from_boundary(self, value: Callable[[np.ndarray], np.ndarray]) -> None:
        """Set the displacement to the harmonic extension of a boundary displacement.

        Solves -div(grad d) = 0 with d = ``value`` on every exterior facet (compiled once, then
        re-assembled on the current geometry), so boundary nodes move as prescribed and interior
        nodes follow smoothly; affine motions are reproduced exactly.

        Args:
            value: ``fn(x) -> (gdim, npoints)`` at the current node coordinates (as for
                :meth:`set_displacement`); only its boundary values are used.
        """
        self.set_displacement(value)
        self._boundary_value.x.array[:] = self.displacement.x.array
        if self._extension is None:
            self.mesh.topology.create_connectivity(self.mesh.topology.dim - 1,
                                                   self.mesh.topology.dim)
            facets = dmesh.exterior_facet_indices(self.mesh.topology)
            dofs = fem.locate_dofs_topological(self.V, self.mesh.topology.dim - 1, facets)
            d, w = ufl.TrialFunction(self.V), ufl.TestFunction(self.V)
            zero = fem.Constant(self.mesh, np.zeros(self.gdim))
            self._extension = LinearSolver(
                ufl.inner(ufl.grad(d), ufl.grad(w)) * ufl.dx,
                ufl.inner(zero, w) * ufl.dx,
                bcs=[fem.dirichletbc(self._boundary_value, dofs)],
                petsc_options={"ksp_type": "cg", "pc_type": "gamg"}, prefix="ale_extension",
            )
        self._extension.solve(self.displacement)

    def move(self, dt: float) -> None:
        """Displace the nodes by the pending displacement and set u_m = displacement / dt.

        Forms need no recompilation (assembly reads ``mesh.geometry.x``), but geometric search
        structures built before the move (bounding-box trees for point evaluation or
        non-matching interpolation) are stale and must be rebuilt.

        Args:
            dt: duration of the step, > 0.
        """
        dt = require_positive("dt", dt)
        d = self.displacement.x.array.reshape(-1, self.gdim)
        self.mesh.geometry.x[self._node, : self.gdim] += d
        self.velocity.x.array[:] = self.displacement.x.array / dt
        self.displacement.x.array[:] = 0.0
