"""Scene dispatcher and the ``femseg run`` / ``femseg sweep`` subcommands.

Scene contract: a module ``femseg.scenes.<kind>`` registers its schema at import
(:func:`femseg.config.register_schema`) and exposes
``run(config, out, *, comm, quiet=False, resume=False) -> dict`` that writes ``summary.json`` and
its other outputs into the :class:`~femseg.output.OutputDir` ``out``. :func:`run_scene` reads the
TOML's top-level ``scene = "<kind>"``, imports the module, validates the file, creates the output
directory (default ``runs/<scene-file-stem>``) and calls ``run``.

A sweep file is a scene file plus a ``[sweep]`` table whose keys are dotted parameter paths
(quoted TOML keys) mapped to lists of values; the cases are the Cartesian product (first key
slowest)::

    scene = "chute"
    [profile]
    kind = "linear"
    [sweep]
    "flow.Pe" = [10, 100, 1000]
    "mixture.sizes" = [[1, 1.4, 3], [1, 2, 3], [1, 2.6, 3]]

Every case is validated before anything runs, then the cases run side by side on split
communicators (:func:`femseg.sweep.run_cases`), each into ``<out>/case_NNN``; the sweep's own
``summary.json`` lists the cases, their swept values and their summaries. If the scene module
defines ``sweep_figure(out, cases, summaries, *, comm)``, it is called to gather one figure.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import itertools
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpi4py import MPI

from femseg.config import Params, load_scene, to_jsonable, validate
from femseg.errors import FemsegError

if TYPE_CHECKING:  # femseg.output imports DOLFINx: loaded only when a scene runs
    from femseg.output import OutputDir

__all__ = ["add_run", "add_sweep", "expand_sweep", "run_scene", "run_sweep",
           "run_sweep_table", "scene_module"]

_KIND = re.compile(r"^[a-z][a-z0-9_]*$")


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise FemsegError("scene", f"cannot read {str(path)!r}: {err.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise FemsegError("scene", f"{str(path)!r} is not valid TOML: {err}") from None


def scene_module(kind: Any):
    """Import ``femseg.scenes.<kind>`` (registering its schema); None if there is no such module."""
    if not isinstance(kind, str) or not _KIND.match(kind):
        return None
    try:
        return importlib.import_module(f"femseg.scenes.{kind}")
    except ModuleNotFoundError as err:
        if err.name == f"femseg.scenes.{kind}":
            return None
        raise


def _output_dir(path: Path, out: str | Path | None, *, overwrite: bool, resume: bool,
                comm: MPI.Comm) -> OutputDir:
    from femseg.output import OutputDir

    target = Path(out) if out is not None else Path("runs") / path.stem
    if resume and target.is_dir() and (target / "summary.json").is_file():
        return OutputDir(target.absolute(), comm)
    return OutputDir.create(target, overwrite=overwrite, comm=comm)


def run_scene(path: str | Path, *, out: str | Path | None = None, overwrite: bool = False,
              quiet: bool = False, resume: bool = False,
              comm: MPI.Comm = MPI.COMM_WORLD) -> tuple[OutputDir, dict]:
    """Validate and run one scene file; returns ``(output directory, summary)``.

    Raises:
        FemsegError: unreadable/invalid file, unknown scene kind, refused output directory, or
            any error of the scene itself.
    """
    path = Path(path)
    scene_module(_read_toml(path).get("scene"))
    kind, params = load_scene(path)
    module = scene_module(kind)
    target = _output_dir(path, out, overwrite=overwrite, resume=resume, comm=comm)
    summary = module.run(params, target, comm=comm, quiet=quiet, resume=resume)
    return target, summary


def _set_path(table: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = table
    for key in keys[:-1]:
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise FemsegError(f"sweep.{dotted}", f"{key!r} is not a table", "a dotted key path")
        node = child
    node[keys[-1]] = value


def expand_sweep(raw: Mapping[str, Any]) -> tuple[str, list[dict[str, Any]], list[Params]]:
    """Cases of a sweep file: ``(kind, [{path: value}], [validated params])``.

    Raises:
        FemsegError: missing/empty ``[sweep]`` or any invalid case (named ``sweep.<path>`` when a
            swept value is at fault, by its key path otherwise).
    """
    raw = copy.deepcopy(dict(raw))
    sweep = raw.pop("sweep", None)
    if not isinstance(sweep, Mapping) or not sweep:
        raise FemsegError("sweep", "missing or empty [sweep] table",
                          '"dotted.key" = [values, ...] entries')
    for key, values in sweep.items():
        if not isinstance(values, list) or not values:
            raise FemsegError(f"sweep.{key}", f"expected a non-empty list, got {values!r}",
                              "a list of values")
    module = scene_module(raw.get("scene"))
    if module is None:
        raise FemsegError("scene", f"unknown scene kind {raw.get('scene')!r}", "a scene module")
    kind = raw.pop("scene")
    keys = list(sweep)
    cases, params = [], []
    for combo in itertools.product(*(sweep[k] for k in keys)):
        case = dict(zip(keys, combo, strict=True))
        table = copy.deepcopy(raw)
        for key, value in case.items():
            _set_path(table, key, value)
        try:
            params.append(validate(table, module.SCHEMA))
        except FemsegError as err:
            swept = next((k for k in keys if err.field.startswith(k)), None)
            if swept is None:
                raise
            raise FemsegError(f"sweep.{swept}", f"value {case[swept]!r}: {err}") from None
        cases.append(case)
    return kind, cases, params


def run_sweep(path: str | Path, *, out: str | Path | None = None, overwrite: bool = False,
              quiet: bool = False, comm: MPI.Comm = MPI.COMM_WORLD) -> tuple[OutputDir, list]:
    """Run every case of a sweep file on split communicators; returns (directory, summaries)."""
    path = Path(path)
    target = out if out is not None else Path("runs") / path.stem
    return run_sweep_table(_read_toml(path), out=target, overwrite=overwrite, quiet=quiet,
                           comm=comm, source=str(path))


def run_sweep_table(raw: Mapping[str, Any], *, out: str | Path, overwrite: bool = False,
                    quiet: bool = False, comm: MPI.Comm = MPI.COMM_WORLD,
                    source: str = "") -> tuple[OutputDir, list]:
    """Run the sweep of an already parsed sweep table ``raw`` (see the module docstring)."""
    from femseg.output import OutputDir, Summary
    from femseg.sweep import run_cases

    kind, cases, params = expand_sweep(raw)
    module = scene_module(kind)
    target = OutputDir.create(out, overwrite=overwrite, comm=comm)

    def one(item: tuple[int, Params], sub: MPI.Comm) -> dict:
        k, p = item
        case_dir = OutputDir.create(target.path / f"case_{k:03d}", overwrite=True, comm=sub)
        return module.run(p, case_dir, comm=sub, quiet=True)

    summary = Summary(target)
    summary.set(scene=kind, kind="sweep", source=source, n_cases=len(cases),
                sweep={k: to_jsonable(v) for k, v in raw["sweep"].items()})
    summaries = run_cases(list(enumerate(params)), one, comm=comm, broadcast=True)
    summary.set(cases=[{"dir": f"case_{k:03d}", "values": to_jsonable(c),
                        "status": s.get("status"), "summary": s}
                       for k, (c, s) in enumerate(zip(cases, summaries, strict=True))])
    if hasattr(module, "sweep_figure"):
        module.sweep_figure(target, cases, summaries, comm=comm)
    summary.complete()
    comm.barrier()  # rank 0 writes the files: they are complete on every rank's return
    if not quiet and comm.rank == 0:
        print(f"femseg: {len(cases)} cases of {kind!r} written to {target.path}")
    return target, summaries


# -- command line ------------------------------------------------------------------------------

def _run_command(args: argparse.Namespace) -> int:
    target, summary = run_scene(args.scene, out=args.out, overwrite=args.overwrite,
                                quiet=args.quiet, resume=args.resume)
    if MPI.COMM_WORLD.rank == 0:
        print(f"femseg: {summary.get('status', 'done')}; outputs in {target.path}")
    return 0


def _sweep_command(args: argparse.Namespace) -> int:
    run_sweep(args.sweep, out=args.out, overwrite=args.overwrite, quiet=args.quiet)
    return 0


def add_run(subparsers: argparse._SubParsersAction) -> None:
    """Register ``femseg run SCENE.toml [--out DIR] [--overwrite] [--quiet] [--resume]``."""
    parser = subparsers.add_parser("run", help="run one scene file",
                                   description="Validate and run a scene TOML file.")
    parser.add_argument("scene", help="scene TOML file (top-level key scene = \"<kind>\")")
    parser.add_argument("--out", help="output directory (default runs/<scene-file-stem>)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier femseg output directory")
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    parser.add_argument("--resume", action="store_true",
                        help="continue or reuse an earlier run in the output directory")
    parser.set_defaults(handler=_run_command)


def add_sweep(subparsers: argparse._SubParsersAction) -> None:
    """Register ``femseg sweep SWEEP.toml [--out DIR] [--overwrite] [--quiet]``."""
    parser = subparsers.add_parser("sweep", help="run a parameter sweep over MPI",
                                   description="Run the Cartesian product of a [sweep] table.")
    parser.add_argument("sweep", help="scene TOML file with a [sweep] table")
    parser.add_argument("--out", help="output directory (default runs/<file-stem>)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier femseg output directory")
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    parser.set_defaults(handler=_sweep_command)
