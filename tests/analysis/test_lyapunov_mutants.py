"""Tests written against the mutants of the Lyapunov code that survived tests/analysis/test_lyapunov.py.

The triage (which mutant each test kills, and why the others are equivalent or cosmetic) is
benchmarks/results/mutation/lyapunov_triage.md.  Every reference here is independent of the
code under test:

* maps whose tangent growth is known exactly per step (a step counter in the state and a
  growth ``exp(c(s))`` chosen by the test), so the running estimate, the renormalisation
  times and the convergence stop are predictable by hand;
* linear maps and linear ODEs from a known starting tangent u0: the finite-time exponent is
  ``log|M^N u0| / (N h)``, with M the matrix itself or, for ds/dt = A s, the step's
  stability polynomial ``I + hA + ... + (hA)^s / s!`` (exact for an explicit s-stage method of
  order s: classic RK4, s = 4, and Ralston's RK2, s = 2);
* the pendulum held at an equilibrium (upright at rest, or balanced by a constant torque),
  where the simulator's step is linear in the perturbation with ``A = [[0, 1], [g cos q*, 0]]``;
* central finite differences of an independent implementation (an RK4 written here, the
  Simulator), hand-computed values of the reference ODEs, and exact error messages.

The random starting tangent is documented as "random orthonormal, drawn with
``numpy.random.default_rng(seed)``": :func:`_start` draws it the same way (a standard normal
(B, d, k) array, orthonormalised), so the seed tests can predict the finite-time value.
"""

import math

import numpy as np
import pytest
import scipy.linalg as sl
import torch

from physmbrl.analysis import finite_time as FT
from physmbrl.analysis import variational as L
from physmbrl.errors import ShapeError, SimulationError
from physmbrl.physics.sim import Simulator
from physmbrl.physics.system import load_system

torch.set_num_threads(1)


# ---------------------------------------------------------------------------------------
# helpers (independent references)
# ---------------------------------------------------------------------------------------
def _start(seed, B, d, k):
    """The documented random orthonormal start: default_rng(seed).standard_normal((B, d, k)), QR."""
    return np.linalg.qr(np.random.default_rng(seed).standard_normal((B, d, k)))[0]


def _stability_poly(hA, order):
    """I + hA + (hA)^2/2 + ... + (hA)^order/order!: the RK4 (order 4) or any 2-stage order-2 RK
    (Ralston, order 2) step of ds/dt = A s."""
    M, P = np.eye(len(hA)), np.eye(len(hA))
    for j in range(1, order + 1):
        P = P @ hA / j
        M = M + P
    return M


def _finite_time(M, u0, N, h, N0=0):
    """log(|M^(N0+N) u0| / |M^N0 u0|) / (N h): the finite-time exponent of the linear map M counted
    over N steps after N0 uncounted ones."""
    w = np.linalg.matrix_power(M, N0) @ u0
    return math.log(np.linalg.norm(np.linalg.matrix_power(M, N) @ w) / np.linalg.norm(w)) / (N * h)


def _counter_map(log_growth):
    """A map on (B, 1) states that counts steps (s' = s + 1) and multiplies the tangent by
    exp(log_growth(s')) (per row): the log growth of every step is known exactly."""
    def step(S, U):
        Sn = S + 1.0
        return Sn, U * np.exp(log_growth(Sn[:, 0]))[:, None, None]
    return step


def _wrap_diff(sysm, d):
    d = np.array(d, dtype=float)
    r = sysm.revolute_idx
    d[..., r] = np.mod(d[..., r] + np.pi, 2 * np.pi) - np.pi
    return d


# ---------------------------------------------------------------------------------------
# GoalRule
# ---------------------------------------------------------------------------------------
def test_goal_rule_edges():
    """Edges of the goal rule, by hand: K = 1 when hold_time <= dt, the threshold itself counts
    (>=), a window that ends exactly at the last state counts, and t* >= 1 even when s_0 is up."""
    assert FT.GoalRule(hold_time=0.01).hold_steps(0.01) == 1
    assert FT.GoalRule(hold_time=0.0).hold_steps(0.01) == 1
    assert FT.GoalRule(hold_time=0.004).hold_steps(0.01) == 1
    u = np.zeros(21)
    u[7] = 1.0  # K = 1: a single upright state is enough
    assert FT.GoalRule(hold_time=0.01).goal_step(u, 0.01) == (7, True)
    g = FT.GoalRule(upright=0.95, hold_time=0.05)  # K = 5 at dt = 0.01
    u = np.zeros(101)
    u[30:35] = 0.95  # exactly at the threshold for K states
    assert g.goal_step(u, 0.01) == (30, True)
    u[34] = np.nextafter(0.95, 0.0)  # one of them just below: not held
    assert g.goal_step(u, 0.01) == (100, False)
    u = np.zeros(101)
    u[96:] = 1.0  # the window u[96:101] ends at the last state T = 100
    assert g.goal_step(u, 0.01) == (96, True)
    # the shortest episodes in which a window fits: T = K and T = K + 1
    assert g.goal_step(np.array([0, 1, 1, 1, 1, 1.0]), 0.01) == (1, True)
    assert g.goal_step(np.array([0, 0, 1, 1, 1, 1, 1.0]), 0.01) == (2, True)
    assert g.goal_step(np.ones(6), 0.01) == (1, True)  # up from the start: t* = 1, not 0
    assert g.goal_step(np.ones(5), 0.01) == (4, False)  # T = 4 < K: cannot fit


