"""Feed-modulated bounded heap (ch. 4, figs. 4.2-4.7): stratified deposits of a bidisperse feed.

Three models (``run.model``), one scene kind ``modulated_heap``:

* ``"switching"`` (figs. 4.2-4.4, sec. 4.3): eq. (4.3) on the fixed flowing-layer rectangle
  x~ in [0, 1], z~ in [-1, 0] with the kinematics of eq. (4.5), the groups (Lambda, Pe) and the time
  scale delta L / (2 q) switched everywhere at once between the feed phases;
* ``"propagating"`` (beyond the seed, its open question of sec. 4.6): the same rectangle in the
  frame of the local surface, with the local flux q(x, t) of
  :class:`femseg.kinematics.modulated.PropagatingFlux` (one front per feed change, eqs. 4.6-4.8)
  for any feed schedule, deposition where dq/dx < 0 and erosion of the deposit where dq/dx > 0;
* ``"wedge"`` (figs. 4.6-4.7, sec. 4.5): one feed step on a moving mesh of layer and bed
  (:mod:`femseg.meshes.wedge`).

**Dimensionless equation** (sec. 4.3; the heap groups of ch. 3, re-derived in
:mod:`femseg.scenes.heap`): with x~ = x/L, z~ = z/delta, t~ = t / (delta L / 2 q_ref),
u~ = u/(2 q_ref/delta), w~ = w/(2 q_ref/L), for species i

    dc_i/dt~ + div~(u~ c_i) + d/dz~(gamma~ sum_j Lambda_ij c_i c_j) = d/dz~((1/Pe) dc_i/dz~),
    Lambda_ij = S_ij L / delta^2,  Pe = 2 q_ref delta / (D L),  gamma~ = du~/dz~,

(w_p,i = S gamma_dot (1 - c_i) of the seed is the two-species case of w_p,i = gamma_dot
sum_j S_ij c_j, eq. 3.6). The velocity is the curl of the P2 stream function
psi~ = (q/q_ref)(G(z~) - 1)/2, G = (e^{k z~} - e^{-k})/(1 - e^{-k}) (MOVING.md sec. 2;
:func:`~femseg.kinematics.modulated.layer_stream_function`): psi~ = 0 on the free surface and the
end wall (exact discrete streamlines), the inflow through x~ = 0 is q(0, t)/(2 q_ref) and the
bottom flux w~(-1) = (1/2) dq~/dx~; for q = q_ref (1 - x~) this is eq. (E.3)/(4.5). The P2 dofs on
the layer bottom are set to the linear interpolant of their facet's end values, so the normal
velocity is constant on each bottom facet, the discrete velocity is divergence-free in every cell
with continuous normal flux, and a constant concentration is an exact discrete solution
(sum_i c_i = 1 up to the Picard linearisation). The shear rate is the analytic
gamma~ = k u~ = (q/q_ref) k^2 e^{k z~}/(2 (1 - e^{-k})).

**Switching model time**: each phase j runs tau_j units of its own dimensionless time
t~_j = t/(delta_j L/2 q_j) with its own (Lambda_j, Pe_j), on the same velocity field (eq. 4.5 has no
q in it). The solver steps the accumulated phase-local time; a step never straddles a switch.
The heap rises uniformly: in phase j by delta_j/2 per unit t~_j, i.e. by q_j t_j / L per phase.

**Deposit ledger**: the layer bottom z~ = -1 carries the exchange term
int (un+ c + un- c_bed) v ds with the facet *vertex* rule, so the volume of species i that a
step moves across the bottom at node a is exactly dt w+_a (theta c_a + (1 - theta) c_a,old)
(w+_a = int un+ phi_a ds; theta = 1, first order in dt, when the flux correction limits:
``LayerProblem._outflow_theta``): the ledger records it per node and step. Mapped to height
(thickness = delta times the dimensionless volume per unit length) it is the stratified heap
(MOVING.md sec. 4). Erosion (propagating model, un < 0) takes c_bed from the top of the node's
deposit stack, so every budget closes: fed = deposited - eroded + change held in the layer, to
the linear solver's tolerance.

Inputs. A ``[[phase]]`` is physical (``q``, ``t``; delta default 10 d_bar, D default eq. 5.5,
D = C gamma_bar d_bar^2 with the layer-mean shear gamma_bar = k q/(2 delta^2) as in
:mod:`femseg.scenes.heap`) or dimensionless (``Lambda``, ``Pe``, ``tau``; then q, t, delta
only map heights and times back to mm and s; without them heights are in units of delta of the
first phase, delta_j taken proportional to Lambda_j^(-1/2) at a common S and L). The layer
length L defaults to W (the seed's x runs from the feed to the end wall, sec. 4.5). Units: mm,
mm^2/s, s (SPEC sec. 8); internally dimensionless as above.

The seed's printed groups of fig. 4.2 (Pe_f = 28, Lambda_f = 0.65, tau_f = 2; Pe_s = 5.9,
Lambda_s = 3.71, tau_s = 1.6) are not all reproducible from B = 0.26 and one L:
:func:`check_printed_groups` solves them for L, delta_j and D_j (summary ``groups_check``).

**Layer numerics** (switching and propagating models): P1 on a structured mesh graded towards
the surface and the layer bottom (``numerics.grading``), SUPG along the bulk velocity with the
step-independent tau, normal diffusion only; Crank-Nicolson with ``startup_steps`` backward-Euler
steps at the start and after every feed change (the groups jump: CN rings on that transient);
two species are solved as one (``closure = "eliminate"``, c_2 = 1 - c_1, eq. 2.16: sum c = 1
exactly) with a Newton step on the segregation flux gamma S_12 (1 - c) c
(``linearisation = "newton"``: the same fixed point as the lagged-velocity Picard iteration,
5-6 iterations to 1e-12 instead of 17-26); two sweeps per step from the extrapolated state. The
switching model's operators are precomputed per phase and scheme (the T-maps of
:mod:`femseg.segregation_operator`; the inflow enters as a fixed vector times the feed
fraction), the propagating model assembles once per step (split operator).
``numerics.limiter = "fct"`` corrects every step by algebraic flux correction
(:mod:`femseg.flux_correction`, Kuzmin's FEM-FCT): one more lagged-velocity step at the
high-order state (b without Newton's known part, a source of either sign where c* ~ 1/2), whose
low-order part (discrete upwinding, lumped mass: an M-matrix) keeps c_1 >= 0 and whose
antidiffusive fluxes towards the SUPG solution are limited by Zalesak's limiter to the local
bounds of the old level; sum c = 1 and the budgets stay exact. It is bound-preserving in
practice (measured: the runs below) but more diffusive than the SUPG step (fig. 4.2's
interpenetration Delta x~ 0.191 against 0.201 unlimited, reference 0.203), so the default is
``"none"`` and the demos with a sharp interior boundary ask for ``"fct"``.

**Bounds** (switching and propagating models): a run is "complete" only with every concentration
in [-1e-3, 1 + 1e-3] (``numerics.bounds_tol`` at most 1e-3, :data:`LAYER_BOUNDS_TOL`); otherwise
it ends "failed", naming the check, with its outputs kept. Measured: fig. 4.2's groups undershoot
at the feed corner (x~ -> 0, z~ -> 0, where the mixed feed meets the surface boundary layer) in
the slow phase by 8.6e-4, 1.4e-4 at nx = 80, 90 and are bounded (+2e-6) from nx = 100 (nz = 40),
hence the default nx = 100; more startup steps or backward Euler do not change it (the steady
layer's undershoot). Groups with a sharp interior small/large boundary (Lambda gamma~ Pe >~ 70:
fig. 4.3's Lambda = 2, Pe = 60, the propagating demo's fronts) undershoot where it runs obliquely
through the layer by O(h_x) (-0.066, -0.038, -0.022 at nx = 64, 128, 256): not bounded at an
affordable resolution without the limiter; with ``limiter = "fct"`` fig. 4.3's cases stay within
[8e-13, 1 - 8e-13] and the propagating demo's within [5.8e-7, 1 - 5.8e-7] (BENCHMARKS.md).

**Wedge** (``run.model = "wedge"``, :func:`build_wedge_problem`): lab-frame coordinates along and
normal to the mean slope, mm and s. :mod:`femseg.meshes.wedge` (layer rows graded, a uniform bed
band below), nodes moved vertically with the lumped rise rate of the flux model, the layer rigid
under the surface; :class:`femseg.kinematics.modulated.WedgeKinematics` (P2 stream function, the
surface an exact discrete streamline relative to the mesh); conservative ALE
(:class:`femseg.problem.MovingProblem`), backward Euler (``wedge.scheme``; Crank-Nicolson on
the midpoint configuration on request), SUPG with the *transient* tau (with the steady tau,
h/(2|a|) >> dt where the relative velocity is slow, at and below the layer bottom, and CN blew up
within ten steps); segregation and normal diffusion in the layer only. Start: the steady q1 heap
from the heap scene's x~-march (layer), its deposit (bed). The feed is booked in the volume ledger
with its composition c_in. The bed is static while its nodes move with the interface, so the
deposit moves through the band's rows relative to the mesh; the bed gets the vertical
diffusivity of first-order upwinding for that motion (``wedge.bed_upwind``, see
:class:`~femseg.kinematics.modulated.WedgeKinematics`). Measured at fig. 4.6's resolution
(BENCHMARKS.md): without it (CN, 24 layer rows) the bed left [0, 1] by 0.10; CN rings at the
moving front (-0.0047 in the layer at 48 rows, -0.02 at 24) where Euler stays bounded and differs
from CN by 1e-2, a tenth of the spatial error; 24 layer rows leave a 5e-3 undershoot in the q2
surface boundary layer, 48 rows do not.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import ufl
from dolfinx import fem, la
from dolfinx.fem import petsc as fem_petsc
from mpi4py import MPI
from petsc4py import PETSc

from femseg import groups
from femseg.config import (
    OUTPUTS, Field, Params, Section, defaulted_keys, key_path, register_schema, validate,
)
from femseg.domain import Domain, rectangle_domain
from femseg.errors import FemsegError, RunFailed
from femseg.forms.transport import SpeciesData, TransportTerms, species_step_form
from femseg.kinematics.base import StreamFunctionFlow
from femseg.kinematics.heap import HEAP_K_DEFAULT
from femseg.kinematics.modulated import (
    ConstantFeed, CyclicFeed, FeedSchedule, PropagatingFlux, RampFeed, SinusoidalFeed,
    TraceFeed, layer_profile,
)
from femseg.flux_correction import PetscFct
from femseg.linear import LinearSolver, default_petsc_options
from femseg.output import OutputDir, atomic_write_bytes, new_figure
from femseg.release import release_when_dropped
from femseg.problem import assembly_time
from femseg.scenes.base import SceneRun
from femseg.scenes.mixture_input import build_mixture, mixture_section
from femseg.segregation import SizeSegregation
from femseg.segregation_operator import PrecomputedStep
from femseg.species import local_extremes
from femseg.timestepping import StepControl, TimeStepper

__all__ = [
    "SCHEMA",
    "DepositLedger",
    "LayerProblem",
    "ModulatedModel",
    "Phase",
    "build_model",
    "check_printed_groups",
    "heap_table",
    "interpenetration",
    "layer_spacing",
    "run",
    "stratified_heap",
]

MODELS = ("switching", "propagating", "wedge")
LAYER_BOUNDS_TOL = 1e-3
"""Largest ``numerics.bounds_tol`` of the layer models: c in [-1e-3, 1 + 1e-3] or the run fails."""
FEEDS = ("phases", "ramp", "sine", "trace")

SCHEMA = Section(
    "modulated_heap",
    mixture_section(distribution="discrete", a_max=1.0, d_alpha=0.05, d=2.0, discrete=True,
                    doc="bidisperse feed (default 0.5 and 2 mm, equal volumes: values = "
                        "[0.25, 1.0] with d0 = 2 mm)"),
    Section(
        "heap",
        Field("W", float, default=690.0, units="mm", lo=0.0, lo_open=True, doc="heap width"),
        Field("L", float, required=False, units="mm", lo=0.0, lo_open=True,
              doc="flowing-layer length (default W)"),
        Field("T", float, default=12.0, units="mm", lo=0.0, lo_open=True,
              doc="gap thickness (reported: q is already the 2-D rate Q/T)"),
        Field("delta", float, required=False, units="mm", lo=0.0, lo_open=True,
              doc="layer thickness for every phase (default 10 d_bar, sec. 4.5)"),
        Field("D", float, required=False, units="mm^2/s", lo=0.0, lo_open=True,
              doc="diffusion coefficient for every phase (default eq. 5.5)"),
        Field("C_diffusion", float, default=0.1, lo=0.0, lo_open=True, doc="eq. 5.5"),
        Field("k", float, default=HEAP_K_DEFAULT, lo=0.0, lo_open=True,
              doc="velocity profile u/u_s = exp(k z/delta), eq. 4.4"),
        doc="geometry and kinematics",
    ),
    Section(
        "segregation",
        Field("B", float, default=0.26, lo=0.0, lo_open=True, doc="eq. 3.3"),
    ),
    Section(
        "phase",
        Field("name", str, default="", doc="label (fast, slow, ...)"),
        Field("q", float, required=False, units="mm^2/s", lo=0.0, lo_open=True,
              doc="2-D feed rate"),
        Field("t", float, required=False, units="s", lo=0.0, lo_open=True, doc="duration"),
        Field("delta", float, required=False, units="mm", lo=0.0, lo_open=True,
              doc="layer thickness of this phase"),
        Field("D", float, required=False, units="mm^2/s", lo=0.0, lo_open=True,
              doc="diffusion coefficient of this phase"),
        Field("Lambda", float, required=False, lo=0.0, lo_open=True, doc="S L / delta^2"),
        Field("Pe", float, required=False, lo=0.0, lo_open=True, doc="2 q delta / (D L)"),
        Field("tau", float, required=False, lo=0.0, lo_open=True,
              doc="t / (delta L / 2 q), the phase duration in its own time scale"),
        many=True,
        doc="feed phases of one cycle, physical (q, t) or dimensionless (Lambda, Pe, tau)",
    ),
    Section(
        "feed",
        Field("kind", str, default="phases", choices=FEEDS,
              doc="feed schedule of the propagating model (phases: the [[phase]] cycle)"),
        Field("q_start", float, required=False, units="mm^2/s", lo=0.0, doc="ramp"),
        Field("q_end", float, required=False, units="mm^2/s", lo=0.0, doc="ramp"),
        Field("t_start", float, default=0.0, units="s", lo=0.0, doc="ramp"),
        Field("t_ramp", float, required=False, units="s", lo=0.0, lo_open=True,
              doc="ramp duration"),
        Field("mean", float, required=False, units="mm^2/s", lo=0.0, lo_open=True, doc="sine"),
        Field("amplitude", float, required=False, units="mm^2/s", lo=0.0, doc="sine"),
        Field("period", float, required=False, units="s", lo=0.0, lo_open=True, doc="sine"),
        Field("trace", str, required=False, doc="CSV file with columns t (s), q (mm^2/s)"),
        Field("hold", bool, default=False, doc="trace: hold each sample (else linear)"),
        Field("dt", float, default=0.1, units="s", lo=0.0, lo_open=True,
              doc="staircase step of a continuous feed"),
        Field("t_end", float, required=False, units="s", lo=0.0, lo_open=True,
              doc="duration of a non-cyclic feed"),
        Field("q_initial", float, required=False, units="mm^2/s", lo=0.0, lo_open=True,
              doc="steady feed before t = 0 (default: the last phase of the cycle)"),
    ),
    Section(
        "front",
        Field("A", float, required=False, units="mm^2/s", lo=0.0, lo_open=True,
              doc="diffusivity of the flux, eq. 4.7 (default: the front reaches W in t_reach)"),
        Field("C", float, required=False, units="mm^2/s", lo=0.0, lo_open=True,
              doc="front constant x_f = sqrt(C t), eq. 4.6 (default 2 A)"),
        Field("t_reach", float, default=4.0, units="s", lo=0.0, lo_open=True,
              doc="time a front needs to reach the end wall, W^2/C (sets C when A, C absent)"),
        Field("n_cells", int, default=200, lo=4, hi=20000, doc="1-D P1 cells of eq. 4.7"),
    ),
    Section(
        "wedge",
        Field("q1", float, default=3500.0, units="mm^2/s", lo=0.0, lo_open=True,
              doc="steady feed before the step (fig. 4.6/4.7: 35 cm^2/s)"),
        Field("q2", float, default=6500.0, units="mm^2/s", lo=0.0, lo_open=True,
              doc="feed after the step at t = 0 (fig. 4.6: 65, fig. 4.7: 12 cm^2/s)"),
        Field("times", list[float], default=[0.0, 2.0, 4.0], units="s", lo=0.0,
              doc="output times (the last one ends the run)"),
        Field("nx", int, default=138, lo=4, hi=20000, doc="columns along the heap"),
        Field("n_layer", int, default=48, lo=2, hi=1000,
              doc="cells across the layer (fig. 4.6: 24 rows leave an undershoot of 5e-3 in the "
                  "surface boundary layer at q2, 48 stay within 1e-4)"),
        Field("n_bed", int, default=40, lo=1, hi=1000,
              doc="cells across the bed band (the deposit drifts through them relative to the "
                  "moving nodes: keep them fine)"),
        Field("layer_bump", float, default=0.15, lo=0.0, hi=1.0, lo_open=True,
              doc="gmsh Bump coefficient of the layer rows (< 1: finer at surface and bottom)"),
        Field("bed_diffusion", float, default=0.0, lo=0.0, hi=1.0,
              doc="diffusivity in the bed band as a fraction of the layer's D (a numerical "
                  "regularisation of the static deposit's relative motion; 0: none)"),
        Field("bed_upwind", float, default=1.0, lo=0.0, hi=10.0,
              doc="vertical upwind diffusivity beta |w_m| dz / 2 in the bed band for the deposit's "
                  "motion relative to the stretching band (0: none; 1: first-order upwind; see "
                  "femseg.kinematics.modulated.WedgeKinematics)"),
        Field("bed_ratio", float, default=1.0, lo=1.0, hi=2.0,
              doc="growth of the bed-band rows away from the layer bottom (1: uniform)"),
        Field("bed_depth", float, default=4.0, lo=0.0, lo_open=True,
              doc="bed band below the layer, in delta (must hold what a negative wedge erodes)"),
        Field("dt", float, default=0.005, units="s", lo=0.0, lo_open=True, doc="time step"),
        Field("scheme", str, default="euler", choices=("euler", "cn"),
              doc="backward Euler, or Crank-Nicolson on the midpoint configuration (CN rings at "
                  "the moving front: -0.0047 at fig. 4.6's 48 layer rows, -0.02 at 24; Euler's "
                  "time error there is 1e-2 against a spatial error of 1e-1)"),
        Field("alpha_1", float, default=25.0, units="deg", lo=0.0, hi=80.0, lo_open=True,
              doc="mean surface angle of the q1 heap (reported; with alpha_w it sets C)"),
        Field("alpha_w", float, required=False, units="deg", lo=0.0, hi=80.0, lo_open=True,
              doc="mean wedge angle; default: the one that makes C = W^2/t_reach (eq. 4.6)"),
        Field("march_nz", int, default=200, lo=10, hi=5000,
              doc="cells of the steady heap march that gives the initial state"),
        doc="one feed step on a moving mesh of layer and bed (figs. 4.6-4.7)",
    ),
    Section(
        "run",
        Field("model", str, default="switching", choices=MODELS),
        Field("cycles", int, default=10, lo=1, doc="feed cycles (phases repeated)"),
        Field("initial", str, default="steady", choices=("steady", "mixed"),
              doc="start from the steady state of the feed before t = 0, or a mixed layer"),
        Field("snapshots", list[float], default=[0.0], lo=0.0,
              doc="layer-field output times: cycles of a periodic feed, s of another "
                  "(ramp, trace)"),
        Field("checkpoint_every", int, default=500, lo=1, doc="steps between checkpoints"),
        Field("bed_depth", float, default=20.0, lo=0.0,
              doc="propagating model: initial deposit thickness in delta (what can erode)"),
    ),
    Section(
        "analysis",
        Field("stations", list[float], default=[0.2, 0.4, 0.6, 0.8], lo=0.0, hi=1.0,
              doc="x~ of the heap columns analysed for the layer spacing"),
        Field("threshold", float, default=0.5, lo=0.0, hi=1.0, lo_open=True, hi_open=True,
              doc="small-particle concentration of the small/large boundary"),
        Field("skip_cycles", int, default=1, lo=0, doc="transient cycles left out of averages"),
        Field("image_rows", int, default=400, lo=10, hi=20000, doc="height samples of the image"),
    ),
    Section(
        "numerics",
        Field("nx", int, default=100, lo=2, hi=4000,
              doc="cells along x~ (100: fig. 4.2's groups stay within [-1e-3, 1 + 1e-3] at "
                  "nz = 40; 80 undershoots by 9e-4 at the feed corner, 40 x 20 by 2.5e-2)"),
        Field("nz", int, default=40, lo=2, hi=4000, doc="cells across the layer"),
        Field("dt", float, default=0.02, lo=0.0, hi=1.0, lo_open=True,
              doc="step in phase-local t~"),
        Field("scheme", str, default="cn", choices=("cn", "euler")),
        Field("startup_steps", int, default=4, lo=0,
              doc="backward Euler steps at the start and after every feed change before CN "
                  "(Rannacher start-up)"),
        Field("picard_sweeps", int, default=2, lo=0,
              doc="Picard sweeps per step from the extrapolated state; 0: iterate to "
                  "picard_tol"),
        Field("picard_tol", float, default=1e-9, lo=0.0, lo_open=True),
        Field("picard_max", int, default=50, lo=1),
        Field("steady_tol", float, default=1e-10, lo=0.0, lo_open=True,
              doc="change per pseudo-time step that ends the steady initial solve"),
        Field("quadrature_degree", int, default=2, lo=1, hi=8),
        Field("grading", float, default=0.8, lo=0.0, hi=0.9,
              doc="cells across the layer graded towards surface and bottom: "
                  "z = -1 + s - a sin(2 pi s)/(2 pi), cells (1 -+ a) h at the ends/centre"),
        Field("preconditioner", str, default="base", choices=("base", "species", "lu"),
              doc="GMRES with ILU of the segregation-free step operator, built once per dt "
                  "(fast); ILU of each species' operator; or a direct LU solve (robust when "
                  "segregation dominates, Lambda Pe >> 1)"),
        Field("bounds_tol", float, default=LAYER_BOUNDS_TOL, lo=0.0, lo_open=True,
              hi=LAYER_BOUNDS_TOL,
              doc="the run fails if a concentration leaves [-tol, 1 + tol] (a stricter check "
                  "may be asked for, never a relaxed one)"),
        Field("linearisation", str, default="newton", choices=("newton", "picard"),
              doc="two species, eliminated closure: Newton on the flux gamma S c (1 - c) "
                  "(stable for any dt), or the lagged percolation velocity (Picard)"),
        Field("closure", str, default="eliminate", choices=("eliminate", "all"),
              doc="solve n - 1 species, c_n = 1 - sum (eq. 2.16: sum c = 1 exact), or all n"),
        Field("limiter", str, default="none", choices=("none", "fct"),
              doc="layer model: the SUPG step as is, or flux-corrected (FEM-FCT, "
                  "femseg.flux_correction: c in [0, 1] where the SUPG step over- or "
                  "undershoots)"),
    ),
    OUTPUTS,
)
register_schema("modulated_heap", SCHEMA)


# -- model ----------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class Phase:
    """One feed phase in the dimensionless form of eq. (4.3).

    Attributes:
        name: label.
        Lambda: S_ls L / delta^2 of the phase.
        Pe: 2 q delta / (D L).
        tau: duration in the phase's time scale delta L / (2 q).
        rise: heap rise per unit phase-local time, delta/2 (mm; in units of delta_0 if the phase
            has no physical data).
        time_scale: delta L / (2 q) (s), or None.
        q, t, delta, D: physical values (or None).
    """

    name: str
    Lambda: float
    Pe: float
    tau: float
    rise: float
    time_scale: float | None = None
    q: float | None = None
    t: float | None = None
    delta: float | None = None
    D: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-able summary entry."""
        return {"name": self.name, "Lambda": self.Lambda, "Pe": self.Pe, "tau": self.tau,
                "rise_per_unit_time": self.rise, "time_scale_s": self.time_scale,
                "q_mm2_s": self.q, "t_s": self.t, "delta_mm": self.delta, "D_mm2_s": self.D}


