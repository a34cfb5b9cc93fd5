"""Command-line entry point ``femseg`` (also ``python -m femseg``).

Each subcommand is added by one ``_add_<name>(subparsers)`` function listed in
:data:`SUBCOMMANDS`; it registers its arguments and sets ``handler`` (a function taking the parsed
namespace and returning an exit status).

Exit statuses and messages (printed once, by rank 0, however many ranks run): 0 complete;
2 bad input, ``femseg: error: <field>: <problem> (allowed: <range>)`` (argparse usage errors
exit 2 too); 3 a run that failed its checks or whose solver failed, ``femseg: error: the run
failed ...`` (outputs kept); 130 interrupted (Ctrl-C), with the command that resumes the run.
An error on one rank ends every rank (:mod:`femseg.collective`). Any other exception is reported
the same way with status 3; ``FEMSEG_TRACEBACK=1`` also prints its traceback.

``femseg params`` prints the segregation matrix S (eq. 3.3 or 3.12), kappa, Pe and L of the chute
scaling, eq. (2.13), as JSON. Values accept what scene files accept: bare numbers in the file
units (mm, mm^2/s, kg/m^3) or strings with units, e.g.::

    femseg params --sizes 2,3.2,5 --q 3400 --delta 22 --D 5.1
    femseg params --sizes "2 mm,3.2 mm,0.5 cm" --q "3400 mm^2/s" --delta "2.2 cm" --D 5.1
    femseg params --densities 2500,5000 --d 3 --q 3400 --delta 22 --D 5.1
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import traceback
from collections.abc import Callable, Sequence

from mpi4py import MPI

from femseg import groups
from femseg.collective import Settler, abort
from femseg.collective import outcome_of as outcome_of_error
from femseg.config import parse_value
from femseg.errors import FemsegError, require_positive
from femseg.run import add_run, add_sweep
from femseg.segregation import DensitySegregation, SizeSegregation

__all__ = ["main", "build_parser", "SUBCOMMANDS"]

_VALUE_OPTIONS = ("--sizes", "--densities", "--d", "--q", "--delta", "--D", "--B", "--C-D")
"""Options whose value may begin with '-' (``--densities -2500,5000`` is a value, then refused
by its range check, not an unknown option)."""


def _parse_list(field: str, text: str, units: str) -> list[float]:
    """Parse ``"2,3.2,5"`` (or ``"2 mm, 0.32 cm"``) into numbers in ``units``."""
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise FemsegError(field, f"got {text!r}", "a comma-separated list of numbers, e.g. 2,3.2,5")
    return [parse_value(f"{field}[{k}]", item, units) for k, item in enumerate(items)]


def _join_values(argv: Sequence[str]) -> list[str]:
    """``["--densities", "-2500,5000"]`` -> ``["--densities=-2500,5000"]`` for argparse."""
    out: list[str] = []
    items = list(argv)
    k = 0
    while k < len(items):
        if (items[k] in _VALUE_OPTIONS and k + 1 < len(items)
                and items[k + 1].startswith("-") and not items[k + 1].startswith("--")):
            out.append(f"{items[k]}={items[k + 1]}")
            k += 2
        else:
            out.append(items[k])
            k += 1
    return out


def _add_params(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "params",
        help="segregation matrix S, kappa, Pe and L for a discrete mixture",
        description="Print S (mm, eq. 3.3 / 3.12), kappa = S/S_ls, Pe = 2 q S_ls/(delta D) and "
        "L = delta^2/S_ls (eq. 2.13) as JSON.",
    )
    kind = parser.add_mutually_exclusive_group(required=True)
    kind.add_argument("--sizes", help="species diameters in mm, comma-separated (e.g. 2,3.2,5)")
    kind.add_argument("--densities", help="species densities in kg/m^3, comma-separated")
    parser.add_argument("--d", help="particle diameter in mm (density mixtures)")
    parser.add_argument("--q", required=True, help="2-D feed rate in mm^2/s")
    parser.add_argument("--delta", required=True, help="flowing layer thickness in mm")
    parser.add_argument("--D", required=True, help="diffusion coefficient in mm^2/s")
    parser.add_argument("--B", help="size-segregation constant of eq. 3.3 (default 0.26)")
    parser.add_argument("--C-D", dest="C_D",
                        help="density-segregation constant of eq. 3.12 (default 0.081)")
    parser.add_argument("--allow-extrapolation", action="store_true",
                        help="accept pair ratios outside the fitted range of eq. 3.3 / 3.12")
    parser.set_defaults(handler=_run_params)


def _run_params(args: argparse.Namespace) -> int:
    q = require_positive("q", parse_value("q", args.q, "mm^2/s"), units="mm^2/s")
    delta = require_positive("delta", parse_value("delta", args.delta, "mm"), units="mm")
    D = require_positive("D", parse_value("D", args.D, "mm^2/s"), units="mm^2/s")
    if args.sizes is not None:
        if args.C_D is not None or args.d is not None:
            raise FemsegError("C-D" if args.C_D is not None else "d",
                              "only applies to --densities",
                              "--d and --C-D with --densities; --B with --sizes")
        field, units = "sizes", "mm"
        values = _parse_list(field, args.sizes, units)
        model = SizeSegregation(B=0.26 if args.B is None else args.B)
        constants = {"B": {"value": model.B, "units": "1"}}
    else:
        if args.B is not None:
            raise FemsegError("B", "only applies to --sizes",
                              "--B with --sizes; --C-D and --d with --densities")
        if args.d is None:
            raise FemsegError("d", "is required with --densities", "a diameter > 0 mm")
        field, units = "densities", "kg/m^3"
        values = _parse_list(field, args.densities, units)
        model = DensitySegregation(d=parse_value("d", args.d, "mm"),
                                   C_D=0.081 if args.C_D is None else args.C_D)
        constants = {"C_D": {"value": model.C_D, "units": "1"},
                     "d": {"value": model.d, "units": "mm"}}
    if len(values) < 2:
        raise FemsegError(field, f"got {len(values)} species", "at least two species")
    S = model.matrix(values, allow_extrapolation=args.allow_extrapolation, field=field)
    k = groups.kappa(S)
    large, small = groups.extreme_pair(S)
    S_ls = float(S[large, small])
    report = {
        "inputs": {
            field: {"value": values, "units": units},
            "q": {"value": q, "units": "mm^2/s"},
            "delta": {"value": delta, "units": "mm"},
            "D": {"value": D, "units": "mm^2/s"},
            **constants,
            "allow_extrapolation": bool(args.allow_extrapolation),
        },
        "model": model.property,
        "S": S.tolist(),
        "S_units": "mm",
        "kappa": k.tolist(),
        "extreme_pair": {"rising": large, "sinking": small},
        "S_ls": S_ls,
        "Pe": groups.peclet_chute(q, S_ls, delta, D),
        "L": groups.segregation_length(delta, S_ls),
        "L_units": "mm",
    }
    if MPI.COMM_WORLD.rank == 0:
        print(json.dumps(report, indent=2))
    return 0


SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_add_params, add_run, add_sweep]
"""Functions adding one subcommand each; append to add a subcommand."""


class _Parser(argparse.ArgumentParser):
    """Argument parser whose usage errors read ``femseg: error: ...`` for every subcommand,
    printed by rank 0 only."""

    def _print_message(self, message: str, file=None) -> None:  # type: ignore[override]
        if MPI.COMM_WORLD.rank == 0:
            super()._print_message(message, file)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(2, f"femseg: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``femseg`` argument parser with every subcommand of :data:`SUBCOMMANDS`."""
    parser = _Parser(
        prog="femseg", description="Finite-element prediction of granular segregation."
    )
    subparsers = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_Parser
    )
    for add in SUBCOMMANDS:
        add(subparsers)
    return parser


