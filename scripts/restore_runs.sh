#!/usr/bin/env bash
# On a new machine (the run directories gone), put back the finished runs that an earlier machine
# committed, so that the campaign's sweeps and the friction experiment skip them instead of running
# them again: each committed run with a DONE marker gets its config.json, metrics.csv, DONE and
# report cache (analysis/report_cache.json, where committed) copied to the run directory.
# Unfinished runs are not restored: their checkpoints are gone, so they start over.
# A run directory that already exists is never touched.
#
#   bash scripts/restore_runs.sh [DEST] [OUT]   # defaults: benchmarks/results/campaign runs/campaign
#   bash scripts/restore_runs.sh benchmarks/results/friction runs/friction
#
# A restored run has no checkpoint: `physmbrl report` takes its MLE, solved and trajectory-error
# columns from the committed cache (empty where none was committed), and a later, larger budget
# (phase 2) cannot extend it -- the sweep then reports it as done at its old budget.
set -euo pipefail
cd "$(dirname "$0")/.."
DEST=${1:-benchmarks/results/campaign}
OUT=${2:-runs/campaign}
[ -d "$DEST" ] || { echo "restore_runs: no committed results in $DEST" >&2; exit 2; }
n=0
while read -r done_file; do
  d=$(dirname "$done_file"); rel=${d#"$DEST"/}
  [ -e "$OUT/$rel" ] && continue
  mkdir -p "$OUT/$rel"
  cp "$d/config.json" "$d/metrics.csv" "$d/DONE" "$OUT/$rel/"
  if [ -f "$d/analysis/report_cache.json" ]; then
    mkdir -p "$OUT/$rel/analysis" && cp "$d/analysis/report_cache.json" "$OUT/$rel/analysis/"
  fi
  echo "restored $rel"; n=$((n + 1))
done < <(find "$DEST" -name DONE | sort)
echo "restore_runs: $n finished runs restored from $DEST into $OUT"
