"""The bad-input trial of issue 14, in the repository: every scene kind and every command.

Each case takes a demo scene file (``demos/*.toml``, the valid base), perturbs one key (or
writes a bad command line), runs ``femseg.cli.main`` in-process with ``--out`` in a temporary
directory and requires what issue 14 asks of a rejected input: exit status 2, one message
``femseg: error: <key path>: ... (allowed: ...)`` naming the field and the allowed range or
choices, no traceback and no NumPy reprs, and no output directory left behind.

The cases must fail in set-up: :meth:`SceneRun.start` is replaced by one that refuses with the
field ``accepted``, so a case the scene accepts fails its assertions at once instead of running
the demo (and a mesh too large for the machine never gets allocated: the resource guard refuses
it first, naming the key).
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import copy
import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from mpi4py import MPI

from femseg.cli import main
from femseg.errors import FemsegError
from femseg.scenes.base import SceneRun

ROOT = Path(__file__).resolve().parent.parent
DEMOS = ROOT / "demos"
DELETE = object()
"""Value of a perturbation that removes the key."""
_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


# -- TOML writing (tomllib only reads) ------------------------------------------------------
def _key(key: str) -> str:
    return key if _BARE.match(key) else json.dumps(key)


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


def _is_tables(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def dump(table: dict[str, Any], prefix: str = "") -> str:
    """TOML text of ``table`` (scalars first, then sub-tables and arrays of tables)."""
    lines = [f"{_key(k)} = {_value(v)}" for k, v in table.items()
             if not isinstance(v, dict) and not _is_tables(v)]
    for k, v in table.items():
        name = f"{prefix}{_key(k)}"
        if isinstance(v, dict):
            lines += ["", f"[{name}]", dump(v, f"{name}.")]
        elif _is_tables(v):
            for item in v:
                lines += ["", f"[[{name}]]", dump(item, f"{name}.")]
    return "\n".join(lines)


def perturbed(demo: str, changes: dict[str, Any]) -> dict[str, Any]:
    """The demo's table with every ``"a.b[1].c": value`` applied (``DELETE`` removes it)."""
    table = tomllib.loads((DEMOS / demo).read_text())
    table = copy.deepcopy(table)
    for path, value in changes.items():
        node: Any = table
        parts = re.findall(r"[^.\[\]]+|\[\d+\]", path)
        for part in parts[:-1]:
            node = node[int(part[1:-1])] if part.startswith("[") else node.setdefault(part, {})
        last = parts[-1]
        if value is DELETE:
            del node[last]
        elif last.startswith("["):
            node[int(last[1:-1])] = value
        else:
            node[last] = value
    return table


# -- the cases ------------------------------------------------------------------------------
class Case:
    """One bad input: ``demo`` perturbed by ``changes`` (or raw ``text``, or CLI ``argv``);
    the error must name ``field`` and mention ``allowed`` (fragments of the allowed text)."""

    def __init__(self, demo: str | None, changes: dict[str, Any] | None = None, *,
                 field: str | None = None, allowed: str | tuple[str, ...] = "",
                 text: str | None = None,
                 argv: list[str] | None = None, command: str = "run",
                 cwd_root: bool = False) -> None:
        self.demo, self.changes, self.text, self.argv = demo, changes or {}, text, argv
        self.field = field if field is not None else next(iter(self.changes))
        self.allowed, self.command, self.cwd_root = allowed, command, cwd_root

    def param(self, name: str):
        return pytest.param(self, id=name)


POS = "(0, inf)"
NUM = "a number"
FINITE = "a finite real number"
GUARD = "a size needing at most"
DUP = "distinct"

