"""Dimensionless groups: chute (2.13), heap (4.3), tumbler (3.11, F.5), diffusion (5.5)."""

import numpy as np
import pytest

from femseg import groups
from femseg.errors import FemsegError
from femseg.segregation import DensitySegregation, SizeSegregation


def test_kappa_fig_2_8_caption():
    # Fig. 2.8: 1, 2, 3 mm -> kappa_ls = 1.0, kappa_ms = 0.63, kappa_lm = 0.74.
    k = groups.kappa(SizeSegregation().matrix([1.0, 2.0, 3.0]))
    assert k[2, 0] == pytest.approx(1.0, abs=1e-15)
    assert k[1, 0] == pytest.approx(0.63, abs=0.005)
    assert k[2, 1] == pytest.approx(0.74, abs=0.005)
    np.testing.assert_array_equal(k, -k.T)
    np.testing.assert_array_equal(np.diag(k), 0.0)


def test_kappa_independent_of_B_and_order():
    sizes = np.array([3.0, 1.0, 2.0])
    k1 = groups.kappa(SizeSegregation(B=0.26).matrix(sizes))
    k2 = groups.kappa(SizeSegregation(B=0.9).matrix(sizes))
    np.testing.assert_allclose(k1, k2, rtol=1e-14)
    assert groups.extreme_pair(SizeSegregation().matrix(sizes)) == (0, 1)


def test_extreme_pair_is_by_ordering_not_largest_entry():
    # For 1, 1.1, 3 mm, S(3, 1.1) > S(3, 1): the reference is still largest vs smallest.
    S = SizeSegregation().matrix([1.0, 1.1, 3.0])
    assert S[2, 1] > S[2, 0]
    assert groups.extreme_pair(S) == (2, 0)
    assert groups.kappa(S)[2, 0] == 1.0
    # Densities: the lightest rises, the heaviest sinks.
    S_rho = DensitySegregation(d=2.0).matrix([5000.0, 2500.0, 7500.0])
    assert groups.extreme_pair(S_rho) == (1, 2)


def test_chute_groups_fig_2_4():
    S_ls = SizeSegregation().matrix([2.0, 3.2, 5.0])[2, 0]
    assert groups.peclet_chute(3400.0, S_ls, 22.0, 5.1) == pytest.approx(29, abs=0.5)
    L = groups.segregation_length(22.0, S_ls)
    assert L == pytest.approx(22.0**2 / S_ls)
    # Pe is the diffusion time delta^2/D over the segregation time delta L / 2q (eq. 2.13 text).
    Pe = groups.peclet_chute(3400.0, S_ls, 22.0, 5.1)
    assert Pe == pytest.approx((22.0**2 / 5.1) / (22.0 * L / (2 * 3400.0)), rel=1e-14)


def test_modulated_heap_fig_4_2_is_self_consistent():
    # Fig. 4.2 quotes tau_f = 2 (q_f = 2360 mm^2/s, t_f = 5 s) and tau_s = 1.6 (q_s = 200, 20 s),
    # Lambda_f = 0.65, Lambda_s = 3.71 for one S and L. tau fixes delta*L for each phase, so
    # Lambda_s/Lambda_f = (delta_f/delta_s)^2 must equal ((delta L)_f/(delta L)_s)^2.
    dl_f = 5.0 / 2.0 * 2 * 2360.0
    dl_s = 20.0 / 1.6 * 2 * 200.0
    L = 600.0
    assert groups.duty_time(5.0, 2360.0, dl_f / L, L) == pytest.approx(2.0)
    ratio = groups.lambda_heap(1.0, L, dl_s / L) / groups.lambda_heap(1.0, L, dl_f / L)
    assert ratio == pytest.approx(3.71 / 0.65, rel=0.03)
    assert groups.peclet_heap(2360.0, 20.0, 4.0, L) == pytest.approx(2 * 2360 * 20 / (4 * L))
    assert groups.residence_time(20.0, L, 2360.0) == pytest.approx(20.0 * L / 4720.0)


def test_tumbler_groups_match_kinematics():
    R, delta0, omega = 75.0, 15.0, 0.25
    eps = groups.tumbler_epsilon(delta0, R)
    assert eps == pytest.approx(0.2)
    # Shear rate of eq. (F.1): du/dz = omega (R^2/delta0^2 - 1); F.5 scale (1 - eps^2)/eps^2.
    assert groups.tumbler_shear_rate(omega, eps) == pytest.approx(omega * (R**2 / delta0**2 - 1))
    assert groups.tumbler_velocity_scale(eps) == pytest.approx(24.0)
    # Surface speed at x = 0 from eq. (F.4), made dimensionless by R omega, equals the F.5
    # coefficient times eps (u~ at z~ = 0, x~ = 0).
    u_s = omega * (R**2 / delta0 - delta0)
    assert u_s / (R * omega) == pytest.approx(groups.tumbler_velocity_scale(eps) * eps)
    # Segregation coefficient: w_p / (R omega) for c_j = 1, S = 0.2 mm.
    S = 0.2
    w_p = S * groups.tumbler_shear_rate(omega, eps)
    assert groups.tumbler_segregation_coefficient(S, R, delta0) == pytest.approx(w_p / (R * omega))
    assert groups.tumbler_diffusion_coefficient(1.0, omega, R) == pytest.approx(1 / (omega * R**2))
    # omega^2 R / g for the fig. 3.6 tumbler (R = 75 mm, 0.25 rad/s).
    assert groups.froude_tumbler(omega, R) == pytest.approx(0.25**2 * 0.075 / 9.81, rel=1e-12)


def test_diffusion_from_shear_eq_5_5():
    assert groups.diffusion_from_shear(10.0, 2.0) == pytest.approx(0.1 * 10.0 * 4.0)
    D = groups.diffusion_from_shear(np.array([0.0, 1.0, 2.0]), 3.0, C_D=0.2)
    np.testing.assert_allclose(D, [0.0, 1.8, 3.6])


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: groups.peclet_chute(-1.0, 0.5, 22.0, 5.1), "q"),
        (lambda: groups.peclet_chute(3400.0, 0.5, 0.0, 5.1), "delta"),
        (lambda: groups.peclet_chute(3400.0, 0.5, 22.0, np.nan), "D"),
        (lambda: groups.peclet_chute(3400.0, np.inf, 22.0, 5.1), "S_ls"),
        (lambda: groups.segregation_length(22.0, -0.1), "S_ls"),
        (lambda: groups.lambda_heap(0.2, -1.0, 20.0), "L"),
        (lambda: groups.duty_time(0.0, 1.0, 1.0, 1.0), "t"),
        (lambda: groups.tumbler_epsilon(80.0, 75.0), "delta0"),
        (lambda: groups.tumbler_velocity_scale(1.0), "eps"),
        (lambda: groups.froude_tumbler(0.0, 75.0), "omega"),
        (lambda: groups.diffusion_from_shear(-1.0, 2.0), "gamma_dot"),
        (lambda: groups.diffusion_from_shear(1.0, 0.0), "d_bar"),
        (lambda: groups.kappa([[0.0, 0.0], [0.0, 0.0]]), "S"),
        (lambda: groups.kappa([[0.0]]), "S"),
        (lambda: groups.kappa([[0.0, np.nan], [np.nan, 0.0]]), "S"),
    ],
)
def test_validation(call, field):
    with pytest.raises(FemsegError) as info:
        call()
    assert info.value.field == field
