"""Results of the bounded-heap scene (ch. 3): the solution of a path, its deposited
distributions, the summary and the files of :mod:`femseg.scenes.heap`.

:class:`HeapSolution` holds what both paths return; :func:`deposited_distributions` gives the
deposited pdfs of the upstream, midstream and downstream thirds against the feed (figs. 3.4 and
3.9), :func:`compare_paths` the march-vs-2-D difference of record.

Files: ``bottom_<path>.csv`` (mean property at the layer bottom vs x~, fig. 3.3 g-i / 3.8 d),
``map_<path>.csv`` (mean a~ on the structured grid, fig. 3.3 d-f / 3.8 c),
``deposited_<path>.csv`` (deposited distributions in the thirds against the feed, per unit a~:
fig. 3.4 / 3.9), ``map_<path>.png``, ``bottom.png``, ``deposited.png`` and
``fields/heap_<path>.bp`` (ParaView). matplotlib is imported only inside the figure functions
(through :mod:`femseg.output`), scipy only in :func:`sample_grids` when a march is resampled.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from dolfinx import fem, mesh

from femseg.config import Params
from femseg.output import FieldWriter, OutputDir, new_figure, plot_field
from femseg.scenes.layer import LayerSolution

if TYPE_CHECKING:
    from femseg.scenes.heap import HeapModel

__all__ = [
    "THIRDS",
    "HeapSolution",
    "compare_paths",
    "deposited_distributions",
    "field_species_indices",
    "layer_stats",
    "sample_grids",
    "trace_thirds",
    "write_comparison_figures",
    "write_path_outputs",
]


THIRDS = ("upstream", "midstream", "downstream")
"""The thirds of the heap surface whose deposits fig. 3.4 / 3.9 compares with the feed."""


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


def field_species_indices(n: int) -> tuple[int, ...]:
    return tuple(sorted({0, n // 2, n - 1}))


def layer_stats(sol: LayerSolution, n: int, t0: float) -> dict[str, Any]:
    stats = {"dofs_per_species": sol.dofs, "dofs_total": sol.dofs * n,
             "picard_iterations_total": int(sum(sol.picard_iterations)),
             "picard_iterations_max": int(max(sol.picard_iterations, default=0)),
             "linear_iterations": int(sol.linear_iterations),
             "c_min": sol.bounds[0], "c_max": sol.bounds[1], "sum_drift": sol.sum_drift,
             "cell_peclet": sol.cell_peclet, "solve_time_s": time.perf_counter() - t0}
    if sol.march is not None:
        stats["march"] = sol.march.as_dict()
    return stats


def sample_grids(model: HeapModel, x: np.ndarray, c: np.ndarray, x_grid: np.ndarray):
    """Mean a~ and the field species on the structured grid (z, x) from profiles ``c[x, z, i]``
    (PCHIP in x between the recorded stations of a march)."""
    if not np.array_equal(x, x_grid):
        from scipy.interpolate import PchipInterpolator  # a heavy import, needed only here

        c = PchipInterpolator(x, c, axis=0)(x_grid)
    mean = np.moveaxis(c @ model.a, 0, 1)
    return mean, np.moveaxis(c[..., list(field_species_indices(model.n))], 0, 1)


def trace_thirds(x: np.ndarray, flux: np.ndarray, x_end: float) -> np.ndarray:
    """Exact integrals of the piecewise-linear (P1) bottom flux over the three thirds."""
    edges = np.array([0.0, x_end / 3.0, 2.0 * x_end / 3.0, x_end])
    fine = np.union1d(x, edges)
    values = np.column_stack([np.interp(fine, x, f) for f in flux.T])
    out = np.zeros((3, flux.shape[1]))
    for t in range(3):
        inside = (fine >= edges[t]) & (fine <= edges[t + 1])
        out[t] = np.trapezoid(values[inside], fine[inside], axis=0)
    return out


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


def write_path_outputs(model: HeapModel, sol: HeapSolution, out: OutputDir,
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


def write_comparison_figures(model: HeapModel, sols: list[HeapSolution], out: OutputDir) -> None:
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
