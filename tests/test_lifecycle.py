"""The run lifecycle (SceneRun) on a toy scene: statuses, checks, endings, MPI failures.

In-process tests run on 1 and 2 ranks; the tests that must end a job (a rank stuck in a
collective, kill -9, Ctrl-C) run the toy scene in subprocesses.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import lifecycle_toy
import pytest
from mpi4py import MPI

from femseg.config import validate
from femseg.errors import FemsegError, RunFailed, RunInterrupted
from femseg.output import OutputDir, run_state
from femseg.scenes.base import SceneRun, config_hash

HERE = Path(__file__).parent


def toy(model=None, fault=None, **extra):
    return validate({"model": model or {}, "fault": fault or {}, **extra}, lifecycle_toy.SCHEMA)


def summary_of(out: OutputDir) -> dict:
    MPI.COMM_WORLD.barrier()
    return json.loads((out.path / "summary.json").read_text())


def fresh(mpi_tmp_path, comm, name="run"):
    return OutputDir.create(mpi_tmp_path / name, comm=comm)


def test_complete_run_echoes_inputs_units_and_defaults(mpi_tmp_path, comm):
    out = fresh(mpi_tmp_path, comm)
    data = lifecycle_toy.run(toy({"width": 250}), out, comm=comm, quiet=True)
    s = summary_of(out)
    assert s == json.loads(json.dumps(data))
    assert s["status"] == "complete" and s["scene"] == "toy" and s["ranks"] == comm.size
    assert s["inputs"]["model"]["width"] == pytest.approx(0.25)  # 250 (mm, bare) -> 0.25 m
    assert s["input_units"]["model.width"] == "m" and s["input_units"]["model.length"] == "mm"
    assert s["inputs"]["model"]["length"] == 2.5  # the applied default, not null
    assert s["inputs_defaulted"]["model.length"] == "toy rule: 2.5 mm"
    assert s["inputs_defaulted"]["model.steps"] == "schema default"
    assert "model.width" not in s["inputs_defaulted"]
    assert s["config_hash"] == config_hash(toy({"width": 250})) != config_hash(toy())
    assert s["checks"]["bounds"] == {"ok": True, "value": [0.0, 1.0],
                                     "limit": [-1e-3, 1 + 1e-3], "hint": s["checks"]["bounds"]
                                     ["hint"]}
    assert s["checks"]["sum_c"]["ok"] and s["result"] == {"steps": 3, "length_mm": 2.5}
    assert {"pid", "host", "heartbeat_utc"} <= set(s["process"])
    assert "finished_utc" in s and "progress" not in s
    assert not run_state(out.path)["live"]  # the run released its directory


@pytest.mark.parametrize(("model", "check", "words"), [
    ({"c_max": 1.73, "c_min": -0.12}, "bounds", "[-0.12, 1.73] is outside [-0.001, 1.001]"),
    ({"c_max": 1.0011}, "bounds", "1.001"),
    ({"drift": 0.75}, "sum_c", "lower model.drift"),
])
def test_failed_check_fails_the_run_and_keeps_outputs(mpi_tmp_path, comm, model, check, words):
    out = fresh(mpi_tmp_path, comm)
    with pytest.raises(RunFailed) as info:
        lifecycle_toy.run(toy(model), out, comm=comm, quiet=True)
    assert info.value.checks == (check,) and words in str(info.value)
    s = summary_of(out)
    assert s["status"] == "failed" and s["failed_checks"] == [check]
    assert check in s["error"] and s["hint"]
    assert (out.path / "steps" / "2.txt").is_file()  # outputs kept


def test_a_check_failing_on_one_rank_fails_every_rank(mpi_tmp_path, comm):
    out = fresh(mpi_tmp_path, comm)
    last = comm.size - 1
    with pytest.raises(RunFailed, match="budget"), \
            SceneRun("toy", toy(), out, comm=comm, requires=()) as run:
        run.start()
        run.check("budget", value=1.0 if comm.rank == last else 0.0, limit=1e-8)
        run.complete()
    s = summary_of(out)
    assert s["status"] == "failed" and s["checks"]["budget"]["ok"] is False


def test_bounds_just_inside_pass(mpi_tmp_path, comm):
    out = fresh(mpi_tmp_path, comm)
    lifecycle_toy.run(toy({"c_min": -0.9e-3, "c_max": 1.0009}), out, comm=comm, quiet=True)
    assert summary_of(out)["status"] == "complete"


def test_bad_input_in_setup_leaves_no_directory(mpi_tmp_path, comm):
    out = fresh(mpi_tmp_path, comm)
    with pytest.raises(FemsegError, match="model.steps: the toy rejects"):
        lifecycle_toy.run(toy(fault={"at": "setup", "kind": "femseg"}), out, comm=comm)
    comm.barrier()
    assert not out.path.exists()


def test_error_after_start_fails_with_the_message(mpi_tmp_path, comm):
    out = fresh(mpi_tmp_path, comm)
    with pytest.raises(RunFailed, match="PermissionError.*Permission denied"):
        lifecycle_toy.run(toy(fault={"at": "step"}), out, comm=comm, quiet=True)
    s = summary_of(out)
    assert s["status"] == "failed" and "Permission denied" in s["error"]
    assert (out.path / "steps" / "0.txt").is_file()


def test_femseg_error_after_start_is_a_failure_not_bad_input(mpi_tmp_path, comm):
    out = fresh(mpi_tmp_path, comm)
    with pytest.raises(RunFailed, match="model.steps"):
        lifecycle_toy.run(toy(fault={"at": "step", "kind": "femseg"}), out, comm=comm)
    assert summary_of(out)["status"] == "failed" and out.path.is_dir()


def test_interrupt_records_a_resume_hint(mpi_tmp_path, comm):
    out = fresh(mpi_tmp_path, comm)
    with pytest.raises(RunInterrupted, match="--resume"):
        lifecycle_toy.run(toy(fault={"at": "step", "kind": "interrupt"}), out, comm=comm)
    s = summary_of(out)
    assert s["status"] == "interrupted" and "--resume" in s["hint"]


def test_missing_required_check_fails(mpi_tmp_path, comm):
    out = fresh(mpi_tmp_path, comm)
    with pytest.raises(RunFailed, match="without the checks \\['bounds'\\]"):
        lifecycle_toy.run(toy(fault={"at": "checks"}), out, comm=comm, quiet=True)


def test_resume_of_a_complete_run_rewrites_nothing(mpi_tmp_path, comm):
    out = fresh(mpi_tmp_path, comm)
    lifecycle_toy.run(toy(), out, comm=comm, quiet=True)
    before = summary_of(out)
    stamp = (out.path / "summary.json").stat().st_mtime_ns
    comm.barrier()
    again = OutputDir.open(out.path, comm=comm)
    data = lifecycle_toy.run(toy(), again, comm=comm, quiet=True, resume=True)
    assert data == before and summary_of(out) == before
    assert (out.path / "summary.json").stat().st_mtime_ns == stamp
    with pytest.raises(FemsegError, match="another configuration"):
        lifecycle_toy.run(toy({"steps": 4}), OutputDir.open(out.path, comm=comm), comm=comm,
                          resume=True)


def test_heartbeat_and_live_state_during_the_run(mpi_tmp_path, comm):
    out = fresh(mpi_tmp_path, comm)
    with SceneRun("toy", toy(), out, comm=comm, heartbeat_s=0.0, requires=()) as run:
        run.start()
        first = summary_of(out)
        assert first["status"] == "running" and run_state(out.path)["live"]
        bar = run.progress(2)
        time.sleep(0.01)
        bar.update(t="0.5")
        beat = summary_of(out)
        assert beat["progress"] == {"step": 1, "total": 2, "t": "0.5"}
        assert beat["process"]["heartbeat_utc"] >= first["process"]["heartbeat_utc"]
        run.complete()
    assert summary_of(out)["status"] == "complete"


def test_checks_cost_nothing_measurable(mpi_tmp_path, comm):
    """A check is local bookkeeping (a few microseconds); complete() reduces all at once."""
    out = fresh(mpi_tmp_path, comm)
    with SceneRun("toy", toy(), out, comm=comm, requires=()) as run:
        run.start()
        t0 = time.perf_counter()
        for k in range(1000):
            run.check_bounds(0.0, 1.0)
            run.check_sum(1e-9, tol=1e-6)
            run.check("budget", value=1e-12 * k, limit=1e-8)
        per_check = (time.perf_counter() - t0) / 3000
        run.complete()
    assert per_check < 1e-4, per_check


# -- subprocesses: a job that must end, not hang ------------------------------------------------

def _env(**extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PMI", "MPI", "HYDRA"))}
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")])
    env.update(extra)
    return env


CLI = "import lifecycle_toy, sys; from femseg.cli import main; sys.exit(main(sys.argv[1:]))"


def _scene(tmp_path, fault):
    text = 'scene = "toy"\n[model]\nsteps = 3\n[fault]\n' + "".join(
        f"{k} = {json.dumps(v)}\n" for k, v in fault.items())
    path = tmp_path / "toy.toml"
    path.write_text(text)
    return path


@pytest.mark.skip_in_parallel(reason="spawns mpirun -n 2 itself")
@pytest.mark.parametrize("rank", [0, 1])
def test_error_on_one_rank_ends_the_job_with_one_message(tmp_path, rank):
    """Rank ``rank`` fails to write (read-only output); the other waits in the checks'
    allreduce. The failing rank records the failure and ends the job within the grace time."""
    scene = _scene(tmp_path, {"at": "step", "rank": rank})
    mpirun = Path(sys.executable).parent / "mpirun"
    t0 = time.perf_counter()
    proc = subprocess.run([str(mpirun), "-n", "2", sys.executable, "-c", CLI, "run", str(scene),
                           "--out", str(tmp_path / "out"), "--quiet"], capture_output=True,
                          text=True, timeout=120, env=_env(FEMSEG_ABORT_GRACE="1"))
    elapsed = time.perf_counter() - t0
    assert proc.returncode == 3, proc.stderr
    assert proc.stderr.count("femseg: error:") == 1, proc.stderr
    assert "Permission denied" in proc.stderr and f"rank {rank}" in proc.stderr
    assert "Traceback" not in proc.stderr
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["status"] == "failed" and f"rank {rank}" in s["error"]
    assert elapsed < 60


@pytest.mark.skip_in_parallel(reason="spawns processes itself")
def test_killed_run_leaves_a_recognisably_stale_summary(tmp_path):
    scene = _scene(tmp_path, {"at": "sleep"})
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", CLI, "run", str(scene), "--out", str(out)],
                            env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not (out / "steps" / "0.txt").is_file():
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        state = run_state(out)
        assert state["status"] == "running" and state["live"] and not state["stale"]
        assert state["holder"]["pid"] == proc.pid
        again = subprocess.run([sys.executable, "-c", CLI, "run", str(scene), "--out", str(out),
                                "--overwrite"], env=_env(), capture_output=True, text=True)
        assert again.returncode == 2 and "being written by" in again.stderr
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    state = run_state(out)
    assert state["status"] == "running" and state["stale"] and not state["live"]
    assert state["process"]["pid"] == proc.pid


@pytest.mark.skip_in_parallel(reason="spawns a process itself")
def test_sigterm_ends_interrupted(tmp_path):
    """A batch system's time limit (SIGTERM) ends the run "interrupted", resumable."""
    scene = _scene(tmp_path, {"at": "sleep"})
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", CLI, "run", str(scene), "--out", str(out),
                             "--quiet"], env=_env(), stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "steps" / "0.txt").is_file():
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130 and "femseg: interrupted:" in err, err
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"


