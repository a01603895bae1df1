"""Behaviour learning end to end in the native kernel against the per-batch path, same process.

Two agents of the same seed on the native backend, one with ``agent.backend.behaviour_chunks``
on (a chunk of batches per kernel call) and one with it off (one ``behaviour_step`` per batch
from Python, its heads native),
alternating ``learn_behaviour(n)`` (sampling included) in rounds; CPU time per batch, the
median over rounds, one torch thread.

    .venv/bin/python benchmarks/ab_native_behaviour.py [--models dnn lnn] [--dtypes float32 float64]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch


def main() -> None:
    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--system", default="acrobot")
    p.add_argument("--models", nargs="+", default=["dnn", "lnn"])
    p.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"{args.system}, one thread, {args.batches} behaviour batches per timing, median of {args.rounds} rounds")
    print("| model | dtype | native chunk ms | per-batch ms | per-batch / native [range] |")
    print("|---|---|---|---|---|")
    for model in args.models:
        for dtype in args.dtypes:
            ags = []
            for native in (True, False):
                ag = MBRLAgent(MBRLConfig(urdf=args.system, model=model, dtype=dtype, random_episodes=1, seed=0,
                                          backend="native"))
                if ag.backend.name != "native":
                    raise SystemExit("ab_native_behaviour: the native kernel does not build here; nothing to compare")
                ag.backend.behaviour_chunks = native
                ag.collect_random()
                ag.learn_behaviour(3)
                ags.append(ag)
            t = {True: [], False: []}
            for _ in range(args.rounds):
                for ag in ags:
                    c = time.process_time()
                    ag.learn_behaviour(args.batches)
                    t[ag.backend.behaviour_chunks].append((time.process_time() - c) / args.batches)
            ratios = [b / a for a, b in zip(t[True], t[False])]
            print(f"| {model} | {dtype} | {1e3 * statistics.median(t[True]):.2f} | {1e3 * statistics.median(t[False]):.2f} "
                  f"| {statistics.median(ratios):.3f} [{min(ratios):.3f}–{max(ratios):.3f}] |", flush=True)


if __name__ == "__main__":
    main()
