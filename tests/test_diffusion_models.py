"""The diffusion tensors of the species form: isotropic, normal-only, normal in the layer only.

On a bulk (0 < z < 0.6) + layer (0.6 < z < 1) unit square, int K grad x . grad x dx is D times the
area where K diffuses along x: 1 (isotropic), 0 (normal, n = e_z) and 0.6 (layer_normal: normal in
the layer, isotropic in the bulk, as the hopper of ch. 5).
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femseg.domain import gmsh_domain
from femseg.forms.transport import TransportTerms, diffusion_tensor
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
