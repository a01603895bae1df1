"""Throughput of the CasADi-compiled batched RK2 step against a Python loop over pin.aba.

For each system: states/s of ``compile_step(system, "rk2").step(S, A)`` at batch 10,000
(one mapped call), and in the same run the baseline: a Python loop of
``Simulator(system, integrator="rk2").step`` (two ``pin.aba`` calls per state).  Also
printed for reference: the compiled step with its AD Jacobians, and Pinocchio's own
batched step (``Simulator.step_batch``, ``abaInParallel`` on one thread).

Target (issue 3): compiled >= 50x the loop.  Compilation happens once (cached on disk,
``$PHYSMBRL_CACHE``), before timing.

    .venv/bin/python benchmarks/bench_casadi_step.py [--batch 10000] [--seconds 1.0] [--systems acrobot ...]
"""

import argparse
import os
import time
import warnings

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")


def rate(fn, seconds: float, per_call: int) -> float:
    """States per second of ``fn`` (called repeatedly for about ``seconds``); best of 3 chunks."""
    fn()
    best = 0.0
    for _ in range(3):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            dt = time.perf_counter() - t0
            if dt >= seconds / 3:
                break
        best = max(best, n * per_call / dt)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=10_000)
    ap.add_argument("--loop", type=int, default=200, help="states per call of the Python-loop baseline")
    ap.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    ap.add_argument("--systems", nargs="*", default=None)
    args = ap.parse_args()

    from physmbrl.env import PAPER_SYSTEMS, load_system
    from physmbrl.sim import Simulator
    from physmbrl.symbolic import compile_step

    rng = np.random.default_rng(0)
    print(f"batch {args.batch}; states/s (best of 3 over {args.seconds:g} s); compiled step "
          f"includes numpy in/out")
    print(f"{'system':<10} {'compile s':>9} {'loop pin.aba':>13} {'compiled':>11} {'ratio':>7} "
          f"{'+jacobians':>11} {'pin batched':>12}")
    ratios = []
    for name in args.systems or PAPER_SYSTEMS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            s = load_system(name)
        n, B = s.n, s.actuation_matrix
        t0 = time.perf_counter()
        cs = compile_step(s, "rk2", compile=True)
        t_compile = time.perf_counter() - t0
        S = np.concatenate([rng.uniform(-np.pi, np.pi, (args.batch, n)),
                            rng.standard_normal((args.batch, n))], axis=1)
        A = rng.uniform(-1, 1, (args.batch, s.n_actuators))
        sim = Simulator(s, integrator="rk2", threads=1)
        Q, V, TAU = S[:, :n].copy(), S[:, n:].copy(), A @ B.T
        L = min(args.loop, args.batch)

        def loop():
            for k in range(L):
                sim.step(Q[k], V[k], TAU[k])

        r_loop = rate(loop, args.seconds, L)
        r_comp = rate(lambda: cs.step(S, A), args.seconds, args.batch)
        r_jac = rate(lambda: cs.jacobians(S, A), args.seconds, args.batch)
        r_pin = rate(lambda: sim.step_batch(Q, V, TAU, check=False), args.seconds, args.batch)
        ratio = r_comp / r_loop
        ratios.append(ratio)
        print(f"{name:<10} {t_compile:>9.2f} {r_loop:>13.3g} {r_comp:>11.3g} {ratio:>6.0f}x "
              f"{r_jac:>11.3g} {r_pin:>12.3g}")
    print(f"min ratio {min(ratios):.0f}x (target >= 50x): {'PASS' if min(ratios) >= 50 else 'FAIL'}")


if __name__ == "__main__":
    main()
