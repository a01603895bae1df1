"""The dissipative LNN: given the true L, V and D it is the simulator's damped RK2 step; its
kernels agree; fitted to damped-pendulum data it recovers the damping; the agent trains it."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

from urdf_variants import with_dynamics
from closed_forms import acrobot_M_V

from physmbrl.backends import accelerate
from physmbrl.models import make_dynamics_model
from physmbrl.models.lnn import DLNN, LNN
from physmbrl.physics.sim import Simulator
from physmbrl.physics.system import load_system
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)
DAMPING, COULOMB = [0.05, 0.03], [0.02, 0.04]


def inverse_softplus(y):
    return math.log(math.expm1(y))


@pytest.fixture()
def rough_acrobot(tmp_path):
    return load_system(with_dynamics(tmp_path, "acrobot", DAMPING, COULOMB))


def true_dlnn(s, eps):
    d = torch.tensor(DAMPING, dtype=torch.float64)
    model = DLNN(s, l_net=lambda q: torch.linalg.cholesky(acrobot_M_V(q)[0]), v_net=lambda q: acrobot_M_V(q)[1],
                 d_net=lambda q: torch.diag_embed(d.sqrt().expand(q.shape[0], -1)), coulomb=True,
                 coulomb_smoothing=eps)
    with torch.no_grad():
        model.coulomb_raw.copy_(torch.tensor([inverse_softplus(f) for f in COULOMB]))
    return model


@pytest.mark.parametrize("eps", [0.01, 0.3])
def test_true_L_V_D_reproduce_the_damped_rk2_step(rough_acrobot, eps):
    s = rough_acrobot
    task = SwingUpTask(s)
    sim = Simulator(s, integrator="rk2", coulomb_smoothing=eps)
    model = true_dlnn(s, eps)
    rng = np.random.default_rng(0)
    B = 40
    q, v = rng.uniform(-np.pi, np.pi, (B, 2)), rng.uniform(-4, 4, (B, 2))
    v[:5] *= 1e-3  # near v = 0, where the smoothed Coulomb law is steep
    a = rng.uniform(-1.5, 1.5, (B, 1))
    pred = model(torch.as_tensor(task.observation(q, v)), torch.as_tensor(a)).detach().numpy()
    for i in range(B):
        res = sim.step(q[i], v[i], s.torques(a[i]))
        np.testing.assert_allclose(pred[i], task.observation(res.q, res.v), atol=1e-9, rtol=0)
    # the dissipation itself is the simulator's friction law
    tau_d = model.dissipation_torque(torch.as_tensor(q), torch.as_tensor(v)).detach().numpy()
    np.testing.assert_allclose(tau_d, s.friction_torque(v, eps), atol=1e-12)


def test_frictionless_dlnn_is_the_lnn(rough_acrobot):
    """D = 0 and no Coulomb terms: the same next observations as the LNN with the same weights."""
    s = rough_acrobot
    torch.manual_seed(0)
    lnn = LNN(s)
    dlnn = DLNN(s, d_net=lambda q: torch.zeros(q.shape[0], 2, 2, dtype=q.dtype), coulomb=False)
    dlnn.load_state_dict(lnn.state_dict())
    rng = np.random.default_rng(1)
    obs = torch.as_tensor(SwingUpTask(s).observation(rng.uniform(-3, 3, (16, 2)), rng.uniform(-3, 3, (16, 2))))
    act = torch.as_tensor(rng.uniform(-1, 1, (16, 1)))
    torch.testing.assert_close(dlnn(obs, act), lnn(obs, act), rtol=0, atol=1e-13)


@pytest.mark.parametrize("dissipation", ["full", "joint"])
def test_native_and_torch_kernels_agree_with_gradients_and_finite_differences(rough_acrobot, dissipation):
    from physmbrl.backends.native.build import load_extension

    s = rough_acrobot
    rng = np.random.default_rng(2)
    obs = torch.as_tensor(SwingUpTask(s).observation(rng.uniform(-3, 3, (8, 2)), rng.uniform(-3, 3, (8, 2))))
    act = torch.as_tensor(rng.uniform(-1, 1, (8, 1)))
    models = {}
    for kernel in ("torch", "native"):
        torch.manual_seed(0)
        models[kernel] = m = accelerate(DLNN(s, dissipation=dissipation), kernel)
        with torch.no_grad():  # a D that depends on q, not the constant it starts from
            for p in m.parameters():
                p.add_(0.1 * torch.randn_like(p))
    if load_extension() is None:
        models.pop("native")
    grads = {}
    for kernel, m in models.items():
        loss = (m(obs, act) ** 2).sum()
        grads[kernel] = torch.autograd.grad(loss, list(m.parameters()), allow_unused=True)
    if "native" in grads:
        for gt, gn in zip(grads["torch"], grads["native"]):
            if gt is not None:
                torch.testing.assert_close(gn, gt, rtol=1e-9, atol=1e-11)
    # the D parameters' gradient against a central difference
    m = models["torch"]
    name = "d_net.layers.2.bias" if dissipation == "full" else "d_raw"
    p = dict(m.named_parameters())[name]
    g = dict(zip([n for n, _ in m.named_parameters()], grads["torch"]))[name]
    h = 1e-6
    for k in range(p.numel()):
        with torch.no_grad():
            p.view(-1)[k] += h
            up = float((m(obs, act) ** 2).sum())
            p.view(-1)[k] -= 2 * h
            down = float((m(obs, act) ** 2).sum())
            p.view(-1)[k] += h
        assert g.view(-1)[k].item() == pytest.approx((up - down) / (2 * h), rel=1e-6, abs=1e-9)


def test_dissipation_matrix_is_positive_semi_definite_for_any_weights(rough_acrobot):
    torch.manual_seed(3)
    m = DLNN(rough_acrobot)
    with torch.no_grad():
        for p in m.d_net.parameters():
            p.copy_(5 * torch.randn_like(p))
    q = torch.rand(200, 2, dtype=torch.float64) * 6 - 3
    eig = torch.linalg.eigvalsh(m.dissipation_matrix(q))
    assert (eig[:, 0] >= -1e-12 * eig[:, -1].clamp(min=1.0)).all()  # PSD up to rounding
    f = m.coulomb_coefficients()
    assert (f > 0).all()


@pytest.mark.parametrize("dissipation", ["full", "joint"])
def test_fit_on_damped_pendulum_data_recovers_the_damping(tmp_path, dissipation):
    """Random-action transitions of the pendulum with d = 0.3 (RK4 truth): the learned D(q)
    is d within 5 % everywhere on [-pi, pi] (measured when written: 0.03 % and 0.02 %)."""
    t0 = time.process_time()
    d = 0.3
    s = load_system(with_dynamics(tmp_path, "pendulum", [d], [0.0]))
    task = SwingUpTask(s)
    sim = Simulator(s)
    gen = np.random.default_rng(0)
    N = 4000
    q, v, a = gen.uniform(-np.pi, np.pi, (N, 1)), gen.uniform(-6, 6, (N, 1)), gen.uniform(-1, 1, (N, 1))
    res = sim.step_batch(q, v, s.torques(a))
    obs = torch.as_tensor(task.observation(q, v))
    nxt = torch.as_tensor(task.observation(res.q, res.v))
    act = torch.as_tensor(a)
    torch.manual_seed(0)
    model = DLNN(s, coulomb=False, dissipation=dissipation)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 600)
    g = torch.Generator().manual_seed(0)
    for _ in range(600):
        idx = torch.randint(0, N, (128,), generator=g)
        loss = (model(obs[idx], act[idx]) - nxt[idx]).abs().mean() / s.dt**2
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    grid = torch.linspace(-np.pi, np.pi, 101, dtype=torch.float64)[:, None]
    with torch.no_grad():
        D = model.dissipation_matrix(grid)[:, 0, 0].numpy()
        M = model.mass_matrix(grid)[:, 0, 0].numpy()
    assert np.abs(D - d).max() <= 0.05 * d, D
    assert np.abs(M - 1.0).max() <= 0.02
    assert time.process_time() - t0 < 60


def test_agent_learns_with_dlnn_model_and_behaviour_batches(rough_acrobot):
    """`--model dlnn` through the agent: model batches give the D-net a gradient, behaviour
    batches leave the model alone and run through the DLNN's autograd imagination."""
    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig

    ag = MBRLAgent(MBRLConfig(urdf=str(rough_acrobot.path), model="dlnn", random_episodes=1, episode_length=50,
                              model_batches=3, behaviour_batches=2, horizon=4), system=rough_acrobot)
    assert isinstance(ag.dynamics, DLNN) and isinstance(make_dynamics_model("dlnn", rough_acrobot), DLNN)
    ag.collect_random()
    before = {k: v.clone() for k, v in ag.dynamics.state_dict().items()}
    m = ag.learn_model()
    assert m["skipped_model_batches"] == 0 and math.isfinite(m["dynamics_loss"])
    moved = [k for k, v in ag.dynamics.state_dict().items() if not torch.equal(v, before[k])]
    assert any(k.startswith("d_net") for k in moved) and "coulomb_raw" in moved
    frozen = {k: v.clone() for k, v in ag.dynamics.state_dict().items()}
    b = ag.learn_behaviour()
    assert b["skipped_behaviour_batches"] == 0 and math.isfinite(b["actor_loss"])
    assert all(torch.equal(v, frozen[k]) for k, v in ag.dynamics.state_dict().items())


