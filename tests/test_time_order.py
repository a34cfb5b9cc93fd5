"""Temporal order of the species time schemes on a manufactured transient (eqs. 3.1, 3.6).

Two species on a fixed P2 mesh with the exact solution c_1 = 0.5 + 0.2 sin(2 t + x - z),
c_2 = 1 - c_1, a divergence-free velocity, uniform shear rate, S = [[0, -1/2], [1/2, 0]] and
D = 0.05; the source is the strong operator (d/dt included) of the exact solution and the Dirichlet
data are exact on the whole boundary. The temporal error is isolated by self-convergence on the same
mesh: e(dt) = ||c_dt(T) - c_{dt/2}(T)||_L2, whose ratio over halvings of dt is 2^p.

Sources are evaluated where each scheme needs them: backward Euler and BDF2 at t_{n+1};
Crank–Nicolson applies the same source Function at both levels, so it is set to f(t_{n+1/2})
(midpoint rule, second order). BDF2 starts with one backward-Euler step.

SUPG is off here: its tau contains 2/dt, so with SUPG on the discrete problem carries an
O(dt R_h) perturbation (R_h the spatial residual of the discrete solution) that caps the observed
order once the time error is small. Measured with supg="full" on this mesh (dt = T/8 ... T/64):
Euler 0.97, 0.98; BDF2 2.17, 2.08; CN 1.48, 1.18.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femseg.forms.transport import TransportTerms
from femseg.species import PicardOptions, SpeciesSystem

S = np.array([[0.0, -0.5], [0.5, 0.0]])
DIFFUSIVITY = 0.05
T_END = 1.0
EXPECTED_ORDER = {"euler": 1.0, "cn": 2.0, "bdf2": 2.0}
# BDF2 needs one more halving: its backward-Euler start step is still visible at dt = T/8.
STEPS = {"euler": (8, 16, 32, 64), "cn": (8, 16, 32, 64), "bdf2": (16, 32, 64, 128)}


def exact(X, t):
    """Exact (c_1, c_2) as UFL expressions of the coordinates X and time Constant t."""
    c1 = 0.5 + 0.2 * ufl.sin(2.0 * t + X[0] - X[1])
    return [c1, 1.0 - c1]


class Transient:
    """The manufactured transient on one mesh, stepped with one scheme."""

    def __init__(self, scheme: str, *, supg: str = "off", supg_time_term: bool = True) -> None:
        msh = dmesh.create_unit_square(MPI.COMM_WORLD, 6, 6)
        msh.topology.create_connectivity(1, 2)
        self.msh = msh
        X = ufl.SpatialCoordinate(msh)
        self.t = fem.Constant(msh, 0.0)
        psi = ufl.sin(ufl.pi * X[0]) * ufl.sin(ufl.pi * X[1]) / ufl.pi
        u = ufl.as_vector([psi.dx(1), -psi.dx(0)])
        n_hat = ufl.as_vector([0.0, 1.0])
        D = fem.Constant(msh, DIFFUSIVITY)
        u_h = fem.Function(fem.functionspace(msh, ("Lagrange", 2, (2,))))
        u_h.interpolate(fem.Expression(u, u_h.function_space.element.interpolation_points))
        terms = TransportTerms(velocity=u_h, shear_rate=1.0, normal=n_hat, diffusivity=D,
                               dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh), supg=supg,
                               supg_time_term=supg_time_term)
        self.V = fem.functionspace(msh, ("Lagrange", 2))
        Q = fem.functionspace(msh, ("Lagrange", 4))
        self.dt = fem.Constant(msh, 0.1)
        bdofs = fem.locate_dofs_topological(self.V, 1, dmesh.exterior_facet_indices(msh.topology))
        self.system = SpeciesSystem(
            self.V, terms, segregation=S, scheme=scheme, dt=self.dt, dirichlet_dofs=bdofs,
            source_space=Q, picard=PicardOptions(tol=1e-11, max_iterations=60),
            quadrature_degree=4, prefix=f"order_{scheme}",
        )
        t_var = ufl.variable(self.t)
        c = exact(X, t_var)
        sources = []
        for i, ci in enumerate(c):
            s_i = sum(S[i, j] * cj for j, cj in enumerate(c))
            sources.append(ufl.diff(ci, t_var) + ufl.div(u * ci) + ufl.div(s_i * ci * n_hat)
                           - ufl.div(D * ufl.grad(ci)))
        self._c = [fem.Expression(ci, self.V.element.interpolation_points) for ci in c]
        self._f = [fem.Expression(fi, Q.element.interpolation_points) for fi in sources]
        self._fV = fem.Function(self.V)
        self._fQ = fem.Function(Q)

    def _exact_values(self, t: float) -> np.ndarray:
        self.t.value = t
        values = np.empty((self.system.n_local, 2))
        for i, expr in enumerate(self._c):
            self._fV.interpolate(expr)
            values[:, i] = self._fV.x.array
        return values

    def _set_data(self, t_new: float, t_source: float) -> None:
        self.system.dirichlet[:] = self._exact_values(t_new)
        self.t.value = t_source
        for i, expr in enumerate(self._f):
            self._fQ.interpolate(expr)
            self.system.source[:, i] = self._fQ.x.array

    def run(self, n_steps: int) -> np.ndarray:
        """Step from t = 0 to T_END in ``n_steps``; return the final state."""
        system, dt = self.system, T_END / n_steps
        self.dt.value = dt
        system.set_state(self._exact_values(0.0))
        for k in range(n_steps):
            t_new = (k + 1) * dt
            t_source = t_new - 0.5 * dt if system.scheme == "cn" else t_new
            self._set_data(t_new, t_source)
            system.solve(scheme="euler" if system.scheme == "bdf2" and k == 0 else None)
            system.advance()
        return system.C.copy()

    def l2_difference(self, C_a: np.ndarray, C_b: np.ndarray) -> float:
        """L2 norm of the difference of two states (all species)."""
        diff = fem.Function(self.V)
        total = 0.0
        for i in range(C_a.shape[1]):
            diff.x.array[:] = C_a[:, i] - C_b[:, i]
            total += fem.assemble_scalar(fem.form(diff**2 * ufl.dx))
        return np.sqrt(self.msh.comm.allreduce(total, op=MPI.SUM))


@pytest.mark.parametrize("scheme", ["euler", "cn", "bdf2"])
def test_temporal_order(scheme):
    """Observed self-convergence order over halvings of dt: 1 (Euler), 2 (CN, BDF2), +-0.15.

    Measured rates: Euler 0.97, 0.98 (dt = T/8 ... T/64); CN 2.02, 2.00; BDF2 2.11, 2.06
    (T/16 ... T/128; 2.18 from T/8).
    """
    problem = Transient(scheme)
    states = [problem.run(n) for n in STEPS[scheme]]
    errors = np.array([problem.l2_difference(a, b) for a, b in zip(states, states[1:])])
    rates = np.log2(errors[:-1] / errors[1:])
    assert np.all(np.abs(rates - EXPECTED_ORDER[scheme]) <= 0.15), (errors, rates)


@pytest.mark.parametrize("scheme", ["cn", "bdf2"])
def test_step_independent_tau_keeps_second_order_with_supg(scheme):
    """With SUPG on and the steady tau (``supg_time_term=False``) CN and BDF2 stay second order.

    With the transient tau the same study gives CN 1.48, 1.18 (see the module docstring).
    """
    problem = Transient(scheme, supg="full", supg_time_term=False)
    states = [problem.run(n) for n in STEPS[scheme]]
    errors = np.array([problem.l2_difference(a, b) for a, b in zip(states, states[1:])])
    rates = np.log2(errors[:-1] / errors[1:])
    assert np.all(np.abs(rates - 2.0) <= 0.15), (errors, rates)
