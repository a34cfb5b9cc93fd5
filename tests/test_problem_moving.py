"""MovingProblem: a draining column on a moving, remeshed mesh (1 and 2 ranks).

Material moves down at V through the rectangle [0, 1] x [0, H(t)], H = H0 - V t: it leaves
through the fixed outlet z = 0 (declared outflow) and the free top moves with it (a material
boundary). The side walls slide, the interior follows the harmonic extension, the mesh is rebuilt
(gmsh, from the recipe {"H": H}) whenever a cell's area falls below 0.75 of its built size, and
two species segregate along z with diffusion. Checked:

* the volume ledger (initial = in domain + outflow + transfer defects + BDF2's two-level account)
  closes to round-off over a run with remeshes, for Euler, Crank–Nicolson and BDF2, with and
  without volume restoration in the transfers;
* a run killed after a checkpoint and resumed equals the uninterrupted run to 1e-10 — with the
  checkpoint written before a remesh (the resumed run remeshes itself) and after one (the resumed
  run rebuilds the remeshed mesh from the recipe in the checkpoint).
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import dataclasses

import gmsh
import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.domain import gmsh_domain
from femseg.forms.transport import TransportTerms
from femseg.motion import Fixed, MeshMotion, Prescribed, Sliding, quality
from femseg.problem import MovingProblem, RemeshPolicy
from femseg.species import PicardOptions, SpeciesSystem
from femseg.timestepping import CheckpointPolicy, StepControl, TimeStepper

H0, V, T_END, DT = 1.0, 0.5, 1.0, 0.05


def _column(recipe, generation: int = 0):
    H = float(recipe["H"])

    def build() -> None:
        occ = gmsh.model.occ
        surface = occ.addRectangle(0.0, 0.0, 0.0, 1.0, H)
        occ.synchronize()
        gmsh.model.addPhysicalGroup(2, [surface], 1, name="column")
        names = {"outlet": lambda x, z: abs(z) < 1e-9, "surface": lambda x, z: abs(z - H) < 1e-9,
                 "wall_left": lambda x, z: abs(x) < 1e-9, "wall_right": lambda x, z: x > 1 - 1e-9}
        for tag, (name, hit) in enumerate(names.items(), start=1):
            curves = [c for _, c in gmsh.model.getEntities(1)
                      if hit(*occ.getCenterOfMass(1, c)[:2])]
            gmsh.model.addPhysicalGroup(1, curves, tag, name=name)
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.125)
        gmsh.model.mesh.generate(2)

    return gmsh_domain(build, comm=MPI.COMM_WORLD, model_name="column", generation=generation)


class Draining:
    """Uniform downward flow, constant shear for the segregation term, constant D."""

    diffusion = "isotropic"

    def __init__(self) -> None:
        self._mesh = None

    def update(self, t: float, domain) -> None:
        if domain.mesh is not self._mesh:
            self._mesh = domain.mesh
            self.velocity = fem.Constant(domain.mesh, np.array([0.0, -V]))
            self.shear_rate = fem.Constant(domain.mesh, 1.0)
            self.normal = ufl.as_vector((0.0, 1.0))
            self.layer_indicator = 1.0
            self.diffusivity = fem.Constant(domain.mesh, 0.02)


def _problem(scheme: str, restore_volume: bool) -> tuple[MovingProblem, dict]:
    kin = Draining()
    motions: dict[int, MeshMotion] = {}

    def build_system(domain, ale):
        terms = TransportTerms(
            velocity=kin.velocity, shear_rate=kin.shear_rate, normal=kin.normal,
            diffusivity=kin.diffusivity, dx=domain.dx(degree=2), ds=domain.ds(degree=2),
            outflow=domain.boundary_ids("outlet"), mesh_velocity=ale.velocity,
            mesh_velocity_prev=ale.velocity_prev if scheme == "bdf2" else None, supg="bulk")
        return SpeciesSystem(fem.functionspace(domain.mesh, ("Lagrange", 1)), terms,
                             segregation=np.array([[0.0, 0.4], [-0.4, 0.0]]), scheme=scheme,
                             dt=fem.Constant(domain.mesh, DT), picard=PicardOptions(tol=1e-11),
                             quadrature_degree=2, split=True)

    def move(domain, t_old: float, t_new: float) -> np.ndarray:
        motion = motions.get(id(domain.mesh))
        if motion is None:
            motion = motions[id(domain.mesh)] = MeshMotion(domain, {
                "surface": Prescribed(), "outlet": Fixed(),
                "wall_left": Sliding((0.0, 0.0), (0.0, 1.0)),
                "wall_right": Sliding((1.0, 0.0), (0.0, 1.0))})
        top = H0 - V * t_new
        return motion.solve({"surface": lambda x: np.vstack([x[0], np.full_like(x[1], top)])})

    def recipe(domain, t: float) -> dict:
        return {"H": H0 - V * t}

    policy = RemeshPolicy(needed=lambda d: quality(d)["min_area_ratio"] < 0.75, recipe=recipe,
                          build=_column, restore_volume=restore_volume)
    problem = MovingProblem(_column({"H": H0}), kinematics=kin, build_system=build_system,
                            move=move, flux_groups={"outlet": ("outlet",)}, remesh=policy,
                            recipe={"H": H0})
    system = problem.system
    system.set_state(system.interpolate_state(lambda x: np.vstack([
        0.5 + 0.3 * np.cos(np.pi * x[0]) * np.sin(np.pi * x[1]),
        0.5 - 0.3 * np.cos(np.pi * x[0]) * np.sin(np.pi * x[1])])))
    problem.start_ledger()
    return problem, motions


@pytest.mark.parametrize(("scheme", "restore_volume"),
                         [("euler", False), ("cn", True), ("bdf2", False), ("bdf2", True)])
def test_ledger_closes_across_remeshes(scheme, restore_volume):
    problem, _ = _problem(scheme, restore_volume)
    errors = []
    TimeStepper(problem, StepControl(scheme=scheme, dt=DT)).run(
        T_END, on_step=lambda s: errors.append(float(problem.budget_error().max())))
    ledger = problem.ledger
    assert len(ledger.remeshes) >= 1 and problem.domain.generation == len(ledger.remeshes)
    assert max(errors) < 1e-12, max(errors)
    discharged = ledger.outflow["outlet"].sum() / ledger.initial.sum()
    assert discharged == pytest.approx(V * T_END / H0, rel=1e-10)  # u.n = -V on the outlet
    defect = np.abs(ledger.transfer_defect).max() / ledger.initial.max()
    if restore_volume:
        assert defect < 1e-12
    else:
        assert 1e-9 < defect < 1e-2  # booked, not hidden: interpolation does change volumes


def test_an_undershoot_clipped_by_the_volume_restoration_is_still_reported():
    """The restoring transfer clips c < 0 (its fit is multiplicative): the field just before the
    transfer is recorded, so a scene's bounds check sees what the step left (before the fix the
    hopper's check read only the clipped field)."""
    problem, _ = _problem("euler", True)
    problem.remesh_policy = dataclasses.replace(problem.remesh_policy, needed=lambda d: True)
    C = problem.system.C_old.copy()  # a region of c < 0 that one step does not remove
    C[:, 0] = np.where(C[:, 0] < 0.4, C[:, 0] - 0.22, C[:, 0])
    C[:, 1] = 1.0 - C[:, 0]
    problem.system.set_state(C)
    problem.start_ledger()
    TimeStepper(problem, StepControl(scheme="euler", dt=DT)).run(DT)
    lo_before, _, drift_before = problem.take_pre_transfer_bounds()
    lo_after, _ = problem.system.bounds(problem.system.C_old)
    assert lo_before < -0.005 and lo_after >= 0.0, (lo_before, lo_after)  # reported, clipped
    assert problem.ledger.remeshes[0]["c_range_before"][0] == pytest.approx(lo_before)
    assert drift_before < 1e-9 and problem.ledger.remeshes[0]["sum_drift_before"] == drift_before
    assert problem.take_pre_transfer_bounds() is None  # taken once


