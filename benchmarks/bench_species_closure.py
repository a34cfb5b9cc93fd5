"""Benchmark: sum c = 1 closure (all n species vs n - 1) and the cost of Picard per species.

Case: the fig. 2.4 chute (sizes 2, 3.2, 5 mm, q = 3400 mm^2/s, delta = 22 mm, D = 5.1 mm^2/s,
relaxed Bagnold beta = 1.37, Pe = 28.9), well-mixed inlet, marched in x~ on a 1-D z~ mesh to
x~ = 0.7 with backward Euler steps dx = 0.005.

1. Closure: profiles at x~ = 0.7 with ``closure="all"`` and ``"eliminate"`` against a reference
   (all species, 1600 cells, same dx so only the z-discretisation differs); max error per species
   and the sum-c drift.
2. Picard cost: n equally spaced sizes in [2, 5] mm; wall time of the march, Picard iterations per
   x-step and time per species solve — the cost of the lagged-w_p Picard iteration is linear in n,
   whereas a Newton step would couple all n species in one (n N) x (n N) system.

Run:  .venv/bin/python benchmarks/bench_species_closure.py
"""

import dolfinx_solver  # noqa: F401
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import time

import numpy as np
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI

from femseg.forms.transport import TransportTerms
from femseg.marching import march
from femseg.species import PicardOptions, SpeciesSystem

BETA, Q, DELTA, D = 1.37, 3400.0, 22.0, 5.1
X_END, DX = 0.7, 0.005


def run(sizes, n_cells, *, closure="all", dx=DX):
    comm = MPI.COMM_SELF
    msh = mesh.create_interval(comm, n_cells, [0.0, 1.0])
    V = fem.functionspace(msh, ("Lagrange", 1))
    z = V.tabulate_dof_coordinates()[:, 0]
    u = fem.Function(V)
    u.x.array[:] = (BETA + 1) / (2 * BETA) * (1 - (1 - z) ** BETA)
    g = fem.Function(V)
    g.x.array[:] = (BETA + 1) / 2 * (1 - z) ** (BETA - 1)
    a = np.asarray(sizes, float)
    S = 0.26 * np.minimum.outer(a, a) * np.log(a[:, None] / a[None, :])
    kappa = S / S[-1, 0]
    pe = 2 * Q * S[-1, 0] / (DELTA * D)
    terms = TransportTerms(
        velocity=ufl.as_vector([0.0]), shear_rate=g, normal=ufl.as_vector([1.0]), supg="bulk",
        diffusivity=fem.Constant(msh, 1.0 / pe), dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh),
    )
    system = SpeciesSystem(
        V, terms, segregation=kappa, scheme="euler", dt=fem.Constant(msh, dx), mass=u, mass_old=u,
        picard=PicardOptions(tol=1e-10), closure=closure,
    )
    system.set_state(np.full((system.n_local, a.size), 1.0 / a.size))
    t0 = time.perf_counter()
    march(system, stations=np.linspace(0.0, X_END, round(X_END / dx) + 1),
          set_station=lambda x_new, x_old: None)
    elapsed = time.perf_counter() - t0
    order = np.argsort(z)
    return z[order], system.C[order], elapsed, system


def main():
    sizes = [2.0, 3.2, 5.0]
    z_ref, c_ref, _, _ = run(sizes, 1600)
    print("## Closure: all n species vs n - 1 (fig. 2.4 chute, x~ = 0.7, dx = 0.005)\n")
    print("| cells | closure | max err small | max err medium | max err large | sum-c drift "
          "| time (s) |")
    print("|---|---|---|---|---|---|---|")
    for n_cells in (50, 100, 200):
        for closure in ("all", "eliminate"):
            z, c, t, system = run(sizes, n_cells, closure=closure)
            ref = np.column_stack([np.interp(z, z_ref, c_ref[:, i]) for i in range(3)])
            err = np.abs(c - ref).max(axis=0)
            print(f"| {n_cells} | {closure} | {err[0]:.2e} | {err[1]:.2e} | {err[2]:.2e} | "
                  f"{system.sum_drift():.1e} | {t:.2f} |")
    print("\n## Picard cost vs number of species (200 cells, 140 x-steps)\n")
    print("| species | march time (s) | Picard its / step | linear solves | time per solve (ms) |")
    print("|---|---|---|---|---|")
    for n in (3, 10, 25, 50):
        _, _, t, system = run(np.linspace(2.0, 5.0, n), 200)
        solves = sum(system.iterations) * n
        print(f"| {n} | {t:.2f} | {np.mean(system.iterations):.2f} | {solves} | "
              f"{1e3 * t / solves:.3f} |")


if __name__ == "__main__":
    main()
