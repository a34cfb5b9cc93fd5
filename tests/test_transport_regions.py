"""Region-dependent transport terms on a bulk (0 < z < 0.6) + layer (0.6 < z < 1) unit square.

* Diffusion tensors: int K grad x . grad x dx is D times the area where K diffuses along x: 1
  (isotropic), 0 (normal, n = e_z) and 0.6 (layer_normal: normal in the layer, isotropic in the
  bulk, as the hopper of ch. 5).
* Segregation integrated over the layer's cells only (``segregation_dx``) gives the same steps as
  over every cell (chi = 0 in the bulk), split and whole assembly.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.domain import gmsh_domain
from femseg.forms.transport import TransportTerms, diffusion_tensor
from femseg.species import PicardOptions, SpeciesSystem
from test_domain import _two_layers

D = 0.37


@pytest.mark.parametrize(("model", "area"), [("isotropic", 1.0), ("normal", 0.0),
                                              ("layer_normal", 0.6)])
def test_diffusion_along_x_acts_where_the_model_says(model, area, comm):
    domain = gmsh_domain(_two_layers, comm=comm)
    X = ufl.SpatialCoordinate(domain.mesh)
    terms = TransportTerms(velocity=ufl.as_vector((0.0, 0.0)), shear_rate=0.0,
                           normal=ufl.as_vector((0.0, 1.0)), diffusivity=D, diffusion=model,
                           layer_indicator=domain.indicator("layer"), dx=domain.dx(degree=2),
                           ds=domain.ds(degree=2))
    K = diffusion_tensor(terms)
    value = fem.assemble_scalar(fem.form(ufl.dot(K * ufl.grad(X[0]), ufl.grad(X[0]))
                                         * domain.dx(degree=2)))
    assert comm.allreduce(value, op=MPI.SUM) == pytest.approx(D * area, abs=1e-12)


@pytest.mark.parametrize("supg", ["bulk", "full"])
def test_segregation_on_layer_cells_only_equals_the_whole_domain(supg, comm):
    """segregation_dx = the layer's cells gives the same step as integrating over every cell."""
    domain = gmsh_domain(_two_layers, comm=comm)
    X = ufl.SpatialCoordinate(domain.mesh)
    chi = domain.indicator("layer")
    results = []
    for seg_dx in (None, domain.dx(degree=2)(domain.regions["layer"])):
        terms = TransportTerms(velocity=ufl.as_vector((1.0 - X[1], 0.0)), shear_rate=2.0,
                               normal=ufl.as_vector((0.0, 1.0)), diffusivity=0.01,
                               layer_indicator=chi, dx=domain.dx(degree=2),
                               ds=domain.ds(degree=2), segregation_dx=seg_dx, supg=supg)
        system = SpeciesSystem(fem.functionspace(domain.mesh, ("Lagrange", 1)), terms,
                               segregation=np.array([[0.0, 0.3], [-0.3, 0.0]]), scheme="cn",
                               dt=fem.Constant(domain.mesh, 0.05), picard=PicardOptions(tol=1e-12),
                               quadrature_degree=2, split=supg == "bulk")
        system.set_state(system.interpolate_state(lambda x: np.vstack(
            [0.5 + 0.4 * np.sin(3 * x[0]) * x[1], 0.5 - 0.4 * np.sin(3 * x[0]) * x[1]])))
        for _ in range(3):
            system.solve()
            system.advance()
        results.append(system.C_old.copy())
    change = comm.allreduce(float(np.abs(results[0] - results[0][0]).max()), op=MPI.MAX)
    diff = comm.allreduce(float(np.abs(results[0] - results[1]).max()), op=MPI.MAX)
    assert change > 1e-3  # the state really evolved (segregation acted)
    assert diff < 1e-12
