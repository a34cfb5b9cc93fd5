"""Figs. 2.8 and 2.9 of the seed: the influence of the velocity profile and of basal slip.

Tridisperse 1, 2, 3 mm mixture (kappa_ms = 0.63, kappa_lm = 0.74), Pe = 100, mixed inlet.

* fig. 2.8: no-slip linear, Bagnold (beta = 1.5, eq. 2.20) and exponential (k = 3, 5 % slip,
  eq. 2.22) profiles with the same flux;
* fig. 2.9: exponential profiles with 5 %, 10 % and 20 % slip (k = 3, 2.3, 1.61).

Top row: u~(z~) (solid, bottom axis) and gamma~(z~) (dashed, top axis); bottom row: the composite
(large blue, medium red, small yellow) with the c_i = 0.75 contours. The six cases run side by
side on split communicators (:func:`femseg.sweep.run_cases`).

Run::

    mpirun -n 2 python demos/chute_profiles.py [--out runs/chute_profiles]
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import os

import numpy as np
from mpi4py import MPI

from femseg.config import validate
from femseg.output import OutputDir, new_figure
from femseg.scenes import chute, chute_output
from femseg.sweep import run_cases

CI = bool(os.environ.get("CI"))
# The exponential profile's surface shear rate k u~(1) = 4.7 (k = 3) needs n_cells >= 237
# at Pe = 100 (cell Peclet guard of femseg.scenes.layer).
NUMERICS = {"n_cells": 240 if CI else 400, "dx": 0.02 if CI else 0.005}

FIGURES = {
    "fig28_profiles": [("linear", {"kind": "linear"}),
                       ("Bagnold, beta = 1.5", {"kind": "bagnold", "beta": 1.5}),
                       ("exponential, k = 3", {"kind": "exponential", "k": 3.0})],
    "fig29_slip": [(f"{round(100 * s)} % slip", {"kind": "exponential", "slip": s})
                   for s in (0.05, 0.1, 0.2)],
}


def case_params(profile: dict):
    """Validated chute parameters of one panel."""
    return validate({"mixture": {"sizes": [1.0, 2.0, 3.0]}, "flow": {"Pe": 100.0},
                     "profile": profile, "inlet": {"kind": "mixed"},
                     "domain": {"x_end": 1.0, "stations": [0.0, 1.0]},
                     "numerics": dict(NUMERICS)}, chute.SCHEMA)


def solve_panel(profile: dict, comm: MPI.Comm):
    """March one panel; returns (case, solution) for plotting on rank 0."""
    case = chute.make_case(case_params(profile))
    return case.params, chute.solve(case, comm=comm)["march"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/chute_profiles")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    out = OutputDir.create(args.out, overwrite=True, comm=comm)
    panels = [(name, title, prof) for name, items in FIGURES.items() for title, prof in items]
    results = run_cases([prof for _, _, prof in panels], solve_panel, comm=comm)
    if comm.rank != 0:
        return
    z = np.linspace(0.0, 1.0, 201)
    for name in FIGURES:
        fig = new_figure(figsize=(10.0, 5.0))
        axes = fig.subplots(2, 3, height_ratios=[1.0, 1.3])
        chosen = [(t, r) for (n, t, _), r in zip(panels, results, strict=True) if n == name]
        for col, (title, (params, sol)) in enumerate(chosen):
            case = chute.make_case(params)
            ax = axes[0, col]
            ax.plot(case.profile.streamwise(z), z, "k-")
            ax.set_xlabel("u~")
            twin = ax.twiny()
            twin.plot(case.profile.shear(z), z, "k--")
            twin.set_xlabel("gamma~")
            ax.set_title(title)
            chute_output.plot_composite(axes[1, col], case, sol)
            print(f"{name}: {title}: conservation error "
                  f"{float(np.max(sol.conservation_error)):.1e}, Picard "
                  f"{sum(sol.picard_iterations)}, c in [{sol.bounds[0]:.2e}, {sol.bounds[1]:.4f}]")
        out.save_figure(f"{name}.png", fig)
    print(f"figures in {out.path}")


if __name__ == "__main__":
    main()
