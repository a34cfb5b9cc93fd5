"""Dimensionless groups: chute (2.13), heap (4.3), tumbler (3.11, F.5), diffusion (5.5)."""

import numpy as np
import pytest
from scipy.optimize import brentq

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


def _invert(f, target: float, lo: float, hi: float) -> float:
    """The x in [lo, hi] with f(x) = target (f monotone): femseg's functions, no formula here."""
    return brentq(lambda x: f(x) - target, lo, hi, xtol=1e-14, rtol=1e-15)


def test_modulated_heap_fig_4_2_groups_predict_each_other():
    # Fig. 4.2 prints the feed (q_f = 23.6 cm^2/s for t_f = 5 s, q_s = 2.0 cm^2/s for t_s = 20 s)
    # and the groups tau_f = 2, tau_s = 1.6, Lambda_f = 0.65, Lambda_s = 3.71, but not the layer
    # thicknesses delta_j, the length L or S. Take tau_f, tau_s to find delta_f, delta_s through
    # femseg's duty_time, Lambda_f to find S through lambda_heap, and predict Lambda_s. The
    # prediction depends on the exponents of q, t, delta in tau and of delta in Lambda, not on L
    # (tau fixes delta_j L; Lambda_s/Lambda_f = (delta_f/delta_s)^2) nor on constant factors.
    q_f, t_f, q_s, t_s = 2360.0, 5.0, 200.0, 20.0
    for L in (500.0, 690.0):  # not printed; of the order of the heap width W = 690 mm
        delta_f = _invert(lambda d: groups.duty_time(t_f, q_f, d, L), 2.0, 1e-3, 1e3)
        delta_s = _invert(lambda d: groups.duty_time(t_s, q_s, d, L), 1.6, 1e-3, 1e3)
        S = _invert(lambda s: groups.lambda_heap(s, L, delta_f), 0.65, 1e-6, 1e3)
        # Printed to two digits: q_s 2.0 (2.5 %), tau_s 1.6 (3.1 %), tau_f 2(.0) (2.5 %) enter
        # squared, Lambda_f 0.65 (0.8 %): up to 17 % in Lambda_s. Predicted: 0.65 x 2.36^2 =
        # 3.620, 2.4 % below the printed 3.71.
        assert groups.lambda_heap(S, L, delta_s) == pytest.approx(3.71, rel=0.17)
        assert groups.lambda_heap(S, L, delta_s) == pytest.approx(0.65 * 2.36**2, rel=1e-12)
        # the thinner slow layer: delta_f / delta_s = (q_f t_f / tau_f) / (q_s t_s / tau_s)
        assert delta_f / delta_s == pytest.approx(2.36, rel=1e-12)


def test_heap_group_definitions_with_numbers():
    # Text after eq. (4.3) and sec. 4.3: Lambda = S L / delta^2, Pe = 2 q delta / (D L),
    # tau_j = t_j / (delta L / 2 q_j), evaluated by hand for S = 0.2 mm, L = 600 mm,
    # delta = 20 mm, q = 2360 mm^2/s, D = 4 mm^2/s, t = 5 s.
    assert groups.lambda_heap(0.2, 600.0, 20.0) == pytest.approx(0.3, rel=1e-14)
    assert groups.peclet_heap(2360.0, 20.0, 4.0, 600.0) == pytest.approx(39.3333333333, rel=1e-10)
    assert groups.residence_time(20.0, 600.0, 2360.0) == pytest.approx(2.5423728814, rel=1e-10)
    assert groups.duty_time(5.0, 2360.0, 20.0, 600.0) == pytest.approx(1.9666666667, rel=1e-10)


def _velocity_F1(x, z, *, omega, R, delta0):
    """Streamwise velocity of eqs. (F.1), (F.3) in mm/s, written out as printed in App. F."""
    delta = delta0 * np.sqrt(1.0 - (x / R) ** 2)
    return np.where(z > -delta, omega * (R**2 / delta0**2 - 1.0) * (z + delta), omega * z)


def test_tumbler_groups_from_the_app_F_velocity_field():
    # Fig. 3.6: R = 75 mm, omega = 0.25 rad/s; delta0 is not printed (15 mm here).
    R, delta0, omega = 75.0, 15.0, 0.25
    eps = groups.tumbler_epsilon(delta0, R)
    assert eps == pytest.approx(0.2, rel=1e-15)
    # The layer shear rate is du/dz of F.1 (linear in z: the difference quotient is exact).
    x, h = np.array([-40.0, 0.0, 25.0]), 1e-3
    shear = (_velocity_F1(x, -2.0 + h, omega=omega, R=R, delta0=delta0)
             - _velocity_F1(x, -2.0 - h, omega=omega, R=R, delta0=delta0)) / (2 * h)
    np.testing.assert_allclose(shear, groups.tumbler_shear_rate(omega, eps), rtol=1e-9)
    # F.5 is F.1 scaled by R omega at x = R x~, z = R z~; its coefficient is the velocity scale.
    x_t, z_t = np.array([-0.6, 0.0, 0.3]), np.array([-0.05, -0.1, -0.02])
    u_t = _velocity_F1(R * x_t, R * z_t, omega=omega, R=R, delta0=delta0) / (R * omega)
    np.testing.assert_allclose(
        u_t, groups.tumbler_velocity_scale(eps) * (z_t + eps * np.sqrt(1 - x_t**2)), rtol=1e-12)
    # Surface speed F.4 at x = 0: omega (R^2/delta0 - delta0) = 90 mm/s.
    assert _velocity_F1(0.0, 0.0, omega=omega, R=R, delta0=delta0) == pytest.approx(90.0)
    # Eq. (3.11): w_p = S gamma_dot (c_j = 1) in units of R omega, with gamma_dot from F.1.
    S = 0.2
    assert groups.tumbler_segregation_coefficient(S, R, delta0) == pytest.approx(
        S * shear[0] / (R * omega), rel=1e-9)
    # D / (omega R^2) for D = 1 mm^2/s: 1 / 1406.25.
    assert groups.tumbler_diffusion_coefficient(1.0, omega, R) == pytest.approx(1 / 1406.25)
    # Fr = omega^2 R / g with R = 0.075 m, g = 9.81 m/s^2: 4.78e-4, inside the continuous-flow
    # range 1e-4 < Fr < 1e-2 of sec. 3.4. (The seed prints "Fr ~ 5.7e-4" for this tumbler, which
    # its own definition and inputs do not give.)
    fr = groups.froude_tumbler(omega, R)
    assert fr == pytest.approx(0.25**2 * 0.075 / 9.81, rel=1e-12)
    assert 1e-4 < fr < 1e-2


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
