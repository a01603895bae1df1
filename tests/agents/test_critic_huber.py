"""--critic-huber: the critic's loss against its closed form, and the option through the CLI."""

import json

import numpy as np

import pytest
import torch

from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig
from tiny import tiny

torch.set_num_threads(1)


def huber_closed_form(d, delta):
    return torch.where(d.abs() <= delta, 0.5 * d * d, delta * (d.abs() - 0.5 * delta))


@pytest.mark.parametrize("delta", [0.0, 0.02, 0.3, 1e6])
def test_critic_loss_is_the_huber_closed_form(delta):
    """sum_t rho(V - V_lambda) / B, with rho the squared error (delta 0) or Huber with threshold
    delta; a delta above every error gives the squared loss."""
    ag = MBRLAgent(MBRLConfig(urdf="pendulum", model="dnn", dtype="float64", critic_huber=delta, backend="torch",
                              **tiny(episode_length=100, horizon=8)))
    ag.collect_random()
    g = torch.Generator().manual_seed(0)
    s0 = ag.replay.obs[torch.randint(len(ag.replay), (32,), generator=g)]
    eps = torch.randn(ag.cfg.horizon, 32, ag.action_dim, generator=g, dtype=ag.dtype)
    S, logp = ag.imagine(s0, eps)
    critic_loss, _ = ag.behaviour_losses(S, logp)
    from physmbrl.agents.mbrl.networks import lambda_returns

    T, B = logp.shape
    nxt = S[1:].reshape(T * B, -1)
    v_lam = lambda_returns(ag.reward_model(nxt).reshape(T, B), ag.critic_target(nxt).reshape(T, B), 0.99, 0.95)
    d = ag.critic(S[:-1].reshape(T * B, -1)).reshape(T, B) - v_lam
    rho = 0.5 * d * d if delta == 0 else huber_closed_form(d, delta)
    torch.testing.assert_close(critic_loss, rho.sum(0).mean(), rtol=1e-12, atol=0)
    if delta == 1e6:
        torch.testing.assert_close(critic_loss, (0.5 * d * d).sum(0).mean(), rtol=1e-12, atol=0)


def test_the_cli_records_it_and_refuses_a_bad_threshold(tmp_path, capsys):
    from physmbrl.cli import main

    def argv(delta, out):
        return ["train", "pendulum", "--model", "dnn", "--critic-huber", delta, "--out", str(out), "--no-progress",
                "--episodes", "1", "--random-episodes", "1", "--model-batches", "5", "--behaviour-batches", "3",
                "--episode-length", "50", "--eval-episodes", "0", "--heldout-every", "0"]

    assert main(argv("1.5", tmp_path / "r")) == 0
    assert json.loads((tmp_path / "r" / "config.json").read_text())["hyperparameters"]["critic_huber"] == 1.5
    capsys.readouterr()
    for bad in ("-1", "nan", "inf"):
        assert main(argv(bad, tmp_path / "bad")) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--critic-huber" in err[0], err
        assert not (tmp_path / "bad").exists()


def test_bounded_returns_clamp_rewards_and_values_to_the_replays_range():
    """--bounded-returns: return_bounds() is the replay's reward range and that over (1 - gamma);
    with a reward model that returns 1e6 everywhere the lambda-returns are those of r_max and of
    the clamped target values."""
    from physmbrl.agents.mbrl.networks import lambda_returns

    ag = MBRLAgent(MBRLConfig(urdf="pendulum", model="dnn", dtype="float64", bounded_returns=True, backend="torch",
                              **tiny(episode_length=100, horizon=8)))
    ag.collect_random()
    r = ag.replay.reward[: ag.replay.size]
    lo, hi = float(r.min()), float(r.max())
    assert ag.return_bounds() == (lo, hi, lo / (1 - 0.99), hi / (1 - 0.99)) and lo < hi
    with torch.no_grad():
        last = ag.reward_model.net[-1]
        last.weight.zero_()
        last.bias.fill_(1e6)
    g = torch.Generator().manual_seed(0)
    s0 = ag.replay.obs[torch.randint(len(ag.replay), (16,), generator=g)]
    eps = torch.randn(8, 16, ag.action_dim, generator=g, dtype=ag.dtype)
    S, logp = ag.imagine(s0, eps)
    critic_loss, actor_loss = ag.behaviour_losses(S, logp)
    nxt = S[1:].reshape(8 * 16, -1)
    v = ag.critic_target(nxt).reshape(8, 16).clamp(lo / 0.01, hi / 0.01)
    expect = lambda_returns(torch.full((8, 16), hi, dtype=torch.float64), v, 0.99, 0.95)
    torch.testing.assert_close(actor_loss, -(expect - ag.cfg.entropy_weight * logp).sum(0).mean(), rtol=1e-12, atol=0)
    assert torch.isfinite(critic_loss)


def test_bounded_returns_need_a_discount_below_one():
    with pytest.raises(ValueError, match="--bounded-returns .* --gamma below 1"):
        MBRLConfig(urdf="pendulum", bounded_returns=True, gamma=1.0).validate()


def test_bounded_speeds_are_the_replays_largest_and_infinite_bounds_change_nothing():
    """state_bounds(): +- the largest |v_j| of the replay's states (decoded by the task, not by
    slicing) for the velocities, infinite for the rest; with infinite bounds the clamped rollout
    is the paper's, bit for bit."""
    ag = MBRLAgent(MBRLConfig(urdf="acrobot", model="lnn", dtype="float64", bounded_speeds=True, backend="torch",
                              **tiny(episode_length=100, horizon=8)))
    ag.collect_random()
    _, v = ag.task.state_from_observation(ag.replay.obs[: ag.replay.size].double().numpy())
    lo, hi = ag.state_bounds()
    assert hi[-2:] == list(np.abs(v).max(0)) and lo[-2:] == list(-np.abs(v).max(0))
    assert all(x == float("inf") for x in hi[:-2]) and all(x == -float("inf") for x in lo[:-2])
    g = torch.Generator().manual_seed(0)
    s0 = ag.replay.obs[torch.randint(len(ag.replay), (16,), generator=g)]
    eps = torch.randn(8, 16, 1, generator=g, dtype=ag.dtype)
    ag._state_bounds = ([-float("inf")] * 6, [float("inf")] * 6)
    S, logp = ag.imagine(s0, eps)
    ag.cfg.bounded_speeds = False
    S0, logp0 = ag.imagine(s0, eps)
    assert torch.equal(S, S0) and torch.equal(logp, logp0)
