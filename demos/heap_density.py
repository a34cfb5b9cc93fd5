"""Density-polydisperse bounded heap: figs. 3.8 and 3.9 of the seed.

Run::

    mpirun -n 2 python demos/heap_density.py [--out runs/heap_density]

Equal-size particles (d = 3 mm) with a uniform density distribution 2500 <= rho <= 7500 kg/m^3
(50 classes of 100 kg/m^3) are fed at q = 1700 mm^2/s. The segregation length is eq. (3.12),
S = C_D d ln(rho_j/rho_i) with C_D = 0.081, oriented so that heavy particles sink (see
:mod:`femseg.segregation`). The inputs and their sources are in ``demos/heap_density.toml``;
the scene writes its own outputs and this script assembles

* fig. 3.8 c: the mean density <rho>(x~, z~) in the flowing layer;
* fig. 3.8 d: <rho> at the layer bottom (deposited on the heap) against x~;
* fig. 3.9: the deposited density distributions of the three thirds against the feed.

Heavy particles sink through the layer and deposit upstream; light ones ride on top to the end
wall. With ``CI`` set the resolution is reduced.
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
from femseg.output import OutputDir, new_figure, plot_field
from femseg.scenes import heap, heap_output

HERE = Path(__file__).resolve().parent


def table(path: Path) -> np.ndarray:
    """A CSV written by the scene (one header line)."""
    return np.loadtxt(path, delimiter=",", skiprows=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/heap_density")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD

    raw = tomllib.loads((HERE / "heap_density.toml").read_text())
    raw.pop("scene")
    if os.environ.get("CI"):
        raw["numerics"].update(n_z=60, dx=0.02)
        raw["mixture"]["d_alpha"] = 0.25
    params = validate(raw, heap.SCHEMA)
    out = OutputDir.create(args.out, overwrite=True, comm=comm)
    summary = heap.run(params, out, comm=comm, quiet=True)

    if comm.rank == 0:
        rho0 = params.mixture.rho0
        means = summary["march"]["deposited_mean"]
        print("deposited <rho> (kg/m^3) by third: "
              + ", ".join(f"{name} {rho0 * v:.0f}" for name, v in means.items())
              + f"; Pe = {summary['groups']['Pe']:.1f}, "
              f"budget error {summary['conservation_worst_relative_error']:.1e}")
        fig = new_figure(figsize=(13.0, 3.6))
        ax_map, ax_bottom, ax_psd = fig.subplots(1, 3)
        grid = table(out.path / "map_march.csv")
        x, z = np.unique(grid[:, 0]), np.unique(grid[:, 1])
        plot_field(ax_map, x, z, rho0 * grid[:, 2].reshape(z.size, x.size),
                   label="<rho> (kg/m^3)", cmap="cividis_r", xlabel="x~", zlabel="z~")
        ax_map.set_title("fig. 3.8 c")
        bottom = table(out.path / "bottom_march.csv")
        ax_bottom.plot(bottom[:, 0], bottom[:, 2], "k-")
        ax_bottom.set(xlabel="x~", ylabel="<rho> at z~ = -1 (kg/m^3)", title="fig. 3.8 d")
        psd = table(out.path / "deposited_march.csv")  # a, rho, weight, feed, thirds (per a~)
        ax_psd.plot(psd[:, 1], psd[:, 3] / rho0, "k-", label="feed")
        for k, (third, colour) in enumerate(zip(heap_output.THIRDS, ("tab:red", "tab:blue",
                                                               "tab:green"))):
            ax_psd.plot(psd[:, 1], psd[:, 4 + k] / rho0, color=colour, label=third)
        ax_psd.set(xlabel="rho (kg/m^3)", ylabel="deposited pdf (m^3/kg)", title="fig. 3.9")
        ax_psd.legend(fontsize="small")
        out.save_figure("fig3_8_fig3_9.png", fig)
        print(f"outputs in {out.path}")


if __name__ == "__main__":
    main()
