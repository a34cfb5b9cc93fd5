"""The input sections every scene shares: ``[mixture]`` and ``[segregation]``, and builders.

``[mixture]`` (:func:`mixture_section`, :func:`build_mixture`): a feed is either a continuous
distribution on a~ in [a_min, a_max] (table 3.1: uniform, triangular, truncated log-normal)
discretised into species by a quadrature rule (the seed's midpoint rule with class width
d_alpha, or Gauss–Legendre), or a list of discrete species. a~ = diameter/d0 for size mixtures
(eq. 3.3) and rho/rho0 for density mixtures (eq. 3.12).

``[segregation]`` (:func:`segregation_section`, :func:`segregation_matrix`): the model of the
segregation length S (``model`` = ``"size"``, eq. 3.3, ``"density"``, eq. 3.12, or any kind
registered with :func:`femseg.segregation.register_segregation_model`, whose keyword
parameters come from ``[segregation.params]``; default: the mixture's property), its constants
B and C_D, ``allow_extrapolation`` beyond the fitted ratio range and ``enabled = false`` for
pure advection–diffusion. A scene includes both sections in its schema::

    SCHEMA = Section("chute", mixture_section(...), segregation_section(), ...)
    S = segregation_matrix(p.segregation, mixture.values, property=mixture.property, d=p.mixture.d)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from femseg.config import TABLE, Field, Params, Section
from femseg.errors import FemsegError
from femseg.mixture import Distribution, Mixture, discretise, make_distribution
from femseg.segregation import (
    DensitySegregation, SegregationModel, SizeSegregation, make_segregation_model,
    segregation_kinds,
)

DISTRIBUTIONS = ("uniform", "triangular", "lognormal")


def mixture_section(*, distribution: str, a_max: float, d_alpha: float, d: float,
                    discrete: bool, doc: str) -> Section:
    """The ``[mixture]`` schema with scene-specific defaults; ``discrete`` adds explicit species."""
    kinds = DISTRIBUTIONS + (("discrete",) if discrete else ())
    fields = [
        Field("property", str, default="size", choices=("size", "density"),
              doc="size (eq. 3.3) or density (eq. 3.12) polydispersity"),
        Field("distribution", str, default=distribution, choices=kinds,
              doc="feed pdf c(a~), table 3.1" + (", or discrete species" if discrete else "")),
        Field("a_min", float, default=0.5, lo=0.0, lo_open=True, doc="smallest a~"),
        Field("a_max", float, default=a_max, lo=0.0, lo_open=True, doc="largest a~"),
        Field("d0", float, default=2.0, units="mm", lo=0.0, lo_open=True,
              doc="size reference: a~ = diameter/d0"),
        Field("rho0", float, default=1000.0, units="kg/m^3", lo=0.0, lo_open=True,
              doc="density reference: a~ = rho/rho0"),
        Field("d", float, default=d, units="mm", lo=0.0, lo_open=True,
              doc="common particle diameter of a density mixture (eq. 3.12)"),
        Field("mu", float, default=0.0, doc="log-normal mean of ln a~"),
        Field("sigma", float, default=0.3, lo=0.0, lo_open=True, doc="log-normal width"),
        Field("mode", float, required=False, doc="triangular peak (default: mid-range)"),
        Field("rule", str, default="midpoint", choices=("midpoint", "gauss", "composite_gauss"),
              doc="species quadrature of the integral in eq. 3.4"),
        Field("d_alpha", float, default=d_alpha, lo=0.0, lo_open=True,
              doc="midpoint class width in a~"),
        Field("n_nodes", int, default=8, lo=2, hi=200, doc="Gauss nodes (per piece)"),
    ]
    if discrete:
        fields += [
            Field("values", list[float], required=False, lo=0.0, lo_open=True,
                  doc="discrete species a~ (distribution = discrete)"),
            Field("fractions", list[float], required=False, lo=0.0, hi=1.0,
                  doc="discrete volume fractions (default equal)"),
        ]
    return Section("mixture", *fields, doc=doc)


def scoped(prefix: str, error: FemsegError) -> FemsegError:
    """The library ``error`` with its field placed under the scene-file section ``prefix``."""
    message = str(error).split(": ", 1)[-1].split(" (allowed:")[0]
    return FemsegError(f"{prefix}.{error.field}", message, error.allowed)


def reference(m: Params) -> float:
    """The value that makes a~ dimensionless: d0 (mm) or rho0 (kg/m^3)."""
    return m.d0 if m.property == "size" else m.rho0


def feed_distribution(m: Params) -> Distribution:
    """The continuous feed pdf of a validated ``[mixture]`` section."""
    params: dict[str, Any] = {"a_min": m.a_min, "a_max": m.a_max, "d0": reference(m),
                              "property": m.property}
    if m.distribution == "lognormal":
        params.update(mu=m.mu, sigma=m.sigma)
    elif m.distribution == "triangular" and m.mode is not None:
        params["mode"] = m.mode
    try:
        return make_distribution(m.distribution, **params)
    except FemsegError as err:
        raise scoped("mixture", err) from None


def discretise_feed(dist: Distribution, m: Params) -> Mixture:
    """Species of ``dist`` by the section's quadrature rule (eq. 3.4's integral)."""
    width = dist.a_max - dist.a_min
    try:
        if m.rule == "midpoint":
            if m.d_alpha > 0.5 * width:
                raise FemsegError("d_alpha", f"got {m.d_alpha:g}: fewer than 2 species",
                                  f"(0, {0.5 * width:g}] (at least two classes on [a_min, a_max])")
            return discretise(dist, rule="midpoint", d_alpha=m.d_alpha)
        return discretise(dist, rule=m.rule, n=m.n_nodes)
    except FemsegError as err:
        raise scoped("mixture", err) from None


def build_mixture(m: Params) -> Mixture:
    """The species of a validated ``[mixture]`` section (discrete, or a discretised pdf)."""
    if m.distribution != "discrete":
        return discretise_feed(feed_distribution(m), m)
    if m["values"] is None:
        raise FemsegError("mixture.values", "required for distribution = discrete",
                          "a list of a~ values")
    try:
        return Mixture.discrete(np.asarray(m["values"]) * reference(m), m.fractions,
                                property=m.property, d0=reference(m))
    except FemsegError as err:
        raise scoped("mixture", err) from None


def segregation_section(*, B: float = 0.26, C_D: float = 0.081,
                        allow_extrapolation: bool = False,
                        doc: str = "segregation length S, eqs. 3.3 / 3.12") -> Section:
    """The ``[segregation]`` schema, with a scene's defaults for the constants."""
    return Section(
        "segregation",
        Field("model", str, required=False,
              doc="size (eq. 3.3), density (eq. 3.12) or a registered model (default: the "
                  "mixture's property)"),
        Field("enabled", bool, default=True, doc="false: no segregation (S = 0)"),
        Field("B", float, default=B, lo=0.0, lo_open=True, doc="size constant, eq. 3.3"),
        Field("C_D", float, default=C_D, lo=0.0, lo_open=True, doc="density constant, eq. 3.12"),
        Field("allow_extrapolation", bool, default=allow_extrapolation,
              doc="accept pair ratios beyond the fitted range (size 1/3..3, density 0.1..10)"),
        Field("params", TABLE, required=False, doc="keyword parameters of a registered model"),
        doc=doc,
    )


