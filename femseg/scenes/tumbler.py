"""Transient polydisperse segregation in a half-full rotating tumbler (sec. 3.4, figs. 3.6-3.7).

Domain and kinematics: the lower half of the unit disk (lengths scaled by R, time by 1/omega,
eq. 3.10) with the lens-shaped flowing layer -delta~(x~) < z~ <= 0, delta~ = eps sqrt(1 - x~^2)
(eq. F.3, eps = delta0/R) meshed as its own region (:mod:`femseg.meshes.tumbler`). In the layer
the velocity is the constant-shear field of eq. (F.5); the bed rotates as a solid body (F.1-F.2).

Dimensionless equation (eq. 3.11 re-derived; its printed factor "(1 - eps^2)/(R eps^2)" is the
segregation factor below). With w_p,i = gamma_dot sum_j S_ij c_j (eq. 3.6) and gamma_dot =
omega (R^2/delta0^2 - 1) in the layer (F.1), dividing eq. (3.4) by omega/1 and lengths by R:

    dc_i/dt~ + div~(u~ c_i) + d/dz~(chi gamma~ sum_j (S_ij/R) c_i c_j) = d/dz~(chi D~ dc_i/dz~),
    gamma~ = (1 - eps^2)/eps^2,   D~ = D/(omega R^2),

chi = 1 in the layer and 0 in the bed: segregation and diffusion act only in the layer, the bed
only rotates. Diffusion is normal to the free surface (the seed neglects streamwise diffusion);
``diffusion.direction = "isotropic"`` is available. D follows eq. (5.5),
D = C gamma_bar d_bar^2 with C = 0.1 and the mean layer shear rate gamma_bar = omega
(R^2/delta0^2 - 1) of eq. (F.1), as the seed does (App. F); a constant D may be given instead.
eps defaults to 0.15 (the seed measures delta0 from DEM and does not print it).

Discretisation: continuous P1 concentrations (material crosses the layer bottom), the core's
conservative Galerkin form with SUPG along the bulk velocity only (``supg = "bulk"``, which keeps
sum_i c_i = 1 up to the Picard tolerance), Crank–Nicolson (the seed's scheme) or backward
Euler/BDF2, fixed or adaptive steps (:mod:`femseg.timestepping`).

Species matrices are formed from precomputed maps of the segregation sums
(:mod:`femseg.segregation_operator`; ``numerics.assembly``), which the fixed mesh and kinematics
allow. Defaults (h_layer = 0.0075, h_bed = 0.0125, dt = 0.0075, the step-independent SUPG tau,
one linearly implicit Picard sweep per step) come from the error-vs-time study of BENCHMARKS.md:
for the seed's 20-species case they are more accurate after one rotation than the seed's
settings (h = 0.01, dt = 0.001): RMS error of <a~> 3.75e-4 vs 4.69e-4 against a 0.005:0.01:0.0025
reference, in 80 s instead of 547 s on 2 ranks. One sweep leaves sum_i c_i = 1 to O(dt^2)
(1e-4 after a rotation at the defaults); ``picard_sweeps = 0`` iterates to ``picard_tol``.

Velocity: the discretely divergence-free stream-function field of
:class:`femseg.kinematics.tumbler.TumblerFlow` (constants are transported exactly and every
species' volume is conserved to round-off in the closed domain).

Outputs (``out``): ``summary.json``; per requested rotation ``profiles/line_rot_<k>.csv`` (the
mean property <a~> = sum_i c_i a~_i along the radial line 45 deg below the surface from the
surface midpoint, fig. 3.7, with the species concentrations), ``maps/rot_<k>.png`` (fig. 3.6)
and ``fields/rot_<k>.bp`` (ParaView); ``maps.png`` (every requested rotation and the final
state, one colour scale), ``maps/final.png`` (the final state and its last rotation average),
``profiles.png`` (all profiles, layer bottom marked), ``steady.png`` (the steady-state measures
per rotation); ``rmsd`` against user data points ([[data]] tables) in the bed, as in sec. 3.4.

Steady state (``run.until_steady``): the run continues until the rotation-averaged <a~> changes
by less than ``run.steady_tol`` (relative, per rotation; ``run.steady_measure = "mean"``) and
the last requested rotation is reached, or ``run.max_rotations``; ``"snapshot"`` asks instead
that <a~> at whole rotations stop changing, which the slowly decaying circulation of the
pattern delays by many rotations. The measures, and why, are in
:mod:`femseg.scenes.tumbler_output`.

Checks (the run fails if one fails): concentrations within [-1e-3, 1 + 1e-3] at every step;
every species' volume conserved to :data:`MASS_TOL`; sum_i c_i = 1 within
:func:`sum_tolerance` at every step.

Checkpoints go to ``checkpoint/`` every ``run.checkpoint_every`` steps (rank-independent, see
:mod:`femseg.checkpoint`); ``resume=True`` continues from the newest one.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import ufl
from dolfinx import fem, geometry
from mpi4py import MPI

from femseg import groups
from femseg.config import OUTPUTS, Field, Params, Section, register_schema, validate
from femseg.errors import FemsegError, format_values, require_choice
from femseg.forms.transport import TransportTerms
from femseg.kinematics.tumbler import TUMBLER_EPS_DEFAULT, TumblerFlow, TumblerKinematics
from femseg.meshes.tumbler import build_tumbler_mesh
from femseg.output import FieldWriter, OutputDir, new_figure
from femseg.scenes.base import SceneRun
from femseg.scenes.mixture_input import (
    build_mixture,
    mixture_section,
    segregation_matrix,
    segregation_section,
)
from femseg.scenes.tumbler_output import (
    STEADY_MEASURES,
    SteadyState,
    evaluate_at_points,
    gather_nodal,
    layer_bottom_on_line,
    map_figure,
    profile_figure,
    property_label,
    radial_line,
    rmsd,
    rotation_text,
    steady_figure,
)
from femseg.sizes import Size, register_estimator, species_count, species_key
from femseg.species import PicardOptions, SpeciesIntegrals, SpeciesSystem
from femseg.timestepping import StepControl, TimeStepper

__all__ = [
    "SCHEMA",
    "TumblerModel",
    "TumblerProblem",
    "build_model",
    "evaluate_at_points",
    "layer_bottom_on_line",
    "radial_line",
    "rmsd",
    "rotation_smearing",
    "run",
    "sum_tolerance",
]  # the post-processing names are re-exported from femseg.scenes.tumbler_output

ASSEMBLY_MODES = ("precomputed", "split", "whole")

SCHEMA = Section(
    "tumbler",
    Section(
        "tumbler",
        Field("radius", float, default=75.0, units="mm", lo=0.0, lo_open=True, doc="R"),
        Field("thickness", float, default=15.0, units="mm", lo=0.0, lo_open=True,
              doc="gap T of the quasi-2D tumbler (reported only)"),
        Field("omega", float, default=0.25, units="rad/s", lo=0.0, lo_open=True,
              doc="rotation rate"),
        Field("eps", float, default=TUMBLER_EPS_DEFAULT, lo=0.0, hi=0.5, lo_open=True,
              doc="delta0/R (ignored if delta0 is given)"),
        Field("delta0", float, required=False, units="mm", lo=0.0, lo_open=True,
              doc="maximum layer thickness"),
        doc="geometry and kinematics (App. F)",
    ),
    mixture_section(distribution="uniform", a_max=1.5, d_alpha=0.05, d=2.0, discrete=True,
                    doc="initially well-mixed mixture"),
    segregation_section(allow_extrapolation=True),
    Section(
        "diffusion",
        Field("D", float, required=False, units="mm^2/s", lo=0.0,
              doc="constant D (default: eq. 5.5 with the mean layer shear rate)"),
        Field("C", float, default=0.1, lo=0.0, lo_open=True, doc="constant of eq. 5.5"),
        Field("direction", str, default="normal", choices=("normal", "isotropic")),
    ),
    Section(
        "numerics",
        Field("h_layer", float, default=0.0075, lo=0.001, hi=0.2, doc="cell size in the layer"),
        Field("h_bed", float, default=0.0125, lo=0.001, hi=0.5, doc="cell size in the bed"),
        Field("scheme", str, default="cn", choices=("cn", "euler", "bdf2")),
        Field("dt", float, default=0.0075, lo=0.0, hi=1.0, lo_open=True,
              doc="step in t~ = omega t (initial step if adaptive)"),
        Field("adaptive", bool, default=False, doc="step doubling to meet tol"),
        Field("tol", float, default=1e-3, lo=0.0, lo_open=True,
              doc="target error of the final state, adaptive only"),
        Field("error_norm", str, default="rms", choices=("rms", "max"),
              doc="norm of the adaptive error estimate over dofs and species"),
        Field("supg", str, default="bulk", choices=("bulk", "full", "off")),
        Field("supg_tau", str, default="steady", choices=("steady", "transient"),
              doc="steady: tau without its 2/dt term, so the spatial scheme does not change "
                  "with dt (lets the adaptive step grow)"),
        Field("assembly", str, default="precomputed", choices=ASSEMBLY_MODES,
              doc="species matrices: precomputed segregation map (fastest), split (shared "
                  "operator + segregation term) or whole form (all three agree)"),
        Field("picard_tol", float, default=1e-8, lo=0.0, lo_open=True),
        Field("picard_max", int, default=50, lo=1),
        Field("picard_sweeps", int, default=1, lo=0,
              doc="fixed Picard sweeps per step without a convergence test (1: linearly "
                  "implicit, w_p from the extrapolated state); 0: iterate to picard_tol"),
        Field("closure", str, default="all", choices=("all", "eliminate"),
              doc="solve all n species, or n - 1 with c_n = 1 - sum (exact sum c)"),
        Field("quadrature_degree", int, default=2, lo=1, hi=8),
    ),
    Section(
        "run",
        Field("rotations", list[float], default=[0.0, 0.25, 0.5, 1.0], lo=0.0,
              doc="output times in rotations"),
        Field("until_steady", bool, default=True,
              doc="keep rotating until the steady state is detected (or max_rotations)"),
        Field("max_rotations", float, default=10.0, lo=0.0, lo_open=True),
        Field("steady_tol", float, default=1e-2, lo=0.0, lo_open=True,
              doc="steady when the steady_measure of a rotation is below this"),
        Field("steady_measure", str, default="mean", choices=tuple(STEADY_MEASURES),
              doc="mean: change of the rotation-averaged <a~>; snapshot: change of <a~> "
                  "between whole rotations (see femseg.scenes.tumbler_output)"),
        Field("checkpoint_every", int, default=200, lo=1, doc="steps between checkpoints"),
        Field("line_points", int, default=201, lo=2, hi=100000),
    ),
    Section(
        "data",
        Field("rotation", float, lo=0.0, doc="rotation of the data set"),
        Field("r", list[float], lo=0.0, hi=1.0, doc="r~ along the 45 deg line"),
        Field("value", list[float], doc="<a~> data (e.g. DEM)"),
        many=True,
        doc="data points for the RMSD in the bed (sec. 3.4)",
    ),
    OUTPUTS,
)
register_schema("tumbler", SCHEMA)

TWO_PI = 2.0 * math.pi


# -- model ------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class TumblerModel:
    """The dimensionless tumbler problem (eq. 3.11 as re-derived in the module docstring).

    Attributes:
        kinematics: eqs. (F.1)-(F.5) with eps = delta0/R.
        a: dimensionless species values a~ (the quantity averaged in <a~>).
        fractions: initial (well-mixed) volume fractions.
        segregation: (n, n) dimensionless matrix S_ij/R (w_p~ = gamma~ sum_j S~_ij c_j).
        diffusivity: D~ = D/(omega R^2) in the layer.
        direction: ``"normal"`` (d2/dz~2 only, eq. 3.11) or ``"isotropic"``.
        groups: dimensional inputs and derived groups for the summary.
        quantity: ``"size"`` (a~ = d/d0) or ``"density"`` (rho~ = rho/rho0).
    """

    kinematics: TumblerKinematics
    a: np.ndarray
    fractions: np.ndarray
    segregation: np.ndarray
    diffusivity: float
    direction: str = "normal"
    groups: dict[str, Any]
    quantity: str = "size"

    @property
    def n(self) -> int:
        """Number of species."""
        return int(self.a.size)


def _check_data(p: Params) -> None:
    """Every ``[[data]]`` set is compared at one of ``run.rotations``, with a value per radius
    (otherwise it would be silently left out of the RMSD)."""
    rotations = sorted(set(p.run.rotations))
    for k, entry in enumerate(p.data):
        if len(entry.r) != len(entry.value):
            raise FemsegError(f"data[{k}].value", f"got {len(entry.value)} values for "
                              f"{len(entry.r)} radii data[{k}].r", "one value per radius")
        if not any(abs(entry.rotation - r) < 1e-12 for r in rotations):
            raise FemsegError(f"data[{k}].rotation", f"got {entry.rotation:g}, not an output "
                              "rotation", "one of run.rotations: " + format_values(rotations))


def build_model(config: Mapping[str, Any]) -> TumblerModel:
    """Mixture, segregation matrix and tumbler groups from validated scene parameters.

    Raises:
        FemsegError: naming the scene-file key (e.g. ``tumbler.delta0``, ``mixture.values``).
    """
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    tb, m, s, d = p.tumbler, p.mixture, p.segregation, p.diffusion
    R = tb.radius
    if tb.delta0 is not None:
        if tb.delta0 >= 0.5 * R:
            raise FemsegError("tumbler.delta0", f"got {tb.delta0:g} mm", f"(0, {0.5 * R:g}) mm")
        eps = tb.delta0 / R
    else:
        eps = tb.eps
    kin = TumblerKinematics(eps=eps)
    _check_data(p)
    mix = build_mixture(m)
    if mix.n < 2:
        raise FemsegError("mixture.values" if m.distribution == "discrete" else "mixture.d_alpha",
                          "a single species does not segregate", "two or more species")
    d_max = float(mix.values.max()) if m.property == "size" else m.d
    if eps * R <= d_max:
        key = "tumbler.delta0" if tb.delta0 is not None else "tumbler.radius"
        raise FemsegError(key, f"the flowing layer delta0 = {eps * R:g} mm (R = {R:g} mm) is "
                          f"thinner than the largest particle ({d_max:g} mm)",
                          f"delta0 = eps R > {d_max:g} mm: R > {d_max / eps:g} mm (a bare "
                          "number is mm: write \"0.075 m\" for metres)")
    S = segregation_matrix(s, mix.values, property=m.property, d=m.d)
    d_bar = mix.mean() if m.property == "size" else m.d
    gamma = kin.mean_shear_rate(omega=tb.omega)
    D = groups.diffusion_from_shear(gamma, d_bar, C_D=d.C) if d.D is None else d.D
    D_tilde = D / (tb.omega * R**2)
    info = {
        "eps": eps, "delta0_mm": eps * R, "radius_mm": R, "thickness_mm": tb.thickness,
        "omega_rad_s": tb.omega, "froude": groups.froude_tumbler(tb.omega, R),
        "layer_shear_rate_1_s": gamma, "layer_shear_rate_tilde": kin.layer_shear,
        "mean_diameter_mm": d_bar, "D_mm2_s": D, "D_source": "eq. 5.5" if d.D is None else "input",
        "D_tilde": D_tilde, "segregation_tilde_max": float(np.abs(S).max() / R),
        "layer_peclet": float(kin.layer_shear * np.abs(S).max() / R * eps / max(D_tilde, 1e-300)),
        "layer_bottom_on_line": layer_bottom_on_line(eps),
        "rotation_period_tilde": TWO_PI,
    }
    return TumblerModel(kinematics=kin, a=mix.normalised_values(), fractions=mix.fractions,
                        segregation=S / R, diffusivity=D_tilde, direction=d.direction,
                        groups=info, quantity=m.property)


class TumblerProblem:
    """Mesh, velocity, species system and diagnostics of one tumbler run.

    Args:
        model: the dimensionless problem.
        h_layer, h_bed: cell sizes (units of R).
        scheme: ``"cn"``, ``"euler"`` or ``"bdf2"``.
        dt: initial or fixed step in t~.
        supg: SUPG mode of the core form (``"bulk"`` keeps sum c = 1).
        supg_tau: ``"transient"`` (tau with its 2/dt term) or ``"steady"`` (step-independent).
        assembly: ``"precomputed"`` (segregation matrices from a precomputed linear map, valid
            here because mesh and kinematics are fixed), ``"split"`` or ``"whole"`` (see
            :class:`~femseg.species.SpeciesSystem`).
        picard: Picard options.
        closure: ``"all"`` or ``"eliminate"`` (see :class:`~femseg.species.SpeciesSystem`).
        quadrature_degree: explicit quadrature degree.
        comm: communicator.
    """

    def __init__(self, model: TumblerModel, *, h_layer: float, h_bed: float, scheme: str = "cn",
                 dt: float = 1e-3, supg: str = "bulk", supg_tau: str = "steady",
                 assembly: str = "precomputed", picard: PicardOptions = PicardOptions(),
                 closure: str = "all", quadrature_degree: int = 2,
                 comm: MPI.Comm = MPI.COMM_WORLD) -> None:
        kin = model.kinematics
        require_choice("numerics.assembly", assembly, ASSEMBLY_MODES)
        if h_layer > kin.eps:
            raise FemsegError("numerics.h_layer", f"got {h_layer:g}, thicker than the layer",
                              f"(0, eps = {kin.eps:g}]")
        h_bed = max(h_bed, h_layer)
        self.model = model
        self.domain = build_tumbler_mesh(eps=kin.eps, h_bed=h_bed, h_layer=h_layer, comm=comm)
        msh = self.domain.mesh
        self.mesh = msh
        self.comm = msh.comm
        self.h_bed = h_bed
        self.V = fem.functionspace(msh, ("Lagrange", 1))
        self.flow = TumblerFlow(self.domain, kinematics=kin, diffusivity=model.diffusivity,
                                diffusion=model.direction)
        flow = self.flow
        terms = TransportTerms(
            velocity=flow.velocity, shear_rate=flow.shear_rate, normal=flow.normal,
            diffusivity=flow.diffusivity, diffusion=flow.diffusion,
            layer_indicator=flow.layer_indicator, dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh),
            supg=supg, supg_time_term=supg_tau == "transient",
        )
        self.system = SpeciesSystem(
            self.V, terms, segregation=model.segregation, scheme=scheme,
            dt=fem.Constant(msh, dt), picard=picard, quadrature_degree=quadrature_degree,
            prefix="tumbler", closure=closure, split=assembly != "whole" and supg != "full",
            precompute_segregation=assembly == "precomputed" and supg != "full",
            precondition_with_base=True,  # ILU of the shared operator, built once per dt
        )
        self.integrals = SpeciesIntegrals(self.system, facets={})
        self.mean = fem.Function(self.V, name="mean_a")
        self._tree: geometry.BoundingBoxTree | None = None

    @property
    def psi(self) -> fem.Function:
        """The P2 stream function psi of the velocity (``self.flow.psi``)."""
        return self.flow.psi

    @property
    def velocity(self) -> ufl.core.expr.Expr:
        """The discretely divergence-free velocity curl psi."""
        return self.flow.velocity

    @property
    def dofs(self) -> int:
        """Global number of P1 dofs (per species)."""
        return self.V.dofmap.index_map.size_global

    @property
    def cells(self) -> int:
        """Global number of triangles."""
        return self.mesh.topology.index_map(2).size_global

    def well_mixed(self) -> np.ndarray:
        """The initial state c_i = f_i everywhere, shape ``(n_local_dofs, n)``."""
        return np.tile(self.model.fractions, (self.system.n_local, 1))

    def mean_property(self, C: np.ndarray) -> fem.Function:
        """<a~> = sum_i c_i a~_i / sum_i c_i in ``self.mean`` (returned)."""
        self.mean.x.array[:] = (C @ self.model.a) / C.sum(axis=1)
        return self.mean

    @property
    def limits(self) -> tuple[float, float]:
        """The colour scale of every map: [min a~, max a~] (all small ... all large)."""
        return float(self.model.a.min()), float(self.model.a.max())

    def profile(self, C: np.ndarray, n_points: int) -> tuple[np.ndarray, np.ndarray]:
        """(r, values) of <a~> and each c_i along the 45 deg line (fig. 3.7); values (n_pts, 1+n).

        The line stops h_bed^2/4 short of r = 1 (the polygonal wall lies inside the circle).
        """
        r, points = radial_line(n_points, r_max=1.0 - 0.25 * self.h_bed**2)
        if self._tree is None:
            n_owned = self.mesh.topology.index_map(2).size_local
            self._tree = geometry.bb_tree(self.mesh, 2, entities=np.arange(n_owned, dtype=np.int32))
        columns = [evaluate_at_points(self.mean_property(C), points, tree=self._tree)]
        c = fem.Function(self.V)
        for i in range(self.model.n):
            c.x.array[:] = C[:, i]
            columns.append(evaluate_at_points(c, points, tree=self._tree))
        return r, np.column_stack(columns)


def rotation_smearing(*, h_layer: float, h_bed: float, dt: float, scheme: str = "cn",
                      supg_tau: str = "steady", comm: MPI.Comm = MPI.COMM_WORLD) -> float:
    """Numerical smearing of one rotation: relative L2 change of a steady banded pattern.

    With segregation and diffusion off, any function of the stream function is an exact steady
    solution (the streamlines are closed, with periods of 1.9-3.5 t~ that differ from 2 pi, so a
    general pattern does not return after a rotation). The relative L2 change of
    c = 0.5 + 0.4 tanh((psi + 0.3)/0.08) over t~ = 2 pi is therefore pure cross-streamline
    smearing: the mixing a user could otherwise mistake for physics.
    """
    model = build_model(validate({"mixture": {"distribution": "discrete", "values": [0.5, 1.0]},
                                  "segregation": {"enabled": False}, "diffusion": {"D": 0.0}},
                                 SCHEMA))
    problem = TumblerProblem(model, h_layer=h_layer, h_bed=h_bed, scheme=scheme, dt=dt,
                             supg_tau=supg_tau, picard=PicardOptions(tol=1e-9), comm=comm)
    system = problem.system
    band = fem.Function(problem.V)
    band.interpolate(fem.Expression(0.5 + 0.4 * ufl.tanh((problem.psi + 0.3) / 0.08),
                                    problem.V.element.interpolation_points))
    C0 = np.column_stack([band.x.array, 1.0 - band.x.array])
    system.set_state(C0)
    TimeStepper(system, StepControl(scheme=scheme, dt=dt)).run(TWO_PI)
    diff = fem.Function(problem.V)
    diff.x.array[:] = system.C_old[:, 0] - C0[:, 0]
    num = problem.comm.allreduce(fem.assemble_scalar(fem.form(diff**2 * ufl.dx)), op=MPI.SUM)
    den = problem.comm.allreduce(fem.assemble_scalar(fem.form((band - 0.5) ** 2 * ufl.dx)),
                                 op=MPI.SUM)
    return math.sqrt(num / den)


# -- the scene --------------------------------------------------------------------------------
MASS_TOL = 1e-8
"""Allowed relative change of every species' volume (closed domain; measured <= 2.5e-11)."""

