"""Lower bound of a behaviour batch: only its 256-wide float64 matrix products, back to back.

A behaviour batch at the paper's hyperparameters (batch 64, T = 16, actor and critics
256-256) needs these products whatever code surrounds them:

- actor: 16 steps at batch 64 of the 256x256 layer forward, its input gradient and its
  weight gradient;
- critic on the 1024 imagined states: forward, input gradient of the 256x256 layer (for the
  first layer's weights) and weight gradient;
- target critic on the 1024 next states: forward and input gradient.

The input and output layers (obs -> 256, 256 -> 2m or 1) and the dynamics and reward models
are left out, so this is a floor, not an estimate.  Printed with the same-run time of a real
DNN behaviour batch (the backend's per-batch ``behaviour_step``: the native backend's where the
kernel builds, else ``MBRLAgent.behaviour_step``) for comparison.

    .venv/bin/python benchmarks/gemm_floor.py [--system acrobot] [--repeats 10]
"""

from __future__ import annotations

import argparse

import torch

from bench_mbrl import best_time  # same directory: best-of-repeats CPU time per call


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--system", default="acrobot")
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args()
    torch.set_num_threads(1)
    d, B, T, H = torch.float64, 64, 16, 256
    g = torch.Generator().manual_seed(0)
    W = torch.randn(H, H, dtype=d, generator=g)
    xs = [torch.randn(B, H, dtype=d, generator=g) for _ in range(T)]
    X = torch.randn(B * T, H, dtype=d, generator=g)

    def products():
        for x in xs:                      # actor forward, 16 steps
            x @ W.t()
        for x in xs:                      # actor backward: input and weight gradients
            x @ W
            x.t() @ x
        X @ W.t()                         # critic forward
        X @ W.t()                         # target critic forward
        X @ W                             # critic: input gradient of the 256x256 layer
        X.t() @ X                         # critic: weight gradient
        X @ W                             # target critic: input gradient

    flops = 2 * H * H * (3 * B * T + 5 * B * T)
    t_gemm = best_time(products, 5, args.repeats)

    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig

    ag = MBRLAgent(MBRLConfig(urdf=args.system, model="dnn", random_episodes=1, dtype="float64"))  # as the floor
    ag.collect_random()
    idx = torch.randint(len(ag.replay), (B,), generator=g)
    s0 = ag.replay.obs[idx]
    eps = torch.randn(T, B, ag.action_dim, generator=g, dtype=ag.dtype)
    ag.dynamics.requires_grad_(False)
    ag.reward_model.requires_grad_(False)
    steps = ag.backend if ag.backend.name == "native" else ag  # the backend's per-batch step
    t_beh = best_time(lambda: steps.behaviour_step(s0, eps), 3, args.repeats)
    print(f"torch {torch.__version__}, 1 thread, float64")
    print(f"256-wide products of one behaviour batch: {flops / 1e9:.2f} GFLOP in {1e3 * t_gemm:.1f} ms "
          f"({flops / t_gemm / 1e9:.1f} GFLOP/s)")
    print(f"DNN behaviour batch ({args.system}), same run: {1e3 * t_beh:.1f} ms = {t_beh / t_gemm:.2f}x the floor")
    print(f"DNN episode floor (1e3 x products): {t_gemm * 1e3:.1f} s before model batches and env steps "
          f"(for the paper's code, run benchmarks/bench_vs_paper.py)")


if __name__ == "__main__":
    main()
