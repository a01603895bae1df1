"""Does float32 learn as well as float64?  Curves and a table from the evidence runs.

Reads the run directories written by ``scripts/float32_evidence.sh`` (``OUT/<dtype>/
<system>_<model>_s<seed>/``) and prints, per run: learning episodes done, the mean evaluation
return of the last 5 episodes, the best 5-episode moving average, the last held-out dynamics
and reward errors, the skipped model and behaviour batches, and the mean wall time per
learning episode; and draws evaluation return and held-out dynamics error against episode, float32 solid and
float64 dashed, one column per (system, model).

    .venv/bin/python benchmarks/float32_evidence.py runs/float32_evidence [--png curves.png] [--csv table.csv]
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from physmbrl.runs.directory import RunDir  # noqa: E402

NAME = re.compile(r"(?P<system>\w+?)_(?P<model>lnn|dnn)_s(?P<seed>\d+)$")


def collect(out: Path) -> list[dict]:
    rows = []
    for dtype_dir in sorted(p for p in out.iterdir() if p.is_dir() and p.name in ("float32", "float64")):
        for run in sorted(p for p in dtype_dir.iterdir() if p.is_dir()):
            m = NAME.match(run.name)
            metrics = RunDir(run).read_metrics() if (run / "metrics.csv").exists() else []
            if not m or not metrics:
                continue
            ret = np.array([r["eval_return"] for r in metrics], float)
            k = min(5, len(ret))
            moving = np.convolve(ret, np.ones(k) / k, mode="valid")
            rows.append({"system": m["system"], "model": m["model"], "seed": int(m["seed"]), "dtype": dtype_dir.name,
                         "episodes": len(metrics), "done": (run / "DONE").exists(),
                         "last5_return": float(ret[-k:].mean()), "best5_return": float(moving.max()),
                         "heldout_dynamics_error": float(metrics[-1]["heldout_dynamics_error"]),
                         "heldout_reward_error": float(metrics[-1]["heldout_reward_error"]),
                         "skipped_model": int(sum(r["skipped_model_batches"] for r in metrics)),
                         "skipped_behaviour": int(sum(r["skipped_behaviour_batches"] for r in metrics)),
                         "s_per_episode": float(np.mean([r["model_time"] + r["behaviour_time"] + r["env_time"]
                                                         for r in metrics])),
                         "curve": ret,
                         "heldout_curve": np.array([r["heldout_dynamics_error"] for r in metrics], float)})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--png", type=Path, default=None, help="curves figure (default: OUT/float32_vs_float64.png)")
    p.add_argument("--csv", type=Path, default=None, help="table (default: OUT/float32_vs_float64.csv)")
    args = p.parse_args()
    rows = collect(args.out)
    if not rows:
        sys.exit(f"no runs with metrics under {args.out}")
    cols = ["system", "model", "seed", "dtype", "episodes", "done", "last5_return", "best5_return",
            "heldout_dynamics_error", "heldout_reward_error", "skipped_model", "skipped_behaviour", "s_per_episode"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in sorted(rows, key=lambda r: (r["system"], r["model"], r["seed"], r["dtype"])):
        cells = [f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols]
        print("| " + " | ".join(cells) + " |")
    csv_path = args.csv or args.out / "float32_vs_float64.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({(r["system"], r["model"]) for r in rows})
    fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 6.4), squeeze=False)
    for col, (system, model) in enumerate(panels):
        ax, ax_err = axes[0][col], axes[1][col]
        for r in rows:
            if (r["system"], r["model"]) != (system, model):
                continue
            style = dict(linestyle="-" if r["dtype"] == "float32" else "--", color=f"C{r['seed']}",
                         label=f"{r['dtype']} seed {r['seed']}")
            ax.plot(np.arange(1, len(r["curve"]) + 1), r["curve"], **style)
            ax_err.semilogy(np.arange(1, len(r["heldout_curve"]) + 1), r["heldout_curve"], **style)
        ax.set_title(f"{system} MBRL-{model.upper()}")
        ax.set_ylabel("evaluation return")
        ax.legend(fontsize=7)
        ax_err.set_xlabel("learning episode")
        ax_err.set_ylabel("held-out dynamics error")
    fig.tight_layout()
    png = args.png or args.out / "float32_vs_float64.png"
    fig.savefig(png, dpi=110)
    print(f"wrote {csv_path} and {png}")


if __name__ == "__main__":
    main()
