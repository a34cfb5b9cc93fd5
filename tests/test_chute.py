"""Chute scene (ch. 2): fig. 2.4 case, conservation, profiles, accessibility, stability stress."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math

import numpy as np
import pytest

from femseg.config import validate
from femseg.errors import FemsegError
from femseg.scenes import chute, chute_output


def params(**sections):
    """Validated chute parameters: the fig. 2.4 defaults updated section by section."""
    raw = {"numerics": {"n_cells": 60, "dx": 0.01}}
    for name, values in sections.items():
        raw.setdefault(name, {}).update(values)
    return validate(raw, chute.SCHEMA)


def test_fig24_groups_match_the_seed():
    """S, kappa and Pe of fig. 2.4: kappa_lm = 0.78, kappa_ms = 0.52, Pe = 29 (printed values)."""
    case = chute.make_case(params())
    l, m, s = case.large, case.medium, case.small
    assert (l, m, s) == (2, 1, 0)
    assert case.kappa[l, s] == pytest.approx(1.0)
    assert case.kappa[l, m] == pytest.approx(0.78, abs=0.01)
    assert case.kappa[m, s] == pytest.approx(0.52, abs=0.01)
    assert case.Pe == pytest.approx(29, abs=0.5)
    assert case.L == pytest.approx(22.0**2 / case.S[l, s])


def test_fig24_case_segregates_and_conserves_flux():
    case = chute.make_case(params())
    sol = chute.solve(case)["march"]
    c = sol.at(0.7)
    top, bottom = c[-1], c[0]
    assert top[case.large] > 0.6 and top[case.large] > top[case.medium] > top[case.small]
    assert bottom[case.small] > 0.9
    # streamwise flux int u~ c_i dz~ of each species is constant along x (zero-flux walls)
    assert np.abs(sol.streamwise_flux - sol.streamwise_flux[0]).max() < 1e-10
    assert np.all(sol.conservation_error < 1e-10)
    assert sol.sum_drift < 1e-8
    # the recorded stations include fig. 2.4's x/L = 0, 0.1, ..., 0.7
    for xs in chute.FIG24_STATIONS:
        assert np.min(np.abs(sol.x - xs)) < 1e-12


@pytest.mark.parametrize("slip, k", [(0.05, 3.0), (0.1, 2.3), (0.2, 1.61)])
def test_exponential_slip_fractions(slip, k):
    """Sec. 2.4.3: k = 3, 2.3, 1.61 give 5 %, 10 %, 20 % basal slip (k = -ln slip)."""
    case = chute.make_case(params(profile={"kind": "exponential", "slip": slip}))
    assert case.profile.k == pytest.approx(k, abs=0.01)
    assert case.profile.slip_fraction == pytest.approx(slip)
    u = case.profile.streamwise(np.linspace(0, 1, 2001))
    assert np.trapezoid(u, dx=1 / 2000) == pytest.approx(0.5, rel=1e-6)  # int u~ dz~ = 1/2


def test_profile_names_and_bad_profile_parameters():
    """Each profile kind builds its equation with the scene's parameters (eqs. 2.20, 2.22)."""
    z = np.linspace(0.0, 1.0, 11)
    linear = chute.make_case(params(profile={"kind": "linear"})).profile
    assert np.allclose(linear.streamwise(z), z) and np.allclose(linear.shear(z), 1.0)
    bagnold = chute.make_case(params(profile={"kind": "bagnold", "beta": 1.5})).profile
    assert np.allclose(bagnold.streamwise(z), 2.5 / 3.0 * (1.0 - (1.0 - z) ** 1.5))
    for section, k in (({}, 2.3), ({"k": 3.0}, 3.0), ({"slip": 0.2}, -math.log(0.2))):
        profile = chute.make_case(params(profile={"kind": "exponential", **section})).profile
        assert np.allclose(profile.streamwise(z), k / (2.0 * math.expm1(k)) * np.exp(k * z))
    with pytest.raises(FemsegError, match="profile.kind"):
        params(profile={"kind": "parabolic"})
    with pytest.raises(FemsegError, match="profile.slip"):
        chute.make_case(params(profile={"kind": "exponential", "slip": 0.1, "k": 2.0}))


