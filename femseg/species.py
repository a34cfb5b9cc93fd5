"""n-species advection–diffusion–segregation system with one compiled form (eqs. 2.6, 3.4, 5.1).

All species share one linear step form (:func:`femseg.forms.transport.species_step_form`). The
species-dependent data — the lagged percolation speed w_p,i = gamma_dot sum_j S_ij c_j (eq. 2.5 /
3.6), the previous levels, inflow, Dirichlet and source values — live in NumPy arrays of shape
``(n_local_dofs, n_species)`` and are copied into the form's coefficient Functions before each
assembly. The nonlinearity (w_p depends on all c_j) is resolved by Picard iteration on the lagged
w_p; since S is antisymmetric, sum_i w_p,i c_i = 0 at convergence and sum_i c_i = 1 is preserved
(its drift is measured, not imposed). By default all n species are solved (``closure="all"``),
which treats species symmetrically and makes the drift an independent check of the discretisation;
``closure="eliminate"`` solves n - 1 species and sets c_n = 1 - sum of the others (eq. 2.16), which
puts the whole discretisation error of sum c into the last species. BENCHMARKS.md compares both.

Split assembly (``split=True``; needs a species-independent tau, ``supg`` ``"bulk"``/``"off"``,
and no Dirichlet conditions): the step operator is ``A_base + theta A_seg[w_p,i]``
(:func:`~femseg.forms.transport.species_step_form` with ``split=True``). ``A_base`` (mass, bulk
advection, diffusion, SUPG, ALE, boundaries) is assembled once per step for all species, each
species' right-hand side once per step (it depends only on earlier levels), and a Picard
iteration assembles only the segregation term of each species. ``split=False`` assembles the
whole operator for every species and iteration; the two paths give the same solution to the
Picard tolerance (``tests/test_split_assembly.py``). With ``precompute_segregation`` (fixed mesh
and kinematics) the segregation matrices are not assembled at all but formed as ``T s_i`` from a
precomputed linear map (:mod:`femseg.segregation_operator`).
"""

from __future__ import annotations

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.errors import FemsegError, require_choice, require_int, require_positive, require_range
from femseg.forms.transport import (
    SCHEMES,
    SpeciesData,
    TransportTerms,
    ale_terms,
    declared_normal_velocity,
    species_step_form,
)
from femseg.release import release_when_dropped

if TYPE_CHECKING:  # imported where used: they load dolfinx.fem.petsc, which the march never needs
    from femseg.linear import LinearSolver
    from femseg.segregation_operator import PrecomputedStep


@dataclass(frozen=True, slots=True, kw_only=True)
class PicardOptions:
    """Picard iteration on the lagged percolation velocity.

    Attributes:
        tol: stop when max_i,node |c_i^(k+1) - c_i^(k)| < tol.
        max_iterations: raise :class:`FemsegError` beyond this.
        relaxation: under-relaxation factor omega in (0, 1] (1 = plain Picard).
        gauss_seidel: update the segregation sums with each new species within a sweep
            (Gauss–Seidel ordering; fewer sweeps than the Jacobi ordering).
        sweeps: if set, take exactly this many sweeps and accept the result without a
            convergence test. With a time stepper's extrapolated guess, ``sweeps=1`` is the
            linearly implicit scheme (w_p from c* = c^n + (c^n - c^(n-1)) dt/dt_prev): its
            linearisation error is O(dt^3) per step, below that of Crank–Nicolson, at a third
            of the cost; sum_i c_i = 1 then holds to O(dt^2) unless ``closure="eliminate"``.
    """

    tol: float = 1e-9
    max_iterations: int = 50
    relaxation: float = 1.0
    gauss_seidel: bool = True
    sweeps: int | None = None

    def __post_init__(self) -> None:
        require_positive("numerics.picard_tol", self.tol)
        if self.sweeps is not None:
            require_int("numerics.picard_sweeps", self.sweeps, 1)
        require_int("numerics.picard_max_iterations", self.max_iterations, 1)
        require_range("numerics.relaxation", self.relaxation, 0.0, 1.0, lo_open=True)


