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
T="benchmarks/bench_tumbler.py --reference 0.005:0.01:0.0025 --save benchmarks/out/tumbler"
$MPI $PY $T --case poly20 --picard-sweeps 1 --settings 0.0075:0.0125:0.0075 0.01:0.01:0.001 \
    0.01:0.01:0.005 0.0075:0.015:0.0075 0.01:0.0125:0.0075 0.0075:0.02:0.0075 0.0075:0.02:0.005 \
    0.01:0.02:0.01 0.02:0.04:0.02 | tee benchmarks/out/tumbler_poly20_np2.txt
$PY $T --case poly20 --picard-sweeps 1 --settings 0.0075:0.0125:0.0075 0.01:0.02:0.01 \
    | tee benchmarks/out/tumbler_poly20_np1.txt
$MPI $PY $T --case poly20 --settings 0.0075:0.0125:0.0075 0.01:0.02:0.01 \
    | tee benchmarks/out/tumbler_poly20_iterated_np2.txt
for assembly in whole split; do
    $MPI $PY $T --case poly20 --picard-sweeps 1 --settings 0.01:0.02:0.01 --assembly $assembly \
        | tee benchmarks/out/tumbler_poly20_$assembly.txt
done
$PY $T --case bidisperse --settings 0.04:0.08:0.04 0.02:0.04:0.02 0.01:0.02:0.02 0.01:0.02:0.01 \
    0.01:0.01:0.005 0.0075:0.0125:0.0075 0.01:0.01:0.001 | tee benchmarks/out/tumbler_bidisperse.txt
$PY $T --case bidisperse --picard-sweeps 1 --settings 0.01:0.02:0.01 0.0075:0.0125:0.0075 \
    0.0075:0.0125:0.005 0.0075:0.0125:tol3e-4 0.01:0.01:0.001 | tee benchmarks/out/tumbler_bidisperse_s1.txt
$MPI $PY benchmarks/bench_tumbler.py --smearing 0.05:0.1:0.1 0.05:0.1:0.05 0.05:0.1:0.1:euler \
    0.025:0.05:0.05 0.025:0.05:0.05:bdf2 0.0125:0.025:0.025 0.0075:0.0125:0.0075 \
    | tee benchmarks/out/tumbler_smearing.txt
# issue 13: the x~-march against a SciPy method-of-lines solver; chute and heap on the new march
$PY benchmarks/bench_mol.py                   | tee benchmarks/out/mol.txt
# issues 10-12: the moving-layer scenes (2 ranks)
$MPI $PY benchmarks/bench_modulated.py --parts fig42 --json benchmarks/out/modulated_fig42.json
$MPI $PY benchmarks/bench_modulated.py --parts wedge --json benchmarks/out/modulated_wedge.json
$MPI $PY benchmarks/bench_discharge.py --save benchmarks/out/discharge
$MPI $PY benchmarks/bench_fill.py --reference 4:10:0.01:16:0.03 \
    --settings 8:20:0.02:8:0.06 6:15:0.02:8:0.03 5:12:0.015:8:0.03 --save benchmarks/out/fill
# the figure runs whose numbers BENCHMARKS.md quotes
for scene in modulated_fig42 modulated_fig46 modulated_fig47 hopper_fill_fig57 hopper_discharge; do
    $MPI $PY -m femseg run demos/$scene.toml --out benchmarks/out/runs/$scene --overwrite || true
done
$MPI $PY demos/modulated_fig43.py --out benchmarks/out/runs/fig43
$MPI $PY demos/modulated_propagating.py --out benchmarks/out/runs/propagating
$MPI $PY demos/hopper_fill_modulated.py --out benchmarks/out/runs/fill_duty || true
# issue 14: what the run checks cost
$MPI $PY benchmarks/bench_checks.py --steps 100 --repeats 2 | tee benchmarks/out/checks.txt
# issue 9: same-run speed of a base revision against this one (needs a bootstrapped worktree)
if [ -n "${FEMSEG_BASE:-}" ]; then
    bash benchmarks/bench_revisions.sh "$FEMSEG_BASE" 2 benchmarks/out/revisions | tee benchmarks/out/revisions.txt
fi