STARTUP = 0.05
"""Steps that start before t~ = STARTUP iterate Picard to ``picard_tol`` even with
``picard_sweeps > 0``. From the well-mixed start w_p switches on at t = 0, and one linearly
implicit sweep, extrapolating w_p from the first levels, sees that jump: sum_i c_i drifted by
3.6e-3 (bidisperse) and 2.3e-3 (20 species) in the first steps at dt~ = 0.0075, against
3.0e-4 and 2.5e-4 with the first 7 steps (t~ < 0.05) iterated and 2e-4 later in the run. Cost:
7 iterated steps of the 838 of a rotation."""


def sum_tolerance(*, picard_sweeps: int, picard_tol: float, dt: float) -> float:
    """Allowed drift max |sum_i c_i - 1| of a run (its ``sum_c`` check).

    Iterated Picard (``picard_sweeps = 0``): sum c = 1 up to the iteration error,
    ``max(1e-6, 100 picard_tol)`` (measured 1.7e-10 at tol 1e-8). A fixed number of sweeps (the
    default one: linearly implicit Crank–Nicolson, w_p from the extrapolated state) keeps every
    species' volume exactly but sum c = 1 only to O(dt^2) by design. With the start-up iterated
    (:data:`STARTUP`) the largest drift of a run, taken over every step, is about 5 dt^2 (3.0e-4
    and 2.5e-4 for the bidisperse and 20-species scenes at dt = 0.0075, in the first rotation,
    when segregation is fastest; it then decays: 4.5e-6 after 10 rotations). The tolerance is
    ``20 dt^2`` (4x that), at most 1e-2; ``dt`` is the largest step taken.
    """
    if picard_sweeps == 0:
        return max(1e-6, 100.0 * picard_tol)
    return min(1e-2, 1e-6 + 20.0 * dt**2)


