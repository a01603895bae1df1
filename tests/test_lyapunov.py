"""Lyapunov exponents against known values (closed forms, literature, finite differences).

References: Lorenz (10, 28, 8/3) MLE 0.9056 (Sprott, "Chaos and Time-Series Analysis", 2003);
a linear system's exponents are the real parts of its eigenvalues; a ZOH-sampled linear
feedback loop's exponents are log|eig(Phi_d)|/h with Phi_d from the matrix exponential.
"""

import numpy as np
import pytest
import scipy.linalg as sl
import torch

from physmbrl.analysis import lyapunov as L
from physmbrl.env import load_system
from physmbrl.sim import Simulator
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)


def test_lorenz_mle():
    f, jac = L.lorenz(10.0, 28.0, 8.0 / 3.0)
    s0 = np.array([1.0, 1.0, 1.0]) + np.random.default_rng(0).standard_normal((8, 3))
    r = L.ode_lyapunov(f, jac, s0, 0.01, 200.0, t_transient=20.0)
    assert abs(r.mle - 0.906) < 0.02, r.mle


def test_lorenz_spectrum_sum_is_divergence():
    # sum of all exponents = time average of tr(df/ds) = -(sigma + 1 + beta) for the flow; the
    # RK4 step's Jacobian determinant differs from exp(tr h) by ~ (tr h)^5 / 120 per step
    f, jac = L.lorenz()
    r = L.ode_lyapunov(f, jac, np.array([1.0, 1.0, 1.0]), 0.005, 20.0, t_transient=5.0, k=3)
    assert abs(r.exponents.sum() + (10 + 1 + 8 / 3)) < 2e-5
    assert r.exponents[0] > 0.5 and abs(r.exponents[1]) < 0.1 and r.exponents[2] < -14


@pytest.mark.parametrize("seed", [1, 2])
def test_linear_mle_is_max_real_eigenvalue(seed):
    A = np.random.default_rng(seed).standard_normal((4, 4))
    lam = np.linalg.eigvals(A).real.max()
    r = L.ode_lyapunov(*L.linear(A), np.ones(4), 0.01, 100.0, t_transient=10.0)
    assert abs(r.mle - lam) <= 1e-3, (r.mle, lam)


def test_linear_spectrum_is_real_parts():
    A = np.diag([0.7, 0.2, -0.4, -1.5]) + np.triu(np.random.default_rng(3).standard_normal((4, 4)), 1)
    r = L.ode_lyapunov(*L.linear(A), np.ones(4), 0.01, 100.0, t_transient=10.0, k=4)
    np.testing.assert_allclose(r.exponents, [0.7, 0.2, -0.4, -1.5], atol=1e-3)


def test_convergence_stop():
    A = np.diag([0.3, -1.0])
    r = L.ode_lyapunov(*L.linear(A), np.ones(2), 0.01, 1000.0, t_transient=5.0, tol=1e-6, window=5.0)
    assert r.converged and r.times[-1] < 1000.0 and abs(r.mle - 0.3) < 1e-4


def _forced_linear(seed=1):
    rng = np.random.default_rng(seed)
    A, B, K = rng.standard_normal((4, 4)), rng.standard_normal((4, 2)), 0.5 * rng.standard_normal((2, 4))
    pol = torch.nn.Linear(4, 2, bias=False).double()
    with torch.no_grad():
        pol.weight.copy_(torch.tensor(K))
    f = lambda S, a: S @ A.T + a @ B.T
    dfs = lambda S, a: np.broadcast_to(A, (len(S), 4, 4))
    dfa = lambda S, a: np.broadcast_to(B, (len(S), 4, 2))
    return A, B, K, pol, f, dfs, dfa


def test_forced_linear_continuous_is_A_plus_BK():
    A, B, K, pol, f, dfs, dfa = _forced_linear()
    lam_cl = np.linalg.eigvals(A + B @ K).real.max()
    lam_open = np.linalg.eigvals(A).real.max()
    assert abs(lam_cl - lam_open) > 0.3  # so that a missing da/ds term would fail
    f_cl, j_cl = L.closed_loop_ode(f, dfs, dfa, pol)
    r = L.ode_lyapunov(f_cl, j_cl, np.full(4, 1e-3), 0.02, 15.0, t_transient=5.0)
    assert abs(r.mle - lam_cl) <= 1e-3, (r.mle, lam_cl)


