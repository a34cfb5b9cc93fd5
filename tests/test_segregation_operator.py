"""The precomputed segregation map T (``A_seg[s] = T s``) against direct assembly of the UFL form.

On the tumbler mesh (conforming lens layer, P2 stream-function velocity, SUPG along the bulk
velocity) the matrix formed from T for random segregation sums must equal the assembled segregation
term to round-off, on 1 and 2 ranks, for the steady and the transient (dt-dependent) tau; and the
distance-2 colouring behind T must never give one colour to two nodes that share a neighbour.
"""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
import scipy.sparse as sp
from mpi4py import MPI

from femseg.config import validate
from femseg.scenes import tumbler_problem
from femseg.segregation_operator import SegregationOperator, distance2_colouring


def test_colouring_separates_nodes_within_distance_two():
    rng = np.random.default_rng(3)
    cells = np.array([rng.choice(40, 3, replace=False) for _ in range(60)])
    colour = distance2_colouring(cells, 40)
    incidence = sp.csr_matrix((np.ones(cells.size), (cells.ravel(), np.repeat(np.arange(60), 3))),
                              shape=(40, 60))
    adjacency = incidence @ incidence.T
    reach = (adjacency @ adjacency).tocoo()
    clash = (reach.row != reach.col) & (colour[reach.row] == colour[reach.col])
    assert not clash.any()
    assert colour.max() + 1 <= 40


@pytest.mark.parametrize("supg_tau", ["steady", "transient"])
def test_map_reproduces_the_assembled_segregation_term(supg_tau):
    model = tumbler_problem.build_model(validate({"mixture": {"distribution": "uniform",
                                                              "d_alpha": 0.25}},
                                                 tumbler_problem.SCHEMA))
    problem = tumbler_problem.TumblerProblem(model, h_layer=0.05, h_bed=0.1, dt=0.03,
                                             supg_tau=supg_tau, assembly="split")
    system = problem.system
    solver = system._solver("cn")
    operator = SegregationOperator(solver.a, solver.a_update, system.data.seg)
    operator.set_base()
    solver.assemble_base()
    rng = np.random.default_rng(MPI.COMM_WORLD.rank)
    for _ in range(3):
        seg = system.data.seg
        seg.x.array[:] = rng.uniform(-1.0, 1.0, seg.x.array.size)
        seg.x.scatter_forward()  # ghosts consistent, as the species arrays are
        operator.set_species(seg.x.array)
        solver.update_matrix()
        difference = solver.A.copy()
        difference.axpy(-1.0, operator.A)
        assert difference.norm() < 1e-13 * solver.A.norm()
        difference.destroy()  # left to petsc4py it would pin a communicator of the mesh
    base = solver.A_base.copy()
    base.axpy(-1.0, operator.P)
    assert base.norm() < 1e-13 * solver.A_base.norm()
    base.destroy()
    assert operator.colours < 30
