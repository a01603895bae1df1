"""Finite-time MLE of the paper's seven systems: trained policies beside the paper's values.

    .venv/bin/python benchmarks/lyapunov_table.py [--runs runs] [--episodes 10] [--passive-time 100]

1. Every run directory under --runs with a checkpoint.pt (MBRL from `physmbrl train`, SAC from
   `physmbrl sac`) is loaded and its deterministic policy's finite-time MLE measured over
   --episodes episodes (physmbrl.analysis.finite_time.finite_time_mle; goal rule in its docstring).
2. As a reference, labelled "passive": for every system, with zero action,
   (a) the finite-time MLE from the task's initial state (hanging down, 1000 steps; the goal
       is never reached, so the whole episode counts) and
   (b) the standard MLE released at rest from horizontal (first revolute joint at pi/2, the
       others 0, carts at 0) over --passive-time seconds.
3. A hand-designed pendulum swing-up (energy pumping, then PD near the top; NOT trained), to
   show the finite-time MLE and the goal rule on an episode that does reach the goal.
Prints Markdown tables (the ones in docs/results.md).
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from physmbrl.analysis.finite_time import finite_time_mle, system_lyapunov  # noqa: E402
from physmbrl import paper  # noqa: E402
from physmbrl.physics.system import load_system  # noqa: E402

PAPER_MLE = {"reacher": -0.0051, "pendulum": -0.0811, "cartpole": -0.1617, "cart2pole": 0.3241,
             "acrobot": 0.4265, "cart3pole": 0.8099, "acro3bot": 0.6230}


def checkpoint_metrics(run: Path) -> dict:
    """The metrics.csv row of the checkpointed policy (matched by env_steps), else the last row."""
    ck = torch.load(run / "checkpoint.pt", weights_only=True, map_location="cpu")
    steps = (ck.get("counters") or {}).get("env_steps", ck.get("env_steps"))
    f = run / "metrics.csv"
    rows = []
    if f.is_file():
        with open(f, newline="") as fh:
            rows = list(csv.DictReader(fh))
    match = [r for r in rows if steps is not None and r.get("env_steps") == str(steps)]
    row = match[-1] if match else (rows[-1] if rows and steps is None else {})
    return {"env_steps": steps if steps is not None else row.get("env_steps", "?"),
            "eval_return": row.get("eval_return", "?")}


def _fmt1(x) -> str:
    try:
        return f"{float(x):.1f}"
    except (TypeError, ValueError):
        return str(x)


def trained(runs_dir: Path, episodes: int) -> list[dict]:
    from physmbrl.analysis.policies import load_policy
    rows = []
    for ck in sorted(runs_dir.glob("*/checkpoint.pt")):
        run = ck.parent
        try:
            m = checkpoint_metrics(run)  # before loading: training may write a newer checkpoint
            lp = load_policy(run)
            system, policy, method = lp.system, lp.policy, lp.method
        except Exception as err:  # noqa: BLE001
            print(f"skip {run}: {err}", file=sys.stderr)
            continue
        t0 = time.perf_counter()
        res = finite_time_mle(system, policy, episodes=episodes, seed=0)
        rows.append({"system": system.name, "method": method, "run": run.name, "env_steps": m.get("env_steps", "?"),
                     "eval_return": _fmt1(m.get("eval_return", "?")), "mle": res.mean, "std": res.std,
                     "whole": float(np.mean(res.whole_episode)), "whole_std": float(np.std(res.whole_episode)),
                     "reached": f"{int(res.reached.sum())}/{len(res.reached)}",
                     "t_goal": float(np.mean(res.goal_step) * res.dt), "ret": float(np.mean(res.returns)),
                     "wall": time.perf_counter() - t0})
        print(f"{run.name}: {res.summary()}", file=sys.stderr)
    return rows


class EnergySwingUp(torch.nn.Module):
    """Pendulum (obs = [cos q, sin q, v], M = 1, V = g cos q): pump energy towards g, PD near the top."""

    def __init__(self, g=9.8, k=1.0, kp=20.0, kd=4.0, switch=0.9):
        super().__init__()
        self.g, self.k, self.kp, self.kd, self.switch = g, k, kp, kd, switch

    def forward(self, obs):
        c, s, v = obs[:, 0], obs[:, 1], obs[:, 2]
        energy = 0.5 * v ** 2 + self.g * c
        pump = torch.clamp(self.k * (self.g - energy) * v, -1, 1)  # dE/dt = 2 a v
        pd = torch.clamp(-(self.kp * s + self.kd * v) / 2.0, -1, 1)
        return torch.where(c > self.switch, pd, pump)[:, None]


def passive(episodes: int, t_passive: float) -> list[dict]:
    rows = []
    for name in paper.SYSTEMS:
        system = load_system(name)
        t0 = time.perf_counter()
        fin = finite_time_mle(system, None, episodes=episodes, seed=0)
        q0 = np.zeros(system.n)
        q0[system.revolute_idx[0]] = np.pi / 2
        std = system_lyapunov(system, np.concatenate([q0, np.zeros(system.n)]), t_passive, seed=0)
        rows.append({"system": name, "fin": fin.mean, "fin_std": fin.std, "horiz": std.mle,
                     "wall": time.perf_counter() - t0})
        print(f"{name}: passive finite-time {fin.mean:+.4f} +- {fin.std:.4f}, horizontal {std.mle:+.4f} "
              f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default=str(ROOT / "runs"), help="directory of run directories")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--passive-time", type=float, default=100.0, help="seconds for the horizontal release")
    ap.add_argument("--no-passive", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    tr = trained(Path(args.runs), args.episodes)
    print("### Trained policies\n")
    if tr:
        print("| system | method | run | env steps | eval return (training log) | finite-time MLE [1/s] (mean ± std) "
              "| goal reached | mean t* [s] | mean return | MLE over whole episodes | paper |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in tr:
            print(f"| {r['system']} | {r['method']} | {r['run']} | {r['env_steps']} | {r['eval_return']} | "
                  f"{r['mle']:+.4f} ± {r['std']:.4f} | {r['reached']} | {r['t_goal']:.2f} | {r['ret']:.1f} | "
                  f"{r['whole']:+.4f} ± {r['whole_std']:.4f} | {PAPER_MLE.get(r['system'], float('nan')):+.4f} |")
    else:
        print(f"No run with a checkpoint under {args.runs}.")
    sysm = load_system("pendulum")
    ref = finite_time_mle(sysm, EnergySwingUp(sysm.gravity).double(), episodes=args.episodes, seed=0)
    print("\n### Hand-designed pendulum swing-up (energy pumping + PD; not trained, not comparable)\n")
    print("| system | policy | finite-time MLE [1/s] | goal reached | mean t* [s] | mean return "
          "| MLE over whole episodes | paper (trained) |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| pendulum | energy pumping k=1, PD (20, 4) when cos q > 0.9 | {ref.mean:+.4f} ± {ref.std:.4f} | "
          f"{int(ref.reached.sum())}/{len(ref.reached)} | {np.mean(ref.goal_step) * ref.dt:.2f} | "
          f"{np.mean(ref.returns):.1f} | {np.mean(ref.whole_episode):+.4f} ± {np.std(ref.whole_episode):.4f} | "
          f"{PAPER_MLE['pendulum']:+.4f} |")
    if not args.no_passive:
        ps = passive(args.episodes, args.passive_time)
        print("\n### Passive reference (zero action; NOT comparable with the paper's closed-loop values)\n")
        print("| system | paper (trained policies) | passive, finite-time from hanging down (1000 steps) "
              f"| passive, released from horizontal ({args.passive_time:g} s) |")
        print("|---|---|---|---|")
        for r in ps:
            print(f"| {r['system']} | {PAPER_MLE[r['system']]:+.4f} | {r['fin']:+.4f} ± {r['fin_std']:.4f} | "
                  f"{r['horiz']:+.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
