"""Tumbler post-processing and kinematics provider: steady-state measures against closed forms,
one colour scale for every map, rotation wording, mathtext labels, the TumblerFlow provider."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from matplotlib.backends.backend_agg import FigureCanvasAgg
from mpi4py import MPI

from femseg.domain import rectangle_domain
from femseg.errors import FemsegError
from femseg.kinematics.base import Kinematics
from femseg.kinematics.tumbler import TumblerFlow, TumblerKinematics
from femseg.meshes.tumbler import build_tumbler_mesh
from femseg.output import OutputDir
from femseg.scenes import tumbler, tumbler_output
from femseg.scenes.tumbler_output import (
    SteadyState,
    map_figure,
    profile_figure,
    property_label,
    rotation_text,
)

TWO_PI = 2.0 * math.pi


def test_rotation_text():
    assert rotation_text(1.0) == "1 rotation"
    assert rotation_text(0.25) == "1/4 rotation"
    assert rotation_text(0.5) == "1/2 rotation"
    assert rotation_text(2.0) == "2 rotations"
    assert rotation_text(0.3) == "0.3 rotations"
    assert rotation_text(0.0) == "0 rotations"


def _oscillating_field(V, t, *, a0, eps, omega):
    """a(x, t) = a0 + s(x) (1 + eps cos(omega t)), s = x - 0.5 (a pattern that breathes)."""
    x = V.tabulate_dof_coordinates()[:, 0]
    return a0 + (x - 0.5) * (1.0 + eps * math.cos(omega * t))


def test_steady_measures_of_an_oscillating_pattern(comm):
    """Rotation average, its change and the RMS oscillation against the closed forms.

    For a = a0 + s (1 + eps cos(omega t)) the rotation average over [2 pi (k-1), 2 pi k] is
    s (1 + eps m_k), m_k the mean of cos over the rotation; the change of the average is
    eps |m_k - m_(k-1)| / (1 + eps m_k); the RMS oscillation eps sqrt(<cos^2>_k - m_k^2) /
    (1 + eps m_k); the snapshot change eps |cos(omega 2 pi k) - cos(omega 2 pi (k-1))| /
    (1 + eps cos(omega 2 pi k)). omega = 2 pi / 3.3 (a streamline period, not the rotation's).
    """
    V = fem.functionspace(rectangle_domain(comm, [[0, 0], [1, 1]], [8, 8]).mesh, ("Lagrange", 1))
    a0, eps, omega = 1.0, 0.2, TWO_PI / 3.3
    steps = 2000
    monitor = SteadyState(V, a0=a0, measure="mean", tol=0.05, t=0.0,
                          values=_oscillating_field(V, 0.0, a0=a0, eps=eps, omega=omega))
    entries = []
    for k in (1, 2, 3):
        for j in range(1, steps + 1):
            t = TWO_PI * (k - 1 + j / steps)
            monitor.step(t, _oscillating_field(V, t, a0=a0, eps=eps, omega=omega))
        entries.append(monitor.end_rotation(float(k), _oscillating_field(
            V, TWO_PI * k, a0=a0, eps=eps, omega=omega)))

    def moments(k):
        lo, hi = TWO_PI * (k - 1), TWO_PI * k
        m1 = (math.sin(omega * hi) - math.sin(omega * lo)) / (omega * TWO_PI)
        m2 = 0.5 + (math.sin(2 * omega * hi) - math.sin(2 * omega * lo)) / (4 * omega * TWO_PI)
        return m1, m2

    for k, entry in zip((1, 2, 3), entries, strict=True):
        m1, m2 = moments(k)
        assert entry["oscillation"] == pytest.approx(
            eps * math.sqrt(m2 - m1**2) / (1 + eps * m1), rel=1e-5)
        if k > 1:
            m0, _ = moments(k - 1)
            assert entry["change"] == pytest.approx(eps * abs(m1 - m0) / (1 + eps * m1),
                                                    rel=1e-5)
            c1, c0 = math.cos(omega * TWO_PI * k), math.cos(omega * TWO_PI * (k - 1))
            assert entry["snapshot"] == pytest.approx(eps * abs(c1 - c0) / (1 + eps * c1),
                                                      rel=1e-9)
    assert entries[0]["change"] == pytest.approx(1.0)  # d_0 = 0: the first rotation is never steady
    steady = [k for k, e in zip((1, 2, 3), entries, strict=True) if e["change"] < 0.05]
    assert monitor.steady_rotation == (float(steady[0]) if steady else None)


def test_steady_state_accumulators_survive_a_checkpoint(comm):
    """Restoring arrays + meta mid-rotation gives the same measures as an uninterrupted run."""
    V = fem.functionspace(rectangle_domain(comm, [[0, 0], [1, 1]], [4, 4]).mesh, ("Lagrange", 1))
    field = lambda t: _oscillating_field(V, t, a0=0.5, eps=0.3, omega=1.7)  # noqa: E731
    ts = np.linspace(0.0, 2 * TWO_PI, 401)[1:]

    def run(split):
        m = SteadyState(V, a0=0.5, measure="snapshot", tol=1e-3, t=0.0, values=field(0.0))
        for t in ts:
            if split is not None and t == ts[split]:
                arrays, meta = m.arrays(), m.meta()
                m = SteadyState(V, a0=0.5, measure="snapshot", tol=1e-3, t=0.0,
                                values=field(0.0))
                m.restore({k: v.copy() for k, v in arrays.items()}, meta, t=ts[split - 1],
                          values=field(ts[split - 1]))
            m.step(t, field(t))
            if abs(t / TWO_PI - round(t / TWO_PI)) < 1e-12:
                m.end_rotation(round(t / TWO_PI), field(t))
        return m.rotations

    assert run(None) == run(300)


def _tagged_limits(fig):
    """Colour limits of the colour-mapped artists of every panel (colorbars excluded)."""
    return [artist.get_clim() for ax in fig.axes if ax.get_label() != "<colorbar>"
            for artist in ax.collections if artist.get_array() is not None]


def test_maps_share_one_colour_scale():
    """Panels with different ranges are drawn with the given limits, one colorbar for all."""
    domain = build_tumbler_mesh(eps=0.15, h_bed=0.1, h_layer=0.05, comm=MPI.COMM_SELF)
    V = fem.functionspace(domain.mesh, ("Lagrange", 1))
    xz = V.tabulate_dof_coordinates()[:, :2]
    panels = [("a", np.full(len(xz), 1.0)), ("b", 0.9 + 0.2 * xz[:, 0]),
              ("c", 0.6 + 0.8 * np.abs(xz[:, 1]))]
    fig = map_figure(xz, panels, eps=0.15, limits=(0.5, 1.5), label=property_label("size"))
    limits = _tagged_limits(fig)
    assert len(limits) == 3 and all(lim == (0.5, 1.5) for lim in limits)
    assert sum(1 for ax in fig.axes if ax.get_label() == "<colorbar>") == 1
    FigureCanvasAgg(fig).draw()  # the mathtext labels parse
    assert [ax.get_title() for ax in fig.axes[:3]] == ["a", "b", "c"]


def test_scene_draws_every_map_with_the_mixture_range(mpi_tmp_path, monkeypatch):
    """Every map the scene writes (per rotation, all panels, final) uses [min a~, max a~]."""
    seen = []
    original = tumbler.map_figure

    def spy(xz, panels, **kwargs):
        seen.append((kwargs["limits"], [title for title, _ in panels]))
        return original(xz, panels, **kwargs)

    monkeypatch.setattr(tumbler, "map_figure", spy)
    config = {"mixture": {"distribution": "discrete", "values": [0.5, 1.0]},
              "diffusion": {"D": 10.0},  # keeps c within bounds on this coarse mesh
              "numerics": {"h_layer": 0.05, "h_bed": 0.1, "dt": 0.05},
              "run": {"rotations": [0.0, 0.25, 1.0], "until_steady": False, "line_points": 11},
              "outputs": {"fields": False, "profiles": False}}
    out = OutputDir.create(mpi_tmp_path / "maps", comm=MPI.COMM_WORLD)
    summary = tumbler.run(config, out, comm=MPI.COMM_WORLD, quiet=True)
    assert summary["status"] == "complete"
    if MPI.COMM_WORLD.rank == 0:
        assert len(seen) == 5  # three rotations, maps.png, maps/final.png
        assert all(limits == (0.5, 1.0) for limits, _ in seen)
        titles = [t for _, ts in seen for t in ts]
        assert r"$\langle \tilde{a} \rangle$ after 1/4 rotation" in titles
        assert r"$\langle \tilde{a} \rangle$ after 1 rotation" in titles
        assert not any("<a~>" in t or "rotations" in t and t.startswith("1 ") for t in titles)
        for name in ("maps.png", "maps/final.png", "maps/rot_0.25.png", "profiles.png",
                     "steady.png"):
            assert (out.path / name).stat().st_size > 0


def test_profile_figure_labels():
    fig = profile_figure({0.25: (np.linspace(0, 1, 5), np.ones(5)),
                          1.0: (np.linspace(0, 1, 5), np.ones(5))},
                         r_layer=0.2, data=[], label=property_label("density"))
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels == ["1/4 rotation", "1 rotation", "layer bottom"]
    assert fig.axes[0].get_ylabel() == r"$\langle \tilde{\rho} \rangle$"
    FigureCanvasAgg(fig).draw()


def test_tumbler_flow_is_a_kinematics_provider(comm):
    """The provider satisfies the protocol, puts D~ and chi on the layer only, rebuilds on a new
    domain and refuses a domain built for another eps."""
    kin = TumblerKinematics(eps=0.15)
    domain = build_tumbler_mesh(eps=0.15, h_bed=0.1, h_layer=0.05, comm=comm)
    flow = TumblerFlow(domain, kinematics=kin, diffusivity=0.003)
    assert isinstance(flow, Kinematics)
    layer_area = comm.allreduce(fem.assemble_scalar(fem.form(flow.layer_indicator * ufl.dx)),
                                op=MPI.SUM)
    d_area = comm.allreduce(fem.assemble_scalar(fem.form(flow.diffusivity * ufl.dx)),
                            op=MPI.SUM)
    assert layer_area == pytest.approx(math.pi * 0.15 / 2, rel=0.02)
    assert d_area == pytest.approx(0.003 * layer_area, rel=1e-12)
    # the bed rotates as a solid body: u = (z, -x), exact for the quadratic bed psi in P2 away
    # from the wall (psi = 0 on the wall chords, the circle's psi is not) and from the layer
    # bottom (its chord midpoints take the layer branch)
    x = ufl.SpatialCoordinate(domain.mesh)
    inner = domain.indicator("bed")
    nodes = domain.mesh.geometry.x[domain.mesh.geometry.dofmaps[0]]
    far = (np.hypot(nodes[:, :, 0], nodes[:, :, 1]).max(axis=1) < 0.85) & (
        nodes[:, :, 1].max(axis=1) < -0.3)
    inner.x.array[inner.function_space.dofmap.list[~far, 0]] = 0.0
    err = ufl.as_vector((x[1], -x[0])) - flow.velocity
    dx = ufl.dx(metadata={"quadrature_degree": 4})
    assert comm.allreduce(fem.assemble_scalar(fem.form(inner * ufl.dot(err, err) * dx)),
                          op=MPI.SUM) < 1e-24
    assert comm.allreduce(fem.assemble_scalar(fem.form(inner * dx)), op=MPI.SUM) > 0.4
    other = build_tumbler_mesh(eps=0.15, h_bed=0.08, h_layer=0.05, comm=comm)
    psi_before = flow.psi
    flow.update(1.0, other)
    assert flow.psi is not psi_before and flow.psi.function_space.mesh is other.mesh
    with pytest.raises(FemsegError, match="eps"):
        TumblerFlow(build_tumbler_mesh(eps=0.2, h_bed=0.1, h_layer=0.05, comm=comm),
                    kinematics=kin, diffusivity=0.003)


def test_module_names_its_measures():
    assert set(tumbler_output.STEADY_MEASURES) == {"mean", "snapshot"}
