"""Quality of a trained run's imagined trajectories (the paper's section "Imaginary Trajectories").

For a trained MBRL run (:func:`analyze_run`):

1. ``n_starts`` (10,000) start observations are drawn uniformly, with replacement, from the
   run's replay buffer (``numpy.random.default_rng(seed)``).
2. From each, a ``horizon`` (16) step trajectory is *imagined* with the run's learned
   dynamics model and its actor: ``a_t = pi(o_t)``, ``o_{t+1} = model(o_t, a_t)``, the actor
   deterministic (tanh of its mean; the training-time noise is left out so that the
   measurement is repeatable).
3. The true trajectory starts at the same state and is stepped with the *same* actions
   (clipped as the environment does) by the exact Ralston RK2 step compiled from the
   Pinocchio model (:mod:`physmbrl.physics.symbolic`).
   Where that reference cannot be trusted (:func:`reference_agrees`: its velocities leave
   the environment's own RK4 step's by more than ``REFERENCE_RTOL``, or turn non-finite; a
   policy that spins a link at 150 rad/s takes dt = 0.01 s outside RK2's stable range), the
   start is left out of the state and trajectory errors, and counted (``n_unreliable``).
4. Per time step t = 1..T, means over the starts of
   - the energy error |E(s_t) - E(s_{t-1}) - W_{t-1}| on the imagined trajectory (W the
     actuators' work over the step, zero-order hold), beside the same quantity on the true
     trajectory (the RK2 integrator's own residual: the floor);
   - the L1 state error sum_k |o^model_{t,k} - o^true_{t,k}| in observation coordinates;
   and the trajectory error, the sum of the state errors over the horizon (mean over starts).
5. The dynamics error (mean absolute error per observation component, as the training loss)
   and the reward error (mean |r_hat - r|) on the run's held-out transitions (every 50th
   environment transition, never trained on).  Runs with no held-out buffer fall back to the
   newest 10 % of the replay (``heldout_source = "replay-tail"``: these *were* trained on).

Steps 2-4 are :func:`physmbrl.analysis.trajectory_check.compare_trajectories`, called with
the model wrapped in :class:`Predictor`: a :class:`~physmbrl.models.base.DynamicsModel`'s own
``predict`` (the LNN differentiates V and L in forward mode inside it, which needs no graph),
or any other torch callable under ``torch.no_grad``.
"""

from __future__ import annotations

import csv
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .trajectory_check import REFERENCE_RTOL, reference_agrees  # noqa: F401  (re-exported: step 3)

N_STARTS = 10_000
HORIZON = 16

PER_STEP_FIELDS = ["run", "system", "method", "t", "time_s", "state_error", "state_error_std", "energy_error",
                   "energy_error_std", "energy_error_true", "energy_error_cumulative"]
SUMMARY_FIELDS = ["run", "system", "method", "n_starts", "horizon", "trajectory_error", "trajectory_error_std",
                  "state_error_final", "energy_error_mean", "energy_error_true_mean", "dynamics_error",
                  "reward_error", "n_heldout", "heldout_source", "env_steps", "n_unreliable"]


@dataclass
class ImaginationResult:
    """Per-step arrays (length T) and scalars of one run's imagination analysis."""

    run: str
    system: str
    method: str
    dt: float
    state_error: np.ndarray
    state_error_std: np.ndarray
    energy_error: np.ndarray
    energy_error_std: np.ndarray
    energy_error_true: np.ndarray
    energy_error_cumulative: np.ndarray
    trajectory_error: float
    trajectory_error_std: float
    dynamics_error: float
    reward_error: float
    n_starts: int
    n_heldout: int
    heldout_source: str
    env_steps: int | None = None
    n_unreliable: int = 0  # starts left out: the RK2 reference failed there (reference_agrees)
    extra: dict = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        return len(self.state_error)

    def per_step_rows(self) -> list[dict]:
        return [{"run": self.run, "system": self.system, "method": self.method, "t": t + 1,
                 "time_s": (t + 1) * self.dt, "state_error": self.state_error[t],
                 "state_error_std": self.state_error_std[t], "energy_error": self.energy_error[t],
                 "energy_error_std": self.energy_error_std[t], "energy_error_true": self.energy_error_true[t],
                 "energy_error_cumulative": self.energy_error_cumulative[t]} for t in range(self.horizon)]

    def summary_row(self) -> dict:
        return {"run": self.run, "system": self.system, "method": self.method, "n_starts": self.n_starts,
                "horizon": self.horizon, "trajectory_error": self.trajectory_error,
                "trajectory_error_std": self.trajectory_error_std, "state_error_final": self.state_error[-1],
                "energy_error_mean": float(np.mean(self.energy_error)),
                "energy_error_true_mean": float(np.mean(self.energy_error_true)),
                "dynamics_error": self.dynamics_error, "reward_error": self.reward_error,
                "n_heldout": self.n_heldout, "heldout_source": self.heldout_source,
                "env_steps": "" if self.env_steps is None else self.env_steps, "n_unreliable": self.n_unreliable}


