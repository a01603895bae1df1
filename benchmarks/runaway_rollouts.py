"""Which imagined rollouts run away, and where do they start?

From one MBRL checkpoint: imagine ``--trajectories`` rollouts of the run's horizon from start
states drawn uniformly from its replay (as behaviour learning does), with its actor and its
learned dynamics, and compute each rollout's critic loss (0.5 sum_t (V - V_lambda)^2, as the
paper's).  Prints the loss's quantiles, the rollouts that ran away (loss above ``--above`` or not
finite) with their start speed and their speed at every step, and the share of start states
that one RK2 step of the exact dynamics cannot follow (what ``--followable-only`` leaves out),
among the runaways and among all.

    .venv/bin/python benchmarks/runaway_rollouts.py RUN_DIR/checkpoint.pt [--trajectories 12800]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--trajectories", type=int, default=12_800)
    p.add_argument("--above", type=float, default=1e4, help="a rollout's critic loss that counts as a runaway")
    p.add_argument("--seed", type=int, default=5)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    from physmbrl.agents.mbrl.loop import load_run
    from physmbrl.agents.mbrl.networks import lambda_returns
    from physmbrl.runs.checkpoint import read_checkpoint

    ck = read_checkpoint(a.checkpoint)
    ag = load_run(a.checkpoint, checkpoint=ck).agent
    cfg, B, T = ag.cfg, a.trajectories, ag.cfg.horizon
    g = torch.Generator().manual_seed(a.seed)
    idx = torch.randint(ag.replay.size, (B,), generator=g)
    s0 = ag.replay.obs[idx]
    eps = torch.randn(T, B, ag.action_dim, generator=g, dtype=ag.dtype)
    with torch.no_grad():
        S, _ = ag.imagine(s0, eps)
        nxt = S[1:].reshape(T * B, -1)
        v_lam = lambda_returns(ag.reward_model(nxt).reshape(T, B), ag.critic_target(nxt).reshape(T, B),
                               cfg.gamma, cfg.lam)
        d = ag.critic(S[:-1].reshape(T * B, -1)).reshape(T, B) - v_lam
    loss = (0.5 * d * d).sum(0).double().numpy()
    _, v = ag.task.state_from_observation(S.reshape(-1, S.shape[-1]).double().numpy())
    speed = np.abs(v).reshape(T + 1, B, -1).max(axis=2)  # (T+1, B): the fastest joint
    miss = ag._rk2_misses(ag.replay.obs[idx].double().numpy(), ag.replay.action[idx].double().numpy(),
                          ag.replay.next_obs[idx].double().numpy())
    bad = ~np.isfinite(loss) | (loss > a.above)
    finite = loss[np.isfinite(loss)]
    print(f"{a.checkpoint}: learning episode {ck['counters']['episode']}; {B} imagined rollouts of {T} steps "
          f"from replay starts")
    print("critic loss per rollout, quantiles 50/90/99/99.9 %: "
          + ", ".join(f"{x:.3g}" for x in np.percentile(finite, [50, 90, 99, 99.9])) + f"; largest {finite.max():.3g}; "
          f"non-finite {int((~np.isfinite(loss)).sum())}")
    print(f"mean critic loss over all rollouts {np.mean(loss):.3g}; without the runaways {np.mean(loss[~bad]):.3g}")
    print(f"runaways (loss > {a.above:g} or not finite): {int(bad.sum())} of {B} ({bad.mean():.3%})")
    print(f"start speed, quantiles 50/90/99/100 % over all: "
          + ", ".join(f"{x:.0f}" for x in np.percentile(speed[0], [50, 90, 99, 100])) + " rad/s")
    print(f"start states RK2 cannot follow: {miss.mean():.2%} of all, {miss[bad].mean() if bad.any() else 0:.0%} "
          f"of the runaways'")
    for i in np.where(bad)[0][:10]:
        print(f"  rollout {i}: loss {loss[i]:.3g}, RK2 follows its start: {not miss[i]}; speed per step "
              + " ".join(f"{x:.3g}" for x in speed[:, i]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
