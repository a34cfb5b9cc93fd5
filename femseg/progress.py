"""Progress of long runs on rank 0: a bar on a terminal, plain lines otherwise (mpirun, logs).

Under ``mpirun`` the ranks' stderr is a pipe, not a terminal, so a carriage-return bar would
never show; there rank 0 prints one plain line at the first update, then every
``line_interval`` seconds, and a last line at the end::

    heap march: 40/200 (20%) x=0.200 elapsed 0:04 ETA 0:16
    heap march: done, 200/200 in 0:20

``enabled=False`` (the CLI's ``--quiet``) prints nothing. Example::

    with Progress(n_steps, comm=mesh.comm, label="tumbler") as bar:
        for step in range(n_steps):
            ...
            bar.update(t=f"{t:.2f}", its=its)

``heartbeat(info)`` (optional) is called at most every ``heartbeat_interval`` seconds on every
rank with ``{"step", "total", **postfix}``, e.g. to rewrite ``summary.json`` (the run's
heartbeat, :class:`femseg.scenes.base.SceneRun`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any, TextIO

from mpi4py import MPI

from femseg.errors import require_choice, require_int

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``m:ss`` (or ``h:mm:ss`` from one hour) of a non-negative number of seconds."""
    total = int(max(seconds, 0.0))
    hours, rest = divmod(total, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class Progress:
    """Progress of ``total`` updates written to ``stream`` (default stderr) on rank 0.

    Args:
        total: number of updates expected (>= 0).
        comm: communicator of the run; only its rank 0 writes.
        enabled: ``None`` (default) or ``True`` writes (``style`` decides how); ``False`` never
            writes (the CLI's ``--quiet``).
        label: text before the progress.
        stream: where to write (stderr by default).
        style: ``"auto"`` (a bar on a terminal, lines otherwise), ``"bar"`` or ``"lines"``.
        min_interval: minimum seconds between bar redraws (the last update always draws).
        line_interval: seconds between plain lines.
        width: bar width in characters.
        heartbeat: called with the progress state at most every ``heartbeat_interval`` s.
        heartbeat_interval: seconds between heartbeat calls.
    """

    def __init__(
        self,
        total: int,
        *,
        comm: MPI.Comm,
        enabled: bool | None = None,
        label: str = "",
        stream: TextIO | None = None,
        style: str = "auto",
        min_interval: float = 0.1,
        line_interval: float = 10.0,
        width: int = 30,
        heartbeat: Callable[[dict[str, Any]], None] | None = None,
        heartbeat_interval: float = 30.0,
    ) -> None:
        self.total = require_int("progress.total", total, 0)
        self.stream = sys.stderr if stream is None else stream
        require_choice("progress.style", style, ("auto", "bar", "lines"))
        if style == "auto":
            tty = bool(getattr(self.stream, "isatty", lambda: False)())
            style = "bar" if tty else "lines"
        self.style = style
        self.enabled = enabled is not False and comm.rank == 0
        self.label = label
        self.min_interval = min_interval
        self.line_interval = line_interval
        self.width = width
        self.count = 0
        self.heartbeat = heartbeat
        self.heartbeat_interval = heartbeat_interval
        self._start = time.perf_counter()
        self._last_draw = -float("inf")
        self._last_beat = time.perf_counter()
        self._drawn = False
        self._width_drawn = 0
        self._postfix: dict[str, Any] = {}

    def update(self, n: int = 1, **postfix: Any) -> None:
        """Advance by ``n`` and redraw, showing ``postfix`` as ``key=value`` pairs."""
        self.count += n
        self._postfix = postfix
        now = time.perf_counter()
        if self.heartbeat is not None and now - self._last_beat >= self.heartbeat_interval:
            self._last_beat = now
            self.heartbeat({"step": self.count, "total": self.total, **postfix})
        if not self.enabled:
            return
        if self.style == "lines":
            if not self._drawn or now - self._last_draw >= self.line_interval:
                self._last_draw = now
                self.stream.write(self.line(now - self._start, postfix) + "\n")
                self.stream.flush()
                self._drawn = True
            return
        if self.count < self.total and now - self._last_draw < self.min_interval:
            return
        self._last_draw = now
        line = self.render(now - self._start, postfix)
        self.stream.write("\r" + line.ljust(self._width_drawn))
        self._width_drawn = len(line)
        self.stream.flush()
        self._drawn = True

    def _fraction(self) -> float:
        return min(self.count / self.total, 1.0) if self.total else 1.0

    def _eta(self, elapsed: float) -> str:
        fraction = self._fraction()
        if 0 < fraction < 1:
            return f" ETA {format_duration(elapsed * (1 - fraction) / fraction)}"
        return ""

    @staticmethod
    def _extras(postfix: dict[str, Any]) -> str:
        return " ".join(f"{key}={value}" for key, value in postfix.items())

    def render(self, elapsed: float, postfix: dict[str, Any]) -> str:
        """The bar text for ``elapsed`` seconds, e.g. ``label [######----] 6/10 60% ETA 0:04``."""
        fraction = self._fraction()
        filled = round(fraction * self.width)
        bar = "#" * filled + "-" * (self.width - filled)
        text = f"{self.label} [{bar}] {self.count}/{self.total} {100 * fraction:3.0f}%"
        text += self._eta(elapsed)
        return f"{text} {self._extras(postfix)}".strip()

    def line(self, elapsed: float, postfix: dict[str, Any]) -> str:
        """One plain progress line, e.g. ``label: 6/10 (60%) t=0.6 elapsed 0:06 ETA 0:04``."""
        text = f"{self.label}: {self.count}/{self.total} ({100 * self._fraction():.0f}%)"
        extras = self._extras(postfix)
        if extras:
            text += f" {extras}"
        return f"{text} elapsed {format_duration(elapsed)}{self._eta(elapsed)}"

    def close(self) -> None:
        """End the bar's line, or print the last plain line, if anything was drawn."""
        if not self._drawn:
            return
        if self.style == "lines":
            elapsed = format_duration(time.perf_counter() - self._start)
            self.stream.write(f"{self.label}: done, {self.count}/{self.total} in {elapsed}\n")
        else:
            self.stream.write("\n")
        self.stream.flush()
        self._drawn = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *args: Any) -> None:
        self.close()
