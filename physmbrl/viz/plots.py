"""Matplotlib figures saved as PNG: imagined vs true rollouts (replay), a simulated trajectory
(simulate) and the running finite-time Lyapunov estimates (lyapunov)."""

from __future__ import annotations

import numpy as np


def plot_rollout_errors(errors: dict, path: str | None = None, title: str = "", dt: float | None = None):
    """State and energy error against imagination step (from :func:`~physmbrl.viz.ghosts.rollout_errors`).

    Saves a PNG when ``path`` is given; returns the figure.
    """
    import matplotlib
    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    steps = np.asarray(errors["steps"])
    x = steps * dt if dt else steps
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    ax[0].plot(x, errors["state_error"], "o-", ms=3)
    ax[0].set_ylabel("mean ||(dq, dv)||")
    ax[0].set_title("state error")
    ax[1].plot(x, errors["energy_error"], "o-", ms=3, color="C3")
    ax[1].set_ylabel("mean |E_imagined - E_true| [J]")
    ax[1].set_title("energy error")
    for a in ax:
        a.set_xlabel("imagination time [s]" if dt else "imagination step")
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return fig


def plot_trajectory(traj: dict, path: str) -> None:
    """Joint positions and the energy balance of a simulated trajectory (``physmbrl simulate --plot``)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = traj["t"]
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, name in enumerate(traj["joint_names"]):
        ax[0].plot(t, traj["q"][:, i], label=str(name))
    ax[0].set_ylabel("q [rad or m]")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"{traj['system']}: joint positions and energy")
    W = np.concatenate([[0.0], np.cumsum(traj["work"])])
    ax[1].plot(t, traj["energy"] - traj["energy"][0], label="E(t) - E(0)")
    ax[1].plot(t, W, "--", label="W(t) (actuator work)")
    if np.any(traj["dissipated"]):
        D = np.concatenate([[0.0], np.cumsum(traj["dissipated"])])
        ax[1].plot(t, -D, ":", label="-W_diss(t) (joint friction)")
        ax[1].plot(t, W - D, "-.", label="W(t) - W_diss(t)")
    ax[1].set_ylabel("energy [J]")
    ax[1].set_xlabel("time [s]")
    ax[1].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_running_mle(res, title: str, path: str) -> None:
    """The running finite-time MLE estimate of every episode of a
    :class:`~physmbrl.analysis.finite_time.FiniteTimeMLE` (``physmbrl lyapunov --plot``)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    T = res.running.shape[1]
    t = np.arange(1, T + 1) * res.dt
    for e in range(len(res.mle)):
        (line,) = ax.plot(t, res.running[e], lw=1)
        k = res.goal_step[e] - 1
        ax.plot(t[k], res.running[e, k], "o" if res.reached[e] else "x", color=line.get_color())
    ax.axhline(res.mean, color="k", ls="--", lw=1, label=f"mean {res.mean:+.4f} 1/s")
    ax.axhline(0.0, color="grey", lw=0.5)
    lo = np.nanpercentile(res.running[:, min(T - 1, int(0.5 / res.dt)):], 1)
    hi = np.nanpercentile(res.running[:, min(T - 1, int(0.5 / res.dt)):], 99)
    if np.isfinite(lo) and np.isfinite(hi) and hi > lo:
        pad = 0.2 * (hi - lo)
        ax.set_ylim(lo - pad, hi + pad)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("running MLE estimate [1/s]")
    ax.set_title(f"{title}\n(o: goal reached, x: episode end without reaching it)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
