"""Lyapunov exponents against known values (closed forms, literature, finite differences).

References: Lorenz (10, 28, 8/3) MLE 0.9056 (Sprott, "Chaos and Time-Series Analysis", 2003);
a linear system's exponents are the real parts of its eigenvalues; a ZOH-sampled linear
feedback loop's exponents are log|eig(Phi_d)|/h with Phi_d from the matrix exponential.
"""

import numpy as np
import pytest
import scipy.linalg as sl
import torch

from physmbrl.analysis import finite_time as F
from physmbrl.analysis import variational as L
from physmbrl.physics.system import load_system
from physmbrl.physics.sim import Simulator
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
    """README: the passive acrobot released from horizontal has MLE ~ 1.2 /s, spectrum in +- pairs.

    Measured (acrobot, dt = 0.01, t = 40 s, k = 4): the README's call gives
    (1.193, 0.011, -0.024, -1.201).  The trajectory is chaotic, so roundoff (another BLAS or
    Pinocchio build, FMA) grows to O(1) by ~20 s; 47 trajectories started 1e-10 from s0 stand in
    for that: their finite-time MLE spans [0.945, 1.428] (std 0.115), |lam0 + lam3| and
    |lam1 + lam2| reach 7.7% and 6.0% of lam0, and t |lam_mid| <= 7.9 (also <= 7.6 at t = 80 s:
    the O(1/t) of a finite-time zero exponent, below).  The single-trajectory bands are set from
    that spread.  The tighter check is the mean over 16 starts 1e-2 from s0 (independent within
    ~4 s; single values over 96 such starts: mean 1.177, std 0.142; six ensembles of 16 gave
    1.136 - 1.211): 1.18 +- 0.15 (~4 std of the mean).  Every gross bug leaves it: a time factor
    per step instead of per second (x0.01), h/2 or 2h (x2, x0.5), a sign error, or summing the
    log growth without renormalising (log|u_t| summed: O(t) too large).
    """
    sysm = load_system("acrobot")
    s0 = np.array([np.pi / 2, 0.0, 0.0, 0.0])  # both links horizontal, at rest
    t = 40.0
    lam = F.system_lyapunov(sysm, s0, t, k=4).exponents  # the README's exact call
    assert 0.75 < lam[0] < 1.7, lam
    # Hamiltonian: exponents in +- pairs; the middle two vanish as t -> inf (flow direction and
    # its symplectic conjugate, the energy gradient).  Along the flow the tangent is f(s_t) (up to
    # the RK4 error), whose norm stays within fixed bounds on the compact energy level away from
    # equilibria (E = 0 here, the equilibria have E = +-0.98, +-1.96), so its log growth is O(1) and a
    # finite-time zero exponent is O(1/t): bound C / t with C = 12 (measured t |lam_mid| <= 7.9).
    assert abs(lam[0] + lam[3]) < 0.15 * lam[0], lam
    assert abs(lam[1] + lam[2]) < 0.15 * lam[0], lam
    assert np.all(np.abs(lam[1:3]) < 12.0 / t), lam
    # one tangent vector on the same trajectory: the same MLE up to the O(1/t) alignment transient
    # of the other starting vector (measured 2.5 - 3.2% over 24 of the trajectories above)
    mle = F.system_lyapunov(sysm, s0, t, k=1, seed=1).mle
    assert abs(mle - lam[0]) < 0.05 * lam[0], (mle, lam)
    # the mean over 16 independent chaotic trajectories near s0 (here 1.148)
    S = s0 + 1e-2 * np.random.default_rng(0).standard_normal((16, 4))
    ens = F.system_lyapunov(sysm, S, t, k=4).exponents
    assert abs(ens[0] - 1.18) < 0.15, ens
    # six ensembles: |lam0 + lam3| <= 0.037, |lam1 + lam2| <= 0.022, |lam_mid| <= 0.099 (the mean of
    # the upper middle exponent is biased up by the same O(1/t), the lower one down)
    assert abs(ens[0] + ens[3]) < 0.06 and abs(ens[1] + ens[2]) < 0.05, ens
    assert np.all(np.abs(ens[1:3]) < 6.0 / t), ens


