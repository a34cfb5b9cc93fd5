"""Steady segregating chute flow of a discrete size mixture, chapter 2 (scene kind ``"chute"``).

The layer ``0 <= x~ <= x_end``, ``0 <= z~ <= 1`` (``x~ = x/L``, ``z~ = z/delta``, eq. 2.8) carries a
fully developed velocity profile (linear, relaxed Bagnold eq. 2.20, or exponential with basal slip
eq. 2.22; ``w~ = 0``) and the species obey eq. (2.14) with ``kappa_ij = S_ij/S_ls``,
``Pe = 2 q S_ls/(delta D)`` and ``L = delta^2/S_ls`` (eq. 2.13), S from eq. (2.4)/(3.3). The free
surface and the chute bottom carry zero total flux (eq. 2.15), so the streamwise flux
``int u~ c_i dz~`` of every species is constant in x~.

Inlets: ``"mixed"`` (the mixture's volume fractions at every depth), ``"inverted"`` (small on top,
large at the bottom, eq. 2.21, three species) or ``"table"`` (``[[inlet.species]]`` values at the
depths ``inlet.z``, linearly interpolated). Paths: ``"march"`` (x~-marching on a 1-D mesh,
:func:`femseg.scenes.layer.march_layer`), ``"2d"`` (:func:`~femseg.scenes.layer.solve_layer_2d`)
or ``"both"`` (and their max difference on the 2-D nodes).

Outputs in the run directory: ``summary.json`` and ``field.npz`` (structured ``x``, ``z``,
``c[x, z, species]``), the rest by :mod:`femseg.scenes.chute_output`.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
import time
from typing import Any

import numpy as np
from mpi4py import MPI

from femseg import groups
from femseg.config import OUTPUTS, Field, Params, Section, register_schema
from femseg.errors import FemsegError, format_values
from femseg.kinematics.chute import ChuteProfile, make_chute_profile
from femseg.output import OutputDir
from femseg.marching import SCHEMES
from femseg.progress import Progress
from femseg.scenes.base import SceneRun
from femseg.scenes.chute_output import (  # sweep_figure: the hook femseg.run calls
    diagnostics, path_difference, profile_stations, sweep_figure, write_fields, write_figures,
    write_profiles,
)
from femseg.scenes.layer import (
    COUPLINGS, LayerKinematics, LayerSolution, march_layer, solve_layer_2d,
)
from femseg.segregation import SizeSegregation
from femseg.sizes import ADAPTIVE_STEPS, Size, register_estimator
from femseg.species import PicardOptions

__all__ = [
    "INVERTED_LEVELS",
    "SCHEMA",
    "ChuteCase",
    "inverted_inlet",
    "make_case",
    "run",
    "solve",
    "sweep_figure",
]

INVERTED_LEVELS = (0.577, 0.817)
"""Interfaces of the "inverted" inlet, eq. (2.21): large below 0.577, medium up to 0.817, small
above, so the three species enter with about equal streamwise flux for the linear profile."""

FIG24_STATIONS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)

SCHEMA = Section(
    "chute",
    Section(
        "mixture",
        Field("sizes", list[float], default=[2.0, 3.2, 5.0], units="mm", lo=0.0, lo_open=True,
              doc="species diameters"),
        Field("fractions", list[float], required=False, lo=0.0, hi=1.0,
              doc="volume fractions of the mixed inlet (default equal)"),
        Field("B", float, default=0.26, lo=0.0, lo_open=True, doc="eq. (3.3) constant"),
        doc="discrete size mixture, S = B min(a_i, a_j) ln(a_i/a_j) (eq. 3.3)",
    ),
    Section(
        "flow",
        Field("q", float, default=3400.0, units="mm^2/s", lo=0.0, lo_open=True,
              doc="2-D feed rate"),
        Field("delta", float, default=22.0, units="mm", lo=0.0, lo_open=True,
              doc="flowing layer thickness"),
        Field("D", float, default=5.1, units="mm^2/s", lo=0.0, lo_open=True,
              doc="diffusion coefficient"),
        Field("Pe", float, required=False, lo=0.0, lo_open=True,
              doc="override Pe = 2 q S_ls/(delta D)"),
        Field("kappa_lm", float, required=False, lo=0.0,
              doc="override kappa_lm (three species, dimensionless mode)"),
        Field("kappa_ms", float, required=False, lo=0.0,
              doc="override kappa_ms (three species, dimensionless mode)"),
        doc="flow parameters, eq. (2.13)",
    ),
    Section(
        "profile",
        Field("kind", str, default="bagnold", choices=("linear", "bagnold", "exponential")),
        Field("beta", float, default=1.37, lo=1.0, doc="relaxed Bagnold exponent, eq. (2.20)"),
        Field("k", float, required=False, lo=0.0, lo_open=True, doc="exponential, eq. (2.22)"),
        Field("slip", float, required=False, lo=0.0, hi=1.0, lo_open=True, hi_open=True,
              doc="exponential: basal slip fraction u(0)/u(delta)"),
        doc="streamwise velocity profile u~(z~)",
    ),
    Section(
        "inlet",
        Field("kind", str, default="mixed", choices=("mixed", "inverted", "table")),
        Field("z", list[float], required=False, lo=0.0, hi=1.0, doc="table depths z~"),
        Section("species", Field("c", list[float], lo=0.0, hi=1.0), many=True,
                doc="table: one [[inlet.species]] per species (size order of mixture.sizes)"),
        doc="inlet concentration at x~ = 0",
    ),
    Section(
        "domain",
        Field("x_end", float, default=1.0, lo=0.0, lo_open=True, doc="domain length x/L"),
        Field("stations", list[float], default=list(FIG24_STATIONS), lo=0.0,
              doc="x/L of the recorded profiles"),
    ),
    Section(
        "numerics",
        Field("path", str, default="march", choices=("march", "2d", "both")),
        Field("n_cells", int, default=200, lo=2, doc="march: cells across the layer"),
        Field("scheme", str, default="esdirk4", choices=SCHEMES,
              doc="march: x~ integrator (esdirk4: adaptive, 4th order, L-stable; euler and cn: "
                  "fixed dx)"),
        Field("tol", float, default=1e-4, lo=0.0, lo_open=True,
              doc="march, esdirk4: largest local x~ error of a step (max norm)"),
        Field("dx", float, required=False, lo=0.0, lo_open=True,
              doc="march: the x~ step of euler/cn; the largest step of esdirk4"),
        Field("coupling", str, default="auto", choices=COUPLINGS,
              doc="march: species coupling of a stage (Newton, Picard, or by species count)"),
        Field("nx", int, default=100, lo=2, doc="2-D: cells along x~"),
        Field("nz", int, default=50, lo=2, doc="2-D: cells across the layer"),
        Field("supg", str, default="bulk", choices=("bulk", "full"),
              doc="2-D: SUPG along the bulk velocity or each species' velocity (the march is "
                  "Galerkin across the layer, its bounds checked)"),
        Field("picard_tol", float, default=1e-10, lo=0.0, lo_open=True,
              doc="nonlinear tolerance (max change of c): 2-D Picard, march stages"),
        Field("picard_max", int, default=200, lo=1),
        Field("relaxation", float, default=1.0, lo=0.0, hi=1.0, lo_open=True,
              doc="2-D Picard under-relaxation"),
        doc="discretisation",
    ),
    OUTPUTS,
)
register_schema("chute", SCHEMA)


# -- the case ----------------------------------------------------------------------------------

class ChuteCase:
    """A validated chute case: species, groups, kinematics and the inlet.

    Attributes:
        params: the validated scene parameters.
        sizes: species diameters (mm), in input order.
        kappa: the scaled matrix kappa_ij (eq. 2.13/2.14).
        S: the segregation lengths (mm, eq. 3.3); None when kappa is given directly.
        Pe: Peclet number. L: segregation length delta^2/S_ls (mm) or None.
        profile: the velocity profile. fractions: mixed-inlet volume fractions.
        inlet: ``inlet(z) -> (n, len(z))``, the inlet concentrations at x~ = 0.
        large, medium, small: species indices (medium None unless three species).

    Raises:
        FemsegError: naming the offending key (``mixture.sizes``, ``inlet.species``, ...).
    """

    def __init__(self, params: Params) -> None:
        self.params = params
        mix, flow = params.mixture, params.flow
        self.sizes = np.asarray(mix.sizes, dtype=float)
        n = self.sizes.size
        if n < 2:
            raise FemsegError("mixture.sizes", f"got {n} species", "at least two species")
        order = np.argsort(self.sizes)
        self.small, self.large = int(order[0]), int(order[-1])
        d_max = float(self.sizes[self.large])
        if flow.delta <= d_max:
            raise FemsegError("flow.delta", f"got {flow.delta:g} mm: a flowing layer thinner than "
                              f"its largest particle ({d_max:g} mm)",
                              f"({d_max:g}, inf) mm (a bare number is mm: write \"0.022 m\" "
                              "for metres)")
        self.medium = int(order[1]) if n == 3 else None
        self.S = SizeSegregation(B=mix.B).matrix(self.sizes, field="mixture.sizes")
        self.kappa = groups.kappa(self.S)
        S_ls = float(self.S[self.large, self.small])
        self.L = groups.segregation_length(flow.delta, S_ls)
        self.Pe = flow.Pe if flow.Pe is not None else groups.peclet_chute(
            flow.q, S_ls, flow.delta, flow.D)
        if flow.kappa_lm is not None or flow.kappa_ms is not None:
            self._override_kappa(flow)
        self.profile = _profile(params.profile)
        self.fractions = self._fractions(mix.fractions)
        self.inlet = self._inlet(params.inlet)
        profile_stations(params)  # checked in set-up, before any mesh

    def _override_kappa(self, flow: Params) -> None:
        if self.medium is None or flow.kappa_lm is None or flow.kappa_ms is None:
            raise FemsegError("flow.kappa_lm", "kappa_lm and kappa_ms need each other and three "
                              "species", "both keys with three mixture.sizes")
        l, m, s = self.large, self.medium, self.small
        k = np.zeros((3, 3))
        k[l, s], k[l, m], k[m, s] = 1.0, flow.kappa_lm, flow.kappa_ms
        self.kappa = k - k.T
        self.S = None
        self.L = None

    def _fractions(self, fractions: tuple[float, ...] | None) -> np.ndarray:
        n = self.sizes.size
        if fractions is None:
            return np.full(n, 1.0 / n)
        f = np.asarray(fractions, dtype=float)
        if f.size != n or abs(f.sum() - 1.0) > 1e-9:
            raise FemsegError("mixture.fractions", f"got {format_values(f)}",
                              f"{n} values summing to 1 (one per mixture.sizes entry)")
        return f

    def _inlet(self, inlet: Params):
        n = self.sizes.size
        if inlet.kind == "mixed":
            f = self.fractions
            return lambda z: np.tile(f[:, None], (1, np.size(z)))
        if inlet.kind == "inverted":
            if self.medium is None:
                raise FemsegError("inlet.kind", "the inverted inlet (eq. 2.21) is defined for "
                                  "three species", "mixed or table for other mixtures")
            return lambda z: inverted_inlet(z, large=self.large, medium=self.medium,
                                            small=self.small)
        if inlet.z is None or len(inlet.species) != n:
            raise FemsegError("inlet.species", f"a table inlet needs inlet.z and {n} "
                              "[[inlet.species]] tables", f"{n} tables, one per species")
        z = np.asarray(inlet.z, dtype=float)
        if z.size < 2 or np.any(np.diff(z) <= 0):
            raise FemsegError("inlet.z", "depths must increase", "increasing z~ in [0, 1]")
        table = np.array([np.asarray(sp.c, dtype=float) for sp in inlet.species])
        if table.shape[1] != z.size:
            raise FemsegError("inlet.species", f"{table.shape[1]} values per species for "
                              f"{z.size} depths", "one value per inlet.z entry")
        if np.abs(table.sum(axis=0) - 1.0).max() > 1e-6:
            raise FemsegError("inlet.species", "concentrations do not sum to 1 at every depth",
                              "sum_i c_i = 1")
        return lambda zq: np.array([np.interp(zq, z, row) for row in table])

    @property
    def kinematics(self) -> LayerKinematics:
        """``u~(z~)`` of the profile (``w~ = 0``, fully developed); the forms take its P1
        interpolant and the shear rate as that interpolant's derivative (exact cell means)."""
        return LayerKinematics(u=self.profile.streamwise)

    def groups_summary(self) -> dict[str, Any]:
        """Dimensionless groups and lengths for ``summary.json``."""
        return {"Pe": self.Pe, "kappa": self.kappa, "S_mm": self.S, "L_mm": self.L,
                "profile_slip_fraction": self.profile.slip_fraction,
                "profile_mean_shear": self.profile.mean_shear}


