"""A controlled derail: inject spinning episodes into a trained run's replay, then train on.

The derail the issue diagnoses starts when an exploration episode spins a link: its transitions
enter the replay, imagined rollouts that start from them run away, the critic's loss explodes,
and the learned physics drifts.  Waiting for a run to spin by chance costs hours per sample; this
script makes the event happen on purpose, at the same moment, for every arm:

1. read one checkpoint of a trained MBRL run (networks, optimisers, replay, RNGs);
2. per arm, rebuild the agent from it with the arm's options (``--followable-only``,
   ``--critic-huber``, ``--bounded-returns``, ``--bounded-speeds``), measure the learned M(q) and dV/dq against Pinocchio, and add
   ``--spins`` episodes of a bang-bang energy pump (every actuated joint at full torque in the
   direction of its velocity), which on the acrobot reaches ~170 rad/s and returns ~245, as the
   campaign's spinning episodes did; the ``control`` arm adds none;
3. train ``--episodes`` learning episodes (the run's own algorithm and seeds from there on) and
   record each one's metrics row; measure M(q) and dV/dq again.

Every arm starts from the same state (each reads the checkpoint afresh, in a process of its
own) and sees the same injected transitions, so the differences between arms are the options'
effects; the run is deterministic, so ``--jobs`` changes nothing but the wall time.  The summary prints, per arm, the skipped behaviour
batches, the largest critic loss, the mean evaluation return and the physics errors after, and
each as a ratio to the ``paper`` arm (the paper's algorithm with the spins) of this same run.

    .venv/bin/python benchmarks/derail_injection.py RUN_DIR/checkpoint.pt --out DIR \\
        [--arms control,paper,followable,huber] [--episodes 8] [--spins 2] [--huber 1.0] [--jobs 2]

Writes DIR/episodes.csv (one row per arm and learning episode) and DIR/summary.md.
"""

from __future__ import annotations

import argparse
import csv
import math
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

ARMS = {  # name: (spins injected?, config overrides)
    "control": (False, {}),
    "paper": (True, {}),
    "followable": (True, {"followable_only": True}),
    "huber": (True, {"critic_huber": None}),  # None: the --huber threshold
    "followable+huber": (True, {"followable_only": True, "critic_huber": None}),
    "bounded-returns": (True, {"bounded_returns": True}),
    "bounded-returns+huber": (True, {"bounded_returns": True, "critic_huber": None}),
    "followable+bounded-returns": (True, {"followable_only": True, "bounded_returns": True}),
    "bounded-speeds": (True, {"bounded_speeds": True}),
    "bounded-speeds+returns": (True, {"bounded_speeds": True, "bounded_returns": True}),
    "followable+bounded-speeds": (True, {"followable_only": True, "bounded_speeds": True}),
}
SUMMARY = ["skipped_behaviour_batches", "max_critic_loss", "mean_eval_return", "mass_matrix_median",
           "mass_matrix_p90", "potential_grad_median", "potential_grad_p90"]


def spin_episode(agent, seed: int) -> dict:
    """One episode of the bang-bang energy pump on the true environment (not the actor)."""
    sys_, task, env = agent.system, agent.task, agent.env
    L = agent.cfg.episode_length
    obs, _ = env.reset(seed=seed)
    O, A, R, N = (np.empty((L, agent.obs_dim)), np.empty((L, agent.action_dim)), np.empty(L),
                  np.empty((L, agent.obs_dim)))
    for t in range(L):
        _, v = task.state_from_observation(obs[None])
        a = np.where(v[0, sys_.actuated_idx] >= 0, 1.0, -1.0)
        nobs, r, _, _, _ = env.step(a)
        O[t], A[t], R[t], N[t] = obs, a, r, nobs
        obs = nobs
    return {"obs": O, "action": A, "reward": R, "next_obs": N}


def physics(agent) -> dict:
    from physmbrl.analysis.physics_check import physics_errors
    return physics_errors(agent.dynamics, agent.system)


