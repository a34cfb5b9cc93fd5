"""Size-polydisperse bounded heap: figs. 3.3 and 3.4 of the seed for three feed distributions.

Run (any number of ranks; each scene's x~-march runs redundantly on every rank)::

    mpirun -n 2 python demos/heap_polydisperse.py [--out runs/heap_polydisperse]

For each of the uniform (q = 1700 mm^2/s), log-normal and triangular (q = 1600 mm^2/s) feeds
between 1 and 4 mm (a~ = 0.5 ... 2, 50 species, Delta a~ = 0.03), the steady flowing layer of the
heap (eq. 3.9) is marched from the feed zone (x~ = 0) to the end wall (x~ = 1). The scene files
``demos/heap_{uniform,lognormal,triangular}.toml`` hold the inputs and where each comes from;
this script only runs them (marching path) and assembles the paper's panels:

* fig. 3.3 d-f: the mean diameter <a~>(x~, z~) in the flowing layer;
* fig. 3.3 g-i: <a~> at the layer bottom (= what deposits on the heap) against x~;
* fig. 3.4 a-c: the deposited size distributions of the upstream, midstream and downstream
  thirds against the feed distribution.

With ``CI`` set in the environment the resolution is reduced (a smoke test of the script).
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import os
import tomllib
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femseg.config import validate
from femseg.output import OutputDir, Summary, new_figure, plot_field
from femseg.scenes import heap, heap_output

HERE = Path(__file__).resolve().parent
CASES = ("uniform", "lognormal", "triangular")


def scene(name: str) -> dict:
    """The scene table of ``demos/heap_<name>.toml`` (marching path, shortened under CI)."""
    raw = tomllib.loads((HERE / f"heap_{name}.toml").read_text())
    raw.pop("scene")
    raw["numerics"]["path"] = "march"
    if os.environ.get("CI"):
        raw["numerics"].update(n_z=60, dx=0.02)
        raw["mixture"]["d_alpha"] = 0.1
    return raw


def table(path: Path) -> np.ndarray:
    """A CSV written by the scene (one header line)."""
    return np.loadtxt(path, delimiter=",", skiprows=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/heap_polydisperse")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    top = OutputDir.create(args.out, overwrite=True, comm=comm)
    overview = Summary(top)  # marks the directory as a femseg run (re-runs may overwrite it)

    # 1. Run the three scenes; each writes summary.json, CSVs, figures and ParaView fields.
    for name in CASES:
        params = validate(scene(name), heap.SCHEMA)
        out = OutputDir.create(top.path / name, overwrite=True, comm=comm)
        summary = heap.run(params, out, comm=comm, quiet=True)
        overview[name] = {key: summary[key] for key in ("groups", "march", "status")}
        if comm.rank == 0:
            groups, means = summary["groups"], summary["march"]["deposited_mean"]
            print(f"{name:>10}: {groups['n_species']} species, Pe = {groups['Pe']:.1f}, "
                  f"max Lambda = {groups['Lambda_max']:.2f}, deposited <a~> by third "
                  + ", ".join(f"{v:.3f}" for v in means.values())
                  + f", budget error {summary['conservation_worst_relative_error']:.1e}")

    # 2. Assemble figs. 3.3 (d-i) and 3.4 (a-c) from the CSVs on rank 0.
    if comm.rank == 0:
        fig = new_figure(figsize=(13.0, 9.0))
        axes = fig.subplots(3, 3)
        for col, name in enumerate(CASES):
            grid = table(top.path / name / "map_march.csv")
            x, z = np.unique(grid[:, 0]), np.unique(grid[:, 1])
            plot_field(axes[0, col], x, z, grid[:, 2].reshape(z.size, x.size), label="<a~>",
                       vmin=0.7, vmax=1.8, xlabel="x~", zlabel="z~")
            axes[0, col].set_title(f"{name}: <a~>(x~, z~) (fig. 3.3)")
            bottom = table(top.path / name / "bottom_march.csv")
            axes[1, col].plot(bottom[:, 0], bottom[:, 1], "k-")
            axes[1, col].set(xlabel="x~", ylabel="<a~> at z~ = -1", ylim=(0.7, 1.9))
            # columns: a~, diameter, weight, feed, upstream, midstream, downstream
            psd = table(top.path / name / "deposited_march.csv")
            axes[2, col].plot(psd[:, 0], psd[:, 3], "k-", label="feed")
            for k, (third, colour) in enumerate(zip(heap_output.THIRDS,
                                                    ("tab:red", "tab:blue", "tab:green"))):
                axes[2, col].plot(psd[:, 0], psd[:, 4 + k], color=colour, label=third)
            axes[2, col].set(xlabel="a~", ylabel="deposited pdf (fig. 3.4)")
            axes[2, col].legend(fontsize="small")
        top.save_figure("fig3_3_fig3_4.png", fig)
    overview.complete(scene="heap", cases=list(CASES))
    if comm.rank == 0:
        print(f"outputs in {top.path}: fig3_3_fig3_4.png and one directory per distribution")


if __name__ == "__main__":
    main()
