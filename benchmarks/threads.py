"""One torch thread or two: wall time of a learning episode's work, alternating processes.

For each (system, model, dtype), every round starts one child process per thread count in
alternating order (1, 2, then 2, 1, ...). Each child builds the agent (the paper's
hyperparameters), fills its replay with one random episode, warms up, then times with the wall
clock (``time.perf_counter``: two threads only pay off in wall time) ``--model-batches`` model
batches and ``--behaviour-batches`` behaviour batches through ``learn_model`` /
``learn_behaviour`` (sampling included) and one 1000-step exploration episode.  Episode estimate
= 1e4 model batches + 1e3 behaviour batches + one episode; per row the medians over rounds and
the ratio one thread / two threads.  Run it on an otherwise idle machine (two threads need both
cores).

    .venv/bin/python benchmarks/threads.py [--systems acrobot] [--models lnn dnn] [--dtypes float32]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time


def child(system: str, model: str, dtype: str, threads: int, n_model: int, n_beh: int) -> dict:
    import torch

    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig

    torch.set_num_threads(threads)
    ag = MBRLAgent(MBRLConfig(urdf=system, model=model, dtype=dtype, random_episodes=1, threads=threads))
    ag.collect_random()
    ag.learn_model(50)
    ag.learn_behaviour(3)
    t = time.perf_counter()
    ag.learn_model(n_model)
    tm = (time.perf_counter() - t) / n_model
    t = time.perf_counter()
    ag.learn_behaviour(n_beh)
    tb = (time.perf_counter() - t) / n_beh
    t = time.perf_counter()
    ag.run_episode("explore", 1)
    te = time.perf_counter() - t
    return {"model": tm, "behaviour": tb, "env": te, "episode": 1e4 * tm + 1e3 * tb + te,
            "threads": torch.get_num_threads()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--systems", nargs="+", default=["acrobot"])
    p.add_argument("--models", nargs="+", default=["lnn", "dnn"])
    p.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--model-batches", type=int, default=500)
    p.add_argument("--behaviour-batches", type=int, default=30)
    p.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        system, model, dtype, threads = args.child
        print("RESULT " + json.dumps(child(system, model, dtype, int(threads), args.model_batches,
                                            args.behaviour_batches)))
        return
    print("| system | model | dtype | model batch ms (1 / 2 threads) | behaviour batch ms (1 / 2) | "
          "episode s (1 / 2) | 1 thread / 2 threads (episode; range over rounds) |")
    print("|---|---|---|---|---|---|---|")
    for system in args.systems:
        for model in args.models:
            for dtype in args.dtypes:
                res = {1: [], 2: []}
                for k in range(args.rounds):
                    for threads in ((1, 2) if k % 2 == 0 else (2, 1)):
                        out = subprocess.run([sys.executable, __file__, "--child", system, model, dtype, str(threads),
                                              "--model-batches", str(args.model_batches), "--behaviour-batches",
                                              str(args.behaviour_batches)], capture_output=True, text=True,
                                             check=True)
                        line = next(ln for ln in out.stdout.splitlines() if ln.startswith("RESULT "))
                        res[threads].append(json.loads(line[7:]))
                med = {t: {k: statistics.median(r[k] for r in res[t]) for k in ("model", "behaviour", "episode")}
                       for t in res}
                ratios = [a["episode"] / b["episode"] for a, b in zip(res[1], res[2])]
                print(f"| {system} | {model} | {dtype} | {1e3 * med[1]['model']:.2f} / {1e3 * med[2]['model']:.2f} | "
                      f"{1e3 * med[1]['behaviour']:.1f} / {1e3 * med[2]['behaviour']:.1f} | "
                      f"{med[1]['episode']:.0f} / {med[2]['episode']:.0f} | "
                      f"{med[1]['episode'] / med[2]['episode']:.2f}x ({min(ratios):.2f}–{max(ratios):.2f}) |",
                      flush=True)


if __name__ == "__main__":
    main()
