"""Steady flowing-layer solvers shared by the chute (ch. 2) and bounded-heap (ch. 3) scenes.

Both scenes solve, on the layer ``x~ in [x_0, x_end]``, ``z~ in [z_bot, z_top]``, the steady
dimensionless transport equation without streamwise diffusion (eq. 2.14; eq. 3.9 for the heap)

    d(u~ c_i)/dx~ + d(w~ c_i)/dz~ + d(w_p,i c_i)/dz~ = (1/Pe) d2c_i/dz~2,
    w_p,i = gamma~ sum_j S_ij c_j                                        (eqs. 2.5, 3.6),

with ``S`` the scene's *already scaled* antisymmetric matrix (``kappa_ij`` for the chute, eq. 2.14;
``Lambda``-scaled for the heap), zero total normal flux at the free surface (eq. 2.15), either zero
flux (chute) or advective outflow ``(w~.n) c_i`` (heap deposition, ``w~ < 0``) through the layer
bottom, and the inlet profiles ``c_in,i(z~)`` at ``x~ = x_0``.

The layer kinematics are separable (:class:`LayerKinematics`): ``u~ = a(x~) U(z~)``,
``gamma~ = a(x~) |dU/dz~|``, ``w~ = W(z~)`` with ``a(x~) = 1 + slope x~`` — the chute profiles of
eqs. (2.20, 2.22) (``a = 1``, ``W = 0``) and the heap of eq. (E.3) (``a = 1 - x~``, ``W' = U``).
The shear rate entering the forms is always the z~-derivative of the velocity entering the forms:
of the P1 interpolant of ``U`` (the chute: ``gamma~`` is then the exact cell mean of ``dU/dz~``,
so the relaxed Bagnold shear ``(1 - z~)^(beta - 1)`` loses nothing in the last cell and the free
surface node converges at second order), or of the exact UFL expression (the heap: continuity
``d(u~)/dx~ + d(w~)/dz~ = 0`` holds at every quadrature point, so ``sum_i c_i = 1`` is an exact
discrete solution).

Two discretisations of the same weak form (:mod:`femseg.forms.transport`) are offered:

* :func:`march_layer` — x~ is time-like, so the equation is marched on a 1-D P1 mesh in ``z~``
  (:func:`femseg.marching.march`). Because the kinematics are separable, every operator of the
  semi-discrete system is fixed in x~ up to the scalar factor ``a(x~)``: :class:`LayerSystem`
  assembles the mass, transport and segregation parts once from the UFL forms (the segregation
  term as a precomputed trilinear map of the segregation sums) and forms each stage's equations
  with banded algebra — no assembly at any station. Species are coupled in one banded Newton
  solve (few species) or iterated by Picard sweeps of decoupled tridiagonal solves (many species);
  the crossover :data:`NEWTON_MAX_SPECIES` was measured (BENCHMARKS.md). The streamwise flux
  ``int u~ c_i dz~`` changes by exactly the deposited flux.
* :func:`solve_layer_2d` — the steady problem on the ``nx x nz`` rectangle (P1,
  ``diffusion="normal"``, weak inflow ``(u.n) c_in`` at ``x~ = x_0``, advective outflow at
  ``x~ = x_end`` and optionally at the bottom), solved by Picard iteration on the lagged
  percolation velocity.

Inlets are imposed by a *flux-conserving projection* (:func:`inlet_projection`): each node gets
the u~-weighted mean of the inlet over its hat function, so every species enters with its exact
streamwise flux, values stay within the inlet's range and ``sum c = 1`` holds at every node; the
inflow flux used in the budgets is that of the projection.

The guard is measured, not predicted: both paths compute first and then check that
``-1e-3 <= c <= 1 + 1e-3`` (:data:`BOUNDS_TOLERANCE`) on every species, node and station. A result
outside is refused with a :class:`FemsegError` naming the setting to change (:func:`bounds_error`):
the cells across the layer when the segregation cell Peclet number ``Pe_h`` (:func:`cell_peclet`)
exceeds 1 (with a count larger than the one in use), otherwise the x~-scheme or its tolerance (the
2-D path: the direction — along or across the layer — whose cell-to-cell jump at the worst node is
larger). The Peclet number alone refuses nothing: Galerkin in z~ is often bounded above Pe_h = 1.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack
import scipy.sparse as sp
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI

from femseg.errors import FemsegError, require_choice, require_int, require_positive
from femseg.forms.transport import SpeciesData, TransportTerms, species_step_form
from femseg.marching import MarchControl, MarchReport, MarchStep, StageFailure, march
from femseg.species import PicardOptions, SpeciesIntegrals, SpeciesSystem, local_extremes

__all__ = [
    "BOUNDS_TOLERANCE",
    "COUPLINGS",
    "NEWTON_MAX_SPECIES",
    "LayerKinematics",
    "LayerSolution",
    "LayerSystem",
    "bounds_error",
    "cell_peclet",
    "march_layer",
    "required_cells",
    "solve_layer_2d",
]

BOUNDS_TOLERANCE = 1e-3
"""Allowed overshoot of ``c`` outside ``[0, 1]`` before a run is declared non-physical."""

COUPLINGS = ("auto", "newton", "picard")
NEWTON_KAPPA = 0.1
NEWTON_MAX_SPECIES = 16
"""``coupling="auto"``: coupled Newton up to this many species, Picard sweeps above (measured)."""

_BOTTOM, _TOP, _INLET, _OUTLET = 1, 2, 3, 4
Profile = Callable[[np.ndarray], np.ndarray]
UflProfile = Callable[[ufl.core.expr.Expr], ufl.core.expr.Expr]


@dataclass(frozen=True, slots=True, kw_only=True)
class LayerKinematics:
    """Separable layer kinematics ``u~ = a(x~) U(z~)``, ``gamma~ = a(x~) |U'(z~)|``, ``w~ = W(z~)``.

    ``a(x~) = 1 + slope x~``; continuity ``d(u~)/dx~ + d(w~)/dz~ = slope U + W' = 0``.

    Attributes:
        u: the profile ``U(z~)`` (NumPy).
        w: ``W(z~)`` (NumPy), or None for ``w~ = 0``.
        slope: the streamwise factor's slope (0 for a chute, -1 for the heap of eq. E.3).
        u_ufl, w_ufl: UFL versions of ``U`` and ``W`` of a depth expression. When given, the
            forms use them (exact kinematics, quadrature-order accurate, shear = UFL derivative);
            otherwise ``U`` and ``W`` enter as P1 interpolants and the shear rate is the
            derivative of the interpolated velocity (piecewise constant: exact cell means).
    """

    u: Profile
    w: Profile | None = None
    slope: float = 0.0
    u_ufl: UflProfile | None = None
    w_ufl: UflProfile | None = None

    @property
    def exact(self) -> bool:
        """Whether the forms use the UFL expressions."""
        return self.u_ufl is not None

    def factor(self, x: float | np.ndarray) -> float | np.ndarray:
        """The streamwise factor ``a(x~)``."""
        return 1.0 + self.slope * np.asarray(x, dtype=float)

    def normal(self, z: np.ndarray) -> np.ndarray:
        """``W(z~)`` (zeros when not given)."""
        z = np.asarray(z, dtype=float)
        return np.zeros_like(z) if self.w is None else np.asarray(self.w(z), dtype=float)

    def evaluate(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(u~, w~)`` at points ``(x~, z~)`` (broadcast)."""
        x, z = np.broadcast_arrays(np.asarray(x, float), np.asarray(z, float))
        return self.factor(x) * np.asarray(self.u(z), float), self.normal(z)

    def profiles(self, z: ufl.core.expr.Expr, V: fem.FunctionSpace,
                 depth: np.ndarray) -> tuple[ufl.core.expr.Expr, ufl.core.expr.Expr]:
        """UFL ``(U, W)`` on the mesh of ``V``: exact expressions of ``z`` or P1 interpolants.

        Args:
            z: the depth coordinate as a UFL expression.
            V: scalar P1 space (for the interpolants).
            depth: depth of every dof of ``V``.
        """
        if self.exact:
            U = self.u_ufl(z)
        else:
            U = fem.Function(V, name="U")
            U.x.array[:] = self.u(depth)
        if self.w_ufl is not None:
            W = self.w_ufl(z)
        elif self.w is not None:
            W = fem.Function(V, name="W")
            W.x.array[:] = self.w(depth)
        else:
            W = 0.0 * z
        return U, W

    def discrete_shear_max(self, z_nodes: np.ndarray) -> float:
        """``max |U'|`` as the march sees it: cell means (interpolant) or node values (exact)."""
        u = np.asarray(self.u(z_nodes), dtype=float)
        means = np.abs(np.diff(u) / np.diff(z_nodes))
        if self.exact:
            fine = np.linspace(z_nodes[0], z_nodes[-1], 8 * z_nodes.size + 1)
            uf = np.asarray(self.u(fine), dtype=float)
            means = np.abs(np.gradient(uf, fine))
        return float(means.max())


