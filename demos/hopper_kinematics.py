# # Bulk kinematics of a quasi-2D hopper (eq. 5.4, appendix G, fig. G.2)
#
# The bulk velocity of a discharging hopper follows the kinematic model ``u = -b dw/dx`` (5.4).
# With continuity it becomes ``dw/dz = b d2w/dx2``: height is time-like and the uniform outlet
# velocity ``w = -q_d/W_o`` spreads upwards until, far above the converging section, the flow is a
# plug. We solve it once on the left half of the seed's hopper (W = 0.4 m, W_o = 0.06 m,
# beta = 65 deg, H_v + H_c = 0.84 m, b = 3 d_bar), write the fields for ParaView and plot the
# profiles of fig. G.2 at z = 0.4, 0.8, 1.2 H_c, particle paths and residence times.
#
# Run: ``mpirun -n 2 python demos/hopper_kinematics.py [--scene FILE] [--out DIR]``; with the
# environment variable ``CI`` set the mesh is coarsened so that the demo finishes in seconds.

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import argparse
import os
import time
import tomllib
from pathlib import Path

import numpy as np
from dolfinx import io
from mpi4py import MPI

from femseg.errors import FemsegError
from femseg.kinematics.hopper import kinematic_length, plug_flow_decay_length, solve_bulk_velocity
from femseg.meshes.hopper import HopperGeometry, build_hopper_mesh

# ## The scene file
# Every key is known in advance; an unknown key (a typo) is an error naming it.

SCHEMA = {
    "geometry": {"W", "W_o", "beta_deg", "total_height"},
    "material": {"d_bar", "b_factor"},
    "flow": {"q_d"},
    "mesh": {"h", "grading_outlet", "grading_centre"},
    "output": {"profile_heights", "path_starts"},
}


def load_scene(path: Path) -> dict:
    """Read the TOML scene and reject unknown sections and keys."""
    with open(path, "rb") as f:
        scene = tomllib.load(f)
    for section, values in scene.items():
        if section not in SCHEMA:
            raise FemsegError(section, "unknown section", ", ".join(sorted(SCHEMA)))
        for key in values:
            if key not in SCHEMA[section]:
                raise FemsegError(f"{section}.{key}", "unknown key",
                                  ", ".join(sorted(SCHEMA[section])))
    for section, keys in SCHEMA.items():
        missing = keys - set(scene.get(section, {}))
        if missing:
            raise FemsegError(f"{section}.{sorted(missing)[0]}", "missing key")
    return scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scene", type=Path, default=Path(__file__).with_suffix(".toml"))
    parser.add_argument("--out", type=Path, default=Path("results/hopper_kinematics"))
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    scene = load_scene(args.scene)
    if comm.rank == 0:
        args.out.mkdir(parents=True, exist_ok=True)

    # ## Geometry, mesh and the kinematic length b
    geo = scene["geometry"]
    H_c = 0.5 * (geo["W"] - geo["W_o"]) * np.tan(np.radians(geo["beta_deg"]))
    hopper = HopperGeometry(W=geo["W"], W_o=geo["W_o"], beta_deg=geo["beta_deg"],
                            H_v=geo["total_height"] - H_c)
    h = 0.01 if os.environ.get("CI") else scene["mesh"]["h"]
    domain = build_hopper_mesh(hopper, half=True, h=h,
                               grading_outlet=scene["mesh"]["grading_outlet"],
                               grading_centre=scene["mesh"]["grading_centre"], comm=comm)
    b = kinematic_length(scene["material"]["d_bar"], factor=scene["material"]["b_factor"])
    q_d = scene["flow"]["q_d"]

    # ## One solve of the kinematic model
    # The Galerkin solution conserves the discharge on every horizontal section.
    t0 = time.perf_counter()
    bulk = solve_bulk_velocity(domain, q_d=q_d, b=b)
    t_solve = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    z_checks = np.linspace(0.0, hopper.H, 9)
    flux_error = max(abs(bulk.section_flux(z) / bulk.meshed_flux - 1.0) for z in z_checks)
    dofs = bulk.w.function_space.dofmap.index_map.size_global
    if comm.rank == 0:
        print(f"H_c = {hopper.H_c:.4f} m, H_v = {hopper.H_v:.4f} m, b = {b * 1e3:.2f} mm, "
              f"{dofs} dofs, solve {t_solve:.2f} s, max section-flux error {flux_error:.1e}")

    # ## Fields for ParaView
    with io.VTXWriter(comm, args.out / "hopper_velocity.bp",
                      [bulk.velocity, bulk.w, bulk.u, bulk.speed, bulk.shear_rate]) as vtx:
        vtx.write(0.0)

    # ## Profiles of fig. G.2 and particle paths (collective evaluation, plotting on rank 0)
    x = np.linspace(0.0, 0.5 * hopper.W, 201)
    profiles = {}
    for frac in scene["output"]["profile_heights"]:
        z = frac * hopper.H_c
        x_row = np.linspace(float(hopper.left_wall(z)), 0.5 * hopper.W, len(x))
        profiles[frac] = (x_row, bulk.evaluate(np.column_stack([x_row, np.full_like(x_row, z)])))
    z_top = hopper.H - 1e-6
    paths = [bulk.particle_path(x0, z_top) for x0 in scene["output"]["path_starts"]]
    ell = plug_flow_decay_length(hopper.W, b)
    if comm.rank != 0:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_u, ax_w) = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
    for (frac, (xr, vel)), colour in zip(profiles.items(), ["red", "blue", "magenta"]):
        ax_u.plot(xr, vel[:, 0], color=colour, label=f"z = {frac:g} H_c")
        ax_w.plot(xr, vel[:, 1], color=colour)
    ax_u.set(xlabel="x (m)", ylabel="u (m/s)", title="(a) streamwise velocity")
    ax_w.set(xlabel="x (m)", ylabel="w (m/s)", title="(b) vertical velocity")
    ax_u.legend()
    fig.savefig(args.out / "fig_G2_profiles.png", dpi=150)

    fig, ax = plt.subplots(figsize=(3.6, 6), constrained_layout=True)
    wall_z = np.array([0.0, hopper.H_c, hopper.H])
    ax.plot(hopper.left_wall(wall_z), wall_z, "k-")
    ax.plot([hopper.x_outlet[0], 0.5 * hopper.W], [0, 0], "k:")
    for path in paths:
        ax.plot(path.x, path.z, lw=1)
        ax.annotate(f"{path.residence_time:.1f} s", (path.x[0], path.z[0]), fontsize=7,
                    rotation=60)
    ax.set(xlabel="x (m)", ylabel="z (m)", aspect="equal",
           title=f"paths, residence time\n(plug decay length {ell:.2f} m)")
    fig.savefig(args.out / "particle_paths.png", dpi=150)
    for path in paths:
        print(f"path from x = {path.x[0]:.3f} m: residence time {path.residence_time:.2f} s")


if __name__ == "__main__":
    main()