CHUTE = "chute_fig24.toml"
CHUTE_CASES = {
    "chute-D-negative": Case(CHUTE, {"flow.D": -5.1}, allowed=POS),
    "chute-D-zero": Case(CHUTE, {"flow.D": 0.0}, allowed=POS),
    "chute-D-nan": Case(CHUTE, {"flow.D": math.nan}, allowed=FINITE),
    "chute-D-inf": Case(CHUTE, {"flow.D": math.inf}, allowed=FINITE),
    "chute-D-string": Case(CHUTE, {"flow.D": "fast"}, allowed="mm^2/s"),
    "chute-D-wrong-unit": Case(CHUTE, {"flow.D": "5.1 mm"}, allowed="mm^2/s"),
    "chute-q-negative": Case(CHUTE, {"flow.q": -3400.0}, allowed=POS),
    "chute-delta-zero": Case(CHUTE, {"flow.delta": 0.0}, allowed=POS),
    "chute-delta-seconds": Case(CHUTE, {"flow.delta": "22 s"}, allowed="mm"),
    "chute-delta-in-metres-as-mm": Case(CHUTE, {"flow.delta": 0.022}, allowed="mm"),
    "chute-Pe-negative": Case(CHUTE, {"flow.Pe": -29.0}, allowed=POS),
    "chute-sizes-empty": Case(CHUTE, {"mixture.sizes": []}, allowed="non-empty"),
    "chute-sizes-one": Case(CHUTE, {"mixture.sizes": [2.0]}, allowed="two"),
    "chute-sizes-duplicated": Case(CHUTE, {"mixture.sizes": [2.0, 2.0, 5.0]},
                                   field="mixture.sizes[1]", allowed=DUP),
    "chute-size-negative": Case(CHUTE, {"mixture.sizes": [2.0, -3.2, 5.0]},
                                field="mixture.sizes[1]", allowed=POS),
    "chute-size-nan": Case(CHUTE, {"mixture.sizes": [2.0, math.nan, 5.0]},
                           field="mixture.sizes[1]", allowed=FINITE),
    "chute-size-wrong-unit": Case(CHUTE, {"mixture.sizes": ["2 mm", "3.2 kg/m^3", "5 mm"]},
                                  field="mixture.sizes[1]", allowed="mm"),
    "chute-fractions-sum": Case(CHUTE, {"mixture.fractions": [0.5, 0.3, 0.3]}, allowed="sum"),
    "chute-fractions-length": Case(CHUTE, {"mixture.fractions": [0.5, 0.5]}, allowed="3"),
    "chute-fraction-negative": Case(CHUTE, {"mixture.fractions": [1.5, -0.25, -0.25]},
                                    field="mixture.fractions[0]", allowed="[0, 1]"),
    "chute-B-negative": Case(CHUTE, {"mixture.B": -0.26}, allowed=POS),
    "chute-profile-unknown": Case(CHUTE, {"profile.kind": "parabolic"}, allowed="bagnold"),
    "chute-beta-below-one": Case(CHUTE, {"profile.beta": 0.5}, allowed="[1, inf)"),
    "chute-inlet-unknown": Case(CHUTE, {"inlet.kind": "swirl"}, allowed="mixed"),
    "chute-scheme-unknown": Case(CHUTE, {"numerics.scheme": "rk4"}, allowed="esdirk4"),
    "chute-path-unknown": Case(CHUTE, {"numerics.path": "3d"}, allowed="march"),
    "chute-n_cells-one": Case(CHUTE, {"numerics.n_cells": 1}, allowed="[2, inf)"),
    "chute-n_cells-fractional": Case(CHUTE, {"numerics.n_cells": 20.5}, allowed="integer"),
    "chute-n_cells-string": Case(CHUTE, {"numerics.n_cells": "many"}, allowed=NUM),
    "chute-n_cells-1e9": Case(CHUTE, {"numerics.n_cells": 1_000_000_000}, allowed=GUARD),
    "chute-dx-negative": Case(CHUTE, {"numerics.dx": -0.005}, allowed=POS),
    "chute-dx-zero": Case(CHUTE, {"numerics.dx": 0.0}, allowed=POS),
    "chute-unknown-key": Case(CHUTE, {"numerics.bogus": 1}, allowed="n_cells"),
    "chute-unknown-section": Case(CHUTE, {"flows": {"q": 1.0}}, allowed="flow"),
    "chute-x_end-zero": Case(CHUTE, {"domain.x_end": 0.0}, allowed=POS),
    "chute-station-negative": Case(CHUTE, {"domain.stations": [0.0, -0.1]},
                                   field="domain.stations[1]", allowed="[0, inf)"),
    "chute-station-beyond-end": Case(CHUTE, {"domain.stations": [0.0, 1.5]},
                                     allowed="[0, 1] (domain.x_end)"),
    "chute-2d-huge": Case(CHUTE, {"numerics.path": "2d", "numerics.nx": 100000,
                                  "numerics.nz": 100000}, field="numerics.nx", allowed=GUARD),
    "chute-slip-not-exponential": Case(CHUTE, {"profile.slip": 0.1}, allowed="exponential"),
    "chute-k-not-exponential": Case(CHUTE, {"profile.k": 2.3}, allowed="exponential"),
    "chute-inlet-table-sum": Case(CHUTE, {"inlet": {"kind": "table", "z": [0.0, 1.0], "species": [
        {"c": [0.5, 0.5]}, {"c": [0.5, 0.5]}, {"c": [0.5, 0.5]}]}}, field="inlet.species",
        allowed="sum_i c_i = 1"),
    "chute-kappa-alone": Case(CHUTE, {"flow.kappa_lm": 0.5}, allowed="both keys"),
    "chute-ratio-beyond-fit": Case(CHUTE, {"mixture.sizes": [1.0, 2.0, 10.0]},
                                   allowed="allow_extrapolation"),
    "chute-every-zero": Case(CHUTE, {"outputs.every": 0}, allowed="[1, inf)"),
    "chute-picard_max-zero": Case(CHUTE, {"numerics.picard_max": 0}, allowed="[1, inf)"),
}

