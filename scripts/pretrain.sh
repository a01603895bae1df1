#!/usr/bin/env bash
# Trains the runs that `physmbrl export` turns into the shipped pretrained models, as two
# resumable sweeps side by side (one core and one torch thread each). Rerun the same command
# in every session: finished runs are skipped, killed ones resume from their checkpoints.
#
#   bash scripts/pretrain.sh [OUT]        # default: runs/pretrained
#
# Core 1: acrobot MBRL-LNN to 0.5 M steps (490 learning episodes; about 4 h).
# Core 2: pendulum and cartpole MBRL-DNN and MBRL-LNN to 150 k (140; 1.2-1.8 h each), then
#         cart-3-pole MBRL-LNN to 0.5 M (about 6 h).
# All seed 0, float32 (train's default), the paper's hyperparameters.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/pretrained}
PHYSMBRL=${PHYSMBRL:-.venv/bin/physmbrl}
mkdir -p "$OUT"
sweep() { OMP_NUM_THREADS=1 "$PHYSMBRL" sweep --local --num-cpus 1 --cpus-per-run 1 --no-progress --out "$OUT" --seeds 0 "$@"; }
(sweep --systems acrobot --methods mbrl-lnn --episodes 490) & a=$!
(sweep --systems pendulum,cartpole --methods mbrl-dnn,mbrl-lnn --episodes 140 \
  && sweep --systems cart3pole --methods mbrl-lnn --episodes 490) & b=$!
trap 'kill -TERM "$a" "$b" $(pgrep -P "$a") $(pgrep -P "$b") 2>/dev/null; wait; exit 130' INT TERM
rc=0; wait "$a" || rc=$?; wait "$b" || rc=$?; exit "$rc"
