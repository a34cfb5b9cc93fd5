"""A generic transient driver for :class:`femseg.species.SpeciesSystem`: fixed or adaptive steps,
output times hit exactly, early stopping, and checkpoint/resume.

The driver knows nothing about a scene. It advances ``dc/dt + ... = 0`` (eqs. 3.1, 3.4, 5.1) with
the system's one-step schemes (backward Euler, Crank–Nicolson, BDF2) and calls back at requested
output times. A scene adds its own observers (profiles, steady-state detection) and, through
``state_getter``/``state_setter``, the observer state that a checkpoint must carry.

Fixed steps: the step ``dt`` is shortened only to land on an output time or ``t_end``. BDF2
(constant-step formula in the core) restarts with one backward-Euler step whenever the step
changes, and at the first step.

Adaptive steps (``euler`` and ``cn``): step doubling. A step ``h`` is taken once and as two
steps ``h/2`` from the same state; for a scheme of order p the local error of the two-half-step
solution is estimated by

    err = ||C_(h/2,h/2) - C_h|| / (2^p - 1)          (max or RMS over dofs and species).

The tolerance ``tol`` is a target for the *global* error at ``t_end``: a step is accepted when
``err <= tol h / (t_end - t_start)`` (error per unit step, so the local errors add up to at most
``tol`` over the run), and the next step is ``h * clip(safety * r^(-1/p), min_shrink,
max_growth)`` with ``r = err (t_end - t_start) / (tol h)``. Rejected steps are retried from the
saved state with the shrunk step; a Picard failure inside a trial counts as a rejection. The
accepted solution is the two-half-step one (no Richardson extrapolation, so bounds and the
linear invariants mass and sum_i c_i are those of the underlying scheme).

What is advanced is a :class:`femseg.problem.Problem` (a plain
:class:`~femseg.species.SpeciesSystem` is wrapped in a :class:`~femseg.problem.FixedProblem`):
before each solve the problem prepares the step (kinematics at the step's time, the mesh at its
ALE configuration), after an accepted one it shifts its levels and geometry and may remesh
(only at the end of a whole step, never between the two halves of a step-doubling pair); a
rejected step restores the problem's snapshot, geometry included. After a remesh BDF2 restarts.

Checkpoints (:mod:`femseg.checkpoint`) are written every ``every`` accepted steps and at the end:
the problem's state (levels ``C_old``/``C_older``; for moving domains the node positions, the
mesh generation and the recipe that rebuilds it, and the volume ledger), time, proposed step,
counters, the next output index, the controller state, the scene's extra state and a hash of the
configuration. ``resume=True`` restarts from the newest checkpoint, rebuilding the mesh it was
written on; the continued run performs exactly the operations of an uninterrupted one, so it
reproduces it to round-off (tested to 1e-10, also across a remesh).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mpi4py import MPI

from femseg.checkpoint import (
    DofKeys, latest_checkpoint, load_checkpoint, read_checkpoint_meta, save_checkpoint,
)
from femseg.errors import FemsegError, require_choice, require_int, require_positive, require_range
from femseg.problem import FixedProblem, Problem
from femseg.species import SpeciesSystem

__all__ = ["SCHEME_ORDER", "CheckpointPolicy", "StepControl", "TimeStepper"]

SCHEME_ORDER = {"euler": 1, "cn": 2, "bdf2": 2}
"""Temporal order of accuracy of each one-step scheme of the core."""

MAX_EXTRAPOLATION_RATIO = 4.0
"""The Picard guess extrapolates the last two levels linearly, C* = C^n + (h/h_prev)(C^n -
C^{n-1}), only while h/h_prev <= 4: after a very short step (an output time or a switch just
ahead) the ratio can reach 1e10 and would amplify round-off (measured: 1- and 2-rank hopper runs
drifting apart from 1e-12 to 3e-7); beyond it the guess is C^n."""

StateGetter = Callable[[], tuple[dict[str, np.ndarray], dict[str, Any]]]
StateSetter = Callable[[dict[str, np.ndarray], dict[str, Any]], None]


@dataclass(frozen=True, slots=True, kw_only=True)
class StepControl:
    """Time-step selection.

    Attributes:
        scheme: ``"euler"``, ``"cn"`` or ``"bdf2"``.
        dt: the fixed step, or the first trial step when adaptive.
        adaptive: choose steps by step doubling to meet ``tol`` (euler and cn only).
        tol: target global error at ``t_end`` in the chosen ``norm`` (adaptive only).
        norm: ``"max"`` (max over dofs and species) or ``"rms"``.
        dt_min, dt_max: bounds on adaptive steps (a step below ``dt_min`` raises).
        safety: safety factor of the controller, in (0, 1].
        max_growth, min_shrink: bounds on the step ratio per step.
    """

    scheme: str = "cn"
    dt: float = 1e-3
    adaptive: bool = False
    tol: float = 1e-3
    norm: str = "max"
    dt_min: float = 1e-9
    dt_max: float = math.inf
    safety: float = 0.9
    max_growth: float = 2.0
    min_shrink: float = 0.2

    def __post_init__(self) -> None:
        require_choice("scheme", self.scheme, SCHEME_ORDER)
        require_positive("dt", self.dt)
        require_positive("tol", self.tol)
        require_choice("norm", self.norm, ("max", "rms"))
        require_positive("dt_min", self.dt_min)
        if not (isinstance(self.dt_max, int | float) and self.dt_max > self.dt_min):
            raise FemsegError("dt_max", f"got {self.dt_max!r}",
                              f"a number > dt_min = {self.dt_min:g}")
        require_range("safety", self.safety, 0.0, 1.0, lo_open=True)
        require_range("max_growth", self.max_growth, 1.0, None)
        require_range("min_shrink", self.min_shrink, 0.0, 1.0, lo_open=True, hi_open=True)
        if self.adaptive and self.scheme == "bdf2":
            raise FemsegError("scheme", "adaptive steps need a one-step scheme", "euler, cn")

    @property
    def order(self) -> int:
        """Temporal order p of the scheme."""
        return SCHEME_ORDER[self.scheme]


@dataclass(frozen=True, slots=True, kw_only=True)
class CheckpointPolicy:
    """Where and how often to checkpoint.

    Attributes:
        directory: folder for ``step_<n>.npz`` files.
        every: write after every ``every`` accepted steps (and at the end of the run).
        keep: number of newest checkpoints kept (older ones are deleted).
        config_hash: fingerprint of the configuration; resuming with another one is refused.
    """

    directory: Path
    every: int = 100
    keep: int = 2
    config_hash: str = ""

    def __post_init__(self) -> None:
        require_int("checkpoint.every", self.every, 1)
        require_int("checkpoint.keep", self.keep, 1)


@dataclass(slots=True)
class _Counters:
    steps: int = 0
    rejected: int = 0
    picard: int = 0
    linear: int = 0
    dt_used_min: float = math.inf
    dt_used_max: float = 0.0
    error_max: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "steps": self.steps, "rejected": self.rejected, "picard": self.picard,
            "linear": self.linear, "dt_used_min": self.dt_used_min if self.steps else None,
            "dt_used_max": self.dt_used_max, "error_max": self.error_max,
        }


@dataclass(slots=True)
class _Clock:
    t: float = 0.0
    t_start: float = 0.0
    h_try: float = 0.0
    h_prev: float = 0.0
    next_output: int = 0
    stopped: bool = False
    last_checkpoint: int = -1
    counters: _Counters = field(default_factory=_Counters)


class TimeStepper:
    """Advance a :class:`~femseg.problem.Problem` in time (see the module docstring).

    Args:
        problem: the problem, or a species system (wrapped in a fixed-mesh problem); the
            system's ``dt`` Constant is set before every solve. A problem with a method
            ``step_scheme(t, h, scheme) -> scheme`` chooses the scheme of each step from the
            control's, and one with ``step_length(t, h, t_stop) -> h`` may take a step up to
            the next stop in one (the hopper: backward Euler, and one step through the wall
            kink's window, where the mesh collapses cells); both need fixed steps.
        control: step selection.
        checkpoint: checkpoint policy, or ``None`` for no checkpoints.
        state_getter: returns the caller's extra ``(arrays, meta)`` to store in a checkpoint
            (arrays of shape ``(n_local_dofs, ...)`` on the system's space).
        state_setter: restores them on resume.
    """

    def __init__(
        self,
        problem: Problem | SpeciesSystem,
        control: StepControl,
        *,
        checkpoint: CheckpointPolicy | None = None,
        state_getter: StateGetter | None = None,
        state_setter: StateSetter | None = None,
    ) -> None:
        self.problem = FixedProblem(problem) if isinstance(problem, SpeciesSystem) else problem
        self._step_scheme = getattr(self.problem, "step_scheme", None)
        self._step_length = getattr(self.problem, "step_length", None)
        if control.adaptive and (self._step_scheme or self._step_length) is not None:
            raise FemsegError("numerics.adaptive", "this problem chooses the scheme or length "
                              "of some steps itself", "fixed steps (adaptive = false)")
        if self.problem.system.dt is None:
            raise FemsegError("scheme", "the species system has no dt Constant",
                              "a transient system")
        self.control = control
        self.policy = checkpoint
        self._get_state = state_getter
        self._set_state = state_setter
        self.clock = _Clock(h_try=control.dt)
        self.resumed_from: Path | None = None
        self.checkpoints_written = 0

    # -- public state ---------------------------------------------------------------------------
    @property
    def system(self) -> SpeciesSystem:
        """The problem's current species system (a remesh replaces it)."""
        return self.problem.system

    @property
    def t(self) -> float:
        """Current time."""
        return self.clock.t

    @property
    def counters(self) -> dict[str, Any]:
        """Accepted and rejected steps, Picard and linear iterations, steps used, max error."""
        return self.clock.counters.as_dict()

    # -- stepping -------------------------------------------------------------------------------
    def _solve(self, t: float, h: float, scheme: str) -> None:
        clock = self.clock
        if self._step_scheme is not None:
            scheme = self._step_scheme(t, h, scheme)
        self.problem.prepare(t, h, scheme)
        system = self.system
        guess = None
        ratio = h / clock.h_prev if clock.h_prev > 0.0 else math.inf
        if clock.counters.steps > 0 and ratio <= MAX_EXTRAPOLATION_RATIO:
            guess = system.C_old + ratio * (system.C_old - system.C_older)
        system.dt.value = h
        linear_before = system.linear_iterations
        clock.counters.picard += system.solve(scheme=scheme, guess=guess)
        clock.counters.linear += system.linear_iterations - linear_before

    def _norm(self, diff: np.ndarray) -> float:
        own = diff[: self.system.n_owned]
        comm = self.system.comm
        if self.control.norm == "max":
            return comm.allreduce(float(np.abs(own).max(initial=0.0)), op=MPI.MAX)
        total = comm.allreduce(float(np.sum(own**2)), op=MPI.SUM)
        count = comm.allreduce(own.size, op=MPI.SUM)
        return math.sqrt(total / max(count, 1))

    def _fixed_step(self, h: float) -> None:
        scheme = self.control.scheme
        clock = self.clock
        restart = (self.problem.restarted or clock.counters.steps == 0
                   or abs(h - clock.h_prev) > 1e-12 * h)
        self._solve(clock.t, h, "euler" if scheme == "bdf2" and restart else scheme)
        self.problem.accept(clock.t + h)

    def _adaptive_step(self, h: float, t_end: float) -> tuple[float, float]:
        """One accepted step by step doubling; returns (step taken, error estimate)."""
        control, problem, clock = self.control, self.problem, self.clock
        p = control.order
        span = max(t_end - clock.t_start, h)
        t = clock.t
        while True:
            snap, h_prev = problem.snapshot(), clock.h_prev
            try:
                self._solve(t, h, control.scheme)
                C_full = self.system.C.copy()
                problem.cancel()
                self._solve(t, 0.5 * h, control.scheme)
                problem.accept(t + 0.5 * h, final=False)
                clock.h_prev = 0.5 * h
                self._solve(t + 0.5 * h, 0.5 * h, control.scheme)
                err = self._norm(self.system.C - C_full) / (2**p - 1)
            except FemsegError as error:
                if error.field != "numerics.picard":
                    raise
                err = math.inf
            ratio = err * span / (control.tol * h)
            if ratio <= 1.0:
                problem.accept(t + h)
                return h, err
            problem.restore(snap)
            clock.h_prev = h_prev
            clock.counters.rejected += 1
            factor = control.min_shrink if not math.isfinite(ratio) else ratio ** (-1.0 / p)
            h *= max(control.min_shrink, control.safety * factor)
            if h < control.dt_min:
                raise FemsegError(
                    "tol", f"adaptive step fell below dt_min = {control.dt_min:g} at t = "
                    f"{clock.t:g}", "a larger tolerance or dt_min",
                )

    def _advance_to(self, t_stop: float, t_end: float) -> None:
        control, clock = self.control, self.clock
        h_nominal = clock.h_try
        h = min(h_nominal, t_stop - clock.t)
        clipped = h < h_nominal
        if t_stop - (clock.t + h) < 1e-9 * h:
            h = t_stop - clock.t
        if control.adaptive:
            h, err = self._adaptive_step(h, t_end)
            span = max(t_end - clock.t_start, h)
            ratio = err * span / (control.tol * h)
            p = control.order
            grow = control.max_growth if ratio == 0.0 else control.safety * ratio ** (-1.0 / p)
            h_next = h * min(control.max_growth, max(control.min_shrink, grow))
            clock.h_try = min(control.dt_max, max(h_next, h_nominal) if clipped else h_next)
            clock.counters.error_max = max(clock.counters.error_max, err)
        else:
            if self._step_length is not None:
                h = self._step_length(clock.t, h, t_stop)
            self._fixed_step(h)
            clock.h_prev = h
        clock.t = t_stop if t_stop - (clock.t + h) < 1e-9 * h else clock.t + h
        counters = clock.counters
        counters.steps += 1
        counters.dt_used_min = min(counters.dt_used_min, h)
        counters.dt_used_max = max(counters.dt_used_max, h)

    # -- checkpoints ----------------------------------------------------------------------------
    def _checkpoint(self) -> None:
        policy, clock, system = self.policy, self.clock, self.system
        arrays, problem_meta = self.problem.checkpoint_state()
        extra_meta: dict[str, Any] = {}
        if self._get_state is not None:
            extra_arrays, extra_meta = self._get_state()
            arrays = {**arrays, **{f"extra/{name}": a for name, a in extra_arrays.items()}}
        counters = clock.counters
        meta = {
            "config_hash": policy.config_hash,
            "scheme": self.control.scheme,
            "n_species": system.n,
            "t": clock.t, "t_start": clock.t_start, "h_try": clock.h_try, "h_prev": clock.h_prev,
            "next_output": clock.next_output, "stopped": clock.stopped,
            "counters": counters.as_dict(),
            "problem": problem_meta,
            "extra": extra_meta,
        }
        target = Path(policy.directory) / f"step_{counters.steps:08d}.npz"
        save_checkpoint(target, DofKeys(system.V), arrays, meta)
        clock.last_checkpoint = counters.steps
        self.checkpoints_written += 1
        if system.comm.rank == 0:
            files = sorted(Path(policy.directory).glob("step_*.npz"))
            for old in files[: -policy.keep]:
                old.unlink(missing_ok=True)
        system.comm.barrier()

    def _resume(self) -> bool:
        policy = self.policy
        if policy is None:
            raise FemsegError("resume", "no checkpoint directory configured", "a checkpoint policy")
        comm = self.system.comm
        path = latest_checkpoint(policy.directory, comm=comm)
        if path is None:
            return False
        meta = read_checkpoint_meta(path, comm=comm)
        if meta["config_hash"] != policy.config_hash:
            raise FemsegError("resume", f"{path.name} was written with a different configuration",
                              "the configuration of the interrupted run (or start afresh)")
        if meta["scheme"] != self.control.scheme or meta["n_species"] != self.system.n:
            raise FemsegError("resume", f"{path.name} has another scheme or species count",
                              f"scheme {meta['scheme']}, {meta['n_species']} species")
        problem_meta = meta.get("problem", {})
        self.problem.resume_domain(problem_meta)
        arrays, _ = load_checkpoint(path, DofKeys(self.system.V))
        self.problem.load_state(arrays, problem_meta)
        clock = self.clock
        clock.t, clock.t_start = meta["t"], meta["t_start"]
        clock.h_try, clock.h_prev = meta["h_try"], meta["h_prev"]
        clock.next_output, clock.stopped = meta["next_output"], meta["stopped"]
        clock.last_checkpoint = meta["counters"]["steps"]
        counters = dict(meta["counters"])
        if counters["dt_used_min"] is None:
            counters["dt_used_min"] = math.inf
        clock.counters = _Counters(**counters)
        if self._set_state is not None:
            extra = {k.removeprefix("extra/"): a for k, a in arrays.items()
                     if k.startswith("extra/")}
            self._set_state(extra, meta["extra"])
        self.resumed_from = path
        return True

    # -- driver ---------------------------------------------------------------------------------
    def run(
        self,
        t_end: float,
        *,
        outputs: Sequence[float] = (),
        on_output: Callable[[int, float, TimeStepper], bool | None] | None = None,
        on_step: Callable[[TimeStepper], None] | None = None,
        resume: bool = False,
        stops: Sequence[float] = (),
    ) -> dict[str, Any]:
        """Advance from the current state (``system.C_old``) to ``t_end``.

        Args:
            t_end: final time (> current time unless resuming a finished run).
            outputs: output times in ``[t, t_end]``; each is hit exactly.
            stops: further times hit exactly without an output (e.g. the feed switches of a
                modulated heap, where the kinematics jump).
            on_output: ``on_output(k, t, stepper)`` at output ``k``; returning ``True`` stops the
                run there (e.g. a steady state was detected).
            on_step: called after every accepted step (progress bars, or a simulated kill).
            resume: continue from the newest checkpoint of the policy, if there is one.

        Returns:
            Counters (steps, rejected, Picard and linear iterations, steps used), the final time,
            whether the run stopped early, and the checkpoint it resumed from.
        """
        clock = self.clock
        resumed = self._resume() if resume else False
        if not resumed:
            clock.t_start = clock.t
            self.system.C[:] = self.system.C_old
        t_end = require_range("t_end", t_end, clock.t, None)
        times = sorted({float(t) for t in outputs})
        for k, t_out in enumerate(times):
            require_range(f"outputs[{k}]", t_out, clock.t_start, t_end)
        stopped = clock.stopped
        while (not stopped and clock.next_output < len(times)
               and times[clock.next_output] <= clock.t):
            k = clock.next_output
            clock.next_output += 1
            if on_output is not None and on_output(k, times[k], self):
                stopped = True
                break
        breaks = np.array(sorted({float(t) for t in stops if clock.t_start < t < t_end}))
        while not stopped and clock.t < t_end:
            t_stop = times[clock.next_output] if clock.next_output < len(times) else t_end
            ahead = breaks[breaks > clock.t + 1e-12 * max(1.0, abs(clock.t))]
            if ahead.size and ahead[0] < t_stop:
                t_stop = float(ahead[0])
            self._advance_to(t_stop, t_end)
            if on_step is not None:
                on_step(self)
            if clock.next_output < len(times) and clock.t >= times[clock.next_output]:
                k = clock.next_output
                clock.next_output += 1
                stopped = bool(on_output is not None and on_output(k, clock.t, self))
            clock.stopped = stopped
            if self.policy is not None and clock.counters.steps % self.policy.every == 0:
                self._checkpoint()
        clock.stopped = stopped
        if self.policy is not None and clock.last_checkpoint != clock.counters.steps:
            self._checkpoint()
        return {
            **self.counters,
            "t": clock.t,
            "stopped_early": stopped,
            "resumed_from": None if self.resumed_from is None else str(self.resumed_from),
        }
