"""Sizes of a scene run from its validated inputs alone: the resource guard of every scene kind.

:func:`guard_scene` runs in :func:`femseg.run.run_scene` (and for every case of a sweep) after
the scene file validated and *before* the output directory is created or any mesh is built: each
scene kind registers an estimator (:func:`register_estimator`) that turns its validated
:class:`~femseg.config.Params` into one or more :class:`Size` (species, dofs per species, steps,
stored steps and the key that sets them), and :func:`femseg.resources.guard_resources` refuses a
size whose memory exceeds the machine's, naming the key to change, the estimate and the memory
available (exit status 2, no directory left behind).

The estimators only count: no mesh, no mixture discretisation, no segregation matrix (a class
width of 1e-9 would allocate 1e9 species). They err on the large side (a triangle mesh of cell
size h holds about 1.15/h^2 vertices per unit area; 1.5/h^2 is counted). This module estimates
the heap (march and 2-D path), the hopper discharge with and without ``[fill]``, the modulated
heap (switching, propagating, wedge) and the hopper kinematics; the chute and the tumbler
register their own ``sizes`` (which they also guard inside ``run``, recording the estimate in
``summary.json``, as the hopper kinematics does with its mesh).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

from femseg.errors import FemsegError
from femseg.resources import guard_resources

__all__ = ["Size", "estimate_sizes", "guard_scene", "register_estimator", "species_count",
           "species_key"]

VERTICES_PER_H2 = 1.5
"""Mesh vertices per h^2 of area (an equilateral triangle mesh has 2/sqrt(3) = 1.15)."""
ADAPTIVE_STEPS = 200
"""Stored steps assumed for an adaptive march (no fixed ``dx``), as the chute's guard does."""


