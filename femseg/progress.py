"""A dependency-free text progress bar for long runs, shown on rank 0 only.

Example::

    with Progress(n_steps, comm=mesh.comm, label="tumbler") as bar:
        for step in range(n_steps):
            ...
            bar.update(t=f"{t:.2f}", its=its)
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

from mpi4py import MPI

from femseg.errors import require_int

__all__ = ["Progress"]


class Progress:
    """Progress bar written to ``stream`` (default stderr) with carriage returns.

    Args:
        total: number of updates expected (>= 0).
        comm: communicator of the run; only its rank 0 draws.
        enabled: ``None`` (default) draws when ``stream`` is a TTY; ``False`` never draws (the
            CLI's ``--quiet``); ``True`` always draws on rank 0.
        label: text before the bar.
        stream: where to draw (stderr by default).
        min_interval: minimum seconds between redraws (the last update always draws).
        width: bar width in characters.
    """

    def __init__(
        self,
        total: int,
        *,
        comm: MPI.Comm,
        enabled: bool | None = None,
        label: str = "",
        stream: TextIO | None = None,
        min_interval: float = 0.1,
        width: int = 30,
    ) -> None:
        self.total = require_int("progress.total", total, 0)
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled and comm.rank == 0
        self.label = label
        self.min_interval = min_interval
        self.width = width
        self.count = 0
        self._start = time.perf_counter()
        self._last_draw = -float("inf")
        self._drawn = False
        self._width_drawn = 0

    def update(self, n: int = 1, **postfix: Any) -> None:
        """Advance by ``n`` and redraw, showing ``postfix`` as ``key=value`` pairs."""
        self.count += n
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.count < self.total and now - self._last_draw < self.min_interval:
            return
        self._last_draw = now
        line = self.render(now - self._start, postfix)
        self.stream.write("\r" + line.ljust(self._width_drawn))
        self._width_drawn = len(line)
        self.stream.flush()
        self._drawn = True

    def render(self, elapsed: float, postfix: dict[str, Any]) -> str:
        """The bar text for ``elapsed`` seconds, e.g. ``label [######----] 6/10 60% ETA 0:04``."""
        fraction = min(self.count / self.total, 1.0) if self.total else 1.0
        filled = round(fraction * self.width)
        bar = "#" * filled + "-" * (self.width - filled)
        text = f"{self.label} [{bar}] {self.count}/{self.total} {100 * fraction:3.0f}%"
        if 0 < fraction < 1:
            remaining = int(elapsed * (1 - fraction) / fraction)
            text += f" ETA {remaining // 60}:{remaining % 60:02d}"
        extras = " ".join(f"{key}={value}" for key, value in postfix.items())
        return f"{text} {extras}".strip()

    def close(self) -> None:
        """End the line if anything was drawn."""
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *args: Any) -> None:
        self.close()
