"""Tumbler benchmark: error of <a~> after one rotation against run time, over mesh and step.

Each setting ``h_layer:h_bed:dt`` is run from the well-mixed start to ``--rotations`` rotations
with Crank–Nicolson (or ``--scheme``); <a~> is then sampled on a fixed cloud of points inside
the half disk (a 61 x 31 grid clipped to r~ < 0.97) and on the 45 deg radial line. The error
of a setting is the RMS difference of the cloud samples from the reference setting (the first
one given with ``--reference``, normally the finest run), in units of a~.

Usage (serial or ``mpirun -n 2``)::

    python benchmarks/bench_tumbler.py --case bidisperse --reference 0.005:0.01:0.0025 \\
        --settings 0.04:0.08:0.04 0.01:0.02:0.02 0.01:0.01:0.001 --save /tmp/tumbler_bench

A step ``tolX`` (e.g. ``0.01:0.02:tol1e-3``) runs the adaptive controller (step doubling, RMS
error estimate) to tolerance X from dt = 0.01 instead of a fixed step.

``--smearing H_LAYER:H_BED:DT[:SCHEME] ...`` measures only the one-rotation smearing of a steady
banded pattern (:func:`femseg.scenes.tumbler_problem.rotation_smearing`).

``--quick [STEPS]`` times the 20-species rotation of the scene defaults (0.0075:0.0125:0.0075,
Crank–Nicolson, one Picard sweep) for STEPS steps (default 84, a tenth of a rotation) and prints
the set-up and per-step times: a short same-run comparison of two code versions (run it with
each tree's Python in turn; the numbers of BENCHMARKS.md are the full rotation).

Samples of every run are saved to ``--save/<case>_<setting>.npz``; a setting whose file exists
is not rerun (so the reference is computed once). Results: benchmarks/results/tumbler.md.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femseg.config import validate
from femseg.scenes import tumbler_output, tumbler_problem
from femseg.species import PicardOptions
from femseg.timestepping import StepControl, TimeStepper

CASES = {
    "bidisperse": {"distribution": "discrete", "values": [0.5, 1.5]},
    "poly20": {"distribution": "uniform", "a_min": 0.5, "a_max": 1.5, "d_alpha": 0.05},
}


def cloud() -> np.ndarray:
    """Fixed sample points inside the half disk (r~ < 0.97), shape (n, 3)."""
    x, z = np.meshgrid(np.linspace(-0.97, 0.97, 61), np.linspace(-0.97, -0.005, 31))
    keep = x**2 + z**2 < 0.97**2
    return np.column_stack([x[keep], z[keep], np.zeros(keep.sum())])


def run_setting(case: str, setting: str, *, rotations: float, scheme: str, picard_tol: float,
                supg_tau: str, sweeps: int | None, closure: str = "all",
                assembly: str = "precomputed"):
    h_layer, h_bed, step = setting.split(":")
    h_layer, h_bed = float(h_layer), float(h_bed)
    adaptive = step.startswith("tol")  # "tol1e-3": adaptive CN to RMS tolerance 1e-3
    tol = float(step[3:]) if adaptive else 1e-3
    dt = 0.01 if adaptive else float(step)
    model = tumbler_problem.build_model(validate({"mixture": CASES[case]}, tumbler_problem.SCHEMA))
    comm = MPI.COMM_WORLD
    comm.barrier()
    start = time.perf_counter()
    problem = tumbler_problem.TumblerProblem(model, h_layer=h_layer, h_bed=h_bed, scheme=scheme,
                                             dt=dt, supg_tau=supg_tau,
                                             picard=PicardOptions(tol=picard_tol, sweeps=sweeps),
                                             closure=closure, assembly=assembly)
    system = problem.system
    system.set_state(problem.well_mixed())
    mass0 = problem.integrals.mass(system.C)
    setup = time.perf_counter() - start
    control = StepControl(scheme=scheme, dt=dt, adaptive=adaptive, tol=tol, norm="rms")
    stats = TimeStepper(system, control).run(2 * math.pi * rotations)
    comm.barrier()
    wall = time.perf_counter() - start
    mean = problem.mean_property(system.C_old)
    mass = problem.integrals.mass(system.C_old)
    r, line = tumbler_output.radial_line(101, r_max=0.97)
    return {
        "cloud": tumbler_output.evaluate_at_points(mean, cloud()),
        "line": tumbler_output.evaluate_at_points(mean, line),
        "r": r,
        "wall_s": wall, "setup_s": setup, "dofs": problem.dofs, "cells": problem.cells,
        "species": model.n, "steps": stats["steps"], "picard": stats["picard"],
        "linear": stats["linear"], "ranks": comm.size,
        "mass_error": float((np.abs(mass - mass0) / mass0).max()),
        "sum_drift": system.sum_drift(system.C_old),
    }


def smearing_table(settings: list[str], *, supg_tau: str) -> None:
    """Print the one-rotation smearing of the steady banded pattern for each setting."""
    rows = []
    for setting in settings:
        h_layer, h_bed, dt, *scheme = setting.split(":")
        start = time.perf_counter()
        value = tumbler_problem.rotation_smearing(h_layer=float(h_layer), h_bed=float(h_bed),
                                                  dt=float(dt),
                                                  scheme=scheme[0] if scheme else "cn",
                                                  supg_tau=supg_tau)
        rows.append((setting, value, time.perf_counter() - start))
    if MPI.COMM_WORLD.rank == 0:
        print(f"rotation smearing, SUPG tau {supg_tau}, {MPI.COMM_WORLD.size} rank(s)")
        print("| h_layer:h_bed:dt[:scheme] | smearing | wall s |\n|---|---|---|")
        for setting, value, wall in rows:
            print(f"| {setting} | {value:.4f} | {wall:.1f} |")


def quick(steps: int) -> None:
    """Print set-up and per-step wall times of the scene defaults on poly20 (slowest rank)."""
    comm = MPI.COMM_WORLD
    model = tumbler_problem.build_model(validate({"mixture": CASES["poly20"]},
                                                 tumbler_problem.SCHEMA))
    numerics = validate({}, tumbler_problem.SCHEMA).numerics
    comm.barrier()
    start = time.perf_counter()
    problem = tumbler_problem.TumblerProblem(model, h_layer=numerics.h_layer, h_bed=numerics.h_bed,
                                             dt=numerics.dt, supg_tau=numerics.supg_tau,
                                             picard=PicardOptions(sweeps=numerics.picard_sweeps))
    system = problem.system
    system.set_state(problem.well_mixed())
    comm.barrier()
    setup = time.perf_counter() - start
    TimeStepper(system, StepControl(scheme="cn", dt=numerics.dt)).run(numerics.dt * steps)
    comm.barrier()
    wall = time.perf_counter() - start - setup
    if comm.rank == 0:
        print(f"poly20 {numerics.h_layer:g}:{numerics.h_bed:g}:{numerics.dt:g}, {comm.size} "
              f"rank(s), {problem.dofs} dofs/species: set-up {setup:.2f} s, {steps} steps "
              f"{wall:.2f} s ({1e3 * wall / steps:.1f} ms/step), sum drift "
              f"{system.sum_drift(system.C_old):.2e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=sorted(CASES), default="bidisperse")
    parser.add_argument("--reference", help="h_layer:h_bed:dt of the reference")
    parser.add_argument("--smearing", nargs="+", metavar="H_LAYER:H_BED:DT[:SCHEME]",
                        help="only measure the rotation smearing "
                             "(tumbler_problem.rotation_smearing)")
    parser.add_argument("--quick", nargs="?", type=int, const=84, metavar="STEPS",
                        help="time STEPS steps of the 20-species scene defaults and exit")
    parser.add_argument("--settings", nargs="+", default=[])
    parser.add_argument("--rotations", type=float, default=1.0)
    parser.add_argument("--scheme", default="cn")
    parser.add_argument("--picard-tol", type=float, default=1e-8)
    parser.add_argument("--supg-tau", choices=("steady", "transient"), default="steady")
    parser.add_argument("--picard-sweeps", type=int, default=0,
                        help="fixed Picard sweeps per step (0: iterate to --picard-tol)")
    parser.add_argument("--closure", choices=("all", "eliminate"), default="all")
    parser.add_argument("--assembly", choices=tumbler_problem.ASSEMBLY_MODES,
                        default="precomputed",
                        help="how species matrices are formed (the results agree; speed differs)")
    parser.add_argument("--save", default="/tmp/tumbler_bench")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    if args.quick:
        quick(args.quick)
        return
    if args.smearing:
        smearing_table(args.smearing, supg_tau=args.supg_tau)
        return
    if not args.reference:
        parser.error("--reference is required (or --smearing)")
    save = Path(args.save)
    rows = []
    for k, setting in enumerate([args.reference, *args.settings]):
        is_reference = k == 0  # always iterated to the Picard tolerance
        sweeps = None if is_reference else (args.picard_sweeps or None)
        key = f"{args.case}_{args.scheme}_{args.supg_tau}_tol{args.picard_tol:g}"
        if sweeps:
            key += f"_sweeps{sweeps}"
        if args.closure != "all" and not is_reference:
            key += f"_{args.closure}"
        if args.assembly != "precomputed" and not is_reference:
            key += f"_{args.assembly}"
        name = f"{key}_{setting.replace(':', '_')}"
        path = save / f"{name}_np{comm.size}.npz"
        if is_reference and not path.is_file():  # a reference from any rank count
            path = next(iter(sorted(save.glob(f"{name}_np*.npz"))), path)
        if path.is_file():
            with np.load(path) as data:
                result = {k: data[k] for k in data.files}
            result = {k: (v.item() if v.ndim == 0 else v) for k, v in result.items()}
        else:
            result = run_setting(args.case, setting, rotations=args.rotations,
                                 scheme=args.scheme, picard_tol=args.picard_tol,
                                 supg_tau=args.supg_tau, sweeps=sweeps,
                                 closure="all" if is_reference else args.closure,
                                 assembly="precomputed" if is_reference else args.assembly)
            if comm.rank == 0:
                save.mkdir(parents=True, exist_ok=True)
                np.savez(path, **result)
        rows.append((setting, result))
    ref = rows[0][1]
    if comm.rank != 0:
        return
    print(f"case {args.case}, {args.rotations:g} rotation(s), scheme {args.scheme}, "
          f"SUPG tau {args.supg_tau}, Picard tol {args.picard_tol:g}, "
          f"sweeps {args.picard_sweeps or 'to tol'}, closure {args.closure}, "
          f"assembly {args.assembly}, {comm.size} rank(s); "
          f"reference {args.reference}")
    print("| h_layer:h_bed:dt | dofs/species | steps | Picard/step | wall s | RMS err <a~> | "
          "max err line | mass err | sum drift |")
    print("|---|---|---|---|---|---|---|---|---|")
    for setting, res in rows:
        err = float(np.sqrt(np.nanmean((res["cloud"] - ref["cloud"]) ** 2)))
        line = float(np.nanmax(np.abs(res["line"] - ref["line"])))
        print(f"| {setting} | {res['dofs']} | {res['steps']} | "
              f"{res['picard'] / max(res['steps'], 1):.2f} | {res['wall_s']:.1f} | {err:.2e} | "
              f"{line:.2e} | {res['mass_error']:.1e} | {res['sum_drift']:.1e} |")
    print(json.dumps({s: {"wall_s": r["wall_s"], "dofs": int(r["dofs"])} for s, r in rows}))


if __name__ == "__main__":
    main()