def _profile(p: Params) -> ChuteProfile:
    for key in ("k", "slip"):
        if p[key] is not None and p.kind != "exponential":
            raise FemsegError(f"profile.{key}", f"only applies to kind = 'exponential', not "
                              f"{p.kind!r}", "profile.kind = 'exponential', or no profile."
                              f"{key}")
    if p.kind == "bagnold":
        return make_chute_profile("bagnold", beta=p.beta)
    if p.kind == "exponential":
        if p.k is not None and p.slip is not None:
            raise FemsegError("profile.slip", "give either profile.k or profile.slip", "one")
        if p.slip is not None:
            return make_chute_profile("exponential", slip=p.slip)
        return make_chute_profile("exponential", k=2.3 if p.k is None else p.k)
    return make_chute_profile("linear")


def inverted_inlet(z: np.ndarray, *, large: int, medium: int, small: int) -> np.ndarray:
    """The "inverted" inlet of eq. (2.21): small on top, medium between, large at the bottom."""
    z = np.asarray(z, dtype=float)
    lo, hi = INVERTED_LEVELS
    c = np.zeros((3, z.size))
    c[small] = z >= hi
    c[medium] = (z >= lo) & (z < hi)
    c[large] = z < lo
    return c


def make_case(params: Params) -> ChuteCase:
    """Build the :class:`ChuteCase` of validated parameters (raises FemsegError on bad input)."""
    return ChuteCase(params)