def test_inverted_inlet_has_equal_fluxes_for_the_linear_profile():
    """Eq. (2.21): with u~ = z~ the three species enter with about equal flux (sec. 2.5)."""
    z = np.linspace(0, 1, 100001)
    c = chute.inverted_inlet(z, large=2, medium=1, small=0)
    assert np.allclose(c.sum(axis=0), 1.0)
    flux = np.trapezoid(z * c, z, axis=1)
    assert np.allclose(flux, flux.mean(), rtol=0.02)
    with pytest.raises(FemsegError, match="inlet.kind"):
        chute.make_case(params(mixture={"sizes": [1.0, 3.0]}, inlet={"kind": "inverted"}))


def test_table_inlet_is_interpolated_and_validated():
    table = {"kind": "table", "z": [0.0, 0.5, 1.0],
             "species": [{"c": [1.0, 0.0, 0.0]}, {"c": [0.0, 1.0, 0.0]}, {"c": [0.0, 0.0, 1.0]}]}
    case = chute.make_case(params(inlet=table))
    assert np.allclose(case.inlet(np.array([0.25]))[:, 0], [0.5, 0.5, 0.0])
    bad = dict(table, species=table["species"][:2])
    with pytest.raises(FemsegError, match="inlet.species"):
        chute.make_case(params(inlet=bad))


def test_kappa_accessible_region_of_fig26():
    """Accessible iff realised by 1 <= a_s < a_m < a_l <= 3 mm (eq. 3.3)."""
    rng = np.random.default_rng(1)
    for _ in range(200):
        a_s, a_l = np.sort(rng.uniform(1, 3, 2))
        a_m = rng.uniform(a_s, a_l)
        S = lambda a, b: min(a, b) * math.log(a / b)  # noqa: E731
        k_lm, k_ms = S(a_l, a_m) / S(a_l, a_s), S(a_m, a_s) / S(a_l, a_s)
        assert chute_output.kappa_accessible(k_lm, k_ms)
    assert chute_output.kappa_accessible(0.0, 1.0) and chute_output.kappa_accessible(1.0, 0.0)
    assert not chute_output.kappa_accessible(1.0, 1.0)
    assert not chute_output.kappa_accessible(0.2, 0.2)
    k = chute.make_case(params(mixture={"sizes": [1.0, 2.0, 3.0]})).kappa  # fig. 2.8: on the edge
    assert chute_output.kappa_accessible(k[2, 1], k[1, 0])
    assert not chute_output.kappa_accessible(k[2, 1] + 0.01, k[1, 0])


def test_dimensionless_mode_overrides_pe_and_kappa():
    case = chute.make_case(params(flow={"Pe": 100.0, "kappa_lm": 0.4, "kappa_ms": 0.6}))
    assert case.Pe == 100.0 and case.S is None
    assert case.kappa[case.large, case.medium] == 0.4 and np.allclose(case.kappa, -case.kappa.T)


def test_both_paths_agree_on_a_coarse_grid():
    # nx = 160: at nx = 40 the 2-D P1 solution undershoots by 1.3e-2 at the no-slip inlet corner
    # and the guard refuses it (numerics.nx); refining x, not z, removes it (measured)
    p = params(numerics={"path": "both", "n_cells": 20, "dx": 0.025, "nx": 160, "nz": 20})
    sols = chute.solve(chute.make_case(p))
    diff = chute_output.path_difference(sols)
    assert diff["max_diff"] < 0.05 and diff["x_min"] == 0.1
    assert np.all(sols["2d"].conservation_error < 1e-8)


