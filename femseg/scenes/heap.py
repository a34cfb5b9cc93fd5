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

Two solution paths (``numerics.path``), both the generic layer solvers of
:mod:`femseg.scenes.layer` with the kinematics of eq. (E.3) as exact UFL expressions
(:func:`layer_kinematics`), so that ``d(u~)/dx~ + d(w~)/dz~ = 0`` holds at every quadrature point
and ``sum_i c_i = 1`` is an exact discrete solution:

* ``"march"`` (default): x~ is time-like, so the equation is marched in x~ on a 1-D P1 mesh in z~
  (:func:`~femseg.scenes.layer.march_layer`: fixed operators, adaptive ESDIRK4 by default), solved
  redundantly on every rank; each species' flux int u~ c_i dz~ changes exactly by its deposition,
  so the budget closes to round-off;
* ``"2d"``: the steady problem on a P1 triangle mesh of the square, SUPG along the bulk velocity
  (sum c = 1 kept exactly), diffusion along z~ only, Picard on the lagged percolation velocity,
  LU solves (:data:`DIRECT_2D`); ``"both"`` runs both and reports their difference.

Both refuse results outside ``[-1e-3, 1 + 1e-3]``, naming the resolution to raise.

Outputs: ``summary.json`` (inputs, groups, per-species budgets, iterations, bounds, sum-c drift);
the rest by :mod:`femseg.scenes.heap_output`.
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
from mpi4py import MPI

from femseg import groups
from femseg.config import OUTPUTS, TABLE, Field, Params, Section, register_schema, validate
from femseg.errors import FemsegError
from femseg.kinematics.heap import HEAP_K_DEFAULT, BoundedHeapKinematics
from femseg.mixture import Distribution, Mixture
from femseg.output import OutputDir
from femseg.marching import SCHEMES
from femseg.progress import Progress
from femseg.scenes.base import SceneRun
from femseg.scenes.heap_output import (
    HeapSolution, _summarise, compare_paths, field_species_indices, layer_stats, sample_grids,
    trace_thirds, write_comparison_figures, write_path_outputs,
)
from femseg.scenes.layer import (
    COUPLINGS, LayerKinematics, march_layer, solve_layer_2d,
)
from femseg.scenes.mixture_input import discretise_feed, feed_distribution, mixture_section
from femseg.segregation import DensitySegregation, SizeSegregation
from femseg.species import PicardOptions

__all__ = [
    "DIRECT_2D",
    "SCHEMA",
    "HeapModel",
    "build_model",
    "layer_kinematics",
    "march_heap",
    "run",
    "solve_heap_2d",
]

DIRECT_2D = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
"""Default KSP of the 2-D path: GMRES with block-Jacobi/ILU stagnates on two ranks for this
steady, x~-hyperbolic operator (no streamwise diffusion), and MUMPS is as fast serially."""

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
        Field("scheme", str, default="esdirk4", choices=SCHEMES,
              doc="marching in x~: esdirk4 (adaptive, 4th order), cn or euler (fixed dx)"),
        Field("tol", float, default=1e-4, lo=0.0, lo_open=True,
              doc="esdirk4: largest local x~ error of a step (max norm)"),
        Field("dx", float, required=False, lo=0.0, hi=0.5, lo_open=True,
              doc="marching x~ step of euler/cn; the largest step of esdirk4"),
        Field("coupling", str, default="auto", choices=COUPLINGS,
              doc="species coupling of a marching stage (Newton, Picard, by species count)"),
        Field("x_end", float, default=1.0, lo=0.05, hi=1.0, doc="downstream end of the domain"),
        Field("nx_2d", int, default=120, lo=3, hi=4000, doc="2-D cells along x~"),
        Field("nz_2d", int, default=120, lo=2, hi=4000, doc="2-D cells along z~"),
        Field("picard_tol", float, default=1e-9, lo=0.0, lo_open=True),
        Field("picard_max", int, default=100, lo=1),
        Field("relaxation", float, default=1.0, lo=0.0, hi=1.0, lo_open=True,
              doc="2-D Picard under-relaxation"),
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
    if m.property == "density":
        d_max = m.d
    else:
        d_max = float(mix.bounds[-1] if mix.bounds is not None else mix.values.max())
    if 1e3 * h.W < 10.0 * d_max:
        raise FemsegError("heap.W", f"got {1e3 * h.W:g} mm: narrower than ten particles "
                          f"({d_max:g} mm)", f"[{10.0 * d_max:g}, inf) mm (a bare number is mm: "
                          "write \"0.69 m\" for metres)")
    if h.W_F >= h.W:
        raise FemsegError("heap.W_F", f"got {1e3 * h.W_F:g} mm >= W = {1e3 * h.W:g} mm",
                          f"[0, {1e3 * h.W:g}) mm")
    L = h.L if h.L is not None else 1e3 * (h.W - h.W_F) / math.cos(math.radians(h.phi))
    delta = h.delta if h.delta is not None else 10.0 * d_bar
    if delta >= L:
        key = "heap.delta" if h.delta is not None else "heap.L"
        raise FemsegError(key, f"the layer thickness delta = {delta:g} mm is not smaller than its "
                          f"length L = {L:g} mm (the model needs delta/L << 1, ch. 3)",
                          "delta < L (a bare number is mm)")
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