def segregation_model(s: Params, *, property: str, d: float | None = None) -> SegregationModel:
    """The model a validated ``[segregation]`` section selects.

    Args:
        s: the section.
        property: the mixture's property (``"size"`` or ``"density"``).
        d: the common diameter (mm) of a density mixture (eq. 3.12).

    Raises:
        FemsegError: ``segregation.model`` unknown, or for another property than the mixture's;
            a registered model's parameters rejected (``segregation.params``).
    """
    kind = s.model or property
    if kind not in segregation_kinds():
        raise FemsegError("segregation.model", f"unknown model {kind!r}",
                          "one of " + ", ".join(segregation_kinds()))
    if kind in ("size", "density") and s.params:
        raise FemsegError("segregation.params", f"the {kind} model takes no parameters table "
                          "(its constants are segregation.B and segregation.C_D)",
                          "[segregation.params] only with a registered segregation.model")
    if kind == "size":
        model: SegregationModel = SizeSegregation(B=s.B)
    elif kind == "density":
        if d is None:
            raise FemsegError("mixture.d", "a density model needs the particle diameter",
                              "a diameter > 0 mm")
        model = DensitySegregation(d=d, C_D=s.C_D)
    else:
        try:
            model = make_segregation_model(kind, **dict(s.params or {}))
        except FemsegError as err:
            raise scoped("segregation.params", err) from None
    if model.property != property:
        raise FemsegError("segregation.model", f"{kind!r} is a {model.property} model but "
                          f"mixture.property = {property!r}", f"a {property} model")
    return model


def segregation_matrix(s: Params, values: Any, *, property: str, d: float | None = None,
                       field: str = "mixture") -> np.ndarray:
    """S (mm) of the species ``values`` (mm or kg/m^3) under a ``[segregation]`` section.

    ``enabled = false`` gives S = 0. A mixture beyond the fitted ratio range is refused naming
    ``segregation.allow_extrapolation``.
    """
    model = segregation_model(s, property=property, d=d)
    S = model.matrix(values, allow_extrapolation=True, field=field)  # validates the values
    if not s.enabled:
        return np.zeros_like(S)
    if not s.allow_extrapolation:
        try:
            model.matrix(values, allow_extrapolation=False, field=field)
        except FemsegError as err:
            message = str(err).split(": ", 1)[-1].split(" (allowed:")[0]
            lo, hi = getattr(model, "ratio_range", None) or (0.0, float("inf"))
            raise FemsegError(field, message, f"pair ratios in [{lo:g}, {hi:g}]; or set "
                              "segregation.allow_extrapolation = true") from None
    return S
