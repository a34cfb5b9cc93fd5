# # Bulk kinematics of a quasi-2D hopper (eq. 5.4, appendix G, fig. G.2)
#
# The bulk velocity of a discharging hopper follows the kinematic model ``u = -b dw/dx`` (5.4).
# With continuity it becomes ``dw/dz = b d2w/dx2``: height is time-like and the uniform outlet
# velocity ``w = -q_d/W_o`` spreads upwards until, far above the converging section, the flow is a
# plug. We solve it once on the left half of the seed's hopper (W = 0.4 m, W_o = 0.06 m,
# beta = 65 deg, H_v + H_c = 0.84 m, b = 3 d_bar), write the fields for ParaView and plot the
# profiles of fig. G.2 at z = 0.4, 0.8, 1.2 H_c, particle paths and residence times.
#
# This script is the literate version of ``femseg run demos/hopper_kinematics.toml`` (scene
# ``hopper_kinematics``, :mod:`femseg.scenes.hopper_kinematics`), which writes the same outputs.
#
# Run: ``mpirun -n 2 python demos/hopper_kinematics.py [--scene FILE] [--out DIR] [--overwrite]``;
# with the environment variable ``CI`` set the mesh is coarsened (h = 10 mm) so that the demo
# finishes in seconds.

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import os
import tomllib
from pathlib import Path

from mpi4py import MPI

from femseg.config import validate
from femseg.kinematics.hopper import plug_flow_decay_length
from femseg.output import OutputDir
from femseg.scenes import hopper_kinematics as scene

HERE = Path(__file__).parent


def read_scene(path: Path) -> dict:
    """The scene table without its ``scene`` key, coarsened when ``CI`` is set."""
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    raw.pop("scene", None)
    if os.environ.get("CI"):
        raw.setdefault("mesh", {})["h"] = 10.0
    return raw


def main() -> None:
    parser = argparse.ArgumentParser(description="Bulk kinematics of a quasi-2D hopper (fig. G.2)")
    parser.add_argument("--scene", type=Path, default=HERE / "hopper_kinematics.toml")
    parser.add_argument("--out", type=Path, default=Path("runs/hopper_kinematics"))
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier femseg output directory")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD

    # ## The scene file
    # Every key is known in advance; an unknown key (a typo), a wrong unit or a value out of range
    # is an error naming its key path, before any mesh is built.
    params = validate(read_scene(args.scene), scene.SCHEMA)
    case = scene.make_case(params)  # SI units from here on (mm -> m, mm^2/s -> m^2/s)
    g = case.geometry
    if comm.rank == 0:
        print(f"H_c = {g.H_c:.4f} m, H_v = {g.H_v:.4f} m, b = {case.b * 1e3:.2f} mm, "
              f"plug-flow decay length W^2/(4 pi^2 b) = "
              f"{plug_flow_decay_length(g.W, case.b):.3f} m")

    # ## One solve of the kinematic model, then the outputs
    # ``run`` meshes the hopper (structured quadrilaterals, rows graded towards the outlet), solves
    # eq. (5.4) once — the Galerkin solution conserves the discharge on every horizontal section
    # to round-off, which the run checks on 41 sections — and writes the fields, the fig. G.2
    # profiles, the particle paths with their residence times and the figures.
    out = OutputDir.create(args.out, overwrite=args.overwrite, comm=comm)
    summary = scene.run(params, out, comm=comm, quiet=True)
    assert summary["status"] == "complete"
    if comm.rank == 0:
        print(f"{summary['mesh']['dofs']} dofs, solve {summary['solve_time_s']:.2f} s, "
              f"max section-flux error {summary['section_flux']['max_relative_error']:.1e}")
        for entry in summary["residence_times"]:
            print(f"path from x = {entry['x0_mm']:.0f} mm: residence time "
                  f"{entry['time_s']:.2f} s")
        print(f"outputs in {out.path}")


if __name__ == "__main__":
    main()
