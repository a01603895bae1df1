"""DNN and reward models: shapes, action handling, closed-form gradients, factory errors."""

import pytest
import torch

from physmbrl.env import load_system
from physmbrl.models import DNN, RewardModel, make_dynamics_model, observation_dim
from physmbrl.models.mlp import is_relu_mlp, mlp, relu_mlp_l1_backward

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def cart3pole():
    return load_system("cart3pole")


def test_dnn_shapes_and_action_scaling(cart3pole):
    s = cart3pole
    torch.manual_seed(0)
    m = DNN(s)
    assert observation_dim(s) == 11 and m.net[0].in_features == 11 + 2 and m.net[-1].out_features == 11
    assert [l.out_features for l in m.net if isinstance(l, torch.nn.Linear)] == [64, 64, 11]
    assert m.net[0].weight.dtype == torch.float64
    obs = torch.randn(5, 11, dtype=torch.float64)
    a = torch.tensor([[0.5, -0.25]] * 5, dtype=torch.float64)
    out = m(obs, a)
    assert out.shape == (5, 11)
    # the network sees the scaled action (cart 10, third pole 1)
    feats = m.features(obs, a)
    assert torch.allclose(feats[:, 11:], torch.tensor([5.0, -0.25], dtype=torch.float64))
    # actions are clipped to [-1, 1]
    assert torch.equal(m(obs, 3 * torch.ones(5, 2, dtype=torch.float64)), m(obs, torch.ones(5, 2, dtype=torch.float64)))


def test_reward_model_and_float32(cart3pole):
    r = RewardModel(cart3pole, dtype=torch.float32)
    assert r(torch.randn(7, 11)).shape == (7,)
    assert [l.out_features for l in r.net if isinstance(l, torch.nn.Linear)] == [64, 64, 1]


def test_closed_form_l1_gradients_equal_autograd():
    torch.manual_seed(1)
    net = mlp(9, (64, 32), 5)
    assert is_relu_mlp(net) and not is_relu_mlp(mlp(3, (4,), 1, activation="softplus"))
    x, y = torch.randn(64, 9, dtype=torch.float64), torch.randn(64, 5, dtype=torch.float64)
    loss = (net(x) - y).abs().mean()
    loss.backward()
    ref = [p.grad.clone() for p in net.parameters()]
    for p in net.parameters():
        p.grad = torch.full_like(p, 123.0)  # written, not accumulated
    loss2 = relu_mlp_l1_backward(net, x, y)
    assert float(loss2) == pytest.approx(float(loss), abs=1e-15)
    for g, p in zip(ref, net.parameters()):
        torch.testing.assert_close(p.grad, g, atol=1e-14, rtol=0)


def test_factory(cart3pole):
    assert isinstance(make_dynamics_model("dnn", cart3pole, hidden=(8, 8)), DNN)
    with pytest.raises(ValueError, match="unknown dynamics model 'foo'"):
        make_dynamics_model("foo", cart3pole)
    lnn = make_dynamics_model("lnn", cart3pole)
    obs = torch.zeros(2, 11, dtype=torch.float64)
    obs[:, 1] = obs[:, 3] = obs[:, 5] = 1.0  # cos = 1
    assert lnn(obs, torch.zeros(2, 2, dtype=torch.float64)).shape == (2, 11)
