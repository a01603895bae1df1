#!/usr/bin/env bash
# Does --followable-only keep MBRL from derailing? The paper's algorithm against the option,
# as resumable sweeps (one core and one torch thread each; rerun the same command to resume).
#
#   bash scripts/derail_experiment.sh [OUT]       # default: runs/derail
#
# Systems: acrobot, cart-3-pole (MBRL-LNN) and the damped acrobot (MBRL-LNN and MBRL-DLNN);
# seeds 0, 1, 2; 140 learning episodes (150 k environment steps). Arms: OUT/paper (the
# paper's algorithm, train's defaults) and OUT/followable (--followable-only).
# CPUS (default 2) runs at a time, split over the two arms so that they advance together.
# Afterwards: .venv/bin/physmbrl report OUT/paper; .venv/bin/physmbrl report OUT/followable
# (the robustness columns), and .venv/bin/physmbrl curves OUT/paper OUT/followable.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/derail}
PHYSMBRL=${PHYSMBRL:-.venv/bin/physmbrl}
CPUS=${CPUS:-2}
per_arm=$(( CPUS > 1 ? CPUS / 2 : 1 ))
arm() {  # arm NAME [train args...]
  local name=$1; shift
  OMP_NUM_THREADS=1 "$PHYSMBRL" sweep --local --num-cpus "$per_arm" --cpus-per-run 1 --no-progress \
    --out "$OUT/$name" --seeds 0-2 --episodes 140 ${DRY:+--dry-run} "$@"
}
both() {  # both SWEEP_ARGS...: the two arms of one grid side by side (in turn with CPUS=1)
  if [ "$CPUS" -gt 1 ] && [ -z "${DRY:-}" ]; then
    arm paper "$@" & local a=$!
    arm followable "$@" --train-args=--followable-only & local b=$!
    local rc=0; wait "$a" || rc=$?; wait "$b" || rc=$?; return "$rc"
  fi
  arm paper "$@"; arm followable "$@" --train-args=--followable-only
}
trap 'kill -TERM $(jobs -p) 2>/dev/null; wait; exit 130' INT TERM
both --systems acrobot --methods mbrl-lnn
both --systems acrobot_damped --methods mbrl-lnn,mbrl-dlnn
both --systems cart3pole --methods mbrl-lnn