class SpeciesSystem:
    """The coupled species equations on one function space.

    Args:
        V: scalar P_k space for each concentration.
        terms: species-independent transport terms (velocity, normal, D, measures, ...).
        segregation: antisymmetric (n, n) matrix of segregation coefficients in the units of the
            scene's equation (e.g. kappa_ij for the dimensionless chute, eq. 2.14).
        scheme: ``"steady"``, ``"euler"``, ``"cn"`` or ``"bdf2"``.
        dt: step Constant (time, or x~ when marching); required unless steady.
        mass, mass_old: mass-weight Functions (x~ marching uses u~ at the new/old station).
        dirichlet_dofs: local dofs with Dirichlet values (``self.dirichlet`` array), or None.
        with_inflow: create the c_in data Function (``self.inflow`` array) for inflow facets.
        source_space: space of the volumetric source (``self.source`` array), or None.
        picard: Picard options.
        petsc_options: merged into the default KSP options.
        quadrature_degree: explicit quadrature degree for every integral.
        closure: ``"all"`` (solve n species) or ``"eliminate"`` (solve n - 1, c_n = 1 - sum).
        split: split assembly (see the module docstring). It pays where assembly dominates (the
            tumbler: 3.0x with the precomputed maps); on 1-D columns and with direct solvers the
            extra matrix copy made marches and the 2-D chute slower (3-species march 0.38 s vs
            0.20 s in bench_species_closure), so the default is off.
        precondition_with_base: build the iterative preconditioner once per step from the shared
            operator (split assembly, Krylov solvers only).
        limiter: ``"none"`` or ``"fct"``: every solved species of every step flux-corrected
            after the Picard sweeps (:class:`femseg.flux_correction.SpeciesFct`, Kuzmin's
            FEM-FCT; :meth:`_limited`); split assembly without precomputed maps only.
        precompute_segregation: form both sides of every species step from precomputed linear
            maps of the segregation sums (:class:`~femseg.segregation_operator.PrecomputedStep`):
            no assembly after set-up, the shared parts re-assembled only when dt changes. Valid
            only while the mesh and every coefficient other than the species data and dt
            (velocity, shear rate, layer indicator, D, mass weight) stay fixed, on a closed
            domain (no inflow or source data).
    """

    def __init__(
        self,
        V: fem.FunctionSpace,
        terms: TransportTerms,
        *,
        segregation: np.ndarray,
        scheme: str = "steady",
        dt: fem.Constant | None = None,
        mass: fem.Function | None = None,
        mass_old: fem.Function | None = None,
        dirichlet_dofs: np.ndarray | None = None,
        with_inflow: bool = False,
        source_space: fem.FunctionSpace | None = None,
        picard: PicardOptions = PicardOptions(),
        petsc_options: dict | None = None,
        quadrature_degree: int = 4,
        closure: str = "all",
        prefix: str = "species",
        split: bool = False,
        precondition_with_base: bool = False,
        precompute_segregation: bool = False,
        limiter: str = "none",
    ) -> None:
        self.closure = require_choice("numerics.closure", closure, ("all", "eliminate"))
        require_choice("numerics.scheme", scheme, SCHEMES)
        if scheme != "steady" and dt is None:
            raise FemsegError(
                "numerics.dt", f"scheme {scheme!r} needs a time step", "a Constant > 0"
            )
        S = np.asarray(segregation, dtype=float)
        if S.ndim != 2 or S.shape[0] != S.shape[1]:
            raise FemsegError("segregation", f"expected a square matrix, got shape {S.shape}")
        if not np.all(np.isfinite(S)):
            raise FemsegError("segregation", "matrix has non-finite entries", "finite values")
        if not np.allclose(S, -S.T, atol=1e-14 * max(1.0, np.abs(S).max())):
            raise FemsegError("segregation", "matrix is not antisymmetric", "S_ij = -S_ji")
        self.V = V
        self.comm = V.mesh.comm
        self.n = S.shape[0]
        self.S = S
        self.scheme = scheme
        self.dt = dt
        self.picard = picard
        self._petsc_options = petsc_options
        self._prefix = prefix
        metadata = {"quadrature_degree": quadrature_degree}
        self.terms = _with_metadata(terms, metadata)
        self.mass, self.mass_old = mass, mass_old

        ndofs = V.dofmap.index_map.size_local + V.dofmap.index_map.num_ghosts
        self.n_local = ndofs
        self.n_owned = V.dofmap.index_map.size_local
        zeros = np.zeros((ndofs, self.n))
        self.C = zeros.copy()
        self.C_old = zeros.copy()
        self.C_older = zeros.copy()

        self.c = fem.Function(V, name="c")
        self.data = SpeciesData(
            seg=fem.Function(V, name="seg_sum"),
            c_old=fem.Function(V, name="c_old"),
            seg_old=fem.Function(V, name="seg_sum_old") if scheme == "cn" else None,
            c_older=fem.Function(V, name="c_older") if scheme == "bdf2" else None,
            c_in=fem.Function(V, name="c_in") if with_inflow else None,
            source=fem.Function(source_space, name="f") if source_space is not None else None,
        )
        self.inflow = zeros.copy() if with_inflow else None
        self.source = None
        if source_space is not None:
            m = source_space.dofmap.index_map
            self.source = np.zeros((m.size_local + m.num_ghosts, self.n))
        self.bcs: list[fem.DirichletBC] = []
        self.dirichlet = None
        if dirichlet_dofs is not None:
            self._c_dirichlet = fem.Function(V, name="c_D")
            self.bcs = [fem.dirichletbc(self._c_dirichlet, np.asarray(dirichlet_dofs, np.int32))]
            self.dirichlet = zeros.copy()
        if split and (terms.supg == "full" or dirichlet_dofs is not None):
            raise FemsegError("numerics.split", "split assembly needs supg 'bulk' or 'off' and no "
                              "Dirichlet conditions", "split = false")
        self.split = bool(split)
        if precompute_segregation and (not self.split or with_inflow or source_space):
            raise FemsegError("numerics.precompute_segregation",
                              "needs split assembly and no inflow or source data",
                              "supg 'bulk' or 'off' on a closed domain without Dirichlet data")
        self._precompute = precompute_segregation
        self._precomputed: dict[str, PrecomputedStep] = {}
        self._forms: dict[str, tuple] = {}
        self._precondition_with_base = precondition_with_base
        self._rhs: list = []  # per-species right-hand sides (split assembly)
        release_when_dropped(self, self.comm, self._rhs)
        self._solvers: dict[str, LinearSolver] = {}
        self.limiter = require_choice("numerics.limiter", limiter, ("none", "fct"))
        self._fct = None
        if limiter == "fct":
            if not self.split or precompute_segregation:
                raise FemsegError("numerics.limiter", "the flux correction needs split assembly "
                                  "without precomputed maps", "none")
            if scheme not in ("euler", "cn"):
                raise FemsegError("numerics.limiter", f"the flux correction has no {scheme!r} "
                                  "step", "scheme euler or cn")
            from femseg.flux_correction import SpeciesFct

            self._fct = SpeciesFct(V, self.terms, self.data, dt, mass, mass_old,
                                   prefix=f"{prefix}_fct_{id(self)}_")
            release_when_dropped(self, self.comm, self._fct.petsc)
        self.iterations: list[int] = []
        self.linear_iterations = 0

    # -- assembly -------------------------------------------------------------------------------
    def _solver(self, scheme: str) -> LinearSolver:
        from femseg.linear import LinearSolver

        if scheme not in self._solvers:
            forms = species_step_form(
                self.V, self.terms, self.data, scheme=scheme, dt=self.dt,
                mass=self.mass, mass_old=self.mass_old, split=self.split,
            )
            a, L = forms[0], forms[-1]
            self._solvers[scheme] = LinearSolver(
                a, L, bcs=self.bcs, petsc_options=self._petsc_options,
                prefix=f"{self._prefix}_{scheme}",
                # precomputed maps bring their own matrices: no DOLFINx split operator needed
                a_update=forms[1] if self.split and not self._precompute else None,
                precondition_with_base=self._precondition_with_base,
            )
            self._forms[scheme] = forms
            if self.split and not self._rhs:
                self._rhs.extend(self._solvers[scheme].b.duplicate() for _ in range(self.n))
        return self._solvers[scheme]

    def _precomputed_step(self, scheme: str) -> PrecomputedStep | None:
        """Precomputed operators of ``scheme`` (built, or rebuilt after a dt change, on demand)."""
        if not self._precompute:
            return None
        from femseg.segregation_operator import PrecomputedStep

        solver = self._solver(scheme)
        if scheme not in self._precomputed:
            self._precomputed[scheme] = PrecomputedStep(*self._forms[scheme], self.data, self.dt)
        step = self._precomputed[scheme]
        if step.prepare():
            krylov = solver.ksp.getType() != "preonly"
            P = step.lhs.P if self._precondition_with_base and krylov else step.lhs.A
            solver.ksp.setOperators(step.lhs.A, P)
        return step

    def segregation_sum(self, C: np.ndarray) -> np.ndarray:
        """s_i = sum_j S_ij c_j at every dof (w_p,i = gamma_dot s_i, eq. 2.5/3.6), (ndofs, n)."""
        return C @ self.S.T

    def _load_species(self, i: int, W: np.ndarray, W_old: np.ndarray | None) -> None:
        d = self.data
        d.seg.x.array[:] = W[:, i]
        d.c_old.x.array[:] = self.C_old[:, i]
        if d.seg_old is not None and W_old is not None:  # only the cn form reads it
            d.seg_old.x.array[:] = W_old[:, i]
        if d.c_older is not None:
            d.c_older.x.array[:] = self.C_older[:, i]
        if d.c_in is not None:
            d.c_in.x.array[:] = self.inflow[:, i]
        if d.source is not None:
            d.source.x.array[:] = self.source[:, i]
        if self.dirichlet is not None:
            self._c_dirichlet.x.array[:] = self.dirichlet[:, i]

    # -- solution ---------------------------------------------------------------------------------
    def solve(self, *, scheme: str | None = None, guess: np.ndarray | None = None) -> int:
        """Solve one step (or the steady problem) by Picard iteration; store it in ``self.C``.

        Args:
            scheme: override the system's scheme for this step (e.g. ``"euler"`` to start BDF2).
            guess: initial iterate (default: ``self.C_old`` for stepping, ``self.C`` if steady).

        Returns:
            The number of Picard iterations.

        Raises:
            FemsegError: if Picard does not converge or a concentration becomes non-finite.
        """
        scheme = scheme or self.scheme
        solver = self._solver(scheme)
        C_iter = (self.C if scheme == "steady" else self.C_old) if guess is None else guess
        C_iter = C_iter.copy()
        W_old = self.segregation_sum(self.C_old) if scheme == "cn" else None
        opts = self.picard
        C_new = np.empty_like(C_iter)
        change = np.inf
        solved = self.n if self.closure == "all" else self.n - 1
        step = self._precomputed_step(scheme)
        if step is not None:  # right-hand sides as matrix-vector products
            for i in range(solved):
                step.rhs(self.C_old[:, i], None if W_old is None else W_old[:, i],
                         self.C_older[:, i], self._rhs[i])
        elif self.split:  # shared operator and right-hand sides: once per step
            solver.assemble_base()
            W = self.segregation_sum(C_iter)
            for i in range(solved):
                self._load_species(i, W, W_old)
                solver.assemble_vector(self._rhs[i])
        last = opts.sweeps if opts.sweeps is not None else opts.max_iterations
        for k in range(1, last + 1):
            W = self.segregation_sum(C_iter)
            for i in range(solved):
                self.c.x.array[:] = C_iter[:, i]  # initial guess of the Krylov solve
                if step is not None:
                    step.lhs.set_species(W[:, i])
                    self.linear_iterations += solver.solve(self.c, rhs=self._rhs[i],
                                                           reassemble_matrix=False)
                elif self.split:
                    self.data.seg.x.array[:] = W[:, i]
                    self.linear_iterations += solver.solve(self.c, rhs=self._rhs[i])
                else:
                    self._load_species(i, W, W_old)
                    self.linear_iterations += solver.solve(self.c)
                C_new[:, i] = self.c.x.array
                if opts.gauss_seidel:  # later species see the new c_i in their w_p
                    W[:, i + 1:] += np.outer(C_new[:, i] - C_iter[:, i], self.S[i + 1:, i])
            if solved < self.n:
                C_new[:, -1] = 1.0 - C_new[:, :-1].sum(axis=1)
            local = np.max(np.abs(C_new[: self.n_owned] - C_iter[: self.n_owned]), initial=0.0)
            change = self.comm.allreduce(local, op=MPI.MAX)
            if not np.isfinite(change):
                raise FemsegError(
                    "numerics", "concentration became non-finite (NaN/inf) during the solve",
                    "a finer mesh or smaller step for this Peclet number",
                )
            w = opts.relaxation
            C_iter = C_new.copy() if w == 1.0 else w * C_new + (1.0 - w) * C_iter
            if change < opts.tol or k == opts.sweeps:
                break
        else:
            raise FemsegError(
                "numerics.picard",
                f"Picard iteration did not converge in {opts.max_iterations} iterations "
                f"(last max change {change:.3e}, tolerance {opts.tol:g})",
                "a smaller step, under-relaxation < 1, or more iterations",
            )
        if self._fct is not None:
            if scheme not in ("euler", "cn"):
                raise FemsegError("numerics.limiter", f"the flux correction has no {scheme!r} "
                                  "step", "scheme euler or cn")
            C_iter = self._limited(scheme, solver, C_iter, W_old, solved)
        self.C = C_iter
        self.iterations.append(k)
        return k

    def _limited(self, scheme: str, solver: LinearSolver, C_high: np.ndarray,
                 W_old: np.ndarray | None, solved: int) -> np.ndarray:
        """``C_high`` with every solved species flux-corrected (the eliminated one 1 - sum).

        As :meth:`femseg.scenes.modulated_heap.LayerProblem._limited`: the limited step is one
        more Picard step at the high-order state, ``A(W_H) c = b`` with W_H = (C_high S^T)_i and
        the step's right-hand side b (old level only), its fluxes corrected towards ``C_high``;
        with all alpha = 1 it is ``C_high`` up to the Picard residual of ``C_high``.
        """
        C = C_high.copy()
        W = self.segregation_sum(C_high)
        own = self.n_owned
        self._fct.begin()
        for i in range(solved):
            self._load_species(i, W, W_old)
            solver.update_matrix()
            C[:, i] = self._fct.limit(scheme, self._forms[scheme][-1], solver.A, self._rhs[i],
                                      self.C_old[:own, i], C_high[:own, i])
        if solved < self.n:
            C[:, -1] = 1.0 - C[:, :-1].sum(axis=1)
        return C

    def advance(self) -> None:
        """Shift levels after an accepted step: C_older <- C_old <- C."""
        self.C_older[:] = self.C_old
        self.C_old[:] = self.C

    def set_state(self, C: np.ndarray) -> None:
        """Set all levels (current, old, older) to ``C`` (initial condition)."""
        C = np.asarray(C, dtype=float)
        if C.shape != self.C.shape:
            raise FemsegError(
                "initial_state", f"shape {C.shape}", f"(local dofs, species) = {self.C.shape}"
            )
        self.C[:] = C
        self.C_old[:] = C
        self.C_older[:] = C

    def interpolate_state(self, fn: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Evaluate ``fn(x) -> (n, npoints)`` at the dofs of ``V``; returns ``(ndofs, n)``."""
        x = self.V.tabulate_dof_coordinates()
        values = np.asarray(fn(x.T), dtype=float)
        return np.ascontiguousarray(values.T.reshape(x.shape[0], self.n))

    # -- diagnostics ----------------------------------------------------------------------------
    def species_function(self, i: int, *, name: str | None = None, C: np.ndarray | None = None):
        """A new Function holding species ``i`` of ``C`` (default the current state)."""
        f = fem.Function(self.V, name=name or f"c{i}")
        f.x.array[:] = (self.C if C is None else C)[:, i]
        return f

    def sum_drift(self, C: np.ndarray | None = None) -> float:
        """max |sum_i c_i - 1| over owned dofs (global)."""
        C = self.C if C is None else C
        local = np.max(np.abs(C[: self.n_owned].sum(axis=1) - 1.0), initial=0.0)
        return self.comm.allreduce(local, op=MPI.MAX)

    def bounds(self, C: np.ndarray | None = None) -> tuple[float, float]:
        """Global (min, max) concentration over all species; ``(-inf, inf)`` if one is NaN."""
        C = self.C if C is None else C
        lo, hi = local_extremes(C[: self.n_owned])
        lo = self.comm.allreduce(lo, op=MPI.MIN)
        hi = self.comm.allreduce(hi, op=MPI.MAX)
        return lo, hi


def local_extremes(C: np.ndarray) -> tuple[float, float]:
    """(min, max) of ``C`` on this rank; ``(-inf, inf)`` if a value is not finite, so that a NaN
    fails every bounds check instead of slipping past ``min``/``max``; ``(inf, -inf)`` if empty."""
    if not np.isfinite(C).all():
        return -np.inf, np.inf
    return float(C.min(initial=np.inf)), float(C.max(initial=-np.inf))


def _with_metadata(terms: TransportTerms, metadata: dict) -> TransportTerms:
    """Return ``terms`` with its dx/ds measures carrying explicit quadrature metadata."""
    from dataclasses import replace

    seg = None if terms.segregation_dx is None else terms.segregation_dx(metadata=metadata)
    return replace(terms, dx=terms.dx(metadata=metadata), ds=terms.ds(metadata=metadata),
                   segregation_dx=seg)


class SpeciesIntegrals:
    """Per-species integrals for budgets on fixed and moving meshes (eq. 2.15, MOVING.md §1).

    * :meth:`mass`: M = int m c dx on the mesh's *current* geometry; on a moving mesh take M^k with
      the mesh at x^k (before ``AleGeometry.begin_step`` or after ``end_step``).
    * :meth:`flux`: the declared-boundary flux int un c ds of the scheme's form, un the normal
      velocity relative to the mesh (:func:`~femseg.forms.transport.declared_normal_velocity`):
      u.n on a fixed mesh; (u - u_m).n on the midpoint configuration (theta schemes) or the
      mapped bdf2 combination on x^{n+1}. On a moving mesh call it during the step (between
      ``begin_step`` and ``end_step``), when the mesh is on the assembly configuration.
    * :meth:`source`: int f dx on the current geometry (the assembly configuration in a step).
    * :meth:`step_flux`: the scheme-weighted flux of a step, theta F(c^{n+1}) + (1 - theta) F(c^n).

    With F = sum of the declared fluxes (outflow with the species, inflow with c_in) and S the
    source integral, each species satisfies per step (module docstring of ``forms/transport.py``)
    M^{n+1} - M^n = dt (S - theta F(c^{n+1}) - (1 - theta) F(c^n)) (theta schemes) and
    (3 M^{n+1} - 4 M^n + M^{n-1}) / 2 = dt (S - F(c^{n+1})) (bdf2). Each integral is one compiled
    scalar form over a shared Function; species values are copied in.

    Args:
        system: the species system (its terms, measures, dt and mesh velocities are used).
        facets: name -> facet-tag ids of each flux group.
        mass: mass weight m (x~ marching), default 1.
    """

    def __init__(self, system: SpeciesSystem, *, facets: dict[str, tuple[int, ...]],
                 mass: ufl.core.expr.Expr | None = None) -> None:
        self.system = system
        terms = system.terms
        self._c = fem.Function(system.V)
        self._n = ufl.FacetNormal(system.V.mesh)
        self._facets = {name: tuple(tags) for name, tags in facets.items()}
        m = 1.0 if mass is None else mass
        self._mass = fem.form(m * self._c * terms.dx)
        self._flux: dict[str | None, dict[str, fem.Form]] = {}
        source = system.data.source
        self._f = fem.Function(source.function_space) if isinstance(source, fem.Function) else None
        self._source = None if self._f is None else fem.form(self._f * terms.dx)

    def _assemble(self, form, field: fem.Function, values: np.ndarray) -> float:
        field.x.array[:] = values
        local = fem.assemble_scalar(form)
        return self.system.comm.allreduce(local, op=MPI.SUM)

    def _flux_forms(self, scheme: str) -> dict[str, fem.Form]:
        terms = self.system.terms
        key = None if terms.mesh_velocity is None else scheme  # fixed mesh: u.n for every scheme
        if key not in self._flux:
            ale = None if key is None else ale_terms(terms, scheme=scheme, dt=self.system.dt)
            un = declared_normal_velocity(terms, self._n, ale)
            self._flux[key] = {
                name: fem.form(sum(un * self._c * terms.ds(t) for t in tags))
                for name, tags in self._facets.items()
            }
        return self._flux[key]

    def mass(self, C: np.ndarray) -> np.ndarray:
        """int m c_i dx on the current geometry, for every species."""
        return np.array([self._assemble(self._mass, self._c, C[:, i]) for i in range(C.shape[1])])

    def flux(self, name: str, C: np.ndarray, *, scheme: str | None = None) -> np.ndarray:
        """Outward advective flux int un c_i ds through facet group ``name``, per species.

        Args:
            name: a facet group given to the constructor.
            C: values ``(n_local_dofs, n)``: the species, or the inflow data for inflow facets.
            scheme: the scheme of the step (default the system's; pass ``"euler"`` for a bdf2
                system's start-up step). It matters only on a moving mesh.
        """
        if name not in self._facets:
            raise FemsegError("facets", f"no flux group {name!r}", ", ".join(self._facets)
                              or "(none)")
        form = self._flux_forms(scheme or self.system.scheme)[name]
        return np.array([self._assemble(form, self._c, C[:, i]) for i in range(C.shape[1])])

    def step_flux(self, name: str, C_new: np.ndarray, C_old: np.ndarray, *,
                  scheme: str | None = None) -> np.ndarray:
        """The step's flux as its budget books it: theta F(c^{n+1}) + (1 - theta) F(c^n).

        theta = 1/2 for ``cn``, 1 for ``euler`` and ``bdf2`` (see the class docstring); on a
        moving mesh call it during the step, before ``AleGeometry.end_step``.
        """
        scheme = scheme or self.system.scheme
        flux = self.flux(name, C_new, scheme=scheme)
        if scheme == "cn":
            flux = 0.5 * (flux + self.flux(name, C_old, scheme=scheme))
        return flux

    def source(self, F: np.ndarray) -> np.ndarray:
        """int f_i dx on the current geometry for source values ``F`` (the system's source space).

        Raises:
            FemsegError: if the system has no source Function.
        """
        if self._source is None:
            raise FemsegError("source", "the species system has no source",
                              "SpeciesSystem(source_space=...)")
        return np.array([self._assemble(self._source, self._f, F[:, i])
                         for i in range(F.shape[1])])
