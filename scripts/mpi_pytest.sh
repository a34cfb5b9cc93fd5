#!/usr/bin/env bash
# Run pytest on N MPI ranks in one process per rank: `mpirun -n N python -m mpi4py -m pytest ARGS`
# (an exception on one rank aborts all). Rank 0 prints to the terminal; other ranks write
# .pytest-rank<k>.log, shown on failure. The whole suite runs in one mpirun: a process no longer
# loses MPI communicators per problem built (femseg/communicators.py, tests/test_communicators.py).
set -u
N=$1; shift
VENV=${VENV:-.venv}
rm -f .pytest-rank*.log
"$VENV/bin/mpirun" -n "$N" bash -c '
  rank=${PMI_RANK:-${OMPI_COMM_WORLD_RANK:-0}}
  if [ "$rank" = 0 ]; then exec "$0" -m mpi4py -m pytest "$@"; fi
  exec "$0" -m mpi4py -m pytest "$@" > ".pytest-rank$rank.log" 2>&1
' "$VENV/bin/python" "$@"
status=$?
if [ $status -ne 0 ]; then
  for f in .pytest-rank*.log; do
    [ -f "$f" ] && { echo "---- $f (tail) ----"; tail -n 40 "$f"; }
  done
fi
exit $status
