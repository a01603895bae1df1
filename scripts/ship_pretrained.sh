#!/usr/bin/env bash
# Export the runs of scripts/pretrain.sh as the shipped pretrained models (physmbrl/pretrained/).
#
#   bash scripts/ship_pretrained.sh [RUNS]          # default: runs/pretrained
#
# Each finished run (DONE) becomes physmbrl/pretrained/<system>-<method>.pt, its return measured
# over 10 evaluation episodes. With INTERIM=1 a run still training is exported too, from a copy
# of its latest checkpoint (the artifact records the steps it had reached).
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/pretrained}
PHYSMBRL=${PHYSMBRL:-.venv/bin/physmbrl}
for d in "$RUNS"/*/mbrl-*/seed0; do
  [ -f "$d/checkpoint.pt" ] || continue
  system=$(basename "$(dirname "$(dirname "$d")")"); method=$(basename "$(dirname "$d")")
  if [ ! -f "$d/DONE" ] && [ -z "${INTERIM:-}" ]; then echo "skip $d (still training; INTERIM=1 exports it)"; continue; fi
  snap=$(mktemp -d)
  cp "$d"/checkpoint.pt "$d"/config.json "$d"/metrics.csv "$d"/system.urdf "$snap"/
  OMP_NUM_THREADS=1 "$PHYSMBRL" export "$snap" --name "$system-$method" --out "physmbrl/pretrained/$system-$method.pt" --episodes 10
  rm -rf "$snap"
done