# ---------------------------------------------------------------------------------------
# FiniteTimeMLE.summary
# ---------------------------------------------------------------------------------------
def test_finite_time_summary_by_hand():
    r = FT.FiniteTimeMLE(mle=np.array([0.1, 0.3]), exponents=np.array([[0.1], [0.3]]),
                         reached=np.array([True, False]), goal_step=np.array([50, 100]),
                         running=np.zeros((2, 100)), returns=np.array([10.0, 20.0]), dt=0.02)
    # mean t* = 75 steps * 0.02 s; std of (0.1, 0.3) = 0.1
    assert r.summary() == ("finite-time MLE +0.2000 +- 0.1000 1/s over 2 episodes; goal reached in 1/2 "
                           "(mean t* = 1.50 s); mean return 15.0")


# ---------------------------------------------------------------------------------------
# _renormalise and _check_batch, through map_lyapunov
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("factor", [0.0, np.inf, np.nan])
def test_collapsed_or_nonfinite_tangent_raises(factor):
    with np.errstate(all="ignore"):
        # at the last (here the only) step: no later step may catch it instead
        with pytest.raises(FloatingPointError, match=r"a tangent vector collapsed to zero or became non-finite; "
                                                     r"renormalise more often \(smaller renorm_every\)"):
            L.map_lyapunov(lambda S, U: (S, U * factor), np.ones(2), 0.1, 1)

        # k = 2: only the second vector collapses (or one entry becomes non-finite)

        def step(S, U):
            U = U.copy()
            if factor == 0.0:
                U[:, :, 1] = 0.0
            else:
                U[:, 1, 1] *= factor
            return S, U
        with pytest.raises(FloatingPointError, match=r"the tangent vectors became degenerate or non-finite; "
                                                     r"renormalise more often \(smaller renorm_every\)"):
            L.map_lyapunov(step, np.ones(2), 0.1, 1, k=2)


def test_state_shape_and_value_errors():
    ident = lambda S, U: (S, U)
    with pytest.raises(ShapeError, match=r"^s0 must have shape \(d,\) or \(B, d\), got \(2, 2, 2\)$"):
        L.map_lyapunov(ident, np.ones((2, 2, 2)), 0.1, 5)
    with pytest.raises(ValueError, match=r"^s0 contains NaN or inf$"):
        L.map_lyapunov(ident, np.array([1.0, np.nan]), 0.1, 5)
    with pytest.raises(ValueError, match=r"^k must be between 1 and the state dimension 2, got 3$"):
        L.map_lyapunov(ident, np.ones(2), 0.1, 5, k=3)
    with pytest.raises(ValueError, match=r"^k must be between 1 and the state dimension 2, got 0$"):
        L.map_lyapunov(ident, np.ones(2), 0.1, 5, k=0)
    for kw in ({"n_steps": 0}, {"n_steps": 5, "renorm_every": 0}):
        with pytest.raises(ValueError, match=r"n_steps and renorm_every must be at least 1"):
            L.map_lyapunov(ident, np.ones(2), 0.1, **kw)


def test_float32_state_is_integrated_in_float64():
    """A float32 s0 is the same start as its float64 value: the chaotic Lorenz run over 10 s must agree
    to the last bit (integrated in float32, the state's roundoff grows and the estimate moves by ~2e-5)."""
    f, jac = L.lorenz()
    s32 = np.array([1.0, 2.0, 3.0], dtype=np.float32)
    a = L.ode_lyapunov(f, jac, s32, 0.01, 10.0)
    b = L.ode_lyapunov(f, jac, s32.astype(float), 0.01, 10.0)
    np.testing.assert_array_equal(a.running, b.running)