def estimated_dofs(*, eps: float, h_layer: float, h_bed: float) -> int:
    """P1 dofs of the tumbler mesh before it is built: about 1.15 area / h^2 per region
    (triangles of area sqrt(3) h^2 / 4, half as many vertices), for the resource guard."""
    layer = 0.5 * math.pi * eps
    return int(1.15 * (layer / h_layer**2 + (0.5 * math.pi - layer) / h_bed**2)) + 1


def sizes(p: Params) -> list[Size]:
    """The run's sizes for the resource guard (:mod:`femseg.sizes`), from the inputs alone:
    every species on :func:`estimated_dofs` dofs for ``t~_end / dt`` steps."""
    nm, tb = p.numerics, p.tumbler
    eps = tb.delta0 / tb.radius if tb.delta0 is not None else tb.eps
    t_end = _schedule(p.run)[3]
    return [Size("numerics.h_layer", species_count(p.mixture),
                 estimated_dofs(eps=min(eps, 0.5), h_layer=nm.h_layer,
                                h_bed=max(nm.h_bed, nm.h_layer)),
                 max(1, math.ceil(t_end / nm.dt)), change="increase numerics.h_layer",
                 species=species_key(p.mixture))]


register_estimator("tumbler", sizes)


class _Extremes:
    """Global min/max of c and max |sum c - 1| over every step (local per step, reduced on ask)."""

    def __init__(self, system: SpeciesSystem) -> None:
        self.system = system
        self.lo, self.hi, self.drift = math.inf, -math.inf, 0.0
        self.see(system.C_old, system.C_old.sum(axis=1))

    def see(self, C: np.ndarray, total: np.ndarray) -> None:
        """Take the state ``C`` with row sums ``total`` into account (no communication)."""
        n = self.system.n_owned
        if n:
            own = C[:n]
            self.lo = min(self.lo, float(own.min()))
            self.hi = max(self.hi, float(own.max()))
            self.drift = max(self.drift, float(np.abs(total[:n] - 1.0).max()))

    def reduced(self) -> dict[str, float]:
        """``{"c_min", "c_max", "sum_drift"}`` over all ranks (collective)."""
        comm = self.system.comm
        self.lo = comm.allreduce(self.lo, op=MPI.MIN)
        self.hi = comm.allreduce(self.hi, op=MPI.MAX)
        self.drift = comm.allreduce(self.drift, op=MPI.MAX)
        return {"c_min": self.lo, "c_max": self.hi, "sum_drift": self.drift}


