#!/usr/bin/env bash
# Copy a campaign's small results into the repository (never checkpoints or replay buffers):
# every run's config.json, metrics.csv, DONE marker and report cache (analysis/report_cache.json: the finished
# runs' MLE, goal, trajectory and energy error, computed first by `physmbrl report OUT --finished-only`), the
# campaign's COMMAND and sweep.json, the runs still training (unfinished.md; their curves so far in DEST-progress), the Table-1 report from the collected files (`physmbrl report DEST
# --no-compute`: metrics and caches; so it also holds runs finished on earlier machines), and the Figure so
# far (`physmbrl curves --paper`: curves.png, its table in curves.txt).
#
#   bash scripts/collect_campaign.sh [OUT] [DEST]    # defaults: runs/campaign benchmarks/results/campaign
#   TITLE='Friction experiment (in progress)' bash scripts/collect_campaign.sh runs/friction benchmarks/results/friction
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/campaign}
DEST=${2:-benchmarks/results/campaign}
OUT=${OUT%/}; DEST=${DEST%/}
[ -d "$OUT" ] || { echo "collect_campaign: no run directory $OUT" >&2; exit 2; }
mkdir -p "$DEST"
scratch=$(mktemp -d); trap 'rm -rf "$scratch"' EXIT
# First the analysis of the finished runs (MLE, goal, trajectory and energy error), cached in each run's
# analysis/report_cache.json and so copied below; runs still training are not analysed. Incremental:
# a run analysed before is read from its cache. COMPUTE=0 skips it.
if [ "${COMPUTE:-1}" != 0 ] && [ -n "$(find "$OUT" -name DONE -print -quit)" ]; then
  OMP_NUM_THREADS=1 .venv/bin/physmbrl report "$OUT" --finished-only --out "$scratch" > /dev/null
fi
for f in COMMAND sweep.json; do [ -f "$OUT/$f" ] && cp "$OUT/$f" "$DEST/"; done
# A run that started over (a new machine, or a restored finished run trained again to a larger budget)
# does not replace the results committed before while it has fewer episodes, nor a finished run's while
# it is unfinished: until then DEST keeps the earlier run's.
# Copies a sweep moved aside (seed<k>.incomplete-*, seed<k>.done-*) are left out: DEST keeps one run per place.
# The runs still training are also copied (config.json, metrics.csv) to PROGRESS (default DEST-progress, beside
# DEST so that no report or restore of DEST sees them): such a run keeps its checkpoint only on this machine,
# so on a new one it starts over and, without this copy, what it had learnt by then is known only from
# unfinished.md. Replaced on every collect; a copy with more episodes than the run now has (the run started
# over) is kept, as <rel>.lost-<N>ep/, before it is replaced; a finished run leaves PROGRESS (DEST holds it).
# Never restored (no checkpoint): `physmbrl curves PROGRESS` plots them.
PROGRESS=${PROGRESS:-$DEST-progress}
keep_progress() {  # rel, the run's directory, its episodes
  local rel=$1 d=$2 ours=$3 theirs
  if [ -f "$d/DONE" ]; then rm -rf "${PROGRESS:?}/$rel"; return; fi
  if [ -f "$PROGRESS/$rel/metrics.csv" ]; then
    theirs=$(($(wc -l < "$PROGRESS/$rel/metrics.csv") - 1))
    if [ "$ours" -lt "$theirs" ]; then
      rm -rf "$PROGRESS/$rel.lost-${theirs}ep" && mv "$PROGRESS/$rel" "$PROGRESS/$rel.lost-${theirs}ep"
      echo "$rel: restarted at $ours episodes; the $theirs-episode curve kept in $PROGRESS/$rel.lost-${theirs}ep"
    fi
  fi
  mkdir -p "$PROGRESS/$rel" && cp "$d/metrics.csv" "$d/config.json" "$PROGRESS/$rel/" 2>/dev/null || true
}
find "$OUT" -name metrics.csv -not -path '*/seed*.incomplete-*' -not -path '*/seed*.done-*' | while read -r m; do
  d=$(dirname "$m"); rel=${d#"$OUT"/}
  ours=$(($(wc -l < "$m") - 1))  # episodes (the header line aside)
  keep_progress "$rel" "$d" "$ours"
  theirs=-1; [ -f "$DEST/$rel/metrics.csv" ] && theirs=$(($(wc -l < "$DEST/$rel/metrics.csv") - 1))
  if [ "$ours" -lt "$theirs" ]; then
    echo "$rel: keeping the committed metrics.csv ($theirs episodes; this rerun has $ours)"
    continue
  fi
  if [ -f "$DEST/$rel/DONE" ] && [ ! -f "$d/DONE" ]; then
    echo "$rel: keeping the committed finished run (this rerun is unfinished, at $ours episodes)"
    continue
  fi
  mkdir -p "$DEST/$rel"
  cp "$m" "$d/config.json" "$DEST/$rel/" 2>/dev/null || true
  # the report's cache of the run's MLE, goal and imagination columns (written by `physmbrl report OUT`):
  # with it, a finished run restored on another machine (scripts/restore_runs.sh) keeps those columns;
  # a cache committed for an earlier run at this place goes
  if [ -f "$d/analysis/report_cache.json" ]; then
    mkdir -p "$DEST/$rel/analysis" && cp "$d/analysis/report_cache.json" "$DEST/$rel/analysis/"
  else
    rm -f "$DEST/$rel/analysis/report_cache.json"
  fi
  if [ -f "$d/DONE" ]; then cp "$d/DONE" "$DEST/$rel/"; else rm -f "$DEST/$rel/DONE"; fi
done
# where the runs still training stand (a phase-2 run spans sessions, and DEST keeps the committed finished
# run it extends until it finishes): unfinished.md, from OUT's metrics
OMP_NUM_THREADS=1 .venv/bin/physmbrl report "$OUT" --unfinished --out "$DEST" > /dev/null
# the table from the collected results (this machine's runs and those kept from earlier machines)
OMP_NUM_THREADS=1 .venv/bin/physmbrl report "$DEST" --no-compute --out "$DEST" > /dev/null
# the Figure so far: mean and min-max band over seeds, the paper's returns dotted
OMP_NUM_THREADS=1 .venv/bin/physmbrl curves "$DEST" --paper --out "$DEST/curves.png" \
    --title "${TITLE:-Reproduction campaign (in progress): mean and min-max over seeds}" > "$DEST/curves.txt"
echo "collected $OUT into $DEST"