def test_system_tangent_is_derivative_of_simulator_closed_loop():
    """The closed-loop tangent map equals finite differences of Simulator.step under the policy."""
    sysm = load_system("cartpole")
    task = SwingUpTask(sysm)
    sim = Simulator(sysm)
    torch.manual_seed(0)
    pol = torch.nn.Sequential(torch.nn.Linear(task.obs_dim, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1),
                              torch.nn.Tanh()).double()
    step = F._system_step(sysm, "rk4", sysm.dt, pol)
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
    step0 = F._system_step(sysm, "rk4", sysm.dt, None, action=None)
    assert np.abs(step0(s[None], np.eye(4)[None])[1][0] - fd).max() > 1e-3


def _saturating_cartpole(N=300):
    """Cartpole under a = 3 sin(theta) + theta_dot (a torch Linear on obs [x, cos, sin, xdot, thetadot],
    no squashing): from theta = pi - 0.3 the raw action leaves [-1, 1] on about 60% of the steps, so
    the simulator's clip (and the tangent's da/ds = 0 there) is active for a large part of the run.
    Returns the system, task, simulator, policy, the closed-loop step (Simulator, clipped), s0, and the
    trajectory's states (N, 4) and raw actions (N,)."""
    sysm = load_system("cartpole")
    task = SwingUpTask(sysm)
    sim = Simulator(sysm)
    n = sysm.n
    pol = torch.nn.Linear(task.obs_dim, 1, bias=False).double()
    with torch.no_grad():
        pol.weight.copy_(torch.tensor([[0.0, 0.0, 3.0, 0.0, 1.0]]))

    def raw(s):
        with torch.no_grad():
            return pol(torch.tensor(task.observation(s[:n], s[n:])[None])).numpy()[0]

    def closed(s, clip=True):
        a = raw(s)
        r = sim.step(s[:n], s[n:], sysm.actuation_matrix @ (np.clip(a, -1, 1) if clip else a))
        return np.concatenate([r.q, r.v])

    s0 = np.array([0.0, np.pi - 0.3, 0.0, 0.0])
    states, acts = [], []
    s = s0
    for _ in range(N):
        states.append(s)
        acts.append(raw(s)[0])
        s = closed(s)
    return sysm, task, pol, closed, s0, np.array(states), np.array(acts)


def _wrap_diff(sysm, d):
    d = np.array(d, dtype=float)
    r = sysm.revolute_idx
    d[..., r] = np.mod(d[..., r] + np.pi, 2 * np.pi) - np.pi
    return d


def test_system_tangent_with_saturating_policy_matches_simulator_fd():
    """_system_step (behind system_lyapunov(policy=...) and finite_time_mle) with a policy whose raw
    output exceeds the clip bound: its tangent map at every state of the trajectory equals central
    differences of the clipped Simulator closed loop; where clipped, the policy term must vanish."""
    sysm, task, pol, closed, s0, states, acts = _saturating_cartpole()
    sat = np.abs(acts) > 1.0
    assert 0.3 < sat.mean() < 0.8, sat.mean()  # both regimes, the clipped one a large part
    # central differences of width 1e-6 never straddle the kink (|da/ds| eps << the margin)
    assert np.abs(np.abs(acts) - 1.0).min() > 1e-3
    _, J = F._system_step(sysm, "rk4", sysm.dt, pol)(states, np.broadcast_to(np.eye(4), (len(states), 4, 4)))
    eps = 1e-6

    def fd(s, clip=True):
        return np.stack([_wrap_diff(sysm, closed(s + eps * e, clip) - closed(s - eps * e, clip)) / (2 * eps)
                         for e in np.eye(4)], axis=1)

    FD = np.array([fd(s) for s in states])
    np.testing.assert_allclose(J, FD, rtol=1e-5, atol=1e-6)
    # meaningful: on the clipped steps the unclipped closed loop's derivative differs (the policy term)
    idx = np.flatnonzero(sat)[::10]
    unclipped = np.array([fd(states[i], clip=False) for i in idx])
    assert np.abs(unclipped - FD[idx]).max(axis=(1, 2)).min() > 1e-3


