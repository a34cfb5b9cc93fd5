"""Geometry levels and mesh placement for conservative ALE steps (derived in MOVING.md §1).

The species forms on a moving mesh (``forms/transport.py``) are the conservative ALE statement
d/dt int_{Omega(t)} c v + fluxes relative to the mesh, assembled on one configuration per step with
the other levels mapped to it exactly. :class:`AleGeometry` keeps the node positions of the
accepted levels x^{n-1}, x^n and, for a step to x^{n+1}, sets the mesh velocities and places the
mesh where the scheme assembles:

==========  =======================================  ======================================
scheme      ``mesh.geometry.x`` during the step      kinematics evaluated at
==========  =======================================  ======================================
euler, cn   midpoint x^{n+1/2} = (x^n + x^{n+1})/2   t_{n+1/2} (cn; euler: any time in the step)
bdf2        x^{n+1}                                  t_{n+1}
==========  =======================================  ======================================

A driver's step is::

    ale.begin_step(x_new, dt, scheme)   # u_m, u_m_prev set; mesh at the assembly configuration
    kinematics.update(t_assembly, domain); system.dt.value = dt; system.solve(scheme=scheme)
    flux = integrals.step_flux(name, system.C, system.C_old, scheme=scheme)  # during the step
    ale.end_step()                       # accept: mesh at x^{n+1}, levels shifted
    # or ale.cancel_step()               # reject: mesh back at x^n

(``dt`` must be the value of the species system's dt Constant: the forms' Jacobians use it.)

Each node moves on a straight line over a step, with the vector P1 mesh velocity
u_m = (x^{n+1} - x^n)/dt (:attr:`AleGeometry.velocity`) and, for bdf2,
u_m_prev = (x^n - x^{n-1})/dt (:attr:`AleGeometry.velocity_prev`, with the *current* dt, so the
level x^{n-1} = x^{n+1} - dt u_m - dt u_m_prev is reproduced exactly after a step-size change).
The velocities live in the vector P1 space of the affine coordinate element; its dofs coincide with
the geometry nodes, and the node-for-node map is built and verified coordinate by coordinate.

Positions are arrays ``(n_nodes, gdim)`` over this rank's *local geometry nodes* (owned and ghost,
the rows of ``mesh.geometry.x[:, :gdim]``); the caller gives ghost nodes the same positions as their
owners (a motion evaluated at every local node does). Assembly reads ``mesh.geometry.x``, so
compiled forms follow the mesh without recompilation; geometric search structures (bounding-box
trees, non-matching interpolation data) built before a placement are stale afterwards.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

from typing import NamedTuple

import numpy as np
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femseg.errors import FemsegError, require_choice, require_positive

__all__ = ["AleGeometry", "AleLevels"]

_MOVING_SCHEMES = ("euler", "cn", "bdf2")


class AleLevels(NamedTuple):
    """Positions of the accepted levels (copies): ``x_old, x_older = ale.positions()``.

    Attributes:
        old: level n, ``(n_nodes, gdim)`` over the local geometry nodes.
        older: level n-1, same shape.
    """

    old: np.ndarray
    older: np.ndarray


class AleGeometry:
    """Node positions of the levels x^{n-1}, x^n of a P1 mesh and its placement for a step.

    Args:
        mesh: an affine (degree-1 geometry) mesh, moved in place. Its current node positions
            become both accepted levels (a mesh at rest).

    Attributes:
        mesh: the mesh.
        gdim: geometric dimension.
        V: vector P1 space whose dofs coincide with the geometry nodes.
        velocity: u_m = (x^{n+1} - x^n)/dt of the pending (or last) step; pass it as
            ``TransportTerms(mesh_velocity=ale.velocity)``.
        velocity_prev: u_m_prev = (x^n - x^{n-1})/dt (bdf2); pass it as
            ``TransportTerms(mesh_velocity_prev=ale.velocity_prev)``.
    """

    def __init__(self, mesh: dmesh.Mesh) -> None:
        if mesh.geometry.cmaps[0].degree != 1:
            raise FemsegError("mesh", "ALE motion needs an affine mesh", "geometry degree 1")
        self.mesh = mesh
        self.gdim = mesh.geometry.dim
        self.V = fem.functionspace(mesh, ("Lagrange", 1, (self.gdim,)))
        self.velocity = fem.Function(self.V, name="mesh_velocity")
        self.velocity_prev = fem.Function(self.V, name="mesh_velocity_prev")
        self._node = self._dof_to_node()
        x = self._placed()
        self._older = x.copy()
        self._old = x.copy()
        self._new: np.ndarray | None = None

    def _dof_to_node(self) -> np.ndarray:
        """Geometry node of every owned and ghost dof of ``V``, checked coordinate by coordinate."""
        imap = self.V.dofmap.index_map
        n_dofs = imap.size_local + imap.num_ghosts
        n_nodes = self.mesh.geometry.x.shape[0]
        node_of_dof = np.full(n_dofs, -1, dtype=np.int64)
        node_of_dof[self.V.dofmap.list.ravel()] = self.mesh.geometry.dofmaps[0].ravel()
        bijective = (n_dofs == n_nodes and np.all(node_of_dof >= 0)
                     and np.unique(node_of_dof).size == n_nodes)
        if bijective:
            x_dof = self.V.tabulate_dof_coordinates()[:, : self.gdim]
            x_node = self.mesh.geometry.x[node_of_dof, : self.gdim]
            scale = max(1.0, float(np.abs(x_node).max(initial=0.0)))
            bijective = np.allclose(x_dof, x_node, rtol=0.0, atol=1e-12 * scale)
        if not self.mesh.comm.allreduce(bool(bijective), op=MPI.LAND):
            raise FemsegError("mesh", "P1 dofs do not coincide with the geometry nodes",
                              "an affine Lagrange mesh")
        return node_of_dof

    # -- positions ------------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        """Number of local geometry nodes (owned and ghost)."""
        return self.mesh.geometry.x.shape[0]

    @property
    def pending(self) -> bool:
        """True between :meth:`begin_step` and :meth:`end_step` / :meth:`cancel_step`."""
        return self._new is not None

    def _placed(self) -> np.ndarray:
        return self.mesh.geometry.x[:, : self.gdim].copy()

    def _place(self, x: np.ndarray) -> None:
        self.mesh.geometry.x[:, : self.gdim] = x

    def _check(self, field: str, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        expected = (self.n_nodes, self.gdim)
        if x.shape != expected:
            raise FemsegError(field, f"got shape {x.shape}", f"(local geometry nodes, gdim) = "
                              f"{expected}")
        if not np.all(np.isfinite(x)):
            raise FemsegError(field, "contains NaN or inf", "finite positions")
        return x

    def positions(self) -> AleLevels:
        """Copies of the accepted levels (x^n, x^{n-1}), wherever the mesh is placed."""
        return AleLevels(old=self._old.copy(), older=self._older.copy())

    def _set_velocity(self, f: fem.Function, values: np.ndarray) -> None:
        f.x.array[:] = values[self._node].ravel()

    # -- a step ---------------------------------------------------------------------------------
    def begin_step(self, x_new: np.ndarray, dt: float, scheme: str) -> None:
        """Set u_m, u_m_prev for a step x^n -> ``x_new`` and place the mesh for ``scheme``.

        Calling it again before :meth:`end_step` replaces the pending step (a retry with another
        dt or scheme, e.g. the backward-Euler start of bdf2).

        Args:
            x_new: positions x^{n+1} of the local geometry nodes, ``(n_nodes, gdim)``.
            dt: step length, > 0; the value of the species system's dt Constant.
            scheme: ``"euler"``, ``"cn"`` (mesh at the midpoint) or ``"bdf2"`` (mesh at x^{n+1}).
        """
        x_new = self._check("mesh.positions", x_new)
        dt = require_positive("dt", dt)
        require_choice("numerics.scheme", scheme, _MOVING_SCHEMES)
        self._new = x_new.copy()
        self._set_velocity(self.velocity, (x_new - self._old) / dt)
        self._set_velocity(self.velocity_prev, (self._old - self._older) / dt)
        self._place(0.5 * (self._old + x_new) if scheme in ("euler", "cn") else x_new)

    def end_step(self) -> None:
        """Accept the pending step: the mesh goes to x^{n+1}, levels shift (x^{n-1} <- x^n)."""
        if self._new is None:
            raise FemsegError("ale", "end_step without a pending step", "begin_step first")
        self._older, self._old, self._new = self._old, self._new, None
        self._place(self._old)

    def cancel_step(self) -> None:
        """Reject the pending step (if any): the mesh goes back to x^n, levels unchanged."""
        self._new = None
        self._place(self._old)

    # -- state ----------------------------------------------------------------------------------
    def snapshot(self) -> AleLevels:
        """Copies of the accepted levels, for a rejected adaptive step (:meth:`restore`)."""
        return self.positions()

    def restore(self, levels: AleLevels) -> None:
        """Return to ``levels``; a pending step is dropped, the mesh placed at x^n."""
        old = self._check("mesh.positions", levels.old)
        older = self._check("mesh.positions", levels.older)
        self._old, self._older = old.copy(), older.copy()
        self.cancel_step()

    def reset(self, x: np.ndarray | None = None, *, x_older: np.ndarray | None = None) -> None:
        """Start at ``x`` (default: where the mesh is): after a remesh, or on resume.

        Args:
            x: positions of the level n; the mesh is placed there.
            x_older: positions of the level n-1 (a resumed bdf2 run); default ``x`` (at rest,
                u_m_prev = 0 for the next step). The velocities are zeroed.
        """
        x = self._placed() if x is None else self._check("mesh.positions", x)
        older = x if x_older is None else self._check("mesh.positions", x_older)
        self._older, self._old, self._new = older.copy(), x.copy(), None
        self._place(x)
        self.velocity.x.array[:] = 0.0
        self.velocity_prev.x.array[:] = 0.0

