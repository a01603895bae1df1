"""Matplotlib figures of imagined vs true rollouts, saved as PNG."""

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