@dataclass(slots=True, kw_only=True)
class LayerSolution:
    """Result of a steady layer solve, gathered on every rank.

    Attributes:
        path: ``"march"`` or ``"2d"``.
        x: streamwise stations (march: the recorded stations; 2-D: the mesh columns).
        z: node coordinates in ``z~`` (sorted).
        c: concentrations, shape ``(len(x), len(z), n_species)``.
        streamwise_flux: ``int u~ c_i dz~`` at each station, shape ``(len(x), n)``.
        deposition: bottom outflow rate ``-(w~ c_i)`` at ``z_bot`` per unit ``x~`` at each station
            (march) — zero for a wall bottom; 2-D: the total through the bottom in ``budget``.
        budget: per species ``inflow``, ``deposited``, ``outflow`` (at ``x_end``) totals and the
            relative ``error`` = (inflow - deposited - outflow) / max(|inflow|, tiny).
        sum_drift: ``max |sum_i c_i - 1|``.
        bounds: global (min, max) of ``c`` (march: over every step, not only the recorded ones).
        picard_iterations: nonlinear iterations per step (march: Newton or Picard per x-step;
            2-D: one entry).
        linear_iterations: total KSP iterations (2-D).
        dofs: global number of scalar dofs per species.
        cell_peclet: ``Pe_h`` of the segregation velocity on this mesh.
        march: the march's step report (steps taken, rejected, ...), or None.
        step_x: march: the accepted stations ``x_0, x_1, ...``; step_deposit: the deposit of
            every species in each step (stage-weighted outflow), shape ``(steps, n)``.
        functions: 2-D path only, the species :class:`dolfinx.fem.Function` objects.
    """

    path: str
    x: np.ndarray
    z: np.ndarray
    c: np.ndarray
    streamwise_flux: np.ndarray
    deposition: np.ndarray
    budget: dict[str, np.ndarray]
    sum_drift: float
    bounds: tuple[float, float]
    picard_iterations: list[int]
    linear_iterations: int
    dofs: int
    cell_peclet: float
    march: MarchReport | None = None
    step_x: np.ndarray | None = None
    step_deposit: np.ndarray | None = None
    functions: list = field(default_factory=list)

    @property
    def conservation_error(self) -> np.ndarray:
        """Relative budget error per species."""
        return self.budget["error"]

    def at(self, x: float) -> np.ndarray:
        """Profiles ``(len(z), n)`` at the stored station closest to ``x``."""
        return self.c[int(np.argmin(np.abs(self.x - x)))]


def cell_peclet(segregation: np.ndarray, gamma_max: float, peclet: float, h: float) -> float:
    """Cell Peclet number of the percolation velocity, ``max|S| gamma_max h Pe / 2``.

    ``max|S| gamma_max`` bounds ``|w_p,i| = gamma~ |sum_j S_ij c_j|`` for ``c_j >= 0``,
    ``sum_j c_j = 1`` (eq. 3.6).
    """
    return float(np.abs(segregation).max() * gamma_max * h * peclet / 2.0)


def required_cells(segregation: np.ndarray, gamma_max: float, peclet: float,
                   depth: float) -> int:
    """Smallest number of cells across a layer of thickness ``depth`` with ``Pe_h <= 1``."""
    return max(1, math.ceil(np.abs(segregation).max() * gamma_max * peclet * depth / 2.0 - 1e-12))


def bounds_error(bounds: tuple[float, float], *, pe_h: float, cells: int, need: int,
                 cells_field: str, scheme: str | None = None, tol: float | None = None,
                 along: tuple[str, int] | None = None) -> FemsegError | None:
    """The error to raise for a solution outside ``[-BOUNDS_TOLERANCE, 1 + BOUNDS_TOLERANCE]``.

    The setting named is the one the measurement points to, and its hint is always a change:

    * ``along = (field, cells)`` (2-D: the largest jump at the worst node is along x~): that
      field, with twice the cells;
    * ``Pe_h > 1`` (Galerkin across the layer under-resolved): ``cells_field`` with
      ``max(need, 2 cells)`` cells;
    * else the x~-scheme ``cn`` (not L-stable: ``esdirk4``), or a tolerance ten times smaller
      than ``tol`` (adaptive schemes), or twice the cells across the layer.

    Returns:
        None if the bounds hold, else the :class:`FemsegError`.
    """
    lo, hi = bounds
    slack = BOUNDS_TOLERANCE
    finite = bool(np.isfinite(lo) and np.isfinite(hi))
    if finite and lo >= -slack and hi <= 1.0 + slack:
        return None
    what = ("the solution is not finite" if not finite else
            f"concentration left [0, 1] (min {lo:.3e}, max {hi:.3e}; allowed overshoot {slack:g})")
    if along is not None:
        field_along, n_along = along
        return FemsegError(field_along, f"{what}: at the worst node the largest jump is along the "
                           f"layer ({n_along} cells)",
                           f">= {2 * n_along} cells along the layer (refine {field_along})")
    if pe_h > 1.0:
        return FemsegError(cells_field, f"{what}: {cells} cells across the layer leave the "
                           f"segregation layers under-resolved (cell Peclet number {pe_h:.3g} > 1)",
                           f">= {max(need, 2 * cells)} cells across the layer (refine "
                           f"{cells_field})")
    if scheme == "cn":
        return FemsegError("numerics.scheme", f"{what}: Crank-Nicolson is not L-stable and "
                           "oscillates at the inlet", "scheme = 'esdirk4' (adaptive, L-stable) or "
                           "'euler'")
    if tol is not None:
        return FemsegError("numerics.tol", f"{what} at x~-tolerance {tol:g}",
                           f"numerics.tol <= {tol / 10:g}")
    return FemsegError(cells_field, f"{what} with {cells} cells across the layer (cell Peclet "
                       f"number {pe_h:.3g})", f">= {2 * cells} cells across the layer (refine "
                       f"{cells_field})")