HEAP = "heap_uniform.toml"
HEAP_CASES = {
    "heap-D-negative": Case(HEAP, {"heap.D": -5.0}, allowed=POS),
    "heap-D-nan": Case(HEAP, {"heap.D": math.nan}, allowed=FINITE),
    "heap-q-zero": Case(HEAP, {"heap.q": 0.0}, allowed=POS),
    "heap-q-string": Case(HEAP, {"heap.q": "lots"}, allowed="mm^2/s"),
    "heap-delta-negative": Case(HEAP, {"heap.delta": -12.0}, allowed=POS),
    "heap-W-in-metres-as-mm": Case(HEAP, {"heap.W": 0.69}, allowed="mm"),
    "heap-W_F-beyond-W": Case(HEAP, {"heap.W_F": 700.0}, allowed="mm"),
    "heap-phi-90": Case(HEAP, {"heap.phi": 90.0}, allowed="80"),
    "heap-k-negative": Case(HEAP, {"heap.k": -2.3}, allowed=POS),
    "heap-size-range-empty": Case(HEAP, {"mixture.a_min": 2.0}, field="mixture.a_max",
                                  allowed="a_max > 2"),
    "heap-size-range-inverted": Case(HEAP, {"mixture.a_min": 2.5}, field="mixture.a_max",
                                     allowed="a_max > 2.5"),
    "heap-d_alpha-zero": Case(HEAP, {"mixture.d_alpha": 0.0}, allowed=POS),
    "heap-d_alpha-one-class": Case(HEAP, {"mixture.d_alpha": 5.0}, allowed="two"),
    "heap-d_alpha-1e-9": Case(HEAP, {"mixture.d_alpha": 1e-9}, allowed=GUARD),
    "heap-distribution-unknown": Case(HEAP, {"mixture.distribution": "gamma"},
                                      allowed="lognormal"),
    "heap-property-unknown": Case(HEAP, {"mixture.property": "weight"}, allowed="density"),
    "heap-sigma-negative": Case("heap_lognormal.toml", {"mixture.sigma": -0.3}, allowed=POS),
    "heap-mode-outside": Case("heap_triangular.toml", {"mixture.mode": 5.0}, allowed="[0.5, 2]"),
    "heap-rule-unknown": Case(HEAP, {"mixture.rule": "simpson"}, allowed="gauss"),
    "heap-n_nodes-one": Case(HEAP, {"mixture.n_nodes": 1}, allowed="[2, 200]"),
    "heap-d0-zero": Case(HEAP, {"mixture.d0": 0.0}, allowed=POS),
    "heap-n_z-two": Case(HEAP, {"numerics.n_z": 2}, allowed="[4, 20000]"),
    "heap-scheme-unknown": Case(HEAP, {"numerics.scheme": "rk45"}, allowed="esdirk4"),
    "heap-path-unknown": Case(HEAP, {"numerics.path": "3d"}, allowed="march"),
    "heap-tol-zero": Case(HEAP, {"numerics.tol": 0.0}, allowed=POS),
    "heap-dx-large": Case(HEAP, {"numerics.dx": 0.9}, allowed="(0, 0.5]"),
    "heap-x_end-small": Case(HEAP, {"numerics.x_end": 0.01}, allowed="[0.05, 1]"),
    "heap-2d-huge": Case(HEAP, {"numerics.path": "2d", "numerics.nx_2d": 4000,
                                "numerics.nz_2d": 4000}, field="numerics.nx_2d", allowed=GUARD),
    "heap-B-zero": Case(HEAP, {"segregation.B": 0.0}, allowed=POS),
    "heap-L-shorter-than-delta": Case(HEAP, {"heap.L": 5.0}, field="heap.delta",
                                      allowed="delta < L"),
    "heap-petsc-nested": Case(HEAP, {"numerics.petsc": {"ksp": {"type": "gmres"}}},
                              field="numerics.petsc.ksp", allowed="a string, number or bool"),
    "heap-unknown-key": Case(HEAP, {"heap.width": 690.0}, allowed="W_F"),
    "heap-rho0-negative": Case("heap_density.toml", {"mixture.rho0": -1000.0}, allowed=POS),
    "heap-density-d-zero": Case("heap_density.toml", {"mixture.d": 0.0}, allowed=POS),
    "heap-density-wrong-unit": Case("heap_density.toml", {"mixture.rho0": "1000 mm"},
                                    allowed="kg/m^3"),
}