@dataclass(frozen=True, slots=True, kw_only=True)
class ModulatedModel:
    """Everything the modulated-heap models need.

    Attributes:
        a: dimensionless species sizes (species 0 the smallest).
        sizes: diameters (mm).
        fractions: feed volume fractions.
        kappa: S / S_ls (antisymmetric, kappa[large, small] = 1).
        S_ls: largest-smallest segregation length (mm), eq. 3.3.
        d_bar: mean diameter (d_s + d_l)/2 for two species (fig. 4.4), else the volume mean (mm).
        L, W: layer length and heap width (mm).
        k: velocity profile constant.
        phases: the cycle's phases.
        physical: every phase has q and t (heights in mm, times in s).
        height_unit: ``"mm"`` or ``"delta_0"``.
    """

    a: np.ndarray
    sizes: np.ndarray
    fractions: np.ndarray
    kappa: np.ndarray
    S_ls: float
    d_bar: float
    L: float
    W: float
    k: float
    phases: tuple[Phase, ...]
    physical: bool
    height_unit: str
    groups: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of species."""
        return int(self.a.size)

    def spacing(self) -> float:
        """Mass-conservation spacing of one cycle's layers, sum_j rise_j tau_j (fig. 4.4).

        Equals (sum_j q_j t_j)/L for physical phases.
        """
        return float(sum(p.rise * p.tau for p in self.phases))


def _phase(j: int, raw: Params, *, S_ls: float, L: float, d_bar: float, h: Params,
           first_lambda: float | None) -> Phase:
    key = f"phase[{j}]"
    name = raw.name or f"phase{j}"
    dimensionless = [raw[f] is not None for f in ("Lambda", "Pe", "tau")]
    physical = raw.q is not None and raw.t is not None
    if any(dimensionless) and not all(dimensionless):
        missing = [f for f, g in zip(("Lambda", "Pe", "tau"), dimensionless, strict=True) if not g]
        raise FemsegError(f"{key}.{missing[0]}", "a dimensionless phase needs Lambda, Pe and tau",
                          "all three, or none (then q and t)")
    if all(dimensionless):
        delta = raw.delta
        if delta is None and physical:
            delta = 2.0 * raw.q * raw.t / (raw.tau * L)
        if delta is not None:
            rise = 0.5 * delta
        else:
            rise = 0.5 * math.sqrt((first_lambda or raw.Lambda) / raw.Lambda)
        scale = raw.t / raw.tau if raw.t is not None else None
        return Phase(name=name, Lambda=raw.Lambda, Pe=raw.Pe, tau=raw.tau, rise=rise,
                     time_scale=scale, q=raw.q, t=raw.t, delta=delta, D=raw.D)
    if not physical:
        missing = "q" if raw.q is None else "t"
        raise FemsegError(f"{key}.{missing}", "missing required key",
                          "q and t (physical phase) or Lambda, Pe and tau (dimensionless)")
    delta = raw.delta or h.delta or 10.0 * d_bar
    gamma_bar = h.k * raw.q / (2.0 * delta**2)
    D = raw.D or h.D or groups.diffusion_from_shear(gamma_bar, d_bar, C_D=h.C_diffusion)
    scale = groups.residence_time(delta, L, raw.q)
    return Phase(name=name, Lambda=groups.lambda_heap(S_ls, L, delta),
                 Pe=groups.peclet_heap(raw.q, delta, D, L), tau=raw.t / scale, rise=0.5 * delta,
                 time_scale=scale, q=raw.q, t=raw.t, delta=delta, D=D)


def build_model(config: Mapping[str, Any]) -> ModulatedModel:
    """Species, segregation matrix and per-phase groups from validated scene parameters.

    Raises:
        FemsegError: naming the scene-file key (``phase[1].tau``, ``mixture.values``, ...).
    """
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    m, h = p.mixture, p.heap
    if m.property != "size":
        raise FemsegError("mixture.property", "the modulated heap is a size mixture (ch. 4)",
                          "size")
    if m.distribution == "discrete" and m["values"] is None:
        m = Params({**m, "values": (0.25, 1.0)}, key_path(m))
    mix = build_mixture(m)
    if mix.n < 2:
        raise FemsegError("mixture.values", "one species does not segregate", ">= 2 species")
    S = SizeSegregation(B=p.segregation.B).matrix(mix.values, allow_extrapolation=True,
                                                    field="mixture")
    kappa = groups.kappa(S)
    S_ls = float(S.max())
    d_bar = 0.5 * float(mix.values.min() + mix.values.max()) if mix.n == 2 else mix.mean()
    L = h.L if h.L is not None else h.W
    if not p.phase:
        raise FemsegError("phase", "no [[phase]] given", "one or more [[phase]] tables")
    first = p.phase[0].Lambda
    phases = tuple(_phase(j, raw, S_ls=S_ls, L=L, d_bar=d_bar, h=h, first_lambda=first)
                   for j, raw in enumerate(p.phase))
    physical = all(ph.q is not None and ph.t is not None and ph.delta is not None
                   for ph in phases)
    info = {"L_mm": L, "W_mm": h.W, "T_mm": h.T, "k": h.k, "S_ls_mm": S_ls, "d_bar_mm": d_bar,
            "phases": [ph.as_dict() for ph in phases],
            "spacing_mass_conservation": None}
    model = ModulatedModel(a=mix.normalised_values(), sizes=mix.values, fractions=mix.fractions,
                           kappa=kappa, S_ls=S_ls, d_bar=d_bar, L=L, W=h.W, k=h.k, phases=phases,
                           physical=physical, height_unit="mm" if physical else "delta_0",
                           groups=info)
    info["spacing_mass_conservation"] = model.spacing()
    if physical:
        info["volume_per_cycle_mm2"] = float(sum(ph.q * ph.t for ph in phases))
    return model


def check_printed_groups(model: ModulatedModel) -> dict[str, Any] | None:
    """What the printed dimensionless groups imply, given q, t and S_ls = B d_s ln(d_l/d_s).

    From Lambda = S L/delta^2 and tau = 2 q t/(delta L): L^(3/2) = 2 q t sqrt(Lambda/S)/tau for
    every phase (one L if the groups are consistent), then delta = sqrt(S L/Lambda) and, from
    Pe = 2 q delta/(D L), D; eq. (5.5) with the layer-mean shear gives D_5.5 for comparison.
    None unless every phase has both its dimensionless groups and q, t.
    """
    rows = []
    for ph in model.phases:
        if ph.q is None or ph.t is None:
            return None
        L = (2.0 * ph.q * ph.t * math.sqrt(ph.Lambda / model.S_ls) / ph.tau) ** (2.0 / 3.0)
        delta = math.sqrt(model.S_ls * L / ph.Lambda)
        D = 2.0 * ph.q * delta / (ph.Pe * L)
        gamma_bar = model.k * ph.q / (2.0 * delta**2)
        rows.append({"phase": ph.name, "L_mm": L, "delta_mm": delta, "delta_over_d_bar":
                     delta / model.d_bar, "D_mm2_s": D,
                     "D_eq_5_5_mm2_s": groups.diffusion_from_shear(gamma_bar, model.d_bar)})
    Ls = [r["L_mm"] for r in rows]
    return {"phases": rows, "L_spread": (max(Ls) - min(Ls)) / float(np.mean(Ls)),
            "S_ls_mm": model.S_ls}


# -- feeds ----------------------------------------------------------------------------------------
def cycle_feed(model: ModulatedModel, cycles: int) -> CyclicFeed:
    """The phases' physical feed as a :class:`CyclicFeed` (needs physical phases)."""
    for j, ph in enumerate(model.phases):
        if ph.q is None or ph.t is None:
            raise FemsegError(f"phase[{j}].q", "the propagating and wedge models need physical "
                              "phases", "q and t for every phase")
    return CyclicFeed(phases=tuple((ph.q, ph.t) for ph in model.phases), cycles=cycles)