def test_finite_time_mle_with_saturating_policy_matches_two_trajectory_separation():
    """Independent references for the clipped closed loop over 300 steps (3 s), ~60% of them clipped:
    finite_time_mle against two Simulator trajectories 1e-7 apart, and system_lyapunov(policy, k=4):
    the sum of its exponents is log|det M|/t with M = ds_N/ds_0 by central differences of the N-step
    Simulator map (independent of the starting tangent vectors)."""
    N = 300
    sysm, task, pol, closed, s0, states, acts = _saturating_cartpole(N)
    assert 0.3 < np.mean(np.abs(acts) > 1.0) < 0.8
    n, t = sysm.n, N * sysm.dt

    def roll(s):
        for _ in range(N):
            s = closed(s)
        return s

    u0 = np.random.default_rng(0).standard_normal(4)
    u0 /= np.linalg.norm(u0)
    eps = 1e-7
    ref = np.log(np.linalg.norm(_wrap_diff(sysm, roll(s0 + eps * u0) - roll(s0))) / eps) / t
    r = F.finite_time_mle(sysm, pol, episodes=1, goal=F.GoalRule(upright=1.01), episode_length=N,
                          initial_states=(s0[None, :n], s0[None, n:]), tangent0=u0[None, :, None])
    # measured: 0.41317 both (difference 1e-7); treating the clipped steps as unclipped gives 2.50
    assert abs(r.mle[0] - ref) < 1e-4, (r.mle, ref)
    assert ref > 0.2
    # M's singular values span 25 .. 1.2e-7 (exponents +0.51 .. -4.09): a wider difference (1e-5, still
    # far from the kink) keeps roundoff out of the smallest; measured sums -5.323976 and -5.323989
    de = 1e-5
    M = np.stack([_wrap_diff(sysm, roll(s0 + de * e) - roll(s0 - de * e)) / (2 * de) for e in np.eye(4)],
                 axis=1)
    ref_sum = np.log(abs(np.linalg.det(M))) / t
    lam = F.system_lyapunov(sysm, s0, t, k=4, policy=pol).exponents
    assert abs(lam.sum() - ref_sum) < 1e-4, (lam, ref_sum)


def _saturated_oscillator(damping=0.5, gain=1.0):
    """x'' = -x - c x' + a, a = clip(k x', -0.5, 0.5): positive velocity feedback (A + BK unstable near
    the origin) limited by the clip, so the trajectory grows into a limit cycle that is clipped on
    ~40% of the steps.  Returns A, B, K and the torch policy a = K s."""
    A = np.array([[0.0, 1.0], [-1.0, -damping]])
    B = np.array([[0.0], [1.0]])
    K = np.array([[0.0, gain]])
    pol = torch.nn.Linear(2, 1, bias=False).double()
    with torch.no_grad():
        pol.weight.copy_(torch.tensor(K))
    return A, B, K, pol


def test_zoh_tangent_step_with_clip_matches_exact_sampled_map():
    """zoh_tangent_step(..., clip=c) (the map_lyapunov route) against the exactly sampled clipped loop
    s' = E11 s + E12 clip(K s, -c, c) (E = expm([[A, B], [0, 0]] h), independent of the RK4 code):
    the one-step tangent at every state equals its central differences, and the sum of the k = 2
    exponents over 400 steps equals log|det(ds_N/ds_0)|/t by central differences of the N-step map."""
    A, B, K, pol = _saturated_oscillator()
    h, c, N = 0.05, 0.5, 400
    f = lambda S, a: S @ A.T + a @ B.T
    dfs = lambda S, a: np.broadcast_to(A, (len(S), 2, 2))
    dfa = lambda S, a: np.broadcast_to(B, (len(S), 2, 1))
    Mx = np.zeros((3, 3))
    Mx[:2, :2], Mx[:2, 2:] = A, B
    E = sl.expm(Mx * h)
    phi = lambda s: E[:2, :2] @ s + E[:2, 2:] @ np.clip(K @ s, -c, c)
    s0 = np.array([0.1, 0.0])
    states = [s0]
    for _ in range(N - 1):
        states.append(phi(states[-1]))
    states = np.array(states)
    raw = states @ K[0]
    sat = np.abs(raw) > c
    assert 0.3 < sat.mean() < 0.6, sat.mean()
    assert np.abs(np.abs(raw) - c).min() > 1e-4  # no central difference straddles the kink
    step = L.zoh_tangent_step(f, dfs, dfa, pol, h, clip=c)
    _, J = step(states, np.broadcast_to(np.eye(2), (N, 2, 2)))
    eps = 1e-6
    FD = np.array([np.stack([(phi(s + eps * e) - phi(s - eps * e)) / (2 * eps) for e in np.eye(2)], axis=1)
                   for s in states])
    # RK4 vs the exact exponential: O((h |A|)^5 / 120) ~ 1e-8
    np.testing.assert_allclose(J, FD, rtol=1e-6, atol=1e-7)

    def roll(s):
        for _ in range(N):
            s = phi(s)
        return s

    eps = 1e-7
    M = np.stack([(roll(s0 + eps * e) - roll(s0 - eps * e)) / (2 * eps) for e in np.eye(2)], axis=1)
    ref_sum = np.log(abs(np.linalg.det(M))) / (N * h)
    r = L.map_lyapunov(step, s0, h, N, k=2)
    # measured 0.0825677 vs 0.0825676; without the clip in the tangent it would be ~tr(A + BK) = 0.5
    assert abs(r.exponents.sum() - ref_sum) < 1e-5, (r.exponents, ref_sum)
    assert abs(ref_sum - np.trace(A + B @ K)) > 0.2


