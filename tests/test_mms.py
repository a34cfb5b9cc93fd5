"""Manufactured solutions for the full nonlinear species operator (eqs. 3.1, 3.6, 5.1) with SUPG.

Three species on an unstructured gmsh unit square, steady, with

    div(u c_i) + div(chi gamma_dot s_i c_i n_hat) - div(D grad c_i) = f_i,   s_i = sum_j S_ij c_j,

u = curl(psi) divergence-free (psi = sin(pi x) sin(pi z) / pi, |u| <= 1), gamma_dot = 1 + x z / 2,
chi = 1, n_hat = (0, 1), isotropic D = 0.01 (mesh Peclet |u| h / 2D from 10 down to 0.6, so SUPG
is active), an antisymmetric S with percolation speeds up to ~0.4, and exact concentrations
c_1, c_2 in (0.2, 0.6), c_3 = 1 - c_1 - c_2 (sum c = 1 holds exactly). f_i is the strong operator
applied to the exact solution (UFL, from SpatialCoordinate), interpolated into P(k+2); Dirichlet
data on the whole boundary. The Picard iteration converges to the discrete nonlinear solution, so
the errors measure the discretisation alone. The base mesh (h = 0.2) is split uniformly by gmsh, so
h halves exactly between levels.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femseg.forms.transport import TransportTerms
from femseg.meshes.square import build_rectangle_mesh
from femseg.species import PicardOptions, SpeciesSystem

DIFFUSIVITY = 0.01
# A direct solve: GMRES(30) + ILU(0) needs ~1400 iterations per P2 solve in this regime.
DIRECT = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
QUADRATURE = {1: 4, 2: 6}
SEGREGATION = 0.25 * np.array([[0.0, -1.0, -0.5], [1.0, 0.0, -1.0], [0.5, 1.0, 0.0]])


def exact_solution(X) -> list:
    """Exact concentrations (c_1, c_2, c_3) as UFL expressions of the coordinates X."""
    c1 = 0.4 + 0.15 * ufl.sin(2.0 * X[0] + X[1])
    c2 = 0.3 + 0.1 * ufl.cos(X[0] - 2.0 * X[1])
    return [c1, c2, 1.0 - c1 - c2]


def kinematics(X):
    """Divergence-free velocity curl(psi), shear rate and normal (UFL)."""
    psi = ufl.sin(ufl.pi * X[0]) * ufl.sin(ufl.pi * X[1]) / ufl.pi
    u = ufl.as_vector([psi.dx(1), -psi.dx(0)])
    return u, 1.0 + 0.5 * X[0] * X[1], ufl.as_vector([0.0, 1.0])


def strong_operator(c: list, u, gamma, n_hat, D) -> list:
    """f_i = div(u c_i) + div(gamma s_i c_i n_hat) - div(D grad c_i) for the exact c."""
    out = []
    for i, ci in enumerate(c):
        s_i = sum(SEGREGATION[i, j] * cj for j, cj in enumerate(c))
        out.append(ufl.div(u * ci) + ufl.div(gamma * s_i * ci * n_hat)
                   - ufl.div(D * ufl.grad(ci)))
    return out


def interpolate(expr, space) -> fem.Function:
    """Interpolate a UFL expression into ``space``."""
    f = fem.Function(space)
    f.interpolate(fem.Expression(expr, space.element.interpolation_points))
    return f


def mms_errors(degree: int, refinements: int) -> tuple[float, np.ndarray, int, float]:
    """Solve on one mesh level; return (h, L2 error per species, Picard iterations, sum-c drift)."""
    rect = build_rectangle_mesh(h=0.2, refinements=refinements)
    msh = rect.mesh
    X = ufl.SpatialCoordinate(msh)
    u, gamma, n_hat = kinematics(X)
    D = fem.Constant(msh, DIFFUSIVITY)
    # Kinematics interpolated in P(k+1): an O(h^(k+2)) perturbation, and a much cheaper assembly.
    u_h = interpolate(u, fem.functionspace(msh, ("Lagrange", degree + 1, (2,))))
    gamma_h = interpolate(gamma, fem.functionspace(msh, ("Lagrange", degree + 1)))
    terms = TransportTerms(velocity=u_h, shear_rate=gamma_h, normal=n_hat, diffusivity=D,
                           dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh), supg="full")
    V = fem.functionspace(msh, ("Lagrange", degree))
    Q = fem.functionspace(msh, ("Lagrange", degree + 2))
    boundary = dmesh.exterior_facet_indices(msh.topology)
    bdofs = fem.locate_dofs_topological(V, 1, boundary)
    system = SpeciesSystem(
        V, terms, segregation=SEGREGATION, scheme="steady", dirichlet_dofs=bdofs,
        source_space=Q, picard=PicardOptions(tol=1e-9, max_iterations=100),
        quadrature_degree=QUADRATURE[degree], prefix="mms", petsc_options=DIRECT,
    )
    exact = exact_solution(X)
    for i, (ci, fi) in enumerate(zip(exact, strong_operator(exact, u, gamma, n_hat, D),
                                     strict=True)):
        system.dirichlet[:, i] = interpolate(ci, V).x.array
        system.source[:, i] = interpolate(fi, Q).x.array
    system.C[:] = 1.0 / 3.0
    iterations = system.solve()
    dx = ufl.dx(domain=msh, metadata={"quadrature_degree": 2 * degree + 6})
    errors = np.array([
        np.sqrt(msh.comm.allreduce(
            fem.assemble_scalar(fem.form((system.species_function(i) - ci) ** 2 * dx)),
            op=MPI.SUM))
        for i, ci in enumerate(exact)
    ])
    return rect.attrs["h"], errors, iterations, system.sum_drift()


def test_mms_p1_rate():
    """P1: L2 rate 2.0 +- 0.15 for every species over the last two halvings (h = 0.05 ... 0.0125).

    Measured: errors 2.7e-3 ... 5.8e-6 (h = 0.2 ... 0.0125), rates (2.13, 1.94, 2.08) and
    (2.03, 1.97, 2.01); 12 Picard iterations per level; sum-c drift O(h^2) (supg="full").
    """
    levels = [mms_errors(1, r) for r in range(5)]
    errors = np.array([lev[1] for lev in levels])
    rates = np.log2(errors[:-1] / errors[1:])
    assert errors[-1].max() < 2e-5
    assert np.all(np.abs(rates[-2:] - 2.0) <= 0.15), (errors, rates)
    assert all(lev[2] < 30 for lev in levels)
    drifts = np.array([lev[3] for lev in levels])
    assert drifts[-1] < drifts[0] / 50.0, drifts


def test_mms_p2_rate():
    """P2: L2 rate 3.0 +- 0.2 for every species on the finest halving (h = 0.05 -> 0.025).

    Measured: errors 3.3e-5 ... 1.0e-7 (h = 0.2 ... 0.025), rates 2.4-2.8 on the coarse levels
    (pre-asymptotic at mesh Peclet 10) and (3.05, 3.09, 3.00) on the finest pair.
    """
    errors = np.array([mms_errors(2, r)[1] for r in range(4)])
    rates = np.log2(errors[:-1] / errors[1:])
    assert np.all(np.abs(rates[-1] - 3.0) <= 0.2), (errors, rates)
    assert np.all(rates > 2.3), (errors, rates)