INLET_SUBSAMPLES = (16, 4096)
"""Midpoint sub-points per cell of the inlet projection: every cell, then the cells where the
inlet is not constant (a step inside a cell is placed to h/4096)."""


def inlet_projection(inlet, z: np.ndarray, n: int, weight: Profile) -> np.ndarray:
    """Flux-conserving nodal inlet values ``(len(z), n)`` on the sorted nodes ``z``.

    ``c_k = int w c_in phi_k dz / int w phi_k dz`` (P1 hats ``phi_k``, weight ``w = U``,
    midpoint sub-points :data:`INLET_SUBSAMPLES`): the lumped streamwise flux
    ``sum_k (int U phi_k) c_k`` of every species equals its inlet flux ``int U c_in dz``, values
    stay in the inlet's range and ``sum_i c_i = 1`` at every node. Nodal interpolation of a step
    inlet (eq. 2.21) misplaces each species' flux by up to half a cell, an O(h) error that the
    whole layer downstream inherits (measured: the inverted inlet at Pe = 1000 then converged at
    first order).

    Raises:
        FemsegError: a profile of the wrong shape or not finite.
    """
    num, den = np.zeros((z.size, n)), np.zeros(z.size)
    cells = np.arange(z.size - 1)
    for level, sub in enumerate(INLET_SUBSAMPLES):
        t = (np.arange(sub) + 0.5) / sub
        h = z[cells + 1] - z[cells]
        zq = (z[cells, None] + h[:, None] * t[None, :]).ravel()
        values = np.asarray(inlet(zq), dtype=float)
        if values.shape != (n, zq.size):
            raise FemsegError("inlet", f"inlet profile has shape {values.shape}",
                              f"an array of shape (n_species={n}, n_points)")
        if not np.all(np.isfinite(values)):
            raise FemsegError("inlet", "inlet profile is not finite", "finite concentrations")
        values = values.reshape(n, cells.size, sub)
        varies = np.ptp(values, axis=2).max(axis=0) > 0.0
        keep = ~varies if level + 1 < len(INLET_SUBSAMPLES) else np.ones(cells.size, bool)
        w = np.asarray(weight(zq), dtype=float).reshape(cells.size, sub) * (h / sub)[:, None]
        for phi, shift in ((1.0 - t, 0), (t, 1)):  # the two hats of each cell
            np.add.at(num, cells[keep] + shift,
                      np.einsum("ep,iep->ei", (w * phi)[keep], values[:, keep]))
            np.add.at(den, cells[keep] + shift, (w * phi)[keep].sum(axis=1))
        cells = cells[~keep]
        if not cells.size:
            break
    return num / np.maximum(den, 1e-300)[:, None]


def _gather_sorted(comm, coords: np.ndarray, values: np.ndarray):
    """Allgather owned ``coords`` (k, d) and ``values`` (k, ...) and sort lexicographically."""
    coords = np.concatenate(comm.allgather(coords))
    values = np.concatenate(comm.allgather(values))
    order = np.lexsort(coords.T[::-1])
    return coords[order], values[order]


def _check_inputs(segregation, peclet, supg, z_range, choices):
    S = np.asarray(segregation, dtype=float)
    if S.ndim != 2 or S.shape[0] != S.shape[1] or not np.allclose(S, -S.T):
        raise FemsegError("segregation", f"got shape {S.shape}", "an antisymmetric square matrix")
    peclet = require_positive("Pe", peclet)
    require_choice("numerics.supg", supg, choices)
    z_bot, z_top = (float(v) for v in z_range)
    if not z_top > z_bot:
        raise FemsegError("z_range", f"got {z_range}", "z_bot < z_top")
    return S, peclet, z_bot, z_top


# -- the semi-discrete 1-D layer -------------------------------------------------------------