def test_observation_torch_matches_task():
    for name in ("cart3pole", "acrobot", "pendulum"):
        sysm = load_system(name)
        task = SwingUpTask(sysm)
        S = np.random.default_rng(0).standard_normal((5, 2 * sysm.n))
        o = F.observation_torch(sysm, torch.tensor(S)).numpy()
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
    never = F.GoalRule(upright=1.01)
    N = 1000
    rest = (np.zeros((1, 1)), np.zeros((1, 1)))
    r = F.finite_time_mle(sysm, pol, episodes=1, k=2, goal=never, episode_length=300, initial_states=rest)
    assert not r.reached.any() and (r.goal_step == 300).all()
    np.testing.assert_allclose(r.exponents.sum(axis=1), np.log(abs(np.linalg.det(phi))) / h, atol=1e-6)
    # with a given initial tangent u0 the finite-time MLE is log|Phi_d^N u0| / (N h) exactly
    u0 = np.array([0.6, 0.8])
    r1 = F.finite_time_mle(sysm, pol, episodes=1, goal=never, episode_length=N, initial_states=rest,
                           tangent0=u0[None, :, None])
    expect = np.log(np.linalg.norm(np.linalg.matrix_power(phi, N) @ u0)) / (N * h)
    assert abs(r1.mle[0] - expect) < 1e-5, (r1.mle, expect)
    lam_d = np.log(np.abs(np.linalg.eigvals(phi))).max() / h
    assert r1.mle[0] < -1.5  # finite-time value; -> lam_d as N -> infinity (O(1/N) offset)
    # the da/ds term matters: the open loop is unstable (exponent +sqrt(g))
    assert lam_d < -1.5


def test_goal_rule():
    g = F.GoalRule(upright=0.95, hold_time=0.05)  # K = 5 steps at dt = 0.01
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
    r = F.finite_time_mle(sysm, pol, episodes=3, seed=0, episode_length=200,
                          initial_states=(np.full((3, 1), 0.01), np.zeros((3, 1))))
    assert r.reached.all() and (r.goal_step == 1).all()
    assert np.isnan(r.running[:, 1:]).all() and np.allclose(r.running[:, 0], r.mle)
    # passive, hanging down: never reached, whole episode, MLE ~ 0 (a centre: undamped, no actuation).
    # Bound: linearised, (omega dq, dv) rotates at omega = sqrt(g / l) (l = 1 m) with constant norm,
    # so |u_t| / |u_0| lies in [1/omega, omega] and |MLE| <= ln(omega) / T for ANY initial tangent;
    # the RK4 map's |eigenvalues| are 1 - O((omega h)^6) and the amplitude-dependent frequency
    # (amplitude ~0.01) adds a shear of ~t omega A^2 / 8 ~ 1e-3: both negligible, 5% margin.  At
    # T = 20 s this is 0.057 /s (measured |MLE| <= 0.016 over 15 episodes); an Euler-like tangent
    # would give ln(1 + (omega h)^2) / (2h) ~ 0.098 /s, a damped one -c/2.
    T = 1000
    p = F.finite_time_mle(sysm, None, episodes=3, seed=0, episode_length=T)
    assert not p.reached.any() and (p.goal_step == T).all()
    omega = np.sqrt(sysm.gravity)
    assert np.all(np.abs(p.mle) <= 1.05 * np.log(omega) / (T * sysm.dt)), p.mle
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
    r = F.finite_time_mle(sysm, pol, episodes=1, goal=F.GoalRule(upright=1.01), episode_length=N,
                          initial_states=(q0[None], np.zeros((1, n))), tangent0=u0[None, :, None])
    assert abs(r.mle[0] - ref) < 1e-4, (r.mle, ref)
    assert abs(ref) > 0.05  # a non-trivial growth rate