class Predictor:
    """A dynamics model as a plain function of (obs, action): its ``predict`` (the
    :class:`~physmbrl.models.base.DynamicsModel` interface), or ``model(...)`` without a graph
    for any other torch callable."""

    def __init__(self, model):
        self.model = model

    def parameters(self):
        return self.model.parameters() if hasattr(self.model, "parameters") else iter(())

    def __call__(self, obs, action):
        if hasattr(self.model, "predict"):
            return self.model.predict(obs, action)
        import torch
        with torch.no_grad():
            return self.model(obs, action)


def imagined_vs_true(system, dynamics, policy, start_obs, horizon: int = HORIZON, *, task=None, true_step=None,
                     batch: int = 2500):
    """Imagine from ``start_obs`` (B, obs_dim) with (dynamics, policy); compare with the true RK2 step.

    Returns the :class:`~physmbrl.analysis.trajectory_check.TrajectoryComparison` arrays
    concatenated over chunks of ``batch`` starts, as a dict: ``state_error`` (T, B),
    ``energy_error`` (T, B), ``energy_error_true`` (T, B), ``energy_error_cumulative`` (T,)
    (batch mean), ``actions`` (T, B, m), ``reference_ok`` (B,) (:func:`reference_agrees`).
    """
    from ..physics.symbolic import compile_step
    from .trajectory_check import UnreliableReferenceWarning, compare_trajectories

    start_obs = np.asarray(start_obs, dtype=float)
    true_step = true_step or compile_step(system, "rk2")
    model = Predictor(dynamics)
    parts = []
    for i in range(0, len(start_obs), batch):
        with warnings.catch_warnings():  # counted instead (n_unreliable) and left out by the caller
            warnings.simplefilter("ignore", UnreliableReferenceWarning)
            c = compare_trajectories(system, model, start_obs[i:i + batch], policy=policy, horizon=horizon,
                                     task=task, true_step=true_step, policy_input="model")
        parts.append(c)
    w = np.array([p.actions.shape[1] for p in parts], dtype=float)
    return {"state_error": np.concatenate([p.state_error_per_trajectory for p in parts], axis=1),
            "energy_error": np.concatenate([p.energy_error_per_trajectory for p in parts], axis=1),
            "energy_error_true": np.concatenate([p.energy_error_true_per_trajectory for p in parts], axis=1),
            "energy_error_cumulative": sum(wi * p.energy_error_cumulative for wi, p in zip(w, parts)) / w.sum(),
            "actions": np.concatenate([p.actions for p in parts], axis=1),
            "reference_ok": np.concatenate([p.reference_ok for p in parts])}


def heldout_errors(dynamics, reward_model, transitions: dict) -> tuple[float, float]:
    """(dynamics error, reward error): mean |o_hat' - o'| over components and mean |r_hat - r|."""
    import torch
    p = next(iter(dynamics.parameters()), None)
    dtype = p.dtype if p is not None else torch.float64
    t = {k: torch.as_tensor(np.asarray(v), dtype=dtype) for k, v in transitions.items()}
    if len(t["obs"]) == 0:
        return float("nan"), float("nan")
    pred = Predictor(dynamics)(t["obs"], t["action"])
    with torch.no_grad():
        r = reward_model(t["next_obs"]).reshape(-1)
    return (float((pred - t["next_obs"]).abs().mean()), float((r - t["reward"].reshape(-1)).abs().mean()))


