"""DNN and reward models: shapes, action handling, closed-form gradients, factory errors."""

import pytest
import torch

from physmbrl.physics.system import load_system
from physmbrl.models import DNN, RewardModel, make_dynamics_model
from physmbrl.physics.observation import observation_dim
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
    assert float(loss2) == pytest.approx(loss.item(), abs=1e-15)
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


def _manual_relu_mlp(net, x):
    """Linear -> ReLU -> Linear -> ReLU -> Linear, written out from the module's weights."""
    lin = [m for m in net if isinstance(m, torch.nn.Linear)]
    h = x
    for i, layer in enumerate(lin):
        h = h @ layer.weight.T + layer.bias
        if i < len(lin) - 1:
            h = torch.clamp(h, min=0.0)
    return h


def test_dnn_predicts_the_next_observation_from_obs_and_scaled_action(cart3pole):
    """README: the DNN (64, 64, ReLU) "predicts the next observation directly (from
    observation and scaled action)": its output is the network's output (no obs + delta),
    and the network's input is [obs, clip(a, -1, 1) * scales] (cart3pole: cart 10, third pole 1)."""
    s = cart3pole
    torch.manual_seed(0)
    m = DNN(s)
    d, k = 11, 2
    scales = torch.tensor([10.0, 1.0], dtype=torch.float64)
    obs = torch.randn(32, d, dtype=torch.float64)
    act = torch.empty(32, k, dtype=torch.float64).uniform_(-2.0, 2.0)  # some outside [-1, 1]
    x = torch.cat([obs, act.clamp(-1, 1) * scales], -1)
    with torch.no_grad():
        # 1. Default weights: exactly the written-out ReLU MLP of [obs, scaled clipped action].
        torch.testing.assert_close(m(obs, act), _manual_relu_mlp(m.net, x), atol=1e-12, rtol=0)
        # 2. Hand-set weights that make the network affine, out = A x + b (x through the ReLUs
        #    as relu(x) - relu(-x)): the prediction is known in closed form.
        A = torch.randn(d, d + k, dtype=torch.float64)
        b = torch.randn(d, dtype=torch.float64)
        l1, l2, l3 = (layer for layer in m.net if isinstance(layer, torch.nn.Linear))
        for layer in (l1, l2, l3):
            layer.weight.zero_()
            layer.bias.zero_()
        n_in = d + k
        l1.weight[:n_in] = torch.eye(n_in, dtype=torch.float64)
        l1.weight[n_in:2 * n_in] = -torch.eye(n_in, dtype=torch.float64)
        l2.weight[:2 * n_in, :2 * n_in] = torch.eye(2 * n_in, dtype=torch.float64)
        l3.weight[:, :n_in] = A
        l3.weight[:, n_in:2 * n_in] = -A
        l3.bias.copy_(b)
        torch.testing.assert_close(m(obs, act), x @ A.T + b, atol=1e-12, rtol=0)
        # only the action block of A sees the action, with its scale: a unit action step in
        # the cart's force moves the output by 10 A[:, d], in the third pole's torque by A[:, d+1]
        a0 = torch.zeros(1, k, dtype=torch.float64)
        for j, scale in enumerate((10.0, 1.0)):
            a1 = a0.clone()
            a1[0, j] = 1.0
            torch.testing.assert_close(m(obs[:1], a1) - m(obs[:1], a0), scale * A[:, d + j][None],
                                       atol=1e-12, rtol=0)
        # 3. A constant network predicts that constant whatever the observation: the output is
        #    the next observation itself, not an increment added to obs.
        l3.weight.zero_()
        assert torch.equal(m(obs, act), b.expand(32, d))


def test_reward_model_maps_next_obs_to_a_scalar_through_64_64_1_relu(cart3pole):
    torch.manual_seed(0)
    r = RewardModel(cart3pole)
    assert is_relu_mlp(r.net)
    assert [(l.in_features, l.out_features) for l in r.net if isinstance(l, torch.nn.Linear)] == \
        [(11, 64), (64, 64), (64, 1)]
    x = torch.randn(4, 5, 11, dtype=torch.float64)  # leading dimensions (T, B) are kept
    with torch.no_grad():
        out = r(x)
        assert out.shape == (4, 5)
        torch.testing.assert_close(out, _manual_relu_mlp(r.net, x)[..., 0], atol=1e-12, rtol=0)


def test_reward_model_learns_the_pendulum_swing_up_reward():
    """Fitted with its L1 loss (as in model learning) on the task reward of random pendulum
    states, the reward model's held-out L1 error falls far below the best constant's
    (the median's).  Measured when written: model 0.020 after these 600 steps (0.035 after
    100), the constant 0.23, the untrained model 1.39."""
    import time

    import numpy as np

    from physmbrl.tasks import SwingUpTask

    t0 = time.process_time()
    s = load_system("pendulum")
    task = SwingUpTask(s)
    rng = np.random.default_rng(0)
    N = 6000
    q = rng.uniform(-np.pi, np.pi, (N, 1))
    v = rng.uniform(-30.0, 30.0, (N, 1))
    obs = torch.as_tensor(task.observation(q, v))
    rew = torch.as_tensor(task.reward(q, v))
    assert obs.shape == (N, 3) and rew.shape == (N,) and 0.0 <= float(rew.min()) and float(rew.max()) <= 1.0
    train, test = slice(0, 5000), slice(5000, None)
    torch.manual_seed(0)
    model = RewardModel(s)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(600):
        i = torch.randint(0, 5000, (128,), generator=gen)
        loss = (model(obs[train][i]) - rew[train][i]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        err = float((model(obs[test]) - rew[test]).abs().mean())
    const = float((rew[train].median() - rew[test]).abs().mean())
    assert const > 0.1  # the reward varies: a constant cannot fit it
    assert err < 0.25 * const, (err, const)
    assert time.process_time() - t0 < 30
