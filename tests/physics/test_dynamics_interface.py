"""The DynamicsModel interface (predict, l1_loss_backward, imagine) of every dynamics model.

Each model's methods against the plain autograd computation they stand for: the DNN (its
closed-form ReLU-MLP gradient), the LNN on the native kernel, on the pure-torch kernel, and
with user-supplied L(q), V(q) networks (the generic jvp path); and the native backend's direct
kernel calls for each model (:mod:`physmbrl.backends.native.dynamics`) against them.
"""

import numpy as np
import pytest
import torch

from conftest import load
from physmbrl.agents.mbrl import Actor
from physmbrl.models import DNN, DynamicsModel
from physmbrl.models.lnn import LNN
from physmbrl.backends import accelerate
from physmbrl.backends.native import dynamics
from physmbrl.backends.native.build import build_error, load_extension
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)
DT = torch.float64
B, T = 16, 5


class CholeskyNet(torch.nn.Module):
    """A user-supplied L(q): lower triangular with positive diagonal, from a small MLP."""

    def __init__(self, n):
        super().__init__()
        self.n = n
        self.net = torch.nn.Sequential(torch.nn.Linear(n, 8, dtype=DT), torch.nn.Tanh(),
                                       torch.nn.Linear(8, n * n, dtype=DT))

    def forward(self, q):
        raw = self.net(torch.sin(q)).unflatten(-1, (self.n, self.n))
        diag = torch.nn.functional.softplus(torch.diagonal(raw, dim1=-2, dim2=-1)) + 0.1
        return torch.tril(raw, -1) + torch.diag_embed(diag)


class PotentialNet(torch.nn.Module):
    def __init__(self, n):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(2 * n, 8, dtype=DT), torch.nn.Tanh(),
                                       torch.nn.Linear(8, 1, dtype=DT))

    def forward(self, q):
        return self.net(torch.cat([torch.cos(q), torch.sin(q)], -1))


def make(kind, s):
    torch.manual_seed(0)
    if kind == "dnn":
        return DNN(s)
    if kind == "lnn-native":
        if load_extension() is None:
            pytest.skip(f"no native kernel here: {build_error()}")
        return accelerate(LNN(s), "native", required=True)
    if kind == "lnn-torch":
        return LNN(s)
    return LNN(s, l_net=CholeskyNet(s.n), v_net=PotentialNet(s.n))


KINDS = ["dnn", "lnn-native", "lnn-torch", "lnn-generic"]


def batch(s, seed=0):
    rng = np.random.default_rng(seed)
    q, v = rng.uniform(-3, 3, (B, s.n)), rng.uniform(-3, 3, (B, s.n))
    obs = torch.as_tensor(SwingUpTask(s).observation(q, v))
    act = torch.as_tensor(rng.uniform(-1.5, 1.5, (B, s.n_actuators)))  # some clipped
    target = obs + 0.05 * torch.as_tensor(rng.normal(size=obs.shape))
    return obs, act, target


@pytest.mark.parametrize("kind", KINDS)
def test_predict_is_forward_detached_and_runs_under_no_grad(kind):
    s = load("cart3pole")
    model = make(kind, s)
    assert isinstance(model, DynamicsModel)
    obs, act, _ = batch(s)
    ref = model(obs, act).detach()
    for ctx in (torch.enable_grad, torch.no_grad):
        with ctx():
            pred = model.predict(obs, act)
        assert not pred.requires_grad and pred.grad_fn is None
        assert torch.equal(pred, ref)


@pytest.mark.parametrize("kind", KINDS)
def test_l1_loss_backward_writes_autograd_gradients_into_existing_grad_views(kind):
    s = load("cart3pole")
    model = make(kind, s)
    obs, act, target = batch(s, 1)
    params = list(model.parameters())
    # autograd reference: zero_grad + backward
    loss_ref = (model(obs, act) - target).abs().mean()
    grads_ref = torch.autograd.grad(loss_ref, params, allow_unused=True)
    # .grad as views into one flat buffer (as the agent has them), filled with a sentinel
    flat = torch.full((sum(p.numel() for p in params),), 7.0, dtype=DT)
    views, o = [], 0
    for p in params:
        p.grad = flat[o:o + p.numel()].view_as(p)
        views.append(p.grad)
        o += p.numel()
    for _ in range(2):  # overwrites, does not accumulate
        loss = model.l1_loss_backward(obs, act, target)
        assert loss.grad_fn is None and loss.dim() == 0
        torch.testing.assert_close(loss, loss_ref.detach(), rtol=0, atol=1e-12)
        for p, view, g in zip(params, views, grads_ref):
            assert p.grad is view  # written in place, not re-assigned
            if g is None:  # no gradient (the LNN's V-net output bias): left untouched
                assert bool((p.grad == 7.0).all())
            else:
                torch.testing.assert_close(p.grad, g, rtol=0, atol=1e-12)
    assert float(flat[flat != 7.0].abs().max()) > 0
    assert any(g is not None and float(g.abs().max()) > 0 for g in grads_ref)


