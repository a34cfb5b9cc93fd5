"""Problems: what the transient driver advances — a species system, its domain and its motion.

:class:`femseg.timestepping.TimeStepper` advances a :class:`Problem` through steps t -> t + h:

    problem.prepare(t, h, scheme)    # kinematics at the step's time, mesh at its configuration
    problem.system.solve(...)        # Picard on the species, one compiled form
    problem.accept(t + h)            # shift levels, move the mesh to x^{n+1}, budgets, remesh
  or problem.cancel()                # a trial solve whose result is discarded (step doubling)

and, for rejected adaptive steps, ``snapshot()``/``restore()`` (concentration levels *and*
geometry). Checkpoints carry ``checkpoint_state()``: dof-keyed arrays and JSON metadata, including
the node positions and the domain generation with the recipe that rebuilds it, so a resumed run
performs exactly the operations of an uninterrupted one.

* :class:`FixedProblem` — a species system on a fixed mesh with optional time-dependent
  kinematics (the tumbler; the switching model of ch. 4).
* :class:`MovingProblem` — a domain whose boundary moves with the flow (the wedge front of
  ch. 4, hopper discharge of ch. 5): conservative ALE (:mod:`femseg.ale`, forms assembled on the
  step's midpoint configuration for Euler/Crank-Nicolson and on x^{n+1} for BDF2, exact discrete
  geometric conservation law), node positions from the scene's motion (:mod:`femseg.motion`), and
  remeshing with a field transfer (:mod:`femseg.remesh`) when the mesh quality requires it. Every
  accepted step updates a per-species volume ledger — initial = in the domain + what left through
  each named boundary group + transfer defects — so budgets are checked as the run goes.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import ufl
from dolfinx import fem, la
from mpi4py import MPI

from femseg.ale import AleGeometry
from femseg.domain import Domain
from femseg.errors import FemsegError
from femseg.kinematics.base import Kinematics
from femseg.motion import reference_areas
from femseg.remesh import transfer
from femseg.species import SpeciesIntegrals, SpeciesSystem

__all__ = [
    "FixedProblem",
    "MovingProblem",
    "Problem",
    "RemeshPolicy",
    "VolumeLedger",
    "assembly_time",
]


def assembly_time(t: float, h: float, scheme: str) -> float:
    """Time at which the step's operator is evaluated: the midpoint for one-step schemes.

    Euler and Crank–Nicolson assemble on the midpoint configuration x^{n+1/2} (the ALE form's
    exact discrete GCL needs it), so their kinematics are evaluated at t + h/2; BDF2 assembles on
    x^{n+1} at t + h. On a fixed mesh the same rule gives Crank–Nicolson its midpoint operator.
    """
    return t + (h if scheme == "bdf2" else 0.5 * h)


class Problem(Protocol):
    """What :class:`~femseg.timestepping.TimeStepper` advances (see the module docstring)."""

    @property
    def system(self) -> SpeciesSystem: ...

    @property
    def restarted(self) -> bool:
        """True once after the discrete space changed (a remesh): multistep schemes restart."""
        ...

    def prepare(self, t: float, h: float, scheme: str) -> None: ...

    def cancel(self) -> None: ...

    def accept(self, t_new: float, *, final: bool = True) -> None: ...

    def snapshot(self) -> Any: ...

    def restore(self, snap: Any) -> None: ...

    def checkpoint_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]: ...

    def resume_domain(self, meta: Mapping[str, Any]) -> None: ...

    def load_state(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None: ...


class FixedProblem:
    """A species system on a fixed mesh, with optional time-dependent kinematics.

    Args:
        system: the species system (its ``dt`` Constant is set by the driver).
        kinematics: a provider whose ``update(t, domain)`` is called at the assembly time of every
            step (:func:`assembly_time`), or None for fixed coefficients.
        domain: the domain handed to ``kinematics.update``.
    """

    def __init__(self, system: SpeciesSystem, *, kinematics: Kinematics | None = None,
                 domain: Domain | None = None) -> None:
        if kinematics is not None and domain is None:
            raise FemsegError("domain", "time-dependent kinematics need their domain", "a Domain")
        self._system = system
        self.kinematics = kinematics
        self.domain = domain

    @property
    def system(self) -> SpeciesSystem:
        """The species system."""
        return self._system

    @property
    def restarted(self) -> bool:
        """A fixed problem never changes its space."""
        return False

    def prepare(self, t: float, h: float, scheme: str) -> None:
        """Update time-dependent kinematics for the step t -> t + h."""
        if self.kinematics is not None:
            self.kinematics.update(assembly_time(t, h, scheme), self.domain)

    def cancel(self) -> None:
        """Nothing to undo on a fixed mesh."""

    def accept(self, t_new: float, *, final: bool = True) -> None:
        """Shift the levels: C_older <- C_old <- C."""
        self._system.advance()

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the levels C_old, C_older."""
        return self._system.C_old.copy(), self._system.C_older.copy()

    def restore(self, snap: tuple[np.ndarray, np.ndarray]) -> None:
        """Restore the levels of :meth:`snapshot`."""
        self._system.C_old[:], self._system.C_older[:] = snap

    def checkpoint_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The levels (dof-keyed) and no metadata."""
        return {"C_old": self._system.C_old, "C_older": self._system.C_older}, {}

    def resume_domain(self, meta: Mapping[str, Any]) -> None:
        """The mesh is rebuilt identically from the configuration: nothing to do."""

    def load_state(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
        """Set the levels from a checkpoint."""
        s = self._system
        s.C_old[:], s.C_older[:] = arrays["C_old"], arrays["C_older"]
        s.C[:] = s.C_old


# -- moving domains -------------------------------------------------------------------------------
@dataclass(slots=True)
class VolumeLedger:
    """Per-species volume accounts of a moving-domain run (eq. 5.1 integrated over Omega(t)).

    Attributes:
        initial: volume of every species in the domain at the start.
        outflow: name of a boundary group -> volume that left through it (negative = entered).
        transfer_defect: volume created by field transfers (new - old), summed over remeshes.
        remeshes: one report per remesh (time, generation, per-species defect, sum-c drift).
    """

    initial: np.ndarray
    outflow: dict[str, np.ndarray] = field(default_factory=dict)
    transfer_defect: np.ndarray | None = None
    multistep: np.ndarray | None = None
    history: list[list[float]] = field(default_factory=list)
    remeshes: list[dict[str, Any]] = field(default_factory=list)

    def relative_error(self, in_domain: np.ndarray) -> np.ndarray:
        """|initial + transfer defects - in domain - outflow - multistep| / initial, per species."""
        out = sum(self.outflow.values(), np.zeros_like(self.initial))
        defect = 0.0 if self.transfer_defect is None else self.transfer_defect
        multistep = 0.0 if self.multistep is None else self.multistep
        scale = np.maximum(np.abs(self.initial), 1e-300)
        return np.abs(self.initial + defect - in_domain - out - multistep) / scale

    def book_volumes(self, volumes: np.ndarray, scheme: str) -> None:
        """Record the volumes after an accepted step (BDF2 conserves a two-level combination).

        A BDF2 step conserves (3 M^{n+1} - 4 M^n + M^{n-1})/2 against the booked fluxes, so the
        account ``multistep`` collects (1/2)[(M^{n+1} - M^n) - (M^n - M^{n-1})] per BDF2 step and
        initial = M^N + outflow + multistep holds to round-off (derived by telescoping).
        """
        if scheme == "bdf2" and len(self.history) == 2:
            m_old, m_older = (np.asarray(h) for h in self.history)
            self.multistep = self.multistep + 0.5 * ((volumes - m_old) - (m_old - m_older))
        self.history = [volumes.tolist(), *self.history[:1]]

    def as_dict(self) -> dict[str, Any]:
        """JSON-able accounts."""
        def listed(a: np.ndarray | None) -> list[float] | None:
            return None if a is None else np.asarray(a).tolist()

        return {"initial": listed(self.initial),
                "outflow": {k: listed(v) for k, v in self.outflow.items()},
                "transfer_defect": listed(self.transfer_defect),
                "multistep": listed(self.multistep), "history": self.history,
                "remeshes": self.remeshes}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> VolumeLedger:
        """Inverse of :meth:`as_dict`."""
        def array(a: Any) -> np.ndarray | None:
            return None if a is None else np.asarray(a, dtype=float)

        return cls(initial=array(data["initial"]),
                   outflow={k: array(v) for k, v in data["outflow"].items()},
                   transfer_defect=array(data["transfer_defect"]),
                   multistep=array(data["multistep"]),
                   history=[list(h) for h in data["history"]],
                   remeshes=list(data["remeshes"]))


@dataclass(frozen=True, slots=True, kw_only=True)
class RemeshPolicy:
    """When and how a moving domain is rebuilt.

    Attributes:
        needed: ``needed(domain) -> bool`` after an accepted step (e.g. a mesh-quality test).
        recipe: ``recipe(domain, t) -> dict``: JSON-able description of the geometry to mesh now.
        build: ``build(recipe, generation) -> Domain``: deterministic (gmsh on rank 0), so a
            resumed run rebuilds the same mesh from the recipe stored in its checkpoint.
        restore_volume: restore every species' volume exactly in each transfer (keeping
            sum c = 1), instead of reporting the interpolation defect.
    """

    needed: Callable[[Domain], bool]
    recipe: Callable[[Domain, float], dict[str, Any]]
    build: Callable[[Mapping[str, Any], int], Domain]
    restore_volume: bool = False


Mover = Callable[[Domain, float, float], np.ndarray]
"""``move(domain, t_old, t_new) -> positions``: the node positions (geometry-node order, owned
and ghost, shape ``(n_nodes, gdim)``) at ``t_new``, from the current geometry at ``t_old``."""

SystemBuilder = Callable[[Domain, Any], SpeciesSystem]
"""``build_system(domain, ale) -> SpeciesSystem`` whose TransportTerms use ``ale.velocity``
(and ``ale.velocity_prev``) as mesh velocity and the kinematics' fields for that domain."""


