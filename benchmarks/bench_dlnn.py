"""The DLNN's learning episode with its dissipation in the native kernel, against the composed
fallback (every RK2 step under autograd, ``accelerator.whole_step = False``) and the plain LNN, in
one process, interleaved.

Each agent runs the real training loop's calls (``learn_model`` in native chunks,
``learn_behaviour``), timed as CPU time (one thread), the best of the repeats and of two
interleaved rounds kept.  Episode = 1e4 model batches + 1e3 behaviour batches + one 1000-step
explore episode.

    .venv/bin/python benchmarks/bench_dlnn.py [--system pendulum_damped] [--dtype float32]
"""

from __future__ import annotations

import argparse
import time

import torch


def best(fn, repeats: int) -> float:
    fn()
    out = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        fn()
        out = min(out, time.process_time() - t)
    return out


def main() -> None:
    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--system", default="pendulum_damped")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--model-batches", type=int, default=200)
    p.add_argument("--behaviour-batches", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    agents = {}
    for name, model in (("dlnn native", "dlnn"), ("dlnn composed", "dlnn"), ("lnn", "lnn")):
        ag = MBRLAgent(MBRLConfig(urdf=args.system, model=model, dtype=args.dtype, random_episodes=2, seed=0))
        if name == "dlnn composed":
            ag.dynamics.accelerator.whole_step = False
        ag.collect_random()
        ag.learn_model(5)  # the optimiser's state, so that the native chunks apply
        agents[name] = ag
    t = {k: {"model": float("inf"), "beh": float("inf")} for k in agents}
    for _ in range(2):
        for name, ag in agents.items():
            t[name]["model"] = min(t[name]["model"], best(lambda: ag.learn_model(args.model_batches), args.repeats)
                                   / args.model_batches)
            t[name]["beh"] = min(t[name]["beh"], best(lambda: ag.learn_behaviour(args.behaviour_batches),
                                                      args.repeats) / args.behaviour_batches)
    for name, ag in agents.items():
        c = time.process_time()
        ag.run_episode("explore", 7)
        t[name]["episode"] = 1e4 * t[name]["model"] + 1e3 * t[name]["beh"] + time.process_time() - c
    print(f"{args.system}, {args.dtype}, one thread, torch {torch.__version__}")
    print("| agent | model batch ms | behaviour batch ms | episode s |")
    print("|---|---|---|---|")
    for name, r in t.items():
        print(f"| {name} | {1e3 * r['model']:.2f} | {1e3 * r['beh']:.1f} | {r['episode']:.1f} |")
    n, c, l = (t[k]["episode"] for k in ("dlnn native", "dlnn composed", "lnn"))
    print(f"episode: native DLNN {c / n:.1f}x faster than the composed DLNN; {n / l:.2f}x the LNN's time")


if __name__ == "__main__":
    main()
