"""``femseg run`` / ``femseg sweep`` end to end on a tiny chute scene (1 and 2 ranks)."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import json
import os
import subprocess
import sys
from pathlib import Path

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


def test_run_writes_all_outputs_and_refuses_to_overwrite(mpi_tmp_path, capsys):
    scene = write_scene(mpi_tmp_path, "tiny.toml", TINY.format(extra=""))
    out = mpi_tmp_path / "run"
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 0
    for name in ("summary.json", "profiles.csv", "composite.png", "profiles.png", "field.npz"):
        assert (out / name).is_file(), name
    assert (out / "fields.bp").is_dir()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete" and summary["ranks"] == MPI.COMM_WORLD.size
    assert summary["groups"]["Pe"] == pytest.approx(28.877, rel=1e-3)
    assert max(summary["conservation_error"]) < 1e-10
    for key in ("inputs", "dofs", "run_time_s", "species", "picard_iterations_total",
                "min_c", "max_c", "sum_c_drift", "wall_time_s"):
        assert key in summary, key
    assert summary["inputs"]["flow"]["delta"] == pytest.approx(22.0)  # "2.2 cm" -> mm
    table = np.loadtxt(out / "profiles.csv", delimiter=",", skiprows=1)
    assert table.shape == (2 * 25, 5)
    assert np.allclose(table[:, 2:].sum(axis=1), 1.0, atol=1e-8)

    capsys.readouterr()
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 2
    assert "femseg: error: out" in capsys.readouterr().err
    assert main(["run", str(scene), "--out", str(out), "--quiet", "--overwrite"]) == 0
    assert main(["run", str(scene), "--out", str(out), "--quiet", "--resume"]) == 0


@pytest.mark.parametrize("extra, field", [
    ("bogus = 3", "numerics.bogus"),
    ("[outputs]\nfigures = 1", "outputs.figures"),
    ("nx = 1", "numerics.nx"),
    ("scheme = 'rk4'", "numerics.scheme"),
])
def test_bad_scene_exits_2_naming_the_key(mpi_tmp_path, capsys, extra, field):
    scene = write_scene(mpi_tmp_path, "bad.toml", TINY.format(extra=extra))
    code = main(["run", str(scene), "--out", str(mpi_tmp_path / "bad"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("femseg: error: ") and field in err


def test_wrong_unit_and_out_of_range_name_the_key(mpi_tmp_path, capsys):
    text = TINY.format(extra="").replace('delta = "2.2 cm"', 'delta = "22 s"')
    scene = write_scene(mpi_tmp_path, "unit.toml", text)
    assert main(["run", str(scene), "--out", str(mpi_tmp_path / "u"), "--quiet"]) == 2
    assert "flow.delta" in capsys.readouterr().err
    text = TINY.format(extra="").replace("n_cells = 24", "n_cells = 8")
    scene = write_scene(mpi_tmp_path, "coarse.toml", text)
    assert main(["run", str(scene), "--out", str(mpi_tmp_path / "c"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "numerics.n_cells" in err and ">= 18 cells" in err
    scene = write_scene(mpi_tmp_path, "kind.toml", 'scene = "volcano"\n')
    assert main(["run", str(scene), "--out", str(mpi_tmp_path / "k"), "--quiet"]) == 2
    assert "scene" in capsys.readouterr().err


def test_sweep_runs_every_case(mpi_tmp_path):
    text = TINY.format(extra="") + '[sweep]\n"flow.Pe" = [10.0, 20.0]\n"profile.kind" = ' \
        '["linear", "bagnold"]\n'
    scene = write_scene(mpi_tmp_path, "sweep.toml", text)
    out = mpi_tmp_path / "sweep"
    assert main(["sweep", str(scene), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_cases"] == 4 and summary["status"] == "complete"
    pes = [c["summary"]["groups"]["Pe"] for c in summary["cases"]]
    assert pes == [10.0, 10.0, 20.0, 20.0]
    assert all(c["status"] == "complete" for c in summary["cases"])
    assert (out / "sweep.png").is_file() and (out / "case_003" / "field.npz").is_file()


def test_sweep_names_the_bad_swept_value(mpi_tmp_path, capsys):
    text = TINY.format(extra="") + '[sweep]\n"numerics.n_cells" = [24, 1]\n'
    scene = write_scene(mpi_tmp_path, "bad_sweep.toml", text)
    assert main(["sweep", str(scene), "--out", str(mpi_tmp_path / "bs"), "--quiet"]) == 2
    assert "sweep.numerics.n_cells" in capsys.readouterr().err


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
