"""Run output: the output directory, atomic writers, the run summary, field output and plots.

Every run writes into one :class:`OutputDir`: ``summary.json`` (through :class:`Summary`), VTX
field output readable by ParaView (:class:`FieldWriter`), CSV profiles and PNG figures. Rank 0
writes files; the writers may be called on every rank (other ranks only validate and return),
so scene code does not need ``if comm.rank == 0`` guards. Files are written to a temporary file
in the same directory and moved into place with :func:`os.replace`, so a killed run never leaves
a half-written file. A NaN or inf reaching an output is a bug and raises
:class:`~femseg.errors.FemsegError` (field ``"output"``).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import csv
import io
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from mpi4py import MPI

from dolfinx import fem, io as dio
from femseg.errors import FemsegError

__all__ = [
    "FieldWriter",
    "atomic_write_bytes",
    "OutputDir",
    "Summary",
    "jsonable",
    "new_figure",
    "plot_field",
    "rgb_composite",
]

# Fig. 2.4 colouring: large = blue, medium = red, small = yellow.
LARGE_RGB = np.array([0.0, 0.0, 1.0])
MEDIUM_RGB = np.array([1.0, 0.0, 0.0])
SMALL_RGB = np.array([1.0, 1.0, 0.0])


def _bcast_error(comm: MPI.Comm, message: str | None) -> None:
    """Broadcast rank 0's error message (or ``None``) and raise it on every rank."""
    message = comm.bcast(message, root=0)
    if message is not None:
        raise FemsegError("out", message, "an empty or new directory, or pass --overwrite")


def atomic_write_bytes(target: Path, data: bytes) -> None:
    """Write ``data`` to ``target`` atomically: a temporary file in the same folder, fsync, rename.

    A reader (or a run killed mid-write) sees either the old file or the new one, never a part.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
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

    Create it with :meth:`create`. The write methods are no-ops on ranks other than 0 apart
    from validation, which runs on every rank so that bad data raises everywhere.
    """

    def __init__(self, path: Path, comm: MPI.Comm) -> None:
        self.path = path
        self.comm = comm

    @classmethod
    def create(cls, path: str | Path, *, overwrite: bool = False, comm: MPI.Comm) -> OutputDir:
        """Create the run directory (collective on ``comm``).

        Args:
            path: directory to create (parents are created as needed).
            overwrite: replace an existing non-empty directory, but only one that holds a
                ``summary.json`` (i.e. an earlier femseg run); anything else is refused.
            comm: communicator of the run; rank 0 touches the file system.

        Raises:
            FemsegError: on every rank, if the directory exists, is non-empty and ``overwrite``
                is false, or cannot be created.
        """
        path = Path(path).absolute()
        message = None
        if comm.rank == 0:
            try:
                if path.exists() and not path.is_dir():
                    message = f"{str(path)!r} exists and is not a directory"
                elif path.is_dir() and any(path.iterdir()):
                    if not overwrite:
                        message = f"{str(path)!r} exists and is not empty; pass --overwrite"
                    elif not (path / "summary.json").is_file():
                        message = f"{str(path)!r} is not a femseg output directory; not replacing"
                    else:
                        shutil.rmtree(path)
                path.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                message = message or f"cannot create {str(path)!r}: {err.strerror}"
        _bcast_error(comm, message)
        return cls(path, comm)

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

    ``status`` is ``"running"`` until :meth:`complete` or :meth:`fail`; used as a context manager
    it completes on normal exit and records the error on an exception (which propagates).
    ``ranks``, ``started_utc`` and ``wall_time_s`` are filled in automatically. Values are taken
    from rank 0 (call :meth:`set` with the same values on all ranks, e.g. after an allreduce).
    """

    def __init__(self, out: OutputDir, *, name: str = "summary.json") -> None:
        self.out = out
        self.name = name
        self._start = time.perf_counter()
        self.data: dict[str, Any] = {
            "status": "running",
            "ranks": out.comm.size,
            "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        self.flush()

    def set(self, **fields: Any) -> None:
        """Add or replace top-level entries (not written until :meth:`flush`)."""
        self.data.update(fields)

    def __setitem__(self, key: str, value: Any) -> None:
        self.data[key] = value

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def flush(self) -> Path:
        """Rewrite ``summary.json`` with the current entries and elapsed wall time."""
        self.data["wall_time_s"] = time.perf_counter() - self._start
        return self.out.write_json(self.name, self.data)

    def complete(self, **fields: Any) -> Path:
        """Mark the run complete, add ``fields`` and flush."""
        self.set(**fields, status="complete")
        return self.flush()

    def fail(self, error: BaseException | str) -> Path:
        """Mark the run failed with the error text and flush."""
        self.set(status="failed", error=str(error) or type(error).__name__)
        return self.flush()

    def __enter__(self) -> Summary:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if exc is None:
            self.complete()
        else:
            self.fail(exc)


class FieldWriter:
    """VTX (ADIOS2) time-series output of finite-element functions, readable by ParaView.

    Wraps :class:`dolfinx.io.VTXWriter`. All functions must share one mesh and one
    (discontinuous) Lagrange element and have distinct names (the names ParaView shows).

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
        self.path = path
        self.functions = functions
        policy = dio.VTXMeshPolicy.update if moving_mesh else dio.VTXMeshPolicy.reuse
        self._writer = dio.VTXWriter(comm, path, functions, engine=engine, mesh_policy=policy)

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
        """Close the file (collective)."""
        self._writer.close()

    def __enter__(self) -> FieldWriter:
        return self

    def __exit__(self, *args: Any) -> None:
        self.close()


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
