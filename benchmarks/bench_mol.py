"""femseg's x~-march against a plain SciPy method-of-lines solver of eq. (2.14), in one run.

The method-of-lines (MOL) solver is what a user would write in an afternoon (the seed solved these
scenes with MATLAB's pdepe, a method-of-lines code): central finite volumes in z~ (cell averages,
face values averaged from the two neighbours, zero total flux at both walls, eq. 2.15),

    u~_j dc_i,j/dx~ = -(F_i,j+1/2 - F_i,j-1/2)/h,
    F_i,f = gamma~(z_f) c_i,f sum_k kappa_ik c_k,f - (1/Pe) (c_i,j+1 - c_i,j)/h,

integrated in x~ by ``scipy.integrate.solve_ivp(method="BDF")`` with the analytic sparse Jacobian.
All n species are solved (as femseg does). Error = max |c - c_ref| over species and depth at
x~ = 0.1, 0.3, 0.5, 0.7, 1.0 (every method on its own points) against a converged reference (femseg
march, 3200 cells, tol 1e-10; the MOL at 3200 cells agrees with it, printed).

Cases (one run measures all of them and prints the tables in BENCHMARKS.md's format):

* ``fig24``: fig. 2.4 (2, 3.2, 5 mm; relaxed Bagnold beta = 1.37; Pe = 29; mixed inlet).
  Every (cells, tolerance) pair of each method is timed; the Pareto front of solve time against
  error is interpolated (log-log) at 1e-3, 1e-4, 1e-5 and the ratio femseg / MOL printed. The
  whole-process time (a fresh Python running the solver once, imports and JIT cache included) is
  measured for both at error ~1e-4.
* ``inverted``: the inverted inlet (eq. 2.21) at Pe = 1000, linear profile, sizes 1, 2, 3 mm:
  error at equal solve time, and femseg's bounds.
* ``whole``: only the fig. 2.4 whole-process line, at the settings of the full run's fronts
  nearest error 1e-4 (:data:`WHOLE`), the two processes alternated ``--repeat`` times (median).
* ``heap``: the 50-species heap march of ``make demo`` (demos/heap_lognormal.toml: CN, 200 cells,
  dx = 0.005) against the adaptive march at the same error (the fig. 3.3 curve and fig. 3.4 pdfs
  of :mod:`benchmarks.bench_heap`, against a fine reference).

Run::

    .venv/bin/python benchmarks/bench_mol.py [--quick] [--cases fig24 inverted heap whole]

Times are wall-clock seconds of one warm solve (forms compiled before timing), best of
``--repeat`` (default 3, 1 with ``--quick``).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import itertools
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

# The MOL script (bench_mol_solver, imports scipy.integrate) and scipy.interpolate are imported
# where they are used: the ``--single femseg`` process imports what a femseg user's script does.
LEVELS = (1e-3, 1e-4, 1e-5)
ROOT = Path(__file__).resolve().parents[1]
STATIONS = (0.1, 0.3, 0.5, 0.7, 1.0)  # the MOL script's (checked in check_inputs)
# (cells, tol) nearest error 1e-4 on fig. 2.4's fronts (full run: errors 6.0e-5 and 7.9e-5)
WHOLE = {"femseg": (200, 1e-4), "mol": (200, 3e-5)}


# -- measurement helpers ---------------------------------------------------------------------

def cpu(fn, repeat):
    """``(fn(), best CPU seconds of this process over repeat calls)`` (wall time on a quiet
    machine: BLAS runs one thread per process)."""
    best, value = np.inf, None
    for _ in range(repeat):
        t0 = time.process_time()
        value = fn()
        best = min(best, time.process_time() - t0)
    return value, best


def error_to(ref, z, c):
    """max |c - c_ref| over the stations, species and the method's own depths ``z``."""
    from scipy.interpolate import CubicSpline

    splines = [CubicSpline(ref["z"], ref["c"][k]) for k in range(len(STATIONS))]
    return float(max(np.abs(c[k] - splines[k](z)).max() for k in range(len(STATIONS))))


def front(points):
    """Pareto front of ``(time, error, label)``: each point faster than any more accurate one."""
    out, best = [], np.inf
    for t, e, label in sorted(points):
        if e < best:
            out.append((t, e, label))
            best = e
    return out


def time_at(points, level):
    """Solve time at error ``level`` on the front (log-log interpolation), or None."""
    pts = front(points)
    for (t0, e0, _), (t1, e1, _) in itertools.pairwise(pts):
        if e1 <= level <= e0:
            w = np.log(level / e0) / np.log(e1 / e0)
            return float(np.exp(np.log(t0) + w * np.log(t1 / t0)))
    return pts[0][0] if pts and pts[0][1] <= level else None


