#!/usr/bin/env bash
# Every benchmark behind BENCHMARKS.md, serial and on 2 ranks where the table has both.
# Slow (tens of minutes); run on an otherwise idle machine: timings are wall-clock.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python; MPI=".venv/bin/mpirun -n 2"
mkdir -p benchmarks/out
$PY benchmarks/bench_core.py                  | tee benchmarks/out/core_np1.txt
$MPI $PY benchmarks/bench_core.py             | tee benchmarks/out/core_np2.txt
$PY benchmarks/bench_species_closure.py       | tee benchmarks/out/closure.txt
$PY benchmarks/bench_chute.py                 | tee benchmarks/out/chute.txt
$PY benchmarks/bench_heap.py                  | tee benchmarks/out/heap_np1.txt
$MPI $PY benchmarks/bench_heap.py --parts 2d200 | tee benchmarks/out/heap_2d200_np2.txt
$PY benchmarks/bench_hopper.py                | tee benchmarks/out/hopper_np1.txt
$MPI $PY benchmarks/bench_hopper.py           | tee benchmarks/out/hopper_np2.txt
$PY benchmarks/bench_tumbler.py --case bidisperse --reference 0.01:0.02:0.005 \
    --settings 0.04:0.08:0.02 0.02:0.04:0.02 0.02:0.04:0.01 0.01:0.02:0.01 0.01:0.01:0.005 \
    --save benchmarks/out/tumbler | tee benchmarks/out/tumbler_bidisperse.txt
$MPI $PY benchmarks/bench_tumbler.py --case poly20 --reference 0.02:0.04:0.01 \
    --settings 0.04:0.08:0.02 0.04:0.08:0.04 0.02:0.04:0.02 \
    --save benchmarks/out/tumbler | tee benchmarks/out/tumbler_poly20.txt
