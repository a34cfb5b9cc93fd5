"""Steady flowing-layer solvers shared by the chute (ch. 2) and bounded-heap (ch. 3) scenes.

Both scenes solve, on the layer ``x~ in [x_0, x_end]``, ``z~ in [z_bot, z_top]``, the steady
dimensionless transport equation without streamwise diffusion (eq. 2.14; eq. 3.9 for the heap)

    d(u~ c_i)/dx~ + d(w~ c_i)/dz~ + d(w_p,i c_i)/dz~ = (1/Pe) d2c_i/dz~2,
    w_p,i = gamma~ sum_j S_ij c_j                                        (eqs. 2.5, 3.6),

with ``S`` the scene's *already scaled* antisymmetric matrix (``kappa_ij`` for the chute, eq. 2.14;
``Lambda``-scaled for the heap), zero total normal flux at the free surface (eq. 2.15), either zero
flux (chute) or advective outflow ``(w~.n) c_i`` (heap deposition, ``w~ < 0``) through the layer
bottom, and the inlet profiles ``c_in,i(z~)`` at ``x~ = x_0``.

Two discretisations of the same weak form (:mod:`femseg.forms.transport`) are offered:

* :func:`march_layer` — x~ is time-like (no streamwise diffusion), so the equation is marched on a
  1-D P1 mesh in ``z~`` with the mass weight ``u~`` (:func:`femseg.marching.march`), backward Euler
  (first order in ``dx``) or Crank–Nicolson (second order; exact-in-x kinematics only at the new
  station) in ``x~``. The streamwise flux ``int u~ c_i dz~`` changes by exactly the deposited flux.
* :func:`solve_layer_2d` — the steady problem on the ``nx x nz`` rectangle (P1,
  ``diffusion="normal"``, weak inflow ``(u.n) c_in`` at ``x~ = x_0``, advective outflow at ``x~ = x_end`` and optionally at
  the bottom), solved by Picard iteration on the lagged percolation velocity.

Inlets are imposed by *nodal interpolation*: a discontinuous inlet such as the "inverted" profile of
eq. (2.21) becomes the P1 interpolant of its node values (each node gets 0 or 1, so ``sum c = 1``
still holds at every node); the inflow flux used in the budgets is that of the interpolant.

Both solvers check the cell Peclet number of the segregation velocity before solving: with
``supg="bulk"`` the z-direction is pure Galerkin, which is monotone only for
``Pe_h = max|S| max gamma~ h_z Pe / 2 <= 1``; otherwise a :class:`FemsegError` names the mesh
resolution to use. With ``supg="full"`` the guard is skipped. A marching result (and a 2-D
result with ``supg="full"``) must stay within ``-1e-3 <= c <= 1 + 1e-3`` or a
:class:`FemsegError` naming the resolution is raised. The 2-D ``supg="bulk"`` path only reports its
bounds: at a no-slip bottom (u~ = 0) the weak inflow does not pin c at the inlet corner, and the
P1 solution undershoots there by O(h) (about -4e-3 at nz = 40 for fig. 2.4).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI
from scipy.interpolate import RegularGridInterpolator

from femseg.errors import FemsegError, require_choice, require_int, require_positive
from femseg.forms.transport import TransportTerms
from femseg.marching import march
from femseg.species import PicardOptions, SpeciesIntegrals, SpeciesSystem

__all__ = [
    "BOUNDS_TOLERANCE",
    "CN_STARTUP_STEPS",
    "LayerKinematics",
    "LayerSolution",
    "cell_peclet",
    "march_layer",
    "required_cells",
    "solve_layer_2d",
]

CN_STARTUP_STEPS = 4
"""Backward-Euler steps before Crank–Nicolson (Rannacher start-up) in :func:`march_layer`."""

BOUNDS_TOLERANCE = 1e-3
"""Allowed overshoot of ``c`` outside ``[0, 1]`` before a run is declared non-physical."""

_BOTTOM, _TOP, _INLET, _OUTLET = 1, 2, 3, 4
Field2 = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True, slots=True, kw_only=True)
class LayerKinematics:
    """Dimensionless layer kinematics as NumPy functions of ``(x~, z~)`` arrays of equal shape.

    Attributes:
        u: streamwise velocity ``u~(x, z)`` (the marching mass weight; ``> 0`` inside the layer).
        gamma: shear rate ``gamma~(x, z) >= 0`` (factor of w_p, eq. 3.6).
        w: normal velocity ``w~(x, z)`` (default zero, as in fully developed chute flow).
    """

    u: Field2
    gamma: Field2
    w: Field2 | None = None

    def evaluate(self, x: np.ndarray, z: np.ndarray, *, z_range: tuple[float, float] | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(u~, w~, gamma~)`` at the points, broadcast to a common shape.

        ``z`` is clipped to ``z_range`` first, so mesh coordinates that overshoot the free surface
        by round-off never reach profiles such as ``(1 - z~)^(beta - 1)`` (eq. 2.20).
        """
        x, z = np.broadcast_arrays(np.asarray(x, float), np.asarray(z, float))
        if z_range is not None:
            z = np.clip(z, *z_range)
        u = np.broadcast_to(np.asarray(self.u(x, z), float), x.shape)
        g = np.broadcast_to(np.asarray(self.gamma(x, z), float), x.shape)
        w = np.zeros(x.shape) if self.w is None else np.broadcast_to(
            np.asarray(self.w(x, z), float), x.shape)
        return u, w, g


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
        bounds: global (min, max) of ``c``.
        picard_iterations: Picard iterations per solve (march: per x-step; 2-D: one entry).
        linear_iterations: total KSP iterations.
        dofs: global number of scalar dofs per species.
        cell_peclet: ``Pe_h`` of the segregation velocity on this mesh.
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


