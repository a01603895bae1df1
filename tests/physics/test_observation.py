"""The observation codec, the angle wrap and the Runge-Kutta steps, on hand-computed values.

Codec: the layout for a tree whose prismatic and revolute joints alternate, the round trip
(with wrapping), numpy against torch.  Integrators: RK4 and Ralston's RK2 on a linear ODE
against the exact Taylor polynomials of exp(hM), Ralston's stages by hand, and the same
numbers from numpy, torch and CasADi.
"""

import math
import tempfile
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

from conftest import load
from physmbrl.physics.integrators import (butcher_tableau, ralston_step, rk4_step, rk_step,
                                  rk_step_jacobians)
from physmbrl.physics.observation import observation_dim
from physmbrl.physics.observation import ObservationCodec
from physmbrl.physics.sim import Simulator
from physmbrl.physics.system import System, wrap_angle
from physmbrl.tasks import SwingUpTask
from urdf_tree import write_tree_urdf


@pytest.fixture(scope="module")
def tree():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return System(write_tree_urdf(Path(tempfile.mkdtemp()) / "tree.urdf"))


@pytest.fixture(scope="module")
def cart_only(tmp_path_factory):
    """One prismatic joint and nothing else: an observation without angles."""
    path = tmp_path_factory.mktemp("cart") / "cart.urdf"
    path.write_text(
        '<?xml version="1.0"?><robot name="cart"><link name="base"/>'
        '<link name="cart"><inertial><origin xyz="0 0 0"/><mass value="1"/>'
        '<inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial></link>'
        '<joint name="x" type="prismatic"><parent link="base"/><child link="cart"/>'
        '<axis xyz="1 0 0"/><limit lower="-10" upper="10" effort="1" velocity="10"/></joint></robot>')
    with pytest.warns(UserWarning, match="position limits .* ignored"):
        return System(path)


# -- the codec ------------------------------------------------------------------------------
def test_layout_of_mixed_joint_order(tree):
    c = ObservationCodec(tree)
    assert tree.joint_kinds == ["prismatic", "revolute", "revolute", "prismatic", "revolute", "revolute"]
    assert c.prismatic == [0, 3] and c.revolute == [1, 2, 4, 5]
    assert c.obs_dim == 2 + 2 * 4 + 6 == observation_dim(tree) == SwingUpTask(tree).obs_dim
    q = np.array([0.5, 0.1, 0.2, -1.5, 0.4, 0.5])
    v = np.arange(6.0)
    expect = [0.5, -1.5, math.cos(0.1), math.sin(0.1), math.cos(0.2), math.sin(0.2),
              math.cos(0.4), math.sin(0.4), math.cos(0.5), math.sin(0.5), *v]
    np.testing.assert_allclose(c.encode(q, v), expect, rtol=0, atol=1e-15)
    assert c.encode_floats(q.tolist(), v.tolist()) == list(c.encode(q, v))


@pytest.mark.parametrize("name", ["cart3pole", "acrobot", "tree", "cart_only"])
def test_round_trip_wraps_angles_only(name, request):
    s = request.getfixturevalue(name) if name in ("tree", "cart_only") else load(name)
    c = ObservationCodec(s)
    rng = np.random.default_rng(0)
    q = rng.uniform(-12, 12, (7, 3, s.n))
    v = rng.standard_normal((7, 3, s.n))
    q2, v2 = c.decode(c.encode(q, v))
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_allclose(q2, s.wrap(q), rtol=0, atol=1e-12)  # prismatic ones untouched
    np.testing.assert_array_equal(q2[..., s.prismatic_idx], q[..., s.prismatic_idx])
    assert np.all(np.abs(q2[..., s.revolute_idx]) <= np.pi)


