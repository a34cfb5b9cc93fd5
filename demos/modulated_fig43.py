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
  request (with ``--dt``, ``--nz``, ``--nx`` to taste).

They are compared by what the seed describes, phase by phase:

* upstream (x~ < 0.3): what the fast and the slow phase deposit (the text: mixed layers from the
  fast phase between mostly-small layers);
* how far small-rich deposit reaches (max x_b of each cycle) and the interpenetration Delta x.

Run (serial or ``mpirun -n 2``)::

    python demos/modulated_fig43.py [--out runs/modulated_fig43] [--cycles 4]

Writes one scene run per case (``<out>/<reading>_tau<tau>/``), ``<out>/fig43.png`` (the
stratified heaps, one row per reading, with the colour key) and ``<out>/fig43.json`` (the
evidence table with each case's status). With ``CI`` set, one cycle on a coarse mesh.

The phase with Lambda = 2, Pe = 60 (in both readings) has a sharp interior small/large boundary
(Lambda gamma~ Pe ~ 230 at z~ = -0.18: width ~4e-3 delta) that runs obliquely through the layer.
The SUPG step (``numerics.limiter = "none"``) undershoots there by O(h_x) (its steady layer:
c_min = -0.066, -0.038, -0.022 at nx = 64, 128, 256, nz = 96; quadrilaterals, the other
diagonal and added streamwise diffusion did not remove it), and all six cases ended "failed" on
their bounds check (c_min = -0.072 ... -0.103). The cases therefore run with the flux-corrected
step (``limiter = "fct"``, :mod:`femseg.flux_correction`): all six are "complete", c within
[8e-13, 1 - 8e-13] (measured 2026-12-15, 5.6 min on 2 ranks at a load average of 2.5-4), and the
readings compare as before (BENCHMARKS.md). Direct (LU) solves, a mixed start, 64 x 96 graded
cells, dt = 0.01. A case that leaves the bounds still ends "failed" and the script exits 3.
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


def case(reading: str, tau: float, cycles: int, ci: bool, *, nx: int = 64, nz: int = 96,
         dt: float = 0.01) -> dict:
    lam_f, lam_s = READINGS[reading]
    return {
        "phase": [{"name": "fast", "Lambda": lam_f, "Pe": 60.0, "tau": tau},
                  {"name": "slow", "Lambda": lam_s, "Pe": 60.0, "tau": tau}],
        "run": {"cycles": cycles, "initial": "mixed", "snapshots": [float(cycles)]},
        "analysis": {"skip_cycles": min(1, cycles - 1)},
        "numerics": {"nx": 32 if ci else nx, "nz": 40 if ci else nz, "dt": 0.02 if ci else dt,
                     "preconditioner": "lu", "limiter": "fct"},
        "outputs": {"fields": False},
    }


def evidence(out: Path, summary: dict) -> dict:
    """Phase-resolved deposit compositions from the run's ledger (status and error only for a run
    that stopped before writing one, e.g. a diverged decimal reading)."""
    if not (out / "deposits.npz").is_file():
        return {"status": summary["status"], "failed_checks": summary.get("failed_checks", []),
                "error": summary.get("error")}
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
    res["status"] = summary["status"]
    res["failed_checks"] = summary.get("failed_checks", [])
    return res


def plot(root: Path, readings: list[str], images: dict, table: dict, unit: str) -> None:
    """The stratified heaps, one row per reading, one column per tau, with the colour key."""
    fig = new_figure(figsize=(10.0, 2.6 * len(readings) + 0.4))
    art = None
    for k, name in enumerate(table):
        if name not in images:
            continue
        ax = fig.add_subplot(len(readings), 3, k + 1)
        H, img = images[name]
        art = ax.pcolormesh(np.linspace(0, 1, img.shape[1]), H, img, shading="nearest",
                            cmap="gray", vmin=0, vmax=1)
        row = table[name]
        lo = row["c_range"][0]
        ax.set_title(f"{name.replace('_', ', ')}: {row['status']} (c_min {lo:.3g})", fontsize=8)
        ax.set_xlabel("x~")
        ax.set_ylabel(f"height ({unit})")
    if art is not None:
        fig.colorbar(art, ax=fig.axes, label="small-particle fraction of the deposit "
                     "(light = small)")
    fig.savefig(root / "fig43.png", dpi=130)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/modulated_fig43")
    parser.add_argument("--cycles", type=int, default=4)
    parser.add_argument("--decimal", action="store_true", help="also the Lambda_s = 6.7 reading")
    parser.add_argument("--nx", type=int, default=64)
    parser.add_argument("--nz", type=int, default=96)
    parser.add_argument("--dt", type=float, default=0.01)
    args = parser.parse_args()
    ci = bool(os.environ.get("CI"))
    cycles = 1 if ci else args.cycles
    comm = MPI.COMM_WORLD
    root = Path(args.out)
    table, images, failed, unit = {}, {}, [], "delta_0"
    readings = [r for r in READINGS if r != "decimal" or args.decimal]
    for reading in readings:
        for tau in TAUS:
            name = f"{reading}_tau{tau:g}"
            out = OutputDir.create(root / name, overwrite=True, comm=comm)
            raw = case(reading, tau, cycles, ci, nx=args.nx, nz=args.nz, dt=args.dt)
            summary = mh.run_recorded(validate(raw, mh.SCHEMA), out, comm=comm)
            if summary["status"] != "complete":
                failed.append(f"{name} ({', '.join(summary.get('failed_checks', []))})")
            unit = summary.get("height_unit", unit)
            table[name] = evidence(out.path, summary) if comm.rank == 0 else None
            if comm.rank == 0 and (out.path / "heap.csv").is_file():
                data = np.genfromtxt(out.path / "heap.csv", delimiter=",", skip_header=1)
                images[name] = (data[:, 0], data[:, 1:])
    if comm.rank == 0:
        (root / "fig43.json").write_text(json.dumps(table, indent=2))
        plot(root, readings, images, table, unit)
        for name, row in table.items():
            print(name, json.dumps(row))
        if failed:
            print(f"FAILED: {len(failed)} of {len(table)} cases failed their checks (outputs "
                  f"kept, qualitative only): {'; '.join(failed)}")
    if failed:
        raise SystemExit(3)


if __name__ == "__main__":
    main()
