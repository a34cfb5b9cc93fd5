"""``femseg run`` / ``femseg sweep`` end to end on a tiny chute scene and the lifecycle's toy
scene (1 and 2 ranks): outputs, exit statuses 0 / 2 / 3 / 130, messages printed once."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import json
import os
import subprocess
import sys
from pathlib import Path

import lifecycle_toy  # noqa: F401  (registers the scene kind "toy")
import numpy as np
import pytest
from mpi4py import MPI

from femseg.cli import main

TINY = """\
scene = "chute"
[mixture]
sizes = ["2 mm", "3.2 mm", "5 mm"]
[flow]
q = "3400 mm^2/s"
delta = "2.2 cm"
D = "5.1 mm^2/s"
[profile]
kind = "bagnold"
[domain]
stations = [0.0, 0.5]
[numerics]
n_cells = 24
dx = 0.05
{extra}
"""


def write_scene(directory: Path, name: str, text: str) -> Path:
    """Write a scene file on rank 0; every rank gets its path."""
    path = directory / name
    if MPI.COMM_WORLD.rank == 0:
        path.write_text(text)
    MPI.COMM_WORLD.barrier()
    return path


def cli(capsys, argv):
    """Exit status and rank 0's stdout/stderr; every other rank must have printed nothing."""
    capsys.readouterr()
    status = main(argv)
    out, err = capsys.readouterr()
    world = MPI.COMM_WORLD
    if world.rank != 0:
        assert (out, err) == ("", ""), "printed on a rank other than 0"
    return status, *world.bcast((out, err), root=0)


def snapshot(directory: Path) -> dict[str, tuple[int, int]]:
    """(mtime, size) of every file of a run directory, but its lock."""
    return {str(f.relative_to(directory)): (f.stat().st_mtime_ns, f.stat().st_size)
            for f in sorted(directory.rglob("*")) if f.is_file() and f.name != ".femseg.lock"}


def test_run_writes_all_outputs_and_refuses_to_overwrite(mpi_tmp_path, capsys):
    scene = write_scene(mpi_tmp_path, "tiny.toml", TINY.format(extra=""))
    out = mpi_tmp_path / "run"
    assert cli(capsys, ["run", str(scene), "--out", str(out), "--quiet"])[0] == 0
    for name in ("summary.json", "profiles.csv", "composite.png", "profiles.png", "field.npz"):
        assert (out / name).is_file(), name
    assert (out / "fields.bp").is_dir()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete" and summary["ranks"] == MPI.COMM_WORLD.size
    assert summary["groups"]["Pe"] == pytest.approx(28.877, rel=1e-3)
    assert max(summary["conservation_error"]) < 1e-10
    for key in ("inputs", "dofs", "species", "picard_iterations_total",
                "min_c", "max_c", "sum_c_drift", "wall_time_s"):
        assert key in summary, key
    assert summary["inputs"]["flow"]["delta"] == pytest.approx(22.0)  # "2.2 cm" -> mm
    table = np.loadtxt(out / "profiles.csv", delimiter=",", skiprows=1)
    assert table.shape == (2 * 25, 5)
    assert np.allclose(table[:, 2:].sum(axis=1), 1.0, atol=1e-8)

    status, _, err = cli(capsys, ["run", str(scene), "--out", str(out), "--quiet"])
    assert status == 2 and err.count("femseg: error: out") == 1
    assert cli(capsys, ["run", str(scene), "--out", str(out), "--quiet", "--overwrite"])[0] == 0
    MPI.COMM_WORLD.barrier()
    before, summary = snapshot(out), (out / "summary.json").read_text()
    MPI.COMM_WORLD.barrier()
    status, stdout, _ = cli(capsys, ["run", str(scene), "--out", str(out), "--resume"])
    MPI.COMM_WORLD.barrier()
    # resuming a complete run recomputes nothing: every file untouched, same summary
    assert status == 0 and "complete" in stdout
    assert snapshot(out) == before and (out / "summary.json").read_text() == summary


