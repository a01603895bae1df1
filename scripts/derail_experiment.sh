#!/usr/bin/env bash
# Do the robustness options keep MBRL from derailing? The paper's algorithm against an option,
# as resumable sweeps (one core and one torch thread each; rerun the same command to resume).
#
#   bash scripts/derail_experiment.sh [OUT]       # default: runs/derail
#
# Systems: acrobot, damped acrobot (MBRL-LNN and MBRL-DLNN) and cart-3-pole (MBRL-LNN); seeds
# 0, 1, 2; 140 learning episodes (150 k environment steps). Each arm is OUT/<arm>, trained with
# that arm's flags; ARMS (default "paper bounded-speeds", the option the controlled derail of
# benchmarks/derail_injection.py favours) chooses them, of:
#   paper            train's defaults: the paper's algorithm
#   bounded-speeds   --bounded-speeds
#   bounded-returns  --bounded-returns
#   followable       --followable-only
#   huber            --critic-huber 1
# CPUS (default 2) sweeps at a time, one per arm, so that the arms advance together.
# DRY=1 prints each sweep's plan instead.
# Afterwards: .venv/bin/physmbrl report OUT/<arm> for each arm (the robustness columns), and
# .venv/bin/physmbrl curves OUT/paper OUT/bounded-speeds, and the targets:
# .venv/bin/python benchmarks/derail_targets.py --paper OUT/paper --option OUT/bounded-speeds.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/derail}
PHYSMBRL=${PHYSMBRL:-.venv/bin/physmbrl}
CPUS=${CPUS:-2}
ARMS=${ARMS:-paper bounded-speeds}
flags() {  # flags ARM: the arm's train flags
  case $1 in
    paper) echo "" ;;
    bounded-speeds) echo "--bounded-speeds" ;;
    bounded-returns) echo "--bounded-returns" ;;
    followable) echo "--followable-only" ;;
    huber) echo "--critic-huber 1" ;;
    *) echo "derail_experiment.sh: unknown arm '$1' in ARMS (paper, bounded-speeds, bounded-returns, followable, huber)" >&2; exit 2 ;;
  esac
}
for a in $ARMS; do flags "$a" > /dev/null; done
arm() {  # arm NAME SWEEP_ARGS...
  local name=$1; shift
  local f; f=$(flags "$name")
  OMP_NUM_THREADS=1 "$PHYSMBRL" sweep --local --num-cpus 1 --cpus-per-run 1 --no-progress \
    --out "$OUT/$name" --seeds 0-2 --episodes 140 ${DRY:+--dry-run} ${f:+--train-args="$f"} "$@"
}
arms() {  # arms SWEEP_ARGS...: every arm on one grid, CPUS at a time (in turn with DRY)
  local running=0 rc=0 pids=()
  for a in $ARMS; do
    if [ -n "${DRY:-}" ]; then arm "$a" "$@"; continue; fi
    arm "$a" "$@" & pids+=($!)
    running=$((running + 1))
    if [ "$running" -ge "$CPUS" ]; then
      for p in "${pids[@]}"; do wait "$p" || rc=$?; done
      pids=(); running=0
    fi
  done
  for p in "${pids[@]}"; do wait "$p" || rc=$?; done
  return "$rc"
}
trap 'kill -TERM $(jobs -p) 2>/dev/null; wait; exit 130' INT TERM
arms --systems acrobot --methods mbrl-lnn
arms --systems acrobot_damped --methods mbrl-lnn,mbrl-dlnn
arms --systems cart3pole --methods mbrl-lnn
