"""Held-out predictions of a torch.compile'd model go through fixed-size chunks."""

import torch

from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig


def test_chunked_prediction_equals_direct_and_uses_fixed_batches():
    ag = MBRLAgent(MBRLConfig(urdf="pendulum", model="dnn", random_episodes=1, episode_length=200))
    ag.collect_random()
    obs, act = ag.replay.obs[:150], ag.replay.action[:150]
    direct = ag.dynamics(obs, act).detach()
    sizes = []
    ag.dynamics.register_forward_pre_hook(lambda mod, args: sizes.append(args[0].shape[0]))
    ag.dynamics.compile = True  # what LNN(compile=True) sets; the DNN stands in, eagerly
    chunked = ag._predict(obs, act)
    assert sizes == [64, 64, 64]  # 150 rows: two full chunks and one padded one
    torch.testing.assert_close(chunked, direct, rtol=0, atol=1e-14)
