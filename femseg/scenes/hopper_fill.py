"""The ``[fill]`` section of the hopper scene: centre filling, then the discharge (ch. 5 §5.2-5.4).

A hopper scene file with a ``[fill]`` table computes the discharge's initial state by centre
filling (:mod:`femseg.filling`: the approximations are listed there and in
``summary["fill"]["approximations"]``) and hands it to the discharge of
:mod:`femseg.scenes.hopper`, which starts from the V-shaped surface of the fill's volume. Both
stages write their outputs into the run directory: the fill under ``fill/``, the discharge where
a discharge run writes them.

Defaults for what the seed does not print (all exposed):

* ``W_f = 40 mm`` (§5.2); ``phi`` = the discharge's ``hopper.eta`` (one repose angle);
* ``q = 1600 mm^2/s``: fig. 5.10's 16 cm^2/s (the DEM fill rate of figs. 5.5-5.7 is not given);
* ``delta = 12 mm``: the ch. 3 heap demos' layer at q = 1600 mm^2/s (``demos/heap_*.toml``: ch.
  2's delta/d_bar at its feed, with eq. 5.5 giving D = 5.5 mm^2/s against ch. 2's DEM 5.1);
  ch. 4's 10 d_bar segregates too weakly to order a heap's deposit as fig. 3.4 does;
* ``D``: eq. (5.5) with the layer-mean shear rate ``k q_L/(2 delta^2)`` of each heap;
* ``[fill.modulation]``: fig. 4.2's modulation (q_f/q_s = 11.8, t_f = 5 s, t_s = 20 s: period
  25 s, duty 0.2) at the same mean rate ``q``, the layer thickness of each phase
  ``delta (q_j/q)^0.353`` (fig. 4.2's Lambda_s/Lambda_f, :data:`femseg.filling.DELTA_EXPONENT`).

Outputs (``fill/``): ``abar_filled.png`` (mean size over the filled hopper, reflected, with the
final fill surface and the discharge's V: fig. 5.10a left), ``deposits.csv``/``.png`` (the mean
size deposited along every sampled heap), ``state_filled.npz`` (cell centres in mm and
compositions: a state file for ``initial.file``).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import io
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from mpi4py import MPI

from femseg.config import TABLE, Field, Params, Section
from femseg.errors import FemsegError, require_range
from femseg.filling import (
    DELTA_EXPONENT, FilledHopper, FillFeed, FillGeometry, HeapDeposits, HeapPhase,
    QuasiSteadyDeposit, fill_hopper, heap_numerics, restore_volumes,
)
from femseg.mixture import Mixture
from femseg.output import OutputDir, atomic_write_bytes, new_figure
from femseg.remesh import lumped_volumes
from femseg.scenes.mixture_input import scoped

__all__ = ["APPROXIMATIONS", "FILL", "FillStage", "compute_fill", "fill_outputs", "handover",
           "spread", "stratification"]

MM = 1e-3

FILL = Section(
    "fill",
    Field("W_f", float, default=40.0, units="mm", lo=0.0, lo_open=True,
          doc="width of the centre feed zone (§5.2: 0.04 m)"),
    Field("phi", float, required=False, units="deg", lo=0.0, hi=90.0, lo_open=True,
          hi_open=True, doc="repose angle of the fill heap (default hopper.eta)"),
    Field("q", float, default=1600.0, units="mm^2/s", lo=0.0, lo_open=True,
          doc="mean 2-D feed rate of the whole hopper (fig. 5.10: 16 cm^2/s)"),
    Field("delta", float, default=12.0, units="mm", lo=0.0, lo_open=True,
          doc="flowing-layer thickness of the fill heaps at the rate q"),
    Field("D", float, required=False, units="mm^2/s", lo=0.0, lo_open=True,
          doc="diffusion coefficient (default eq. 5.5 at each heap's mean shear rate)"),
    Field("C_diffusion", float, default=0.1, lo=0.0, lo_open=True, doc="constant of eq. 5.5"),
    Field("k", float, default=2.3, lo=0.0, lo_open=True, doc="velocity profile, eq. E.1"),
    Field("heights", int, default=8, lo=1, hi=1000,
          doc="sampled heap lengths (one march per length and feed phase)"),
    Field("n_x", int, default=100, lo=2, hi=100000, doc="x~ intervals of a deposit profile"),
    Field("dz", float, default=4.0, units="mm", lo=0.0, lo_open=True,
          doc="largest band height of the stage grid"),
    Field("n_z", int, default=100, lo=4, hi=20000, doc="heap march: cells across the layer"),
    Field("dx", float, default=0.01, lo=0.0, hi=0.5, lo_open=True,
          doc="heap march: x~ step (the largest step of an adaptive march)"),
    Field("heap_numerics", TABLE, required=False,
          doc="other keys of the heap scene's [numerics] (scheme, tol, ...)"),
    Field("restore_volume", bool, default=True,
          doc="restore the V state's species volumes on the discharge mesh"),
    Section(
        "modulation",
        Field("ratio", float, default=11.8, lo=1.0, doc="q_fast/q_slow (fig. 4.2: 23.6/2.0)"),
        Field("period", float, default=25.0, units="s", lo=0.0, lo_open=True,
              doc="t_fast + t_slow (fig. 4.2: 5 + 20 s)"),
        Field("duty", float, default=0.2, lo=0.0, hi=1.0,
              doc="t_fast/period (fig. 4.2: 0.2); 0 or 1 is the steady feed"),
        Field("delta_exponent", float, default=round(DELTA_EXPONENT, 4), lo=0.0, hi=2.0,
              doc="delta_j = delta (q_j/q)^m (fig. 4.2's Lambda_s/Lambda_f: m = 0.353)"),
        Field("start", str, default="fast", choices=("fast", "slow"), doc="first phase"),
        Field("model", str, default="quasi_steady", choices=("quasi_steady",),
              doc="deposit of a phase: its steady heap (the switching model for tau >> 1)"),
        optional=True,
        doc="modulated feed at the mean rate q (ch. 4 §4.6)",
    ),
    optional=True,
    doc="centre filling computes the initial state (ch. 5 §5.2, fig. 5.1c)",
)
"""The ``[fill]`` schema section of the hopper scene."""

APPROXIMATIONS = (
    ("fill surface: flat over the feed zone, straight at the repose angle phi to the wall; it "
     "rises uniformly (translates vertically), dz_f/dt = (q/2)/l"),
    "feed zone: the mixed feed is deposited below it (the centre-line column of fig. 5.1c)",
    ("quasi-steady heap at each fill height: the steady bounded heap of ch. 3 (eq. 3.9, E.3) of "
     "length (local half-width - W_f/2)/cos(phi), converging section included (the inclined "
     "wall as its end wall), fed by the half feed less the feed zone's share"),
    ("deposit profile sampled at `heights` heap lengths and linear in the length between them "
     "(the groups depend on the length only: one profile for the whole vertical section)"),
    ("hand-over: the discharge starts from the V of the fill's volume; where the V lies above "
     "the final fill surface (near the walls) the quasi-steady filling is continued, the fill "
     "above the V (the peak at the feed zone) is left out"),
)
MODULATED = ("modulated feed: each phase deposits its own steady heap (the switching model for "
             "phases long against the layer's residence time, tau_j >> 1)")


@dataclass(slots=True, kw_only=True)
class FillStage:
    """A computed fill: the filled hopper, its heaps and what the summary reports.

    Attributes:
        filled: the stage-grid state (:class:`~femseg.filling.FilledHopper`).
        heaps: the per-phase heap profiles.
        feed: the feed schedule.
        values: species values (mm or kg/m^3).
        report: ``summary["fill"]``.
        fed: fed volume of every species (half hopper, m^2).
        v_state: exact species volumes of the V state (cells clipped by the V's side, m^2).
    """

    filled: FilledHopper
    heaps: HeapDeposits
    feed: FillFeed
    values: np.ndarray
    report: dict[str, Any]
    fed: np.ndarray
    v_state: np.ndarray


def _phases(f: Params) -> tuple[FillFeed, list[HeapPhase]]:
    """The feed schedule (SI) and the layer of every phase (mm, mm^2/s)."""
    q = f.q  # mm^2/s
    m = f.modulation
    if m is None:
        return FillFeed(rates=(q * 1e-6,)), [HeapPhase(name="steady", q=q, delta=f.delta, D=f.D)]
    feed = FillFeed.modulated(q=q * 1e-6, ratio=m.ratio, period=m.period, duty=m.duty,
                              start=m.start)
    phases = [HeapPhase(name=name, q=rate * 1e6,
                        delta=f.delta * (rate * 1e6 / q) ** m.delta_exponent, D=f.D)
              for name, rate in zip(feed.names, feed.rates, strict=True)]
    return feed, phases


def compute_fill(p: Params, *, geometry, mixture: Mixture, segregation_mm: np.ndarray,
                 d_bar_mm: float, comm: MPI.Comm) -> FillStage:
    """Fill the hopper of a validated hopper scene (``p.fill`` present) to the V's volume.

    Args:
        p: the validated scene parameters.
        geometry: the discharge's :class:`~femseg.kinematics.discharge.DischargeGeometry`.
        mixture: the species.
        segregation_mm: S_ij (mm), zero when segregation is disabled.
        d_bar_mm: mean diameter (mm) of eq. (5.5).
        comm: the run's communicator (the heap marches are spread over its ranks).

    Raises:
        FemsegError: naming ``fill.*`` keys.
    """
    f = p.fill
    start = time.perf_counter()
    require_range("fill.W_f", f.W_f, 0.0, geometry.hopper.W / MM, lo_open=True, hi_open=True,
                  units="mm")  # FillGeometry checks it again, in m
    try:
        fg = FillGeometry(hopper=geometry.hopper, W_f=f.W_f * MM,
                          phi_deg=p.hopper.eta if f.phi is None else f.phi)
    except FemsegError as err:
        raise scoped("fill", err) from None
    heap_numerics({**dict(f.heap_numerics or {}), "n_z": f.n_z, "dx": f.dx})  # bad input now
    feed, phases = _phases(f)
    a = mixture.normalised_values()
    weights = (np.diff(mixture.bounds) / mixture.d0 if mixture.bounds is not None
               else np.ones(mixture.n))
    corner = geometry.corner(geometry.z_c0)
    z_top = float(fg.stage(corner[0], corner[1]))
    holder: dict[str, HeapDeposits] = {}

    def factory(L_top: float) -> QuasiSteadyDeposit:
        holder["heaps"] = HeapDeposits(
            mixture=mixture, a=a, weights=weights, segregation=segregation_mm, d_bar=d_bar_mm,
            geometry=fg, phases=phases, L_top=L_top, heights=f.heights, n_x=f.n_x, k=f.k,
            C_diffusion=f.C_diffusion,
            numerics={**dict(f.heap_numerics or {}), "n_z": f.n_z, "dx": f.dx}, comm=comm)
        return QuasiSteadyDeposit(holder["heaps"], feed)

    filled = fill_hopper(geometry=fg, feed=feed, deposit_factory=factory,
                         fractions=mixture.fractions, volume=geometry.half_volume, z_top=z_top,
                         dz=f.dz * MM)
    heaps = holder["heaps"]
    fed = mixture.fractions * 0.5 * float(feed.volume(filled.t_end))
    volumes = filled.volumes()
    budget = np.abs(volumes - fed) / np.maximum(fed, 1e-300)
    v_state, v_area = filled.volumes_below(geometry.tan_eta, 1.0,
                                           geometry.z_c0 + geometry.half_width * geometry.tan_eta)
    values = np.asarray(mixture.values, dtype=float)
    C = filled.C[filled.filled]
    mean = filled.mean(values)
    report = {
        "approximations": list(APPROXIMATIONS) + ([] if feed.steady else [MODULATED]),
        "x_f_mm": fg.x_f / MM, "phi_deg": fg.phi_deg, "z_end_mm": filled.z_end / MM,
        "t_fill_s": filled.t_end, "z_top_mm": z_top / MM,
        "breakpoints_mm": [b / MM for b in fg.breakpoints()],
        "heap_length_max_mm": float(fg.heap_length(filled.z_end)) / MM,
        "cells": int(filled.area.size), "cells_filled": int(np.count_nonzero(filled.filled)),
        "feed": {"steady": feed.steady, "mean_rate_mm2_s": feed.mean_rate * 1e6,
                 "phases": [{"name": n, "q_mm2_s": r * 1e6,
                             "t_s": None if feed.steady else feed.durations[j]}
                            for j, (n, r) in enumerate(zip(feed.names, feed.rates, strict=True))],
                 "cycles": None if feed.steady else filled.t_end / feed.period},
        "heaps": _heap_report(heaps, feed),
        "budget": {"fed": fed, "filled": volumes, "relative_error": budget,
                   "worst": float(budget.max()),
                   "area": float(filled.area[filled.filled].sum()),
                   "area_exact": float(fg.area(filled.z_end))},
        "sum_drift": float(np.abs(C.sum(axis=1) - 1.0).max()),
        "concentration": {"min": float(C.min()), "max": float(C.max())},
        "heap_budget_worst": max(s["budget"] for s in heaps.samples),
        "normalisation_defect_worst": max(s["normalisation_defect"] for s in heaps.samples),
        "mean": {"feed": float(mixture.fractions @ values),
                 "filled": float(volumes @ values / volumes.sum()),
                 "v_state": float(v_state @ values / v_state.sum()),
                 "cell_min": float(mean[filled.filled].min()),
                 "cell_max": float(mean[filled.filled].max())},
        "handover": {"v_area": v_area, "v_area_exact": geometry.half_volume,
                     "v_state_volumes": v_state,
                     "change_vs_fed": (v_state - fed) / np.maximum(fed, 1e-300)},
        "stratification": stratification(filled, values),
        "wall_time_s": time.perf_counter() - start,
        "cpu_s_heaps": float(sum(s["cpu_s"] for s in heaps.samples)),
    }
    return FillStage(filled=filled, heaps=heaps, feed=feed, values=values, report=report,
                     fed=fed, v_state=v_state)


def stratification(filled: FilledHopper, values: np.ndarray, *, n: int = 2001,
                   position: float = 0.5) -> dict[str, Any] | None:
    """Layering of the filled state: the mean value along a vertical line through the heaps.

    The line stands at the fraction ``position`` of the way from the wall to the feed zone,
    over the heights whose stage lies in the vertical section (above the stage at which the
    heap's wall end reaches the kink), up to the final fill surface. There every stage of a
    steady fill deposits the same profile (module docstring of :mod:`femseg.filling`,
    approximation 4), so the mean value along the line is constant; a modulated feed
    alternates the phases' deposits with the period ``q period / W`` in height (the surface
    rises at ``q/W`` there).

    Returns:
        ``None`` if the line is empty, else ``x_mm``, ``z_mm`` (its ends), ``amplitude``
        (``(max - min)/mean`` of the mean value), ``period_mm`` (mean distance between every
        second crossing of the line's mean value: one feed cycle; None without two crossings
        or when ``amplitude < 1e-9``) and ``expected_period_mm`` (None for a steady feed).
    """
    g = filled.geometry
    x = position * g.x_f
    z_lo = g.hopper.H_c + x * g.tan_phi
    z_hi = filled.z_end - (g.x_f - x) * g.tan_phi
    if z_hi <= z_lo:
        return None
    z = np.linspace(z_lo, z_hi, n)
    abar = filled.composition(np.column_stack([np.full(n, x), z])) @ values
    mean = float(abar.mean())
    amplitude = float((abar.max() - abar.min()) / mean)
    period = None
    if amplitude >= 1e-9:
        side = abar > mean
        cross = z[1:][side[1:] != side[:-1]]
        if cross.size >= 3:
            period = float(np.mean(cross[2:] - cross[:-2])) / MM
    feed = filled.feed
    return {"x_mm": x / MM, "z_mm": [z_lo / MM, z_hi / MM], "amplitude": amplitude,
            "period_mm": period,
            "expected_period_mm": None if feed.steady else
            feed.mean_rate * feed.period / g.hopper.W / MM}


def _heap_report(heaps: HeapDeposits, feed: FillFeed) -> list[dict[str, Any]]:
    rows = []
    durations = dict(zip(feed.names, feed.durations or (None,) * len(feed.names), strict=True))
    for s in heaps.samples:
        row = dict(s)
        t = durations.get(s["phase"])
        row["tau"] = None if t is None else t / s["residence_time_s"]
        rows.append(row)
    return rows


def handover(sim, fill: FillStage, *, restore: bool) -> tuple[np.ndarray, dict[str, Any]]:
    """The discharge's initial P1 state from the fill (points evaluated on the V's mesh).

    With ``restore`` the species volumes of the P1 state are fitted to the exact V-state
    volumes of the cells (as a remesh restores them), keeping ``sum c = 1``.

    Returns:
        ``(C0, report)``: the state and its P1 volume defect before/after fitting.
    """
    C0 = sim.state_from(fill.filled.composition)
    V = sim.system.V
    m = lumped_volumes(V)
    n_owned = V.dofmap.index_map.size_local
    target = fill.v_state
    if restore:
        C0, iterations, defect = restore_volumes(C0, m, target, n_owned=n_owned, comm=sim.comm)
    else:
        local = m[:n_owned] @ C0[:n_owned]
        defect = (sim.comm.allreduce(local, op=MPI.SUM) - target) / target
        iterations = 0
    return C0, {"p1_defect_before_restore": defect, "p1_defect_worst": float(np.abs(defect).max()),
                "restored": bool(restore), "restore_iterations": iterations}


# -- outputs ---------------------------------------------------------------------------------
def fill_outputs(out: OutputDir, fill: FillStage, *, geometry, units: str, figures: bool,
                 profiles: bool) -> None:
    """Write ``fill/``: the filled map (fig. 5.10a left), the deposits, the state file."""
    filled, heaps, comm = fill.filled, fill.heaps, out.comm
    if profiles:
        header, columns = ["x_tilde"], [heaps.x]
        for j, ph in enumerate(heaps.phases):
            for i, L in enumerate(heaps.lengths):
                header.append(f"abar_{ph.name}_L{L / MM:.1f}mm")
                columns.append(heaps.profiles[j, i] @ fill.values)
        out.write_csv("fill/deposits.csv", header, np.column_stack(columns))
    if comm.rank == 0:
        centres = np.array([c.mean(axis=0) for c in filled.cells]) / MM
        sel = filled.filled
        buffer = io.BytesIO()
        np.savez(buffer, x_mm=centres[sel, 0], z_mm=centres[sel, 1], C=filled.C[sel],
                 values=fill.values)
        target = out.file("fill/state_filled.npz")
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(target, buffer.getvalue())
    comm.barrier()
    if not figures:
        return
    fig = new_figure(figsize=(3.8, 6.0))
    if comm.rank == 0:
        _filled_map(fig, fill, geometry, units)
    out.save_figure("fill/abar_filled.png", fig)
    fig = new_figure(figsize=(5.0, 3.2))
    if comm.rank == 0:
        ax = fig.add_subplot()
        for j, ph in enumerate(heaps.phases):
            for i, L in enumerate(heaps.lengths[1:], start=1):
                ax.plot(heaps.x, heaps.profiles[j, i] @ fill.values, lw=0.8,
                        ls="-" if j == 0 else "--",
                        color=f"C{(i - 1) % 10}", label=f"{ph.name}, L_h = {L / MM:.0f} mm")
        ax.set_xlabel("x~ (0: feed zone, 1: wall)")
        ax.set_ylabel(f"deposited mean size ({units})")
        ax.legend(fontsize=6, ncol=2)
    out.save_figure("fill/deposits.png", fig)


def _filled_map(fig, fill: FillStage, geometry, units: str) -> None:
    from matplotlib.collections import PolyCollection

    filled = fill.filled
    W = geometry.hopper.W
    sel = np.flatnonzero(filled.filled)
    polys = [filled.cells[k] / MM for k in sel]
    mirror = [np.column_stack([W / MM - p[:, 0], p[:, 1]]) for p in polys]
    values = filled.mean(fill.values)[sel]
    ax = fig.add_subplot()
    coll = PolyCollection(polys + mirror, array=np.concatenate([values, values]),
                          cmap="viridis", edgecolors="face", linewidths=0.2)
    ax.add_collection(coll)
    fig.colorbar(coll, ax=ax, label=f"mean size ({units})")
    fg, z_end = filled.geometry, filled.z_end
    x = np.array([0.0, fg.x_f, W - fg.x_f, W])
    x[0] = float(fg.wall_end(z_end))
    x[-1] = W - x[0]
    z = np.array([z_end - (fg.x_f - x[0]) * fg.tan_phi, z_end, z_end,
                  z_end - (fg.x_f - x[0]) * fg.tan_phi])
    ax.plot(x / MM, z / MM, "w-", lw=0.8, label="fill surface")
    v = geometry.polygon(geometry.z_c0)
    corner = geometry.corner(geometry.z_c0)
    ax.plot(np.array([corner[0], W / 2, W - corner[0]]) / MM,
            np.array([corner[1], geometry.z_c0, corner[1]]) / MM, "r--", lw=0.8,
            label="discharge V")
    hop = geometry.hopper
    wall = np.array([(0.0, max(v[:, 1].max(), z.max()) + 0.02), (0.0, hop.H_c), (geometry.x1, 0.0),
                     (W - geometry.x1, 0.0), (W, hop.H_c),
                     (W, max(v[:, 1].max(), z.max()) + 0.02)])
    ax.plot(wall[:, 0] / MM, wall[:, 1] / MM, "k-", lw=1.0)
    ax.set_aspect("equal")
    ax.set_xlim(-5, W / MM + 5)
    ax.set_ylim(-5, (max(v[:, 1].max(), z.max()) + 0.03) / MM)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.legend(fontsize=6, loc="lower right")
    ax.set_title(f"filled: t = {filled.t_end:.0f} s")


def spread(profile: dict[str, np.ndarray]) -> dict[str, float]:
    """Discharge-profile spread: max |a_d/a_t - 1| and the volume-weighted standard deviation
    of a_d/a_t over V_d/V_t (ch. 4 §4.6: does a modulated fill discharge mixed?)."""
    r = np.asarray(profile["ratio"], dtype=float)
    w = np.asarray(profile["increments"], dtype=float).sum(axis=1)
    ok = np.isfinite(r) & (w > 0.0)
    if not np.any(ok):
        return {"max_deviation": 0.0, "std": 0.0, "rms_deviation": 0.0}
    r, w = r[ok], w[ok]
    mean = float(np.dot(w, r) / w.sum())
    return {"max_deviation": float(np.max(np.abs(r - 1.0))),
            "std": math.sqrt(float(np.dot(w, (r - mean) ** 2) / w.sum())),
            "rms_deviation": math.sqrt(float(np.dot(w, (r - 1.0) ** 2) / w.sum()))}