def build_feed(p: Params, model: ModulatedModel) -> tuple[FeedSchedule, float, float]:
    """``(feed, q_initial, t_end)`` of the propagating model from ``[feed]`` and the phases."""
    f = p.feed
    if f.kind == "phases":
        feed: FeedSchedule = cycle_feed(model, p.run.cycles)
        t_end = feed.period * p.run.cycles
        q_init = f.q_initial or model.phases[-1].q
        return feed, q_init, t_end
    need = {"ramp": ("q_start", "q_end", "t_ramp", "t_end"), "sine": ("mean", "amplitude",
            "period", "t_end"), "trace": ("trace", "t_end")}[f.kind]
    for key in need:
        if f[key] is None:
            raise FemsegError(f"feed.{key}", f"missing for feed kind {f.kind!r}",
                              ", ".join(need))
    if f.kind == "ramp":
        feed = RampFeed(q_start=f.q_start, q_end=f.q_end, t_start=f.t_start,
                        t_end=f.t_start + f.t_ramp)
    elif f.kind == "sine":
        feed = SinusoidalFeed(mean=f.mean, amplitude=f.amplitude, period=f.period)
    else:
        feed = TraceFeed.from_csv(f.trace, hold=f.hold)
    return feed, f.q_initial or float(feed.rate(0.0)), f.t_end


# -- deposit ledger -------------------------------------------------------------------------------
class DepositLedger:
    """What crossed the layer bottom, per bottom node and step: the stratified heap (sec. 4.4).

    Every rank holds the whole ledger (the bottom has nx + 1 nodes). Per accepted step it records
    the time, the phase, and per node the deposited (outflow) and eroded (inflow) volume of each
    species per unit length, in units of delta (the deposit thickness they make), and keeps a
    stack per node from which erosion takes its material (top first).

    Args:
        x: (m,) bottom node positions x~ (sorted).
        n: number of species.
        bed: optional initial deposit: thickness (delta units) and composition (m, n).
    """

    def __init__(self, x: np.ndarray, n: int, *, bed: tuple[float, np.ndarray] | None = None):
        self.x = np.asarray(x, dtype=float)
        self.n = n
        self.rows: list[dict[str, Any]] = []
        self.deposit: list[np.ndarray] = []  # per step (m, n): deposited thickness per species
        self.erosion: list[np.ndarray] = []  # per step (m, n): eroded thickness per species
        m = self.x.size
        self._stacks: list[list[list]] = [[] for _ in range(m)]
        self.initial = None
        if bed is not None:
            thickness, comp = bed
            self.initial = (float(thickness), np.asarray(comp, float).copy())
            for a in range(m):
                if thickness > 0.0:
                    self._stacks[a].append([float(thickness), np.asarray(comp[a], float)])

    @property
    def steps(self) -> int:
        """Number of recorded steps."""
        return len(self.rows)

    def bed_composition(self, thickness: np.ndarray) -> np.ndarray:
        """Mean composition (m, n) of the top ``thickness`` (m,) of every node's stack.

        Raises:
            FemsegError: if a node would erode more than its stack holds.
        """
        out = np.zeros((self.x.size, self.n))
        for a, need in enumerate(np.asarray(thickness, float)):
            if need <= 0.0:
                continue
            got, acc = 0.0, np.zeros(self.n)
            for cell in reversed(self._stacks[a]):
                take = min(cell[0], need - got)
                acc += take * cell[1]
                got += take
                if got >= need * (1.0 - 1e-14):
                    break
            if got < need * (1.0 - 1e-9):
                raise FemsegError("run.bed_depth", f"erosion at x~ = {self.x[a]:.3f} exceeds "
                                  "the initial deposit", "a deeper initial bed (delta units)")
            out[a] = acc / got
        return out

    def record(self, *, t: float, dt: float, phase: int, t_phys: float, deposit: np.ndarray,
               erosion: np.ndarray) -> None:
        """Append one step: deposited and eroded thickness per node and species (m, n)."""
        deposit = np.asarray(deposit, float)
        erosion = np.asarray(erosion, float)
        self.rows.append({"t": t, "dt": dt, "phase": phase, "t_phys": t_phys})
        self.deposit.append(deposit.copy())
        self.erosion.append(erosion.copy())
        for a in range(self.x.size):
            e = erosion[a].sum()
            stack = self._stacks[a]
            while e > 0.0 and stack:
                take = min(stack[-1][0], e)
                stack[-1][0] -= take
                e -= take
                if stack[-1][0] <= 1e-15 * (1.0 + take):
                    stack.pop()
            d = deposit[a].sum()
            if d > 0.0:
                stack.append([d, deposit[a] / d])

    def columns(self) -> list[np.ndarray]:
        """Per node the stack ``(k, 1 + n)``: thickness and composition, bottom to top."""
        return [np.array([[c[0], *c[1]] for c in s]).reshape(-1, 1 + self.n)
                for s in self._stacks]

    # -- persistence (checkpoints) ------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The ledger as arrays (the stacks are rebuilt from them)."""
        rows = np.array([[r["t"], r["dt"], r["phase"], r["t_phys"]] for r in self.rows])
        m, n = self.x.size, self.n
        out = {"x": self.x, "rows": rows.reshape(-1, 4),
               "deposit": np.array(self.deposit).reshape(-1, m, n),
               "erosion": np.array(self.erosion).reshape(-1, m, n)}
        if self.initial is not None:
            out["bed_thickness"] = np.array([self.initial[0]])
            out["bed_composition"] = self.initial[1]
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], n: int, *, steps: int) -> DepositLedger:
        """Rebuild from :meth:`to_arrays`, keeping the first ``steps`` rows."""
        bed = None
        if "bed_thickness" in arrays:
            bed = (float(arrays["bed_thickness"][0]), arrays["bed_composition"])
        ledger = cls(arrays["x"], n, bed=bed)
        for k in range(steps):
            t, dt, phase, t_phys = arrays["rows"][k]
            ledger.record(t=float(t), dt=float(dt), phase=int(phase), t_phys=float(t_phys),
                          deposit=arrays["deposit"][k], erosion=arrays["erosion"][k])
        return ledger


# -- the layer problem ----------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class LayerNumerics:
    """Discretisation of the layer rectangle (see the ``[numerics]`` section)."""

    nx: int = 100
    nz: int = 40
    dt: float = 0.02
    scheme: str = "cn"
    startup_steps: int = 4
    picard_sweeps: int | None = 2
    picard_tol: float = 1e-9
    picard_max: int = 50
    steady_tol: float = 1e-10
    quadrature_degree: int = 2
    closure: str = "eliminate"
    grading: float = 0.8
    preconditioner: str = "base"
    linearisation: str = "newton"
    limiter: str = "none"

    @classmethod
    def from_params(cls, n: Params) -> LayerNumerics:
        """From a validated ``[numerics]`` section."""
        return cls(nx=n.nx, nz=n.nz, dt=n.dt, scheme=n.scheme, startup_steps=n.startup_steps,
                   picard_sweeps=n.picard_sweeps or None, picard_tol=n.picard_tol,
                   picard_max=n.picard_max, steady_tol=n.steady_tol,
                   quadrature_degree=n.quadrature_degree, closure=n.closure,
                   grading=n.grading, preconditioner=n.preconditioner,
                   linearisation=n.linearisation, limiter=n.limiter)


@dataclass(slots=True)
class _Operators:
    """The compiled step of one (phase, scheme): forms, linear solver, precomputed maps."""

    forms: tuple
    solver: LinearSolver
    step: PrecomputedStep | None
    inflow: PETSc.Vec | None = None
    newton: fem.Form | None = None
    mass: fem.Form | None = None
    old: fem.Form | None = None
    matrices: dict[str, PETSc.Mat] = field(default_factory=dict)