def test_forced_linear_zero_order_hold_is_sampled_system():
    A, B, K, pol, f, dfs, dfa = _forced_linear()
    h = 0.05
    M = np.zeros((6, 6))
    M[:4, :4], M[:4, 4:] = A, B
    E = sl.expm(M * h)
    phi = E[:4, :4] + E[:4, 4:] @ K  # exact sampled closed loop
    lam_d = np.log(np.abs(np.linalg.eigvals(phi))).max() / h
    r = L.map_lyapunov(L.zoh_tangent_step(f, dfs, dfa, pol, h), np.full(4, 1e-3), h, 1000, transient_steps=200)
    assert abs(r.mle - lam_d) <= 1e-3, (r.mle, lam_d)


def test_damped_pendulum_at_rest_decay_rate():
    c, w2 = 0.5, 9.8
    eig = np.roots([1.0, c, w2])  # s^2 + c s + w^2: -c/2 +- i sqrt(w^2 - c^2/4)
    r = L.ode_lyapunov(*L.damped_pendulum(w2, c), np.zeros(2), 0.05, 1000.0)
    assert r.mle < 0
    assert abs(r.mle - eig.real.max()) <= 1e-3, (r.mle, eig)


def test_passive_acrobot_from_horizontal_is_chaotic_and_spectrum_pairs():
    sysm = load_system("acrobot")
    s0 = np.array([np.pi / 2, 0.0, 0.0, 0.0])  # both links horizontal, at rest
    r = L.system_lyapunov(sysm, s0, 40.0, k=4)
    lam = r.exponents
    assert lam[0] > 0.5, lam
    # conservative: exponents in +- pairs, the middle two ~ 0 (flow direction, energy)
    assert abs(lam[0] + lam[3]) < 0.02 * lam[0], lam
    assert abs(lam[1] + lam[2]) < 0.02 * lam[0], lam
    assert abs(lam[1]) < 0.05 and abs(lam[2]) < 0.05
    mle = L.system_lyapunov(sysm, s0, 40.0, k=1, seed=1).mle  # one vector: same MLE
    assert abs(mle - lam[0]) < 0.05 * lam[0]


def test_system_tangent_is_derivative_of_simulator_closed_loop():
    """The closed-loop tangent map equals finite differences of Simulator.step under the policy."""
    sysm = load_system("cartpole")
    task = SwingUpTask(sysm)
    sim = Simulator(sysm)
    torch.manual_seed(0)
    pol = torch.nn.Sequential(torch.nn.Linear(task.obs_dim, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1),
                              torch.nn.Tanh()).double()
    step = L._system_step(sysm, "rk4", sysm.dt, pol)
    s = np.array([0.3, 2.0, 0.5, -1.0])
    n = sysm.n

    def closed(s):
        obs = torch.tensor(task.observation(s[:n], s[n:])[None])
        with torch.no_grad():
            a = pol(obs).numpy()[0]
        res = sim.step(s[:n], s[n:], sysm.actuation_matrix @ np.clip(a, -1, 1))
        return np.concatenate([res.q, res.v])

    _, J = step(s[None], np.eye(4)[None])
    eps = 1e-6
    fd = np.stack([(closed(s + eps * e) - closed(s - eps * e)) / (2 * eps) for e in np.eye(4)], axis=1)
    np.testing.assert_allclose(J[0], fd, rtol=1e-5, atol=1e-6)
    # and without the policy term it would differ
    step0 = L._system_step(sysm, "rk4", sysm.dt, None, action=None)
    assert np.abs(step0(s[None], np.eye(4)[None])[1][0] - fd).max() > 1e-3


def test_observation_torch_matches_task():
    for name in ("cart3pole", "acrobot", "pendulum"):
        sysm = load_system(name)
        task = SwingUpTask(sysm)
        S = np.random.default_rng(0).standard_normal((5, 2 * sysm.n))
        o = L.observation_torch(sysm, torch.tensor(S)).numpy()
        np.testing.assert_allclose(o, task.observation(S[:, :sysm.n], S[:, sysm.n:]), atol=1e-12)