# -- solving -----------------------------------------------------------------------------------

def solve(case: ChuteCase, *, comm: MPI.Comm = MPI.COMM_WORLD,
          progress: Progress | None = None) -> dict[str, LayerSolution]:
    """Run the numerics path(s) of ``case``; returns ``{"march": ..., "2d": ...}`` as requested.

    ``progress`` (1000 units over x~ of the march) is updated after every accepted step.

    Raises:
        FemsegError: naming the setting to change when a path fails or leaves [0, 1].
    """
    num, x_end = case.params.numerics, case.params.domain.x_end
    picard = PicardOptions(tol=num.picard_tol, max_iterations=num.picard_max,
                           relaxation=num.relaxation)
    common = dict(segregation=case.kappa, peclet=case.Pe, inlet=case.inlet,
                  x_range=(0.0, x_end), picard=picard)
    out: dict[str, LayerSolution] = {}
    if num["path"] == "march" and num.supg == "full":
        raise FemsegError("numerics.supg", "'full' SUPG is a 2-D option: the march is Galerkin "
                          "across the layer and refuses results outside [0, 1]",
                          "'bulk' with path = 'march', or path = '2d' / 'both'")
    done = [0]

    def on_step(step) -> None:
        if progress is not None:
            units = round(1000 * step.x_new / x_end)
            progress.update(units - done[0], x=f"{step.x_new:.3f}", its=step.iterations)
            done[0] = units

    if num["path"] in ("march", "both"):
        out["march"] = march_layer(case.kinematics, n_cells=num.n_cells, scheme=num.scheme,
                                   tol=num.tol, dx=num.dx, coupling=num.coupling,
                                   stations=profile_stations(case.params), record_steps=True,
                                   on_step=on_step, **common)
    if num["path"] in ("2d", "both"):
        guess = out.get("march", "mixed")
        out["2d"] = solve_layer_2d(case.kinematics, nx=num.nx, nz=num.nz, guess=guess,
                                   supg=num.supg, comm=comm, **common)
    return out


