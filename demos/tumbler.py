"""Figs. 3.6-3.7 of the seed: polydisperse segregation in a half-full rotating tumbler.

The scene (``demos/tumbler.toml``) is the seed's case: a uniform size distribution
0.5 <= a~ <= 1.5 with d0 = 2 mm, discretised with the midpoint rule, Delta a~ = 0.05 (20
species), R = 75 mm, T = 15 mm, omega = 0.25 rad/s (Fr ~ 5e-4), starting well mixed.
``demos/tumbler_bidisperse.toml`` is a bidisperse variant (``--scene``).

This script is the literate version of ``femseg run demos/tumbler.toml``:

1. read the scene and derive the dimensionless groups of eq. (3.11): eps = delta0/R, the layer
   shear rate (1 - eps^2)/eps^2 (eq. F.1), D~ = D/(omega R^2) with D from eq. (5.5), S_ij/R;
2. mesh the half disk with the lens-shaped layer as its own region, build the divergence-free
   velocity from the stream function of (F.1)-(F.5), and rotate the tumbler with
   Crank–Nicolson (the seed's scheme), writing <a~> maps, the 45 deg radial profiles and the
   summary at 0, 1/4, 1/2 and 1 rotation, then until the pattern is steady;
3. report the run's checks: every species' volume is conserved (closed domain, to 1e-8), the
   concentrations stay in [-1e-3, 1 + 1e-3], and sum_i c_i = 1 within the scene's stated
   tolerance: the default one linearly implicit Picard sweep per step keeps sum_i c_i = 1 only to
   O(dt^2) by design (about 2 dt^2, 1e-4 at dt~ = 0.0075), so the tolerance is 20 dt^2
   (:func:`femseg.scenes.tumbler.sum_tolerance`); a run that fails a check ends "failed".

Run::

    mpirun -n 2 python demos/tumbler.py [--scene demos/tumbler_bidisperse.toml] [--out DIR]

With ``CI`` set the run shrinks to a coarse mesh, 4 species and a quarter rotation.
A killed run continues with ``--resume`` (or ``femseg run --resume demos/tumbler.toml``); an
existing output directory is replaced only with ``--overwrite``.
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
from femseg.scenes import tumbler, tumbler_problem
from femseg.scenes.tumbler_output import rotation_text

HERE = Path(__file__).parent

# A coarse, short variant for continuous integration (same physics, fewer species and steps).
CI_OVERRIDES = {
    "numerics": {"h_layer": 0.05, "h_bed": 0.1, "dt": 0.025},
    "run": {"rotations": [0.0, 0.25], "until_steady": False},
}


def _read(path: Path) -> dict:
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    raw.pop("scene")
    if os.environ.get("CI"):
        for section, values in CI_OVERRIDES.items():
            raw.setdefault(section, {}).update(values)
        if raw.get("mixture", {}).get("distribution", "uniform") != "discrete":
            raw["mixture"]["d_alpha"] = 0.25
    return raw


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(HERE / "tumbler.toml"))
    parser.add_argument("--out", default="runs/tumbler")
    parser.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier femseg output directory")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD

    # 1. Validate the scene file and show the dimensionless groups of eq. (3.11).
    params = validate(_read(Path(args.scene)), tumbler_problem.SCHEMA)
    model = tumbler_problem.build_model(params)
    g = model.groups
    if comm.rank == 0:
        print(f"{model.n} species, eps = {g['eps']:.3f}, Fr = {g['froude']:.2e}, "
              f"layer shear rate = {g['layer_shear_rate_1_s']:.2f} 1/s, "
              f"D = {g['D_mm2_s']:.3f} mm^2/s (D~ = {g['D_tilde']:.2e}), "
              f"max S/R = {g['segregation_tilde_max']:.2e}, layer Pe = {g['layer_peclet']:.1f}")

    # 2. Rotate: maps, profiles, fields, checkpoints and summary.json go to the output directory.
    target = Path(args.out)
    if args.resume and (target / "summary.json").is_file():
        out = OutputDir(target.absolute(), comm)
    else:
        out = OutputDir.create(target, overwrite=args.overwrite, comm=comm)
    summary = tumbler.run(params, out, comm=comm, resume=args.resume)

    # 3. The run's checks (a failed one ends the run with status "failed" before this point).
    if comm.rank == 0:
        for name, check in summary["checks"].items():
            print(f"check {name}: {check['value']} (limit {check['limit']})")
        steady = summary["steady"]
        when = (f"after {rotation_text(steady['rotation'])}" if steady["detected"]
                else "not reached")
        print(f"{summary['mesh']['dofs_total']} dofs, {summary['solver']['steps']} steps, "
              f"run time {summary['run_time_s']:.1f} s; steady state ({steady['measure']} "
              f"measure, tol {steady['tol']:g}) {when}; outputs in {out.path}")


if __name__ == "__main__":
    main()
