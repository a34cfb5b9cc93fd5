"""Post-processing of the tumbler scene (sec. 3.4): the 45 deg line of fig. 3.7 and the RMSD
against data, point values, the steady-state measure and the figures.

Steady state. The kinematics are steady, so a steady state of eq. (3.11) is a field that no
longer changes in time. A pattern sampled once per rotation is a poor test of that: material
circulates on closed streamlines whose periods (1.9-3.5 t~) differ from the rotation period
2 pi, and the bed carries what the layer deposited without diffusion, so a transient of the
pattern keeps circulating at the streamline periods, decaying only by what each pass through the
layer mixes. Measured on the bidisperse scene (``demos/tumbler_bidisperse.toml``, 18
rotations; the table is ``steady.png`` of that run):

=========  =====================  ================  ===============
rotation   change of the average  oscillation RMS   snapshot change
=========  =====================  ================  ===============
3          0.040                  0.074             0.071
4          0.0046                 0.063             0.055
5          0.0031                 0.056             0.045
10         0.0015                 0.031             0.023
18         0.00063                0.013             0.0096
=========  =====================  ================  ===============

The mean pattern is steady to 0.5 % after 4 rotations; what is left oscillates about it (81 %
of it in the bed between the small-particle core and the large-particle rim, 0.5 < r~ < 0.9;
spectral peaks of the segregation intensity at periods 3.2-3.5 t~, not 2 pi) and decays by a
factor 0.90 per rotation, independently of the mesh (snapshot change after 10 rotations 0.0234
on h_layer:h_bed = 0.0075:0.0125, 0.0232 on 0.01:0.02): it is the model's slow transient,
not numerics. The snapshot-to-snapshot change (the earlier criterion) samples that oscillation
and falls below 0.01 only after 18 rotations, which is why 10 rotations reported no steady
state.

:class:`SteadyState` therefore measures, for rotation k (t~ in [2 pi (k - 1), 2 pi k]), with
d = <a~> - a0 (a0 the well-mixed value) and the lumped-mass L2 norm ||f||^2 = sum_j m_j f_j^2:

* ``change`` = ||d_k - d_(k-1)|| / ||d_k||, d_k the time average of d over the rotation
  (trapezoidal rule over the steps; d_0 = 0) — the criterion of ``steady_measure = "mean"``
  (the default): the *mean pattern* is steady when ``change < steady_tol``;
* ``oscillation`` = the RMS over the rotation of ||d(t) - d_k|| / ||d_k||: what still moves
  about the steady mean (reported, plotted);
* ``snapshot`` = ||d(2 pi k) - d(2 pi (k - 1))|| / ||d(2 pi k)||, the criterion of
  ``steady_measure = "snapshot"`` (the pattern itself has stopped moving, including the
  circulating oscillation).

Figures share one colour scale, [min a~, max a~] of the mixture (all small to all large), so
panels at different rotations can be compared; titles say "1 rotation", "1/4 rotation",
"2 rotations".
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
from collections.abc import Mapping, Sequence
from fractions import Fraction
from typing import TYPE_CHECKING, Any

import numpy as np
import ufl
from dolfinx import fem, geometry, la
from mpi4py import MPI

from femseg.errors import FemsegError, require_choice, require_range
from femseg.output import new_figure

if TYPE_CHECKING:  # matplotlib is imported by new_figure, when a figure is made
    from matplotlib.figure import Figure

__all__ = ["STEADY_MEASURES", "SteadyState", "evaluate_at_points", "gather_nodal",
           "layer_bottom_on_line", "map_figure", "profile_figure", "property_label",
           "radial_line", "rmsd", "rotation_text", "steady_figure"]

STEADY_MEASURES = {"mean": "change", "snapshot": "snapshot"}
"""``run.steady_measure`` -> the per-rotation entry it compares with ``run.steady_tol``."""


# -- the 45 deg line of fig. 3.7, RMSD, point values ---------------------------------------
def radial_line(n: int, *, r_max: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Points r (cos -45 deg, sin -45 deg), 0 <= r <= r_max: the line of fig. 3.7.

    Returns:
        ``(r, points)`` with ``points`` of shape ``(n, 3)``.
    """
    r = np.linspace(0.0, r_max, n)
    points = np.zeros((n, 3))
    points[:, 0] = r / math.sqrt(2.0)
    points[:, 1] = -r / math.sqrt(2.0)
    return r, points