# max |c(50 cells) - c(200 cells)| at x~ = 0.3, 1 (measured 4.4e-4, 2.0e-2, 2.1e-2, 0.118): about
# twice the measured values, so a march that lost its spatial accuracy fails
MEASURED_50_VS_200 = {("mixed", 10.0): 1e-3, ("mixed", 100.0): 4e-2, ("inverted", 10.0): 4e-2,
                      ("inverted", 100.0): 0.2}


def _stress(inlet, pe, cells, **numerics):
    return chute.solve(chute.make_case(params(
        mixture={"sizes": [1.0, 2.0, 3.0]}, flow={"Pe": pe}, inlet={"kind": inlet},
        profile={"kind": "linear"}, numerics={"n_cells": cells, **numerics})))["march"]


@pytest.mark.parametrize("inlet", ["mixed", "inverted"])
def test_stability_stress(inlet):
    """Pe = 10 ... 1e4 on a 50-cell layer, a measured guard with determinate outcomes.

    Pe = 10 and 100 (segregation cell Peclet number Pe_h = 0.1, 1.0): bounded, conservative and
    close to a 200-cell march (:data:`MEASURED_50_VS_200`). Pe = 1000 and 10000 (Pe_h = 10, 100): the march leaves
    [0, 1] and is refused naming numerics.n_cells with the cells Pe_h <= 1 needs (500, 5000), never
    the 50 in use; with the 500 cells of the hint the mixed inlet at Pe = 1000 is accepted.
    """
    for pe in (10.0, 100.0):
        sol = _stress(inlet, pe, 50)
        fine = _stress(inlet, pe, 200)
        assert -1e-3 <= sol.bounds[0] and sol.bounds[1] <= 1 + 1e-3
        assert np.all(sol.conservation_error < 1e-10)
        coarse_on_fine = np.array([[np.interp(fine.z, sol.z, sol.at(x)[:, i]) for i in range(3)]
                                   for x in (0.3, 1.0)])
        exact = np.array([fine.at(x).T for x in (0.3, 1.0)])
        assert np.abs(coarse_on_fine - exact).max() < MEASURED_50_VS_200[inlet, pe]
    for pe, need in ((1000.0, 500), (10000.0, 5000)):
        with pytest.raises(FemsegError) as err:
            _stress(inlet, pe, 50)
        assert err.value.field == "numerics.n_cells"
        assert f">= {need} cells" in err.value.allowed and "50 cells" not in err.value.allowed
    if inlet == "mixed":
        sol = _stress(inlet, 1000.0, 500)
        assert -1e-3 <= sol.bounds[0] and sol.bounds[1] <= 1 + 1e-3


def test_full_supg_is_a_2d_option():
    """The march is Galerkin across the layer; asking it for 'full' SUPG is an error."""
    with pytest.raises(FemsegError) as err:
        chute.solve(chute.make_case(params(numerics={"supg": "full"})))
    assert err.value.field == "numerics.supg" and "'bulk'" in err.value.allowed


def test_crank_nicolson_overshoot_is_reported_not_written():
    """CN is not monotone for a mixed inlet at Pe = 100: it must raise, naming the scheme."""
    p = params(mixture={"sizes": [1.0, 2.0, 3.0]}, flow={"Pe": 100.0}, profile={"kind": "linear"},
               numerics={"n_cells": 50, "dx": 0.02, "scheme": "cn"})
    with pytest.raises(FemsegError) as err:
        chute.solve(chute.make_case(p))
    assert err.value.field == "numerics.scheme" and "euler" in str(err.value)


def test_bad_inputs_name_their_fields():
    with pytest.raises(FemsegError, match="mixture.fractions"):
        chute.make_case(params(mixture={"fractions": [0.5, 0.5, 0.5]}))
    with pytest.raises(FemsegError, match="domain.stations"):
        chute.solve(chute.make_case(params(domain={"x_end": 0.5})))
    with pytest.raises(FemsegError, match="mixture.sizes"):
        chute.make_case(params(mixture={"sizes": [1.0, 5.0]}))  # ratio 5 outside eq. (3.3) fit
