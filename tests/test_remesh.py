"""Transfer between non-matching meshes (volume defect, restoration) and the Remesher."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem
from motion_meshes import (HEIGHT, LEFT_WALL, RIGHT_WALL, disk, global_max, move, pentagon,
                           trapezoid, wall_x)
from mpi4py import MPI

from femseg.errors import FemsegError
from femseg.motion import Fixed, MeshMotion, Prescribed
from femseg.remesh import Remesher, transfer


def _species(x: np.ndarray) -> np.ndarray:
    """Four smooth, positive species summing to 1 at ``x`` (shape ``(n, 2)`` or ``(n, 3)``)."""
    c1 = 0.3 + 0.2 * np.sin(2.0 * np.pi * x[:, 0]) * np.cos(np.pi * x[:, 1])
    c2 = 0.3 + 0.15 * np.cos(3.0 * x[:, 0] + 2.0 * x[:, 1])
    c3 = 0.05 * (1.0 + np.sin(5.0 * x[:, 1])) * (1.0 + x[:, 0])
    return np.column_stack([c1, c2, c3, 1.0 - c1 - c2 - c3])


def _state(domain) -> tuple[fem.FunctionSpace, np.ndarray]:
    V = fem.functionspace(domain.mesh, ("Lagrange", 1))
    return V, _species(V.tabulate_dof_coordinates())


def _integral(V: fem.FunctionSpace, values: np.ndarray) -> float:
    f = fem.Function(V)
    f.x.array[:] = values
    return V.mesh.comm.allreduce(fem.assemble_scalar(fem.form(f * ufl.dx)), op=MPI.SUM)


def _owned(V: fem.FunctionSpace, C: np.ndarray) -> np.ndarray:
    return C[: V.dofmap.index_map.size_local]


def test_interpolation_defect_is_bounded(comm):
    """Nodal P1 interpolation between a Frontal-Delaunay (h = 0.05) and a Delaunay (h = 0.043)
    mesh of one pentagon: measured max relative volume defect 1.0e-3 (the small species 3),
    max nodal error 2e-3; a scrambled dof order or a zero fill gives O(0.1)."""
    old, new = pentagon(comm, 0.05, 6), pentagon(comm, 0.043, 5)
    V_old, C_old = _state(old)
    C_new, report = transfer(old, new, C_old)
    V_new = fem.functionspace(new.mesh, ("Lagrange", 1))
    # the default spaces of transfer have the dof order of any P1 space on the same mesh
    again = fem.functionspace(new.mesh, ("Lagrange", 1))
    assert np.array_equal(again.tabulate_dof_coordinates(), V_new.tabulate_dof_coordinates())
    exact = _species(V_new.tabulate_dof_coordinates())
    assert global_max(comm, _owned(V_new, C_new - exact)) < 4e-3
    assert 1e-5 < report["max_volume_defect"] < 2e-3
    assert report["volume_old"][0] == pytest.approx(_integral(V_old, C_old[:, 0]), rel=1e-13)
    assert report["volume_new"][2] == pytest.approx(_integral(V_new, C_new[:, 2]), rel=1e-13)
    assert report["sum_drift"] < 1e-14 and report["min"] >= 0.0
    assert not report["restored"] and report["area_defect"] == pytest.approx(0.0, abs=1e-14)


def test_restored_volumes_are_exact_with_unit_sums(comm):
    old, new = pentagon(comm, 0.05, 6), pentagon(comm, 0.043, 5)
    V_old, C_old = _state(old)
    C_new, report = transfer(old, new, C_old, restore_volume=True)
    V_new = fem.functionspace(new.mesh, ("Lagrange", 1))
    assert report["restored"] and report["iterations"] >= 2
    assert report["max_interpolation_defect"] > 1e-5  # there was something to restore
    assert report["max_volume_defect"] <= 1e-12
    for i in range(4):  # independent check: int c_i dx on the new mesh
        assert _integral(V_new, C_new[:, i]) == pytest.approx(
            _integral(V_old, C_old[:, i]), rel=1e-12)
    assert global_max(comm, _owned(V_new, C_new.sum(axis=1) - 1.0)) <= 1e-12
    assert comm.allreduce(float(C_new.min()), op=MPI.MIN) >= 0.0
    exact = _species(V_new.tabulate_dof_coordinates())
    assert global_max(comm, _owned(V_new, C_new - exact)) < 4e-3  # restoration is a small change


def test_nodes_outside_the_old_polygon_take_the_nearest_cell(comm):
    """Two meshes of the unit disk: new rim nodes lie outside the old polygon (by up to
    h^2/8 = 3e-3); the area differs, so restoration keeps the volume fractions. Measured max
    nodal error 0.023 (h = 0.15, these fields vary on a length 1/(2 pi))."""
    old, new = disk(comm, 0.15), disk(comm, 0.11)
    _, C_old = _state(old)
    C_new, report = transfer(old, new, C_old)
    V_new = fem.functionspace(new.mesh, ("Lagrange", 1))
    exact = _species(V_new.tabulate_dof_coordinates())
    assert global_max(comm, _owned(V_new, C_new - exact)) < 0.04
    assert report["sum_drift"] < 1e-13  # the nearest cell's polynomial keeps sum c = 1
    assert abs(report["area_defect"]) > 1e-4
    _, report = transfer(old, new, C_old, restore_volume=True)
    ratio = report["area_new"] / report["area_old"]
    assert np.allclose(report["volume_new"], np.multiply(report["volume_old"], ratio),
                       rtol=1e-12, atol=0.0)
    assert report["sum_drift"] <= 1e-12 and report["min"] >= 0.0
    with pytest.raises(FemsegError, match="outside the old mesh"):
        transfer(old, new, C_old, padding=1e-9)
    with pytest.raises(FemsegError, match="C_old"):
        transfer(old, new, C_old[:-1])


def _lowered(motion: MeshMotion, top: float):
    comm = motion.domain.comm
    left, right = wall_x(LEFT_WALL, top), wall_x(RIGHT_WALL, top)
    span = motion.positions()[motion.prescribed_nodes, 0]
    lo = comm.allreduce(float(span.min(initial=np.inf)), op=MPI.MIN)
    hi = comm.allreduce(float(span.max(initial=-np.inf)), op=MPI.MAX)

    def fn(x: np.ndarray) -> np.ndarray:
        s = (x[0] - lo) / (hi - lo)
        return np.vstack([left + s * (right - left), np.full(x.shape[1], top)])

    return fn


def _top(domain) -> float:
    return domain.comm.allreduce(float(domain.mesh.geometry.x[:, 1].max()), op=MPI.MAX)


def test_remesher_rebuilds_a_compressed_hopper_section(comm):
    """The top of the converging section descends; when cells have lost half their area the
    Remesher rebuilds the section below the current top and moves 4 species to it."""
    kinds = {"left_wall": LEFT_WALL, "right_wall": RIGHT_WALL, "outlet": Fixed(),
             "top": Prescribed()}
    domain = trapezoid(comm, 0.1)
    motion = MeshMotion(domain, kinds)
    remesher = Remesher(lambda d: trapezoid(d.comm, 0.1, top=_top(d)), min_area_ratio=0.5)
    _, C = _state(domain)
    top = HEIGHT
    while remesher.count < 2:
        top -= 0.05
        move(domain, motion.solve(_lowered(motion, top)))
        if remesher.needed(domain, motion):
            generation = domain.generation
            domain, C, report = remesher.remesh(domain, C)
            assert domain.generation == generation + 1
            assert report["generation"] == domain.generation
            assert report["quality_old"]["min_area_ratio"] < 0.5
            assert report["quality_new"]["min_area_ratio"] == 1.0
            assert report["max_volume_defect"] <= 1e-12 and report["sum_drift"] <= 1e-12
            motion = motion.rebuilt(domain)
    assert domain.generation == 2 and _top(domain) == pytest.approx(top, rel=1e-14)
    assert not remesher.needed(domain, motion)


def test_remesher_input(comm):
    with pytest.raises(FemsegError, match="remesh.min_area_ratio"):
        Remesher(lambda d: d, min_area_ratio=1.5)
    with pytest.raises(FemsegError, match="remesh.build"):
        Remesher(None)


def test_repeated_remeshing_keeps_every_volume(comm):
    """10 rebuilds alternating between two coarse meshes (h = 0.2, 0.17): with restoration the
    volumes stay exact (measured cumulative defect 5e-14); plain interpolation drifts (measured
    16 % for the worst species after 10). The loop is short: a cycle costs 0.1-0.4 s on 2 ranks,
    so hundreds of them do not belong in the suite (600 ran without running out of MPI
    communicators, see the Motion report)."""
    sizes = [0.2, 0.17]
    remesher = Remesher(lambda d: pentagon(d.comm, sizes[(d.generation + 1) % 2], 6))
    domain = pentagon(comm, sizes[0], 6)
    _, C = _state(domain)
    plain = C.copy()
    volume0 = None
    for _ in range(10):
        previous = domain
        domain, C, report = remesher.remesh(domain, C)
        plain, plain_report = transfer(previous, domain, plain)
        volume0 = report["volume_old"] if volume0 is None else volume0
    assert domain.generation == remesher.count == 10
    drift = np.abs(np.array(report["volume_new"]) / volume0 - 1.0).max()
    plain_drift = np.abs(np.array(plain_report["volume_new"]) / volume0 - 1.0).max()
    assert drift <= 1e-12 and plain_drift > 0.01
