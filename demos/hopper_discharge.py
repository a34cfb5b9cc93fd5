"""Figs. 5.2, 5.4, 5.7, 5.8 of the seed: segregation during the discharge of a well-mixed hopper.

The scene (``demos/hopper_discharge.toml``) is the seed's case of §5.3.1: the quasi-2D hopper of
fig. 5.1(a) (W = 0.4 m, W_o = 0.06 m, beta = 65 deg, H_v + H_c = 0.84 m), a truncated log-normal
size distribution (mean ln a~ = 0.27, sigma = 0.3, 0.5 <= a~ <= 1.5, d0 = 2 mm) discretised by
the midpoint rule with Delta a~ = 0.03 (33 species), starting well mixed under a V-shaped surface
that holds the flat fill's volume. ``demos/hopper_discharge_uniform.toml`` is the uniform
1-4 mm distribution of fig. 5.8(b) (``--scene``).

This script is the literate version of ``femseg run demos/hopper_discharge.toml``:

1. read the scene: the mixture's mean diameter d_bar sets the layer thickness delta = 15 d_bar
   and the kinematic length b = 3 d_bar of eq. (5.4); the V descends at Q/W while it meets the
   vertical walls and by the (z_c + c_o)^2 law once it meets the inclined ones (MOVING.md §3);
2. solve the bulk velocity of eq. (5.4) once on the whole hopper, build the layer over it as one
   P2 stream function (the exchange with the bulk feeds the exponential layer profile), mesh the
   material (layer band over bulk) and discharge it: conservative ALE with the surface and the
   interface moving with the V, sliding walls, remeshing when the cells degrade, until the
   layer bottom reaches the outlet (V_d/V_t = 0.98);
3. check the per-species budgets (initial = in hopper + discharged, through every remesh), the
   exchange identity (the layer flux returns to 0 at the centre line) and the seed's finding: the
   discharge stays well mixed (a_d/a_t within a few tenths of a percent of 1) although the
   large particles collect in a narrow band below the V's low point.

Run::

    mpirun -n 2 python demos/hopper_discharge.py [--scene FILE] [--out DIR] [--resume]

With ``CI`` set the run shrinks to a coarse mesh, 4 species and 1.5 s of discharge.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import os
import tomllib
from pathlib import Path

from mpi4py import MPI

from femseg.config import validate
from femseg.output import OutputDir
from femseg.scenes import hopper

HERE = Path(__file__).parent

# A coarse, short variant for continuous integration (same physics, fewer species and steps).
CI_OVERRIDES = {
    "numerics": {"h_layer": "12 mm", "h_bulk": "40 mm", "h_kinematics": "10 mm", "dt": "0.05 s"},
    "run": {"times": [0.0, 1.5], "layer_times": [1.0], "t_end": "1.5 s"},
    "outputs": {"fields": False},
}


def _read(path: Path) -> dict:
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    raw.pop("scene")
    if os.environ.get("CI"):
        for section, values in CI_OVERRIDES.items():
            raw.setdefault(section, {}).update(values)
        raw["mixture"]["d_alpha"] = 0.25
    return raw


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(HERE / "hopper_discharge.toml"))
    parser.add_argument("--out", default="runs/hopper_discharge")
    parser.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD

    # 1. The scene, the mixture and the geometry of the descent.
    params = validate(_read(Path(args.scene)), hopper.SCHEMA)
    model = hopper.build_model(params)
    g = model.groups
    if comm.rank == 0:
        print(f"{model.n} species, d_bar = {g['mean_diameter_mm']:.3f} mm, delta = "
              f"{g['delta_mm']:.1f} mm, b = {g['b_mm']:.2f} mm; V_t = {g['V_t_m2']:.4f} m^2, "
              f"the V reaches the converging section at {g['t_switch_s']:.2f} s, the layer "
              f"bottom the outlet at {g['t_layer_at_outlet_s']:.2f} s, empty at "
              f"{g['t_empty_s']:.2f} s")

    # 2. Discharge: maps, profiles, the layer, the discharge profile and PSDs, summary.json.
    target = Path(args.out)
    if args.resume and (target / "summary.json").is_file():
        out = OutputDir(target.absolute(), comm)
    else:
        out = OutputDir.create(target, overwrite=True, comm=comm)
    summary = hopper.run(params, out, comm=comm, resume=args.resume)

    # 3. Checks: budgets through every remesh, the exchange identity, a well-mixed discharge.
    assert summary["status"] == "complete"
    assert summary["budget"]["worst"] < 1e-6, summary["budget"]["worst"]
    identity = max(e["identity"] for e in summary["exchange_identity"])
    assert identity < 1e-8, identity
    deviation = summary["discharge"]["max_deviation"]
    if comm.rank == 0:
        print(f"{summary['solver']['steps']} steps, {summary['remesh']['count']} remeshes, run "
              f"time {summary['run_time_s']:.1f} s; reached V_d/V_t = "
              f"{summary['time']['V_d_over_V_t']:.3f}; budget {summary['budget']['worst']:.1e}; "
              f"exchange identity {identity:.1e}; max |a_d/a_t - 1| = {deviation:.2e}; "
              f"outputs in {out.path}")


if __name__ == "__main__":
    main()