def _pendulum_feedback(ws=-10.0, wv=-2.0):
    pol = torch.nn.Linear(3, 1, bias=False).double()  # obs = [cos q, sin q, v]
    with torch.no_grad():
        pol.weight.copy_(torch.tensor([[0.0, ws, wv]]))
    return pol


def test_finite_time_mle_pendulum_upright_feedback():
    """At the upright fixed point the closed loop is linear: sum of the 2 exponents = log|det Phi_d|/h,
    MLE = log rho(Phi_d)/h with Phi_d the ZOH sampling of [[0, 1], [g + 2 ws, 2 wv]]."""
    sysm = load_system("pendulum")  # point mass 1 at 1 m, scale 2, g = 9.8, dt = 0.02
    ws, wv, h = -10.0, -2.0, sysm.dt
    pol = _pendulum_feedback(ws, wv)
    A = np.array([[0.0, 1.0], [sysm.gravity, 0.0]])
    B = np.array([[0.0], [2.0]])
    K = np.array([[ws, wv]])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = A, B
    E = sl.expm(M * h)
    phi = E[:2, :2] + E[:2, 2:] @ K
    never = L.GoalRule(upright=1.01)
    N = 1000
    rest = (np.zeros((1, 1)), np.zeros((1, 1)))
    r = L.finite_time_mle(sysm, pol, episodes=1, k=2, goal=never, episode_length=300, initial_states=rest)
    assert not r.reached.any() and (r.goal_step == 300).all()
    np.testing.assert_allclose(r.exponents.sum(axis=1), np.log(abs(np.linalg.det(phi))) / h, atol=1e-6)
    # with a given initial tangent u0 the finite-time MLE is log|Phi_d^N u0| / (N h) exactly
    u0 = np.array([0.6, 0.8])
    r1 = L.finite_time_mle(sysm, pol, episodes=1, goal=never, episode_length=N, initial_states=rest,
                           tangent0=u0[None, :, None])
    expect = np.log(np.linalg.norm(np.linalg.matrix_power(phi, N) @ u0)) / (N * h)
    assert abs(r1.mle[0] - expect) < 1e-5, (r1.mle, expect)
    lam_d = np.log(np.abs(np.linalg.eigvals(phi))).max() / h
    assert r1.mle[0] < -1.5  # finite-time value; -> lam_d as N -> infinity (O(1/N) offset)
    # the da/ds term matters: the open loop is unstable (exponent +sqrt(g))
    assert lam_d < -1.5


def test_goal_rule():
    g = L.GoalRule(upright=0.95, hold_time=0.05)  # K = 5 steps at dt = 0.01
    assert g.hold_steps(0.01) == 5
    u = np.zeros(101)
    u[10:13] = 1.0  # swings through: not held
    u[40:] = 1.0
    assert g.goal_step(u, 0.01) == (40, True)
    assert g.goal_step(np.zeros(101), 0.01) == (100, False)
    u = np.zeros(101)
    u[98:] = 1.0  # window would run past the end
    assert g.goal_step(u, 0.01) == (100, False)


def test_finite_time_mle_cut_at_goal_and_passive():
    sysm = load_system("pendulum")
    pol = _pendulum_feedback()
    # start upright: reached at t* = 1, estimate over that one step
    r = L.finite_time_mle(sysm, pol, episodes=3, seed=0, episode_length=200,
                          initial_states=(np.full((3, 1), 0.01), np.zeros((3, 1))))
    assert r.reached.all() and (r.goal_step == 1).all()
    assert np.isnan(r.running[:, 1:]).all() and np.allclose(r.running[:, 0], r.mle)
    # passive, hanging down: never reached, whole episode, MLE ~ 0 (centre), finite
    p = L.finite_time_mle(sysm, None, episodes=3, seed=0, episode_length=500)
    assert not p.reached.any() and (p.goal_step == 500).all()
    assert np.all(np.abs(p.mle) < 0.5)
    assert p.returns.shape == (3,) and np.all(p.returns >= 0)


