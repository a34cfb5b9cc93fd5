"""Problems driven by the transient driver: time-dependent kinematics and exact switch times.

A diffusivity that jumps at t_s (the switching model of ch. 4 changes its kinematics that way)
on the 1-D column c = 1/2 + a cos(pi x) e^{-lambda(t)}, lambda = pi^2 int D dt: Crank–Nicolson
stays second order only if the step lands on t_s (``stops``); with the switch inside a step the
error is first order. The provider also records the times it is evaluated at (the step midpoint).
Measured (serial): with stops 1.47e-7, 3.71e-8, 9.40e-9 at dt = 0.02, 0.01, 0.005 (rate 2.0);
without 3.2e-4, 3.2e-4, 2.2e-4 (no regular convergence: it depends on where t_s falls).
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.domain import interval_domain
from femseg.forms.transport import TransportTerms
from femseg.problem import FixedProblem, assembly_time
from femseg.species import PicardOptions, SpeciesSystem
from femseg.timestepping import StepControl, TimeStepper

D1, D2, T_SWITCH, T_END, AMPLITUDE = 0.05, 0.01, 0.137, 0.4, 0.3


class SwitchedDiffusion:
    """Kinematics provider: no flow, D = D1 before T_SWITCH and D2 after (records its calls)."""

    diffusion = "isotropic"

    def __init__(self, domain) -> None:
        msh = domain.mesh
        self.velocity = ufl.as_vector([0.0])
        self.shear_rate = 0.0
        self.normal = ufl.as_vector([1.0])
        self.layer_indicator = 1.0
        self.diffusivity = fem.Constant(msh, D1)
        self.times: list[float] = []

    def update(self, t: float, domain) -> None:
        self.times.append(t)
        self.diffusivity.value = D1 if t < T_SWITCH else D2


def _run(dt: float, *, stops: bool) -> tuple[float, SwitchedDiffusion, list[float]]:
    domain = interval_domain(MPI.COMM_WORLD, 64, [0.0, 1.0])
    kin = SwitchedDiffusion(domain)
    terms = TransportTerms(velocity=kin.velocity, shear_rate=kin.shear_rate, normal=kin.normal,
                           diffusivity=kin.diffusivity, dx=domain.dx(degree=2),
                           ds=domain.ds(degree=2), supg="off")
    system = SpeciesSystem(fem.functionspace(domain.mesh, ("Lagrange", 1)), terms,
                           segregation=np.zeros((2, 2)), scheme="cn",
                           dt=fem.Constant(domain.mesh, dt), picard=PicardOptions(tol=1e-12),
                           quadrature_degree=2)
    wave = lambda x: AMPLITUDE * np.cos(np.pi * x[0])  # noqa: E731
    system.set_state(system.interpolate_state(lambda x: np.vstack([0.5 + wave(x), 0.5 - wave(x)])))
    ends: list[float] = []
    stepper = TimeStepper(FixedProblem(system, kinematics=kin, domain=domain),
                          StepControl(scheme="cn", dt=dt))
    stepper.run(T_END, stops=[T_SWITCH] if stops else (), on_step=lambda s: ends.append(s.t))
    x = system.V.tabulate_dof_coordinates()[: system.n_owned, 0]
    # the P1 spatial error of the decay rate is removed by comparing with the semi-discrete
    # rate: on a uniform P1 mesh the cos mode decays with pi_h^2 = (6/h^2)(1 - cos pi h)/(2 + cos pi h)
    h = 1.0 / 64
    lam_h = 6.0 / h**2 * (1.0 - math.cos(np.pi * h)) / (2.0 + math.cos(np.pi * h))
    decay = math.exp(-lam_h * (D1 * T_SWITCH + D2 * (T_END - T_SWITCH)))
    exact = 0.5 + AMPLITUDE * np.cos(np.pi * x) * decay
    err = np.abs(system.C_old[: system.n_owned, 0] - exact).max(initial=0.0)
    return MPI.COMM_WORLD.allreduce(float(err), op=MPI.MAX), kin, ends


def test_stops_are_hit_and_kinematics_see_the_step_midpoint():
    _, kin, ends = _run(0.02, stops=True)
    assert any(abs(t - T_SWITCH) < 1e-12 for t in ends)
    assert ends[-1] == pytest.approx(T_END, abs=1e-12)
    starts = [0.0, *ends[:-1]]
    midpoints = [assembly_time(a, b - a, "cn") for a, b in zip(starts, ends, strict=True)]
    assert kin.times == pytest.approx(midpoints, abs=1e-12)


def test_switch_times_keep_crank_nicolson_second_order():
    with_stops = [_run(dt, stops=True)[0] for dt in (0.02, 0.01)]
    without = [_run(dt, stops=False)[0] for dt in (0.02, 0.01)]
    rate_with = math.log2(with_stops[0] / with_stops[1])
    rate_without = math.log2(without[0] / without[1])
    assert rate_with > 1.8, with_stops
    assert without[1] > 5.0 * with_stops[1], (without, with_stops)
    assert rate_without < 1.5, without