# ---------------------------------------------------------------------------------------
# map_lyapunov: defaults, renormalisation, transient, convergence stop, batch, k > 1, seed
# ---------------------------------------------------------------------------------------
def test_map_lyapunov_defaults_one_step_and_no_convergence_flag():
    """Defaults: one exponent, renormalised (and recorded) every step; n_steps = 1 is allowed; no tol
    means converged is False.  The map doubles the tangent: exponent log 2 / dt."""
    dt = 0.25
    r = L.map_lyapunov(lambda S, U: (S, 2.0 * U), np.ones(3), dt, 7)
    assert r.exponents.shape == (1,) and r.per_trajectory.shape == (1, 1) and r.running.shape == (7, 1, 1)
    np.testing.assert_allclose(r.times, dt * np.arange(1, 8), rtol=1e-15)
    np.testing.assert_allclose(r.running[:, 0, 0], math.log(2.0) / dt, rtol=1e-14)
    assert r.converged is False
    r1 = L.map_lyapunov(lambda S, U: (S, 3.0 * U), np.ones(2), dt, 1, k=2)
    np.testing.assert_allclose(r1.exponents, [math.log(3.0) / dt] * 2, rtol=1e-14)
    np.testing.assert_allclose(r1.times, [dt])


def test_map_lyapunov_transient_renormalised_and_not_counted():
    """Growth e^1 per step for the first 800 steps (e^800 overflows: the transient must renormalise
    every renorm_every steps), then e^(i) at counted step i: the estimate after counted step i is
    (1 + ... + i) / (i dt) = (i + 1) / (2 dt), independent of the transient."""
    T0, dt = 800, 0.1
    step = _counter_map(lambda c: np.where(c <= T0, 1.0, c - T0))
    r = L.map_lyapunov(step, np.zeros(1), dt, 10, transient_steps=T0)
    np.testing.assert_allclose(r.running[:, 0, 0], (np.arange(1, 11) + 1) / (2 * dt), rtol=1e-13)
    # every 3 steps, and at the last step: t = 3, 6, 9, 10 steps
    r3 = L.map_lyapunov(step, np.zeros(1), dt, 10, transient_steps=T0, renorm_every=3)
    np.testing.assert_allclose(r3.times, dt * np.array([3, 6, 9, 10]), rtol=1e-15)
    np.testing.assert_allclose(r3.running[:, 0, 0], (np.array([3, 6, 9, 10]) + 1) / (2 * dt), rtol=1e-13)
    assert r3.mle == pytest.approx(11 / (2 * dt), rel=1e-13)


def test_map_lyapunov_convergence_stop_schedule():
    """The stop rule by hand.  Checks at every ``window`` steps (on renormalisation steps); stop at the
    first check whose batch-mean estimate changed by less than tol since the previous check."""
    dt = 0.5
    # no growth at all: the estimate is exactly 0, so the second check stops
    ident = _counter_map(lambda c: np.zeros_like(c))
    r = L.map_lyapunov(ident, np.zeros(1), dt, 1000, tol=1e-3, window_steps=7)
    assert r.converged is True and len(r.times) == 14 and r.times[-1] == 14 * dt
    # the default window is max(renorm_every, n_steps // 20) = 50 for 1010 steps
    r = L.map_lyapunov(ident, np.zeros(1), dt, 1010, tol=1e-3)
    assert r.converged is True and len(r.times) == 100
    # tol = 0: "changed by less than 0" never holds, so it runs to the end
    r = L.map_lyapunov(ident, np.zeros(1), dt, 60, tol=0.0, window_steps=5)
    assert r.converged is False and len(r.times) == 60
    # a jump: log growth 1 at counted step 10 only; estimate 0 before, 1 / (i dt) from step 10 on.
    # Checks at 5, 10, 15, 20, 25 steps: changes 0.2, 1/15, 1/30, 0.02 (per s): the first below 0.024
    # is at 25 steps
    jump = _counter_map(lambda c: (c == 10).astype(float))
    r = L.map_lyapunov(jump, np.zeros(1), dt, 1000, tol=0.024, window_steps=5)
    assert r.converged is True and len(r.times) == 25
    assert r.mle == pytest.approx(1 / (25 * dt), rel=1e-14)
    # renorm_every = 2 and window 5: checks only on even steps at least 5 after the last: 6, 12, 18, 24:
    # estimates 0, 1/6, 1/9, 1/12 per s: changes 1/6, 1/18, 1/36, the first below 0.04 at 24 steps
    r = L.map_lyapunov(jump, np.zeros(1), dt, 1000, tol=0.04, window_steps=5, renorm_every=2)
    assert r.converged is True and r.times[-1] == 24 * dt


