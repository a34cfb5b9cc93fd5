"""Fig. 4.3 of the seed: the duty cycle tau_f = tau_s below, near and above 1 (switching model).

The seed prints Lambda_f = 2, Pe_f = 60 and Lambda_s = 0.067, Pe_s = 60. A slow feed has the
thinner layer and segregates more (Lambda = S L / delta^2; fig. 4.2: Lambda_s / Lambda_f = 5.7),
and the text explains the long small-particle layers and the mixed upstream layers by the *fast*
phase ("advection is fast enough ... that few small particles can segregate through the
thickness"; "large particles depositing ... during the fast flow rate because they do not have
adequate time to segregate upward") — a fast phase that segregates much less than the slow one.
So the printed pair is suspect (MOVING.md sec. 4). Readings run here, each for tau = 0.5, 1, 2:

* ``printed``: Lambda_f = 2, Lambda_s = 0.067;
* ``swapped``: Lambda_f = 0.067, Lambda_s = 2 (the values exchanged between the phases; the
  plausible reading: weak fast-phase segregation, as the text says);
* ``decimal`` (``--decimal``): Lambda_f = 2, Lambda_s = 6.7 (a lost factor 100). At Pe = 60 its
  slow phase has Lambda gamma~ Pe ~ 1200 (boundary layers ~1e-3 delta): from a mixed start both
  the Picard and the Newton step diverge at dt = 0.02 on 40 graded cells, so it is only run on
  request (with ``--dt``, ``--nz`` to taste).

They are compared by what the seed describes, phase by phase:

* upstream (x~ < 0.3): what the fast and the slow phase deposit (the text: mixed layers from the
  fast phase between mostly-small layers);
* how far small-rich deposit reaches (max x_b of each cycle) and the interpenetration Delta x.

Run (serial or ``mpirun -n 2``)::

    python demos/modulated_fig43.py [--out runs/modulated_fig43] [--cycles 4]

Writes one scene run per case (``<out>/<reading>_tau<tau>/``), ``<out>/fig43.png`` (the
stratified heaps, one row per reading) and ``<out>/fig43.json`` (the evidence table). With
``CI`` set, one cycle on a coarse mesh.

Resolution: these groups are stiff (Lambda gamma~ Pe up to ~1200, boundary layers of ~1e-3
delta); the default 64 x 96 graded mesh leaves undershoots of a few percent in the layer, so the
runs accept concentrations in [-0.2, 1.2] (``numerics.bounds_tol``; every summary records the
actual extremes). Direct (LU) solves, a mixed start, dt = 0.01.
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

READINGS = {"printed": (2.0, 0.067), "swapped": (0.067, 2.0), "decimal": (2.0, 6.7)}
TAUS = (0.5, 1.0, 2.0)


def case(reading: str, tau: float, cycles: int, ci: bool, *, nz: int = 96,
         dt: float = 0.01) -> dict:
    lam_f, lam_s = READINGS[reading]
    return {
        "phase": [{"name": "fast", "Lambda": lam_f, "Pe": 60.0, "tau": tau},
                  {"name": "slow", "Lambda": lam_s, "Pe": 60.0, "tau": tau}],
        "run": {"cycles": cycles, "initial": "mixed", "snapshots": [float(cycles)]},
        "analysis": {"skip_cycles": min(1, cycles - 1)},
        "numerics": {"nx": 32 if ci else 64, "nz": 40 if ci else nz, "dt": 0.02 if ci else dt,
                     "preconditioner": "lu", "bounds_tol": 0.5 if ci else 0.2},
        "outputs": {"fields": False},
    }


def evidence(out: Path, summary: dict) -> dict:
    """Phase-resolved deposit compositions from the run's ledger."""
    with np.load(out / "deposits.npz") as data:
        dep, rows, x = data["deposit"], data["rows"], data["x"]
    comp = dep[:, :, 0] / np.maximum(dep.sum(axis=2), 1e-300)
    period = summary["setup"]["period_tilde"]
    late = rows[:, 0] > (period if rows[-1, 0] > 1.5 * period else 0.0)  # skip cycle 1
    up, down = x < 0.3, x > 0.7
    phase = rows[:, 2].astype(int)
    res = {}
    for j, name in enumerate(("fast", "slow")):
        sel = late & (phase == j)
        res[f"{name}_upstream_c_small"] = float(comp[np.ix_(sel, up)].mean())
        res[f"{name}_downstream_c_small"] = float(comp[np.ix_(sel, down)].mean())
    pen = summary["interpenetration"]
    res["delta_x_mean"] = pen["mean_delta_x_tilde"]
    res["x_b_max"] = float(np.nanmax(pen["x_max"][1:] if len(pen["x_max"]) > 1 else pen["x_max"]))
    res["c_range"] = [summary["concentration"]["min"], summary["concentration"]["max"]]
    return res


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/modulated_fig43")
    parser.add_argument("--cycles", type=int, default=4)
    parser.add_argument("--decimal", action="store_true", help="also the Lambda_s = 6.7 reading")
    parser.add_argument("--nz", type=int, default=96)
    parser.add_argument("--dt", type=float, default=0.01)
    args = parser.parse_args()
    ci = bool(os.environ.get("CI"))
    cycles = 1 if ci else args.cycles
    comm = MPI.COMM_WORLD
    root = Path(args.out)
    table, images = {}, {}
    readings = [r for r in READINGS if r != "decimal" or args.decimal]
    for reading in readings:
        for tau in TAUS:
            name = f"{reading}_tau{tau:g}"
            out = OutputDir.create(root / name, overwrite=True, comm=comm)
            raw = case(reading, tau, cycles, ci, nz=args.nz, dt=args.dt)
            summary = mh.run(validate(raw, mh.SCHEMA), out, comm=comm, quiet=True)
            table[name] = evidence(out.path, summary) if comm.rank == 0 else None
            if comm.rank == 0:
                data = np.loadtxt(out.path / "heap.csv", delimiter=",", skiprows=1)
                images[name] = (data[:, 0], data[:, 1:])
    if comm.rank == 0:
        (root / "fig43.json").write_text(json.dumps(table, indent=2))
        fig = new_figure(figsize=(10.0, 2.6 * len(readings)))
        for k, name in enumerate(images):
            ax = fig.add_subplot(len(readings), 3, k + 1)
            H, img = images[name]
            ax.pcolormesh(np.linspace(0, 1, img.shape[1]), H, img, shading="nearest",
                          cmap="gray", vmin=0, vmax=1)
            ax.set_title(name.replace("_", ", "), fontsize=8)
            ax.set_xlabel("x~")
        fig.savefig(root / "fig43.png", dpi=130)
        for name, row in table.items():
            print(name, json.dumps(row))


if __name__ == "__main__":
    main()
