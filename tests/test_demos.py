"""Every demo works: each ``demos/*.toml`` validates against its scene's schema, and each
``demos/*.py`` runs to completion under ``mpirun -n 2`` with CI shortening (``CI=1``).

The scripts run as subprocesses (as DOLFINx tests its demos), each into its own ``--out`` in a
temporary directory, in a bounded time (:data:`TIMEOUT_S`). Those that take more than about
30 s on two busy cores even when shortened are marked ``heavy`` in their test id; they still run
in ``make test``. Demos known to fail are strict ``xfail`` with the owner and the reason: when an
owner fixes one, its xfail turns into a failure ("XPASS(strict)") until the entry is removed
from :data:`KNOWN_FAILURES`.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from femseg.config import key_path, load_scene

DEMOS = Path(__file__).resolve().parents[1] / "demos"
SCENE_FILES = sorted(DEMOS.glob("*.toml"))
SCRIPTS = sorted(DEMOS.glob("*.py"))
TIMEOUT_S = 600

KNOWN_FAILURES: dict[str, str] = {}
HEAVY = {"chute_arrays.py", "chute_profiles.py", "heap_polydisperse.py", "hopper_kinematics.py"}
"""Scripts that take more than ~30 s with CI=1 on two shared cores (measured 2026-12-15)."""


def _param(path: Path, *, heavy: bool = False):
    marks = []
    if path.name in KNOWN_FAILURES:
        marks.append(pytest.mark.xfail(strict=True, reason=KNOWN_FAILURES[path.name]))
    name = f"{path.name}-heavy" if heavy and path.name in HEAVY else path.name
    return pytest.param(path, id=name, marks=marks)


def test_every_demo_is_listed():
    assert SCENE_FILES and SCRIPTS
    assert set(KNOWN_FAILURES) <= {p.name for p in SCENE_FILES + SCRIPTS}
    assert HEAVY <= {p.name for p in SCRIPTS}


@pytest.mark.parametrize("path", [_param(p) for p in SCENE_FILES])
def test_scene_file_validates_against_its_schema(path):
    kind, params = load_scene(path)
    assert kind and params and key_path(params) == ""


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PMI", "MPI", "HYDRA"))}
    env.update(CI="1", MPLBACKEND="Agg", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    return env


@pytest.mark.skip_in_parallel(reason="spawns mpirun -n 2 itself")
@pytest.mark.parametrize("script", [_param(p, heavy=True) for p in SCRIPTS])
def test_demo_runs_under_mpirun_with_ci_shortening(script, tmp_path):
    out = tmp_path / "out"
    mpirun = Path(sys.executable).parent / "mpirun"
    t0 = time.perf_counter()
    proc = subprocess.run([str(mpirun), "-n", "2", sys.executable, str(script), "--out", str(out)],
                          capture_output=True, text=True, timeout=TIMEOUT_S, env=_env(),
                          cwd=tmp_path)
    elapsed = time.perf_counter() - t0
    assert proc.returncode == 0, f"exit {proc.returncode} after {elapsed:.0f} s:\n" + \
        "\n".join((proc.stdout + proc.stderr).splitlines()[-30:])
    written = [f for f in out.rglob("*") if f.is_file() and not f.name.startswith(".")]
    assert written, f"{script.name} wrote nothing into --out"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"], "wrote outside --out"
