"""Exact Jacobians from pin.computeABADerivatives, checked against two independent references:
central finite differences of the simulator (pin.aba) and CasADi's algorithmic
differentiation of its own ABA expression."""

import numpy as np
import pytest

from physmbrl.physics.derivatives import dynamics_jacobians, step_jacobians
from physmbrl.physics.integrators import butcher_tableau
from physmbrl import paper
from physmbrl.errors import ShapeError
from physmbrl.physics.sim import Simulator
from physmbrl.physics.symbolic import compile_step
from urdf_tree import EXTRA_SYSTEMS, load_test_system

EXTRA = EXTRA_SYSTEMS
ALL = list(paper.SYSTEMS) + EXTRA
EPS = 1e-6  # central-difference step: truncation ~EPS^2, rounding ~1e-16/EPS


load = load_test_system


def random_states(system, nb, rng, vscale=2.0):
    n = system.n
    q = rng.uniform(-np.pi, np.pi, (nb, n))
    q[:, system.prismatic_idx] = rng.uniform(-2, 2, (nb, len(system.prismatic_idx)))
    return (np.concatenate([q, vscale * rng.standard_normal((nb, n))], axis=1),
            rng.uniform(-1, 1, (nb, system.n_actuators)))


def rel_err(J, ref):
    if ref.size == 0:  # no actuator (erd's double pendulum is passive)
        return 0.0
    return np.abs(J - ref).max() / max(np.abs(ref).max(), 1e-300)


def f_ref(system, s, a):
    """f(s, a) = (v, qdd) from System.acceleration (pin.aba), unclipped torques."""
    n = system.n
    return np.concatenate([s[n:], system.acceleration(s[:n], s[n:], system.actuation_matrix @ a)])


def step_ref(system, sim, s, a):
    """Simulator step, returned as the increment-preserving unwrapped state near s."""
    n = system.n
    r = sim.step(s[:n].copy(), s[n:].copy(), system.actuation_matrix @ a)
    return np.concatenate([r.q, r.v])


def central_fd(fun, s, a, wrap=None):
    d, m = len(s), len(a)
    Js, Ja = [], []
    for k in range(d):
        e = np.zeros(d)
        e[k] = EPS
        diff = fun(s + e, a) - fun(s - e, a)
        Js.append((wrap(diff) if wrap else diff) / (2 * EPS))
    for k in range(m):
        e = np.zeros(m)
        e[k] = EPS
        diff = fun(s, a + e) - fun(s, a - e)
        Ja.append((wrap(diff) if wrap else diff) / (2 * EPS))
    return np.array(Js).T, np.array(Ja).T.reshape(d, m)


