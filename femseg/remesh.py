"""Remeshing a moving domain: rebuild the mesh, move every species to it, account for the volume.

A hopper discharge compresses its bulk mesh until the cells are too flat (derived in MOVING.md
§3: the domain below the free surface shrinks to nothing), so the mesh is rebuilt from time to
time. :class:`Remesher` decides when (:func:`~femseg.motion.quality` against thresholds), calls
the scene's builder of the current geometry (a gmsh model through
:func:`~femseg.domain.gmsh_domain`: gmsh runs on rank 0, a failure is raised on every rank) and
moves the concentrations with :func:`transfer`.

Transfer. The n species are interpolated nodally (P1) from the old mesh to the new one in one
blocked ``Function.interpolate_nonmatching`` call (MPI-safe: DOLFINx locates every new node in
the distributed old mesh; the call runs on a cover of the owned nodes by cells and the ghosts
are then updated from their owners). Inside an old cell the new nodal values are convex
combinations of the old ones, so ``c >= 0`` and ``sum_i c_i = 1`` are kept; a new node slightly
outside the old polygon (round-off on a straight wall, a chord of a curved one) takes the
polynomial of the nearest old cell, which keeps ``sum_i c_i = 1`` but may undershoot by the
extrapolation. A constant component 1 travels in the same call: a node no old cell reached
(farther outside than the search padding) is reported as an error instead of silently receiving
zero.

Volume. The P1 volume of species i is exact with lumped weights,
``int c_i dx = sum_j m_j c_ij`` with ``m_j = int phi_j dx``; nodal interpolation changes it by
``O(h^2)`` (the report gives the relative defect of each species and ``max |sum_i c_i - 1|``).
With ``restore_volume=True`` the volumes are restored by iterative proportional fitting on
``m_j c_ij``: alternately scale each species to its target volume and each node to
``sum_i c_ij = 1``. Both steps are multiplicative, so ``c >= 0`` (after clipping the
extrapolation undershoots) and zeros stay zeros; the iteration ends on a node normalisation, so
``sum_i c_i = 1`` holds to round-off and the volumes to the iteration tolerance. The targets are
the old volumes scaled by the ratio of the new to the old area (``sum_i V_i = |Omega|`` must hold
on the new mesh; for a new mesh of the same polygon the ratio is 1 to round-off).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import ufl
from dolfinx import fem, la
from mpi4py import MPI

from femseg.domain import Domain
from femseg.errors import FemsegError, require_int, require_positive, require_range
from femseg.motion import MeshMotion, quality, record_reference, reference_areas

__all__ = ["Remesher", "lumped_volumes", "transfer"]


def _scalar_p1(domain: Domain, V: fem.FunctionSpace | None, field: str) -> fem.FunctionSpace:
    if V is None:
        return fem.functionspace(domain.mesh, ("Lagrange", 1))
    if V.mesh is not domain.mesh or V.value_shape != () or V.element.basix_element.degree != 1:
        raise FemsegError(field, "expected the scalar P1 space of the domain's mesh",
                          "fem.functionspace(domain.mesh, ('Lagrange', 1))")
    return V


def _block_map(V: fem.FunctionSpace, W: fem.FunctionSpace) -> np.ndarray:
    """Block dof of ``W`` (blocked P1) at every dof of ``V`` (scalar P1), checked by coordinates."""
    imap = V.dofmap.index_map
    block = np.full(imap.size_local + imap.num_ghosts, -1, dtype=np.int64)
    block[V.dofmap.list.ravel()] = W.dofmap.list.ravel()
    ok = np.all(block >= 0) and np.allclose(V.tabulate_dof_coordinates(),
                                            W.tabulate_dof_coordinates()[block], atol=1e-12)
    if not V.mesh.comm.allreduce(bool(ok), op=MPI.LAND):
        raise FemsegError("mesh", "scalar and blocked P1 dofs do not match", "an affine mesh")
    return block


def lumped_volumes(V: fem.FunctionSpace) -> np.ndarray:
    """``m_j = int phi_j dx`` for every local dof (owned and ghost) of a scalar P1 space."""
    v = ufl.TestFunction(V)
    m = fem.assemble_vector(fem.form(v * ufl.dx(domain=V.mesh, metadata={"quadrature_degree": 2})))
    m.scatter_reverse(la.InsertMode.add)
    m.scatter_forward()
    return m.array.copy()


def _volumes(comm: MPI.Comm, m: np.ndarray, C: np.ndarray, n_owned: int) -> np.ndarray:
    """Global P1 volumes ``sum_j m_j c_ij`` of every species (owned dofs only, then summed)."""
    local = np.ascontiguousarray(m[:n_owned] @ C[:n_owned], dtype=float)
    out = np.empty_like(local)
    comm.Allreduce(local, out, op=MPI.SUM)
    return out


def _defects(V: np.ndarray, V_ref: np.ndarray, area: float) -> np.ndarray:
    """Relative volume defects (a species of zero reference volume: relative to the area)."""
    scale = np.where(V_ref > 0.0, V_ref, area)
    return (V - V_ref) / scale


def _sum_drift(comm: MPI.Comm, C: np.ndarray, n_owned: int) -> float:
    local = float(np.abs(C[:n_owned].sum(axis=1) - 1.0).max(initial=0.0))
    return float(comm.allreduce(local, op=MPI.MAX))


def _fit(comm: MPI.Comm, C: np.ndarray, m: np.ndarray, target: np.ndarray, n_owned: int, *,
         area: float, tol: float, max_iterations: int) -> tuple[np.ndarray, int]:
    """Iterative proportional fitting of ``m_j c_ij`` to species volumes and unit node sums.

    Every rank updates its owned and ghost values with the same global factors, so ghost values
    stay equal to their owners'.
    """
    C = np.clip(C, 0.0, None)
    C /= C.sum(axis=1, keepdims=True)
    for iteration in range(max_iterations + 1):
        V = _volumes(comm, m, C, n_owned)
        if np.max(np.abs(_defects(V, target, area)), initial=0.0) <= tol:
            return C, iteration
        if np.any((V <= 0.0) & (target > 0.0)):
            lost = np.flatnonzero((V <= 0.0) & (target > 0.0)).tolist()
            raise FemsegError("remesh.restore_volume", f"species {lost} vanished in the "
                              "interpolation; their volume cannot be restored",
                              "a finer new mesh")
        C *= np.where(V > 0.0, target / np.where(V > 0.0, V, 1.0), 0.0)
        C /= C.sum(axis=1, keepdims=True)
    raise FemsegError("remesh.restore_volume", f"volumes not restored to {tol:g} in "
                      f"{max_iterations} iterations", "a finer new mesh or a larger tolerance")


def transfer(old: Domain, new: Domain, C_old: np.ndarray, *, restore_volume: bool = False,
             spaces: tuple[fem.FunctionSpace | None, fem.FunctionSpace | None] | None = None,
             padding: float | None = None, tol: float = 1e-14,
             max_iterations: int = 100) -> tuple[np.ndarray, dict]:
    """Move n species from one mesh to a non-matching one by nodal P1 interpolation.

    Args:
        old, new: the domains (the same region of space, meshed differently).
        C_old: concentrations ``(n_local_old, n)`` in the dof order of the old P1 space (owned
            and ghost dofs), as ``SpeciesSystem.C``.
        restore_volume: restore every species' volume (scaled by the area ratio) exactly, with
            ``sum_i c_i = 1`` and ``c >= 0`` at every node (iterative proportional fitting).
        spaces: the scalar P1 spaces ``(V_old, V_new)`` whose dof orders ``C_old`` and the result
            use (default: ``fem.functionspace(mesh, ("Lagrange", 1))`` on each mesh, which has
            the dof order of any P1 space created on that mesh).
        padding: how far (absolute) outside the old mesh a new node may lie and still take the
            nearest old cell (default: a tenth of the old mesh's longest edge; a larger padding
            makes the search slower: 2.6x for half the longest edge).
        tol: relative volume tolerance of the restoration.
        max_iterations: iteration limit of the restoration.

    Returns:
        ``(C_new, report)`` with ``C_new`` of shape ``(n_local_new, n)`` and the report
        ``volume_old``, ``volume_new`` (lists), ``volume_defect`` (relative, per species),
        ``max_volume_defect``, ``sum_drift`` (max ``|sum_i c_i - 1|`` on the new mesh),
        ``sum_drift_old``, ``min`` (smallest value), ``area_old``, ``area_new``,
        ``area_defect``, ``restored`` and, when restored, ``iterations`` and
        ``interpolation_defect`` (the defects before restoration).

    Raises:
        FemsegError: ``C_old`` for a wrong shape or non-finite values, ``remesh`` when new nodes
            lie outside the old mesh by more than ``padding``, ``remesh.restore_volume`` when
            the restoration fails.
    """
    V_old, V_new = spaces if spaces is not None else (None, None)
    V_old = _scalar_p1(old, V_old, "spaces[0]")
    V_new = _scalar_p1(new, V_new, "spaces[1]")
    comm = old.comm
    imap_old, imap_new = V_old.dofmap.index_map, V_new.dofmap.index_map
    n_local_old = imap_old.size_local + imap_old.num_ghosts
    C_old = np.asarray(C_old, dtype=float)
    if C_old.ndim != 2 or C_old.shape[0] != n_local_old or C_old.shape[1] < 1:
        raise FemsegError("C_old", f"got shape {C_old.shape}", f"shape ({n_local_old}, n >= 1)")
    if not np.all(np.isfinite(C_old)):
        raise FemsegError("C_old", "contains NaN or inf", "finite concentrations")
    n = C_old.shape[1]
    if padding is None:
        padding = 0.1 * _longest_edge(old)
    padding = require_positive("padding", padding)
    restore_volume = bool(restore_volume)
    require_range("tol", tol, 0.0, 1e-6, lo_open=True)
    max_iterations = require_int("max_iterations", max_iterations, 1)

    # one blocked interpolation: the n species and a constant 1 that marks nodes reached
    W_old = fem.functionspace(old.mesh, ("Lagrange", 1, (n + 1,)))
    W_new = fem.functionspace(new.mesh, ("Lagrange", 1, (n + 1,)))
    f_old, f_new = fem.Function(W_old), fem.Function(W_new)
    values = f_old.x.array.reshape(-1, n + 1)
    values[_block_map(V_old, W_old), :n] = C_old
    values[:, n] = 1.0
    cells = _covering_cells(V_new)
    data = fem.create_interpolation_data(W_new, W_old, cells, padding=padding)
    f_new.interpolate_nonmatching(f_old, cells, data)
    f_new.x.scatter_forward()
    C_all = f_new.x.array.reshape(-1, n + 1)[_block_map(V_new, W_new)]
    n_owned_old, n_owned_new = imap_old.size_local, imap_new.size_local
    lost = comm.allreduce(int(np.count_nonzero(np.abs(C_all[:n_owned_new, n] - 1.0) > 1e-8)),
                          op=MPI.SUM)
    if lost:
        raise FemsegError("remesh", f"{lost} nodes of the new mesh lie more than {padding:.3g} "
                          "outside the old mesh", "a new mesh of the old mesh's domain")
    C_new = np.ascontiguousarray(C_all[:, :n])
    reference_areas(new)  # the new mesh as built is the reference of its quality measure

    m_old, m_new = lumped_volumes(V_old), lumped_volumes(V_new)
    area_old = float(comm.allreduce(float(m_old[:n_owned_old].sum()), op=MPI.SUM))
    area_new = float(comm.allreduce(float(m_new[:n_owned_new].sum()), op=MPI.SUM))
    vol_old = _volumes(comm, m_old, C_old, n_owned_old)
    defect = _defects(_volumes(comm, m_new, C_new, n_owned_new), vol_old, area_old)
    report: dict = {"restored": restore_volume, "area_old": area_old, "area_new": area_new,
                    "area_defect": (area_new - area_old) / area_old,
                    "sum_drift_old": _sum_drift(comm, C_old, n_owned_old)}
    if restore_volume:
        # sum_i c_i = 1 at every node makes the species volumes add up to the new area: the
        # targets are the old volume fractions of that area (the old state's own sum-c drift,
        # if any, is the only defect left and is reported)
        target = vol_old * (area_new / vol_old.sum())
        C_new, iterations = _fit(comm, C_new, m_new, target, n_owned_new, area=area_old,
                                 tol=tol, max_iterations=max_iterations)
        report["iterations"] = iterations
        report["interpolation_defect"] = defect.tolist()
        report["max_interpolation_defect"] = float(np.abs(defect).max())
    vol_new = _volumes(comm, m_new, C_new, n_owned_new)
    defect = _defects(vol_new, vol_old, area_old)
    report.update(volume_old=vol_old.tolist(), volume_new=vol_new.tolist(),
                  volume_defect=defect.tolist(), max_volume_defect=float(np.abs(defect).max()),
                  sum_drift=_sum_drift(comm, C_new, n_owned_new),
                  min=float(comm.allreduce(float(C_new[:n_owned_new].min(initial=np.inf)),
                                           op=MPI.MIN)))
    return C_new, report


def _covering_cells(V: fem.FunctionSpace) -> np.ndarray:
    """Local cells that together hold every owned dof (greedy; ghosts come from their owners).

    A P1 node lies in about six triangles; interpolating on a cover instead of on every cell
    halves the points DOLFINx has to locate in the old mesh (measured 0.67 s vs 1.27 s for 13k
    cells), the dominant cost of a transfer.
    """
    imap = V.dofmap.index_map
    covered = np.zeros(imap.size_local + imap.num_ghosts, dtype=bool)
    covered[imap.size_local:] = True
    chosen = []
    for cell, dofs in enumerate(V.dofmap.list):
        if not covered[dofs].all():
            chosen.append(cell)
            covered[dofs] = True
    return np.array(chosen, dtype=np.int32)


def _longest_edge(domain: Domain) -> float:
    """Longest cell edge of the whole mesh (collective)."""
    mesh = domain.mesh
    n_owned = mesh.topology.index_map(mesh.topology.dim).size_local
    x = mesh.geometry.x[mesh.geometry.dofmaps[0][:n_owned]]
    edges = x[:, :, None, :] - x[:, None, :, :]
    local = float(np.sqrt(np.einsum("cijk,cijk->cij", edges, edges).max(initial=0.0)))
    return float(mesh.comm.allreduce(local, op=MPI.MAX))


class Remesher:
    """Decide when to rebuild a mesh, rebuild it, and move the species to the new mesh.

    Args:
        build: ``build(domain) -> Domain``: the scene's mesh builder of the domain's current
            geometry (typically :func:`~femseg.domain.gmsh_domain` with the current free
            surface); it is called on every rank (gmsh itself runs on rank 0).
        min_angle_deg: remesh when a corner angle falls below this.
        min_area_ratio: remesh when a cell's area falls below this fraction of its area when the
            mesh was built.
        max_aspect: remesh when an aspect ratio exceeds this (None: not checked).
        restore_volume: restore every species' volume at each transfer (see :func:`transfer`).

    Attributes:
        count: remeshes done by this Remesher.
        reports: the report of every remesh.
    """

    def __init__(self, build: Callable[[Domain], Domain], *, min_angle_deg: float = 15.0,
                 min_area_ratio: float = 0.3, max_aspect: float | None = None,
                 restore_volume: bool = True) -> None:
        if not callable(build):
            raise FemsegError("remesh.build", f"got {build!r}", "a callable domain -> Domain")
        self.build = build
        self.min_angle_deg = require_range("remesh.min_angle_deg", min_angle_deg, 0.0, 60.0)
        self.min_area_ratio = require_range("remesh.min_area_ratio", min_area_ratio, 0.0, 1.0)
        self.max_aspect = (None if max_aspect is None else
                           require_range("remesh.max_aspect", max_aspect, 1.0, None))
        self.restore_volume = bool(restore_volume)
        self.count = 0
        self.reports: list[dict] = []

    def check(self, domain: Domain, motion: MeshMotion | None = None) -> dict:
        """Quality of the domain's current mesh and whether it calls for a remesh (collective)."""
        q = quality(domain, reference=None if motion is None else motion.reference)
        reasons = []
        if q["inverted"]:
            reasons.append("inverted")
        if q["min_angle_deg"] < self.min_angle_deg:
            reasons.append("min_angle_deg")
        if q["min_area_ratio"] < self.min_area_ratio:
            reasons.append("min_area_ratio")
        if self.max_aspect is not None and q["max_aspect"] > self.max_aspect:
            reasons.append("max_aspect")
        return {**q, "needed": bool(reasons), "reasons": reasons}

    def needed(self, domain: Domain, motion: MeshMotion | None = None) -> bool:
        """Whether the domain's current mesh violates a threshold (collective)."""
        return self.check(domain, motion)["needed"]

    def remesh(self, domain: Domain, C: np.ndarray, *,
               space: fem.FunctionSpace | None = None) -> tuple[Domain, np.ndarray, dict]:
        """Build a new mesh of the current geometry and move the species to it.

        Args:
            domain: the current (moved) domain.
            C: concentrations ``(n_local, n)`` in the dof order of the old P1 space ``space``
                (default: a P1 space created on the old mesh).

        Returns:
            ``(new domain with generation + 1, C_new, report)``, ``C_new`` in the dof order of
            any P1 space created on the new mesh; the report holds the transfer
            report and ``generation``, ``cells_old``, ``cells_new``, ``quality_old``,
            ``quality_new``.
        """
        before = quality(domain)
        new = self.build(domain)
        if not isinstance(new, Domain):
            raise FemsegError("remesh.build", f"returned {type(new).__name__}", "a Domain")
        new = replace(new, generation=domain.generation + 1)
        record_reference(new)
        spaces = None if space is None else (space, None)
        C_new, report = transfer(domain, new, C, restore_volume=self.restore_volume,
                                 spaces=spaces)
        report.update(generation=new.generation, cells_old=domain.num_cells,
                      cells_new=new.num_cells, quality_old=before, quality_new=quality(new))
        self.count += 1
        self.reports.append(report)
        return new, C_new, report
