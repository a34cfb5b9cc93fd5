"""Hopper discharge: a polydisperse flowing layer on a descending V surface over the bulk (ch. 5).

The seed's §5.3 on one moving mesh. The left half of the quasi-2D hopper of fig. 5.1(a) holds the
material below a V-shaped free surface at angle eta that descends as the hopper empties at the
rate Q (:class:`~femseg.kinematics.discharge.DischargeGeometry`, derived in MOVING.md §3). A
flowing layer of constant thickness delta = 15 d_bar runs down the surface over the bulk; the
bulk velocity is eq. (5.4) with continuity (b = 3 d_bar), solved once on the whole hopper, and the
layer's exponential profile (k = 2.3) is fed by the bulk-layer exchange
(:class:`~femseg.kinematics.discharge.DischargeKinematics`: one continuous P2 stream function, so
the discrete velocity is exactly divergence-free, the walls and the symmetry line are exact
streamlines and the free surface is one relative to the mesh). Each species obeys eq. (5.1)
with the percolation velocity (5.2)-(5.3) acting in the layer only, along the surface normal,
and D = C_D gamma_dot d_bar^2 (5.5) in layer and bulk.

Numerics. P1 concentrations on the material mesh (:mod:`femseg.meshes.hopper_material`: layer
and bulk regions conforming to the interface), conservative ALE (:mod:`femseg.ale`, forms of
:mod:`femseg.forms.transport` assembled on each step's midpoint configuration), Crank-Nicolson
by default (backward Euler available; BDF2 is not offered: its mesh-velocity combination does not
keep the free surface an exact streamline of the descent rate used here), SUPG along the
species-independent velocity (``supg = "bulk"``), one linearly implicit Picard sweep per step,
the split operator A_base + A_seg[s_i] (the shared part once per step). Mesh motion
(:mod:`femseg.motion`): the free-surface and interface nodes move with the surface (the layer
band translates where the wall is vertical), the walls and the symmetry line are sliding, the
outlet is fixed, the rest follows by harmonic extension. The mesh is rebuilt when its quality
requires it (smallest angle, area ratio), and at the events of the geometry: when the
interface's wall end reaches the wall kink, when the surface's corner comes within ``kink_gap``
of it (the corner's window: no quality remesh inside, crossed in one step) and just before the
surface reaches it (the switch to the converging section). The steps from ``h_layer`` above the
kink to the switch are backward Euler (:meth:`HopperDischarge.step_scheme`).
``numerics.limiter = "fct"`` flux-corrects every species step (FEM-FCT,
:class:`femseg.flux_correction.SpeciesFct`: each species' volume exact, its local bounds kept by
the correction; it needs ``closure = "eliminate"`` and ``scheme = "euler"``:
:func:`check_limiter`). The bound of the eliminated species (1 - sum of the others) is not
guaranteed: the run's own check measures it. Each rebuild
moves the species by P1 interpolation with their volumes restored
(``numerics.restore_volume``; the defect before restoring is reported).

The run ends when the layer bottom reaches the outlet on the centre line (plus one layer cell):
with the seed's geometry at V_d/V_t = 0.98 (the last 2 % are the V's tip inside the converging
section, where a layer of constant thickness over a bulk no longer fits).

Units: the scene file uses mm, mm^2/s, deg and s (SPEC §8); internally SI (m, s), as the hopper
kinematics. ``summary.json`` echoes the inputs with their units.

Outputs (``out``): ``summary.json`` (budgets per species: initial = in hopper + discharged;
remeshes with their volume defects; exchange identity; descent check; timings);
``maps/abar_t<t>.png`` (mean size over the whole hopper, reflected, fig. 5.2 middle row);
``profiles/width_t<t>.csv``/``.png`` (mean size across the width at fixed heights, the left
half; the figure reflected: fig. 5.2 bottom row);
``layer/layer_t<t>.csv``/``.png`` (the flowing layer in (x~, z~) and its bottom, fig. 5.4);
``discharge.csv``/``.png`` (a_d/a_t against V_d/V_t, fig. 5.7); ``psd.csv``/``.png``
(discharged distributions at V_d/V_t = 0, 0.5, 1, fig. 5.8); ``fields/state_t<t>.npz`` (node
coordinates in mm and concentrations: an initial state for another run) and ``fields/*.bp``.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import io
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from dolfinx import fem, geometry
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femseg.config import OUTPUTS, Field, Params, Section, register_schema, validate
from femseg.domain import Domain
from femseg.errors import FemsegError
from femseg.forms.transport import TransportTerms
from femseg.kinematics.discharge import (
    BulkStreamFunction,
    DischargeGeometry,
    DischargeKinematics,
)
from femseg.kinematics.hopper import solve_bulk_velocity
from femseg.meshes.hopper import HopperGeometry, build_hopper_mesh
from femseg.meshes.hopper_material import build_material_domain, interface_wall_node, kink_window
from femseg.motion import Fixed, MeshMotion, Prescribed, Sliding, quality
from femseg.output import FieldWriter, OutputDir, atomic_write_bytes, new_figure
from femseg.problem import MovingProblem, RemeshPolicy
from femseg.scenes.base import SceneRun
from femseg.scenes.hopper_fill import FILL, compute_fill, fill_outputs, handover, spread
from femseg.scenes.mixture_input import (
    build_mixture, mixture_section, scoped, segregation_matrix, segregation_section,
)
from femseg.species import PicardOptions, SpeciesSystem
from femseg.timestepping import StepControl, TimeStepper

__all__ = ["SCHEMA", "DischargeModel", "HopperDischarge", "build_model", "crossovers",
           "discharge_samples", "run", "sweep_figure"]

MM = 1e-3


def _mixture() -> Section:
    """The shared ``[mixture]`` section with the seed's log-normal case as the default."""
    base = mixture_section(distribution="lognormal", a_max=1.5, d_alpha=0.03, d=2.0,
                           discrete=True, doc="initial mixture (ch. 5: truncated log-normal)")
    entries = [replace(e, default=0.27) if e.name == "mu" else e for e in base.entries]
    return Section(base.name, *entries, doc=base.doc)


