"""Split assembly (A_base + theta A_seg[w_p,i], right-hand sides once per step) vs the whole form.

Two independent solution paths of the same discrete problem: ``SpeciesSystem(split=True)``
assembles the species-independent operator once per step and only each species' segregation term
per Picard iteration (:func:`femseg.forms.transport.species_step_form` with ``split=True``);
``split=False`` assembles the complete step form for every species and iteration. On a channel
with inflow, outflow, a segregating layer, SUPG along the bulk velocity and a non-uniform start,
both must give the same concentrations to the Picard tolerance, for every time scheme.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.errors import FemsegError
from femseg.forms.transport import TransportTerms
from femseg.meshes.square import build_rectangle_mesh
from femseg.species import PicardOptions, SpeciesSystem

S = 0.3 * np.array([[0.0, -1.0, -2.0], [1.0, 0.0, -1.0], [2.0, 1.0, 0.0]])


def _terms(supg: str):
    rect = build_rectangle_mesh(length=2.0, height=1.0, h=0.1)
    msh = rect.mesh
    X = ufl.SpatialCoordinate(msh)
    terms = TransportTerms(
        velocity=ufl.as_vector([4.0 * X[1] * (1.0 - X[1]), 0.0]), shear_rate=1.0 + X[1],
        normal=ufl.as_vector([0.0, 1.0]), diffusivity=fem.Constant(msh, 0.02),
        layer_indicator=ufl.conditional(ufl.gt(X[1], 0.4), 1.0, 0.0), dx=ufl.dx(domain=msh),
        ds=ufl.Measure("ds", domain=msh, subdomain_data=rect.facet_tags),
        inflow=rect.boundary_ids("left"), outflow=rect.boundary_ids("right"), supg=supg,
    )
    return msh, terms


def _start(x: np.ndarray) -> np.ndarray:
    c1 = 0.3 + 0.2 * np.sin(np.pi * x[0]) * x[1]
    c2 = 0.4 - 0.1 * np.cos(2.0 * x[1])
    return np.vstack([c1, c2, 1.0 - c1 - c2])


def _run(scheme: str, supg: str, split: bool) -> tuple[np.ndarray, int, int]:
    msh, terms = _terms(supg)
    V = fem.functionspace(msh, ("Lagrange", 1))
    system = SpeciesSystem(V, terms, segregation=S, scheme=scheme, dt=fem.Constant(msh, 0.05),
                           with_inflow=True, picard=PicardOptions(tol=1e-11), split=split,
                           prefix=f"split_{scheme}_{supg}_{split}")
    system.inflow[:] = np.array([0.2, 0.5, 0.3])
    system.set_state(system.interpolate_state(_start))
    for step in range(6):
        system.solve(scheme="euler" if scheme == "bdf2" and step == 0 else None)
        system.advance()
    owned = system.C[: system.n_owned]
    return owned, sum(system.iterations), system.linear_iterations


@pytest.mark.parametrize(("scheme", "supg"),
                         [("euler", "bulk"), ("cn", "bulk"), ("bdf2", "bulk"), ("cn", "off")])
def test_split_assembly_matches_the_whole_form(scheme, supg):
    """Same state after 6 steps to 1e-9; both paths take the same number of Picard sweeps."""
    whole, sweeps_whole, _ = _run(scheme, supg, split=False)
    split, sweeps_split, _ = _run(scheme, supg, split=True)
    diff = MPI.COMM_WORLD.allreduce(np.abs(whole - split).max(initial=0.0), op=MPI.MAX)
    spread = MPI.COMM_WORLD.allreduce(np.ptp(whole, axis=0).max(initial=0.0), op=MPI.MAX)
    assert spread > 0.05  # the state is far from uniform, so agreement is not trivial
    assert diff < 1e-9
    assert abs(sweeps_whole - sweeps_split) <= 1


def test_split_is_refused_where_tau_depends_on_the_species():
    """supg = "full" puts w_p,i into tau: no species-independent operator exists."""
    msh, terms = _terms("full")
    V = fem.functionspace(msh, ("Lagrange", 1))
    with pytest.raises(FemsegError, match="numerics.split"):
        SpeciesSystem(V, terms, segregation=S, scheme="cn", dt=fem.Constant(msh, 0.05),
                      with_inflow=True, split=True)
