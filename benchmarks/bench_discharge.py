"""Hopper discharge benchmark: error against run time over mesh and step, and the cost breakdown.

The seed's well-mixed case (``demos/hopper_discharge.toml``: 33 species, log-normal sizes) is run
from t = 0 as far as the geometry allows (V_d/V_t = 0.98) for each setting
``h_layer:h_bulk:dt`` (mm, mm, s; the bulk-velocity solve uses ``min(h_layer, 5 mm)``). Two
observables are compared with the reference setting (``--reference``, normally the finest run):

* the discharge profile a_d/a_t against V_d/V_t (fig. 5.7), sampled at V_d/V_t = 0.02 ... 0.97:
  the largest difference, also relative to the largest deviation of the reference from 1;
* the mean-size field at t = 3 s (fig. 5.2): RMS difference at the reference's nodes, relative to
  the reference's range of a_bar.

The cost of each run is split into species assembly (the shared operator, the segregation
term and the right-hand sides of every species), the Krylov solves, mesh motion, kinematics
updates and remeshing (build + transfer), measured by wrapping the solver methods in this
process (rank 0's times; ``mpirun -n 2`` for the 2-rank numbers).

Usage::

    mpirun -n 2 python benchmarks/bench_discharge.py --reference 4:10:0.01 \\
        --settings 10:25:0.04 8:20:0.03 6:15:0.02 --save /tmp/discharge_bench

Each run's results are saved to ``--save/<setting>.json`` (and its outputs to ``run_<setting>``); a
setting whose file exists is not rerun (so the reference is computed once). ``--species`` changes the class
width (``--d-alpha``); ``--quick`` runs two coarse settings of a 4-species mixture.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import json
import time
import tomllib
from collections import defaultdict
from pathlib import Path

import numpy as np
from mpi4py import MPI
from scipy.interpolate import LinearNDInterpolator

from femseg import linear, motion, problem
from femseg.config import validate
from femseg.output import OutputDir
from femseg.scenes import hopper

HERE = Path(__file__).parent
FRACTIONS = np.linspace(0.02, 0.97, 96)


class Timers:
    """Wall time spent inside wrapped functions (collected on every rank, reported for rank 0)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._restore: list = []

    def wrap(self, owner, name: str, label: str) -> None:
        original = getattr(owner, name)

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                self.seconds[label] += time.perf_counter() - start
                self.calls[label] += 1

        setattr(owner, name, timed)
        self._restore.append((owner, name, original))

    def unwrap(self) -> None:
        for owner, name, original in reversed(self._restore):
            setattr(owner, name, original)
        self._restore.clear()


def instrument() -> Timers:
    t = Timers()
    t.wrap(linear.LinearSolver, "assemble_base", "assembly_base")
    t.wrap(linear.LinearSolver, "update_matrix", "assembly_segregation")
    t.wrap(linear.LinearSolver, "assemble_vector", "assembly_rhs")
    t.wrap(linear.LinearSolver, "solve", "solve_total")
    t.wrap(motion.MeshMotion, "solve", "motion")
    t.wrap(problem, "transfer", "remesh_transfer")  # as MovingProblem calls it
    return t


def scene(setting: str, *, d_alpha: float, t_out: float) -> dict:
    h_layer, h_bulk, dt = (float(v) for v in setting.split(":"))
    raw = tomllib.loads((HERE.parent / "demos" / "hopper_discharge.toml").read_text())
    raw.pop("scene")
    raw["mixture"]["d_alpha"] = d_alpha
    raw["numerics"].update(h_layer=h_layer, h_bulk=h_bulk, dt=dt,
                           h_kinematics=min(h_layer, 5.0))
    raw["run"].update(times=[0.0, t_out], layer_times=[t_out], checkpoint_every=100000)
    raw["outputs"] = {"fields": False, "figures": False, "profiles": True}
    return raw