def test_map_lyapunov_batch_and_spectrum():
    """Three trajectories under different diagonal maps diag(exp(a_b), exp(c_b)) per step, k = 2 after
    an aligning transient: per_trajectory holds each row's sorted (a_b, c_b) / dt, exponents their mean,
    running (R, B, k) the estimates at every step (constant here)."""
    dt = 0.5
    logs = np.array([[0.5, -1.0], [-0.2, 0.3], [0.1, 0.05]])
    D = np.stack([np.diag(np.exp(x)) for x in logs])  # (3, 2, 2)
    r = L.map_lyapunov(lambda S, U: (S, D @ U), np.zeros((3, 2)), dt, 6, k=2, transient_steps=800)
    expect = -np.sort(-logs, axis=1) / dt
    np.testing.assert_allclose(r.per_trajectory, expect, rtol=1e-12)
    np.testing.assert_allclose(r.exponents, expect.mean(axis=0), rtol=1e-12)
    assert r.running.shape == (6, 3, 2)
    np.testing.assert_allclose(r.running, np.broadcast_to(expect, (6, 3, 2)), rtol=1e-12)
    # per-row growth of a single vector (k = 1): rows grow by e^1 and e^3 per step
    r = L.map_lyapunov(_counter_map(lambda c: np.array([1.0, 3.0])), np.zeros((2, 1)), dt, 4)
    np.testing.assert_allclose(r.per_trajectory[:, 0], [2.0, 6.0], rtol=1e-14)
    assert r.mle == pytest.approx(4.0, rel=1e-14)


@pytest.mark.parametrize("seed", [0, 7])
def test_map_lyapunov_seed_sets_the_start(seed):
    """Three steps of a non-normal linear map: the finite-time exponent log|M^3 u0| / (3 dt) depends
    on the start u0, drawn from default_rng(seed)."""
    M = np.array([[1.2, 0.7], [0.1, 0.5]])
    u0 = _start(seed, 1, 2, 1)[0, :, 0]
    r = L.map_lyapunov(lambda S, U: (S, M @ U), np.zeros(2), 0.1, 3, seed=seed)
    assert r.mle == pytest.approx(_finite_time(M, u0, 3, 0.1), rel=1e-12)
    other = _finite_time(M, _start(seed + 1, 1, 2, 1)[0, :, 0], 3, 0.1)
    assert abs(r.mle - other) > 1e-2  # so the seed matters


def test_map_lyapunov_progress_bar_changes_nothing(capsys):
    step = _counter_map(lambda c: np.log1p(c))
    a = L.map_lyapunov(step, np.zeros(1), 0.1, 30, renorm_every=4, progress=True)
    b = L.map_lyapunov(step, np.zeros(1), 0.1, 30, renorm_every=4)
    np.testing.assert_array_equal(a.running, b.running)


# ---------------------------------------------------------------------------------------
# ode_lyapunov
# ---------------------------------------------------------------------------------------
def test_ode_lyapunov_defaults_and_seed_against_rk4_polynomial():
    """A linear ODE over 0.3 s from the seed's start: log|M^N u0| / (N h) with M the RK4 polynomial
    of hA; the defaults are one exponent, no transient, renormalisation every step."""
    A = np.array([[0.3, 2.0], [-0.5, -1.0]])
    h, N = 0.01, 30
    M = _stability_poly(h * A, 4)
    for seed in (0, 3):
        r = L.ode_lyapunov(*L.linear(A), np.ones(2), h, N * h, seed=seed)
        assert r.exponents.shape == (1,) and len(r.times) == N
        assert r.mle == pytest.approx(_finite_time(M, _start(seed, 1, 2, 1)[0, :, 0], N, h), rel=1e-10)
    # t_transient and renorm_every are passed on: 20 uncounted steps, estimates every 5
    r = L.ode_lyapunov(*L.linear(A), np.ones(2), h, N * h, t_transient=0.2, renorm_every=5, seed=3)
    np.testing.assert_allclose(r.times, h * np.arange(5, N + 1, 5), rtol=1e-12)
    assert r.mle == pytest.approx(_finite_time(M, _start(3, 1, 2, 1)[0, :, 0], N, h, N0=20), rel=1e-10)


