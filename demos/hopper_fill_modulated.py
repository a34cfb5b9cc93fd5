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
   deviation of a_d/a_t over V_d/V_t (``sweep.csv``; ``sweep.png``: every case's a_d/a_t and
   the spread against the duty cycle). The table printed at the end gives each case's status
   and c_min, the spread, and the layering of its filled state (``fill.stratification``: the
   amplitude of the mean size along a vertical line through the heaps and its period in
   height, against the q period/W of the feed).

Run::

    mpirun -n 2 python demos/hopper_fill_modulated.py [--out DIR]

With ``CI`` set: 4 species, coarse meshes, 1 s of discharge, two duty cycles.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import json
import os
import sys
import tomllib
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femseg.errors import RunFailed
from femseg.run import run_sweep_table

HERE = Path(__file__).parent
SWEEP = HERE / "sweeps" / "hopper_fill_duty.toml"

CI_OVERRIDES = {
    "mixture": {"d_alpha": 0.4},
    "fill": {"heights": 2, "n_z": 30, "dx": 0.05, "dz": "10 mm", "n_x": 40},
    "numerics": {"h_layer": "5 mm", "h_bulk": "30 mm", "h_centre": "5 mm", "h_kinematics": "10 mm",
                 "dt": "0.025 s"},
    "run": {"times": [0.0], "layer_times": [0.5], "t_end": "1 s"},
    "sweep": {"fill.modulation.duty": [0.0, 0.5]},
}


def sweep_table(*, ci: bool) -> dict:
    """The sweep file's table, with :data:`CI_OVERRIDES` applied if ``ci``."""
    raw = tomllib.loads(SWEEP.read_text(encoding="utf-8"))
    if ci:
        for section, values in CI_OVERRIDES.items():
            if section == "sweep":
                raw["sweep"] = dict(values)
            else:
                raw.setdefault(section, {}).update(values)
    return raw


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/hopper_fill_modulated")
    args = parser.parse_args()
    raw = sweep_table(ci=bool(os.environ.get("CI")))
    failure = None
    try:
        target, summaries = run_sweep_table(raw, out=args.out, overwrite=True, quiet=True,
                                            source=str(SWEEP))
    except RunFailed as err:  # a case failed its checks: print what there is, then say so
        failure = err
        target = Path(args.out)
        summaries = [c["summary"] for c in json.loads(
            (target / "summary.json").read_text(encoding="utf-8"))["cases"]]
    else:
        target = target.path
    duties = raw["sweep"]["fill.modulation.duty"]
    if MPI.COMM_WORLD.rank == 0:
        print("| duty | status (c_min) | max abs(a_d/a_t - 1) | std a_d/a_t | crossover V_d/V_t | "
              "layering amplitude | period mm (feed's) | run s |")
        print("|---|---|---|---|---|---|---|---|")
        for duty, s in zip(duties, summaries, strict=True):
            print(row(duty, s))
        print(f"figure: {target / 'sweep.png'}")
    if failure is not None:
        bad = [f"duty {d:g} ({s.get('status')}, c_min {c_min(s)})"
               for d, s in zip(duties, summaries, strict=True) if s.get("status") != "complete"]
        if MPI.COMM_WORLD.rank == 0:
            print("FAILED: " + "; ".join(bad) + ": these cases left their checks, so their "
                  "spread is not a result (see README, Known limitations)", file=sys.stderr)
        sys.exit(3)
    assert all(np.isfinite(s["discharge"]["spread"]["std"]) for s in summaries)


def c_min(s: dict) -> str:
    """A case's smallest concentration, or "n/a" if it stopped before reporting one."""
    value = (s.get("concentration") or {}).get("min")
    return "n/a" if value is None else f"{value:.2e}"


def row(duty: float, s: dict) -> str:
    """One case of the printed table (markdown)."""
    if "discharge" not in s:  # the case stopped before its discharge ended
        return f"| {duty:4.2f} | {s.get('status')}: {s.get('error', '')} | | | | | | |"
    sp, strat = s["discharge"]["spread"], s["fill"]["stratification"] or {}
    period = strat.get("period_mm")
    expected = strat.get("expected_period_mm")
    layering = "-" if period is None else f"{period:.1f} ({expected:.1f})"
    crossover = s["discharge"]["crossover"]
    return (f"| {duty:4.2f} | {s['status']} ({s['concentration']['min']:.1e}) | "
            f"{sp['max_deviation']:.4f} | {sp['std']:.4f} | "
            f"{'-' if crossover is None else f'{crossover:.3f}'} | "
            f"{strat.get('amplitude', float('nan')):.3f} | {layering} | "
            f"{s.get('run_time_s', float('nan')):.0f} |")


if __name__ == "__main__":
    main()
