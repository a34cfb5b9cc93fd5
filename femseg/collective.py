"""Ending an MPI job together: an error on any rank reaches every rank, or ends the job.

A rank that raises while the others wait in a collective (an ``Allreduce`` inside a solve, a
barrier) would leave them waiting forever. :func:`settle` is called by every rank at the end of a
block of work, whether it raised or not:

1. each rank enters a non-blocking barrier (``Ibarrier``) on a private duplicate of the run's
   communicator, so the protocol never matches a collective of the run itself;
2. a rank that finished normally waits for the barrier (a healthy rank has nothing better to do;
   if another rank aborts the job, MPI ends this one too);
3. a rank that raised waits at most ``grace`` seconds. If every rank arrives, the ranks exchange
   their errors (``allgather``) and each rank learns the same list: the caller raises the same
   error everywhere and rank 0 alone reports it. If some rank does not arrive (it is blocked in a
   collective the failing rank will never join), :func:`settle` returns ``None`` and the caller
   records the failure from this rank and calls :func:`abort`, which ends every rank of the job.

Ctrl-C while waiting is caught and turns this rank's outcome into an interruption.

Example::

    guard = Settler(comm)
    try:
        work()
        error = None
    except BaseException as err:
        error = err
    outcomes = guard.settle(error)          # None: the others are unreachable
    guard.free()
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass

from mpi4py import MPI

from femseg.errors import (
    EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, FemsegError, RunFailed, RunInterrupted,
)

__all__ = ["GRACE_S", "Outcome", "Settler", "abort", "outcome_of"]

GRACE_S = float(os.environ.get("FEMSEG_ABORT_GRACE", "10"))
"""Seconds a failing rank waits for the others before it aborts the job (env FEMSEG_ABORT_GRACE)."""
ABORT_DRAIN_S = 0.5
"""Seconds between the failing rank's message and ``MPI_Abort`` (the launcher delivers it)."""


@dataclass(frozen=True, slots=True)
class Outcome:
    """How one rank's block of work ended (picklable, exchanged between ranks).

    Attributes:
        kind: ``"bad_input"`` (FemsegError), ``"failed"`` (RunFailed or any other exception) or
            ``"interrupted"`` (KeyboardInterrupt).
        type: the exception's class name.
        message: its text.
        field, allowed: a FemsegError's field and allowed range (else ``None``).
        checks: a RunFailed's failed checks.
        hint: a RunFailed's hint.
        rank: the rank it happened on.
    """

    kind: str
    type: str
    message: str
    field: str | None = None
    allowed: str | None = None
    checks: tuple[str, ...] = ()
    hint: str = ""
    rank: int = 0

    @property
    def status(self) -> int:
        """The exit status of this outcome (2, 3 or 130)."""
        return {"bad_input": EXIT_BAD_INPUT, "interrupted": EXIT_INTERRUPTED}.get(
            self.kind, EXIT_FAILED)

    def error(self) -> BaseException:
        """An exception equivalent to the original one, for ranks that did not raise it."""
        if self.kind == "bad_input":
            err = FemsegError(self.field or "input", "", self.allowed)
            err.args = (self.message,)
            return err
        if self.kind == "interrupted":
            return RunInterrupted(self.message)
        return RunFailed(self.message, checks=self.checks, hint=self.hint)


def outcome_of(error: BaseException | None, rank: int = 0) -> Outcome | None:
    """The :class:`Outcome` of ``error`` (``None`` for success)."""
    if error is None:
        return None
    message = str(error) or type(error).__name__
    if isinstance(error, KeyboardInterrupt):
        return Outcome("interrupted", type(error).__name__, message, rank=rank)
    if isinstance(error, FemsegError):
        return Outcome("bad_input", type(error).__name__, message, field=error.field,
                       allowed=error.allowed, rank=rank)
    if isinstance(error, RunFailed):
        return Outcome("failed", type(error).__name__, message, checks=error.checks,
                       hint=error.hint, rank=rank)
    return Outcome("failed", type(error).__name__, f"{type(error).__name__}: {message}",
                   rank=rank)


class Settler:
    """The settle protocol of the module docstring on a private duplicate of ``comm``.

    Create it (collective) where every rank is in step, e.g. at the start of a run; call
    :meth:`settle` once at the end on every rank, then :meth:`free`.

    Args:
        comm: the run's communicator.
        grace: seconds a failing rank waits for the others (default :data:`GRACE_S`).
    """

    def __init__(self, comm: MPI.Comm, *, grace: float = GRACE_S) -> None:
        self.comm = comm
        self.grace = grace
        self._dup = comm.Dup() if comm.size > 1 else None

    def settle(self, error: BaseException | None) -> list[Outcome | None] | None:
        """Every rank's outcome, in rank order; ``None`` if this rank raised and some rank did
        not arrive within the grace period (the caller must then :func:`abort`).

        A Ctrl-C while waiting becomes this rank's outcome (``"interrupted"``).
        """
        mine = outcome_of(error, self.comm.rank)
        if self._dup is None:
            return [mine]
        request = self._dup.Ibarrier()
        deadline = None if mine is None else time.monotonic() + self.grace
        pause = 1e-4
        while True:
            try:
                if request.Test():
                    break
                if deadline is not None and time.monotonic() > deadline:
                    return None
                time.sleep(pause)
                pause = min(2.0 * pause, 0.01)
            except KeyboardInterrupt as err:
                mine = outcome_of(err, self.comm.rank)
                deadline = time.monotonic() + self.grace
        return self._dup.allgather(mine)

    def free(self) -> None:
        """Free the private communicator (after :meth:`settle` completed on every rank)."""
        if self._dup is not None:
            self._dup.Free()
            self._dup = None


def abort(outcome: Outcome, *, note: str = "") -> None:
    """Print ``outcome`` from this rank and end every rank of the job with its exit status.

    Used when this rank failed and the others cannot be reached (they wait in a collective).
    """
    where = f" (rank {outcome.rank}; the other ranks did not respond and were stopped)"
    label = "interrupted" if outcome.kind == "interrupted" else "error"
    print(f"femseg: {label}: {outcome.message}{where}{note}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    # MPI_Abort tears the job down at once; the launcher forwards a rank's stderr asynchronously
    # and can drop the line just written (seen in a fresh-clone test run: exit 3, empty stderr).
    time.sleep(ABORT_DRAIN_S)
    MPI.COMM_WORLD.Abort(outcome.status)
