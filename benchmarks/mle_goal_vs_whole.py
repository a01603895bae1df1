"""Finite-time MLE of trained policies cut at the goal step (as `physmbrl report`) against the
same estimate over the whole episode (`FiniteTimeMLE.whole_episode`).

    .venv/bin/python benchmarks/mle_goal_vs_whole.py RUN_DIR [RUN_DIR ...] [--episodes 5] [--seed 0]

RUN_DIR: a finished MBRL or SAC run directory (copy runs still training elsewhere first). Prints
per run the goal steps t*, the per-episode and mean estimates to t* and over the whole episode.
"""

import argparse

import numpy as np
import torch

from physmbrl.analysis.finite_time import finite_time_mle
from physmbrl.analysis.policies import load_policy


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=5, help="episodes per run (the report's default)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the initial states (the report's default)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    for run in args.runs:
        lp = load_policy(run)
        r = finite_time_mle(lp.system, lp.policy, episodes=args.episodes, seed=args.seed)
        t = r.goal_step * lp.system.dt
        print(f"{run}: t* {t.min():.2f}-{t.max():.2f} s, reached {int(np.sum(r.reached))}/{len(r.reached)}; "
              f"MLE to t* {np.round(r.mle, 3)} mean {np.mean(r.mle):+.3f}; "
              f"whole episode {np.round(r.whole_episode, 3)} mean {np.mean(r.whole_episode):+.3f} 1/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
