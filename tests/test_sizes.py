"""femseg.sizes: the per-scene size estimates of the resource guard, against what the scenes
really build, and the key the guard names."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
import tomllib
from pathlib import Path

import pytest
from mpi4py import MPI

from femseg.config import load_scene, schema_of, validate
from femseg.errors import FemsegError
from femseg.run import scene_module
from femseg.scenes.mixture_input import build_mixture, mixture_section
from femseg.sizes import estimate_sizes, guard_scene, species_count

DEMOS = Path(__file__).resolve().parent.parent / "demos"
SECTION = mixture_section(distribution="lognormal", a_max=2.0, d_alpha=0.03, d=2.0,
                          discrete=True, doc="")


@pytest.mark.parametrize("mixture", [
    {},
    {"d_alpha": 0.07},
    {"d_alpha": 0.7},
    {"distribution": "uniform", "a_min": 0.8, "a_max": 1.1, "d_alpha": 0.013},
    {"rule": "gauss", "n_nodes": 11},
    {"rule": "composite_gauss", "n_nodes": 5},
    {"rule": "composite_gauss", "n_nodes": 5, "distribution": "triangular", "mode": 1.2},
    {"distribution": "discrete", "values": [0.5, 0.9, 1.4]},
    {"property": "density", "distribution": "uniform", "a_min": 2.5, "a_max": 7.5,
     "d_alpha": 0.1},
])
def test_species_count_is_what_the_mixture_discretises_to(mixture):
    m = validate(mixture, SECTION, path="mixture")
    assert species_count(m) == build_mixture(m).n


def test_the_hopper_estimate_bounds_the_built_mesh():
    """The material mesh the discharge builds first (demos/hopper_discharge.toml's sizes, the
    scene's mesh options) has at most the estimated vertices, and not ten times fewer."""
    from femseg.meshes.hopper_material import build_material_domain
    from femseg.scenes.hopper import build_model

    kind, p = load_scene(DEMOS / "hopper_discharge.toml")
    scene_module(kind)
    material = estimate_sizes(kind, p)[0]
    g = build_model(p).geometry
    h_layer, h_bulk = p.numerics.h_layer * 1e-3, p.numerics.h_bulk * 1e-3
    domain = build_material_domain(g, g.z_c0, h_layer=h_layer, h_bulk=h_bulk, h_centre=h_layer,
                                   centre_width=0.5 * g.delta, kink_gap=0.25 * h_layer,
                                   comm=MPI.COMM_WORLD)
    vertices = domain.mesh.geometry.index_map().size_global
    assert vertices <= material.n_dofs <= 10 * vertices, (vertices, material.n_dofs)


def _heap(mixture=None, numerics=None):
    raw = tomllib.loads((DEMOS / "heap_uniform.toml").read_text())
    raw.pop("scene")
    raw["mixture"].update(mixture or {})
    raw["numerics"].update(numerics or {})
    return validate(raw, schema_of("heap"))


@pytest.mark.parametrize(("mixture", "numerics", "field"), [
    ({"d_alpha": 1e-6}, {}, "mixture.d_alpha"),        # 1.5e6 species: their n^2 matrices
    ({}, {"path": "2d", "nx_2d": 4000, "nz_2d": 4000}, "numerics.nx_2d"),  # 16e6 dofs
])
def test_the_guard_names_what_does_not_fit(mixture, numerics, field):
    with pytest.raises(FemsegError) as err:
        guard_scene("heap", _heap(mixture, numerics), available=1e10)
    assert err.value.field == field and "this machine has 10 GB available" in str(err.value)
    # the demo's sizes fit into the same memory
    assert guard_scene("heap", _heap(), available=1e10)


def test_the_time_estimate_scales_with_species_dofs_and_steps():
    kind, p = load_scene(DEMOS / "modulated_fig42.toml")
    scene_module(kind)
    (size,) = estimate_sizes(kind, p)
    taus = [ph.tau for ph in p.phase]
    assert size.n_steps == p.run.cycles * sum(math.ceil(t / p.numerics.dt) for t in taus)
    assert size.n_dofs == (p.numerics.nx + 1) * (p.numerics.nz + 1) and size.n_species == 2
