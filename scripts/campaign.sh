#!/usr/bin/env bash
# The reproduction campaign of the paper's Table 1 and Figure (six systems), as resumable sweeps.
#
#   bash scripts/campaign.sh [phase1|phase2|phase3|all] [OUT]     # default: all, runs/campaign
#
# Rerun the same command in every session: each sweep skips finished runs, resumes killed ones
# from their checkpoints and extends finished MBRL runs whose budget grew (phase 2 extends
# phase 1's seed-0 runs). Two runs at a time, one core and one torch thread each.
#
# Phase 1, the Figure at equal steps: six systems x {MBRL-LNN, MBRL-DNN} x seeds {0, 1} to
#   150 k environment steps (10 random + 140 learning episodes), SAC (seed 0) to 150 k.
# Phase 2, the headline at the paper's budget: MBRL-LNN on cart-3-pole, then acrobot, to 0.5 M
#   steps (490 learning episodes, seed 0); MBRL-DNN on acrobot towards 2 M (1990), beside them.
# Phase 3, if time remains: a third seed (phase 1's grid, seed 2); acro-3-bot. In `all` it starts
#   on the LNN runs' cores as soon as they are done, beside phase 2's DNN run.
#
# CPUS (default 2) runs at a time. DTYPE (default float32, `physmbrl train`'s default since the float32 evidence of
# scripts/float32_evidence.sh; float64 is the arithmetic of the paper's code) goes to every `physmbrl train` run.
# DRY=1 prints each sweep's plan instead (what each run would do, its hours left, the total).
# Afterwards: .venv/bin/physmbrl report OUT; .venv/bin/physmbrl curves OUT --paper.
set -euo pipefail
cd "$(dirname "$0")/.."
PHASE=${1:-all}
OUT=${2:-runs/campaign}
DTYPE=${DTYPE:-float32}
PHYSMBRL=${PHYSMBRL:-.venv/bin/physmbrl}
# Order: acrobot and cart-2-pole first (chaotic: claims (2) and (3)); then pendulum and cartpole, whose
# runs are short enough (0.8-1.3 h) to finish within one session and which claim (3) needs as the
# easy systems; then cart-3-pole (about 2 h per LNN run); reacher last. A run a session leaves
# unfinished on a machine that is not lent again starts over, while finished ones are kept
# (scripts/restore_runs.sh), so short runs before long ones lose the least.
SIX=acrobot,cart2pole,pendulum,cartpole,cart3pole,reacher
CPUS=${CPUS:-2}  # runs at a time (one core each); 1 leaves a core to another experiment
sweep() { OMP_NUM_THREADS=1 ${SWEEP_EXEC:+exec} "$PHYSMBRL" sweep --local --num-cpus "$CPUS" --cpus-per-run 1 --no-progress --out "$OUT" ${DRY:+--dry-run} "$@"; }

phase1() {
  # MBRL-DNN before MBRL-LNN within a system: its runs are the shorter (0.9 h against 1.2-1.8 h)
  sweep --systems "$SIX" --methods mbrl-dnn,mbrl-lnn --seeds 0,1 --episodes 140 --train-args "--dtype $DTYPE"
  sweep --systems "$SIX" --methods sac --seeds 0 --steps 150000
}
phase2() {
  # The cart-3-pole first: it extends phase 1's run from its checkpoint, which a new machine would
  # not have (the run would start over), while the acrobot's LNN run starts over anyway (its phase-1
  # checkpoint stayed on an earlier machine).
  local lnn=(--systems cart3pole,acrobot --methods mbrl-lnn --seeds 0 --episodes 490 --train-args "--dtype $DTYPE")
  local dnn=(--systems acrobot --methods mbrl-dnn --seeds 0 --episodes 1990 --train-args "--dtype $DTYPE")
  # Side by side, the DNN run (~11 h) on one core and the two LNN runs (~4.8 h each) on the rest:
  # ~11 h of wall clock instead of ~16 h with the two sweeps in turn, whose second holds one run and
  # would leave a core idle. Two local Ray instances coexist. On one core the sweeps run in turn;
  # a dry run prints the two plans in turn, with the cores each gets.
  local lnn_cpus=$CPUS dnn_cpus=$CPUS
  if [ "$CPUS" -ge 2 ]; then lnn_cpus=$((CPUS - 1)) dnn_cpus=1; fi
  if [ "$CPUS" -lt 2 ] || [ -n "${DRY:-}" ]; then
    CPUS=$lnn_cpus sweep "${lnn[@]}"; CPUS=$dnn_cpus sweep "${dnn[@]}"; return
  fi
  local rc=0 lnn_pid dnn_pid p3_pid=
  # Background jobs of a script ignore Ctrl-C: pass it on as SIGTERM, on which a sweep stops its
  # runs cleanly (each job execs the sweep, so its pid is the sweep's; phase 3 beside runs in a
  # subshell: it and its sweep both get the signal, so it starts no further sweep).
  trap 'trap "" INT TERM; kill -TERM "$lnn_pid" "$dnn_pid" ${p3_pid:+"$p3_pid" $(pgrep -P "$p3_pid")} 2>/dev/null; wait; exit 130' INT TERM
  CPUS=$lnn_cpus SWEEP_EXEC=1 sweep "${lnn[@]}" & lnn_pid=$!
  CPUS=$dnn_cpus SWEEP_EXEC=1 sweep "${dnn[@]}" & dnn_pid=$!
  wait "$lnn_pid" || rc=$?
  # In `all`, once the LNN runs are done, phase 3 takes their cores while the DNN run goes on (it
  # is the longest: hours after the LNN runs), instead of leaving them idle until it ends.
  if [ -n "${PHASE3_BESIDE:-}" ] && kill -0 "$dnn_pid" 2>/dev/null; then
    (CPUS=$lnn_cpus phase3) & p3_pid=$!
    wait "$p3_pid" || rc=$?
  fi
  wait "$dnn_pid" || rc=$?
  trap - INT TERM
  return "$rc"
}
phase3() {
  sweep --systems "$SIX" --methods mbrl-lnn,mbrl-dnn --seeds 2 --episodes 140 --train-args "--dtype $DTYPE"
  sweep --systems acro3bot --methods mbrl-lnn,mbrl-dnn --seeds 0 --episodes 140 --train-args "--dtype $DTYPE"
}

case "$PHASE" in
  phase1) phase1 ;;
  phase2) phase2 ;;
  phase3) phase3 ;;
  all) phase1; PHASE3_BESIDE=1 phase2; phase3 ;;
  *) echo "usage: bash scripts/campaign.sh [phase1|phase2|phase3|all] [OUT]" >&2; exit 2 ;;
esac
