"""The trajectory check against models whose errors are known without the code under test.

The "learned" models here are built on the Pinocchio simulator (not on the CasADi step the
check compares with), so a zero error is a real agreement of two implementations, and the
perturbed models have errors given by physics in closed form.
"""

import warnings

import numpy as np
import pytest
import torch

from physmbrl.analysis.trajectory_check import (REFERENCE_RTOL, UnreliableReferenceWarning, compare_trajectories,
                                                energy_balance_error, rk2_step_misses)
from physmbrl.physics.system import URDF_DIR, System
from physmbrl.errors import ShapeError
from physmbrl.physics.sim import Simulator
from physmbrl.physics.symbolic import compile_step
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)


def load(name, **kw) -> System:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return System(URDF_DIR / f"{name}.urdf", **kw)


class SimulatorModel(torch.nn.Module):
    """A one-step "learned" model that is Pinocchio's RK2 step (obs, action) -> next obs.

    ``system`` may differ from the true one (e.g. scaled gravity); ``offset`` is added to
    every output observation.
    """

    def __init__(self, system, offset=None):
        super().__init__()
        self.system = system
        self.sim = Simulator(system, integrator="rk2", dt=system.dt)
        self.task = SwingUpTask(system)
        self.offset = None if offset is None else np.asarray(offset, float)

    def forward(self, obs, action):
        q, v = self.task.state_from_observation(obs.numpy())
        tau = np.clip(action.numpy(), -1, 1) @ self.system.actuation_matrix.T
        r = self.sim.step_batch(q, v, tau)
        out = self.task.observation(r.q, r.v)
        if self.offset is not None:
            out = out + self.offset
        return torch.as_tensor(out, dtype=obs.dtype)


@pytest.fixture(scope="module")
def steps(tmp_path_factory):
    cache = tmp_path_factory.mktemp("casadi_cache")
    return {name: compile_step(load(name), "rk2", cache=cache) for name in ("cartpole", "acrobot", "pendulum")}


def start(system, nb, rng, noise=1.0):
    task = SwingUpTask(system)
    q = noise * rng.standard_normal((nb, system.n))
    v = rng.standard_normal((nb, system.n))
    return task.observation(system.wrap(q), v)


@pytest.mark.parametrize("name", ["cartpole", "acrobot"])
def test_exact_model_has_zero_error(steps, name):
    s = load(name)
    rng = np.random.default_rng(0)
    obs0 = start(s, 32, rng)
    acts = rng.uniform(-1.2, 1.2, (16, 32, s.n_actuators))  # some outside [-1, 1]: clipped by both
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnreliableReferenceWarning)  # ordinary speeds: the reference holds
        res = compare_trajectories(s, SimulatorModel(s), obs0, acts, true_step=steps[name])
    assert res.reference_ok.shape == (32,) and res.reference_ok.all()
    assert res.summary()["unreliable_starts"] == 0
    assert res.state_error.shape == (16,) and res.obs_model.shape == (17, 32, SwingUpTask(s).obs_dim)
    assert res.state_error.max() <= 1e-10
    assert res.trajectory_error <= 1e-9
    # the model's energy error is the RK2 integrator's own residual, no more
    np.testing.assert_allclose(res.energy_error, res.energy_error_true, rtol=1e-6, atol=1e-12)
    assert res.energy_error_true.max() < 1e-3
    assert set(res.summary()) >= {"trajectory_error", "state_error_mean", "energy_error_mean"}


def test_cart_offset_gives_closed_form_errors(steps):
    """A cart-pole's dynamics do not depend on the cart position x (horizontal rail, gravity
    vertical).  A model that is exact but adds delta to its predicted x therefore has
    x^model_t = x^true_t + t delta and everything else exact: state error t |delta|,
    trajectory error |delta| T (T + 1) / 2, and energy error |tau_x delta| up to the true
    trajectory's integrator residual (its work counts delta of extra cart travel)."""
    s = load("cartpole")
    rng = np.random.default_rng(1)
    delta, T = 0.03, 16
    offset = np.zeros(SwingUpTask(s).obs_dim)
    offset[0] = delta
    obs0 = start(s, 20, rng)
    acts = rng.uniform(-1, 1, (T, 20, 1))
    res = compare_trajectories(s, SimulatorModel(s, offset), obs0, acts, true_step=steps["cartpole"])
    t = np.arange(1, T + 1)
    np.testing.assert_allclose(res.state_error, t * delta, rtol=1e-9, atol=1e-10)
    assert res.trajectory_error == pytest.approx(delta * T * (T + 1) / 2, rel=1e-9)
    tau_x = 10.0 * acts[..., 0]  # cart scale 10
    dev = np.abs(res.energy_error_per_trajectory - np.abs(tau_x * delta))
    assert (dev <= res.energy_error_true_per_trajectory + 1e-9).all()
    assert res.energy_error.mean() > 0.1


