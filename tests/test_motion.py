"""MeshMotion: exact affine motions, sliding on inclined walls, fixed/prescribed nodes, quality."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx.mesh import CellType
from motion_meshes import (HEIGHT, LEFT_WALL, RIGHT_WALL, global_max, move, trapezoid,
                           trapezoid_area, two_layers, wall_x)
from mpi4py import MPI

from femseg.domain import rectangle_domain
from femseg.errors import FemsegError
from femseg.motion import (FIXED, INTERIOR, PRESCRIBED, SLIDING, Fixed, MeshMotion, Prescribed,
                           Sliding, quality)
from femseg.remesh import Remesher

HOPPER_WALLS = {"left_wall": LEFT_WALL, "right_wall": RIGHT_WALL}


def _area(domain) -> float:
    return domain.comm.allreduce(fem.assemble_scalar(fem.form(1.0 * ufl.dx(domain=domain.mesh))),
                                 op=MPI.SUM)


def test_scaling_about_the_wall_apex_is_reproduced_with_sliding_walls(comm):
    """A scaling about the point where the 65 deg walls meet keeps both wall lines, so with
    sliding walls and prescribed outlet and top it is the exact harmonic extension."""
    d = trapezoid(comm)
    motion = MeshMotion(d, {**HOPPER_WALLS, "outlet": Prescribed(), "top": Prescribed()})
    apex = LEFT_WALL.intersection(RIGHT_WALL)
    assert apex[1] < 0.0
    x0 = motion.positions()
    new = motion.solve(lambda x: apex[:, None] + 0.8 * (x - apex[:, None]))
    assert global_max(comm, new - (apex + 0.8 * (x0 - apex))) < 1e-13
    kinds = motion.node_kinds()
    sliding = kinds == SLIDING
    assert comm.allreduce(int(np.count_nonzero(sliding)), op=MPI.SUM) > 4
    assert global_max(comm, new[sliding] - x0[sliding]) > 0.05  # they did slide
    assert motion.last_quality["min_area_ratio"] == pytest.approx(0.64, rel=1e-12)


def test_affine_map_of_the_whole_boundary_is_reproduced(comm):
    d = trapezoid(comm)
    A, b = np.array([[1.1, 0.3], [-0.2, 0.7]]), np.array([0.05, -0.1])
    motion = MeshMotion(d, {n: Prescribed() for n in ("outlet", "right_wall", "top",
                                                        "left_wall")})
    x0 = motion.positions()
    new = motion.solve(lambda x: A @ x + b[:, None])
    interior = motion.node_kinds() == INTERIOR
    assert comm.allreduce(int(np.count_nonzero(interior)), op=MPI.SUM) > 20
    assert global_max(comm, new - (x0 @ A.T + b)) < 1e-13


def _lowered(motion: MeshMotion, top: float):
    """The top moved down to height ``top``, its ends on the walls, its node spacing kept."""
    comm = motion.domain.comm
    left, right = wall_x(LEFT_WALL, top), wall_x(RIGHT_WALL, top)
    span = motion.positions()[motion.prescribed_nodes, 0]
    lo = comm.allreduce(float(span.min(initial=np.inf)), op=MPI.MIN)
    hi = comm.allreduce(float(span.max(initial=-np.inf)), op=MPI.MAX)

    def fn(x: np.ndarray) -> np.ndarray:
        s = (x[0] - lo) / (hi - lo)
        return np.vstack([left + s * (right - left), np.full(x.shape[1], top)])

    return fn


def test_sliding_nodes_stay_on_65_degree_walls_while_the_top_moves_down(comm):
    d = trapezoid(comm)
    motion = MeshMotion(d, {**HOPPER_WALLS, "outlet": Fixed(), "top": Prescribed()})
    kinds = motion.node_kinds()
    x_start = motion.positions()
    outlet = np.isin(np.arange(kinds.size), motion.nodes("outlet"))
    assert np.all(kinds[outlet] == FIXED)  # the outlet corners are fixed (Fixed > Sliding)
    top = HEIGHT
    for _ in range(4):
        top -= 0.06
        x = motion.positions()
        new = motion.solve(_lowered(motion, top))
        for name, wall in HOPPER_WALLS.items():
            assert global_max(comm, wall.distance(new[motion.nodes(name)])) < 1e-15
        assert np.array_equal(new[outlet], x[outlet])  # fixed: bitwise unchanged
        move(d, new)
    moved = motion.positions() - x_start
    tangential = np.abs(moved[kinds == SLIDING] @ LEFT_WALL.tangent)
    assert global_max(comm, tangential) > 0.1  # wall nodes slid along the walls
    # the mesh fills the exact cut trapezoid: the walls are straight and the outlet in place
    assert _area(d) == pytest.approx(trapezoid_area(top), rel=1e-13)
    q = quality(d)
    assert not q["inverted"] and 0.3 < q["min_area_ratio"] < 0.9


@pytest.mark.parametrize("cell", [CellType.triangle, CellType.quadrilateral])
def test_a_node_on_two_walls_is_fixed_and_affine_sliding_is_exact(comm, cell):
    d = rectangle_domain(comm, [[0.0, 0.0], [2.0, 1.0]], [8, 4], cell_type=cell)
    kinds = {"bottom": Sliding((0.0, 0.0), (1.0, 0.0)), "left": Sliding((0.0, 0.0), (0.0, 1.0)),
             "right": Sliding((2.0, 1.0), (0.0, -1.0)), "top": Prescribed()}
    motion = MeshMotion(d, kinds)
    x0 = motion.positions()
    codes = motion.node_kinds()
    corner = np.flatnonzero((np.abs(x0[:, 1]) < 1e-12) & ((np.abs(x0[:, 0]) < 1e-12)
                                                         | (np.abs(x0[:, 0] - 2.0) < 1e-12)))
    assert comm.allreduce(corner.size, op=MPI.SUM) >= 2
    assert np.all(codes[corner] == FIXED)
    assert np.all(codes[np.abs(x0[:, 1] - 1.0) < 1e-12] == PRESCRIBED)
    new = motion.solve(lambda x: np.vstack([x[0], 0.7 * x[1]]))
    assert global_max(comm, new - x0 * [1.0, 0.7]) < 1e-14
    q = motion.last_quality
    assert q["min_area_ratio"] == pytest.approx(0.7, rel=1e-12)
    if cell == CellType.quadrilateral:  # rectangles 0.25 x 0.175: right angles, aspect 0.25/0.175
        assert q["min_angle_deg"] == pytest.approx(90.0, rel=1e-12)
        assert q["max_aspect"] == pytest.approx(0.25 / 0.175, rel=1e-12)


def _nearest_node(comm, x, point) -> np.ndarray:
    dist = np.linalg.norm(x - point, axis=1)
    best = comm.allreduce(float(dist.min(initial=np.inf)), op=MPI.MIN)
    return np.flatnonzero(dist == best)


def test_prescribed_interface_and_node_set_take_their_positions(comm):
    d = two_layers(comm)
    x0 = d.mesh.geometry.x[:, :2].copy()
    probe = _nearest_node(comm, x0, [0.5, 0.3])
    motion = MeshMotion(d, {"outer": Fixed(), "layer_bottom": Prescribed(),
                            "probe": Prescribed()}, nodes={"probe": probe})
    assert "layer_bottom" in d.interfaces

    def wave(x):
        return np.vstack([x[0], x[1] + 0.05 * np.sin(math.pi * x[0])])

    iface = motion.nodes("layer_bottom")
    assert comm.allreduce(iface.size, op=MPI.SUM) > 8
    shift = np.tile([0.02, -0.01], (motion.nodes("probe").size, 1))
    new = motion.solve({"layer_bottom": wave, "probe": x0[motion.nodes("probe")] + shift})
    assert np.array_equal(new[iface], wave(x0[iface].T).T)
    assert np.array_equal(new[motion.nodes("probe")], x0[motion.nodes("probe")] + shift)
    outer = motion.nodes("outer")
    outer = outer[~np.isin(outer, iface)]  # the interface ends (on the sides) are prescribed
    assert np.array_equal(new[outer], x0[outer])
    interior = motion.node_kinds() == INTERIOR
    assert global_max(comm, new[interior] - x0[interior]) > 0.01  # the harmonic extension moved
    assert not motion.last_quality["inverted"]
    with pytest.raises(FemsegError, match="prescribed groups"):
        motion.solve({"layer_bottom": wave})


def test_ghost_nodes_take_their_owners_positions(comm):
    d = trapezoid(comm)
    motion = MeshMotion(d, {**HOPPER_WALLS, "outlet": Fixed(), "top": Prescribed()})
    new = motion.solve(_lowered(motion, 0.7 * HEIGHT))
    imap = d.mesh.geometry.index_map()
    glob = imap.local_to_global(np.arange(new.shape[0], dtype=np.int32))
    pairs = comm.gather((glob, new), root=0)
    if comm.rank == 0:
        seen: dict[int, np.ndarray] = {}
        for g, p in pairs:
            for k, node in enumerate(g):
                if node in seen:
                    assert np.array_equal(seen[node], p[k])
                seen[int(node)] = p[k]
        assert len(seen) == imap.size_global


def test_quality_detects_a_squashed_mesh_and_the_remesher_asks_for_a_new_one(comm):
    d = rectangle_domain(comm, [[0.0, 0.0], [1.0, 1.0]], [8, 8])
    remesher = Remesher(lambda dom: dom, min_angle_deg=15.0, min_area_ratio=0.3)
    q0 = quality(d)
    assert q0["min_angle_deg"] == pytest.approx(45.0, rel=1e-12)
    assert q0["max_aspect"] == pytest.approx(math.sqrt(3.0), rel=1e-12)
    assert q0["min_area_ratio"] == pytest.approx(1.0, rel=1e-14) and not q0["inverted"]
    assert not remesher.needed(d)
    move(d, d.mesh.geometry.x[:, :2] * [1.0, 0.05])
    q = quality(d)
    assert q["min_angle_deg"] == pytest.approx(math.degrees(math.atan(0.05)), rel=1e-10)
    assert q["min_area_ratio"] == pytest.approx(0.05, rel=1e-12)
    assert q["max_aspect"] == pytest.approx(math.sqrt(3.0) / 4.0 * 1.0025 / 0.025, rel=1e-12)
    assert not q["inverted"]
    assert remesher.check(d)["reasons"] == ["min_angle_deg", "min_area_ratio"]
    move(d, d.mesh.geometry.x[:, :2] * [1.0, -1.0])  # mirrored: every cell inverted
    q = quality(d)
    assert q["inverted"] and q["inverted_cells"] == q["cells"] == 128


def test_a_motion_that_inverts_cells_raises(comm):
    d = rectangle_domain(comm, [[0.0, 0.0], [1.0, 1.0]], [6, 6])
    sides = {"left": Sliding((0.0, 0.0), (0.0, 1.0)), "right": Sliding((1.0, 0.0), (0.0, 1.0))}
    motion = MeshMotion(d, {**sides, "top": Prescribed()})  # the bottom is fixed (unnamed)
    motion.solve(lambda x: x - [[0.0], [0.5]])  # half the height: fine
    with pytest.raises(FemsegError, match="invert") as err:
        motion.solve(lambda x: x - [[0.0], [1.5]])  # the top below the bottom
    assert err.value.field == "mesh" and "remesh" in err.value.allowed


def test_bad_input_names_the_field(comm):
    d = trapezoid(comm)
    with pytest.raises(FemsegError, match="unknown part 'wall'"):
        MeshMotion(d, {"wall": Fixed()})
    with pytest.raises(FemsegError, match="motion.left_wall.*off the line"):
        MeshMotion(d, {"left_wall": RIGHT_WALL})
    with pytest.raises(FemsegError, match="motion.sliding"):
        Sliding((0.0, 0.0), (0.0, 0.0))
    motion = MeshMotion(d, {**HOPPER_WALLS, "top": Prescribed()})
    with pytest.raises(FemsegError, match="off the wall"):
        motion.solve(lambda x: x - [[0.0], [0.1]])  # the top corners leave the inclined walls
    with pytest.raises(FemsegError, match="no positions"):
        motion.solve()
