"""Fig. 4.4 of the seed: layer-pair spacing Delta H / d_bar against the volume fed per cycle.

Switching model with the fig. 4.2 groups and feeds, the durations scaled together:
t_f = 5, 10, 15 s at q_f = 23.6 cm^2/s and t_s = 20, 40, 60 s at q_s = 2.0 cm^2/s (so
tau_f = 2, 4, 6 and tau_s = 1.6, 3.2, 4.8 with the printed Lambda, Pe). Delta H is *measured* from
each computed stratified heap (autocorrelation of the deposit columns,
:func:`femseg.scenes.modulated_heap.layer_spacing`) and checked against mass conservation,
Delta H = (q_f t_f + q_s t_s)/L, to within one deposit cell; d_bar = (d_s + d_l)/2 = 1.25 mm.

Run (serial or ``mpirun -n 2``)::

    python demos/modulated_fig44.py [--out runs/modulated_fig44] [--cycles 5]

Writes ``<out>/case_<k>/`` (each a full scene run), ``<out>/fig44.png`` and ``<out>/fig44.json``.
With ``CI`` set: 4 cycles at dt = 0.04.

Resolution: 100 x 40 graded cells (the scene's default; 80 x 40 undershoots by 9e-4 at the feed
corner in the slow phase, 40 x 20 by 2.5e-2), dt = 0.02, so every case stays within
[-1e-3, 1 + 1e-3] and its run is "complete" (measured extremes in README, fig. 4.4).
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per rank)

import argparse
import json
import os
from pathlib import Path

from mpi4py import MPI

from femseg.config import validate
from femseg.output import OutputDir, new_figure
from femseg.scenes import modulated_heap as mh

CASES = ((5.0, 20.0), (10.0, 40.0), (15.0, 60.0))
Q_F, Q_S = 2360.0, 200.0  # mm^2/s


def scene(t_f: float, t_s: float, cycles: int, ci: bool) -> dict:
    scale = t_f / 5.0
    return {
        "heap": {"W": 690.0, "T": 12.0},
        "phase": [{"name": "fast", "Lambda": 0.65, "Pe": 28.0, "tau": 2.0 * scale, "q": Q_F,
                   "t": t_f},
                  {"name": "slow", "Lambda": 3.71, "Pe": 5.9, "tau": 1.6 * scale, "q": Q_S,
                   "t": t_s}],
        "run": {"cycles": cycles, "snapshots": [float(cycles)]},
        "numerics": {"nx": 100, "nz": 40, "dt": 0.04 if ci else 0.02},
        "outputs": {"fields": False},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/modulated_fig44")
    parser.add_argument("--cycles", type=int, default=5)
    args = parser.parse_args()
    ci = bool(os.environ.get("CI"))
    cycles = 4 if ci else args.cycles
    comm = MPI.COMM_WORLD
    root = Path(args.out)
    rows = []
    for k, (t_f, t_s) in enumerate(CASES):
        out = OutputDir.create(root / f"case_{k}", overwrite=True, comm=comm)
        summary = mh.run(validate(scene(t_f, t_s, cycles, ci), mh.SCHEMA), out, comm=comm,
                         quiet=True)
        sp = summary["layer_spacing"]
        d_bar = summary["groups"]["d_bar_mm"]
        volume = Q_F * t_f + Q_S * t_s
        rows.append({"t_f": t_f, "t_s": t_s, "volume_mm2": volume,
                     "volume_cm3": volume * 12.0 / 1000.0, "measured_mm": sp["mean"],
                     "expected_mm": sp["expected"], "difference_mm": sp["difference"],
                     "cell_mm": sp["cell"], "periods_mm": sp["periods"],
                     "measured_over_d_bar": sp["mean"] / d_bar,
                     "delta_x_mm": summary["interpenetration"]["mean_delta_x_mm"]})
    if comm.rank == 0:
        (root / "fig44.json").write_text(json.dumps(rows, indent=2))
        fig = new_figure(figsize=(4.8, 3.4))
        ax = fig.add_subplot()
        v = [r["volume_cm3"] for r in rows]
        ax.plot(v, [r["measured_over_d_bar"] for r in rows], "kD", label="computed heap")
        ax.plot(v, [r["expected_mm"] / 1.25 for r in rows], "r-", label="(q_f t_f + q_s t_s)/L")
        ax.set_xlabel("volume fed per cycle (cm^3, T = 1.2 cm)")
        ax.set_ylabel("Delta H / d_bar")
        ax.legend(fontsize=8)
        fig.savefig(root / "fig44.png", dpi=150)
        for r in rows:
            print(json.dumps(r))


if __name__ == "__main__":
    main()
