"""Run directory, atomic writers, summary, VTX field output, plot helpers and progress bar."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import io
import json
import math
import os
import stat
import subprocess
import sys

import numpy as np
import pytest
from mpi4py import MPI

from dolfinx import fem, mesh
from femseg.errors import FemsegError
from femseg.output import (
    FILE_MODE, FieldWriter, OutputDir, Summary, new_figure, plot_field, rgb_composite, run_state,
)
from femseg.progress import Progress


def make_run(path, comm, **kwargs):
    return OutputDir.create(path / "run", comm=comm, **kwargs)


def test_create_refuses_existing_directory(mpi_tmp_path, comm):
    out = make_run(mpi_tmp_path, comm)
    assert out.path.is_dir()
    out.write_text("notes.txt", "first run\n")
    comm.barrier()
    with pytest.raises(FemsegError, match="--overwrite") as info:
        make_run(mpi_tmp_path, comm)
    assert info.value.field == "out"
    # not a femseg directory: even --overwrite refuses to delete it
    mine = mpi_tmp_path / "mine"
    if comm.rank == 0:
        mine.mkdir()
        (mine / "thesis.tex").write_text("x")
    comm.barrier()
    with pytest.raises(FemsegError, match="not a femseg output directory"):
        OutputDir.create(mine, overwrite=True, comm=comm)
    assert (mine / "thesis.tex").is_file()


def test_overwrite_refuses_another_producers_output(mpi_tmp_path, comm):
    out = make_run(mpi_tmp_path, comm, producer="femseg run")
    Summary(out).complete()
    out.release()
    with pytest.raises(FemsegError, match="holds the output of 'femseg run'"):
        make_run(mpi_tmp_path, comm, overwrite=True, producer="chute_fig24.py")
    assert (out.path / "summary.json").is_file()
    comm.barrier()  # every rank looked before rank 0 replaces the directory
    make_run(mpi_tmp_path, comm, overwrite=True, producer="femseg run")


def test_lock_refuses_a_second_process(mpi_tmp_path, comm):
    """Another process holding the directory: create, --overwrite and open are all refused."""
    target = mpi_tmp_path / "held"
    holder = None
    if comm.rank == 0:
        script = ("import sys, time; from mpi4py import MPI; from femseg.output import OutputDir;"
                  "OutputDir.create(sys.argv[1], comm=MPI.COMM_SELF); print('held', flush=True);"
                  "time.sleep(60)")
        env = {k: v for k, v in os.environ.items() if not k.startswith(("PMI", "MPI", "HYDRA"))}
        holder = subprocess.Popen([sys.executable, "-c", script, str(target)], env=env,
                                  stdout=subprocess.PIPE, text=True)
        assert holder.stdout.readline().strip() == "held"
    comm.barrier()
    try:
        for attempt in (dict(), dict(overwrite=True)):
            with pytest.raises(FemsegError, match=r"being written by .*\(pid \d+"):
                OutputDir.create(target, comm=comm, **attempt)
        with pytest.raises(FemsegError, match="being written by"):
            OutputDir.open(target, comm=comm)
        assert run_state(target)["live"]
    finally:
        if holder is not None:
            holder.kill()
            holder.wait()
    comm.barrier()
    OutputDir.create(target, overwrite=True, comm=comm)  # the lock died with its process


def test_files_are_readable_by_others(mpi_tmp_path, comm):
    out = make_run(mpi_tmp_path, comm)
    out.write_text("a.txt", "x")
    out.write_npz("b.npz", x=np.arange(3))
    Summary(out)
    comm.barrier()
    for name in ("a.txt", "b.npz", "summary.json"):
        mode = stat.S_IMODE((out.path / name).stat().st_mode)
        assert mode == FILE_MODE and mode & 0o004, (name, oct(mode))


def test_discard_if_unused(mpi_tmp_path, comm):
    out = make_run(mpi_tmp_path, comm)
    assert out.discard_if_unused() and not out.path.exists()
    comm.barrier()  # every rank looked before rank 0 makes the directory again
    out = make_run(mpi_tmp_path, comm)
    out.write_text("x.csv", "a\n")
    assert not out.discard_if_unused() and out.path.is_dir()
    assert not OutputDir(out.path, comm).discard_if_unused()  # not created by this run


def test_overwrite_replaces_earlier_run(mpi_tmp_path, comm):
    out = make_run(mpi_tmp_path, comm)
    Summary(out).complete()
    out.write_text("stale.csv", "a\n")
    comm.barrier()
    again = make_run(mpi_tmp_path, comm, overwrite=True)
    comm.barrier()
    assert again.path == out.path and not (out.path / "stale.csv").exists()


def test_empty_existing_directory_and_file_path(mpi_tmp_path, comm):
    (mpi_tmp_path / "run").mkdir(exist_ok=True)
    make_run(mpi_tmp_path, comm)
    if comm.rank == 0:
        (mpi_tmp_path / "file").write_text("x")
    comm.barrier()
    with pytest.raises(FemsegError, match="not a directory"):
        OutputDir.create(mpi_tmp_path / "file", comm=comm)


def test_json_converts_numpy_and_refuses_nan(mpi_tmp_path, comm):
    out = make_run(mpi_tmp_path, comm)
    obj = {
        "dofs": np.int64(101),
        "c_max": np.float32(0.5),
        "sizes": np.array([1.0, 2.0]),
        "path": out.path,
        "nested": {"ok": (True, None)},
    }
    path = out.write_json("a.json", obj)
    comm.barrier()
    data = json.loads(path.read_text())
    assert data == {
        "dofs": 101,
        "c_max": 0.5,
        "sizes": [1.0, 2.0],
        "path": str(out.path),
        "nested": {"ok": [True, None]},
    }
    with pytest.raises(FemsegError, match=r"conservation\.error\[1\]"):
        out.write_json("a.json", {"conservation": {"error": [0.0, math.nan]}})
    with pytest.raises(FemsegError, match="cannot write"):
        out.write_json("b.json", {"x": object()})
    comm.barrier()
    assert json.loads(path.read_text()) == data  # the earlier file survives a failed write
    assert sorted(p.name for p in out.path.iterdir()) == [".femseg.lock", "a.json"]  # no temp files


def test_csv_round_trip_and_errors(mpi_tmp_path, comm):
    out = make_run(mpi_tmp_path, comm)
    table = np.column_stack([np.linspace(0.0, 1.0, 7), np.linspace(0.0, 1.0, 7) ** 2 / 3.0])
    path = out.write_csv("profiles/x_0.5.csv", ["z", "c_s"], table)
    out.write_csv("rows.csv", ["k", "name"], [(1, "a"), (2, "b")])
    comm.barrier()
    assert path.read_text().splitlines()[0] == "z,c_s"
    np.testing.assert_array_equal(np.loadtxt(path, delimiter=",", skiprows=1), table)
    assert (out.path / "rows.csv").read_text() == "k,name\n1,a\n2,b\n"
    with pytest.raises(FemsegError, match="row 1"):
        out.write_csv("bad.csv", ["a", "b"], [(1, 2), (3,)])
    with pytest.raises(FemsegError, match="non-finite"):
        out.write_csv("bad.csv", ["a"], np.array([[1.0], [np.inf]]))
    with pytest.raises(FemsegError, match="outside"):
        out.write_text("../escape.txt", "x")


def test_save_figure_writes_png(mpi_tmp_path, comm):
    out = make_run(mpi_tmp_path, comm)
    fig = new_figure(figsize=(3, 2))
    ax = fig.subplots()
    x, z = np.linspace(0, 1, 6), np.linspace(0, 1, 4)
    plot_field(ax, x, z, np.outer(z, x), label="c")
    path = out.save_figure("c.png", fig)
    comm.barrier()
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(fig.axes) == 2  # the field and its colorbar


def test_summary_status_lifecycle(mpi_tmp_path, comm):
    out = make_run(mpi_tmp_path, comm)

    def read():
        comm.barrier()
        return json.loads((out.path / "summary.json").read_text())

    summary = Summary(out)
    first = read()
    assert first["status"] == "running" and first["ranks"] == comm.size
    summary.set(dofs=np.int32(42))
    summary["species"] = ["s", "l"]
    summary.flush()
    partial = read()
    assert partial["dofs"] == 42 and partial["status"] == "running"
    assert partial["wall_time_s"] >= first["wall_time_s"]
    with pytest.raises(RuntimeError), summary:
        raise RuntimeError("solver diverged")
    failed = read()
    assert failed["status"] == "failed" and failed["error"] == "solver diverged"
    with Summary(out) as done:
        done.set(iterations=3)
    assert read()["status"] == "complete" and read()["iterations"] == 3


def p1_functions(comm, names):
    msh = mesh.create_unit_square(comm, 6, 6)
    V = fem.functionspace(msh, ("Lagrange", 1))
    functions = [fem.Function(V, name=n) for n in names]
    return msh, functions


def test_field_writer_two_steps(mpi_tmp_path, comm):
    msh, (c_s, c_l) = p1_functions(comm, ["c_s", "c_l"])
    path = mpi_tmp_path / "c.bp"
    for rewrite in (False, True):
        with FieldWriter(comm, path, [c_s, c_l]) as writer:
            for t in (0.0, 0.5):
                c_s.interpolate(lambda x, t=t: 0.5 + t * x[0])
                c_l.x.array[:] = 1.0 - c_s.x.array
                writer.write(t)
                # until closed, only a hidden partial series exists: nothing looks complete
                assert not path.exists() or rewrite
                assert len(list(mpi_tmp_path.glob(".c.*.partial.bp"))) == 1
        comm.barrier()
        assert path.is_dir() and (path / "md.idx").is_file()
        assert sum(f.stat().st_size for f in path.glob("data.*")) > 0
        assert sorted(p.name for p in mpi_tmp_path.iterdir()) == ["c.bp"]


def test_field_writer_refuses_nan_on_any_rank(mpi_tmp_path, comm):
    msh, (c,) = p1_functions(comm, ["c"])
    with FieldWriter(comm, mpi_tmp_path / "nan.bp", [c], moving_mesh=False) as writer:
        writer.write(0.0)
        if comm.rank == comm.size - 1 and c.x.array.size:
            c.x.array[0] = np.nan
        with pytest.raises(FemsegError, match=r"non-finite values in \['c'\] at t=1"):
            writer.write(1.0)


def test_field_writer_checks_inputs(mpi_tmp_path, comm):
    msh, (a, b) = p1_functions(comm, ["a", "a"])
    with pytest.raises(FemsegError, match="repeat"):
        FieldWriter(comm, mpi_tmp_path / "x.bp", [a, b])
    with pytest.raises(FemsegError, match=r"\.bp"):
        FieldWriter(comm, mpi_tmp_path / "x.vtk", [a])
    q = fem.Function(fem.functionspace(msh, ("DG", 0)), name="q")
    with pytest.raises(FemsegError, match="one space"):
        FieldWriter(comm, mpi_tmp_path / "x.bp", [a, q])


@pytest.mark.parametrize(
    ("c", "rgb"),
    [
        ((1, 0, 0), (0, 0, 1)),  # large: blue
        ((0, 1, 0), (1, 0, 0)),  # medium: red
        ((0, 0, 1), (1, 1, 0)),  # small: yellow
        ((0.5, 0.5, 0), (0.5, 0, 0.5)),  # purple
        ((0, 0.5, 0.5), (1, 0.5, 0)),  # orange
        ((1 / 3, 1 / 3, 1 / 3), (2 / 3, 1 / 3, 1 / 3)),  # brown
        ((1.02, -0.01, 0.0), (0, 0, 1)),  # overshoot clipped
    ],
)
def test_rgb_composite_blends(c, rgb):
    out = rgb_composite(*(np.full((2, 3), ci) for ci in c))
    assert out.shape == (2, 3, 3)
    np.testing.assert_allclose(out, np.broadcast_to(rgb, (2, 3, 3)), atol=1e-15)


def test_rgb_composite_bidisperse_and_errors():
    c_s = np.linspace(0.0, 1.0, 5)
    out = rgb_composite(1.0 - c_s, None, c_s)
    np.testing.assert_allclose(out[:, 0], c_s)  # red channel comes from yellow (small) only
    np.testing.assert_allclose(out[:, 2], 1.0 - c_s)
    with pytest.raises(FemsegError, match="shape"):
        rgb_composite(c_s, None, c_s[:3])
    with pytest.raises(FemsegError, match="c_small"):
        rgb_composite(c_s, None, np.full(5, np.nan))


def test_plot_field_rgb_and_shape_check():
    fig = new_figure()
    ax = fig.subplots()
    x, z = np.linspace(0, 1, 4), np.linspace(0, 1, 3)
    plot_field(ax, x, z, rgb_composite(np.ones((3, 4)), None, np.zeros((3, 4))))
    assert len(fig.axes) == 1  # no colorbar for an RGB image
    with pytest.raises(FemsegError, match=r"\(3, 4"):
        plot_field(ax, x, z, np.ones((4, 3)))


def test_progress_draws_on_rank0_only(comm):
    stream = io.StringIO()
    with Progress(4, comm=comm, style="bar", label="run", stream=stream, min_interval=0) as bar:
        for _ in range(4):
            bar.update(its=3)
    text = stream.getvalue()
    if comm.rank == 0:
        assert "\rrun [" in text and "4/4 100% its=3" in text and text.endswith("\n")
        assert "2/4  50%" in text
    else:
        assert text == ""


def test_progress_prints_plain_lines_when_not_a_tty(comm):
    """Under mpirun stderr is a pipe: rank 0 prints lines (first update, every interval, end)."""
    stream = io.StringIO()  # isatty() is False
    with Progress(10, comm=comm, stream=stream, label="heap march", line_interval=0.0) as bar:
        for k in range(10):
            bar.update(x=f"{0.1 * (k + 1):.1f}")
    lines = stream.getvalue().splitlines()
    if comm.rank == 0:
        assert "\r" not in stream.getvalue() and len(lines) == 11
        assert lines[0].startswith("heap march: 1/10 (10%) x=0.1 elapsed 0:00 ETA 0:0")
        assert lines[9].startswith("heap march: 10/10 (100%) x=1.0 elapsed")
        assert lines[10].startswith("heap march: done, 10/10 in 0:00")
    else:
        assert lines == []
    stream = io.StringIO()
    with Progress(10, comm=comm, stream=stream, line_interval=3600) as bar:
        for _ in range(10):
            bar.update()
    assert len(stream.getvalue().splitlines()) == (2 if comm.rank == 0 else 0)  # first, done


def test_progress_quiet_and_heartbeat(comm):
    stream = io.StringIO()
    beats = []
    with Progress(3, comm=comm, enabled=False, stream=stream, heartbeat=beats.append,
                  heartbeat_interval=0.0) as bar:
        bar.update(t="0.1")
        bar.update(2)
    assert stream.getvalue() == "" and bar.count == 3
    assert beats == [{"step": 1, "total": 3, "t": "0.1"}, {"step": 3, "total": 3}]
    with pytest.raises(FemsegError):
        Progress(-1, comm=MPI.COMM_SELF)