def test_a_spinning_start_is_marked_and_warned_about(steps):
    """At ~150 rad/s the acrobot's RK2 reference at dt = 0.01 s is unstable: its "truth" is
    the integrator's failure.  compare_trajectories must mark exactly that start, count it in
    the summary and warn; with the check off it marks nothing."""
    s = load("acrobot")
    task = SwingUpTask(s)
    rng = np.random.default_rng(4)
    q0 = rng.uniform(-1, 1, (6, 2))
    v0 = rng.uniform(-3, 3, (6, 2))
    q0[2], v0[2] = (2.817, -0.489), (42.36, -149.64)
    obs0 = task.observation(q0, v0)
    acts = rng.uniform(-1, 1, (16, 6, 1))
    with pytest.warns(UnreliableReferenceWarning, match="at 1 of 6 starts"):
        res = compare_trajectories(s, lambda o, a: o.clone(), obs0, acts, true_step=steps["acrobot"])
    np.testing.assert_array_equal(res.reference_ok, [True, True, False, True, True, True])
    assert res.summary()["unreliable_starts"] == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnreliableReferenceWarning)
        off = compare_trajectories(s, lambda o, a: o.clone(), obs0, acts, true_step=steps["acrobot"],
                                   check_reference=False)
    assert off.reference_ok is None and "unreliable_starts" not in off.summary()
    np.testing.assert_array_equal(off.q_true, res.q_true)


def test_one_rk2_step_misses_the_rk4_transition_only_at_a_spin():
    """The training run's check: one exact RK2 step at dt = 0.01 s follows the environment's
    RK4 step at ordinary speeds and misses it at a 150 rad/s spin; the tolerance is
    REFERENCE_RTOL (1 + |v_next|), and a non-finite step is a miss."""
    s = load("acrobot")
    rng = np.random.default_rng(5)
    q = rng.uniform(-np.pi, np.pi, (8, 2))
    v = rng.uniform(-8, 8, (8, 2))
    q[3], v[3] = (2.817, -0.489), (42.36, -149.64)
    tau = s.torques(rng.uniform(-1, 1, (8, 1)))
    nxt = Simulator(s, integrator="rk4").step_batch(q, v, tau).v
    np.testing.assert_array_equal(rk2_step_misses(s, q, v, tau, nxt), [False] * 3 + [True] + [False] * 4)
    # a recorded velocity 0.9 (resp. 1.1) x the tolerance away from the RK2 step, on one joint
    # (moving it changes the tolerance itself by at most REFERENCE_RTOL x 1.1 of it: 5.5 %)
    rk2 = Simulator(s, integrator="rk2").step_batch(q[:1], v[:1], tau[:1]).v
    tol = REFERENCE_RTOL * (1.0 + np.abs(rk2).max())
    for factor, missed in ((0.9, False), (1.1, True)):
        recorded = rk2.copy()
        recorded[0, 1] += factor * tol
        assert rk2_step_misses(s, q[:1], v[:1], tau[:1], recorded).tolist() == [missed]
    nan_v = v.copy()
    nan_v[5, 0] = np.nan
    assert rk2_step_misses(s, q, nan_v, tau, nxt)[5]


def test_identity_model(steps):
    """A model that predicts no motion: zero energy error (dE = 0, dq = 0 so W = 0), and a
    state error equal to the true trajectory's L1 distance from its start."""
    s = load("pendulum")
    rng = np.random.default_rng(2)
    obs0 = start(s, 8, rng)
    acts = rng.uniform(-1, 1, (10, 8, 1))
    res = compare_trajectories(s, lambda o, a: o.clone(), obs0, acts, true_step=steps["pendulum"])
    np.testing.assert_array_equal(res.energy_error, 0.0)
    # the true trajectory, independently by the simulator
    task, sim = SwingUpTask(s), Simulator(s, integrator="rk2")
    q, v = task.state_from_observation(obs0)
    expect = []
    for k in range(10):
        r = sim.step_batch(q, v, np.clip(acts[k], -1, 1) @ s.actuation_matrix.T)
        q, v = r.q, r.v
        expect.append(np.abs(task.observation(q, v) - obs0).sum(-1).mean())
    np.testing.assert_allclose(res.state_error, expect, rtol=1e-9, atol=1e-12)


