"""True trajectories of a trained MBRL run, in the trajectory-dict shape of
:func:`physmbrl.physics.trajectory.load_trajectory` (``system``, ``q``, ``v``, ``action``,
``dt``, ``label``): what ``physmbrl replay RUN_DIR`` shows and its ghosts imagine along.

- :func:`policy_rollout`: one episode of the run's deterministic policy on the true system
  (the environment the run was trained in, a fresh seed).
- :func:`replay_stretch`: a contiguous stretch of the run's replay buffer, what the agent
  actually experienced.

They live in ``analysis`` rather than ``viz`` because nothing here draws: they are the true
side of an imagined-vs-true comparison, computed from a run (``run`` is a
:class:`physmbrl.agents.mbrl.LoadedRun`: ``system``, ``task``, ``policy``, ``replay``), and
any analysis can use them without meshcat.
"""

from __future__ import annotations

import numpy as np


def policy_rollout(run, steps: int | None = None, seed: int = 0) -> dict:
    """One episode of a run's deterministic policy in the true simulator (trajectory dict)."""
    import torch

    from ..env import PhysmbrlEnv

    env = PhysmbrlEnv(run.system, task=run.task)
    steps = int(steps or run.task.episode_length)
    obs, _ = env.reset(seed=seed)
    q, v = env.state
    Q, V, A = [q], [v], []
    p = next(iter(run.policy.parameters()))
    for _ in range(steps):
        with torch.no_grad():
            a = run.policy(torch.as_tensor(obs[None], dtype=p.dtype))[0].cpu().numpy().astype(float)
        obs, *_ = env.step(a)
        q, v = env.state
        Q.append(q), V.append(v), A.append(a)
    return {"system": run.system, "q": np.array(Q), "v": np.array(V), "action": np.array(A),
            "dt": float(env.sim.dt), "label": f"deterministic policy, seed {seed}"}


def replay_stretch(run, episode: int = -1) -> dict:
    """The ``episode``-th contiguous stretch of a run's replay buffer, as a trajectory dict."""
    from ..errors import PhysmbrlError

    rep = {k: np.asarray(v) for k, v in run.replay.items()}
    if len(rep.get("obs", ())) == 0:
        raise PhysmbrlError("the run's replay buffer is empty")
    obs, nxt = rep["obs"].astype(float), rep["next_obs"].astype(float)
    # Episodes are contiguous: a transition whose next_obs is not the following obs ends one.
    cont = np.all(np.isclose(nxt[:-1], obs[1:], rtol=0, atol=1e-9), axis=1)
    ends = np.flatnonzero(~cont) + 1
    bounds = list(zip([0, *ends], [*ends, len(obs)]))
    if not -len(bounds) <= episode < len(bounds):
        raise PhysmbrlError(f"--episode {episode}: the replay buffer holds {len(bounds)} contiguous stretch(es)")
    a, b = bounds[episode]
    task = run.task
    q, v = task.state_from_observation(np.vstack([obs[a:b], nxt[b - 1:b]]))
    k = episode % len(bounds)
    return {"system": run.system, "q": q, "v": v, "action": rep["action"][a:b].astype(float),
            "dt": float(run.system.dt), "label": f"stretch {k} of {len(bounds)} in the replay buffer"}