def layer_bottom_on_line(eps: float) -> float:
    """r~ where the 45 deg line crosses the layer bottom: r sin45 = eps sqrt(1 - r^2 cos^2 45).

    Squaring, r^2/2 = eps^2 (1 - r^2/2), so r = eps sqrt(2/(1 + eps^2)).
    """
    eps = require_range("eps", eps, 0.0, 1.0, lo_open=True, hi_open=True)
    return eps * math.sqrt(2.0 / (1.0 + eps**2))


def rmsd(r_model: np.ndarray, a_model: np.ndarray, r_data: np.ndarray, a_data: np.ndarray, *,
         r_min: float = 0.0) -> float:
    """Root-mean-square deviation sqrt(sum_j (a_t - a_s)^2 / n) over data with r > r_min (sec. 3.4).

    The model profile is interpolated linearly to the data positions; ``r_min`` is the layer
    bottom on the line when only the fixed bed is compared, as in the seed.

    Raises:
        FemsegError: mismatched data, or no data point beyond ``r_min``.
    """
    r_data, a_data = np.asarray(r_data, float), np.asarray(a_data, float)
    if r_data.shape != a_data.shape or r_data.ndim != 1:
        raise FemsegError("data", f"{r_data.size} positions for {a_data.size} values",
                          "equally many r and value entries")
    keep = r_data > r_min
    if not keep.any():
        raise FemsegError("data.r", f"no point beyond the layer bottom r = {r_min:.4g}",
                          f"data points with {r_min:.4g} < r <= 1")
    theory = np.interp(r_data[keep], r_model, a_model)
    return float(np.sqrt(np.mean((theory - a_data[keep]) ** 2)))


def evaluate_at_points(
    f: fem.Function, points: np.ndarray, *, tree: geometry.BoundingBoxTree | None = None
) -> np.ndarray:
    """Values of a scalar Function at ``points`` (n, 3) on every rank; NaN outside the mesh.

    Each rank evaluates the points in its owned cells; the results are summed over ranks and
    divided by the number of ranks that found each point (a point on a partition boundary is
    found twice with equal values). ``tree``: a cached bounding-box tree of the owned cells.
    """
    msh = f.function_space.mesh
    tdim = msh.topology.dim
    n_owned = msh.topology.index_map(tdim).size_local
    if tree is None:
        tree = geometry.bb_tree(msh, tdim, entities=np.arange(n_owned, dtype=np.int32))
    candidates = geometry.compute_collisions_points(tree, points)
    colliding = geometry.compute_colliding_cells(msh, candidates, points)
    index, cells = [], []
    for i in range(points.shape[0]):
        links = colliding.links(i)
        if links.size:
            index.append(i)
            cells.append(links[0])
    values = np.zeros(points.shape[0])
    found = np.zeros(points.shape[0])
    if index:
        found_values = f.eval(points[index], np.asarray(cells, dtype=np.int32))
        values[index] = np.reshape(found_values, (len(index), -1))[:, 0]
        found[index] = 1.0
    total = np.zeros_like(values)
    count = np.zeros_like(found)
    msh.comm.Allreduce(values, total, op=MPI.SUM)
    msh.comm.Allreduce(found, count, op=MPI.SUM)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1.0), np.nan)


# -- wording, measures, figures --------------------------------------------------------------
def rotation_text(rotation: float) -> str:
    """``"1 rotation"``, ``"1/4 rotation"``, ``"2 rotations"``, ``"0.3 rotations"``."""
    frac = Fraction(rotation).limit_denominator(8)
    if 0.0 < rotation <= 1.0 and abs(float(frac) - rotation) < 1e-12:
        return f"{frac} rotation"
    return f"{rotation:g} rotations"


def property_label(quantity: str) -> str:
    """Mathtext label of the mean property: ``<a~>`` (size) or ``<rho~>`` (density)."""
    symbol = r"\tilde{a}" if quantity == "size" else r"\tilde{\rho}"
    return rf"$\langle {symbol} \rangle$"


