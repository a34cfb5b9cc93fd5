"""Exact discrete conservation of the conservative ALE species forms (MOVING.md §1).

Meshes move by explicit analytic node maps x(X, t) (:class:`femseg.ale.AleGeometry` places them):

* ``bump``: unit square, boundary fixed, interior x = X + 0.1 sin(pi X) sin(pi Y) sin(2 t) e_x
  + 0.08 sin(2 pi X) sin(pi Y) sin(3 t) e_y (non-affine, not a translation);
* ``outflow`` / ``inflow``: the bottom nodes slide along y = 0, the side nodes along x = 0 and
  x = 1 (straight walls, u_m.n = 0), and the top moves, y = Y (1 -+ 0.2 sin(3 t)(1 + cos(pi X)/2)),
  x = X + 0.08 sin(pi X) sin(2 t)(1 - Y/2): descending faster than the material, the top is
  declared outflow (flux ((u - u_m).n) c, (u - u_m).n > 0); rising, it is declared inflow (flux
  ((u - u_m).n) c_in, c_in prescribed, (u - u_m).n < 0);
* ``interval``: [0, 1] with x = X (1 - 0.3 sin 2t) + 0.03 sin(2 pi X) sin 3t (the right end moves
  left), u = 0.5, inflow on the left, outflow on the moving right end.

The 2-D velocity is the curl of a P2 stream function (exactly divergence-free per cell, u.n = 0 on
the walls), three species segregate (S antisymmetric, gamma_dot = 1 + x y / 2, chi = [y > 0.4]),
D = 0.01, and the ``bump`` case has a source. Per species and per step the budget of the scheme
(``forms/transport.py``; M^k = int_{Omega^k} c^k, F the declared flux on the assembly
configuration, S the source integral)

    theta schemes:  M^{n+1} - M^n = dt (S - theta F(c^{n+1}) - (1 - theta) F(c^n)),
    bdf2:           (3 M^{n+1} - 4 M^n + M^{n-1}) / 2 = dt (S - F(c^{n+1}))

must hold to 1e-12 relative to max |M| (bdf2 starts with one backward-Euler step); a constant
state must stay constant to 1e-12 (discrete GCL). The budget holds for every linear solve whatever
the lagged percolation speed, so two Picard sweeps per step suffice (LU solves). Measured over
every case, scheme and SUPG mode (4 steps of 0.05): largest budget residual 5.0e-15 (1 rank),
2.6e-15 (2 ranks); largest GCL change 2.4e-15 (1 rank), 1.6e-15 (2 ranks); meanwhile each
species' volume changes by 3.5-25 % and the area of the moving-top and interval meshes by > 5 %.
Mutations each caught here: no J in the theta mass terms; u.n instead of (u - u_m).n on declared
facets (form or budget); cn placed on x^{n+1}; bdf2 with u_m_prev = 0, a wrong J_{n-1}, or the
mesh flux not mapped (volume or Nanson part: GCL only, the budget still closes).
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.ale import AleGeometry
from femseg.domain import interval_domain, rectangle_domain
from femseg.forms.transport import TransportTerms
from femseg.kinematics.base import StreamFunctionFlow
from femseg.species import PicardOptions, SpeciesIntegrals, SpeciesSystem

S3 = 0.4 * np.array([[0.0, -1.0, -2.0], [1.0, 0.0, -1.0], [2.0, 1.0, 0.0]])
LU = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
DT = 0.05
STEPS = 4
TOL = 1e-12


def motion(case: str, X: np.ndarray, t: float) -> np.ndarray:
    """Node positions at time t of the reference nodes X, shape (n, gdim)."""
    x = X.copy()
    if case == "interval":
        x[:, 0] = X[:, 0] * (1.0 - 0.3 * np.sin(2.0 * t)) \
            + 0.03 * np.sin(2.0 * np.pi * X[:, 0]) * np.sin(3.0 * t)
    elif case == "bump":
        x[:, 0] += 0.1 * np.sin(np.pi * X[:, 0]) * np.sin(np.pi * X[:, 1]) * np.sin(2.0 * t)
        x[:, 1] += 0.08 * np.sin(2.0 * np.pi * X[:, 0]) * np.sin(np.pi * X[:, 1]) * np.sin(3.0 * t)
    else:  # sliding walls; the top descends (outflow) or rises (inflow)
        sign = -1.0 if case == "outflow" else 1.0
        x[:, 0] += 0.08 * np.sin(np.pi * X[:, 0]) * np.sin(2.0 * t) * (1.0 - 0.5 * X[:, 1])
        x[:, 1] *= 1.0 + sign * 0.2 * np.sin(3.0 * t) * (1.0 + 0.5 * np.cos(np.pi * X[:, 0]))
    return x


class Case:
    """One moving-mesh species problem (see the module docstring)."""

    def __init__(self, case: str, scheme: str, *, supg: str, segregation: np.ndarray) -> None:
        comm = MPI.COMM_WORLD
        self.case, self.scheme = case, scheme
        n = segregation.shape[0]
        if case == "interval":
            domain = interval_domain(comm, 20, (0.0, 1.0), names=("left", "right"))
            velocity, normal = ufl.as_vector([0.5]), ufl.as_vector([1.0])
            self.declared = {"inflow": domain.boundary_ids("left"),
                             "outflow": domain.boundary_ids("right")}
        else:
            domain = rectangle_domain(comm, [[0.0, 0.0], [1.0, 1.0]], [8, 8])
            flow = StreamFunctionFlow(domain)
            if case == "bump":
                flow.set(lambda x: 0.5 * np.sin(np.pi * x[:, 0]) * np.sin(np.pi * x[:, 1]) / np.pi)
            else:  # psi = 0 on the walls x = 0, x = 1, y = 0; the top is crossed
                flow.set(lambda x: 0.25 * x[:, 0] * (1.0 - x[:, 0]) * x[:, 1] ** 2)
            velocity, normal = flow.velocity, ufl.as_vector([0.0, 1.0])
            self.declared = {} if case == "bump" else {case: domain.boundary_ids("top")}
        msh = domain.mesh
        X = ufl.SpatialCoordinate(msh)
        self.ale = AleGeometry(msh)
        self.X_ref = self.ale.positions().old
        terms = TransportTerms(
            velocity=velocity, shear_rate=1.0 + 0.5 * X[0] * X[len(normal) - 1], normal=normal,
            diffusivity=fem.Constant(msh, 0.01),
            layer_indicator=ufl.conditional(ufl.gt(X[len(normal) - 1], 0.4), 1.0, 0.0),
            mesh_velocity=self.ale.velocity, mesh_velocity_prev=self.ale.velocity_prev,
            dx=domain.dx(degree=4), ds=domain.ds(degree=4),
            outflow=self.declared.get("outflow", ()), inflow=self.declared.get("inflow", ()),
            supg=supg,
        )
        V = fem.functionspace(msh, ("Lagrange", 1))
        self.dt = fem.Constant(msh, DT)
        self.system = SpeciesSystem(
            V, terms, segregation=segregation, scheme=scheme, dt=self.dt,
            with_inflow="inflow" in self.declared, source_space=V if case == "bump" else None,
            picard=PicardOptions(sweeps=2), petsc_options=LU, split=supg == "bulk",
            prefix=f"ale_{case}",
        )
        self.integrals = SpeciesIntegrals(self.system, facets=self.declared)
        x = V.tabulate_dof_coordinates()
        if self.system.inflow is not None:
            c_in = np.linspace(0.2, 0.5, n - 1)
            self.system.inflow[:] = np.append(c_in, 1.0 - c_in.sum())
        if self.system.source is not None:
            f = (1.0 + np.cos(np.pi * x[:, :1] * np.arange(1, n + 1))) * np.sin(np.pi * x[:, 1:2])
            self.system.source[:] = f

    def mixed_state(self) -> np.ndarray:
        """A non-uniform initial state with sum c = 1."""
        x = self.system.V.tabulate_dof_coordinates()
        n = self.system.n
        C = 1.0 / n + 0.1 * np.cos(np.pi * np.outer(x[:, 0] + 0.5 * x[:, 1], np.arange(1, n + 1)))
        C[:, -1] = 1.0 - C[:, :-1].sum(axis=1)
        return C

    def step(self, k: int) -> str:
        """Begin step k (mesh to its assembly configuration) and solve; returns its scheme."""
        scheme = "euler" if self.scheme == "bdf2" and k == 0 else self.scheme
        self.ale.begin_step(motion(self.case, self.X_ref, (k + 1) * DT), DT, scheme)
        self.system.solve(scheme=scheme)
        return scheme

    def declared_flux(self, C: np.ndarray, scheme: str) -> np.ndarray:
        """Total declared flux (outflow with C, inflow with c_in), per species."""
        total = np.zeros(self.system.n)
        for name in self.declared:
            values = self.system.inflow if name == "inflow" else C
            total += self.integrals.flux(name, values, scheme=scheme)
        return total


def global_area(msh) -> float:
    """|Omega| on the current geometry."""
    form = fem.form(fem.Constant(msh, 1.0) * ufl.dx(domain=msh))
    return msh.comm.allreduce(fem.assemble_scalar(form), op=MPI.SUM)


CASES = [(case, scheme, supg) for case in ("bump", "outflow", "inflow", "interval")
         for scheme in ("euler", "cn", "bdf2") for supg in ("full", "bulk")
         if case != "interval" or supg == "full"]


@pytest.mark.parametrize(("case", "scheme", "supg"), CASES)
def test_species_budget_per_step(case, scheme, supg):
    """Accumulation = declared fluxes + source per species and step to 1e-12 (segregation on).

    ``supg="bulk"`` runs the split assembly (A_base re-assembled per step on the moving mesh).
    """
    n = 2 if case == "interval" else 3
    prob = Case(case, scheme, supg=supg, segregation=S3[:n, :n] if n == 3 else S3[:2, :2])
    system, ints = prob.system, prob.integrals
    system.set_state(prob.mixed_state())
    area0 = global_area(system.V.mesh)
    masses = [ints.mass(system.C)]  # M^0, M^1, ... each on its own level's geometry
    worst = 0.0
    for k in range(STEPS):
        scheme_k = prob.step(k)
        flux_new = prob.declared_flux(system.C, scheme_k)
        flux_old = prob.declared_flux(system.C_old, scheme_k)
        source = ints.source(system.source) if system.source is not None else 0.0
        levels = {name: (system.inflow,) * 2 if name == "inflow" else (system.C, system.C_old)
                  for name in prob.declared}
        booked = sum((ints.step_flux(name, *levels[name], scheme=scheme_k) for name in levels),
                     np.zeros(system.n))  # the budget's own bookkeeping agrees with the above
        prob.ale.end_step()
        masses.append(ints.mass(system.C))
        M = masses
        if scheme_k == "bdf2":
            accumulation = 0.5 * (3.0 * M[-1] - 4.0 * M[-2] + M[-3])
            exchange = DT * (source - flux_new)
        else:
            theta = 1.0 if scheme_k == "euler" else 0.5
            accumulation = M[-1] - M[-2]
            exchange = DT * (source - theta * flux_new - (1.0 - theta) * flux_old)
        assert np.allclose(DT * (source - booked), exchange, rtol=1e-13, atol=1e-17)
        scale = np.abs(M[-1]).max()
        worst = max(worst, np.abs(accumulation - exchange).max() / scale)
        system.advance()
    moved = np.abs(masses[-1] - masses[0]) / np.abs(masses[-1]).max()
    print(f"{case} {scheme} {supg}: budget {worst:.2e}, volume change {moved.min():.2e}")
    assert worst <= TOL, worst
    # not vacuous: every species' volume really changed and the mesh really deformed
    assert moved.min() > 5e-3, moved
    assert np.abs(prob.ale.positions().old - prob.X_ref).max() > 0.02
    if case in ("outflow", "inflow", "interval"):
        assert abs(global_area(system.V.mesh) / area0 - 1.0) > 0.05


@pytest.mark.parametrize(("case", "scheme"), [(case, scheme)
                                              for case in ("bump", "outflow", "inflow", "interval")
                                              for scheme in ("euler", "cn", "bdf2")])
def test_constant_state_stays_constant(case, scheme):
    """Discrete GCL: a uniform mixture stays uniform to 1e-12 on the moving mesh, SUPG on.

    No segregation (a uniform mixture is not a steady state of segregation at walls); the flow,
    diffusion, SUPG, declared moving boundaries (c_in = the state) and mesh motion are all on.
    """
    prob = Case(case, scheme, supg="full", segregation=np.zeros((2, 2)))
    system = prob.system
    C0 = np.tile([0.3, 0.7], (system.n_local, 1))
    system.set_state(C0)
    if system.inflow is not None:
        system.inflow[:] = C0
    if system.source is not None:
        system.source[:] = 0.0
    worst = 0.0
    owned = system.n_owned
    for k in range(STEPS):
        prob.step(k)
        prob.ale.end_step()
        change = np.abs(system.C[:owned] - C0[:owned]).max(initial=0.0)
        worst = max(worst, system.comm.allreduce(change, op=MPI.MAX))
        system.advance()
    print(f"{case} {scheme}: GCL {worst:.2e}")
    assert worst <= TOL, worst
    assert np.abs(prob.ale.positions().old - prob.X_ref).max() > 0.02
