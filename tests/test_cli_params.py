"""``femseg params``: JSON output against the fig. 2.4 caption, and error handling (exit 2).

Output and messages come from rank 0 alone: on other ranks nothing is printed.
"""

import json
import subprocess
import sys

import numpy as np
import pytest
from mpi4py import MPI

from femseg.cli import main

FIG_2_4 = ["params", "--sizes", "2,3.2,5", "--q", "3400", "--delta", "22", "--D", "5.1"]


def run(capsys, argv):
    """Exit status and rank 0's stdout/stderr (other ranks must print nothing)."""
    status = main(argv)
    out, err = capsys.readouterr()
    world = MPI.COMM_WORLD
    if world.rank != 0:
        assert (out, err) == ("", ""), "printed on a rank other than 0"
    out, err = world.bcast((out, err), root=0)
    return status, out, err


def test_params_fig_2_4_caption(capsys):
    status, out, err = run(capsys, FIG_2_4)
    assert status == 0 and err == ""
    data = json.loads(out)
    S, kappa = np.array(data["S"]), np.array(data["kappa"])
    # Caption: S_ls = 0.48 mm, S_lm = 0.37 mm, S_ms = 0.24 mm, kappa_lm = 0.78, Pe = 29.
    assert S[2, 0] == pytest.approx(0.48, abs=0.005)
    assert S[2, 1] == pytest.approx(0.37, abs=0.005)
    assert S[1, 0] == pytest.approx(0.24, abs=0.005)
    assert kappa[2, 0] == 1.0
    assert kappa[2, 1] == pytest.approx(0.78, abs=0.005)
    # The caption prints kappa_ms = 0.52; eq. (3.3) gives 0.513 (its own rounded S give 0.50).
    assert kappa[1, 0] == pytest.approx(0.52, abs=0.01)
    assert data["Pe"] == pytest.approx(29, abs=0.5)
    assert data["L"] == pytest.approx(22.0**2 / data["S_ls"])
    np.testing.assert_array_equal(kappa, -kappa.T)
    assert data["inputs"]["sizes"] == {"value": [2.0, 3.2, 5.0], "units": "mm"}
    assert data["inputs"]["D"]["units"] == "mm^2/s"
    assert data["L_units"] == "mm" and data["S_units"] == "mm"


def test_params_density_and_options(capsys):
    argv = ["params", "--densities", "2500,5000", "--d", "3", "--q", "1700", "--delta", "20",
            "--D", "2", "--C-D", "0.1"]
    status, out, _ = run(capsys, argv)
    assert status == 0
    data = json.loads(out)
    assert data["model"] == "density"
    assert data["S"][0][1] == pytest.approx(0.1 * 3.0 * np.log(2.0))  # light species rises
    assert data["extreme_pair"] == {"rising": 0, "sinking": 1}
    assert data["inputs"]["C_D"]["value"] == 0.1
    # --B scales S but not kappa; --allow-extrapolation admits a ratio of 4.
    status, out, _ = run(capsys, FIG_2_4[:2] + ["1,4"] + FIG_2_4[3:] + ["--B", "0.5",
                                                                       "--allow-extrapolation"])
    assert status == 0
    assert json.loads(out)["S_ls"] == pytest.approx(0.5 * np.log(4.0))


@pytest.mark.parametrize(
    "argv, field",
    [
        (FIG_2_4[:-1] + ["-5.1"], "D"),
        (FIG_2_4[:-1] + ["nan"], "D"),
        (FIG_2_4[:2] + ["2,nan,5"] + FIG_2_4[3:], "sizes[1]"),
        (FIG_2_4[:2] + [""] + FIG_2_4[3:], "sizes"),
        (FIG_2_4[:2] + ["2,x"] + FIG_2_4[3:], "sizes[1]"),
        (FIG_2_4[:2] + ["2,2,5"] + FIG_2_4[3:], "sizes[1]"),
        (FIG_2_4[:2] + ["2 mm,3 kg"] + FIG_2_4[3:], "sizes[1]"),
        (FIG_2_4[:6] + ["22 s"] + FIG_2_4[7:], "delta"),
        (["params", "--densities", "-2500,5000", "--d", "3"] + FIG_2_4[3:], "densities[0]"),
        (FIG_2_4[:2] + ["2"] + FIG_2_4[3:], "sizes"),
        (FIG_2_4[:2] + ["1,4"] + FIG_2_4[3:], "sizes"),
        (FIG_2_4[:3] + ["--q", "fast"] + FIG_2_4[5:], "q"),
        (FIG_2_4 + ["--B", "-1"], "B"),
        (FIG_2_4 + ["--C-D", "0.1"], "C-D"),
        (["params", "--densities", "2500,5000"] + FIG_2_4[3:], "d"),
    ],
)
def test_bad_input_exits_2_naming_the_field(capsys, argv, field):
    status, out, err = run(capsys, argv)
    assert status == 2 and out == ""
    assert err.startswith(f"femseg: error: {field}:")
    assert "allowed" in err and "Traceback" not in err


def test_params_accept_the_unit_strings_of_scene_files(capsys):
    _, plain, _ = run(capsys, FIG_2_4)
    status, out, err = run(capsys, ["params", "--sizes", "2 mm, 3.2 mm, 0.5 cm", "--q",
                                    "3400 mm^2/s", "--delta", "2.2 cm", "--D", "5.1e-6 m2/s"])
    assert status == 0, err
    a, b = json.loads(plain), json.loads(out)
    np.testing.assert_allclose(b["S"], a["S"], rtol=1e-13)
    assert b["Pe"] == pytest.approx(a["Pe"], rel=1e-12)
    assert b["inputs"]["delta"] == {"value": pytest.approx(22.0), "units": "mm"}
    status, out, _ = run(capsys, ["params", "--densities", "2.5 g/cm^3,5000", "--d", "0.3 cm"]
                         + FIG_2_4[3:])
    assert status == 0 and json.loads(out)["inputs"]["densities"]["value"] == [2500.0, 5000.0]


@pytest.mark.parametrize(
    "argv, text",
    [
        (FIG_2_4 + ["--unknown", "1"], "--unknown"),
        (["params", "--q", "1", "--delta", "1", "--D", "1"], "--sizes"),
        (["explode"], "explode"),
        (FIG_2_4 + ["--densities", "1,2"], "not allowed with"),
    ],
)
def test_usage_errors_exit_2(capsys, argv, text):
    status, _, err = run(capsys, argv)
    assert status == 2
    assert "femseg: error:" in err and text in err


@pytest.mark.skip_in_parallel(reason="spawns a subprocess")
def test_python_m_femseg_subprocess():
    ok = subprocess.run([sys.executable, "-m", "femseg", *FIG_2_4], capture_output=True,
                        text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["Pe"] == pytest.approx(29, abs=0.5)
    bad = subprocess.run([sys.executable, "-m", "femseg", *FIG_2_4[:-1], "-1"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.startswith("femseg: error: D:") and "Traceback" not in bad.stderr