TUMBLER = "tumbler.toml"
BI = "tumbler_bidisperse.toml"
TUMBLER_CASES = {
    "tumbler-radius-negative": Case(TUMBLER, {"tumbler.radius": -75.0}, allowed=POS),
    "tumbler-radius-in-metres-as-mm": Case(TUMBLER, {"tumbler.radius": 0.075}, allowed="mm"),
    "tumbler-omega-zero": Case(TUMBLER, {"tumbler.omega": 0.0}, allowed=POS),
    "tumbler-omega-wrong-unit": Case(TUMBLER, {"tumbler.omega": "0.25 m"}, allowed="rad/s"),
    "tumbler-eps-large": Case(TUMBLER, {"tumbler.eps": 0.7}, allowed="(0, 0.5]"),
    "tumbler-delta0-beyond-radius": Case(TUMBLER, {"tumbler.delta0": 60.0}, allowed="mm"),
    "tumbler-D-negative": Case(TUMBLER, {"diffusion.D": -1.0}, allowed="[0, inf)"),
    "tumbler-direction-unknown": Case(TUMBLER, {"diffusion.direction": "sideways"},
                                      allowed="isotropic"),
    "tumbler-dt-zero": Case(TUMBLER, {"numerics.dt": 0.0}, allowed="(0, 1]"),
    "tumbler-dt-nan": Case(TUMBLER, {"numerics.dt": math.nan}, allowed=FINITE),
    "tumbler-h_layer-tiny": Case(TUMBLER, {"numerics.h_layer": 1e-4}, allowed="[0.001, 0.2]"),
    "tumbler-scheme-unknown": Case(TUMBLER, {"numerics.scheme": "rk4"}, allowed="bdf2"),
    "tumbler-max_rotations-negative": Case(TUMBLER, {"run.max_rotations": -1.0}, allowed=POS),
    "tumbler-rotations-empty": Case(TUMBLER, {"run.rotations": []}, allowed="non-empty"),
    "tumbler-size-range-inverted": Case(TUMBLER, {"mixture.a_max": 0.4},
                                        allowed="a_max > 0.5"),
    "tumbler-d_alpha-1e-8": Case(TUMBLER, {"mixture.d_alpha": 1e-8}, allowed=GUARD),
    "tumbler-model-unknown": Case(TUMBLER, {"segregation.model": "magic"}, allowed="size"),
    "tumbler-values-duplicated": Case(BI, {"mixture.values": [0.5, 0.5]},
                                      field="mixture.values[1]", allowed=DUP),
    "tumbler-values-one": Case(BI, {"mixture.values": [1.0]}, allowed="two"),
    "tumbler-fractions-sum": Case(BI, {"mixture.fractions": [0.6, 0.6]}, allowed="sum"),
    "tumbler-fractions-length": Case(BI, {"mixture.fractions": [0.2, 0.3, 0.5]}, allowed="2"),
    "tumbler-data-lengths": Case(TUMBLER, {"data": [{"rotation": 1.0, "r": [0.1, 0.2],
                                                     "value": [0.5]}]},
                                 field="data[0].value", allowed="one value per radius"),
    "tumbler-data-not-an-output": Case(TUMBLER, {"data": [{"rotation": 50.0, "r": [0.1],
                                                           "value": [0.5]}]},
                                       field="data[0].rotation", allowed="run.rotations"),
    "tumbler-params-for-size-model": Case(TUMBLER, {"segregation.params": {"x": 1}},
                                          allowed="registered"),
    "tumbler-value-string": Case(BI, {"mixture.values": [0.5, "big"]},
                                 field="mixture.values[1]", allowed=NUM),
}

HK = "hopper_kinematics.toml"
HOPPER_KINEMATICS_CASES = {
    "hk-W-negative": Case(HK, {"geometry.W": -400.0}, allowed=POS),
    "hk-outlet-wider-than-hopper": Case(HK, {"geometry.W_o": 500.0}, allowed="W"),
    "hk-beta-90": Case(HK, {"geometry.beta": 90.0}, allowed="(0, 90)"),
    "hk-b_factor-large": Case(HK, {"material.b_factor": 10.0}, allowed="[1.5, 4.5]"),
    "hk-q_d-zero": Case(HK, {"flow.q_d": 0.0}, allowed=POS),
    "hk-h-zero": Case(HK, {"mesh.h": 0.0}, allowed=POS),
    "hk-h-tiny": Case(HK, {"mesh.h": 1e-6}, allowed=GUARD),
    "hk-cell-unknown": Case(HK, {"mesh.cell": "hexagon"}, allowed="triangle"),
    "hk-profile-height-negative": Case(HK, {"sampling.profile_heights": [-0.4]},
                                       field="sampling.profile_heights[0]", allowed="[0, inf)"),
    "hk-h-coarser-than-outlet": Case(HK, {"mesh.h": 1e4}, allowed="W_o/2 = 30] mm"),
    "hk-path-start-outside": Case(HK, {"sampling.path_starts": [1e4]},
                                  field="sampling.path_starts[0]", allowed="[0, 200] mm"),
    "hk-total_height-in-metres-as-mm": Case(HK, {"geometry.total_height": 0.84}, allowed="mm"),
}

