#!/usr/bin/env bash
# Refresh the committed copies of the real SAC (and MBRL-LNN pendulum) runs and their curves.
#
#   bash benchmarks/refresh_results.sh            # from the repository root
#
# Copies runs/<run>/metrics.csv and config.json to benchmarks/results/<run>/, redraws
# benchmarks/results/curves_sac_pendulum_acrobot.png with `physmbrl curves`, and prints the
# table (best average, first step at the paper's return) to paste into docs/results.md.
# Runs that do not exist are skipped. Safe to run while the runs are still training.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
DEST=benchmarks/results
RUNS=(sac_pendulum_s0 sac_acrobot_s0 pendulum_lnn_s0)
mkdir -p "$DEST"
present=()
for r in "${RUNS[@]}"; do
  if [[ -f runs/$r/metrics.csv ]]; then
    mkdir -p "$DEST/$r"
    cp runs/$r/metrics.csv runs/$r/config.json "$DEST/$r/"
    [[ -f runs/$r/DONE ]] && cp runs/$r/DONE "$DEST/$r/" || rm -f "$DEST/$r/DONE"
    present+=("$DEST/$r")
    echo "$r: $(($(wc -l < runs/$r/metrics.csv) - 1)) episodes$( [[ -f runs/$r/DONE ]] && echo ', DONE')"
  else
    echo "$r: not found (skipped)"
  fi
done
if ((${#present[@]})); then
  $PY -m physmbrl.cli curves "${present[@]}" --paper --window 10 \
      --title "SAC (SB3, paper hyperparameters) and MBRL-LNN, seed 0" \
      --out "$DEST/curves_sac_pendulum_acrobot.png"
  $PY - "${present[@]}" <<'EOF'
import sys
from pathlib import Path
from physmbrl.curves import PAPER_RETURNS, _identify
from physmbrl.runlog import RunDir
for d in sys.argv[1:]:
    rows = RunDir(d, tensorboard=False).read_metrics()
    system, method, seed = _identify(Path(d))
    target = PAPER_RETURNS.get(system, {}).get(method)
    best = max(rows, key=lambda r: r["eval_return"])
    hit = next((r for r in rows if target is not None and r["eval_return"] >= target), None)
    reach = (f"first eval >= paper's {target}: {hit['env_steps']} env steps, {hit['wall_time']:.0f} s wall"
             if hit else f"paper's {target} not reached")
    print(f"{d}: {rows[-1]['env_steps']} env steps, {rows[-1]['wall_time']:.0f} s wall; last eval "
          f"{rows[-1]['eval_return']:.1f}; max eval {best['eval_return']:.1f} at {best['env_steps']} "
          f"({best['wall_time']:.0f} s); {reach}")
EOF
fi
