"""Tumbler mesh (meshes/tumbler.py): geometry, tags, quality, and the App. F field on it.

Curved boundaries are polygons through nodes on the exact curves, so exact identities hold:
mesh area + the circular segments cut off by the wall chords = pi/2, and the same for the layer
with the half ellipse (mapped to the unit circle by z -> z/eps). Sizes are measured per owned
facet and summed over ranks.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx.mesh import entities_to_geometry
from mpi4py import MPI
from scipy.special import ellipe

from femseg.errors import FemsegError
from femseg.kinematics import TumblerKinematics
from femseg.meshes.tumbler import build_tumbler_mesh, min_angle

EPS = 0.15
H_BED, H_LAYER = 0.05, 0.01


@pytest.fixture(scope="module")
def tumbler():
    return build_tumbler_mesh(eps=EPS, h_bed=H_BED, h_layer=H_LAYER)


def _sum(comm, value: float) -> float:
    return comm.allreduce(value, op=MPI.SUM)


def _assemble(form, comm) -> float:
    return _sum(comm, fem.assemble_scalar(fem.form(form)))


def _chords(tumbler, name: str) -> np.ndarray:
    """End points (n, 2, 2) of the owned facets tagged ``name``."""
    domain = tumbler.mesh
    owned = domain.topology.index_map(1).size_local
    facets = tumbler.facets(name)
    nodes = entities_to_geometry(domain, 1, facets[facets < owned])
    return domain.geometry.x[nodes][:, :, :2]


def _segment_area(chord: np.ndarray) -> np.ndarray:
    """Area between a chord of the unit circle and its (minor) arc."""
    theta = 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0))
    return 0.5 * (theta - np.sin(theta))


def test_curved_boundary_nodes_lie_on_the_exact_curves(tumbler):
    """Wall nodes on the unit circle, layer-bottom nodes on the ellipse, surface nodes at z = 0."""
    wall = _chords(tumbler, "wall").reshape(-1, 2)
    bottom = _chords(tumbler, "layer_bottom").reshape(-1, 2)
    surface = _chords(tumbler, "free_surface").reshape(-1, 2)
    assert np.abs(np.hypot(wall[:, 0], wall[:, 1]) - 1.0).max(initial=0.0) < 1e-12
    assert np.abs(np.hypot(bottom[:, 0], bottom[:, 1] / EPS) - 1.0).max(initial=0.0) < 1e-12
    assert np.abs(surface[:, 1]).max(initial=0.0) < 1e-14
    assert _sum(tumbler.mesh.comm, len(bottom)) > 0


def test_areas(tumbler):
    """Total area -> pi/2 and layer area -> pi eps/2, with the O(h^2) deficits of the chords."""
    domain, comm = tumbler.mesh, tumbler.mesh.comm
    dx = ufl.Measure("dx", domain=domain, subdomain_data=tumbler.cell_tags)
    one = fem.Constant(domain, 1.0)
    total = _assemble(one * dx, comm)
    layer = _assemble(one * dx(tumbler.regions["layer"]), comm)
    bed = _assemble(one * dx(tumbler.regions["bed"]), comm)
    assert layer + bed == pytest.approx(total, rel=1e-13)

    wall = _chords(tumbler, "wall")
    wall_lengths = np.linalg.norm(wall[:, 1] - wall[:, 0], axis=1)
    wall_deficit = _sum(comm, _segment_area(wall_lengths).sum())
    assert total + wall_deficit == pytest.approx(math.pi / 2, abs=1e-12)
    h_wall = comm.allreduce(wall_lengths.max(initial=0.0), op=MPI.MAX)
    assert 0.0 < math.pi / 2 - total <= math.pi * h_wall**2 / 12.0 * 1.01

    bottom = _chords(tumbler, "layer_bottom")
    mapped = bottom / np.array([1.0, EPS])  # the ellipse mapped to the unit circle
    mapped_lengths = np.linalg.norm(mapped[:, 1] - mapped[:, 0], axis=1)
    layer_deficit = EPS * _sum(comm, _segment_area(mapped_lengths).sum())
    assert layer + layer_deficit == pytest.approx(math.pi * EPS / 2, abs=1e-12)
    assert 0.0 < math.pi * EPS / 2 - layer < 1e-3 * math.pi * EPS / 2


def test_facet_lengths(tumbler):
    """Free surface 2, wall pi, layer bottom = half the ellipse perimeter 2 E(1 - eps^2)."""
    domain, comm = tumbler.mesh, tumbler.mesh.comm
    ds = ufl.Measure("ds", domain=domain, subdomain_data=tumbler.facet_tags)
    dS = ufl.Measure("dS", domain=domain, subdomain_data=tumbler.facet_tags)
    one = fem.Constant(domain, 1.0)
    marks = {**tumbler.boundaries, **tumbler.interfaces}
    assert _assemble(one * ds(marks["free_surface"]), comm) == pytest.approx(2.0, abs=1e-12)

    wall = _assemble(one * ds(marks["wall"]), comm)
    chords = _chords(tumbler, "wall")
    lengths = np.linalg.norm(chords[:, 1] - chords[:, 0], axis=1)
    arcs = _sum(comm, (2.0 * np.arcsin(lengths / 2.0)).sum())
    assert arcs == pytest.approx(math.pi, abs=1e-12)
    h_wall = comm.allreduce(lengths.max(initial=0.0), op=MPI.MAX)
    assert 0.0 < math.pi - wall <= math.pi * h_wall**2 / 24.0 * 1.01

    bottom = _assemble(one * dS(marks["layer_bottom"]), comm)
    perimeter = 2.0 * ellipe(1.0 - EPS**2)
    chords = _chords(tumbler, "layer_bottom")
    h_bottom = comm.allreduce(
        np.linalg.norm(chords[:, 1] - chords[:, 0], axis=1).max(initial=0.0), op=MPI.MAX
    )
    # chord deficit <= kappa_max^2 h^2 / 24 per unit length, kappa_max = 1/eps^2 at the tips
    assert 0.0 < perimeter - bottom <= perimeter * h_bottom**2 / (24.0 * EPS**4)
    assert h_bottom <= 1.5 * H_LAYER


def test_cell_regions_follow_the_layer_bottom(tumbler):
    """Layer cells lie above z = -eps sqrt(1 - x^2), bed cells below, and every cell is tagged."""
    domain = tumbler.mesh
    num_owned = domain.topology.index_map(2).size_local
    centres = domain.geometry.x[domain.geometry.dofmaps[0][:num_owned]].mean(axis=1)
    kinematics = TumblerKinematics(eps=EPS)
    layer = tumbler.cells("layer")
    bed = tumbler.cells("bed")
    layer, bed = layer[layer < num_owned], bed[bed < num_owned]
    assert len(layer) + len(bed) == num_owned
    assert np.all(kinematics.in_layer(centres[layer, 0], centres[layer, 1]))
    assert not np.any(kinematics.in_layer(centres[bed, 0], centres[bed, 1]))


def test_mesh_quality_is_set_by_the_tangential_corner(tumbler):
    """The zero-angle cusp at (+-1, 0) limits the smallest angle to about h (1/eps^2 - 1)/2."""
    smallest = min_angle(tumbler.mesh)
    cusp = math.degrees(H_LAYER * (1.0 / EPS**2 - 1.0) / 2.0)
    assert 0.5 * cusp < smallest < 1.5 * cusp
    assert smallest > 5.0


def test_velocity_flux_through_mesh_boundaries(tumbler):
    """On the polygonal mesh: no flux through the wall chords or the free surface, entry through
    the upstream layer bottom equals deposition downstream, = (1 - eps^2)/2 from either side."""
    domain, comm = tumbler.mesh, tumbler.mesh.comm
    marks = {**tumbler.boundaries, **tumbler.interfaces}
    kinematics = TumblerKinematics(eps=EPS)
    X = ufl.SpatialCoordinate(domain)
    metadata = {"quadrature_degree": 6}
    ds = ufl.Measure("ds", domain=domain, subdomain_data=tumbler.facet_tags, metadata=metadata)
    dS = ufl.Measure("dS", domain=domain, subdomain_data=tumbler.facet_tags, metadata=metadata)
    n = ufl.FacetNormal(domain)
    bed_velocity = kinematics.ufl_bed_velocity(X)
    layer_velocity = kinematics.ufl_layer_velocity(X)
    cellwise = fem.functionspace(domain, ("DG", 0))
    # solid-body rotation: u.n is linear along a wall chord and integrates to zero on each one
    wall_flux = fem.assemble_vector(
        fem.form(ufl.dot(bed_velocity, n) * ufl.TestFunction(cellwise) * ds(marks["wall"]))
    )
    assert comm.allreduce(np.abs(wall_flux.array).max(initial=0.0), op=MPI.MAX) < 1e-15
    assert _assemble(ufl.dot(layer_velocity, n) ** 2 * ds(marks["free_surface"]), comm) < 1e-24

    # unit normal pointing from the bed into the layer, from a DG0 layer indicator
    indicator = fem.Function(cellwise)
    indicator.x.array[tumbler.cells("layer")] = 1.0
    up = indicator("+") * n("-") + indicator("-") * n("+")
    upstream = ufl.conditional(ufl.lt(X[0]("+"), 0.0), 1.0, 0.0)
    expected = (1.0 - EPS**2) / 2.0
    # int_layer u~ dA = int (1-eps^2)(1-x^2)/2 dx = 2(1-eps^2)/3; u~ = 0 on the layer bottom, so
    # the chords' missing segments cost only O(h^3)
    dx = ufl.Measure("dx", domain=domain, subdomain_data=tumbler.cell_tags, metadata=metadata)
    layer_flux = _assemble(layer_velocity[0] * dx(tumbler.regions["layer"]), comm)
    assert layer_flux == pytest.approx(2.0 * (1.0 - EPS**2) / 3.0, rel=1e-5)
    for velocity, tol in ((bed_velocity, 1e-12), (layer_velocity, 1e-4)):
        entry = _assemble(upstream * ufl.dot(velocity("+"), up) * dS(marks["layer_bottom"]), comm)
        net = _assemble(ufl.dot(velocity("+"), up) * dS(marks["layer_bottom"]), comm)
        assert entry == pytest.approx(expected, rel=tol)
        assert net == pytest.approx(0.0, abs=tol)


def test_velocity_interpolates_into_dg_by_region(tumbler):
    """The recipe for scenes: interpolate each branch on its own cells of a DG space, so the jump
    at the layer bottom is kept; the bed part is exact, the layer part carries the layer flux."""
    domain, comm = tumbler.mesh, tumbler.mesh.comm
    kinematics = TumblerKinematics(eps=EPS)
    space = fem.functionspace(domain, ("DG", 1, (2,)))
    points = space.element.interpolation_points
    X = ufl.SpatialCoordinate(domain)
    velocity = fem.Function(space)
    layer, bed = tumbler.cells("layer"), tumbler.cells("bed")
    velocity.interpolate(fem.Expression(kinematics.ufl_layer_velocity(X), points), cells0=layer)
    velocity.interpolate(fem.Expression(kinematics.ufl_bed_velocity(X), points), cells0=bed)
    metadata = {"quadrature_degree": 2}
    dx = ufl.Measure("dx", domain=domain, subdomain_data=tumbler.cell_tags, metadata=metadata)
    marks = tumbler.regions
    error = velocity - kinematics.ufl_bed_velocity(X)
    assert _assemble(ufl.inner(error, error) * dx(marks["bed"]), comm) < 1e-26
    layer_flux = _assemble(velocity[0] * dx(marks["layer"]), comm)
    assert layer_flux == pytest.approx(2.0 * (1.0 - EPS**2) / 3.0, rel=5e-4)
    with pytest.raises(FemsegError, match="layer, bed"):
        tumbler.cells("flowing")


def test_domain_names_its_parts(tumbler):
    """One Domain type: regions, boundaries, the layer bottom as an interface, build options."""
    assert set(tumbler.regions) == {"layer", "bed"}
    assert set(tumbler.boundaries) == {"free_surface", "wall"}
    assert set(tumbler.interfaces) == {"layer_bottom"}
    assert tumbler.attrs == {"eps": EPS, "h_layer": H_LAYER, "h_bed": H_BED}
    comm = tumbler.mesh.comm
    # interior facets: each owned layer-bottom facet has a layer cell on one side and a bed cell
    # on the other (ghost mode shared_facet: both cells are present on the owning rank)
    f2c = tumbler.mesh.topology.connectivity(1, 2)
    owned = tumbler.mesh.topology.index_map(1).size_local
    layer = set(tumbler.cells("layer").tolist())
    facets = tumbler.facets("layer_bottom")
    sides = [sorted(c in layer for c in f2c.links(f)) for f in facets[facets < owned]]
    assert all(s == [False, True] for s in sides)
    assert comm.allreduce(len(sides), op=MPI.SUM) > 0


def test_build_rejects_bad_sizes():
    """Sizes out of range raise FemsegError naming the field (before gmsh is touched)."""
    for kwargs, field in [
        ({"eps": 1.0}, "eps"),
        ({"eps": 0.0}, "eps"),
        ({"h_layer": 0.0}, "h_layer"),
        ({"eps": 0.1, "h_layer": 0.2}, "h_layer"),
        ({"h_bed": 0.001}, "h_bed"),
        ({"h_bed": 1.0}, "h_bed"),
    ]:
        with pytest.raises(FemsegError) as info:
            build_tumbler_mesh(**kwargs)
        assert info.value.field == field
