"""Simulator speed: single env.step (dynamics + reward + observation) and the batched step.

Prints steps/s of PhysmbrlEnv.step for each paper system; states/s at batch 1024 of
PhysmbrlVectorEnv.step (dynamics + reward + observation) on its two backends: the compiled
CasADi RK4 step (default when a C compiler is available) and Pinocchio's abaInParallel
(Simulator.step_batch); the ratio of each to the single-step rate; and, as a baseline
measured in the same run, gymnasium's Acrobot-v1 env.step.

Targets: acrobot env.step >= 15,000 steps/s; batched >= 10x the single rate.

    .venv/bin/python benchmarks/bench_sim.py [--seconds 1.0] [--threads 2]
"""

import argparse
import os
import time
import warnings

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")


def rate(fn, seconds: float, per_call: int = 1) -> float:
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(50):
            fn()
        n += 50
    return n * per_call / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--threads", type=int, default=1, help="threads of abaInParallel")
    args = ap.parse_args()
    import gymnasium as gym

    from physmbrl import paper
    from physmbrl.env import PhysmbrlEnv, PhysmbrlVectorEnv

    g = gym.make("Acrobot-v1").unwrapped
    g.reset(seed=0)
    base = rate(lambda: g.step(1), args.seconds)
    print(f"baseline gymnasium Acrobot-v1 env.step: {base:,.0f} steps/s\n")
    print(f"{'system':<10} {'env.step [steps/s]':>19} {'vs Acrobot-v1':>14} "
          f"{'vector casadi [states/s]':>25} {'/single':>8} {'vector pinocchio [states/s]':>28} {'/single':>8}")
    for name in paper.SYSTEMS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = PhysmbrlEnv(name)
        env.reset(seed=0)
        a = np.zeros(env.action_space.shape)
        env.step(a)

        def one():
            env.step(a)
            if env._t >= 1000:
                env.reset()

        single = rate(one, args.seconds)
        rates = []
        for backend in ("casadi", "pinocchio"):
            venv = PhysmbrlVectorEnv(name, args.batch, backend=backend, threads=args.threads)
            venv.reset(seed=0)
            A = np.zeros((args.batch, env.system.n_actuators))
            rates.append(rate(lambda: venv.step(A), args.seconds, args.batch))
        print(f"{name:<10} {single:>19,.0f} {single / base:>13.2f}x "
              f"{rates[0]:>25,.0f} {rates[0] / single:>7.1f}x {rates[1]:>28,.0f} {rates[1] / single:>7.1f}x")

if __name__ == "__main__":
    main()
