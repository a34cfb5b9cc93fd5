"""A linear PETSc solve whose forms are compiled once and re-assembled on demand.

Mirrors :class:`dolfinx.fem.petsc.LinearProblem` (compile in ``__init__``, assemble and solve in
:meth:`LinearSolver.solve`), but keeps the matrix, vector and KSP for reuse across species, Picard
iterations and time steps, and raises :class:`~femseg.errors.FemsegError` when the KSP diverges.

Split operators: when ``a = a_base + a_update`` with ``a_base`` shared by many solves (all species
of a step) and ``a_update`` cheap and changing (a species' segregation term), the solver keeps
``A_base`` assembled once (:meth:`LinearSolver.assemble_base`) and forms each operator as
``A = A_base + A_update`` (:meth:`LinearSolver.update_matrix`: a matrix copy plus the assembly of
``a_update`` only). With ``precondition_with_base`` the iterative preconditioner is built from
``A_base`` once and reused for every species and Picard iteration.

Importing this module applies :func:`femseg.communicators.patch_singledispatchmethod_cache`: on
CPython 3.13.0 every UFL derivative expansion (``ufl.lhs``/``ufl.rhs``/``ufl.system``) otherwise
keeps its forms, function spaces and DOLFINx mesh alive for good, and a parallel process that
builds ~100 species systems runs out of MPI communicators.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import itertools
import weakref

import ufl
from dolfinx import fem
from dolfinx.fem import petsc as fem_petsc
from petsc4py import PETSc

from femseg.communicators import patch_singledispatchmethod_cache
from femseg.errors import FemsegError

patch_singledispatchmethod_cache()

_prefix_counter = itertools.count()


def default_petsc_options(comm_size: int, *, kind: str) -> dict[str, object]:
    """Default KSP options: ``kind="direct"`` (small 1-D systems) or ``"iterative"`` (2-D).

    Direct: PETSc's LU serially; in parallel GMRES with block-Jacobi and an exact LU per block
    (measured 2.5-4.6x faster than MUMPS for small 1-D systems on 2 ranks). Iterative: GMRES with
    block-Jacobi/ILU(0), which works on any number of ranks (hypre is not in this PETSc build).
    """
    if kind == "direct":
        if comm_size == 1:
            return {"ksp_type": "preonly", "pc_type": "lu"}
        return {"ksp_type": "gmres", "ksp_rtol": 1e-12, "ksp_atol": 1e-14,
                "pc_type": "bjacobi", "sub_pc_type": "lu"}
    if kind == "iterative":
        return {
            "ksp_type": "gmres",
            "ksp_rtol": 1e-12,
            "ksp_atol": 1e-14,
            "ksp_max_it": 2000,
            "pc_type": "bjacobi",
            "sub_pc_type": "ilu",
        }
    raise ValueError(f"unknown solver kind {kind!r}")


class LinearSolver:
    """Assemble ``a(c, v) = L(v)`` with Dirichlet ``bcs`` and solve with a reusable KSP."""

    def __init__(
        self,
        a: ufl.Form,
        L: ufl.Form,
        *,
        bcs: list[fem.DirichletBC] | None = None,
        petsc_options: dict[str, object] | None = None,
        prefix: str = "femseg_species",
        form_compiler_options: dict | None = None,
        a_update: ufl.Form | None = None,
        precondition_with_base: bool = False,
    ) -> None:
        self.a = fem.form(a, form_compiler_options=form_compiler_options)
        self.L = fem.form(L, form_compiler_options=form_compiler_options)
        self.bcs = list(bcs or [])
        comm = self.a.mesh.comm
        self.A = fem_petsc.create_matrix(self.a)
        self.b = fem_petsc.create_vector(fem.extract_function_spaces(self.L))
        self.ksp = PETSc.KSP().create(comm)
        kind = "direct" if self.a.mesh.topology.dim == 1 else "iterative"
        self.a_update = None
        self.A_base = None
        if a_update is not None:
            if self.bcs:
                raise ValueError("split operators are not combined with Dirichlet conditions")
            self.a_update = fem.form(a_update, form_compiler_options=form_compiler_options)
            self.A_base = fem_petsc.create_matrix(self.a)
            self.assemble_matrix()  # an assembled A, so the SAME_NONZERO_PATTERN copy applies
        self.ksp.setOperators(self.A)
        self.prefix = f"{prefix}_{next(_prefix_counter)}_"
        self.ksp.setOptionsPrefix(self.prefix)
        options = PETSc.Options()
        merged = default_petsc_options(comm.size, kind=kind)
        merged.update(petsc_options or {})
        for key, value in merged.items():
            options[self.prefix + key] = value
        self.ksp.setFromOptions()
        for key in merged:
            del options[self.prefix + key]
        krylov = self.ksp.getType() != PETSc.KSP.Type.PREONLY
        # 2-D/3-D Krylov solves start from ``out`` (the caller's best guess: the previous
        # iterate); 1-D systems are solved exactly (LU, or GMRES on block LU), from zero.
        self.ksp.setInitialGuessNonzero(krylov and kind == "iterative")
        if precondition_with_base and self.A_base is not None and krylov:
            self.ksp.setOperators(self.A, self.A_base)
        self.iterations = 0
        # Destroy the PETSc objects explicitly when the solver is dropped: left to petsc4py, a
        # parallel object goes to a deferred-destruction list on the mesh's communicator that
        # nothing empties once the mesh is gone, pinning one MPI communicator per mesh
        # (femseg.communicators, mechanism 2).
        self._finalizer = weakref.finalize(self, destroy_petsc_objects, self.ksp, self.A, self.b,
                                           self.A_base)

    def assemble_matrix(self) -> None:
        """Re-assemble the operator (call when coefficients in ``a`` changed)."""
        self.A.zeroEntries()
        fem_petsc.assemble_matrix(self.A, self.a, bcs=self.bcs)
        self.A.assemble()

    def assemble_base(self) -> None:
        """Assemble the shared part ``A_base`` of a split operator."""
        self.A_base.zeroEntries()
        fem_petsc.assemble_matrix(self.A_base, self.a)
        self.A_base.assemble()

    def update_matrix(self) -> None:
        """A = A_base + A_update with the current coefficients of ``a_update``."""
        self.A_base.copy(self.A, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
        fem_petsc.assemble_matrix(self.A, self.a_update)
        self.A.assemble()

    def assemble_vector(self, b: PETSc.Vec | None = None) -> PETSc.Vec:
        """Re-assemble the right-hand side (into ``b``, default ``self.b``) with Dirichlet lifting."""
        b = self.b if b is None else b
        with b.localForm() as b_local:
            b_local.set(0.0)
        fem_petsc.assemble_vector(b, self.L)
        if self.bcs:
            fem_petsc.apply_lifting(b, [self.a], bcs=[self.bcs])
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        if self.bcs:
            fem_petsc.set_bc(b, self.bcs)
        return b

    def solve(self, out: fem.Function, *, reassemble_matrix: bool = True,
              rhs: PETSc.Vec | None = None) -> int:
        """Assemble and solve into ``out``; return the KSP iteration count.

        Args:
            out: solution Function; its values are the initial guess of a Krylov solve.
            reassemble_matrix: re-assemble ``A`` first (``a``, or ``A_base + a_update`` if split).
            rhs: an already assembled right-hand side (default: assemble ``L`` now).

        Raises:
            FemsegError: if the KSP does not converge (field ``numerics.linear_solver``), or meets
                a NaN/inf (field ``numerics``, as a non-finite concentration).
        """
        if reassemble_matrix:
            self.update_matrix() if self.a_update is not None else self.assemble_matrix()
        if rhs is None:
            rhs = self.assemble_vector()
        self.ksp.solve(rhs, out.x.petsc_vec)
        reason = self.ksp.getConvergedReason()
        if reason == PETSc.KSP.ConvergedReason.DIVERGED_NANORINF:
            # the data were not finite: no solver setting helps (same field as the species check)
            raise FemsegError(
                "numerics",
                f"a non-finite value (NaN/inf) reached the linear solve (KSP {self.ksp.getType()}, "
                "reason DIVERGED_NANORINF)",
                "finite data: a finer mesh or smaller step for this Peclet number",
            )
        if reason <= 0:
            raise FemsegError(
                "numerics.linear_solver",
                f"KSP {self.ksp.getType()} diverged (reason {reason}) after "
                f"{self.ksp.getIterationNumber()} iterations",
                "a converged solve: refine the mesh, reduce the step, or use pc_type=lu",
            )
        out.x.scatter_forward()
        self.iterations = self.ksp.getIterationNumber()
        return self.iterations

    def destroy(self) -> None:
        """Free the PETSc objects (also done automatically when the solver is dropped)."""
        self._finalizer()


def destroy_petsc_objects(*objects) -> None:
    """Destroy PETSc objects; a list argument is emptied, ``None`` entries are skipped."""
    for obj in objects:
        if isinstance(obj, list):
            while obj:
                obj.pop().destroy()
        elif obj is not None:
            obj.destroy()
