"""followable_only: spinning transitions stay in the replay but are never sampled."""

from __future__ import annotations

import numpy as np
import torch

from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig
from physmbrl.agents.mbrl.buffer import ReplayBuffer
from physmbrl.analysis.trajectory_check import rk2_step_misses
from physmbrl.physics.sim import Simulator
from tiny import tiny

TINY = tiny(model_batches=5, behaviour_batches=2, heldout_every=0, actor_hidden=(16, 16), critic_hidden=(16, 16),
            dtype="float64")


def _transitions(agent, speeds, rng):
    """One true RK4 step from states whose joints turn at the given speeds."""
    sys_, task = agent.system, agent.task
    n = len(speeds)
    q = rng.uniform(-np.pi, np.pi, (n, sys_.n))
    v = np.asarray(speeds, float)[:, None] * np.ones((n, sys_.n))
    a = rng.uniform(-1, 1, (n, agent.action_dim))
    r = Simulator(sys_).step_batch(q, v, sys_.torques(a), check=False)
    return task.observation(q, v), a, np.zeros(n), task.observation(r.q, r.v), q, v, r.v


def test_mask_is_rk2_step_misses_and_sampling_avoids_them():
    rng = np.random.default_rng(0)
    agent = MBRLAgent(MBRLConfig(urdf="acrobot", model="lnn", followable_only=True, **TINY))
    agent.replay = ReplayBuffer(1000, agent.obs_dim, agent.action_dim, torch.float64)
    speeds = [0.5] * 20 + [150.0] * 20
    o, a, r, o1, q, v, v1 = _transitions(agent, speeds, rng)
    agent._store(o, a, r, o1)
    miss = rk2_step_misses(agent.system, q, v, agent.system.torques(a), v1)
    assert miss[20:].all() and not miss[:20].any()  # the spinning ones, and only they
    assert torch.equal(agent.replay.followable[:40], torch.as_tensor(~miss))
    idx = agent.replay.sample_indices(50, 64, torch.Generator().manual_seed(1), followable_only=True)
    assert set(idx.unique().tolist()) <= set(range(20)) and len(idx.unique()) == 20
    idx = agent.replay.sample_indices(50, 64, torch.Generator().manual_seed(1), followable_only=False)
    assert (idx >= 20).any()


def test_off_samples_exactly_as_the_paper_and_on_equals_off_when_all_follow():
    rb = ReplayBuffer(100, 3, 1, torch.float64)
    rb.add(np.zeros((60, 3)), np.zeros((60, 1)), np.zeros(60), np.zeros((60, 3)))
    ref = torch.randint(60, (4, 8), generator=torch.Generator().manual_seed(3))
    for only in (False, True):
        assert torch.equal(rb.sample_indices(4, 8, torch.Generator().manual_seed(3), only), ref)
    rb.followable[:60] = False  # none follows: all are drawn rather than none
    assert torch.equal(rb.sample_indices(4, 8, torch.Generator().manual_seed(3), True), ref)


def test_mask_survives_checkpoints_and_old_checkpoints_read_as_followable():
    rb = ReplayBuffer(10, 2, 1, torch.float64)
    rb.add(np.ones((6, 2)), np.ones((6, 1)), np.ones(6), np.ones((6, 2)), followable=[1, 0, 1, 0, 1, 1])
    back = ReplayBuffer(10, 2, 1, torch.float64)
    back.load_state_dict(rb.state_dict())
    assert back.followable[:6].tolist() == [True, False, True, False, True, True]
    old = {k: v for k, v in rb.state_dict().items() if k != "followable"}
    back.load_state_dict(old)
    assert back.followable.all() and back.unfollowable_count() == 0


def test_ring_overwrite_keeps_mask_aligned():
    rb = ReplayBuffer(4, 1, 1, torch.float64)
    rb.add(np.arange(3)[:, None], np.zeros((3, 1)), np.zeros(3), np.zeros((3, 1)), followable=[0, 1, 1])
    rb.add(np.arange(3, 6)[:, None], np.zeros((3, 1)), np.zeros(3), np.zeros((3, 1)), followable=[1, 0, 1])
    order = rb.in_order()["obs"][:, 0].tolist()
    assert order == [2, 3, 4, 5]
    pos = {int(rb.obs[i, 0]): bool(rb.followable[i]) for i in range(4)}
    assert pos == {2: True, 3: True, 4: False, 5: True}


def test_cli_flag_is_recorded_in_the_config(tmp_path):
    from physmbrl.cli import main
    import json
    argv = ["train", "pendulum", "--model", "dnn", "--followable-only", "--out", str(tmp_path / "r"), "--no-progress",
            "--episodes", "1", "--random-episodes", "1", "--model-batches", "2", "--behaviour-batches", "1",
            "--episode-length", "20", "--eval-episodes", "0"]
    assert main(argv) == 0
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())
    hp = cfg.get("hyperparameters", cfg)
    assert hp["followable_only"] is True
    import csv
    rows = list(csv.DictReader(open(tmp_path / "r" / "metrics.csv")))
    assert "replay_unfollowable" in rows[-1]
