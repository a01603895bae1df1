"""A/B timing of two checkouts of physmbrl (e.g. before and after a refactor), alternating.

Each round runs, for every (system, model), one subprocess per checkout, A then B then the
next round B then A, each timing an MBRL model batch, a behaviour batch and an exploration
episode with that checkout's own ``benchmarks/bench_mbrl.py::bench`` (CPU time, best of its
repeats).  The table gives per checkout the median over rounds and the ratio B/A of the
medians, so drift of a shared machine hits both sides alike.

    git worktree add /tmp/before <commit>
    .venv/bin/python benchmarks/ab_checkouts.py /tmp/before . [--rounds 5] [--systems acrobot cart3pole]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

CHILD = """
import json, sys, torch
torch.set_num_threads(1)
sys.path.insert(0, {bench_dir!r})
from bench_mbrl import bench
r = bench({system!r}, {model!r}, {n_model}, {n_beh}, {repeats}, False, {dtype!r})
print("RESULT " + json.dumps({{k: r[k] for k in ("model", "beh", "env", "episode")}}))
"""


def run_once(checkout: Path, system: str, model: str, args) -> dict:
    code = CHILD.format(bench_dir=str(checkout / "benchmarks"), system=system, model=model,
                        n_model=args.model_batches, n_beh=args.behaviour_batches, repeats=args.repeats,
                        dtype=args.dtype)
    return run_child(checkout, [code], f"{system} {model}")


def run_child(checkout: Path, argv: list[str], what: str) -> dict:
    """``python -c argv...`` with this checkout first on the path, one thread; its ``RESULT {json}`` line."""
    env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", *argv], cwd=checkout, env=env, capture_output=True, text=True)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if r.returncode or line is None:
        raise RuntimeError(f"{checkout}: {what} failed:\n{r.stderr[-3000:]}")
    return json.loads(line[len("RESULT "):])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path, help="checkout A (the baseline)")
    p.add_argument("b", type=Path, help="checkout B")
    p.add_argument("--systems", nargs="+", default=["acrobot", "cart3pole"])
    p.add_argument("--models", nargs="+", default=["dnn", "lnn"])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--model-batches", type=int, default=100)
    p.add_argument("--behaviour-batches", type=int, default=10)
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    args = p.parse_args()
    a, b = args.a.resolve(), args.b.resolve()
    print(f"A = {a}\nB = {b}\n{args.rounds} rounds alternating A/B, one thread, {args.dtype}; medians of CPU time")
    print("| system | model | model batch ms A / B | behaviour batch ms A / B | episode s A / B | B/A (model, behaviour, episode) |")
    print("|---|---|---|---|---|---|")
    for system in args.systems:
        for model in args.models:
            res = {"a": [], "b": []}
            for k in range(args.rounds):
                order = [("a", a), ("b", b)] if k % 2 == 0 else [("b", b), ("a", a)]
                for key, path in order:
                    res[key].append(run_once(path, system, model, args))
            med = {key: {f: statistics.median(r[f] for r in rs) for f in ("model", "beh", "episode")}
                   for key, rs in res.items()}
            A, B = med["a"], med["b"]
            print(f"| {system} | {model} | {1e3 * A['model']:.3f} / {1e3 * B['model']:.3f} | "
                  f"{1e3 * A['beh']:.2f} / {1e3 * B['beh']:.2f} | {A['episode']:.1f} / {B['episode']:.1f} | "
                  f"{B['model'] / A['model']:.3f}, {B['beh'] / A['beh']:.3f}, {B['episode'] / A['episode']:.3f} |",
                  flush=True)


if __name__ == "__main__":
    main()