def layer_kinematics(model: HeapModel) -> LayerKinematics:
    """Eq. (E.3) as separable layer kinematics: ``u~ = (1 - x~) U(z~)``, ``w~ = W(z~)``, exact
    UFL expressions in the forms (so ``d(u~)/dx~ + d(w~)/dz~ = 0`` at every quadrature point and
    ``sum_i c_i = 1`` solves the discrete equations), shear ``gamma~ = dU/dz~ = k U``."""
    kin = model.kinematics
    return LayerKinematics(u=lambda z: kin.streamwise(z, x=0.0), w=kin.normal, slope=-1.0,
                           u_ufl=lambda z: kin.ufl_streamwise(z, 0.0), w_ufl=kin.ufl_normal)


def _layer_inputs(model: HeapModel, numerics: Params) -> dict[str, Any]:
    """What both paths pass to the layer solvers: the layer ``[0, x_end] x [-1, 0]``, the feed
    at ``x~ = 0``, deposition through ``z~ = -1``."""
    feed = model.feed
    return dict(segregation=model.Lambda, peclet=model.Pe,
                inlet=lambda z: np.tile(feed[:, None], (1, np.size(z))),
                x_range=(0.0, numerics.x_end), z_range=(-1.0, 0.0), bottom="outflow",
                picard=PicardOptions(tol=numerics.picard_tol, max_iterations=numerics.picard_max,
                                     relaxation=numerics.relaxation),
                quadrature_degree=numerics.quadrature_degree)


def march_heap(model: HeapModel, numerics: Params, *,
               on_station: Callable[[int, float, np.ndarray], None] | None = None,
               progress: Progress | None = None) -> HeapSolution:
    """March eq. (3.9) in x~ on a 1-D mesh in z~ (:func:`femseg.scenes.layer.march_layer`).

    ``numerics.scheme``: ``esdirk4`` (adaptive for ``numerics.tol``), ``cn`` or ``euler``
    (fixed ``dx``). The march lands on the thirds' boundaries x_end/3, 2 x_end/3, so every step
    deposits into one third: the deposit of a step is its stage-weighted outflow (-w~) c = c/2
    through z~ = -1, and the budget per species, feed = sum of the step deposits + int u~(x_end)
    c dz~, holds to round-off. The bottom curve is reported at the accepted steps; the maps are
    the recorded profiles interpolated (PCHIP) onto ``n_z + 1`` columns.

    Args:
        model: from :func:`build_model`.
        numerics: the ``[numerics]`` parameters (``n_z``, ``scheme``, ``tol``, ``dx``, ...).
        on_station: ``cb(k, x, c_bottom)`` after every accepted step (outputs as the run goes).
        progress: optional progress bar over x~ (1000 units).
    """
    t0 = time.perf_counter()
    x_end = numerics.x_end
    done = [0]

    def on_step(step) -> None:
        if on_station is not None:
            on_station(step.index, step.x_new, step.C[0].copy())
        if progress is not None:
            units = round(1000 * step.x_new / x_end)
            progress.update(units - done[0], x=f"{step.x_new:.3f}", its=step.iterations)
            done[0] = units

    sol = march_layer(layer_kinematics(model), n_cells=numerics.n_z, scheme=numerics.scheme,
                      tol=numerics.tol, dx=numerics.dx, coupling=numerics.coupling,
                      stations=x_end * np.array([1.0, 2.0]) / 3.0, record_steps=True,
                      cells_field="numerics.n_z", on_step=on_step, **_layer_inputs(model, numerics))
    third = np.searchsorted(x_end * np.array([1.0, 2.0]) / 3.0, sol.step_x[1:] - 1e-12 * x_end)
    deposited = np.array([sol.step_deposit[third == t].sum(axis=0) for t in range(3)])
    x_grid = np.linspace(0.0, x_end, numerics.n_z + 1)
    mean, species = sample_grids(model, sol.x, sol.c, x_grid)
    return HeapSolution(
        path="march", x_bottom=sol.x, c_bottom=sol.c[:, 0, :], deposited=deposited,
        feed_flux=sol.budget["inflow"], deposited_flux=deposited.sum(axis=0),
        end_flux=sol.budget["outflow"], grid_x=x_grid, grid_z=sol.z, grid_mean=mean,
        grid_species=species, field_species=field_species_indices(model.n),
        stats={**layer_stats(sol, model.n, t0), "stations": int(sol.march.steps)})


