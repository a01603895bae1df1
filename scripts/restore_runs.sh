#!/usr/bin/env bash
# On a new machine (the run directories gone), put back the finished runs that an earlier machine
# committed, so that a rerun of the campaign or of the friction experiment does not train them
# again: each committed run with a DONE marker gets its config.json, metrics.csv, DONE and report
# cache (analysis/report_cache.json, where committed) copied to the run directory.
# Unfinished runs are not restored: their checkpoints are gone, so they start over.
# A run directory that holds a run already (metrics.csv or checkpoint.pt) is never touched; an
# empty one (a sweep makes them) is filled.
#
#   bash scripts/restore_runs.sh [DEST] [OUT]   # defaults: benchmarks/results/campaign runs/campaign
#   bash scripts/restore_runs.sh benchmarks/results/friction runs/friction
#
# A restored run has no checkpoint: `physmbrl report` takes its MLE, solved and trajectory-error
# columns from the committed cache (empty where none was committed). Given a larger budget (the
# campaign's phase 2) it cannot be extended: the sweep moves it aside and trains it again from
# the start to the new budget.
set -euo pipefail
cd "$(dirname "$0")/.."
DEST=${1:-benchmarks/results/campaign}
OUT=${2:-runs/campaign}
DEST=${DEST%/}; OUT=${OUT%/}
[ -d "$DEST" ] || { echo "restore_runs: no committed results in $DEST" >&2; exit 2; }
n=0
while read -r rel; do
  d="$DEST/$rel"; to="$OUT/$rel"
  if [ -e "$to/metrics.csv" ] || [ -e "$to/checkpoint.pt" ]; then continue; fi
  if [ ! -f "$d/metrics.csv" ]; then echo "restore_runs: $d has DONE but no metrics.csv: skipped" >&2; continue; fi
  mkdir -p "$to"
  for f in config.json metrics.csv DONE; do [ -f "$d/$f" ] && cp "$d/$f" "$to/"; done
  if [ -f "$d/analysis/report_cache.json" ]; then
    mkdir -p "$to/analysis" && cp "$d/analysis/report_cache.json" "$to/analysis/"
  fi
  echo "restored $rel"; n=$((n + 1))
done < <(find "$DEST" -name DONE -printf '%P\n' | sed -n 's|/DONE$||p' | sort)
echo "restore_runs: $n finished runs restored from $DEST into $OUT"
