"""The segregation matrix of every species as one precomputed linear map of its segregation sum.

(:class:`PrecomputedStep` applies the same idea to both sides of a step.)

In a species step the operator is ``A_i = A_base + A_seg[s_i]`` (eq. 3.1 with w_p,i =
gamma_dot s_i, eq. 3.6; :func:`femseg.forms.transport.species_step_form` with ``split=True``).
``A_seg[s]`` is linear in the P1 segregation sum ``s``; on a fixed mesh with fixed kinematics its
entries are a fixed sparse linear map of the nodal values of ``s``:

    vec(A_seg[s]) = T s,       T[(p, q), k] = A_seg[phi_k][p, q],

with phi_k the P1 basis function of node k. T is obtained from the UFL form itself: ``A_seg`` is
assembled once for each colour of a distance-2 colouring of the mesh nodes (``s`` = indicator of
the colour), and since no two nodes of a colour touch a common matrix entry, each entry of that
assembly belongs to exactly one node. A species' matrix then costs one sparse product ``T s_i``
and one PETSc COO value update (no element kernels), instead of an assembly of the whole form.

Everything is rank-local: each rank holds T for its own cells (rows of ghost nodes included) and
PETSc sums the contributions of all ranks in :meth:`petsc4py.PETSc.Mat.setValuesCOO`.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import weakref

import numpy as np
import scipy.sparse as sp
import ufl
from dolfinx import fem
from dolfinx.fem import petsc as fem_petsc
from petsc4py import PETSc
from ufl.algorithms import expand_derivatives

from femseg.linear import destroy_petsc_objects
from ufl.algorithms.analysis import extract_constants

__all__ = ["PrecomputedStep", "SegregationOperator", "distance2_colouring"]


def distance2_colouring(cells: np.ndarray, n_nodes: int) -> np.ndarray:
    """Greedy colouring in which nodes at graph distance <= 2 get different colours.

    Args:
        cells: ``(n_cells, nodes_per_cell)`` node indices.
        n_nodes: number of nodes.

    Returns:
        The colour of every node (0, 1, ...).
    """
    n_cells, k = cells.shape
    incidence = sp.csr_matrix((np.ones(cells.size), (cells.ravel(), np.repeat(np.arange(n_cells),
                                                                             k))),
                              shape=(n_nodes, n_cells))
    adjacency = (incidence @ incidence.T).tocsr()
    reach = (adjacency @ adjacency).tocsr()
    colour = np.full(n_nodes, -1, dtype=np.int64)
    for node in range(n_nodes):
        taken = colour[reach.indices[reach.indptr[node]:reach.indptr[node + 1]]]
        used = np.zeros(taken.size + 2, dtype=bool)
        used[taken[(taken >= 0) & (taken < used.size)]] = True
        colour[node] = int(np.argmin(used))
    return colour


def _lgmap(index_map, comm) -> PETSc.LGMap:
    n = index_map.size_local + index_map.num_ghosts
    glob = index_map.local_to_global(np.arange(n, dtype=np.int32))
    return PETSc.LGMap().create(np.asarray(glob, dtype=PETSc.IntType), comm=comm)


def _coo_matrix(csr, comm, rows: np.ndarray, cols: np.ndarray) -> PETSc.Mat:
    """An AIJ matrix with the layout of the DOLFINx ``csr`` and COO preallocation at (rows, cols).

    Rows are numbered by the row index map (owned + ghost dofs), columns by the column index map
    of the sparsity pattern (which has more ghosts), both rank-local.
    """
    row_map, col_map = csr.index_map(0), csr.index_map(1)
    A = PETSc.Mat().create(comm)
    A.setSizes(((row_map.size_local, row_map.size_global),
                (col_map.size_local, col_map.size_global)))
    A.setType(PETSc.Mat.Type.AIJ)
    maps = _lgmap(row_map, comm), _lgmap(col_map, comm)
    A.setLGMap(*maps)
    destroy_petsc_objects(*maps)  # A holds its own references
    A.setPreallocationCOOLocal(rows.astype(PETSc.IntType), cols.astype(PETSc.IntType))
    return A


class SegregationOperator:
    """Species matrices ``A_base + A_seg[s]`` as PETSc COO updates, with ``A_seg[s] = T s``.

    Args:
        a_base: species-independent bilinear form (assembled by :meth:`set_base`).
        a_seg: bilinear form linear in ``seg`` (and independent of any other changing data).
        seg: the P1 Function (segregation sum) ``a_seg`` is linear in.

    Attributes:
        A: the species matrix (set by :meth:`set_species`).
        P: the base matrix (preconditioner).
        colours: number of colours (assemblies of ``a_seg`` spent building T).
    """

    def __init__(self, a_base: fem.Form, a_seg: fem.Form, seg: fem.Function) -> None:
        V = seg.function_space
        self.a_base, self.a_seg, self.seg = a_base, a_seg, seg
        self._base = fem.assemble_matrix(a_base)
        csr = self._base
        n_local = V.dofmap.index_map.size_local + V.dofmap.index_map.num_ghosts
        indptr, cols = np.asarray(csr.indptr), np.asarray(csr.indices)
        rows = np.repeat(np.arange(indptr.size - 1), np.diff(indptr))
        self._rows, self._cols, self._n = rows, cols, n_local
        # column number of every V-local dof (the column map has extra ghosts, in its own order)
        col_map = csr.index_map(1)
        col_global = col_map.local_to_global(
            np.arange(col_map.size_local + col_map.num_ghosts, dtype=np.int32))
        v_global = V.dofmap.index_map.local_to_global(np.arange(n_local, dtype=np.int32))
        by_global = np.argsort(col_global)
        self._col_of_dof = by_global[np.searchsorted(col_global[by_global], v_global)]
        self._n_cols = col_global.size
        comm = V.mesh.comm
        self.A = _coo_matrix(csr, comm, rows, cols)
        self.P = _coo_matrix(csr, comm, rows, cols)
        self.T = self._tensor(V)
        self._values = np.empty(cols.size)
        self._finalizer = weakref.finalize(self, destroy_petsc_objects, self.A, self.P)

    def _tensor(self, V: fem.FunctionSpace) -> sp.csr_matrix:
        tdim = V.mesh.topology.dim
        n_cells = V.mesh.topology.index_map(tdim).size_local
        cells = np.asarray(V.dofmap.list[:n_cells], dtype=np.int64)
        colour = distance2_colouring(cells, self._n)
        self.colours = int(colour.max()) + 1
        saved = self.seg.x.array.copy()
        work = fem.assemble_matrix(self.a_seg)
        by_colour = np.empty((self.colours, self._cols.size))
        for c in range(self.colours):
            self.seg.x.array[:] = colour == c
            work.data[:] = 0.0
            fem.assemble_matrix(work, self.a_seg)
            by_colour[c] = work.data
        self.seg.x.array[:] = saved
        # every (entry (p, q), node k) with p, q, k in one cell; its value is in k's colour
        k = cells.shape[1]
        p = np.repeat(cells, k, axis=1).reshape(-1, k, k)
        q = np.tile(cells, (1, k)).reshape(-1, k, k)
        pos = self._position(p.ravel(), q.ravel()).reshape(-1, k * k)
        keys = np.unique(np.repeat(pos, k, axis=1).ravel() * self._n
                         + np.tile(cells, (1, k * k)).ravel())
        entry, node = np.divmod(keys, self._n)
        values = by_colour[colour[node], entry]
        return sp.csr_matrix((values, (entry, node)), shape=(self._cols.size, self._n))

    def _position(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Index of entry (row of dof p, column of dof q) in the local CSR value array."""
        keys = self._rows * self._n_cols + self._cols
        order = np.argsort(keys)
        found = np.searchsorted(keys[order], p * self._n_cols + self._col_of_dof[q])
        return order[found]

    def set_base(self) -> None:
        """Re-assemble the local contributions of ``a_base`` and set the preconditioner P."""
        self._base.data[:] = 0.0
        fem.assemble_matrix(self._base, self.a_base)
        self.P.setValuesCOO(self._base.data, addv=PETSc.InsertMode.INSERT_VALUES)

    def set_species(self, seg_values: np.ndarray) -> None:
        """A = A_base + A_seg[s] for the local nodal values ``seg_values`` of s."""
        np.add(self._base.data, self.T @ seg_values, out=self._values)
        self.A.setValuesCOO(self._values, addv=PETSc.InsertMode.INSERT_VALUES)

    def destroy(self) -> None:
        """Free the PETSc matrices (also done automatically when the operator is dropped)."""
        self._finalizer()