@pytest.mark.parametrize("name,with_policy", [("acrobot", False), ("cartpole", True)])
def test_finite_time_mle_matches_two_trajectory_separation(name, with_policy):
    """Independent reference: two Simulator trajectories 1e-7 apart, under the same closed loop."""
    sysm = load_system(name)
    task = SwingUpTask(sysm)
    sim = Simulator(sysm)
    n = sysm.n
    pol = None
    if with_policy:
        torch.manual_seed(1)
        pol = torch.nn.Sequential(torch.nn.Linear(task.obs_dim, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1),
                                  torch.nn.Tanh()).double()
    q0 = np.zeros(n)
    q0[sysm.revolute_idx[0]] = np.pi / 2
    rng = np.random.default_rng(0)
    u0 = rng.standard_normal(2 * n)
    u0 /= np.linalg.norm(u0)
    N = 200

    def roll(s):
        for _ in range(N):
            a = np.zeros(sysm.n_actuators)
            if pol is not None:
                with torch.no_grad():
                    a = pol(torch.tensor(task.observation(s[:n], s[n:])[None])).numpy()[0]
            r = sim.step(s[:n], s[n:], sysm.actuation_matrix @ np.clip(a, -1, 1))
            s = np.concatenate([r.q, r.v])
        return s

    s0 = np.concatenate([q0, np.zeros(n)])
    eps = 1e-7
    d = roll(s0 + eps * u0) - roll(s0)
    d[sysm.revolute_idx] = np.mod(d[sysm.revolute_idx] + np.pi, 2 * np.pi) - np.pi
    ref = np.log(np.linalg.norm(d) / eps) / (N * sysm.dt)
    r = L.finite_time_mle(sysm, pol, episodes=1, goal=L.GoalRule(upright=1.01), episode_length=N,
                          initial_states=(q0[None], np.zeros((1, n))), tangent0=u0[None, :, None])
    assert abs(r.mle[0] - ref) < 1e-4, (r.mle, ref)
    assert abs(ref) > 0.05  # a non-trivial growth rate


@pytest.mark.slow
def test_erd_double_pendulum_chaotic_and_continuous_joints_agree(erd_double_pendulum,
                                                                 erd_double_pendulum_continuous):
    """example-robot-data's double pendulum, passive, from q = (1, 0): positive MLE, +- pairs, and the
    continuous-joint variant (Pinocchio's (cos, sin) configuration) gives the same spectrum."""
    import warnings

    from physmbrl.system import System
    out = []
    for urdf in (erd_double_pendulum, erd_double_pendulum_continuous):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sysm = System(urdf, dt=0.002)
        out.append(L.system_lyapunov(sysm, np.array([1.0, 0.0, 0.0, 0.0]), 20.0, k=4).exponents)
    lam = out[0]
    assert lam[0] > 1.0
    assert abs(lam[0] + lam[3]) < 0.02 * lam[0] and abs(lam[1] + lam[2]) < 0.02 * lam[0]
    np.testing.assert_allclose(out[1], out[0], atol=1e-8)


@pytest.mark.slow
def test_lorenz_mle_long():
    f, jac = L.lorenz()
    s0 = np.array([1.0, 1.0, 1.0]) + np.random.default_rng(1).standard_normal((16, 3))
    r = L.ode_lyapunov(f, jac, s0, 0.01, 1000.0, t_transient=20.0, renorm_every=10)
    assert abs(r.mle - 0.9056) < 0.005, r.mle


def test_whole_episode_mle_equals_never_reached_goal():
    sysm = load_system("pendulum")
    pol = _pendulum_feedback()
    init = (np.full((2, 1), 0.3), np.zeros((2, 1)))
    a = L.finite_time_mle(sysm, pol, episodes=2, seed=3, episode_length=300, initial_states=init)
    b = L.finite_time_mle(sysm, pol, episodes=2, seed=3, episode_length=300, initial_states=init,
                          goal=L.GoalRule(upright=1.01))
    assert a.reached.all() and (a.goal_step < 300).all() and not b.reached.any()
    np.testing.assert_allclose(a.whole_episode, b.mle, rtol=1e-12)
    np.testing.assert_allclose(b.whole_episode, b.mle, rtol=1e-12)
