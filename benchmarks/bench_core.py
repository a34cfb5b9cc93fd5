"""Core benchmark: one species step at ~40k dofs, and the 1-D logistic column's error vs run time.

Part 1 assembles and solves one species' linearised backward-Euler step (P1, advection +
segregation + isotropic diffusion + SUPG "full", quadrature degree 4) on a 200 x 200 unit square
(40,401 dofs) with interpolated kinematics (a stream-function velocity and a shear rate in P1) and
reports the mean time of the matrix assembly, the vector assembly and the GMRES +
block-Jacobi/ILU(0) solve over ``--repeats`` repetitions (after a warm-up solve; the compile
column is the form compilation, near zero when the JIT cache is warm).

Part 2 time-marches the fully developed bidisperse column (tests/test_logistic.py) to steady
state at several resolutions and reports the L2 error against the logistic profile and the run
time (excluding the first, JIT-compiling run).

Run serially and on two ranks:

    .venv/bin/python benchmarks/bench_core.py
    .venv/bin/mpirun -n 2 .venv/bin/python benchmarks/bench_core.py

The results are printed as Markdown tables on rank 0.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import time

import numpy as np
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI

from femseg.forms.transport import SpeciesData, TransportTerms, species_step_form
from femseg.linear import LinearSolver
from femseg.species import PicardOptions, SpeciesSystem

COMM = MPI.COMM_WORLD


def _max_time(t: float) -> float:
    """Wall time of the slowest rank."""
    return COMM.allreduce(t, op=MPI.MAX)


def species_step(n: int, repeats: int) -> dict[str, float]:
    """Mean matrix-assembly, vector-assembly and solve times of one species step on n x n cells."""
    msh = mesh.create_unit_square(COMM, n, n)
    V = fem.functionspace(msh, ("Lagrange", 1))
    W = fem.functionspace(msh, ("Lagrange", 1, (2,)))
    X = ufl.SpatialCoordinate(msh)
    psi = ufl.sin(ufl.pi * X[0]) * ufl.sin(ufl.pi * X[1]) / ufl.pi
    u, gamma = fem.Function(W), fem.Function(V)
    u.interpolate(fem.Expression(ufl.as_vector([psi.dx(1), -psi.dx(0)]),
                                 W.element.interpolation_points))
    gamma.interpolate(lambda x: 1.0 + x[1])
    dt = fem.Constant(msh, 0.01)
    metadata = {"quadrature_degree": 4}
    terms = TransportTerms(velocity=u, shear_rate=gamma, normal=ufl.as_vector([0.0, 1.0]),
                           diffusivity=fem.Constant(msh, 1e-3),
                           dx=ufl.dx(domain=msh, metadata=metadata),
                           ds=ufl.ds(domain=msh, metadata=metadata), supg="full")
    data = SpeciesData(seg=fem.Function(V), c_old=fem.Function(V))
    data.seg.interpolate(lambda x: -0.3 * (1.0 - x[1]))
    data.c_old.interpolate(lambda x: 0.5 + 0.3 * np.tanh(10.0 * (x[1] - 0.5)))
    a, L = species_step_form(V, terms, data, scheme="euler", dt=dt)
    t0 = time.perf_counter()
    solver = LinearSolver(a, L, prefix="bench_species")
    compile_time = _max_time(time.perf_counter() - t0)
    c = fem.Function(V)
    solver.solve(c)
    timings = {"matrix": 0.0, "vector": 0.0, "solve": 0.0}
    iterations = 0
    for _ in range(repeats):
        COMM.barrier()
        t0 = time.perf_counter()
        solver.assemble_matrix()
        t1 = time.perf_counter()
        solver.assemble_vector()
        t2 = time.perf_counter()
        c.x.petsc_vec.set(0.0)  # a solve from scratch (LinearSolver starts from ``out``)
        solver.ksp.solve(solver.b, c.x.petsc_vec)
        c.x.scatter_forward()
        t3 = time.perf_counter()
        timings["matrix"] += _max_time(t1 - t0)
        timings["vector"] += _max_time(t2 - t1)
        timings["solve"] += _max_time(t3 - t2)
        iterations += solver.ksp.getIterationNumber()
        assert solver.ksp.getConvergedReason() > 0
    out = {k: 1e3 * v / repeats for k, v in timings.items()}
    out.update(dofs=V.dofmap.index_map.size_global, ksp_its=iterations / repeats,
               compile_s=compile_time)
    return out


def logistic_column(n_cells: int, peclet: float = 10.0, cbar: float = 0.5) -> tuple[float, float]:
    """(L2 error, run time) of the steady bidisperse column on n_cells (see test_logistic.py)."""
    t0 = time.perf_counter()
    msh = mesh.create_interval(COMM, n_cells, [0.0, 1.0])
    V = fem.functionspace(msh, ("Lagrange", 1))
    terms = TransportTerms(velocity=ufl.as_vector([0.0]), shear_rate=1.0,
                           normal=ufl.as_vector([1.0]), diffusivity=fem.Constant(msh, 1 / peclet),
                           dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh), supg="bulk")
    dt = fem.Constant(msh, 0.05)
    system = SpeciesSystem(
        V, terms, segregation=np.array([[0.0, -1.0], [1.0, 0.0]]), scheme="euler", dt=dt,
        picard=PicardOptions(tol=1e-10, max_iterations=200), prefix="bench_logistic",
        petsc_options={"ksp_type": "gmres", "pc_type": "bjacobi", "sub_pc_type": "lu",
                       "ksp_rtol": 1e-14, "ksp_atol": 1e-16},
    )
    system.set_state(np.tile([cbar, 1.0 - cbar], (system.n_local, 1)))
    for _ in range(400):
        system.solve()
        change = COMM.allreduce(np.abs(system.C - system.C_old).max(initial=0.0), op=MPI.MAX)
        system.advance()
        dt.value = min(1.5 * dt.value, 50.0)
        if change < 1e-10:
            break
    elapsed = _max_time(time.perf_counter() - t0)
    lam = peclet
    A = (np.exp(lam * (1 - cbar)) - 1) / (np.exp(lam) - np.exp(lam * (1 - cbar)))
    z = ufl.SpatialCoordinate(msh)[0]
    exact = 1.0 / (1.0 + A * ufl.exp(lam * z))
    form = fem.form((system.species_function(0) - exact) ** 2
                    * ufl.dx(metadata={"quadrature_degree": 8}))
    return float(np.sqrt(COMM.allreduce(fem.assemble_scalar(form), op=MPI.SUM))), elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=int, default=200, help="cells per side of the square")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--columns", type=int, nargs="+", default=[25, 50, 100, 200, 400, 800])
    args = parser.parse_args()

    step = species_step(args.cells, args.repeats)
    logistic_column(args.columns[0])  # JIT warm-up
    columns = [(n, *logistic_column(n)) for n in args.columns]
    if COMM.rank != 0:
        return
    print(f"## Species step, {args.cells}x{args.cells} P1, {COMM.size} rank(s)\n")
    print("| dofs | matrix (ms) | vector (ms) | solve (ms) | KSP its | compile (s) |")
    print("|---|---|---|---|---|---|")
    print(f"| {step['dofs']} | {step['matrix']:.1f} | {step['vector']:.1f} | {step['solve']:.1f} "
          f"| {step['ksp_its']:.0f} | {step['compile_s']:.2f} |\n")
    print(f"## Logistic column, {COMM.size} rank(s)\n")
    print("| cells | L2 error | rate | run time (s) |")
    print("|---|---|---|---|")
    previous = None
    for n, error, elapsed in columns:
        rate = "" if previous is None else f"{np.log2(previous / error):.2f}"
        print(f"| {n} | {error:.3e} | {rate} | {elapsed:.3f} |")
        previous = error


if __name__ == "__main__":
    main()
