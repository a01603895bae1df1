"""A run's true trajectories (physmbrl.analysis.episodes): the replay-buffer stretches and the
deterministic policy's episode that ``physmbrl replay RUN_DIR`` shows."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from physmbrl.analysis.episodes import policy_rollout, replay_stretch
from physmbrl.errors import PhysmbrlError
from physmbrl.physics.system import load_system
from physmbrl.physics.trajectory import simulate
from physmbrl.tasks import SwingUpTask


@pytest.fixture(scope="module")
def pendulum_run():
    """A stand-in LoadedRun: two episodes of 30 and 20 steps in its replay buffer."""
    s = load_system("pendulum")
    task = SwingUpTask(s)
    obs, nxt, act = [], [], []
    for seed, steps in ((0, 30), (1, 20)):
        tr = simulate(s, steps, "sine", seed=seed)
        o = task.observation(tr["q"], tr["v"])
        obs.append(o[:-1]), nxt.append(o[1:]), act.append(tr["action"])
    replay = {"obs": np.vstack(obs), "next_obs": np.vstack(nxt), "action": np.vstack(act)}
    return SimpleNamespace(system=s, task=task, replay=replay, trajs=None)


def test_replay_stretch_splits_at_discontinuities(pendulum_run):
    first = replay_stretch(pendulum_run, 0)
    last = replay_stretch(pendulum_run, -1)
    assert first["q"].shape == (31, 1) and first["action"].shape == (30, 1)
    assert last["q"].shape == (21, 1) and last["label"] == "stretch 1 of 2 in the replay buffer"
    tr = simulate(pendulum_run.system, 20, "sine", seed=1)
    np.testing.assert_allclose(last["q"], tr["q"], atol=1e-12)
    np.testing.assert_allclose(last["v"], tr["v"], atol=1e-12)
    with pytest.raises(PhysmbrlError, match=r"--episode 2: the replay buffer holds 2 contiguous stretch\(es\)"):
        replay_stretch(pendulum_run, 2)


def test_replay_stretch_of_an_empty_buffer_is_refused(pendulum_run):
    empty = SimpleNamespace(**{**vars(pendulum_run), "replay": {"obs": np.zeros((0, 3))}})
    with pytest.raises(PhysmbrlError, match="the run's replay buffer is empty"):
        replay_stretch(empty)


def test_policy_rollout_steps_the_true_system(pendulum_run):
    """A zero policy: the rollout is the passive pendulum from the environment's start."""
    obs_dim = pendulum_run.task.observation(np.zeros(1), np.zeros(1)).shape[-1]
    policy = torch.nn.Linear(obs_dim, 1, dtype=torch.float64)
    torch.nn.init.zeros_(policy.weight), torch.nn.init.zeros_(policy.bias)
    run = SimpleNamespace(**{**vars(pendulum_run), "policy": policy})
    tr = policy_rollout(run, steps=25, seed=4)
    assert tr["q"].shape == (26, 1) and tr["action"].shape == (25, 1) and tr["label"] == "deterministic policy, seed 4"
    np.testing.assert_array_equal(tr["action"], 0.0)
    again = simulate(run.system, 25, q0=tr["q"][0], v0=tr["v"][0])
    np.testing.assert_allclose(tr["q"], again["q"], atol=1e-12)
