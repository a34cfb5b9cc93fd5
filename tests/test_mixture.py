"""Mixtures, distributions and their discretisation (table 3.1, table 5.1)."""

import numpy as np
import pytest

from femseg.errors import FemsegError
from femseg.mixture import (
    Distribution,
    LogNormal,
    Mixture,
    SieveClasses,
    Triangular,
    Uniform,
    discretise,
    make_distribution,
)

TABLE_3_1 = [  # distribution on 0.5 <= a~ <= 2, printed first and second moments
    (LogNormal(a_min=0.5, a_max=2.0, mu=0.0, sigma=0.3), 1.04, 1.17),
    (Uniform(a_min=0.5, a_max=2.0), 1.25, 1.75),
    (Triangular(a_min=0.5, a_max=2.0, mode=1.25), 1.25, 1.66),
]
TABLE_5_1 = [(1.0, 1.3), (1.3, 1.7), (1.7, 2.1), (2.4, 2.9), (2.9, 3.4), (3.4, 4.0)]


@pytest.mark.parametrize("dist, first, second", TABLE_3_1)
def test_table_3_1_moments_exact_and_seed_discretisation(dist, first, second):
    # Exact moments (analytic or piecewise Gauss) to the table's two decimals.
    assert dist.moment(1) == pytest.approx(first, abs=0.005)
    assert dist.moment(2) == pytest.approx(second, abs=0.005)
    assert dist.cdf(dist.a_max) == pytest.approx(1.0)
    # The seed's midpoint rule with d_alpha = 0.03 (50 species) reproduces them via report().
    report = discretise(dist, rule="midpoint", d_alpha=0.03).report()
    assert report["n_species"] == 50
    assert report["moment_basis"] == "a/d0"
    assert report["first_moment"] == pytest.approx(first, abs=0.005)
    assert report["second_moment"] == pytest.approx(second, abs=0.005)
    assert sum(report["fractions"]) == pytest.approx(1.0, abs=1e-12)


def test_triangular_pdf_is_the_seeds():
    tri = TABLE_3_1[2][0]
    x = np.array([0.5, 0.8, 1.25, 1.7, 2.0])
    np.testing.assert_allclose(tri.pdf(x), 16 / 9 * np.minimum(x - 0.5, 2.0 - x), atol=1e-14)
    assert tri.pdf(2.5) == 0.0


def test_lognormal_analytic_moment_matches_quadrature():
    ln = LogNormal(a_min=0.5, a_max=1.5, mu=0.27, sigma=0.3)  # ch. 5 distribution
    for k in (1, 2, 3):
        assert ln.moment(k) == pytest.approx(Distribution.moment(ln, k), rel=1e-12)


@pytest.mark.parametrize("dist", [TABLE_3_1[0][0], TABLE_3_1[2][0]])
def test_midpoint_rule_converges_at_second_order(dist):
    exact = dist.moment(2)
    errors = [abs(discretise(dist, d_alpha=h).moment(2, normalised=True) - exact)
              for h in (0.15, 0.075, 0.0375)]
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(rates > 1.8), rates


def test_gauss_rules_beat_midpoint_with_fewer_species():
    ln, _, _ = TABLE_3_1[0]
    mid = discretise(ln, rule="midpoint", d_alpha=0.03)
    gauss = discretise(ln, rule="gauss", n=8)
    for k in (1, 2):
        err_mid = abs(mid.moment(k, normalised=True) - ln.moment(k))
        err_gauss = abs(gauss.moment(k, normalised=True) - ln.moment(k))
        assert err_gauss < 0.1 * err_mid
    # The triangular kink spoils plain Gauss; composite Gauss (split at the mode) is exact for
    # these piecewise polynomial moments.
    tri = TABLE_3_1[2][0]
    plain = discretise(tri, rule="gauss", n=8).moment(2, normalised=True)
    composite = discretise(tri, rule="composite_gauss", n=4)
    assert composite.n == 8
    assert composite.moment(2, normalised=True) == pytest.approx(tri.moment(2), rel=1e-13)
    assert abs(plain - tri.moment(2)) > 1e-4


def test_class_integral_conserves_class_mass():
    ln = LogNormal(a_min=0.5, a_max=2.0, sigma=0.3)
    mix = discretise(ln, rule="class_integral", d_alpha=0.15)
    np.testing.assert_allclose(mix.fractions, np.diff(ln.cdf(mix.bounds / mix.d0)), rtol=1e-12)
    # First-order correct mean within class width^2 accuracy.
    assert mix.mean(normalised=True) == pytest.approx(ln.moment(1), abs=0.15**2)


def test_d_alpha_not_fitting_the_range_is_adjusted():
    mix = discretise(Uniform(a_min=0.5, a_max=1.5, d0=2.0), d_alpha=0.03)
    widths = np.diff(mix.bounds) / mix.d0
    assert mix.n == 33  # round(1/0.03)
    np.testing.assert_allclose(widths, 1.0 / 33, rtol=1e-12)
    assert mix.bounds[0] == pytest.approx(1.0) and mix.bounds[-1] == pytest.approx(3.0)
    np.testing.assert_allclose(mix.values, 0.5 * (mix.bounds[1:] + mix.bounds[:-1]))


