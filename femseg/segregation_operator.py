"""The segregation matrix of every species as one precomputed linear map of its segregation sum.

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

import numpy as np
import scipy.sparse as sp
from dolfinx import fem
from petsc4py import PETSc

__all__ = ["SegregationOperator", "distance2_colouring"]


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
    A.setLGMap(_lgmap(row_map, comm), _lgmap(col_map, comm))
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
        pairs = np.unique(np.column_stack([np.repeat(pos, k, axis=1).ravel(),
                                           np.tile(cells, (1, k * k)).ravel()]), axis=0)
        values = by_colour[colour[pairs[:, 1]], pairs[:, 0]]
        return sp.csr_matrix((values, (pairs[:, 0], pairs[:, 1])),
                             shape=(self._cols.size, self._n))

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
        """Free the PETSc matrices."""
        self.A.destroy()
        self.P.destroy()