def _schedule(rn: Params) -> tuple[list[float], list[float], list[float], float]:
    """Requested rotations, every full turn up to the end, all output rotations, t~_end."""
    requested = sorted(set(rn.rotations))
    last = max(requested) if requested else 0.0
    t_end = TWO_PI * (max(rn.max_rotations, last) if rn.until_steady else last)
    full_turns = [float(k) for k in range(1, math.floor(t_end / TWO_PI + 1e-9) + 1)]
    return requested, full_turns, sorted(set(requested) | set(full_turns)), t_end


def _title(label: str, rotation: float) -> str:
    return f"{label}, well mixed" if rotation == 0.0 else f"{label} after {rotation_text(rotation)}"


def run(config: Mapping[str, Any], out: OutputDir, *, comm: MPI.Comm, quiet: bool = False,
        resume: bool = False) -> dict[str, Any]:
    """Run the tumbler scene and write its outputs into ``out`` (see the module docstring).

    Args:
        config: validated ``tumbler`` parameters (or a raw table, validated here).
        out: the run's output directory.
        comm: communicator of the run.
        quiet: no progress bar.
        resume: continue from the newest checkpoint in ``out/checkpoint`` (same configuration).

    Returns:
        The summary dictionary (also written to ``summary.json``).

    Raises:
        FemsegError: bad input, before the run starts (naming the key path).
        RunFailed: a check failed (the outputs are kept) or the run itself failed.
    """
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    with SceneRun("tumbler", p, out, comm=comm, quiet=quiet, resume=resume,
                  hash_exclude=("outputs", "data"),
                  requires=("bounds", "sum_c", "volume")) as scene:
        if scene.finished:
            return scene.data
        _rotate(p, out, scene)
    return scene.data