def error_at(points, budget):
    """Error reached within solve time ``budget`` on the front (log-log interpolation)."""
    pts = front(points)
    if not pts or pts[0][0] > budget:
        return None
    for (t0, e0, _), (t1, e1, _) in itertools.pairwise(pts):
        if t0 <= budget <= t1:
            w = np.log(budget / t0) / np.log(t1 / t0)
            return float(np.exp(np.log(e0) + w * np.log(e1 / e0)))
    return pts[-1][1]


# -- the chute cases ---------------------------------------------------------------------------

def chute_case(name):
    """femseg's case ``name``, its inputs checked against the MOL script's."""
    case = femseg_case(name)
    check_inputs(case)
    return case


def femseg_case(name):
    """The chute case ``name`` (``"fig24"`` or ``"inverted"``) as a femseg user builds it."""
    from femseg.config import validate
    from femseg.scenes import chute

    raw = {} if name == "fig24" else {
        "mixture": {"sizes": [1.0, 2.0, 3.0]}, "flow": {"Pe": 1000.0},
        "inlet": {"kind": "inverted"}, "profile": {"kind": "linear"}}
    case = chute.make_case(validate(raw, chute.SCHEMA))
    case.name = name
    return case


def run_femseg(case, n, tol, *, system=None):
    """One femseg march: ``(z, profiles at STATIONS, march report)``."""
    from femseg.scenes.layer import march_layer

    sol = march_layer(case.kinematics, segregation=case.kappa, peclet=case.Pe, inlet=case.inlet,
                      n_cells=n, tol=tol, stations=STATIONS, system=system)
    return sol.z, sol.c, sol


def femseg_system(case, n):
    from femseg.scenes.layer import LayerSystem

    return LayerSystem(case.kinematics, segregation=case.kappa, peclet=case.Pe, n_cells=n,
                       z_range=(0.0, 1.0))


def run_mol(case, n, tol):
    """One MOL solve: ``(cell centres, profiles at STATIONS, solve_ivp result)``; the inputs are
    the MOL script's own (checked against femseg's case in :func:`check_inputs`)."""
    from bench_mol_solver import MolChute, mol_inputs

    u, gamma, kappa, peclet, inlet = mol_inputs(case.name)
    mol = MolChute(u, gamma, kappa, peclet, n)
    c, sol = mol.solve(mol.inlet(inlet), tol=tol)
    return mol.zc, c, sol


def check_inputs(case):
    """The MOL script computes kappa, Pe, u~, the inlet and its stations itself; they must be
    femseg's and this script's."""
    import bench_mol_solver

    u, gamma, kappa, peclet, inlet = bench_mol_solver.mol_inputs(case.name)
    z = np.linspace(0.0, 1.0, 101)
    assert bench_mol_solver.STATIONS == STATIONS
    assert np.allclose(kappa, case.kappa) and np.isclose(peclet, case.Pe)
    assert np.allclose(u(z), case.profile.streamwise(z))
    assert np.allclose(gamma(z[:-1]), case.profile.shear(z[:-1]))
    assert np.allclose(inlet(z), case.inlet(z))


def sweep(case, ref, grid, repeat, say):
    """Time and error of both methods on every (cells, tol) pair; failures are recorded."""
    from femseg.errors import FemsegError

    rows = {"femseg": [], "mol": []}
    for n, tol in grid:
        system, setup = cpu(lambda n=n: femseg_system(case, n), 1)
        try:
            (z, c, sol), t = cpu(lambda n=n, tol=tol, system=system: run_femseg(
                case, n, tol, system=system), repeat)
            e = error_to(ref, z, c)
            rows["femseg"].append((t, e, f"{n}:{tol:g}"))
            say(f"  femseg {n:5d} cells tol {tol:7.0e}: err {e:.2e}  solve {t:6.3f} s  "
                f"(operators {setup:.3f} s)  steps {sol.march.steps} (+{sol.march.rejected} "
                f"rejected)  bounds [{sol.bounds[0]:.1e}, {sol.bounds[1]:.6f}]")
        except FemsegError as err:
            say(f"  femseg {n:5d} cells tol {tol:7.0e}: refused: {err}")
        try:
            (z, c, sol), t = cpu(lambda n=n, tol=tol: run_mol(case, n, tol), repeat)
            e = error_to(ref, z, c)
            rows["mol"].append((t, e, f"{n}:{tol:g}"))
            say(f"  MOL    {n:5d} cells tol {tol:7.0e}: err {e:.2e}  solve {t:6.3f} s  "
                f"nfev {sol.nfev} nlu {sol.nlu}  bounds [{c.min():.1e}, {c.max():.6f}]")
        except RuntimeError as err:
            say(f"  MOL    {n:5d} cells tol {tol:7.0e}: failed: {err}")
    return rows


