"""The hopper's flux correction (``numerics.limiter = "fct"``, femseg.flux_correction.SpeciesFct):
bounds of eq. (5.1)'s concentrations, per-species budgets, the field of a bad value."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import io
import json

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

import femseg.flux_correction as fc
from femseg.errors import FemsegError, RunFailed
from femseg.forms.transport import TransportTerms
from femseg.output import OutputDir, atomic_write_bytes
from femseg.scenes import hopper
from femseg.species import SpeciesSystem
from test_discharge_scene import mini


def _sharp_state(path, z0_mm: float) -> None:
    """A state file: only the large species above z0, only the small one below (a step)."""
    comm = MPI.COMM_WORLD
    x, z = np.meshgrid(np.linspace(-1.0, 121.0, 123), np.linspace(-1.0, 201.0, 405))
    large = (z.ravel() > z0_mm).astype(float)
    if comm.rank == 0:
        buffer = io.BytesIO()
        np.savez(buffer, x_mm=x.ravel(), z_mm=z.ravel(), C=np.column_stack([large, 1 - large]))
        atomic_write_bytes(path, buffer.getvalue())
    comm.barrier()


def _run(config, out_path) -> dict:
    """The summary of a run, failed or not (a failed run keeps its summary)."""
    out = OutputDir.create(out_path, comm=MPI.COMM_WORLD)
    try:
        hopper.run(config, out, comm=MPI.COMM_WORLD, quiet=True)
    except RunFailed:
        pass
    return json.loads((out_path / "summary.json").read_text())


def test_sharp_state_leaves_the_bounds_without_the_limiter_not_with_it(mpi_tmp_path):
    """A step between the species at z = 100 mm, 0.3 s of discharge (closure "eliminate": sum c
    exact): the SUPG step over- and undershoots by 0.17, the limited one stays in [0, 1] to
    round-off and the solver's tolerance; both close the per-species budgets."""
    path = mpi_tmp_path / "sharp.npz"
    _sharp_state(path, 100.0)
    runs = {}
    for limiter in ("none", "fct"):
        config = mini(initial={"state": "file", "file": str(path)},
                      numerics={"limiter": limiter, "closure": "eliminate", "scheme": "euler"},
                      run={"t_end": 0.3, "times": [0.0]})
        runs[limiter] = _run(config, mpi_tmp_path / limiter)
    none, fct = runs["none"]["concentration"], runs["fct"]["concentration"]
    assert none["min"] < -0.05 and none["max"] > 1.05
    assert runs["none"]["status"] == "failed"
    assert fct["min"] > -1e-6 and fct["max"] < 1.0 + 1e-6
    assert runs["fct"]["status"] == "complete"
    for s in runs.values():
        assert s["budget"]["worst"] < 1e-6
        assert s["sum_drift"] < 1e-12


def test_limited_discharge_budgets_close_bounds_hold(mpi_tmp_path):
    """A limited discharge of the mixed start: each species keeps its volume exactly
    (antisymmetric fluxes), the run's own checks of bounds, sum c and budgets pass."""
    s = _run(mini(numerics={"limiter": "fct", "closure": "eliminate", "scheme": "euler"},
                  run={"t_end": 1.0, "times": [0.0]}), mpi_tmp_path / "mixed")
    assert s["status"] == "complete"
    assert s["budget"]["worst"] < 1e-6
    assert 0.0 <= s["concentration"]["min"] and s["concentration"]["max"] <= 1.0
    initial, left = np.asarray(s["budget"]["initial"]), np.asarray(s["budget"]["in_hopper"])
    assert np.all(left < initial)  # material did leave: the budget is not a trivial one


@pytest.mark.parametrize("numerics", [{"scheme": "euler"}, {"closure": "eliminate"}],
                         ids=["closure-all", "crank-nicolson"])
