"""Beyond the seed (ch. 4 §4.6): does a hopper filled with a modulated feed discharge mixed?

Chapter 4 closes with a claim it does not compute: a heap filled with a modulated feed rate
(stratified layers) should leave a hopper more mixed than one filled at a steady rate, "as the
layers remix". This script makes it computable with the pieces of the hopper scene:

1. the fill (:mod:`femseg.filling`) at the mean rate q = 1600 mm^2/s, steady or alternating a
   fast and a slow phase (:class:`femseg.filling.FillFeed`: q_fast/q_slow = 11.8 and a 25 s
   period as fig. 4.2, the duty cycle t_fast/period swept); each phase's flowing layer has its
   own thickness delta (q_j/q)^0.353 (fig. 4.2's Lambda_s/Lambda_f) and deposits its own steady
   heap (the stand-in for the switching model of the modulated-heap scene, valid when the
   phases last several residence times of the layer: tau_j is reported per phase);
2. the discharge from the V of the fill's volume, as for ``demos/hopper_fill.py``;
3. ``femseg sweep`` over the duty cycle (``demos/sweeps/hopper_fill_duty.toml``; duty 0 is the
   steady fill) with the spread of every discharge profile: max |a_d/a_t - 1| and the standard
   deviation of a_d/a_t over V_d/V_t (``sweep.csv``, ``sweep.png``, ``sweep_profiles.png``).

Run::

    mpirun -n 2 python demos/hopper_fill_modulated.py [--out DIR]

With ``CI`` set: 4 species, coarse meshes, 1 s of discharge, two duty cycles.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import os
import tomllib
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femseg.run import run_sweep_table

HERE = Path(__file__).parent
SWEEP = HERE / "sweeps" / "hopper_fill_duty.toml"

CI_OVERRIDES = {
    "mixture": {"d_alpha": 0.4},
    "fill": {"heights": 2, "n_z": 30, "dx": 0.05, "dz": "10 mm", "n_x": 40},
    "numerics": {"h_layer": "5 mm", "h_bulk": "30 mm", "h_kinematics": "10 mm", "dt": "0.025 s"},
    "run": {"times": [0.0], "layer_times": [0.5], "t_end": "1 s"},
    "sweep": {"fill.modulation.duty": [0.0, 0.5]},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/hopper_fill_modulated")
    args = parser.parse_args()
    raw = tomllib.loads(SWEEP.read_text(encoding="utf-8"))
    if os.environ.get("CI"):
        for section, values in CI_OVERRIDES.items():
            if section == "sweep":
                raw["sweep"] = dict(values)
            else:
                raw.setdefault(section, {}).update(values)
    target, summaries = run_sweep_table(raw, out=args.out, overwrite=True, quiet=True,
                                        source=str(SWEEP))
    if MPI.COMM_WORLD.rank == 0:
        print("duty | max |a_d/a_t - 1| | std a_d/a_t | crossover V_d/V_t")
        for duty, s in zip(raw["sweep"]["fill.modulation.duty"], summaries, strict=True):
            sp = s["discharge"]["spread"]
            print(f"{duty:4.2f} | {sp['max_deviation']:.4f} | {sp['std']:.4f} | "
                  f"{s['discharge']['crossover']}")
        print(f"figure: {target.path / 'sweep.png'}")
        assert all(np.isfinite(s["discharge"]["spread"]["std"]) for s in summaries)


if __name__ == "__main__":
    main()
