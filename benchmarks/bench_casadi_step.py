"""Throughput of the CasADi-compiled batched RK2 step against a Python loop over pin.aba.

For each system: states/s of ``compile_step(system, "rk2").step(S, A)`` at batch 10,000
(one mapped call), and in the same run the baseline: a Python loop of
``Simulator(system, integrator="rk2").step`` (two ``pin.aba`` calls per state).  Also
printed for reference: the compiled step with its AD Jacobians, and Pinocchio's own
batched step (``Simulator.step_batch``, ``abaInParallel`` on one thread).  The
measurements alternate over several rounds (a shared machine's load then slows all alike);
the ratio is of the best wall-clock rates; beside it the median of the per-round ratios and
the ratio of rates per CPU-second of the process (less sensitive to other processes).

Target: compiled >= 50x the loop.  Compilation happens once (cached on disk,
``$PHYSMBRL_CACHE``), before timing.

    .venv/bin/python benchmarks/bench_casadi_step.py [--batch 10000] [--seconds 1.0] [--systems acrobot ...]
"""

import argparse
import os
import time
import warnings

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")


def rate(fn, seconds: float, per_call: int) -> tuple[float, float]:
    """States per second of ``fn`` called repeatedly for about ``seconds``: per wall-clock
    second and per CPU second of this process (all contenders here run on one thread)."""
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n * per_call / dt, n * per_call / max(time.process_time() - c0, 1e-9)


def interleaved(fns: dict, seconds: float, rounds: int) -> dict:
    """Rates of each function over ``rounds`` rounds that alternate between them, so that a
    busy shared machine slows every contender alike: {name: [(wall, cpu) per round]}."""
    for fn, _ in fns.values():
        fn()  # warm up (first mapped call builds the map)
    per_round = {k: [] for k in fns}
    for _ in range(rounds):
        for k, (fn, per_call) in fns.items():
            per_round[k].append(rate(fn, seconds / rounds, per_call))
    return per_round


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=10_000)
    ap.add_argument("--loop", type=int, default=200, help="states per call of the Python-loop baseline")
    ap.add_argument("--seconds", type=float, default=1.0, help="time per measurement (split over rounds)")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds per system")
    ap.add_argument("--systems", nargs="*", default=None)
    args = ap.parse_args()

    from physmbrl import paper
    from physmbrl.physics.system import load_system
    from physmbrl.physics.sim import Simulator
    from physmbrl.physics.symbolic import compile_step

    rng = np.random.default_rng(0)
    print(f"batch {args.batch}; states/s, best of {args.rounds} alternating rounds; compiled step "
          f"includes numpy in/out;\nratio = best/best (wall clock), med = median of per-round ratios, "
          f"cpu = ratio of rates per CPU-second")
    print(f"{'system':<10} {'compile s':>9} {'loop pin.aba':>13} {'compiled':>11} {'ratio':>7} "
          f"{'med':>10} {'cpu':>9} {'+jacobians':>11} {'pin batched':>12}")
    ratios = []
    for name in args.systems or paper.SYSTEMS:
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

        rates = interleaved({"loop": (loop, L), "comp": (lambda: cs.step(S, A), args.batch),
                             "jac": (lambda: cs.jacobians(S, A), args.batch),
                             "pin": (lambda: sim.step_batch(Q, V, TAU, check=False), args.batch)},
                            args.seconds, args.rounds)
        best = {k: max(w for w, _ in v) for k, v in rates.items()}
        best_cpu = {k: max(c for _, c in v) for k, v in rates.items()}
        ratio = best["comp"] / best["loop"]
        round_ratios = np.array([w for w, _ in rates["comp"]]) / np.array([w for w, _ in rates["loop"]])
        ratios.append(ratio)
        print(f"{name:<10} {t_compile:>9.2f} {best['loop']:>13.3g} {best['comp']:>11.3g} {ratio:>6.0f}x "
              f"{np.median(round_ratios):>9.0f}x {best_cpu['comp'] / best_cpu['loop']:>8.0f}x "
              f"{best['jac']:>11.3g} {best['pin']:>12.3g}")
    print(f"min ratio {min(ratios):.0f}x (target >= 50x): {'PASS' if min(ratios) >= 50 else 'FAIL'}")


if __name__ == "__main__":
    main()
