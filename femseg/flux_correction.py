"""Algebraic flux correction (FEM-FCT) of one implicit species step: bounded c in eq. (4.3).

The high-order step (the SUPG step of eq. 4.3, :func:`femseg.forms.transport.species_step_form`)
is a linear system ``A c_H = b`` with

    A = M_C/dt + K,        b = M_C c_old/dt + g,

M_C the consistent mass (Galerkin and SUPG parts), K the transport, segregation and diffusion
operator with its boundary terms, and g the rest of the right-hand side (inflow, bed, the old-level
operator of Crank–Nicolson, Newton's known part of the segregation flux).

Low order, by discrete upwinding (Kuzmin & Möller 2005, "Algebraic flux correction I. Scalar
conservation laws", sec. 3): D symmetric with d_ij = max(0, k_ij, k_ji) for i != j and zero row
sums, M_L the lumped Galerkin mass (m_i = int phi_i), and

    A_L = M_L/dt + K - D:   off-diagonals k_ij - d_ij <= 0, column sums those of M_L/dt + K,

so A_L is an M-matrix when its column sums are positive (they are m_j/dt plus the outflow terms
for a conservative K).

Exact splitting: ``A c_H = b`` is ``A_L c_H = M_L c_old/dt + g + sum_j f_ij`` with the
antidiffusive fluxes (Y = M_C - M_L, Delta = c_H - c_old)

    f_ij = (y_ji Delta_i - y_ij Delta_j)/dt + d_ij (c_H,i - c_H,j),     f_ji = -f_ij.

Limited step (the implicit FEM-FCT of Kuzmin, Möller & Turek 2004, "High-resolution FEM-FCT
schemes for multidimensional conservation laws", CMAME 193, one flux sweep started from c_H):
Zalesak's limiter (Zalesak 1979, J. Comput. Phys. 31) gives alpha_ij = alpha_ji in [0, 1] with
the bounds u_min_i, u_max_i = the extrema of the predictor c_tilde (= c_old for backward Euler)
over node i's stencil, clipped to [lo, hi]:

    c_hat = c_tilde + dt M_L^{-1} sum_j alpha_ij f_ij,      A_L c = M_L c_hat/dt + s,

s = b - B c_old the sources (B the old-level operator of b; M_C/dt for backward Euler).

Crank–Nicolson (B = M_C/dt - (1 - theta) K_old): the old-level operator is split the same way,
K_B = (1 - theta) K_old = D_B + L0_B + E_B with D_B its discrete upwinding, E_B = diag(column
sums of K_B) (the outflow terms) and L0_B (off-diagonals <= 0, zero column sums) moved to the new
level: A_L = M_L/dt + K - D + L0_B, B_L = M_L/dt - E_B, c_tilde = dt M_L^{-1} B_L c_old. Then
X = A - A_L and Z = B - B_L have zero column sums and ``(Z c_old - X c_H)_i = sum_j f_ij`` with

    f_ij = z_ij c_old,j - z_ji c_old,i - x_ij c_H,j + x_ji c_H,i

(backward Euler: L0_B = E_B = 0 and the fluxes above). The low-order step is backward Euler in
its interior part: no CFL condition. For a pair c, 1 - c (one species eliminated) the fluxes of
1 - c are minus those of c (Z - X = -(D + D_B) is symmetric): sum c = 1 stays exact.

Guaranteed: sum_i m_i c_hat_i = sum_i m_i c_tilde_i to round-off (the correction is
antisymmetric; the solve then balances mass like the high-order step, the outflow terms
included, so a budget of the high-order scheme closes); alpha = 1 everywhere gives c = c_H
exactly; if c_tilde is within [lo, hi], then u_min_i <= c_hat_i <= u_max_i. For backward Euler
(c_tilde = c_old, B_L = M_L/dt) with A_L an M-matrix and the source condition
``lo r_i <= s_i <= hi r_i``, r = A_L 1 - M_L 1/dt, also lo <= c <= hi.
Crank–Nicolson: B_L >= 0 needs the old level's outflow weight not to exceed m_i/dt. The
modulated heap's layer therefore takes its deposit (the outflow through the layer bottom)
implicitly when it limits (``LayerProblem._outflow_theta``): then E_B = 0, B_L = M_L/dt,
c_tilde = c_old, and the bounds hold as for backward Euler (measured dt (B_L)_i/m_i = 1.000 at
every node of fig. 4.2 at 80 x 40; with a Crank–Nicolson outflow it was -1.95 at its bottom
nodes and -2.6 for fig. 4.3, where c_tilde reached -1.3, and the upper bound would also need the
local bounds scaled by dt (B_L)_i/m_i at outflow nodes: a 1-D CN step with the other conditions
met reached 1.055). Not guaranteed either: the
source condition's upper side (the bound of 1 - c) where a compressive segregation velocity
gives K negative row sums (:func:`source_excess` measures it), and anything about the iteration
that produced A. Each species is limited on its own: sum c = 1 is kept only for one species with
the eliminated closure (the modulated heap refuses other uses). Known weakness (measured on the
modulated heap): at large local CFL numbers the implicit solve weights the limited predictor by
m_i/dt only, so where alpha < 1 the result can be far from c_H, i.e. more diffusive than the
SUPG step (fig. 4.2's deposit error 5x: BENCHMARKS.md).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from petsc4py import PETSc

from femseg.errors import FemsegError

__all__ = ["FctStep", "PetscFct", "SpeciesFct", "Stencil", "antidiffusive_fluxes",
           "discrete_upwinding", "fct_step", "local_bounds", "low_order", "petsc_stencil",
           "petsc_values", "scipy_stencil", "scipy_values", "source_excess", "zalesak"]


@dataclass(frozen=True, slots=True)
class Stencil:
    """The owned rows of a sparse operator in CSR form, with their columns as gathered nodes.

    Attributes:
        indptr: row pointer of the owned rows.
        cols: for every entry, the position of its column in the gathered vector.
        own: for every owned row, the position of its own node in the gathered vector.
        gather: owned nodal values -> values at all gathered columns (ghosts included).
        global_cols: global column number of every entry (to write matrices back).
    """

    indptr: np.ndarray
    cols: np.ndarray
    own: np.ndarray
    gather: Callable[[np.ndarray], np.ndarray]
    global_cols: np.ndarray

    @property
    def rows(self) -> np.ndarray:
        """The owned row of every entry."""
        return np.repeat(np.arange(self.indptr.size - 1), np.diff(self.indptr))

    @property
    def off_diagonal(self) -> np.ndarray:
        """Mask of the entries off the diagonal."""
        return self.cols != self.own[self.rows]

    def row_sum(self, values: np.ndarray) -> np.ndarray:
        """sum_j of a per-entry array over every owned row."""
        return np.add.reduceat(values, self.indptr[:-1]) if values.size else values

    def row_max(self, values: np.ndarray) -> np.ndarray:
        """max_j over every owned row (every row holds its diagonal, so none is empty)."""
        return np.maximum.reduceat(values, self.indptr[:-1])

    def row_min(self, values: np.ndarray) -> np.ndarray:
        """min_j over every owned row."""
        return np.minimum.reduceat(values, self.indptr[:-1])


def scipy_stencil(A: sp.spmatrix) -> Stencil:
    """The stencil of a square serial matrix (sorted indices; the gather is the identity)."""
    A = sp.csr_matrix(A)
    A.sort_indices()
    n = A.shape[0]
    return Stencil(indptr=A.indptr.copy(), cols=A.indices.astype(np.int64), own=np.arange(n),
                   gather=lambda owned: np.asarray(owned, dtype=float),
                   global_cols=A.indices.astype(np.int64))


def scipy_values(A: sp.spmatrix, stencil: Stencil) -> tuple[np.ndarray, np.ndarray]:
    """(values, transposed values) of a matrix with the pattern of ``stencil``."""
    return _aligned(sp.csr_matrix(A), stencil), _aligned(sp.csr_matrix(A).T.tocsr(), stencil)


def _aligned(A: sp.csr_matrix, stencil: Stencil) -> np.ndarray:
    values = np.asarray(A[stencil.rows, stencil.cols]).ravel()
    return values


def petsc_stencil(A: PETSc.Mat) -> Stencil:
    """The stencil of the owned rows of a parallel AIJ matrix; gathers by a PETSc scatter."""
    rstart, rend = A.getOwnershipRange()
    indptr, gcols, _ = A.getValuesCSR()
    gcols = np.asarray(gcols, dtype=np.int64)
    needed, cols = np.unique(gcols, return_inverse=True)
    x = A.createVecRight()
    y = PETSc.Vec().createSeq(needed.size, comm=PETSc.COMM_SELF)
    index = PETSc.IS().createGeneral(needed.astype(PETSc.IntType), comm=PETSc.COMM_SELF)
    scatter = PETSc.Scatter().create(x, index, y, None)
    index.destroy()

    def gather(owned: np.ndarray) -> np.ndarray:
        x.array[:] = owned
        scatter.scatter(x, y, addv=PETSc.InsertMode.INSERT_VALUES,
                        mode=PETSc.ScatterMode.FORWARD)
        return y.array.copy()

    gather.petsc = (x, y, scatter)  # freed by FctStep.destroy
    own = np.searchsorted(needed, np.arange(rstart, rend))
    return Stencil(indptr=np.asarray(indptr, dtype=np.int64), cols=cols.astype(np.int64),
                   own=own, gather=gather, global_cols=gcols)


def petsc_values(A: PETSc.Mat, stencil: Stencil) -> tuple[np.ndarray, np.ndarray]:
    """(values, transposed values) of the owned rows of ``A`` in the entries of ``stencil``.

    The finite-element pattern is structurally symmetric, so the owned rows of A^T (a parallel
    transpose) have the same entries; this is checked.
    """
    _, cols, values = A.getValuesCSR()
    T = A.transpose(PETSc.Mat())  # a new matrix (without an argument: in place)
    _, tcols, tvalues = T.getValuesCSR()
    T.destroy()
    if not (np.array_equal(cols, stencil.global_cols) and np.array_equal(tcols, cols)):
        raise ValueError("the operator's pattern is not the stencil's (or not symmetric)")
    return np.asarray(values), np.asarray(tvalues)


def discrete_upwinding(k: np.ndarray, k_t: np.ndarray, stencil: Stencil) -> np.ndarray:
    """d_ij = max(0, k_ij, k_ji) off the diagonal, 0 on it (per entry of ``stencil``).

    With the operator on the left-hand side (A = M/dt + K), K - D then has nonpositive
    off-diagonals (Kuzmin & Möller 2005, eq. 28, with the sign convention of a left-hand side).
    """
    return np.where(stencil.off_diagonal, np.maximum(0.0, np.maximum(k, k_t)), 0.0)


def low_order(a: np.ndarray, y: np.ndarray, d: np.ndarray, dt: float,
              stencil: Stencil) -> np.ndarray:
    """The entries of A_L = A - Y/dt - D (Y = M_C - M_L, D with zero row sums)."""
    diag = ~stencil.off_diagonal
    out = a - y / dt - d
    out[diag] += stencil.row_sum(d)
    return out


def antidiffusive_fluxes(x: np.ndarray, x_t: np.ndarray, z: np.ndarray, z_t: np.ndarray,
                         c_old: np.ndarray, c_high: np.ndarray, stencil: Stencil) -> np.ndarray:
    """f_ij = z_ij c_old,j - z_ji c_old,i - x_ij c_H,j + x_ji c_H,i per entry (0 on the diagonal).

    X = A - A_L and Z = B - B_L have zero column sums, so (Z c_old - X c_H)_i = sum_j f_ij;
    ``c_old`` and ``c_high`` are gathered nodal arrays.
    """
    i = stencil.own[stencil.rows]
    j = stencil.cols
    f = z * c_old[j] - z_t * c_old[i] - x * c_high[j] + x_t * c_high[i]
    return np.where(stencil.off_diagonal, f, 0.0)


def local_bounds(c_old: np.ndarray, stencil: Stencil, lo: float,
                 hi: float) -> tuple[np.ndarray, np.ndarray]:
    """(u_min, u_max): the extrema of the gathered ``c_old`` over every owned row's stencil,
    clipped to [lo, hi]."""
    values = c_old[stencil.cols]
    return (np.maximum(lo, stencil.row_min(values)), np.minimum(hi, stencil.row_max(values)))


def zalesak(f: np.ndarray, m_lumped: np.ndarray, dt: float, c_old: np.ndarray,
            bounds: tuple[np.ndarray, np.ndarray], stencil: Stencil) -> np.ndarray:
    """Zalesak's correction factors alpha_ij (symmetric) per entry.

    P_i^+- = sum_j max/min(0, f_ij), Q_i^+- = m_i (u_max/min_i - c_old_i)/dt,
    R_i^+- = min(1, Q_i^+-/P_i^+-), alpha_ij = min(R_i^+, R_j^-) if f_ij > 0 else
    min(R_i^-, R_j^+). ``c_old`` is owned; R crosses ranks by ``stencil.gather``.
    """
    u_min, u_max = bounds
    p_plus = stencil.row_sum(np.maximum(f, 0.0))
    p_minus = stencil.row_sum(np.minimum(f, 0.0))
    q_plus = np.maximum(m_lumped * (u_max - c_old) / dt, 0.0)
    q_minus = np.minimum(m_lumped * (u_min - c_old) / dt, 0.0)
    r_plus = np.ones_like(p_plus)
    r_minus = np.ones_like(p_minus)
    np.divide(q_plus, p_plus, out=r_plus, where=p_plus > 0.0)
    np.divide(q_minus, p_minus, out=r_minus, where=p_minus < 0.0)
    r_plus = stencil.gather(np.minimum(r_plus, 1.0))
    r_minus = stencil.gather(np.minimum(r_minus, 1.0))
    i = stencil.own[stencil.rows]
    j = stencil.cols
    return np.where(f > 0.0, np.minimum(r_plus[i], r_minus[j]),
                    np.minimum(r_minus[i], r_plus[j]))


@dataclass(slots=True)
class FctStep:
    """The parts of one limited step (owned rows).

    Attributes:
        a_low: entries of A_L (pattern of the stencil); solve ``A_L c = rhs``.
        rhs: M_L c_hat/dt + s (owned).
        c_hat: the limited predictor (owned).
        correction: sum_j alpha_ij f_ij (owned; sums to zero over all ranks).
        unlimited: sum_j f_ij (owned; with it for the correction, the solve gives c_H).
        alpha: the correction factors per entry.
        s: the sources b - B c_old (owned).
        bound_rows: (A_L - B_L) 1 (owned; the source condition's bound, :func:`source_excess`).
    """

    a_low: np.ndarray
    rhs: np.ndarray
    c_hat: np.ndarray
    correction: np.ndarray
    unlimited: np.ndarray
    alpha: np.ndarray
    s: np.ndarray
    bound_rows: np.ndarray


def fct_step(stencil: Stencil, a: tuple[np.ndarray, np.ndarray],
             b_old: tuple[np.ndarray, np.ndarray], m_c: tuple[np.ndarray, np.ndarray],
             m_lumped: np.ndarray, dt: float, c_old: np.ndarray, c_high: np.ndarray,
             b: np.ndarray, *, lo: float = 0.0, hi: float = 1.0) -> FctStep:
    """The limited low-order system of one step ``A c_H = b = B c_old + s`` (module docstring).

    Args:
        stencil: owned rows of the operators (all three share its pattern).
        a: (entries of A, entries of A^T), the step's left-hand side.
        b_old: (entries of B, of B^T), the old-level operator of the right-hand side.
        m_c: (entries of M_C, of M_C^T), the consistent mass A and B hold.
        m_lumped: owned m_i = int phi_i.
        dt: the step.
        c_old, c_high, b: owned old level, high-order solution of ``A c_H = b``, and b.
        lo, hi: global bounds intersected with the local ones.
    """
    rows = stencil.rows
    off = stencil.off_diagonal
    lumped = np.where(off, 0.0, m_lumped[rows])
    y, y_t = m_c[0] - lumped, m_c[1] - lumped
    k_a, k_a_t = a[0] - m_c[0] / dt, a[1] - m_c[1] / dt  # theta K_new
    k_b, k_b_t = m_c[0] / dt - b_old[0], m_c[1] / dt - b_old[1]  # (1 - theta) K_old
    d_a = discrete_upwinding(k_a, k_a_t, stencil)
    d_b = discrete_upwinding(k_b, k_b_t, stencil)
    e_b = stencil.row_sum(k_b_t)  # column sums of (1 - theta) K_old: its outflow terms
    # L0_B = K_B - D_B - E_B: off-diagonals <= 0, zero column sums; moved to the new level
    l0_b = k_b - d_b
    l0_b[~off] += stencil.row_sum(d_b) - e_b
    a_low = low_order(a[0], y, d_a, dt, stencil) + l0_b
    x = a[0] - a_low
    x_t = np.where(off, y_t / dt + d_a - (k_b_t - d_b), 0.0)
    b_low = m_lumped / dt - e_b
    z = b_old[0] - np.where(off, 0.0, b_low[rows])  # B - B_L: off-diagonals those of B
    old_g, high_g = stencil.gather(c_old), stencil.gather(c_high)
    f = antidiffusive_fluxes(x, x_t, z, b_old[1], old_g, high_g, stencil)
    c_tilde = b_low * dt / m_lumped * c_old
    alpha = zalesak(f, m_lumped, dt, c_tilde,
                    local_bounds(stencil.gather(c_tilde), stencil, lo, hi), stencil)
    correction = stencil.row_sum(alpha * f)
    s = b - stencil.row_sum(b_old[0] * old_g[stencil.cols])
    c_hat = c_tilde + dt * correction / m_lumped
    return FctStep(a_low=a_low, rhs=m_lumped * c_hat / dt + s, c_hat=c_hat,
                   correction=correction, unlimited=stencil.row_sum(f), alpha=alpha, s=s,
                   bound_rows=stencil.row_sum(a_low) - b_low)


def source_excess(step: FctStep, lo: float = 0.0, hi: float = 1.0) -> float:
    """max_i of the violation of ``lo r_i <= s_i <= hi r_i``, r = (A_L - B_L) 1 (owned; <= 0 if
    it holds): with it, B_L >= 0 and an M-matrix A_L, the limited c stays in [lo, hi]."""
    r = step.bound_rows
    excess = np.maximum(lo * r - step.s, step.s - hi * r)
    return float(excess.max(initial=-np.inf))


class PetscFct:
    """The limited step on parallel PETSc operators of one pattern: A_L assembled, solved.

    Args:
        A: a matrix with the operators' pattern (owned rows; the stencil is built from it).
        petsc_options: KSP options of the A_L solve (``femseg.linear.default_petsc_options``).
        prefix: the KSP's options prefix.
    """

    def __init__(self, A: PETSc.Mat, petsc_options: dict[str, object], prefix: str) -> None:
        self.stencil = petsc_stencil(A)
        self._indptr = self.stencil.indptr.astype(PETSc.IntType)
        self._cols = self.stencil.global_cols.astype(PETSc.IntType)
        # a plain AIJ with the pattern (duplicating a COO-preallocated matrix is not safe)
        self.A_low = PETSc.Mat().createAIJ(
            A.getSizes(), csr=(self._indptr, self._cols, np.zeros(self._cols.size)),
            comm=A.getComm())
        self.ksp = PETSc.KSP().create(A.getComm())
        self.ksp.setOptionsPrefix(prefix)
        options = PETSc.Options()
        for key, value in petsc_options.items():
            options[prefix + key] = value
        self.ksp.setFromOptions()
        for key in petsc_options:
            del options[prefix + key]
        self.rhs = A.createVecLeft()
        self.last: FctStep | None = None

    def petsc_objects(self) -> list:
        """The PETSc objects to free with the owner (collectively)."""
        return [self.A_low, self.ksp, self.rhs, *self.stencil.gather.petsc]

    def solve(self, A: PETSc.Mat, B: PETSc.Mat, M: PETSc.Mat, m_lumped: np.ndarray, dt: float,
              c_old: np.ndarray, c_high: np.ndarray, b: PETSc.Vec, out: PETSc.Vec, *,
              lo: float = 0.0, hi: float = 1.0) -> None:
        """The limited solution of ``A c_H = b`` (``b = B c_old + s``) into ``out`` (owned).

        ``c_old``, ``c_high`` and ``m_lumped`` are owned arrays; ``out`` has A's layout.
        """
        st = self.stencil
        self.solve_values(petsc_values(A, st), petsc_values(B, st), petsc_values(M, st),
                          m_lumped, dt, c_old, c_high, b, out, lo=lo, hi=hi)

    def solve_values(self, a: tuple[np.ndarray, np.ndarray], b_old: tuple[np.ndarray, np.ndarray],
                     m_c: tuple[np.ndarray, np.ndarray], m_lumped: np.ndarray, dt: float,
                     c_old: np.ndarray, c_high: np.ndarray, b: PETSc.Vec, out: PETSc.Vec, *,
                     lo: float = 0.0, hi: float = 1.0) -> None:
        """:meth:`solve` with the operators' entries given (:func:`petsc_values`): a mass
        shared by several solves is read once."""
        step = fct_step(self.stencil, a, b_old, m_c, m_lumped, dt, c_old, c_high,
                        b.getArray(readonly=True), lo=lo, hi=hi)
        self.A_low.setValuesCSR(self._indptr, self._cols, step.a_low)
        self.A_low.assemble()
        self.rhs.array[:] = step.rhs
        self.ksp.setOperators(self.A_low)
        self.ksp.solve(self.rhs, out)
        if self.ksp.getConvergedReason() <= 0:
            raise FemsegError("numerics.limiter", "the low-order (FCT) solve diverged "
                              f"(reason {self.ksp.getConvergedReason()})",
                              "a smaller dt, or limiter = 'none'")
        self.last = step


class SpeciesFct:
    """FEM-FCT of the species steps of a :class:`femseg.species.SpeciesSystem` (split assembly,
    ``limiter = "fct"``): each species of eq. (5.1) limited to [0, 1] within its local bounds.

    The forms are those of :func:`femseg.forms.transport.species_step_form`; on a moving mesh
    both levels are mapped to the step's assembly configuration, so A holds the new level's mass
    J_new M and b the old level's J_old M. M_C = dt dL_euler/dc_old is the latter (Galerkin on
    the old level's Jacobian plus the SUPG time term), assembled once per step (:meth:`begin`);
    A - M_C/dt then holds theta K and the volume change (J_new - J_old) M/dt, which the
    splitting treats as part of the operator (it is exact for any A, B, M_C). The lumped mass
    is the column sums of M_C (so Y = M_C - M_L has zero column sums and the fluxes are
    antisymmetric: each species' mass is exact). B = dL/dc_old per species (Crank–Nicolson: it
    holds the species' old segregation sum); backward Euler: B = M_C/dt.

    Each species is limited on its own (its own alpha and low-order operator), so with the
    system's ``closure = "all"`` sum c = 1 is not kept (fig. 5.10: drift 0.029); with
    ``"eliminate"`` it is exact. The upper bound of a species is not guaranteed where its
    segregation velocity is compressive (:func:`source_excess`): measured 1 + 2.1e-7 on the small
    hopper's sharp state (tests/test_hopper_limiter.py).

    Args:
        V, terms, data, dt, mass, mass_old: the system's space, terms, data, step Constant and
            mass weights (:class:`femseg.species.SpeciesSystem`).
        prefix: options prefix of the low-order solve.
    """

    def __init__(self, V, terms, data, dt, mass, mass_old, *, prefix: str) -> None:
        import ufl
        from dolfinx import fem
        from dolfinx.fem import petsc as fem_petsc

        from femseg.forms.transport import species_step_form

        self._fem, self._fem_petsc, self._ufl = fem, fem_petsc, ufl
        self.V, self.data, self.dt, self.prefix = V, data, dt, prefix
        L_euler = species_step_form(V, terms, data, scheme="euler", dt=dt, mass=mass,
                                    mass_old=mass_old, split=True)[2]
        self._trial = ufl.TrialFunction(V)
        self._mass = fem.form(dt * ufl.derivative(L_euler, data.c_old, self._trial))
        self.M = fem_petsc.create_matrix(self._mass)
        self.petsc: list = [self.M]
        self._old: dict[str, tuple] = {}
        self._fct: PetscFct | None = None
        self._m_c: tuple[np.ndarray, np.ndarray] | None = None
        self.m_lumped: np.ndarray | None = None
        self.out = fem.Function(V)

    def _assemble(self, A: PETSc.Mat, form) -> PETSc.Mat:
        A.zeroEntries()
        self._fem_petsc.assemble_matrix(A, form)
        A.assemble()
        return A

    def begin(self) -> None:
        """Assemble M_C and the lumped mass of this step (the mesh where the step assembles)."""
        from femseg.linear import default_petsc_options

        self._assemble(self.M, self._mass)
        if self._fct is None:
            self._fct = PetscFct(self.M, default_petsc_options(self.M.getComm().size,
                                                               kind="direct"), self.prefix)
            self.petsc.extend(self._fct.petsc_objects())
        self._m_c = petsc_values(self.M, self._fct.stencil)
        self.m_lumped = self._fct.stencil.row_sum(self._m_c[1])  # column sums of M_C

    def _old_values(self, scheme: str, L) -> tuple[np.ndarray, np.ndarray]:
        dt = float(self.dt.value)
        if scheme == "euler":
            return self._m_c[0] / dt, self._m_c[1] / dt
        if scheme not in self._old:
            form = self._fem.form(self._ufl.derivative(L, self.data.c_old, self._trial))
            self._old[scheme] = (form, self._fem_petsc.create_matrix(form))
            self.petsc.append(self._old[scheme][1])
        form, B = self._old[scheme]
        return petsc_values(self._assemble(B, form), self._fct.stencil)

    def limit(self, scheme: str, L, A: PETSc.Mat, b: PETSc.Vec, c_old: np.ndarray,
              c_high: np.ndarray) -> np.ndarray:
        """The limited solution of ``A c = b`` towards ``c_high`` (owned ``c_old``, ``c_high``;
        the species' data loaded); local array with ghosts.

        Raises:
            FemsegError: if the low-order solve diverges.
        """
        st = self._fct.stencil
        self._fct.solve_values(petsc_values(A, st), self._old_values(scheme, L), self._m_c,
                               self.m_lumped, float(self.dt.value), c_old, c_high, b,
                               self.out.x.petsc_vec)
        self.out.x.scatter_forward()
        return self.out.x.array.copy()
