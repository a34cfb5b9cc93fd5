"""Generic transient driver: adaptive accuracy, output times, checkpoint/resume (1 and 2 ranks).

The test problem is transient bidisperse segregation with diffusion on a 1-D column
(eq. 2.6 with u = 0): small, smooth and cheap, so the temporal error dominates.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI

from femseg.checkpoint import DofKeys, load_checkpoint, save_checkpoint
from femseg.errors import FemsegError
from femseg.forms.transport import TransportTerms
from femseg.problem import FixedProblem
from femseg.species import PicardOptions, SpeciesSystem
from femseg.timestepping import CheckpointPolicy, StepControl, TimeStepper

T_END = 0.4
# GMRES + block-Jacobi/ILU: cheaper than MUMPS for a tiny tridiagonal system on 2 ranks.
_ITERATIVE = {"ksp_type": "gmres", "ksp_rtol": 1e-13, "ksp_atol": 1e-15, "pc_type": "bjacobi",
              "sub_pc_type": "ilu"}


def _column(scheme: str, *, n_cells: int = 40, comm=MPI.COMM_WORLD) -> SpeciesSystem:
    msh = mesh.create_interval(comm, n_cells, [0.0, 1.0])
    V = fem.functionspace(msh, ("Lagrange", 1))
    terms = TransportTerms(
        velocity=ufl.as_vector([0.0]), shear_rate=1.0, normal=ufl.as_vector([1.0]),
        diffusivity=fem.Constant(msh, 0.05), dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh),
        supg="off",
    )
    S = np.array([[0.0, 1.0], [-1.0, 0.0]])
    system = SpeciesSystem(V, terms, segregation=S, scheme=scheme, dt=fem.Constant(msh, 0.01),
                           picard=PicardOptions(tol=1e-10), quadrature_degree=2,
                           petsc_options=_ITERATIVE)
    system.set_state(system.interpolate_state(
        lambda x: np.vstack([0.5 + 0.3 * np.cos(np.pi * x[0]), 0.5 - 0.3 * np.cos(np.pi * x[0])])
    ))
    return system


def _max_diff(system: SpeciesSystem, A: np.ndarray, B: np.ndarray) -> float:
    local = np.abs(A[: system.n_owned] - B[: system.n_owned]).max(initial=0.0)
    return system.comm.allreduce(float(local), op=MPI.MAX)


@pytest.fixture(scope="module")
def reference() -> np.ndarray:
    """Fine fixed-step Crank–Nicolson solution at T_END (temporal error ~1e-8)."""
    system = _column("cn")
    TimeStepper(system, StepControl(scheme="cn", dt=T_END / 400)).run(T_END)
    return system.C_old.copy()


@pytest.mark.parametrize(("scheme", "tol"), [("euler", 1e-2), ("cn", 1e-3), ("cn", 1e-4)])
def test_adaptive_meets_tolerance(reference, scheme, tol):
    system = _column(scheme)
    stats = TimeStepper(system, StepControl(scheme=scheme, dt=0.05, adaptive=True, tol=tol)).run(
        T_END
    )
    error = _max_diff(system, system.C_old, reference)
    assert error <= tol
    assert error >= 1e-3 * tol  # the controller does not waste steps by orders of magnitude
    assert stats["t"] == T_END
    assert stats["dt_used_max"] > stats["dt_used_min"]  # the step adapts to the transient


def test_tighter_tolerance_takes_more_steps():
    steps = []
    for tol in (1e-2, 1e-4):
        system = _column("cn")
        steps.append(
            TimeStepper(system, StepControl(dt=0.05, adaptive=True, tol=tol)).run(T_END)["steps"]
        )
    # CN: steps ~ tol^(-1/2), so a factor 100 in tol gives about 10x the steps.
    assert 4.0 < steps[1] / steps[0] < 25.0


@pytest.mark.parametrize("scheme", ["euler", "cn", "bdf2"])
def test_fixed_step_conserves_mass_and_sum(scheme):
    system = _column(scheme)
    V = system.V
    c = fem.Function(V)
    form = fem.form(c * ufl.dx)

    def masses(C):
        out = []
        for i in range(2):
            c.x.array[:] = C[:, i]
            out.append(V.mesh.comm.allreduce(fem.assemble_scalar(form), op=MPI.SUM))
        return np.array(out)

    m0 = masses(system.C_old)
    TimeStepper(system, StepControl(scheme=scheme, dt=0.02)).run(T_END)
    assert np.abs(masses(system.C_old) - m0).max() < 1e-12
    assert system.sum_drift() < 1e-10


def test_outputs_hit_exactly_and_stop_early():
    system = _column("cn")
    seen = []

    def on_output(k, t, stepper):
        seen.append((k, t, stepper.t))
        return k == 2

    stats = TimeStepper(system, StepControl(dt=0.03)).run(
        T_END, outputs=[0.0, 0.05, 0.1, 0.3], on_output=on_output
    )
    assert [s[0] for s in seen] == [0, 1, 2]
    assert all(t == t_now for _, t, t_now in seen)
    assert stats["stopped_early"] and stats["t"] == 0.1


class _Kill(Exception):
    pass


@pytest.mark.parametrize(
    "control",
    [StepControl(scheme="cn", dt=0.01), StepControl(scheme="bdf2", dt=0.01),
     StepControl(scheme="cn", dt=0.02, adaptive=True, tol=1e-4)],
    ids=["cn", "bdf2", "adaptive"],
)
def test_resume_reproduces_uninterrupted_run(mpi_tmp_path, control):
    outputs = [0.0, 0.1, 0.25]
    straight = _column(control.scheme)
    log_straight = []
    TimeStepper(straight, control).run(
        T_END, outputs=outputs, on_output=lambda k, t, s: log_straight.append(t)
    )

    def make(directory):
        system = _column(control.scheme)
        state = {"count": np.zeros(1)}
        stepper = TimeStepper(
            system, control,
            checkpoint=CheckpointPolicy(directory=directory, every=3, config_hash="abc"),
            state_getter=lambda: ({"w": system.C_old[:, :1] * 2.0}, {"count": state["count"][0]}),
            state_setter=lambda arrays, meta: state.update(count=np.array([meta["count"]])),
        )
        return system, stepper, state

    system, stepper, state = make(mpi_tmp_path)

    def kill(s):
        if s.counters["steps"] == 7:
            raise _Kill

    def count(k, t, s):
        state["count"] += 1

    with pytest.raises(_Kill):
        stepper.run(T_END, outputs=outputs, on_step=kill, on_output=count)
    assert state["count"][0] >= 1
    system, stepper, state = make(mpi_tmp_path)
    log_resumed = []
    stats = stepper.run(T_END, outputs=outputs, resume=True,
                        on_output=lambda k, t, s: log_resumed.append(t))
    assert stats["resumed_from"].endswith("step_00000006.npz")
    assert state["count"][0] >= 1  # the scene's extra state came back
    assert _max_diff(system, system.C_old, straight.C_old) < 1e-10
    # outputs after the checkpoint are produced by the resumed run, none twice
    assert log_resumed and log_resumed == log_straight[len(log_straight) - len(log_resumed):]


def test_resume_refuses_another_configuration(mpi_tmp_path):
    system = _column("cn")
    policy = CheckpointPolicy(directory=mpi_tmp_path, every=2, config_hash="one")
    TimeStepper(system, StepControl(dt=0.1), checkpoint=policy).run(0.2)
    other = CheckpointPolicy(directory=mpi_tmp_path, every=2, config_hash="two")
    with pytest.raises(FemsegError, match="different configuration"):
        TimeStepper(_column("cn"), StepControl(dt=0.1), checkpoint=other).run(0.4, resume=True)


def test_checkpoint_is_partition_independent(mpi_tmp_path):
    """Written on all ranks, read back on a serial copy of the mesh on every rank."""
    world = MPI.COMM_WORLD
    system = _column("cn", n_cells=17, comm=world)
    values = np.sin(3.0 * system.V.tabulate_dof_coordinates()[:, :1])
    path = save_checkpoint(mpi_tmp_path / "c.npz", DofKeys(system.V), {"v": values}, {"a": 1})
    serial = _column("cn", n_cells=17, comm=MPI.COMM_SELF)
    arrays, meta = load_checkpoint(path, DofKeys(serial.V))
    expected = np.sin(3.0 * serial.V.tabulate_dof_coordinates()[:, :1])
    assert meta == {"a": 1}
    assert np.abs(arrays["v"] - expected).max() == 0.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"dt": -1.0}, "dt"), ({"scheme": "rk4"}, "scheme"),
     ({"scheme": "bdf2", "adaptive": True}, "scheme"), ({"tol": 0.0}, "tol"),
     ({"norm": "l1"}, "norm")],
)
def test_bad_step_control_names_the_field(kwargs, field):
    with pytest.raises(FemsegError) as info:
        StepControl(**kwargs)
    assert info.value.field == field


class _Planned(FixedProblem):
    """A fixed problem that takes backward Euler after t = 0.1 and one step from 0.2 to 0.3."""

    def __init__(self, system: SpeciesSystem) -> None:
        super().__init__(system)
        self.taken: list[tuple[float, float, str]] = []

    def step_scheme(self, t: float, h: float, scheme: str) -> str:
        return "euler" if t >= 0.1 - 1e-12 else scheme

    def step_length(self, t: float, h: float, t_stop: float) -> float:
        return t_stop - t if abs(t - 0.2) < 1e-12 else h

    def prepare(self, t: float, h: float, scheme: str) -> None:
        self.taken.append((t, h, scheme))
        super().prepare(t, h, scheme)


def test_a_problem_chooses_scheme_and_length_of_its_steps():
    """The hooks the hopper's wall-kink window uses: the stepper takes the scheme and the step
    the problem asks for (one step 0.2 -> 0.3 at dt = 0.025), and refuses them adaptively."""
    problem = _Planned(_column("cn"))
    TimeStepper(problem, StepControl(scheme="cn", dt=0.025)).run(0.4, stops=[0.2, 0.3])
    assert [(round(t, 9), round(h, 9)) for t, h, _ in problem.taken if 0.2 <= t < 0.3] == \
        [(0.2, 0.1)]
    assert {s for t, _, s in problem.taken if t < 0.1 - 1e-12} == {"cn"}
    assert {s for t, _, s in problem.taken if t >= 0.1 - 1e-12} == {"euler"}
    with pytest.raises(FemsegError, match="^numerics.adaptive"):
        TimeStepper(_Planned(_column("cn")), StepControl(dt=0.025, adaptive=True, tol=1e-4))
