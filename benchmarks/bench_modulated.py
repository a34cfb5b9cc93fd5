"""Modulated-heap benchmarks (ch. 4): error against run time. Not a test: nothing here asserts.

Run (serial, or ``mpirun -n 2``; ``--parts`` picks a subset)::

    python benchmarks/bench_modulated.py [--parts fig42 wedge limiter] [--json modulated.json]

* ``fig42``: ten fast/slow cycles of fig. 4.2 (switching model, the printed groups) at several
  (nx, nz, dt); reference: the finest run. Errors: the deposit of the last cycle (max and RMS
  over bottom nodes and steps of |c_small - ref|, the reference interpolated to each run's
  nodes and times), the interpenetration length Delta x of the last cycle and the layer spacing
  Delta H (against mass conservation, exact for every resolution: a check, not an error). Every
  run keeps the strict bounds check [-1e-3, 1 + 1e-3]; a setting that leaves it ends "failed"
  and its row says so (``status``), its errors still measured from the kept outputs.
* ``wedge``: fig. 4.6 (q 35 -> 65 cm^2/s) to t = 4 s at several (nx, n_layer, n_bed, dt, scheme);
  reference: the finest run. Errors: c_small over layer and bed at t = 4 s (max and RMS over the
  coarse run's nodes, the reference evaluated there by linear interpolation on its own mesh),
  and the surface h(x, 4 s).
* ``limiter``: ``numerics.limiter = "none"`` against ``"fct"`` (femseg.flux_correction) in the
  same run: fig. 4.2's ten cycles at 80 x 40 and the demo's 100 x 40 (dt 0.02; errors as in
  ``fig42`` against its reference, 160 x 80, dt 0.01, unlimited) and two cycles of fig. 4.3's
  printed reading (tau = 1) at the demo's 64 x 96, dt 0.01 (c range, status). Each row has the
  run time of both settings and their ratio fct/none.

Timings are wall times of the whole scene run (``run_time_s``, set-up and JIT included) on the
machine as it is; BENCHMARKS.md's numbers are taken on a quiet machine.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per rank)

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from mpi4py import MPI
from scipy.interpolate import LinearNDInterpolator

from femseg.config import validate
from femseg.output import OutputDir
from femseg.scenes import modulated_heap as mh

FIG42 = [{"name": "fast", "Lambda": 0.65, "Pe": 28.0, "tau": 2.0, "q": 2360.0, "t": 5.0},
         {"name": "slow", "Lambda": 3.71, "Pe": 5.9, "tau": 1.6, "q": 200.0, "t": 20.0}]
FIG42_RUNS = [(40, 20, 0.05), (60, 30, 0.03), (80, 40, 0.02), (100, 40, 0.02), (120, 60, 0.0125),
              (160, 80, 0.01)]  # the last is the reference; 100 x 40 the demo's
WEDGE_RUNS = [(46, 16, 20, 0.02, "euler"), (69, 24, 30, 0.01, "euler"),
              (92, 32, 30, 0.0075, "euler"), (138, 48, 40, 0.005, "euler"),
              (138, 48, 40, 0.005, "cn"), (138, 24, 40, 0.005, "euler"),
              (276, 48, 80, 0.0025, "euler")]  # the demo's is the 4th; the last the reference
NO_FILES = {"fields": False, "figures": False, "profiles": True}


def _run(raw: dict, root: Path, name: str) -> tuple[dict, Path]:
    comm = MPI.COMM_WORLD
    out = OutputDir.create(root / name, overwrite=True, comm=comm)
    # a failed check keeps its summary and outputs: measured all the same
    return mh.run_recorded(validate(raw, mh.SCHEMA), out, comm=comm), out.path


def _fig42_run(root: Path, nx: int, nz: int, dt: float, limiter: str | None = None) -> tuple:
    numerics = {"nx": nx, "nz": nz, "dt": dt} | ({"limiter": limiter} if limiter else {})
    raw = {"phase": FIG42, "run": {"cycles": 10}, "outputs": NO_FILES, "numerics": numerics}
    summary, path = _run(raw, root, f"fig42_{nx}x{nz}_dt{dt:g}_{limiter or 'default'}")
    with np.load(path / "deposits.npz") as d:
        dep, rows_t, x = d["deposit"], d["rows"][:, 0], d["x"]
    return summary, dep[:, :, 0] / dep.sum(axis=2), rows_t, x


def _fig42_errors(run: tuple, ref: tuple) -> dict:
    """Errors of the last of ten cycles against the reference run (see the module docstring)."""
    summary, c, t, x = run
    ref_summary, ref_c, ref_t, ref_x = ref
    last = t > 9 * 3.6  # the cycle period in t~
    # reference at this run's (t, x): linear in x, then in t
    on_x = np.array([np.interp(x, ref_x, row) for row in ref_c])
    ref_at = np.array([np.interp(t[last], ref_t, on_x[:, j]) for j in range(x.size)]).T
    err = np.abs(c[last] - ref_at)
    pen, ref_pen = summary["interpenetration"], ref_summary["interpenetration"]
    return {"status": summary["status"], "run_time_s": summary.get("run_time_s"),
            "deposit_max_err": float(err.max()),
            "deposit_rms_err": float(np.sqrt(np.mean(err**2))),
            "delta_x_last": pen["delta_x_tilde"][-1],
            "delta_x_err": abs(pen["delta_x_tilde"][-1] - ref_pen["delta_x_tilde"][-1]),
            "spacing_minus_mass_conservation_mm": summary["layer_spacing"]["difference"],
            "c_range": [summary["concentration"]["min"], summary["concentration"]["max"]]}


def limiter(root: Path) -> list[dict]:
    ref = _fig42_run(root, 160, 80, 0.01, "none")
    rows = []
    for nx, nz, dt in ((80, 40, 0.02), (100, 40, 0.02)):
        pair = {lim: _fig42_errors(_fig42_run(root, nx, nz, dt, lim), ref)
                for lim in ("none", "fct")}
        rows.append({"case": f"fig42 {nx}x{nz} dt {dt:g}", **pair,
                     "time_ratio_fct_none": pair["fct"]["run_time_s"]
                     / pair["none"]["run_time_s"]})
    pair = {}
    for lim in ("none", "fct"):
        raw = {"phase": [{"name": "fast", "Lambda": 2.0, "Pe": 60.0, "tau": 1.0},
                         {"name": "slow", "Lambda": 0.067, "Pe": 60.0, "tau": 1.0}],
               "run": {"cycles": 2, "initial": "mixed"}, "outputs": NO_FILES,
               "numerics": {"nx": 64, "nz": 96, "dt": 0.01, "preconditioner": "lu",
                            "limiter": lim}}
        summary, _ = _run(raw, root, f"fig43_printed_tau1_{lim}")
        pair[lim] = {"status": summary["status"], "run_time_s": summary.get("run_time_s"),
                     "c_range": [summary["concentration"]["min"],
                                 summary["concentration"]["max"]]}
    rows.append({"case": "fig43 printed tau 1, 2 cycles, 64x96 dt 0.01", **pair,
                 "time_ratio_fct_none": pair["fct"]["run_time_s"] / pair["none"]["run_time_s"]})
    return rows


def fig42(root: Path) -> list[dict]:
    runs = {key: _fig42_run(root, *key) for key in FIG42_RUNS}
    return [{"nx": key[0], "nz": key[1], "dt": key[2],
             **_fig42_errors(runs[key], runs[FIG42_RUNS[-1]])} for key in FIG42_RUNS]


def wedge(root: Path) -> list[dict]:
    runs = {}
    for nx, nl, nb, dt, scheme in WEDGE_RUNS:
        raw = {"phase": [{"q": 3500.0, "t": 1.0}], "run": {"model": "wedge"},
               "wedge": {"q1": 3500.0, "q2": 6500.0, "times": [0.0, 4.0], "nx": nx,
                         "n_layer": nl, "n_bed": nb, "dt": dt, "scheme": scheme},
               "outputs": NO_FILES}
        summary, path = _run(raw, root, f"wedge_{nx}_{nl}_{nb}_dt{dt:g}_{scheme}")
        data = np.loadtxt(path / "wedge" / "c_small_t4s.csv", delimiter=",", skiprows=1)
        runs[(nx, nl, nb, dt, scheme)] = (summary, data)
    ref_summary, ref_data = runs[WEDGE_RUNS[-1]]
    ref_c = LinearNDInterpolator(ref_data[:, :2], ref_data[:, 2])
    ref_h = np.array(ref_summary["snapshots"]["t4s"]["surface"])
    ref_xh = np.linspace(0.0, 690.0, ref_h.size)
    rows = []
    for key in WEDGE_RUNS:
        summary, data = runs[key]
        cref = ref_c(data[:, :2])
        ok = np.isfinite(cref)
        err = np.abs(data[ok, 2] - cref[ok])
        h = np.array(summary["snapshots"]["t4s"]["surface"])
        xh = np.linspace(0.0, 690.0, h.size)
        rows.append({"nx": key[0], "n_layer": key[1], "n_bed": key[2], "dt": key[3],
                     "scheme": key[4], "status": summary["status"],
                     "run_time_s": summary["run_time_s"], "c_max_err": float(err.max()),
                     "c_rms_err": float(np.sqrt(np.mean(err**2))),
                     "surface_max_err_mm": float(np.abs(h - np.interp(xh, ref_xh, ref_h)).max()),
                     "budget_worst": summary["budget"]["worst"],
                     "c_range": [summary["concentration"]["min"],
                                 summary["concentration"]["max"]],
                     "front_measured_2s_mm": summary["snapshots"].get("t2s", {}).get(
                         "front_measured_mm")})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="+", default=["fig42", "wedge"],
                        choices=["fig42", "wedge", "limiter"])
    parser.add_argument("--json", default=None)
    parser.add_argument("--out", default=None, help="keep the runs here (default: a temp dir)")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    tmp = None
    if args.out is None:
        tmp = comm.bcast(tempfile.mkdtemp(prefix="bench_modulated-") if comm.rank == 0 else None)
    root = Path(args.out or tmp)
    results = {"ranks": comm.size}
    for part in args.parts:
        results[part] = {"fig42": fig42, "wedge": wedge, "limiter": limiter}[part](root)
        if comm.rank == 0:
            for row in results[part]:
                print(part, json.dumps(row))
    if comm.rank == 0 and args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
