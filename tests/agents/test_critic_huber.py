"""--critic-huber: the critic's loss against its closed form, and the option through the CLI."""

import json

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
