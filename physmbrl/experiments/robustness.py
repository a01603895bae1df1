"""How much a training run derailed, from its metrics rows alone.

The paper's algorithm can skip behaviour batches (a non-finite loss or gradient) and its
evaluation return can dip after it has learned: a spinning exploration episode fills the replay
with transitions one RK2 step cannot follow, and the critic runs away until they leave the
replay window.  These numbers let runs with and without a remedy be compared at a glance.
"""

from __future__ import annotations

import math

import numpy as np

DIP_FRACTION = 0.5  # a dip: an evaluation below this fraction of the running best ...
REACHED_FRACTION = 0.8  # ... once the run has reached this fraction of its overall best
WINDOW = 10  # evaluations in the best and last averages


def trailing_average(x: np.ndarray, w: int) -> np.ndarray:
    """y[t] = mean(x[max(0, t-w+1) : t+1]) (the first points average what exists so far)."""
    c = np.concatenate([[0.0], np.cumsum(x)])
    idx = np.arange(1, len(x) + 1)
    start = np.maximum(idx - w, 0)
    return (c[idx] - c[start]) / (idx - start)


def dips(returns, dip: float = DIP_FRACTION, reached: float = REACHED_FRACTION) -> int:
    """Evaluations below ``dip`` x the running best, counted after the first evaluation that
    reached ``reached`` x the run's overall best."""
    r = np.asarray([x for x in returns if math.isfinite(x)], float)
    if len(r) == 0:
        return 0
    best = r.max()
    if best <= 0:
        return 0
    first = int(np.argmax(r >= reached * best))
    running = np.maximum.accumulate(r)
    return int((r[first + 1:] < dip * running[first + 1:]).sum())


def robustness(rows: list[dict], window: int = WINDOW) -> dict:
    """skipped behaviour (and model) batches, dips, best and last ``window``-evaluation
    averages, the last held-out dynamics error and the wall time of one run's metrics rows."""
    def col(name):
        return [float(r[name]) for r in rows if isinstance(r.get(name), (int, float)) and math.isfinite(r[name])]

    ev = col("eval_return")
    avg = trailing_average(np.asarray(ev, float), window)[window - 1:]  # full windows only
    held = col("heldout_dynamics_error")
    wall = col("wall_time")
    return {
        "skipped_behaviour_batches": int(sum(col("skipped_behaviour_batches"))),
        "skipped_model_batches": int(sum(col("skipped_model_batches"))),
        "dips": dips(ev),
        "evaluations": len(ev),
        "best_average": float(avg.max()) if len(avg) else float("nan"),
        "last_average": float(np.mean(ev[-window:])) if len(ev) >= window else float("nan"),
        "heldout_dynamics_error": held[-1] if held else float("nan"),
        "wall_time_h": wall[-1] / 3600 if wall else float("nan"),
    }
