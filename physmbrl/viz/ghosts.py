"""Ghost rollouts: a learned model imagining segments of a true trajectory, and their errors.

A replay shows, beside the true robot, *ghosts*: the learned model's predictions from true
states under the true actions.  This module computes them (which segments, the imagined
states, the errors against the truth) with numpy and the task's observation map only;
:mod:`physmbrl.viz.scene` plays them in a meshcat scene.  They are apart because the
computation is used without a scene too: ``physmbrl replay --plot`` and its error table,
:func:`physmbrl.viz.plots.plot_rollout_errors`, the notebooks and the tests.

Ghost ``j`` of ``N`` is re-anchored on the true state every ``horizon`` steps, with
its anchors shifted by ``j * horizon / N`` steps, and between anchors it shows the learned
model's prediction under the *same* actions as the true rollout.  So at every instant there
are ``N`` imaginations of different ages on screen, and a ghost's drift away from the solid
robot is the model's open-loop error over at most ``horizon`` steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class GhostRollout:
    """One imagined rollout: positions ``q`` (H+1, n) from true step ``start`` on."""

    start: int
    q: np.ndarray
    v: np.ndarray | None = None
    ghost: int = 0  # which ghost robot shows it


def ghost_starts(T: int, n_ghosts: int, horizon: int) -> list[tuple[int, int, int]]:
    """(ghost, start, length) of every imagined segment (see the module docstring)."""
    if n_ghosts < 0 or horizon < 1:
        raise ValueError(f"need ghosts >= 0 and horizon >= 1, got {n_ghosts} and {horizon}")
    out = []
    for j in range(n_ghosts):
        off = (j * horizon) // max(n_ghosts, 1)
        anchors = sorted({0, *range(off, T, horizon)})
        for a, b in zip(anchors, anchors[1:] + [T]):
            if b > a:
                out.append((j, a, b - a))
    return out


def imagine_segments(step_fn, task, q, v, actions, segments) -> list[GhostRollout]:
    """Roll a learned model over segments (ghost, start, length) of a true trajectory.

    ``step_fn(obs (B, d), action (B, m)) -> next_obs (B, d)`` works on NumPy arrays;
    observations follow :meth:`SwingUpTask.observation`.  All segments are stepped as one
    batch; a segment shorter than the longest simply stops early.
    """
    if not segments:
        return []
    starts = np.array([s for _, s, _ in segments])
    lengths = np.array([L for _, _, L in segments])
    H = int(lengths.max())
    T = len(actions)
    obs = task.observation(q[starts], v[starts])
    Q = np.empty((len(segments), H + 1, q.shape[1]))
    V = np.empty_like(Q)
    Q[:, 0], V[:, 0] = q[starts], v[starts]
    for h in range(H):
        idx = np.minimum(starts + h, T - 1)
        obs = np.asarray(step_fn(obs, actions[idx]), dtype=float)
        Q[:, h + 1], V[:, h + 1] = task.state_from_observation(obs)
    return [GhostRollout(int(s), Q[i, :L + 1], V[i, :L + 1], int(j))
            for i, (j, s, L) in enumerate(segments)]


def imagine_ghosts(dynamics, task, q, v, actions, n_ghosts: int, horizon: int) -> list[GhostRollout]:
    """The ghosts of a replay: ``n_ghosts`` robots imagining with a learned torch ``dynamics``
    along the true trajectory (q, v, actions), each restarted on the truth every ``horizon``
    steps (:func:`ghost_starts`, :func:`imagine_segments`)."""
    segments = ghost_starts(len(actions), n_ghosts, horizon)
    return imagine_segments(torch_step_fn(dynamics), task, q, v, actions, segments)


def torch_step_fn(dynamics):
    """Wrap a torch dynamics model ``forward(obs, action) -> next_obs`` as a NumPy step."""
    import torch

    p = next(iter(dynamics.parameters()), None)
    dtype = p.dtype if p is not None else torch.float64

    def step(obs, action):
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=dtype)
            a = torch.as_tensor(np.asarray(action, float), dtype=dtype)
            return dynamics(o, a).detach().cpu().numpy().astype(float)

    return step


def simulator_step_fn(system, task, dt: float | None = None, integrator: str = "rk4"):
    """The true simulator as a step on observations (for tests and as a reference)."""
    from ..physics.sim import Simulator
    sim = Simulator(system, dt=dt, integrator=integrator, threads=1)

    def step(obs, action):
        qq, vv = task.state_from_observation(np.asarray(obs, float))
        tau = system.torques(np.asarray(action, float)) if system.n_actuators else np.zeros_like(qq)
        r = sim.step_batch(qq, vv, tau, check=False)
        return task.observation(r.q, r.v)

    return step


def rollout_errors(system, q_true, v_true, ghosts: list[GhostRollout]) -> dict[str, np.ndarray]:
    """State and energy error against the truth as a function of the imagination step.

    Returns ``steps`` (0..H), ``state_error`` (mean over segments of the norm of the
    wrapped position error and velocity error), ``position_error`` and ``velocity_error``
    (the two parts alone), ``energy_error`` (mean |E_imagined - E_true|
    with both energies from the true system), and the ``count`` of segments per step.
    """
    H = max(len(g.q) for g in ghosts) - 1
    se = np.zeros(H + 1)
    pe = np.zeros(H + 1)
    ve = np.zeros(H + 1)
    ee = np.zeros(H + 1)
    cnt = np.zeros(H + 1)
    for g in ghosts:
        L = len(g.q)
        qt, vt = q_true[g.start:g.start + L], v_true[g.start:g.start + L]
        dq = system.wrap(g.q - qt)
        dv = (g.v - vt) if g.v is not None else np.zeros_like(dq)
        se[:L] += np.sqrt((dq ** 2).sum(1) + (dv ** 2).sum(1))
        pe[:L] += np.sqrt((dq ** 2).sum(1))
        ve[:L] += np.sqrt((dv ** 2).sum(1))
        if g.v is not None:
            ee[:L] += np.abs(system.energy(g.q, g.v) - system.energy(qt, vt))
        cnt[:L] += 1
    cnt = np.maximum(cnt, 1)
    return {"steps": np.arange(H + 1), "state_error": se / cnt, "position_error": pe / cnt,
            "velocity_error": ve / cnt, "energy_error": ee / cnt, "count": cnt}
