"""The hopper_kinematics scene: ``femseg run`` of a TOML file, units at the scene boundary (mm in,
SI inside), bad input, non-overlapping path labels; the BulkKinematics provider on other domains."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import itertools
from pathlib import Path

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from mpi4py import MPI

from femseg.config import validate
from femseg.domain import rectangle_domain
from femseg.errors import FemsegError
from femseg.kinematics.base import Kinematics
from femseg.kinematics.hopper import BulkKinematics, ParticlePath, solve_bulk_velocity
from femseg.meshes.hopper import HopperGeometry, build_hopper_mesh
from femseg.run import run_scene
from femseg.scenes import hopper_kinematics as scene

DEMO = Path(__file__).resolve().parents[1] / "demos" / "hopper_kinematics.toml"
COARSE = {"mesh": {"h": 10.0}, "sampling": {"path_starts": [20.0, 100.0]},
          "outputs": {"fields": False}}


def _coarse_file(directory: Path, text: str | None = None) -> Path:
    """The demo scene file with a 10 mm mesh and two paths (written by rank 0)."""
    text = DEMO.read_text() if text is None else text
    text = text.replace("h = 2.5 ", "h = 10 ").replace("path_starts = [20, 60, 100, 140, 180]",
                                                        "path_starts = [20, 100]")
    path = directory / "hopper.toml"
    if MPI.COMM_WORLD.rank == 0:
        path.write_text(text)
    MPI.COMM_WORLD.barrier()
    return path


def test_femseg_run_of_the_demo_file(mpi_tmp_path):
    """``femseg run`` runs the scene file; residence times are those of the SI kinematics on the
    same mesh (the mm -> m conversion), close to the demo's (BENCHMARKS: 17.55 s and 5.72 s from
    x = 20 and 100 mm at h = 2.5 mm), and the discharge is exact on every section."""
    comm = MPI.COMM_WORLD
    target, summary = run_scene(_coarse_file(mpi_tmp_path), out=mpi_tmp_path / "run",
                                quiet=True, comm=comm)
    assert summary["status"] == "complete"
    assert summary["section_flux"]["max_relative_error"] < 1e-10
    times = [entry["time_s"] for entry in summary["residence_times"]]
    assert times == pytest.approx([17.55, 5.72], rel=0.01)
    g = HopperGeometry.seed()
    bulk = solve_bulk_velocity(build_hopper_mesh(g, h=0.01, grading_outlet=2.0, comm=comm),
                               q_d=0.04, b=3 * 2.3e-3)
    direct = [bulk.residence_time(x0, g.H * (1 - 1e-6)) for x0 in (0.02, 0.1)]
    assert times == pytest.approx(direct, rel=1e-4)  # RK45 at rtol 1e-7; measured 8e-6
    assert summary["geometry"]["H_c_mm"] == pytest.approx(g.H_c * 1e3, rel=1e-12)
    assert summary["ranges"]["D_m2_s"][0] >= 0.0
    if comm.rank == 0:
        for name in ("fig_G2_profiles.png", "particle_paths.png", "fields/velocity.bp",
                     "fields/bulk.bp", "profiles/z_0.4Hc.csv", "paths/path_1.csv",
                     "paths/residence_times.csv"):
            assert (target.path / name).exists(), name
        profile = np.loadtxt(target.path / "profiles/z_0.8Hc.csv", delimiter=",", skiprows=1)
        assert np.all(profile[:, 2] < 0.0)  # w downward across the section


def test_lengths_are_mm_and_unit_strings_agree():
    """Bare lengths are mm; "0.4 m", "0.04 m^2/s" give the same SI case as 400, 40000."""
    bare = scene.make_case(validate({"geometry": {"W": 400, "W_o": 60, "total_height": 840},
                                     "flow": {"q_d": 40000}}, scene.SCHEMA))
    units = scene.make_case(validate({"geometry": {"W": "0.4 m", "W_o": "6 cm",
                                                   "total_height": "840 mm"},
                                      "flow": {"q_d": "0.04 m^2/s"}}, scene.SCHEMA))
    for case in (bare, units):
        assert case.geometry.W == pytest.approx(0.4)
        assert case.geometry.W_o == pytest.approx(0.06)
        assert case.geometry.H == pytest.approx(0.84)
        assert case.q_d == pytest.approx(0.04)
        assert case.b == pytest.approx(3 * 2.3e-3)
        assert case.h == pytest.approx(2.5e-3)
        assert case.path_starts == pytest.approx((0.02, 0.06, 0.1, 0.14, 0.18))


@pytest.mark.parametrize(("table", "field"), [
    ({"geometry": {"W_o": 400}}, "geometry.W_o"),
    ({"geometry": {"total_height": 300}}, "geometry.total_height"),
    ({"geometry": {"beta": 90}}, "geometry.beta"),
    ({"sampling": {"path_starts": [20, 250]}}, "sampling.path_starts[1]"),
    ({"sampling": {"profile_heights": [0.4, 3.0]}}, "sampling.profile_heights[1]"),
    ({"material": {"b_factor": 5.0}}, "material.b_factor"),
    ({"flow": {"q_d": "4 kg/m^3"}}, "flow.q_d"),
    ({"flow": {"qd": 1.0}}, "flow.qd"),
])
def test_bad_input_names_the_key(table, field):
    with pytest.raises(FemsegError) as err:
        scene.make_case(table)
    assert err.value.field == field


def _boxes_overlap(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def test_path_labels_do_not_overlap():
    """Five paths starting 2 mm apart (labels at the starts would overlap): every path has its
    own label, and no two label boxes intersect, nor a label the axes."""
    g = HopperGeometry.seed()
    z = np.linspace(g.H, 0.0, 50)
    paths = [ParticlePath(t=np.linspace(0.0, 10.0 + k, 50), x=np.full(50, 0.02 + 0.002 * k), z=z)
             for k in range(5)]
    fig = scene.paths_figure(g, paths, x_max=0.5 * g.W, decay_length=0.58)
    renderer = FigureCanvasAgg(fig).get_renderer()
    fig.draw(renderer)
    legend = fig.legends[0]
    texts = legend.get_texts()
    assert [t.get_text() for t in texts] == [
        rf"$x_0 = {20 + 2 * k}$ mm: $T = {10.0 + k:.2f}$ s" for k in range(5)]
    boxes = [t.get_window_extent(renderer) for t in texts]
    assert not any(_boxes_overlap(a, b) for a, b in itertools.combinations(boxes, 2))
    axes_box = fig.axes[0].get_window_extent(renderer)
    assert not _boxes_overlap(legend.get_window_extent(renderer), axes_box)


def test_bulk_kinematics_provider_on_another_moving_domain(comm):
    """On its own mesh the provider hands out the bulk Functions; on another domain update()
    interpolates onto the current node positions (and follows them when the mesh moves)."""
    g = HopperGeometry.seed()
    bulk = solve_bulk_velocity(build_hopper_mesh(g, h=0.02, comm=comm), q_d=0.04, b=6.9e-3)
    kin = BulkKinematics(bulk, d_bar=2.3e-3)
    assert isinstance(kin, Kinematics)
    assert kin.velocity is bulk.velocity and kin.layer_indicator == 0.0
    assert np.all(kin.diffusivity.x.array >= 0.0)
    positive = bulk.shear_rate.x.array > 0
    assert np.allclose(kin.diffusivity.x.array[positive],
                       0.1 * 2.3e-3**2 * bulk.shear_rate.x.array[positive], rtol=1e-14)
    other = rectangle_domain(comm, [[0.02, g.H_c + 0.01], [0.19, g.H - 0.01]], [5, 6])

    def check() -> None:
        V = kin.velocity.function_space
        nodes = V.tabulate_dof_coordinates()[:, :2]
        everywhere = np.concatenate(comm.allgather(nodes))
        offset = sum(comm.allgather(len(nodes))[: comm.rank])
        expected = bulk.evaluate(everywhere)[offset: offset + len(nodes)]
        assert np.allclose(kin.velocity.x.array.reshape(-1, 2), expected, rtol=1e-10,
                           atol=1e-12)

    kin.update(0.0, other)
    assert kin.velocity.function_space.mesh is other.mesh
    check()
    velocity = kin.velocity
    other.mesh.geometry.x[:, :2] += [0.005, 0.005]  # moves (still inside): same Functions
    kin.update(1.0, other)
    assert kin.velocity is velocity
    check()
    assert kin.diffusivity.function_space.mesh is other.mesh
    assert np.all(kin.diffusivity.x.array >= 0.0)


def test_resource_guard_refuses_a_tiny_mesh_before_meshing(mpi_tmp_path):
    """h = 1 um would need ~1e11 dofs: refused naming mesh.h (bad input), nothing written."""
    from femseg.output import OutputDir

    out = OutputDir.create(mpi_tmp_path / "tiny", comm=MPI.COMM_WORLD)
    with pytest.raises(FemsegError) as err:
        scene.run({"mesh": {"h": "1 um"}}, out, comm=MPI.COMM_WORLD, quiet=True)
    assert err.value.field == "mesh.h" and "memory" in str(err.value)
