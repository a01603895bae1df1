"""Time MBRL's model-learning and behaviour-learning batches and estimate one episode.

At the paper's hyperparameters (batch 64, T = 16, networks 64/256 wide), float64, one
thread, for acrobot and cart3pole with both dynamics models.  Times are CPU times
(``time.process_time``) of this single-threaded process.  Each batch is timed for the
agent's per-batch step on its backend (the native backend's where the kernel builds: the fast
path; else the agent's own plain-torch step) and for a straightforward paper-style implementation of
the same math (physmbrl.agents.mbrl.reference) *in the same run, interleaved*, so that
the ratio is meaningful on a shared, noisy machine; the best of several repeats is kept.

One episode = N1 = 1e4 model batches + N2 = 1e3 behaviour batches + 1000 environment steps
(stochastic-policy inference and the RK4 simulator).

The comparison with the paper's *published* code (run beside physmbrl in the same run, from a
checkout of it) is ``benchmarks/bench_vs_paper.py``; this script prints no paper numbers.

    .venv/bin/python benchmarks/bench_mbrl.py [--systems acrobot cart3pole] [--models dnn lnn]
"""

from __future__ import annotations

import argparse
import time

import torch


def best_time(fn, n: int, repeats: int) -> float:
    """Best over ``repeats`` of the mean CPU time (process_time) of ``n`` calls: CPU time, not wall
    time, so that other processes on a shared machine distort the numbers less."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time() - t) / n)
    return best


def bench(system: str, model: str, n_model: int, n_beh: int, repeats: int, reference: bool,
          dtype: str = "float64") -> dict:
    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig
    from physmbrl.agents.mbrl.reference import ReferenceMBRL

    ag = MBRLAgent(MBRLConfig(urdf=system, model=model, random_episodes=1, dtype=dtype))
    ag.collect_random()
    ref = ReferenceMBRL(ag) if reference else None
    g = torch.Generator().manual_seed(0)
    idx = torch.randint(len(ag.replay), (64,), generator=g)
    batch = (ag.replay.obs[idx], ag.replay.action[idx], ag.replay.reward[idx], ag.replay.next_obs[idx])
    s0 = ag.replay.obs[idx]
    eps = torch.randn(16, 64, ag.action_dim, generator=g, dtype=ag.dtype)
    steps = ag.backend if ag.backend.name == "native" else ag  # the backend's per-batch steps
    out = {}
    for _ in range(2):  # interleave ours / reference twice, keep the best of each
        ag.dynamics.requires_grad_(True)
        ag.reward_model.requires_grad_(True)
        out["model"] = min(out.get("model", 1e9), best_time(lambda: steps.model_step(*batch), n_model, repeats))
        if ref:
            out["model_ref"] = min(out.get("model_ref", 1e9), best_time(lambda: ref.model_step(*batch), n_model, repeats))
        ag.dynamics.requires_grad_(False)
        ag.reward_model.requires_grad_(False)
        out["beh"] = min(out.get("beh", 1e9), best_time(lambda: steps.behaviour_step(s0, eps), n_beh, repeats))
        if ref:
            out["beh_ref"] = min(out.get("beh_ref", 1e9), best_time(lambda: ref.behaviour_step(s0, eps), n_beh, repeats))
    ag.dynamics.requires_grad_(True)
    ag.reward_model.requires_grad_(True)
    t = time.process_time()
    ag.run_episode("explore", 123)
    out["env"] = time.process_time() - t
    out["episode"] = 1e4 * out["model"] + 1e3 * out["beh"] + out["env"]
    if ref:
        out["episode_ref"] = 1e4 * out["model_ref"] + 1e3 * out["beh_ref"] + out["env"]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--systems", nargs="+", default=["acrobot", "cart3pole"])
    p.add_argument("--models", nargs="+", default=["dnn", "lnn"])
    p.add_argument("--repeats", type=int, default=3, help="repeats per timing (best kept)")
    p.add_argument("--model-batches", type=int, default=50, help="model batches per repeat")
    p.add_argument("--behaviour-batches", type=int, default=3, help="behaviour batches per repeat")
    p.add_argument("--no-reference", action="store_true", help="skip the paper-style reference")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"),
                   help="float32 is an option of `physmbrl train`, not the paper's setting")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), {args.dtype}, batch 64, T = 16")
    hdr = ("system", "model", "model batch ms", "behaviour batch ms", "env 1000 steps s", "episode s",
           "same-run reference (ms, ms, s)", "speed-up vs reference (model, behaviour, episode)")
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    for system in args.systems:
        for model in args.models:
            r = bench(system, model, args.model_batches, args.behaviour_batches, args.repeats, not args.no_reference,
                      args.dtype)
            cells = [system, model, f"{1e3 * r['model']:.2f}", f"{1e3 * r['beh']:.1f}", f"{r['env']:.2f}",
                     f"{r['episode']:.0f}"]
            if "model_ref" in r:
                cells += [f"{1e3 * r['model_ref']:.2f}, {1e3 * r['beh_ref']:.1f}, {r['episode_ref']:.0f}",
                          f"{r['model_ref'] / r['model']:.1f}x, {r['beh_ref'] / r['beh']:.1f}x, "
                          f"{r['episode_ref'] / r['episode']:.1f}x"]
            else:
                cells += ["-", "-"]
            print("| " + " | ".join(cells) + " |", flush=True)
    print("reference = physmbrl.agents.mbrl.reference (a paper-style implementation, same run); against the "
          "paper's published code: benchmarks/bench_vs_paper.py --paper-code DIR")


if __name__ == "__main__":
    main()