class MovingProblem:
    """A species system on a moving, remeshed domain (see the module docstring).

    Args:
        domain: the initial domain (generation 0, or the one a checkpoint names).
        kinematics: flow provider; updated at every step's assembly time on the current geometry.
        build_system: creates the species system on a domain (called again after every remesh).
        move: node positions at the end of a step (:data:`Mover`).
        flux_groups: name -> boundary names whose outward flux is booked in the ledger each step
            (e.g. ``{"outlet": ("outlet",)}``); the system's terms must declare them.
        remesh: the remesh policy, or None for a mesh that is never rebuilt.
        recipe: recipe of the initial domain (stored in checkpoints; default ``{}``).
        t0: initial time (kinematics are evaluated there for the initial integrals).
    """

    def __init__(self, domain: Domain, *, kinematics: Kinematics, build_system: SystemBuilder,
                 move: Mover, flux_groups: Mapping[str, Sequence[str]] | None = None,
                 remesh: RemeshPolicy | None = None, recipe: Mapping[str, Any] | None = None,
                 t0: float = 0.0) -> None:
        self.kinematics = kinematics
        self._build_system = build_system
        self._move = move
        self.flux_groups = {k: tuple(v) for k, v in (flux_groups or {}).items()}
        self.remesh_policy = remesh
        self.pre_transfer_bounds: tuple[float, float, float] | None = None
        self.recipe: dict[str, Any] = dict(recipe or {})
        self._restarted = False
        self._pending: tuple[float, float, str] | None = None
        self.ledger: VolumeLedger | None = None
        self._attach(domain, t0)

    # -- set-up ----------------------------------------------------------------------------------
    def _attach(self, domain: Domain, t: float) -> None:
        """Build the ALE geometry, kinematics fields, species system and integrals on ``domain``."""
        self.domain = domain
        reference_areas(domain)  # the "as built" cell areas of the remesh test, before any move
        self.ale = AleGeometry(domain.mesh)
        self.kinematics.update(t, domain)
        self._system = self._build_system(domain, self.ale)
        self._integrals = SpeciesIntegrals(self._system, facets={
            name: domain.boundary_ids(*names) for name, names in self.flux_groups.items()})
        self._node_of_dof = _node_of_dof(self._system)
        v = ufl.TestFunction(self._system.V)
        self._lumped = fem.form(v * ufl.dx(domain=domain.mesh, metadata={"quadrature_degree": 1}))

    @property
    def system(self) -> SpeciesSystem:
        """The species system on the current domain."""
        return self._system

    @property
    def restarted(self) -> bool:
        """True once after a remesh (multistep schemes restart with one Euler step)."""
        flag, self._restarted = self._restarted, False
        return flag

    def volumes(self, C: np.ndarray | None = None) -> np.ndarray:
        """Volume int c_i dx = sum_j c_ij int phi_j dx of every species (exact for P1), current
        geometry; one vector assembly for all species."""
        lumped = fem.assemble_vector(self._lumped)
        lumped.scatter_reverse(la.InsertMode.add)  # owned entries get the ghosts' contributions
        m = lumped.array
        owned = self._system.n_owned
        C = self._system.C_old if C is None else C
        return self._system.comm.allreduce(m[:owned] @ C[:owned], op=MPI.SUM)

    def start_ledger(self) -> VolumeLedger:
        """Open the volume accounts from the current state (call once, after the initial state)."""
        n = self._system.n
        volumes = self.volumes()
        self.ledger = VolumeLedger(initial=volumes, transfer_defect=np.zeros(n),
                                   outflow={k: np.zeros(n) for k in self.flux_groups},
                                   multistep=np.zeros(n), history=[volumes.tolist()])
        return self.ledger

    def budget_error(self) -> np.ndarray:
        """Per-species relative error of the volume ledger now (see :class:`VolumeLedger`)."""
        if self.ledger is None:
            raise FemsegError("budget", "no ledger was opened", "start_ledger() first")
        return self.ledger.relative_error(self.volumes())

    # -- stepping --------------------------------------------------------------------------------
    def prepare(self, t: float, h: float, scheme: str) -> None:
        """Place the mesh for the step t -> t + h and evaluate the kinematics there."""
        if self._pending is not None:
            self.cancel()
        x_new = self._move(self.domain, t, t + h)
        self.ale.begin_step(x_new, h, scheme)
        self.kinematics.update(assembly_time(t, h, scheme), self.domain)
        self._pending = (t, h, scheme)

    def cancel(self) -> None:
        """Discard a prepared step: the mesh returns to x^n."""
        if self._pending is not None:
            self.ale.cancel_step()
            self._pending = None

    def accept(self, t_new: float, *, final: bool = True) -> None:
        """Book the step's boundary fluxes, shift the levels, move to x^{n+1}, remesh if needed.

        Args:
            t_new: the time reached.
            final: False for the first half of a step-doubling pair: no remesh inside a step
                that may still be rejected.
        """
        if self._pending is None:
            raise FemsegError("numerics", "accept() without a prepared step", "prepare() first")
        t, h, scheme = self._pending
        system = self._system
        if self.ledger is not None:
            for name in self.flux_groups:
                self.ledger.outflow[name] += h * self._integrals.step_flux(
                    name, system.C, system.C_old, scheme=scheme)
        system.advance()
        self.ale.end_step()
        self._pending = None
        if self.ledger is not None:
            self.ledger.book_volumes(self.volumes(), scheme)
        policy = self.remesh_policy
        if final and policy is not None and policy.needed(self.domain):
            self._remesh(policy, t_new)

    def take_pre_transfer_bounds(self) -> tuple[float, float, float] | None:
        """``(min, max, sum drift)`` of c just before the last remesh's transfer, once (then None).

        The transfer's volume restoration clips negative values and renormalises sum c = 1, so a
        bounds or sum check that reads only the field after a step with a remesh would not see
        what that step left.
        """
        bounds, self.pre_transfer_bounds = self.pre_transfer_bounds, None
        return bounds

    def _remesh(self, policy: RemeshPolicy, t: float) -> None:
        old_domain, old_system = self.domain, self._system
        recipe = policy.recipe(old_domain, t)
        new_domain = policy.build(recipe, old_domain.generation + 1)
        before = self.volumes()
        # the transfer's volume restoration clips negative values: what the step left is
        # recorded first, so a bounds check sees it (not only the clipped field)
        self.pre_transfer_bounds = (*old_system.bounds(old_system.C_old),
                                    old_system.sum_drift(old_system.C_old))
        C_new, report = transfer(old_domain, new_domain, old_system.C_old,
                                 restore_volume=policy.restore_volume, spaces=(old_system.V, None))
        self.recipe = dict(recipe)
        self._attach(new_domain, t)
        self._system.set_state(C_new)
        after = self.volumes()
        if self.ledger is not None:
            self.ledger.transfer_defect = self.ledger.transfer_defect + (after - before)
            self.ledger.history = [after.tolist()]  # a multistep scheme restarts here
            self.ledger.remeshes.append({
                "t": t, "generation": new_domain.generation, "cells": new_domain.num_cells,
                "relative_volume_defect": ((after - before) / np.maximum(np.abs(before), 1e-300)
                                           ).tolist(),
                "sum_drift": self._system.sum_drift(),
                "c_range_before": list(self.pre_transfer_bounds[:2]),
                "sum_drift_before": self.pre_transfer_bounds[2],
                **{k: v for k, v in report.items()
                                                          if isinstance(v, int | float | str)}})
        self._restarted = True

    # -- snapshots and checkpoints ----------------------------------------------------------------
    def snapshot(self) -> tuple[np.ndarray, np.ndarray, Any, VolumeLedger | None]:
        """Levels, geometry and ledger before a trial step (no remesh happens inside a step)."""
        ledger = None if self.ledger is None else VolumeLedger.from_dict(self.ledger.as_dict())
        return (self._system.C_old.copy(), self._system.C_older.copy(), self.ale.snapshot(),
                ledger)

    def restore(self, snap: tuple[np.ndarray, np.ndarray, Any, VolumeLedger | None]) -> None:
        """Return to a :meth:`snapshot` (a rejected adaptive step)."""
        self.cancel()
        C_old, C_older, geometry, ledger = snap
        self._system.C_old[:], self._system.C_older[:] = C_old, C_older
        self.ale.restore(geometry)
        self.ledger = ledger

    def checkpoint_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Levels and node positions (dof-keyed) plus generation, recipe and ledger."""
        x_old, x_older = self.ale.positions()  # AleLevels(old, older)
        arrays = {"C_old": self._system.C_old, "C_older": self._system.C_older,
                  "x_old": x_old[self._node_of_dof], "x_older": x_older[self._node_of_dof]}
        meta = {"generation": self.domain.generation, "recipe": self.recipe,
                "ledger": None if self.ledger is None else self.ledger.as_dict()}
        return arrays, meta

    def resume_domain(self, meta: Mapping[str, Any]) -> None:
        """Rebuild the domain a checkpoint was written on, if it is not the current one."""
        generation = int(meta.get("generation", 0))
        if generation == self.domain.generation and meta.get("recipe", {}) == self.recipe:
            return
        if self.remesh_policy is None:
            raise FemsegError("resume", f"the checkpoint is of mesh generation {generation}",
                              "a problem with a remesh policy")
        self.recipe = dict(meta["recipe"])
        self._attach(self.remesh_policy.build(self.recipe, generation), 0.0)

    def load_state(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
        """Set levels, geometry and ledger from a checkpoint (after :meth:`resume_domain`)."""
        s = self._system
        s.C_old[:], s.C_older[:] = arrays["C_old"], arrays["C_older"]
        s.C[:] = s.C_old
        gdim = self.domain.gdim
        x_old = np.zeros((self._node_of_dof.size, gdim))
        x_older = np.zeros_like(x_old)
        x_old[self._node_of_dof] = np.asarray(arrays["x_old"]).reshape(-1, gdim)
        x_older[self._node_of_dof] = np.asarray(arrays["x_older"]).reshape(-1, gdim)
        self.ale.reset(x_old, x_older=x_older)
        if meta.get("ledger") is not None:
            self.ledger = VolumeLedger.from_dict(meta["ledger"])


def _node_of_dof(system: SpeciesSystem) -> np.ndarray:
    """Geometry node of every (owned and ghost) P1 dof of the system's space."""
    V = system.V
    mesh = V.mesh
    n_cells = mesh.topology.index_map(mesh.topology.dim).size_local
    n_cells += mesh.topology.index_map(mesh.topology.dim).num_ghosts
    node_of_dof = np.full(system.n_local, -1, dtype=np.int64)
    node_of_dof[V.dofmap.list[:n_cells].ravel()] = mesh.geometry.dofmaps[0][:n_cells].ravel()
    if np.any(node_of_dof < 0) or not math.isclose(float(np.unique(node_of_dof).size),
                                                   float(node_of_dof.size)):
        raise FemsegError("mesh", "P1 dofs do not match the geometry nodes one to one",
                          "a P1 species space on an affine mesh")
    return node_of_dof

