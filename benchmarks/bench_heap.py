"""Bounded-heap benchmarks (ch. 3): error against run time for both paths, the 50-species solves,
and the species quadrature (midpoint vs Gauss). Not a test: nothing here asserts timings.

Run (serial: everything; two ranks: the parallel 200 x 200 2-D solve)::

    python benchmarks/bench_heap.py [--json heap_serial.json]
    mpirun -n 2 python benchmarks/bench_heap.py --parts 2d200 [--json heap_np2.json]

The tables of ``benchmarks/results/heap.md`` are the printed lines of these two runs.

Case: the log-normal heap of ``demos/heap_lognormal.toml`` (50 species, Delta a~ = 0.03).
Error measure: max over x~ of |<a~>(x~, -1) - reference| (the fig. 3.3 g-i curve) and the max
difference of the deposited pdfs of the three thirds (fig. 3.4), relative to the feed pdf peak.
Reference for the resolution study: the Richardson extrapolation 2 f(400) - f(200) of the two
finest marching runs (n_z = 400, dx = 0.0025 and n_z = 200, dx = 0.005; backward Euler is first
order in dx, P1 second order in z~); for the species quadrature, Gauss-Legendre with 40 nodes at
a fixed spatial resolution (only the species error is measured).
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import json
import os
import time
import tomllib
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femseg.config import validate
from femseg.scenes import heap, heap_output

SCENE = Path(__file__).resolve().parents[1] / "demos" / "heap_lognormal.toml"
PARTS = ("march", "2d", "2d200", "species")


def params(mixture=None, numerics=None):
    raw = tomllib.loads(SCENE.read_text())
    raw.pop("scene")
    raw.pop("outputs", None)
    raw["mixture"].update(mixture or {})
    raw["numerics"].update(numerics or {})
    return validate(raw, heap.SCHEMA)


def curve(model, sol, x):
    """<a~> at the layer bottom interpolated to ``x``."""
    return np.interp(x, sol.x_bottom, (sol.c_bottom @ model.a) / sol.c_bottom.sum(axis=1))


def observables(model, sol, x):
    """The fig. 3.3 g-i curve and the fig. 3.4 pdfs of the three thirds, stacked."""
    dist = heap_output.deposited_distributions(model, sol)
    return curve(model, sol, x), np.array([dist[t] for t in heap_output.THIRDS])


def errors(model, sol, ref, x):
    """Max and RMS curve errors, and the max pdf error (relative to the feed pdf peak)."""
    c, pdf = observables(model, sol, x)
    peak = heap_output.deposited_distributions(model, sol)["feed"].max()
    d = np.abs(c - ref[0])
    return (float(d.max()), float(np.sqrt(np.mean(d**2))),
            float(np.abs(pdf - ref[1]).max() / peak))


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description="bounded-heap benchmarks")
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    parser.add_argument("--json", default=None, help="write the results here (rank 0)")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    x = np.linspace(0.0, 1.0, 201)
    results = {"ranks": comm.size, "load_average_at_start": os.getloadavg()}

    def say(text):
        if comm.rank == 0:
            print(text, flush=True)

    base = params()
    model = heap.build_model(base)
    say(f"log-normal heap: {model.n} species, Pe = {model.Pe:.2f}, "
        f"max Lambda = {model.Lambda.max():.3f}")
    ref = None
    if {"march", "2d", "2d200"} & set(args.parts):
        fine = [heap.march_heap(model, params(numerics=n).numerics)
                for n in ({"n_z": 200, "dx": 0.005, "scheme": "euler"},
                          {"n_z": 400, "dx": 0.0025, "scheme": "euler"})]
        (c1, p1), (c2, p2) = (observables(model, sol, x) for sol in fine)
        ref = (2.0 * c2 - c1, 2.0 * p2 - p1)
        say(f"Richardson reference: |f(400) - f(200)| = {np.abs(c2 - c1).max():.2e} (curve)")
        results["reference"] = {"runs": [[200, 0.005], [400, 0.0025]],
                                "curve_change": float(np.abs(c2 - c1).max())}

    if "march" in args.parts:
        rows = []
        grids = ((30, 1.0 / 30.0), (50, 0.02), (100, 0.01), (200, 0.005))
        for scheme, (n_z, dx) in [(s, g) for s in ("euler", "cn") for g in grids]:
            p = params(numerics={"n_z": n_z, "dx": dx, "scheme": scheme})
            sol, t = timed(lambda p=p: heap.march_heap(model, p.numerics))
            e_curve, e_rms, e_pdf = errors(model, sol, ref, x)
            rows.append({"scheme": scheme, "n_z": n_z, "dx": dx, "time_s": t, "curve_err": e_curve,
                         "curve_rms": e_rms, "pdf_err": e_pdf, "dofs": sol.stats["dofs_total"],
                         "picard": sol.stats["picard_iterations_total"],
                         "budget": float(sol.budget_error().max()),
                         "sum_drift": float(sol.stats["sum_drift"])})
            say(f"march {scheme:5s} n_z={n_z:4d} dx={dx:.4f}: {t:6.2f} s, curve err {e_curve:.2e} "
                f"(rms {e_rms:.2e}), "
                f"pdf err {e_pdf:.2e}, budget {rows[-1]['budget']:.1e}")
        results["march"] = rows

    def run_2d(n):
        p = params(numerics={"nx_2d": n, "nz_2d": n})
        comm.barrier()
        sol, t = timed(lambda: heap.solve_heap_2d(model, p.numerics, comm=comm))
        t = comm.allreduce(t, op=MPI.MAX)
        e_curve, e_rms, e_pdf = errors(model, sol, ref, x)
        row = {"n": n, "time_s": t, "curve_err": e_curve, "curve_rms": e_rms, "pdf_err": e_pdf,
               "dofs": sol.stats["dofs_total"], "picard": sol.stats["picard_iterations_total"],
               "budget": float(sol.budget_error().max()),
               "sum_drift": float(sol.stats["sum_drift"])}
        say(f"2d {n}x{n}: {t:7.2f} s, curve err {e_curve:.2e} (rms {e_rms:.2e}), "
            f"pdf err {e_pdf:.2e}, "
            f"Picard {row['picard']}, budget {row['budget']:.1e}")
        return row

    if "2d" in args.parts:
        results["2d"] = [run_2d(n) for n in (30, 60, 120)]
    if "2d200" in args.parts:
        results["2d200"] = run_2d(200)

    if "species" in args.parts:
        spatial = {"n_z": 100, "dx": 0.01, "scheme": "cn"}
        p = params(mixture={"rule": "gauss", "n_nodes": 40}, numerics=spatial)
        m_ref = heap.build_model(p)
        sref = heap.march_heap(m_ref, p.numerics)
        c_ref = curve(m_ref, sref, x)
        rows = []
        rules = [("midpoint", {"d_alpha": d}) for d in (0.01, 0.03, 0.05, 0.1, 0.15, 0.3)]
        rules += [("gauss", {"n_nodes": n}) for n in (3, 4, 5, 6, 8, 12)]
        for rule, extra in rules:
            p = params(mixture={"rule": rule, **extra}, numerics=spatial)
            m = heap.build_model(p)
            sol, t = timed(lambda m=m, p=p: heap.march_heap(m, p.numerics))
            err = float(np.abs(curve(m, sol, x) - c_ref).max() / c_ref.min())
            rows.append({"rule": rule, **extra, "species": m.n, "time_s": t, "curve_rel_err": err})
            say(f"{rule:8s} {extra}: {m.n:3d} species, {t:6.2f} s, curve rel err {err:.2e}")
        results["species"] = rows

    if args.json and comm.rank == 0:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
