"""Cost of the run checks (issue 14): one tumbler run with and without checks, in one process.

Three variants of the same transient run (a coarse tumbler, well mixed at the start, ``--steps``
Crank–Nicolson steps, ``--species`` species; the mesh and forms are built once and shared):

* ``bare``: the time stepper alone;
* ``lifecycle``: inside a :class:`~femseg.scenes.base.SceneRun` (summary, heartbeat, endings)
  with the checks of a scene at the end (global bounds, sum-c drift, one budget);
* ``track locally``: the same, also tracking the extreme concentrations and the sum-c drift
  after every step on each rank's own dofs (NumPy only, no communication), reduced once at the
  end (how a scene should watch every step);
* ``every step``: the full checks after *every* step (the worst a scene could do: global
  bounds, drift and a mass budget, four reductions and n integrals per step).

The variants alternate ``--repeats`` times; the minimum time of each is reported with the
ratios to ``bare``. On a shared machine those ratios carry the noise of the other jobs, so the
time spent *inside* the checks is also measured in the same run and reported as a fraction of
that run's time (robust to the load). A quick same-run ratio, not a timing for publication::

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
from femseg.scenes import tumbler_problem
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
    p = validate({"mixture": {"d_alpha": width, "a_min": 0.5, "a_max": 1.5}},
                 tumbler_problem.SCHEMA)
    model = tumbler_problem.build_model(p)
    problem = tumbler_problem.TumblerProblem(model, h_layer=args.h, h_bed=2 * args.h, dt=dt,
                                             picard=PicardOptions(sweeps=1), comm=comm)
    system = problem.system
    mass0 = problem.integrals.mass(problem.well_mixed())
    root = Path(tempfile.mkdtemp(prefix="bench-checks-") if comm.rank == 0 else "")
    root = Path(comm.bcast(str(root), root=0))

    spent = [0.0]

    def checks(run: SceneRun) -> None:
        t0 = time.perf_counter()
        lo, hi = system.bounds(system.C_old)
        run.check_bounds(lo, hi)
        run.check_sum(system.sum_drift(system.C_old), tol=1e-2)
        mass = problem.integrals.mass(system.C_old)
        run.check("budget", value=float(abs(mass - mass0).max() / abs(mass0).max()),
                  limit=1e-8)
        spent[0] += time.perf_counter() - t0

    watch = {"lo": 1.0, "hi": 0.0, "drift": 0.0}

    def track(_stepper) -> None:
        t0 = time.perf_counter()
        own = system.C_old[: system.n_owned]
        watch["lo"] = min(watch["lo"], float(own.min(initial=1.0)))
        watch["hi"] = max(watch["hi"], float(own.max(initial=0.0)))
        drift = float(abs(own.sum(axis=1) - 1.0).max(initial=0.0))
        watch["drift"] = max(watch["drift"], drift)
        spent[0] += time.perf_counter() - t0

    def tracked(run: SceneRun) -> None:
        t0 = time.perf_counter()
        run.check_bounds(comm.allreduce(watch["lo"], op=MPI.MIN),
                         comm.allreduce(watch["hi"], op=MPI.MAX))
        run.check_sum(comm.allreduce(watch["drift"], op=MPI.MAX), tol=1e-2)
        spent[0] += time.perf_counter() - t0

    def one(variant: str, k: int) -> tuple[float, float]:
        watch.update(lo=1.0, hi=0.0, drift=0.0)
        spent[0] = 0.0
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
                every = {"every step": lambda _s: checks(run), "track locally": track}
                stepper.run(args.steps * dt, on_step=every.get(variant))
                if variant == "track locally":
                    tracked(run)
                checks(run)
                run.complete()
        comm.barrier()
        total = time.perf_counter() - t0
        return total, comm.allreduce(spent[0], op=MPI.MAX) / total

    variants = ("bare", "lifecycle", "track locally", "every step")
    one("bare", -1)  # warm-up: JIT, first factorisations
    times: dict[str, list[float]] = {v: [] for v in variants}
    share: dict[str, list[float]] = {v: [] for v in variants}
    for k in range(args.repeats):
        for v in variants:
            total, fraction = one(v, k)
            times[v].append(total)
            share[v].append(fraction)
    if comm.rank == 0:
        best = {v: min(t) for v, t in times.items()}
        print(f"tumbler h={args.h:g}, {model.n} species, {problem.dofs} dofs, {args.steps} steps, "
              f"{comm.size} ranks; min of {args.repeats} runs")
        for v in variants:
            print(f"  {v:<13s} {best[v]:8.3f} s   ratio to bare {best[v] / best['bare']:.3f}   "
                  f"time inside the checks {100 * min(share[v]):.3f} % of the run")
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