@pytest.mark.skip_in_parallel(reason="spawns mpirun -n 2 itself")
def test_ctrl_c_under_mpirun_ends_interrupted(tmp_path):
    scene = _scene(tmp_path, {"at": "sleep"})
    out = tmp_path / "out"
    mpirun = Path(sys.executable).parent / "mpirun"
    proc = subprocess.Popen([str(mpirun), "-n", "2", sys.executable, "-c", CLI, "run",
                             str(scene), "--out", str(out), "--quiet"], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "steps" / "0.txt").is_file():
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert err.count("femseg: interrupted:") == 1 and "--resume" in err, err
    assert "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and "--resume" in s["hint"]


# -- resource guard ------------------------------------------------------------------------------

def test_resource_guard_refuses_with_the_estimate_and_the_machine(mpi_tmp_path, comm):
    from femseg.resources import available_memory, estimate_resources, guard_resources

    free = available_memory()
    assert 1e8 < free < 1e14
    small = guard_resources(n_species=3, n_dofs=201, n_steps=200, stored_steps=200,
                            field="numerics.n_cells")
    assert small["memory_bytes"] < 1e9 and small["available_bytes"] == free
    with pytest.raises(FemsegError) as info:  # issue 14: n_cells = 1e9 was killed at 22 GB
        guard_resources(n_species=3, n_dofs=10**9 + 1, n_steps=200, field="numerics.n_cells")
    text = str(info.value)
    assert info.value.field == "numerics.n_cells" and "reduce numerics.n_cells" in text
    assert "available" in text and "TB" in text and "GB" in text
    with pytest.raises(FemsegError, match="20 GB available"):
        guard_resources(n_species=500, n_dofs=10**5, n_steps=10**4, stored_steps=10**4,
                        field="numerics.dx", available=20e9)
    a = estimate_resources(n_species=2, n_dofs=1000, n_steps=10)
    b = estimate_resources(n_species=4, n_dofs=1000, n_steps=20, stored_steps=20)
    assert b["memory_bytes"] > a["memory_bytes"] and b["time_s"] == pytest.approx(4 * a["time_s"])
    out = fresh(mpi_tmp_path, comm)
    with SceneRun("toy", toy(), out, comm=comm, requires=()) as run:
        estimate = run.guard_resources(n_species=2, n_dofs=100, n_steps=5, field="model.steps")
        run.complete()
    assert estimate["ranks"] == comm.size and summary_of(out)["estimate"]["n_dofs"] == 100