def analyze_run(run_dir, n_starts: int = N_STARTS, horizon: int = HORIZON, seed: int = 0, *, true_step=None,
                loaded=None, name: str | None = None) -> ImaginationResult:
    """The imagination analysis of one MBRL run directory (module docstring)."""
    from ..agents.mbrl import load_run

    run = loaded or load_run(run_dir)
    system = run.system
    replay = run.replay
    n_replay = len(replay["obs"])
    if n_replay == 0:
        raise ValueError(f"{run_dir}: the replay buffer is empty")
    rng = np.random.default_rng(seed)
    starts = replay["obs"][rng.integers(0, n_replay, n_starts)]
    res = imagined_vs_true(system, run.dynamics, run.policy, starts, horizon, task=run.task, true_step=true_step)
    held = run.heldout if run.heldout and len(run.heldout.get("obs", [])) else None
    source = "heldout"
    if held is None:
        k = max(1, n_replay // 10)
        held = {key: v[-k:] for key, v in replay.items()}
        source = "replay-tail"
    dyn_err, rew_err = heldout_errors(run.dynamics, run.reward_model, held)
    ok = res["reference_ok"]
    if not ok.any():
        raise ValueError(f"{run_dir}: the RK2 reference diverges from the environment's step at every one of "
                         f"the {len(ok)} replay starts; no trajectory error can be measured")
    state_error = res["state_error"][:, ok]  # the model against a reference that holds
    traj = state_error.sum(axis=0)
    model = getattr(run.config, "model", "lnn")
    env_steps = run.counters.get("env_steps") if getattr(run, "counters", None) else None
    return ImaginationResult(
        run=name or str(run_dir), system=system.name, method=f"mbrl-{model}", dt=system.dt,
        state_error=state_error.mean(axis=1), state_error_std=state_error.std(axis=1),
        energy_error=res["energy_error"].mean(axis=1), energy_error_std=res["energy_error"].std(axis=1),
        energy_error_true=res["energy_error_true"][:, ok].mean(axis=1),
        energy_error_cumulative=res["energy_error_cumulative"], trajectory_error=float(traj.mean()),
        trajectory_error_std=float(traj.std()), dynamics_error=dyn_err, reward_error=rew_err,
        n_starts=int(n_starts), n_heldout=int(len(held["obs"])), heldout_source=source,
        env_steps=None if env_steps is None else int(env_steps), n_unreliable=int((~ok).sum()))


def write_csv(results: list[ImaginationResult], out_dir) -> tuple[Path, Path]:
    """Write ``imagination_per_step.csv`` and ``imagination_summary.csv`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    per, summ = out / "imagination_per_step.csv", out / "imagination_summary.csv"
    with open(per, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=PER_STEP_FIELDS)
        w.writeheader()
        for r in results:
            w.writerows(_fmt(row) for row in r.per_step_rows())
    with open(summ, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=SUMMARY_FIELDS)
        w.writeheader()
        w.writerows(_fmt(r.summary_row()) for r in results)
    return per, summ


def _fmt(row: dict) -> dict:
    return {k: (f"{v:.6g}" if isinstance(v, (float, np.floating)) else v) for k, v in row.items()}


def plot(results: list[ImaginationResult], energy_path, state_path) -> None:
    """'Energy error vs time' and 'state error vs time' (two PNGs), one line per run: DNN and LNN
    runs side by side when given several."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = [plt.subplots(figsize=(6, 4)) for _ in range(2)]
    ax = [figs[0][1], figs[1][1]]
    for r in results:
        t = np.arange(1, r.horizon + 1) * r.dt
        label = f"{r.method} ({Path(r.run).name})" if len(results) > 1 else r.method
        ax[0].plot(t, r.energy_error, marker=".", label=label)
        ax[1].plot(t, r.state_error, marker=".", label=label)
    floor = results[0]
    ax[0].plot(np.arange(1, floor.horizon + 1) * floor.dt, floor.energy_error_true, "k--", lw=1,
               label="true RK2 step (integrator floor)")
    ax[0].set_yscale("log")
    ax[0].set_title(f"{floor.system}: energy error vs time")
    ax[0].set_ylabel("|dE - W| per step [J]")
    ax[1].set_title(f"{floor.system}: state error vs time")
    ax[1].set_ylabel("L1 state error")
    for (fig, a), path in zip(figs, (energy_path, state_path)):
        a.set_xlabel("imagined time [s]")
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)


def plot_by_system(results: list[ImaginationResult], out_dir) -> list[Path]:
    """:func:`plot` for each system's runs (all runs of a system in one pair of plots), into
    ``out_dir`` as ``energy_error_vs_time[_SYSTEM].png`` and ``state_error_vs_time[_SYSTEM].png``
    (the suffix only when there are several systems); returns the paths written, in order."""
    out = Path(out_dir)
    systems = sorted({r.system for r in results})
    paths = []
    for name in systems:
        group = [r for r in results if r.system == name]
        suffix = "" if len(systems) == 1 else f"_{name}"
        e_png, s_png = out / f"energy_error_vs_time{suffix}.png", out / f"state_error_vs_time{suffix}.png"
        plot(group, e_png, s_png)
        paths += [e_png, s_png]
    return paths
