"""Figs. 5.5-5.8 and 5.10 of the seed: a hopper filled at the centre, then discharged.

The scene (``demos/hopper_fill_fig57.toml``) is the seed's initially segregated case of §5.3.2:
the quasi-2D hopper of fig. 5.1(a) holding H_v + H_c = 0.8 m of a truncated log-normal mixture
(mean ln a~ = 0.27, sigma = 0.3, 0.5 <= a~ <= 2, d0 = 2 mm, 50 species). Other scene files:
``demos/hopper_fill_uniform.toml`` (the uniform 1-4 mm mixture of fig. 5.8b) and
``demos/hopper_fill_fig510.toml`` (the six sieve classes of table 5.1 filled at 16 cm^2/s,
fig. 5.10), with ``--scene``.

This script is the literate version of ``femseg run demos/hopper_fill_fig57.toml``, plus the
well-mixed start for comparison (fig. 5.7 has both):

1. **fill** (:mod:`femseg.filling`): the feed enters at the centre over W_f = 40 mm; at every
   fill height the heap from the feed zone to the wall is the steady bounded heap of ch. 3
   (eq. 3.9, kinematics E.3) of the local length, marched once per sampled length (the groups
   depend on the length only, so the whole vertical section is one march); the surface rises
   uniformly at the repose angle, so every point of the hopper is mapped to the fill height
   at which the surface passed it and its fraction along that heap: small particles deposit
   near the feed zone, large ones at the walls, a mixed column stays below the feed zone;
2. **hand-over**: the discharge starts from the V of the same volume (the seed's choice); where
   the V lies above the final fill surface (near the walls) the filling is continued; the P1
   state on the discharge mesh is fitted to the exact volumes of the V state;
3. **discharge** (:mod:`femseg.scenes.hopper`, as ``demos/hopper_discharge.py``), writing the
   mean-size maps at t = 0, 1.5, 3, 4.5, 6 s (fig. 5.5), width profiles at fixed heights, the
   flowing layer at 2.4 s (fig. 5.6), a_d/a_t against V_d/V_t (fig. 5.7), the discharged PSDs at
   V_d/V_t = 0, 0.5, 1 (fig. 5.8) and nine equal samples (fig. 5.10b);
4. the same hopper discharged from the well-mixed state (``--no-mixed`` skips it), and both
   discharge profiles on one plot (``fig57.png``): small particles first from the filled
   hopper, large at the end, with the crossover V_d/V_t printed (the experiment: about 0.5).

Run::

    mpirun -n 2 python demos/hopper_fill.py [--scene FILE] [--out DIR] [--no-mixed]

With ``CI`` set the run shrinks to a coarse mesh, 6 species and 1.5 s of discharge.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import copy
import os
import tomllib
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femseg.config import validate
from femseg.output import OutputDir, new_figure
from femseg.scenes import hopper

HERE = Path(__file__).parent

# A coarse, short variant for continuous integration (same physics, fewer species and steps).
CI_OVERRIDES = {
    "mixture": {"d_alpha": 0.25},
    "fill": {"heights": 2, "n_z": 30, "dx": 0.05, "dz": "10 mm", "n_x": 40},
    "numerics": {"h_layer": "8 mm", "h_bulk": "40 mm", "h_kinematics": "10 mm", "dt": "0.025 s"},
    "run": {"times": [0.0, 1.5], "layer_times": [1.0], "t_end": "1.5 s"},
    "outputs": {"fields": False},
}


def read_scene(path: Path) -> dict:
    """The scene table (without ``scene``), shortened when ``CI`` is set."""
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    raw.pop("scene")
    if os.environ.get("CI"):
        for section, values in CI_OVERRIDES.items():
            raw.setdefault(section, {}).update(values)
    return raw


def run(raw: dict, out: Path, comm: MPI.Comm) -> dict:
    target = OutputDir.create(out, overwrite=True, comm=comm)
    try:
        return hopper.run(validate(raw, hopper.SCHEMA), target, comm=comm)
    finally:
        target.release()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(HERE / "hopper_fill_fig57.toml"))
    parser.add_argument("--out", default="runs/hopper_fill")
    parser.add_argument("--no-mixed", action="store_true", help="skip the well-mixed start")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    out = Path(args.out)
    raw = read_scene(Path(args.scene))
    filled = run(raw, out / "filled", comm)
    runs = {"centre-filled": filled}
    if not args.no_mixed:
        mixed_raw = copy.deepcopy(raw)
        mixed_raw.pop("fill")
        runs["well mixed"] = run(mixed_raw, out / "mixed", comm)
    d, f = filled["discharge"], filled["fill"]
    if comm.rank == 0:
        print(f"fill: {f['t_fill_s']:.0f} s to z_f = {f['z_end_mm']:.0f} mm, "
              f"{len(f['heaps'])} heap marches, fed volumes held to {f['budget']['worst']:.1e}; "
              f"mean size filled {f['mean']['filled']:.4g}, V state {f['mean']['v_state']:.4g} "
              f"(feed {f['mean']['feed']:.4g})")
        print(f"discharge: a_d/a_t from {np.nanmin(d['a_d_over_a_t']):.3f} to "
              f"{np.nanmax(d['a_d_over_a_t']):.3f}, crossover V_d/V_t = {d['crossover']}, "
              f"nine samples {np.round(filled['samples']['mean_over_a_t'], 3).tolist()}")
    fig = new_figure(figsize=(5.0, 3.4))
    if comm.rank == 0:
        ax = fig.add_subplot()
        for (label, s), colour in zip(runs.items(), ("tab:blue", "tab:red"), strict=False):
            ax.plot(s["discharge"]["V_d_over_V_t"], s["discharge"]["a_d_over_a_t"],
                    color=colour, label=label)
            ax.plot(s["samples"]["V_d_over_V_t"], s["samples"]["mean_over_a_t"], "o",
                    color=colour, ms=4, mfc="none")
        ax.axhline(1.0, color="k", lw=0.5)
        ax.set_xlabel("V_d/V_t")
        ax.set_ylabel("a_d/a_t")
        ax.set_title("discharge profile (fig. 5.7); circles: nine equal samples")
        ax.legend(fontsize=7)
    target = OutputDir.create(out / "compare", overwrite=True, comm=comm)
    target.save_figure("fig57.png", fig)
    target.release()


if __name__ == "__main__":
    main()
