#!/usr/bin/env bash
# Export the runs of scripts/pretrain.sh as the shipped pretrained models (physmbrl/pretrained/).
#
#   bash scripts/ship_pretrained.sh [RUNS]          # default: runs/pretrained
#
# Each finished run (DONE) becomes physmbrl/pretrained/<system>-<method>.pt, its return measured
# over 10 evaluation episodes. With INTERIM=1 a run still training is exported too, from a copy
# of its latest checkpoint (the artifact records the steps it had reached). An artifact that
# already holds a finished run's last episode is kept as it is (an export is not byte-for-byte
# repeatable: it is a new file, and the notebooks record each artifact's sha256); FORCE=1
# exports it again.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/pretrained}
PHYSMBRL=${PHYSMBRL:-.venv/bin/physmbrl}
PYTHON=${PYTHON:-$(dirname "$PHYSMBRL")/python}
shipped_episode() { "$PYTHON" -c "import sys; from physmbrl.pretrained import info; print(info(sys.argv[1]).episodes)" "$1"; }
rows() { echo $(( $(wc -l < "$1/metrics.csv") - 1 )); }  # learning episodes the run logged
for d in "$RUNS"/*/mbrl-*/seed0; do
  [ -f "$d/checkpoint.pt" ] || continue
  system=$(basename "$(dirname "$(dirname "$d")")"); method=$(basename "$(dirname "$d")")
  if [ ! -f "$d/DONE" ] && [ -z "${INTERIM:-}" ]; then echo "skip $d (still training; INTERIM=1 exports it)"; continue; fi
  out="physmbrl/pretrained/$system-$method.pt"
  if [ -f "$d/DONE" ] && [ -f "$out" ] && [ -z "${FORCE:-}" ] && [ "$(shipped_episode "$out")" = "$(rows "$d")" ]; then
    echo "keep $out (already the finished run; FORCE=1 exports it again)"; continue
  fi
  snap=$(mktemp -d)
  cp "$d"/checkpoint.pt "$d"/config.json "$d"/metrics.csv "$d"/system.urdf "$snap"/
  OMP_NUM_THREADS=1 "$PHYSMBRL" export "$snap" --name "$system-$method" --out "$out" --episodes 10
  rm -rf "$snap"
done
