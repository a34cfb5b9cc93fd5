"""Benchmark: how the species of a march stage are coupled — Newton or Picard — by species count.

Case: the fig. 2.4 chute (q = 3400 mm^2/s, delta = 22 mm, D = 5.1 mm^2/s, relaxed Bagnold
beta = 1.37) with n equally spaced sizes in [2, 5] mm, a mixed inlet, 200 cells, the adaptive
ESDIRK4 march to x~ = 1 at tol 1e-4. Each stage of the march solves all species either

* ``coupling="newton"``: one Newton iteration on all n species at once (node-major banded LU of
  bandwidth 2n - 1: its cost grows like n^3 per node), or
* ``coupling="picard"``: Picard sweeps with the segregation sums lagged, every species' tridiagonal
  system in one LAPACK call (linear in n per sweep, but more sweeps).

The crossover sets ``femseg.scenes.layer.NEWTON_MAX_SPECIES`` (``coupling="auto"``). Times are
CPU seconds of one warm march (best of 3); the operators are assembled once per species count.

Run:  .venv/bin/python benchmarks/bench_species_closure.py
"""

import dolfinx_solver  # noqa: F401
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import time

import numpy as np

from femseg.kinematics.chute import make_chute_profile
from femseg.scenes.layer import NEWTON_MAX_SPECIES, LayerKinematics, LayerSystem, march_layer

Q, DELTA, D = 3400.0, 22.0, 5.1


def case(n):
    a = np.linspace(2.0, 5.0, n)
    S = 0.26 * np.minimum.outer(a, a) * np.log(a[:, None] / a[None, :])
    return S / S[-1, 0], 2 * Q * S[-1, 0] / (DELTA * D)


def main():
    kin = LayerKinematics(u=make_chute_profile("bagnold", beta=1.37).streamwise)
    print(f"coupling=\"auto\" takes Newton up to {NEWTON_MAX_SPECIES} species\n")
    print("| species | Newton CPU s | Newton its | Picard CPU s | Picard its | faster |")
    print("|---|---|---|---|---|---|")
    for n in (2, 3, 4, 6, 8, 12, 16, 20, 50):
        kappa, pe = case(n)
        row = {}
        for coupling in ("newton", "picard"):
            system = LayerSystem(kin, segregation=kappa, peclet=pe, n_cells=200,
                                 z_range=(0.0, 1.0), coupling=coupling)
            best = np.inf
            for _ in range(3):
                t0 = time.process_time()
                sol = march_layer(kin, segregation=kappa, peclet=pe, n_cells=200, tol=1e-4,
                                  inlet=lambda z, n=n: np.full((n, np.size(z)), 1.0 / n),
                                  stations=[1.0], system=system)
                best = min(best, time.process_time() - t0)
            row[coupling] = (best, int(sum(sol.picard_iterations)))
        faster = "Newton" if row["newton"][0] < row["picard"][0] else "Picard"
        print(f"| {n} | {row['newton'][0]:.3f} | {row['newton'][1]} | {row['picard'][0]:.3f} | "
              f"{row['picard'][1]} | {faster} |", flush=True)


if __name__ == "__main__":
    main()
