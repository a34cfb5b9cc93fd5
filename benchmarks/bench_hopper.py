"""Hopper bulk kinematics (eq. 5.4): error and conservation against dofs and run time.

Prints Markdown tables for ``benchmarks/results/hopper.md``:

* bin with a slot outlet, relative L2 error of ``w`` against the Fourier series (step data) and
  against two decaying cosine modes (smooth data), with observed rates;
* the seed's half hopper, maximum relative section-flux error over 41 horizontal lines, the wall
  penetration ``||u.n|| / ||u||`` on the inclined wall (model derivative ``u = -b dw/dx``) and
  the nodal ``|u.n|/|u|`` of the projected velocity Function (wall kink excluded), the symmetry
  residual
  ``||u|| / ||w||`` on the centre line, and the solve time (mesh excluded, JIT warm).

Run: ``python benchmarks/bench_hopper.py`` and ``mpirun -n 2 python benchmarks/bench_hopper.py``.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)
import femseg  # noqa: F401  (one BLAS thread per MPI rank; before NumPy)

import math
import time

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.kinematics.hopper import (
    bin_fourier_solution,
    kinematic_length,
    section_width,
    solve_bulk_velocity,
    solve_kinematic_model,
)
from femseg.meshes.hopper import BinGeometry, HopperGeometry, build_bin_mesh, build_hopper_mesh

COMM = MPI.COMM_WORLD
Q_D, B = 0.04, kinematic_length(2.3e-3)


def _sum(value: float) -> float:
    return COMM.allreduce(value, op=MPI.SUM)


def _norm(domain, expr, measure) -> float:
    return math.sqrt(_sum(fem.assemble_scalar(fem.form(expr**2 * measure))))


def _timed(fn):
    COMM.barrier()
    t0 = time.perf_counter()
    out = fn()
    return out, COMM.allreduce(time.perf_counter() - t0, op=MPI.MAX)


def _rates(errors: list[float]) -> list[str]:
    return ["-"] + [f"{math.log2(a / b):.2f}" for a, b in zip(errors, errors[1:])]


def bin_study(hs: list[float]) -> list[str]:
    geom = BinGeometry(W=0.4, W_o=0.08, H=0.2)
    k = 2 * math.pi / geom.W
    w0 = -Q_D / geom.W
    rows, step_err, smooth_err = [], [], []
    for h in hs:
        domain = build_bin_mesh(geom, h=h)
        solve_bulk_velocity(domain, q_d=Q_D, b=B)  # JIT warm-up
        bulk, t = _timed(lambda: solve_bulk_velocity(domain, q_d=Q_D, b=B))
        dx = ufl.Measure("dx", domain=domain.mesh, metadata={"quadrature_degree": 8})
        exact = fem.Function(fem.functionspace(domain.mesh, ("Lagrange", 3)))
        exact.interpolate(lambda x: bin_fourier_solution(x[0], x[1], W=geom.W, W_o=geom.W_o,
                                                         q_d=Q_D, b=B))
        step_err.append(_norm(domain, bulk.w - exact, dx) / _norm(domain, exact, dx))
        X = ufl.SpatialCoordinate(domain.mesh)
        smooth = w0 * (1 + 0.4 * ufl.cos(k * X[0]) * ufl.exp(-B * k * k * X[1]))
        m = solve_kinematic_model(domain, b=B, bottom=lambda x: w0 * (1 + 0.4 * np.cos(k * x[0])))
        w = m / section_width(domain, X[1], ufl)
        smooth_err.append(_norm(domain, w - smooth, dx) / _norm(domain, smooth, dx))
        flux = max(abs(bulk.section_flux(z) / bulk.meshed_flux - 1)
                   for z in np.linspace(0, geom.H, 41))
        dofs = bulk.w.function_space.dofmap.index_map.size_global
        rows.append((h, dofs, t, flux))
    lines = ["| h (m) | dofs | solve (s) | L2 err, slot | rate | L2 err, smooth | rate "
             "| max flux err |", "|---|---|---|---|---|---|---|---|"]
    for (h, dofs, t, flux), e1, r1, e2, r2 in zip(rows, step_err, _rates(step_err), smooth_err,
                                                   _rates(smooth_err)):
        lines.append(f"| {h:g} | {dofs} | {t:.3f} | {e1:.3e} | {r1} | {e2:.3e} | {r2} "
                     f"| {flux:.1e} |")
    return lines


def hopper_study(hs: list[float]) -> list[str]:
    geom = HopperGeometry.seed()
    lines = ["| h (m) | dofs | solve (s) | max flux err (41 lines) | ||u.n||/||u|| wall "
             "| nodal max |u.n|/|u| of `velocity` | ||u||/||w|| symmetry |",
             "|---|---|---|---|---|---|---|"]
    for h in hs:
        domain = build_hopper_mesh(geom, h=h)
        solve_bulk_velocity(domain, q_d=Q_D, b=B)
        bulk, t = _timed(lambda: solve_bulk_velocity(domain, q_d=Q_D, b=B))
        flux = max(abs(bulk.section_flux(z) / bulk.meshed_flux - 1)
                   for z in np.linspace(0, geom.H, 41))
        ds = ufl.Measure("ds", domain=domain.mesh, subdomain_data=domain.facet_tags,
                         metadata={"quadrature_degree": 4})
        v, n = bulk.ufl_velocity(), ufl.FacetNormal(domain.mesh)
        wall = ds(domain.boundaries["inclined_wall"])
        normal = _norm(domain, ufl.dot(v, n), wall) / _norm(domain, ufl.sqrt(ufl.dot(v, v)), wall)
        sym = ds(domain.boundaries["symmetry"])
        symmetry = _norm(domain, v[0], sym) / _norm(domain, v[1], sym)
        V = bulk.w.function_space
        dofs = np.setdiff1d(fem.locate_dofs_topological(V, 1, domain.facets("inclined_wall")),
                            fem.locate_dofs_topological(V, 1, domain.facets("vertical_wall")))
        vel = bulk.velocity.x.array.reshape(-1, 2)[dofs]
        nrm = np.array([-math.sin(geom.beta), -math.cos(geom.beta)])
        ratio = np.abs(vel @ nrm) / np.maximum(np.linalg.norm(vel, axis=1), 1e-300)
        nodal = COMM.allreduce(float(ratio.max(initial=0.0)), op=MPI.MAX)
        n_dofs = V.dofmap.index_map.size_global
        lines.append(f"| {h:g} | {n_dofs} | {t:.3f} | {flux:.1e} | {normal:.3f} | {nodal:.1e} "
                     f"| {symmetry:.2e} |")
    return lines


def main() -> None:
    hs = [0.02, 0.01, 0.005, 0.0025]
    out = [f"### Bin with a slot outlet (W = 0.4, W_o = 0.08, H = 0.2 m), {COMM.size} rank(s)", ""]
    out += bin_study(hs)
    out += ["", f"### Seed hopper, left half, {COMM.size} rank(s)", ""]
    out += hopper_study(hs)
    if COMM.rank == 0:
        print("\n".join(out))


if __name__ == "__main__":
    main()
