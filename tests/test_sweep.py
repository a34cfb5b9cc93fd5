"""Parameter sweeps: cases on separate sub-communicators, results back in case order."""

import dolfinx_solver  # noqa: F401  (must precede dolfinx / petsc4py)

import pytest
import ufl
from mpi4py import MPI

from dolfinx import fem, mesh
from femseg.errors import FemsegError, RunFailed
from femseg.sweep import case_groups, run_cases


def record(case, sub):
    """Which world ranks ran the case, on how large a sub-communicator."""
    return {"case": case, "square": case**2, "world_ranks": sub.allgather(MPI.COMM_WORLD.rank)}


@pytest.mark.parametrize("n_cases", [1, 2, 3, 5])
def test_results_in_case_order_on_distinct_groups(comm, n_cases):
    cases = [10 + k for k in range(n_cases)]
    results = run_cases(cases, record, comm=comm)
    if comm.rank != 0:
        assert results is None
        return
    assert [r["case"] for r in results] == cases
    assert [r["square"] for r in results] == [c**2 for c in cases]
    groups = min(comm.size, n_cases)
    for k, r in enumerate(results):
        expected = [w for w in range(comm.size) if w * groups // comm.size == k % groups]
        assert r["world_ranks"] == expected
    if comm.size == 2 and n_cases >= 2:
        assert results[0]["world_ranks"] == [0] and results[1]["world_ranks"] == [1]


def test_broadcast_and_empty(comm):
    results = run_cases([1, 2], record, comm=comm, broadcast=True)
    assert [r["square"] for r in results] == [1, 4]
    assert run_cases([], record, comm=comm, broadcast=True) == []


def test_case_groups_round_robin():
    assert case_groups(4, 2) == ([0, 0, 1, 1], [0, 1])
    assert case_groups(2, 5) == ([0, 1], [0, 1, 0, 1, 0])
    assert case_groups(3, 1) == ([0, 0, 0], [0])


def area(n, sub):
    """A DOLFINx assembly on the case's sub-communicator: the unit square's area."""
    msh = mesh.create_unit_square(sub, n, n)
    one = fem.Constant(msh, 1.0)
    local = fem.assemble_scalar(fem.form(one * ufl.dx(domain=msh)))
    return sub.allreduce(local, op=MPI.SUM), sub.size


def test_dolfinx_on_sub_communicators(comm):
    results = run_cases([4, 8, 16], area, comm=comm, broadcast=True)
    rank_group, case_group = case_groups(comm.size, 3)
    for k, (value, size) in enumerate(results):
        assert value == pytest.approx(1.0, rel=1e-12)
        assert size == rank_group.count(case_group[k])


def fail_on_odd(case, sub):
    if case % 2:
        raise FemsegError("mixture.sizes", f"case {case} is odd")
    return case


def test_failures_raise_on_every_rank(comm):
    with pytest.raises(FemsegError, match=r"cases\[1\]: mixture.sizes: case 1 is odd"):
        run_cases([0, 1, 2, 3], fail_on_odd, comm=comm)


@pytest.mark.skip_in_parallel("one rank runs every case itself")
def test_serial_runs_every_case_on_one_rank(comm):
    assert comm.size == 1
    results = run_cases([1, 2, 3], record, comm=comm)
    assert [r["world_ranks"] for r in results] == [[0], [0], [0]]


def crash_on_two(case, sub):
    if case == 2:
        raise ZeroDivisionError("solver blew up")
    return fail_on_odd(case, sub)


def test_a_failure_that_is_not_bad_input_is_a_run_failure(comm):
    """Bad input in one case and a crash in another: the sweep failed (exit 3), not bad input."""
    with pytest.raises(RunFailed, match=r"cases\[1\]: mixture.sizes: case 1 is odd"):
        run_cases([0, 1, 2], crash_on_two, comm=comm)
    with pytest.raises(RunFailed, match=r"cases\[0\]: solver blew up"):
        run_cases([2], crash_on_two, comm=comm)
