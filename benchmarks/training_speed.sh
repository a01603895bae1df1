#!/usr/bin/env bash
# The training-speed measurements of docs/results.md ("Training speed against the paper's
# code"), in one block, with the commands echoed:
#
#   PAPER_CODE=/path/to/Physics_Informed_Model_Based_RL bash benchmarks/training_speed.sh 2>&1 | tee LOG
#
# 1. the paper's code and physmbrl in the same run (bench_vs_paper.py, 3 rounds),
# 2. where a batch's time goes (batch_floor.py),
# 3. real one-episode trainings (`physmbrl train ... --episodes 1`, figures from metrics.csv),
# 4. one thread against two (threads.py, wall time: needs both cores idle).
# Run it on an otherwise idle machine: pause other work first (e.g. kill -STOP its pids, and
# kill -CONT them afterwards); it takes about 20 minutes.
set -euxo pipefail
cd "$(dirname "$0")/.."
: "${PAPER_CODE:?set PAPER_CODE to a checkout of adi3e08/Physics_Informed_Model_Based_RL}"
export OMP_NUM_THREADS=1
OUT=${OUT:-/tmp/physmbrl_training_speed}
date
.venv/bin/python benchmarks/bench_vs_paper.py --paper-code "$PAPER_CODE" --systems acrobot --models lnn dnn \
    --dtypes float64 float32 --rounds 3
date
(cd benchmarks && ../.venv/bin/python batch_floor.py --repeats 5)
date
mkdir -p "$OUT"
for cfg in "acrobot lnn float32" "acrobot lnn float64" "acrobot dnn float32" "acrobot dnn float64" \
           "cart3pole lnn float32"; do
  set -- $cfg
  rm -rf "$OUT/ep1_$1_$2_$3"
  /usr/bin/time -f 'wall %e s' .venv/bin/physmbrl train "$1" --model "$2" --dtype "$3" --episodes 1 --seed 0 \
      --no-progress --out "$OUT/ep1_$1_$2_$3"
  head -1 "$OUT/ep1_$1_$2_$3/metrics.csv"
  tail -1 "$OUT/ep1_$1_$2_$3/metrics.csv"
done
date
.venv/bin/python benchmarks/threads.py --systems acrobot --models lnn dnn --dtypes float32 float64 --rounds 3
date
