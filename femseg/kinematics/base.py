"""What a scene's flow gives the species forms: the :class:`Kinematics` protocol.

A kinematics provider owns the flow fields that enter :class:`femseg.forms.transport.TransportTerms`
— material velocity u, shear rate gamma_dot (the factor of the percolation velocity, eqs. 2.5,
3.6, 5.2), the unit normal n_hat along which percolation acts, the layer indicator chi (1 where
segregation acts) and the diffusivity D (constant, or eq. 5.5) — as UFL expressions or
finite-element Functions on one :class:`~femseg.domain.Domain`.

``update(t, domain)`` sets their values for time ``t`` on the domain's *current* geometry (a
moving mesh changes the node coordinates, not the forms). When it is given a different domain
(a remesh), the provider rebuilds its Functions on the new mesh; the caller then rebuilds the
forms that use them. Nothing is recompiled between updates on one domain.

:class:`StreamFunctionFlow` is the shared device of the closed-streamline and moving-layer
scenes (tumbler, wedge front, hopper discharge): a velocity written as the curl of a continuous
P2 stream function psi, u = (d psi/dz, -d psi/dx). Its P1 (discontinuous) velocity is exactly
divergence-free in every cell, its normal component is continuous across every facet, and a
straight boundary on which psi is constant is an exact discrete streamline — so a constant
concentration is an exact discrete solution and closed-domain budgets hold to round-off.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
import ufl
from dolfinx import fem

from femseg.domain import Domain

__all__ = ["Kinematics", "StreamFunctionFlow"]


@runtime_checkable
class Kinematics(Protocol):
    """Flow fields for the species forms on one domain (see the module docstring).

    Attributes:
        velocity: material velocity u (UFL vector of the geometric dimension).
        shear_rate: gamma_dot, UFL scalar or float.
        normal: unit vector n_hat of percolation (UFL vector).
        layer_indicator: chi, UFL scalar or float (1 where segregation acts).
        diffusivity: D (UFL scalar, Constant or Function).
        diffusion: ``"isotropic"`` (K = D I) or ``"normal"`` (K = D n n^T).
    """

    velocity: Any
    shear_rate: Any
    normal: Any
    layer_indicator: Any
    diffusivity: Any
    diffusion: str

    def update(self, t: float, domain: Domain) -> None:
        """Set the fields for time ``t`` on ``domain``'s current geometry (rebuild on a new one)."""
        ...


class StreamFunctionFlow:
    """A P2 stream function psi on a domain and its velocity curl psi = (d psi/dz, -d psi/dx).

    Args:
        domain: a 2-D domain with an affine (degree-1) geometry.
        name: name of the psi Function (shown in ParaView).

    Attributes:
        psi: the P2 stream function.
        velocity: UFL vector ``(psi.dx(1), -psi.dx(0))``.
    """

    def __init__(self, domain: Domain, *, name: str = "psi") -> None:
        if domain.gdim != 2:
            raise ValueError("a stream function needs a 2-D domain")
        self.domain = domain
        self.space = fem.functionspace(domain.mesh, ("Lagrange", 2))
        self.psi = fem.Function(self.space, name=name)
        self.velocity = ufl.as_vector((self.psi.dx(1), -self.psi.dx(0)))

    def dof_coordinates(self) -> np.ndarray:
        """Current coordinates of the P2 dofs (owned and ghost), shape ``(ndofs, 2)``.

        Computed from the mesh geometry on every call, so it follows a moving mesh.
        """
        return self.space.tabulate_dof_coordinates()[:, :2]

    def boundary_dofs(self, *names: str) -> np.ndarray:
        """P2 dofs on the named boundaries (or interfaces) of the domain."""
        fdim = self.domain.tdim - 1
        facets = np.concatenate([self.domain.facets(n) for n in names]) if names else \
            np.empty(0, dtype=np.int32)
        return fem.locate_dofs_topological(self.space, fdim, facets)

    def set(self, values: Callable[[np.ndarray], np.ndarray] | np.ndarray, *,
            dofs: np.ndarray | None = None) -> None:
        """Set psi at (a subset of) its dofs from ``fn(xz) -> (n,)`` or an array.

        Args:
            values: callable on dof coordinates of shape ``(n, 2)``, or the values themselves.
            dofs: the dofs to set (default all owned and ghost dofs).
        """
        dofs = np.arange(self.psi.x.array.size) if dofs is None else np.asarray(dofs)
        if callable(values):
            values = values(self.dof_coordinates()[dofs])
        self.psi.x.array[dofs] = np.asarray(values, dtype=float)