def _rotate(p: Params, out: OutputDir, scene: SceneRun) -> None:
    """The body of :func:`run` inside its :class:`~femseg.scenes.base.SceneRun`."""
    comm = scene.comm
    start = time.perf_counter()
    for size in sizes(p):
        scene.guard_resources(**size.guard_kwargs())
    model = build_model(p)
    nm, rn, outputs = p.numerics, p.run, p.outputs
    requested, full_turns, rotations, t_end = _schedule(rn)
    last = requested[-1] if requested else 0.0
    problem = TumblerProblem(
        model, h_layer=nm.h_layer, h_bed=nm.h_bed, scheme=nm.scheme, dt=nm.dt, supg=nm.supg,
        supg_tau=nm.supg_tau, assembly=nm.assembly,
        picard=PicardOptions(tol=nm.picard_tol, max_iterations=nm.picard_max,
                             sweeps=nm.picard_sweeps or None), closure=nm.closure,
        quadrature_degree=nm.quadrature_degree, comm=comm,
    )
    system, V = problem.system, problem.V
    system.set_state(problem.well_mixed())
    mass0 = problem.integrals.mass(system.C)
    a0 = float(model.fractions @ model.a)
    r_layer = layer_bottom_on_line(model.kinematics.eps)
    label = property_label(model.quantity)
    if p.diffusion.D is None:
        scene.applied_default("diffusion.D", model.groups["D_mm2_s"], how="eq. 5.5")
    scene.start(groups=model.groups,
                species={"n": model.n, "a": model.a, "fractions": model.fractions},
                mesh={"cells": problem.cells, "dofs_per_species": problem.dofs,
                      "dofs_total": problem.dofs * model.n, "h_layer": nm.h_layer,
                      "h_bed": problem.h_bed})

    configured = system.picard
    iterated = replace(configured, sweeps=None)

    def start_up(t: float) -> None:  # the Picard options of the step that starts at t
        system.picard = iterated if t < STARTUP else configured

    start_up(0.0)
    extremes = _Extremes(system)
    steady = SteadyState(V, a0=a0, measure=rn.steady_measure, tol=rn.steady_tol, t=0.0,
                         values=problem.mean_property(system.C_old).x.array.copy())
    profiles: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    panels: dict[float, np.ndarray] = {}
    rmsds: list[dict[str, float]] = []

    def write_map(name: str, items: list[tuple[str, np.ndarray]]) -> None:
        gathered = [gather_nodal(V, values) for _, values in items]
        fig = new_figure()
        if comm.rank == 0:
            fig = map_figure(gathered[0][0], [(title, g[1]) for (title, _), g in
                                              zip(items, gathered, strict=True)],
                             eps=model.kinematics.eps, limits=problem.limits, label=label)
        out.save_figure(name, fig)

    def on_step(stepper: TimeStepper) -> None:  # local work only (~1 % of a step)
        start_up(stepper.t)
        C = system.C_old
        total = C.sum(axis=1)
        extremes.see(C, total)
        steady.step(stepper.t, (C @ model.a) / total)

    def on_output(k: int, t: float, stepper: TimeStepper) -> bool:
        rotation = rotations[k]
        C = system.C_old
        mean = problem.mean_property(C).x.array.copy()
        if rotation in requested:
            r, values = problem.profile(C, rn.line_points)
            profiles[rotation] = (r, values[:, 0])
            panels[rotation] = mean
            if outputs.profiles:
                header = ["r", "mean_a", "in_layer"] + [f"c{i}" for i in range(model.n)]
                out.write_csv(f"profiles/line_rot_{rotation:g}.csv", header,
                              np.column_stack([r, values[:, 0], r < r_layer, values[:, 1:]]))
            for entry in p.data:
                if abs(entry.rotation - rotation) < 1e-12:
                    rmsds.append({"rotation": rotation, "rmsd_bed": rmsd(
                        r, values[:, 0], entry.r, entry.value, r_min=r_layer)})
            if outputs.figures:
                write_map(f"maps/rot_{rotation:g}.png", [(_title(label, rotation), mean)])
            if outputs.fields:
                problem.mean_property(C)
                with FieldWriter(comm, out.file(f"fields/rot_{rotation:g}.bp"), [problem.mean],
                                 moving_mesh=False) as writer:
                    writer.write(t)
        stop = False
        if rotation in full_turns:
            steady.end_rotation(rotation, mean)
            stop = rn.until_steady and steady.steady_rotation is not None and rotation >= last
        scene.flush(progress={"rotation": rotation, **stepper.counters})
        bar.update(rotation=f"{rotation:g}")
        return stop

    def get_state():
        arrays = {**steady.arrays(), **{f"panel_{r:g}": v for r, v in panels.items()}}
        meta = {"steady": steady.meta(), "extremes": extremes.reduced(), "rmsd": rmsds,
                "panels": list(panels), "profiles": {f"{r:g}": [a.tolist(), b.tolist()]
                                                     for r, (a, b) in profiles.items()}}
        return arrays, meta

    def set_state(arrays, meta):
        start_up(stepper.t)
        steady.restore(arrays, meta["steady"], t=stepper.t,
                       values=problem.mean_property(system.C_old).x.array.copy())
        ex = meta["extremes"]
        extremes.lo, extremes.hi, extremes.drift = ex["c_min"], ex["c_max"], ex["sum_drift"]
        rmsds[:] = meta["rmsd"]
        panels.update({r: arrays[f"panel_{r:g}"] for r in meta["panels"]})
        profiles.update({float(r): (np.array(a), np.array(b))
                         for r, (a, b) in meta["profiles"].items()})

    control = StepControl(scheme=nm.scheme, dt=nm.dt, adaptive=nm.adaptive, tol=nm.tol,
                          norm=nm.error_norm)
    stepper = TimeStepper(system, control,
                          checkpoint=scene.checkpoint_policy(every=rn.checkpoint_every),
                          state_getter=get_state, state_setter=set_state)
    with scene.progress(len(rotations), label="tumbler") as bar:
        stats = stepper.run(t_end, outputs=[TWO_PI * r for r in rotations],
                            on_output=on_output, on_step=on_step, resume=scene.resume)
    mass = problem.integrals.mass(system.C_old)
    relative = np.abs(mass - mass0) / np.abs(mass0)
    ranges = extremes.reduced()
    t_rot = stats["t"] / TWO_PI
    if outputs.figures:
        final = problem.mean_property(system.C_old).x.array.copy()
        items = [(_title(label, r), v) for r, v in sorted(panels.items())]
        if t_rot not in panels:
            items.append((_title(label, t_rot) + " (final)", final))
        write_map("maps.png", items)
        finals = [(_title(label, t_rot) + " (final)", final)]
        if steady.rotations:
            finals.append((f"{label} averaged over rotation {steady.rotations[-1]['rotation']:g}",
                           steady.mean))
        write_map("maps/final.png", finals)
        if profiles:
            out.save_figure("profiles.png", profile_figure(
                dict(sorted(profiles.items())), r_layer=r_layer, data=p.data, label=label))
        if steady.rotations:
            out.save_figure("steady.png", steady_figure(
                steady.rotations, tol=rn.steady_tol, measure=rn.steady_measure,
                steady_rotation=steady.steady_rotation))
    scene.check_bounds(ranges["c_min"], ranges["c_max"],
                       hint="refine numerics.h_layer / numerics.h_bed or reduce numerics.dt")
    scene.check_sum(ranges["sum_drift"], tol=sum_tolerance(
        picard_sweeps=nm.picard_sweeps, picard_tol=nm.picard_tol,
        dt=stats["dt_used_max"] if stats["steps"] else nm.dt),
        hint="reduce numerics.dt, or iterate Picard (numerics.picard_sweeps = 0)")
    scene.check("volume", value=float(relative.max()), limit=MASS_TOL,
                hint="a species' volume changed in the closed tumbler: report this as a bug")
    scene.complete(
        resumed=stats["resumed_from"] is not None,
        run_time_s=time.perf_counter() - start,
        time={"t_end": stats["t"], "rotations": t_rot},
        solver={"scheme": nm.scheme, "adaptive": nm.adaptive, "dt": nm.dt, **stats},
        conservation={"relative_mass_error": relative, "worst": float(relative.max())},
        concentration={"min": ranges["c_min"], "max": ranges["c_max"]},
        sum_drift=ranges["sum_drift"],
        steady=steady.summary(),
        profiles_rotations=[f"{r:g}" for r in sorted(profiles)],
        rmsd=rmsds,
        layer_bottom_on_line=r_layer,
    )