@pytest.mark.parametrize("extra, field", [
    ("bogus = 3", "numerics.bogus"),
    ("[outputs]\nfigures = 1", "outputs.figures"),
    ("nx = 1", "numerics.nx"),
    ("scheme = 'rk4'", "numerics.scheme"),
])
def test_bad_scene_exits_2_naming_the_key(mpi_tmp_path, capsys, extra, field):
    scene = write_scene(mpi_tmp_path, "bad.toml", TINY.format(extra=extra))
    code, _, err = cli(capsys, ["run", str(scene), "--out", str(mpi_tmp_path / "bad"),
                                "--quiet"])
    assert code == 2
    assert err.startswith("femseg: error: ") and field in err and err.count("\n") == 1
    assert not (mpi_tmp_path / "bad").exists()  # a rejected input leaves no directory


def test_wrong_unit_and_out_of_range_name_the_key(mpi_tmp_path, capsys):
    text = TINY.format(extra="").replace('delta = "2.2 cm"', 'delta = "22 s"')
    scene = write_scene(mpi_tmp_path, "unit.toml", text)
    code, _, err = cli(capsys, ["run", str(scene), "--out", str(mpi_tmp_path / "u"), "--quiet"])
    assert code == 2 and "flow.delta" in err
    text = TINY.format(extra="").replace("n_cells = 24", "n_cells = 8")
    scene = write_scene(mpi_tmp_path, "coarse.toml", text)
    code, _, err = cli(capsys, ["run", str(scene), "--out", str(mpi_tmp_path / "c"), "--quiet"])
    assert code == 3 and "numerics.n_cells" in err and ">= 17 cells" in err  # measured, issue 13
    scene = write_scene(mpi_tmp_path, "kind.toml", 'scene = "volcano"\n')
    code, _, err = cli(capsys, ["run", str(scene), "--out", str(mpi_tmp_path / "k"), "--quiet"])
    assert code == 2 and "unknown scene kind 'volcano'" in err and "chute, heap" in err


@pytest.mark.parametrize(("setting", "field"), [
    ("n_cells = 1000000000", "numerics.n_cells"),  # issue 14: killed by the kernel at 22 GB
    ('path = "2d"\nnx = 100000\nnz = 100000', "numerics.nx"),
])
def test_a_chute_too_big_for_the_machine_is_refused_before_allocating(mpi_tmp_path, capsys,
                                                                       setting, field):
    text = TINY.format(extra="").replace("n_cells = 24", setting)
    scene = write_scene(mpi_tmp_path, "huge.toml", text)
    code, _, err = cli(capsys, ["run", str(scene), "--out", str(mpi_tmp_path / "h"), "--quiet"])
    assert code == 2 and f"femseg: error: {field}: the run would need about" in err
    assert "this machine has" in err and not (mpi_tmp_path / "h").exists()


@pytest.mark.parametrize(("fault", "status", "words"), [
    ("[model]\nc_max = 1.73\nc_min = -0.12\n", 3, "bounds: c in [-0.12, 1.73]"),
    ("[model]\ndrift = 0.75\n", 3, "sum_c"),
    ('[fault]\nat = "step"\n', 3, "Permission denied"),
    ('[fault]\nat = "step"\nkind = "interrupt"\n', 130, "--resume"),
    ('[fault]\nat = "setup"\nkind = "femseg"\n', 2, "model.steps: the toy rejects"),
    ("", 0, ""),
])
def test_exit_status_of_each_ending(mpi_tmp_path, capsys, fault, status, words):
    scene = write_scene(mpi_tmp_path, "toy.toml", 'scene = "toy"\n' + fault)
    out = mpi_tmp_path / "toy"
    code, stdout, err = cli(capsys, ["run", str(scene), "--out", str(out), "--quiet"])
    assert code == status, err
    assert words in err and err.count("femseg: ") == (status != 0)
    if status == 130:
        assert f"femseg run {scene} --out {out} --resume" in err
    if status == 2:
        assert not out.exists()
    else:
        expected = {0: "complete", 3: "failed", 130: "interrupted"}[status]
        assert json.loads((out / "summary.json").read_text())["status"] == expected


