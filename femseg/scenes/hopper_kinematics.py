"""Bulk kinematics of a quasi-2D hopper, eq. (5.4), app. G, fig. G.2 (scene ``hopper_kinematics``).

The bulk velocity of a discharging hopper follows the kinematic model ``u = -b dw/dx`` (5.4);
with continuity it becomes ``dw/dz = b d2w/dx2``, height playing the role of time: the uniform
outlet velocity ``w = -q_d/W_o`` spreads upwards until, far above the converging section, the
flow is a plug. It is solved once (:func:`femseg.kinematics.hopper.solve_bulk_velocity`, exact
section-flux conservation on the structured quadrilateral mesh) on the left half of the hopper
(``mesh.half``) with ``b = b_factor d_bar`` (sec. 5.3.1) and ``D = C_D gamma_dot d_bar^2``
(eq. 5.5).

Units. Scene inputs follow the package rule: bare lengths in mm (``W``, ``W_o``,
``total_height``, ``d_bar``, ``h``, ``path_starts``; strings such as ``"0.4 m"`` are accepted),
``q_d`` in mm^2/s, ``beta`` in degrees. The kinematics work in SI internally
(:mod:`femseg.kinematics.hopper`): inputs are converted at this boundary (mm -> m,
mm^2/s -> m^2/s) and the outputs are SI — ParaView fields on the mesh in m (velocity m/s, shear
rate 1/s, D m^2/s), CSV columns and figure axes in m, m/s and s (the units of fig. G.2); the
summary echoes the inputs in their scene units and names the unit of every derived number.

Outputs (``out``): ``summary.json``; ``fields/velocity.bp`` (vector ``(u, w)``) and
``fields/bulk.bp`` (``u``, ``w``, ``speed``, ``shear_rate``, ``D``) for ParaView;
``profiles/z_<f>Hc.csv`` (``u``, ``w`` across the width at ``z = f H_c``, fig. G.2, for
``sampling.profile_heights``); ``paths/path_<k>.csv`` (``t``, ``x``, ``z`` of the particle paths
from the top at ``sampling.path_starts``) and ``paths/residence_times.csv``;
``fig_G2_profiles.png`` and ``particle_paths.png`` (paths labelled by a legend, so the labels
never overlap). The run's check: the discharge through every one of 41 horizontal sections
equals ``q_d`` (half: ``q_d/2``) to 1e-10 relative (quadrilateral cells; ``O(h^2)``, limit 1e-2,
with triangles).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from mpi4py import MPI

from femseg.config import OUTPUTS, Field, Params, Section, register_schema, validate
from femseg.errors import FemsegError
from femseg.kinematics.hopper import (
    BulkKinematics,
    BulkVelocity,
    ParticlePath,
    kinematic_length,
    plug_flow_decay_length,
    solve_bulk_velocity,
)
from femseg.meshes.hopper import HopperGeometry, build_hopper_mesh
from femseg.output import FieldWriter, OutputDir, new_figure
from femseg.scenes.base import SceneRun

__all__ = ["SCHEMA", "HopperKinematicsCase", "make_case", "paths_figure", "profiles_figure",
           "run", "solve"]

MM = 1e-3
"""One mm in m (scene lengths are mm, the kinematics SI)."""

FLUX_LINES = 41
"""Horizontal sections on which the discharge is checked."""

SCHEMA = Section(
    "hopper_kinematics",
    Section(
        "geometry",
        Field("W", float, default=400.0, units="mm", lo=0.0, lo_open=True,
              doc="width of the vertical section"),
        Field("W_o", float, default=60.0, units="mm", lo=0.0, lo_open=True, doc="outlet width"),
        Field("beta", float, default=65.0, units="deg", lo=0.0, hi=90.0, lo_open=True,
              hi_open=True, doc="wall inclination from the horizontal"),
        Field("total_height", float, default=840.0, units="mm", lo=0.0, lo_open=True,
              doc="H_v + H_c"),
        doc="the hopper of fig. 5.1(a); the seed's: W = 0.4 m, W_o = 0.06 m, 65 deg, 0.84 m",
    ),
    Section(
        "material",
        Field("d_bar", float, default=2.3, units="mm", lo=0.0, lo_open=True,
              doc="mean particle diameter"),
        Field("b_factor", float, default=3.0, lo=1.5, hi=4.5,
              doc="b = b_factor d_bar, eq. 5.4 (sec. 5.3.1)"),
        Field("C_D", float, default=0.1, lo=0.0, lo_open=True,
              doc="D = C_D gamma_dot d_bar^2, eq. 5.5"),
    ),
    Section(
        "flow",
        Field("q_d", float, default=40000.0, units="mm^2/s", lo=0.0, lo_open=True,
              doc="2-D discharge rate of the whole hopper; the fields are linear in q_d"),
    ),
    Section(
        "mesh",
        Field("h", float, default=2.5, units="mm", lo=0.0, lo_open=True,
              doc="row and column spacing"),
        Field("grading_outlet", float, default=2.0, lo=1.0, hi=100.0,
              doc="row spacing at z = H_c over that at the outlet"),
        Field("grading_centre", float, default=1.0, lo=1.0, hi=100.0,
              doc="column spacing at the wall over that at the centre line"),
        Field("cell", str, default="quadrilateral", choices=("quadrilateral", "triangle"),
              doc="quadrilaterals conserve the discharge exactly"),
        Field("half", bool, default=True, doc="left half with a symmetry line"),
    ),
    Section(
        "sampling",
        Field("profile_heights", list[float], default=[0.4, 0.8, 1.2], lo=0.0,
              doc="z / H_c of the fig. G.2 profiles"),
        Field("path_starts", list[float], default=[20.0, 60.0, 100.0, 140.0, 180.0], units="mm",
              lo=0.0, doc="x of particle paths starting at the top"),
    ),
    OUTPUTS,
)
register_schema("hopper_kinematics", SCHEMA)


class HopperKinematicsCase:
    """The validated scene in SI units (the kinematics' units).

    Attributes:
        geometry: the hopper (m, deg).
        d_bar, b, q_d, C_D: mean diameter (m), kinematic length (m), discharge (m^2/s), eq. 5.5.
        h, grading_outlet, grading_centre, cell, half: mesh options (``h`` in m).
        profile_heights: z / H_c of the profiles; path_starts: x of the paths (m).
    """

    def __init__(self, p: Params) -> None:
        g, mat, mesh, smp = p.geometry, p.material, p.mesh, p.sampling
        if g.W_o >= g.W:
            raise FemsegError("geometry.W_o", f"got {g.W_o:g} mm", f"(0, W = {g.W:g}) mm")
        H_c = 0.5 * (g.W - g.W_o) * math.tan(math.radians(g.beta))
        if g.total_height < H_c:
            raise FemsegError("geometry.total_height", f"got {g.total_height:g} mm, below the "
                              f"converging section H_c = {H_c:.4g} mm", f">= {H_c:.4g} mm")
        self.geometry = HopperGeometry(W=g.W * MM, W_o=g.W_o * MM, beta_deg=g.beta,
                                       H_v=(g.total_height - H_c) * MM)
        self.d_bar = mat.d_bar * MM
        self.b = kinematic_length(self.d_bar, factor=mat.b_factor)
        self.C_D = mat.C_D
        self.q_d = p.flow.q_d * MM**2
        if mesh.h > 0.5 * g.W_o:
            raise FemsegError("mesh.h", f"got {mesh.h:g} mm: coarser than half the outlet",
                              f"(0, W_o/2 = {0.5 * g.W_o:g}] mm")
        self.h = mesh.h * MM
        self.grading_outlet, self.grading_centre = mesh.grading_outlet, mesh.grading_centre
        self.cell, self.half = mesh.cell, mesh.half
        x_max = 0.5 * g.W if mesh.half else g.W
        for k, x0 in enumerate(smp.path_starts):
            if not 0.0 <= x0 <= x_max:
                raise FemsegError(f"sampling.path_starts[{k}]", f"got {x0:g} mm",
                                  f"[0, {x_max:g}] mm (the meshed width at the top)")
        top = g.total_height / H_c
        for k, f in enumerate(smp.profile_heights):
            if f > top:
                raise FemsegError(f"sampling.profile_heights[{k}]", f"got {f:g}",
                                  f"[0, (H_v + H_c)/H_c = {top:.4g}]")
        self.profile_heights = tuple(smp.profile_heights)
        self.path_starts = tuple(x0 * MM for x0 in smp.path_starts)

    @property
    def x_max(self) -> float:
        """Right end of the meshed width (m): ``W/2`` (half) or ``W``."""
        return 0.5 * self.geometry.W if self.half else self.geometry.W


def make_case(config: Mapping[str, Any]) -> HopperKinematicsCase:
    """Validate (if needed) and convert the scene to SI (:class:`HopperKinematicsCase`)."""
    return HopperKinematicsCase(config if isinstance(config, Params) else
                                validate(config, SCHEMA))


def solve(case: HopperKinematicsCase, *, comm: MPI.Comm) -> tuple[BulkKinematics, float]:
    """Mesh the hopper and solve eq. (5.4); returns the provider and the solve time (s)."""
    domain = build_hopper_mesh(case.geometry, half=case.half, h=case.h,
                               grading_outlet=case.grading_outlet,
                               grading_centre=case.grading_centre, cell=case.cell, comm=comm)
    comm.barrier()
    start = time.perf_counter()
    bulk = solve_bulk_velocity(domain, q_d=case.q_d, b=case.b)
    kinematics = BulkKinematics(bulk, d_bar=case.d_bar, C_D=case.C_D)
    return kinematics, comm.allreduce(time.perf_counter() - start, op=MPI.MAX)


def _profiles(case: HopperKinematicsCase, bulk: BulkVelocity,
              n: int = 201) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """``{f: (x, (u, w))}`` across the meshed width at ``z = f H_c`` (collective)."""
    g, out = case.geometry, {}
    for f in case.profile_heights:
        z = min(f * g.H_c, g.H)
        x = np.linspace(float(g.left_wall(z)), case.x_max, n)
        out[f] = (x, bulk.evaluate(np.column_stack([x, np.full_like(x, z)])))
    return out


def profiles_figure(profiles: Mapping[float, tuple[np.ndarray, np.ndarray]]) -> Figure:
    """Fig. G.2: (a) u and (b) w across the width at the requested heights."""
    fig = new_figure(figsize=(9.0, 3.6))
    ax_u, ax_w = fig.subplots(1, 2)
    colours = ["red", "blue", "magenta", "green", "orange", "black"]
    for k, (f, (x, vel)) in enumerate(profiles.items()):
        colour = colours[k % len(colours)]
        ax_u.plot(x, vel[:, 0], color=colour, label=rf"$z = {f:g}\,H_c$")
        ax_w.plot(x, vel[:, 1], color=colour)
    ax_u.set(xlabel=r"$x$ (m)", ylabel=r"$u$ (m/s)", title="(a) streamwise velocity")
    ax_w.set(xlabel=r"$x$ (m)", ylabel=r"$w$ (m/s)", title="(b) vertical velocity")
    ax_u.legend()
    return fig


def paths_figure(geometry: HopperGeometry, paths: list[ParticlePath], *, x_max: float,
                 decay_length: float) -> Figure:
    """Particle paths in the hopper; each labelled in a legend below the axes (no overlaps)."""
    fig = new_figure(figsize=(4.2, 7.0))
    ax = fig.add_subplot()
    wall_z = np.array([0.0, geometry.H_c, geometry.H])
    ax.plot(geometry.left_wall(wall_z), wall_z, "k-", lw=1.0)
    if x_max > 0.5 * geometry.W:
        ax.plot(geometry.W - geometry.left_wall(wall_z), wall_z, "k-", lw=1.0)
    ax.plot([geometry.x_outlet[0], min(geometry.x_outlet[1], x_max)], [0.0, 0.0], "k:", lw=1.0)
    for path in paths:
        ax.plot(path.x, path.z, lw=1.0,
                label=rf"$x_0 = {path.x[0] * 1e3:.0f}$ mm: $T = {path.residence_time:.2f}$ s")
    ax.set(xlabel=r"$x$ (m)", ylabel=r"$z$ (m)", aspect="equal",
           title=f"particle paths and residence times $T$\n"
                 f"(plug-flow decay length {decay_length:.2f} m)")
    fig.legend(loc="outside lower center", fontsize=8, ncols=1)
    return fig


def run(config: Mapping[str, Any], out: OutputDir, *, comm: MPI.Comm = MPI.COMM_WORLD,
        quiet: bool = False, resume: bool = False) -> dict[str, Any]:
    """Solve the bulk kinematics and write the outputs of the module docstring.

    Args:
        config: validated ``hopper_kinematics`` parameters (or a raw table, validated here).
        out: the run's output directory.
        comm: communicator of the run.
        quiet: print nothing.
        resume: return the summary of a completed earlier run in ``out`` with the same inputs
            without recomputing (one solve has no intermediate state worth resuming).

    Returns:
        The summary dictionary (also written to ``summary.json``).

    Raises:
        FemsegError: bad input, before the run starts (naming the key path).
        RunFailed: the section-flux check failed (the outputs are kept).
    """
    p = config if isinstance(config, Params) else validate(config, SCHEMA)
    with SceneRun("hopper_kinematics", p, out, comm=comm, quiet=quiet, resume=resume,
                  requires=("section_flux",)) as scene:
        if scene.finished:
            return scene.data
        start = time.perf_counter()
        case = make_case(p)
        g = case.geometry
        area = (g.W * g.H_v + 0.5 * (g.W + g.W_o) * g.H_c) * (0.5 if case.half else 1.0)
        scene.guard_resources(n_species=1, n_dofs=int(area / case.h**2) + 1, field="mesh.h")
        scene.start(units={
            "inputs": "lengths mm, q_d mm^2/s, beta deg (input_units)",
            "fields": "SI: mesh m, velocity m/s, shear_rate 1/s, D m^2/s",
            "csv_and_figures": "m, m/s, s"},
            geometry={"H_c_mm": g.H_c / MM, "H_v_mm": g.H_v / MM, "H_mm": g.H / MM},
            groups={"b_mm": case.b / MM,
                    "plug_flow_decay_length_mm": plug_flow_decay_length(g.W, case.b) / MM,
                    "outlet_velocity_m_s": -case.q_d / g.W_o})
        kinematics, t_solve = solve(case, comm=comm)
        bulk = kinematics.bulk
        flux_error = max(abs(bulk.section_flux(z) / bulk.meshed_flux - 1.0)
                         for z in np.linspace(0.0, g.H, FLUX_LINES))
        profiles = _profiles(case, bulk)
        paths = [bulk.particle_path(x0, g.H * (1.0 - 1e-6)) for x0 in case.path_starts]
        V = bulk.w.function_space
        scene.flush(force=True,
                    mesh={"cells": bulk.domain.num_cells, "dofs": V.dofmap.index_map.size_global,
                          "h_mm": case.h / MM, "cell": case.cell, "half": case.half},
                    solve_time_s=t_solve,
                    residence_times=[{"x0_mm": path.x[0] / MM, "z0_mm": path.z[0] / MM,
                                      "time_s": path.residence_time} for path in paths],
                    ranges=_ranges(kinematics))
        _write(out, case, kinematics, profiles, paths, p.outputs)
        limit = 1e-10 if case.cell == "quadrilateral" else 1e-2
        scene.check("section_flux", value=flux_error, limit=limit,
                    hint="the discharge is conserved exactly on quadrilaterals "
                         "(mesh.cell = \"quadrilateral\"); with triangles refine mesh.h")
        scene.complete(section_flux={"lines": FLUX_LINES, "max_relative_error": flux_error,
                                     "limit": limit},
                       run_time_s=time.perf_counter() - start)
    comm.barrier()  # rank 0 writes the files: they are complete on every rank's return
    if not quiet and comm.rank == 0:
        times = ", ".join(f"{path.residence_time:.2f}" for path in paths)
        print(f"hopper_kinematics: H_c = {g.H_c:.4f} m, b = {case.b / MM:.2f} mm, "
              f"{scene.data['mesh']['dofs']} dofs, solve {t_solve:.2f} s, section-flux error "
              f"{flux_error:.1e}; residence times {times} s")
    return scene.data


def _ranges(kinematics: BulkKinematics) -> dict[str, list[float]]:
    comm = kinematics.bulk.domain.comm
    out = {}
    for name, f in (("u_m_s", kinematics.bulk.u), ("w_m_s", kinematics.bulk.w),
                    ("shear_rate_1_s", kinematics.shear_rate), ("D_m2_s", kinematics.diffusivity)):
        n = f.function_space.dofmap.index_map.size_local
        own = f.x.array[:n]
        out[name] = [comm.allreduce(float(own.min(initial=np.inf)), op=MPI.MIN),
                     comm.allreduce(float(own.max(initial=-np.inf)), op=MPI.MAX)]
    return out


def _write(out: OutputDir, case: HopperKinematicsCase, kinematics: BulkKinematics,
           profiles: Mapping[float, tuple[np.ndarray, np.ndarray]], paths: list[ParticlePath],
           outputs: Params) -> None:
    bulk, comm = kinematics.bulk, kinematics.bulk.domain.comm
    if outputs.fields:
        with FieldWriter(comm, out.file("fields/velocity.bp"), [bulk.velocity],
                         moving_mesh=False) as writer:
            writer.write(0.0)
        with FieldWriter(comm, out.file("fields/bulk.bp"),
                         [bulk.u, bulk.w, bulk.speed, bulk.shear_rate, kinematics.diffusivity],
                         moving_mesh=False) as writer:
            writer.write(0.0)
    if outputs.profiles:
        for f, (x, vel) in profiles.items():
            out.write_csv(f"profiles/z_{f:g}Hc.csv", ["x_m", "u_m_s", "w_m_s"],
                          np.column_stack([x, vel]))
        for k, path in enumerate(paths):
            out.write_csv(f"paths/path_{k}.csv", ["t_s", "x_m", "z_m"],
                          np.column_stack([path.t, path.x, path.z]))
        out.write_csv("paths/residence_times.csv", ["x0_m", "z0_m", "residence_time_s"],
                      [[path.x[0], path.z[0], path.residence_time] for path in paths])
    if outputs.figures:
        out.save_figure("fig_G2_profiles.png", profiles_figure(profiles))
        decay = plug_flow_decay_length(case.geometry.W, case.b)
        out.save_figure("particle_paths.png", paths_figure(case.geometry, paths,
                                                           x_max=case.x_max, decay_length=decay))