def reference(case, n, tol, say):
    """The converged reference: a femseg march (checked against the MOL at the same cells)."""
    (z, c, sol), t = cpu(lambda: run_femseg(case, n, tol), 1)
    say(f"  reference: femseg {n} cells, tol {tol:g}: {t:.1f} s, {sol.march.steps} steps")
    return {"z": z, "c": c}


def whole_process(method, case_name, n, tol, env=None):
    """Wall seconds of a fresh Python that imports, builds and runs one solve (JIT cache warm):
    the MOL script imports SciPy only (``bench_mol_solver.py``), femseg's imports femseg (and
    neither the MOL script nor scipy.interpolate: :func:`single`)."""
    script = "bench_mol_solver.py" if method == "mol" else "bench_mol.py"
    cmd = [sys.executable, str(Path(__file__).resolve().parent / script), "--single", method,
           case_name, str(n), str(tol)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    return time.perf_counter() - t0


def bytecode_env():
    """The environment with Python's bytecode cache on (in benchmarks/out/pycache), as in a
    default Python: an inherited PYTHONDONTWRITEBYTECODE makes every module without a shipped
    .pyc (femseg's own, an editable install) compile from source in every process."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(ROOT / "benchmarks" / "out" / "pycache")
    return env


def whole_line(settings, repeat, say, errors=None):
    """Median whole-process wall of both methods at ``settings`` ({method: (cells, tol)}), the
    processes alternated ``repeat`` times, in the inherited environment and with the bytecode
    cache on (one untimed run first); prints every wall and the ratio of the medians."""
    for label, env in (("inherited environment", None), ("bytecode cache on", bytecode_env())):
        for m, (n, tol) in settings.items():
            whole_process(m, "fig24", n, tol, env)  # warm-up: JIT and bytecode caches
        walls = {m: [] for m in settings}
        for _ in range(repeat):
            for m, (n, tol) in settings.items():
                walls[m].append(whole_process(m, "fig24", n, tol, env))
        med = {m: float(np.median(w)) for m, w in walls.items()}
        for m, (n, tol) in settings.items():
            err = f", err {errors[m]:.1e}" if errors else ""
            say(f"  {label}: whole process {m} ({n}:{tol:g}{err}): median {med[m]:.2f} s of "
                f"{' '.join(f'{w:.2f}' for w in walls[m])}")
        say(f"whole process at error ~1e-4, {label}: femseg / MOL = "
            f"{med['femseg'] / med['mol']:.2f} (medians of {repeat})")


def single(case_name, n, tol):
    """What a femseg user's script does once (the whole-process measurement)."""
    run_femseg(femseg_case(case_name), n, tol)


def fig24(args, say):
    case = chute_case("fig24")
    cells = (50, 100, 200, 400, 800) if args.quick else (50, 100, 200, 400, 800, 1600)
    tols = (1e-3, 1e-4, 1e-5, 1e-6) if args.quick else (1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6)
    say("## fig. 2.4 chute: Bagnold beta = 1.37, Pe = 29, mixed inlet")
    ref = reference(case, 1600 if args.quick else 3200, 1e-8 if args.quick else 1e-9, say)
    rows = sweep(case, ref, [(n, t) for n in cells for t in tols], args.repeat, say)
    table = ["| error | femseg solve s (cells:tol) | MOL solve s (cells:tol) | femseg / MOL |",
             "|---|---|---|---|"]
    for level in LEVELS:
        tf, tm = time_at(rows["femseg"], level), time_at(rows["mol"], level)
        pick = lambda r, t: min((abs(np.log(p[0] / t)), p[2]) for p in front(r))[1] if t else "-"
        ratio = f"{tf / tm:.2f}" if tf and tm else "-"
        table.append(f"| {level:.0e} | {tf or float('nan'):.3f} ({pick(rows['femseg'], tf)}) | "
                     f"{tm or float('nan'):.3f} ({pick(rows['mol'], tm)}) | {ratio} |")
    say("\n".join(table))
    # whole processes at the configurations closest to 1e-4 on each front
    best = {m: min(front(r), key=lambda p: abs(np.log(p[1] / 1e-4))) for m, r in rows.items()}
    settings = {m: (int(p[2].split(":")[0]), float(p[2].split(":")[1])) for m, p in best.items()}
    whole_line(settings, max(args.repeat, 5), say, {m: p[1] for m, p in best.items()})


def whole(args, say):
    say("## fig. 2.4 whole process (fresh Python: imports, JIT cache, one solve)")
    whole_line(WHOLE, args.repeat, say)


def inverted(args, say):
    case = chute_case("inverted")
    say("## inverted inlet (eq. 2.21), linear profile, Pe = 1000, sizes 1, 2, 3 mm")
    ref = reference(case, 3200 if args.quick else 6400, 1e-7 if args.quick else 3e-8, say)
    grid = ([(800, 1e-5), (1600, 1e-5), (1600, 1e-6)] if args.quick else
            [(n, t) for n in (800, 1600, 3200) for t in (1e-4, 1e-5, 1e-6)])
    rows = sweep(case, ref, grid, args.repeat, say)
    table = ["| MOL (cells:tol) | MOL error | MOL solve s | femseg error at that time |",
             "|---|---|---|---|"]
    for t, e, label in front(rows["mol"]):
        ef = error_at(rows["femseg"], t)
        table.append(f"| {label} | {e:.2e} | {t:.2f} | "
                     f"{'-' if ef is None else f'{ef:.2e}'} |")
    say("\n".join(table))


# -- the heap ----------------------------------------------------------------------------------

def heap(args, say):
    from femseg.config import validate
    from femseg.scenes import heap as heap_scene
    from femseg.scenes import heap_output

    raw = tomllib.loads((ROOT / "demos" / "heap_lognormal.toml").read_text())
    raw.pop("scene")
    raw.pop("outputs", None)

    def params(**numerics):
        table = {**raw, "numerics": {**raw["numerics"], "path": "march", **numerics}}
        return validate(table, heap_scene.SCHEMA)

    model = heap_scene.build_model(params())
    say(f"## 50-species heap march (demos/heap_lognormal.toml): {model.n} species, "
        f"Pe = {model.Pe:.2f}")
    def observables(sol):
        mean = (sol.c_bottom @ model.a) / sol.c_bottom.sum(axis=1)
        dist = heap_output.deposited_distributions(model, sol)
        return sol.x_bottom, mean, np.array([dist[t] for t in heap_output.THIRDS])

    ref_n = 400 if args.quick else 800
    (ref, t_ref) = cpu(lambda: heap_scene.march_heap(model, params(
        n_z=ref_n, scheme="esdirk4", tol=1e-8, dx=0.005).numerics), 1)
    rx, rmean, rpdf = observables(ref)
    peak = heap_output.deposited_distributions(model, ref)["feed"].max()
    say(f"  reference: esdirk4, {ref_n} cells, tol 1e-8, dx <= 0.005: {t_ref:.1f} s")

    def errors(sol):
        xs, mean, pdf = observables(sol)
        d = np.abs(mean - np.interp(xs, rx, rmean))
        return float(d.max()), float(np.sqrt(np.mean(d[xs >= 0.01] ** 2))), \
            float(np.abs(pdf - rpdf).max() / peak)

    demo = dict(n_z=200, scheme="cn", dx=0.005)
    runs = [("demo settings today (cn, 200 cells, dx 0.005)", demo)]
    runs += [(f"esdirk4, {n} cells, tol {tol:g}", dict(n_z=n, scheme="esdirk4", tol=tol))
             for n, tol in ((200, 1e-4), (200, 1e-5), (150, 1e-4), (100, 1e-4))]
    table = ["| settings | solve s | curve max err | curve RMS err | pdf err | steps |",
             "|---|---|---|---|---|---|"]
    for label, numerics in runs:
        sol, t = cpu(lambda n=numerics: heap_scene.march_heap(model, params(**n).numerics),
                     args.repeat)
        e = errors(sol)
        table.append(f"| {label} | {t:.2f} | {e[0]:.2e} | {e[1]:.2e} | {e[2]:.2e} | "
                     f"{sol.stats['march']['steps']} |")
        say(table[-1])
    say("\n".join(table))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer settings, coarser references")
    parser.add_argument("--cases", nargs="+", default=["fig24", "inverted", "heap"],
                        choices=("fig24", "inverted", "heap", "whole"))
    parser.add_argument("--repeat", type=int, default=None, help="timings: best of this many")
    parser.add_argument("--single", nargs=4, metavar=("METHOD", "CASE", "CELLS", "TOL"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.single:
        _, case_name, n, tol = args.single
        single(case_name, int(float(n)), float(tol))
        return
    args.repeat = args.repeat or (1 if args.quick else 3)

    def say(text):
        print(text, flush=True)

    for name in args.cases:
        {"fig24": fig24, "inverted": inverted, "heap": heap, "whole": whole}[name](args, say)


if __name__ == "__main__":
    main()