@dataclass(frozen=True, slots=True)
class Size:
    """One allocation of a run: ``n_species`` fields of ``n_dofs`` dofs, ``n_steps`` steps,
    ``stored_steps`` of them kept; ``field`` is the key that sets the dofs and ``change`` what to
    do with it (``"reduce numerics.nx"``, ``"increase numerics.h_layer"``); ``species`` is the
    ``(key, change)`` that sets the species count, named instead when the species are what does
    not fit."""

    field: str
    n_species: int
    n_dofs: int
    n_steps: int = 1
    stored_steps: int = 0
    change: str = ""
    species: tuple[str, str] | None = None

    def guard_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`femseg.resources.guard_resources` for this size."""
        return {"n_species": self.n_species, "n_dofs": self.n_dofs, "n_steps": self.n_steps,
                "stored_steps": self.stored_steps, "field": self.field,
                "change": self.change or None}


Estimator = Callable[[Mapping[str, Any]], list[Size]]
_ESTIMATORS: dict[str, Estimator] = {}


def register_estimator(kind: str, estimator: Estimator) -> None:
    """Make :func:`guard_scene` size scene ``kind`` with ``estimator(params) -> [Size]``."""
    _ESTIMATORS[kind] = estimator


def estimate_sizes(kind: str, params: Mapping[str, Any]) -> list[Size]:
    """The sizes of a run of scene ``kind`` (empty if the kind registered no estimator)."""
    estimator = _ESTIMATORS.get(kind)
    return [] if estimator is None else estimator(params)


def guard_scene(kind: str, params: Mapping[str, Any], *, ranks: int = 1,
                available: float | None = None) -> list[dict[str, Any]]:
    """Refuse a run of ``kind`` whose memory would exceed the machine's (before any mesh).

    Returns:
        The estimate of every size (:func:`femseg.resources.guard_resources`).

    Raises:
        FemsegError: naming the key of the first size that does not fit.
    """
    return [guard_resources(**_culprit(s, ranks, available).guard_kwargs(), ranks=ranks,
                            available=available)
            for s in estimate_sizes(kind, params)]


def _culprit(size: Size, ranks: int, available: float | None) -> Size:
    """``size`` naming its species key if two species would fit where its species do not."""
    if size.species is None or size.n_species <= 2:
        return size
    try:
        guard_resources(**replace(size, n_species=2).guard_kwargs(), ranks=ranks,
                        available=available)
    except FemsegError:
        return size
    field, change = size.species
    return replace(size, field=field, change=change)


# -- counting helpers -----------------------------------------------------------------------
def species_count(m: Mapping[str, Any], *, discrete_default: int = 2) -> int:
    """Species a validated ``[mixture]`` section will give (femseg.mixture.discretise's rule).

    An inconsistent section (a_max <= a_min, a class wider than the range) counts 2 species: the
    scene refuses it itself, naming the key.
    """
    if m["distribution"] == "discrete":
        values = m.get("values")
        return len(values) if values else discrete_default
    width = m["a_max"] - m["a_min"]
    if m["rule"] == "midpoint":
        if width <= 0.0 or m["d_alpha"] > width:
            return 2
        return max(1, round(width / m["d_alpha"]))
    pieces = 2 if m["rule"] == "composite_gauss" and m["distribution"] == "triangular" else 1
    return m["n_nodes"] * pieces


def species_key(m: Mapping[str, Any]) -> tuple[str, str]:
    """The ``[mixture]`` key that sets the species count and what to do with it."""
    if m["distribution"] == "discrete":
        return "mixture.values", "fewer mixture.values"
    if m["rule"] == "midpoint":
        return "mixture.d_alpha", "increase mixture.d_alpha"
    return "mixture.n_nodes", "reduce mixture.n_nodes"


def _largest_size(m: Mapping[str, Any]) -> float:
    """An upper bound of the mean particle diameter (mm) of a ``[mixture]`` section."""
    if m["property"] == "density":
        return m["d"]
    if m["distribution"] == "discrete" and m.get("values"):
        return m["d0"] * max(m["values"])
    return m["d0"] * max(m["a_max"], m["a_min"])


def _steps(duration: float, dt: float) -> int:
    return max(1, math.ceil(duration / dt))


def _vertices(area: float, h: float) -> int:
    return math.ceil(VERTICES_PER_H2 * area / h**2)


# -- heap -----------------------------------------------------------------------------------
def heap_sizes(p: Mapping[str, Any]) -> list[Size]:
    """Heap (ch. 3): the march keeps every step's profile of every species (``n_z + 1`` nodes,
    ``x_end/dx`` steps); the 2-D path solves ``(nx_2d + 1)(nz_2d + 1)`` dofs per species."""
    n, nm, key = species_count(p["mixture"]), p["numerics"], species_key(p["mixture"])
    sizes = []
    if nm["path"] in ("march", "both"):
        stored = _steps(nm["x_end"], nm["dx"]) if nm["dx"] else ADAPTIVE_STEPS
        sizes.append(Size("numerics.n_z", n, nm["n_z"] + 1, stored, stored, species=key))
    if nm["path"] in ("2d", "both"):
        field = "numerics.nx_2d" if nm["nx_2d"] >= nm["nz_2d"] else "numerics.nz_2d"
        sizes.append(Size(field, n, (nm["nx_2d"] + 1) * (nm["nz_2d"] + 1), nm["picard_max"],
                          species=key))
    return sizes


# -- hopper discharge and centre filling ----------------------------------------------------
def _hopper_mesh(p: Mapping[str, Any]) -> tuple[int, str]:
    """Vertices of the material mesh of the left half-hopper and the cell size that sets most.

    Bulk W/2 x H at h_bulk, the layer band (W/2)/cos(eta) x delta at h_layer, the centre band
    H x centre_width at h_centre (defaults as the scene: h_layer, delta/2).
    """
    hp, nm = p["hopper"], p["numerics"]
    delta = hp["delta"] * _largest_size(p["mixture"])  # mm
    h_layer = nm["h_layer"]
    h_bulk = max(nm["h_bulk"], h_layer)
    h_centre = min(nm["h_centre"] if nm["h_centre"] is not None else h_layer, h_bulk)
    width = nm["centre_width"] if nm["centre_width"] is not None else 0.5 * delta
    half = 0.5 * hp["W"]
    centre = "numerics.h_centre" if nm["h_centre"] is not None else "numerics.h_layer"
    parts: dict[str, int] = {}
    for key, area, h in (("numerics.h_bulk", half * hp["H"], h_bulk),
                         ("numerics.h_layer", half / math.cos(math.radians(hp["eta"])) * delta,
                          h_layer),
                         (centre, hp["H"] * width, h_centre)):
        parts[key] = parts.get(key, 0) + _vertices(area, h)
    return sum(parts.values()) + 1, max(parts, key=parts.__getitem__)


def hopper_sizes(p: Mapping[str, Any]) -> list[Size]:
    """Hopper (ch. 5): every species on the material mesh for t_end/dt steps (t_end at most the
    emptying time W H/Q), the P2 bulk-velocity solve, and with ``[fill]`` the fill's heaps."""
    hp, nm, rn = p["hopper"], p["numerics"], p["run"]
    n = species_count(p["mixture"])
    dofs, field = _hopper_mesh(p)
    t_end = hp["W"] * hp["H"] / hp["Q"]
    if rn["t_end"] is not None:
        t_end = min(t_end, rn["t_end"])
    key = species_key(p["mixture"])
    sizes = [Size(field, n, dofs, _steps(t_end, nm["dt"]), change=f"increase {field}",
                  species=key),
             Size("numerics.h_kinematics", 1,
                  4 * _vertices(0.5 * hp["W"] * hp["H"], nm["h_kinematics"]),
                  change="increase numerics.h_kinematics")]
    if p.get("fill") is not None:
        sizes += fill_sizes(p["fill"], n=n, height=hp["H"], species=key)
    return sizes