def solve_heap_2d(model: HeapModel, numerics: Params, *, comm: MPI.Comm) -> HeapSolution:
    """Steady eq. (3.9) on the square (:func:`femseg.scenes.layer.solve_layer_2d`, exact UFL
    kinematics): SUPG along (u~, w~), Picard, LU (:data:`DIRECT_2D` merged with
    ``numerics.petsc``).

    The feed enters through x~ = 0 ((u.n) c_in), material deposits through z~ = -1 ((u.n) c),
    and a domain cut at x_end < 1 lets (u.n) c leave through x~ = x_end. Diffusion acts along z~
    only (delta/L << 1, eq. 2.13 -> 2.14). A result outside [-1e-3, 1 + 1e-3] is refused naming
    ``numerics.nx_2d`` or ``numerics.nz_2d`` (the direction of the larger jump at the worst node).
    """
    t0 = time.perf_counter()
    sol = solve_layer_2d(layer_kinematics(model), nx=numerics.nx_2d, nz=numerics.nz_2d,
                         supg="bulk", petsc_options={**DIRECT_2D, **dict(numerics.petsc or {})},
                         fields=("numerics.nx_2d", "numerics.nz_2d"), comm=comm,
                         **_layer_inputs(model, numerics))
    c_bottom = sol.c[:, 0, :]
    outflow_speed = -float(model.kinematics.normal(np.array(-1.0)))  # (w~.n) at z~ = -1
    mean, species = sample_grids(model, sol.x, sol.c, sol.x)
    return HeapSolution(
        path="2d", x_bottom=sol.x, c_bottom=c_bottom,
        deposited=trace_thirds(sol.x, outflow_speed * c_bottom, numerics.x_end),
        feed_flux=sol.budget["inflow"], deposited_flux=sol.budget["deposited"],
        end_flux=sol.budget["outflow"], grid_x=sol.x, grid_z=sol.z, grid_mean=mean,
        grid_species=species, field_species=field_species_indices(model.n),
        stats=layer_stats(sol, model.n, t0))


def _march_reporting(model: HeapModel, numerics: Params, run: SceneRun) -> HeapSolution:
    """March with a progress bar over x~ (the run's heartbeat rewrites ``summary.json``)."""
    bar = run.progress(1000, label="heap march")
    with bar:
        return march_heap(model, numerics, progress=bar)


def run(config: Mapping[str, Any], out: OutputDir, *, comm: MPI.Comm, quiet: bool = False,
        resume: bool = False) -> dict[str, Any]:
    """Run the bounded-heap scene and write its outputs into ``out`` (:class:`SceneRun`).

    Checks: concentrations within [-1e-3, 1 + 1e-3] on every path (the solvers refuse worse
    already, naming the resolution), sum-c drift <= 1e-6, per-species budget <= 1e-6.

    Args:
        config: validated ``heap`` parameters (or a raw table, validated here).
        out: the run's output directory.
        comm: communicator of the run.
        quiet: no progress bar.
        resume: return a complete earlier run in ``out`` (a steady heap has no intermediate
            state worth resuming: anything else is recomputed).

    Returns:
        The summary dictionary (also written to ``summary.json``).
    """
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    with SceneRun("heap", p, out, comm=comm, quiet=quiet, resume=resume) as run:
        if run.finished:
            return run.data
        model = build_model(p)
        run.start(groups=model.groups, species={
            "a": model.a, "values": model.values, "units": model.mixture.units,
            "feed_fractions": model.feed})
        choice = p.numerics["path"]  # item access: Params.path is the table's own key path
        sols = []
        for path in ("march", "2d") if choice == "both" else (choice,):
            if path == "march":
                sol = _march_reporting(model, p.numerics, run)
            else:
                sol = solve_heap_2d(model, p.numerics, comm=comm)
            sols.append(sol)
            run.flush(force=True, **{path: _summarise(model, sol)})
            write_path_outputs(model, sol, out, p.outputs)
        if len(sols) == 2:
            run.summary["comparison"] = compare_paths(model, *sols)
        if p.outputs.figures:
            write_comparison_figures(model, sols, out)
        worst = max(float(s.budget_error().max()) for s in sols)
        run.check_bounds(min(s.stats["c_min"] for s in sols), max(s.stats["c_max"] for s in sols),
                         hint="refine numerics.n_z (march) or numerics.nx_2d / nz_2d (2-D)")
        run.check_sum(max(s.stats["sum_drift"] for s in sols), tol=1e-6,
                      hint="tighten numerics.picard_tol")
        run.check("budget", value=worst, limit=1e-6, hint="tighten numerics.picard_tol")
        run.complete(conservation_worst_relative_error=worst,
                     dofs={s.path: s.stats["dofs_total"] for s in sols})
    return run.data
