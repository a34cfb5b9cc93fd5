"""The material mesh of a discharging hopper: layer over bulk, named parts, exact polygon."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import numpy as np
import pytest
from dolfinx import fem
from mpi4py import MPI

from femseg.errors import FemsegError
from femseg.kinematics.discharge import DischargeGeometry, polygon_area
from femseg.meshes.hopper import HopperGeometry
from femseg.meshes.hopper_material import build_material_domain, material_outline

SEED = DischargeGeometry(hopper=HopperGeometry.seed(), delta=15 * 2.3e-3)


def _measure(domain, form):
    return domain.comm.allreduce(fem.assemble_scalar(fem.form(form)), op=MPI.SUM)


@pytest.mark.parametrize(("t", "walls"), [(0.0, {"vertical_wall", "inclined_wall"}),
                                          (5.0, {"vertical_wall", "inclined_wall"}),
                                          (6.0, {"inclined_wall"})])
def test_material_domain(t, walls):
    """Regions, boundaries and interface; areas of the whole and of the layer are exact."""
    g = SEED
    z_c = float(g.z_c(t))
    domain = build_material_domain(g, z_c, h_layer=0.008, h_bulk=0.03)
    assert set(domain.regions) == {"layer", "bulk"}
    assert set(domain.boundaries) == {"free_surface", "outlet", "symmetry"} | walls
    assert set(domain.interfaces) == {"layer_bottom"}
    one = 1.0 + 0.0 * domain.mesh.geometry.x[0, 0]
    dx, ds, dS = domain.dx(degree=1), domain.ds(degree=1), domain.dS(degree=1)
    assert _measure(domain, fem.Constant(domain.mesh, one) * dx) == pytest.approx(
        float(g.area(z_c)), rel=1e-13)
    assert _measure(domain, fem.Constant(domain.mesh, one) * dx(domain.regions["layer"])) == \
        pytest.approx(polygon_area(g.layer_polygon(z_c)), rel=1e-13)
    c = fem.Constant(domain.mesh, one)
    width = g.half_width - g.interface_wall_point(z_c)[0]
    assert _measure(domain, c("+") * dS(domain.interfaces["layer_bottom"])) == pytest.approx(
        width / g.cos_eta, rel=1e-13)
    assert _measure(domain, c * ds(domain.boundaries["outlet"])) == pytest.approx(
        0.5 * g.hopper.W_o, rel=1e-13)
    # every layer node lies in the band -delta <= z' <= 0
    x = domain.mesh.geometry.x
    nodes = np.unique(domain.mesh.geometry.dofmaps[0][domain.cells("layer")])
    s, k = g.normal
    depth = (x[nodes, 0] - g.half_width) * s + (x[nodes, 1] - z_c) * k
    assert depth.min(initial=0.0) >= -g.delta * (1 + 1e-12) and depth.max(initial=0.0) <= 1e-12


def test_kink_snaps_and_bad_input():
    """Corners near the wall kink merge with it; bad sizes and positions name their field."""
    g = SEED
    outline = material_outline(g, g.z_switch + 1e-10)
    assert outline["free_surface"][0][-1] == g.kink
    assert all(p[0] > 0.0 for p in outline["wall_layer"][0][:-1])
    with pytest.raises(FemsegError, match="^h_layer"):
        build_material_domain(g, g.z_c0, h_layer=0.03, h_bulk=0.03)
    with pytest.raises(FemsegError, match="^h_bulk"):
        build_material_domain(g, g.z_c0, h_layer=0.01, h_bulk=0.005)
    with pytest.raises(FemsegError, match="^z_c"):
        material_outline(g, 0.5 * g.z_end)