class LayerProblem:
    """Eq. (4.3) on the layer rectangle with the deposit ledger (see the module docstring).

    The object has the interface :class:`~femseg.timestepping.TimeStepper` drives (``V``,
    ``dt``, ``C``, ``C_old``, ``C_older``, ``solve``, ``advance``, ...). It tracks its own time: the
    accumulated phase-local time t~ (switching) or t~ = t / (delta L / 2 q_ref) (propagating).

    Args:
        model: species, groups and phases.
        numerics: mesh, step and Picard settings.
        flux: the local flux of the propagating model (None: the switching model).
        q_ref: reference rate of the propagating model (mm^2/s).
        delta: layer thickness of the propagating model (mm).
        diffusion: D (mm^2/s) of the propagating model, or None for eq. (5.5) with the
            layer-mean shear rate of the current x-mean flux.
        q_initial: the steady feed before t = 0 (propagating model), mm^2/s.
        comm: communicator.
    """

    def __init__(self, model: ModulatedModel, numerics: LayerNumerics, *,
                 flux: PropagatingFlux | None = None, q_ref: float | None = None,
                 delta: float | None = None, diffusion: float | None = None,
                 q_initial: float | None = None, comm: MPI.Comm = MPI.COMM_WORLD) -> None:
        self.model = model
        self.numerics = numerics
        self.flux = flux
        self.propagating = flux is not None
        self.comm = comm
        self.n = model.n
        if numerics.limiter == "fct" and (self.n != 2 or numerics.closure != "eliminate"):
            # each species is limited on its own: with more species or all of them solved,
            # sum c is not kept (measured: three species, closure all, 2.2e-2 after 20 steps)
            raise FemsegError("numerics.limiter", f"flux correction needs two species with "
                              f"the eliminated closure (got {self.n} species, closure "
                              f"{numerics.closure!r})",
                              "closure = 'eliminate' with two species, or 'none'")
        nx, nz = numerics.nx, numerics.nz
        self.domain: Domain = rectangle_domain(comm, [[0.0, -1.0], [1.0, 0.0]], [nx, nz])
        dom = self.domain
        msh = dom.mesh
        if numerics.grading > 0.0:  # same topology and tags, nodes moved in z~ only
            s_ = msh.geometry.x[:, 1] + 1.0
            msh.geometry.x[:, 1] = -1.0 + s_ - numerics.grading * np.sin(2 * np.pi * s_) / (
                2 * np.pi)
        self.V = fem.functionspace(msh, ("Lagrange", 1))
        imap = self.V.dofmap.index_map
        self.n_owned = imap.size_local
        self.n_local = imap.size_local + imap.num_ghosts
        self.dt = fem.Constant(msh, numerics.dt)
        self.flow = StreamFunctionFlow(dom)
        self.qhat = fem.Function(self.V, name="q_over_q_ref")
        k = model.k
        X = ufl.SpatialCoordinate(msh)
        shear = ufl.max_value(self.qhat, 0.0) * (k * k / (-2.0 * math.expm1(-k))) * ufl.exp(
            k * X[1])
        self.data = SpeciesData(
            seg=fem.Function(self.V, name="seg_sum"), c_old=fem.Function(self.V, name="c_old"),
            seg_old=fem.Function(self.V, name="seg_sum_old"),
            c_in=fem.Function(self.V, name="c_in"))
        self.c_bed = fem.Function(self.V, name="c_bed")
        self._c_star = fem.Function(self.V, name="newton_state")
        self._s01 = fem.Constant(msh, 0.0)
        deg = numerics.quadrature_degree
        self._dx, self._ds = dom.dx(degree=deg), dom.ds(degree=max(deg, 2))
        self._ds_bottom = ufl.Measure("ds", domain=msh, subdomain_data=dom.facet_tags,
                                      metadata={"quadrature_rule": "vertex",
                                                "quadrature_degree": 1})(
            dom.boundary_ids("bottom")[0])
        self._left = dom.boundary_ids("left")[0]
        self._shear = shear
        if self.propagating:
            self.q_ref = float(q_ref)
            self.delta = float(delta)
            self.Lambda = [model.S_ls * model.L / self.delta**2]
            self._diffusion = diffusion
            self.q_initial = float(q_initial)
            self.time_scale = self.delta * model.L / (2.0 * self.q_ref)
        else:
            self.Lambda = [ph.Lambda for ph in model.phases]
        self.D = [fem.Constant(msh, 1.0 / ph.Pe) for ph in model.phases] if not \
            self.propagating else [fem.Constant(msh, 1.0)]
        self._ops: dict[tuple[int, str], _Operators] = {}
        self._vectors: list[PETSc.Vec] = []
        self._petsc: list = []
        release_when_dropped(self, msh.comm, self._petsc)

        n_loc = self.n_local
        self.C = np.zeros((n_loc, self.n))
        self.C_old = np.zeros_like(self.C)
        self.C_older = np.zeros_like(self.C)
        self.iterations: list[int] = []
        self.linear_iterations = 0
        self.t = 0.0
        self.t_phys = 0.0
        self.steps = 0
        self._cycle = np.cumsum([0.0] + [ph.tau for ph in model.phases])

        # bottom nodes: global index rint(x~ nx) (structured mesh), owned ones marked
        xz = self.V.tabulate_dof_coordinates()[:, :2]
        bottom = fem.locate_dofs_topological(self.V, 1, dom.facets("bottom"))
        self._bottom = bottom
        self._bottom_index = np.rint(xz[bottom, 0] * nx).astype(np.int64)
        self._bottom_owned = bottom < self.n_owned
        self.x_bottom = np.linspace(0.0, 1.0, nx + 1)
        v = ufl.TestFunction(self.V)
        n_f = ufl.FacetNormal(msh)
        un = ufl.dot(self.flow.velocity, n_f)
        self._w_plus = fem.form(ufl.max_value(un, 0.0) * v * self._ds_bottom)
        self._w_minus = fem.form(ufl.min_value(un, 0.0) * v * self._ds_bottom)
        self._inflow_rate = fem.form(-un * self._ds(self._left))
        self._inflow_vector = fem.form(-un * v * self._ds(self._left))
        self._c_probe = fem.Function(self.V)
        self._mass = fem.form(self._c_probe * self._dx)
        self.length = self._bottom_vector(fem.form(v * self._ds_bottom))
        self.ledger: DepositLedger | None = None
        self.ledger_path: Path | None = None
        self.budget = {"fed": np.zeros(self.n), "deposited": np.zeros(self.n),
                       "eroded": np.zeros(self.n)}
        self._step_info: dict[str, Any] = {}
        self._fct: PetscFct | None = None
        self._m_lumped: np.ndarray | None = None
        self.set_kinematics(0.0 if not self.propagating else None)
        self.data.c_in.x.array[:] = 0.0

    # -- helpers ------------------------------------------------------------------------------
    def _bottom_vector(self, form: fem.Form) -> np.ndarray:
        """Assemble a vector form and return its bottom-node values in global x~ order."""
        vec = fem.assemble_vector(form)
        vec.scatter_reverse(la.InsertMode.add)
        return self.bottom_values(vec.array)

    def bottom_values(self, values: np.ndarray) -> np.ndarray:
        """Owned bottom-node values of a local dof array (or (n_local, k)) in global x~ order."""
        values = np.asarray(values)
        shape = (self.x_bottom.size,) + values.shape[1:]
        out = np.zeros(shape)
        own = self._bottom[self._bottom_owned]
        out[self._bottom_index[self._bottom_owned]] = values[own]
        total = np.zeros_like(out)
        self.comm.Allreduce(out, total, op=MPI.SUM)
        return total

    def phase_of(self, t: float) -> int:
        """Phase running in the step that starts at phase-local time t (switching model)."""
        if self.propagating:
            return 0
        local = (t + 1e-9 * self.numerics.dt) % self._cycle[-1]
        return int(min(np.searchsorted(self._cycle, local, side="right") - 1,
                       len(self.model.phases) - 1))

    def switch_times(self, cycles: int) -> list[float]:
        """Phase-local times of the phase switches over ``cycles`` cycles (switching model)."""
        return [c * self._cycle[-1] + e for c in range(cycles) for e in self._cycle[1:]]

    # -- kinematics ---------------------------------------------------------------------------
    def _q_over_ref(self, x_tilde: np.ndarray, t_phys: float | None) -> np.ndarray:
        if not self.propagating:
            return 1.0 - x_tilde
        L = self.model.L
        if t_phys is None:  # the steady state before t = 0
            q = self.q_initial * (1.0 - x_tilde)
        else:
            q = self.flux.flux(np.clip(x_tilde, 0.0, 1.0) * L, t_phys)
        return q / self.q_ref

    def set_kinematics(self, t_phys: float | None) -> None:
        """Stream function, shear and diffusivity for the physical time ``t_phys``.

        ``None`` is the steady state before t = 0 (q = q_initial (1 - x/L)).
        """
        xz = self.flow.dof_coordinates()
        q = self._q_over_ref(xz[:, 0], t_phys)
        psi = 0.5 * q * (layer_profile(xz[:, 1], k=self.model.k) - 1.0)
        nx = self.numerics.nx
        on_bottom = np.isclose(xz[:, 1], -1.0)
        mid = on_bottom & (np.rint(2 * nx * xz[:, 0]).astype(int) % 2 == 1)
        if mid.any():  # linear psi on every bottom facet: constant normal velocity there
            h = 0.5 / nx
            ql = self._q_over_ref(xz[mid, 0] - h, t_phys)
            qr = self._q_over_ref(xz[mid, 0] + h, t_phys)
            psi[mid] = -0.25 * (ql + qr)
        self.flow.set(psi)
        self.flow.psi.x.scatter_forward()
        x1 = self.V.tabulate_dof_coordinates()[:, 0]
        self.qhat.x.array[:] = self._q_over_ref(x1, t_phys)
        if self.propagating:
            mean_q = float(np.mean(self._q_over_ref(np.linspace(0, 1, 2 * nx + 1), t_phys)))
            self.D[0].value = self._inverse_peclet(mean_q * self.q_ref)
        self._w = (self._bottom_vector(self._w_plus), self._bottom_vector(self._w_minus))

    def _inverse_peclet(self, q_mean: float) -> float:
        """1/Pe in reference units: D L / (2 q_ref delta), D given or eq. (5.5) at 2 q_mean."""
        m = self.model
        if self._diffusion is not None:
            D = self._diffusion
        else:  # layer-mean shear k q/(2 delta^2) of the steady profile with q(0) = 2 q_mean
            gamma = m.k * max(2.0 * q_mean, 1e-12 * self.q_ref) / (2.0 * self.delta**2)
            D = groups.diffusion_from_shear(gamma, m.d_bar)
        return D * m.L / (2.0 * self.q_ref * self.delta)

    # -- operators ----------------------------------------------------------------------------
    def _operators(self, phase: int, scheme: str) -> _Operators:
        key = (phase, scheme)
        if key in self._ops:
            return self._ops[key]
        terms = TransportTerms(
            velocity=self.flow.velocity, shear_rate=self._shear,
            normal=ufl.as_vector((0.0, 1.0)), diffusivity=self.D[phase], diffusion="normal",
            dx=self._dx, ds=self._ds, inflow=(self._left,), supg="bulk", supg_time_term=False)
        a_base, a_seg, L = species_step_form(self.V, terms, self.data, scheme=scheme,
                                             dt=self.dt, split=True)
        theta = self._outflow_theta(scheme)
        c, v = ufl.TrialFunction(self.V), ufl.TestFunction(self.V)
        un = ufl.dot(self.flow.velocity, ufl.FacetNormal(self.V.mesh))
        up, um = ufl.max_value(un, 0.0), ufl.min_value(un, 0.0)
        a_base = a_base + theta * up * c * v * self._ds_bottom
        L = L - um * self.c_bed * v * self._ds_bottom
        if theta < 1.0:
            L = L - (1.0 - theta) * up * self.data.c_old * v * self._ds_bottom
        precompute = not self.propagating
        direct = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
        solver = LinearSolver(a_base, L, a_update=None if precompute else a_seg,
                              precondition_with_base=not precompute,
                              prefix=f"modheap_{phase}_{scheme}",
                              petsc_options=direct if self.numerics.preconditioner == "lu"
                              else None)
        trial = [arg for arg in a_seg.arguments() if arg.number() == 1][0]
        # the known part S01 c*^2 of the linearised flux, as the exact product of the P1 state (at
        # the fixed point (1 - 2 c) c + c c = (1 - c) c pointwise: the Picard equation)
        newton = fem.form(-ufl.replace(a_seg, {trial: ufl.as_ufl(1.0),
                                               self.data.seg: self._s01 * self._c_star**2}))
        ops = _Operators(forms=(a_base, a_seg, L), solver=solver, step=None, newton=newton)
        if self.numerics.limiter == "fct":
            self._limiter_forms(ops, terms, L)
        if precompute:
            ops.step = PrecomputedStep(a_base, a_seg, L, self.data, self.dt)
            ops.inflow = fem_petsc.assemble_vector(self._inflow_vector)
            ops.inflow.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
            self._petsc.append(ops.inflow)
        if not self._vectors:
            self._vectors.extend(solver.b.duplicate() for _ in range(self.n))
            self._petsc.extend(self._vectors)
        self._ops[key] = ops
        return ops

    def _outflow_theta(self, scheme: str) -> float:
        """Implicit weight of the deposit (the outflow through the layer bottom): the scheme's,
        except 1 with the flux correction, whose bounds need the old level's outflow weight
        not to exceed m_i/dt (femseg.flux_correction, "Guaranteed"): with a Crank-Nicolson
        outflow it did at every bottom node of figs. 4.2 and 4.3 (min dt (B_L)_i/m_i = -1.95,
        -2.6)."""
        if self.numerics.limiter == "fct":
            return 1.0
        return 0.5 if scheme == "cn" else 1.0

    def _limiter_forms(self, ops: _Operators, terms: TransportTerms, L: ufl.Form) -> None:
        """The consistent mass M_C (Galerkin + SUPG: what the step's A and b hold) and the
        old-level operator B = dL/dc_old of the step, for the flux correction."""
        trial = ufl.TrialFunction(self.V)
        L_euler = species_step_form(self.V, terms, self.data, scheme="euler", dt=self.dt,
                                    split=True)[2]
        ops.mass = fem.form(self.dt * ufl.derivative(L_euler, self.data.c_old, trial))
        ops.old = fem.form(ufl.derivative(L, self.data.c_old, trial))
        for name, form in (("mass", ops.mass), ("old", ops.old)):
            ops.matrices[name] = fem_petsc.create_matrix(form)
            self._petsc.append(ops.matrices[name])

    def _assembled(self, ops: _Operators, name: str) -> PETSc.Mat:
        A = ops.matrices[name]
        A.zeroEntries()
        fem_petsc.assemble_matrix(A, getattr(ops, name))
        A.assemble()
        return A

    def _set_operator(self, ops: _Operators, seg: np.ndarray) -> PETSc.Mat:
        """The step operator with the percolation sum ``seg`` (the operator of a sweep)."""
        if ops.step is not None:
            ops.step.lhs.set_species(seg)
            return ops.step.lhs.A
        self.data.seg.x.array[:] = seg
        ops.solver.update_matrix()
        return ops.solver.A

    def _limit(self, ops: _Operators, A: PETSc.Mat, b: PETSc.Vec, c_old: np.ndarray,
               c_high: np.ndarray) -> np.ndarray:
        """The flux-corrected solution (femseg.flux_correction) of the species step ``A c = b``
        towards the high-order solution ``c_high``; local array with ghosts."""
        own = self.n_owned
        if self._fct is None:
            self._fct = PetscFct(A, default_petsc_options(self.comm.size, kind="direct"),
                                 prefix=f"modheap_fct_{id(self)}_")
            self._petsc.extend(self._fct.petsc_objects())
            vec = fem.assemble_vector(fem.form(ufl.TestFunction(self.V) * self._dx))
            vec.scatter_reverse(la.InsertMode.add)
            self._m_lumped = vec.array[:own].copy()
        M = self._assembled(ops, "mass")
        B = self._assembled(ops, "old")
        out = fem.Function(self.V)
        self._fct.solve(A, B, M, self._m_lumped, float(self.dt.value), c_old[:own],
                        c_high[:own], b, out.x.petsc_vec)
        out.x.scatter_forward()
        return out.x.array.copy()

    def _limited(self, ops: _Operators, C_high: np.ndarray, S: np.ndarray,
                 W_old: np.ndarray) -> np.ndarray:
        """``C_high`` with every solved species flux-corrected; the eliminated one 1 - sum.

        The limited step is one more lagged-velocity (Picard) step at the high-order state,
        ``A(W_H) c = b`` with W_H = (C_high S^T)_i and b without Newton's known part, whose
        fluxes are corrected towards ``C_high``: with Newton, W = S01 (1 - 2 c*) vanishes at
        c* = 1/2 and the flux sits in the known part of b, a source of either sign that no
        low-order step keeps in bounds, while W_H = S01 (1 - c_H) is the percolation velocity
        itself and b holds only the old level, the feed and the bed. With all alpha = 1 the
        result is C_high up to the Picard residual of C_high (zero at a converged fixed point).
        """
        C = C_high.copy()
        W_high = C_high @ S.T
        solved = self.n - 1 if self.numerics.closure == "eliminate" else self.n
        for i in range(solved):
            A = self._set_operator(ops, W_high[:, i])
            self.data.seg_old.x.array[:] = W_old[:, i]
            C[:, i] = self._limit(ops, A, self._vectors[i], self.C_old[:, i], C_high[:, i])
        if solved < self.n:
            C[:, -1] = 1.0 - C[:, :-1].sum(axis=1)
        return C

    # -- the step -----------------------------------------------------------------------------
    def segregation(self, phase: int) -> np.ndarray:
        """Lambda_ij of the phase (n, n)."""
        return self.Lambda[phase] * self.model.kappa

    def _scheme(self, scheme: str | None) -> str:
        """CN, except backward Euler for the first ``startup_steps`` steps of the run and after
        every phase switch (Rannacher: the groups jump, and CN rings on the stiff transient)."""
        scheme = scheme or self.numerics.scheme
        if scheme == "cn" and self._since_switch() < self.numerics.startup_steps:
            return "euler"
        return scheme

    def _since_switch(self) -> float:
        """Steps taken since the run started or the last phase switch."""
        dt = self.numerics.dt
        if self.propagating:
            if self.flux is None:
                return self.steps
            ts = self.time_scale
            past = [t / ts for t in self.flux.change_times if t / ts <= self.t + 1e-9 * dt]
            last = max(past, default=0.0)
        else:
            local = (self.t + 1e-9 * dt) % self._cycle[-1]
            last = self.t - (local - self._cycle[np.searchsorted(self._cycle, local,
                                                               side="right") - 1])
        return min(self.steps, (self.t - last) / dt + 1e-9)

    # -- the Problem interface (femseg.problem.Problem) ----------------------------------------
    @property
    def system(self) -> LayerProblem:
        """The problem is its own species system (``solve``, levels, ``dt``)."""
        return self

    @property
    def restarted(self) -> bool:
        """The mesh never changes."""
        return False

    def prepare(self, t: float, h: float, scheme: str) -> None:
        """Phase, scheme, kinematics (propagating: at the step midpoint) and erosion data."""
        self.t = t
        self.dt.value = h
        phase = self.phase_of(t)
        scheme = self._scheme(scheme)
        if self.propagating:
            self.set_kinematics(assembly_time(t, h, "cn") * self.time_scale)
        w_plus, w_minus = self._w
        thickness = h * np.abs(w_minus) / self.length
        c_bed = np.zeros((self.x_bottom.size, self.n))
        if np.any(thickness > 0.0):
            c_bed = self.ledger.bed_composition(thickness * self._height_scale(phase))
        self._step_info = {"phase": phase, "scheme": scheme, "dt": h, "w_plus": w_plus,
                           "w_minus": w_minus, "c_bed": c_bed,
                           "inflow": self.comm.allreduce(fem.assemble_scalar(self._inflow_rate),
                                                         op=MPI.SUM)}

    def cancel(self) -> None:
        """Forget a prepared step."""
        self._step_info = {}

    def accept(self, t_new: float, *, final: bool = True) -> None:
        """Book the step in the ledger and the budget, shift the levels."""
        self._advance()
        self.t = t_new
        if self.propagating:
            self.t_phys = t_new * self.time_scale

    def snapshot(self) -> Any:
        """Adaptive steps are not supported (the ledger is append-only)."""
        raise FemsegError("numerics.adaptive", "the modulated heap takes fixed steps",
                          "a fixed numerics.dt")

    def restore(self, snap: Any) -> None:
        """See :meth:`snapshot`."""
        self.snapshot()

    def checkpoint_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Levels (dof-keyed) and clock, budget and ledger length; the ledger itself is written
        to ``ledger_path`` first (append-only: a newer ledger file is truncated on resume)."""
        if self.ledger_path is not None:
            _save_ledger(self.ledger_path, self.ledger, self.comm)
        meta = {"t": self.t, "t_phys": self.t_phys, "steps": self.steps,
                "rows": self.ledger.steps,
                "budget": {k: v.tolist() for k, v in self.budget.items()}}
        return {"C_old": self.C_old, "C_older": self.C_older}, meta

    def resume_domain(self, meta: Mapping[str, Any]) -> None:
        """The mesh is rebuilt identically from the configuration."""

    def load_state(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
        """Levels, clock, budget and ledger from a checkpoint."""
        self.C_old[:], self.C_older[:] = arrays["C_old"], arrays["C_older"]
        self.C[:] = self.C_old
        self.t, self.t_phys, self.steps = meta["t"], meta["t_phys"], meta["steps"]
        self.budget = {k: np.asarray(v, dtype=float) for k, v in meta["budget"].items()}
        self.ledger = _load_ledger(self.ledger_path, self.n, meta["rows"])

    def _height_scale(self, phase: int) -> float:
        """Deposit thickness per unit dimensionless volume per unit x~: delta (mm or delta_0)."""
        return self.delta if self.propagating else 2.0 * self.model.phases[phase].rise

    def solve(self, *, scheme: str | None = None, guess: np.ndarray | None = None) -> int:
        """The prepared step from ``C_old`` (species-system interface); result in ``C``.

        The driver's guess extrapolates the last step; after a step-size jump (a step shortened
        to land on an output time) it is far off, and a fixed number of sweeps would not recover:
        then the step starts from ``C_old``.
        """
        info = self._step_info
        h_prev = self.ledger.rows[-1]["dt"] if self.ledger is not None and self.ledger.rows \
            else None
        if h_prev is not None and not 0.5 <= info["dt"] / h_prev <= 2.0:
            guess = None
        return self._solve(info["phase"], info["scheme"], guess)

    def _load_bed(self, i: int) -> None:
        info = self._step_info
        values = np.zeros(self.n_local)
        values[self._bottom] = info["c_bed"][self._bottom_index, i]
        self.c_bed.x.array[:] = values

    def _solve(self, phase: int, scheme: str, guess: np.ndarray | None) -> int:
        ops = self._operators(phase, scheme)
        S = self.segregation(phase)
        solver, step = ops.solver, ops.step
        C_iter = (self.C_old if guess is None else guess).copy()
        W_old = self.C_old @ S.T
        feed = self.model.fractions
        solved = self.n - 1 if self.numerics.closure == "eliminate" else self.n
        if step is not None:
            if step.prepare():
                species_pc = self.numerics.preconditioner != "base"
                solver.ksp.setOperators(step.lhs.A, step.lhs.A if species_pc else step.lhs.P)
            for i in range(solved):
                step.rhs(self.C_old[:, i], W_old[:, i] if scheme == "cn" else None, None,
                         self._vectors[i])
                self._vectors[i].axpy(feed[i], ops.inflow)
        else:
            solver.assemble_base()
            for i in range(solved):
                d = self.data
                d.c_old.x.array[:] = self.C_old[:, i]
                d.seg_old.x.array[:] = W_old[:, i]
                d.c_in.x.array[:] = feed[i]
                self._load_bed(i)
                solver.assemble_vector(self._vectors[i])
        sweeps = self.numerics.picard_sweeps
        last = sweeps if sweeps is not None else self.numerics.picard_max
        c = fem.Function(self.V)
        C_new = np.empty_like(C_iter)
        newton = self.numerics.linearisation == "newton" and self.n == 2 and solved == 1
        rhs = self._vectors[0].duplicate() if newton else None
        for it in range(1, last + 1):
            W = C_iter @ S.T
            if newton:  # gamma S01 (1 - c) c = gamma S01 [(1 - 2 c*) c + c*^2] + O(c - c*)^2
                c_star = C_iter[:, 0]
                W[:, 0] = S[0, 1] * (1.0 - 2.0 * c_star)
                self._c_star.x.array[:] = c_star
                self._s01.value = S[0, 1]
                with rhs.localForm() as local:
                    local.set(0.0)
                fem_petsc.assemble_vector(rhs, ops.newton)
                rhs.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
                rhs.axpy(1.0, self._vectors[0])
            for i in range(solved):
                c.x.array[:] = C_iter[:, i]
                b_i = rhs if newton else self._vectors[i]
                if step is not None:
                    step.lhs.set_species(W[:, i])
                    self.linear_iterations += solver.solve(c, rhs=b_i, reassemble_matrix=False)
                else:
                    self.data.seg.x.array[:] = W[:, i]
                    self.linear_iterations += solver.solve(c, rhs=b_i)
                C_new[:, i] = c.x.array
                W[:, i + 1:] += np.outer(C_new[:, i] - C_iter[:, i], S[i + 1:, i])
            if solved < self.n:
                C_new[:, -1] = 1.0 - C_new[:, :-1].sum(axis=1)
            change = self.comm.allreduce(
                float(np.abs(C_new[: self.n_owned] - C_iter[: self.n_owned]).max(initial=0.0)),
                op=MPI.MAX)
            if not np.isfinite(change):
                raise FemsegError("numerics", "concentration became non-finite",
                                  "a smaller dt or more cells across the layer")
            C_iter = C_new.copy()
            if sweeps is None and change < self.numerics.picard_tol:
                break
        else:
            if sweeps is None:
                raise FemsegError("numerics.picard_max", f"Picard did not converge (change "
                                  f"{change:.3e})", "a smaller dt or more iterations")
        if self.numerics.limiter == "fct":
            C_iter = self._limited(ops, C_iter, S, W_old)
        if rhs is not None:
            rhs.destroy()
        self.C = C_iter
        self.iterations.append(it)
        return it

    def _advance(self) -> None:
        """Accept the step: ledger, budget, time; shift the levels."""
        info = self._step_info
        dt, phase = info["dt"], info["phase"]
        theta = self._outflow_theta(info["scheme"])
        c_new = self.bottom_values(self.C)
        c_old = self.bottom_values(self.C_old)
        w_plus = info["w_plus"]
        outflow = dt * w_plus[:, None] * (theta * c_new + (1.0 - theta) * c_old)
        inflow = dt * np.abs(info["w_minus"])[:, None] * info["c_bed"]
        scale = self._height_scale(phase)
        length = self.length[:, None]
        self.budget["fed"] += dt * info["inflow"] * self.model.fractions
        self.budget["deposited"] += outflow.sum(axis=0)
        self.budget["eroded"] += inflow.sum(axis=0)
        if not self.propagating:
            ts = self.model.phases[phase].time_scale
            self.t_phys += dt * (ts if ts is not None else 1.0)
        t_new = self.t + dt
        self.ledger.record(t=t_new, dt=dt, phase=phase, t_phys=self.t_phys,
                           deposit=scale * outflow / length, erosion=scale * inflow / length)
        self.steps += 1
        self.C_older[:] = self.C_old
        self.C_old[:] = self.C

    # -- states -------------------------------------------------------------------------------
    def set_state(self, C: np.ndarray) -> None:
        """All levels to ``C``."""
        self.C[:] = C
        self.C_old[:] = C
        self.C_older[:] = C

    def mixed(self) -> np.ndarray:
        """The well-mixed state (the feed fractions everywhere)."""
        return np.tile(self.model.fractions, (self.n_local, 1))

    def steady_state(self, phase: int, *, dt: float = 0.25, max_steps: int = 2000) -> int:
        """Steady layer of ``phase`` (propagating: of q_initial) by backward-Euler pseudo-time.

        Starts from the mixed state; stops when the max change per step < ``steady_tol``.
        The pseudo-time step is ``dt`` residence-time units (scaled by q_ref/q_initial in the
        propagating model's reference time). Returns the number of pseudo-time steps and leaves
        ``C``, ``C_old`` at the steady state.
        """
        if self.propagating:
            dt *= self.q_ref / self.q_initial
        saved = float(self.dt.value)
        self.dt.value = dt
        self.set_state(self.mixed())
        if self.propagating:
            self.set_kinematics(None)
        w_plus, w_minus = self._w
        self._step_info = {"c_bed": np.zeros((self.x_bottom.size, self.n))}
        for k in range(1, max_steps + 1):
            self._solve(phase, "euler", None)
            change = self.comm.allreduce(
                float(np.abs(self.C[: self.n_owned] - self.C_old[: self.n_owned]).max()),
                op=MPI.MAX)
            self.C_old[:] = self.C
            if change < self.numerics.steady_tol:
                break
        else:
            raise FemsegError("numerics.steady_tol", "the steady initial state did not converge "
                              f"in {max_steps} pseudo-time steps (change {change:.2e})",
                              "a larger steady_tol")
        self.dt.value = saved
        self.C_older[:] = self.C
        return k

    def masses(self, C: np.ndarray) -> np.ndarray:
        """int c_i dx over the layer for every species (dimensionless)."""
        out = np.empty(self.n)
        for i in range(self.n):
            self._c_probe.x.array[:] = C[:, i]
            out[i] = self.comm.allreduce(fem.assemble_scalar(self._mass), op=MPI.SUM)
        return out

    def sum_drift(self, C: np.ndarray | None = None) -> float:
        """max |sum_i c_i - 1| (global)."""
        C = self.C if C is None else C
        return self.comm.allreduce(float(np.abs(C[: self.n_owned].sum(1) - 1.0).max()),
                                   op=MPI.MAX)

    def bounds(self, C: np.ndarray | None = None) -> tuple[float, float]:
        """Global (min, max) concentration; ``(-inf, inf)`` if any value is not finite."""
        lo, hi = local_extremes((self.C if C is None else C)[: self.n_owned])
        return self.comm.allreduce(lo, op=MPI.MIN), self.comm.allreduce(hi, op=MPI.MAX)



# -- analysis of the deposit ----------------------------------------------------------------------
def stratified_heap(ledger: DepositLedger, *, rows: int, species: int = 0,
                    h_min: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The heap as an image: concentration of ``species`` at (height, x~) (fig. 4.2b).

    Every node's column is its final deposit stack (erosion removed what it took), sampled at
    ``rows`` heights between ``h_min`` (default: the top of the initial bed, or 0) and the
    highest column top; above a column's top the image is NaN.

    Returns:
        ``(H, x, image)`` with ``image`` of shape ``(rows, len(x))``.
    """
    cols = ledger.columns()
    tops = [float(c[:, 0].sum()) for c in cols]
    lo = h_min if h_min is not None else (ledger.initial[0] if ledger.initial else 0.0)
    H = np.linspace(lo, max(tops), rows + 1)
    H = 0.5 * (H[1:] + H[:-1])
    image = np.full((rows, ledger.x.size), np.nan)
    for a, col in enumerate(cols):
        if col.size == 0:
            continue
        edges = np.concatenate([[0.0], np.cumsum(col[:, 0])])
        k = np.searchsorted(edges, H, side="right") - 1
        inside = (k >= 0) & (k < col.shape[0])
        image[inside, a] = col[k[inside], 1 + species]
    return H, ledger.x, image


def heap_table(H: np.ndarray, image: np.ndarray) -> list[list[float | None]]:
    """Rows ``(H, image row)`` of ``heap.csv``: ``None`` (an empty cell) above a column's top.

    The image is NaN there (:func:`stratified_heap`; uneven tops after the erosion of a
    non-cyclic feed), and the output writer refuses non-finite numbers.
    """
    return [[v if math.isfinite(v) else None for v in row]
            for row in np.column_stack([H, image]).tolist()]


def boundary_position(x: np.ndarray, c_small: np.ndarray, threshold: float) -> float:
    """Where the small-particle fraction of a deposit first falls below ``threshold``.

    Scanning downstream from the first node at or above the threshold, the crossing is
    interpolated linearly; 0 if no node reaches the threshold, x[-1] if none falls below it.
    """
    above = np.flatnonzero(c_small >= threshold)
    if above.size == 0:
        return float(x[0])
    start = above[0]
    below = np.flatnonzero(c_small[start:] < threshold)
    if below.size == 0:
        return float(x[-1])
    j = start + below[0]
    c0, c1 = c_small[j - 1], c_small[j]
    return float(x[j - 1] + (c0 - threshold) / (c0 - c1) * (x[j] - x[j - 1]))


def interpenetration(ledger: DepositLedger, *, period: float, threshold: float = 0.5,
                     species: int = 0) -> dict[str, Any]:
    """Interpenetration length Delta x of every layer pair (one feed cycle, fig. 4.2).

    Definition: the small/large boundary of the material deposited in a step is the position
    x_b where its small-particle fraction first falls below ``threshold`` (scanning
    downstream, :func:`boundary_position`; only nodes that received a deposit in the step
    count). Delta x of a cycle is the range max x_b - min x_b over the cycle's steps: the
    streamwise extent over which the boundary oscillates while one pair of layers is laid down.

    Args:
        ledger: the deposit ledger.
        period: cycle length in the ledger's time ``t`` (phase-local time of the switching
            model, reference time of the propagating model).
        threshold, species: boundary definition.

    Returns:
        ``{"x_b": per-step boundary, "t": step times, "delta_x": per-cycle ranges,
        "x_min", "x_max": per-cycle extremes}`` (lengths in x~).
    """
    t = np.array([r["t"] for r in ledger.rows])
    xb = np.full(t.size, np.nan)
    for k, dep in enumerate(ledger.deposit):
        total = dep.sum(axis=1)
        got = total > 1e-12 * max(float(total.max()), 1e-300)
        if got.sum() >= 2:
            xb[k] = boundary_position(ledger.x[got], dep[got, species] / total[got], threshold)
    cycle = np.floor((t - 1e-9 * period) / period).astype(int)
    n_cycles = int(cycle.max()) + 1 if t.size else 0
    lo, hi = np.full(n_cycles, np.nan), np.full(n_cycles, np.nan)
    for c in range(n_cycles):
        sel = (cycle == c) & np.isfinite(xb)
        if sel.any():
            lo[c], hi[c] = xb[sel].min(), xb[sel].max()
    return {"t": t, "x_b": xb, "x_min": lo, "x_max": hi, "delta_x": hi - lo}


def _column_signal(col: np.ndarray, dh: float, species: int) -> np.ndarray:
    edges = np.concatenate([[0.0], np.cumsum(col[:, 0])])
    H = np.arange(0.5 * dh, edges[-1], dh)
    k = np.clip(np.searchsorted(edges, H, side="right") - 1, 0, col.shape[0] - 1)
    return col[k, 1 + species]


def signal_period(signal: np.ndarray, dh: float, *, min_lag: int = 2) -> float | None:
    """Dominant period of a sampled signal by its autocorrelation (sub-sample refined).

    The mean is removed; among the maxima of the (unbiased, normalised) autocorrelation after
    its first zero crossing and below half the record, the period is the first one within 10 %
    of the highest (multiples of the period are nearly as high), refined by a parabola through
    the three samples around it. None if the signal is constant or shows no repeat.
    """
    s = np.asarray(signal, float) - np.mean(signal)
    if s.size < 8 or np.allclose(s, 0.0):
        return None
    n = s.size
    spec = np.fft.rfft(s, 2 * n)
    acf = np.fft.irfft(spec * np.conj(spec))[:n]
    acf /= acf[0] * (n - np.arange(n)) / n
    half = n // 2
    negative = np.flatnonzero(acf[:half] < 0.0)
    if negative.size == 0:
        return None
    start = max(int(negative[0]), min_lag)
    j = np.arange(start + 1, half - 1)
    peaks = j[(acf[j] >= acf[j - 1]) & (acf[j] >= acf[j + 1]) & (acf[j] > 0.0)]
    if peaks.size == 0:
        return None
    j = int(peaks[np.flatnonzero(acf[peaks] >= 0.9 * acf[peaks].max())[0]])
    y0, y1, y2 = acf[j - 1], acf[j], acf[j + 1]
    curv = y0 - 2.0 * y1 + y2
    shift = 0.5 * (y0 - y2) / curv if curv != 0.0 else 0.0
    return float((j + shift) * dh)


def layer_spacing(ledger: DepositLedger, *, stations: Sequence[float], skip: float = 0.0,
                  species: int = 0) -> dict[str, Any]:
    """Layer-pair spacing Delta H measured from the computed heap (fig. 4.4).

    At each station x~ the final deposit column (above the initial bed and the first ``skip``
    of height) is resampled at the thinnest deposit cell (at most 2e5 samples) and its
    dominant period found by
    :func:`signal_period`. Returns the per-station periods, their mean over the stations that
    show one, and the deposit cell size (the comparison tolerance).
    """
    cols = ledger.columns()
    thick = np.concatenate([c[:, 0] for c in cols if c.size])
    base = ledger.initial[0] if ledger.initial else 0.0
    cells = np.concatenate([d.sum(axis=1) for d in ledger.deposit])
    cell = float(cells[cells > 0].max()) if np.any(cells > 0) else float(thick.max())
    height = max(float(c[:, 0].sum()) for c in cols)
    positive = cells[cells > 1e-12 * cell]
    dh = max(float(positive.min()) if positive.size else cell, height / 200000.0)
    out = {"stations": list(map(float, stations)), "periods": [], "cell": cell}
    for xs in stations:
        a = int(np.argmin(np.abs(ledger.x - xs)))
        signal = _column_signal(cols[a], dh, species)
        keep = np.arange(signal.size) * dh + 0.5 * dh >= base + skip
        out["periods"].append(signal_period(signal[keep], dh))
    found = [p for p in out["periods"] if p is not None]
    out["mean"] = float(np.mean(found)) if found else None
    return out


# -- the scene ------------------------------------------------------------------------------------
def _front_parameters(p: Params, W: float) -> tuple[float, float]:
    """(A, C) of eqs. 4.6-4.7: given, or C = W^2/t_reach and A = C/2 (linearised)."""
    fr = p.front
    if fr.C is not None:
        C = fr.C
        A = fr.A if fr.A is not None else 0.5 * C
    elif fr.A is not None:
        A, C = fr.A, 2.0 * fr.A
    else:
        C = W**2 / fr.t_reach
        A = 0.5 * C
    return A, C


@dataclass(slots=True)
class _Setup:
    """What one layer run needs besides the problem."""

    problem: LayerProblem
    t_end: float
    period: float | None
    switches: list[float]
    snapshots: list[float]
    steady_phase: int
    info: dict[str, Any]


def _refuse_late_snapshots(snapshots: Sequence[float], last: float, allowed: str, *,
                           unit: str = "cycles") -> None:
    """A snapshot after the end of the run is bad input (it would never be written)."""
    for i, s in enumerate(snapshots):
        if s > last * (1.0 + 1e-12):
            raise FemsegError(f"run.snapshots[{i}]", f"{s:g} {unit} is after the end of the run",
                              allowed)


def _setup_switching(p: Params, model: ModulatedModel, comm: MPI.Comm) -> _Setup:
    cycles = p.run.cycles
    _refuse_late_snapshots(p.run.snapshots, cycles, f"<= run.cycles = {cycles} cycles")
    problem = LayerProblem(model, LayerNumerics.from_params(p.numerics), comm=comm)
    period = float(problem._cycle[-1])
    switches = problem.switch_times(cycles)[:-1]
    snapshots = []
    for s_ in p.run.snapshots:
        t = period * s_
        near = [w for w in switches + [0.0, period * cycles] if abs(w - t) < 0.5 * p.numerics.dt]
        snapshots.append(near[0] if near else t)  # on a switch, not a tiny step after it
    return _Setup(problem=problem, t_end=period * cycles, period=period,
                  switches=switches, snapshots=snapshots,
                  steady_phase=len(model.phases) - 1, info={"period_tilde": period})


def _setup_propagating(p: Params, model: ModulatedModel, comm: MPI.Comm) -> _Setup:
    feed, q_init, t_end_phys = build_feed(p, model)
    if isinstance(feed, CyclicFeed):
        _refuse_late_snapshots(p.run.snapshots, t_end_phys / feed.period,
                               f"<= {t_end_phys / feed.period:g} cycles (the end of the feed)")
    else:
        _refuse_late_snapshots(p.run.snapshots, t_end_phys,
                               f"<= {t_end_phys:g} s (the end of the feed)", unit="s")
    deltas = {ph.delta for ph in model.phases if ph.delta is not None}
    delta = p.heap.delta or (deltas.pop() if len(deltas) == 1 else 10.0 * model.d_bar)
    A, C = _front_parameters(p, model.L)
    flux = PropagatingFlux(feed=feed, W=model.L, A=A, C=C, n_cells=p.front.n_cells,
                           t_end=t_end_phys, dt_feed=p.feed.dt, q_initial=q_init)
    rates = [flux.q0] + [flux.feed_rate(t) for t in flux.change_times]
    q_ref = max(rates)
    problem = LayerProblem(model, LayerNumerics.from_params(p.numerics), flux=flux,
                           q_ref=q_ref, delta=delta, diffusion=p.heap.D, q_initial=q_init,
                           comm=comm)
    ts = problem.time_scale
    period = feed.period / ts if isinstance(feed, CyclicFeed) else None
    unit = feed.period if isinstance(feed, CyclicFeed) else 1.0
    switches = sorted({float(t) / ts for t in flux.change_times if 0.0 < t < t_end_phys})
    info = {"A_mm2_s": A, "C_mm2_s": C, "reach_time_s": flux.reach_time, "q_ref_mm2_s": q_ref,
            "q_initial_mm2_s": q_init, "delta_mm": delta, "time_scale_s": ts,
            "Lambda": problem.Lambda[0], "fronts": len(flux.fronts),
            "t_end_s": t_end_phys, "period_tilde": period}
    return _Setup(problem=problem, t_end=t_end_phys / ts, period=period, switches=switches,
                  snapshots=[unit * s / ts for s in p.run.snapshots
                             if unit * s <= t_end_phys * (1.0 + 1e-12)],
                  steady_phase=0, info=info)


def _layer_grid(problem: LayerProblem, C: np.ndarray) -> np.ndarray | None:
    """Species 0 on the structured (nz + 1, nx + 1) node grid, on rank 0."""
    nx, nz = problem.numerics.nx, problem.numerics.nz
    a = problem.numerics.grading
    s_tab = np.linspace(0.0, 1.0, 4 * nz + 1)
    z_tab = -1.0 + s_tab - a * np.sin(2 * np.pi * s_tab) / (2 * np.pi)
    xz = problem.V.tabulate_dof_coordinates()[: problem.n_owned, :2]
    parts = problem.comm.gather((xz, C[: problem.n_owned, 0].copy()), root=0)
    if problem.comm.rank != 0:
        return None
    grid = np.full((nz + 1, nx + 1), np.nan)
    for pts, vals in parts:
        i = np.rint(pts[:, 0] * nx).astype(int)
        j = np.rint(np.interp(pts[:, 1], z_tab, s_tab) * nz).astype(int)
        grid[j, i] = vals
    return grid


def _z_nodes(problem: LayerProblem) -> np.ndarray:
    s_ = np.linspace(0.0, 1.0, problem.numerics.nz + 1)
    a = problem.numerics.grading
    return -1.0 + s_ - a * np.sin(2 * np.pi * s_) / (2 * np.pi)


def _heap_figure(out: OutputDir, H: np.ndarray, x: np.ndarray, image: np.ndarray, *,
                 L: float, unit: str, title: str, name: str) -> None:
    if out.comm.rank != 0:
        return
    fig = new_figure(figsize=(6.4, 3.6))
    ax = fig.add_subplot()
    art = ax.pcolormesh(x * L if unit == "mm" else x, H, image, shading="nearest", cmap="gray",
                        vmin=0.0, vmax=1.0)
    fig.colorbar(art, ax=ax, label="small-particle concentration (light = small)")
    ax.set_xlabel("x (mm)" if unit == "mm" else "x~")
    ax.set_ylabel(f"height ({unit})")
    ax.set_title(title, fontsize=9)
    out.save_figure(name, fig)


def _layer_figure(out: OutputDir, problem: LayerProblem, grid: np.ndarray, label: str) -> None:
    if out.comm.rank != 0:
        return
    fig = new_figure(figsize=(6.0, 2.8))
    ax = fig.add_subplot()
    art = ax.pcolormesh(problem.x_bottom, _z_nodes(problem), grid, shading="gouraud",
                        cmap="gray", vmin=0.0, vmax=1.0)
    fig.colorbar(art, ax=ax, label="c_small")
    ax.set_xlabel("x~")
    ax.set_ylabel("z~")
    ax.set_title(f"flowing layer, {label}", fontsize=9)
    out.save_figure(f"layer/layer_{label}.png", fig)


def _save_ledger(path: Path, ledger: DepositLedger, comm: MPI.Comm) -> None:
    if comm.rank == 0:
        import io

        buf = io.BytesIO()
        np.savez(buf, **ledger.to_arrays())
        atomic_write_bytes(path, buf.getvalue())
    comm.barrier()


def _load_ledger(path: Path, n: int, steps: int) -> DepositLedger:
    with np.load(path) as data:
        return DepositLedger.from_arrays(dict(data), n, steps=steps)


def run(config: Mapping[str, Any], out: OutputDir, *, comm: MPI.Comm, quiet: bool = False,
        resume: bool = False) -> dict[str, Any]:
    """Run the modulated-heap scene and write its outputs into ``out``.

    Args:
        config: validated ``modulated_heap`` parameters (or a raw table, validated here).
        out: the run's output directory.
        comm: communicator of the run.
        quiet: no progress bar.
        resume: continue from the newest checkpoint in ``out/checkpoint`` (same configuration).

    Returns:
        The summary dictionary (also written to ``summary.json``).
    """
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    start = time.perf_counter()
    with SceneRun("modulated_heap", p, out, comm=comm, quiet=quiet, resume=resume,
                  hash_exclude=("outputs", "analysis")) as run_:
        if run_.finished:
            return run_.data
        model = build_model(p)  # set-up: an error here is bad input
        if p.heap.L is None:
            run_.applied_default("heap.L", model.L, how="the heap width W")
        if p.run.model == "wedge":
            parts = build_wedge_problem(p, model, comm=comm)
        else:
            parts = (_setup_switching if p.run.model == "switching" else _setup_propagating)(
                p, model, comm)
        run_.start(model=p.run.model, groups=model.groups,
                   groups_check=check_printed_groups(model),
                   species={"sizes_mm": model.sizes, "fractions": model.fractions})
        if p.run.model == "wedge":
            result = _run_wedge(p, model, parts, out, run_, comm=comm, resume=resume)
        else:
            result = _run_layer(p, model, parts, out, run_, comm=comm, resume=resume)
        checks = result.pop("checks")
        tol = p.numerics.bounds_tol
        bounds = checks.pop("bounds")
        run_.check_bounds(*bounds["value"], allowed=(-tol, 1.0 + tol), hint=bounds["hint"])
        run_.check_sum(checks.pop("sum")["value"], tol=1e-6, hint="numerics.closure = eliminate")
        for name, c in checks.items():
            run_.check(name, value=c["value"], limit=c["limit"], ok=c["ok"], hint=c["hint"])
        run_.complete(run_time_s=time.perf_counter() - start, **result)
    return run_.data


def run_recorded(config: Mapping[str, Any], out: OutputDir, *, comm: MPI.Comm) -> dict[str, Any]:
    """:func:`run` (quiet), but a run that fails its checks returns its recorded summary.

    For scripts that tabulate several runs (demos, benchmarks): the failed run's outputs and
    ``summary.json`` (status ``"failed"``, the failed checks named) are kept by :func:`run`.
    """
    try:
        return run(config, out, comm=comm, quiet=True)
    except RunFailed:
        comm.barrier()
        return json.loads((out.path / "summary.json").read_text())


def _run_layer(p: Params, model: ModulatedModel, setup: _Setup, out: OutputDir, run_, *,
               comm: MPI.Comm, resume: bool) -> dict[str, Any]:
    problem = setup.problem
    ckpt_dir = Path(out.file("checkpoint"))
    ledger_path = ckpt_dir / "ledger.npz"
    state: dict[str, Any] = {"mass0": None, "steady_steps": 0, "sum_drift": 0.0,
                             "c_min": 1.0, "c_max": 0.0}
    policy = run_.checkpoint_policy(every=p.run.checkpoint_every)
    resuming = resume and any(ckpt_dir.glob("step_*.npz"))
    if not resuming:
        if p.run.initial == "steady":
            state["steady_steps"] = problem.steady_state(setup.steady_phase)
        else:
            problem.set_state(problem.mixed())
        bed = None
        if problem.propagating:
            comp = problem.bottom_values(problem.C_old)
            comp = np.clip(comp, 0.0, None)
            bed = (p.run.bed_depth * problem.delta, comp / comp.sum(axis=1, keepdims=True))
        problem.ledger = DepositLedger(problem.x_bottom, model.n, bed=bed)
        state["mass0"] = problem.masses(problem.C_old).tolist()
        lo, hi = problem.bounds(problem.C_old)
        state.update(c_min=lo, c_max=hi)

    problem.ledger_path = ledger_path

    def get_state():
        return {}, dict(state)

    def set_state(arrays, meta):
        state.update({k: meta[k] for k in state})

    outputs = sorted(set(setup.switches) | set(setup.snapshots))
    snaps = {round(t, 9) for t in setup.snapshots}
    layers: dict[str, Any] = {}

    def on_output(k, t, stepper):
        C = problem.C_old
        lo, hi = problem.bounds(C)
        state.update(c_min=min(state["c_min"], lo), c_max=max(state["c_max"], hi),
                     sum_drift=max(state["sum_drift"], problem.sum_drift(C)))
        if round(t, 9) in snaps:
            label = f"t{t:.4g}"
            grid = _layer_grid(problem, C)
            layers[label] = {"t": t, "t_s": problem.t_phys}
            if comm.rank == 0 and p.outputs.profiles:
                out.write_csv(f"layer/layer_{label}.csv", ["z"] + [f"x{i}" for i in
                              range(problem.x_bottom.size)],
                              np.column_stack([_z_nodes(problem), grid]))
            if p.outputs.figures:
                _layer_figure(out, problem, grid, label)
        bar.update(t=f"{t:.3g}", steps=stepper.counters["steps"])
        return False

    def on_step(stepper):
        lo, hi = problem.bounds(problem.C_old)
        state.update(c_min=min(state["c_min"], lo), c_max=max(state["c_max"], hi),
                     sum_drift=max(state["sum_drift"], problem.sum_drift(problem.C_old)))

    control = StepControl(scheme=problem.numerics.scheme, dt=problem.numerics.dt)
    stepper = TimeStepper(problem, control, checkpoint=policy, state_getter=get_state,
                          state_setter=set_state)
    with run_.progress(len(outputs) + 1, label=f"modulated heap ({p.run.model})") as bar:
        stats = stepper.run(setup.t_end, outputs=outputs, on_output=on_output, on_step=on_step,
                            resume=resume)
    C = problem.C_old
    lo, hi = problem.bounds(C)
    state.update(c_min=min(state["c_min"], lo), c_max=max(state["c_max"], hi),
                 sum_drift=max(state["sum_drift"], problem.sum_drift(C)))
    return _report(p, model, setup, out, state, stats, layers)


def _report(p: Params, model: ModulatedModel, setup: _Setup, out: OutputDir,
            state: dict[str, Any], stats: dict[str, Any], layers: dict) -> dict[str, Any]:
    problem = setup.problem
    comm = problem.comm
    ledger = problem.ledger
    b = problem.budget
    held = problem.masses(problem.C_old) - np.asarray(state["mass0"])
    fed = b["fed"]
    residual = held - (fed - b["deposited"] + b["eroded"])
    budget_error = np.abs(residual) / np.maximum(np.abs(fed), 1e-300)
    an = p.analysis
    unit = "mm" if (problem.propagating or model.physical) else model.height_unit
    spacing_expected = (model.spacing() if not problem.propagating else
                        float(sum(ph.q * ph.t for ph in model.phases)) / model.L
                        if p.feed.kind == "phases" else None)
    result: dict[str, Any] = {"setup": setup.info, "steady_steps": state["steady_steps"],
                              "solver": stats, "ledger_steps": ledger.steps}
    skip = an.skip_cycles * (spacing_expected or 0.0)
    if setup.period is not None:
        if problem.t / setup.period - an.skip_cycles >= 3.0 - 1e-9:
            spacing = layer_spacing(ledger, stations=an.stations, skip=skip)
            spacing.update(expected=spacing_expected,
                           difference=None if spacing["mean"] is None or spacing_expected is None
                           else spacing["mean"] - spacing_expected)
        else:
            spacing = {"mean": None, "difference": None, "expected": spacing_expected,
                       "note": "not measured: fewer than 3 cycles after the skipped ones"}
        result["layer_spacing"] = spacing
        pen = interpenetration(ledger, period=setup.period, threshold=an.threshold)
        dx = pen["delta_x"][an.skip_cycles:]
        result["interpenetration"] = {
            "delta_x_tilde": pen["delta_x"].tolist(), "x_min": pen["x_min"].tolist(),
            "x_max": pen["x_max"].tolist(),
            "mean_delta_x_tilde": float(np.nanmean(dx)) if dx.size else None,
            "mean_delta_x_mm": float(np.nanmean(dx)) * model.L if dx.size else None,
            "definition": "range over a cycle of the position where the small fraction of the "
                          f"material deposited in a step first falls below {an.threshold:g}"}
        if comm.rank == 0 and p.outputs.profiles:
            ok = np.isfinite(pen["x_b"])
            out.write_csv("interpenetration.csv", ["t", "x_b"],
                          np.column_stack([pen["t"][ok], pen["x_b"][ok]]))
    H, x, image = stratified_heap(ledger, rows=an.image_rows)
    if comm.rank == 0:
        if p.outputs.profiles:
            out.write_csv("heap.csv", ["H"] + [f"x{i}" for i in range(x.size)],
                          heap_table(H, image))
            import io

            buf = io.BytesIO()
            np.savez(buf, **ledger.to_arrays())
            atomic_write_bytes(out.file("deposits.npz"), buf.getvalue())
        if p.outputs.figures:
            pen_text = ""
            if "interpenetration" in result and result["interpenetration"]["mean_delta_x_tilde"]:
                mean_dx = result["interpenetration"]["mean_delta_x_tilde"]
                pen_text = f", mean Delta x~ = {mean_dx:.3f}"
            _heap_figure(out, H, x, image, L=model.L, unit=unit, name="heap.png",
                         title=f"stratified heap ({p.run.model} model){pen_text}")
    comm.barrier()
    tol = p.numerics.bounds_tol
    spacing_ok = True
    if "layer_spacing" in result and result["layer_spacing"]["difference"] is not None:
        spacing_ok = abs(result["layer_spacing"]["difference"]) <= result["layer_spacing"]["cell"]
    result.update(
        budget={"fed": fed, "deposited": b["deposited"], "eroded": b["eroded"], "held": held,
                "relative_error": budget_error, "worst": float(budget_error.max())},
        concentration={"min": state["c_min"], "max": state["c_max"]},
        sum_drift=state["sum_drift"], layers=layers, height_unit=unit,
        checks={
            "bounds": {"ok": state["c_min"] >= -tol and state["c_max"] <= 1.0 + tol,
                       "value": [state["c_min"], state["c_max"]], "limit": [-tol, 1.0 + tol],
                       "hint": "more cells along x~ (numerics.nx; fig. 4.2's groups need 100 at "
                               "nz = 40) or across the layer (numerics.nz), or a smaller dt; a "
                               "sharp interior small/large boundary (Lambda gamma~ Pe >~ 70) "
                               "undershoots by O(h_x), out of reach of an affordable mesh"},
            "sum": {"ok": state["sum_drift"] <= 1e-6, "value": state["sum_drift"],
                    "limit": 1e-6, "hint": "closure = eliminate, or more Picard sweeps"},
            "budget": {"ok": float(budget_error.max()) <= 1e-8,
                       "value": float(budget_error.max()), "limit": 1e-8,
                       "hint": "a tighter linear solver tolerance"},
            "spacing": {"ok": spacing_ok, "hint": "more cycles, or stations where the layers "
                        "alternate (analysis.stations)",
                        "value": result.get("layer_spacing", {}).get("difference"),
                        "limit": result.get("layer_spacing", {}).get("cell")},
        })
    return result


# -- the wedge (figs. 4.6-4.7): one feed step on a moving mesh of layer and bed ----------------
@dataclass(frozen=True, slots=True, kw_only=True)
class WedgeSetup:
    """The wedge run's physical parameters (mm, s).

    Attributes:
        delta: layer thickness; D: diffusion coefficient in the layer (eq. 5.5 at q1);
        A, C: eqs. 4.6-4.7; alpha_1, alpha_w: the mean angles that give C (eq. 4.6);
        Lambda, Pe: the heap groups of the initial q1 state.
    """

    q1: float
    q2: float
    delta: float
    D: float
    A: float
    C: float
    alpha_1: float
    alpha_w: float
    Lambda: float
    Pe: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-able summary entry."""
        return {"q1_mm2_s": self.q1, "q2_mm2_s": self.q2, "delta_mm": self.delta,
                "D_mm2_s": self.D, "A_mm2_s": self.A, "C_mm2_s": self.C,
                "alpha_1_deg": self.alpha_1, "alpha_w_deg": self.alpha_w,
                "Lambda": self.Lambda, "Pe": self.Pe}


def wedge_setup(p: Params, model: ModulatedModel) -> WedgeSetup:
    """delta (10 d_bar), D (eq. 5.5 at q1), A and C (front section or angles), groups at q1.

    Without ``front.A``/``front.C`` and ``wedge.alpha_w`` the front reaches the end wall at the
    last output time: C = W^2/t_last, A = C/2 (linearised flux-slope relation), and
    tan a_w = tan a_1 + 2 (q2 - q1)/C (eq. 4.6).
    """
    w, h = p.wedge, p.heap
    if w.q1 == w.q2:
        raise FemsegError("wedge.q2", "no feed step", f"a rate other than q1 = {w.q1:g} mm^2/s")
    delta = h.delta or 10.0 * model.d_bar
    gamma_bar = h.k * w.q1 / (2.0 * delta**2)
    D = h.D or groups.diffusion_from_shear(gamma_bar, model.d_bar, C_D=h.C_diffusion)
    W = model.W
    if w.alpha_w is not None:
        from femseg.kinematics.modulated import front_constant

        C = front_constant(w.q1, w.q2, w.alpha_1, w.alpha_w)
        A = p.front.A or 0.5 * C
        alpha_w = w.alpha_w
    else:
        if p.front.A is None and p.front.C is None:
            t_reach = max(w.times) if max(w.times) > 0 else p.front.t_reach
            C = W**2 / t_reach
            A = 0.5 * C
        else:
            A, C = _front_parameters(p, W)
        tan_w = math.tan(math.radians(w.alpha_1)) + 2.0 * (w.q2 - w.q1) / C
        alpha_w = math.degrees(math.atan(tan_w))
    return WedgeSetup(q1=w.q1, q2=w.q2, delta=delta, D=D, A=A, C=C, alpha_1=w.alpha_1,
                      alpha_w=alpha_w, Lambda=model.S_ls * W / delta**2,
                      Pe=groups.peclet_heap(w.q1, delta, D, W))


def steady_heap_state(
    model: ModulatedModel, ws: WedgeSetup, *, n_z: int, comm: MPI.Comm
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """The steady q1 layer by the heap scene's x~-march (:func:`femseg.scenes.heap.march_heap`).

    Returns ``(x~ stations, z~ nodes, c (nz + 1, m, n), deposit (x~ of the march's steps,
    c_bottom there (k, n)))`` on every rank.
    """
    from femseg.kinematics.heap import BoundedHeapKinematics
    from femseg.mixture import Mixture
    from femseg.scenes import heap

    mix = Mixture.discrete(model.sizes, model.fractions, property="size",
                           d0=float(model.sizes.max()))
    hm = heap.HeapModel(mixture=mix, a=model.a, weights=np.ones(model.n),
                        kinematics=BoundedHeapKinematics(k=model.k),
                        Lambda=ws.Lambda * model.kappa, Pe=ws.Pe, groups={})
    numerics = validate({"numerics": {"n_z": n_z, "dx": 1.0 / n_z, "scheme": "cn"}},
                        heap.SCHEMA).numerics
    sol = heap.march_heap(hm, numerics)
    grid = comm.bcast(sol.grid_species if comm.rank == 0 else None, root=0)
    return sol.grid_x, sol.grid_z, grid, (sol.x_bottom, sol.c_bottom)


def _wedge_initial(system, domain, ws: WedgeSetup, state, geometry) -> np.ndarray:
    """Layer: the steady field at (x/W, (z - h0)/delta); bed: the steady deposit c(x/W, -1)."""
    from scipy.interpolate import RegularGridInterpolator

    xs, zs, grid, (x_bottom, c_bottom) = state
    xz = system.V.tabulate_dof_coordinates()[:, :2]
    xt = np.clip(xz[:, 0] / geometry.W, 0.0, 1.0)
    zt = (xz[:, 1] - geometry.h0) / geometry.delta
    C = np.empty((xz.shape[0], system.n))
    in_layer = zt >= -1.0 - 1e-9
    for i in range(system.n):
        f = RegularGridInterpolator((zs, xs), grid[:, :, i], bounds_error=False, fill_value=None)
        C[in_layer, i] = f(np.column_stack([np.clip(zt[in_layer], -1.0, 0.0), xt[in_layer]]))
        C[~in_layer, i] = np.interp(xt[~in_layer], x_bottom, c_bottom[:, i])
    C = np.clip(C, 0.0, None)
    return C / C.sum(axis=1, keepdims=True)


def _wedge_snapshot(problem, kin, out: OutputDir, label: str, t: float, ws: WedgeSetup,
                    p: Params) -> dict[str, Any]:
    """Concentration map over layer and bed, the surface h(x, t) and the measured front."""
    system = problem.system
    comm = system.comm
    owned = system.n_owned
    xz = system.V.tabulate_dof_coordinates()[:owned, :2]
    parts = comm.gather((xz, system.C_old[:owned, 0].copy()), root=0)
    h = kin.surface(problem.domain)
    g = kin.geometry
    h1 = g.h0 + ws.q1 * t / g.W  # the undisturbed q1 heap rises uniformly
    dev = np.abs(h - h1)
    moved = np.flatnonzero(dev > 1e-6 * max(float(dev.max()), 1e-300) + 1e-9)
    front = float(g.x_columns[moved[-1]]) if moved.size else 0.0
    if comm.rank == 0:
        pts = np.concatenate([a for a, _ in parts])
        vals = np.concatenate([b for _, b in parts])
        if p.outputs.profiles:
            out.write_csv(f"wedge/c_small_{label}.csv", ["x", "z", "c_small"],
                          np.column_stack([pts, vals]))
        if p.outputs.figures:
            fig = new_figure(figsize=(7.0, 2.8))
            ax = fig.add_subplot()
            art = ax.tripcolor(pts[:, 0], pts[:, 1], vals, shading="gouraud", cmap="gray",
                               vmin=0.0, vmax=1.0)
            ax.plot(g.x_columns, h, "r-", lw=0.6)
            ax.plot(g.x_columns, h - g.delta, "r--", lw=0.6)
            ax.axvline(min(math.sqrt(ws.C * t), g.W), color="c", lw=0.6, ls=":")
            fig.colorbar(art, ax=ax, label="c_small")
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("z (mm)")
            ax.set_title(f"t = {t:g} s (q {ws.q1:g} -> {ws.q2:g} mm^2/s); dotted: sqrt(C t)",
                         fontsize=9)
            out.save_figure(f"wedge/map_{label}.png", fig)
    return {"t": t, "surface": h.tolist(), "front_measured_mm": front,
            "front_sqrt_Ct_mm": min(math.sqrt(ws.C * t), g.W)}


def _fed_problem_class():
    from femseg.problem import MovingProblem

    class FedProblem(MovingProblem):
        """A MovingProblem whose volume ledger also books a feed entering with a known c_in.

        ``MovingProblem`` books the declared flux of its ``flux_groups`` with the solution's c
        (right for outflow); the wedge's inflow through x = 0 carries the feed composition, so
        its volume per step, dt q(0, t_assembly) f_i (the inflow of the P2 stream function, an
        exact discrete identity), is booked here as a negative outflow ``"feed"``.
        """

        def __init__(self, domain, *, feed, feed_rate, **kwargs) -> None:
            super().__init__(domain, **kwargs)
            self._feed, self._feed_rate = np.asarray(feed, float), feed_rate

        def start_ledger(self):
            ledger = super().start_ledger()
            ledger.outflow["feed"] = np.zeros(self.system.n)
            return ledger

        def accept(self, t_new: float, *, final: bool = True) -> None:
            t, h, scheme = self._pending
            if self.ledger is not None:
                self.ledger.outflow["feed"] -= h * self._feed_rate(
                    assembly_time(t, h, scheme)) * self._feed
            super().accept(t_new, final=final)

    return FedProblem


@dataclass(slots=True)
class WedgeRun:
    """The parts of a wedge run (see :func:`build_wedge_problem`)."""

    problem: Any
    kinematics: Any
    geometry: Any
    setup: WedgeSetup
    flux: PropagatingFlux
    times: list[float]


WEDGE_COUNTERPARTS = {"nx": "nx", "nz": "n_layer", "dt": "dt", "scheme": "scheme"}
"""numerics keys of the layer models and the wedge keys that play their part."""


LAYER_ONLY_NUMERICS = ("startup_steps", "steady_tol", "grading", "preconditioner",
                       "linearisation", "limiter")
"""numerics keys of the layer models that the wedge has no counterpart for."""


def _refuse_layer_numerics(p: Params) -> None:
    """A layer-model key given in a wedge run is an error naming the wedge key to use (or
    saying the wedge has none)."""
    defaulted = set(defaulted_keys(p))
    for key, wedge_key in WEDGE_COUNTERPARTS.items():
        if f"numerics.{key}" not in defaulted:
            raise FemsegError(f"numerics.{key}", "is not read by the wedge model",
                              f"wedge.{wedge_key}")
    for key in LAYER_ONLY_NUMERICS:
        if f"numerics.{key}" not in defaulted:
            raise FemsegError(f"numerics.{key}", "is not read by the wedge model (a layer-model "
                              "setting)", "leave it out of a wedge run")


def build_wedge_problem(p: Params, model: ModulatedModel, *, comm: MPI.Comm) -> WedgeRun:
    """Mesh, flux, kinematics, mesh motion and species system of the wedge (not yet stepped).

    The species start uninitialised; :func:`_run_wedge` sets the steady q1 heap.
    """
    from femseg.kinematics.modulated import WedgeKinematics
    from femseg.meshes.wedge import WedgeGeometry, build_wedge_mesh
    from femseg.species import PicardOptions, SpeciesSystem

    fed_problem = _fed_problem_class()
    w, nm = p.wedge, p.numerics
    ws = wedge_setup(p, model)
    times = sorted(set(w.times))
    t_end = times[-1]
    if t_end <= 0.0:
        raise FemsegError("wedge.times", "the run needs a positive output time", "> 0 s")
    _refuse_layer_numerics(p)
    flux = PropagatingFlux(feed=ConstantFeed(q=ws.q2), W=model.W, A=ws.A, C=ws.C,
                           n_cells=p.front.n_cells, t_end=t_end, q_initial=ws.q1)
    geometry = WedgeGeometry(W=model.W, delta=ws.delta, bed=w.bed_depth * ws.delta, nx=w.nx,
                             n_layer=w.n_layer, n_bed=w.n_bed,
                             bump=None if w.layer_bump == 1.0 else w.layer_bump,
                             bed_ratio=w.bed_ratio)
    domain = build_wedge_mesh(geometry, comm=comm)
    kin = WedgeKinematics(flux.flux, geometry, k=model.k, diffusivity=ws.D,
                          bed_diffusivity=w.bed_diffusion * ws.D, bed_upwind=w.bed_upwind)
    S = model.S_ls * model.kappa  # mm, w_p = gamma_dot sum_j S_ij c_j (eq. 3.6)
    scheme = w.scheme

    def build_system(dom, ale):
        terms = TransportTerms(
            velocity=kin.velocity, shear_rate=kin.shear_rate, normal=kin.normal,
            diffusivity=kin.diffusivity, diffusion="normal", layer_indicator=kin.layer_indicator,
            dx=dom.dx(degree=nm.quadrature_degree),
            ds=dom.ds(degree=max(2, nm.quadrature_degree)),
            inflow=dom.boundary_ids("inlet_layer"), mesh_velocity=ale.velocity, supg="bulk",
            supg_time_term=True)
        return SpeciesSystem(fem.functionspace(dom.mesh, ("Lagrange", 1)), terms, segregation=S,
                             scheme=scheme, dt=fem.Constant(dom.mesh, w.dt), with_inflow=True,
                             picard=PicardOptions(sweeps=nm.picard_sweeps or None,
                                                  tol=nm.picard_tol,
                                                  max_iterations=nm.picard_max),
                             closure=nm.closure, split=True,
                             quadrature_degree=nm.quadrature_degree, prefix="wedge",
                             precondition_with_base=True)

    def move(dom, t_old: float, t_new: float) -> np.ndarray:
        h_old = kin.surface(dom)
        rate = kin.rise_rate(assembly_time(t_old, t_new - t_old, scheme))
        x = dom.mesh.geometry.x[:, :2].copy()
        x[:, 1] = geometry.positions(kin.nodes, h_old + (t_new - t_old) * rate)
        return x

    feed_rate = lambda t: float(flux.flux(np.array([0.0]), t)[0])  # noqa: E731
    problem = fed_problem(domain, kinematics=kin, build_system=build_system, move=move,
                          feed=model.fractions, feed_rate=feed_rate)
    problem.system.inflow[:] = np.tile(model.fractions, (problem.system.n_local, 1))
    return WedgeRun(problem=problem, kinematics=kin, geometry=geometry, setup=ws, flux=flux,
                    times=times)


def _run_wedge(p: Params, model: ModulatedModel, parts: WedgeRun, out: OutputDir, run_, *,
               comm: MPI.Comm, resume: bool) -> dict[str, Any]:
    w, nm = p.wedge, p.numerics
    problem, kin, geometry, ws, flux = (parts.problem, parts.kinematics, parts.geometry,
                                        parts.setup, parts.flux)
    times = parts.times
    t_end = times[-1]
    scheme = w.scheme
    domain = problem.domain
    system = problem.system
    state: dict[str, Any] = {"c_min": 1.0, "c_max": 0.0, "sum_drift": 0.0, "front": []}
    ckpt = Path(out.file("checkpoint"))
    resuming = resume and any(ckpt.glob("step_*.npz"))
    if not resuming:
        initial = steady_heap_state(model, ws, n_z=w.march_nz, comm=comm)
        system.set_state(_wedge_initial(system, domain, ws, initial, geometry))
        problem.start_ledger()
        lo, hi = system.bounds(system.C_old)
        state.update(c_min=lo, c_max=hi)
    snapshots: dict[str, Any] = {}

    def on_step(stepper):
        lo, hi = system.bounds(system.C_old)
        h = kin.surface(problem.domain)
        t = stepper.t
        dev = np.abs(h - (geometry.h0 + ws.q1 * t / geometry.W))
        moved = np.flatnonzero(dev > 1e-6 * max(float(dev.max()), 1e-300) + 1e-9)
        state["front"].append([t, float(geometry.x_columns[moved[-1]]) if moved.size else 0.0])
        state.update(c_min=min(state["c_min"], lo), c_max=max(state["c_max"], hi),
                     sum_drift=max(state["sum_drift"], system.sum_drift(system.C_old)))

    def on_output(k, t, stepper):
        label = f"t{t:g}s"
        snapshots[label] = _wedge_snapshot(problem, kin, out, label, t, ws, p)
        bar.update(t=f"{t:g}", steps=stepper.counters["steps"])
        return False

    policy = run_.checkpoint_policy(every=p.run.checkpoint_every)
    stepper = TimeStepper(problem, StepControl(scheme=scheme, dt=w.dt), checkpoint=policy,
                          state_getter=lambda: ({}, dict(state)),
                          state_setter=lambda arrays, meta: state.update(meta))
    with run_.progress(len(times), label="modulated heap (wedge)") as bar:
        stats = stepper.run(t_end, outputs=times, on_output=on_output, on_step=on_step,
                            resume=resume)
    budget = problem.budget_error()
    ledger = problem.ledger
    front = np.array(state["front"]).reshape(-1, 2)
    if comm.rank == 0 and front.size:
        if p.outputs.profiles:
            out.write_csv("wedge/front.csv", ["t", "x_f_measured", "sqrt_Ct"],
                          np.column_stack([front, np.minimum(np.sqrt(ws.C * front[:, 0]),
                                                             geometry.W)]))
        if p.outputs.figures:
            fig = new_figure(figsize=(5.0, 3.2))
            ax = fig.add_subplot()
            ax.plot(np.sqrt(ws.C * front[:, 0]), front[:, 1], "k.", ms=2,
                    label="surface departs from the q1 heap")
            ax.plot([0, geometry.W], [0, geometry.W], "r-", lw=0.8, label="x_f = sqrt(C t)")
            ax.set_xlabel("sqrt(C t) (mm)")
            ax.set_ylabel("front position (mm)")
            ax.legend(fontsize=7)
            out.save_figure("wedge/front.png", fig)
            fig = new_figure(figsize=(6.0, 3.0))
            ax = fig.add_subplot()
            for label, snap in snapshots.items():
                ax.plot(geometry.x_columns, snap["surface"], label=label)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("surface h (mm)")
            ax.legend(fontsize=7)
            out.save_figure("wedge/surface.png", fig)
    tol = nm.bounds_tol
    inflow = -ledger.outflow["feed"]
    return {
        "wedge": ws.as_dict(), "reach_time_s": flux.reach_time, "solver": stats,
        "mesh": {"cells": domain.num_cells, "nx": w.nx, "n_layer": w.n_layer, "n_bed": w.n_bed,
                 "bed_depth_mm": geometry.bed},
        "snapshots": snapshots,
        "budget": {"initial": ledger.initial, "fed": inflow, "in_domain": problem.volumes(),
                   "relative_error": budget, "worst": float(budget.max()),
                   "fed_expected": float(ws.q2 * t_end) * model.fractions},
        "concentration": {"min": state["c_min"], "max": state["c_max"]},
        "sum_drift": state["sum_drift"],
        "checks": {
            "bounds": {"ok": state["c_min"] >= -tol and state["c_max"] <= 1 + tol,
                       "value": [state["c_min"], state["c_max"]], "limit": [-tol, 1 + tol],
                       "hint": "more cells (wedge.n_layer, wedge.nx) or a smaller wedge.dt"},
            "sum": {"ok": state["sum_drift"] <= 1e-6, "value": state["sum_drift"],
                    "limit": 1e-6, "hint": "closure = eliminate"},
            "budget": {"ok": float(budget.max()) <= 1e-8, "value": float(budget.max()),
                       "limit": 1e-8, "hint": "a tighter linear solver tolerance"},
        },
    }
