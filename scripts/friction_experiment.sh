#!/usr/bin/env bash
# The friction experiment (README, "Joint friction"): MBRL-DNN, MBRL-LNN (energy-conserving prior,
# now wrong) and MBRL-DLNN on the damped pendulum, cartpole and acrobot, two seeds, 90 learning
# episodes each (10 random + 90 = 100 k environment steps), one run at a time on one core.
#
#   bash scripts/friction_experiment.sh [METHODS] [OUT]   # default: "dnn lnn dlnn", runs/friction
#
# Rerun the same command in every session: a finished run (DONE) is skipped, a killed one resumes
# from its checkpoint (`physmbrl train --resume`). Layout OUT/<system>/mbrl-<model>/seed<k>/, as a
# sweep's, so `physmbrl report OUT` and `physmbrl curves OUT` read it.
set -euo pipefail
cd "$(dirname "$0")/.."
MODELS=${1:-"dnn lnn dlnn"}
OUT=${2:-runs/friction}
EPISODES=${EPISODES:-90}
PHYSMBRL=${PHYSMBRL:-.venv/bin/physmbrl}
export OMP_NUM_THREADS=1
# System, then seed, then model: each system's comparison of the models is complete before the
# next system starts (a session may end, or a new machine start over, at any point).
for system in pendulum_damped cartpole_damped acrobot_damped; do
  for seed in 0 1; do
    for model in $MODELS; do
      run="$OUT/$system/mbrl-$model/seed$seed"
      if [ -f "$run/DONE" ]; then echo "$run: done"; continue; fi
      if [ -f "$run/checkpoint.pt" ]; then
        echo "$run: resume"; "$PHYSMBRL" train --resume "$run" --episodes "$EPISODES" --threads 1 --no-progress
      else
        echo "$run: start"; rm -rf "$run"
        "$PHYSMBRL" train "$system" --model "$model" --seed "$seed" --episodes "$EPISODES" --threads 1 \
            --no-progress --out "$run"
      fi
    done
  done
done
