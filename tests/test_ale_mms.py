"""Manufactured solutions on a moving mesh: P1 spatial rate 2, temporal orders 1 / 2 / 2.

The unit square's nodes move by x = X + 0.1 sin(pi X) sin(pi Y) sin(4 t) (1, 1/2) (boundary fixed,
non-affine, not a translation; :class:`femseg.ale.AleGeometry`). Three species with the lab-frame
exact solution

    c_1 = 0.4 + 0.15 sin(2x + y - t),   c_2 = 0.3 + 0.1 cos(x - 2y + 2t),   c_3 = 1 - c_1 - c_2,

u = curl psi, psi = sin(pi x) sin(pi y) (1 + sin(t)/2) / (2 pi) (time-dependent), gamma_dot =
1 + x y / 2, chi = 1, n_hat = (0, 1), an antisymmetric S (segregation on) and D = 0.02. The source
is the lab-frame strong operator f_i = dc_i/dt + div(b_i c_i) - div(D grad c_i) (UFL of the
coordinates, evaluated on the assembly configuration at t_{n+1/2} for cn and t_{n+1} for euler and
bdf2, interpolated in P3); exact Dirichlet data on the boundary; the mesh-frame time derivative,
the conservative ALE mesh flux and the SUPG mesh velocity come from ``forms/transport.py``. bdf2
starts with one backward-Euler step.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femseg.ale import AleGeometry
from femseg.forms.transport import TransportTerms
from femseg.species import PicardOptions, SpeciesSystem

S = 0.25 * np.array([[0.0, -1.0, -0.5], [1.0, 0.0, -1.0], [0.5, 1.0, 0.0]])
DIFFUSIVITY = 0.02
T_END = 0.5


def motion(X: np.ndarray, t: float) -> np.ndarray:
    """Node positions at time t of the reference nodes X (boundary nodes stay)."""
    bump = 0.1 * np.sin(np.pi * X[:, 0]) * np.sin(np.pi * X[:, 1]) * np.sin(4.0 * t)
    return X + np.outer(bump, [1.0, 0.5])


def exact(x, t) -> list:
    """Exact concentrations as UFL expressions of the coordinates x and time t."""
    c1 = 0.4 + 0.15 * ufl.sin(2.0 * x[0] + x[1] - t)
    c2 = 0.3 + 0.1 * ufl.cos(x[0] - 2.0 * x[1] + 2.0 * t)
    return [c1, c2, 1.0 - c1 - c2]


def velocity(x, t):
    """Divergence-free u = curl psi (UFL) at coordinates x and time t."""
    psi = ufl.sin(ufl.pi * x[0]) * ufl.sin(ufl.pi * x[1]) * (1.0 + 0.5 * ufl.sin(t)) / (2 * ufl.pi)
    return ufl.as_vector([psi.dx(1), -psi.dx(0)])


class MovingMMS:
    """The manufactured problem on an n x n mesh with one scheme."""

    def __init__(self, n: int, scheme: str, *, supg: str = "full",
                 supg_time_term: bool = True) -> None:
        msh = dmesh.create_unit_square(MPI.COMM_WORLD, n, n)
        msh.topology.create_connectivity(1, 2)
        self.msh, self.scheme = msh, scheme
        self.ale = AleGeometry(msh)
        self.X_ref = self.ale.positions().old
        x = ufl.SpatialCoordinate(msh)
        self.t = fem.Constant(msh, 0.0)
        u = velocity(x, self.t)
        gamma = 1.0 + 0.5 * x[0] * x[1]
        n_hat = ufl.as_vector([0.0, 1.0])
        D = fem.Constant(msh, DIFFUSIVITY)
        terms = TransportTerms(
            velocity=u, shear_rate=gamma, normal=n_hat, diffusivity=D,
            mesh_velocity=self.ale.velocity, mesh_velocity_prev=self.ale.velocity_prev,
            dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh), supg=supg,
            supg_time_term=supg_time_term,
        )
        self.V = fem.functionspace(msh, ("Lagrange", 1))
        Q = fem.functionspace(msh, ("Lagrange", 3))
        self.dt = fem.Constant(msh, 0.1)
        bdofs = fem.locate_dofs_topological(self.V, 1, dmesh.exterior_facet_indices(msh.topology))
        self.system = SpeciesSystem(
            self.V, terms, segregation=S, scheme=scheme, dt=self.dt, dirichlet_dofs=bdofs,
            source_space=Q, picard=PicardOptions(tol=1e-10, max_iterations=60),
            quadrature_degree=4, prefix=f"ale_mms_{scheme}",
        )
        t_var = ufl.variable(self.t)
        c = exact(x, t_var)
        sources = []
        for i, ci in enumerate(c):
            s_i = sum(S[i, j] * cj for j, cj in enumerate(c))
            b_i = velocity(x, t_var) + gamma * s_i * n_hat
            sources.append(ufl.diff(ci, t_var) + ufl.div(b_i * ci) - ufl.div(D * ufl.grad(ci)))
        self._exact = exact(x, self.t)
        self._c = [fem.Expression(ci, self.V.element.interpolation_points) for ci in self._exact]
        self._f = [fem.Expression(fi, Q.element.interpolation_points) for fi in sources]
        self._fV, self._fQ = fem.Function(self.V), fem.Function(Q)

    def _values(self, exprs, fn: fem.Function, t: float) -> np.ndarray:
        self.t.value = t
        out = []
        for expr in exprs:
            fn.interpolate(expr)
            out.append(fn.x.array.copy())
        return np.column_stack(out)

    def run(self, n_steps: int) -> np.ndarray:
        """March t in [0, T_END] in ``n_steps``; return the final state (mesh left at x(T))."""
        system, ale, dt = self.system, self.ale, T_END / n_steps
        self.dt.value = dt
        ale.reset(self.X_ref)
        system.set_state(self._values(self._c, self._fV, 0.0))
        for k in range(n_steps):
            t_new = (k + 1) * dt
            scheme = "euler" if self.scheme == "bdf2" and k == 0 else self.scheme
            ale.begin_step(motion(self.X_ref, t_new), dt, scheme)
            t_assembly = t_new - 0.5 * dt if scheme == "cn" else t_new
            system.dirichlet[:] = self._values(self._c, self._fV, t_new)  # fixed boundary nodes
            system.source[:] = self._values(self._f, self._fQ, t_assembly)
            self.t.value = t_assembly
            system.solve(scheme=scheme)
            ale.end_step()
            system.advance()
        return system.C.copy()

    def _l2(self, diff_sq) -> float:
        dx = ufl.dx(domain=self.msh, metadata={"quadrature_degree": 8})
        return np.sqrt(self.msh.comm.allreduce(fem.assemble_scalar(fem.form(diff_sq * dx)),
                                               op=MPI.SUM))

    def error(self, C: np.ndarray) -> np.ndarray:
        """L2 error per species against the exact solution at T_END (mesh at x(T_END))."""
        self.t.value = T_END
        return np.array([self._l2((self.system.species_function(i, C=C) - ci) ** 2)
                         for i, ci in enumerate(self._exact)])

    def difference(self, C_a: np.ndarray, C_b: np.ndarray) -> float:
        """L2 norm of the difference of two final states (all species)."""
        f = fem.Function(self.V)
        total = 0.0
        for i in range(C_a.shape[1]):
            f.x.array[:] = C_a[:, i] - C_b[:, i]
            total += self._l2(f**2) ** 2
        return np.sqrt(total)


@pytest.mark.parametrize("scheme", ["cn", "bdf2"])
def test_moving_mesh_p1_spatial_rate(scheme):
    """P1 L2 rate 2 +- 0.1 per species, h and dt halved together (n = 4, 8, 16; dt = T/n).

    SUPG "full" with the transient tau. Measured (species 1, 2, 3; 1 and 2 ranks):
    cn errors 4.9e-3, 1.3e-3, 5.9e-3 (n = 4) ... 3.1e-4, 8.0e-5, 3.7e-4 (n = 16), rates
    (2.00, 2.01, 1.99), (2.01, 1.99, 2.00); bdf2 errors 5.9e-3, 3.6e-3, 9.1e-3 ... 3.8e-4,
    2.3e-4, 5.9e-4, rates (1.97, 1.98, 1.97), (2.00, 2.01, 2.00). (n = 8, 16, 32 gave
    (2.01, 1.99, 2.00), (2.00, 1.98, 2.00) for cn.)
    """
    levels = (4, 8, 16)
    errors = []
    for n in levels:
        problem = MovingMMS(n, scheme)
        errors.append(problem.error(problem.run(n)))
    errors = np.array(errors)
    rates = np.log2(errors[:-1] / errors[1:])
    print(f"{scheme}: errors {errors.tolist()}, rates {rates.tolist()}")
    assert np.all(np.abs(rates - 2.0) <= 0.1), (errors, rates)


EXPECTED_ORDER = {"euler": 1.0, "cn": 2.0, "bdf2": 2.0}
STEPS = {"euler": (4, 8, 16, 32), "cn": (4, 8, 16, 32), "bdf2": (8, 16, 32, 64)}


@pytest.mark.parametrize("scheme", ["euler", "cn", "bdf2"])
def test_moving_mesh_temporal_order(scheme):
    """Self-convergence order in dt on the moving 8 x 8 mesh: 1 (euler), 2 (cn, bdf2), +- 0.1.

    e(dt) = ||c_dt(T) - c_{dt/2}(T)||_L2 (the same mesh motion at every dt). SUPG "full" with the
    step-independent tau (``supg_time_term=False``; the transient tau changes the spatial scheme
    with dt, see ``tests/test_time_order.py``). Measured rates: euler 0.96, 0.98 (dt = T/4 ...
    T/32); cn 2.03, 2.06 (T/4 ... T/32); bdf2 2.004, 2.004 (T/8 ... T/64). With the SUPG mesh
    velocity of bdf2 taken as u_m instead of (3/2) u_m - (1/2) u_m_prev, bdf2 gave 1.96, 1.87.
    """
    problem = MovingMMS(8, scheme, supg_time_term=False)
    states = [problem.run(n) for n in STEPS[scheme]]
    pairs = zip(states[:-1], states[1:], strict=True)
    errors = np.array([problem.difference(a, b) for a, b in pairs])
    rates = np.log2(errors[:-1] / errors[1:])
    print(f"{scheme}: differences {errors.tolist()}, rates {rates.tolist()}")
    assert np.all(np.abs(rates - EXPECTED_ORDER[scheme]) <= 0.1), (errors, rates)
