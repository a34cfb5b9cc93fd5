"""Steady flowing-layer solvers: marching vs 2-D, budgets, analytic profile, resolution guard."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx)

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

from femseg.errors import FemsegError
from femseg.kinematics.heap import BoundedHeapKinematics
from femseg.scenes.layer import (
    LayerKinematics, bounds_error, march_layer, required_cells, solve_layer_2d,
)

BETA = 1.37
BAGNOLD = LayerKinematics(u=lambda z: (BETA + 1) / (2 * BETA) * (1 - (1 - z) ** BETA))
LINEAR = LayerKinematics(u=lambda z: z)
SIZES = np.array([2.0, 3.2, 5.0])
_S = 0.26 * np.minimum.outer(SIZES, SIZES) * np.log(SIZES[:, None] / SIZES[None, :])
KAPPA = _S / _S[-1, 0]  # eq. (2.14): kappa_ij = S_ij / S_ls
PE = 2 * 3400 * _S[-1, 0] / (22 * 5.1)  # fig. 2.4: Pe = 29


def mixed(n):
    return lambda z: np.full((n, z.size), 1.0 / n)


def test_march_and_2d_agree_and_converge_together():
    """CN marching and 2-D P1 (both second order in x) differ by O(h^2) at matched h."""
    diffs = []
    for nz, nx in [(20, 40), (40, 80)]:
        m = march_layer(BAGNOLD, segregation=KAPPA, peclet=PE, inlet=mixed(3), n_cells=nz,
                        dx=1.0 / nx, scheme="cn")
        # at these resolutions the 2-D solution undershoots by O(h_x) at the no-slip inlet corner
        # (-1.3e-2, -4.3e-3): the guard would refuse it (numerics.nx); compared here regardless
        s = solve_layer_2d(BAGNOLD, segregation=KAPPA, peclet=PE, inlet=mixed(3), nx=nx, nz=nz,
                           guess="mixed", check_bounds=False)
        assert m.c.shape == s.c.shape == (nx + 1, nz + 1, 3)
        for sol in (m, s):
            assert np.all(sol.conservation_error < 1e-8)
            assert sol.sum_drift < 1e-8
        assert s.picard_iterations[0] < 60
        diffs.append(np.abs(m.c - s.c)[m.x >= 0.1 - 1e-12].max())
    # the same fixed point from the marching solution as the initial Picard iterate
    warm = solve_layer_2d(BAGNOLD, segregation=KAPPA, peclet=PE, inlet=mixed(3), nx=nx, nz=nz,
                          guess=m, check_bounds=False)
    assert np.abs(warm.c - s.c).max() < 1e-8
    assert diffs[1] < 0.01
    assert diffs[0] / diffs[1] > 3.0


def test_march_and_2d_agree_to_1e3_at_100x200():
    """Matched resolution (nz = 100, nx = 200 = 1/dx): max |c_march - c_2d| <= 1e-3 for x~ >= 0.1.

    Closer to the inlet both paths resolve the singular no-slip inlet corner (u~ = 0 at z~ = 0,
    where the weak 2-D inflow imposes no value) differently: the difference there is 0.24 at
    x~ = 0, 1.1e-2 at x~ = 0.02 and 2.3e-3 at x~ = 0.05, and it shrinks with h (see
    benchmarks/results/chute.md).
    """
    nz, nx = 100, 200
    m = march_layer(BAGNOLD, segregation=KAPPA, peclet=PE, inlet=mixed(3), n_cells=nz,
                    dx=1.0 / nx, scheme="cn")
    s = solve_layer_2d(BAGNOLD, segregation=KAPPA, peclet=PE, inlet=mixed(3), nx=nx, nz=nz,
                       guess=m)
    assert np.abs(m.c - s.c)[m.x >= 0.1 - 1e-12].max() <= 1e-3


def test_euler_marching_is_first_order_in_dx():
    """Backward Euler in x: halving dx halves the change against a CN reference."""
    ref = march_layer(BAGNOLD, segregation=KAPPA, peclet=PE, inlet=mixed(3), n_cells=40,
                      dx=1 / 400, scheme="cn", stations=[0.5])
    errors = [np.abs(march_layer(BAGNOLD, segregation=KAPPA, peclet=PE, inlet=mixed(3),
                                 n_cells=40, dx=dx, scheme="euler",
                                 stations=[0.5]).c[-1] - ref.c[-1]).max()
              for dx in (1 / 25, 1 / 50)]
    assert 0.8 < np.log2(errors[0] / errors[1]) < 1.3


def test_march_streamwise_flux_constant_on_a_wall_bottom():
    """Chute (no deposition): int u~ c_i dz~ is the same at every station."""
    m = march_layer(BAGNOLD, segregation=KAPPA, peclet=PE, inlet=mixed(3), n_cells=40, dx=0.02,
                    stations=np.linspace(0.0, 1.0, 11))
    assert m.x.size == 11
    drift = np.abs(m.streamwise_flux - m.streamwise_flux[0]).max()
    assert drift < 1e-10
    # large (last) species enriched at the free surface, small at the bottom at x~ = 0.7
    c = m.at(0.7)
    assert c[-1, 2] > 0.5 and c[0, 0] > 0.5


def _logistic_shift(lam, c0):
    """ln A of c_s = 1/(1 + A e^(lam z)) with int_0^1 z c_s dz = c0/2 (streamwise flux, u~ = z~)."""
    return brentq(lambda la: quad(lambda z: z / (1 + np.exp(la + lam * z)), 0, 1)[0] - c0 / 2,
                  -60, 60)


def test_fully_developed_bidisperse_profile_is_logistic():
    """Far downstream the linear-profile chute reaches c_s = 1/(1 + A e^(kappa gamma Pe z)).

    The conserved quantity is the streamwise flux int u~ c dz~ (u~ = z~), which fixes A.
    """
    S = np.array([[0.0, -1.0], [1.0, 0.0]])  # species 0 small, 1 large, kappa_ls = 1
    pe = 10.0
    log_a = _logistic_shift(pe, 0.5)
    errors = []
    for n in (25, 50):
        m = march_layer(LINEAR, segregation=S, peclet=pe, inlet=mixed(2), n_cells=n, dx=0.05,
                        x_range=(0.0, 5.0), stations=[5.0])
        exact = 1.0 / (1.0 + np.exp(log_a + pe * m.z))
        errors.append(np.abs(m.c[-1][:, 0] - exact).max())
    assert errors[1] < 1e-3
    assert np.log2(errors[0] / errors[1]) > 1.8


@pytest.mark.parametrize("scheme", ["euler", "cn"])
def test_heap_deposition_budget_closes_on_both_paths(scheme):
    """Bottom outflow (w~ < 0): inflow = deposited + outflow for each species, both paths."""
    heap = BoundedHeapKinematics(k=2.3)
    kin = LayerKinematics(u=lambda z: heap.streamwise(z, x=0.0), w=heap.normal, slope=-1.0)
    S = 0.5 * np.array([[0.0, -1.0], [1.0, 0.0]])
    common = dict(segregation=S, peclet=10.0, inlet=mixed(2), x_range=(0.0, 0.8),
                  z_range=(-1.0, 0.0), bottom="outflow")
    m = march_layer(kin, n_cells=40, dx=0.01, scheme=scheme, **common)
    s = solve_layer_2d(kin, nx=40, nz=20, **common)
    for sol in (m, s):
        b = sol.budget
        assert np.all(b["deposited"] > 0.1 * b["inflow"])
        assert np.all(sol.conservation_error < 1e-8)
        # sum c = 1 holds only up to the discrete continuity error of the interpolated (u~, w~)
        assert sol.sum_drift < 5e-3
    # the deposited rate recorded at each station integrates to the deposited total
    rate = m.deposition[1:]
    trapezoid = np.diff(m.x)[:, None] * (0.5 * (rate + m.deposition[:-1]) if scheme == "cn"
                                         else rate)
    assert np.allclose(trapezoid.sum(axis=0), m.budget["deposited"],
                       rtol=0.02 if scheme == "cn" else 1e-12)  # CN starts with Euler steps
    # large species (1) deposits mostly downstream: its deposition rate grows along x
    assert m.deposition[-1, 1] / m.deposition[1, 1] > m.deposition[-1, 0] / m.deposition[1, 0]


def test_step_inlet_is_projected_and_conserved():
    """The inverted inlet (eq. 2.21) enters with the exact streamwise flux of every species.

    Its flux-conserving projection gives nodes away from the steps exactly 0 or 1, keeps every
    value in [0, 1] with sum c = 1 at each node, and int u~ c_i dz~ at x~ = 0 equals the inlet's
    (u~ = z~: (1 - 0.817^2)/2, (0.817^2 - 0.577^2)/2, 0.577^2/2). (Nodal interpolation missed these
    by up to half a cell; the march then converged at first order.)
    """
    def inverted(z):
        cs = (z >= 0.817).astype(float)
        cm = ((z >= 0.577) & (z < 0.817)).astype(float)
        return np.vstack([cs, cm, 1.0 - cs - cm])

    m = march_layer(LINEAR, segregation=KAPPA, peclet=100.0, inlet=inverted, n_cells=100,
                    stations=[0.0, 0.5])
    inlet = m.c[0]
    exact = np.array([1.0 - 0.817**2, 0.817**2 - 0.577**2, 0.577**2]) / 2.0
    assert np.abs(m.streamwise_flux[0] - exact).max() < 1e-6
    far = (np.abs(m.z - 0.577) > 0.011) & (np.abs(m.z - 0.817) > 0.011)
    assert np.all(np.minimum(np.abs(inlet[far]), np.abs(inlet[far] - 1.0)) < 1e-14)
    assert inlet.min() >= 0.0 and inlet.max() <= 1.0 + 1e-15 and np.allclose(inlet.sum(axis=1), 1.0)
    assert np.all(m.conservation_error < 1e-8)
    assert -1e-3 <= m.bounds[0] and m.bounds[1] <= 1 + 1e-3


def test_resolution_guard_names_the_field_and_the_cells_needed():
    need = required_cells(KAPPA, 1.0, 1000.0, 1.0)
    assert need == 500
    with pytest.raises(FemsegError) as err:
        march_layer(LINEAR, segregation=KAPPA, peclet=1000.0, inlet=mixed(3), n_cells=100, dx=0.1)
    assert err.value.field == "numerics.n_cells" and "500" in str(err.value)
    with pytest.raises(FemsegError) as err:
        solve_layer_2d(LINEAR, segregation=KAPPA, peclet=1000.0, inlet=mixed(3), nx=4, nz=100)
    assert err.value.field == "numerics.nz"


def test_guard_is_measured_not_predicted():
    """The cell Peclet number refuses nothing; the bounds do.

    Linear profile, Pe = 100: 45 cells (Pe_h = 1.11, which the old guard refused) stay within
    [-1e-3, 1 + 1e-3] (min c = -4.4e-4) and are accepted, closer to a 400-cell march than 40
    cells would be; 40 cells (Pe_h = 1.25) cross -1e-3 at x~ ~ 0.1 (they would reach -4.0e-3),
    where the march stops and is refused naming numerics.n_cells with 80 cells (twice those in
    use; Pe_h <= 1 needs 50).
    """
    accepted = march_layer(LINEAR, segregation=KAPPA, peclet=100.0, inlet=mixed(3), n_cells=45,
                           stations=[1.0])
    assert accepted.cell_peclet > 1.0
    assert -1e-3 <= accepted.bounds[0] < -1e-4 and accepted.bounds[1] <= 1.0 + 1e-3
    fine = march_layer(LINEAR, segregation=KAPPA, peclet=100.0, inlet=mixed(3), n_cells=400,
                       stations=[1.0])
    on_fine = np.column_stack([np.interp(fine.z, accepted.z, accepted.c[-1][:, i])
                               for i in range(3)])
    assert np.abs(on_fine - fine.c[-1]).max() < 0.05
    with pytest.raises(FemsegError) as err:
        march_layer(LINEAR, segregation=KAPPA, peclet=100.0, inlet=mixed(3), n_cells=40)
    assert err.value.field == "numerics.n_cells" and err.value.allowed.startswith(">= 80 cells")
    assert "concentration left [0, 1] (min -1.0" in str(err.value)  # stopped at the crossing


def test_refusals_name_a_change_of_the_setting_at_fault():
    """bounds_error names the field the measurement points to, with a value not in use."""
    common = dict(need=50, cells_field="numerics.n_cells")
    assert bounds_error((0.0, 1.0), pe_h=5.0, cells=10, **common) is None  # bounded: accepted
    bad = (-0.01, 1.0)
    err = bounds_error(bad, pe_h=2.0, cells=100, **common)  # under-resolved across: more cells
    assert err.field == "numerics.n_cells" and err.allowed.startswith(">= 200 cells")
    err = bounds_error(bad, pe_h=0.5, cells=100, scheme="cn", **common)  # CN oscillates
    assert err.field == "numerics.scheme" and "'cn'" not in err.allowed
    err = bounds_error(bad, pe_h=0.5, cells=100, scheme="esdirk4", tol=1e-4, **common)
    assert err.field == "numerics.tol" and err.allowed == "numerics.tol <= 1e-05"
    err = bounds_error(bad, pe_h=2.0, cells=100, along=("numerics.nx", 40), **common)  # 2-D
    assert err.field == "numerics.nx" and err.allowed.startswith(">= 80 cells along")
    err = bounds_error((np.nan, 1.0), pe_h=0.5, cells=100, need=50,
                       cells_field="numerics.nz")
    assert "not finite" in str(err) and err.allowed.startswith(">= 200 cells")


def test_bad_inputs_raise_femseg_errors():
    with pytest.raises(FemsegError, match="numerics.dx"):
        march_layer(LINEAR, segregation=KAPPA, peclet=10.0, inlet=mixed(3), n_cells=10, dx=-1.0)
    with pytest.raises(FemsegError, match="inlet"):
        march_layer(LINEAR, segregation=KAPPA, peclet=10.0, inlet=mixed(2), n_cells=10, dx=0.1)
    with pytest.raises(FemsegError, match="numerics.supg"):
        march_layer(LINEAR, segregation=KAPPA, peclet=10.0, inlet=mixed(3), n_cells=10, dx=0.1,
                    supg="off")
