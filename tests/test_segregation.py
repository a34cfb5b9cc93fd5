"""Segregation-length models, eqs. (3.3) and (3.12): values, sign convention, validation."""

import numpy as np
import pytest

from femseg.errors import FemsegError
from femseg.segregation import (
    CallableSegregation,
    DensitySegregation,
    SegregationModel,
    SizeSegregation,
    make_segregation_model,
    percolation_velocity,
    register_segregation_model,
    segregation_kinds,
)


def test_size_matches_fig_2_4_caption():
    # Fig. 2.4: 2, 3.2, 5 mm; S_ls = 0.48, S_lm = 0.37, S_ms = 0.24 mm (caption precision).
    S = SizeSegregation().matrix([2.0, 3.2, 5.0])
    assert S[2, 0] == pytest.approx(0.48, abs=0.005)
    assert S[2, 1] == pytest.approx(0.37, abs=0.005)
    assert S[1, 0] == pytest.approx(0.24, abs=0.005)
    assert S[2, 0] == pytest.approx(0.26 * 2.0 * np.log(2.5), rel=1e-14)


@pytest.mark.parametrize(
    "model, values",
    [
        (SizeSegregation(), [1.0, 1.7, 2.2, 3.0]),
        (DensitySegregation(d=3.0), [2500.0, 4000.0, 7500.0]),
        (CallableSegregation(function=lambda a, b: np.log(a / b) ** 3), [0.3, 1.0, 9.0]),
    ],
)
def test_antisymmetric_zero_diagonal_and_flux_free(model, values):
    S = model.matrix(values)
    np.testing.assert_array_equal(S, -S.T)
    np.testing.assert_array_equal(np.diag(S), 0.0)
    # sum_i w_p,i c_i = 0 for any composition (eq. 3.6 with antisymmetric S).
    c = np.random.default_rng(1).dirichlet(np.ones(len(values)), size=7).T
    w = percolation_velocity(S, c, gamma_dot=np.linspace(0.5, 3.0, 7))
    np.testing.assert_allclose((w * c).sum(axis=0), 0.0, atol=1e-14 * np.abs(w).max())
    assert isinstance(model, SegregationModel)


def test_sign_convention_large_and_light_rise():
    S_size = SizeSegregation().matrix([1.0, 2.0])
    assert S_size[1, 0] > 0  # large rises relative to small
    S_rho = DensitySegregation(d=2.0).matrix([2500.0, 5000.0])
    assert S_rho[0, 1] > 0  # light rises relative to heavy
    assert S_rho[0, 1] == pytest.approx(0.081 * 2.0 * np.log(2.0), rel=1e-14)
    # Bidisperse: the large species' percolation velocity is upward, the small one's downward.
    w = percolation_velocity(S_size, np.array([0.5, 0.5]), gamma_dot=2.0)
    assert w[1] > 0 > w[0]
    assert w[1] == pytest.approx(2.0 * 0.26 * np.log(2.0) * 0.5)


def test_ratio_range_and_extrapolation():
    model = SizeSegregation()
    with pytest.raises(FemsegError, match=r"sizes.*0\.333333, 3") as info:
        model.matrix([1.0, 4.0])
    assert info.value.field == "sizes"
    S = model.matrix([1.0, 4.0], allow_extrapolation=True)
    assert S[1, 0] == pytest.approx(0.26 * np.log(4.0))
    model.matrix([1.0, 3.0])  # the bound itself is inside the fitted range
    with pytest.raises(FemsegError, match="densities") as info:
        DensitySegregation(d=1.0).matrix([100.0, 1500.0])
    assert "10" in info.value.allowed
    with pytest.raises(FemsegError) as info:
        model.matrix([1.0, 4.0], field="mixture.sizes")
    assert info.value.field == "mixture.sizes"


@pytest.mark.parametrize("values", [[1.0, -2.0], [1.0, 0.0], [1.0, np.nan], [], [[1.0, 2.0]]])
def test_bad_property_values(values):
    with pytest.raises(FemsegError, match="sizes"):
        SizeSegregation().matrix(values)


def test_bad_parameters():
    with pytest.raises(FemsegError, match="B"):
        SizeSegregation(B=-0.1)
    with pytest.raises(FemsegError, match="d"):
        DensitySegregation(d=float("nan"))
    with pytest.raises(FemsegError, match="ratio_range"):
        SizeSegregation(ratio_range=(2.0, 3.0))
    with pytest.raises(FemsegError, match="antisymmetric"):
        CallableSegregation(function=lambda a, b: a + b).matrix([1.0, 2.0])
    with pytest.raises(FemsegError, match="function"):
        CallableSegregation(function=3.0)


