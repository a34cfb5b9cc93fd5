"""Domain: named parts, measures with explicit degrees, gmsh failures reported on every rank."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import gmsh
import numpy as np
import pytest
from dolfinx import fem
from mpi4py import MPI

from femseg.domain import gmsh_domain, interval_domain, rectangle_domain
from femseg.errors import FemsegError


def _integral(form) -> float:
    return MPI.COMM_WORLD.allreduce(fem.assemble_scalar(fem.form(form)), op=MPI.SUM)


def test_rectangle_sides_have_their_lengths(comm):
    d = rectangle_domain(comm, [[0.0, -1.0], [2.0, 0.0]], [6, 3])
    ds = d.ds(degree=1)
    lengths = {n: _integral(1.0 * ds(d.boundaries[n])) for n in ("bottom", "right", "top", "left")}
    assert lengths == pytest.approx({"bottom": 2.0, "right": 1.0, "top": 2.0, "left": 1.0},
                                    rel=1e-14)
    with pytest.raises(FemsegError, match="boundary 'outlet'"):
        d.facets("outlet")


def test_interval_end_points(comm):
    d = interval_domain(comm, 8, [-1.0, 0.0])
    n_bottom = comm.allreduce(d.facets("bottom").size, op=MPI.SUM)
    n_top = comm.allreduce(d.facets("top").size, op=MPI.SUM)
    assert n_bottom >= 1 and n_top >= 1  # a shared end point may be seen by two ranks
    assert _integral(1.0 * d.dx(degree=1)) == pytest.approx(1.0, rel=1e-14)


def _two_layers() -> None:
    occ = gmsh.model.occ
    lower = occ.addRectangle(0.0, 0.0, 0.0, 1.0, 0.6)
    upper = occ.addRectangle(0.0, 0.6, 0.0, 1.0, 0.4)
    occ.fragment([(2, lower)], [(2, upper)])
    occ.synchronize()
    surfaces = sorted(gmsh.model.getEntities(2), key=lambda e: occ.getCenterOfMass(*e)[1])
    gmsh.model.addPhysicalGroup(2, [surfaces[0][1]], 1, name="bulk")
    gmsh.model.addPhysicalGroup(2, [surfaces[1][1]], 2, name="layer")
    interface, outer = [], []
    for dim, curve in gmsh.model.getEntities(1):
        x, z, _ = occ.getCenterOfMass(dim, curve)
        (interface if abs(z - 0.6) < 1e-9 and 0.0 < x < 1.0 else outer).append(curve)
    gmsh.model.addPhysicalGroup(1, interface, 7, name="layer_bottom")
    gmsh.model.addPhysicalGroup(1, outer, 8, name="outer")
    gmsh.option.setNumber("Mesh.MeshSizeMax", 0.1)
    gmsh.model.mesh.generate(2)


def test_gmsh_regions_boundaries_and_interfaces(comm):
    d = gmsh_domain(_two_layers, comm=comm)
    assert d.regions == {"bulk": 1, "layer": 2}
    assert d.boundaries == {"outer": 8} and d.interfaces == {"layer_bottom": 7}
    chi = d.indicator("layer")
    assert _integral(chi * d.dx(degree=1)) == pytest.approx(0.4, rel=1e-12)
    assert _integral(1.0 * d.dx(degree=1)(d.regions["bulk"])) == pytest.approx(0.6, rel=1e-12)
    assert _integral(1.0 * d.dS(degree=1)(d.interfaces["layer_bottom"])) == pytest.approx(1.0)
    assert _integral(1.0 * d.ds(degree=1)(d.boundaries["outer"])) == pytest.approx(4.0)


def test_gmsh_failure_raises_on_every_rank(comm):
    def broken() -> None:
        gmsh.model.occ.addRectangle(0.0, 0.0, 0.0, 1.0, 1.0)
        raise RuntimeError("no mesh today")

    with pytest.raises(FemsegError, match="no mesh today"):
        gmsh_domain(broken, comm=comm)
    # gmsh is left usable: the next model builds
    assert gmsh_domain(_two_layers, comm=comm).num_cells > 0
    assert np.isfinite(_integral(1.0 * rectangle_domain(comm, [[0, 0], [1, 1]], [2, 2]).dx(
        degree=1)))