class PrecomputedStep:
    """Both sides of a species step from precomputed maps: no element kernels after set-up.

    The step reads ``A(s_i) c_i = b_i`` with ``A(s) = A_base + A_seg[s]`` (this class's ``lhs``)
    and ``b_i = B(s_old,i) c_old,i (+ B_older c_older,i for BDF2)``, where
    ``B(s_old) = dL/dc_old`` is the old-level operator (linear in the old segregation sum for
    Crank–Nicolson) obtained by differentiating the UFL linear form: ``L`` is linear in the old
    levels, so the right-hand side is an exact matrix-vector product. The shared parts are
    re-assembled only when dt changes (a dt-dependent tau also rebuilds the maps).

    Args:
        a_base, a_seg, L: the split UFL forms of one scheme (``species_step_form(split=True)``).
        data: the species data Functions the forms read.
        dt: the step Constant.
    """

    def __init__(self, a_base, a_seg, L, data, dt: fem.Constant | None) -> None:
        self._data, self._dt = data, dt
        V = data.seg.function_space
        trial = ufl.TrialFunction(V)
        self._ufl = {"lhs": (a_base, a_seg, data.seg)}
        old = ufl.derivative(L, data.c_old, trial)
        if data.seg_old is not None and data.seg_old in old.coefficients():
            old_base = ufl.replace(old, {data.seg_old: ufl.as_ufl(0.0)})
            # old is affine in seg_old: its seg part is the derivative along seg_old itself
            old_seg = expand_derivatives(ufl.derivative(old, data.seg_old, data.seg_old))
            self._ufl["rhs"] = (old_base, old_seg, data.seg_old)
        else:
            self._ufl["rhs"] = (old, None, None)
        self._older = None
        if data.c_older is not None and data.c_older in L.coefficients():
            self._older = fem.form(ufl.derivative(L, data.c_older, trial))
        seg_forms = [a_seg] + ([self._ufl["rhs"][1]] if self._ufl["rhs"][1] is not None else [])
        self._uses_dt = dt is not None and any(  # a tau with its 2/dt term
            c is dt for form in seg_forms for c in extract_constants(form))
        self._built: float | None = None
        self.lhs: SegregationOperator | None = None
        self._rhs: SegregationOperator | fem.Form | None = None
        self._rhs_matrix: PETSc.Mat | None = None
        self._older_matrix: PETSc.Mat | None = None
        self._base_dt: float | None = None
        self._matrices: list[PETSc.Mat] = []  # destroyed with this object
        weakref.finalize(self, _destroy_all, self._matrices)

    def prepare(self) -> bool:
        """Build the maps (first call, or dt changed with a dt-dependent tau) and, if dt changed,
        the shared parts. Returns True if the operator objects were rebuilt."""
        dt = float(self._dt.value) if self._dt is not None else 0.0
        rebuilt = False
        if self.lhs is None or (self._uses_dt and dt != self._built):
            self.destroy()
            a_base, a_seg, seg = self._ufl["lhs"]
            self.lhs = SegregationOperator(fem.form(a_base), fem.form(a_seg), seg)
            b_base, b_seg, seg_old = self._ufl["rhs"]
            if b_seg is not None:
                self._rhs = SegregationOperator(fem.form(b_base), fem.form(b_seg), seg_old)
            else:
                self._rhs = fem.form(b_base)
                self._rhs_matrix = fem_petsc.create_matrix(self._rhs)
                self._matrices.append(self._rhs_matrix)
            if self._older is not None:
                self._older_matrix = fem_petsc.create_matrix(self._older)
                self._matrices.append(self._older_matrix)
            self._built, self._base_dt, rebuilt = dt, None, True
        if dt != self._base_dt:
            self.lhs.set_base()
            if isinstance(self._rhs, SegregationOperator):
                self._rhs.set_base()
            else:
                _assemble(self._rhs_matrix, self._rhs)
            if self._older is not None:
                _assemble(self._older_matrix, self._older)
            self._base_dt = dt
        return rebuilt

    def rhs(self, c_old: np.ndarray, seg_old: np.ndarray | None, c_older: np.ndarray | None,
            out: PETSc.Vec) -> None:
        """b = B(s_old) c_old (+ B_older c_older) into ``out`` (local arrays with ghosts)."""
        x = self._data.c_old
        x.x.array[:] = c_old
        if isinstance(self._rhs, SegregationOperator):
            self._rhs.set_species(seg_old)
            self._rhs.A.mult(x.x.petsc_vec, out)
        else:
            self._rhs_matrix.mult(x.x.petsc_vec, out)
        if self._older is not None:
            y = self._data.c_older
            y.x.array[:] = c_older
            self._older_matrix.multAdd(y.x.petsc_vec, out, out)

    def destroy(self) -> None:
        """Free the PETSc objects."""
        for obj in (self.lhs, self._rhs if isinstance(self._rhs, SegregationOperator) else None):
            if obj is not None:
                obj.destroy()
        _destroy_all(self._matrices)
        self.lhs = self._rhs = self._rhs_matrix = self._older_matrix = None


def _destroy_all(matrices: list[PETSc.Mat]) -> None:
    while matrices:
        matrices.pop().destroy()


def _assemble(A: PETSc.Mat, form: fem.Form) -> None:
    A.zeroEntries()
    fem_petsc.assemble_matrix(A, form)
    A.assemble()
