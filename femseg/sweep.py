"""Parameter sweeps over MPI: independent cases run side by side on sub-communicators.

With ``P`` ranks and ``N`` cases the world communicator is split into ``G = min(P, N)`` groups of
consecutive ranks; case ``k`` runs on group ``k mod G`` (round-robin), each case on its own
sub-communicator, so a sweep of many small 1-D marches uses every rank while a sweep of one
large case runs it on all ranks. Example (a Pe sweep of fig. 2.5)::

    results = run_cases([{"Pe": pe} for pe in (10, 100, 1000)], solve_chute)
    if results is not None:  # world rank 0
        ...
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from mpi4py import MPI

from femseg.errors import FemsegError, RunFailed

__all__ = ["case_groups", "run_cases"]


def case_groups(n_ranks: int, n_cases: int) -> tuple[list[int], list[int]]:
    """The group (colour) of every rank and the group that runs every case.

    Args:
        n_ranks: size of the world communicator.
        n_cases: number of cases (>= 1).

    Returns:
        ``(rank_group, case_group)``: group ``g`` holds the consecutive ranks ``r`` with
        ``r * G // n_ranks == g``, and case ``k`` runs on group ``k % G``, ``G = min(n_ranks,
        n_cases)``.
    """
    groups = min(n_ranks, n_cases)
    return [r * groups // n_ranks for r in range(n_ranks)], [k % groups for k in range(n_cases)]


def run_cases[Case, Result](
    cases: Sequence[Case],
    fn: Callable[[Case, MPI.Comm], Result],
    *,
    comm: MPI.Comm = MPI.COMM_WORLD,
    broadcast: bool = False,
) -> list[Result] | None:
    """Run ``fn(case, sub_comm)`` for every case, groups of ranks working in parallel.

    Collective on ``comm``. ``fn`` is called on every rank of the case's group with the group's
    sub-communicator (which it should use for meshes and solvers); the result of the group's
    first rank is kept, so it must be picklable. An exception in ``fn`` is collected and re-raised
    after all cases, so ``fn`` must fail on all ranks of its group alike (as validation errors
    do): a rank left waiting in a collective inside ``fn`` cannot be rescued.

    Args:
        cases: the case descriptions (any picklable objects).
        fn: solves one case.
        comm: the communicator to split.
        broadcast: return the results on every rank instead of rank 0 only.

    Returns:
        The results in case order on rank 0 of ``comm`` (every rank if ``broadcast``), ``None``
        on the other ranks.

    Raises:
        FemsegError: on every rank, naming the first failing case as ``cases[k]`` with its
            error, if ``fn`` raised for any case (the other cases still ran) and every failure
            was bad input (a FemsegError).
        RunFailed: the same, when some case failed otherwise (a solver, a check, a bug).
    """
    cases = list(cases)
    if not cases:
        return [] if broadcast or comm.rank == 0 else None
    rank_group, case_group = case_groups(comm.size, len(cases))
    colour = rank_group[comm.rank]
    sub = comm.Split(colour, key=comm.rank)
    is_group_root = sub.rank == 0
    results: dict[int, Any] = {}
    failures: dict[int, tuple[bool, str]] = {}
    try:
        for k, case in enumerate(cases):
            if case_group[k] != colour:
                continue
            try:
                results[k] = fn(case, sub)
            except Exception as err:  # reported on every rank below
                failures[k] = (isinstance(err, FemsegError), str(err) or type(err).__name__)
    finally:
        sub.Free()
    all_failures = {k: v for part in comm.allgather(failures) for k, v in part.items()}
    if all_failures:
        first = min(all_failures)
        if all(bad_input for bad_input, _ in all_failures.values()):
            raise FemsegError(f"cases[{first}]", all_failures[first][1])
        raise RunFailed(f"cases[{first}]: {all_failures[first][1]}")
    gathered = comm.gather(results if is_group_root else {}, root=0)
    ordered = None
    if comm.rank == 0:
        merged = {k: v for part in gathered for k, v in part.items()}
        ordered = [merged[k] for k in range(len(cases))]
    return comm.bcast(ordered, root=0) if broadcast else ordered