def test_decode_ignores_the_norm_of_cos_sin(tree):
    c = ObservationCodec(tree)
    q, v = np.array([0.5, 3.0, -2.0, 1.0, 0.3, -0.7]), np.ones(6)
    obs = c.encode(q, v)
    obs[2:10] *= 3.0  # a learned model need not predict unit (cos, sin)
    np.testing.assert_allclose(c.decode(obs)[0], q, rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", ["cart3pole", "tree", "cart_only"])
def test_numpy_and_torch_agree(name, request):
    s = request.getfixturevalue(name) if name in ("tree", "cart_only") else load(name)
    c = ObservationCodec(s)
    rng = np.random.default_rng(1)
    q, v = rng.uniform(-4, 4, (5, s.n)), rng.standard_normal((5, s.n))
    obs = c.encode(q, v)
    obs_t = c.encode(torch.tensor(q), torch.tensor(v))
    assert isinstance(obs_t, torch.Tensor) and obs_t.dtype == torch.float64
    np.testing.assert_allclose(obs_t.numpy(), obs, rtol=0, atol=1e-15)
    noisy = obs + 0.1 * rng.standard_normal(obs.shape)
    for a, b in zip(c.decode(torch.tensor(noisy)), c.decode(noisy)):
        np.testing.assert_allclose(a.numpy(), b, rtol=0, atol=1e-15)
    # any leading dimensions, the input's dtype, and gradients flow
    q32 = torch.tensor(q[None], dtype=torch.float32, requires_grad=True)
    o32 = c.encode(q32, torch.tensor(v[None], dtype=torch.float32))
    assert o32.shape == (1, 5, c.obs_dim) and o32.dtype == torch.float32
    o32.sum().backward()
    expect = np.ones_like(q)  # d/dq of the prismatic entries: 1; of cos + sin: cos q - sin q
    expect[:, s.revolute_idx] = np.cos(q[:, s.revolute_idx]) - np.sin(q[:, s.revolute_idx])
    np.testing.assert_allclose(q32.grad[0].numpy(), expect, rtol=1e-5, atol=1e-6)


def test_task_uses_the_codec(tree):
    t = SwingUpTask(tree)
    q, v = np.array([0.5, 3.0, -2.0, 1.0, 0.3, -0.7]), np.arange(6.0)
    np.testing.assert_array_equal(t.observation(q, v), t.codec.encode(q, v))
    obs, _ = t.observation_and_reward(q, v)
    np.testing.assert_array_equal(obs, np.array(t.codec.encode_floats(q.tolist(), v.tolist())))


# -- the angle wrap ---------------------------------------------------------------------------
def test_wrap_angle():
    x = np.array([0.0, np.pi, -np.pi, 3 * np.pi, 2 * np.pi, -0.5, 7.0])
    np.testing.assert_allclose(wrap_angle(x), [0.0, -np.pi, -np.pi, -np.pi, 0.0, -0.5, 7.0 - 2 * np.pi],
                               rtol=0, atol=1e-15)
    assert wrap_angle(np.pi) == -np.pi
    s = load("cartpole")  # [x, theta]
    q = np.array([[5.0, 4.0], [-7.0, -4.0]])
    np.testing.assert_allclose(s.wrap(q), [[5.0, 4.0 - 2 * np.pi], [-7.0, -4.0 + 2 * np.pi]], atol=1e-15)
    assert q[0, 1] == 4.0  # wrap copies; wrap_in_place does not
    assert s.wrap_in_place(q) is q and q[0, 1] == 4.0 - 2 * np.pi


# -- the integrators --------------------------------------------------------------------------
K = np.array([[-2.0, 0.5], [0.3, -1.0]])
C = np.array([[-0.1, 0.2], [0.0, -0.3]])
M = np.block([[np.zeros((2, 2)), np.eye(2)], [K, C]])  # s' = M s + (0, tau)


def linear_acc(q, v, tau):
    return q @ K.T + v @ C.T + tau


def taylor(A, order):
    """sum_{j <= order} A^j / j!"""
    out, term = np.eye(len(A)), np.eye(len(A))
    for j in range(1, order + 1):
        term = term @ A / j
        out = out + term
    return out


@pytest.mark.parametrize("integrator,order", [("rk4", 4), ("rk2", 2)])
def test_linear_ode_is_the_taylor_polynomial_of_expm(integrator, order):
    """On s' = M s + u (u constant) an s-stage RK of order p = s gives exactly
    T_p(hM) s + h sum_{j < p} (hM)^j / (j+1)! u."""
    h = 0.1
    q, v, tau = np.array([0.3, -0.2]), np.array([1.0, 0.5]), np.array([0.7, -0.4])
    qn, vn = rk_step(integrator, linear_acc, q, v, tau, h)
    u = np.concatenate([np.zeros(2), tau])
    phi = sum(np.linalg.matrix_power(h * M, j) / math.factorial(j + 1) for j in range(order))
    expect = taylor(h * M, order) @ np.concatenate([q, v]) + h * phi @ u
    np.testing.assert_allclose(np.concatenate([qn, vn]), expect, rtol=0, atol=1e-15)
    # the tableau form gives the same step, and its Jacobian is T_p(hM)
    A, b = butcher_tableau(integrator)
    sn, ds, da = rk_step_jacobians(
        lambda S: (S @ M.T + u, np.broadcast_to(M, (1, 4, 4)), np.zeros((1, 4, 0))),
        np.concatenate([q, v])[None], 0, h, A, b)
    np.testing.assert_allclose(sn[0], expect, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ds[0], taylor(h * M, order), rtol=0, atol=1e-15)


def test_ralston_stages_by_hand():
    """q'' = -q^2 + v tau, q = 1, v = 2, tau = 1/2, h = 1/10:
    a1 = 0, stage 2 at q = 1 + (2/3)(1/10) 2 = 17/15, v = 2, a2 = 1 - 289/225 = -64/225;
    q' = 1 + (1/10)(2/4 + 3 2/4) = 6/5, v' = 2 + (1/10)(3/4)(-64/225) = 742/375."""
    qn, vn = ralston_step(lambda q, v, tau: -q * q + v * tau, 1.0, 2.0, 0.5, 0.1)
    assert qn == pytest.approx(6 / 5, abs=1e-15)
    assert vn == pytest.approx(742 / 375, abs=1e-15)


@pytest.mark.parametrize("step", [rk4_step, ralston_step])
def test_numpy_torch_casadi_agree(step):
    def acc(q, v, tau):  # + - * only: every backend's own elementwise arithmetic
        return tau - q * q * q + 0.5 * v * q

    q0, v0, tau, h = np.array([0.3, -1.2]), np.array([0.8, 0.1]), np.array([0.4, -0.6]), 0.05
    ref = step(acc, q0, v0, tau, h)
    tt = step(acc, *(torch.tensor(x) for x in (q0, v0, tau)), h)
    qs, vs, us = ca.SX.sym("q", 2), ca.SX.sym("v", 2), ca.SX.sym("u", 2)
    f = ca.Function("f", [qs, vs, us], list(step(acc, qs, vs, us, h)))
    cs = [np.asarray(x).ravel() for x in f(q0, v0, tau)]
    for r, t, c in zip(ref, tt, cs):
        np.testing.assert_allclose(t.numpy(), r, rtol=1e-15, atol=0)
        np.testing.assert_allclose(c, r, rtol=1e-15, atol=0)


def test_simulator_is_the_integrator_on_aba():
    s = load("cart3pole")
    rng = np.random.default_rng(2)
    q, v, tau = rng.uniform(-3, 3, 4), rng.standard_normal(4), rng.standard_normal(4)
    for integrator in ("rk4", "rk2"):
        res = Simulator(s, integrator=integrator).step(q, v, tau)
        qn, vn = rk_step(integrator, s.acceleration, q, v, tau, s.dt)
        np.testing.assert_array_equal(res.v, vn)
        np.testing.assert_array_equal(res.q, s.wrap(qn))
        assert res.work == float(tau @ (qn - q))


def test_unknown_integrator():
    with pytest.raises(ValueError, match="integrator"):
        rk_step("euler", linear_acc, np.zeros(2), np.zeros(2), np.zeros(2), 0.1)
    with pytest.raises(ValueError, match="integrator"):
        butcher_tableau("euler")
