"""Resource guard: estimate a run's memory and time from its size before allocating anything.

A scene calls :func:`guard_resources` with the numbers its inputs imply (species, dofs per
species, steps, and how many steps of every species' field it keeps) before it builds a mesh or
allocates state; a run that could not fit into this machine's memory is refused as bad input,
naming the key to change, the estimate and the memory available, instead of being killed by the
kernel minutes later.

The model is deliberately simple and errs on the large side (bytes, global over all ranks)::

    memory = ranks * BASE_BYTES                       # interpreter, DOLFINx, PETSc, JIT
           + n_dofs * BYTES_PER_DOF                    # mesh, sparsity, matrices, KSP/ILU
           + n_dofs * n_species * BYTES_PER_SPECIES_DOF   # C, C_old, C_older, rhs, work
           + 8 * n_dofs * n_species * stored_steps    # fields kept for output (marching)
           + n_species**2 * BYTES_PER_SPECIES_PAIR     # S, kappa / Lambda and their work copies
    time   = SECONDS_PER_SPECIES_DOF_STEP * n_species * n_dofs * n_steps / ranks

The time is an order of magnitude (a Picard sweep costs one scalar solve per species), reported
with the estimate, never a reason to refuse.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from femseg.errors import FemsegError, require_int, require_range

__all__ = ["available_memory", "estimate_resources", "format_bytes", "guard_resources"]

BASE_BYTES = 300e6
BYTES_PER_DOF = 2000.0
BYTES_PER_SPECIES_DOF = 80.0
BYTES_PER_SPECIES_PAIR = 32.0
SECONDS_PER_SPECIES_DOF_STEP = 2e-6
MEMORY_FRACTION = 0.8
"""A run may use at most this fraction of the memory available when it starts."""


def format_bytes(n: float) -> str:
    """``"1.5 GB"`` (decimal units) of a number of bytes."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if abs(n) >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n:.0f} B"


def _meminfo_available() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) * 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cgroup_available() -> float | None:
    """Memory left under a cgroup v2 limit (a container or a batch job), if any."""
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit == "max":
            return None
        used = float(Path("/sys/fs/cgroup/memory.current").read_text().strip())
        return float(limit) - used
    except (OSError, ValueError):
        return None


def available_memory() -> float:
    """Bytes of memory available to new allocations on this machine (and its cgroup limit)."""
    candidates = [m for m in (_meminfo_available(), _cgroup_available()) if m is not None]
    if not candidates:
        candidates.append(float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")))
    return max(min(candidates), 0.0)


def estimate_resources(*, n_species: int, n_dofs: int, n_steps: int = 1, stored_steps: int = 0,
                       ranks: int = 1) -> dict[str, float]:
    """Estimated memory (bytes, all ranks) and run time (s) of the model of the module docstring.

    Args:
        n_species: number of species solved.
        n_dofs: global dofs per species.
        n_steps: time steps or marching stations.
        stored_steps: steps of every species' field kept in memory (0 if none).
        ranks: MPI ranks of the run.
    """
    n_species = require_int("n_species", n_species, 1)
    n_dofs = require_int("n_dofs", n_dofs, 1)
    n_steps = require_int("n_steps", n_steps, 0)
    stored_steps = require_int("stored_steps", stored_steps, 0)
    ranks = require_int("ranks", ranks, 1)
    memory = (ranks * BASE_BYTES + n_dofs * BYTES_PER_DOF
              + float(n_dofs) * n_species * (BYTES_PER_SPECIES_DOF + 8.0 * stored_steps)
              + float(n_species)**2 * BYTES_PER_SPECIES_PAIR)
    seconds = SECONDS_PER_SPECIES_DOF_STEP * float(n_species) * n_dofs * max(n_steps, 1) / ranks
    return {"memory_bytes": memory, "time_s": seconds, "n_species": n_species, "n_dofs": n_dofs,
            "n_steps": n_steps, "stored_steps": stored_steps, "ranks": ranks}


def guard_resources(*, n_species: int, n_dofs: int, n_steps: int = 1, stored_steps: int = 0,
                    field: str, ranks: int = 1, available: float | None = None,
                    fraction: float = MEMORY_FRACTION, change: str | None = None
                    ) -> dict[str, Any]:
    """Refuse a run whose estimated memory exceeds ``fraction`` of the available memory.

    Call it on every rank with the same global numbers (it does not communicate), before any
    allocation that scales with them.

    Args:
        n_species, n_dofs, n_steps, stored_steps, ranks: see :func:`estimate_resources`.
        field: the input key that sets the size (``"numerics.n_cells"``), named in the error.
        available: bytes available (default: :func:`available_memory`).
        fraction: the share of the available memory a run may use.
        change: what to do with ``field`` (default ``"reduce <field>"``; a cell size is
            increased).

    Returns:
        The estimate, with ``available_bytes``, for ``summary.json``.

    Raises:
        FemsegError: naming ``field``, with the estimate and this machine's memory.
    """
    fraction = require_range("fraction", fraction, 0.0, 1.0, lo_open=True)
    estimate = estimate_resources(n_species=n_species, n_dofs=n_dofs, n_steps=n_steps,
                                  stored_steps=stored_steps, ranks=ranks)
    free = available_memory() if available is None else float(available)
    estimate["available_bytes"] = free
    need = estimate["memory_bytes"]
    if need > fraction * free:
        hours = estimate["time_s"] / 3600.0
        raise FemsegError(
            field,
            f"the run would need about {format_bytes(need)} of memory ({n_species} species x "
            f"{n_dofs} dofs x {n_steps} steps, {stored_steps} stored; about {hours:.3g} h) but "
            f"this machine has {format_bytes(free)} available",
            f"a size needing at most {format_bytes(fraction * free)}: "
            f"{change or 'reduce ' + field}",
        )
    return estimate
