"""Cost of the run checks (issue 14): one tumbler run with and without checks, in one process.

Three variants of the same transient run (a coarse tumbler, well mixed at the start, ``--steps``
Crank–Nicolson steps, ``--species`` species; the mesh and forms are built once and shared):

* ``bare``: the time stepper alone;
* ``lifecycle``: inside a :class:`~femseg.scenes.base.SceneRun` (summary, heartbeat, endings)
  with the checks of a scene at the end (global bounds, sum-c drift, one budget);
* ``every step``: the same with the checks after *every* step (the worst a scene could do:
  two allreduces and three checks per step).

The variants alternate ``--repeats`` times; the minimum time of each is reported with the
ratios to ``bare``. A quick same-run ratio, not a timing for publication::

    mpirun -n 2 python benchmarks/bench_checks.py [--steps 150] [--species 4] [--repeats 3]
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from mpi4py import MPI

from femseg.config import validate
from femseg.output import OutputDir
from femseg.scenes import tumbler
from femseg.scenes.base import SceneRun
from femseg.species import PicardOptions
from femseg.timestepping import StepControl, TimeStepper


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--species", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--h", type=float, default=0.03, help="layer cell size (bed: 2 h)")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    dt = 0.01
    width = 1.0 / args.species
    p = validate({"mixture": {"d_alpha": width, "a_min": 0.5, "a_max": 1.5}}, tumbler.SCHEMA)
    model = tumbler.build_model(p)
    problem = tumbler.TumblerProblem(model, h_layer=args.h, h_bed=2 * args.h, dt=dt,
                                     picard=PicardOptions(sweeps=1), comm=comm)
    system = problem.system
    mass0 = problem.integrals.mass(problem.well_mixed())
    root = Path(tempfile.mkdtemp(prefix="bench-checks-") if comm.rank == 0 else "")
    root = Path(comm.bcast(str(root), root=0))

    def checks(run: SceneRun) -> None:
        lo, hi = system.bounds(system.C_old)
        run.check_bounds(lo, hi)
        run.check_sum(system.sum_drift(system.C_old), tol=1e-2)
        mass = problem.integrals.mass(system.C_old)
        run.check("budget", value=float(abs(mass - mass0).max() / abs(mass0).max()),
                  limit=1e-8)

    def one(variant: str, k: int) -> float:
        system.set_state(problem.well_mixed())
        stepper = TimeStepper(system, StepControl(scheme="cn", dt=dt))
        comm.barrier()
        t0 = time.perf_counter()
        if variant == "bare":
            stepper.run(args.steps * dt)
        else:
            out = OutputDir.create(root / f"{variant.replace(' ', '_')}_{k}", comm=comm)
            with SceneRun("tumbler", p, out, comm=comm, quiet=True) as run:
                run.start()
                every = (lambda s: checks(run)) if variant == "every step" else None
                stepper.run(args.steps * dt, on_step=every)
                checks(run)
                run.complete()
        comm.barrier()
        return time.perf_counter() - t0

    variants = ("bare", "lifecycle", "every step")
    one("bare", -1)  # warm-up: JIT, first factorisations
    times = {v: [] for v in variants}
    for k in range(args.repeats):
        for v in variants:
            times[v].append(one(v, k))
    if comm.rank == 0:
        best = {v: min(t) for v, t in times.items()}
        print(f"tumbler h={args.h:g}, {model.n} species, {problem.dofs} dofs, {args.steps} steps, "
              f"{comm.size} ranks; min of {args.repeats} runs")
        for v in variants:
            print(f"  {v:<11s} {best[v]:8.3f} s   ratio to bare {best[v] / best['bare']:.3f}")
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