def test_limiter_without_its_closure_and_scheme_is_refused(numerics, mpi_tmp_path):
    """closure "all": species limited one by one do not keep sum c (fig. 5.10: drift 0.029);
    Crank-Nicolson: the old-level outflow at the outlet exceeds m_i/dt (predictor -1.29).
    Refused before the run, naming the field and what it needs; so is the discharge built
    directly."""
    out = OutputDir.create(mpi_tmp_path / "bad", comm=MPI.COMM_WORLD)
    with pytest.raises(FemsegError, match="^numerics[.]limiter.*eliminate.*euler"):
        hopper.run(mini(numerics={"limiter": "fct", **numerics}), out, comm=MPI.COMM_WORLD,
                   quiet=True)
    with pytest.raises(FemsegError, match="^numerics[.]limiter"):
        hopper.check_limiter("fct", closure=numerics.get("closure", "all"),
                             scheme=numerics.get("scheme", "cn"))


def test_limited_step_is_nearer_the_high_order_one_than_upwinding(mpi_tmp_path, monkeypatch):
    """The sharp state after 0.3 s: the limited mean-size profiles across the width (heights 20
    and 40 mm) stay nearer the SUPG ones than the low-order (alpha = 0: pure discrete upwinding)
    ones do. Measured max differences to SUPG, limited against low order: 4.0e-5 / 1.5e-4 and
    6.9e-4 / 1.6e-3 mm. (From the mixed start the two agree to 1e-3 relative: the predictor is
    locally uniform there, so the limiter allows no correction; README, Known limitations.)"""
    path = mpi_tmp_path / "sharp.npz"
    _sharp_state(path, 100.0)

    def profiles(limiter: str, name: str) -> dict[str, np.ndarray]:
        config = mini(initial={"state": "file", "file": str(path)},
                      numerics={"limiter": limiter, "closure": "eliminate", "scheme": "euler"},
                      run={"t_end": 0.3, "times": [0.0, 0.3]},
                      outputs={"fields": False, "figures": False, "profiles": True})
        _run(config, mpi_tmp_path / name)
        data = np.genfromtxt(mpi_tmp_path / name / "profiles" / "width_t0.3.csv",
                             delimiter=",", names=True)
        return {h: data[f"abar_{h}"] for h in ("20", "40")}

    supg, fct = profiles("none", "none"), profiles("fct", "fct")
    monkeypatch.setattr(fc, "zalesak", lambda f, *args, **kwargs: np.zeros_like(f))
    low = profiles("fct", "low")
    for h in ("20", "40"):
        ok = np.isfinite(supg[h]) & np.isfinite(fct[h]) & np.isfinite(low[h])
        d_fct = np.abs(fct[h] - supg[h])[ok].max()
        d_low = np.abs(low[h] - supg[h])[ok].max()
        assert d_low > 1e-5 and d_fct < 0.6 * d_low, (h, d_fct, d_low)


def test_bad_limiter_names_the_field(mpi_tmp_path):
    out = OutputDir.create(mpi_tmp_path / "bad", comm=MPI.COMM_WORLD)
    with pytest.raises(FemsegError, match="^numerics[.]limiter"):
        hopper.run(mini(numerics={"limiter": "foo"}), out, comm=MPI.COMM_WORLD, quiet=True)


@pytest.mark.parametrize(("limiter", "split"), [("foo", True), ("fct", False)])
def test_species_system_refuses_a_limiter_it_cannot_apply(limiter, split):
    """The correction reads the split step's right-hand sides: without split assembly (or with
    an unknown name) the system refuses it, naming the field."""
    msh = dmesh.create_unit_square(MPI.COMM_WORLD, 4, 4)
    V = fem.functionspace(msh, ("Lagrange", 1))
    terms = TransportTerms(velocity=ufl.as_vector((1.0, 0.0)), shear_rate=1.0,
                           normal=ufl.as_vector((0.0, 1.0)), diffusivity=fem.Constant(msh, 0.01),
                           dx=ufl.dx(msh), ds=ufl.ds(msh), supg="off")
    with pytest.raises(FemsegError, match="^numerics[.]limiter"):
        SpeciesSystem(V, terms, segregation=np.array([[0.0, 1.0], [-1.0, 0.0]]), scheme="euler",
                      dt=fem.Constant(msh, 0.1), split=split, limiter=limiter)