HOPPER = "hopper_discharge.toml"
HOPPER_CASES = {
    "hopper-Q-negative": Case(HOPPER, {"hopper.Q": -40000.0}, allowed=POS),
    "hopper-W_o-zero": Case(HOPPER, {"hopper.W_o": 0.0}, allowed=POS),
    "hopper-eta-95": Case(HOPPER, {"hopper.eta": 95.0}, allowed="(0, 90)"),
    "hopper-delta-small": Case(HOPPER, {"hopper.delta": 0.5}, allowed="[1, 100]"),
    "hopper-dt-zero": Case(HOPPER, {"numerics.dt": 0.0}, allowed=POS),
    "hopper-dt-wrong-unit": Case(HOPPER, {"numerics.dt": "0.02 mm"}, allowed="s"),
    "hopper-h_layer-tiny": Case(HOPPER, {"numerics.h_layer": 1e-3}, allowed=GUARD),
    "hopper-h_layer-thicker-than-layer": Case(HOPPER, {"numerics.h_layer": 100.0},
                                              allowed="mm"),
    "hopper-scheme-unknown": Case(HOPPER, {"numerics.scheme": "bdf2"}, allowed="euler"),
    "hopper-fct-closure-all": Case(HOPPER, {"numerics.limiter": "fct"}, field="numerics.limiter",
                                   allowed="eliminate"),
    "hopper-fct-crank-nicolson": Case(HOPPER, {"numerics.limiter": "fct",
                                               "numerics.closure": "eliminate"},
                                      field="numerics.limiter", allowed="euler"),
    "hopper-fraction-above-one": Case(HOPPER, {"run.fractions": [0.5, 1.5]},
                                      field="run.fractions[1]", allowed="[0, 1]"),
    "hopper-t_end-negative": Case(HOPPER, {"run.t_end": -1.0}, allowed=POS),
    "hopper-state-file-missing": Case(HOPPER, {"initial.state": "file"}, field="initial.file",
                                      allowed="a path"),
    "hopper-size-range-empty": Case(HOPPER, {"mixture.a_min": 1.5}, field="mixture.a_max",
                                    allowed="a_max > 1.5"),
    "hopper-d_alpha-1e-9": Case(HOPPER, {"mixture.d_alpha": 1e-9}, allowed=GUARD),
    "hopper-outlet-wider-than-inlet": Case(HOPPER, {"hopper.W_o": 500.0}, allowed="W"),
    "hopper-W-in-metres-as-mm": Case(HOPPER, {"hopper.W": 0.4}, field="hopper.W_o",
                                     allowed="W = 0.4) mm"),
    "hopper-H-below-converging-section": Case(HOPPER, {"hopper.H": 100.0}, allowed="H_c"),
    "hopper-state-file-unreadable": Case(HOPPER, {"initial.state": "file",
                                                  "initial.file": "/no/such/state.npz"},
                                         field="initial.file", allowed="state_"),
    "hopper-heights-above-the-fill": Case(
        HOPPER, {"run.heights": [5000.0]}, field="run.heights[0]", allowed="0 < height <"),
    "hopper-unknown-key": Case(HOPPER, {"numerics.h_cell": 5.0}, allowed="h_layer"),
    "hopper-supg-unknown": Case(HOPPER, {"numerics.supg": "full"}, allowed="bulk"),
}

FILL = "hopper_fill_fig57.toml"
FILL_CASES = {
    "fill-q-negative": Case(FILL, {"fill.q": -1600.0}, allowed=POS),
    "fill-heights-zero": Case(FILL, {"fill.heights": 0}, allowed="[1, 1000]"),
    "fill-n_z-two": Case(FILL, {"fill.n_z": 2}, allowed="[4, 20000]"),
    "fill-dx-large": Case(FILL, {"fill.dx": 0.9}, allowed="(0, 0.5]"),
    "fill-delta-zero": Case(FILL, {"fill.delta": 0.0}, allowed=POS),
    "fill-D-nan": Case(FILL, {"fill.D": math.nan}, allowed=FINITE),
    "fill-W_f-wider-than-hopper": Case(
        FILL, {"fill.W_f": 500.0}, allowed="400) mm"),
    "fill-duty-above-one": Case(FILL, {"fill.modulation.duty": 1.5}, allowed="[0, 1]"),
    "fill-modulation-model-unknown": Case(FILL, {"fill.modulation.model": "propagating"},
                                          allowed="quasi_steady"),
    "fill-grid-huge": Case(FILL, {"fill.n_x": 100000, "fill.dz": 1e-3}, field="fill.dz",
                           allowed=GUARD),
    "fill-heap-numerics-scheme": Case(FILL, {"fill.heap_numerics": {"scheme": "rk4"}},
                                      field="fill.heap_numerics.scheme", allowed="esdirk4"),
    "fill-heap-numerics-unknown": Case(FILL, {"fill.heap_numerics": {"bogus": 1}},
                                       field="fill.heap_numerics.bogus", allowed="n_z"),
    "fill-unknown-key": Case(FILL, {"fill.rate": 1600.0}, allowed="W_f"),
}

