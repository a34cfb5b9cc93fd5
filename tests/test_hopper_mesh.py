"""Hopper and bin meshes: geometry of §5.3.1, tags, horizontal node rows, grading, validation."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx.mesh import entities_to_geometry
from mpi4py import MPI

from femseg.errors import FemsegError
from femseg.meshes.hopper import (
    BinGeometry,
    HopperGeometry,
    build_bin_mesh,
    build_hopper_mesh,
)


def _integral(domain, expr, measure):
    value = fem.assemble_scalar(fem.form(expr * measure))
    return domain.mesh.comm.allreduce(value, op=MPI.SUM)


def _tag_length(domain, name):
    ds = ufl.Measure("ds", domain=domain.mesh, subdomain_data=domain.facet_tags)
    return _integral(domain, fem.Constant(domain.mesh, 1.0), ds(domain.boundaries[name]))


def _row_heights(domain):
    z = domain.mesh.geometry.x[:, 1]
    z_all = np.concatenate(domain.mesh.comm.allgather(z))
    return np.unique(np.round(z_all, 9))


def test_seed_geometry_heights():
    g = HopperGeometry.seed()
    assert g.H_c == pytest.approx(0.5 * 0.34 * math.tan(math.radians(65.0)), rel=1e-14)
    assert g.H == pytest.approx(0.84, rel=1e-14)
    assert g.x_outlet == pytest.approx((0.17, 0.23))
    assert float(g.width(0.0)) == pytest.approx(0.06)
    assert float(g.width(g.H_c)) == pytest.approx(0.4)
    assert float(g.left_wall(0.5 * g.H_c)) == pytest.approx(0.085)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"W_o": 0.4}, "W_o"),
        ({"W_o": 0.5}, "W_o"),
        ({"W_o": 0.0}, "W_o"),
        ({"beta_deg": 0.0}, "beta_deg"),
        ({"beta_deg": 90.0}, "beta_deg"),
        ({"beta_deg": -10.0}, "beta_deg"),
        ({"H_v": -0.1}, "H_v"),
        ({"W": -1.0}, "W"),
        ({"W": float("nan")}, "W"),
    ],
)
def test_bad_geometry_is_rejected(kwargs, field):
    with pytest.raises(FemsegError) as err:
        HopperGeometry(**kwargs)
    assert err.value.field == field
    assert err.value.allowed


def test_bad_mesh_options_are_rejected():
    g = HopperGeometry.seed()
    with pytest.raises(FemsegError, match="^h:"):
        build_hopper_mesh(g, h=0.0)
    with pytest.raises(FemsegError, match="grading_outlet"):
        build_hopper_mesh(g, grading_outlet=0.5)
    with pytest.raises(FemsegError, match="cell"):
        build_hopper_mesh(g, cell="hexagon")
    with pytest.raises(FemsegError, match="geometry"):
        build_hopper_mesh(BinGeometry())
    with pytest.raises(FemsegError, match="W_o"):
        BinGeometry(W=0.4, W_o=0.4)


@pytest.mark.parametrize(("half", "cell"), [(True, "quadrilateral"), (False, "quadrilateral"),
                                            (True, "triangle")])
def test_hopper_area_and_tag_lengths(half, cell):
    g = HopperGeometry.seed()
    domain = build_hopper_mesh(g, half=half, h=0.02, cell=cell)
    assert domain.mesh.topology.cell_name() == cell
    factor = 0.5 if half else 1.0
    area = g.W * g.H_v + 0.5 * (g.W + g.W_o) * g.H_c
    dx = ufl.Measure("dx", domain=domain.mesh)
    assert _integral(domain, fem.Constant(domain.mesh, 1.0), dx) == pytest.approx(
        factor * area, rel=1e-12)
    walls = 1 if half else 2
    assert _tag_length(domain, "outlet") == pytest.approx(factor * g.W_o, rel=1e-12)
    assert _tag_length(domain, "top") == pytest.approx(factor * g.W, rel=1e-12)
    assert _tag_length(domain, "inclined_wall") == pytest.approx(
        walls * g.H_c / math.sin(g.beta), rel=1e-12)
    assert _tag_length(domain, "vertical_wall") == pytest.approx(walls * g.H_v, rel=1e-12)
    if half:
        assert _tag_length(domain, "symmetry") == pytest.approx(g.H, rel=1e-12)
        assert "centre_line" not in {**domain.boundaries, **domain.interfaces}
    else:
        assert "symmetry" not in domain.boundaries
        assert "centre_line" in domain.interfaces
        facets = domain.facets("centre_line")
        x = domain.mesh.geometry.x
        nodes = entities_to_geometry(domain.mesh, 1, facets)
        assert np.allclose(x[nodes.ravel(), 0], 0.5 * g.W, atol=1e-12)
        count = domain.mesh.comm.allreduce(len(facets) > 0, op=MPI.LOR)
        assert count
    assert set(domain.regions) == {"converging", "vertical"}


def test_nodes_lie_on_horizontal_rows_and_grading():
    g = HopperGeometry.seed()
    domain = build_hopper_mesh(g, h=0.02, grading_outlet=4.0, grading_centre=3.0)
    rows = _row_heights(domain)
    n_nodes = domain.mesh.geometry.index_map().size_global
    n_columns = n_nodes // len(rows)
    assert n_columns * len(rows) == n_nodes  # every row has the same number of nodes
    dz = np.diff(rows)
    converging = dz[rows[1:] <= g.H_c + 1e-9]
    assert converging[-1] / converging[0] == pytest.approx(4.0, rel=0.3)
    assert np.allclose(dz[rows[1:] > g.H_c + 1e-9], dz[-1])
    top = domain.mesh.geometry.x
    top = np.concatenate(domain.mesh.comm.allgather(top[np.abs(top[:, 1] - g.H) < 1e-9, 0]))
    dx_top = np.diff(np.unique(np.round(top, 12)))
    assert dx_top[0] / dx_top[-1] == pytest.approx(3.0, rel=0.3)  # fine at the centre line x = W/2


@pytest.mark.parametrize("half", [True, False])
def test_bin_slot_edges_are_nodes(half):
    g = BinGeometry(W=0.4, W_o=0.06, H=0.2)
    domain = build_bin_mesh(g, half=half, h=0.02)
    factor = 0.5 if half else 1.0
    assert _tag_length(domain, "outlet") == pytest.approx(factor * g.W_o, rel=1e-12)
    assert _tag_length(domain, "floor") == pytest.approx(factor * (g.W - g.W_o), rel=1e-12)
    assert _tag_length(domain, "vertical_wall") == pytest.approx((2 - int(half)) * g.H, rel=1e-12)
    x = domain.mesh.geometry.x
    on_edge = np.any((np.abs(x[:, 0] - g.x_outlet[0]) < 1e-12) & (np.abs(x[:, 1]) < 1e-12))
    assert domain.mesh.comm.allreduce(on_edge, op=MPI.LOR)
    assert "inclined_wall" not in domain.boundaries