SCHEMA = Section(
    "hopper",
    Section(
        "hopper",
        Field("W", float, default=400.0, units="mm", lo=0.0, lo_open=True, doc="inlet width"),
        Field("W_o", float, default=60.0, units="mm", lo=0.0, lo_open=True, doc="outlet width"),
        Field("beta", float, default=65.0, units="deg", lo=0.0, hi=90.0, lo_open=True,
              hi_open=True, doc="wall inclination from the horizontal"),
        Field("H", float, default=840.0, units="mm", lo=0.0, lo_open=True,
              doc="fill height H_v + H_c"),
        Field("T", float, default=12.0, units="mm", lo=0.0, lo_open=True,
              doc="gap thickness (reported only)"),
        Field("eta", float, default=25.0, units="deg", lo=0.0, hi=90.0, lo_open=True,
              hi_open=True, doc="V-surface angle (not printed in the seed: a repose angle)"),
        Field("Q", float, default=40000.0, units="mm^2/s", lo=0.0, lo_open=True,
              doc="2-D discharge rate of the whole hopper (seed: ~0.04 m^2/s, see docs)"),
        Field("b", float, default=3.0, lo=1.5, hi=4.5, doc="kinematic length b/d_bar, eq. 5.4"),
        Field("delta", float, default=15.0, lo=1.0, hi=100.0, doc="layer thickness / d_bar"),
        Field("C_D", float, default=0.1, lo=0.0, lo_open=True, doc="D = C_D gamma d^2, eq. 5.5"),
        doc="geometry and kinematics (fig. 5.1, §5.3)",
    ),
    _mixture(),
    segregation_section(doc="segregation length S, eq. 5.3 (size) or 3.12 (density)"),
    Section(
        "initial",
        Field("state", str, default="mixed", choices=("mixed", "file"),
              doc="well mixed, or a state file written by a femseg run (fields/state_*.npz)"),
        Field("file", str, required=False, doc="path of the state file (state = file)"),
    ),
    FILL,
    Section(
        "numerics",
        Field("h_layer", float, default=6.0, units="mm", lo=0.0, lo_open=True,
              doc="cell size in the layer (at most delta/2)"),
        Field("h_bulk", float, default=15.0, units="mm", lo=0.0, lo_open=True,
              doc="cell size in the bulk"),
        Field("grading", float, default=3.0, lo=0.0, lo_open=True,
              doc="size ramp below the layer, in units of h_bulk"),
        Field("h_centre", float, required=False, units="mm", lo=0.0, lo_open=True,
              doc="cell size along the centre line (default h_layer)"),
        Field("centre_width", float, required=False, units="mm", lo=0.0,
              doc="half-width of the refined centre band (default delta/2)"),
        Field("h_kinematics", float, default=5.0, units="mm", lo=0.0, lo_open=True,
              doc="mesh size of the bulk-velocity solve (eq. 5.4)"),
        Field("scheme", str, default="cn", choices=("cn", "euler")),
        Field("dt", float, default=0.02, units="s", lo=0.0, lo_open=True),
        Field("supg", str, default="bulk", choices=("bulk", "off")),
        Field("picard_sweeps", int, default=1, lo=0,
              doc="fixed Picard sweeps per step (0: iterate to picard_tol)"),
        Field("picard_tol", float, default=1e-8, lo=0.0, lo_open=True),
        Field("picard_max", int, default=50, lo=1),
        Field("closure", str, default="all", choices=("all", "eliminate"),
              doc="solve all n species, or n - 1 with c_n = 1 - sum (exact sum c)"),
        Field("limiter", str, default="none", choices=("none", "fct"),
              doc="the SUPG step as is, or every species flux-corrected after the Picard "
                  "sweeps (FEM-FCT, femseg.flux_correction.SpeciesFct; needs closure = "
                  "eliminate and scheme = euler)"),
        Field("quadrature_degree", int, default=2, lo=1, hi=8),
        Field("min_angle", float, default=18.0, units="deg", lo=0.0, hi=60.0,
              doc="remesh when a corner angle falls below this"),
        Field("min_area_ratio", float, default=0.35, lo=0.0, hi=1.0,
              doc="remesh when a cell shrinks below this fraction of its built area"),
        Field("restore_volume", bool, default=True,
              doc="restore every species' volume at each remesh"),
    ),
    Section(
        "run",
        Field("times", list[float], default=[0.0, 1.5, 3.0, 4.5, 6.0], units="s", lo=0.0,
              doc="times of the maps and width profiles (fig. 5.2)"),
        Field("layer_times", list[float], default=[2.4], units="s", lo=0.0,
              doc="times of the layer map (fig. 5.4)"),
        Field("heights", list[float], default=[150.0, 300.0, 450.0], units="mm", lo=0.0,
              lo_open=True, doc="heights of the width profiles"),
        Field("fractions", list[float], default=[0.0, 0.5, 1.0], lo=0.0, hi=1.0,
              doc="V_d/V_t of the discharged PSDs (1: the last step)"),
        Field("samples", int, default=9, lo=1, hi=10000,
              doc="equal consecutive samples of the discharge (fig. 5.10b: nine)"),
        Field("t_end", float, required=False, units="s", lo=0.0, lo_open=True,
              doc="end time (default: as far as the geometry allows)"),
        Field("checkpoint_every", int, default=100, lo=1, doc="steps between checkpoints"),
        Field("line_points", int, default=161, lo=2, hi=100000),
    ),
    OUTPUTS,
)
register_schema("hopper", SCHEMA)