SWITCH = "modulated_fig42.toml"
TRACE = "modulated_trace.toml"
WEDGE = "modulated_fig47.toml"
MODULATED_CASES = {
    "switching-q-negative": Case(SWITCH, {"phase[0].q": -2360.0}, allowed=POS),
    "switching-t-zero": Case(SWITCH, {"phase[1].t": 0.0}, allowed=POS),
    "switching-tau-nan": Case(SWITCH, {"phase[0].tau": math.nan}, allowed=FINITE),
    "switching-no-phases": Case(SWITCH, {"phase": DELETE}, field="phase", allowed="phase"),
    "switching-model-unknown": Case(SWITCH, {"run.model": "diffusive"}, allowed="wedge"),
    "switching-fct-closure-all": Case(SWITCH, {"numerics.limiter": "fct",
                                               "numerics.closure": "all"},
                                      field="numerics.limiter", allowed="'none'"),
    "switching-cycles-zero": Case(SWITCH, {"run.cycles": 0}, allowed="[1, inf)"),
    "switching-nx-one": Case(SWITCH, {"numerics.nx": 1}, allowed="[2, 4000]"),
    "switching-dt-large": Case(SWITCH, {"numerics.dt": 2.0}, allowed="(0, 1]"),
    "switching-grid-huge": Case(SWITCH, {"numerics.nx": 4000, "numerics.nz": 4000},
                                field="numerics.nx", allowed=GUARD),
    "switching-W-negative": Case(SWITCH, {"heap.W": -690.0}, allowed=POS),
    "switching-values-duplicated": Case(SWITCH, {"mixture.values": [0.25, 0.25]},
                                        field="mixture.values[1]", allowed=DUP),
    "switching-fractions-sum": Case(SWITCH, {"mixture.values": [0.25, 1.0],
                                             "mixture.fractions": [0.7, 0.7]},
                                    field="mixture.fractions", allowed="sum"),
    "switching-preconditioner-unknown": Case(SWITCH, {"numerics.preconditioner": "amg"},
                                             allowed="lu"),
    "switching-snapshot-after-the-run": Case(
        SWITCH, {"run.snapshots": [50.0]}, field="run.snapshots[0]", allowed="cycles"),
    "switching-phase-only-q": Case(SWITCH, {"phase": [{"q": 100.0}]}, field="phase[0].t",
                                   allowed="q and t"),
    "switching-phase-dimensionless-incomplete": Case(SWITCH, {"phase": [{"Lambda": 1.0,
                                                                        "Pe": 5.0}]},
                                                     field="phase[0].tau", allowed="all three"),
    "switching-stations-empty": Case(SWITCH, {"analysis.stations": []}, allowed="non-empty"),
    "switching-threshold-one": Case(SWITCH, {"analysis.threshold": 1.0}, allowed="(0, 1)"),
    "propagating-feed-unknown": Case(TRACE, {"feed.kind": "square"}, allowed="sine",
                                     cwd_root=True),
    "propagating-feed-dt-zero": Case(TRACE, {"feed.dt": 0.0}, allowed=POS, cwd_root=True),
    "propagating-snapshot-after-trace": Case(
        TRACE, {"run.snapshots": [10.0, 500.0]}, field="run.snapshots[1]",
        allowed="(the end of the feed)", cwd_root=True),
    "propagating-t_end-negative": Case(TRACE, {"feed.t_end": -45.0}, allowed=POS,
                                       cwd_root=True),
    "propagating-trace-missing": Case(
        TRACE, {"feed.trace": "demos/no_such_trace.csv"}, allowed="CSV", cwd_root=True),
    "propagating-front-cells-two": Case(TRACE, {"front.n_cells": 2}, allowed="[4, 20000]",
                                        cwd_root=True),
    "propagating-ramp-without-rates": Case(TRACE, {"feed": {"kind": "ramp", "t_end": 10.0}},
                                           field="feed.q_start", allowed="q_end"),
    "propagating-sine-below-zero": Case(TRACE, {"feed": {"kind": "sine", "mean": 100.0,
                                                         "amplitude": 500.0, "period": 5.0,
                                                         "t_end": 10.0}},
                                        field="feed.amplitude", allowed="[0, 100] mm^2/s"),
    "propagating-grid-huge": Case(TRACE, {"numerics.nx": 4000, "numerics.nz": 4000},
                                  field="numerics.nx", allowed=GUARD, cwd_root=True),
    "propagating-bed_depth-negative": Case(TRACE, {"run.bed_depth": -1.0}, allowed="[0, inf)",
                                           cwd_root=True),
    "wedge-q2-zero": Case(WEDGE, {"wedge.q2": 0.0}, allowed=POS),
    "wedge-dt-negative": Case(WEDGE, {"wedge.dt": -0.01}, allowed=POS),
    "wedge-times-empty": Case(WEDGE, {"wedge.times": []}, allowed="non-empty"),
    "wedge-nx-two": Case(WEDGE, {"wedge.nx": 2}, allowed="[4, 20000]"),
    "wedge-scheme-unknown": Case(WEDGE, {"wedge.scheme": "bdf2"}, allowed="euler"),
    "wedge-bed-upwind-negative": Case(WEDGE, {"wedge.bed_upwind": -1.0}, allowed="[0, 10]"),
    "wedge-layer-model-dt": Case(WEDGE, {"numerics.dt": 0.01}, allowed="wedge.dt"),
    "wedge-layer-model-limiter": Case(WEDGE, {"numerics.limiter": "fct"}, allowed="leave it out"),
    "wedge-layer-model-grading": Case(WEDGE, {"numerics.grading": 0.5}, allowed="leave it out"),
    "wedge-bounds-relaxed": Case(WEDGE, {"numerics.bounds_tol": 0.01}, allowed="0.001"),
    "wedge-bump-zero": Case(WEDGE, {"wedge.layer_bump": 0.0}, allowed="(0, 1]"),
    "wedge-grid-huge": Case(WEDGE, {"wedge.nx": 20000, "wedge.n_bed": 1000}, field="wedge.nx",
                            allowed=GUARD),
    "wedge-no-step": Case(WEDGE, {"wedge.q2": 3500.0}, allowed="q1 = 3500"),
    "wedge-alpha-85": Case(WEDGE, {"wedge.alpha_1": 85.0}, allowed="(0, 80]"),
}

