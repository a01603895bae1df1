"""Where does a trained policy leave the links?  Replays a run's final deterministic policy.

    .venv/bin/python benchmarks/policy_pose.py RUN_DIR [RUN_DIR ...] [--episodes 3] [--seed 0]

RUN_DIR: an MBRL (`physmbrl train`) or SAC (`physmbrl sac`) run directory with a checkpoint.
Episodes start from the task's initial states (hanging down, seeded). Prints per run the
return of each episode and, over the second half of the episodes, per link the mean of
(1 + cos of its absolute angle) / 2 (1: upright, 0: hanging), the mean |angular rate| of each
link, the mean of each reward factor (upright, small velocity, centred) and the cart positions.
A return near 500 on a two-link system with one link at 0 and the other at 1 is a policy that
balances one link and leaves the other hanging, not half of a swing-up. For an MBRL run it also
prints the exploration noise its behaviour policy adds in those states (the actor's std before
the tanh, median and 10-90 % range): a policy stuck at such a pose with a std of a few hundredths
explores almost nothing.
"""

import argparse

import numpy as np
import torch

from physmbrl.analysis.policies import load_policy
from physmbrl.env import PhysmbrlEnv


def rollout(env: PhysmbrlEnv, policy, seed: int) -> tuple[float, np.ndarray, np.ndarray]:
    """(return, q (T, n), v (T, n)) of one episode of the deterministic policy."""
    obs, _ = env.reset(seed=seed)
    qs, vs, ret, done = [], [], 0.0, False
    while not done:
        with torch.no_grad():
            a = policy(torch.as_tensor(obs, dtype=torch.get_default_dtype())[None]).numpy()[0]
        obs, r, term, trunc, _ = env.step(a.astype(float))
        q, v = env.state
        qs.append(q), vs.append(v)
        ret += r
        done = term or trunc
    return ret, np.array(qs), np.array(vs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode's initial state")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    for path in args.runs:
        lp = load_policy(path)
        policy = lp.policy.to(torch.get_default_dtype()) if hasattr(lp.policy, "to") else lp.policy
        env = PhysmbrlEnv(lp.system)
        task, system = env.task, lp.system
        returns, qs, vs = [], [], []
        for k in range(args.episodes):
            ret, q, v = rollout(env, policy, args.seed + k)
            returns.append(ret)
            half = len(q) // 2
            qs.append(q[half:]), vs.append(v[half:])
        q, v = np.concatenate(qs), np.concatenate(vs)
        links = (1.0 + np.cos(system.absolute_angles(q))) * 0.5 if len(system.revolute_idx) else np.zeros((len(q), 0))
        rates = np.abs(v @ system.absolute_angle_matrix.T) if len(system.revolute_idx) else np.zeros((len(q), 0))
        print(f"{path} ({lp.method}): returns {np.round(returns, 1)}")
        print(f"  second halves: per link (1 + cos)/2 {np.round(links.mean(0), 3)}, |rate| {np.round(rates.mean(0), 2)} rad/s")
        print(f"  reward factors: upright {task.upright(q).mean():.3f}, small velocity {task.small_velocity(v).mean():.3f}, "
              f"centred {task.centered(q).mean():.3f}"
              + (f"; cart at {np.round(q[:, system.prismatic_idx].mean(0), 3)} m" if len(system.prismatic_idx) else ""))
        actor = getattr(lp.policy, "actor", None)  # MBRL: the behaviour policy behind the deterministic one
        if actor is not None:
            obs = np.stack([task.observation(qi, vi) for qi, vi in zip(q, v)])
            with torch.no_grad():
                out = actor.net(torch.as_tensor(obs, dtype=next(actor.parameters()).dtype))
            log_std = out[:, actor.action_dim:].clamp(actor.log_std_min, actor.log_std_max)
            std = np.quantile(log_std.exp().double().numpy(), [0.1, 0.5, 0.9])
            print(f"  exploration std (before tanh) in these states: median {std[1]:.3g} (10-90 %: {std[0]:.3g}-{std[2]:.3g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
