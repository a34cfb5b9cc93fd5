"""A linear PETSc solve whose forms are compiled once and re-assembled on demand.

Mirrors :class:`dolfinx.fem.petsc.LinearProblem` (compile in ``__init__``, assemble and solve in
:meth:`LinearSolver.solve`), but keeps the matrix, vector and KSP for reuse across species, Picard
iterations and time steps, and raises :class:`~femseg.errors.FemsegError` when the KSP diverges.
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import itertools

import ufl
from dolfinx import fem
from dolfinx.fem import petsc as fem_petsc
from petsc4py import PETSc

from femseg.errors import FemsegError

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
    ) -> None:
        self.a = fem.form(a, form_compiler_options=form_compiler_options)
        self.L = fem.form(L, form_compiler_options=form_compiler_options)
        self.bcs = list(bcs or [])
        comm = self.a.mesh.comm
        self.A = fem_petsc.create_matrix(self.a)
        self.b = fem_petsc.create_vector(fem.extract_function_spaces(self.L))
        self.ksp = PETSc.KSP().create(comm)
        self.ksp.setOperators(self.A)
        self.prefix = f"{prefix}_{next(_prefix_counter)}_"
        self.ksp.setOptionsPrefix(self.prefix)
        options = PETSc.Options()
        kind = "direct" if self.a.mesh.topology.dim == 1 else "iterative"
        merged = default_petsc_options(comm.size, kind=kind)
        merged.update(petsc_options or {})
        for key, value in merged.items():
            options[self.prefix + key] = value
        self.ksp.setFromOptions()
        for key in merged:
            del options[self.prefix + key]
        self.iterations = 0

    def assemble_matrix(self) -> None:
        """Re-assemble the operator (call when coefficients in ``a`` changed)."""
        self.A.zeroEntries()
        fem_petsc.assemble_matrix(self.A, self.a, bcs=self.bcs)
        self.A.assemble()

    def assemble_vector(self) -> None:
        """Re-assemble the right-hand side, with lifting of the Dirichlet data."""
        with self.b.localForm() as b_local:
            b_local.set(0.0)
        fem_petsc.assemble_vector(self.b, self.L)
        if self.bcs:
            fem_petsc.apply_lifting(self.b, [self.a], bcs=[self.bcs])
        self.b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        if self.bcs:
            fem_petsc.set_bc(self.b, self.bcs)

    def solve(self, out: fem.Function, *, reassemble_matrix: bool = True) -> int:
        """Assemble and solve into ``out``; return the KSP iteration count.

        Raises:
            FemsegError: if the KSP does not converge (field ``numerics.linear_solver``).
        """
        if reassemble_matrix:
            self.assemble_matrix()
        self.assemble_vector()
        self.ksp.solve(self.b, out.x.petsc_vec)
        reason = self.ksp.getConvergedReason()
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
        """Free the PETSc objects."""
        self.ksp.destroy()
        self.A.destroy()
        self.b.destroy()