def run_setting(setting: str, *, d_alpha: float, t_out: float, save: Path) -> dict:
    comm = MPI.COMM_WORLD
    name = setting.replace(":", "_").replace(".", "p")
    result_file = save / f"{name}.json"
    if result_file.is_file():
        return json.loads(result_file.read_text())
    params = validate(scene(setting, d_alpha=d_alpha, t_out=t_out), hopper.SCHEMA)
    out = OutputDir.create(save / f"run_{name}", overwrite=True, comm=comm)
    timers = instrument()
    start, cpu = time.perf_counter(), time.process_time()
    try:
        summary = hopper.run(params, out, comm=comm, quiet=True)
    finally:
        timers.unwrap()
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    sec = dict(timers.seconds)
    assembly_in_solve = sec.get("assembly_segregation", 0.0)
    cost = {
        "wall_s": wall, "cpu_s_rank0": cpu,
        "assembly_s": sec.get("assembly_base", 0.0) + sec.get("assembly_segregation", 0.0)
        + sec.get("assembly_rhs", 0.0),
        "krylov_s": sec.get("solve_total", 0.0) - assembly_in_solve,
        "motion_s": sec.get("motion", 0.0),
        "kinematics_s": summary["timing"]["kinematics"],
        "remesh_s": summary["timing"]["remesh_build"] + sec.get("remesh_transfer", 0.0),
        "bulk_solve_s": summary["timing"]["bulk_solve"],
    }
    steps, n = summary["solver"]["steps"], summary["species"]["n"]
    cost["per_species_step_ms"] = {k.removesuffix("_s"): 1e3 * cost[k] / (steps * n)
                                   for k in ("assembly_s", "krylov_s")}
    cost["per_step_ms"] = {k.removesuffix("_s"): 1e3 * cost[k] / steps
                           for k in ("motion_s", "kinematics_s", "remesh_s")}
    ratio = np.interp(FRACTIONS, summary["discharge"]["V_d_over_V_t"],
                      summary["discharge"]["a_d_over_a_t"])
    result = {"setting": setting, "ranks": comm.size, "steps": steps, "species": n,
              "cells_initial": summary["mesh"]["cells"], "remeshes": summary["remesh"]["count"],
              "V_d_over_V_t": summary["time"]["V_d_over_V_t"],
              "budget_worst": summary["budget"]["worst"], "sum_drift": summary["sum_drift"],
              "ratio": ratio.tolist(), "cost": cost,
              "field": str(out.path / "fields" / f"state_t{t_out:g}.npz")}
    if comm.rank == 0:
        result_file.write_text(json.dumps(result, indent=1))
    return comm.bcast(result, root=0)


def field_error(path: str, reference: str) -> float:
    """RMS of a_bar(run) - a_bar(reference) at the reference's nodes, over the reference range."""
    def mean_size(file):
        with np.load(file) as d:
            pts = np.column_stack([d["x_mm"], d["z_mm"]])
            return pts, d["C"] @ d["values"] / d["C"].sum(axis=1)

    p_ref, a_ref = mean_size(reference)
    p, a = mean_size(path)
    values = LinearNDInterpolator(p, a)(p_ref)
    keep = np.isfinite(values)
    return float(np.sqrt(np.mean((values[keep] - a_ref[keep]) ** 2)) / np.ptp(a_ref))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # reference 4:10:0.01: the finer 3:7.5:0.005 leaves the bounds (c_min -0.041, measured)
    parser.add_argument("--reference", default="4:10:0.01")
    parser.add_argument("--settings", nargs="+", default=["10:25:0.04", "8:20:0.03",
                                                          "6:15:0.02"])
    parser.add_argument("--d-alpha", type=float, default=0.03, help="class width (0.03: 33)")
    parser.add_argument("--t-field", type=float, default=3.0, help="time of the field error")
    parser.add_argument("--save", default="/tmp/discharge_bench")
    parser.add_argument("--quick", action="store_true", help="two coarse runs, 4 species")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    if args.quick:
        args.reference, args.settings, args.d_alpha = "8:20:0.02", ["12:40:0.05"], 0.25
    save = Path(args.save)
    if comm.rank == 0:
        save.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    ref = run_setting(args.reference, d_alpha=args.d_alpha, t_out=args.t_field, save=save)
    rows = []
    for setting in [args.reference, *args.settings]:
        r = ref if setting == args.reference else run_setting(
            setting, d_alpha=args.d_alpha, t_out=args.t_field, save=save)
        dev = np.max(np.abs(np.asarray(ref["ratio"]) - 1.0))
        err = float(np.max(np.abs(np.asarray(r["ratio"]) - np.asarray(ref["ratio"]))))
        fe = field_error(r["field"], ref["field"]) if comm.rank == 0 else 0.0
        rows.append({**{k: r[k] for k in ("setting", "ranks", "steps", "species", "remeshes",
                                           "cells_initial", "V_d_over_V_t", "budget_worst",
                                           "sum_drift", "cost")},
                     "profile_error": err, "profile_error_rel": err / max(dev, 1e-300),
                     "field_error_rel": comm.bcast(fe, root=0)})
    if comm.rank == 0:
        print("| h_layer:h_bulk:dt | cells | steps | remeshes | wall s | assembly | krylov | "
              "motion | remesh | max err a_d/a_t (rel) | t=3 s field err |")
        for row in rows:
            c = row["cost"]
            print(f"| {row['setting']} | {row['cells_initial']} | {row['steps']} | "
                  f"{row['remeshes']} | {c['wall_s']:.1f} | {c['assembly_s']:.1f} | "
                  f"{c['krylov_s']:.1f} | {c['motion_s']:.1f} | {c['remesh_s']:.1f} | "
                  f"{row['profile_error']:.2e} ({row['profile_error_rel']:.2f}) | "
                  f"{row['field_error_rel']:.2e} |")
        (save / "summary.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
