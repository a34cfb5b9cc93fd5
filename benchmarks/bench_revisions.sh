#!/usr/bin/env bash
# Same-run speed before and after a refactor: the make-demo heap (50 species) and one rotation of
# the 20-species tumbler, each run by two revisions alternately (A B A B) on N ranks, with each
# revision's own venv. The scene files are the same file in both revisions (checked).
#
#   git worktree add /tmp/base <commit> && (cd /tmp/base && make bootstrap)
#   bash benchmarks/bench_revisions.sh /tmp/base [N=2] [OUT=/tmp/bench_revisions]
#
# Prints one row per run: revision, scene, wall_time_s (summary.json, set-up and JIT included:
# the first repetition may compile forms, the second runs with warm JIT caches).
set -euo pipefail
BASE=$(cd "$1" && pwd); N=${2:-2}; OUT=${3:-/tmp/bench_revisions}
HERE=$(cd "$(dirname "$0")/.." && pwd)
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MPLBACKEND=Agg
mkdir -p "$OUT"
for f in demos/heap_lognormal.toml demos/tumbler.toml; do
  cmp -s "$BASE/$f" "$HERE/$f" || { echo "bench_revisions: $f differs between revisions"; exit 2; }
done
# one rotation, no steady-state continuation (the same edit of the same file for both revisions)
sed -e 's/^until_steady = true/until_steady = false/' "$HERE/demos/tumbler.toml" > "$OUT/tumbler_1rot.toml"
grep -q '^until_steady = false' "$OUT/tumbler_1rot.toml"
cp "$HERE/demos/heap_lognormal.toml" "$OUT/heap_lognormal.toml"
run() {  # run REV_DIR LABEL SCENE TAG
  (cd "$1" && .venv/bin/mpirun -n "$N" .venv/bin/python -m femseg run "$OUT/$3.toml" \
      --out "$OUT/$2_$3_$4" --overwrite > "$OUT/$2_$3_$4.log" 2>&1)
  python3 -c "import json,sys; s=json.load(open('$OUT/$2_$3_$4/summary.json')); \
print(f\"| $2 | $3 | $4 | {s['status']} | {s.get('wall_time_s', s.get('run_time_s')):.1f} |\")"
}
echo "| revision | scene | run | status | wall s |"
echo "|---|---|---|---|---|"
for rep in 1 2; do
  for scene in heap_lognormal tumbler_1rot; do
    run "$BASE" base "$scene" "t$rep"; run "$HERE" head "$scene" "t$rep"
  done
done
