"""The DLNN's dissipation inside the native kernel's whole-step calls (the RK2 step node, the
L1 gradient, chunked model learning, the imagined rollout), against the reference path: every
RK2 step composed of accelerations under autograd with the torch dissipation torque
(``model.accelerator.whole_step = False``).  Float64 to 1e-12, all parameters' gradients, the full and
the joint dissipation, with and without Coulomb terms, revolute and prismatic joints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from accelerated import kernel_handle
from physmbrl.backends import accelerate
from physmbrl.backends.native import dynamics
from physmbrl.models.lnn import DLNN, LNN
from physmbrl.physics.system import load_system
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)
VARIANTS = [("full", True), ("full", False), ("joint", True), ("joint", False)]


@pytest.fixture(autouse=True)
def need_native():
    from physmbrl.backends.native.build import load_extension

    if load_extension() is None:
        pytest.skip("no native kernel here")


def pair(urdf, dissipation, coulomb, dtype=torch.float64, seed=0):
    """(native, reference): two DLNNs with the same weights, perturbed so that D depends on q and
    every parameter matters (the D-net's output layer starts at zero)."""
    s = load_system(urdf)
    torch.manual_seed(seed)
    a = accelerate(DLNN(s, hidden=(16, 16), dissipation=dissipation, coulomb=coulomb, dtype=dtype,
                        coulomb_smoothing=0.2), required=True)
    with torch.no_grad():
        for p in a.parameters():
            p.add_(0.3 * torch.randn_like(p))
    b = accelerate(DLNN(s, hidden=(16, 16), dissipation=dissipation, coulomb=coulomb, dtype=dtype,
                        coulomb_smoothing=0.2), required=True)
    b.load_state_dict(a.state_dict())
    b.accelerator.whole_step = False
    assert dynamics.lnn_kernel(a) is not None and dynamics.lnn_kernel(b) is None
    return s, a, b


def data(s, B, dtype=torch.float64, seed=1):
    rng = np.random.default_rng(seed)
    q, v = rng.uniform(-3, 3, (B, s.n)), rng.uniform(-3, 3, (B, s.n))
    v[:3] *= 1e-2  # where the smoothed Coulomb law is steep
    obs = torch.as_tensor(SwingUpTask(s).observation(q, v), dtype=dtype)
    act = torch.as_tensor(rng.uniform(-1.3, 1.3, (B, s.n_actuators)), dtype=dtype)
    return obs, act


@pytest.mark.parametrize("urdf", ["acrobot_damped", "cartpole_damped"])
@pytest.mark.parametrize("dissipation,coulomb", VARIANTS)
def test_native_step_and_its_gradients_equal_the_composed_autograd_step(urdf, dissipation, coulomb):
    s, nat, ref = pair(urdf, dissipation, coulomb)
    obs, act = data(s, 24)
    w = torch.randn(24, obs.shape[1], dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    grads = []
    for m in (nat, ref):
        o, a = obs.clone().requires_grad_(), act.clone().requires_grad_()
        y = m(o, a)
        params = [p for _, p in m.named_parameters()]
        g = torch.autograd.grad((y * w).sum(), [o, a, *params], allow_unused=True)
        grads.append((y.detach(), g))
    (y1, g1), (y2, g2) = grads
    torch.testing.assert_close(y1, y2, rtol=0, atol=1e-12)
    names = ["obs", "action", *[n for n, _ in nat.named_parameters()]]
    for name, x, r in zip(names, g1, g2):
        if r is None:  # the V-net's output bias: no gradient on either path
            assert x is None or float(x.abs().max()) == 0, name
            continue
        assert x is not None, name
        assert float(r.abs().max()) > 0 or name.startswith("v_net"), name  # the test sees every parameter
        torch.testing.assert_close(x, r, rtol=0, atol=1e-12 * max(1.0, float(r.abs().max())), msg=name)


@pytest.mark.parametrize("dissipation,coulomb", VARIANTS)
def test_l1_gradient_and_chunked_model_learning_equal_the_reference(dissipation, coulomb):
    """The L1 gradient (the native backend's direct kernel call) and the model-learning kernel's first batch: the
    same loss and gradients as autograd on the composed step."""
    s, nat, ref = pair("acrobot_damped", dissipation, coulomb)
    obs, act = data(s, 32)
    target = obs + 0.01 * torch.randn_like(obs)
    for m in (nat, ref):
        for p in m.parameters():
            p.grad = torch.zeros_like(p)
    l_nat = dynamics.l1_loss_backward(nat, obs, act, target)
    loss = (ref(obs, act) - target).abs().mean()
    loss.backward()
    assert float(l_nat) == pytest.approx(float(loss.detach()), abs=1e-14)
    for (name, p), q in zip(nat.named_parameters(), ref.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=0, atol=1e-12, msg=name)
    assert dynamics.learning_kernel(nat) is not None and dynamics.learning_kernel(ref) is None


@pytest.mark.parametrize("dissipation,coulomb", [("full", True), ("joint", True)])
def test_native_rollout_equals_the_step_by_step_rollout(dissipation, coulomb):
    """The whole imagined rollout in one kernel call (DLNN steps inside) against the per-step
    autograd rollout of the reference path: states, log pi and the actor's gradients."""
    from physmbrl.agents.mbrl.networks import Actor

    s, nat, ref = pair("pendulum_damped", dissipation, coulomb)
    for m in (nat, ref):
        m.requires_grad_(False)
    torch.manual_seed(3)
    actor = Actor(nat.obs_dim, s.n_actuators, (32, 32), torch.float64, -5.0, 2.0)
    obs, _ = data(s, 16)
    eps = torch.randn(6, 16, s.n_actuators, dtype=torch.float64)
    out = []
    for m in (nat, ref):
        S, logp = dynamics.imagine(m, actor, obs, eps)
        assert ("NativeImagination" in S.grad_fn.name()) == (m is nat)
        loss = (S ** 2).sum() + logp.sum()
        out.append((S.detach(), logp.detach(), torch.autograd.grad(loss, list(actor.parameters()))))
    torch.testing.assert_close(out[0][0], out[1][0], rtol=0, atol=1e-12)
    torch.testing.assert_close(out[0][1], out[1][1], rtol=0, atol=1e-12)
    for x, r in zip(out[0][2], out[1][2]):
        torch.testing.assert_close(x, r, rtol=0, atol=1e-10 * max(1.0, float(r.abs().max())))


def test_float32_native_step_agrees_with_float64():
    s, nat, _ = pair("acrobot_damped", "full", True)
    f32 = accelerate(DLNN(s, hidden=(16, 16), dissipation="full", coulomb=True, dtype=torch.float32,
                          coulomb_smoothing=0.2), required=True)
    f32.load_state_dict({k: v.float() for k, v in nat.state_dict().items()})
    obs, act = data(s, 32)
    y64 = nat(obs, act).detach()
    y32 = f32(obs.float(), act.float()).detach().double()
    assert float((y32 - y64).abs().max()) <= 1e-5 * max(1.0, float(y64.abs().max()))


def test_the_lnn_kernel_is_untouched_by_the_dissipation_fields():
    """An LNN's Config has no dissipation; a DLNN whose friction is (numerically) nothing steps as
    the LNN with the same L and V weights: the dissipation adds nothing but its torque."""
    s = load_system("acrobot_damped")
    torch.manual_seed(0)
    lnn = accelerate(LNN(s, hidden=(16, 16)), required=True)
    _, cfg = kernel_handle(lnn)
    assert cfg.dissipation == 0 and not cfg.coulomb
    dl = accelerate(DLNN(s, hidden=(16, 16), dissipation="joint", coulomb=False), required=True)
    dl.load_state_dict({**dl.state_dict(), **lnn.state_dict(), "d_raw": torch.full((2,), -800.0, dtype=torch.float64)})
    obs, act = data(s, 16)
    assert kernel_handle(dl)[1].dissipation == 2
    torch.testing.assert_close(dl(obs, act), lnn(obs, act), rtol=0, atol=0)


def test_bad_dissipation_parameters_get_a_clear_error():
    s, nat, _ = pair("acrobot_damped", "joint", True)
    ext, cfg = kernel_handle(nat)
    obs, act = data(s, 4)
    prm = nat.step_params()
    with pytest.raises(RuntimeError, match="coulomb_raw"):
        ext.step_forward(cfg, obs, act, nat.action_to_torque, nat.dt, prm[:-1])
    with pytest.raises(RuntimeError, match="d_raw"):
        ext.step_forward(cfg, obs, act, nat.action_to_torque, nat.dt, [*prm[:-2], prm[-2][:1], prm[-1]])
