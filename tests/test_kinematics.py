"""Kinematics of the chute (ch. 2), bounded heap (App. E) and tumbler (App. F).

Analytic flux and continuity checks of the NumPy fields, consistency of the UFL expressions with
them (assembled on small meshes, so the tests also run on 2 ranks), and input validation.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math

import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI
from scipy.integrate import quad

from femseg.errors import FemsegError
from femseg.kinematics import (
    BoundedHeapKinematics,
    Exponential,
    LinearProfile,
    RelaxedBagnold,
    TumblerKinematics,
    froude_number,
    make_chute_profile,
)

PROFILES = [
    LinearProfile(),
    RelaxedBagnold(beta=1.0),
    RelaxedBagnold(beta=1.37),
    RelaxedBagnold(beta=1.5),
    Exponential(k=3.0),
    Exponential.from_slip(0.2),
]
QUAD = {"quadrature_degree": 10}


def _integrate(expr, domain) -> float:
    value = fem.assemble_scalar(fem.form(expr * ufl.dx(domain=domain, metadata=QUAD)))
    return domain.comm.allreduce(value, op=MPI.SUM)


def _evaluate(expr, domain) -> tuple[np.ndarray, np.ndarray]:
    """Values of a UFL expression and the physical points, at interior points of the owned cells."""
    tdim = domain.topology.dim
    reference = np.array([[0.2, 0.3], [0.6, 0.1], [0.25, 0.7]])[:, :tdim]
    cells = np.arange(domain.topology.index_map(tdim).size_local, dtype=np.int32)
    X = ufl.SpatialCoordinate(domain)
    points = fem.Expression(X, reference).eval(domain, cells).reshape(-1, domain.geometry.dim)
    if not ufl.domain.extract_domains(expr):  # a constant (e.g. the linear profile's shear)
        return points, np.full((points.shape[0], 1), float(expr))
    values = fem.Expression(expr, reference).eval(domain, cells)
    return points, values.reshape(points.shape[0], -1)


def _central_difference(f, z, h=1e-5):
    return (f(z + h) - f(z - h)) / (2 * h)


# --- chute, ch. 2 -------------------------------------------------------------------------------


@pytest.mark.parametrize("profile", PROFILES, ids=repr)
def test_chute_profiles_carry_the_feed_flux(profile):
    """Every profile has int_0^1 u~ dz~ = 1/2, i.e. flux q (eqs. 2.8, 2.18-2.19)."""
    flux, _ = quad(lambda z: float(profile.streamwise(z)), 0.0, 1.0)
    assert flux == pytest.approx(0.5, abs=1e-9)
    z = np.linspace(0.0, 1.0, 11)
    assert np.all(profile.normal(z) == 0.0)


@pytest.mark.parametrize("profile", PROFILES, ids=repr)
def test_chute_shear_is_the_depth_derivative(profile):
    """gamma~ = du~/dz~ (eq. 2.8), and its depth average is u~(1) - u~(0) (eq. 2.11)."""
    z = np.linspace(0.05, 0.95, 19)
    assert np.allclose(profile.shear(z), _central_difference(profile.streamwise, z), atol=1e-8)
    mean, _ = quad(lambda s: float(profile.shear(s)), 0.0, 1.0)
    assert profile.mean_shear == pytest.approx(mean, rel=1e-8)
    assert np.all(profile.shear_rate(0.3, z) >= 0.0)


def test_bagnold_limits():
    """beta = 1 is the linear profile; beta > 1 has zero shear at the free surface (eq. 2.20)."""
    z = np.linspace(0.0, 1.0, 21)
    assert np.allclose(RelaxedBagnold(beta=1.0).streamwise(z), LinearProfile().streamwise(z))
    classic = RelaxedBagnold(beta=1.5)
    assert classic.shear(1.0) == pytest.approx(0.0, abs=1e-14)
    assert classic.surface_velocity == pytest.approx(2.5 / 3.0)
    assert classic.slip_fraction == 0.0


@pytest.mark.parametrize(("slip", "k_seed"), [(0.05, 3.0), (0.10, 2.3), (0.20, 1.61)])
def test_exponential_slip_matches_seed(slip, k_seed):
    """Sec. 2.4.3: k = 3, 2.3, 1.61 give 5%, 10%, 20% basal slip (to the seed's precision)."""
    profile = Exponential.from_slip(slip)
    assert profile.k == pytest.approx(k_seed, abs=5e-3)
    assert profile.slip_fraction == pytest.approx(slip, rel=1e-12)
    assert Exponential(k=k_seed).slip_fraction == pytest.approx(slip, rel=0.02)


def test_exponential_shear_is_largest_at_the_surface():
    """gamma~ = k u~ grows monotonically to the free surface (fig. 2.8(c))."""
    profile = Exponential(k=3.0)
    z = np.linspace(0.0, 1.0, 50)
    assert np.all(np.diff(profile.shear(z)) > 0.0)
    assert np.allclose(profile.shear(z), 3.0 * profile.streamwise(z))


def test_chute_velocity_is_fully_developed():
    """velocity(x, z) ignores x, broadcasts, and has w = 0."""
    profile = Exponential(k=2.3)
    x = np.array([[0.0], [0.5], [1.0]])
    z = np.linspace(0.0, 1.0, 4)
    u, w = profile.velocity(x, z)
    assert u.shape == w.shape == (3, 4)
    assert np.allclose(u, profile.streamwise(z)[None, :])
    assert np.all(w == 0.0)


@pytest.mark.parametrize(
    ("name", "params", "field"),
    [
        ("plug", {}, "profile"),
        ("bagnold", {"beta": 0.0}, "beta"),
        ("bagnold", {"beta": -1.0}, "beta"),
        ("bagnold", {"beta": 0.5}, "beta"),
        ("bagnold", {"beta": float("nan")}, "beta"),
        ("exponential", {"k": 0.0}, "k"),
        ("exponential", {"k": -2.0}, "k"),
        ("exponential", {"slip": 0.0}, "slip"),
        ("exponential", {"slip": 1.0}, "slip"),
        ("exponential", {"slip": 1.5}, "slip"),
        ("exponential", {"k": 2.0, "slip": 0.1}, "slip"),
        ("linear", {"beta": 1.5}, "beta"),
        ("bagnold", {"k": 1.5}, "k"),
    ],
)
def test_make_chute_profile_rejects_bad_input(name, params, field):
    """Bad names and parameters raise FemsegError naming the field and the allowed range."""
    with pytest.raises(FemsegError) as info:
        make_chute_profile(name, **params)
    assert info.value.field == field
    assert info.value.allowed


def test_make_chute_profile_builds_each_profile():
    """The factory returns the profile classes with the given parameters."""
    assert make_chute_profile("linear") == LinearProfile()
    assert make_chute_profile("bagnold", beta=1.5) == RelaxedBagnold(beta=1.5)
    assert make_chute_profile("exponential", k=3.0) == Exponential(k=3.0)
    assert make_chute_profile("exponential", slip=0.1).k == pytest.approx(math.log(10.0))


@pytest.mark.parametrize("profile", PROFILES, ids=repr)
def test_chute_ufl_matches_numpy(profile):
    """UFL u~ and gamma~ equal the NumPy profiles pointwise, on a square and on a 1-D mesh."""
    square = mesh.create_unit_square(MPI.COMM_WORLD, 4, 4)
    X = ufl.SpatialCoordinate(square)
    points, velocity = _evaluate(profile.ufl_velocity(X), square)
    u, w = profile.velocity(points[:, 0], points[:, 1])
    assert np.allclose(velocity, np.column_stack([u, w]), rtol=1e-13, atol=1e-14)
    points, shear = _evaluate(profile.ufl_shear_rate(X), square)
    assert np.allclose(shear[:, 0], profile.shear_rate(points[:, 0], points[:, 1]), rtol=1e-13)
    line = mesh.create_unit_interval(MPI.COMM_WORLD, 5)
    z = ufl.SpatialCoordinate(line)[0]
    points, u_line = _evaluate(profile.ufl_streamwise(z), line)
    assert np.allclose(u_line[:, 0], profile.streamwise(points[:, 0]), rtol=1e-13, atol=1e-14)
    points, shear_line = _evaluate(profile.ufl_shear(z), line)
    assert np.allclose(shear_line[:, 0], profile.shear(points[:, 0]), rtol=1e-13, atol=1e-14)


# --- bounded heap, App. E -----------------------------------------------------------------------


@pytest.mark.parametrize("k", [0.5, 2.3, 5.0])
def test_heap_inflow_continuity_and_deposition(k):
    """Inflow 1/2 at x~ = 0, w~(-1) = -1/2, u~(1, z~) = 0 and du~/dx~ + dw~/dz~ = 0 (eq. E.3)."""
    heap = BoundedHeapKinematics(k=k)
    inflow, _ = quad(lambda z: float(heap.streamwise(z, x=0.0)), -1.0, 0.0)
    assert inflow == pytest.approx(0.5, abs=1e-12)
    x = np.linspace(0.0, 1.0, 11)
    assert np.allclose(heap.velocity(x, -1.0)[1], -0.5)
    assert np.allclose(heap.velocity(x, 0.0)[1], 0.0)
    assert np.allclose(heap.streamwise(np.linspace(-1.0, 0.0, 5), x=1.0), 0.0)
    deposition, _ = quad(lambda s: -float(heap.velocity(s, -1.0)[1]), 0.0, 1.0)
    assert deposition == pytest.approx(inflow, abs=1e-12)
    xg, zg = np.meshgrid(np.linspace(0.1, 0.9, 9), np.linspace(-0.9, -0.1, 9))
    h = 1e-5
    dudx = (heap.velocity(xg + h, zg)[0] - heap.velocity(xg - h, zg)[0]) / (2 * h)
    dwdz = (heap.velocity(xg, zg + h)[1] - heap.velocity(xg, zg - h)[1]) / (2 * h)
    assert np.abs(dudx + dwdz).max() < 1e-7


def test_heap_matches_dimensional_field():
    """E.3 is E.1 in the scales of E.2 (u: 2q/delta, w: 2q/L, gamma: 2q/delta^2)."""
    k, q, delta, length = 2.3, 1.7e-3, 0.02, 0.7
    heap = BoundedHeapKinematics(k=k)
    x = np.linspace(0.0, length, 7)[:, None]
    z = np.linspace(-delta, 0.0, 5)[None, :]
    u = k * q / (delta * (1 - math.exp(-k))) * (1 - x / length) * np.exp(k * z / delta)
    w = q / (length * (1 - math.exp(-k))) * (np.exp(k * z / delta) - 1.0)
    u_t, w_t = heap.velocity(x / length, z / delta)
    assert np.allclose(u, 2 * q / delta * u_t, rtol=1e-12)
    assert np.allclose(w, 2 * q / length * w_t, rtol=1e-12, atol=1e-16)
    assert np.allclose(k * u / delta, 2 * q / delta**2 * heap.shear_rate(x / length, z / delta))


def test_heap_shear_is_depth_derivative():
    """gamma~ = du~/dz~ = k u~ >= 0."""
    heap = BoundedHeapKinematics(k=2.3)
    z = np.linspace(-0.95, -0.05, 10)
    fd = _central_difference(lambda s: heap.streamwise(s, x=0.4), z)
    assert np.allclose(heap.shear(z, x=0.4), fd, atol=1e-8)
    assert np.allclose(heap.shear_rate(0.4, z), 2.3 * heap.streamwise(z, x=0.4))


def test_heap_ufl_is_solenoidal_and_matches_numpy():
    """UFL field: div = 0 exactly, int u~ = 1/4, int w~ and int gamma~ as NumPy integrates them."""
    heap = BoundedHeapKinematics(k=2.3)
    domain = mesh.create_rectangle(MPI.COMM_WORLD, [[0.0, -1.0], [1.0, 0.0]], [6, 6])
    X = ufl.SpatialCoordinate(domain)
    velocity = heap.ufl_velocity(X)
    assert _integrate(ufl.div(velocity) ** 2, domain) == pytest.approx(0.0, abs=1e-20)
    assert _integrate(velocity[0], domain) == pytest.approx(0.25, abs=1e-10)
    w_mean, _ = quad(lambda z: float(heap.normal(z)), -1.0, 0.0)
    assert _integrate(velocity[1], domain) == pytest.approx(w_mean, abs=1e-10)
    assert _integrate(heap.ufl_shear_rate(X), domain) == pytest.approx(2.3 * 0.25, abs=1e-9)


def test_heap_rejects_bad_k():
    """k must be positive and finite."""
    for k in (0.0, -1.0, float("inf"), "abc"):
        with pytest.raises(FemsegError) as info:
            BoundedHeapKinematics(k=k)
        assert info.value.field == "k"


# --- tumbler, App. F ----------------------------------------------------------------------------


def test_tumbler_matches_dimensional_field():
    """F.5 is F.1-F.2 with lengths scaled by R and time by 1/omega; F.4 is the surface velocity."""
    radius, omega, eps = 0.075, 0.25, 0.15
    delta0 = eps * radius
    tumbler = TumblerKinematics(eps=eps)
    rng = np.random.default_rng(1)
    r, theta = np.sqrt(rng.random(400)), np.pi * (1 + rng.random(400))
    x, z = radius * r * np.cos(theta), radius * r * np.sin(theta)
    delta = delta0 * np.sqrt(1 - (x / radius) ** 2)
    layer = z > -delta
    u = np.where(layer, omega * (radius**2 / delta0**2 - 1) * (z + delta), omega * z)
    w = np.where(layer, omega * (1 - delta0**2 / radius**2) * x * z / delta, -omega * x)
    u_t, w_t = tumbler.velocity(x / radius, z / radius)
    assert np.array_equal(tumbler.in_layer(x / radius, z / radius), layer)
    assert 0 < layer.sum() < layer.size
    assert np.allclose(u, omega * radius * u_t, rtol=1e-12, atol=1e-15)
    assert np.allclose(w, omega * radius * w_t, rtol=1e-12, atol=1e-15)
    xs = np.linspace(-0.99, 0.99, 9)
    u_s = omega * (radius**2 / delta0 - delta0) * np.sqrt(1 - xs**2)
    assert np.allclose(u_s, omega * radius * tumbler.surface_velocity(xs), rtol=1e-12)
    assert tumbler.mean_shear_rate(omega=omega) == pytest.approx(omega * (1 / eps**2 - 1))


def test_tumbler_is_solenoidal_in_layer_and_bed():
    """Finite-difference div u~ = 0 in both regions; shear rate (1-eps^2)/eps^2 and 0."""
    tumbler = TumblerKinematics(eps=0.2)
    h = 1e-6
    xg, zg = np.meshgrid(np.linspace(-0.9, 0.9, 19), np.linspace(-0.95, -0.005, 40))
    inside = np.hypot(xg, zg) < 0.97
    thickness = tumbler.layer_thickness(xg)
    away = np.abs(zg + thickness) > 10 * h
    keep = inside & away
    u_x = (tumbler.velocity(xg + h, zg)[0] - tumbler.velocity(xg - h, zg)[0]) / (2 * h)
    w_z = (tumbler.velocity(xg, zg + h)[1] - tumbler.velocity(xg, zg - h)[1]) / (2 * h)
    u_z = (tumbler.velocity(xg, zg + h)[0] - tumbler.velocity(xg, zg - h)[0]) / (2 * h)
    layer = tumbler.in_layer(xg, zg)
    assert (keep & layer).sum() > 20 and (keep & ~layer).sum() > 20
    assert np.abs((u_x + w_z)[keep]).max() < 1e-6
    assert np.allclose(u_z[keep & layer], tumbler.layer_shear, rtol=1e-6)
    assert np.allclose(u_z[keep & ~layer], 1.0, rtol=1e-6)
    assert np.allclose(tumbler.shear_rate(xg, zg)[keep & ~layer], 0.0)
    assert np.allclose(tumbler.shear_rate(xg, zg)[keep & layer], 24.0)


def test_tumbler_layer_bottom_flux_balance():
    """Entry through the upstream half of the layer bottom equals deposition downstream, and the
    normal velocity is continuous across the bottom (both sides give -(1-eps^2) x~)."""
    eps = 0.15
    tumbler = TumblerKinematics(eps=eps)

    def flux(x: float, branch) -> float:
        depth = float(tumbler.layer_thickness(x))
        slope = -eps**2 * x / depth  # d(delta~)/dx~
        u, w = branch(x, -depth)
        return float(u * slope + w)  # u.n ds with n ds = (delta~', 1) dx~, pointing up

    for branch in (tumbler.layer_velocity, tumbler.bed_velocity):
        upstream, _ = quad(flux, -1.0, 0.0, args=(branch,))
        downstream, _ = quad(flux, 0.0, 1.0, args=(branch,))
        assert upstream == pytest.approx((1 - eps**2) / 2, rel=1e-9)
        assert downstream == pytest.approx(-upstream, rel=1e-9)
        xs = np.linspace(-0.9, 0.9, 7)
        assert np.allclose([flux(x, branch) for x in xs], tumbler.bottom_flux(xs), atol=1e-12)


@pytest.mark.parametrize("x", [-0.7, 0.0, 0.4])
def test_tumbler_section_flux_is_balanced(x):
    """The layer flux through a vertical section equals minus the bed flux below it:
    int_{-delta}^0 u~ dz~ = -int_{-sqrt(1-x^2)}^{-delta} z~ dz~ = (1-eps^2)(1-x^2)/2 (exact)."""
    eps = 0.15
    tumbler = TumblerKinematics(eps=eps)
    depth = float(tumbler.layer_thickness(x))
    layer, _ = quad(lambda z: float(tumbler.velocity(x, z)[0]), -depth, 0.0)
    bed, _ = quad(lambda z: float(tumbler.velocity(x, z)[0]), -math.sqrt(1 - x**2), -depth)
    assert layer == pytest.approx(-bed, rel=1e-10)
    assert layer == pytest.approx((1 - eps**2) * (1 - x**2) / 2, rel=1e-10)


def test_tumbler_rotation_sense():
    """The bed turns clockwise (x~ right, z~ up): it rises at x~ < 0, and the layer flows to +x~."""
    tumbler = TumblerKinematics(eps=0.15)
    x, z = np.array([-0.5, 0.5, 0.0]), np.array([-0.5, -0.5, -0.9])
    u, w = tumbler.velocity(x, z)
    assert np.all(x * w - z * u < 0.0)  # angular momentum r x v points into the page
    assert w[0] > 0.0 > w[1]
    assert np.all(tumbler.velocity(np.linspace(-0.9, 0.9, 7), -0.01)[0] > 0.0)
    assert tumbler.layer_thickness(0.0) == 0.15
    assert np.all(tumbler.layer_thickness(np.array([-1.0, 1.0])) == 0.0)


def test_tumbler_ufl_matches_numpy():
    """UFL velocity and shear rate equal the NumPy ones at cell midpoints; div is exactly zero."""
    tumbler = TumblerKinematics(eps=0.3)
    domain = mesh.create_rectangle(MPI.COMM_WORLD, [[-0.6, -0.6], [0.6, 0.0]], [12, 9])
    X = ufl.SpatialCoordinate(domain)
    midpoint = np.array([[1.0 / 3.0, 1.0 / 3.0]])
    num_cells = domain.topology.index_map(2).size_local
    cells = np.arange(num_cells, dtype=np.int32)
    centres = domain.geometry.x[domain.geometry.dofmaps[0][:num_cells]].mean(axis=1)
    u, w = tumbler.velocity(centres[:, 0], centres[:, 1])
    velocity = fem.Expression(tumbler.ufl_velocity(X), midpoint).eval(domain, cells)
    assert np.allclose(velocity.reshape(num_cells, 2), np.column_stack([u, w]), atol=1e-12)
    shear = fem.Expression(tumbler.ufl_shear_rate(X), midpoint).eval(domain, cells)
    assert np.allclose(shear.ravel(), tumbler.shear_rate(centres[:, 0], centres[:, 1]))
    div_layer = ufl.div(tumbler.ufl_layer_velocity(X)) ** 2
    assert _integrate(div_layer, domain) == pytest.approx(0.0, abs=1e-20)
    assert _integrate(ufl.div(tumbler.ufl_bed_velocity(X)) ** 2, domain) == 0.0


def test_tumbler_seed_case_and_validation():
    """Seed case R = 0.075 m, omega = 0.25 rad/s lies in the continuous-flow Froude range."""
    fr = froude_number(omega=0.25, radius=0.075)
    assert fr == pytest.approx(0.25**2 * 0.075 / 9.81)
    assert 1e-4 < fr < 1e-2
    for eps in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(FemsegError) as info:
            TumblerKinematics(eps=eps)
        assert info.value.field == "eps"
    with pytest.raises(FemsegError) as info:
        TumblerKinematics().mean_shear_rate(omega=-1.0)
    assert info.value.field == "omega"