def sizes(p: Params) -> list[Size]:
    """The run's sizes for the resource guard (:mod:`femseg.sizes`), before allocating.

    The march keeps every accepted step's profile (at least one per fixed step ``1/dx``; 200 is
    taken for the adaptive march); the 2-D path solves ``(nx + 1)(nz + 1)`` dofs per species.
    """
    numerics, n_species = p.numerics, len(p.mixture.sizes)
    out = []
    if numerics["path"] in ("march", "both"):
        dx = numerics["dx"]
        stored = math.ceil(1.0 / dx) if dx else ADAPTIVE_STEPS
        out.append(Size("numerics.n_cells", n_species, numerics["n_cells"] + 1, stored, stored))
    if numerics["path"] in ("2d", "both"):
        out.append(Size("numerics.nx", n_species, (numerics["nx"] + 1) * (numerics["nz"] + 1)))
    return out


register_estimator("chute", sizes)


def run(config: Params, out: OutputDir, *, comm: MPI.Comm = MPI.COMM_WORLD, quiet: bool = False,
        resume: bool = False) -> dict:
    """Run one chute scene and write its outputs (:class:`~femseg.scenes.base.SceneRun`).

    Checks: concentrations within [-1e-3, 1 + 1e-3] on every path (the solvers refuse worse
    already, naming the setting), sum-c drift <= 1e-8, streamwise-flux budget <= 1e-8.
    ``resume`` returns the summary of a completed earlier run in ``out`` without recomputing (a
    steady chute has no intermediate state worth resuming).
    """
    with SceneRun("chute", config, out, comm=comm, quiet=quiet, resume=resume) as run:
        if run.finished:
            return run.data
        case = make_case(config)
        for size in sizes(config):
            run.guard_resources(**size.guard_kwargs())
        start = time.perf_counter()
        run.start(groups=case.groups_summary(), species={
            "sizes_mm": case.sizes, "large": case.large, "medium": case.medium,
            "small": case.small, "inlet": config.inlet.kind})
        with run.progress(1000, label="chute march") as bar:  # a 500-species march: minutes
            sols = solve(case, comm=comm, progress=bar)
        main = sols.get("march", sols.get("2d"))
        run.summary.set(path=config.numerics["path"],
                        paths={k: diagnostics(v) for k, v in sols.items()}, **diagnostics(main))
        if len(sols) == 2:
            run.summary.set(march_vs_2d=path_difference(sols))
        outputs = config.outputs
        if outputs.profiles:
            write_profiles(out, case, main)
        if outputs.fields:
            if comm.rank == 0:
                np.savez(out.file("field.npz"), x=main.x, z=main.z, c=main.c,
                         sizes_mm=case.sizes)
            write_fields(out, case, main, comm)
        if outputs.figures:
            write_figures(out, case, main)
        paths = list(sols.values())
        run.check_bounds(min(s.bounds[0] for s in paths), max(s.bounds[1] for s in paths),
                         hint="refine numerics.n_cells (march) or numerics.nx / nz (2-D)")
        run.check_sum(max(s.sum_drift for s in paths), tol=1e-8,
                      hint="tighten numerics.picard_tol")
        run.check("budget", value=max(float(np.max(s.conservation_error)) for s in paths),
                  limit=1e-8, hint="tighten numerics.picard_tol")
        run.complete(run_time_s=time.perf_counter() - start)
    if not quiet and comm.rank == 0:
        print(f"chute: Pe = {case.Pe:.4g}, {main.path} path, "
              f"conservation error {float(np.max(main.conservation_error)):.1e}, "
              f"c in [{main.bounds[0]:.3g}, {main.bounds[1]:.3g}]")
    return run.data
