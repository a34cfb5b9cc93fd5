"""Transient polydisperse segregation in a half-full rotating tumbler (sec. 3.4, figs. 3.6-3.7).

The dimensionless problem (eq. 3.11 re-derived), its scene-file schema and its discretisation
are in :mod:`femseg.scenes.tumbler_problem`; this module runs it.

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
from dataclasses import replace
from typing import Any

import numpy as np
from mpi4py import MPI

from femseg.config import Params, validate
from femseg.output import FieldWriter, OutputDir, new_figure
from femseg.scenes.base import SceneRun
from femseg.scenes.tumbler_output import (
    SteadyState,
    gather_nodal,
    layer_bottom_on_line,
    map_figure,
    profile_figure,
    property_label,
    rmsd,
    rotation_text,
    steady_figure,
)
from femseg.scenes.tumbler_problem import SCHEMA, TWO_PI, TumblerProblem, build_model
from femseg.sizes import Size, register_estimator, species_count, species_key
from femseg.species import PicardOptions, SpeciesSystem
from femseg.timestepping import StepControl, TimeStepper

__all__ = [
    "run",
    "sum_tolerance",
]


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
