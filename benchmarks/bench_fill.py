"""Fill + discharge benchmark: the fig. 5.7 pipeline's error against run time.

The case is ``demos/hopper_fill_fig57.toml`` (the seed's figs. 5.5-5.7: a log-normal mixture,
0.5 <= a~ <= 2, centre-filled at 1600 mm^2/s, then discharged from the V as far as the geometry
allows). Each setting ``h_layer:h_bulk:dt:heights:d_alpha`` (mm, mm, s, sampled heap lengths
of the fill, species class width in a~; the bulk-velocity solve uses ``min(h_layer, 5 mm)``)
runs the whole pipeline (fill, hand-over, discharge). Observables against the reference
setting (``--reference``, normally the finest run):

* the discharge profile a_d/a_t at V_d/V_t = 0.02 ... 0.97: the largest difference (the target:
  1 % = 0.01), also relative to the reference's largest deviation from 1;
* the nine-sample means of fig. 5.10b: the largest difference;
* the crossover V_d/V_t.

Costs: wall time, CPU time of rank 0 (``time.process_time``: the machine is shared, so the CPU
time is the comparable number), the fill's share, the load average before and after. Each run is
saved to ``--save/<setting>.json`` (its outputs in ``run_<setting>``); a setting whose file
exists is not rerun, so the reference is computed once.

Usage (one command; ``--quick``: a coarse 8-species pair in a few minutes)::

    mpirun -n 2 python benchmarks/bench_fill.py [--quick] [--save DIR]
    mpirun -n 2 python benchmarks/bench_fill.py --reference 4:10:0.01:16:0.03 \\
        --settings 12:30:0.04:4:0.1 8:20:0.02:8:0.06 6:15:0.02:8:0.03
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import json
import os
import time
import tomllib
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femseg.config import validate
from femseg.errors import RunFailed
from femseg.output import OutputDir
from femseg.scenes import hopper

HERE = Path(__file__).parent
FRACTIONS = np.linspace(0.02, 0.97, 96)
QUICK = ("8:20:0.02:8:0.2", ["12:40:0.05:2:0.2", "10:25:0.04:4:0.2"])
DEFAULT = ("4:10:0.01:16:0.03", ["12:30:0.04:4:0.1", "10:25:0.04:4:0.06", "8:20:0.02:8:0.06",
                                 "6:15:0.02:8:0.1", "6:15:0.02:4:0.03", "6:15:0.02:8:0.03"])


def scene(setting: str) -> dict:
    """The fig. 5.7 scene file at one resolution setting."""
    h_layer, h_bulk, dt, heights, d_alpha = setting.split(":")
    raw = tomllib.loads((HERE.parent / "demos" / "hopper_fill_fig57.toml").read_text())
    raw.pop("scene")
    raw["mixture"]["d_alpha"] = float(d_alpha)
    raw["fill"]["heights"] = int(heights)
    raw["numerics"].update(h_layer=float(h_layer), h_bulk=float(h_bulk), dt=float(dt),
                           h_kinematics=min(float(h_layer), 5.0))
    raw["run"].update(times=[0.0], layer_times=[2.4], checkpoint_every=100000)
    raw["outputs"] = {"fields": False, "figures": False, "profiles": True}
    return raw


def _plain(value):
    """JSON for NumPy values in a summary (arrays as lists, scalars as numbers)."""
    return value.tolist() if hasattr(value, "tolist") else str(value)


def run_setting(setting: str, *, save: Path) -> dict:
    comm = MPI.COMM_WORLD
    name = setting.replace(":", "_").replace(".", "p")
    result_file = save / f"{name}.json"
    if result_file.is_file():
        return json.loads(result_file.read_text())
    params = validate(scene(setting), hopper.SCHEMA)
    out = OutputDir.create(save / f"run_{name}", overwrite=True, comm=comm)
    load_before = os.getloadavg()
    start, cpu = time.perf_counter(), time.process_time()
    try:
        summary = hopper.run(params, out, comm=comm, quiet=True)
    except RunFailed:  # a failed check: the run's summary (status "failed") has its results
        summary = comm.bcast(json.loads((out.path / "summary.json").read_text())
                             if comm.rank == 0 else None, root=0)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    d = summary["discharge"]
    ratio = np.interp(FRACTIONS, d["V_d_over_V_t"], d["a_d_over_a_t"])
    fill = summary["fill"]
    bounds = summary.get("checks", {}).get("bounds", {}).get("value", [float("nan")] * 2)
    result = {"setting": setting, "ranks": comm.size, "status": summary["status"],
              "c_min": bounds[0],
              "steps": summary["solver"]["steps"], "species": summary["species"]["n"],
              "cells_initial": summary["mesh"]["cells"], "remeshes": summary["remesh"]["count"],
              "V_d_over_V_t": summary["time"]["V_d_over_V_t"], "ratio": ratio.tolist(),
              "samples": summary["samples"]["mean_over_a_t"], "crossover": d["crossover"],
              "spread": d["spread"], "a_t": d["a_t"], "budget_worst": summary["budget"]["worst"],
              "fill_budget": fill["budget"]["worst"], "sum_drift": summary["sum_drift"],
              "cost": {"wall_s": wall, "cpu_s_rank0": cpu, "fill_wall_s": fill["wall_time_s"],
                       "fill_heaps_cpu_s": fill["cpu_s_heaps"],
                       "load_before": load_before, "load_after": os.getloadavg()}}
    if comm.rank == 0:
        result_file.write_text(json.dumps(result, indent=1, default=_plain))
    return comm.bcast(result, root=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", default=DEFAULT[0])
    parser.add_argument("--settings", nargs="+", default=DEFAULT[1])
    parser.add_argument("--save", default="/tmp/fill_bench")
    parser.add_argument("--quick", action="store_true",
                        help=f"reference {QUICK[0]}, settings {' '.join(QUICK[1])}")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    if args.quick:
        args.reference, args.settings = QUICK
        args.save = args.save + "_quick"
    save = Path(args.save)
    if comm.rank == 0:
        save.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    ref = run_setting(args.reference, save=save)
    rows = []
    for setting in [*args.settings, args.reference]:
        r = ref if setting == args.reference else run_setting(setting, save=save)
        dev = float(np.max(np.abs(np.asarray(ref["ratio"]) - 1.0)))
        err = float(np.max(np.abs(np.asarray(r["ratio"]) - np.asarray(ref["ratio"]))))
        samples = float(np.max(np.abs(np.asarray(r["samples"]) - np.asarray(ref["samples"]))))
        rows.append({**r, "profile_error": err, "profile_error_rel": err / max(dev, 1e-300),
                     "samples_error": samples})
    if comm.rank == 0:
        lines = [
            (f"ranks {comm.size}; load average (1 min) {rows[0]['cost']['load_before'][0]:.1f} "
             f"before the first run, {rows[-1]['cost']['load_after'][0]:.1f} after the last"),
            "",
            ("| h_layer:h_bulk:dt:heights:d_alpha | species | cells | steps | wall s | CPU s "
             "(rank 0) | fill s | max err a_d/a_t (rel) | 9-sample err | crossover | status "
             "(c_min) |"),
            "|---|---|---|---|---|---|---|---|---|---|---|"]
        for row in rows:
            c = row["cost"]
            cross = "-" if row["crossover"] is None else f"{row['crossover']:.3f}"
            lines.append(
                f"| {row['setting']} | {row['species']} | {row['cells_initial']} | "
                f"{row['steps']} | {c['wall_s']:.0f} | {c['cpu_s_rank0']:.0f} | "
                f"{c['fill_wall_s']:.1f} | {row['profile_error']:.2e} "
                f"({row['profile_error_rel']:.2f}) | {row['samples_error']:.2e} | {cross} | "
                f"{row['status']} ({row.get('c_min', float('nan')):.1e}) |")
        text = "\n".join(lines)
        print(text)
        (save / "table.md").write_text(text + "\n")
        (save / "summary.json").write_text(json.dumps(rows, indent=1, default=_plain))


if __name__ == "__main__":
    main()
