"""User-facing errors and the exit statuses of a run.

Every invalid input is reported as a :class:`FemsegError` that names the offending field (a dotted
key path for scene files, e.g. ``mixture.sizes``) and the allowed range, so that a user never sees
a PETSc or UFL traceback for a bad parameter. A run that started but whose results failed a check
(bounds, sum-c drift, budgets) or whose solver failed ends with :class:`RunFailed`; Ctrl-C ends it
with :class:`RunInterrupted`. The CLI prints ``str(error)`` once (rank 0) and exits with
:data:`EXIT_BAD_INPUT` (2), :data:`EXIT_FAILED` (3) or :data:`EXIT_INTERRUPTED` (130)
(:func:`exit_status`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any


EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_FAILED = 3
EXIT_INTERRUPTED = 130


class FemsegError(ValueError):
    """Invalid input or a run that cannot proceed, with the field and allowed range named.

    Attributes:
        field: dotted name of the offending input (``"D"``, ``"mixture.a_min"``, ...).
        allowed: human-readable description of what would have been accepted.
    """

    def __init__(self, field: str, message: str, allowed: str | None = None) -> None:
        self.field = field
        self.message = message
        self.allowed = allowed
        text = f"{field}: {message}"
        if allowed:
            text += f" (allowed: {allowed})"
        super().__init__(text)

    def __reduce__(self):
        """Picklable (sent between ranks, e.g. by ``comm.allgather``) with its fields."""
        return type(self), (self.field, self.message, self.allowed)


class RunFailed(RuntimeError):
    """A run that started but did not produce trustworthy results (exit status 3).

    Raised on every rank of the run when a check failed (the message names the check, its value,
    its limit and what to change) or when the run itself failed (a solver, a write, any error
    after the run started). The run's outputs are kept and ``summary.json`` says ``"failed"``.

    Attributes:
        checks: names of the failed checks (empty for a solver or other failure).
        hint: what to change, if known.
    """

    def __init__(self, message: str, *, checks: tuple[str, ...] = (), hint: str = "") -> None:
        self.checks = tuple(checks)
        self.hint = hint
        super().__init__(message)


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C (SIGINT) or SIGTERM (exit status 130); outputs so far are kept."""


def exit_status(error: BaseException | None) -> int:
    """Exit status of a command that ended with ``error`` (``None``: success).

    0 complete, 2 bad input (:class:`FemsegError`), 3 failed checks / solver or any other failure
    (:class:`RunFailed`), 130 interrupted (:class:`KeyboardInterrupt`).
    """
    if error is None:
        return EXIT_OK
    if isinstance(error, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    if isinstance(error, FemsegError):
        return EXIT_BAD_INPUT
    return EXIT_FAILED


def format_values(values: Iterable[Any]) -> str:
    """Plain text of numbers for messages, ``[0.5, 0.25]`` (never ``[np.float64(0.5), ...]``)."""
    return "[" + ", ".join(f"{float(v):g}" for v in values) + "]"


def _fmt(value: float) -> str:
    return f"{value:g}"


def require_finite(field: str, value: Any) -> float:
    """Return ``float(value)``; raise if it is not a finite real number."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise FemsegError(
            field, f"expected a number, got {value!r}", "a finite real number"
        ) from None
    if not math.isfinite(x):
        raise FemsegError(field, f"got {value!r}", "a finite real number")
    return x


def require_range(
    field: str,
    value: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    units: str = "",
) -> float:
    """Return ``float(value)`` if it is finite and inside the interval, else raise.

    Args:
        field: name reported in the error.
        value: the value to check.
        lo, hi: bounds (``None`` for unbounded).
        lo_open, hi_open: exclude the bound itself.
        units: appended to the allowed-range text, e.g. ``"mm^2/s"``.
    """
    x = require_finite(field, value)
    left = "(" if lo_open or lo is None else "["
    right = ")" if hi_open or hi is None else "]"
    low = "-inf" if lo is None else _fmt(lo)
    high = "inf" if hi is None else _fmt(hi)
    interval = f"{left}{low}, {high}{right}"
    if units:
        interval += f" {units}"
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise FemsegError(field, f"got {x:g}", interval)
    if hi is not None and (x > hi or (hi_open and x == hi)):
        raise FemsegError(field, f"got {x:g}", interval)
    return x


def require_positive(field: str, value: Any, *, units: str = "") -> float:
    """Return ``float(value)`` if it is finite and strictly positive."""
    return require_range(field, value, 0.0, None, lo_open=True, units=units)


def require_choice(field: str, value: Any, choices: Iterable[str]) -> str:
    """Return ``value`` if it is one of ``choices`` (strings), else raise listing them."""
    options = list(choices)
    if not isinstance(value, str) or value not in options:
        raise FemsegError(field, f"unknown value {value!r}", "one of " + ", ".join(options))
    return value


def require_int(field: str, value: Any, lo: int | None = None, hi: int | None = None) -> int:
    """Return ``value`` as an int if it is an integer inside ``[lo, hi]``."""
    if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
        raise FemsegError(field, f"expected an integer, got {value!r}", "an integer")
    require_range(field, value, lo, hi)
    return int(value)


def require_finite_array(field: str, values: Sequence[Any]) -> list[float]:
    """Return the values as floats; raise naming ``field[k]`` for the first non-finite entry."""
    out = []
    for k, v in enumerate(values):
        out.append(require_finite(f"{field}[{k}]", v))
    return out