def fill_sizes(f: Mapping[str, Any], *, n: int, height: float,
               species: tuple[str, str] | None = None) -> list[Size]:
    """Centre filling (§5.2): one heap march at a time (``n_z + 1`` nodes, ``1/dx`` steps
    kept); every march's deposit profile (``n_x + 1`` points per sampled height and phase) and
    the stage grid (``H/dz`` bands of ``n_x + 1`` points) of every species."""
    phases = 2 if f.get("modulation") is not None else 1
    stored = _steps(1.0, f["dx"])
    profiles = f["heights"] * phases
    bands = _steps(height, f["dz"])
    field, change = (("fill.dz", "increase fill.dz") if bands >= profiles
                     else ("fill.heights", "reduce fill.heights"))
    if f["n_x"] > max(bands, profiles):
        field, change = "fill.n_x", "reduce fill.n_x"
    return [Size("fill.n_z", n, f["n_z"] + 1, stored * f["heights"] * phases, stored,
                 species=species),
            Size(field, n, f["n_x"] + 1, 1, profiles + bands, change=change, species=species)]


# -- modulated heap -------------------------------------------------------------------------
def _cycle_steps(p: Mapping[str, Any]) -> int:
    """Steps of the switching/propagating run: cycles x sum of tau_j/dt (tau_j in each phase's
    own time scale, eq. 4.3; 1 when a phase's tau cannot be told from the file alone)."""
    h, dt = p["heap"], p["numerics"]["dt"]
    length = h["L"] if h["L"] is not None else h["W"]
    d_bar = _largest_size(p["mixture"])
    total = 0
    for ph in p["phase"]:
        tau = ph["tau"]
        if tau is None and ph["q"] is not None and ph["t"] is not None:
            delta = ph["delta"] or h["delta"] or 10.0 * d_bar
            tau = 2.0 * ph["q"] * ph["t"] / (delta * length)
        total += _steps(tau, dt) if tau else 1
    return max(1, total * p["run"]["cycles"])


def modulated_sizes(p: Mapping[str, Any]) -> list[Size]:
    """Modulated heap (ch. 4): the switching and propagating models solve every species on the
    (nx + 1)(nz + 1) layer grid; the wedge on (wedge.nx + 1)(n_layer + n_bed + 1) moving nodes for
    times[-1]/dt steps."""
    n, key = species_count(p["mixture"]), species_key(p["mixture"])
    if p["run"]["model"] == "wedge":
        w = p["wedge"]
        rows = w["n_layer"] + w["n_bed"] + 1
        field = "wedge.nx" if w["nx"] >= rows else (
            "wedge.n_bed" if w["n_bed"] >= w["n_layer"] else "wedge.n_layer")
        return [Size(field, n, (w["nx"] + 1) * rows, _steps(max(w["times"]), w["dt"]),
                     species=key)]
    nm = p["numerics"]
    field = "numerics.nx" if nm["nx"] >= nm["nz"] else "numerics.nz"
    return [Size(field, n, (nm["nx"] + 1) * (nm["nz"] + 1), _cycle_steps(p), species=key)]


# -- hopper bulk kinematics -----------------------------------------------------------------
def hopper_kinematics_sizes(p: Mapping[str, Any]) -> list[Size]:
    """Hopper kinematics (App. G): one scalar solve on the (half) hopper, at most W x H of
    area, with rows and columns ``mesh.h`` apart."""
    g, mesh = p["geometry"], p["mesh"]
    area = g["W"] * g["total_height"] * (0.5 if mesh["half"] else 1.0)
    return [Size("mesh.h", 1, math.ceil(area / mesh["h"]**2) + 1, change="increase mesh.h")]


register_estimator("heap", heap_sizes)
register_estimator("hopper_kinematics", hopper_kinematics_sizes)
register_estimator("hopper", hopper_sizes)
register_estimator("modulated_heap", modulated_sizes)
