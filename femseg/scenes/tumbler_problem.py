"""The rotating-tumbler problem of sec. 3.4 (figs. 3.6-3.7): the ``tumbler`` scene-file schema,
the dimensionless model and its discretisation, run by :mod:`femseg.scenes.tumbler`.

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
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
from collections.abc import Mapping
from dataclasses import dataclass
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
from femseg.scenes.mixture_input import (
    build_mixture,
    mixture_section,
    segregation_matrix,
    segregation_section,
)
from femseg.scenes.tumbler_output import (
    STEADY_MEASURES, evaluate_at_points, layer_bottom_on_line, radial_line,
)
from femseg.species import PicardOptions, SpeciesIntegrals, SpeciesSystem
from femseg.timestepping import StepControl, TimeStepper

__all__ = [
    "ASSEMBLY_MODES",
    "SCHEMA",
    "TWO_PI",
    "TumblerModel",
    "TumblerProblem",
    "build_model",
    "rotation_smearing",
]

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