def test_sweep_runs_every_case(mpi_tmp_path, capsys):
    text = TINY.format(extra="") + '[sweep]\n"flow.Pe" = [10.0, 20.0]\n"profile.kind" = ' \
        '["linear", "bagnold"]\n'
    scene = write_scene(mpi_tmp_path, "sweep.toml", text)
    out = mpi_tmp_path / "sweep"
    assert cli(capsys, ["sweep", str(scene), "--out", str(out), "--quiet"])[0] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_cases"] == 4 and summary["status"] == "complete"
    pes = [c["summary"]["groups"]["Pe"] for c in summary["cases"]]
    assert pes == [10.0, 10.0, 20.0, 20.0]
    assert all(c["status"] == "complete" for c in summary["cases"])
    assert (out / "sweep.png").is_file() and (out / "case_003" / "field.npz").is_file()


def test_sweep_names_the_bad_swept_value(mpi_tmp_path, capsys):
    text = TINY.format(extra="") + '[sweep]\n"numerics.n_cells" = [24, 1]\n'
    scene = write_scene(mpi_tmp_path, "bad_sweep.toml", text)
    code, _, err = cli(capsys, ["sweep", str(scene), "--out", str(mpi_tmp_path / "bs"),
                                "--quiet"])
    assert code == 2 and "sweep.numerics.n_cells" in err
    assert not (mpi_tmp_path / "bs").exists()


def test_sweep_with_a_failing_case_fails(mpi_tmp_path, capsys):
    """A case that fails its checks is recorded; the sweep completes the others and exits 3."""
    scene = write_scene(mpi_tmp_path, "toy_sweep.toml",
                        'scene = "toy"\n[sweep]\n"model.c_max" = [1.0, 1.5, 1.0]\n')
    out = mpi_tmp_path / "ts"
    code, _, err = cli(capsys, ["sweep", str(scene), "--out", str(out), "--quiet"])
    assert code == 3 and "cases" in err and "[1]" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["failed_checks"] == ["cases"]
    assert [c["status"] for c in summary["cases"]] == ["complete", "failed", "complete"]
    assert summary["cases"][1]["summary"]["failed_checks"] == ["bounds"]


@pytest.mark.skip_in_parallel(reason="spawns mpirun -n 2 itself")
def test_mpirun_two_ranks(tmp_path):
    scene = tmp_path / "tiny.toml"
    scene.write_text(TINY.format(extra=""))
    out = tmp_path / "mpi"
    mpirun = Path(sys.executable).parent / "mpirun"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PMI", "MPI", "HYDRA"))}
    proc = subprocess.run([str(mpirun), "-n", "2", sys.executable, "-m", "femseg", "run",
                           str(scene), "--out", str(out)], capture_output=True, text=True,
                          timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "outputs in" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ranks"] == 2 and summary["status"] == "complete"
    assert (out / "fields.bp").is_dir()


def test_a_heap_too_coarse_for_its_peclet_number_fails_naming_the_cells(mpi_tmp_path, capsys):
    """Issue 14's "mesh too coarse for the Peclet number": an honest failed run (exit 3) that
    names numerics.n_z and the cells needed, its summary kept (the bounds are measured)."""
    demo = Path(__file__).resolve().parent.parent / "demos" / "heap_uniform.toml"
    text = demo.read_text().replace("n_z = 200 ", "n_z = 4 ")
    assert "n_z = 4 " in text
    scene = write_scene(mpi_tmp_path, "coarse_heap.toml", text)
    out = mpi_tmp_path / "coarse_heap"
    code, _, err = cli(capsys, ["run", str(scene), "--out", str(out), "--quiet"])
    assert code == 3 and "numerics.n_z" in err and "cells across the layer" in err, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and "numerics.n_z" in summary["error"]
