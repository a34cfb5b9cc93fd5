"""Bad inputs and failed solves in the species core raise FemsegError naming the field."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI

from femseg.errors import FemsegError
from femseg.forms.transport import TransportTerms
from femseg.marching import MarchControl, march
from femseg.species import PicardOptions, SpeciesSystem

S2 = np.array([[0.0, -1.0], [1.0, 0.0]])


def column_terms(msh, **overrides) -> TransportTerms:
    """A bidisperse segregating column (1-D) or square (2-D) without flow."""
    gdim = msh.geometry.dim
    options = dict(
        velocity=ufl.as_vector([0.0] * gdim), shear_rate=1.0,
        normal=ufl.as_vector([0.0] * (gdim - 1) + [1.0]), diffusivity=fem.Constant(msh, 0.05),
        dx=ufl.dx(domain=msh), ds=ufl.ds(domain=msh),
    )
    options.update(overrides)
    return TransportTerms(**options)


def column_system(*, dim: int = 1, terms: dict | None = None, **kwargs) -> SpeciesSystem:
    """A backward-Euler system on a 1-D column or the unit square, initially mixed 50/50."""
    if dim == 1:
        msh = mesh.create_interval(MPI.COMM_WORLD, 20, [0.0, 1.0])
    else:
        msh = mesh.create_unit_square(MPI.COMM_WORLD, 8, 8)
    V = fem.functionspace(msh, ("Lagrange", 1))
    options = dict(segregation=S2, scheme="euler", dt=fem.Constant(msh, 0.1))
    options.update(kwargs)
    system = SpeciesSystem(V, column_terms(msh, **(terms or {})), **options)
    system.set_state(np.full((system.n_local, system.n), 0.5))
    return system


@pytest.mark.parametrize(
    "segregation",
    [np.array([[0.0, 1.0], [1.0, 0.0]]), np.zeros((2, 3)), np.ones(3)],
    ids=["symmetric", "non-square", "vector"],
)
def test_bad_segregation_matrix(segregation):
    """S must be square and antisymmetric (S_ij = -S_ji)."""
    with pytest.raises(FemsegError) as info:
        column_system(segregation=segregation)
    assert info.value.field == "segregation"


def test_picard_non_convergence():
    """One Picard iteration with a tight tolerance cannot converge: field numerics.picard."""
    system = column_system(picard=PicardOptions(tol=1e-14, max_iterations=1))
    with pytest.raises(FemsegError) as info:
        system.solve()
    assert info.value.field == "numerics.picard"
    assert "1 iterations" in str(info.value)


@pytest.mark.parametrize("dim", [1, 2], ids=["direct-1d", "krylov-2d"])
def test_nan_in_state(dim):
    """A NaN in the previous level is reported as a non-finite concentration (field ``numerics``)
    by every solver path: LU returns NaN (the species check), a Krylov solve stops with
    DIVERGED_NANORINF (the linear solver's check), not as a divergence to be fixed by solver
    settings (``numerics.linear_solver``)."""
    system = column_system(dim=dim)
    system.C_old[system.n_owned // 2, 0] = np.nan
    with pytest.raises(FemsegError) as info:
        system.solve()
    assert info.value.field == "numerics"
    assert "non-finite" in str(info.value)


def test_linear_solver_divergence():
    """A KSP limited to one GMRES iteration diverges: field numerics.linear_solver."""
    system = column_system(dim=2, petsc_options={"ksp_max_it": 1, "ksp_rtol": 1e-14})
    with pytest.raises(FemsegError) as info:
        system.solve()
    assert info.value.field == "numerics.linear_solver"


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        pytest.param({"scheme": "rk4"}, "scheme", id="scheme"),
        pytest.param({"dt": None}, "dt", id="missing-dt"),
        pytest.param({"terms": {"supg": "yes"}}, "supg", id="supg"),
        pytest.param({"terms": {"diffusion": "aniso"}}, "diffusion",
                     id="diffusion"),
        pytest.param({"terms": {"inflow": (1,)}}, "inflow",
                     id="inflow-without-data"),
    ],
)
def test_bad_options(kwargs, field):
    """Unknown schemes and operator options, or missing step data, name the option."""
    with pytest.raises(FemsegError) as info:
        column_system(**kwargs).solve()
    assert field in info.value.field


@pytest.mark.parametrize("stations", [[0.5, np.nan], [0.5, 1.5], [-0.1]])
def test_bad_marching_stations(stations):
    """x~ stations that are not finite or lie outside the marched range name ``stations``
    (checked before the system is touched: none is needed)."""
    with pytest.raises(FemsegError) as info:
        march(None, np.zeros((3, 2)), x_range=(0.0, 1.0), control=MarchControl(),
              stations=stations)
    assert info.value.field == "stations"


@pytest.mark.parametrize(("control", "field"), [
    (dict(scheme="rk45"), "numerics.scheme"), (dict(tol=0.0), "numerics.tol"),
    (dict(scheme="cn"), "numerics.dx"), (dict(scheme="cn", dx=-0.1), "numerics.dx")])
def test_bad_march_controls(control, field):
    with pytest.raises(FemsegError) as info:
        MarchControl(**control)
    assert info.value.field == field


def test_a_nan_fails_every_bounds_check():
    """The extremes every bounds tracker uses: a NaN gives (-inf, inf), never the finite rest."""
    from femseg.species import local_extremes

    assert local_extremes(np.array([[0.2, 0.8], [0.1, 0.9]])) == (0.1, 0.9)
    assert local_extremes(np.array([[0.2, np.nan], [0.1, 0.9]])) == (-np.inf, np.inf)
    assert local_extremes(np.empty((0, 2))) == (np.inf, -np.inf)
