"""Error against run time for the fig. 2.4 chute: x~-marching (Euler, CN) and the 2-D steady path.

One run measures, for the fig. 2.4 case (2, 3.2, 5 mm, relaxed Bagnold beta = 1.37, Pe = 29,
mixed inlet, x~ in [0, 1]):

* the error of every path at matched resolutions (nz cells across, nx = 2 nz steps/cells along
  x~; the adaptive ESDIRK4 march at tol 1e-5) against a fine ESDIRK4 march, max over species,
  depth and the stations x~ = 0.1, ..., 1 (x~ = 0 is the inlet);
* the run time of each solve (warm: forms are compiled once before timing);
* the max marching-vs-2-D difference on the 2-D nodes with x~ >= 0.1 at each resolution;
* the 3-species, 200-cell marching solve of fig. 2.4 (Euler, dx = 0.005, and ESDIRK4 at tol
  1e-4), target < 1 s.

The table is written to ``benchmarks/results/chute.md`` (serial run)::

    .venv/bin/python benchmarks/bench_chute.py [--quick]
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import platform
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femseg.config import validate
from femseg.scenes import chute, chute_output
from femseg.scenes.layer import march_layer, solve_layer_2d

RESULTS = Path(__file__).parent / "results" / "chute.md"
STATIONS = np.round(np.linspace(0.1, 1.0, 10), 12)
NOTES = "<!-- notes: kept when the table above is regenerated -->"


def fig24_case():
    return chute.make_case(validate({}, chute.SCHEMA))


def sample(sol, z_ref):
    """Profiles at STATIONS interpolated to z_ref: shape (stations, z, species)."""
    return np.array([[np.interp(z_ref, sol.z, sol.at(x)[:, i]) for i in range(sol.c.shape[2])]
                     for x in STATIONS]).transpose(0, 2, 1)


def timed(fn):
    """``(fn(), wall seconds, CPU seconds of this process)``."""
    start, cpu = time.perf_counter(), time.process_time()
    value = fn()
    return value, time.perf_counter() - start, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="coarser reference and levels")
    args = parser.parse_args()
    case = fig24_case()
    common = dict(segregation=case.kappa, peclet=case.Pe, inlet=case.inlet)
    kin = case.kinematics
    levels = [20, 40, 80] if args.quick else [20, 40, 80, 160]
    ref_nz = 640 if args.quick else 1280

    # Warm-up: compile the 1-D and 2-D forms once.
    march_layer(kin, n_cells=20, dx=0.025, scheme="euler", **common)
    solve_layer_2d(kin, nx=4, nz=20, check_bounds=False, **common)

    ref, t_ref, _ = timed(lambda: march_layer(kin, n_cells=ref_nz, tol=1e-9, stations=STATIONS,
                                           **common))
    z_ref = ref.z
    R = sample(ref, z_ref)
    rows = []
    for nz in levels:
        nx = 2 * nz
        row = {"nz": nz, "nx": nx}
        sols = {}
        for scheme in ("euler", "cn", "esdirk4"):
            sol, _, t = timed(lambda s=scheme: march_layer(
                kin, n_cells=nz, dx=None if s == "esdirk4" else 1.0 / nx, tol=1e-5, scheme=s,
                # the adaptive march lands on the stations (sol.at takes the nearest step)
                **({"stations": STATIONS} if s == "esdirk4" else {}), **common))
            sols[scheme] = sol
            row[scheme] = (float(np.abs(sample(sol, z_ref) - R).max()), t, sol.march.steps)
        # the 2-D solution undershoots at the no-slip inlet corner on coarse x grids: measured
        # here (min c column), refused by the scene's guard
        s2, _, t = timed(lambda: solve_layer_2d(kin, nx=nx, nz=nz, check_bounds=False,
                                                **common))
        row["2d"] = (float(np.abs(sample(s2, z_ref) - R).max()), t, s2.picard_iterations[0])
        row["dofs_2d"] = s2.dofs
        for scheme in ("euler", "cn"):
            diff = chute_output.path_difference({"march": sols[scheme], "2d": s2})
            row[f"diff_{scheme}"] = diff["max_diff"]
        row["min_2d"] = s2.bounds[0]
        rows.append(row)
        print(row, flush=True)

    fig24, cpu, adaptive = [], [], []
    for _ in range(3):
        _, wall, seconds = timed(lambda: march_layer(kin, n_cells=200, dx=0.005, scheme="euler",
                                                     **common))
        fig24.append(wall)
        cpu.append(seconds)
        adaptive.append(timed(lambda: march_layer(kin, n_cells=200, tol=1e-4, **common))[2])

    lines = [
        "# Chute benchmark (fig. 2.4 case)",
        "",
        f"Command: `.venv/bin/python benchmarks/bench_chute.py{' --quick' if args.quick else ''}`"
        f" (serial, {platform.node()}, {MPI.COMM_WORLD.size} rank; machine shared with other "
        "jobs, so times are indicative).",
        "",
        f"Reference: ESDIRK4 march, {ref_nz} cells, tol 1e-9 ({t_ref:.1f} s). Error = max "
        "|c - c_ref| over species, depth and x~ = 0.1..1. nx = 2 nz for every path (march: "
        "dx = 1/nx). Times (s) = CPU seconds of one warm solve (wall times differ on a shared "
        "machine).",
        "",
        "| nz | nx | Euler err | Euler CPU s | CN err | CN CPU s | ESDIRK4 err | ESDIRK4 CPU s "
        "(steps) | 2-D err | 2-D CPU s | 2-D Picard | 2-D dofs | max diff Euler-2D "
        "| max diff CN-2D | 2-D min c |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e, c, a, d = r["euler"], r["cn"], r["esdirk4"], r["2d"]
        lines.append(
            f"| {r['nz']} | {r['nx']} | {e[0]:.2e} | {e[1]:.2f} | {c[0]:.2e} | {c[1]:.2f} "
            f"| {a[0]:.2e} | {a[1]:.2f} ({a[2]}) | {d[0]:.2e} | {d[1]:.2f} | {d[2]} "
            f"| {r['dofs_2d']} | {r['diff_euler']:.2e} | {r['diff_cn']:.2e} "
            f"| {r['min_2d']:.1e} |")
    rates = [np.log2(a[k][0] / b[k][0]) for a, b in zip(rows, rows[1:]) for k in ("euler",)]
    lines += [
        "",
        f"Observed Euler rates: {', '.join(f'{x:.2f}' for x in rates)}; CN rates: "
        + ", ".join(f"{np.log2(a['cn'][0] / b['cn'][0]):.2f}" for a, b in zip(rows, rows[1:]))
        + "; 2-D rates: "
        + ", ".join(f"{np.log2(a['2d'][0] / b['2d'][0]):.2f}" for a, b in zip(rows, rows[1:]))
        + ".",
        "",
        f"Fig. 2.4 marching solve, 3 species, 200 cells, dx = 0.005 (200 steps, Euler): "
        f"{min(fig24):.2f} s wall, {min(cpu):.2f} s CPU (best of 3; wall: "
        f"{', '.join(f'{t:.2f}' for t in fig24)} s); ESDIRK4, tol 1e-4: {min(adaptive):.2f} s CPU.",
        "",
    ]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    old = RESULTS.read_text() if RESULTS.is_file() else ""
    notes = old[old.index(NOTES):] if NOTES in old else NOTES + "\n"
    RESULTS.write_text("\n".join(lines) + "\n" + notes)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