def _check_inputs(segregation, peclet, supg, z_range):
    S = np.asarray(segregation, dtype=float)
    peclet = require_positive("Pe", peclet)
    require_choice("numerics.supg", supg, ("bulk", "full"))
    z_bot, z_top = (float(v) for v in z_range)
    if not z_top > z_bot:
        raise FemsegError("z_range", f"got {z_range}", "z_bot < z_top")
    return S, peclet, z_bot, z_top


def _guard(S, gamma_max, peclet, depth, n, *, supg, field_name):
    """Raise if the Galerkin z-direction is under-resolved (supg='bulk'), else return Pe_h."""
    pe_h = cell_peclet(S, gamma_max, peclet, depth / n)
    if supg == "bulk" and pe_h > 1.0:
        need = required_cells(S, gamma_max, peclet, depth)
        raise FemsegError(
            field_name,
            f"{n} cells give a segregation cell Peclet number {pe_h:.3g} > 1 "
            f"(max|S| = {np.abs(S).max():.3g}, max gamma = {gamma_max:.3g}, Pe = {peclet:.4g})",
            f">= {need} cells across the layer, or numerics.supg = 'full'",
        )
    return pe_h


@contextmanager
def _resolution_hint(S, gamma_max, peclet, depth, pe_h, field_name):
    """Re-raise solver failures on an under-resolved mesh (Pe_h > 1) naming the cells needed."""
    try:
        yield
    except FemsegError as err:
        if pe_h <= 1.0:
            raise
        need = required_cells(S, gamma_max, peclet, depth)
        raise FemsegError(field_name, f"{err} — on a mesh with segregation cell Peclet number "
                          f"{pe_h:.3g} > 1", f">= {need} cells across the layer") from None


def _check_bounds(bounds, *, field_name):
    lo, hi = bounds
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise FemsegError(field_name, "the solution is not finite", "a finer mesh")
    if lo < -BOUNDS_TOLERANCE or hi > 1.0 + BOUNDS_TOLERANCE:
        raise FemsegError(
            field_name,
            f"concentration left [0, 1] (min {lo:.3e}, max {hi:.3e}): the mesh does not resolve "
            "the segregation boundary layers",
            f"-{BOUNDS_TOLERANCE:g} <= c <= 1 + {BOUNDS_TOLERANCE:g}: refine the mesh (cells "
            "across the layer, and the x step), or march with scheme = 'euler'",
        )


