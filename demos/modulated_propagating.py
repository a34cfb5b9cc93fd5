"""Beyond the seed (its open question, sec. 4.6): fig. 4.2's modulated feed with propagating fronts.

Both models are run on the same physical inputs — 0.5/2 mm, q_f = 23.6 cm^2/s for 5 s,
q_s = 2.0 cm^2/s for 20 s, W = L = 0.69 m, one layer thickness delta = 10 d_bar = 12.5 mm and
D from eq. 5.5 at each phase's layer-mean shear:

* ``switching``: (Lambda, Pe, time scale) of each phase everywhere at once (sec. 4.3);
* ``propagating``: every feed change launches a front x_f = sqrt(C (t - t_k)) and the local flux
  q(x, t) of eqs. 4.6-4.8 (superposed, :class:`femseg.kinematics.modulated.PropagatingFlux`;
  A = C/2, C = W^2/4 s) drives the layer in the frame of the local surface: deposition where
  dq/dx < 0, erosion of the earlier deposit where dq/dx > 0 (behind a fast -> slow front).

Compared: the stratified heaps, the layer spacing Delta H (measured; mass conservation gives
(q_f t_f + q_s t_s)/L = 22.9 mm for both) and the interpenetration length Delta x.

Run (serial or ``mpirun -n 2``)::

    python demos/modulated_propagating.py [--out runs/modulated_propagating] [--cycles 6]

Writes ``<out>/switching/``, ``<out>/propagating/`` (full scene runs), ``<out>/compare.png`` and
``<out>/compare.json``. With ``CI`` set: 3 cycles on a coarse mesh.

With delta = 12.5 mm the layer's interior small/large boundary is sharp (Lambda gamma~ Pe ~ 74);
each fast front steepens it obliquely across the layer, and the SUPG step
(``numerics.limiter = "none"``) undershoots there (first cycle: c_min = -0.038 at 40 x 80,
-0.0135 at 80 x 80, -0.0104 at 160 x 80, -0.0099 at 80 x 160): the propagating run ended
"failed" on its bounds check. Both models therefore run with the flux-corrected step
(``limiter = "fct"``, :mod:`femseg.flux_correction`): both are "complete" (measured 2026-12-15 at
80 x 80: propagating c within [5.8e-7, 1 - 5.8e-7], switching [1.5e-5, 1 - 1.5e-5]). A run that
leaves the bounds still ends "failed" and the script exits 3.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per rank)

import argparse
import json
import os
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femseg.config import validate
from femseg.output import OutputDir, new_figure
from femseg.scenes import modulated_heap as mh


def scene(model: str, cycles: int, ci: bool) -> dict:
    return {
        "heap": {"W": 690.0, "T": 12.0},
        "phase": [{"name": "fast", "q": 2360.0, "t": 5.0}, {"name": "slow", "q": 200.0,
                                                             "t": 20.0}],
        "run": {"model": model, "cycles": cycles, "snapshots": [float(cycles)]},
        "front": {"t_reach": 4.0},
        "numerics": {"nx": 40 if ci else 80, "nz": 24 if ci else 80,
                     "dt": 0.05 if ci else (0.04 if model == "propagating" else 0.02),
                     "limiter": "fct"},
        "outputs": {"fields": False},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/modulated_propagating")
    parser.add_argument("--cycles", type=int, default=6)
    args = parser.parse_args()
    ci = bool(os.environ.get("CI"))
    cycles = 3 if ci else args.cycles
    comm = MPI.COMM_WORLD
    root = Path(args.out)
    result, images = {}, {}
    for model in ("switching", "propagating"):
        out = OutputDir.create(root / model, overwrite=True, comm=comm)
        summary = mh.run_recorded(validate(scene(model, cycles, ci), mh.SCHEMA), out, comm=comm)
        pen = summary["interpenetration"]
        result[model] = {
            "delta_H_mm": summary["layer_spacing"]["mean"],
            "delta_H_expected_mm": summary["layer_spacing"]["expected"],
            "delta_H_periods_mm": summary["layer_spacing"].get("periods"),
            "delta_x_mm": pen["mean_delta_x_mm"], "delta_x_tilde_per_cycle": pen["delta_x_tilde"],
            "x_b_range": [pen["x_min"], pen["x_max"]],
            "eroded_fraction": float(np.sum(summary["budget"]["eroded"])
                                     / np.sum(summary["budget"]["fed"])),
            "c_range": [summary["concentration"]["min"], summary["concentration"]["max"]],
            "budget_worst": summary["budget"]["worst"], "run_time_s": summary.get("run_time_s"),
            "status": summary["status"], "failed_checks": summary.get("failed_checks", [])}
        if comm.rank == 0:
            data = np.genfromtxt(out.path / "heap.csv", delimiter=",", skip_header=1)
            images[model] = (data[:, 0], data[:, 1:])
    if comm.rank == 0:
        (root / "compare.json").write_text(json.dumps(result, indent=2))
        fig = new_figure(figsize=(10.0, 3.6))
        for k, (model, (H, img)) in enumerate(images.items()):
            ax = fig.add_subplot(1, 2, k + 1)
            art = ax.pcolormesh(np.linspace(0, 690.0, img.shape[1]), H, img, shading="nearest",
                                cmap="gray", vmin=0, vmax=1)
            r = result[model]
            ax.set_title(f"{model} ({r['status']}, c_min {r['c_range'][0]:.2g}): Delta H = "
                         f"{r['delta_H_mm'] or float('nan'):.2f} mm, "
                         f"Delta x = {r['delta_x_mm'] or float('nan'):.0f} mm", fontsize=8)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("height (mm)")
        fig.colorbar(art, ax=fig.axes, label="c_small")
        fig.savefig(root / "compare.png", dpi=140)
        print(json.dumps(result, indent=1))
    failed = [f"{m} ({', '.join(r['failed_checks'])})" for m, r in result.items()
              if r["status"] != "complete"]
    if failed:
        if comm.rank == 0:
            print(f"FAILED: {'; '.join(failed)} failed its checks (outputs kept, qualitative "
                  "only)")
        raise SystemExit(3)


if __name__ == "__main__":
    main()