def run_arm(name: str, path: str, episodes: int, spins: int, huber: float) -> tuple[list[dict], dict]:
    """One arm, in a process of its own (one torch thread): its metrics rows and its summary."""
    torch.set_num_threads(1)
    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig
    from physmbrl.agents.mbrl.loop import load_run
    from physmbrl.runs.checkpoint import read_checkpoint

    ck = read_checkpoint(path)
    system = load_run(path, checkpoint=ck).system  # the run's own URDF, checked against its hash
    inject, over = ARMS[name]
    cfg = MBRLConfig.from_dict(ck["config"]).on_the_cpu()
    for k, v in over.items():
        setattr(cfg, k, huber if v is None else v)
    cfg.threads = 1
    agent = MBRLAgent(cfg, system=system)
    agent.load_state_dict(ck)
    if cfg.followable_only:  # the mask of what the run stored before (it was trained without it)
        n = agent.replay.size
        agent.replay.followable[:n] = torch.as_tensor(~agent._rk2_misses(
            agent.replay.obs[:n].double().numpy(), agent.replay.action[:n].double().numpy(),
            agent.replay.next_obs[:n].double().numpy()))
    before = physics(agent)
    injected = []
    for k in range(spins if inject else 0):
        ep = spin_episode(agent, seed=10_000 + k)
        miss = agent._rk2_misses(ep["obs"], ep["action"], ep["next_obs"])
        agent._store(ep["obs"], ep["action"], ep["reward"], ep["next_obs"], miss)
        _, v = agent.task.state_from_observation(ep["obs"])
        injected.append({"return": float(ep["reward"].sum()), "max_speed": float(np.abs(v).max()),
                         "rk2_miss_share": float(miss.mean())})
    rows = []
    for _ in range(episodes):
        t0 = time.perf_counter()
        row = agent.train_episode()
        rows.append({"arm": name, **{k: row.get(k) for k in ("episode", "eval_return", "episode_return",
                                                              "critic_loss", "skipped_behaviour_batches",
                                                              "dynamics_loss", "heldout_dynamics_error",
                                                              "max_speed")},
                     "seconds": time.perf_counter() - t0})
        print(f"  {name} ep {row['episode']}: eval {row['eval_return']:.1f}, critic {row['critic_loss']:.3g}, "
              f"skipped {row['skipped_behaviour_batches']}", flush=True)
    after = physics(agent)
    finite = [r["critic_loss"] for r in rows if r["critic_loss"] is not None and math.isfinite(r["critic_loss"])]
    summary = {"arm": name, "injected": injected,
               "skipped_behaviour_batches": sum(r["skipped_behaviour_batches"] for r in rows),
               "max_critic_loss": max(finite) if finite else float("nan"),
               "mean_eval_return": float(np.mean([r["eval_return"] for r in rows])),
               "before": before, **{k: after[k] for k in SUMMARY[3:]}}
    return rows, summary


def ratio(x, base) -> str:
    if not (isinstance(x, float) or isinstance(x, int)) or not base or not math.isfinite(base):
        return "--"
    return f"{x / base:.3g}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="an MBRL run's checkpoint.pt (with its replay and optimisers)")
    p.add_argument("--out", required=True, help="folder for episodes.csv and summary.md")
    p.add_argument("--arms", default="control,paper,followable,huber",
                   help=f"comma-separated, of {', '.join(ARMS)} (default: control,paper,followable,huber)")
    p.add_argument("--episodes", type=int, default=8, help="learning episodes after the injection (default 8)")
    p.add_argument("--spins", type=int, default=2, help="spinning episodes injected (default 2)")
    p.add_argument("--huber", type=float, default=1.0, help="--critic-huber of the huber arms (default 1.0)")
    p.add_argument("--jobs", type=int, default=1, help="arms at a time, one process and one core each (default 1)")
    a = p.parse_args(argv)
    arms = a.arms.split(",")
    bad = [x for x in arms if x not in ARMS]
    if bad:
        p.error(f"--arms: unknown {', '.join(bad)}; choose from {', '.join(ARMS)}")
    from physmbrl.runs.checkpoint import read_checkpoint
    ck = read_checkpoint(a.checkpoint)  # for the summary's header; every arm reads its own copy
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=a.jobs, mp_context=ctx) as pool:
        futures = {name: pool.submit(run_arm, name, a.checkpoint, a.episodes, a.spins, a.huber) for name in arms}
        results = {name: f.result() for name, f in futures.items()}
    all_rows = [row for name in arms for row in results[name][0]]
    sums = {name: results[name][1] for name in arms}
    with open(out / "episodes.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(all_rows[0]))
        w.writeheader()
        w.writerows(all_rows)
    base = sums.get("paper", {})
    first = next(iter(sums.values()))
    spun = "; ".join(f"return {s['return']:.0f}, max |v| {s['max_speed']:.0f} rad/s, RK2 misses "
                     f"{s['rk2_miss_share']:.0%}" for s in sums.get("paper", first)["injected"])
    lines = [f"Start: {a.checkpoint} (learning episode {ck['counters']['episode']}, "
             f"{ck['counters']['env_steps']} steps); {a.episodes} learning episodes per arm; "
             f"{a.spins} spinning episodes injected in every arm but control ({spun}).",
             f"Before (every arm): M(q) error median {first['before']['mass_matrix_median']:.2%} / p90 "
             f"{first['before']['mass_matrix_p90']:.2%}, dV/dq {first['before']['potential_grad_median']:.2%} / "
             f"{first['before']['potential_grad_p90']:.2%}.", "",
             "| arm | " + " | ".join(SUMMARY) + " |", "|---|" + "---|" * len(SUMMARY)]
    for name, s in sums.items():
        lines.append(f"| {name} | " + " | ".join(f"{s[k]:.4g}" for k in SUMMARY) + " |")
    lines += ["", "max_critic_loss is each arm's own loss: the huber arms log the Huber loss, smaller than the "
              "squared one for the same errors."]
    if base:
        lines += ["", "Ratio to the paper arm (same start, same injection, this process):", "",
                  "| arm | " + " | ".join(SUMMARY) + " |", "|---|" + "---|" * len(SUMMARY)]
        for name, s in sums.items():
            lines.append(f"| {name} | " + " | ".join(ratio(s[k], base[k]) for k in SUMMARY) + " |")
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
