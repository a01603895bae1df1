#!/usr/bin/env bash
# The float32-vs-float64 evidence runs: MBRL-LNN on pendulum, cartpole and acrobot
# and MBRL-DNN on acrobot, seeds 0 and 1, in float32 and in float64, 20 learning episodes
# each (after the 10 random ones), the paper's hyperparameters otherwise.
#
#   bash scripts/float32_evidence.sh [OUT]      # default OUT: runs/float32_evidence
#
# Two workers (one core, one torch thread each) take the 16 runs from one queue; rerunning the
# script skips finished runs (DONE) and resumes killed ones from their last checkpoint.
# Compare with: .venv/bin/python benchmarks/float32_evidence.py OUT
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/float32_evidence}
EPISODES=${EPISODES:-20}
PHYSMBRL=${PHYSMBRL:-.venv/bin/physmbrl}
runs=()
for seed in 0 1; do
  for cfg in "acrobot lnn" "pendulum lnn" "cartpole lnn" "acrobot dnn"; do
    for dtype in float32 float64; do
      runs+=("$cfg $seed $dtype")
    done
  done
done

one() {  # system model seed dtype
  local dir="$OUT/$4/$1_$2_s$3"
  if [ -f "$dir/DONE" ]; then return 0; fi
  mkdir -p "$(dirname "$dir")"
  if [ -f "$dir/checkpoint.pt" ]; then
    OMP_NUM_THREADS=1 "$PHYSMBRL" train --resume "$dir" --episodes "$EPISODES" --threads 1 --no-progress
  else
    rm -rf "$dir"  # killed before its first checkpoint: start over
    OMP_NUM_THREADS=1 "$PHYSMBRL" train "$1" --model "$2" --seed "$3" --dtype "$4" --episodes "$EPISODES" \
      --threads 1 --no-progress --out "$dir"
  fi
}

worker() {  # takes the next unclaimed run (mkdir is atomic), until none is left
  local r
  for r in "${runs[@]}"; do
    mkdir "$OUT/claims/${r// /_}" 2>/dev/null || continue
    # shellcheck disable=SC2086
    one $r >> "$OUT/worker$1.log" 2>&1 || echo "run failed: $r" >> "$OUT/worker$1.log"
  done
}

mkdir -p "$OUT"
rm -rf "$OUT/claims" && mkdir -p "$OUT/claims"  # claims of a killed invocation are stale
worker 0 & worker 1 &
wait
