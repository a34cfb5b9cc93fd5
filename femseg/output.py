"""Run output: the output directory, atomic writers, the run summary, field output and plots.

Every run writes into one :class:`OutputDir`: ``summary.json`` (through :class:`Summary`), VTX
field output readable by ParaView (:class:`FieldWriter`), CSV profiles and PNG figures. Rank 0
writes files; the writers may be called on every rank (other ranks only validate and return),
so scene code does not need ``if comm.rank == 0`` guards. Files are written to a temporary file
in the same directory and moved into place with :func:`os.replace`, so a killed run never leaves
a half-written file; they are readable by others (mode 0666 minus the umask, like any file the
user creates). A VTX ``.bp`` series is written under a hidden temporary name and renamed when it
is closed, so a killed run leaves no ``.bp`` that looks complete. A NaN or inf reaching an
output is a bug and raises :class:`~femseg.errors.FemsegError` (field ``"output"``).

Ownership of a directory. :meth:`OutputDir.create` (and :meth:`OutputDir.open` for a resume)
take an exclusive lock, an ``flock`` on ``<dir>/.femseg.lock`` held by rank 0 until
:meth:`OutputDir.release` or the end of the process (the kernel drops it when the process dies,
even by ``kill -9``). A second run into the same directory is refused, and so is ``--overwrite``
of a directory a live run holds. The lock file records the pid, host and *producer* (``femseg
run``, or a demo script's name): ``overwrite=True`` replaces only a directory written by the same
producer, so a demo script never silently replaces a ``femseg run`` output. :func:`run_state`
tells a live ``"running"`` summary from a stale one (a killed job's: the lock is free).

summary.json (:class:`Summary`): ``status`` (``running``, ``complete``, ``failed``,
``interrupted``), ``ranks``, ``started_utc``, ``wall_time_s``, ``process`` (``pid``, ``host``,
``heartbeat_utc``, rewritten at every flush), ``finished_utc`` once final, ``error`` and ``hint``
when failed or interrupted; the keys a scene run adds are listed in :mod:`femseg.scenes.base`.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import csv
import fcntl
import io
import json
import math
import os
import shutil
import socket
import sys
import tempfile
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from mpi4py import MPI

from dolfinx import fem, io as dio
from femseg.errors import FemsegError

if TYPE_CHECKING:  # matplotlib is imported when a figure is made (0.3-0.4 s of start-up)
    from matplotlib.figure import Figure

__all__ = [
    "FieldWriter",
    "atomic_write_bytes",
    "OutputDir",
    "Summary",
    "jsonable",
    "new_figure",
    "plot_field",
    "rgb_composite",
    "run_state",
]

# Fig. 2.4 colouring: large = blue, medium = red, small = yellow.
LARGE_RGB = np.array([0.0, 0.0, 1.0])
MEDIUM_RGB = np.array([1.0, 0.0, 0.0])
SMALL_RGB = np.array([1.0, 1.0, 0.0])


LOCK_NAME = ".femseg.lock"
"""Lock file of an output directory (an ``flock`` held by the run's rank 0; JSON record inside)."""


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


FILE_MODE = 0o666 & ~_umask()
"""Mode of every file femseg writes: readable by others unless the user's umask says otherwise."""

_HELD: dict[str, int] = {}  # directory -> file descriptor of its lock, held by this process


def _bcast_error(comm: MPI.Comm, message: str | None,
                 allowed: str = "an empty or new directory, or pass --overwrite") -> None:
    """Broadcast rank 0's error message (or ``None``) and raise it on every rank."""
    message = comm.bcast(message, root=0)
    if message is not None:
        raise FemsegError("out", message, allowed)


def default_producer() -> str:
    """Name of the running program (``chute_fig24.py``, ``pytest``) for :class:`OutputDir`."""
    arg = Path(sys.argv[0]) if sys.argv and sys.argv[0] not in ("", "-c") else Path("python")
    return arg.parent.name if arg.name == "__main__.py" else arg.name


def _lock_record(directory: Path) -> dict[str, Any]:
    try:
        return json.loads((directory / LOCK_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _holder(directory: Path) -> dict[str, Any] | None:
    """The lock record of ``directory`` if another live process holds its lock, else ``None``."""
    if str(directory) in _HELD:
        return None
    try:
        fd = os.open(directory / LOCK_NAME, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _lock_record(directory)
    finally:
        os.close(fd)  # also drops the probe's shared lock
    return None


def _describe_holder(record: dict[str, Any]) -> str:
    who = record.get("producer", "femseg")
    return (f"a running {who} process (pid {record.get('pid', '?')} on "
            f"{record.get('host', '?')}, since {record.get('started_utc', '?')})")


def _acquire(directory: Path, producer: str) -> str | None:
    """Take the lock of ``directory`` for this process; a message naming the holder if taken."""
    key = str(directory)
    if key in _HELD:
        return None
    previous = _lock_record(directory)
    fd = os.open(directory / LOCK_NAME, os.O_RDWR | os.O_CREAT, FILE_MODE)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return f"{str(directory)!r} is being written by {_describe_holder(previous)}"
    record = {"producer": previous.get("producer", producer), "pid": os.getpid(),
              "host": socket.gethostname(),
              "started_utc": datetime.now(UTC).isoformat(timespec="seconds")}
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
    _HELD[key] = fd
    return None


def _release(directory: Path) -> None:
    fd = _HELD.pop(str(directory), None)
    if fd is not None:
        os.close(fd)


def run_state(directory: str | Path) -> dict[str, Any]:
    """What ``summary.json`` in ``directory`` says and whether a live process still owns it.

    Returns:
        ``{"status", "live", "stale", "process", "holder"}``: ``live`` if some process holds the
        directory's lock (this process included); ``stale`` if the summary says ``"running"``
        but nobody holds the lock (the run was killed; its pid and last heartbeat are in
        ``process``).
    """
    directory = Path(directory).absolute()
    try:
        summary = json.loads((directory / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        summary = {}
    live = str(directory) in _HELD or _holder(directory) is not None
    status = summary.get("status")
    return {"status": status, "live": live, "stale": status == "running" and not live,
            "process": summary.get("process"), "holder": _lock_record(directory) or None}


def atomic_write_bytes(target: Path, data: bytes) -> None:
    """Write ``data`` to ``target`` atomically: a temporary file in the same folder, fsync, rename.

    A reader (or a run killed mid-write) sees either the old file or the new one, never a part.
    The file gets :data:`FILE_MODE` (readable by others), not ``mkstemp``'s 0600.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, FILE_MODE)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class OutputDir:
    """The output directory of one run, shared by all ranks of ``comm``.

    Create it with :meth:`create` (a new run) or :meth:`open` (a resume); both lock it (see the
    module docstring). The write methods are no-ops on ranks other than 0 apart from
    validation, which runs on every rank so that bad data raises everywhere.

    Attributes:
        path: the absolute directory.
        comm: the run's communicator.
        fresh: the directory's content was created by this run (:meth:`create`), so a run
            rejected before it wrote anything may remove it (:meth:`discard_if_unused`).
        resume_command: the command that continues the run (set by the CLI; shown when a run
            is interrupted).
    """

    def __init__(self, path: Path, comm: MPI.Comm, *, fresh: bool = False) -> None:
        self.path = path
        self.comm = comm
        self.fresh = fresh
        self.resume_command: str | None = None

    @classmethod
    def create(cls, path: str | Path, *, overwrite: bool = False, comm: MPI.Comm,
               producer: str | None = None) -> OutputDir:
        """Create and lock the run directory (collective on ``comm``).

        Args:
            path: directory to create (parents are created as needed).
            overwrite: replace an existing non-empty directory, but only one that holds a
                femseg run (``summary.json`` or a lock file) written by the same ``producer``
                and not held by a live run; anything else is refused.
            comm: communicator of the run; rank 0 touches the file system.
            producer: who writes the directory (default: the program's name,
                :func:`default_producer`); the CLI passes ``"femseg run"``.

        Raises:
            FemsegError: on every rank (field ``out``), if the directory exists, is non-empty
                and ``overwrite`` is false, is held by a live run, was written by another
                producer, or cannot be created.
        """
        path = Path(path).absolute()
        producer = producer or default_producer()
        message = None
        if comm.rank == 0:
            try:
                message = _prepare(path, overwrite=overwrite, producer=producer)
                if message is None:
                    path.mkdir(parents=True, exist_ok=True)
                    message = _acquire(path, producer)
            except OSError as err:
                message = message or f"cannot create {str(path)!r}: {err.strerror}"
        _bcast_error(comm, message)
        return cls(path, comm, fresh=True)

    @classmethod
    def open(cls, path: str | Path, *, comm: MPI.Comm, producer: str | None = None) -> OutputDir:
        """Lock an existing run directory to continue the run in it (``--resume``; collective).

        Raises:
            FemsegError: on every rank, if it is not a directory or a live run holds it.
        """
        path = Path(path).absolute()
        message = None
        if comm.rank == 0:
            if not path.is_dir():
                message = f"{str(path)!r} is not a directory"
            else:
                try:
                    message = _acquire(path, producer or default_producer())
                except OSError as err:
                    message = f"cannot lock {str(path)!r}: {err.strerror}"
        _bcast_error(comm, message, "a directory no live run is writing")
        return cls(path, comm)

    def release(self) -> None:
        """Drop the directory's lock (collective; the end of the process drops it too)."""
        if self.comm.rank == 0:
            _release(self.path)

    def discard_if_unused(self) -> bool:
        """Remove a :attr:`fresh` directory that holds no output yet (collective).

        A run rejected before it wrote anything (bad input) leaves no directory behind.
        Returns whether the directory was removed.
        """
        removed = False
        if self.comm.rank == 0 and self.fresh and self.path.is_dir():
            if not [e for e in self.path.iterdir() if e.name != LOCK_NAME]:
                _release(self.path)
                shutil.rmtree(self.path, ignore_errors=True)
                removed = True
        return bool(self.comm.bcast(removed, root=0))

    def file(self, name: str) -> Path:
        """Absolute path of ``name`` (a relative path inside the directory)."""
        target = (self.path / name).resolve()
        if Path(name).is_absolute() or not target.is_relative_to(self.path.resolve()):
            raise FemsegError("output", f"{name!r} is outside the output directory")
        return target

    def _atomic_write(self, name: str, data: bytes) -> Path:
        target = self.file(name)
        if self.comm.rank == 0:
            atomic_write_bytes(target, data)
        return target

    def write_text(self, name: str, text: str) -> Path:
        """Write a UTF-8 text file atomically; return its path."""
        return self._atomic_write(name, text.encode("utf-8"))

    def write_json(self, name: str, obj: Any) -> Path:
        """Write ``obj`` as indented JSON atomically (see :func:`jsonable`); return its path."""
        text = json.dumps(jsonable(obj), indent=2, allow_nan=False)
        return self.write_text(name, text + "\n")

    def write_npz(self, name: str, **arrays: Any) -> Path:
        """Write NumPy arrays to a ``.npz`` file atomically; return its path."""
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return self._atomic_write(name, buffer.getvalue())

    def write_csv(
        self, name: str, header: Sequence[str], rows: Iterable[Sequence[Any]] | np.ndarray
    ) -> Path:
        """Write a CSV table atomically (floats at full precision); return its path.

        Args:
            name: file name, e.g. ``"profiles/x_0.5.csv"``.
            header: column names.
            rows: a 2-D array or an iterable of rows, each with ``len(header)`` entries.

        Raises:
            FemsegError: a row of the wrong length or a non-finite number.
        """
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(list(header))
        rows = rows.tolist() if isinstance(rows, np.ndarray) else rows
        for k, row in enumerate(rows):
            row = list(row)
            if len(row) != len(header):
                message = f"{name} row {k} has {len(row)} entries"
                raise FemsegError("output", message, f"{len(header)} entries")
            writer.writerow([_finite(f"{name} row {k}", v) for v in row])
        return self.write_text(name, buffer.getvalue())

    def save_figure(self, name: str, fig: Figure, *, dpi: int = 150) -> Path:
        """Save a matplotlib figure atomically (format from the suffix), then close it."""
        target = self.file(name)
        try:
            if self.comm.rank == 0:
                buffer = io.BytesIO()
                fig.savefig(buffer, format=target.suffix.lstrip(".") or "png", dpi=dpi)
                self._atomic_write(name, buffer.getvalue())
        finally:
            if "matplotlib.pyplot" in sys.modules:
                sys.modules["matplotlib.pyplot"].close(fig)
        return target


def _prepare(path: Path, *, overwrite: bool, producer: str) -> str | None:
    """Rank 0: make ``path`` ready for a new run (remove an earlier one); a refusal message."""
    if path.exists() and not path.is_dir():
        return f"{str(path)!r} exists and is not a directory"
    if not path.is_dir():
        return None
    holder = _holder(path)
    if holder is not None:
        return f"{str(path)!r} is being written by {_describe_holder(holder)}"
    if not [e for e in path.iterdir() if e.name != LOCK_NAME]:
        return None  # empty, or only the lock of a run killed before it wrote anything
    if not overwrite:
        return f"{str(path)!r} exists and is not empty; pass --overwrite"
    if not ((path / "summary.json").is_file() or (path / LOCK_NAME).is_file()):
        return f"{str(path)!r} is not a femseg output directory; not replacing"
    written_by = _lock_record(path).get("producer", producer)
    if written_by != producer:
        return (f"{str(path)!r} holds the output of {written_by!r}; not replacing it with the "
                f"output of {producer!r} (choose another output directory, or remove it)")
    _release(path)
    shutil.rmtree(path)
    return None


def _finite(where: str, value: Any) -> Any:
    if isinstance(value, float | np.floating) and not math.isfinite(value):
        raise FemsegError("output", f"non-finite value {value!r} at {where}", "finite numbers")
    return value.item() if isinstance(value, np.generic) else value


def jsonable(obj: Any, where: str = "") -> Any:
    """Convert ``obj`` to JSON types: mappings, sequences, NumPy scalars/arrays, paths.

    Raises:
        FemsegError: a NaN or inf anywhere (named by its key path), or an unsupported type.
    """
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v, f"{where}.{k}" if where else str(k)) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    if isinstance(obj, list | tuple):
        return [jsonable(v, f"{where}[{k}]") for k, v in enumerate(obj)]
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, str | bool | int | float | np.generic):
        return _finite(where or "(top level)", obj)
    raise FemsegError("output", f"cannot write {type(obj).__name__} at {where}", "JSON values")


class Summary:
    """Accumulates the run summary and rewrites ``summary.json`` atomically on :meth:`flush`.

    ``status`` is ``"running"`` until :meth:`complete`, :meth:`fail` or :meth:`interrupt`; used
    as a context manager it completes on normal exit and records the error on an exception (which
    propagates). ``ranks``, ``started_utc``, ``wall_time_s`` and ``process`` (pid, host and the
    heartbeat time of the last flush) are filled in automatically. Values are taken from rank 0
    (call :meth:`set` with the same values on all ranks, e.g. after an allreduce).

    Args:
        out: the run directory.
        name: file name.
        write: write the initial ``"running"`` summary now (default) or at the first flush.
    """

    def __init__(self, out: OutputDir, *, name: str = "summary.json", write: bool = True) -> None:
        self.out = out
        self.name = name
        self._start = time.perf_counter()
        self.data: dict[str, Any] = {
            "status": "running",
            "ranks": out.comm.size,
            "started_utc": _now(),
            "process": {"pid": os.getpid(), "host": socket.gethostname()},
        }
        if write:
            self.flush()

    def set(self, **fields: Any) -> None:
        """Add or replace top-level entries (not written until :meth:`flush`)."""
        self.data.update(fields)

    def __setitem__(self, key: str, value: Any) -> None:
        self.data[key] = value

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def flush(self, *, local: bool = False) -> Path:
        """Rewrite ``summary.json`` with the current entries, wall time and heartbeat.

        Args:
            local: write from this rank whatever its rank (used by a rank that must record a
                failure while the others are unreachable).
        """
        self.data["wall_time_s"] = time.perf_counter() - self._start
        self.data.setdefault("process", {})["heartbeat_utc"] = _now()
        if not local:
            return self.out.write_json(self.name, self.data)
        target = self.out.file(self.name)
        text = json.dumps(jsonable(self.data), indent=2, allow_nan=False)
        atomic_write_bytes(target, (text + "\n").encode("utf-8"))
        return target

    def complete(self, **fields: Any) -> Path:
        """Mark the run complete, add ``fields`` and flush."""
        self.set(**fields, status="complete", finished_utc=_now())
        return self.flush()

    def fail(self, error: BaseException | str, *, hint: str = "", local: bool = False) -> Path:
        """Mark the run failed with the error text (and what to change) and flush."""
        self.set(status="failed", error=str(error) or type(error).__name__,
                 finished_utc=_now())
        if hint:
            self.set(hint=hint)
        return self.flush(local=local)

    def interrupt(self, message: str, *, hint: str = "", local: bool = False) -> Path:
        """Mark the run interrupted (Ctrl-C), with how to continue it, and flush."""
        self.set(status="interrupted", error=message, finished_utc=_now())
        if hint:
            self.set(hint=hint)
        return self.flush(local=local)

    def __enter__(self) -> Summary:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if exc is None:
            self.complete()
        else:
            self.fail(exc)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


class FieldWriter:
    """VTX (ADIOS2) time-series output of finite-element functions, readable by ParaView.

    Wraps :class:`dolfinx.io.VTXWriter`. All functions must share one mesh and one
    (discontinuous) Lagrange element and have distinct names (the names ParaView shows).
    The series is written to a hidden ``.<name>.<token>.partial.bp`` beside ``path`` and renamed
    to ``path`` by :meth:`close` (replacing an earlier one), so a killed run leaves no ``.bp``
    that looks complete.

    Args:
        comm: communicator of the mesh.
        path: output path ending in ``.bp`` (a directory ADIOS2 creates).
        functions: the functions written at every :meth:`write`.
        engine: ADIOS2 engine (``"BP4"`` or ``"BP5"``).
        moving_mesh: rewrite the mesh geometry at every step (ALE scenes); otherwise the mesh is
            written once.
    """

    def __init__(
        self,
        comm: MPI.Comm,
        path: str | Path,
        functions: Sequence[fem.Function],
        *,
        engine: str = "BP4",
        moving_mesh: bool = True,
    ) -> None:
        path = Path(path)
        if path.suffix != ".bp":
            raise FemsegError("output", f"field output path {str(path)!r}", "a path ending in .bp")
        if engine not in ("BP4", "BP5"):
            raise FemsegError("output", f"unknown ADIOS2 engine {engine!r}", "BP4, BP5")
        functions = list(functions)
        if not functions:
            raise FemsegError("output", "no functions to write", "at least one Function")
        names = [f.name for f in functions]
        if len(set(names)) != len(names):
            raise FemsegError("output", f"function names repeat: {names}", "distinct names")
        space = functions[0].function_space
        for f in functions[1:]:
            same = f.function_space.mesh is space.mesh
            if not same or f.function_space.ufl_element() != space.ufl_element():
                raise FemsegError("output", f"{f.name!r} differs in mesh or element", "one space")
        self.comm = comm
        self.path = path.absolute()
        self.functions = functions
        token = uuid.uuid4().hex[:8] if comm.rank == 0 else None
        token = comm.bcast(token, root=0)
        self._partial = self.path.with_name(f".{path.stem}.{token}.partial.bp")
        policy = dio.VTXMeshPolicy.update if moving_mesh else dio.VTXMeshPolicy.reuse
        self._writer: Any = dio.VTXWriter(comm, self._partial, functions, engine=engine,
                                          mesh_policy=policy)

    def write(self, t: float) -> None:
        """Write all functions at time ``t`` (collective).

        Raises:
            FemsegError: on every rank, if any function holds a NaN or inf on any rank.
        """
        local = np.array([not np.isfinite(f.x.array).all() for f in self.functions], dtype=np.int8)
        bad = np.zeros_like(local)
        self.comm.Allreduce(local, bad, op=MPI.MAX)
        if bad.any():
            names = [f.name for f, b in zip(self.functions, bad, strict=True) if b]
            raise FemsegError("output", f"non-finite values in {names} at t={t:g}", "finite values")
        self._writer.write(float(t))

    def close(self) -> None:
        """Close the series and move it to :attr:`path` (collective; idempotent)."""
        if self._writer is None:
            return
        self._writer.close()
        self._writer = None
        self.comm.barrier()
        if self.comm.rank == 0:
            _replace_directory(self._partial, self.path)
        self.comm.barrier()

    def __enter__(self) -> FieldWriter:
        return self

    def __exit__(self, *args: Any) -> None:
        self.close()


def _replace_directory(source: Path, target: Path) -> None:
    """Rename ``source`` to ``target``, replacing an earlier ``target`` (file or directory)."""
    if target.exists():
        old = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.old")
        os.replace(target, old)
        os.replace(source, target)
        if old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink(missing_ok=True)
    else:
        os.replace(source, target)


def rgb_composite(
    c_large: np.ndarray, c_medium: np.ndarray | None, c_small: np.ndarray
) -> np.ndarray:
    """Concentration colouring of fig. 2.4: large = blue, medium = red, small = yellow.

    Colours blend linearly, ``rgb = sum_i c_i * colour_i``: an equal large/medium mix is purple,
    medium/small orange, all three brown. Concentrations are clipped to [0, 1] first.

    Args:
        c_large, c_medium, c_small: arrays of one shape; ``c_medium=None`` for bidisperse.

    Returns:
        Array of shape ``c_large.shape + (3,)`` with values in [0, 1].

    Raises:
        FemsegError: shapes differ or a value is not finite.
    """
    large = np.asarray(c_large, dtype=float)
    medium = np.zeros_like(large) if c_medium is None else np.asarray(c_medium, dtype=float)
    small = np.asarray(c_small, dtype=float)
    if not large.shape == medium.shape == small.shape:
        raise FemsegError("output", "concentration arrays differ in shape", "equal shapes")
    for label, c in (("c_large", large), ("c_medium", medium), ("c_small", small)):
        if not np.isfinite(c).all():
            raise FemsegError("output", f"non-finite values in {label}", "finite values")
    rgb = sum(
        np.clip(c, 0.0, 1.0)[..., None] * colour
        for c, colour in ((large, LARGE_RGB), (medium, MEDIUM_RGB), (small, SMALL_RGB))
    )
    return np.clip(rgb, 0.0, 1.0)


def new_figure(**kwargs: Any) -> Figure:
    """A matplotlib figure outside pyplot (no GUI backend, nothing to leak); see ``Figure``."""
    from matplotlib.figure import Figure

    return Figure(layout="constrained", **kwargs)


def plot_field(
    ax: Any,
    x: np.ndarray,
    z: np.ndarray,
    values: np.ndarray,
    *,
    label: str = "",
    cmap: str = "viridis",
    vmin: float | None = None,
    vmax: float | None = None,
    xlabel: str = "x",
    zlabel: str = "z",
) -> Any:
    """Plot a field sampled on a structured grid, with a colorbar.

    Args:
        ax: matplotlib axes.
        x: the ``nx`` grid abscissae; z: the ``nz`` ordinates.
        values: shape ``(nz, nx)`` scalars (colour-mapped, with a colorbar labelled ``label``)
            or ``(nz, nx, 3)`` RGB from :func:`rgb_composite` (shown as an image, no colorbar).
        label, cmap, vmin, vmax, xlabel, zlabel: plot options.

    Returns:
        The matplotlib artist.
    """
    x, z, values = np.asarray(x), np.asarray(z), np.asarray(values)
    if values.shape[:2] != (z.size, x.size) or values.ndim not in (2, 3):
        raise FemsegError("output", f"values of shape {values.shape}", f"({z.size}, {x.size}[, 3])")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(zlabel)
    if values.ndim == 3:
        return ax.pcolormesh(x, z, values, shading="nearest")
    artist = ax.pcolormesh(x, z, values, shading="nearest", cmap=cmap, vmin=vmin, vmax=vmax)
    ax.figure.colorbar(artist, ax=ax, label=label)
    return artist
