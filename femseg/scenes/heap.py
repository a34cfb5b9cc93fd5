"""Steady polydisperse segregation in a quasi-2D bounded heap (ch. 3, figs. 3.3, 3.4, 3.8, 3.9).

The flowing layer of a one-sided bounded heap, in the frame rising with the heap surface, is the
square 0 <= x~ <= 1 (feed zone to end wall), -1 <= z~ <= 0 (layer bottom to free surface), with
the kinematics of eq. (E.3) (:class:`femseg.kinematics.heap.BoundedHeapKinematics`). Material
enters at x~ = 0 as the well-mixed feed and leaves through the layer bottom z~ = -1 (deposition
onto the heap) by advection; the free surface and the end wall carry no flux.

Dimensionless equation (checked here; the printed eq. 3.9 omits the segregation factor and
writes the diffusion factor with delta^2). Steady eq. (3.4) without streamwise diffusion
(delta/L << 1), with w_p,i = gamma_dot sum_j S_ij c_j (eq. 3.6, midpoint/Gauss rule for the
integral), is

    d(u c_i)/dx + d(w c_i)/dz + d/dz(gamma_dot sum_j S_ij c_i c_j) = D d2c_i/dz2.

With x = L x~, z = delta z~, u = (2q/delta) u~, w = (2q/L) w~ (eqs. 3.8, E.2) and hence
gamma_dot = du/dz = (2q/delta^2) gamma~, the four terms scale as 2q/(delta L), 2q/(L delta),
2q S/delta^3 and D/delta^2. Multiplying by delta L/(2q):

    d(u~ c_i)/dx~ + d(w~ c_i)/dz~ + d/dz~(gamma~ sum_j Lambda_ij c_i c_j) = (1/Pe) d2c_i/dz~2,
    Lambda_ij = S_ij L / delta^2,     Pe = 2 q delta / (D L),

i.e. the heap groups of eq. (4.3) (:func:`femseg.groups.lambda_heap`, :func:`peclet_heap`). The
factor D L/(2 q delta^2) printed in eq. (3.9) is not dimensionless; D L/(2 q delta) is.

Parameters the seed does not print for figs. 3.3/3.8 (documented defaults, all overridable):
the feed-zone width W_F (0.04 m, the feed width of ch. 5), the repose angle phi (25 deg), so
L = (W - W_F)/cos(phi) with W = 0.69 m (ch. 3); delta = 10 d_bar (ch. 4, "delta = 10 d_bar");
D from eq. (5.5), D = 0.1 gamma_bar d_bar^2, with the layer-mean shear rate
gamma_bar = k q/(2 delta^2) of eq. (E.1) (the seed's tumbler takes D from the mean shear rate
the same way); k = 2.3 (App. G, delta where u = 0.1 u_s gives k = ln 10). The demo scene files
set delta = 12 mm (about 6 d_bar, scaled from ch. 2's delta = 22 mm at q = 3400 mm^2/s), for
which eq. (5.5) gives D = 5.5 mm^2/s, close to ch. 2's DEM value 5.1 mm^2/s; with delta = 10 d_bar
segregation is too weak to order the deposited thirds as fig. 3.4 does.

Two solution paths (``numerics.path``):

* ``"march"`` (default): x~ is time-like, so the equation is marched in x~ on a 1-D P1 mesh in z~
  with backward Euler and mass weight u~ (as :mod:`femseg.marching`), solved redundantly on every
  rank; each species' flux int u~ c_i dz~ changes exactly by its deposition, so the budget
  closes to round-off. The kinematics are UFL expressions, not interpolants, so that
  sum_i c_i = 1 is an exact discrete solution (drift = Picard tolerance);
* ``"2d"``: the steady problem on a P1 triangle mesh of the square, SUPG along the bulk velocity
  (sum c = 1 kept exactly), diffusion along z~ only, Picard on the lagged percolation velocity,
  LU solves (:data:`DIRECT_2D`); ``"both"`` runs both and reports their difference.

The generic solvers of :mod:`femseg.scenes.layer` are not used (only its cell-Peclet guard):
they interpolate the kinematics into P1 (sum-c drift O(h^2), 2e-4 at 200 cells), marching
records every profile of every species, and the heap needs the deposition of each third.

Outputs: ``summary.json`` (inputs, groups, per-species budgets, iterations, bounds, sum-c drift),
``bottom_<path>.csv`` (mean property at the layer bottom vs x~, fig. 3.3 g-i / 3.8 d),
``map_<path>.csv`` (mean a~ on the structured grid, fig. 3.3 d-f / 3.8 c),
``deposited_<path>.csv`` (deposited distributions in the upstream, midstream and downstream
thirds against the feed, per unit a~: fig. 3.4 / 3.9), ``map_<path>.png``, ``bottom.png``,
``deposited.png`` and ``fields/heap_<path>.bp`` (ParaView).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import itertools
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI

from femseg import groups
from femseg.config import (
    OUTPUTS, TABLE, Field, Params, Section, register_schema, to_jsonable, validate,
)
from femseg.errors import FemsegError
from femseg.forms.transport import TransportTerms
from femseg.kinematics.heap import HEAP_K_DEFAULT, BoundedHeapKinematics
from femseg.mixture import Distribution, Mixture
from femseg.output import FieldWriter, OutputDir, Summary, new_figure, plot_field
from femseg.progress import Progress
from femseg.marching import CN_STARTUP_STEPS
from femseg.scenes.layer import cell_peclet, required_cells
from femseg.scenes.mixture_input import discretise_feed, feed_distribution, mixture_section
from femseg.segregation import DensitySegregation, SizeSegregation
from femseg.species import PicardOptions, SpeciesIntegrals, SpeciesSystem

__all__ = [
    "DIRECT_2D",
    "SCHEMA",
    "HeapModel",
    "HeapSolution",
    "build_model",
    "deposited_distributions",
    "march_heap",
    "run",
    "solve_heap_2d",
]

THIRDS = ("upstream", "midstream", "downstream")
DIRECT_2D = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
"""Default KSP of the 2-D path: GMRES with block-Jacobi/ILU stagnates on two ranks for this
steady, x~-hyperbolic operator (no streamwise diffusion), and MUMPS is as fast serially."""
_BOTTOM, _TOP, _INLET, _END = 1, 2, 3, 4

SCHEMA = Section(
    "heap",
    mixture_section(distribution="lognormal", a_max=2.0, d_alpha=0.03, d=3.0, discrete=False,
                    doc="feed mixture"),
    Section(
        "heap",
        Field("W", float, default=0.69, units="m", lo=0.0, lo_open=True, doc="heap width"),
        Field("W_F", float, default=0.04, units="m", lo=0.0, doc="feed zone width"),
        Field("phi", float, default=25.0, units="deg", lo=0.0, hi=80.0, lo_open=True,
              doc="dynamic repose angle"),
        Field("L", float, required=False, units="mm", lo=0.0, lo_open=True,
              doc="layer length (default (W - W_F)/cos(phi))"),
        Field("q", float, default=1600.0, units="mm^2/s", lo=0.0, lo_open=True,
              doc="2-D feed rate"),
        Field("delta", float, required=False, units="mm", lo=0.0, lo_open=True,
              doc="layer thickness (default 10 d_bar, ch. 4)"),
        Field("D", float, required=False, units="mm^2/s", lo=0.0, lo_open=True,
              doc="diffusion coefficient (default eq. 5.5 with the mean shear rate)"),
        Field("C_diffusion", float, default=0.1, lo=0.0, lo_open=True,
              doc="constant of eq. 5.5"),
        Field("k", float, default=HEAP_K_DEFAULT, lo=0.0, lo_open=True,
              doc="velocity profile constant, eq. E.1"),
        doc="geometry and kinematics",
    ),
    Section(
        "segregation",
        Field("B", float, default=0.26, lo=0.0, lo_open=True, doc="eq. 3.3"),
        Field("C_D", float, default=0.081, lo=0.0, lo_open=True, doc="eq. 3.12"),
        Field("allow_extrapolation", bool, default=True,
              doc="accept ratios beyond the fitted range (the seed does, ch. 3)"),
    ),
    Section(
        "numerics",
        Field("path", str, default="march", choices=("march", "2d", "both")),
        Field("n_z", int, default=200, lo=4, hi=20000, doc="marching cells across the layer"),
        Field("dx", float, default=0.005, lo=0.0, hi=0.5, lo_open=True, doc="marching x~ step"),
        Field("x_end", float, default=1.0, lo=0.05, hi=1.0, doc="downstream end of the domain"),
        Field("scheme", str, default="euler", choices=("euler", "cn"),
              doc="marching in x~: backward Euler (1st order) or Crank-Nicolson (2nd order)"),
        Field("nx_2d", int, default=120, lo=3, hi=4000, doc="2-D cells along x~"),
        Field("nz_2d", int, default=120, lo=2, hi=4000, doc="2-D cells along z~"),
        Field("picard_tol", float, default=1e-9, lo=0.0, lo_open=True),
        Field("picard_max", int, default=100, lo=1),
        Field("relaxation", float, default=1.0, lo=0.0, hi=1.0, lo_open=True),
        Field("quadrature_degree", int, default=4, lo=1, hi=12),
        Field("petsc", TABLE, required=False,
              doc="KSP options of the 2-D solve, merged into LU (MUMPS)"),
    ),
    OUTPUTS,
)
register_schema("heap", SCHEMA)


@dataclass(frozen=True, slots=True, kw_only=True)
class HeapModel:
    """Everything a heap solve needs, in the dimensionless variables of eq. (3.9).

    Attributes:
        mixture: feed species (values in mm or kg/m^3) and volume fractions.
        a: dimensionless species values a~ (size a/d0 or density rho/rho0).
        weights: quadrature weight of each species in a~ (class width for the midpoint rule), so
            fraction / weight estimates the pdf per unit a~.
        kinematics: eq. (E.3).
        Lambda: (n, n) dimensionless segregation matrix S L / delta^2.
        Pe: 2 q delta / (D L).
        groups: dimensional inputs and derived groups for the summary.
    """

    mixture: Mixture
    a: np.ndarray
    weights: np.ndarray
    kinematics: BoundedHeapKinematics
    Lambda: np.ndarray
    Pe: float
    groups: dict[str, Any]

    @property
    def n(self) -> int:
        """Number of species."""
        return int(self.a.size)

    @property
    def feed(self) -> np.ndarray:
        """Feed volume fractions (the inflow concentrations, uniform over depth)."""
        return self.mixture.fractions

    @property
    def values(self) -> np.ndarray:
        """Species property values in physical units (mm or kg/m^3)."""
        return self.mixture.values


def _discretise(dist: Distribution, p: Params) -> tuple[Mixture, np.ndarray]:
    """Species of the feed and their quadrature weights in a~ (fraction / weight ~ pdf)."""
    mix = discretise_feed(dist, p)
    if p.rule == "midpoint":
        return mix, np.diff(mix.bounds) / dist.d0
    pieces = np.array([dist.a_min, dist.a_max]) if p.rule == "gauss" else dist.pieces()
    _, w = np.polynomial.legendre.leggauss(p.n_nodes)
    return mix, np.concatenate([0.5 * (hi - lo) * w for lo, hi in itertools.pairwise(pieces)])


def build_model(config: Mapping[str, Any]) -> HeapModel:
    """Feed mixture, segregation matrix and heap groups from validated scene parameters.

    Raises:
        FemsegError: naming the scene-file key (e.g. ``mixture.a_max``, ``mixture.d_alpha``).
    """
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    m, h, s = p.mixture, p.heap, p.segregation
    dist = feed_distribution(m)
    mix, weights = _discretise(dist, m)
    if m.property == "size":
        d_bar = mix.mean()  # mm, volume-weighted mean diameter
        S = SizeSegregation(B=s.B).matrix(mix.values, allow_extrapolation=s.allow_extrapolation,
                                           field="mixture")
    else:
        d_bar = m.d
        S = DensitySegregation(d=m.d, C_D=s.C_D).matrix(
            mix.values, allow_extrapolation=s.allow_extrapolation, field="mixture")
    if h.W_F >= h.W:
        raise FemsegError("heap.W_F", f"got {h.W_F:g} m >= W = {h.W:g} m", f"[0, {h.W:g}) m")
    L = h.L if h.L is not None else 1e3 * (h.W - h.W_F) / math.cos(math.radians(h.phi))
    delta = h.delta if h.delta is not None else 10.0 * d_bar
    kin = BoundedHeapKinematics(k=h.k)
    gamma_bar = h.k * h.q / (2.0 * delta**2)  # layer-mean shear rate of eq. (E.1), 1/s
    D = h.D if h.D is not None else groups.diffusion_from_shear(gamma_bar, d_bar,
                                                                 C_D=h.C_diffusion)
    Pe = groups.peclet_heap(h.q, delta, D, L)
    Lambda = S * (L / delta**2)
    info = {
        "L_mm": L, "delta_mm": delta, "D_mm2_s": D, "q_mm2_s": h.q, "k": h.k,
        "d_bar_mm": d_bar, "mean_shear_rate_1_s": gamma_bar, "Pe": Pe,
        "Lambda_max": float(Lambda.max()), "S_max_mm": float(S.max()),
        "delta_over_L": delta / L, "n_species": mix.n,
        "rule": m.rule, "feed_mean": float(np.dot(mix.fractions, mix.values / dist.d0)),
    }
    return HeapModel(mixture=mix, a=mix.values / dist.d0, weights=weights, kinematics=kin,
                     Lambda=Lambda, Pe=Pe, groups=info)


@dataclass(slots=True, kw_only=True)
class HeapSolution:
    """Result of one path.

    Attributes:
        path: ``"march"`` or ``"2d"``.
        x_bottom: (m,) streamwise positions of the bottom samples.
        c_bottom: (m, n) concentrations at the layer bottom.
        deposited: (3, n) deposited volume per species in the thirds (dimensionless flux).
        feed_flux, deposited_flux, end_flux: (n,) per-species budget terms.
        grid_x, grid_z, grid_mean: structured samples of the mean property a~ (rank 0 only).
        stats: iterations, dofs, bounds, sum drift, timings.
        field_species: indices of the species written as fields.
        grid_species: (nz+1, nx+1, len(field_species)) samples of those species (rank 0).
    """

    path: str
    x_bottom: np.ndarray
    c_bottom: np.ndarray
    deposited: np.ndarray
    feed_flux: np.ndarray
    deposited_flux: np.ndarray
    end_flux: np.ndarray
    grid_x: np.ndarray
    grid_z: np.ndarray
    grid_mean: np.ndarray | None
    grid_species: np.ndarray | None
    field_species: tuple[int, ...]
    stats: dict[str, Any]

    def budget_error(self) -> np.ndarray:
        """Per species |feed - deposited - end outflow| / feed."""
        return np.abs(self.feed_flux - self.deposited_flux - self.end_flux) / np.maximum(
            np.abs(self.feed_flux), 1e-300)


def _field_species(n: int) -> tuple[int, ...]:
    return tuple(sorted({0, n // 2, n - 1}))


def _facet_tags(msh: mesh.Mesh) -> mesh.MeshTags:
    """Tag the bottom, top, inlet (x~ = 0) and end (x~ = x_end) facets (1-D: bottom, top)."""
    fdim = msh.topology.dim - 1
    msh.topology.create_connectivity(fdim, msh.topology.dim)
    facets = mesh.exterior_facet_indices(msh.topology)
    mid = mesh.compute_midpoints(msh, fdim, facets)
    tol = 1e-10
    if msh.topology.dim == 1:
        values = np.where(mid[:, 0] < -0.5, _BOTTOM, _TOP)
    else:
        values = np.select(
            [np.abs(mid[:, 1] + 1.0) < tol, np.abs(mid[:, 1]) < tol, np.abs(mid[:, 0]) < tol],
            [_BOTTOM, _TOP, _INLET], default=_END)
    order = np.argsort(facets)
    return mesh.meshtags(msh, fdim, facets[order].astype(np.int32),
                         values[order].astype(np.int32))


def _gather_grid(comm: MPI.Comm, coords: np.ndarray, values: np.ndarray, nx: int, nz: int,
                 x_end: float) -> np.ndarray | None:
    """Place owned nodal values at structured-grid nodes (x_i, z_j) on rank 0."""
    parts = comm.gather((coords, values), root=0)
    if comm.rank != 0:
        return None
    grid = np.full((nz + 1, nx + 1) + values.shape[1:], np.nan)
    for xz, v in parts:
        i = np.rint(xz[:, 0] / x_end * nx).astype(int)
        j = np.rint((xz[:, 1] + 1.0) * nz).astype(int)
        grid[j, i] = v
    return grid


def _stats(system: SpeciesSystem, t0: float, dofs: int) -> dict[str, Any]:
    lo, hi = system.bounds()
    return {"dofs_per_species": dofs, "dofs_total": dofs * system.n,
            "picard_iterations_total": int(sum(system.iterations)),
            "picard_iterations_max": int(max(system.iterations, default=0)),
            "linear_iterations": int(system.linear_iterations),
            "c_min": lo, "c_max": hi, "sum_drift": system.sum_drift(),
            "solve_time_s": time.perf_counter() - t0}


def _guard(model: HeapModel, n_cells: int, field: str) -> float:
    """Cell Peclet number of the percolation velocity across the layer; raise if above 1.

    The z~-direction is pure Galerkin (SUPG acts along the bulk velocity only), which is
    monotone for Pe_h = max|Lambda| max(gamma~) h Pe / 2 <= 1 (:func:`layer.cell_peclet`).
    """
    gamma_max = float(model.kinematics.shear(np.array(0.0), x=0.0))
    pe_h = cell_peclet(model.Lambda, gamma_max, model.Pe, 1.0 / n_cells)
    if pe_h > 1.0:
        need = required_cells(model.Lambda, gamma_max, model.Pe, 1.0)
        raise FemsegError(field, f"{n_cells} cells give a segregation cell Peclet number "
                          f"{pe_h:.3g} > 1", f">= {need} cells across the layer")
    return pe_h


def _picard(n: Params) -> PicardOptions:
    return PicardOptions(tol=n.picard_tol, max_iterations=n.picard_max, relaxation=n.relaxation)


def march_heap(model: HeapModel, numerics: Params, *,
               on_station: Callable[[int, float, np.ndarray], None] | None = None,
               progress: Progress | None = None) -> HeapSolution:
    """March eq. (3.9) in x~ on a 1-D mesh in z~ (mass weight u~; eq. 2.14).

    ``numerics.scheme``: backward Euler, or Crank-Nicolson with gamma~ at the step midpoint (so
    the x~-dependence of the shear rate keeps second order) after ``CN_STARTUP_STEPS`` Euler steps
    (Rannacher start-up: the well-mixed inlet is incompatible with the segregated boundary
    layers). The Picard iteration of each station starts from the linear extrapolation of the
    two previous stations. Deposition is the outflow (-w~) c = c/2 through z~ = -1, weighted
    over a step as the scheme weights it; the budget per species, feed = sum of the step
    deposits + int u~(x_end) c dz~, holds to round-off. The 1-D problem is
    tiny and sequential in x~, so it is solved redundantly on every rank (``COMM_SELF``):
    distributing a few hundred cells over ranks made it ~50x slower.

    Args:
        model: from :func:`build_model`.
        numerics: the ``[numerics]`` parameters (``n_z``, ``dx``, ``x_end``, Picard options).
        on_station: ``cb(k, x, c_bottom)`` after every accepted station (outputs as the run goes).
        progress: optional progress bar, updated once per station.
    """
    t0 = time.perf_counter()
    n_steps = max(1, round(numerics.x_end / numerics.dx))
    stations = np.linspace(0.0, numerics.x_end, n_steps + 1)
    _guard(model, numerics.n_z, "numerics.n_z")
    comm = MPI.COMM_SELF
    msh = mesh.create_interval(comm, numerics.n_z, [-1.0, 0.0])
    V = fem.functionspace(msh, ("Lagrange", 1))
    kin = model.kinematics
    z = V.tabulate_dof_coordinates()[:, 0]
    # Kinematics as UFL expressions of z~ (not interpolants): then d(u~)/dx~ + d(w~)/dz~ = 0
    # holds at every quadrature point and sum_i c_i = 1 solves the discrete equations.
    zeta = ufl.SpatialCoordinate(msh)[0]
    x_new_c, x_old_c = fem.Constant(msh, 0.0), fem.Constant(msh, 0.0)
    x_gamma = fem.Constant(msh, 0.0)  # x~ of gamma~: the new station (Euler), midpoint (CN)
    u_new = kin.ufl_streamwise(zeta, x_new_c)
    tags = _facet_tags(msh)
    terms = TransportTerms(
        velocity=ufl.as_vector([kin.ufl_normal(zeta)]), shear_rate=kin.ufl_shear(zeta, x_gamma),
        normal=ufl.as_vector([1.0]), diffusivity=fem.Constant(msh, 1.0 / model.Pe),
        dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh, subdomain_data=tags), outflow=(_BOTTOM,),
        supg="bulk")
    dt = fem.Constant(msh, stations[1] - stations[0])
    system = SpeciesSystem(V, terms, segregation=model.Lambda, scheme=numerics.scheme, dt=dt,
                           mass=u_new, mass_old=kin.ufl_streamwise(zeta, x_old_c),
                           picard=_picard(numerics),
                           quadrature_degree=numerics.quadrature_degree, prefix="heap_march")
    ints = SpeciesIntegrals(system, facets={}, mass=u_new)
    system.set_state(np.tile(model.feed, (system.n_local, 1)))
    owned = system.n_owned
    bottom_dof = np.flatnonzero(np.isclose(z, -1.0))
    field_species = _field_species(model.n)

    def bottom_values(C: np.ndarray) -> np.ndarray:
        return C[bottom_dof[0]].copy()

    def set_station(x_new: float, x_old: float) -> None:
        x_new_c.value, x_old_c.value = x_new, x_old

    set_station(0.0, 0.0)
    feed = ints.mass(system.C)
    c_bottom = [bottom_values(system.C)]
    step_deposit = []
    coords = [np.column_stack([np.zeros(owned), z[:owned]])]
    samples = [np.column_stack([system.C[:owned] @ model.a, system.C[:owned, field_species]])]
    for k in range(1, stations.size):
        x_old, x_new = stations[k - 1], stations[k]
        set_station(x_new, x_old)
        dt.value = x_new - x_old
        guess = system.C_old if k == 1 else 2.0 * system.C_old - system.C_older
        euler = numerics.scheme == "euler" or k <= CN_STARTUP_STEPS  # Rannacher start-up
        x_gamma.value = x_new if euler else 0.5 * (x_old + x_new)
        system.solve(guess=guess, scheme="euler" if euler else None)
        system.advance()
        c_bottom.append(bottom_values(system.C))
        # outflow (-w~(-1)) c = c/2 through z~ = -1, weighted as the scheme weights it
        weights = (0.0, 1.0) if euler else (0.5, 0.5)
        step_deposit.append(0.5 * (x_new - x_old) * (weights[0] * c_bottom[-2]
                                                     + weights[1] * c_bottom[-1]))
        coords.append(np.column_stack([np.full(owned, x_new), z[:owned]]))
        samples.append(np.column_stack([system.C[:owned] @ model.a,
                                        system.C[:owned, field_species]]))
        if on_station is not None:
            on_station(k, x_new, c_bottom[-1])
        if progress is not None:
            progress.update(x=f"{x_new:.3f}", its=system.iterations[-1])
    c_bottom = np.array(c_bottom)
    end = ints.mass(system.C)
    deposited = _deposit_thirds(stations, np.array(step_deposit), numerics.x_end)
    grid = _gather_grid(comm, np.concatenate(coords), np.concatenate(samples), n_steps,
                        numerics.n_z, numerics.x_end)
    return HeapSolution(
        path="march", x_bottom=stations, c_bottom=c_bottom, deposited=deposited,
        feed_flux=feed, deposited_flux=deposited.sum(axis=0), end_flux=end,
        grid_x=stations, grid_z=np.linspace(-1.0, 0.0, numerics.n_z + 1),
        grid_mean=None if grid is None else grid[..., 0],
        grid_species=None if grid is None else grid[..., 1:], field_species=field_species,
        stats={**_stats(system, t0, V.dofmap.index_map.size_global), "stations": n_steps})


def _deposit_thirds(stations: np.ndarray, step: np.ndarray, x_end: float) -> np.ndarray:
    """Deposited volume per third; step k deposits ``step[k-1]`` evenly over (x_{k-1}, x_k]."""
    edges = np.array([0.0, x_end / 3.0, 2.0 * x_end / 3.0, x_end])
    lo, hi = stations[:-1], stations[1:]
    out = np.zeros((3, step.shape[1]))
    for t in range(3):
        overlap = np.clip(np.minimum(hi, edges[t + 1]) - np.maximum(lo, edges[t]), 0.0, None)
        out[t] = (overlap / (hi - lo)) @ step
    return out


def _trace_thirds(x: np.ndarray, flux: np.ndarray, x_end: float) -> np.ndarray:
    """Exact integrals of the piecewise-linear (P1) bottom flux over the three thirds."""
    edges = np.array([0.0, x_end / 3.0, 2.0 * x_end / 3.0, x_end])
    fine = np.union1d(x, edges)
    values = np.column_stack([np.interp(fine, x, f) for f in flux.T])
    out = np.zeros((3, flux.shape[1]))
    for t in range(3):
        inside = (fine >= edges[t]) & (fine <= edges[t + 1])
        out[t] = np.trapezoid(values[inside], fine[inside], axis=0)
    return out


def solve_heap_2d(model: HeapModel, numerics: Params, *, comm: MPI.Comm) -> HeapSolution:
    """Steady eq. (3.9) on the square, P1 triangles, SUPG along (u~, w~), Picard.

    The feed enters through x~ = 0 ((u.n) c_in), material deposits through z~ = -1 ((u.n) c),
    and a domain cut at x_end < 1 lets (u.n) c leave through x~ = x_end. Diffusion acts along z~
    only (delta/L << 1, eq. 2.13 -> 2.14). Linear solves: :data:`DIRECT_2D` merged with
    ``numerics.petsc``.
    """
    t0 = time.perf_counter()
    nx, nz, x_end = numerics.nx_2d, numerics.nz_2d, numerics.x_end
    _guard(model, nz, "numerics.nz_2d")
    msh = mesh.create_rectangle(comm, [[0.0, -1.0], [x_end, 0.0]], [nx, nz],
                                cell_type=mesh.CellType.triangle)
    V = fem.functionspace(msh, ("Lagrange", 1))
    tags = _facet_tags(msh)
    X = ufl.SpatialCoordinate(msh)
    kin = model.kinematics
    terms = TransportTerms(
        velocity=kin.ufl_velocity(X), shear_rate=kin.ufl_shear_rate(X),
        normal=ufl.as_vector([0.0, 1.0]), diffusivity=fem.Constant(msh, 1.0 / model.Pe),
        diffusion="normal", dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh, subdomain_data=tags),
        outflow=(_BOTTOM, _END), inflow=(_INLET,), supg="bulk")
    system = SpeciesSystem(V, terms, segregation=model.Lambda, scheme="steady",
                           with_inflow=True, picard=_picard(numerics),
                           petsc_options={**DIRECT_2D, **dict(numerics.petsc or {})},
                           quadrature_degree=numerics.quadrature_degree, prefix="heap_2d")
    feed = np.tile(model.feed, (system.n_local, 1))
    system.inflow[:] = feed
    system.set_state(feed)
    ints = SpeciesIntegrals(system, facets={"bottom": (_BOTTOM,), "inlet": (_INLET,),
                                            "end": (_END,)})
    system.solve()
    owned = system.n_owned
    xz = V.tabulate_dof_coordinates()[:owned, :2]
    field_species = _field_species(model.n)
    C = system.C[:owned]
    grid = _gather_grid(comm, xz, np.column_stack([C @ model.a, C[:, field_species]]), nx, nz,
                        x_end)
    at_bottom = np.isclose(xz[:, 1], -1.0)
    parts = comm.allgather((xz[at_bottom, 0], C[at_bottom]))
    xb = np.concatenate([p[0] for p in parts])
    cb = np.concatenate([p[1] for p in parts])
    xb, first = np.unique(xb, return_index=True)
    cb = cb[first]
    return HeapSolution(
        path="2d", x_bottom=xb, c_bottom=cb, deposited=_trace_thirds(xb, 0.5 * cb, x_end),
        feed_flux=-ints.flux("inlet", system.inflow),
        deposited_flux=ints.flux("bottom", system.C),
        end_flux=ints.flux("end", system.C), grid_x=np.linspace(0.0, x_end, nx + 1),
        grid_z=np.linspace(-1.0, 0.0, nz + 1),
        grid_mean=None if grid is None else grid[..., 0],
        grid_species=None if grid is None else grid[..., 1:], field_species=field_species,
        stats=_stats(system, t0, V.dofmap.index_map.size_global))


def deposited_distributions(model: HeapModel, sol: HeapSolution) -> dict[str, np.ndarray]:
    """Deposited pdfs per unit a~ in the three thirds and the feed pdf (fig. 3.4 / 3.9).

    The deposited volume fractions of a third are the flux-weighted bottom concentrations over
    it, p_i = int_third c_i dx~ / sum_j int_third c_j dx~; dividing by the species' quadrature
    weight gives the density per unit a~. Weighted by each third's share of the total deposit,
    the three fraction vectors average to the feed fractions when x_end = 1 (conservation).
    """
    totals = sol.deposited.sum(axis=1)
    out = {"feed": model.feed / model.weights}
    for t, name in enumerate(THIRDS):
        out[name] = sol.deposited[t] / totals[t] / model.weights
    out["share"] = totals / totals.sum()
    return out


def _mean(model: HeapModel, c: np.ndarray) -> np.ndarray:
    return (c @ model.a) / c.sum(axis=-1)


def _summarise(model: HeapModel, sol: HeapSolution) -> dict[str, Any]:
    err = sol.budget_error()
    dist = deposited_distributions(model, sol)
    third_means = [float(np.dot(dist[name] * model.weights, model.a)) for name in THIRDS]
    return {
        **sol.stats,
        "budget": {"feed_flux": sol.feed_flux, "deposited_flux": sol.deposited_flux,
                   "end_flux": sol.end_flux, "relative_error": err,
                   "worst_relative_error": float(err.max())},
        "deposited_share": dist["share"],
        "deposited_mean": dict(zip(THIRDS, third_means)),
        "bottom_mean_first_last": [float(_mean(model, sol.c_bottom[0])),
                                   float(_mean(model, sol.c_bottom[-1]))],
    }


def compare_paths(model: HeapModel, march: HeapSolution, twod: HeapSolution) -> dict[str, float]:
    """Max difference of the bottom mean property and of the deposited pdfs between paths."""
    m = np.interp(twod.x_bottom, march.x_bottom, _mean(model, march.c_bottom))
    d_m, d_2 = deposited_distributions(model, march), deposited_distributions(model, twod)
    pdf_err = max(float(np.abs(d_m[t] - d_2[t]).max() / d_m["feed"].max()) for t in THIRDS)
    return {"bottom_mean_max_abs_diff": float(np.abs(m - _mean(model, twod.c_bottom)).max()),
            "deposited_pdf_max_rel_diff": pdf_err}


# -- outputs -----------------------------------------------------------------------------------
def _labels(model: HeapModel) -> tuple[str, float, str]:
    if model.mixture.property == "size":
        return "<a~>", model.mixture.d0, "a~ = d/d0"
    return "<rho> (kg/m^3)", model.mixture.d0, "rho (kg/m^3)"


def _write_path_outputs(model: HeapModel, sol: HeapSolution, out: OutputDir,
                        outputs: Params) -> None:
    label, ref, _ = _labels(model)
    scale = 1.0 if model.mixture.property == "size" else ref
    if outputs.profiles:
        out.write_csv(f"bottom_{sol.path}.csv", ["x", "mean_a", "mean_value"],
                      np.column_stack([sol.x_bottom, _mean(model, sol.c_bottom),
                                       _mean(model, sol.c_bottom) * ref]))
        if out.comm.rank == 0:
            gx, gz = np.meshgrid(sol.grid_x, sol.grid_z)
            out.write_csv(f"map_{sol.path}.csv", ["x", "z", "mean_a"],
                          np.column_stack([gx.ravel(), gz.ravel(), sol.grid_mean.ravel()]))
        dist = deposited_distributions(model, sol)
        out.write_csv(f"deposited_{sol.path}.csv",
                      ["a", "value", "weight", "feed", *THIRDS],
                      np.column_stack([model.a, model.values, model.weights, dist["feed"],
                                       *(dist[t] for t in THIRDS)]))
    if outputs.figures and out.comm.rank == 0:
        fig = new_figure(figsize=(6.0, 3.2))
        plot_field(fig.add_subplot(), sol.grid_x, sol.grid_z, sol.grid_mean * scale,
                   label=label, xlabel="x~", zlabel="z~", cmap="viridis")
        out.save_figure(f"map_{sol.path}.png", fig)
    if outputs.fields:
        _write_fields(model, sol, out)


def _write_fields(model: HeapModel, sol: HeapSolution, out: OutputDir) -> None:
    """Mean property and the smallest/middle/largest species on a P1 grid of the square."""
    comm = out.comm
    nx, nz = sol.grid_x.size - 1, sol.grid_z.size - 1
    x_end = float(sol.grid_x[-1])
    msh = mesh.create_rectangle(comm, [[0.0, -1.0], [x_end, 0.0]], [nx, nz])
    V = fem.functionspace(msh, ("Lagrange", 1))
    grid = comm.bcast(None if comm.rank else np.concatenate(
        [sol.grid_mean[..., None], sol.grid_species], axis=-1), root=0)
    xz = V.tabulate_dof_coordinates()[:, :2]
    i = np.rint(xz[:, 0] / x_end * nx).astype(int)
    j = np.rint((xz[:, 1] + 1.0) * nz).astype(int)
    if comm.rank == 0:
        out.file("fields").mkdir(parents=True, exist_ok=True)
    comm.barrier()
    names = ["mean_property", *(f"c_{model.a[s]:.3f}" for s in sol.field_species)]
    funcs = []
    for col, name in enumerate(names):
        f = fem.Function(V, name=name)
        f.x.array[:] = grid[j, i, col]
        funcs.append(f)
    with FieldWriter(comm, out.file(f"fields/heap_{sol.path}.bp"), funcs,
                     moving_mesh=False) as writer:
        writer.write(0.0)


def _write_comparison_figures(model: HeapModel, sols: list[HeapSolution], out: OutputDir) -> None:
    if out.comm.rank != 0:
        return
    label, ref, xlabel = _labels(model)
    scale = 1.0 if model.mixture.property == "size" else ref
    fig = new_figure(figsize=(5.0, 3.2))
    ax = fig.add_subplot()
    for sol in sols:
        ax.plot(sol.x_bottom, _mean(model, sol.c_bottom) * scale, label=sol.path)
    ax.set_xlabel("x~")
    ax.set_ylabel(f"{label} at z~ = -1")
    ax.legend()
    out.save_figure("bottom.png", fig)
    fig = new_figure(figsize=(5.0, 3.2))
    ax = fig.add_subplot()
    sol = sols[0]
    dist = deposited_distributions(model, sol)
    x = model.a * scale
    ax.plot(x, dist["feed"] / scale, "k-", label="feed")
    for name, colour in zip(THIRDS, ("tab:red", "tab:blue", "tab:green")):
        ax.plot(x, dist[name] / scale, color=colour, label=f"{name} ({sol.path})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("deposited pdf")
    ax.legend()
    out.save_figure("deposited.png", fig)


def _march_reporting(model: HeapModel, numerics: Params, summary: Summary, *, comm: MPI.Comm,
                     quiet: bool) -> HeapSolution:
    """March with a progress bar, rewriting ``summary.json`` every tenth of the heap."""
    n_steps = max(1, round(numerics.x_end / numerics.dx))
    every = max(1, n_steps // 10)

    def flush(k: int, x: float, c_bottom: np.ndarray) -> None:
        if k % every == 0:
            summary.set(progress={"path": "march", "x": x})
            summary.flush()

    with Progress(n_steps, comm=comm, enabled=False if quiet else None,
                  label="heap march") as bar:
        return march_heap(model, numerics, on_station=flush, progress=bar)


def run(config: Mapping[str, Any], out: OutputDir, *, comm: MPI.Comm, quiet: bool = False,
        resume: bool = False) -> dict[str, Any]:
    """Run the bounded-heap scene and write its outputs into ``out``.

    Args:
        config: validated ``heap`` parameters (or a raw table, validated here).
        out: the run's output directory.
        comm: communicator of the run.
        quiet: no progress bar.
        resume: accepted for the dispatcher's contract; a steady heap has nothing to resume,
            so the run is recomputed.

    Returns:
        The summary dictionary (also written to ``summary.json``).
    """
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    model = build_model(p)
    summary = Summary(out)
    summary.set(scene="heap", inputs=to_jsonable(p), groups=model.groups,
                species={"a": model.a, "values": model.values, "units": model.mixture.units,
                         "feed_fractions": model.feed}, resumed=False)
    summary.flush()
    choice = p.numerics["path"]  # item access: Params.path is the table's own key path
    paths = ("march", "2d") if choice == "both" else (choice,)
    sols = []
    try:
        for path in paths:
            if path == "march":
                sol = _march_reporting(model, p.numerics, summary, comm=comm, quiet=quiet)
            else:
                sol = solve_heap_2d(model, p.numerics, comm=comm)
            sols.append(sol)
            summary[path] = _summarise(model, sol)
            _write_path_outputs(model, sol, out, p.outputs)
            summary.flush()
        if len(sols) == 2:
            summary["comparison"] = compare_paths(model, *sols)
        if p.outputs.figures:
            _write_comparison_figures(model, sols, out)
        worst = max(summary[s.path]["budget"]["worst_relative_error"] for s in sols)
        summary.set(conservation_worst_relative_error=worst,
                    dofs={s.path: s.stats["dofs_total"] for s in sols})
        summary.data.pop("progress", None)
        summary.complete()
    except BaseException as err:
        summary.fail(err)
        raise
    return summary.data