# -- model ----------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class DischargeModel:
    """Dimensional (SI) model of one discharge, from validated scene parameters.

    Attributes:
        geometry: hopper, V surface, discharge rate, layer thickness.
        values: species values (diameters in mm, or densities in kg/m^3).
        fractions: initial volume fractions.
        units: units of ``values``.
        segregation: (n, n) matrix S_ij in m (eq. 5.3 or 3.12), zero when disabled.
        d_bar: mean particle diameter (m).
        b: kinematic length of eq. (5.4) (m).
        C_D: constant of eq. (5.5).
        class_widths: widths of the species' classes in ``values`` units (pdf = f / width), or
            None for discrete species.
        groups: derived numbers for the summary.
    """

    geometry: DischargeGeometry
    values: np.ndarray
    fractions: np.ndarray
    units: str
    segregation: np.ndarray
    d_bar: float
    b: float
    C_D: float
    class_widths: np.ndarray | None
    groups: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of species."""
        return int(self.values.size)

    @property
    def mean_value(self) -> float:
        """Volume mean of the values in the feed (a_t of fig. 5.7 for a mixed start)."""
        return float(self.fractions @ self.values)


def check_limiter(limiter: str, *, closure: str, scheme: str) -> None:
    """The flux correction needs ``closure = "eliminate"`` and ``scheme = "euler"``.

    Species limited one by one do not keep sum c = 1 (fig. 5.10 with closure "all": drift 0.029,
    over the 1e-3 limit). Under Crank-Nicolson the old-level outflow at the outlet exceeds m_i/dt
    (measured by review: dt (B_L)_i/m_i = -2.6 on the small hopper, the limiter's predictor at
    -1.29), so the correction's bounds would rest on nothing; with backward Euler B_L = M_L/dt
    at every node (femseg.flux_correction, "Guaranteed").
    """
    if limiter != "fct":
        return
    if closure != "eliminate" or scheme != "euler":
        raise FemsegError("numerics.limiter", f"flux correction needs closure = \"eliminate\" and "
                          f"scheme = \"euler\"; got closure = {closure!r}, scheme = {scheme!r}",
                          "closure = \"eliminate\" and scheme = \"euler\" with fct, or none")


def build_model(config: Mapping[str, Any]) -> DischargeModel:
    """Mixture, segregation matrix, geometry and kinematic constants of a scene file.

    Raises:
        FemsegError: naming the scene-file key (``hopper.H``, ``hopper.eta``, ``mixture.*``).
    """
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    hp, m, s = p.hopper, p.mixture, p.segregation
    if hp.W_o >= hp.W:
        raise FemsegError("hopper.W_o", f"got {hp.W_o:g} mm", f"(0, W = {hp.W:g}) mm")
    H_c = 0.5 * (hp.W - hp.W_o) * math.tan(math.radians(hp.beta))
    if hp.H <= H_c:
        raise FemsegError("hopper.H", f"got {hp.H:g} mm, not above the converging section",
                          f"> H_c = (W - W_o) tan(beta)/2 = {H_c:.4g} mm")
    if hp.eta >= hp.beta:
        raise FemsegError("hopper.eta", f"got {hp.eta:g} deg", f"(0, beta = {hp.beta:g}) deg")
    mix = build_mixture(m)
    if mix.n < 2:
        raise FemsegError("mixture", "a single species does not segregate", "two or more species")
    d_bar_mm = mix.mean() if m.property == "size" else m.d
    S = segregation_matrix(s, mix.values, property=m.property, d=m.d) * MM
    d_bar = d_bar_mm * MM
    hopper = HopperGeometry(W=hp.W * MM, W_o=hp.W_o * MM, beta_deg=hp.beta,
                            H_v=(hp.H - H_c) * MM)
    try:
        g = DischargeGeometry(hopper=hopper, eta_deg=hp.eta, Q=hp.Q * 1e-6,
                              delta=hp.delta * d_bar)
    except FemsegError as err:
        raise scoped("hopper", err) from None
    widths = None if mix.bounds is None else np.diff(mix.bounds)
    groups = {
        "mean_diameter_mm": d_bar_mm, "delta_mm": g.delta / MM, "b_mm": hp.b * d_bar_mm,
        "H_c_mm": hopper.H_c / MM, "V_t_m2": g.total_volume, "z_c0_mm": g.z_c0 / MM,
        "t_switch_s": g.t_switch, "t_empty_s": g.t_empty, "t_layer_at_outlet_s": g.t_end,
        "descent_rate_vertical_mm_s": g.Q / hopper.W / MM,
    }
    return DischargeModel(geometry=g, values=np.asarray(mix.values, dtype=float),
                          fractions=np.asarray(mix.fractions, dtype=float), units=mix.units,
                          segregation=S, d_bar=d_bar, b=hp.b * d_bar, C_D=hp.C_D,
                          class_widths=widths, groups=groups)


def bulk_stream_function(model: DischargeModel, *, h: float, comm: MPI.Comm
                         ) -> BulkStreamFunction:
    """Eq. (5.4) solved once on the whole half hopper, tall enough for the initial V (SI)."""
    g = model.geometry
    hop = g.hopper
    top = g.corner(g.z_c0)[1]
    tall = HopperGeometry(W=hop.W, W_o=hop.W_o, beta_deg=hop.beta_deg,
                          H_v=top - hop.H_c + 2.0 * h)
    velocity = solve_bulk_velocity(build_hopper_mesh(tall, h=h, comm=comm), q_d=g.Q, b=model.b)
    return BulkStreamFunction(velocity)


# -- point evaluation on the current mesh -------------------------------------------------------
def _evaluate(f: fem.Function, points: np.ndarray) -> np.ndarray:
    """Values of a scalar Function at points ``(n, 2)`` on every rank (NaN outside the mesh)."""
    msh = f.function_space.mesh
    n_owned = msh.topology.index_map(2).size_local
    tree = geometry.bb_tree(msh, 2, entities=np.arange(n_owned, dtype=np.int32), padding=1e-12)
    pts = np.zeros((points.shape[0], 3))
    pts[:, :2] = points
    colliding = geometry.compute_colliding_cells(
        msh, geometry.compute_collisions_points(tree, pts), pts)
    offsets = colliding.offsets
    hit = np.flatnonzero(offsets[1:] > offsets[:-1])
    values, count = np.zeros(pts.shape[0]), np.zeros(pts.shape[0])
    if hit.size:
        cells = colliding.array[offsets[:-1][hit]]
        values[hit] = f.eval(pts[hit], cells).reshape(hit.size, -1)[:, 0]
        count[hit] = 1.0
    total = np.empty_like(values)
    found = np.empty_like(count)
    msh.comm.Allreduce(values, total, op=MPI.SUM)
    msh.comm.Allreduce(count, found, op=MPI.SUM)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(found > 0, total / np.maximum(found, 1.0), np.nan)


def _on_wall(g: DischargeGeometry, x: np.ndarray, z: np.ndarray, tol: float) -> np.ndarray:
    """Points on the wall polyline (vertical above the kink, inclined below)."""
    H_c = g.hopper.H_c
    vertical = (np.abs(x) <= tol) & (z >= H_c - tol)
    inclined = (np.abs((z - (g.x1 - x) * g.tan_beta) * math.cos(g.hopper.beta)) <= tol) & \
        (z <= H_c + tol)
    return vertical | inclined


# -- the discharge --------------------------------------------------------------------------------
class HopperDischarge:
    """One discharge on a moving, remeshed material mesh (see the module docstring).

    Args:
        model: the dimensional model.
        h_layer, h_bulk, grading, h_centre, centre_width: mesh sizes (m) of
            :func:`build_material_domain` (``centre_width`` default ``delta/2``).
        h_kinematics: mesh size (m) of the bulk-velocity solve.
        scheme: ``"cn"`` or ``"euler"`` (``"cn"``: backward Euler near the wall kink,
            :meth:`step_scheme`).
        supg: ``"bulk"`` or ``"off"``.
        picard: Picard options (default: one linearly implicit sweep per step).
        quadrature_degree: explicit quadrature degree of the species forms.
        min_angle_deg, min_area_ratio: remesh thresholds.
        restore_volume: restore species volumes at every remesh.
        closure: ``"all"`` (every species its own equation; with one Picard sweep sum c drifts
            by O(dt^2) between remeshes, which renormalise it) or ``"eliminate"`` (n - 1
            species, ``c_n = 1 - sum``: sum c = 1 exactly).
        limiter: ``"none"`` or ``"fct"`` (:class:`~femseg.species.SpeciesSystem`'s flux
            correction: each species within [0, 1] and its local bounds, its mass exact).
        remesh_at: extra times at which the mesh is rebuilt (tests, studies).
        petsc_options: KSP options of the species solves.
        comm: communicator.

    Attributes:
        kinematics: the :class:`DischargeKinematics`.
        problem: the :class:`~femseg.problem.MovingProblem`.
        timers: cumulative seconds of ``motion``, ``kinematics``, ``prepare``, ``accept``
            (ledger and remeshing), ``remesh_build``.
        euler_from, window_entry: times the surface's corner is ``h_layer`` and ``kink_gap``
            above the wall kink (:meth:`step_scheme`, :meth:`step_length`).
    """

    def __init__(self, model: DischargeModel, *, h_layer: float, h_bulk: float,
                 grading: float = 3.0, h_centre: float | None = None,
                 centre_width: float | None = None, h_kinematics: float = 5e-3,
                 scheme: str = "cn",
                 supg: str = "bulk", picard: PicardOptions | None = None,
                 quadrature_degree: int = 2, min_angle_deg: float = 18.0,
                 min_area_ratio: float = 0.35, restore_volume: bool = True,
                 closure: str = "all", limiter: str = "none",
                 remesh_at: tuple[float, ...] = (),
                 petsc_options: dict | None = None,
                 comm: MPI.Comm = MPI.COMM_WORLD) -> None:
        if scheme not in ("cn", "euler"):
            raise FemsegError("numerics.scheme", f"got {scheme!r}", "cn, euler")
        check_limiter(limiter, closure=closure, scheme=scheme)
        g = model.geometry
        if h_layer > 0.5 * g.delta:
            raise FemsegError("numerics.h_layer", f"got {h_layer / MM:g} mm",
                              f"(0, delta/2 = {0.5 * g.delta / MM:.4g}] mm")
        self.model, self.geometry, self.comm = model, g, comm
        h_bulk = float(max(h_bulk, h_layer))
        self.mesh_options = {
            "h_layer": float(h_layer), "h_bulk": h_bulk, "grading": float(grading),
            "h_centre": min(float(h_layer if h_centre is None else h_centre), h_bulk),
            "centre_width": float(0.5 * g.delta if centre_width is None else centre_width),
            "kink_gap": 0.25 * float(h_layer)}
        self.scheme, self.supg = scheme, supg
        self.picard = PicardOptions(sweeps=1) if picard is None else picard
        self.quadrature_degree = quadrature_degree
        self.closure = closure
        self.limiter = limiter
        self.min_angle_deg, self.min_area_ratio = float(min_angle_deg), float(min_area_ratio)
        # GMRES on the true (right-preconditioned) residual: the ILU blocks differ between
        # partitions, so a preconditioned-residual test would let the ranks' results drift apart
        self.petsc_options = {"ksp_pc_side": "right", **(petsc_options or {})}
        self.timers = {"motion": 0.0, "kinematics": 0.0, "prepare": 0.0, "accept": 0.0,
                       "remesh_build": 0.0, "bulk_solve": 0.0}
        start = time.perf_counter()
        self.kinematics = DischargeKinematics(
            g, bulk_stream_function(model, h=h_kinematics, comm=comm), d_bar=model.d_bar,
            C_D=model.C_D)
        self.timers["bulk_solve"] = time.perf_counter() - start
        self._motion = None
        self._t_new = 0.0
        self._forced: set[float] = set()
        self.euler_from = model.geometry.time_of(model.geometry.z_switch + float(h_layer))
        self.window_entry = model.geometry.time_of(model.geometry.z_switch + 0.25 * float(h_layer))
        self._pending_remesh = False
        self.events = self._events(remesh_at)
        recipe = {"z_c": g.z_c0}
        domain = self.build(recipe, 0)
        self.problem = MovingProblem(
            domain, kinematics=_TimedKinematics(self.kinematics, self.timers),
            build_system=self._system, move=self._move, flux_groups={"outlet": ("outlet",)},
            remesh=RemeshPolicy(needed=self._needed, recipe=self._recipe, build=self.build,
                                restore_volume=restore_volume),
            recipe=recipe, t0=0.0)

    # -- geometry events ----------------------------------------------------------------------
    def _events(self, extra: tuple[float, ...]) -> list[float]:
        """Times of forced remeshes: the interface's kink window, the corner's window (see
        :meth:`_needed`), the switch, ``extra``.

        The surface's corner reaches the kink at the switch; the step before ends
        ``5e-12 max(1, t)`` s earlier, where the corner is merged with the kink in a remesh.
        The next step straddles the switch by that much (its descent rate is then the secant
        to a relative 1e-11; the merge changes the material area by a relative 1e-10, which the
        volume ledger books as a transfer defect). No step of that length is taken: the
        driver's extrapolated Picard guess divides by the previous step.
        """
        g = self.geometry
        times = [float(t) for t in extra]
        gap = self.mesh_options["kink_gap"]
        for z_hi in (kink_window(g, gap)[1], g.z_switch + gap):
            if z_hi < g.z_c0:
                times.append(g.time_of(z_hi))
        self.switch = g.t_switch
        self.switch_remesh = self.switch - 5e-12 * max(1.0, self.switch)
        if self.switch_remesh > 0.0:
            times.append(self.switch_remesh)
        self._forced = set(times)
        return sorted(times)

    @property
    def stops(self) -> list[float]:
        """Times every step sequence must hit (the events)."""
        return list(self.events)

    @property
    def t_end(self) -> float:
        """As far as the geometry allows: the layer bottom one layer cell above the outlet."""
        g = self.geometry
        return g.time_of(g.z_end + self.mesh_options["h_layer"])

    # -- building blocks ----------------------------------------------------------------------
    def build(self, recipe: Mapping[str, Any], generation: int) -> Domain:
        """The material domain of a recipe ``{"z_c": ...}`` (deterministic: resumes rebuild it)."""
        start = time.perf_counter()
        domain = build_material_domain(self.geometry, float(recipe["z_c"]), comm=self.comm,
                                       generation=generation, **self.mesh_options)
        self.timers["remesh_build"] += time.perf_counter() - start
        return domain

    def _recipe(self, domain: Domain, t: float) -> dict[str, Any]:
        return {"z_c": float(self.geometry.z_c(t))}

    def _needed(self, domain: Domain) -> bool:
        """A forced remesh, an inverted cell, or a quality below the limits, except in the
        corner's window.

        The corner's window: the last ``kink_gap`` of the surface's corner above the kink. The
        run remeshes when the corner enters it and then not for quality until the switch, where
        the corner merges with the kink: the cells between the corner and the kink collapse in
        the step up to the switch, and a mesh built inside the window would put a sliver there
        (fig. 5.7's fill: a quality remesh 0.065 mm above the kink, and the step that collapsed
        that sliver left c = -0.30 at the corner node). The window's cells, of height
        ``kink_gap``, collapse within the bounds by backward Euler steps (:meth:`step_scheme`).
        """
        if self._pending_remesh:
            self._pending_remesh = False
            return True
        q = quality(domain, reference=None if self._motion is None else self._motion.reference)
        if q["inverted"]:
            return True
        if self._in_corner_window(self._t_new):
            return False
        return q["min_angle_deg"] < self.min_angle_deg or q["min_area_ratio"] < self.min_area_ratio

    def step_scheme(self, t: float, h: float, scheme: str) -> str:
        """Backward Euler for a step that ends with the surface's corner less than ``h_layer``
        above the kink or takes it there (``scheme`` otherwise).

        The cells between the corner and the kink are squeezed and collapse up to the switch,
        and Crank-Nicolson rings on that. Measured: fig. 5.7's fill with CN left c = -0.087 at
        the corner node after the collapsing step of the corner's window (:meth:`_needed`),
        c >= 1e-6 with backward Euler; the small hopper of ``tests/test_discharge_scene.py`` left
        a sum-c drift of 2.9e-3 with Euler in the window only, 4.1e-4 from ``h_layer/2`` above
        the kink, 2.0e-4 from ``h_layer``. In fig. 5.7 that is 5 of 318 steps (the last one
        starts at the merge, 5e-12 s before the switch). At a small dt the steps before the
        window squeeze its cells over several steps, and one Picard sweep per step then drifts
        sum c: the small hopper at dt = 0.005 s 2.3e-3 with one sweep, 7.5e-6 with two.
        """
        return "euler" if t < self.switch and t + h > self.euler_from else scheme

    def step_length(self, t: float, h: float, t_stop: float) -> float:
        """One step through the corner's window (from its entry, or a resume inside it, to the
        next stop: the merge just before the switch), whatever ``h``; ``h`` otherwise.

        The cells between the corner and the kink must collapse in one step from the window's
        height ``kink_gap``: over several steps they are slivers by the last ones. Measured on
        the small hopper of ``tests/test_discharge_scene.py`` with the window taken in steps of
        ``dt``: dt = 0.0125 s left a sum-c drift of 2.2e-3, dt = 0.01 s c in [-0.89, 2.30],
        dt = 0.005 s c in [-1.63, 2.33]; one step: within the bounds at every dt (the test).
        """
        tol = 1e-9 * max(1.0, t)
        if self.window_entry - tol <= t < self.switch_remesh - tol:
            return t_stop - t
        return h

    def _in_corner_window(self, t: float) -> bool:
        """Whether the surface's corner is less than ``kink_gap`` above the kink at ``t``."""
        g = self.geometry
        z = float(g.z_c(t))
        return g.z_switch < z < g.z_switch + self.mesh_options["kink_gap"]

    def _kinds(self, domain: Domain) -> dict[str, Any]:
        g = self.geometry
        beta = g.hopper.beta
        walls = {"vertical_wall": Sliding((0.0, 0.0), (0.0, 1.0)),
                 "inclined_wall": Sliding((g.x1, 0.0), (-math.cos(beta), math.sin(beta))),
                 "symmetry": Sliding((g.half_width, 0.0), (0.0, 1.0)),
                 "outlet": Fixed(), "free_surface": Prescribed(), "layer_bottom": Prescribed()}
        names = set(domain.boundaries) | set(domain.interfaces)
        return {k: v for k, v in walls.items() if k in names}

    def _move(self, domain: Domain, t_old: float, t_new: float) -> np.ndarray:
        """Node positions at ``t_new``: surface and interface with the V, the rest harmonic."""
        start = time.perf_counter()
        if self._motion is None or self._motion.domain is not domain:
            self._motion = MeshMotion(domain, self._kinds(domain))
        g = self.geometry
        z_old = self.low_point(domain)
        z_new = float(g.z_c(t_new))
        self._t_new = t_new
        if any(abs(t_new - t) <= 1e-12 * max(1.0, t) for t in self._forced):
            self._pending_remesh = True
        positions = self._motion.solve(self._prescribed(z_old, z_new))
        self.timers["motion"] += time.perf_counter() - start
        return positions

    def low_point(self, domain: Domain | None = None) -> float:
        """z_c through the free-surface nodes of the (current) mesh (collective)."""
        g = self.geometry
        domain = self.domain if domain is None else domain
        x = domain.mesh.geometry.x
        facets = domain.facets("free_surface")
        nodes = dmesh.entities_to_geometry(domain.mesh, 1, facets).ravel() if facets.size \
            else np.empty(0, dtype=np.int32)
        local = np.array([np.sum(x[nodes, 1] + (x[nodes, 0] - g.half_width) * g.tan_eta),
                          nodes.size], dtype=float)
        total = np.zeros(2)
        domain.comm.Allreduce(local, total, op=MPI.SUM)
        return float(total[0] / total[1])

    def _prescribed(self, z_old: float, z_new: float) -> Callable[[np.ndarray], np.ndarray]:
        """Positions of surface and interface nodes at the new low point (same fraction xi)."""
        g = self.geometry
        W2, drop = g.half_width, g.interface_drop
        gap = self.mesh_options["kink_gap"]
        tol = 1e-9 * g.hopper.W

        def move(x: np.ndarray) -> np.ndarray:
            X, Z = x[0], x[1]
            s, c = g.normal
            interface = (X - W2) * s + (Z - z_old) * c < -0.5 * g.delta
            line_old = np.where(interface, z_old - drop, z_old)
            line_new = np.where(interface, z_new - drop, z_new)
            xl_old, xl_new = g.wall_x(line_old), g.wall_x(line_new)
            xi = (X - xl_old) / (W2 - xl_old)
            xn = xl_new + xi * (W2 - xl_new)
            zn = line_new + (W2 - xn) * g.tan_eta
            wall = _on_wall(g, X, Z, tol)
            corner = g.corner(z_new)
            end = interface_wall_node(g, z_new, gap, closed=False)
            xn = np.where(wall, np.where(interface, end[0], corner[0]), xn)
            zn = np.where(wall, np.where(interface, end[1], corner[1]), zn)
            return np.vstack([xn, zn])

        return move

    def _system(self, domain: Domain, ale) -> SpeciesSystem:
        kin, q = self.kinematics, self.quadrature_degree
        terms = TransportTerms(
            velocity=kin.velocity, shear_rate=kin.shear_rate, normal=kin.normal,
            diffusivity=kin.diffusivity, diffusion=kin.diffusion,
            layer_indicator=kin.layer_indicator, mesh_velocity=ale.velocity,
            dx=domain.dx(degree=q), ds=domain.ds(degree=q),
            segregation_dx=domain.dx(degree=q)(domain.regions["layer"]),
            outflow=domain.boundary_ids("outlet"), supg=self.supg, supg_time_term=False)
        V = fem.functionspace(domain.mesh, ("Lagrange", 1))
        return SpeciesSystem(V, terms, segregation=self.model.segregation, scheme=self.scheme,
                             dt=fem.Constant(domain.mesh, 0.01), picard=self.picard,
                             quadrature_degree=q, prefix="hopper", split=True, closure=self.closure,
                             precondition_with_base=True, petsc_options=self.petsc_options,
                             limiter=self.limiter)

    # -- state ----------------------------------------------------------------------------------
    @property
    def domain(self) -> Domain:
        """The current material domain."""
        return self.problem.domain

    @property
    def system(self) -> SpeciesSystem:
        """The current species system."""
        return self.problem.system

    def mixed_state(self) -> np.ndarray:
        """c_i = f_i everywhere."""
        return np.tile(self.model.fractions, (self.system.n_local, 1))

    def state_from(self, fn: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """State from ``fn(x) -> (npoints, n)`` fractions at points ``(npoints, 2)`` (m),
        clipped at 0 and normalised to sum 1."""
        X = self.system.V.tabulate_dof_coordinates()[:, :2]
        C = np.clip(np.asarray(fn(X), dtype=float), 0.0, None)
        if C.shape != (X.shape[0], self.model.n):
            raise FemsegError("initial", f"the state has shape {C.shape}",
                              f"({X.shape[0]}, {self.model.n}) (points, species)")
        total = C.sum(axis=1, keepdims=True)
        if np.any(total <= 0.0):
            raise FemsegError("initial", "some points have no material", "sum_i c_i > 0")
        return C / total

    def start(self, C0: np.ndarray) -> None:
        """Set the initial state and open the volume ledger."""
        self.system.set_state(C0)
        self.problem.start_ledger()

    def mean_value(self, C: np.ndarray | None = None) -> np.ndarray:
        """a_bar = sum_i c_i a_i (units of the species values) at the P1 dofs."""
        C = self.system.C_old if C is None else C
        return (C @ self.model.values) / C.sum(axis=1)

    def mean_function(self) -> fem.Function:
        """a_bar as a P1 Function on the current mesh."""
        f = fem.Function(self.system.V, name="abar")
        f.x.array[:] = self.mean_value()
        return f

    def area(self) -> float:
        """Area of the current mesh (collective)."""
        one = fem.Constant(self.domain.mesh, 1.0)
        return self.comm.allreduce(fem.assemble_scalar(fem.form(one * self.domain.dx(degree=1))),
                                   op=MPI.SUM)

    def stepper(self, dt: float, *, checkpoint=None, state_getter=None,
                state_setter=None) -> TimeStepper:
        """A fixed-step driver of the problem (its mesh motion and remeshing timed)."""
        return TimeStepper(_TimedProblem(self.problem, self.timers, self.step_scheme,
                                         self.step_length),
                           StepControl(scheme=self.scheme, dt=dt),
                           checkpoint=checkpoint, state_getter=state_getter,
                           state_setter=state_setter)

    # -- observables ----------------------------------------------------------------------------
    def width_profile(self, height: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """a_bar across the (half) width at ``height`` (m): ``(x, values)``; NaN above the
        surface."""
        g = self.geometry
        x_w = float(g.hopper.left_wall(height))
        x = np.linspace(x_w, g.half_width, n)
        eps = 1e-9 * g.hopper.W
        pts = np.column_stack([np.clip(x, x_w + eps, g.half_width - eps), np.full(n, height)])
        return x, _evaluate(self.mean_function(), pts)

    def layer_map(self, n_x: int, n_z: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """a_bar on the layer in (x~, z~) (fig. 5.4): x~ from the wall to the centre line along
        lines parallel to the surface, z~ = 1 + z'/delta from the layer bottom (0) to the
        surface."""
        g = self.geometry
        z_c = self.low_point()
        eps = 1e-7
        xt = np.linspace(eps, 1.0 - eps, n_x)
        zt = np.linspace(eps, 1.0 - eps, n_z)
        XT, ZT = np.meshgrid(xt, zt)
        line = z_c + (ZT - 1.0) * g.interface_drop
        x_l = g.wall_x(line)
        x = x_l + XT * (g.half_width - x_l)
        z = line + (g.half_width - x) * g.tan_eta
        values = _evaluate(self.mean_function(), np.column_stack([x.ravel(), z.ravel()]))
        return xt, zt, values.reshape(XT.shape)

    def gather_triangles(self) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
        """Owned cells' vertex coordinates ``(n, 3, 2)`` and a_bar ``(n, 3)`` on rank 0."""
        msh = self.domain.mesh
        n_owned = msh.topology.index_map(2).size_local
        nodes = msh.geometry.dofmaps[0][:n_owned]
        dofs = self.system.V.dofmap.list[:n_owned]
        xy = msh.geometry.x[nodes, :2]
        vals = self.mean_value()[dofs]
        xy, vals = self.comm.gather(xy, root=0), self.comm.gather(vals, root=0)
        if self.comm.rank != 0:
            return None, None
        return np.concatenate(xy), np.concatenate(vals)

    def node_state(self) -> dict[str, np.ndarray] | None:
        """Owned P1 dof coordinates (mm) and concentrations on rank 0 (a state file's content)."""
        V = self.system.V
        n_owned = V.dofmap.index_map.size_local
        xz = V.tabulate_dof_coordinates()[:n_owned, :2] / MM
        C = self.system.C_old[:n_owned]
        xz, C = self.comm.gather(xz, root=0), self.comm.gather(C, root=0)
        if self.comm.rank != 0:
            return None
        return {"x_mm": np.concatenate(xz)[:, 0], "z_mm": np.concatenate(xz)[:, 1],
                "C": np.concatenate(C), "values": self.model.values}


class _TimedKinematics:
    """The kinematics provider as MovingProblem sees it, timing its updates."""

    def __init__(self, kinematics: DischargeKinematics, timers: dict[str, float]) -> None:
        self._k, self._timers = kinematics, timers

    def update(self, t: float, domain: Domain) -> None:
        start = time.perf_counter()
        self._k.update(t, domain)
        self._timers["kinematics"] += time.perf_counter() - start


class _TimedProblem:
    """Delegates to a MovingProblem and times its prepare/accept (mesh motion, remeshing)."""

    def __init__(self, problem: MovingProblem, timers: dict[str, float],
                 step_scheme: Callable[[float, float, str], str],
                 step_length: Callable[[float, float, float], float]) -> None:
        self._p, self._timers = problem, timers
        self.step_scheme, self.step_length = step_scheme, step_length

    def __getattr__(self, name: str) -> Any:
        return getattr(self._p, name)

    @property
    def system(self) -> SpeciesSystem:
        return self._p.system

    @property
    def restarted(self) -> bool:
        return self._p.restarted

    def prepare(self, t: float, h: float, scheme: str) -> None:
        start = time.perf_counter()
        self._p.prepare(t, h, scheme)
        self._timers["prepare"] += time.perf_counter() - start

    def accept(self, t_new: float, *, final: bool = True) -> None:
        start = time.perf_counter()
        self._p.accept(t_new, final=final)
        self._timers["accept"] += time.perf_counter() - start


# -- initial state from a file --------------------------------------------------------------------
def state_file_function(path: str | Path, n: int) -> Callable[[np.ndarray], np.ndarray]:
    """Interpolant of a state file (``x_mm``, ``z_mm``, ``C``): linear inside, nearest outside."""
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

    try:
        with np.load(Path(path)) as data:
            pts = np.column_stack([data["x_mm"], data["z_mm"]]) * MM
            C = np.asarray(data["C"], dtype=float)
    except (OSError, KeyError, ValueError) as err:
        raise FemsegError("initial.file", f"cannot read a state from {str(path)!r}: {err}",
                          "a fields/state_*.npz file of a femseg run") from None
    if C.ndim != 2 or C.shape[1] != n or C.shape[0] != pts.shape[0]:
        raise FemsegError("initial.file", f"the state holds {C.shape} values",
                          f"(points, {n} species)")
    linear, nearest = LinearNDInterpolator(pts, C), NearestNDInterpolator(pts, C)

    def fn(x: np.ndarray) -> np.ndarray:
        out = linear(x)
        miss = np.isnan(out).any(axis=1)
        out[miss] = nearest(x[miss])
        return out

    return fn


# -- the scene ------------------------------------------------------------------------------------
def _label(t: float) -> str:
    return f"{t:g}"


def _map_figure(run: HopperDischarge, out: OutputDir, t: float) -> None:
    """a_bar over the whole hopper (the left half reflected), fig. 5.2 middle row."""
    from matplotlib.tri import Triangulation

    xy, vals = run.gather_triangles()
    fig = new_figure(figsize=(3.6, 6.0))
    if run.comm.rank == 0:
        W = run.geometry.hopper.W
        pts = np.concatenate([xy, np.stack([W - xy[..., 0], xy[..., 1]], axis=-1)])
        v = np.concatenate([vals, vals]).ravel()
        tri = Triangulation(pts[..., 0].ravel() / MM, pts[..., 1].ravel() / MM,
                            np.arange(pts.shape[0] * 3).reshape(-1, 3))
        ax = fig.add_subplot()
        art = ax.tripcolor(tri, v, shading="gouraud", cmap="viridis")
        fig.colorbar(art, ax=ax, label=f"mean size ({run.model.units})")
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("z (mm)")
        ax.set_title(f"t = {t:g} s")
    out.save_figure(f"maps/abar_t{_label(t)}.png", fig)


def _save_npz(out: OutputDir, name: str, arrays: dict[str, np.ndarray] | None) -> None:
    if out.comm.rank == 0 and arrays is not None:
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        target = out.file(name)
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(target, buffer.getvalue())
    out.comm.barrier()


def discharge_profile(history: list[dict[str, Any]], values: np.ndarray, initial: np.ndarray
                      ) -> dict[str, np.ndarray]:
    """a_d/a_t against V_d/V_t from the cumulative discharged volumes of every step (fig. 5.7).

    ``a_d`` of a step is the flux-weighted mean of what left through the outlet in it, ``a_t``
    the volume mean of the initial state; ``V_d/V_t`` is taken at the step's midpoint.
    """
    t = np.array([0.0] + [h["t"] for h in history])
    cum = np.vstack([np.zeros_like(initial)] + [np.asarray(h["outflow"]) for h in history])
    inc = np.diff(cum, axis=0)
    V_t = float(initial.sum())
    a_t = float(initial @ values) / V_t
    with np.errstate(invalid="ignore", divide="ignore"):
        a_d = (inc @ values) / inc.sum(axis=1)
    fraction = 0.5 * (cum[1:].sum(axis=1) + cum[:-1].sum(axis=1)) / V_t
    return {"t": t[1:], "fraction": fraction, "fraction_end": cum[1:].sum(axis=1) / V_t,
            "a_d": a_d, "ratio": a_d / a_t, "a_t": np.array(a_t), "increments": inc,
            "V_t": np.array(V_t)}


def discharged_psd(profile: dict[str, np.ndarray], fraction: float) -> tuple[float, np.ndarray]:
    """Composition of the discharge at ``V_d/V_t = fraction`` (the step containing it; 1 and
    anything beyond the run's end: the last step).

    Returns ``(fraction of that step, fractions)``."""
    ends = profile["fraction_end"]
    k = min(int(np.searchsorted(ends, fraction, side="left")), ends.size - 1)
    inc = profile["increments"][k]
    return float(profile["fraction"][k]), inc / inc.sum()


def _time_outputs(sim: HopperDischarge, out: OutputDir, p: Params, t: float, *,
                  snapshot: bool, layer: bool) -> dict[str, Any]:
    """Outputs at time ``t``: the map, width profiles and state (fig. 5.2), the layer (fig. 5.4)."""
    label, g, comm = _label(t), sim.geometry, sim.comm
    record: dict[str, Any] = {}
    if snapshot:
        columns, header = [], []
        for height in p.run.heights:
            if height * MM < float(g.z_c(t)):
                x, vals = sim.width_profile(height * MM, p.run.line_points)
                columns += [x / MM, vals]
                header += [f"x_mm_{height:g}", f"abar_{height:g}"]
        if p.outputs.profiles and columns:
            out.write_csv(f"profiles/width_t{label}.csv", header, np.column_stack(columns))
        if p.outputs.figures:
            _map_figure(sim, out, t)
            fig = new_figure(figsize=(5.0, 3.2))
            if comm.rank == 0 and columns:
                ax = fig.add_subplot()
                W = g.hopper.W / MM
                for k in range(0, len(columns), 2):
                    x, v = columns[k], columns[k + 1]
                    line, = ax.plot(x, v, label=header[k + 1].replace("abar_", "z = ") + " mm")
                    ax.plot(W - x, v, color=line.get_color())
                ax.set_xlabel("x (mm)")
                ax.set_ylabel(f"mean size ({sim.model.units})")
                ax.set_title(f"t = {t:g} s")
                ax.legend(fontsize=7)
            out.save_figure(f"profiles/width_t{label}.png", fig)
        _save_npz(out, f"fields/state_t{label}.npz", sim.node_state())
        if p.outputs.fields:
            with FieldWriter(comm, out.file(f"fields/abar_t{label}.bp"),
                             [sim.mean_function()], moving_mesh=False) as writer:
                writer.write(t)
    if layer:
        xt, zt, vals = sim.layer_map(81, 21)
        record["layer_bottom"] = {"x": xt.tolist(), "abar": vals[0].tolist()}
        if p.outputs.profiles:
            out.write_csv(f"layer/layer_t{label}.csv",
                          ["x_tilde"] + [f"abar_z{z:.3f}" for z in zt],
                          np.column_stack([xt, vals.T]))
        if p.outputs.figures:
            fig = new_figure(figsize=(6.0, 4.0))
            if comm.rank == 0:
                ax1, ax2 = fig.subplots(2, 1, sharex=True)
                art = ax1.pcolormesh(xt, zt, vals, shading="auto", cmap="viridis")
                fig.colorbar(art, ax=[ax1, ax2], label=f"mean size ({sim.model.units})")
                ax1.set_ylabel("z~")
                ax1.set_title(f"flowing layer, t = {t:g} s")
                ax2.plot(xt, vals[0])
                ax2.set_xlabel("x~")
                ax2.set_ylabel("at z~ = 0")
            out.save_figure(f"layer/layer_t{label}.png", fig)
    return record


def discharge_samples(profile: dict[str, np.ndarray], values: np.ndarray, n: int
                      ) -> dict[str, np.ndarray]:
    """Mean value of ``n`` equal consecutive samples of the discharged material (fig. 5.10b).

    The discharged volume (up to the run's end) is cut into ``n`` equal parts as the experiment
    cut the material on the belt; within a step the composition is that step's (the cumulative
    volumes are linear in a step). Returns the samples' mid ``V_d/V_t``, mean value and ratio to
    ``a_t``.
    """
    inc = np.asarray(profile["increments"], dtype=float)
    a_t = float(profile["a_t"])
    if inc.size == 0:
        return {"fraction": np.zeros(0), "mean": np.zeros(0), "ratio": np.zeros(0)}
    cum = np.vstack([np.zeros(inc.shape[1]), np.cumsum(inc, axis=0)])
    total = cum.sum(axis=1)
    edges = np.linspace(0.0, total[-1], n + 1)
    k = np.clip(np.searchsorted(total, edges, side="right") - 1, 0, inc.shape[0] - 1)
    step = np.maximum(total[k + 1] - total[k], 1e-300)
    at = cum[k] + ((edges - total[k]) / step)[:, None] * inc[k]
    volume = np.diff(at, axis=0)
    mean = (volume @ values) / volume.sum(axis=1)
    V_t = float(profile["V_t"])
    return {"fraction": 0.5 * (edges[1:] + edges[:-1]) / V_t, "mean": mean,
            "ratio": mean / a_t}


def crossovers(profile: dict[str, np.ndarray]) -> dict[str, Any]:
    """Where a_d/a_t crosses 1 (linear between steps): every crossing, and the *crossover*,
    the first upward crossing after the profile's minimum (small particles first, large after:
    the experiment's V_d/V_t ~ 0.5, §5.4)."""
    f = np.asarray(profile["fraction"], dtype=float)
    r = np.asarray(profile["ratio"], dtype=float) - 1.0
    ok = np.isfinite(r)
    f, r = f[ok], r[ok]
    found = []
    for k in np.flatnonzero(np.sign(r[:-1]) * np.sign(r[1:]) < 0):
        x = f[k] - r[k] * (f[k + 1] - f[k]) / (r[k + 1] - r[k])
        found.append({"V_d_over_V_t": float(x), "upward": bool(r[k + 1] > 0.0)})
    lowest = float(f[np.argmin(r)]) if r.size else 0.0
    up = [c["V_d_over_V_t"] for c in found if c["upward"] and c["V_d_over_V_t"] > lowest]
    return {"crossings": found, "minimum_at": lowest, "crossover": up[0] if up else None}


def _discharge_outputs(sim: HopperDischarge, out: OutputDir, p: Params,
                       profile: dict[str, np.ndarray]) -> dict[str, Any]:
    """The discharge profile (fig. 5.7), the discharged PSDs (fig. 5.8) and the equal samples
    (fig. 5.10b); returns the PSDs and the samples."""
    model = sim.model
    psds = {}
    for f in p.run.fractions:
        reached, comp = discharged_psd(profile, f)
        density = comp if model.class_widths is None else comp / model.class_widths
        psds[f"{f:g}"] = {"fraction": reached, "fractions": comp.tolist(),
                          "pdf": density.tolist()}
    samples = discharge_samples(profile, model.values, p.run.samples)
    if p.outputs.profiles:
        out.write_csv("discharge.csv", ["t_s", "V_d_over_V_t", "a_d", "a_d_over_a_t"],
                      np.column_stack([profile["t"], profile["fraction"], profile["a_d"],
                                       profile["ratio"]]))
        out.write_csv("psd.csv", ["value"] + [f"pdf_{k}" for k in psds],
                      np.column_stack([model.values] + [v["pdf"] for v in psds.values()]))
        out.write_csv("samples.csv", ["V_d_over_V_t", "mean", "mean_over_a_t"],
                      np.column_stack([samples["fraction"], samples["mean"], samples["ratio"]]))
    if p.outputs.figures:
        fig = new_figure(figsize=(8.0, 3.4))
        if sim.comm.rank == 0:
            ax1, ax2 = fig.subplots(1, 2)
            ax1.plot(profile["fraction"], profile["ratio"], label="outlet")
            ax1.plot(samples["fraction"], samples["ratio"], "o", ms=4,
                     label=f"{p.run.samples} equal samples")
            ax1.axhline(1.0, color="k", lw=0.5)
            ax1.set_xlabel("V_d/V_t")
            ax1.set_ylabel("a_d/a_t")
            ax1.legend(fontsize=7)
            for v in psds.values():
                ax2.plot(model.values, v["pdf"], label=f"V_d/V_t = {v['fraction']:.2f}")
            ax2.set_xlabel(f"size ({model.units})")
            ax2.set_ylabel("discharged pdf")
            ax2.legend(fontsize=7)
        out.save_figure("discharge.png", fig)
    return {"psd": psds, "samples": samples}


def _refuse_heights_above(heights: Sequence[float], top_mm: float) -> None:
    """A width-profile height at or above the initial surface would never give a profile."""
    for i, h in enumerate(heights):
        if h >= top_mm:
            raise FemsegError(f"run.heights[{i}]", f"{h:g} mm is not below the initial surface",
                              f"0 < height < {top_mm:g} mm")


def run(config: Mapping[str, Any], out: OutputDir, *, comm: MPI.Comm, quiet: bool = False,
        resume: bool = False) -> dict[str, Any]:
    """Run the hopper discharge scene and write its outputs into ``out`` (module docstring).

    Args:
        config: validated ``hopper`` parameters (or a raw table, validated here).
        out: the run's output directory.
        comm: communicator of the run.
        quiet: no progress bar.
        resume: continue from the newest checkpoint in ``out/checkpoint``.

    Returns:
        The summary dictionary (also written to ``summary.json``).
    """
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    nm, rn, init = p.numerics, p.run, p.initial
    start, cpu = time.perf_counter(), time.process_time()
    with SceneRun("hopper", p, out, comm=comm, quiet=quiet, resume=resume) as srun:
        if srun.finished:
            return srun.data
        model = build_model(p)
        _refuse_heights_above(p.run.heights, float(model.geometry.z_c(0.0)) / MM)
        if init.state == "file" and init.file is None:
            raise FemsegError("initial.file", "required for state = file", "a path")
        check_limiter(p.numerics.limiter, closure=p.numerics.closure, scheme=p.numerics.scheme)
        fill = None
        if p.fill is not None:
            if init.state == "file":
                raise FemsegError("initial.state", "a [fill] section computes the initial state",
                                  "mixed (the default) with [fill], or no [fill]")
            fill = compute_fill(p, geometry=model.geometry, mixture=build_mixture(p.mixture),
                                segregation_mm=model.segregation / MM, d_bar_mm=model.d_bar / MM,
                                comm=comm)
        sim = HopperDischarge(
            model, h_layer=nm.h_layer * MM, h_bulk=nm.h_bulk * MM, grading=nm.grading,
            h_centre=None if nm.h_centre is None else nm.h_centre * MM,
            centre_width=None if nm.centre_width is None else nm.centre_width * MM,
            h_kinematics=nm.h_kinematics * MM, scheme=nm.scheme, supg=nm.supg,
            picard=PicardOptions(tol=nm.picard_tol, max_iterations=nm.picard_max,
                                 sweeps=nm.picard_sweeps or None),
            quadrature_degree=nm.quadrature_degree, min_angle_deg=nm.min_angle,
            min_area_ratio=nm.min_area_ratio, restore_volume=nm.restore_volume,
            closure=nm.closure, limiter=nm.limiter, comm=comm)
        g = model.geometry
        if fill is not None:
            C0, fill.report["handover"]["p1"] = handover(sim, fill,
                                                         restore=p.fill.restore_volume)
            if p.fill.phi is None:
                srun.applied_default("fill.phi", fill.filled.geometry.phi_deg, how="hopper.eta")
        elif init.state == "mixed":
            C0 = sim.mixed_state()
        else:
            C0 = sim.state_from(state_file_function(init.file, model.n))
        sim.start(C0)
        t_end = sim.t_end if rn.t_end is None else min(rn.t_end, sim.t_end)
        if rn.t_end is None:
            srun.applied_default("run.t_end", t_end, how="layer bottom one h_layer above the "
                                 "outlet (as far as the geometry allows)")
        if nm.h_centre is None:
            srun.applied_default("numerics.h_centre", sim.mesh_options["h_centre"] / MM,
                                 how="h_layer")
        if nm.centre_width is None:
            srun.applied_default("numerics.centre_width", sim.mesh_options["centre_width"] / MM,
                                 how="delta/2")
        maps = sorted({t for t in rn.times if t <= t_end})
        layers = sorted({t for t in rn.layer_times if t <= t_end})
        outputs = sorted(set(maps) | set(layers))
        srun.start(
            groups=model.groups,
            species={"n": model.n, "values": model.values, "units": model.units,
                     "fractions": model.fractions},
            mesh={"cells": sim.domain.num_cells, "h_layer_mm": nm.h_layer,
                  "h_bulk_mm": sim.mesh_options["h_bulk"] / MM},
            geometry_end={
                "t_end_s": t_end, "t_layer_at_outlet_s": g.t_end, "t_empty_s": g.t_empty,
                "events_s": sim.events,
                "reason": "run.t_end" if rn.t_end is not None and rn.t_end < sim.t_end else
                "the layer bottom reaches the outlet on the centre line (one h_layer above it): "
                "a layer of constant thickness over a bulk no longer fits below the V",
                "outputs_skipped_s": sorted({t for t in (*rn.times, *rn.layer_times)
                                             if t > t_end})})
        if fill is not None:
            srun.flush(force=True, fill=fill.report)
            fill_outputs(out, fill, geometry=g, units=model.units, figures=p.outputs.figures,
                         profiles=p.outputs.profiles)
            _fill_checks(srun, fill)
        state: dict[str, Any] = {"history": [], "outputs": {}, "sum_drift": 0.0,
                                 "c_min": 1.0, "c_max": 0.0, "exchange": [], "descent": []}

        def on_step(stepper: TimeStepper) -> None:
            ledger = sim.problem.ledger
            state["history"].append({"t": stepper.t,
                                     "outflow": ledger.outflow["outlet"].tolist()})
            C = sim.system.C_old
            lo, hi = sim.system.bounds(C)
            drift = sim.system.sum_drift(C)
            before = sim.problem.take_pre_transfer_bounds()  # a remesh clips and renormalises:
            if before is not None:                           # see what the step left first
                lo, hi = min(lo, before[0]), max(hi, before[1])
                drift = max(drift, before[2])
            state.update(sum_drift=max(state["sum_drift"], drift),
                         c_min=min(state["c_min"], lo), c_max=max(state["c_max"], hi))
            bar.update(t=f"{stepper.t:.3f}")

        def on_output(k: int, t: float, stepper: TimeStepper) -> None:
            z_c = float(g.z_c(t))
            state["descent"].append({"t": t, "z_c_mesh": sim.low_point(), "z_c": z_c,
                                     "area_mesh": sim.area(), "area": float(g.area(z_c))})
            sim.kinematics.set_surface(z_c)
            state["exchange"].append({"t": t, "identity": sim.kinematics.layer_flux().identity})
            state["outputs"][_label(t)] = _time_outputs(sim, out, p, t, snapshot=t in maps,
                                                        layer=t in layers)
            srun.flush(progress={"t": t, **stepper.counters})

        def get_state():
            return {}, state

        def set_state(arrays, meta):
            state.clear()
            state.update(meta)

        stepper = sim.stepper(nm.dt, checkpoint=srun.checkpoint_policy(every=rn.checkpoint_every),
                              state_getter=get_state, state_setter=set_state)
        bar = srun.progress(max(1, math.ceil(t_end / nm.dt)), label="hopper")
        stats = stepper.run(t_end, outputs=outputs, on_output=on_output, on_step=on_step,
                            resume=resume, stops=sim.stops)
        ledger = sim.problem.ledger
        in_hopper = sim.problem.volumes()
        budget = ledger.relative_error(in_hopper)
        profile = discharge_profile(state["history"], model.values, ledger.initial)
        written = _discharge_outputs(sim, out, p, profile)
        remeshes = ledger.remeshes
        worst_budget = float(np.max(budget))
        srun.check_bounds(state["c_min"], state["c_max"])
        srun.check_sum(state["sum_drift"], tol=1e-3,
                       hint="smaller dt or numerics.picard_sweeps = 0 (iterate to convergence)")
        srun.check("budget", ok=worst_budget <= 1e-6, value=worst_budget, limit=1e-6,
                   hint="a tighter linear solver tolerance, or numerics.restore_volume = true")
        srun.complete(
            run_time_s=time.perf_counter() - start,
            time={"t_end": stats["t"], "V_d_over_V_t": float(profile["fraction_end"][-1])
                  if profile["fraction_end"].size else 0.0},
            solver={"scheme": nm.scheme, "dt": nm.dt, **stats},
            budget={"initial": ledger.initial, "in_hopper": in_hopper,
                    "discharged": ledger.outflow["outlet"],
                    "transfer_defect": ledger.transfer_defect, "relative_error": budget,
                    "worst": worst_budget},
            remesh={"count": len(remeshes), "reports": remeshes},
            discharge={"a_t": float(profile["a_t"]), "V_d_over_V_t": profile["fraction"],
                       "a_d_over_a_t": profile["ratio"],
                       "max_deviation": float(np.nanmax(np.abs(profile["ratio"] - 1.0)))
                       if profile["ratio"].size else 0.0,
                       "spread": spread(profile), **crossovers(profile)},
            psd=written["psd"],
            samples={"V_d_over_V_t": written["samples"]["fraction"],
                     "mean": written["samples"]["mean"],
                     "mean_over_a_t": written["samples"]["ratio"]},
            fill=None if fill is None else fill.report,
            exchange_identity=state["exchange"],
            descent=state["descent"],
            concentration={"min": state["c_min"], "max": state["c_max"]},
            sum_drift=state["sum_drift"],
            outputs_written=state["outputs"],
            timing={**sim.timers, "cpu_s": time.process_time() - cpu},
        )
    return srun.data


def _fill_checks(srun: SceneRun, fill) -> None:
    """The fill stage's checks: fed volumes, sum c and bounds of the cells, heap budgets, the
    V's coverage by the continued fill."""
    r = fill.report
    srun.check("fill_budget", value=r["budget"]["worst"], limit=1e-6,
               hint="the filled cells do not hold the fed volumes: a bug (report it)")
    srun.check("fill_sum_c", value=r["sum_drift"], limit=1e-9, hint="fill.n_z, fill.dx")
    lo, hi = r["concentration"]["min"], r["concentration"]["max"]
    srun.check("fill_bounds", value=[lo, hi], limit=[-1e-3, 1.0 + 1e-3],
               ok=bool(-1e-3 <= lo and hi <= 1.0 + 1e-3), hint="fill.n_z, fill.dx")
    srun.check("fill_heaps", value=r["heap_budget_worst"], limit=1e-6,
               hint="the heap marches' budgets: fill.heap_numerics (tighter tolerances)")
    h = r["handover"]
    defect = abs(h["v_area"] - h["v_area_exact"]) / h["v_area_exact"]
    srun.check("fill_handover_area", value=defect, limit=1e-9,
               hint="the stage grid does not cover the discharge's V: a bug (report it)")


_SWEEP_NAMES = {"fill.modulation.duty": r"duty $t_f/(t_f + t_s)$"}
"""Axis names of swept keys with a physical name (the rest keep their scene-file path)."""


def sweep_figure(out: OutputDir, cases: list[dict[str, Any]], summaries: list[dict[str, Any]], *,
                 comm: MPI.Comm) -> None:
    """A hopper sweep's discharge-profile spread (max |a_d/a_t - 1| and the standard deviation
    of a_d/a_t over V_d/V_t) against the swept value: ``sweep.csv`` and ``sweep.png`` (left:
    every case's a_d/a_t against V_d/V_t, a case that did not end complete marked so; right:
    the spread against the swept value)."""
    keys = sorted({k for c in cases for k in c})
    rows, labels = [], []
    for c, s in zip(cases, summaries, strict=True):
        d = (s or {}).get("discharge") or {}
        sp = d.get("spread") or {}
        rows.append([float(c[keys[0]]) if keys and isinstance(c[keys[0]], int | float)
                     else float("nan"), sp.get("max_deviation", float("nan")),
                     sp.get("std", float("nan")),
                     float("nan") if d.get("crossover") is None else d["crossover"]])
        status = (s or {}).get("status")
        labels.append(", ".join(f"{_SWEEP_NAMES.get(k, k)} = {c[k]}" for k in keys)
                      + ("" if status == "complete" else f" ({status})"))
    table = np.array(rows, dtype=float)
    if comm.rank == 0:
        lines = [",".join([keys[0] if keys else "case", "max_deviation", "std", "crossover"])]
        lines += [",".join(f"{v:.10g}" for v in row) for row in table]
        atomic_write_bytes(out.file("sweep.csv"), ("\n".join(lines) + "\n").encode())
    comm.barrier()
    fig = new_figure(figsize=(9.0, 3.6))
    if comm.rank == 0:
        left, right = fig.subplots(1, 2)
        for label, s in zip(labels, summaries, strict=True):
            d = (s or {}).get("discharge") or {}
            if np.size(d.get("V_d_over_V_t", [])):
                left.plot(d["V_d_over_V_t"], d["a_d_over_a_t"], lw=0.9, label=label)
        left.axhline(1.0, color="k", lw=0.5)
        left.set_xlabel(r"discharged fraction $V_d/V_t$")
        left.set_ylabel(r"$\bar a_d/\bar a_t$")
        left.legend(fontsize=6)
        x = table[:, 0] if np.all(np.isfinite(table[:, 0])) else np.arange(len(rows))
        right.plot(x, table[:, 1], "o-", label=r"max $|\bar a_d/\bar a_t - 1|$")
        right.plot(x, table[:, 2], "s-", label=r"std of $\bar a_d/\bar a_t$ over $V_d/V_t$")
        right.set_xlabel(_SWEEP_NAMES.get(keys[0], keys[0]) if keys else "case")
        right.set_ylabel("discharge spread")
        right.set_ylim(bottom=0.0)
        right.legend(fontsize=7)
    out.save_figure("sweep.png", fig)
