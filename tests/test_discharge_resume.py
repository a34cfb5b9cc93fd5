"""Hopper discharge: 2 ranks = 1 rank, and a killed run resumes across a remesh (small hopper)."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from femseg import timestepping
from femseg.output import OutputDir
from femseg.scenes import hopper
from test_discharge_scene import mini

CONFIG = mini(run={"times": [0.0, 2.4], "checkpoint_every": 10})


@pytest.fixture(scope="module")
def workdir():
    world = MPI.COMM_WORLD
    path = Path(world.bcast(tempfile.mkdtemp(prefix="femseg-") if world.rank == 0 else None))
    yield path
    world.barrier()
    if world.rank == 0:
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def straight(workdir):
    out = OutputDir.create(workdir / "straight", comm=MPI.COMM_WORLD)
    return out.path, hopper.run(CONFIG, out, comm=MPI.COMM_WORLD, quiet=True)


def _final_state(directory: Path) -> np.ndarray:
    with np.load(max((directory / "checkpoint").glob("step_*.npz"))) as data:
        return data["C_old"]


def _profile(directory: Path) -> np.ndarray:
    return np.loadtxt(directory / "profiles" / "width_t2.4.csv", delimiter=",", skiprows=1)


def test_ranks_agree_with_one_rank(workdir, straight):
    """The run on all ranks equals a serial run (COMM_SELF on every rank) to 1e-8."""
    world = MPI.COMM_WORLD
    path, summary = straight
    out = OutputDir.create(workdir / f"serial_{world.rank}", comm=MPI.COMM_SELF)
    serial = hopper.run(CONFIG, out, comm=MPI.COMM_SELF, quiet=True)
    assert serial["solver"]["steps"] == summary["solver"]["steps"]
    assert serial["remesh"]["count"] == summary["remesh"]["count"]
    got, want = (np.asarray(s["discharge"]["a_d_over_a_t"]) for s in (summary, serial))
    assert np.max(np.abs(got - want)) < 1e-8
    got, want = (np.asarray(s["budget"]["in_hopper"]) for s in (summary, serial))
    assert np.max(np.abs(got - want) / want) < 1e-8
    if world.rank == 0:
        assert np.nanmax(np.abs(_profile(path) - _profile(out.path))) < 1e-8


class _Kill(Exception):
    pass


def test_killed_run_resumes_across_a_remesh(workdir, straight, monkeypatch):
    """Killed after its second checkpoint (t = 1 s; remeshes follow), resumed: equal to 1e-10."""
    comm = MPI.COMM_WORLD
    path, summary = straight
    killed = OutputDir.create(workdir / "killed", comm=comm)
    original = timestepping.TimeStepper._checkpoint

    def checkpoint_then_die(self):
        original(self)
        if self.checkpoints_written == 2:
            raise _Kill

    monkeypatch.setattr(timestepping.TimeStepper, "_checkpoint", checkpoint_then_die)
    with pytest.raises(Exception):  # noqa: B017 (the scene lifecycle reports it as a failure)
        hopper.run(CONFIG, killed, comm=comm, quiet=True)
    monkeypatch.undo()
    later = [r["t"] for r in summary["remesh"]["reports"] if r["t"] > 1.0 + 1e-9]
    assert later  # the resumed part rebuilds the mesh (measured: 7 remeshes after t = 1 s)
    resumed = hopper.run(CONFIG, OutputDir(killed.path, comm), comm=comm, quiet=True,
                         resume=True)
    assert resumed["resumed"] and resumed["solver"]["steps"] == summary["solver"]["steps"]
    assert resumed["remesh"]["count"] == summary["remesh"]["count"]
    got, want = (np.asarray(s["discharge"]["a_d_over_a_t"]) for s in (resumed, summary))
    assert np.max(np.abs(got - want)) < 1e-10
    if comm.rank == 0:
        assert np.abs(_final_state(killed.path) - _final_state(path)).max() < 1e-10
        assert np.nanmax(np.abs(_profile(killed.path) - _profile(path))) < 1e-10
