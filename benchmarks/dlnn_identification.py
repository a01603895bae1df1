"""Can a DLNN identify the damping from a run's replay?  Fits fresh DLNNs on what the replay holds.

    .venv/bin/python benchmarks/dlnn_identification.py RUN_DIR [--batches 100000] [--seed 1]

RUN_DIR: an MBRL run (`physmbrl train`, any model) of a damped system, with a checkpoint. Its
replay buffer, oldest first, is refitted by a fresh DLNN through the agent's own model learning
(the run's system and the paper's hyperparameters: AdamW, batch 64, L1 loss), twice:

- on the whole replay (the run's random episodes included, while they are still in it);
- on its learning episodes only (the random episodes left out), which is what the replay holds
  once the random episodes have left the replay window.

Every 10,000 batches it prints the learned mean D_ii over uniform configurations (what
``physmbrl report``'s damping error measures, :func:`physmbrl.analysis.physics_check.dissipation_errors`),
the mean D_ii at the replay's own configurations, and the Coulomb terms, beside the URDF's.
A policy that holds one pose fills the replay with one region of the configuration space and a
narrow band of speeds: D(q) elsewhere is then unconstrained, and viscous and Coulomb friction
are hard to tell apart.
"""

import argparse
import time

import numpy as np
import torch

from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig, load_run
from physmbrl.analysis.physics_check import dissipation_errors

CHUNK = 10_000


def refit(run, transitions: slice, batches: int, seed: int) -> None:
    cfg = MBRLConfig(urdf=run.config.urdf, model="dlnn", seed=seed, dt=run.config.dt)
    agent = MBRLAgent(cfg)
    rp = run.replay
    agent.replay.add(*(rp[k][transitions] for k in ("obs", "action", "reward", "next_obs")))
    q_seen, v_seen = run.task.state_from_observation(rp["obs"][transitions])
    band = np.quantile(np.abs(v_seen), [0.1, 0.5, 0.9], axis=0).T
    print("  joint speeds |v| 10 / 50 / 90 %: " + "; ".join(f"{np.round(b, 2).tolist()}" for b in band))
    m, t = agent.dynamics, time.time()
    dtype = next(m.parameters()).dtype
    for k in range(batches // CHUNK):
        agent.learn_model(CHUNK)
        e = dissipation_errors(m, agent.system)
        with torch.no_grad():
            D = m.dissipation_matrix(torch.as_tensor(q_seen, dtype=dtype)).double().numpy()
        seen = np.diagonal(D, axis1=1, axis2=2).mean(0)
        f = m.coulomb_coefficients()
        coulomb = "" if f is None else f", Coulomb {np.round(f.detach().double().numpy(), 5).tolist()}"
        print(f"  {(k + 1) * CHUNK:>7} batches: mean D_ii uniform {np.round(e['damping_learned'], 5).tolist()} "
              f"(error {100 * e['damping_error']:.0f} %), at the replay's configurations {np.round(seen, 5).tolist()}"
              f"{coulomb} ({time.time() - t:.0f} s)", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--batches", type=int, default=100_000, help="model batches per fit (multiple of 10,000)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the fresh DLNNs and their batches")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    run = load_run(args.run)
    cfg, system = run.config, run.system
    d = np.asarray(system.friction.damping, float)
    per_episode = len(run.replay["obs"]) // (cfg.random_episodes + run.counters["episode"])
    n, random_part = len(run.replay["obs"]), cfg.random_episodes * per_episode
    print(f"{args.run}: {system.name}, URDF damping {d.tolist()}, Coulomb {np.asarray(system.friction.coulomb).tolist()}; "
          f"replay {n} transitions ({per_episode} per episode)")
    if n >= cfg.replay_size:
        print("  the replay has wrapped: its random episodes are gone, so only the second fit is possible")
    else:
        print(f"fit 1: the whole replay ({n} transitions, the {cfg.random_episodes} random episodes included)")
        refit(run, slice(None), args.batches, args.seed)
    start = random_part if n < cfg.replay_size else 0
    print(f"fit 2: the learning episodes only ({n - start} transitions)")
    refit(run, slice(start, None), args.batches, args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