def test_sieve_classes_table_5_1():
    sieve = SieveClasses.from_ranges(TABLE_5_1, d0=2.0)
    mix = discretise(sieve, rule="classes")
    np.testing.assert_allclose(mix.values, [1.15, 1.5, 1.9, 2.65, 3.15, 3.7])
    np.testing.assert_allclose(mix.fractions, 1 / 6)
    assert sieve.pdf(2.25 / 2.0) == 0.0  # the 2.1-2.4 mm gap
    # Equal volumes: the exact first moment of a~ is the mean of the class midpoints.
    assert sieve.moment(1) == pytest.approx(np.mean(mix.values) / 2.0, rel=1e-13)
    fine = discretise(sieve, rule="class_integral", d_alpha=0.01)
    assert fine.mean(normalised=True) == pytest.approx(sieve.moment(1), abs=1e-4)
    weighted = SieveClasses.from_ranges(TABLE_5_1, [0.1, 0.1, 0.2, 0.2, 0.2, 0.2], d0=2.0)
    assert weighted.cdf(2.1 / 2.0) == pytest.approx(0.4)


def test_mixture_discrete_and_report():
    mix = Mixture.discrete([2.0, 3.2, 5.0], d0=2.0)
    np.testing.assert_allclose(mix.fractions, 1 / 3)
    assert mix.mean() == pytest.approx(10.2 / 3)
    assert mix.moment(2, normalised=True) == pytest.approx((1 + 1.6**2 + 2.5**2) / 3)
    np.testing.assert_allclose(mix.normalised_values(), [1.0, 1.6, 2.5])
    report = Mixture.discrete([2500.0, 5000.0], [0.25, 0.75], property="density").report()
    assert report["units"] == "kg/m^3" and report["first_moment"] == pytest.approx(4375.0)
    with pytest.raises(FemsegError, match="d0"):
        Mixture.discrete([1.0, 2.0]).normalised_values()


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(values=[1.0, 2.0], fractions=[0.5, 0.6]), "fractions"),
        (dict(values=[1.0, 2.0], fractions=[1.5, -0.5]), "fractions[0]"),
        (dict(values=[1.0, 2.0], fractions=[1.0]), "fractions"),
        (dict(values=[1.0, -2.0], fractions=[0.5, 0.5]), "values[1]"),
        (dict(values=[1.0, np.nan], fractions=[0.5, 0.5]), "values[1]"),
        (dict(values=[], fractions=[]), "values"),
        (dict(values=[1.0], fractions=[1.0], property="shape"), "property"),
    ],
)
def test_mixture_validation(kwargs, field):
    with pytest.raises(FemsegError) as info:
        Mixture(**kwargs)
    assert info.value.field == field


@pytest.mark.parametrize(
    "build, field",
    [
        (lambda: Uniform(a_min=2.0, a_max=0.5), "a_max"),
        (lambda: Uniform(a_min=1.0, a_max=1.0), "a_max"),
        (lambda: Uniform(a_min=np.nan, a_max=2.0), "a_min"),
        (lambda: LogNormal(a_min=0.5, a_max=2.0, sigma=0.0), "sigma"),
        (lambda: Triangular(a_min=0.5, a_max=2.0, mode=3.0), "mode"),
        (lambda: make_distribution("gamma"), "distribution"),
        (lambda: make_distribution("uniform", a_min=0.5), "distribution.uniform"),
        (lambda: discretise(Uniform(a_min=0.5, a_max=2.0), d_alpha=0.0), "d_alpha"),
        (lambda: discretise(Uniform(a_min=0.5, a_max=2.0), d_alpha=2.0), "d_alpha"),
        (lambda: discretise(Uniform(a_min=0.5, a_max=2.0), rule="simpson"), "rule"),
        (lambda: discretise(Uniform(a_min=0.5, a_max=2.0), rule="classes"), "rule"),
        (lambda: discretise(Uniform(a_min=0.5, a_max=2.0), rule="gauss", n=0), "n"),
        (lambda: SieveClasses.from_ranges([(1.0, 1.3), (1.2, 1.7)]), "ranges[1].lo"),
        (lambda: SieveClasses.from_ranges([(1.0, 0.9)]), "ranges[0].hi"),
    ],
)
def test_distribution_validation(build, field):
    with pytest.raises(FemsegError) as info:
        build()
    assert info.value.field == field
    assert info.value.allowed


def test_make_distribution():
    tri = make_distribution("triangular", a_min=0.5, a_max=2.0)
    assert tri.mode == pytest.approx(1.25)
    sieve = make_distribution("tabulated", ranges=TABLE_5_1, d0=2.0)
    assert sieve.a_max == pytest.approx(2.0)


def test_duplicated_species_values_are_refused():
    with pytest.raises(FemsegError) as info:
        Mixture.discrete([1.0, 2.0, 1.0])
    assert info.value.field == "values[2]" and "values[0]" in str(info.value)
