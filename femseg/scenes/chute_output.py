"""Outputs of the chute scene (ch. 2): profiles, fields, the fig. 2.4-2.9 composites, the
sweep grid of figs. 2.5-2.7 and the summary's diagnostics of :mod:`femseg.scenes.chute`.

Files written into the run directory: ``profiles.csv`` (c_i(z~) at the stations
``domain.stations``, fig. 2.4(c)); ``fields.bp`` (VTX, P1 Functions on the ``(x~, z~)``
rectangle, for ParaView); ``composite.png`` (fig. 2.4-2.9 colouring: large blue, medium red,
small yellow, with the ``c_i = 0.75`` contours) and ``profiles.png`` (fig. 2.4(c)); for a sweep,
``sweep.png`` (one composite per case, the (kappa_lm, kappa_ms) pairs that no 1-3 mm glass
mixture realises shaded as in fig. 2.6, :func:`kappa_accessible` from eq. 3.3).

matplotlib is imported only inside the figure functions (through :mod:`femseg.output`) and scipy
only in :func:`path_difference`'s interpolation, so a chute march imports neither.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

from typing import TYPE_CHECKING, Any

import numpy as np
from dolfinx import fem, mesh
from mpi4py import MPI

from femseg.config import Params
from femseg.errors import FemsegError, format_values
from femseg.output import FieldWriter, OutputDir, new_figure, plot_field, rgb_composite
from femseg.scenes.layer import LayerSolution

if TYPE_CHECKING:
    from femseg.scenes.chute import ChuteCase

__all__ = [
    "composite_image",
    "diagnostics",
    "kappa_accessible",
    "path_difference",
    "plot_composite",
    "profile_stations",
    "sweep_figure",
    "write_fields",
    "write_figures",
    "write_profiles",
]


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


def profile_stations(params: Params) -> np.ndarray:
    x_end = params.domain.x_end
    st = np.asarray(params.domain.stations, dtype=float)
    if np.any(st > x_end + 1e-12):
        raise FemsegError("domain.stations", f"got {format_values(st)}",
                          f"values in [0, {x_end:g}] (domain.x_end)")
    return st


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


def write_profiles(out: OutputDir, case: ChuteCase, sol: LayerSolution) -> None:
    rows = []
    for xs in profile_stations(case.params):
        k = int(np.argmin(np.abs(sol.x - xs)))
        rows += [[sol.x[k], z, *c] for z, c in zip(sol.z, sol.c[k], strict=True)]
    out.write_csv("profiles.csv", ["x_over_L", "z_over_delta", *_species_names(case)], rows)


def write_fields(out: OutputDir, case: ChuteCase, sol: LayerSolution, comm: MPI.Comm) -> None:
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


def write_figures(out: OutputDir, case: ChuteCase, sol: LayerSolution) -> None:
    fig = new_figure(figsize=(6.0, 3.0))
    ax = fig.add_subplot()
    plot_composite(ax, case, sol)
    ax.set_title(f"chute, Pe = {case.Pe:.3g}, {sol.path}")
    out.save_figure("composite.png", fig)

    stations = profile_stations(case.params)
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


def diagnostics(sol: LayerSolution) -> dict[str, Any]:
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
