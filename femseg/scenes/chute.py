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

Outputs in the run directory: ``summary.json``; ``profiles.csv`` (c_i(z~) at the stations);
``field.npz`` (structured ``x``, ``z``, ``c[x, z, species]``); ``fields.bp`` (VTX, P1 Functions
on the ``(x~, z~)`` rectangle, for ParaView); ``composite.png`` (fig. 2.4-2.9 colouring with the
``c_i = 0.75`` contours) and ``profiles.png`` (fig. 2.4(c)).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
import time
from typing import Any

import numpy as np
from dolfinx import fem, mesh
from mpi4py import MPI

from femseg import groups
from femseg.config import OUTPUTS, Field, Params, Section, register_schema
from femseg.errors import FemsegError, format_values
from femseg.kinematics.chute import ChuteProfile, make_chute_profile
from femseg.output import FieldWriter, OutputDir, new_figure, plot_field, rgb_composite
from femseg.marching import SCHEMES
from femseg.progress import Progress
from femseg.scenes.base import SceneRun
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
    "kappa_accessible",
    "make_case",
    "path_difference",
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
        _stations(params)  # checked in set-up, before any mesh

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


def kappa_accessible(kappa_lm: float, kappa_ms: float, *, ratio_max: float = 3.0,
                     tol: float = 1e-9) -> bool:
    """Whether (kappa_lm, kappa_ms) is realised by sizes 1 <= a_s < a_m < a_l <= 3 mm (fig. 2.6).

    With eq. (3.3), kappa depends on r_m = a_m/a_s and r_l = a_l/a_s only:
    kappa_ms = ln r_m / ln r_l =: t and kappa_lm = r_m ln(r_l/r_m) / ln r_l = r_l^t (1 - t), so
    for fixed t in [0, 1] kappa_lm sweeps [1 - t, ratio_max^t (1 - t)] as r_l runs over
    (1, ratio_max] (limits included: the bidisperse edges).
    """
    t = kappa_ms
    if not -tol <= t <= 1.0 + tol:
        return False
    t = min(max(t, 0.0), 1.0)
    return (1.0 - t) - tol <= kappa_lm <= ratio_max**t * (1.0 - t) + tol


def make_case(params: Params) -> ChuteCase:
    """Build the :class:`ChuteCase` of validated parameters (raises FemsegError on bad input)."""
    return ChuteCase(params)


# -- solving -----------------------------------------------------------------------------------

def _stations(params: Params) -> np.ndarray:
    x_end = params.domain.x_end
    st = np.asarray(params.domain.stations, dtype=float)
    if np.any(st > x_end + 1e-12):
        raise FemsegError("domain.stations", f"got {format_values(st)}",
                          f"values in [0, {x_end:g}] (domain.x_end)")
    return st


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
                                   stations=_stations(case.params), record_steps=True,
                                   on_step=on_step, **common)
    if num["path"] in ("2d", "both"):
        guess = out.get("march", "mixed")
        out["2d"] = solve_layer_2d(case.kinematics, nx=num.nx, nz=num.nz, guess=guess,
                                   supg=num.supg, comm=comm, **common)
    return out


