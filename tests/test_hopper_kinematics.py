"""Bulk kinematic model u = -b dw/dx (5.4): exact bin solutions, conservation, walls, paths."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI
from scipy.integrate import quad

from femseg.errors import FemsegError
from femseg.kinematics.hopper import (
    BulkVelocity,
    bin_fourier_solution,
    kinematic_length,
    plug_flow_decay_length,
    section_width,
    solve_bulk_velocity,
    solve_kinematic_model,
)
from femseg.meshes.hopper import BinGeometry, HopperGeometry, build_bin_mesh, build_hopper_mesh

Q_D = 0.04  # m^2/s
B = kinematic_length(2.3e-3)  # b = 3 d_bar, d_bar = 2.3 mm (§5.3.1)
BIN = BinGeometry(W=0.4, W_o=0.08, H=0.2)  # slot edges and centre on a uniform column spacing


def _norm(domain, expr, q=6):
    dx = ufl.Measure("dx", domain=domain.mesh, metadata={"quadrature_degree": q})
    value = fem.assemble_scalar(fem.form(expr**2 * dx))
    return math.sqrt(domain.mesh.comm.allreduce(value, op=MPI.SUM))


def _boundary_norm(domain, expr, name):
    ds = ufl.Measure("ds", domain=domain.mesh, subdomain_data=domain.facet_tags,
                     metadata={"quadrature_degree": 4})
    value = fem.assemble_scalar(fem.form(expr**2 * ds(domain.boundaries[name])))
    return math.sqrt(domain.mesh.comm.allreduce(value, op=MPI.SUM))


def _rate(errors, hs):
    return np.polyfit(np.log(hs), np.log(errors), 1)[0]


def test_fourier_solution_is_exact():
    """The series satisfies the PDE, the zero-flux walls and carries the discharge q_d."""
    x = np.linspace(0.0, BIN.W, 4001)
    for z in (0.002, 0.05):
        w = bin_fourier_solution(x, np.full_like(x, z), W=BIN.W, W_o=BIN.W_o, q_d=Q_D, b=B)
        flux = np.trapezoid(w, x)
        assert flux == pytest.approx(-Q_D, rel=1e-6)
    dz, z = 1e-6, 0.02
    xi = np.linspace(0.05, 0.35, 7)
    w = lambda xx, zz: bin_fourier_solution(xx, np.full_like(xx, zz), W=BIN.W, W_o=BIN.W_o,
                                           q_d=Q_D, b=B)
    dwdz = (w(xi, z + dz) - w(xi, z - dz)) / (2 * dz)
    dx = 1e-4
    d2wdx2 = (w(xi + dx, z) - 2 * w(xi, z) + w(xi - dx, z)) / dx**2
    assert np.allclose(dwdz, B * d2wdx2, rtol=1e-4, atol=1e-6)


def test_bin_slot_convergence_and_exact_flux():
    """Slot outlet (step data): L2 error ~ h^{1/2}..h^1, section flux exact on every line."""
    hs, errors = [0.02, 0.01, 0.005], []
    for h in hs:
        domain = build_bin_mesh(BIN, half=True, h=h)
        bulk = solve_bulk_velocity(domain, q_d=Q_D, b=B)
        V3 = fem.functionspace(domain.mesh, ("Lagrange", 3))
        exact = fem.Function(V3)
        exact.interpolate(lambda x: bin_fourier_solution(x[0], x[1], W=BIN.W, W_o=BIN.W_o,
                                                         q_d=Q_D, b=B))
        errors.append(_norm(domain, bulk.w - exact, q=8) / _norm(domain, exact, q=8))
        for z in (0.0, 0.5 * h, h, 0.0123, 0.1, BIN.H):
            assert bulk.section_flux(z) == pytest.approx(-0.5 * Q_D, rel=1e-10)
    rate = _rate(errors, hs)
    assert errors[-1] < 0.03
    assert 0.5 < rate < 1.6


@pytest.mark.parametrize(("supg", "min_rate", "max_error"), [(0.0, 1.8, 5e-4), (1.0, 1.0, 5e-3)])
def test_bin_smooth_data_convergence(supg, min_rate, max_error):
    """Smooth bottom data (two cosine modes): the exact solution is two decaying modes.

    Galerkin Q1 converges at second order; the fully upwinded SUPG variant at about first.
    """
    W, amps = BIN.W, (0.4, 0.2)
    w0 = -Q_D / W

    def exact(x, z, xp):
        out = w0
        for m, a in enumerate(amps, start=1):
            k = 2 * m * math.pi / W
            out = out + w0 * a * xp.cos(k * x) * xp.exp(-B * k * k * z)
        return out

    hs, errors = [0.02, 0.01, 0.005], []
    for h in hs:
        domain = build_bin_mesh(BIN, half=True, h=h)
        m = solve_kinematic_model(domain, b=B, bottom=lambda x: exact(x[0], 0.0, np), supg=supg)
        X = ufl.SpatialCoordinate(domain.mesh)
        w = m / section_width(domain, X[1], ufl)
        w_ex = exact(X[0], X[1], ufl)
        errors.append(_norm(domain, w - w_ex) / _norm(domain, w_ex))
    assert _rate(errors, hs) > min_rate
    assert errors[-1] < max_error


@pytest.mark.parametrize("half", [True, False])
def test_hopper_section_flux_is_conserved(half):
    """Seed hopper: int w dx = -q_d on every horizontal line (rows and between rows)."""
    g = HopperGeometry.seed()
    domain = build_hopper_mesh(g, half=half, h=0.02, grading_outlet=3.0, grading_centre=2.0)
    bulk = solve_bulk_velocity(domain, q_d=Q_D, b=B)
    for z in np.concatenate([np.linspace(0.0, g.H, 13), [1e-4, 0.4 * g.H_c, 0.8 * g.H_c]]):
        assert bulk.section_flux(z) == pytest.approx(bulk.meshed_flux, rel=1e-12)
    w = bulk.w.x.array
    assert np.all(w < 0.0) and np.min(w) >= -Q_D / g.W_o * (1 + 1e-12)


def test_velocity_function_is_tangent_to_the_walls():
    """The nodal velocity satisfies (u, w).n = 0 on the walls and u = 0 on the symmetry line."""
    g = HopperGeometry.seed()
    domain = build_hopper_mesh(g, half=False, h=0.02)
    bulk = solve_bulk_velocity(domain, q_d=Q_D, b=B)
    V = bulk.w.function_space
    vel = bulk.velocity.x.array.reshape(-1, 2)
    x = V.tabulate_dof_coordinates()
    kink = fem.locate_dofs_topological(V, 1, domain.facets("vertical_wall"))
    wall = np.setdiff1d(fem.locate_dofs_topological(V, 1, domain.facets("inclined_wall")), kink)
    normal = np.column_stack([np.sign(x[wall, 0] - 0.5 * g.W) * math.sin(g.beta),
                              np.full(len(wall), -math.cos(g.beta))])
    assert np.all(np.abs(np.sum(vel[wall] * normal, axis=1))
                  <= 1e-12 * np.linalg.norm(vel[wall], axis=1))
    assert np.all(vel[kink, 0] == 0.0)
    centre = np.abs(x[:, 0] - 0.5 * g.W) < 1e-12
    assert np.all(np.abs(vel[centre, 0]) < 1e-9 * Q_D / g.W_o)  # mirror-symmetric mesh


def test_hopper_walls_and_symmetry_converge():
    """Seed hopper: wall-penetration and symmetry-line residuals shrink with h."""
    g = HopperGeometry.seed()
    hs, normal, sym = [0.02, 0.01], [], []
    for h in hs:
        domain = build_hopper_mesh(g, half=True, h=h)
        bulk = solve_bulk_velocity(domain, q_d=Q_D, b=B)
        v, n = bulk.ufl_velocity(), ufl.FacetNormal(domain.mesh)
        normal.append(_boundary_norm(domain, ufl.dot(v, n), "inclined_wall")
                      / _boundary_norm(domain, ufl.sqrt(ufl.dot(v, v)), "inclined_wall"))
        sym.append(_boundary_norm(domain, v[0], "symmetry")
                   / _boundary_norm(domain, v[1], "symmetry"))
    assert normal[1] < 0.85 * normal[0] and normal[1] < 0.25  # corner-singularity limited
    assert sym[1] < 0.6 * sym[0] and sym[1] < 1e-2


def test_plug_flow_decay_length():
    """Above the converging section the deviation from plug flow decays like exp(-z/ell)."""
    b = 0.02
    g = HopperGeometry(W=0.4, W_o=0.06, beta_deg=65.0, H_v=0.8)
    domain = build_hopper_mesh(g, half=True, h=0.01)
    bulk = solve_bulk_velocity(domain, q_d=Q_D, b=b)
    z = np.linspace(g.H_c + 0.2, g.H - 0.05, 6)
    deviation = np.array([bulk.plug_flow_deviation(zi) for zi in z])
    ell = -1.0 / np.polyfit(z, np.log(deviation), 1)[0]
    assert ell == pytest.approx(plug_flow_decay_length(g.W, b), rel=0.03)
    assert deviation[-1] < deviation[0]


def test_residence_time_and_paths_in_bin():
    """Centre-line residence time matches the Fourier solution; paths end on the outlet."""
    domain = build_bin_mesh(BIN, half=True, h=0.005)
    bulk = solve_bulk_velocity(domain, q_d=Q_D, b=B)
    x_c, z0 = 0.5 * BIN.W, 0.15
    t_num = bulk.residence_time(x_c, z0)
    speed = lambda z: -bin_fourier_solution(np.array([x_c]), np.array([z]), W=BIN.W,
                                            W_o=BIN.W_o, q_d=Q_D, b=B)[0]
    t_exact = quad(lambda z: 1.0 / speed(z), 0.0, z0, limit=200)[0]
    assert t_num == pytest.approx(t_exact, rel=0.02)
    path = bulk.particle_path(0.3 * BIN.W, z0)
    assert path.z[-1] == pytest.approx(0.0, abs=1e-12)
    assert BIN.x_outlet[0] - 1e-3 <= path.x[-1] <= 0.5 * BIN.W
    assert np.all(np.diff(path.t) > 0)
    assert np.all(np.diff(path.x) >= -1e-9)  # drawn towards the centre line


def test_evaluate_and_interpolate_on_another_mesh():
    """The velocity computed once is evaluated on an unrelated (coarser, shifted) mesh."""
    g = HopperGeometry.seed()
    domain = build_hopper_mesh(g, half=True, h=0.01)
    bulk = solve_bulk_velocity(domain, q_d=Q_D, b=B)
    other = mesh.create_rectangle(MPI.COMM_WORLD, [[0.02, g.H_c + 0.01], [0.19, g.H - 0.01]],
                                  [7, 9])
    V = fem.functionspace(other, ("Lagrange", 1, (2,)))
    target = fem.Function(V)
    bulk.interpolate_to(target)
    nodes = V.tabulate_dof_coordinates()[:, :2]
    local = bulk.evaluate(np.concatenate(MPI.COMM_WORLD.allgather(nodes)))
    offset = sum(MPI.COMM_WORLD.allgather(len(nodes))[: MPI.COMM_WORLD.rank])
    expected = local[offset: offset + len(nodes)]
    assert np.allclose(target.x.array.reshape(-1, 2), expected, rtol=1e-10, atol=1e-12)
    assert np.all(expected[:, 1] < 0.0)
    speed = bulk.evaluate([[0.1, 0.5]])
    assert np.isfinite(speed).all()


def test_shear_rate_of_a_single_mode():
    """gamma_dot = sqrt((u_x - w_z)^2 + (u_z + w_x)^2) against the exact one-mode bin flow."""
    W, a = BIN.W, 0.3
    k = 2 * math.pi / W
    w0 = -Q_D / W
    domain = build_bin_mesh(BIN, half=True, h=0.005)
    m = solve_kinematic_model(domain, b=B,
                              bottom=lambda x: w0 * (1 + a * np.cos(k * x[0])), degree=2)
    bulk = BulkVelocity(domain, m, q_d=Q_D, b=B)
    X = ufl.SpatialCoordinate(domain.mesh)
    e = ufl.exp(-B * k * k * X[1])
    w_x = -w0 * a * k * ufl.sin(k * X[0]) * e
    w_z = -w0 * a * B * k * k * ufl.cos(k * X[0]) * e
    u_x, u_z = -B * w_x.dx(0), -B * w_x.dx(1)
    gamma = ufl.sqrt((u_x - w_z) ** 2 + (u_z + w_x) ** 2)
    assert _norm(domain, bulk.shear_rate - gamma) < 0.05 * _norm(domain, gamma)
    D = bulk.diffusivity(2.3e-3)
    assert np.allclose(D.x.array, 0.1 * 2.3e-3**2 * bulk.shear_rate.x.array)


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda d: solve_bulk_velocity(d, q_d=0.0, b=B), "q_d"),
        (lambda d: solve_bulk_velocity(d, q_d=Q_D, b=-1.0), "b"),
        (lambda d: solve_bulk_velocity(d, q_d=Q_D, b=B, degree=3), "degree"),
        (lambda d: solve_bulk_velocity(d, q_d=Q_D, b=B, supg=2.0), "supg"),
        (lambda d: kinematic_length(2e-3, factor=5.0), "b_factor"),
        (lambda d: kinematic_length(0.0), "d_bar"),
    ],
)
def test_bad_input_is_rejected(call, field):
    domain = build_bin_mesh(BIN, half=True, h=0.05)
    with pytest.raises(FemsegError) as err:
        call(domain)
    assert err.value.field == field


@pytest.mark.skip_in_parallel(reason="spawns the demo as a subprocess")
def test_demo_runs_and_rejects_unknown_keys(tmp_path):
    """The demo runs (coarse CI mesh), writes its outputs, and names an unknown scene key."""
    demo = Path(__file__).resolve().parents[1] / "demos" / "hopper_kinematics.py"
    env = {**os.environ, "CI": "1"}
    run = subprocess.run([sys.executable, str(demo), "--out", str(tmp_path)], env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "fig_G2_profiles.png").stat().st_size > 0
    assert (tmp_path / "particle_paths.png").stat().st_size > 0
    assert (tmp_path / "fields" / "velocity.bp").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "complete"
    bad = tmp_path / "bad.toml"
    bad.write_text(demo.with_suffix(".toml").read_text().replace("q_d =", "qd ="))
    run = subprocess.run([sys.executable, str(demo), "--scene", str(bad), "--out", str(tmp_path)],
                         env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode != 0
    assert "flow.qd" in run.stderr