def test_ode_lyapunov_window_in_time_units():
    """ds/dt = 0.3 s in 1-D: the log growth per step is the constant log p(0.3 h) (RK4 polynomial), so
    the estimate never changes and the run stops at the second check, 2 windows in."""
    f, jac = L.linear([[0.3]])
    h = 0.01
    lam = math.log(_stability_poly(np.array([[0.3 * h]]), 4)[0, 0]) / h
    r = L.ode_lyapunov(f, jac, np.ones(1), h, 10.0, tol=1e-9, window=0.05)  # 5 steps (default 50)
    assert r.converged is True and len(r.times) == 10 and r.mle == pytest.approx(lam, rel=1e-12)
    r = L.ode_lyapunov(f, jac, np.ones(1), h, 10.0, tol=1e-9, window=h)  # 1 step
    assert r.converged is True and len(r.times) == 2


# ---------------------------------------------------------------------------------------
# closed_loop_ode and zoh_tangent_step with an observation map and action-dependent Jacobians
# ---------------------------------------------------------------------------------------
def _bilinear_problem():
    """f(s, a) = A s + B a + a_0 C s + a_1^2 w (the action enters df/ds and df/da), a = tanh(W obs(s) + b)
    with the nonlinear observation obs(s) = [sin s, s^2]."""
    rng = np.random.default_rng(4)
    A, B, C = rng.standard_normal((3, 3)), rng.standard_normal((3, 2)), 0.5 * rng.standard_normal((3, 3))
    w = rng.standard_normal(3)
    f = lambda S, a: S @ A.T + a @ B.T + a[:, :1] * (S @ C.T) + a[:, 1:] ** 2 * w
    dfs = lambda S, a: A + a[:, 0, None, None] * C
    dfa = lambda S, a: np.stack([B[:, 0] + S @ C.T, B[:, 1] + 2 * a[:, 1:] * w], axis=2)
    torch.manual_seed(2)
    pol = torch.nn.Sequential(torch.nn.Linear(6, 2), torch.nn.Tanh()).double()
    obs = lambda St: torch.cat([torch.sin(St), St ** 2], dim=1)

    def act(S):  # the policy on the observation, computed here without policy_jacobian
        with torch.no_grad():
            return pol(torch.tensor(np.concatenate([np.sin(S), S ** 2], axis=1))).numpy()
    S = rng.standard_normal((4, 3))
    return f, dfs, dfa, pol, obs, act, S


def _central(fun, S, eps=1e-6):
    """(B, d_out, d) central differences of a batched map."""
    cols = [(fun(S + eps * e) - fun(S - eps * e)) / (2 * eps) for e in np.eye(S.shape[1])]
    return np.stack(cols, axis=2)


