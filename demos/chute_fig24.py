"""Fig. 2.4 of the seed: tridisperse segregation in chute flow, marched in x~ (eq. 2.14).

The scene (``demos/chute_fig24.toml``) is 2, 3.2 and 5 mm spheres in equal volumes entering
well mixed, q = 3400 mm^2/s, delta = 22 mm, D = 5.1 mm^2/s and the relaxed Bagnold profile with
beta = 1.37 (eq. 2.20), so S_ls = 0.48 mm, kappa_lm = 0.78, kappa_ms = 0.52 and Pe = 29 (eq. 2.13).

This script is the literate version of ``femseg run demos/chute_fig24.toml``: it builds the case,
marches it on a 1-D mesh in z~ (x~ plays the role of time, because streamwise diffusion is
negligible, eq. 2.13 -> 2.14), checks that each species' streamwise flux int u~ c_i dz~ is
constant (the walls carry no flux, eq. 2.15), and prints the profiles of fig. 2.4(c).

Run::

    mpirun -n 2 python demos/chute_fig24.py [--out runs/chute_fig24]
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femseg.config import load_scene
from femseg.output import OutputDir
from femseg.scenes import chute

HERE = Path(__file__).parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/chute_fig24")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD

    # 1. Read and validate the scene file; the case holds S, kappa, Pe, L and the kinematics.
    _, params = load_scene(HERE / "chute_fig24.toml")
    case = chute.make_case(params)
    if comm.rank == 0:
        k = case.kappa
        print(f"S_ls = {case.S[case.large, case.small]:.3f} mm, "
              f"kappa_lm = {k[case.large, case.medium]:.3f}, "
              f"kappa_ms = {k[case.medium, case.small]:.3f}, Pe = {case.Pe:.2f}, "
              f"L = {case.L:.0f} mm")

    # 2. Run the scene: march, then write summary.json, profiles.csv, field.npz, fields.bp, PNGs.
    out = OutputDir.create(args.out, overwrite=True, comm=comm)
    summary = chute.run(params, out, comm=comm)

    # 3. Checks: the flux of every species is conserved; large rise, small sink (fig. 2.4).
    assert summary["status"] == "complete"
    assert summary["streamwise_flux_drift"] < 1e-10, summary["streamwise_flux_drift"]
    profiles = np.loadtxt(out.file("profiles.csv"), delimiter=",", skiprows=1)
    last = profiles[np.isclose(profiles[:, 0], 0.7)]
    top, bottom = last[-1, 2:], last[0, 2:]
    assert top[case.large] > top[case.small] and bottom[case.small] > bottom[case.large]
    if comm.rank == 0:
        print(f"x/L = 0.7: surface c = {np.round(top, 3)}, bottom c = {np.round(bottom, 3)}")
        print(f"run time {summary['run_time_s']:.2f} s; outputs in {out.path}")


if __name__ == "__main__":
    main()