KINDS = ("chute", "heap", "hopper", "hopper_kinematics", "modulated_heap", "tumbler")
"""The scene kinds, each listed by a scene-kind error (other tests may register more)."""
FILE_CASES = {
    "scene-missing": Case(CHUTE, {"scene": DELETE}, field="scene", allowed=KINDS),
    "scene-unknown": Case(CHUTE, {"scene": "volcano"}, field="scene", allowed=KINDS),
    "scene-not-a-string": Case(CHUTE, {"scene": 3}, field="scene", allowed=KINDS),
    "scene-not-toml": Case(None, text="scene = chute\n[flow\n", field="scene", allowed="TOML"),
    "scene-file-missing": Case(None, argv=["run", "{dir}/no_such_scene.toml"], field="scene",
                               allowed="file"),
}

PARAMS = ["--q", "1700", "--delta", "15", "--D", "5"]
PARAMS_CASES = {
    "params-densities-negative": Case(None, argv=["params", "--densities", "-2500,5000",
                                                  "--d", "3", *PARAMS],
                                      field="densities[0]", allowed="> 0 kg/m^3"),
    "params-sizes-empty-item": Case(None, argv=["params", "--sizes", "2,,5", *PARAMS],
                                    field="sizes", allowed="comma-separated"),
    "params-sizes-nan": Case(None, argv=["params", "--sizes", "2,3.2,nan", *PARAMS],
                             field="sizes[2]", allowed=FINITE),
    "params-sizes-one": Case(None, argv=["params", "--sizes", "2", *PARAMS], field="sizes",
                             allowed="two"),
    "params-sizes-duplicated": Case(None, argv=["params", "--sizes", "2,2,5", *PARAMS],
                                    field="sizes[1]", allowed=DUP),
    "params-q-negative": Case(None, argv=["params", "--sizes", "2,3.2,5", "--q", "-3400",
                                          "--delta", "22", "--D", "5.1"], field="q",
                              allowed=POS),
    "params-D-zero": Case(None, argv=["params", "--sizes", "2,3.2,5", "--q", "3400",
                                      "--delta", "22", "--D", "0"], field="D", allowed=POS),
    "params-delta-seconds": Case(None, argv=["params", "--sizes", "2,3.2,5", "--q", "3400",
                                             "--delta", "22 s", "--D", "5.1"], field="delta",
                                 allowed="mm"),
    "params-d-with-sizes": Case(None, argv=["params", "--sizes", "2,3.2,5", "--d", "3",
                                            *PARAMS], field="d", allowed="--densities"),
    "params-densities-without-d": Case(None, argv=["params", "--densities", "2500,5000",
                                                   *PARAMS], field="d", allowed="mm"),
    "params-ratio-beyond-fit": Case(None, argv=["params", "--sizes", "1,10", *PARAMS],
                                    field="sizes", allowed="allow-extrapolation"),
    "params-B-negative": Case(None, argv=["params", "--sizes", "2,3.2,5", "--B", "-0.26",
                                          *PARAMS], field="B", allowed=POS),
}