class SteadyState:
    """Per-rotation steady-state measures of <a~> (module docstring).

    Call :meth:`step` after every accepted step and :meth:`end_rotation` at every full turn.
    The accumulators are arrays over the P1 dofs (rank-independent checkpoints: :meth:`arrays`,
    :meth:`meta`, :meth:`restore`).

    Args:
        V: the P1 space of <a~>.
        a0: the well-mixed value of <a~>.
        measure: ``"mean"`` or ``"snapshot"`` (which measure decides).
        tol: the steady-state tolerance.
        t: start time; values: <a~> at ``t`` (local dofs).
    """

    def __init__(self, V: fem.FunctionSpace, *, a0: float, measure: str, tol: float, t: float,
                 values: np.ndarray) -> None:
        self.measure = require_choice("run.steady_measure", measure, tuple(STEADY_MEASURES))
        self.tol = tol
        self.a0 = a0
        self.comm = V.mesh.comm
        self.n_owned = V.dofmap.index_map.size_local
        mass = fem.assemble_vector(fem.form(ufl.TestFunction(V) * ufl.dx))
        mass.scatter_reverse(la.InsertMode.add)
        self.weights = mass.array[: self.n_owned].copy()
        n = values.size
        self.sum = np.zeros(n)
        self.sum2 = np.zeros(n)
        self.previous_mean = np.zeros(n)
        self.previous_snapshot = np.zeros(n)
        self.rotations: list[dict[str, float]] = []
        self.steady_rotation: float | None = None
        self.span = 0.0
        self.mean = np.zeros(n)
        self._t = t
        self._d = values - a0

    def _norm(self, f: np.ndarray) -> float:
        local = float(np.dot(self.weights, f[: self.n_owned] ** 2))
        return math.sqrt(self.comm.allreduce(local, op=MPI.SUM))

    def step(self, t: float, values: np.ndarray) -> None:
        """Add the trapezoid of the step ``[previous t, t]`` (local, no communication)."""
        h = t - self._t
        d = values - self.a0
        self.sum += 0.5 * h * (self._d + d)
        self.sum2 += 0.5 * h * (self._d**2 + d**2)
        self.span += h
        self._t, self._d = t, d

    def end_rotation(self, rotation: float, values: np.ndarray) -> dict[str, float]:
        """Close rotation ``rotation`` (at ``t = 2 pi rotation``); returns its measures."""
        d = values - self.a0
        mean = self.sum / self.span
        ref = self._norm(mean)
        local = float(np.dot(self.weights, self.sum2[: self.n_owned])) / self.span
        variance = self.comm.allreduce(local, op=MPI.SUM) - ref**2
        entry = {
            "rotation": rotation,
            "change": self._norm(mean - self.previous_mean) / ref if ref > 0 else math.inf,
            "oscillation": math.sqrt(max(variance, 0.0)) / ref if ref > 0 else math.inf,
            "snapshot": (self._norm(d - self.previous_snapshot) / self._norm(d)
                         if self._norm(d) > 0 else math.inf),
        }
        self.rotations.append(entry)
        if self.steady_rotation is None and entry[STEADY_MEASURES[self.measure]] < self.tol:
            self.steady_rotation = rotation
        self.mean = mean + self.a0
        self.previous_mean, self.previous_snapshot = mean, d
        self.sum, self.sum2, self.span = np.zeros_like(d), np.zeros_like(d), 0.0
        return entry

    def arrays(self) -> dict[str, np.ndarray]:
        """Accumulators for a checkpoint (arrays over the local dofs)."""
        return {"steady_sum": self.sum, "steady_sum2": self.sum2,
                "steady_previous_mean": self.previous_mean,
                "steady_previous_snapshot": self.previous_snapshot}

    def meta(self) -> dict[str, Any]:
        """Scalars and the per-rotation measures for a checkpoint."""
        return {"span": self.span, "rotations": self.rotations,
                "steady_rotation": self.steady_rotation}

    def restore(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], *, t: float,
                values: np.ndarray) -> None:
        """Continue from a checkpoint taken at ``t`` with <a~> = ``values``."""
        self.sum, self.sum2 = arrays["steady_sum"].copy(), arrays["steady_sum2"].copy()
        self.previous_mean = arrays["steady_previous_mean"].copy()
        self.previous_snapshot = arrays["steady_previous_snapshot"].copy()
        self.span, self.rotations = meta["span"], list(meta["rotations"])
        self.steady_rotation = meta["steady_rotation"]
        self._t, self._d = t, values - self.a0

    def summary(self) -> dict[str, Any]:
        """The ``steady`` entry of summary.json."""
        return {"detected": self.steady_rotation is not None, "rotation": self.steady_rotation,
                "measure": self.measure, "tol": self.tol, "rotations": self.rotations}