@pytest.mark.parametrize("name", ALL)
def test_dynamics_jacobians_equal_central_differences(name):
    s = load(name)
    S, A = random_states(s, 10, np.random.default_rng(0))
    f, J, F = dynamics_jacobians(s, S, A)
    n = s.n
    assert f.shape == (10, 2 * n) and J.shape == (10, 2 * n, 2 * n) and F.shape == (10, 2 * n, s.n_actuators)
    for k in range(10):
        np.testing.assert_allclose(f[k], f_ref(s, S[k], A[k]), rtol=1e-12, atol=1e-12)
        Js, Ja = central_fd(lambda x, u: f_ref(s, x, u), S[k], A[k])
        assert rel_err(J[k], Js) <= 1e-6
        assert rel_err(F[k], Ja) <= 1e-6
        # structure: dq/dt = v, and passive joints get no torque (tau = B a)
        np.testing.assert_array_equal(J[k, :n], np.hstack([np.zeros((n, n)), np.eye(n)]))
        np.testing.assert_array_equal(F[k, :n], 0.0)
        np.testing.assert_allclose(F[k, n:], np.linalg.inv(s.mass_matrix(S[k, :n])) @ s.actuation_matrix,
                                   rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("integrator", ["rk4", "rk2"])
@pytest.mark.parametrize("name", ALL)
def test_step_jacobians_equal_central_differences(name, integrator):
    s = load(name)
    sim = Simulator(s, integrator=integrator)
    S, A = random_states(s, 5, np.random.default_rng(1))
    sn, J, F = step_jacobians(s, S, A, integrator)
    n = s.n
    rev = s.revolute_idx

    def wrap_diff(d):  # the simulator wraps angles; a difference of nearby angles re-wrapped
        d = d.copy()
        d[rev] = np.mod(d[rev] + np.pi, 2 * np.pi) - np.pi
        return d

    for k in range(5):
        ref = step_ref(s, sim, S[k], A[k])
        np.testing.assert_allclose(s.wrap(sn[k, :n]), ref[:n], rtol=0, atol=1e-12)
        np.testing.assert_allclose(sn[k, n:], ref[n:], rtol=0, atol=1e-12)
        Js, Ja = central_fd(lambda x, u: step_ref(s, sim, x, u), S[k], A[k], wrap=wrap_diff)
        assert rel_err(J[k], Js) <= 1e-6, (name, integrator, rel_err(J[k], Js))
        assert rel_err(F[k], Ja) <= 1e-6, (name, integrator, rel_err(F[k], Ja))


@pytest.mark.parametrize("integrator", ["rk4", "rk2"])
@pytest.mark.parametrize("name", ALL)
def test_step_jacobians_equal_casadi_ad(name, integrator):
    """Pinocchio's analytic chain rule == CasADi's AD of the independent SX ABA (VM, no compile)."""
    s = load(name)
    S, A = random_states(s, 100, np.random.default_rng(2))
    got = step_jacobians(s, S, A, integrator)
    ref = compile_step(s, integrator, compile=False).jacobians(S, A)
    for g, r in zip(got, ref):
        assert np.abs(g - r).max(initial=0.0) <= 1e-9


def test_continuous_joints_differentiate_in_the_angle():
    """erd's double pendulum with continuous joints (Pinocchio nq = 4) has the Jacobians of
    the same pendulum with revolute joints (nq = 2): Pinocchio's tangent coordinate is the angle."""
    rev, cont = load("erd_double_pendulum"), load("erd_double_pendulum_continuous")
    assert cont.model.nq == 4 and rev.model.nq == 2
    S, A = random_states(rev, 20, np.random.default_rng(3))
    for integ in ("rk4", "rk2"):
        for g, r in zip(step_jacobians(cont, S, A, integ), step_jacobians(rev, S, A, integ)):
            np.testing.assert_allclose(g, r, rtol=1e-12, atol=1e-12)


def test_batched_equals_single_and_dt():
    s = load("cart2pole")
    S, A = random_states(s, 4, np.random.default_rng(4))
    batch = step_jacobians(s, S, A, "rk2", dt=0.005)
    for k in range(4):
        for b, one in zip(batch, step_jacobians(s, S[k], A[k], "rk2", dt=0.005)):
            np.testing.assert_allclose(b[k], one, rtol=0, atol=0)
    # dt -> 0: the step tends to the identity plus dt times the continuous Jacobian
    h = 1e-7
    _, J, F = step_jacobians(s, S[0], A[0], "rk4", dt=h)
    _, Jc, Fc = dynamics_jacobians(s, S[0], A[0])
    np.testing.assert_allclose((J - np.eye(2 * s.n)) / h, Jc, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(F / h, Fc, rtol=1e-5, atol=1e-5)  # position rows: O(h)


def test_tableaux():
    A, b = butcher_tableau("rk2")
    np.testing.assert_allclose(A[1, 0], 2 / 3)
    np.testing.assert_allclose(b, [0.25, 0.75])
    with pytest.raises(ValueError, match="integrator"):
        butcher_tableau("euler")


def test_shape_errors():
    s = load("acrobot")
    with pytest.raises(ShapeError, match=r"\(2n,\)"):
        dynamics_jacobians(s, np.zeros(3), np.zeros(1))
    with pytest.raises(ShapeError, match="action"):
        step_jacobians(s, np.zeros((2, 4)), np.zeros((2, 2)))