def _terminate(signum: int, frame: object) -> None:
    """SIGTERM (a batch system's time limit, ``kill``) ends a run like Ctrl-C: "interrupted"."""
    raise KeyboardInterrupt(f"terminated by signal {signum}")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``femseg`` command line; return the exit status (0, 2, 3 or 130, see above)."""
    signal.signal(signal.SIGTERM, _terminate)
    parser = build_parser()
    try:
        args = parser.parse_args(_join_values(sys.argv[1:] if argv is None else argv))
    except SystemExit as exc:  # argparse usage errors (status 2) and --help (status 0)
        return int(exc.code or 0)
    world = MPI.COMM_WORLD
    settler = Settler(world)
    error: BaseException | None = None
    status = 0
    try:
        status = int(args.handler(args))
    except BrokenPipeError:  # output piped into e.g. `head`, which closed early
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115  (silence the flush at exit)
    except (Exception, KeyboardInterrupt) as err:
        error = err
    outcomes = settler.settle(error)
    if outcomes is None:
        abort(outcome_of_error(error, world.rank))
    settler.free()
    errors = [o for o in outcomes if o is not None]
    if not errors:
        return status
    primary = next((o for o in errors if o.kind == "interrupted"), errors[0])
    if error is not None and os.environ.get("FEMSEG_TRACEBACK"):
        traceback.print_exception(error)
    if world.rank == 0:
        label = "interrupted" if primary.kind == "interrupted" else "error"
        print(f"femseg: {label}: {primary.message}", file=sys.stderr, flush=True)
    return primary.status
