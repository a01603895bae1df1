"""Plot a training run's learning curve and copy its metrics.csv beside the plot.

    .venv/bin/python benchmarks/plot_learning_curve.py RUN_DIR OUT.png [--target 750] [--paper 786.7] [--no-csv]

Reads RUN_DIR/metrics.csv (written by `physmbrl train` or `physmbrl sac`), plots the
evaluation return (deterministic policy) and the training-episode return against
environment steps, and prints a one-line summary.  Unless --no-csv, RUN_DIR/metrics.csv is
copied to the folder of OUT.png.  Safe to run while the training run is still going.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import sys
from pathlib import Path


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Plot a run's learning curve (eval and episode return vs env steps).")
    p.add_argument("run_dir")
    p.add_argument("out", help="PNG file to write")
    p.add_argument("--target", type=float, default=750.0, help="target evaluation return (drawn dashed)")
    p.add_argument("--paper", type=float, default=786.7, help="the paper's reported return (drawn dotted)")
    p.add_argument("--no-csv", action="store_true", help="do not copy metrics.csv beside the plot")
    args = p.parse_args(argv)

    metrics = Path(args.run_dir) / "metrics.csv"
    if not metrics.is_file():
        print(f"plot_learning_curve: error: {metrics} not found", file=sys.stderr)
        return 2
    rows = read_rows(metrics)
    if not rows:
        print(f"plot_learning_curve: error: {metrics} has no episodes yet", file=sys.stderr)
        return 2
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [float(r["env_steps"]) for r in rows]
    ev = [float(r["eval_return"]) for r in rows]
    ep = [float(r["episode_return"]) for r in rows]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, ev, "o-", ms=3, label="evaluation return (deterministic policy)")
    ax.plot(steps, ep, ".-", alpha=0.6, label="training episode return (stochastic policy)")
    ax.axhline(args.target, ls="--", c="k", lw=0.8, label=f"target {args.target:g}")
    ax.axhline(args.paper, ls=":", c="r", lw=0.8, label=f"paper {args.paper:g}")
    ax.set_xlabel("environment steps (incl. random episodes)")
    ax.set_ylabel("return (max 1000)")
    ax.set_ylim(0, 1000)
    ax.set_title(f"{Path(args.run_dir).name}: {len(rows)} learning episodes")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    if not args.no_csv:
        shutil.copyfile(metrics, out.parent / "metrics.csv")
    best = max(range(len(ev)), key=lambda i: ev[i])
    hit = next((i for i, v in enumerate(ev) if v >= args.target), None)
    hit_s = f"first >= {args.target:g} at episode {rows[hit]['episode']} ({int(steps[hit])} steps)" if hit is not None \
        else f"not yet >= {args.target:g}"
    print(f"{len(rows)} episodes, {int(steps[-1])} env steps; last eval {ev[-1]:.1f}; best eval {ev[best]:.1f} "
          f"(episode {rows[best]['episode']}); {hit_s}; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