def test_gravity_scaled_model_matches_independent_rollouts(steps):
    """An exact model of a pendulum with twice the gravity; its errors against the truth,
    recomputed here from two plain simulator rollouts."""
    s, s2 = load("pendulum"), load("pendulum", gravity=2 * 9.8)
    task = SwingUpTask(s)
    rng = np.random.default_rng(3)
    obs0 = start(s, 16, rng)
    acts = rng.uniform(-1, 1, (16, 16, 1))
    res = compare_trajectories(s, SimulatorModel(s2), obs0, acts, true_step=steps["pendulum"])
    sims = [Simulator(s, integrator="rk2"), Simulator(s2, integrator="rk2")]
    states = [task.state_from_observation(obs0) for _ in sims]
    l1, dE = [], []
    for k in range(16):
        tau = np.clip(acts[k], -1, 1) @ s.actuation_matrix.T
        new = [sim.step_batch(q, v, tau) for sim, (q, v) in zip(sims, states)]
        (qt, vt), (qm, vm) = [(r.q, r.v) for r in new]
        l1.append(np.abs(task.observation(qm, vm) - task.observation(qt, vt)).sum(-1).mean())
        # energy balance of the 2g trajectory measured with the true system's energy
        dq = np.mod(qm - states[1][0] + np.pi, 2 * np.pi) - np.pi
        dE.append(np.abs(s.energy(qm, vm) - s.energy(*states[1]) - (tau * dq).sum(-1)).mean())
        states = [(r.q, r.v) for r in new]
    np.testing.assert_allclose(res.state_error, l1, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(res.energy_error, dE, rtol=1e-8, atol=1e-12)
    assert res.state_error.mean() > 1e-2 and res.energy_error.mean() > 1e-3


def test_policy_numpy_and_torch_inputs_agree(steps):
    s = load("acrobot")
    rng = np.random.default_rng(4)
    obs0 = start(s, 5, rng)
    W = torch.as_tensor(rng.standard_normal((SwingUpTask(s).obs_dim, 1)))

    def policy(obs):
        return torch.tanh(obs @ W)

    model = SimulatorModel(s)
    a = compare_trajectories(s, model, obs0, policy=policy, horizon=8, true_step=steps["acrobot"])
    b = compare_trajectories(s, model, torch.as_tensor(obs0), policy=policy, horizon=8,
                             true_step=steps["acrobot"], policy_input="true")
    assert a.actions.shape == (8, 5, 1)
    # exact model: the imagined and the true observations coincide, so do the actions
    np.testing.assert_allclose(a.actions, b.actions, rtol=0, atol=1e-9)
    c = compare_trajectories(s, model, obs0, torch.as_tensor(a.actions), true_step=steps["acrobot"])
    np.testing.assert_allclose(c.state_error, a.state_error, rtol=0, atol=1e-12)


def test_float32_torch_model_runs(steps):
    """A float32 network (like the DNN) gets float32 inputs; results come back as float64 numpy."""
    s = load("pendulum")
    torch.manual_seed(0)
    net = torch.nn.Linear(4, 3)

    class Residual(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, obs, a):
            assert obs.dtype == torch.float32 and a.dtype == torch.float32
            return obs + 1e-3 * self.net(torch.cat([obs, a], -1))

    obs0 = start(s, 4, np.random.default_rng(5))
    res = compare_trajectories(s, Residual(), obs0, np.zeros((5, 4, 1)), true_step=steps["pendulum"])
    assert res.obs_model.dtype == np.float64 and np.isfinite(res.state_error).all()
    assert res.state_error.min() > 0


def test_single_start_and_errors(steps):
    s = load("pendulum")
    obs0 = start(s, 1, np.random.default_rng(6))[0]
    res = compare_trajectories(s, SimulatorModel(s), obs0, np.zeros((3, 1)), true_step=steps["pendulum"])
    assert res.state_error.shape == (3,) and res.actions.shape == (3, 1, 1)
    with pytest.raises(ValueError, match="exactly one"):
        compare_trajectories(s, SimulatorModel(s), obs0, true_step=steps["pendulum"])
    with pytest.raises(ShapeError, match="obs0"):
        compare_trajectories(s, SimulatorModel(s), np.zeros((2, 5)), np.zeros((3, 2, 1)),
                             true_step=steps["pendulum"])
    with pytest.raises(ShapeError, match="actions"):
        compare_trajectories(s, SimulatorModel(s), np.zeros((2, 3)), np.zeros((3, 2, 2)),
                             true_step=steps["pendulum"])


def test_energy_balance_of_exact_rollout_is_small():
    """Independent of the check: RK4 rollouts satisfy the energy balance to integrator error."""
    s = load("acrobot")
    sim = Simulator(s)
    rng = np.random.default_rng(7)
    q, v = rng.standard_normal((4, 2)), np.zeros((4, 2))
    Q, V, TAU = [q], [v], []
    for _ in range(20):
        tau = rng.uniform(-1, 1, (4, 1)) @ s.actuation_matrix.T
        r = sim.step_batch(q, v, tau)
        q, v = r.q, r.v
        Q.append(q), V.append(v), TAU.append(tau)
    err, W, cum = energy_balance_error(s, np.array(Q), np.array(V), np.array(TAU))
    assert err.max() < 1e-6 and np.abs(W).max() > 1e-4