SWEEP = {"sweep": {"flow.D": [5.1, 10.0]}}
SWEEP_CASES = {
    "sweep-missing-table": Case(CHUTE, {}, field="sweep", allowed="dotted.key",
                                command="sweep"),
    "sweep-empty-list": Case(CHUTE, {"sweep": {"flow.D": []}}, field="sweep.flow.D",
                             allowed="list", command="sweep"),
    "sweep-not-a-list": Case(CHUTE, {"sweep": {"flow.D": 5.1}}, field="sweep.flow.D",
                             allowed="list", command="sweep"),
    "sweep-bad-value": Case(CHUTE, {"sweep": {"flow.D": [5.1, -1.0]}}, field="sweep.flow.D",
                            allowed=POS, command="sweep"),
    "sweep-unknown-key": Case(CHUTE, {"sweep": {"flow.bogus": [1.0, 2.0]}},
                              field="sweep.flow.bogus", allowed="delta", command="sweep"),
    "sweep-path-through-value": Case(CHUTE, {"sweep": {"flow.D.x": [1.0]}},
                                     field="sweep.flow.D.x", allowed="dotted", command="sweep"),
    "sweep-scene-missing": Case(CHUTE, {"scene": DELETE, **SWEEP}, field="scene",
                                allowed=KINDS, command="sweep"),
    "sweep-case-too-big": Case(CHUTE, {"sweep": {"numerics.n_cells": [24, 1_000_000_000]}},
                               field="numerics.n_cells", allowed=GUARD, command="sweep"),
    "sweep-case-duplicated-sizes": Case(CHUTE, {"sweep": {"mixture.sizes": [[2.0, 3.2, 5.0],
                                                                [2.0, 2.0, 5.0]]}},
                                        field="mixture.sizes[1]", allowed=DUP, command="sweep"),
    "sweep-heap-case-too-big": Case(HEAP, {"sweep": {"mixture.d_alpha": [0.1, 1e-9]}},
                                    field="mixture.d_alpha", allowed=GUARD, command="sweep"),
}

ALL = {**CHUTE_CASES, **HEAP_CASES, **TUMBLER_CASES, **HOPPER_KINEMATICS_CASES, **HOPPER_CASES,
       **FILL_CASES, **MODULATED_CASES, **FILE_CASES, **PARAMS_CASES, **SWEEP_CASES}


# -- running a case -------------------------------------------------------------------------
@pytest.fixture(autouse=True)
def _collect_and_sync():
    """Overrides conftest's per-test garbage collection (0.35 s a test with DOLFINx loaded):
    a refused input allocates no DOLFINx/PETSc object. The ranks still synchronise."""
    yield
    MPI.COMM_WORLD.barrier()


@pytest.fixture
def refuse_start(monkeypatch):
    """:meth:`SceneRun.start` refuses: an input that gets past set-up is reported, not run."""
    def start(self, **fields):
        raise FemsegError("accepted", "the scene accepted the input and started the run")

    monkeypatch.setattr(SceneRun, "start", start)


def _argv(case: Case, directory: Path) -> list[str]:
    out = directory / "out"
    if case.argv is not None:
        argv = [a.replace("{dir}", str(directory)) for a in case.argv]
        return argv + (["--out", str(out)] if argv[0] in ("run", "sweep") else [])
    path = directory / "case.toml"
    text = case.text if case.text is not None else dump(perturbed(case.demo, case.changes))
    if MPI.COMM_WORLD.rank == 0:
        path.write_text(text)
    MPI.COMM_WORLD.barrier()
    return [case.command, str(path), "--out", str(out), "--quiet"]


@pytest.mark.parametrize("case", [case.param(name) for name, case in ALL.items()])
def test_bad_input_is_refused_clearly(case, mpi_tmp_path, capsys, monkeypatch, refuse_start):
    if case.cwd_root:
        monkeypatch.chdir(ROOT)
    argv = _argv(case, mpi_tmp_path)
    capsys.readouterr()
    status = main(argv)
    out, err = MPI.COMM_WORLD.bcast(capsys.readouterr(), root=0)
    assert status == 2, err
    assert err.startswith(f"femseg: error: {case.field}: "), err
    assert err.count("\n") == 1 and "Traceback" not in out + err, err
    assert "(allowed: " in err, err
    allowed = err.split("(allowed: ", 1)[1]
    fragments = case.allowed if isinstance(case.allowed, tuple) else (case.allowed,)
    assert all(fragment in allowed for fragment in fragments), err
    assert "np.float64" not in err and "np.int64" not in err, err
    assert not (mpi_tmp_path / "out").exists(), "a rejected input left its directory behind"


def test_the_trial_covers_every_scene_kind_and_command():
    assert len(ALL) >= 100
    demos = {case.demo for case in ALL.values() if case.demo}
    kinds = {tomllib.loads((DEMOS / d).read_text())["scene"] for d in demos}
    assert kinds == set(KINDS)
    assert {"wedge", "switching"} <= {tomllib.loads((DEMOS / d).read_text())
                                      .get("run", {}).get("model", "switching") for d in demos}
    assert any("fill" in tomllib.loads((DEMOS / d).read_text()) for d in demos)
    assert {"run", "sweep", "params"} <= ({c.command for c in ALL.values()}
                                          | {c.argv[0] for c in ALL.values() if c.argv})


@pytest.mark.parametrize("demo", sorted(p.name for p in DEMOS.glob("*.toml")))
def test_the_demo_bases_pass_the_guard(demo, monkeypatch):
    """Every base is valid and not refused by the resource guard (so each case above fails
    because of its perturbation alone)."""
    from femseg.config import load_scene
    from femseg.run import scene_module
    from femseg.sizes import estimate_sizes, guard_scene

    monkeypatch.chdir(ROOT)
    kind, params = load_scene(DEMOS / demo)
    scene_module(kind)
    assert estimate_sizes(kind, params)
    assert guard_scene(kind, params, ranks=MPI.COMM_WORLD.size)