class _Kill(Exception):
    pass


def _stepper(problem, directory, every: int = 3) -> TimeStepper:
    policy = CheckpointPolicy(directory=directory, every=every, keep=50, config_hash="column")
    return TimeStepper(problem, StepControl(scheme="cn", dt=DT), checkpoint=policy)


def _kill_after(n: int):
    def on_step(stepper: TimeStepper) -> None:
        if stepper.counters["steps"] == n:
            raise _Kill

    return on_step


@pytest.mark.parametrize("kill_at", [6, 12])
def test_resume_across_a_remesh_equals_the_uninterrupted_run(kill_at, mpi_tmp_path):
    reference, _ = _problem("cn", True)
    _stepper(reference, mpi_tmp_path / "ref").run(T_END)
    remesh_times = [r["t"] for r in reference.ledger.remeshes]
    t_kill = kill_at * DT
    assert any(t > t_kill for t in remesh_times)  # a remesh between the checkpoint and the end
    if kill_at == 12:
        assert any(t <= t_kill - 2 * DT for t in remesh_times)  # checkpointed on a remeshed mesh

    interrupted, _ = _problem("cn", True)
    with pytest.raises(_Kill):
        _stepper(interrupted, mpi_tmp_path / "run").run(T_END, on_step=_kill_after(kill_at))
    resumed, _ = _problem("cn", True)
    stats = _stepper(resumed, mpi_tmp_path / "run").run(T_END, resume=True)
    assert stats["resumed_from"] is not None
    assert resumed.domain.generation == reference.domain.generation
    diff = np.abs(resumed.system.C_old - reference.system.C_old).max(initial=0.0)
    dx = np.abs(resumed.domain.mesh.geometry.x - reference.domain.mesh.geometry.x).max(initial=0.0)
    comm = MPI.COMM_WORLD
    assert comm.allreduce(float(diff), op=MPI.MAX) < 1e-10
    assert comm.allreduce(float(dx), op=MPI.MAX) < 1e-12
    assert np.allclose(resumed.ledger.outflow["outlet"], reference.ledger.outflow["outlet"],
                       rtol=1e-12, atol=0.0)
