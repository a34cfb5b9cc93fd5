#!/usr/bin/env bash
# Run pytest on N MPI ranks (`mpirun -n N python -m mpi4py -m pytest ...`): an exception on one rank
# aborts all. Rank 0 prints to the terminal; other ranks write .pytest-rank<k>.log, shown on failure.
# A directory argument is run as groups of GROUP (default 6) test files, each group in a fresh
# `mpirun`: a parallel process that builds a few hundred PETSc/DOLFINx problems exhausts MPICH's
# 2048 communicators (see the README, "Known limitations").
set -u
N=$1; shift
VENV=${VENV:-.venv}
GROUP=${GROUP:-6}
options=(); paths=()
for arg in "$@"; do
  if [ -d "$arg" ]; then
    while IFS= read -r f; do paths+=("$f"); done < <(ls "$arg"/test_*.py | sort)
  elif [ -f "${arg%%::*}" ]; then paths+=("$arg")
  else options+=("$arg"); fi
done
run_group() {
  rm -f .pytest-rank*.log
  "$VENV/bin/mpirun" -n "$N" bash -c '
    rank=${PMI_RANK:-${OMPI_COMM_WORLD_RANK:-0}}
    if [ "$rank" = 0 ]; then exec "$0" -m mpi4py -m pytest "$@"; fi
    exec "$0" -m mpi4py -m pytest "$@" > ".pytest-rank$rank.log" 2>&1
  ' "$VENV/bin/python" "$@"
  local status=$?
  if [ $status -ne 0 ]; then
    for f in .pytest-rank*.log; do [ -f "$f" ] && { echo "---- $f (tail) ----"; tail -n 40 "$f"; }; done
  fi
  return $status
}
status=0
if [ ${#paths[@]} -eq 0 ]; then run_group "${options[@]}" || status=1; exit $status; fi
for ((i = 0; i < ${#paths[@]}; i += GROUP)); do
  run_group "${options[@]}" "${paths[@]:i:GROUP}" || status=1
done
exit $status