def test_energy_balance_of_damped_trajectories_accounts_for_dissipation(rough_acrobot):
    """The trajectory check's energy balance subtracts the dissipated work: along the true
    damped RK2 trajectory (and the true DLNN's, the same) its residual is far below the work
    friction dissipates per step."""
    from physmbrl.analysis.trajectory_check import compare_trajectories
    from physmbrl.physics.friction import DEFAULT_COULOMB_SMOOTHING

    s = rough_acrobot
    rng = np.random.default_rng(4)
    q, v = rng.uniform(-1, 1, (8, 2)), rng.uniform(-3, 3, (8, 2))
    obs0 = SwingUpTask(s).observation(q, v)
    acts = rng.uniform(-1, 1, (16, 8, 1))
    cmp = compare_trajectories(s, true_dlnn(s, DEFAULT_COULOMB_SMOOTHING), obs0, actions=acts, compile=False)
    assert cmp.state_error.max() < 1e-8  # the true DLNN is the true step
    dissipated = 0.5 * s.dt * (s.friction.power(cmp.v_true[:-1]) + s.friction.power(cmp.v_true[1:]))
    assert dissipated.mean() > 1e-3
    # measured when written: 3 % (the RK2 step's own residual and the trapezoid rule's across
    # the steep Coulomb law at v = 0); without the dissipated work it would be ~100 %
    assert cmp.energy_error_true.max() < 0.1 * dissipated.mean()
    assert cmp.energy_error.max() < 0.1 * dissipated.mean()
