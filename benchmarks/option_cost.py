"""What does each robustness option cost?  Behaviour learning with it against without it.

For each (system, model), two agents from one seed, one with the paper's algorithm and one with
an option (``--bounded-speeds``, ``--bounded-returns``, ``--critic-huber 1``), each with a
replay of one random episode; ``learn_behaviour(N)`` is timed on each in turn, alternating,
``--rounds`` times, CPU time of this single-threaded process (the native backend's chunk
kernel).  Prints the median of option / paper per case: 1.00 means free.  ``--followable-only``
changes only which indices are drawn, so it is not timed here.

    .venv/bin/python benchmarks/option_cost.py [--systems acrobot cart3pole] [--batches 200] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

OPTIONS = {"--bounded-speeds": {"bounded_speeds": True}, "--bounded-returns": {"bounded_returns": True},
           "--critic-huber 1": {"critic_huber": 1.0}}


def agent(system: str, model: str, **over):
    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig
    ag = MBRLAgent(MBRLConfig(urdf=system, model=model, seed=0, random_episodes=1, **over))
    ag.collect_random()
    ag.learn_behaviour(2)  # the optimiser's state exists: every later batch runs in the chunk kernel
    return ag


def cpu_time(fn) -> float:
    t = time.process_time()
    fn()
    return time.process_time() - t


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--systems", nargs="+", default=["acrobot", "cart3pole"])
    p.add_argument("--models", nargs="+", default=["lnn", "dnn"])
    p.add_argument("--batches", type=int, default=200)
    p.add_argument("--rounds", type=int, default=5)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    print("| system | model | option | option / paper (median of rounds) | paper ms per batch |")
    print("|---|---|---|---|---|")
    for system in a.systems:
        for model in a.models:
            base = agent(system, model)
            others = {name: agent(system, model, **over) for name, over in OPTIONS.items()}
            ratios = {name: [] for name in OPTIONS}
            paper = []
            for _ in range(a.rounds):
                for name, ag in others.items():
                    t0 = cpu_time(lambda: base.learn_behaviour(a.batches))
                    t1 = cpu_time(lambda: ag.learn_behaviour(a.batches))
                    ratios[name].append(t1 / t0)
                    paper.append(t0)
            ms = 1e3 * statistics.median(paper) / a.batches
            for name in OPTIONS:
                print(f"| {system} | {model} | `{name}` | {statistics.median(ratios[name]):.3f} | {ms:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
