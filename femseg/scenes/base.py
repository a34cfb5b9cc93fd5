"""The one run lifecycle of every scene (SPEC section 7): :class:`SceneRun`.

Every scene's ``run(config, out, *, comm, quiet=False, resume=False) -> dict`` is written as::

    def run(config, out, *, comm, quiet=False, resume=False):
        p = config if isinstance(config, Params) else validate(config, SCHEMA)
        with SceneRun("hopper", p, out, comm=comm, quiet=quiet, resume=resume) as run:
            if run.finished:                      # --resume of a complete run: nothing to redo
                return run.data
            model = build_model(p)                # FemsegError here: bad input, exit 2
            run.guard_resources(n_species=model.n, n_dofs=dofs, n_steps=steps,
                                field="numerics.h")
            run.applied_default("diffusion.D", model.D, how="eq. 5.5")
            run.start(groups=model.groups, species=...)   # summary.json: "running"
            bar = run.progress(n_steps, label="hopper")   # bar on a TTY, lines under mpirun
            policy = run.checkpoint_policy(every=200)     # CheckpointPolicy(dir, config hash)
            ... work; run.flush(progress={...}) now and then (throttled heartbeat) ...
            run.check_bounds(c_min, c_max)               # [-1e-3, 1 + 1e-3] unless told
            run.check_sum(drift, tol=1e-6, hint="reduce numerics.dt")
            run.check("budget", value=worst, limit=1e-8, hint="...")
            run.complete(results=...)                    # "complete" only if every check passed
        return run.data

Phases and endings (exit statuses of the CLI in brackets):

* **set-up** (before :meth:`SceneRun.start`; :meth:`progress` and :meth:`checkpoint_policy`
  start implicitly): nothing is written. A :class:`~femseg.errors.FemsegError` here is bad input
  [2]: a directory created for this run is removed again if it holds no output
  (:meth:`~femseg.output.OutputDir.discard_if_unused`).
* **running**: ``summary.json`` says ``"running"``, with ``process`` (pid, host, heartbeat time)
  rewritten at every flush, so a killed job's summary is recognisably stale
  (:func:`femseg.output.run_state`). Any exception now ends the run ``"failed"`` [3] with the
  error in ``summary.json``; outputs written so far are kept.
* **complete** [0]: :meth:`complete` after every required check passed. If a check failed,
  ``"failed"`` [3] with ``failed_checks`` and what to change (``hint``); outputs are kept and
  :class:`~femseg.errors.RunFailed` is raised.
* **interrupted** [130]: Ctrl-C (KeyboardInterrupt) at any time; ``summary.json`` says
  ``"interrupted"`` with a ``--resume`` hint; :class:`~femseg.errors.RunInterrupted` is raised.

MPI: every rank runs the same ``with`` block. At its end the ranks settle their outcomes
(:mod:`femseg.collective`): an error on any rank is raised as the same error on every rank,
rank 0 records it once; if the failing rank cannot reach the others within the grace period
(they wait in a collective), it records the failure itself and aborts the job with the exit
status, so no rank is left waiting. Checks are reduced over the ranks (a check fails if it
fails anywhere), so every rank takes the same decision.

summary.json keys (one schema for every scene; scenes add their own results):

==================  =========================================================================
status              running | complete | failed | interrupted
scene               the scene kind
femseg_version      package version
ranks, process      MPI size; rank 0's pid, host, heartbeat_utc, heartbeat_interval_s
started_utc         when the run started; finished_utc once final; wall_time_s
config_hash         16 hex digits of the physics inputs (outputs excluded); checkpoints carry it
inputs              every input as validated: values in ``input_units``, defaults filled in
input_units         dotted key -> unit of its value in ``inputs`` (e.g. ``"heap.W": "m"``)
inputs_defaulted    dotted key -> how its value was chosen (``"schema default"``, or the
                    scene's rule, e.g. ``"eq. 5.5"``; :meth:`SceneRun.applied_default`)
resumed             true when continuing an earlier run in the same directory
estimate            memory/time estimate of :func:`femseg.resources.guard_resources`
progress            the last progress state (removed when final)
checks              name -> {ok, value, limit, hint} (bounds, sum_c, budget, ...)
failed_checks       names of failed checks (status failed)
error, hint         what went wrong and what to change (failed, interrupted)
==================  =========================================================================
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Mapping, Sequence
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from mpi4py import MPI

from femseg.collective import GRACE_S, Settler, abort, outcome_of
from femseg.config import (
    Params, defaulted_keys, schema_of, to_jsonable, units_of,
)
from femseg.errors import FemsegError, RunFailed, RunInterrupted
from femseg.output import OutputDir, Summary
from femseg.progress import Progress
from femseg.resources import guard_resources

__all__ = ["BOUNDS", "SceneRun", "config_hash"]

BOUNDS = (-1e-3, 1.0 + 1e-3)
"""Concentrations outside this interval fail a run (:meth:`SceneRun.check_bounds`)."""


def config_hash(params: Mapping[str, Any], *, exclude: Sequence[str] = ("outputs",)) -> str:
    """16 hex digits of the validated inputs without the ``exclude`` sections (what to write)."""
    data = {k: v for k, v in to_jsonable(params).items() if k not in exclude}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _package_version() -> str:
    try:
        return version("femseg")
    except PackageNotFoundError:
        return "unknown"


def _plain(value: Any) -> Any:
    """``value`` for JSON: NumPy scalars as numbers, a NaN or inf as its text."""
    if hasattr(value, "tolist"):  # NumPy arrays and scalars
        value = value.tolist()
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def _set_dotted(table: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    for key in keys[:-1]:
        table = table.setdefault(key, {})
    table[keys[-1]] = value


class SceneRun:
    """Context manager for one scene run: summary, progress, checkpoints, checks, endings.

    Args:
        scene: the scene kind (``"chute"``), written as ``summary["scene"]``.
        params: the validated inputs (echoed in the summary and hashed).
        out: the run directory.
        comm: the run's communicator (every rank enters the block).
        quiet: no progress output.
        resume: continue an earlier run in ``out`` (its summary is read; a complete run with
            the same configuration sets :attr:`finished`).
        hash_exclude: top-level sections left out of :attr:`config_hash` (not physics).
        requires: checks :meth:`complete` insists on (``()`` for scenes without
            concentrations, e.g. pure kinematics).
        grace: seconds a failing rank waits for the others before aborting the job.
        heartbeat_s: seconds between heartbeat rewrites of ``summary.json`` from the progress.
        flush_interval_s: minimum seconds between writes by :meth:`flush` (unless forced).

    Attributes:
        summary: the :class:`~femseg.output.Summary` (``run.summary.set(...)``).
        config_hash: fingerprint of the physics inputs.
        checks: name -> {ok, value, limit, hint}.
        started: the run has left set-up (:meth:`start`).
        finished: resuming a run that already completed with the same configuration.
        previous: the earlier summary when resuming (else ``None``).

    Raises:
        FemsegError: on entry, when resuming a directory written with another configuration.
    """

    def __init__(self, scene: str, params: Mapping[str, Any], out: OutputDir, *,
                 comm: MPI.Comm, quiet: bool = False, resume: bool = False,
                 hash_exclude: Sequence[str] = ("outputs",), requires: Sequence[str] = ("bounds",),
                 grace: float = GRACE_S, heartbeat_s: float = 30.0,
                 flush_interval_s: float = 1.0) -> None:
        self.scene = scene
        self.params = params
        self.out = out
        self.comm = comm
        self.quiet = quiet
        self.resume = resume
        self.requires = tuple(requires)
        self.config_hash = config_hash(params, exclude=hash_exclude)
        self.checks: dict[str, dict[str, Any]] = {}
        self.started = False
        self.finished = False
        self.previous: dict[str, Any] | None = None
        self._final = False
        self._grace = grace
        self._heartbeat_s = heartbeat_s
        self._flush_interval = flush_interval_s
        self._last_flush = -math.inf
        self._settler: Settler | None = None
        self.summary = Summary(out, write=False)
        self.summary.data["process"]["heartbeat_interval_s"] = heartbeat_s
        self.summary.set(scene=scene, femseg_version=_package_version(),
                         config_hash=self.config_hash, resumed=False, **self._echo(params))

    # -- inputs -----------------------------------------------------------------------------
    def _echo(self, params: Mapping[str, Any]) -> dict[str, Any]:
        try:
            units = units_of(schema_of(self.scene))
        except FemsegError:  # a kind without a registered schema (e.g. a sweep)
            units = {}
        defaulted = defaulted_keys(params) if isinstance(params, Params) else []
        return {"inputs": to_jsonable(params), "input_units": units,
                "inputs_defaulted": dict.fromkeys(defaulted, "schema default")}

    def applied_default(self, key: str, value: Any, *, how: str = "scene default") -> None:
        """Echo the value a scene chose for an absent optional input (not ``null``).

        Args:
            key: dotted key path (``"profile.k"``).
            value: the value used, in the key's unit (``input_units``).
            how: the rule (``"eq. 2.22 default"``, ``"10 d_bar"``).
        """
        _set_dotted(self.summary.data["inputs"], key, _plain(value))
        self.summary.data["inputs_defaulted"][key] = how

    @property
    def data(self) -> dict[str, Any]:
        """The summary dictionary (what ``run`` returns)."""
        return self.summary.data

    # -- context ----------------------------------------------------------------------------
    def __enter__(self) -> SceneRun:
        if self.resume:
            previous = None
            if self.comm.rank == 0 and self.out.file("summary.json").is_file():
                try:
                    previous = json.loads(self.out.file("summary.json").read_text())
                except (OSError, ValueError):
                    previous = None
            previous = self.comm.bcast(previous, root=0)
            if previous is not None:
                if previous.get("config_hash") not in (None, self.config_hash):
                    raise FemsegError(
                        "resume", f"{str(self.out.path)!r} holds a run with another configuration "
                        f"(config hash {previous.get('config_hash')}, now {self.config_hash})",
                        "the inputs of the earlier run, or a new output directory")
                self.previous = previous
                self.summary.set(resumed=True)
                if previous.get("status") == "complete":
                    self.finished = True
                    self.summary.data = previous
        self._settler = Settler(self.comm, grace=self._grace)
        return self

    def start(self, **fields: Any) -> None:
        """Leave set-up: add ``fields`` and write ``summary.json`` with status ``"running"``.

        From here on an error fails the run (exit 3) instead of being bad input.
        """
        if self.finished:
            return
        self.summary.set(**fields)
        if not self.started:
            self.started = True
            self.flush(force=True)

    def flush(self, *, force: bool = False, **fields: Any) -> None:
        """Add ``fields`` and rewrite ``summary.json`` (the heartbeat), at most every
        ``flush_interval_s`` unless ``force``; before :meth:`start` fields are only kept."""
        self.summary.set(**fields)
        now = time.perf_counter()
        if self.started and not self.finished and (force or
                                                   now - self._last_flush >= self._flush_interval):
            self._last_flush = now
            self.summary.flush()

    def progress(self, total: int, *, label: str | None = None, **options: Any) -> Progress:
        """A :class:`~femseg.progress.Progress` (silent if ``quiet``) whose updates also rewrite
        the summary's ``progress`` every ``heartbeat_s``; starts the run."""
        self.start()
        return Progress(total, comm=self.comm, enabled=False if self.quiet else None,
                        label=label or self.scene, heartbeat=self._heartbeat,
                        heartbeat_interval=self._heartbeat_s, **options)

    def _heartbeat(self, state: dict[str, Any]) -> None:
        self.flush(force=True, progress={k: _plain(v) for k, v in state.items()})

    def checkpoint_policy(self, *, every: int, keep: int = 2, directory: str = "checkpoint"):
        """A :class:`femseg.timestepping.CheckpointPolicy` in ``out/<directory>`` carrying
        :attr:`config_hash` (a resume with other inputs is refused); starts the run."""
        from femseg.timestepping import CheckpointPolicy

        self.start()
        return CheckpointPolicy(directory=self.out.file(directory), every=every, keep=keep,
                                config_hash=self.config_hash)

    def guard_resources(self, **size: Any) -> dict[str, Any]:
        """:func:`femseg.resources.guard_resources` (``ranks`` = this run's) with the estimate
        recorded as ``summary["estimate"]``; call it in set-up, before allocating."""
        size.setdefault("ranks", self.comm.size)
        estimate = guard_resources(**size)
        self.summary.set(estimate=estimate)
        return estimate

    # -- checks -----------------------------------------------------------------------------
    def check(self, name: str, *, value: Any, limit: Any, ok: bool | None = None,
              hint: str = "") -> bool:
        """Record a check: ``ok`` defaults to ``value <= limit`` (a NaN fails).

        Not collective: returns this rank's verdict. :meth:`complete` reduces every check over
        the ranks once (a check fails if it failed on any rank), so pass global values (after
        an allreduce) when the summary should show them.

        Args:
            name: key in ``summary["checks"]`` (``"budget"``).
            value, limit: what was measured and what is allowed (numbers or lists).
            ok: the verdict, when it is not ``value <= limit``.
            hint: what to change if it fails (name the keys: ``"reduce numerics.dt"``).
        """
        if ok is None:
            ok = bool(value <= limit)
        self.checks[name] = {"ok": ok, "value": _plain(value), "limit": _plain(limit),
                             "hint": hint}
        self.summary.set(checks=self.checks)
        return ok

    def check_bounds(self, lo: float, hi: float, *, allowed: tuple[float, float] = BOUNDS,
                     hint: str = "") -> bool:
        """Check that every concentration lies in ``allowed`` (global min ``lo``, max ``hi``)."""
        ok = bool(allowed[0] <= lo and hi <= allowed[1])
        hint = hint or ("the concentrations left the physical range: refine the mesh or reduce "
                        "the step (the scene's numerics section)")
        return self.check("bounds", value=[lo, hi], limit=list(allowed), ok=ok, hint=hint)

    def check_sum(self, drift: float, *, tol: float, hint: str = "") -> bool:
        """Check the drift max |sum_i c_i - 1| against the scene's stated tolerance."""
        hint = hint or "sum_i c_i drifted: reduce the step or tighten the Picard tolerance"
        return self.check("sum_c", value=drift, limit=tol, hint=hint)

    def _describe(self, name: str) -> str:
        c = self.checks[name]
        if name == "bounds" and isinstance(c["value"], list):
            lo, hi = c["value"]
            return (f"bounds: c in [{_fmt(lo)}, {_fmt(hi)}] is outside "
                    f"[{_fmt(c['limit'][0])}, {_fmt(c['limit'][1])}]")
        return f"{name}: {_fmt(c['value'])} (limit {_fmt(c['limit'])})"

    def complete(self, **results: Any) -> None:
        """End the run: ``"complete"`` if every check passed, else ``"failed"``.

        Raises:
            RunFailed: on every rank, naming the failed checks and what to change.
            RuntimeError: a check of ``requires`` was never made (a scene bug).
        """
        if self.finished or self._final:
            return
        self.start()
        self.summary.set(**results)
        missing = [name for name in self.requires if name not in self.checks]
        if missing:
            raise RuntimeError(f"scene {self.scene!r} ended without the checks {missing} "
                               "(SceneRun requires them)")
        self.summary.data.pop("progress", None)
        verdicts: dict[str, bool] = {}
        for part in self.comm.allgather({name: c["ok"] for name, c in self.checks.items()}):
            for name, ok in part.items():
                verdicts[name] = verdicts.get(name, True) and ok
        for name, ok in verdicts.items():
            self.checks.setdefault(name, {"value": None, "limit": None, "hint": ""})["ok"] = ok
        failed = [name for name, ok in verdicts.items() if not ok]
        self._final = True
        if not failed:
            self.summary.complete()
            self.summary.data = self.comm.bcast(self.summary.data, root=0)  # one summary
            return
        what = "; ".join(self._describe(name) for name in failed)
        hint = "; ".join(self.checks[name]["hint"] for name in failed if self.checks[name]["hint"])
        self.summary.set(failed_checks=failed)
        self.summary.fail(f"failed checks: {what}", hint=hint)
        raise RunFailed(f"the run failed its checks: {what}" + (f" ({hint})" if hint else ""),
                        checks=tuple(failed), hint=hint)

    # -- endings ----------------------------------------------------------------------------
    def _resume_hint(self) -> str:
        command = (self.out.resume_command
                   or f"femseg run <scene file> --out {self.out.path} --resume")
        return f"continue with: {command}"

    def _end_alone(self, error: BaseException) -> None:
        """This rank failed and the others are unreachable: record it here, abort the job."""
        outcome = outcome_of(error, self.comm.rank)
        note = ""
        try:
            if outcome.kind == "interrupted":
                self.summary.interrupt(outcome.message, hint=self._resume_hint(), local=True)
            else:
                self.summary.fail(f"rank {outcome.rank}: {outcome.message} (the other ranks "
                                  "were stopped)", local=True)
        except Exception:  # e.g. the directory became unwritable: the message still goes out
            note = "; summary.json could not be written"
        abort(outcome, note=note)

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> bool:
        assert self._settler is not None
        outcomes = self._settler.settle(exc)
        if outcomes is None:
            self._end_alone(exc)
        self._settler.free()
        try:
            return self._end(exc, outcomes)
        finally:
            self.out.release()

    def _end(self, exc: BaseException | None, outcomes: list) -> bool:
        errors = [o for o in outcomes if o is not None]
        mine = outcomes[self.comm.rank]
        if not errors:
            if not self.finished:
                self.complete()
            return False
        primary = next((o for o in errors if o.kind == "interrupted"), errors[0])
        where = f" (rank {primary.rank})" if len(errors) < self.comm.size else ""
        started = bool(self.comm.allreduce(self.started, op=MPI.LOR))
        if primary.kind == "interrupted":
            self.start()
            self.summary.interrupt(primary.message + where, hint=self._resume_hint())
            raise RunInterrupted(f"interrupted; outputs so far are kept in {self.out.path}; "
                                 f"{self._resume_hint()}") from exc
        if not started and all(o.kind == "bad_input" for o in errors):
            self.out.discard_if_unused()
            if mine is not None:
                return False  # this rank's own FemsegError propagates
            raise primary.error()
        if self._final and self.summary.data.get("status") == "failed":  # failed checks, recorded
            if mine is not None:
                return False
            raise primary.error()
        self.start()
        self.summary.fail(primary.message + where, hint=primary.hint)
        raise RunFailed(f"the run failed{where}: {primary.message}", checks=primary.checks,
                        hint=primary.hint) from exc


def _fmt(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return f"{value:.4g}" if isinstance(value, float) else str(value)