@pytest.mark.parametrize("kind", KINDS)
def test_l1_loss_backward_creates_missing_grads(kind):
    s = load("acrobot")
    model = make(kind, s)
    obs, act, target = batch(s, 2)
    params = list(model.parameters())
    grads_ref = torch.autograd.grad((model(obs, act) - target).abs().mean(), params, allow_unused=True)
    model.zero_grad(set_to_none=True)
    model.l1_loss_backward(obs, act, target)
    for p, g in zip(params, grads_ref):
        if g is None:
            assert p.grad is None
        else:
            torch.testing.assert_close(p.grad, g, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["lnn-native", "lnn-torch"])
def test_lnn_direct_native_switch(kind):
    """The native backend's direct L1 gradient of an LNN (direct=False: the model's autograd
    version); on the native kernel both agree."""
    if load_extension() is None:
        pytest.skip(f"no native kernel here: {build_error()}")
    s = load("cartpole")
    model = make(kind, s)
    assert (dynamics.lnn_kernel(model) is not None) == (kind == "lnn-native")
    assert dynamics.lnn_kernel(model, direct=False) is None
    obs, act, target = batch(s, 3)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    out = {}
    for direct in (False, True):
        loss = dynamics.l1_loss_backward(model, obs, act, target, direct)
        out[direct] = [loss] + [p.grad.clone() for p in model.parameters()]
    for a, b in zip(out[True], out[False]):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


def make_actor(s, obs_dim):
    torch.manual_seed(1)
    actor = Actor(obs_dim, s.n_actuators, (32, 32), DT)
    with torch.no_grad():  # spread the log std over both clamp bounds
        actor.net[-1].weight[s.n_actuators:] *= 40.0
        actor.net[-1].bias[s.n_actuators:] -= 8.0
    return actor


def step_by_step(model, actor, s0, eps):
    states, logps, s = [s0], [], s0
    for t in range(eps.shape[0]):
        a, logp = actor.sample(s, eps[t])
        s = model(s, a)
        states.append(s)
        logps.append(logp)
    return torch.stack(states), torch.stack(logps)


def rollout_and_grads(fn, actor, s0, eps, w, wl):
    actor.zero_grad(set_to_none=True)
    S, logp = fn(s0, eps)
    ((S * w).sum() + (logp * wl).sum()).backward()
    return [S.detach(), logp.detach()] + [p.grad.clone() for p in actor.parameters()]


@pytest.mark.parametrize("backend", ["torch", "native"])
@pytest.mark.parametrize("frozen", [True, False])
@pytest.mark.parametrize("kind", KINDS)
def test_imagine_equals_the_step_by_step_loop(kind, frozen, backend):
    """States, log pi and the actor's gradients of the model's ``imagine`` and of the native
    backend's: there a frozen LNN on the native kernel and a frozen DNN roll out in one kernel
    call, every other case is the loop itself."""
    if backend == "native" and load_extension() is None:
        pytest.skip(f"no native kernel here: {build_error()}")
    s = load("cart3pole")
    model = make(kind, s)
    obs, _, _ = batch(s, 4)
    obs_dim = obs.shape[1]
    actor = make_actor(s, obs_dim)
    g = torch.Generator().manual_seed(5)
    eps = torch.randn(T, B, s.n_actuators, generator=g, dtype=DT)
    w = torch.randn(T + 1, B, obs_dim, generator=g, dtype=DT)
    wl = torch.randn(T, B, generator=g, dtype=DT)
    model.requires_grad_(not frozen)
    imagine = model.imagine if backend == "torch" else lambda a, s0, e: dynamics.imagine(model, a, s0, e)
    node = type(imagine(actor, obs, eps)[0].grad_fn).__name__
    assert ("NativeImagination" in node or "NativeMLPImagination" in node) == (
        backend == "native" and frozen and kind in ("lnn-native", "dnn"))
    node = type(imagine(actor, obs.clone().requires_grad_(), eps)[0].grad_fn).__name__
    assert "Native" not in node or "Step" in node  # start states that need a gradient: the loop
    mine = rollout_and_grads(lambda s0, e: imagine(actor, s0, e), actor, obs, eps, w, wl)
    ref = rollout_and_grads(lambda s0, e: step_by_step(model, actor, s0, e), actor, obs, eps, w, wl)
    assert mine[0].shape == (T + 1, B, obs_dim) and mine[1].shape == (T, B)
    for a, b in zip(mine, ref):
        assert float((a - b).abs().max()) <= 1e-10 * max(1.0, float(b.abs().max()))
    assert float(mine[-1].abs().max()) > 0


def test_imagine_keeps_model_gradients_when_the_model_trains():
    """With trainable parameters the rollout is differentiable w.r.t. the model too."""
    s = load("acrobot")
    model = make("lnn-torch", s)
    obs, _, _ = batch(s, 6)
    actor = make_actor(s, obs.shape[1])
    eps = torch.randn(3, B, s.n_actuators, generator=torch.Generator().manual_seed(7), dtype=DT)
    S, _ = model.imagine(actor, obs, eps)
    S[-1].sum().backward()
    assert all(p.grad is not None for p in model.l_net.parameters())
