"""Figs. 2.5, 2.6 and 2.7 of the seed: arrays of tridisperse chute solutions, as MPI sweeps.

Each array is one sweep (:func:`femseg.run.run_sweep_table`): the cases are split over groups of
ranks (:func:`femseg.sweep.run_cases`), every case marches eq. (2.14) for the no-slip linear
profile u~ = z~ to x~ = 1, and the composites are gathered into one ``sweep.png``.

* fig. 2.5: Pe x alpha_m, mixed inlet, alpha_s = 1 mm, alpha_l = 3 mm;
* fig. 2.7: the same with the "inverted" inlet of eq. (2.21);
* fig. 2.6: kappa_lm x kappa_ms at Pe = 100, mixed inlet; shaded boxes are pairs that no
  1-3 mm glass mixture realises (:func:`femseg.scenes.chute_output.kappa_accessible`).

Run (set ``CI=1`` for a reduced array)::

    mpirun -n 2 python demos/chute_arrays.py [--out runs/chute_arrays]
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import os
from pathlib import Path

from mpi4py import MPI

from femseg.run import run_sweep_table
from femseg.scenes.chute_output import kappa_accessible

CI = bool(os.environ.get("CI"))
PECLET = [10.0, 100.0] if CI else [10.0, 100.0, 1000.0]
ALPHA_M = [1.4, 2.6] if CI else [1.4, 1.8, 2.2, 2.6]
KAPPAS = [0.2, 1.0] if CI else [0.2, 0.4, 0.6, 0.8, 1.0]

# 1-D mesh: the guard needs n_cells >= max|kappa| max(gamma) Pe / 2 = 500 at Pe = 1000.
NUMERICS = {"n_cells": 100 if CI else 520, "dx": 0.01 if CI else 0.005}


def base(inlet: str) -> dict:
    """A linear-profile chute scene table (Pe and kappa set per case)."""
    return {
        "scene": "chute",
        "profile": {"kind": "linear"},
        "inlet": {"kind": inlet},
        "domain": {"x_end": 1.0, "stations": [0.0, 0.5, 1.0]},
        "numerics": dict(NUMERICS),
        "outputs": {"figures": False},
    }


def size_array(inlet: str) -> dict:
    """Figs. 2.5 / 2.7: rows Pe, columns alpha_m (alpha_s = 1 mm, alpha_l = 3 mm)."""
    table = base(inlet)
    table["sweep"] = {"flow.Pe": PECLET,
                      "mixture.sizes": [[1.0, a, 3.0] for a in ALPHA_M]}
    return table


def kappa_array() -> dict:
    """Fig. 2.6: rows kappa_ms, columns kappa_lm at Pe = 100."""
    table = base("mixed")
    table["flow"] = {"Pe": 100.0}
    table["mixture"] = {"sizes": [1.0, 2.0, 3.0]}  # species order only; kappa is overridden
    table["sweep"] = {"flow.kappa_ms": KAPPAS, "flow.kappa_lm": KAPPAS}
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/chute_arrays")
    args = parser.parse_args()
    out = Path(args.out)
    comm = MPI.COMM_WORLD
    for name, table in (("fig25_mixed", size_array("mixed")),
                        ("fig27_inverted", size_array("inverted")),
                        ("fig26_kappa", kappa_array())):
        target, summaries = run_sweep_table(table, out=out / name, overwrite=True, comm=comm,
                                            source=__file__)
        if comm.rank == 0:
            worst = max(max(s["conservation_error"]) for s in summaries)
            print(f"{name}: {len(summaries)} cases, worst conservation error {worst:.1e}, "
                  f"figure {target.file('sweep.png')}")
    if comm.rank == 0:
        shaded = [(k1, k2) for k1 in KAPPAS for k2 in KAPPAS if not kappa_accessible(k1, k2)]
        print(f"fig. 2.6: {len(shaded)} of {len(KAPPAS) ** 2} (kappa_lm, kappa_ms) boxes shaded")


if __name__ == "__main__":
    main()
