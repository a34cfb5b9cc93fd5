"""Hopper discharge kinematics: V-surface descent, bulk stream function, layer, exchange (ch. 5)."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.errors import FemsegError
from femseg.kinematics.discharge import (
    LAYER_K,
    BulkStreamFunction,
    DischargeGeometry,
    DischargeKinematics,
    layer_profile,
    polygon_area,
)
from femseg.kinematics.hopper import solve_bulk_velocity
from femseg.meshes.hopper import HopperGeometry, build_hopper_mesh
from femseg.meshes.hopper_material import build_material_domain

SEED = DischargeGeometry(hopper=HopperGeometry.seed(), delta=15 * 2.3e-3)


def _z_in_each_phase(g: DischargeGeometry) -> dict[str, list[float]]:
    return {"vertical": [g.z_c0, 0.5 * (g.z_c0 + g.z_switch), g.z_switch + 1e-3],
            "converging": [g.z_switch - 1e-3, 0.5 * g.z_switch, 0.01],
            "outlet": [-0.01, 0.5 * g.z_empty]}


def test_area_is_the_polygon_area_in_every_section():
    """A(z_c) of the closed forms equals the shoelace area of the material polygon."""
    g = SEED
    for phase, zs in _z_in_each_phase(g).items():
        for z in zs:
            assert g.phase(z) == phase
            assert float(g.area(z)) == pytest.approx(polygon_area(g.polygon(z)), abs=1e-15)
    # the flat fill of fig. 5.1: W H - x_1^2 tan(beta) over the whole hopper = 0.274 m^2
    flat = g.hopper.W * g.hopper.H - g.x1**2 * g.tan_beta
    assert g.total_volume == pytest.approx(flat, rel=1e-14)
    assert g.total_volume == pytest.approx(0.274, abs=5e-4)
    # layer band in the vertical section: W/2 wide, delta/cos(eta) tall
    z = g.z_c0
    assert polygon_area(g.layer_polygon(z)) == pytest.approx(g.half_width * g.interface_drop,
                                                             rel=1e-13)


def test_descent_in_both_sections():
    """z_c(t) loses Q/2 of area per unit time: -Q/W, then the (z_c + c_o)^2 law (MOVING §3)."""
    g = SEED
    t = np.linspace(0.0, 0.999 * g.t_empty, 801)
    z = g.z_c(t)
    np.testing.assert_allclose(g.area(z), g.half_volume - 0.5 * g.Q * t, rtol=0, atol=2e-15)
    vertical = t < g.t_switch
    np.testing.assert_allclose(z[vertical], g.z_c0 - g.Q / g.hopper.W * t[vertical], atol=1e-14)
    conv = (t > g.t_switch) & (z >= 0.0)
    law = (g.z_switch + g.c_o) ** 2 - g.Q * g.T * (t[conv] - g.t_switch)
    np.testing.assert_allclose((z[conv] + g.c_o) ** 2, law, rtol=1e-13)
    # the rate is the derivative of the position (central differences, all three phases)
    h = 1e-6
    for tk in (1.0, g.t_switch + 0.3, 0.5 * (g.time_of(0.0) + g.t_empty)):
        fd = float(g.z_c(tk + h) - g.z_c(tk - h)) / (2 * h)
        assert float(g.descent_rate(tk)) == pytest.approx(fd, rel=1e-6)
    assert float(g.descent_rate(1.0)) == pytest.approx(-g.Q / g.hopper.W, rel=1e-14)
    assert float(g.z_c(g.t_switch)) == pytest.approx(g.z_switch, abs=1e-14)
    assert float(g.z_c(g.t_empty)) == pytest.approx(g.z_empty, abs=1e-9)
    # the seed's numbers with the defaults: switch at 5.2 s, empty at 6.85 s, layer ends 6.74 s
    assert (g.t_switch, g.t_empty, g.t_end) == pytest.approx((5.2206, 6.8506, 6.7426), abs=1e-4)
    assert g.corner(g.z_switch) == pytest.approx(g.kink, abs=1e-14)


def test_bad_geometry_names_the_field():
    hopper = HopperGeometry.seed()
    with pytest.raises(FemsegError, match="^eta"):
        DischargeGeometry(hopper=hopper, eta_deg=70.0)
    with pytest.raises(FemsegError, match="^Q"):
        DischargeGeometry(hopper=hopper, Q=0.0)
    shallow = HopperGeometry(W=0.4, W_o=0.06, beta_deg=65.0, H_v=0.0)
    with pytest.raises(FemsegError, match="^H"):
        DischargeGeometry(hopper=shallow, eta_deg=60.0, delta=0.1)


# -- kinematics on meshes -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def bulk():
    hop = SEED.hopper
    top = SEED.corner(SEED.z_c0)[1]
    tall = HopperGeometry(W=hop.W, W_o=hop.W_o, beta_deg=hop.beta_deg,
                          H_v=top - hop.H_c + 0.01)
    velocity = solve_bulk_velocity(build_hopper_mesh(tall, h=0.01, comm=MPI.COMM_WORLD),
                                   q_d=SEED.Q, b=3 * 2.3e-3)
    return velocity, BulkStreamFunction(velocity)


def test_bulk_stream_function(bulk):
    """psi_b = 0 on the wall and Q/2 on the centre line; its curl is the bulk velocity."""
    velocity, psi = bulk
    g = SEED
    z = np.linspace(0.0, 0.85, 23)
    np.testing.assert_allclose(psi.psi(np.full_like(z, g.half_width), z), 0.5 * g.Q,
                               rtol=2e-12)
    np.testing.assert_array_equal(psi.psi(g.hopper.left_wall(z), z), 0.0)
    # interior points of both sections: w exact, u = d psi/dz vs the projected -b dw/dx
    x, zz = np.meshgrid(np.linspace(0.25, 0.95, 8), np.linspace(0.06, 0.8, 12))
    xw = g.hopper.left_wall(zz)
    pts = np.column_stack([(xw + x * (g.half_width - xw)).ravel(), zz.ravel()])
    ref = velocity.evaluate(pts)
    mine = psi.velocity(pts[:, 0], pts[:, 1])
    scale = np.abs(ref).max(axis=0)
    # w = m/L exactly here; BulkVelocity.w interpolates m/L nodally (L varies in a converging row)
    assert np.max(np.abs(mine[:, 1] - ref[:, 1])) / scale[1] < 1e-3  # measured 3.6e-4
    assert np.max(np.abs(mine[:, 0] - ref[:, 0])) / scale[0] < 0.03  # measured 0.014 (O(h))


@pytest.mark.parametrize("t", [0.0, 5.0, 6.0])
def test_discrete_flow_is_exact(bulk, t):
    """Divergence-free P2 curl, no flux through walls and symmetry, the surface a streamline
    relative to its descent, Q/2 through the outlet; kink in the bulk, in the layer, absent."""
    g = SEED
    kin = DischargeKinematics(g, bulk[1], d_bar=2.3e-3)
    domain = build_material_domain(g, float(g.z_c(t)), h_layer=0.008, h_bulk=0.03)
    kin.update(t, domain)
    comm = domain.comm
    n = ufl.FacetNormal(domain.mesh)
    ds, dx = domain.ds(degree=4), domain.dx(degree=2)
    u = kin.velocity

    def total(form):
        return comm.allreduce(fem.assemble_scalar(fem.form(form)), op=MPI.SUM)

    walls = domain.boundary_ids(*[b for b in ("vertical_wall", "inclined_wall", "symmetry")
                                  if b in domain.boundaries])
    scale = (0.5 * g.Q) ** 2
    assert total(ufl.div(u) ** 2 * dx) * g.half_width**2 < 1e-24 * scale
    assert total(ufl.dot(u, n) ** 2 * ds(walls)) < 1e-24 * scale
    relative = u - ufl.as_vector((0.0, kin.rate))
    assert total(ufl.dot(relative, n) ** 2 * ds(domain.boundaries["free_surface"])) < \
        1e-24 * scale
    assert total(ufl.dot(u, n) * ds(domain.boundaries["outlet"])) == pytest.approx(
        0.5 * g.Q, rel=1e-12)
    layer = domain.cells("layer")
    assert np.all(kin.layer_indicator.x.array[layer] == 1.0)
    assert kin.shear_rate.x.array.min() >= 0.0


@pytest.mark.parametrize("t", [0.0, 5.5])
def test_exchange_identity_and_sign(bulk, t):
    """q = accumulated u_r.n returns to 0 at the centre; bulk -> layer near the wall only."""
    g = SEED
    kin = DischargeKinematics(g, bulk[1], d_bar=2.3e-3)
    kin.set_surface(float(g.z_c(t)))
    flux = kin.layer_flux(n=801)
    assert flux.identity < 1e-10  # measured 4e-12 (vertical), 4e-12 (converging)
    sign = np.sign(flux.exchange[1:-1])
    changes = np.flatnonzero(np.diff(sign) != 0)
    assert changes.size == 1 and sign[0] > 0 and sign[-1] < 0
    assert 0.3 < flux.xi[changes[0]] < 0.7
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(flux.x), np.diff(flux.z)))])
    dq = np.gradient(flux.q, s)
    assert np.max(np.abs(dq - flux.exchange)[2:-2]) < 2e-3 * np.max(np.abs(flux.exchange))
    assert flux.q.max() > 0.05 * g.Q  # a real layer (measured 0.0034, 0.0080 m^2/s)
    assert 0.02 < kin.frame_velocity_ratio() < 0.3  # measured 0.17 (t = 0)


def test_layer_profile_and_step_rate(bulk):
    """Vertical section: u = u_s exp(k z'/delta) along verticals; the rate is the secant."""
    g = SEED
    kin = DischargeKinematics(g, bulk[1], d_bar=2.3e-3)
    kin.set_surface(float(g.z_c(1.0)))
    x = 0.07
    zs = kin.z_c + (g.half_width - x) * g.tan_eta
    zp = np.linspace(-0.95, -0.05, 10) * g.delta
    z = zs + zp / g.cos_eta
    h = 1e-7
    u = (kin.psi(np.full_like(z, x), z + h) - kin.psi(np.full_like(z, x), z - h)) / (2 * h)
    u_s = u[-1] / math.exp(LAYER_K * zp[-1] / g.delta)
    np.testing.assert_allclose(u, u_s * np.exp(LAYER_K * zp / g.delta), rtol=1e-6)
    G, dG, _ = layer_profile(np.array([-1.0, 0.0]))
    assert G == pytest.approx([0.0, 1.0], abs=1e-15) and dG[0] / dG[1] == pytest.approx(0.1)
    # a converging step: the rate at the midpoint configuration is the surface nodes' secant
    t0, t1 = g.t_switch + 0.2, g.t_switch + 0.35
    z0, z1 = float(g.z_c(t0)), float(g.z_c(t1))
    assert kin.descent_rate(0.5 * (z0 + z1)) == pytest.approx((z1 - z0) / (t1 - t0), rel=1e-12)
