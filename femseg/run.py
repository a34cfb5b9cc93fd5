"""Scene dispatcher and the ``femseg run`` / ``femseg sweep`` subcommands.

Scene contract: the module of scene ``kind`` (:data:`femseg.config.SCENE_MODULES`) registers its
schema at import (:func:`femseg.config.register_schema`) and exposes
``run(config, out, *, comm, quiet=False, resume=False) -> dict`` that writes ``summary.json`` and
its other outputs into the :class:`~femseg.output.OutputDir` ``out`` through one
:class:`femseg.scenes.base.SceneRun`. :func:`run_scene` reads the TOML's top-level
``scene = "<kind>"``, validates the file (an unknown kind lists the valid ones), refuses a run
too large for the machine's memory (:func:`femseg.sizes.guard_scene`), and only then creates and
locks the output directory (default ``runs/<scene-file-stem>``) and calls ``run``.
A bad input raised by the scene before it wrote anything leaves no directory behind.

Exit statuses of the commands (:func:`femseg.errors.exit_status`): 0 complete, 2 bad input, 3 a
run that failed its checks or whose solver failed, 130 interrupted.

A sweep file is a scene file plus a ``[sweep]`` table whose keys are dotted parameter paths
(quoted TOML keys) mapped to lists of values; the cases are the Cartesian product (first key
slowest)::

    scene = "chute"
    [profile]
    kind = "linear"
    [sweep]
    "flow.Pe" = [10, 100, 1000]
    "mixture.sizes" = [[1, 1.4, 3], [1, 2, 3], [1, 2.6, 3]]

Every case is validated before anything runs (its schema, the resource guard and the scene's
own input checks: its ``build_model`` or ``make_case``, which build no mesh), then the cases run
side by side on split communicators (:func:`femseg.sweep.run_cases`), each into
``<out>/case_NNN``; the sweep's own ``summary.json`` lists the cases, their swept values and
their summaries. If the scene module defines ``sweep_figure(out, cases, summaries, *, comm)``,
it is called to gather one figure.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import itertools
import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpi4py import MPI

from femseg.config import (
    Params, load_scene, read_toml, scene_kinds, scene_module_name, schema_of, to_jsonable,
    validate,
)
from femseg.errors import FemsegError, RunFailed
from femseg.sizes import guard_scene

if TYPE_CHECKING:  # femseg.output imports DOLFINx: loaded only when a scene runs
    from femseg.output import OutputDir

__all__ = ["PRODUCER", "add_run", "add_sweep", "expand_sweep", "run_scene", "run_sweep",
           "run_sweep_table", "scene_module"]

PRODUCER = "femseg run"
"""Producer recorded in the lock of the directories ``femseg run`` and ``femseg sweep`` write."""


def scene_module(kind: Any):
    """The module of scene ``kind`` (imported, so its schema is registered).

    Raises:
        FemsegError: ``scene``, listing the valid kinds, if no module provides ``kind``.
    """
    name = scene_module_name(kind)
    if name is None:
        raise FemsegError("scene", f"unknown scene kind {kind!r}",
                          "one of " + (", ".join(scene_kinds()) or "(none installed)"))
    return importlib.import_module(name)


def _output_dir(path: Path, out: str | Path | None, *, overwrite: bool, resume: bool,
                comm: MPI.Comm) -> OutputDir:
    from femseg.output import OutputDir

    target = Path(out) if out is not None else Path("runs") / path.stem
    if resume and target.is_dir() and (target / "summary.json").is_file():
        directory = OutputDir.open(target, comm=comm, producer=PRODUCER)
    else:
        directory = OutputDir.create(target, overwrite=overwrite, comm=comm, producer=PRODUCER)
    directory.resume_command = f"femseg run {path} --out {directory.path} --resume"
    return directory


def run_scene(path: str | Path, *, out: str | Path | None = None, overwrite: bool = False,
              quiet: bool = False, resume: bool = False,
              comm: MPI.Comm = MPI.COMM_WORLD) -> tuple[OutputDir, dict]:
    """Validate and run one scene file; returns ``(output directory, summary)``.

    The directory is created only after the file validated, and removed again if the scene
    rejects its input before writing any output.

    Raises:
        FemsegError: unreadable/invalid file, unknown scene kind, refused output directory, or
            bad input found by the scene.
        RunFailed: the run failed its checks or its solver failed (outputs kept).
        KeyboardInterrupt: the run was interrupted (outputs kept; continue with ``resume``).
    """
    path = Path(path)
    kind, params = load_scene(path)
    module = scene_module(kind)
    guard_scene(kind, params, ranks=comm.size)
    target = _output_dir(path, out, overwrite=overwrite, resume=resume, comm=comm)
    try:
        summary = module.run(params, target, comm=comm, quiet=quiet, resume=resume)
    except FemsegError:
        target.discard_if_unused()
        raise
    finally:
        target.release()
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


def _case_text(case: Mapping[str, Any]) -> str:
    return ", ".join(f"{key} = {value!r}" for key, value in case.items())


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
    if "scene" not in raw:
        raise FemsegError("scene", 'missing required top-level key scene = "<kind>"',
                          "one of " + (", ".join(scene_kinds()) or "(none installed)"))
    schema = schema_of(raw["scene"])
    kind = raw.pop("scene")
    keys = list(sweep)
    cases, params = [], []
    for combo in itertools.product(*(sweep[k] for k in keys)):
        case = dict(zip(keys, combo, strict=True))
        table = copy.deepcopy(raw)
        for key, value in case.items():
            _set_path(table, key, value)
        try:
            params.append(validate(table, schema))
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
    return run_sweep_table(read_toml(path), out=target, overwrite=overwrite, quiet=quiet,
                           comm=comm, source=str(path))


def run_sweep_table(raw: Mapping[str, Any], *, out: str | Path, overwrite: bool = False,
                    quiet: bool = False, comm: MPI.Comm = MPI.COMM_WORLD,
                    source: str = "") -> tuple[OutputDir, list]:
    """Run the sweep of an already parsed sweep table ``raw`` (see the module docstring).

    The sweep's own ``summary.json`` follows the run lifecycle (:class:`SceneRun`): a case that
    fails its checks is recorded as failed and the sweep then fails its ``cases`` check.
    """
    from femseg.output import OutputDir
    from femseg.scenes.base import SceneRun
    from femseg.sweep import run_cases

    kind, cases, params = expand_sweep(raw)
    module = scene_module(kind)
    check = getattr(module, "build_model", None) or getattr(module, "make_case", None)
    for case, p in zip(cases, params, strict=True):
        try:
            guard_scene(kind, p, ranks=comm.size)
            if check is not None:
                check(p)
        except FemsegError as err:
            raise FemsegError(err.field, f"sweep case {_case_text(case)}: {err.message}",
                              err.allowed) from None
    target = OutputDir.create(out, overwrite=overwrite, comm=comm, producer=PRODUCER)

    def one(item: tuple[int, Params], sub: MPI.Comm) -> dict:
        k, p = item
        case_dir = OutputDir.create(target.path / f"case_{k:03d}", overwrite=True, comm=sub,
                                    producer=PRODUCER)
        try:
            return module.run(p, case_dir, comm=sub, quiet=True)
        except RunFailed as err:  # recorded in the case's summary; the sweep goes on
            recorded = None
            if sub.rank == 0 and case_dir.file("summary.json").is_file():
                recorded = json.loads(case_dir.file("summary.json").read_text())
            return sub.bcast(recorded, root=0) or {"status": "failed", "error": str(err)}
        finally:
            case_dir.release()

    sweep_inputs = {key: value for key, value in raw.items() if key != "scene"}
    with SceneRun(kind, sweep_inputs, target, comm=comm, quiet=quiet, requires=()) as run:
        run.start(kind="sweep", source=source, n_cases=len(cases),
                  sweep={k: to_jsonable(v) for k, v in raw["sweep"].items()})
        summaries = run_cases(list(enumerate(params)), one, comm=comm, broadcast=True)
        run.summary.set(cases=[{"dir": f"case_{k:03d}", "values": to_jsonable(c),
                                "status": s.get("status"), "summary": s}
                               for k, (c, s) in enumerate(zip(cases, summaries, strict=True))])
        if hasattr(module, "sweep_figure"):
            module.sweep_figure(target, cases, summaries, comm=comm)
        failed = [k for k, s in enumerate(summaries) if s.get("status") != "complete"]
        run.check("cases", value=len(failed), limit=0,
                  hint=f"cases {failed} failed: see their summary.json" if failed else "")
        run.complete()
    comm.barrier()  # rank 0 writes the files: they are complete on every rank's return
    if not quiet and comm.rank == 0:
        print(f"femseg: {len(cases)} cases of {kind!r} written to {target.path}")
    return target, summaries


# -- command line ------------------------------------------------------------------------------

def _run_command(args: argparse.Namespace) -> int:
    target, summary = run_scene(args.scene, out=args.out, overwrite=args.overwrite,
                                quiet=args.quiet, resume=args.resume)
    if MPI.COMM_WORLD.rank == 0:
        print(f"femseg: {summary.get('status', 'done')}; outputs in {target.path}", flush=True)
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