def _inlet_values(inlet, z: np.ndarray, n: int) -> np.ndarray:
    """Nodal values ``(len(z), n)`` of the inlet profiles ``inlet(z) -> (n, len(z))``."""
    values = np.asarray(inlet(z), dtype=float)
    if values.shape != (n, z.size):
        raise FemsegError("inlet", f"inlet profile has shape {values.shape}",
                          f"an array of shape (n_species={n}, n_points)")
    if not np.all(np.isfinite(values)):
        raise FemsegError("inlet", "inlet profile is not finite", "finite concentrations")
    return np.ascontiguousarray(values.T)


def _gather_sorted(comm, coords: np.ndarray, values: np.ndarray):
    """Allgather owned ``coords`` (k, d) and ``values`` (k, ...) and sort lexicographically."""
    coords = np.concatenate(comm.allgather(coords))
    values = np.concatenate(comm.allgather(values))
    order = np.lexsort(coords.T[::-1])
    return coords[order], values[order]


# -- 1-D marching -----------------------------------------------------------------------------

def march_layer(
    kinematics: LayerKinematics,
    *,
    segregation: np.ndarray,
    peclet: float,
    inlet: Callable[[np.ndarray], np.ndarray],
    n_cells: int,
    dx: float,
    x_range: tuple[float, float] = (0.0, 1.0),
    z_range: tuple[float, float] = (0.0, 1.0),
    stations: np.ndarray | None = None,
    bottom: str = "wall",
    supg: str = "bulk",
    scheme: str = "euler",
    picard: PicardOptions = PicardOptions(tol=1e-10),
    petsc_options: dict | None = None,
    quadrature_degree: int = 4,
    comm: MPI.Comm = MPI.COMM_SELF,
) -> LayerSolution:
    """March the steady layer equation in ``x~`` on a 1-D mesh in ``z~`` (eq. 2.14 / 3.9).

    Args:
        kinematics: ``u~``, ``w~``, ``gamma~`` of the layer.
        segregation: scaled antisymmetric matrix ``S`` (n x n), e.g. ``kappa_ij`` (eq. 2.14).
        peclet: ``Pe``; the normal diffusivity is ``1/Pe``.
        inlet: ``inlet(z) -> (n, len(z))`` concentrations at ``x~ = x_0`` (nodal interpolation).
        n_cells: cells across the layer (``numerics.n_cells``).
        dx: target x-step; the step grid is uniform and also contains every requested station.
        x_range: ``(x_0, x_end)``.
        z_range: ``(z_bot, z_top)``; ``z_top`` is the free surface.
        stations: x-positions to record (default: every step).
        bottom: ``"wall"`` (zero total flux, eq. 2.15) or ``"outflow"`` (deposition ``(w.n) c``).
        supg: ``"bulk"`` (Galerkin in z, guarded by the cell Peclet number) or ``"full"``.
        scheme: ``"euler"`` (backward Euler, first order in dx, L-stable) or ``"cn"``
            (Crank–Nicolson, second order in dx; its first ``CN_STARTUP_STEPS`` steps are
            backward Euler to damp the inlet/boundary incompatibility, Rannacher's start-up).
        picard: Picard options per step.
        petsc_options: KSP options merged into the defaults (LU).
        quadrature_degree: quadrature degree of every integral.
        comm: communicator the 1-D mesh is distributed over. The default ``COMM_SELF`` runs the
            (tiny, sequential-in-x) march redundantly on every rank, which is ~70x faster on two
            ranks than distributing a few hundred 1-D cells; parallelism comes from sweeps.

    Returns:
        The :class:`LayerSolution` (``path="march"``).

    Raises:
        FemsegError: for bad input, an under-resolved mesh, Picard failure or out-of-bounds c.
    """
    S, peclet, z_bot, z_top = _check_inputs(segregation, peclet, supg, z_range)
    n_cells = require_int("numerics.n_cells", n_cells, 1)
    dx = require_positive("numerics.dx", dx)
    require_choice("numerics.scheme", scheme, ("euler", "cn"))
    require_choice("bottom", bottom, ("wall", "outflow"))
    x0, x_end = (float(v) for v in x_range)
    if not x_end > x0:
        raise FemsegError("x_range", f"got {x_range}", "x_0 < x_end")
    n = S.shape[0]

    steps = np.linspace(x0, x_end, max(1, math.ceil((x_end - x0) / dx - 1e-9)) + 1)
    record = steps if stations is None else np.asarray(stations, dtype=float)
    if np.any(record < x0 - 1e-12) or np.any(record > x_end + 1e-12):
        raise FemsegError("stations", f"got {record}", f"values in [{x0:g}, {x_end:g}]")
    grid = np.unique(np.concatenate([steps, record]))
    grid = grid[np.concatenate([[True], np.diff(grid) > 1e-9 * (x_end - x0)])]
    record_idx = {int(np.argmin(np.abs(grid - xs))) for xs in record}

    msh = mesh.create_interval(comm, n_cells, [z_bot, z_top])
    msh.topology.create_connectivity(0, 1)
    V = fem.functionspace(msh, ("Lagrange", 1))
    z_dofs = V.tabulate_dof_coordinates()[:, 0]

    gz = np.linspace(z_bot, z_top, 4 * n_cells + 1)
    gamma_max = max(float(kinematics.evaluate(np.full_like(gz, xs), gz, z_range=z_range)[2].max())
                    for xs in grid)
    pe_h = _guard(S, gamma_max, peclet, z_top - z_bot, n_cells, supg=supg,
                  field_name="numerics.n_cells")

    u_new, u_old = fem.Function(V, name="u"), fem.Function(V, name="u_old")
    w_fn, g_fn = fem.Function(V, name="w"), fem.Function(V, name="gamma")

    def set_kinematics(x: float, target: fem.Function, *, all_fields: bool) -> None:
        u, w, g = kinematics.evaluate(np.full_like(z_dofs, x), z_dofs, z_range=z_range)
        target.x.array[:] = u
        if all_fields:
            w_fn.x.array[:] = w
            g_fn.x.array[:] = g

    facets = [mesh.locate_entities_boundary(msh, 0, lambda p, zz=zz: np.isclose(p[0], zz))
              for zz in (z_bot, z_top)]
    tags = mesh.meshtags(msh, 0, np.concatenate(facets).astype(np.int32),
                         np.concatenate([np.full(f.size, t, np.int32)
                                         for f, t in zip(facets, (_BOTTOM, _TOP))]))
    order = np.argsort(tags.indices)
    tags = mesh.meshtags(msh, 0, tags.indices[order], tags.values[order])
    terms = TransportTerms(
        velocity=ufl.as_vector([w_fn]), shear_rate=g_fn, normal=ufl.as_vector([1.0]),
        diffusivity=fem.Constant(msh, 1.0 / peclet), diffusion="isotropic",
        dx=ufl.Measure("dx", domain=msh), ds=ufl.Measure("ds", domain=msh, subdomain_data=tags),
        outflow=(_BOTTOM,) if bottom == "outflow" else (), supg=supg,
    )
    system = SpeciesSystem(
        V, terms, segregation=S, scheme=scheme, dt=fem.Constant(msh, dx), mass=u_new,
        mass_old=u_old, picard=picard, petsc_options=petsc_options,
        quadrature_degree=quadrature_degree, prefix="layer1d",
    )
    integrals = SpeciesIntegrals(system, facets={"bottom": (_BOTTOM,)}, mass=u_new)

    set_kinematics(grid[0], u_new, all_fields=True)
    system.set_state(_inlet_values(inlet, z_dofs, n))
    owned = system.n_owned
    profiles, fluxes, rates = [], [], []

    def record_state(system_: SpeciesSystem) -> None:
        _, c_sorted = _gather_sorted(comm, z_dofs[:owned, None], system_.C[:owned])
        profiles.append(c_sorted)
        fluxes.append(integrals.mass(system_.C))
        rates.append(integrals.flux("bottom", system_.C) if bottom == "outflow" else np.zeros(n))

    inflow = integrals.mass(system.C)
    deposited = np.zeros(n)
    drift, lo, hi = system.sum_drift(), *system.bounds()
    if 0 in record_idx:
        record_state(system)

    step = iter(range(1, grid.size))

    def set_station(x_new: float, x_old: float) -> None:
        if scheme == "cn":  # Rannacher start-up: a few backward-Euler steps smooth the inlet
            system.scheme = "euler" if next(step) <= CN_STARTUP_STEPS else "cn"
        set_kinematics(x_old, u_old, all_fields=False)
        set_kinematics(x_new, u_new, all_fields=True)

    def on_station(k: int, x: float, system_: SpeciesSystem) -> None:
        nonlocal deposited, drift, lo, hi
        if bottom == "outflow":
            # the step's boundary term: theta flux(new) + (1 - theta) flux(old); after advance()
            # the previous station's state is C_older
            rate = integrals.flux("bottom", system_.C)
            if system_.scheme == "cn":
                rate = 0.5 * (rate + integrals.flux("bottom", system_.C_older))
            deposited = deposited + (grid[k] - grid[k - 1]) * rate
        drift = max(drift, system_.sum_drift())
        b = system_.bounds()
        lo, hi = min(lo, b[0]), max(hi, b[1])
        if not (np.isfinite(lo) and np.isfinite(hi)):
            _check_bounds((lo, hi), field_name="numerics.n_cells")
        if k in record_idx:
            record_state(system_)

    with _resolution_hint(S, gamma_max, peclet, z_top - z_bot, pe_h, "numerics.n_cells"):
        march(system, stations=grid, set_station=set_station, on_station=on_station)
    outflow = integrals.mass(system.C)
    _check_bounds((lo, hi), field_name="numerics.scheme" if scheme == "cn" else "numerics.n_cells")
    z_sorted = np.sort(np.concatenate(comm.allgather(z_dofs[:owned])))
    return LayerSolution(
        path="march", x=grid[sorted(record_idx)], z=z_sorted, c=np.array(profiles),
        streamwise_flux=np.array(fluxes), deposition=np.array(rates),
        budget=_budget(inflow, deposited, outflow), sum_drift=drift, bounds=(lo, hi),
        picard_iterations=list(system.iterations), linear_iterations=system.linear_iterations,
        dofs=V.dofmap.index_map.size_global, cell_peclet=pe_h,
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
    comm: MPI.Comm = MPI.COMM_WORLD,
) -> LayerSolution:
    """Solve the steady layer equation on the ``nx x nz`` rectangle (eq. 2.14 / 3.9, P1 FEM).

    The velocity ``(u~, w~)`` and ``gamma~`` are interpolated into P1 Functions; diffusion acts
    along the normal ``(0, 1)`` only; the inlet enters weakly through ``(u.n) c_in`` at
    ``x~ = x_0``.

    Args:
        kinematics, segregation, peclet, inlet, x_range, z_range, bottom, supg: as for
            :func:`march_layer` (``supg="bulk"`` stabilises the x-advection only).
        nx, nz: cells along ``x~`` and ``z~`` (``numerics.nx``, ``numerics.nz``).
        guess: initial Picard iterate: ``"mixed"`` (the inlet's depth-mean everywhere),
            ``"inlet"`` (the inlet profile extended in x) or a marching :class:`LayerSolution`
            (bilinearly interpolated).
        picard: Picard options (under-relaxation via ``relaxation``).
        petsc_options: KSP options; default LU (MUMPS in parallel).
        quadrature_degree: quadrature degree of every integral.
        comm: communicator.

    Returns:
        The :class:`LayerSolution` (``path="2d"``), with ``c`` on the ``(nx+1) x (nz+1)`` nodes.
    """
    S, peclet, z_bot, z_top = _check_inputs(segregation, peclet, supg, z_range)
    nx = require_int("numerics.nx", nx, 1)
    nz = require_int("numerics.nz", nz, 1)
    require_choice("bottom", bottom, ("wall", "outflow"))
    x0, x_end = (float(v) for v in x_range)
    if not x_end > x0:
        raise FemsegError("x_range", f"got {x_range}", "x_0 < x_end")
    n = S.shape[0]

    msh = mesh.create_rectangle(comm, [[x0, z_bot], [x_end, z_top]], [nx, nz],
                                mesh.CellType.triangle)
    gx, gz = np.meshgrid(np.linspace(x0, x_end, 2 * nx + 1), np.linspace(z_bot, z_top, 2 * nz + 1))
    gamma_max = float(kinematics.evaluate(gx, gz, z_range=z_range)[2].max())
    pe_h = _guard(S, gamma_max, peclet, z_top - z_bot, nz, supg=supg, field_name="numerics.nz")

    V = fem.functionspace(msh, ("Lagrange", 1))
    W = fem.functionspace(msh, ("Lagrange", 1, (2,)))
    xyz = V.tabulate_dof_coordinates()
    u, w, g = kinematics.evaluate(xyz[:, 0], xyz[:, 1], z_range=z_range)
    vel = fem.Function(W, name="velocity")
    vel.x.array[:] = np.column_stack([u, w]).ravel()
    g_fn = fem.Function(V, name="gamma")
    g_fn.x.array[:] = g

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
        velocity=vel, shear_rate=g_fn, normal=ufl.as_vector([0.0, 1.0]),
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
    c_in = _inlet_values(inlet, xyz[:, 1], n)
    system.inflow[:] = c_in
    system.C[:] = _initial_guess(guess, xyz, c_in, inlet, z_bot, z_top)
    with _resolution_hint(S, gamma_max, peclet, z_top - z_bot, pe_h, "numerics.nz"):
        system.solve()

    integrals = SpeciesIntegrals(system, facets={"inlet": (_INLET,), "outlet": (_OUTLET,),
                                                 "bottom": (_BOTTOM,)})
    inflow = -integrals.flux("inlet", system.inflow)
    deposited = integrals.flux("bottom", system.C) if bottom == "outflow" else np.zeros(n)
    out_flux = integrals.flux("outlet", system.C)
    bounds = system.bounds()
    if supg == "full":
        _check_bounds(bounds, field_name="numerics.nz")

    owned = system.n_owned
    ij = np.rint((xyz[:owned, :2] - [x0, z_bot]) / [(x_end - x0) / nx, (z_top - z_bot) / nz])
    ij, values = _gather_sorted(comm, ij.astype(np.int64), system.C[:owned])
    c_grid = np.empty((nx + 1, nz + 1, n))
    c_grid[ij[:, 0], ij[:, 1]] = values
    x_nodes = np.linspace(x0, x_end, nx + 1)
    z_nodes = np.linspace(z_bot, z_top, nz + 1)
    ug = kinematics.evaluate(*np.meshgrid(x_nodes, z_nodes, indexing="ij"), z_range=z_range)[0]
    flux = np.trapezoid(ug[:, :, None] * c_grid, z_nodes, axis=1)
    return LayerSolution(
        path="2d", x=x_nodes, z=z_nodes, c=c_grid, streamwise_flux=flux,
        deposition=np.zeros((0, n)),
        budget=_budget(inflow, deposited, out_flux), sum_drift=system.sum_drift(),
        bounds=bounds, picard_iterations=list(system.iterations),
        linear_iterations=system.linear_iterations, dofs=V.dofmap.index_map.size_global,
        cell_peclet=pe_h, functions=[system.species_function(i) for i in range(n)],
    )


def _initial_guess(guess, xyz, c_in, inlet, z_bot, z_top) -> np.ndarray:
    """Initial Picard iterate on the 2-D dofs (see :func:`solve_layer_2d`)."""
    if isinstance(guess, LayerSolution):
        if guess.c.shape[0] < 2:
            raise FemsegError("guess", "the marching solution has fewer than two stations",
                              "a LayerSolution recorded at every step")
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