def _march_on_grid(m: LayerSolution, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a marching solution onto the grid ``x`` x ``z``."""
    from scipy.interpolate import RegularGridInterpolator

    X, Z = np.meshgrid(x, z, indexing="ij")
    pts = np.column_stack([X.ravel(), Z.ravel()])
    return np.stack([RegularGridInterpolator((m.x, m.z), m.c[:, :, i])(pts).reshape(X.shape)
                     for i in range(m.c.shape[2])], axis=-1)


def path_difference(sols: dict[str, LayerSolution], *, x_min: float = 0.1) -> dict[str, float]:
    """Max |c_march - c_2d| on the 2-D nodes: for x~ >= x_min and everywhere.

    Near x~ = 0 the two differ at O(1) in the no-slip corner (u~ = 0, where the weak 2-D inflow
    does not pin c), so the comparison of record excludes the first ``x_min`` of the domain.
    """
    s2 = sols["2d"]
    diff = np.abs(_march_on_grid(sols["march"], s2.x, s2.z) - s2.c)
    return {"max_diff": float(diff[s2.x >= x_min - 1e-12].max()), "x_min": x_min,
            "max_diff_everywhere": float(diff.max())}


# -- outputs -----------------------------------------------------------------------------------

def _species_names(case: ChuteCase) -> list[str]:
    return [f"c_{i}_{a:g}mm" for i, a in enumerate(case.sizes)]


def _write_profiles(out: OutputDir, case: ChuteCase, sol: LayerSolution) -> None:
    rows = []
    for xs in _stations(case.params):
        k = int(np.argmin(np.abs(sol.x - xs)))
        rows += [[sol.x[k], z, *c] for z, c in zip(sol.z, sol.c[k], strict=True)]
    out.write_csv("profiles.csv", ["x_over_L", "z_over_delta", *_species_names(case)], rows)


def _write_fields(out: OutputDir, case: ChuteCase, sol: LayerSolution, comm: MPI.Comm) -> None:
    """VTX P1 fields on the (x~, z~) rectangle; marching grids are copied node by node."""
    if sol.functions:
        functions = sol.functions
    else:
        nx, nz = sol.x.size - 1, sol.z.size - 1
        uniform = (np.allclose(np.diff(sol.x), sol.x[1] - sol.x[0])
                   and np.allclose(np.diff(sol.z), sol.z[1] - sol.z[0]))
        x, z, c = sol.x, sol.z, sol.c
        if not uniform:
            x = np.linspace(sol.x[0], sol.x[-1], nx + 1)
            c = _march_on_grid(sol, x, z)
        msh = mesh.create_rectangle(comm, [[x[0], z[0]], [x[-1], z[-1]]], [nx, nz],
                                    mesh.CellType.triangle)
        V = fem.functionspace(msh, ("Lagrange", 1))
        xy = V.tabulate_dof_coordinates()
        i = np.rint((xy[:, 0] - x[0]) / (x[-1] - x[0]) * nx).astype(int)
        j = np.rint((xy[:, 1] - z[0]) / (z[-1] - z[0]) * nz).astype(int)
        functions = []
        for s in range(c.shape[2]):
            f = fem.Function(V)
            f.x.array[:] = c[i, j, s]
            functions.append(f)
    for f, name in zip(functions, _species_names(case), strict=True):
        f.name = name
    with FieldWriter(comm, out.file("fields.bp"), functions, moving_mesh=False) as writer:
        writer.write(0.0)


def composite_image(case: ChuteCase, c: np.ndarray) -> np.ndarray:
    """RGB of fig. 2.4 (large blue, medium red, small yellow) for ``c[..., species]``; more than
    three species are grouped into thirds of the size range."""
    if case.sizes.size <= 3:
        med = None if case.medium is None else c[..., case.medium]
        return rgb_composite(c[..., case.large], med, c[..., case.small])
    edges = np.quantile(case.sizes, [1 / 3, 2 / 3])
    small = c[..., case.sizes <= edges[0]].sum(axis=-1)
    large = c[..., case.sizes > edges[1]].sum(axis=-1)
    return rgb_composite(large, 1.0 - small - large, small)


def plot_composite(ax: Any, case: ChuteCase, sol: LayerSolution, *, contours: bool = True,
                   labels: bool = True) -> None:
    """Fig. 2.4(b)/2.8(d-f): mixed-colour composite with the c_i = 0.75 contours."""
    rgb = composite_image(case, sol.c).transpose(1, 0, 2)
    plot_field(ax, sol.x, sol.z, rgb, xlabel="x/L" if labels else "",
               zlabel="z/delta" if labels else "")
    if contours:
        for i in range(case.sizes.size):
            if np.ptp(sol.c[..., i]) > 0 and sol.c[..., i].max() > 0.75:
                ax.contour(sol.x, sol.z, sol.c[..., i].T, levels=[0.75], colors="k",
                           linewidths=0.8)


def _write_figures(out: OutputDir, case: ChuteCase, sol: LayerSolution) -> None:
    fig = new_figure(figsize=(6.0, 3.0))
    ax = fig.add_subplot()
    plot_composite(ax, case, sol)
    ax.set_title(f"chute, Pe = {case.Pe:.3g}, {sol.path}")
    out.save_figure("composite.png", fig)

    stations = _stations(case.params)
    fig = new_figure(figsize=(2.0 * len(stations), 3.0))
    axes = fig.subplots(1, len(stations), sharey=True, squeeze=False)[0]
    colours = {case.small: "tab:red", case.large: "tab:blue"}  # as in fig. 2.4(c)
    if case.medium is not None:
        colours[case.medium] = "gold"
    for ax, xs in zip(axes, stations, strict=True):
        k = int(np.argmin(np.abs(sol.x - xs)))
        for i, a in enumerate(case.sizes):
            ax.plot(sol.c[k, :, i], sol.z, color=colours.get(i), label=f"{a:g} mm")
        ax.set_xlim(0, 1)
        ax.set_title(f"x/L = {sol.x[k]:.2f}")
        ax.set_xlabel("c")
    axes[0].set_ylabel("z/delta")
    axes[-1].legend(fontsize="small")
    out.save_figure("profiles.png", fig)


def _label(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "(" + ", ".join(f"{v:g}" for v in value) + ")"
    return f"{value:g}" if isinstance(value, int | float) else str(value)


def sweep_figure(out: OutputDir, cases: list[dict], summaries: list[dict], *,
                 comm: MPI.Comm) -> None:
    """One PNG of every case's composite (figs. 2.5-2.7): a grid for two swept keys.

    The first swept key runs down the rows (largest value on top), the second along the columns.
    Cases whose (kappa_lm, kappa_ms) no 1-3 mm glass mixture realises are shaded (fig. 2.6).
    """
    if comm.rank != 0 or not cases:
        return
    keys = list(cases[0])
    rows = list(dict.fromkeys(_label(c[keys[0]]) for c in cases))
    cols = list(dict.fromkeys(_label(c[keys[-1]]) for c in cases)) if len(keys) > 1 else [""]
    fig = new_figure(figsize=(1.6 * len(cols) + 1.0, 1.2 * len(rows) + 0.8))
    axes = fig.subplots(len(rows), len(cols), squeeze=False, sharex=True, sharey=True)
    for k, (case, summ) in enumerate(zip(cases, summaries, strict=True)):
        r = len(rows) - 1 - rows.index(_label(case[keys[0]]))
        col = cols.index(_label(case[keys[-1]])) if len(keys) > 1 else 0
        ax = axes[r, col]
        path = out.file(f"case_{k:03d}/field.npz")
        if summ.get("status") != "complete" or not path.is_file():
            ax.text(0.5, 0.5, "failed", ha="center", va="center", transform=ax.transAxes)
            continue
        data = np.load(path)
        sp = summ["species"]
        med = None if sp["medium"] is None else data["c"][..., sp["medium"]]
        rgb = rgb_composite(data["c"][..., sp["large"]], med, data["c"][..., sp["small"]])
        ax.pcolormesh(data["x"], data["z"], rgb.transpose(1, 0, 2), shading="nearest")
        flow = summ["inputs"]["flow"]
        if flow.get("kappa_lm") is not None and not kappa_accessible(flow["kappa_lm"],
                                                                     flow["kappa_ms"]):
            ax.fill_between([0, data["x"][-1]], 0, 1, color="0.5", alpha=0.6, lw=0)
        ax.set_xticks([])
        ax.set_yticks([])
        if r == len(rows) - 1:
            ax.set_xlabel(cols[col], fontsize="small")
        if col == 0:
            ax.set_ylabel(rows[rows.index(_label(case[keys[0]]))], fontsize="small")
    fig.supylabel(keys[0])
    if len(keys) > 1:
        fig.supxlabel(keys[-1])
    out.save_figure("sweep.png", fig)


def _diagnostics(sol: LayerSolution) -> dict[str, Any]:
    return {
        "dofs": sol.dofs,
        "picard_iterations_total": int(sum(sol.picard_iterations)),
        "picard_iterations_max": int(max(sol.picard_iterations, default=0)),
        "linear_iterations": sol.linear_iterations,
        "conservation_error": sol.conservation_error,
        "streamwise_flux_drift": float(np.abs(sol.streamwise_flux
                                              - sol.streamwise_flux[0]).max()),
        "min_c": sol.bounds[0], "max_c": sol.bounds[1],
        "sum_c_drift": sol.sum_drift,
        "cell_peclet": sol.cell_peclet,
        **({"march": sol.march.as_dict()} if sol.march is not None else {}),
    }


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
                        paths={k: _diagnostics(v) for k, v in sols.items()}, **_diagnostics(main))
        if len(sols) == 2:
            run.summary.set(march_vs_2d=path_difference(sols))
        outputs = config.outputs
        if outputs.profiles:
            _write_profiles(out, case, main)
        if outputs.fields:
            if comm.rank == 0:
                np.savez(out.file("field.npz"), x=main.x, z=main.z, c=main.c,
                         sizes_mm=case.sizes)
            _write_fields(out, case, main, comm)
        if outputs.figures:
            _write_figures(out, case, main)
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