@pytest.mark.slow
def test_erd_double_pendulum_chaotic_and_continuous_joints_agree(erd_double_pendulum,
                                                                 erd_double_pendulum_continuous):
    """example-robot-data's double pendulum, passive, from q = (1, 0): positive MLE, +- pairs, and the
    continuous-joint variant (Pinocchio's (cos, sin) configuration) gives the same spectrum."""
    import warnings

    from physmbrl.physics.system import System
    out = []
    for urdf in (erd_double_pendulum, erd_double_pendulum_continuous):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sysm = System(urdf, dt=0.002)
        out.append(F.system_lyapunov(sysm, np.array([1.0, 0.0, 0.0, 0.0]), 20.0, k=4).exponents)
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
    a = F.finite_time_mle(sysm, pol, episodes=2, seed=3, episode_length=300, initial_states=init)
    b = F.finite_time_mle(sysm, pol, episodes=2, seed=3, episode_length=300, initial_states=init,
                          goal=F.GoalRule(upright=1.01))
    assert a.reached.all() and (a.goal_step < 300).all() and not b.reached.any()
    np.testing.assert_allclose(a.whole_episode, b.mle, rtol=1e-12)
    np.testing.assert_allclose(b.whole_episode, b.mle, rtol=1e-12)


# -- the command's input checks, before any computation ----------------------------------------
def _cli(capsys, *argv):
    from physmbrl.cli import main

    capsys.readouterr()
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, [x for x in err.splitlines() if x.strip()]


def test_cli_q0_nan_is_named_up_front_as_simulate_names_it(capsys, tmp_path):
    """lyapunov said "the state became non-finite" after starting; now the same check as simulate
    (System.check_initial), before the checkpoint (here a missing one) is even loaded."""
    rc, out, err = _cli(capsys, "lyapunov", "acrobot", "--q0", "nan", "0", "--checkpoint", tmp_path / "none.pt",
                        "--no-progress")
    expect = "--q0 has NaN for joint 'link1_joint' (NaN and inf cannot be simulated); give 2 finite number(s)"
    assert rc == 2 and err == [f"physmbrl lyapunov: error: {expect}"], err
    rc2, _, err2 = _cli(capsys, "simulate", "acrobot", "--q0", "nan", "0")
    assert rc2 == 2 and err2 == [f"physmbrl simulate: error: {expect}"]
    rc, out, err = _cli(capsys, "lyapunov", "acrobot", "--q0", "0", "0", "--v0", "0", "inf", "--no-progress")
    assert rc == 2 and err == ["physmbrl lyapunov: error: --v0 has inf for joint 'link2_joint' (NaN and inf "
                               "cannot be simulated); give 2 finite number(s)"], err
    rc, out, err = _cli(capsys, "lyapunov", "acrobot", "--v0", "0", "1", "--no-progress")
    assert rc == 2 and err == ["physmbrl lyapunov: error: --v0 needs --q0 (without --q0 every episode starts "
                               "in the task's initial state)"], err


@pytest.mark.parametrize("option", ["--csv", "--plot"])
def test_cli_unwritable_outputs_refused_before_computing(capsys, option):
    """--csv under a regular file failed with NotADirectoryError after every episode was run."""
    rc, out, err = _cli(capsys, "lyapunov", "pendulum", "--episodes", "1", "--episode-length", "20",
                        "--no-progress", option, "/etc/hostname/x.csv" if option == "--csv" else "/etc/hostname/x.png")
    assert rc == 2 and len(err) == 1 and out == "", (out, err)
    assert f"{option} /etc/hostname/x." in err[0] and "/etc/hostname is a file, not a directory" in err[0]


def test_cli_csv_written_where_asked(capsys, tmp_path):
    rc, out, err = _cli(capsys, "lyapunov", "pendulum", "--episodes", "1", "--episode-length", "20",
                        "--no-progress", "--csv", tmp_path / "r.csv")
    assert rc == 0, err
    assert f"csv          {tmp_path / 'r.csv'}" in out.splitlines()
    assert (tmp_path / "r.csv").read_text().startswith("episode,mle,")
