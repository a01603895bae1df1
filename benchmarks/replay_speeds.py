"""Did a run's policy spin the links, and what does that do to its held-out dynamics error?

    .venv/bin/python benchmarks/replay_speeds.py RUN_DIR [RUN_DIR ...] [--fast 50]

RUN_DIR: an MBRL run directory with a checkpoint (its replay and held-out buffers). Prints per run:

- the replay's transitions with max |v| above ``--fast`` rad/s, overall and per tenth of the
  replay (oldest first), and the learning episodes that reached that speed (when the replay
  has not wrapped: each episode stores ``episode_length - episode_length // heldout_every``
  transitions, the rest go to the held-out buffer);
- the held-out dynamics error (mean absolute error per observation component, as
  ``metrics.csv``'s ``heldout_dynamics_error``) of the learned model, split into fast and other
  transitions, beside the same error of the *exact* dynamics stepped by the model's integrator
  (Ralston RK2 at the system's dt, as the LNN and DLNN) and by RK4 (the environment's step).
  Where exact RK2 misses the recorded transition by more than the model does, the held-out
  error there is the integrator's floor, not a learning failure.
"""

import argparse

import numpy as np
import torch

from physmbrl.agents.mbrl import load_run
from physmbrl.physics.sim import Simulator


def _speed(obs: np.ndarray, n: int) -> np.ndarray:
    return np.abs(obs[:, -n:]).max(1)  # the observation ends with all n velocities


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--fast", type=float, default=50.0, help="speed [rad/s or m/s] above which a transition counts as fast")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    for path in args.runs:
        run = load_run(path)
        system, task, cfg, n = run.system, run.task, run.config, run.system.n
        rp, ho = run.replay, run.heldout
        v = np.maximum(_speed(rp["obs"], n), _speed(rp["next_obs"], n))
        fast = v > args.fast
        tenths = [f"{100 * c.mean():.0f}" for c in np.array_split(fast, 10)]
        print(f"{path}: replay {len(v)} transitions, {fast.sum()} ({100 * fast.mean():.1f} %) above {args.fast:g}, "
              f"max {v.max():.1f}; % per tenth: {' '.join(tenths)}")
        per_ep = cfg.episode_length - (cfg.episode_length // cfg.heldout_every if cfg.heldout_every else 0)
        if len(v) < cfg.replay_size and len(v) % per_ep == 0:
            blocks = fast.reshape(-1, per_ep).mean(1)
            spun = [f"{i + 1 - cfg.random_episodes} ({100 * b:.0f} %)" for i, b in enumerate(blocks)
                    if b > 0 and i >= cfg.random_episodes]
            print(f"  learning episodes that reached it (share of their transitions): {', '.join(spun) or 'none'}")
        q, qd = task.state_from_observation(ho["obs"])
        nxt = ho["next_obs"]
        hv = np.maximum(_speed(ho["obs"], n), _speed(nxt, n))
        hf = hv > args.fast
        dtype = next(iter(run.dynamics.parameters())).dtype
        with torch.no_grad():
            pred = run.dynamics.predict(torch.as_tensor(ho["obs"], dtype=dtype),
                                        torch.as_tensor(ho["action"], dtype=dtype)).numpy()
        errors = {"model": np.abs(pred - nxt).mean(1)}
        for integrator in ("rk2", "rk4"):
            r = Simulator(system, integrator=integrator).step_batch(q, qd, system.torques(ho["action"]), check=False)
            with np.errstate(all="ignore"):
                errors[f"exact {integrator.upper()}"] = np.abs(task.observation(r.q, r.v) - nxt).mean(1)

        def part(e, mask):
            return f"{e[mask].mean():.2e}" if mask.any() else "--"
        print(f"  held-out: {len(hv)} transitions, {hf.sum()} fast")
        for name, e in errors.items():
            share = e[hf].sum() / e.sum() if e.sum() > 0 else 0.0
            print(f"    {name:9s} all {e.mean():.2e}  fast {part(e, hf)}  other {part(e, ~hf)}  "
                  f"(fast share of the sum {100 * share:.0f} %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