def _band_matvec(ab: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``X C`` for a tridiagonal ``X`` in LAPACK band storage ``ab`` (3, N[, n]); C (N, n)."""
    if ab.ndim == 2:
        ab = ab[:, :, None]
    P = ab * C  # P[b, m] = X[m - (1 - b), m] c[m]
    y = P[1]
    y[:-1] += P[0, 1:]
    y[1:] += P[2, :-1]
    return y


def _to_bands(A: sp.spmatrix, order: np.ndarray) -> np.ndarray:
    """Band storage (3, N) of the tridiagonal matrix ``A`` in the node order ``order``."""
    A = sp.csr_matrix(A)[order][:, order].tocoo()
    offset = A.col - A.row
    if np.any(np.abs(offset) > 1):
        raise FemsegError("numerics", "the 1-D operator is not tridiagonal", "a P1 interval mesh")
    ab = np.zeros((3, A.shape[0]))
    np.add.at(ab, (1 - offset, A.col), A.data)
    return ab


class LayerSystem:
    """The semi-discrete layer equation on a 1-D P1 mesh in z~, assembled once from the forms.

    For species i (nodal vector c_i, z~-sorted), eq. (2.14)/(3.9) reads

        d(a(x) M c_i)/dx = R_i = -(A c_i + a(x) T(s_i) c_i),      s_i = sum_j S_ij c_j,

    with ``M`` the u~-weighted (SUPG) mass matrix, ``A`` the w~-advection, diffusion and outflow
    operator and ``T(s)`` the segregation operator, linear in the P1 segregation sum ``s``. ``M``
    and ``A`` are assembled from :func:`~femseg.forms.transport.species_step_form` (``M`` as the
    difference of the backward-Euler form with ``dt = 1`` and the steady form), ``T`` as the
    precomputed linear map ``vec(T(s)) = T_map s`` from three assemblies of the split segregation
    form (a distance-2 colouring of the interval's nodes). Nothing is assembled afterwards.

    Implements :class:`femseg.marching.MarchSystem`. A stage solves
    ``G(C) = a M C + beta (A C + a T(S C) C) - rhs = 0`` either by Newton on all species at once
    (``coupling="newton"``: banded LU of the node-major Jacobian with bandwidth 2n - 1; the
    Jacobian of ``T(s_i) c_i`` is ``T(s_i) dc_i + T(c_i) S dc``, T being symmetric in its two
    arguments) or by Picard sweeps (``"picard"``: the segregation sums lagged, all species'
    tridiagonal systems in one LAPACK call per sweep). Both leave the linear part of ``G`` summed
    over nodes exactly zero, so the flux budget is exact whatever the iteration tolerance.

    Args:
        kinematics: separable layer kinematics.
        segregation: scaled antisymmetric matrix ``S`` (n x n).
        peclet: ``Pe`` (the normal diffusivity is ``1/Pe``).
        n_cells: cells across the layer.
        z_range: ``(z_bot, z_top)``.
        bottom: ``"wall"`` (zero total flux) or ``"outflow"`` (deposition ``(w~.n) c``).
        supg: ``"bulk"`` only: SUPG along w~ with the step-independent tau (Galerkin for the
            chute's w~ = 0); the segregation direction is Galerkin and its bounds are checked.
        coupling: ``"newton"``, ``"picard"`` or ``"auto"`` (:data:`NEWTON_MAX_SPECIES`).
        picard: tolerance (max nodal change) and iteration limit of the stage solves.
        quadrature_degree: quadrature degree of every integral.
        mass: ``"lumped"`` (default: the row sums of ``M`` on its diagonal, so ``M 1``, the
            budgets and ``sum c = 1`` are unchanged) or ``"consistent"``. The consistent matrix
            is 1.5x more accurate on fig. 2.4 but not monotone: from a step inlet (eq. 2.21) the
            semi-discrete solution itself undershoots by 2 % before the step smooths out (Pe =
            100, 100 cells), which a marcher that resolves it (esdirk4) exposes; lumped, it
            stays within [0, 1] whenever Pe_h <= 1.
    """

    def __init__(self, kinematics: LayerKinematics, *, segregation: np.ndarray, peclet: float,
                 n_cells: int, z_range: tuple[float, float], bottom: str = "wall",
                 supg: str = "bulk", coupling: str = "auto",
                 picard: PicardOptions = PicardOptions(tol=1e-10),
                 quadrature_degree: int = 4, mass: str = "lumped") -> None:
        S, peclet, z_bot, z_top = _check_inputs(segregation, peclet, supg, z_range, ("bulk",))
        require_choice("numerics.mass", mass, ("lumped", "consistent"))
        require_choice("numerics.coupling", coupling, COUPLINGS)
        require_choice("bottom", bottom, ("wall", "outflow"))
        self.kinematics, self.S, self.n = kinematics, S, S.shape[0]
        self.coupling = coupling if coupling != "auto" else (
            "newton" if self.n <= NEWTON_MAX_SPECIES else "picard")
        self.picard = picard
        msh = mesh.create_interval(MPI.COMM_SELF, n_cells, [z_bot, z_top])
        V = fem.functionspace(msh, ("Lagrange", 1))
        # coordinates may overshoot the range by round-off: never evaluate (1 - z~)^beta beyond it
        depth = np.clip(V.tabulate_dof_coordinates()[:, 0], z_bot, z_top)
        self.order = np.argsort(depth)
        self.z = depth[self.order]
        self.N = self.z.size
        zeta = ufl.SpatialCoordinate(msh)[0]
        U, W = kinematics.profiles(zeta, V, depth)
        facets = [mesh.locate_entities_boundary(msh, 0, lambda p, zz=zz: np.isclose(p[0], zz))
                  for zz in (z_bot, z_top)]
        idx = np.concatenate(facets).astype(np.int32)
        val = np.concatenate([np.full(f.size, t, np.int32) for f, t in zip(facets, (_BOTTOM, _TOP))])
        perm = np.argsort(idx)
        tags = mesh.meshtags(msh, 0, idx[perm], val[perm])
        metadata = {"quadrature_degree": quadrature_degree}
        terms = TransportTerms(
            velocity=ufl.as_vector([W]), shear_rate=abs(ufl.grad(U)[0]),
            normal=ufl.as_vector([1.0]), diffusivity=fem.Constant(msh, 1.0 / peclet),
            dx=ufl.dx(domain=msh, metadata=metadata),
            ds=ufl.ds(domain=msh, subdomain_data=tags, metadata=metadata),
            outflow=(_BOTTOM,) if bottom == "outflow" else (), supg=supg, supg_time_term=False)
        data = SpeciesData(seg=fem.Function(V, name="seg_sum"), c_old=fem.Function(V))
        steady = species_step_form(V, terms, data, scheme="steady", split=True)
        euler = species_step_form(V, terms, data, scheme="euler", dt=fem.Constant(msh, 1.0),
                                  mass=U, split=True)

        def matrix(form) -> sp.csr_matrix:
            return fem.assemble_matrix(fem.form(form)).to_scipy()

        A = matrix(steady[0])
        self.A = _to_bands(A, self.order)
        self.M = _to_bands(matrix(euler[0]) - A, self.order)
        if mass == "lumped":  # the row sums on the diagonal: M 1 (hence continuity) unchanged
            self.M = np.stack([np.zeros(self.N), _band_matvec(self.M, np.ones((self.N, 1)))[:, 0],
                               np.zeros(self.N)])
        self.T_map = self._segregation_map(steady[1], data.seg, V)
        self.outflow_weights = self.A.sum(axis=0)  # column sums: 1^T A
        self.flux_weights = self.M.sum(axis=0)
        self._last: tuple | None = None
        self._lu: tuple | None = None
        self._rate = 1.0  # contraction rate of the last Newton iteration (Hairer's test)
        self.newton_tol = 0.0  # Newton stops at max(picard.tol, newton_tol) (march_layer sets it)
        self._newton_index = self._newton_pattern() if self.coupling == "newton" else None

    def _segregation_map(self, a_seg, seg: fem.Function, V) -> sp.csr_matrix:
        """``T_map`` (3N x N): band entry (b, m) of ``T(s)`` = row ``b N + m`` of ``T_map s``.

        In 1-D P1 the nodes ``l = 0, 1, 2 (mod 3)`` are a distance-2 colouring: an entry (k, m) of
        ``T(s)`` gathers the nodes of the cells containing k and m, which have distinct colours, so
        each entry of the assembly with ``s`` = indicator of one colour belongs to one node.
        """
        N, rank = self.N, np.empty(self.N, dtype=np.int64)
        rank[self.order] = np.arange(N)  # sorted position of every dof
        form = fem.form(a_seg)
        rows, cols, vals = [], [], []
        m = np.arange(N)
        for colour in range(3):
            seg.x.array[:] = (rank % 3 == colour).astype(float)
            ab = _to_bands(fem.assemble_matrix(form).to_scipy(), self.order)
            for b in range(3):
                k = m - (1 - b)  # the entry (k, m) of band row b
                inside = (k >= 0) & (k < N)
                mm, kk = m[inside], k[inside]
                nodes = ([mm - 1, mm, mm + 1] if b == 1
                         else [np.minimum(kk, mm), np.maximum(kk, mm)])
                for node in nodes:
                    pick = (node >= 0) & (node < N) & (node % 3 == colour)
                    rows.append(b * N + mm[pick])
                    cols.append(node[pick])
                    vals.append(ab[b, mm[pick]])
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(3 * N, N))

    # -- MarchSystem ---------------------------------------------------------------------------
    def segregation_bands(self, V: np.ndarray) -> np.ndarray:
        """Bands (3, N, n) of ``T(v_i)`` for the columns of ``V`` (N, n)."""
        return (self.T_map @ V).reshape(3, self.N, -1)

    def flux(self, x: float, C: np.ndarray) -> np.ndarray:
        """``a(x) M C``."""
        return self.kinematics.factor(x) * _band_matvec(self.M, C)

    def rate(self, x: float, C: np.ndarray) -> np.ndarray:
        """``-(A C + a(x) T(S C) C)`` (eq. 2.14 / 3.9 semi-discrete)."""
        TS = self.segregation_bands(C @ self.S.T)
        return -(_band_matvec(self.A, C) + self.kinematics.factor(x) * _band_matvec(TS, C))

    def solve_stage(self, x: float, beta: float, rhs: np.ndarray,
                    guess: np.ndarray) -> tuple[np.ndarray, int]:
        """Solve ``a M C + beta (A C + a T(S C) C) = rhs`` (Newton or Picard)."""
        a = float(self.kinematics.factor(x))
        base = a * self.M + beta * self.A  # (3, N)
        solve = self._newton if self.coupling == "newton" else self._picard
        return solve(a, beta, base, rhs, guess)

    def filter_error(self, E: np.ndarray) -> np.ndarray:
        """The last stage's linear operator applied inversely to a flux error ``E`` (N, n)."""
        kind, *factors = self._last
        if kind == "newton":
            lu, piv, kl, ku = factors
            out, _ = lapack.dgbtrs(lu, kl, ku, E.ravel(), piv)
            return out.reshape(E.shape)
        dl, d, du, du2, piv = factors
        out, _ = lapack.dgttrs(dl, d, du, du2, piv, E.T.reshape(-1, 1))
        return out.reshape(self.n, self.N).T

    def violation(self, C: np.ndarray) -> float:
        """How far the concentrations lie outside [0, 1]."""
        return max(0.0, -float(C.min()), float(C.max()) - 1.0)

    def _converged(self, change: float, tol: float | None = None) -> bool:
        if not np.isfinite(change):
            raise StageFailure("non-finite iterate")
        return change < (self.picard.tol if tol is None else tol)

    def _jacobian(self, a: float, beta: float, base: np.ndarray, C: np.ndarray):
        """LU factors of the node-major banded Jacobian of ``G`` at ``C``."""
        n = self.n
        kl, ku, target, source, diagonal = self._newton_index
        TS = self.segregation_bands(C @ self.S.T)
        TC = self.segregation_bands(C)
        values = (beta * a) * TC[..., :, None] * self.S  # (3, N, n, n): T(c_i) S_ij
        values.reshape(-1, n * n)[:, diagonal] += (base[:, :, None] + beta * a * TS).reshape(-1, n)
        ab = np.zeros((2 * kl + ku + 1, self.N * n))
        ab.reshape(-1)[target] = values.reshape(-1)[source]
        lu, piv, info = lapack.dgbtrf(ab, kl, ku)
        if info != 0:
            raise StageFailure(f"singular Jacobian (dgbtrf info {info})")
        return lu, piv

    def _newton(self, a, beta, base, rhs, C):
        """Newton on all species at once. The LU of an earlier Jacobian (same ``a`` and
        ``beta``: the stages of one step, or the steps of a fixed-step march) is reused while the
        iteration contracts by at least 1/2 per iteration; otherwise the Jacobian is refreshed at
        the current iterate (plain Newton). A stage fails after ``picard.max_iterations`` or once
        fresh Jacobians stop contracting three times in a row."""
        kl, ku = self._newton_index[:2]
        lu = self._lu
        if lu is not None and (beta != lu[2] or a != lu[3]):
            # reusing a factorisation with another mass or step factor would leave the linear,
            # flux-budget part of G (and the sum-c part) unsolved by ~(a - a_lu) M dC
            lu = None
        fresh = lu is None
        if fresh:
            lu = (*self._jacobian(a, beta, base, C), beta, a)
            self._rate = 1.0
        previous, stalls = None, 0
        tol = max(self.picard.tol, self.newton_tol)
        for k in range(1, self.picard.max_iterations + 1):
            D = base[:, :, None] + (beta * a) * self.segregation_bands(C @ self.S.T)
            G = _band_matvec(D, C) - rhs
            dC, _ = lapack.dgbtrs(lu[0], kl, ku, -G.ravel(), lu[1])
            change = float(np.abs(dC).max())
            if not np.isfinite(change):
                break
            C = C + dC.reshape(C.shape)
            rate = self._rate if previous is None else change / max(previous, 1e-300)
            tiny = change < 0.1 * tol  # round-off makes the rate of tiny changes noise
            if previous is not None and rate > 0.5 and not tiny:
                stalls = stalls + 1 if fresh and rate > 1.0 else 0
                if stalls == 3:
                    break
                lu, fresh, previous = (*self._jacobian(a, beta, base, C), beta, a), True, None
                self._rate = 1.0
                continue
            if previous is not None:
                self._rate = max(rate, 0.01)
            previous = change
            left = change * rate / (1.0 - rate) if rate < 1.0 else np.inf  # error left
            if left < tol or tiny:
                self._lu = lu
                self._last = ("newton", lu[0], lu[1], kl, ku)
                return C, k
        self._lu = None
        raise StageFailure("Newton did not converge")

    def _newton_pattern(self):
        """Index maps of the node-major banded Jacobian: entry (b, m, i, j) of the species-blocked
        bands -> LAPACK band storage (``dgbtrf`` layout, ``kl = ku = 2 n - 1``)."""
        n, N = self.n, self.N
        kl = ku = max(1, 2 * n - 1)
        b, m, i, j = np.meshgrid(np.arange(3), np.arange(N), np.arange(n), np.arange(n),
                                 indexing="ij")
        k = m - (1 - b)
        valid = ((k >= 0) & (k < N)).ravel()
        r, q = (k * n + i).ravel(), (m * n + j).ravel()
        target = np.ravel_multi_index((kl + ku + r[valid] - q[valid], q[valid]),
                                      (2 * kl + ku + 1, N * n))
        return kl, ku, target, np.flatnonzero(valid), np.arange(n) * (n + 1)

    def _picard(self, a, beta, base, rhs, C):
        """Picard sweeps: the segregation sums lagged, all species' tridiagonal systems in one
        LAPACK call (Jacobi order). Anderson mixing of the last sweeps was tried: 8 % fewer sweeps
        on the 50-species heap, each dearer, so no gain."""
        n, N = self.n, self.N
        rhs_t = rhs.T.reshape(-1, 1)
        for k in range(1, self.picard.max_iterations + 1):
            D = base[:, :, None] + beta * a * self.segregation_bands(C @ self.S.T)
            du = D[0].T.copy()
            du[:, 0] = 0.0  # species blocks do not couple
            dl = D[2].T.copy()
            dl[:, -1] = 0.0
            factors = lapack.dgttrf(dl.ravel()[:-1], D[1].T.ravel(), du.ravel()[1:])
            if factors[-1] != 0:
                raise StageFailure(f"singular stage matrix (dgttrf info {factors[-1]})")
            out, _ = lapack.dgttrs(*factors[:-1], rhs_t)
            G = out.reshape(n, N).T
            change = float(np.abs(G - C).max())
            self._last = ("picard", *factors[:-1])
            C = G  # a sweep's output: its flux budget is exact
            if self._converged(change):
                return C, k
        raise StageFailure("Picard did not converge")

    def outflow(self, C: np.ndarray) -> np.ndarray:
        """Bottom outflow of every species, ``1^T A c_i`` (the deposition rate, eq. 3.9)."""
        return self.outflow_weights @ C

    def streamwise_flux(self, x: float, C: np.ndarray) -> np.ndarray:
        """``int u~ c_i dz~`` of every species (``1^T a M c_i``)."""
        return float(self.kinematics.factor(x)) * (self.flux_weights @ C)


# -- 1-D marching -----------------------------------------------------------------------------

def march_layer(
    kinematics: LayerKinematics,
    *,
    segregation: np.ndarray,
    peclet: float,
    inlet: Callable[[np.ndarray], np.ndarray],
    n_cells: int,
    scheme: str = "esdirk4",
    dx: float | None = None,
    tol: float = 1e-4,
    x_range: tuple[float, float] = (0.0, 1.0),
    z_range: tuple[float, float] = (0.0, 1.0),
    stations: np.ndarray | None = None,
    record_steps: bool | None = None,
    bottom: str = "wall",
    supg: str = "bulk",
    coupling: str = "auto",
    picard: PicardOptions = PicardOptions(tol=1e-10),
    quadrature_degree: int = 4,
    mass: str = "lumped",
    system: LayerSystem | None = None,
    cells_field: str = "numerics.n_cells",
    on_step: Callable[[MarchStep], None] | None = None,
) -> LayerSolution:
    """March the steady layer equation in ``x~`` on a 1-D mesh in ``z~`` (eq. 2.14 / 3.9).

    The march runs on ``MPI.COMM_SELF`` (redundantly on every rank): it is tiny and sequential in
    x~, and distributing a few hundred 1-D cells made it ~70x slower; parallelism comes from sweeps.

    Args:
        kinematics: separable ``u~``, ``w~`` of the layer (the shear follows from ``u~``).
        segregation: scaled antisymmetric matrix ``S`` (n x n), e.g. ``kappa_ij`` (eq. 2.14).
        peclet: ``Pe``; the normal diffusivity is ``1/Pe``.
        inlet: ``inlet(z) -> (n, len(z))`` concentrations at ``x~ = x_0`` (nodal interpolation).
        n_cells: cells across the layer (``numerics.n_cells``).
        scheme: ``"esdirk4"`` (adaptive, fourth order, L-stable; steps chosen for ``tol``),
            ``"euler"`` (backward Euler, fixed ``dx``) or ``"cn"`` (Crank–Nicolson, fixed ``dx``
            after a backward-Euler start-up); see :mod:`femseg.marching`.
        dx: fixed step (euler, cn), or the largest adaptive step (None: unlimited).
        tol: largest local error of an x~-step, max norm (``esdirk4``; the global error of the
            fig. 2.4 march came out at 0.4-1 tol, BENCHMARKS.md).
        x_range: ``(x_0, x_end)``.
        z_range: ``(z_bot, z_top)``; ``z_top`` is the free surface.
        stations: x-positions the march lands on and records (exactly, not interpolated).
        record_steps: also record every accepted step (default: when ``stations`` is None).
        bottom: ``"wall"`` (zero total flux, eq. 2.15) or ``"outflow"`` (deposition ``(w.n) c``).
        supg: ``"bulk"`` (see :class:`LayerSystem`).
        coupling: species coupling of the stage solves (see :class:`LayerSystem`).
        picard: tolerance and iteration limit of the stage solves (Newton or Picard).
        quadrature_degree: quadrature degree of every integral.
        mass: ``"lumped"`` or ``"consistent"`` streamwise-flux matrix (see :class:`LayerSystem`).
        system: a :class:`LayerSystem` built earlier with the same settings (reused as is).
        cells_field: the setting of the cells across the layer, for error messages.
        on_step: called after every accepted step with the :class:`~femseg.marching.MarchStep`.

    Returns:
        The :class:`LayerSolution` (``path="march"``).

    Raises:
        FemsegError: for bad input, a failed march, or a solution outside
            ``[-1e-3, 1 + 1e-3]`` (naming the setting to change, see :func:`bounds_error`).
    """
    n_cells = require_int(cells_field, n_cells, 1)
    control = MarchControl(scheme=scheme, dx=dx, tol=tol)
    x0, x_end = (float(v) for v in x_range)
    if not x_end > x0:
        raise FemsegError("x_range", f"got {x_range}", "x_0 < x_end")
    if system is None:
        system = LayerSystem(kinematics, segregation=segregation, peclet=peclet, n_cells=n_cells,
                             z_range=z_range, bottom=bottom, supg=supg, coupling=coupling,
                             picard=picard, quadrature_degree=quadrature_degree, mass=mass)
    S, n, z = system.S, system.n, system.z
    # Newton's error need only be small against the step's error; sum c = 1 and the budgets are
    # exact after every Newton iteration, so nothing else depends on it
    system.newton_tol = NEWTON_KAPPA * tol if control.adaptive else 0.0
    record = np.empty(0) if stations is None else np.asarray(stations, dtype=float).ravel()
    record_steps = stations is None if record_steps is None else record_steps
    a_max = float(max(kinematics.factor(x0), kinematics.factor(x_end)))
    gamma_max = a_max * kinematics.discrete_shear_max(z)
    pe_h = cell_peclet(S, gamma_max, peclet, (z[-1] - z[0]) / n_cells)
    need = required_cells(S, gamma_max, peclet, z[-1] - z[0])

    def failure(bounds):
        return bounds_error(bounds, pe_h=pe_h, cells=n_cells, need=need,
                            cells_field=cells_field, scheme=scheme,
                            tol=tol if control.adaptive else None)

    C0 = inlet_projection(inlet, z, n, kinematics.u)
    kept: dict[float, np.ndarray] = {}
    step_x, step_deposit = [x0], []
    state = {"lo": float(C0.min()), "hi": float(C0.max()), "C": C0,
             "drift": float(np.abs(C0.sum(axis=1) - 1.0).max())}

    def wanted(x: float, points: np.ndarray) -> bool:
        return bool(points.size) and float(np.abs(points - x).min()) <= 1e-12 * (x_end - x0)

    if record_steps or wanted(x0, record):
        kept[x0] = C0

    def observe(step: MarchStep) -> None:
        C = step.C
        lo, hi = local_extremes(C)
        state["lo"], state["hi"] = min(state["lo"], lo), max(state["hi"], hi)
        state["drift"] = max(state["drift"], float(np.abs(C.sum(axis=1) - 1.0).max()))
        state["C"] = C
        error = failure((state["lo"], state["hi"]))
        if error is not None:  # refused whatever follows: stop here
            raise error
        step_x.append(step.x_new)
        step_deposit.append(sum(w * system.outflow(C_s) for _, C_s, w in step.stages))
        if record_steps or wanted(step.x_new, record):
            kept[step.x_new] = C
        if on_step is not None:
            on_step(step)

    try:
        report = march(system, C0, x_range=(x0, x_end), control=control, stations=record,
                       on_step=observe)
    except FemsegError as err:
        if pe_h > 1.0 and err.field != cells_field:
            raise FemsegError(cells_field, f"{err} — with {n_cells} cells across the "
                              f"layer (segregation cell Peclet number {pe_h:.3g} > 1)",
                              f">= {max(need, 2 * n_cells)} cells across the layer") from None
        raise
    bounds = (state["lo"], state["hi"])
    error = failure(bounds)
    if error is not None:
        raise error
    inflow = system.streamwise_flux(x0, C0)
    outflow = system.streamwise_flux(x_end, state["C"])
    deposited = np.sum(step_deposit, axis=0) if step_deposit else np.zeros(n)
    xs = np.array(sorted(kept))
    profiles = np.array([kept[x] for x in xs]).reshape(xs.size, z.size, n)
    return LayerSolution(
        path="march", x=xs, z=z, c=profiles,
        streamwise_flux=np.array([system.streamwise_flux(x, kept[x]) for x in xs]).reshape(-1, n),
        deposition=np.array([system.outflow(kept[x]) for x in xs]).reshape(-1, n),
        budget=_budget(inflow, deposited, outflow), sum_drift=state["drift"], bounds=bounds,
        picard_iterations=list(report.iterations), linear_iterations=0, dofs=system.N,
        cell_peclet=pe_h, march=report, step_x=np.array(step_x),
        step_deposit=np.array(step_deposit).reshape(-1, n),
    )


def _budget(inflow, deposited, outflow) -> dict[str, np.ndarray]:
    scale = np.maximum(np.abs(inflow), 1e-300)
    return {"inflow": inflow, "deposited": deposited, "outflow": outflow,
            "error": np.abs(inflow - deposited - outflow) / scale}
# -- 2-D steady -------------------------------------------------------------------------------

def solve_layer_2d(
    kinematics: LayerKinematics,
    *,
    segregation: np.ndarray,
    peclet: float,
    inlet: Callable[[np.ndarray], np.ndarray],
    nx: int,
    nz: int,
    x_range: tuple[float, float] = (0.0, 1.0),
    z_range: tuple[float, float] = (0.0, 1.0),
    bottom: str = "wall",
    supg: str = "bulk",
    guess: str | LayerSolution = "mixed",
    picard: PicardOptions = PicardOptions(tol=1e-10, max_iterations=200),
    petsc_options: dict | None = None,
    quadrature_degree: int = 4,
    check_bounds: bool = True,
    fields: tuple[str, str] = ("numerics.nx", "numerics.nz"),
    comm: MPI.Comm = MPI.COMM_WORLD,
) -> LayerSolution:
    """Solve the steady layer equation on the ``nx x nz`` rectangle (eq. 2.14 / 3.9, P1 FEM).

    The velocity ``(u~, w~)`` enters as a P1 interpolant with the shear rate its z~-derivative
    (or, for exact kinematics, as UFL expressions of the coordinates); diffusion acts along the
    normal ``(0, 1)`` only; the inlet enters weakly through ``(u.n) c_in`` at ``x~ = x_0``; an
    advective outflow leaves at ``x~ = x_end`` (and through the bottom for ``bottom="outflow"``).

    Args:
        kinematics, segregation, peclet, inlet, x_range, z_range, bottom: as for
            :func:`march_layer`.
        nx, nz: cells along ``x~`` and ``z~``.
        supg: ``"bulk"`` (SUPG along the bulk velocity, ``sum c = 1`` kept exactly) or ``"full"``
            (each species' own velocity).
        guess: initial Picard iterate: ``"mixed"`` (the inlet's depth-mean everywhere),
            ``"inlet"`` (the inlet profile extended in x) or a marching :class:`LayerSolution`
            (bilinearly interpolated).
        picard: Picard options (under-relaxation via ``relaxation``).
        petsc_options: KSP options merged into LU (PETSc's serially, MUMPS in parallel).
        quadrature_degree: quadrature degree of every integral.
        check_bounds: raise :func:`bounds_error` for a solution outside
            ``[-1e-3, 1 + 1e-3]`` (off: the caller inspects ``bounds``).
        fields: the settings of the cells along and across the layer, for error messages.
        comm: communicator.

    Returns:
        The :class:`LayerSolution` (``path="2d"``), with ``c`` on the ``(nx+1) x (nz+1)`` nodes.
    """
    S, peclet, z_bot, z_top = _check_inputs(segregation, peclet, supg, z_range, ("bulk", "full"))
    nx = require_int(fields[0], nx, 1)
    nz = require_int(fields[1], nz, 1)
    require_choice("bottom", bottom, ("wall", "outflow"))
    x0, x_end = (float(v) for v in x_range)
    if not x_end > x0:
        raise FemsegError("x_range", f"got {x_range}", "x_0 < x_end")
    n = S.shape[0]

    msh = mesh.create_rectangle(comm, [[x0, z_bot], [x_end, z_top]], [nx, nz],
                                mesh.CellType.triangle)
    z_nodes = np.linspace(z_bot, z_top, nz + 1)
    a_max = float(max(kinematics.factor(x0), kinematics.factor(x_end)))
    gamma_max = a_max * kinematics.discrete_shear_max(z_nodes)
    pe_h = cell_peclet(S, gamma_max, peclet, (z_top - z_bot) / nz)
    need = required_cells(S, gamma_max, peclet, z_top - z_bot)

    V = fem.functionspace(msh, ("Lagrange", 1))
    xyz = V.tabulate_dof_coordinates()
    xyz[:, 1] = np.clip(xyz[:, 1], z_bot, z_top)  # round-off must not leave the layer
    X = ufl.SpatialCoordinate(msh)
    if kinematics.exact:
        U, W = kinematics.profiles(X[1], V, xyz[:, 1])
        velocity = ufl.as_vector([(1.0 + kinematics.slope * X[0]) * U, W])
    else:
        Wv = fem.functionspace(msh, ("Lagrange", 1, (2,)))
        u, w = kinematics.evaluate(xyz[:, 0], xyz[:, 1])
        velocity = fem.Function(Wv, name="velocity")
        velocity.x.array[:] = np.column_stack([u, w]).ravel()
    shear = abs(ufl.grad(velocity[0])[1])  # of the velocity the forms see

    fdim = msh.topology.dim - 1
    msh.topology.create_connectivity(fdim, msh.topology.dim)
    sides = [(_BOTTOM, 1, z_bot), (_TOP, 1, z_top), (_INLET, 0, x0), (_OUTLET, 0, x_end)]
    found = [(t, mesh.locate_entities_boundary(msh, fdim, lambda p, a=a, v=v: np.isclose(p[a], v)))
             for t, a, v in sides]
    idx = np.concatenate([f for _, f in found]).astype(np.int32)
    val = np.concatenate([np.full(f.size, t, np.int32) for t, f in found])
    idx, first = np.unique(idx, return_index=True)
    tags = mesh.meshtags(msh, fdim, idx, val[first])
    outflow = (_OUTLET, _BOTTOM) if bottom == "outflow" else (_OUTLET,)
    terms = TransportTerms(
        velocity=velocity, shear_rate=shear, normal=ufl.as_vector([0.0, 1.0]),
        diffusivity=fem.Constant(msh, 1.0 / peclet), diffusion="normal",
        dx=ufl.Measure("dx", domain=msh), ds=ufl.Measure("ds", domain=msh, subdomain_data=tags),
        outflow=outflow, inflow=(_INLET,), supg=supg,
    )
    solver_kind = "petsc" if comm.size == 1 else "mumps"
    options = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": solver_kind}
    options.update(petsc_options or {})
    system = SpeciesSystem(
        V, terms, segregation=S, scheme="steady", with_inflow=True, picard=picard,
        petsc_options=options, quadrature_degree=quadrature_degree, prefix="layer2d",
    )
    profile = inlet_projection(inlet, z_nodes, n, kinematics.u)
    c_in = np.column_stack([np.interp(xyz[:, 1], z_nodes, col) for col in profile.T])
    system.inflow[:] = c_in
    system.C[:] = _initial_guess(guess, xyz, c_in, inlet, z_bot, z_top)
    try:
        system.solve()
    except FemsegError as err:
        if pe_h <= 1.0:
            raise
        raise FemsegError(fields[1], f"{err} — with {nz} cells across the layer (segregation "
                          f"cell Peclet number {pe_h:.3g} > 1)",
                          f">= {max(need, 2 * nz)} cells across the layer") from None

    integrals = SpeciesIntegrals(system, facets={"inlet": (_INLET,), "outlet": (_OUTLET,),
                                                 "bottom": (_BOTTOM,)})
    inflow = -integrals.flux("inlet", system.inflow)
    deposited = integrals.flux("bottom", system.C) if bottom == "outflow" else np.zeros(n)
    out_flux = integrals.flux("outlet", system.C)
    owned = system.n_owned
    ij = np.rint((xyz[:owned, :2] - [x0, z_bot]) / [(x_end - x0) / nx, (z_top - z_bot) / nz])
    ij, values = _gather_sorted(comm, ij.astype(np.int64), system.C[:owned])
    c_grid = np.empty((nx + 1, nz + 1, n))
    c_grid[ij[:, 0], ij[:, 1]] = values
    x_nodes = np.linspace(x0, x_end, nx + 1)
    ug = kinematics.evaluate(*np.meshgrid(x_nodes, z_nodes, indexing="ij"))[0]
    flux = np.trapezoid(ug[:, :, None] * c_grid, z_nodes, axis=1)
    bounds = (float(c_grid.min()), float(c_grid.max()))
    if check_bounds:
        along = (fields[0], nx) if _worst_jump_along(c_grid) else None
        error = bounds_error(bounds, pe_h=pe_h, cells=nz, need=need, cells_field=fields[1],
                             along=along)
        if error is not None:
            raise error
    return LayerSolution(
        path="2d", x=x_nodes, z=z_nodes, c=c_grid, streamwise_flux=flux,
        deposition=np.zeros((0, n)),
        budget=_budget(inflow, deposited, out_flux), sum_drift=system.sum_drift(),
        bounds=bounds, picard_iterations=list(system.iterations),
        linear_iterations=system.linear_iterations, dofs=V.dofmap.index_map.size_global,
        cell_peclet=pe_h, functions=[system.species_function(i) for i in range(n)],
    )


def _worst_jump_along(c: np.ndarray) -> bool:
    """Whether, at the node furthest outside [0, 1], the largest jump to a neighbour node is along
    x~ (first axis of ``c[x, z, species]``) rather than across the layer (a measured criterion
    for which resolution to raise)."""
    excess = np.maximum(-c, c - 1.0)
    i, j, s = np.unravel_index(int(np.argmax(excess)), c.shape)
    col = c[:, :, s]
    jx = max(abs(col[i, j] - col[k, j]) for k in (i - 1, i + 1) if 0 <= k < col.shape[0])
    jz = max(abs(col[i, j] - col[i, k]) for k in (j - 1, j + 1) if 0 <= k < col.shape[1])
    return jx > jz


def _initial_guess(guess, xyz, c_in, inlet, z_bot, z_top) -> np.ndarray:
    """Initial Picard iterate on the 2-D dofs (see :func:`solve_layer_2d`)."""
    if isinstance(guess, LayerSolution):
        if guess.c.shape[0] < 2:
            raise FemsegError("guess", "the marching solution has fewer than two stations",
                              "a LayerSolution recorded at every step")
        from scipy.interpolate import RegularGridInterpolator  # a heavy import, needed only here

        pts = np.column_stack([np.clip(xyz[:, 0], guess.x[0], guess.x[-1]),
                               np.clip(xyz[:, 1], guess.z[0], guess.z[-1])])
        return np.column_stack([
            RegularGridInterpolator((guess.x, guess.z), guess.c[:, :, i])(pts)
            for i in range(guess.c.shape[2])
        ])
    require_choice("guess", guess, ("mixed", "inlet"))
    if guess == "inlet":
        return c_in.copy()
    zs = np.linspace(z_bot, z_top, 2001)
    mean = np.trapezoid(np.asarray(inlet(zs), dtype=float), zs, axis=1) / (z_top - z_bot)
    return np.tile(mean, (xyz.shape[0], 1))