def gather_nodal(V: fem.FunctionSpace, values: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Owned dof coordinates ``(n, 2)`` and ``values`` of all ranks on rank 0 (None elsewhere)."""
    comm = V.mesh.comm
    n = V.dofmap.index_map.size_local
    xz = comm.gather(V.tabulate_dof_coordinates()[:n, :2], root=0)
    vals = comm.gather(np.asarray(values)[:n].copy(), root=0)
    if comm.rank != 0:
        return None
    return np.concatenate(xz), np.concatenate(vals)


def map_figure(xz: np.ndarray, panels: Sequence[tuple[str, np.ndarray]], *, eps: float,
               limits: tuple[float, float], label: str, ncols: int = 3) -> Figure:
    """Maps of <a~> (fig. 3.6), one panel per ``(title, values)``, one shared colour scale.

    The layer bottom (solid) and the 45 deg line of fig. 3.7 (dashed) are drawn in white.
    """
    ncols = max(1, min(ncols, len(panels)))
    nrows = math.ceil(len(panels) / ncols)
    fig = new_figure(figsize=(3.4 * ncols + 0.9, 1.9 * nrows + 0.5))
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    x = np.linspace(-1.0, 1.0, 201)
    art = None
    for ax, (title, values) in zip(axes, panels, strict=False):
        art = ax.tripcolor(xz[:, 0], xz[:, 1], values, shading="gouraud", cmap="viridis",
                           vmin=limits[0], vmax=limits[1])
        ax.plot(x, -eps * np.sqrt(1.0 - x**2), "w-", lw=0.8)
        ax.plot([0.0, math.sqrt(0.5)], [0.0, -math.sqrt(0.5)], "w--", lw=0.8)
        ax.set_aspect("equal")
        ax.set_xlabel(r"$\tilde{x}$")
        ax.set_ylabel(r"$\tilde{z}$")
        ax.set_title(title, fontsize=9)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    fig.colorbar(art, ax=list(axes[: len(panels)]), label=label, shrink=0.9)
    return fig


def profile_figure(profiles: Mapping[float, tuple[np.ndarray, np.ndarray]], *, r_layer: float,
                   data: Sequence[Any], label: str) -> Figure:
    """<a~> along the 45 deg line (fig. 3.7) per rotation, data points, the layer bottom."""
    fig = new_figure(figsize=(5.0, 3.6))
    ax = fig.add_subplot()
    for rotation, (r, values) in profiles.items():
        ax.plot(r, values, label=rotation_text(rotation))
    for entry in data:
        ax.plot(entry.r, entry.value, "o", mfc="none",
                label=f"data, {rotation_text(entry.rotation)}")
    ax.axvline(r_layer, color="r", ls="--", lw=0.8, label="layer bottom")
    ax.set_xlabel(r"$\tilde{r}$ (45$^\circ$ below the surface)")
    ax.set_ylabel(label)
    ax.legend(fontsize=7)
    return fig


def steady_figure(rotations: Sequence[Mapping[str, float]], *, tol: float, measure: str,
                  steady_rotation: float | None) -> Figure:
    """The steady-state measures per rotation (log scale), the tolerance, the detection."""
    fig = new_figure(figsize=(5.4, 3.6))
    ax = fig.add_subplot()
    k = [entry["rotation"] for entry in rotations]
    names = {"change": "change of the rotation average", "oscillation": "oscillation (RMS)",
             "snapshot": "snapshot change"}
    for key, style in (("change", "o-"), ("oscillation", "s--"), ("snapshot", "^:")):
        values = [entry[key] for entry in rotations]
        ax.semilogy(k, values, style, ms=4,
                    label=names[key] + (" (criterion)" if key == STEADY_MEASURES[measure] else ""))
    ax.axhline(tol, color="k", lw=0.8, label=f"tolerance {tol:g}")
    if steady_rotation is not None:
        ax.axvline(steady_rotation, color="g", lw=0.8,
                   label=f"steady after {rotation_text(steady_rotation)}")
    ax.set_xlabel("rotation")
    ax.set_ylabel("relative to the segregation")
    ax.legend(fontsize=7)
    return fig