def test_closed_loop_ode_with_observation_against_finite_differences():
    f, dfs, dfa, pol, obs, act, S = _bilinear_problem()
    f_cl, jac_cl = L.closed_loop_ode(f, dfs, dfa, pol, obs)
    ref = lambda S: f(S, act(S))
    np.testing.assert_allclose(f_cl(S), ref(S), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(jac_cl(S), _central(ref, S), rtol=1e-7, atol=1e-8)


def test_zoh_tangent_step_with_observation_against_independent_rk4():
    f, dfs, dfa, pol, obs, act, S = _bilinear_problem()
    h = 0.05

    def rk4(S):  # classic RK4 with the action held over the step, written out here
        a = act(S)
        k1 = f(S, a)
        k2 = f(S + 0.5 * h * k1, a)
        k3 = f(S + 0.5 * h * k2, a)
        k4 = f(S + h * k3, a)
        return S + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    Sn, J = L.zoh_tangent_step(f, dfs, dfa, pol, h, obs=obs)(S, np.broadcast_to(np.eye(3), (4, 3, 3)))
    np.testing.assert_allclose(Sn, rk4(S), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(J, _central(rk4, S), rtol=1e-7, atol=1e-8)


# ---------------------------------------------------------------------------------------
# policy_jacobian
# ---------------------------------------------------------------------------------------
def test_policy_jacobian_float32_actor_closed_form():
    """A float32 actor a = tanh(W s + b): actions and da/ds = (1 - a^2) W, returned as float64."""
    torch.manual_seed(0)
    pol = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.Tanh())  # float32
    W, b = pol[0].weight.detach().double().numpy(), pol[0].bias.detach().double().numpy()
    S = np.random.default_rng(1).standard_normal((5, 3))
    A, dA = L.policy_jacobian(pol, S)
    a = np.tanh(S @ W.T + b)
    assert A.dtype == np.float64 and dA.dtype == np.float64
    np.testing.assert_allclose(A, a, atol=2e-6)
    np.testing.assert_allclose(dA, (1 - a ** 2)[:, :, None] * W[None], atol=2e-6)
    A2, none = L.policy_jacobian(pol, S, need_jacobian=False)
    assert none is None
    np.testing.assert_array_equal(A2, A)


def test_policy_jacobian_constant_and_zero_action_policies():
    class Constant(torch.nn.Module):  # an actor whose output does not depend on the observation
        def __init__(self):
            super().__init__()
            self.a = torch.nn.Parameter(torch.tensor([[0.3, -0.2]], dtype=torch.float64))

        def forward(self, o):
            return self.a.expand(o.shape[0], 2)
    S = np.random.default_rng(0).standard_normal((3, 4))
    A, dA = L.policy_jacobian(Constant(), S)
    np.testing.assert_array_equal(A, np.tile([[0.3, -0.2]], (3, 1)))
    np.testing.assert_array_equal(dA, np.zeros((3, 2, 4)))
    # no actions at all (m = 0): (B, 0) actions, (B, 0, d) Jacobian
    A, dA = L.policy_jacobian(lambda o: o[:, :0], S)
    assert A.shape == (3, 0) and dA.shape == (3, 0, 4)


def test_policy_jacobian_errors():
    S = np.zeros((3, 2))
    with pytest.raises(TypeError, match=r"the policy must return one tensor of actions \(B, m\); wrap a "
                                        r"stochastic actor so that it returns its deterministic"):
        L.policy_jacobian(lambda o: (o, o), S)
    with pytest.raises(ShapeError, match=r"the policy must map \(B, obs_dim\) to \(B, m\); got output shape "
                                         r"\(3,\) for input \(3, 2\)"):
        L.policy_jacobian(lambda o: o[:, 0], S)
    with pytest.raises(ShapeError, match=r"got output shape \(1, 2\) for input \(3, 2\)"):
        L.policy_jacobian(lambda o: o[:1], S)
    with pytest.raises(ValueError, match=r"the policy returned NaN or inf actions"):
        L.policy_jacobian(lambda o: o / 0.0, S)


# ---------------------------------------------------------------------------------------
# _system_step and system_lyapunov against the Simulator and the pendulum's equilibria
# ---------------------------------------------------------------------------------------
def test_system_step_constant_action_matches_simulator():
    """Constant actions beyond the clip bound, RK2 at half the control step, across the +-pi wrap:
    the state equals Simulator.step with the clipped action (given here as +-1) and the tangent its
    central differences."""
    sysm = load_system("cartpole")
    h = sysm.dt / 2
    sim = Simulator(sysm, dt=h, integrator="rk2")
    n = sysm.n
    s = np.array([0.2, np.pi - 0.01, -0.3, 4.0])  # the pole angle crosses +pi in this step

    def sim_map(s, a):
        r = sim.step(s[:n], s[n:], sysm.actuation_matrix @ np.array([a]))
        return np.concatenate([r.q, r.v])
    for action, clipped in ((1.5, 1.0), (-1.7, -1.0)):
        Sn, J = FT._system_step(sysm, "rk2", h, action=np.array([action]))(s[None], np.eye(4)[None])
        expect = sim_map(s, clipped)
        assert expect[1] < 0  # wrapped to near -pi
        np.testing.assert_allclose(Sn[0], expect, rtol=0, atol=1e-12)
        eps = 1e-6
        fd = np.stack([_wrap_diff(sysm, sim_map(s + eps * e, clipped) - sim_map(s - eps * e, clipped)) / (2 * eps)
                       for e in np.eye(4)], axis=1)
        np.testing.assert_allclose(J[0], fd, rtol=1e-6, atol=1e-7)


def test_system_step_errors():
    sysm = load_system("cartpole")
    two = torch.nn.Linear(5, 2).double()
    with pytest.raises(ShapeError, match=r"^cartpole: the policy returns 2 actions, the system has 1 actuators$"):
        FT._system_step(sysm, "rk4", sysm.dt, two)(np.zeros((1, 4)), np.eye(4)[None])
    with np.errstate(all="ignore"):
        with pytest.raises(SimulationError, match=r"^cartpole: the state became non-finite$"):
            FT.system_lyapunov(sysm, np.array([0.0, 0.5, 0.0, 1e200]), 0.05)
    with pytest.raises(ShapeError, match=r"^pendulum: s0 must have 2n = 2 entries \(q then v\), got 3$"):
        FT.system_lyapunov("pendulum", np.zeros(3), 1.0)
    with pytest.raises(ShapeError, match=r"^acrobot: s0 must have 2n = 4 entries \(q then v\), got 3$"):
        FT.system_lyapunov("acrobot", np.zeros((2, 3)), 1.0)


def _pendulum_A(sysm, q_star=0.0):
    # theta'' = g sin(theta) + 2 a (theta = 0 upright; mass 1 at 1 m, actuation scale 2), linearised
    return np.array([[0.0, 1.0], [sysm.gravity * math.cos(q_star), 0.0]])


def test_system_lyapunov_pendulum_upright_options():
    """The passive pendulum at rest upright stays there, so its tangent map is the integrator's
    stability polynomial of hA: the finite-time exponents are closed forms in h, the start u0 (seed)
    and the transient."""
    sysm = load_system("pendulum")  # dt = 0.02
    A = _pendulum_A(sysm)
    h, N = 0.01, 50  # not the system's dt
    M2, M4 = _stability_poly(h * A, 2), _stability_poly(h * A, 4)
    s0 = np.zeros(2)
    r = FT.system_lyapunov(sysm, s0, N * h, integrator="rk2", dt=h, seed=3)
    assert r.exponents.shape == (1,)
    np.testing.assert_allclose(r.times, h * np.arange(1, N + 1), rtol=1e-12)
    assert r.mle == pytest.approx(_finite_time(M2, _start(3, 1, 2, 1)[0, :, 0], N, h), rel=1e-9)
    r = FT.system_lyapunov(sysm, s0, N * h, dt=h, t_transient=0.2, renorm_every=5, seed=3)
    np.testing.assert_allclose(r.times, h * np.arange(5, N + 1, 5), rtol=1e-12)
    assert r.mle == pytest.approx(_finite_time(M4, _start(3, 1, 2, 1)[0, :, 0], N, h, N0=20), rel=1e-9)


def test_system_lyapunov_constant_action_equilibrium():
    """A constant action 1.5 (clipped to 1) balances the pendulum at q* = asin(-2/g): from there the
    tangent map is the RK4 polynomial of h [[0, 1], [g cos q*, 0]] (k = 2: both exponents)."""
    sysm = load_system("pendulum")
    h, N = sysm.dt, 25
    q_star = math.asin(-2.0 / sysm.gravity)
    M = _stability_poly(h * _pendulum_A(sysm, q_star), 4)
    U0 = _start(0, 1, 2, 2)[0]
    r = FT.system_lyapunov(sysm, np.array([q_star, 0.0]), N * h, k=2, action=np.array([1.5]), seed=0)
    lam1 = _finite_time(M, U0[:, 0], N, h)
    lam_sum = math.log(abs(np.linalg.det(M))) / h
    np.testing.assert_allclose(r.exponents, [lam1, lam_sum - lam1], rtol=1e-9, atol=1e-9)


def test_system_lyapunov_window_and_tol():
    """At the upright rest state after a 4 s aligning transient the log growth per step is the constant
    log rho(M4): the run stops at the second check, 2 windows in (0.1 s = 5 steps; default 10)."""
    sysm = load_system("pendulum")
    h = sysm.dt
    lam = math.log(max(abs(np.linalg.eigvals(_stability_poly(h * _pendulum_A(sysm), 4))))) / h
    r = FT.system_lyapunov(sysm, np.zeros(2), 4.0, t_transient=4.0, tol=1e-8, window=0.1)
    assert r.converged is True and len(r.times) == 10 and r.mle == pytest.approx(lam, rel=1e-9)
    r = FT.system_lyapunov(sysm, np.zeros(2), 4.0, t_transient=4.0, tol=1e-8, window=h)
    assert r.converged is True and len(r.times) == 2


# ---------------------------------------------------------------------------------------
# finite_time_mle: validation, the leading exponent with k = 2, stored fields, progress
# ---------------------------------------------------------------------------------------
def _pendulum_feedback(ws=-10.0, wv=-2.0):
    pol = torch.nn.Linear(3, 1, bias=False).double()  # obs = [cos q, sin q, v]
    with torch.no_grad():
        pol.weight.copy_(torch.tensor([[0.0, ws, wv]]))
    return pol


def test_finite_time_mle_validation():
    with pytest.raises(ValueError, match=r"^k must be between 1 and 2n = 2, got 3$"):
        FT.finite_time_mle("pendulum", k=3, episode_length=5)
    with pytest.raises(ValueError, match=r"^episodes must be at least 1, got 0$"):
        FT.finite_time_mle("pendulum", episodes=0, episode_length=5)


def test_finite_time_mle_k2_fields_and_progress(capsys):
    """Upright feedback at rest (a linear closed loop, the ZOH sampling Phi of [[0, 1], [g + 2 ws, 2 wv]],
    here overdamped: exponents about -0.67 and -18.3): with the tangent vectors (u0, u1) given, the first
    exponent is log|Phi^N u0| / (N h) and the two sum to log|det Phi| / h; exponents are sorted descending
    and mle is the larger.  The stored fields are the system's dt and the rule used."""
    sysm = load_system("pendulum")
    ws, wv, h, N = -10.0, -8.0, sysm.dt, 60
    pol = _pendulum_feedback(ws, wv)
    Mx = np.zeros((3, 3))
    Mx[:2, :2], Mx[:2, 2:] = _pendulum_A(sysm), [[0.0], [2.0]]
    E = sl.expm(Mx * h)
    phi = E[:2, :2] + E[:2, 2:] @ np.array([[ws, wv]])
    c, s = math.cos(2.0), math.sin(2.0)
    U0 = np.array([[c, -s], [s, c]])
    lam0 = _finite_time(phi, U0[:, 0], N, h)
    lam_sum = math.log(abs(np.linalg.det(phi))) / h
    expect = sorted([lam0, lam_sum - lam0], reverse=True)
    assert expect[0] - expect[1] > 1.0
    never = FT.GoalRule(upright=1.01)
    rest = (np.zeros((1, 1)), np.zeros((1, 1)))
    r = FT.finite_time_mle(sysm, pol, episodes=1, k=2, goal=never, episode_length=N, initial_states=rest,
                           tangent0=U0[None])
    np.testing.assert_allclose(r.exponents[0], expect, atol=1e-5)
    assert r.mle[0] == pytest.approx(expect[0], abs=1e-5)
    assert r.dt == h and r.goal is never
    # float32 inputs are their float64 values: the same numbers to the last bit
    U32 = U0.astype(np.float32)
    r32 = FT.finite_time_mle(sysm, pol, episodes=1, k=2, goal=never, episode_length=N,
                             initial_states=(np.full((1, 1), 0.1, np.float32), np.zeros((1, 1), np.float32)),
                             tangent0=U32[None])
    r64 = FT.finite_time_mle(sysm, pol, episodes=1, k=2, goal=never, episode_length=N,
                             initial_states=(np.full((1, 1), np.float32(0.1), float), np.zeros((1, 1))),
                             tangent0=U32[None].astype(float))
    np.testing.assert_array_equal(r32.exponents, r64.exponents)
    np.testing.assert_array_equal(r32.running, r64.running)
    # progress bar on: the same numbers; the default rule is GoalRule(0.95, 0.5); reached is a mask
    init = (np.array([[0.01], [2.5]]), np.zeros((2, 1)))  # upright (reached at once) and hanging
    a = FT.finite_time_mle(sysm, pol, episode_length=40, initial_states=init, progress=True)
    b = FT.finite_time_mle(sysm, pol, episode_length=40, initial_states=init)
    np.testing.assert_array_equal(a.mle, b.mle)
    assert a.goal == FT.GoalRule(0.95, 0.5)
    assert a.reached.dtype == bool and a.reached.tolist() == [True, False]
    assert a.mle[a.reached].tolist() == [a.mle[0]]
    assert "over 2 episodes; goal reached in 1/2" in a.summary()


# ---------------------------------------------------------------------------------------
# the reference ODEs against their closed forms
# ---------------------------------------------------------------------------------------
def test_reference_odes_closed_forms():
    S = np.array([[1.0, 2.0, 3.0], [-0.5, 0.7, 20.0]])
    f, jac = L.lorenz()  # (10, 28, 8/3)
    np.testing.assert_allclose(f(S[:1]), [[10.0, 23.0, -6.0]], rtol=1e-15)
    np.testing.assert_allclose(jac(S), _central(f, S), rtol=1e-8, atol=1e-8)
    f, jac = L.damped_pendulum()  # theta'' = -9.8 sin(theta) - 0.5 theta'
    P = np.array([[0.3, -1.2], [2.0, 0.4]])
    np.testing.assert_allclose(f(P), np.stack([P[:, 1], -9.8 * np.sin(P[:, 0]) - 0.5 * P[:, 1]], axis=1),
                               rtol=1e-15)
    np.testing.assert_allclose(jac(P), _central(f, P), rtol=1e-8, atol=1e-8)
    A = np.array([[1, 2], [3, 4]])
    f, jac = L.linear(A)
    np.testing.assert_array_equal(f(np.array([[1.0, -1.0]])), [[-1.0, -1.0]])
    np.testing.assert_array_equal(jac(np.zeros((2, 2))), [A, A])