def test_registry_and_plugin():
    assert make_segregation_model("size", B=0.3).matrix([1.0, 2.0])[1, 0] == pytest.approx(
        0.3 * np.log(2.0)
    )
    assert isinstance(make_segregation_model("density", d=2.0), DensitySegregation)
    with pytest.raises(FemsegError, match="segregation.kind.*size, density"):
        make_segregation_model("shape")
    with pytest.raises(FemsegError, match="segregation.density"):
        make_segregation_model("density")  # d missing

    def linear(*, C=0.1):
        return CallableSegregation(function=lambda a, b: C * (a - b))

    register_segregation_model("linear-test", linear)
    try:
        S = make_segregation_model("linear-test", C=0.5).matrix([1.0, 3.0])
        assert S[1, 0] == pytest.approx(1.0)
        assert "linear-test" in segregation_kinds()
    finally:
        from femseg import segregation

        segregation._REGISTRY.pop("linear-test")


@pytest.mark.parametrize("values", [[1.0, 1.0], [2.0, 3.0, 2.0], [1.0, 1.0 + 1e-14]])
def test_duplicated_species_are_refused(values):
    with pytest.raises(FemsegError) as info:
        SizeSegregation().matrix(values, field="mixture.sizes")
    j = len(values) - 1 if len(values) == 3 else 1
    assert info.value.field == f"mixture.sizes[{j}]" and "merge" in str(info.value)
    SizeSegregation().matrix([1.0, 1.0 + 1e-6])  # distinct, if close


# -- the shared [segregation] section of scene files ------------------------------------------

def _section(**raw):
    from femseg.config import Section, validate
    from femseg.scenes.mixture_input import segregation_section

    schema = Section("scene", segregation_section(allow_extrapolation=False))
    return validate({"segregation": raw}, schema).segregation


def test_section_defaults_follow_the_mixture_property():
    from femseg.scenes.mixture_input import segregation_matrix

    S = segregation_matrix(_section(), [2.0, 3.2, 5.0], property="size")
    np.testing.assert_allclose(S, SizeSegregation().matrix([2.0, 3.2, 5.0]), rtol=1e-15)
    S = segregation_matrix(_section(C_D=0.1), [2500.0, 5000.0], property="density", d=3.0)
    assert S[0, 1] == pytest.approx(0.1 * 3.0 * np.log(2.0))
    assert not segregation_matrix(_section(enabled=False), [1.0, 2.0], property="size").any()


def test_section_reaches_the_model_registry():
    from femseg.scenes.mixture_input import segregation_matrix

    register_segregation_model("test_section_law", lambda *, scale=1.0: CallableSegregation(
        function=lambda a, b: scale * (a - b)))
    s = _section(model="test_section_law", params={"scale": 2.0})
    S = segregation_matrix(s, [1.0, 2.0, 4.0], property="size")
    assert S[2, 0] == pytest.approx(6.0)
    with pytest.raises(FemsegError) as info:
        segregation_matrix(_section(model="test_section_law", params={"bogus": 1}),
                           [1.0, 2.0], property="size")
    assert info.value.field.startswith("segregation.params")


@pytest.mark.parametrize(("raw", "kwargs", "field", "words"), [
    ({"model": "volcanic"}, {"property": "size"}, "segregation.model", "one of size, density"),
    ({"model": "density"}, {"property": "size", "d": 3.0}, "segregation.model", "size model"),
    ({}, {"property": "density"}, "mixture.d", "diameter"),
    ({}, {"property": "size", "values": [1.0, 4.0]}, "mixture",
     "set segregation.allow_extrapolation = true"),
])
def test_section_errors_name_the_scene_key(raw, kwargs, field, words):
    from femseg.scenes.mixture_input import segregation_matrix

    values = kwargs.pop("values", [1.0, 2.0])
    with pytest.raises(FemsegError) as info:
        segregation_matrix(_section(**raw), values, **kwargs)
    assert info.value.field == field and words in str(info.value)
    assert segregation_matrix(_section(allow_extrapolation=True), [1.0, 4.0],
                              property="size")[1, 0] > 0
