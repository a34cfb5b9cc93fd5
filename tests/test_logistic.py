"""Fully developed bidisperse columns: the analytic logistic profiles (eqs. 2.15, 3.7).

In a fully developed layer (no streamwise variation: eq. 2.14 reduces to eq. 2.15, or eq. 3.4
to eq. 3.7 for a discrete mixture) with a linear velocity profile, i.e. a uniform shear rate
gamma = du/dz (the streamwise velocity itself drops out), and S = [[0, -1], [1, 0]]
(species 0 small), the percolation velocity of the small species is
w_p,s = gamma S_sl c_l = -gamma (1 - c_s) (eq. 3.6) and its steady equation

    d/dz (w_p,s c_s - D dc_s/dz) = 0,  with zero total flux at z = 0 and 1,

integrates once (the flux is zero at both ends) to -gamma c_s (1 - c_s) = D dc_s/dz, the logistic
ODE c_s' = -lambda c_s (1 - c_s) with lambda = gamma / D (= Pe for gamma = 1, D = 1/Pe), solved by

    c_s(z) = 1 / (1 + A e^{lambda z}).

The steady problem fixes A only through the mass, which backward Euler conserves exactly, so
int_0^1 c_s dz = cbar (the initial, uniform concentration). With
int_0^1 c_s dz = 1 - ln((1 + A e^lambda) / (1 + A)) / lambda this gives

    A = (e^{lambda (1 - cbar)} - 1) / (e^lambda - e^{lambda (1 - cbar)}).

The steady state is reached by backward Euler with a geometrically growing step.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI

from scipy.integrate import quad
from scipy.optimize import brentq

from femseg.forms.transport import TransportTerms
from femseg.kinematics.chute import make_chute_profile
from femseg.scenes.layer import LayerKinematics, march_layer
from femseg.species import PicardOptions, SpeciesSystem

PECLET = 10.0
CBAR = 0.5
# Block-Jacobi/LU GMRES: exact in serial, a few iterations on 2 ranks (MUMPS is slow at this size).
SOLVER = {"ksp_type": "gmres", "pc_type": "bjacobi", "sub_pc_type": "lu", "ksp_rtol": 1e-14,
          "ksp_atol": 1e-16}


def logistic_A(lam: float, cbar: float) -> float:
    """Constant A of the logistic profile with mean concentration cbar."""
    return (np.exp(lam * (1 - cbar)) - 1) / (np.exp(lam) - np.exp(lam * (1 - cbar)))


def solve_column(n_cells: int, *, peclet: float = PECLET, cbar: float = CBAR):
    """Time-march the column to steady state; return (system, mesh)."""
    msh = mesh.create_interval(MPI.COMM_WORLD, n_cells, [0.0, 1.0])
    V = fem.functionspace(msh, ("Lagrange", 1))
    streamwise = fem.Function(V)  # the linear profile u(z) = z; its shear rate du/dz = 1
    streamwise.interpolate(lambda x: x[0])
    terms = TransportTerms(
        velocity=ufl.as_vector([0.0]), shear_rate=streamwise.dx(0), normal=ufl.as_vector([1.0]),
        diffusivity=fem.Constant(msh, 1.0 / peclet), dx=ufl.dx(domain=msh),
        ds=ufl.ds(domain=msh), supg="bulk",
    )
    dt = fem.Constant(msh, 0.05)
    system = SpeciesSystem(
        V, terms, segregation=np.array([[0.0, -1.0], [1.0, 0.0]]), scheme="euler", dt=dt,
        picard=PicardOptions(tol=1e-12, max_iterations=200), prefix="logistic",
        petsc_options=SOLVER,
    )
    C0 = np.empty((system.n_local, 2))
    C0[:, 0], C0[:, 1] = cbar, 1.0 - cbar
    system.set_state(C0)
    for _ in range(400):
        system.solve()
        change = msh.comm.allreduce(np.abs(system.C - system.C_old).max(initial=0.0), op=MPI.MAX)
        system.advance()
        dt.value = min(1.5 * dt.value, 50.0)
        if change < 1e-11:
            break
    else:
        pytest.fail("column did not reach a steady state")
    return system, msh


def l2_error(system: SpeciesSystem, msh, *, peclet: float = PECLET, cbar: float = CBAR) -> float:
    """L2 error of the small species against the logistic profile."""
    lam = peclet
    z = ufl.SpatialCoordinate(msh)[0]
    exact = 1.0 / (1.0 + logistic_A(lam, cbar) * ufl.exp(lam * z))
    c_s = system.species_function(0)
    form = fem.form((c_s - exact) ** 2 * ufl.dx(metadata={"quadrature_degree": 8}))
    return np.sqrt(msh.comm.allreduce(fem.assemble_scalar(form), op=MPI.SUM))


def test_logistic_constant_matches_mass():
    """A from the mass constraint reproduces int c_s dz = cbar (quadrature check of the algebra)."""
    lam, cbar = 7.0, 0.3
    z = np.linspace(0.0, 1.0, 200001)
    c = 1.0 / (1.0 + logistic_A(lam, cbar) * np.exp(lam * z))
    assert np.trapezoid(c, z) == pytest.approx(cbar, abs=1e-9)


def test_logistic_profile_and_rate():
    """L2 error <= 1e-4 at 100 cells; observed P1 rate in [1.85, 2.15]; mass and sum c kept."""
    cells = [25, 50, 100]
    errors = []
    for n in cells:
        system, msh = solve_column(n)
        errors.append(l2_error(system, msh))
        mass = msh.comm.allreduce(
            fem.assemble_scalar(fem.form(system.species_function(0) * ufl.dx)), op=MPI.SUM)
        assert mass == pytest.approx(CBAR, abs=1e-10)
        assert system.sum_drift() < 1e-8
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] <= 1e-4
    assert np.all((rates >= 1.85) & (rates <= 2.15)), (errors, rates)


# -- fully developed chute flow, any profile: logistic in u~ (derived in the docstring below) -----

def logistic_in_u_shift(profile, peclet: float, cbar: float) -> float:
    """``ln A`` of ``c_s = 1/(1 + A e^(Pe u~))`` carrying the inlet's streamwise flux.

    Fully developed (d/dx~ = 0) bidisperse chute flow, species 0 small (kappa_sl = -1):
    eq. (2.14) integrates once with zero total flux at the walls (eq. 2.15) to
    ``-gamma~ c_s (1 - c_s) = (1/Pe) dc_s/dz~``. With ``gamma~ = du~/dz~`` this is
    ``dc_s/du~ = -Pe c_s (1 - c_s)``: the logistic profile in ``u~`` (not in z~) for *every*
    velocity profile, ``c_s = 1/(1 + A e^(Pe u~))``. The march conserves the streamwise flux of
    each species, so A follows from ``int_0^1 u~ c_s dz~ = cbar int_0^1 u~ dz~ = cbar/2``.
    """
    def flux(log_a: float) -> float:
        return quad(lambda z: profile.streamwise(z) / (1.0 + np.exp(log_a + peclet
                                                                    * profile.streamwise(z))),
                    0.0, 1.0, limit=200)[0] - 0.5 * cbar
    return brentq(flux, -80.0, 80.0)


@pytest.mark.parametrize("name, params", [("linear", {}), ("bagnold", {"beta": 1.37}),
                                          ("exponential", {"slip": 0.1})])
def test_fully_developed_march_is_logistic_in_u_at_second_order(name, params):
    """The march converges to the logistic-in-u~ profile at rate 2 in the max norm, free-surface
    node included (Pe = 10, cbar = 1/2, 25/50/100 cells, x~ = 20, tol 1e-8).

    The shear rate in the forms is the derivative of the interpolated velocity, so each cell
    carries the exact integral of du~/dz~; with the relaxed Bagnold profile's nodal
    (1 - z~)^0.37 the last cell carried only beta/2 of it and the surface node converged at
    rate 1.3 (issue 13). Measured: max errors 5.99e-4, 1.48e-4, 3.70e-5 (Bagnold), surface node
    3.79e-4, 9.65e-5, 2.44e-5.
    """
    profile = make_chute_profile(name, **params)
    log_a = logistic_in_u_shift(profile, PECLET, CBAR)
    errors, surface = [], []
    for n in (25, 50, 100):
        sol = march_layer(LayerKinematics(u=profile.streamwise),
                          segregation=np.array([[0.0, -1.0], [1.0, 0.0]]), peclet=PECLET,
                          inlet=lambda z: np.full((2, np.size(z)), CBAR), n_cells=n,
                          x_range=(0.0, 20.0), stations=[20.0], tol=1e-8)
        exact = 1.0 / (1.0 + np.exp(log_a + PECLET * profile.streamwise(sol.z)))
        error = np.abs(sol.c[-1][:, 0] - exact)
        errors.append(error.max())
        surface.append(error[-1])
        assert sol.sum_drift < 1e-11 and np.all(sol.conservation_error < 1e-11)
    for e in (errors, surface):
        rates = np.log2(np.array(e[:-1]) / np.array(e[1:]))
        assert np.all((rates > 1.9) & (rates < 2.1)), (e, rates)
    assert errors[-1] < 2.5e-4
