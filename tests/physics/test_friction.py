"""Joint friction (the URDF's <dynamics damping friction>) in the simulator, its energy
accounting, its Jacobians and the CasADi step: against closed forms, finite differences and
MuJoCo loading the same URDF."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest

from physmbrl.physics.derivatives import dynamics_jacobians, step_jacobians
from physmbrl.errors import PhysicsError
from physmbrl.physics.friction import DEFAULT_COULOMB_SMOOTHING, JointFriction
from physmbrl.physics.integrators import STEPS
from physmbrl.physics.sim import Simulator, rollout
from physmbrl.physics.system import URDF_DIR, load_system
from urdf_variants import with_dynamics

G = 9.8  # the pendulum's gravity; point mass m = 1 kg at l = 1 m: I = m l^2 = 1


def hanging_offsets(sim, theta0, T):
    """theta(t) - pi of the pendulum released from rest at pi + theta0 (theta = 0 is upright)."""
    r = rollout(sim, [np.pi + theta0], [0.0], np.zeros((T, 1)))
    return (r["q"][:, 0] - np.pi + np.pi) % (2 * np.pi) - np.pi, r


# -- the System ---------------------------------------------------------------------------
def test_coefficients_are_read_in_joint_order_and_frictionless_urdfs_have_none(tmp_path):
    s = load_system(with_dynamics(tmp_path, "cartpole", [0.5, 0.005], [0.2, 0.0]))
    assert s.has_friction
    np.testing.assert_array_equal(s.friction.damping, [0.5, 0.005])
    np.testing.assert_array_equal(s.friction.coulomb, [0.2, 0.0])
    assert "damping 0.5, Coulomb 0.2" in s.describe()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the old "damping is ignored" warning is gone
        for name in ("pendulum_damped", "acrobot_damped", "cartpole_damped"):
            assert load_system(name).has_friction
    plain = load_system("acrobot")
    assert not plain.has_friction and not plain.friction.any


def test_negative_coefficients_are_refused_naming_the_joint(tmp_path):
    with pytest.raises(PhysicsError, match=r"link1_joint.*damping=\"-0.1\".*negative"):
        load_system(with_dynamics(tmp_path, "pendulum", [-0.1], [0.0]))
    with pytest.raises(PhysicsError, match=r"friction=\"nan\".*not a finite number"):
        load_system(with_dynamics(tmp_path, "pendulum", [0.1], [float("nan")]))


def test_urdf_without_dynamics_steps_exactly_as_the_plain_scheme():
    """No <dynamics>: the step is the plain RK4 of pin.aba, bit for bit, and dissipates nothing."""
    import pinocchio as pin

    s = load_system("acrobot")
    sim = Simulator(s)
    q, v, tau = np.array([0.3, -1.2]), np.array([0.7, 2.0]), np.array([0.0, 1.1])
    res = sim.step(q.copy(), v.copy(), tau)
    qn, vn = STEPS["rk4"](lambda a, b, c: pin.aba(s.model, s.data, a, b, c), q, v, tau, s.dt)
    np.testing.assert_array_equal(res.v, vn)
    np.testing.assert_array_equal(res.q, s.wrap(qn))
    assert res.dissipated == 0.0


def test_friction_torque_law_and_its_derivative():
    fr = JointFriction(damping=np.array([0.3, 0.0]), coulomb=np.array([0.0, 0.2]))
    v = np.array([[1.5, -0.004], [-2.0, 0.03]])
    eps = 0.01
    np.testing.assert_allclose(fr.torque(v, eps), np.stack([-0.3 * v[:, 0], -0.2 * np.tanh(v[:, 1] / eps)], 1))
    h = 1e-7
    fd = (fr.torque(v + h, eps) - fr.torque(v - h, eps)) / (2 * h)
    np.testing.assert_allclose(fr.torque_derivative(v, eps), fd, rtol=1e-6)
    assert np.all(fr.power(v, eps) >= 0)
    # the stiffness rate is the largest slope of -tau_friction (at v = 0) over the joint's inertia
    minv = np.array([0.5, 4.0])
    np.testing.assert_allclose(fr.rates(minv, eps), -fr.torque_derivative(np.zeros(2), eps) * minv, rtol=1e-12)
    np.testing.assert_allclose(fr.rates(minv, eps), [0.15, 80.0], rtol=1e-12)


# -- closed forms ---------------------------------------------------------------------------
@pytest.mark.parametrize("d", [0.1, 0.6])
def test_damped_pendulum_small_angle_decay_rate_and_frequency(tmp_path, d):
    """theta'' = -g theta - d theta' (I = 1): theta = A e^{-gamma t} (cos w t + gamma/w sin w t),
    gamma = d / (2 m l^2), w = sqrt(g/l - gamma^2)."""
    s = load_system(with_dynamics(tmp_path, "pendulum", [d], [0.0]))
    sim = Simulator(s, dt=0.002)
    A, T = 1e-3, 5000  # 10 s
    th, _ = hanging_offsets(sim, A, T)
    t = np.arange(T + 1) * sim.dt
    gamma = d / 2.0
    w = np.sqrt(G - gamma**2)
    closed = A * np.exp(-gamma * t) * (np.cos(w * t) + gamma / w * np.sin(w * t))
    # nonlinearity ~ A^3; the integrator's error ~ dt^4: 1e-4 of A is far above both
    np.testing.assert_allclose(th, closed, atol=1e-4 * A)


@pytest.mark.parametrize("integrator", ["rk4", "rk2"])
def test_divergence_from_stiff_damping_names_the_joint_and_a_stable_dt(tmp_path, integrator):
    """d = 500 on the pendulum (I = 1): the stiff eigenvalue is -(d - g/d) ~ -500, so the explicit
    step is stable below dt = 2.785/500 (RK4) or 2/500 (RK2): a bit below it the simulation
    decays, a bit above it diverges, and the message names the joint and that bound."""
    from physmbrl.physics.sim import divergence_advice
    from physmbrl.physics.trajectory import simulate
    from physmbrl.errors import SimulationError
    s = load_system(with_dynamics(tmp_path, "pendulum", [500.0], [0.0]))
    limit = {"rk4": 2.785, "rk2": 2.0}[integrator] / 500.0
    traj = simulate(s, 3000, q0=[np.pi + 0.5], dt=0.95 * limit, integrator=integrator)
    assert np.abs(traj["v"][-1]).max() < 1.0
    with pytest.raises(SimulationError) as err:
        simulate(s, 3000, q0=[np.pi + 0.5], dt=1.05 * limit, integrator=integrator)
    msg = str(err.value)
    assert f"the friction of joint {s.joint_names[0]!r} is too stiff" in msg and "about 500 1/s" in msg
    assert f"dt below about {limit:.2g} s" in msg and "coulomb-smoothing" not in msg  # viscous: no eps advice
    # smoothed Coulomb friction saturates (it chatters instead of diverging), but near v = 0 it is
    # the viscous law f/eps: the same bound, and the advice adds the smoothing
    f = load_system(with_dynamics(tmp_path, "pendulum", [0.0], [5.0], name="coulomb"))  # f/eps = 500
    advice = divergence_advice(f, np.array([np.pi]), 1.5 * limit, integrator, DEFAULT_COULOMB_SMOOTHING)
    assert f"dt below about {limit:.2g} s; use a smaller --dt or a larger --coulomb-smoothing" in advice
    assert divergence_advice(f, np.array([np.pi]), 0.9 * limit, integrator,
                             DEFAULT_COULOMB_SMOOTHING) == f"try a smaller --dt than {0.9 * limit}"


def test_coulomb_pendulum_loses_4f_over_mgl_of_amplitude_per_swing(tmp_path):
    """Coulomb friction only: each full swing of a small oscillation loses 4 f / (m g l) of
    amplitude (the centre of the oscillation jumps by f / (m g l) every half swing)."""
    f, eps = 0.02, 1e-4  # eps << the peak speed (~0.3 rad/s); dt * f / (eps I) = 0.4: stable
    s = load_system(with_dynamics(tmp_path, "pendulum", [0.0], [f]))
    sim = Simulator(s, dt=0.002, coulomb_smoothing=eps)
    th, _ = hanging_offsets(sim, 0.1, 4000)  # 8 s: about 4 swings
    peaks = [th[i] for i in range(1, len(th) - 1) if th[i] > th[i - 1] and th[i] >= th[i + 1] and th[i] > 0]
    assert len(peaks) >= 3
    losses = -np.diff([0.1, *peaks])
    np.testing.assert_allclose(losses, 4 * f / (1.0 * G * 1.0), rtol=0.02)


# -- energy accounting ----------------------------------------------------------------------
def balance_error(system, dt, integrator, eps=0.01, T_s=4.0):
    sim = Simulator(system, dt=dt, integrator=integrator, coulomb_smoothing=eps)
    T = int(round(T_s / dt))
    t = np.arange(T) * dt
    torques = 0.05 * np.sin(2.0 * t)[:, None] * system.actuation_matrix[:, 0][None, :]  # |v| < 4 rad/s
    r = rollout(sim, [np.pi - 1.0, 0.5][: system.n], [0.0, 1.0][: system.n], torques)
    bal = r["energy"][1:] - r["energy"][0] - np.cumsum(r["work"]) + np.cumsum(r["dissipated"])
    assert r["dissipated"].sum() > 0.1 * np.ptp(r["energy"])  # the friction matters in this run
    return np.abs(bal).max()


@pytest.mark.parametrize("integrator, order", [("rk4", 4), ("rk2", 2)])
def test_energy_balance_holds_to_the_integrators_order(tmp_path, integrator, order):
    """E(t) - E(0) = W_actuators - W_dissipated, with the dissipated work integrated with the
    step's own stages: the residual shrinks 2^order per halving of dt (x16 for RK4)."""
    s = load_system(with_dynamics(tmp_path, "acrobot", [0.02, 0.02], [0.0, 0.0]))
    e1, e2 = balance_error(s, 0.004, integrator), balance_error(s, 0.002, integrator)
    assert e2 < e1
    ratio = e1 / e2
    assert 2 ** order * 0.75 < ratio < 2 ** order * 1.35, ratio


def test_energy_balance_with_coulomb_friction(tmp_path):
    """With (smoothed) Coulomb friction too, the balance closes to the integrator's order."""
    s = load_system(with_dynamics(tmp_path, "acrobot", [0.01, 0.01], [0.01, 0.01]))
    e1, e2 = balance_error(s, 0.004, "rk4", eps=0.3), balance_error(s, 0.002, "rk4", eps=0.3)
    assert 16 * 0.75 < e1 / e2 < 16 * 1.35, e1 / e2


def test_batched_step_dissipates_what_single_steps_do(tmp_path):
    s = load_system(with_dynamics(tmp_path, "cartpole", [0.5, 0.01], [0.2, 0.01]))
    sim = Simulator(s)
    rng = np.random.default_rng(3)
    Q, V, TAU = rng.uniform(-2, 2, (4, 2)), rng.uniform(-2, 2, (4, 2)), rng.uniform(-3, 3, (4, 2))
    rb = sim.step_batch(Q, V, TAU)
    for k in range(4):
        r1 = sim.step(Q[k].copy(), V[k].copy(), TAU[k])
        np.testing.assert_allclose(rb.v[k], r1.v, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rb.dissipated[k], r1.dissipated, rtol=1e-12)
        assert r1.dissipated > 0


# -- derivatives and the CasADi step -----------------------------------------------------------
@pytest.fixture()
def rough_acrobot(tmp_path):
    return load_system(with_dynamics(tmp_path, "acrobot", [0.05, 0.03], [0.02, 0.04]))


@pytest.mark.parametrize("eps", [0.05, 0.5])
def test_dynamics_jacobians_include_friction(rough_acrobot, eps):
    s = rough_acrobot
    rng = np.random.default_rng(0)
    S, A = rng.uniform(-1, 1, (3, 4)), rng.uniform(-1, 1, (3, 1))
    f, J, F = dynamics_jacobians(s, S, A, coulomb_smoothing=eps)
    # f itself: ABA at the total torque
    for k in range(3):
        tau = s.actuation_matrix @ A[k] + s.friction.torque(S[k, 2:], eps)
        np.testing.assert_allclose(f[k, 2:], s.acceleration(S[k, :2], S[k, 2:], s.actuation_matrix @ A[k], eps))
        import pinocchio as pin
        np.testing.assert_allclose(f[k, 2:], pin.aba(s.model, s.data, S[k, :2], S[k, 2:], tau))
    h = 1e-6
    for i in range(4):
        dS = np.zeros(4)
        dS[i] = h
        fd = (dynamics_jacobians(s, S + dS, A, eps)[0] - dynamics_jacobians(s, S - dS, A, eps)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, :, i], fd, atol=2e-7 * max(1.0, 1 / eps))


def test_step_jacobians_with_friction_match_finite_differences_and_casadi(rough_acrobot):
    from physmbrl.physics.symbolic import compile_step

    s, eps = rough_acrobot, 0.1
    rng = np.random.default_rng(1)
    S, A = rng.uniform(-2, 2, (4, 4)), rng.uniform(-1, 1, (4, 1))
    for integrator in ("rk2", "rk4"):
        sn, J, Ja = step_jacobians(s, S, A, integrator, coulomb_smoothing=eps)
        sim = Simulator(s, integrator=integrator, coulomb_smoothing=eps)
        res = sim.step_batch(S[:, :2], S[:, 2:], A @ s.actuation_matrix.T, check=False)
        np.testing.assert_allclose(sn[:, 2:], res.v, rtol=1e-12, atol=1e-13)
        h = 1e-6
        for i in range(4):
            dS = np.zeros(4)
            dS[i] = h
            fd = (step_jacobians(s, S + dS, A, integrator, coulomb_smoothing=eps)[0]
                  - step_jacobians(s, S - dS, A, integrator, coulomb_smoothing=eps)[0]) / (2 * h)
            np.testing.assert_allclose(J[:, :, i], fd, atol=1e-7)
        cs = compile_step(s, integrator, compile=False, coulomb_smoothing=eps)
        np.testing.assert_allclose(cs.step(S, A), sn, rtol=1e-12, atol=1e-12)
        _, Jc, Jac = cs.jacobians(S, A)
        np.testing.assert_allclose(Jc, J, atol=1e-11)
        np.testing.assert_allclose(Jac, Ja, atol=1e-11)


def test_compiled_step_cache_key_separates_friction_and_smoothing(rough_acrobot):
    from physmbrl.physics.symbolic import step_cache_key

    plain = load_system("acrobot")
    k0 = step_cache_key(plain, "rk2", 0.01, "-O2")
    assert step_cache_key(plain, "rk2", 0.01, "-O2", 0.5) == k0  # no Coulomb term: eps is irrelevant
    k1 = step_cache_key(rough_acrobot, "rk2", 0.01, "-O2", 0.01)
    k2 = step_cache_key(rough_acrobot, "rk2", 0.01, "-O2", 0.02)
    assert len({k0, k1, k2}) == 3


def test_finite_time_mle_of_the_damped_pendulum_at_rest_is_minus_d_over_2ml2(tmp_path):
    """At the hanging equilibrium the linearisation has eigenvalues -gamma +- i w: every
    Lyapunov exponent is -gamma = -d / (2 m l^2), through the URDF, the simulator's RK4 step
    and the exact tangent map of physmbrl.physics.derivatives."""
    from physmbrl.analysis.finite_time import system_lyapunov

    d = 1.0
    s = load_system(with_dynamics(tmp_path, "pendulum", [d], [0.0]))
    res = system_lyapunov(s, np.array([np.pi, 0.0]), t_max=200.0)
    # finite-time error ~ log(cond of the eigenvectors ~ w) / t_max ~ 0.006
    assert res.mle == pytest.approx(-d / 2.0, rel=0.02)
    res2 = system_lyapunov(s, np.array([np.pi, 0.0]), t_max=20.0, k=2)
    # the sum of the exponents is the mean log-volume contraction: the trace -2 gamma exactly
    assert res2.exponents.sum() == pytest.approx(-d, rel=1e-3)


# -- an independent simulator -----------------------------------------------------------------
@pytest.mark.parametrize("base, damping", [("pendulum", [0.1]), ("acrobot", [0.005, 0.02]),
                                           ("cartpole", [0.5, 0.005])])
def test_damped_step_equals_mujoco_rk4_on_the_same_urdf(tmp_path, base, damping):
    """MuJoCo's joint damping is the same viscous law; its RK4 the same tableau."""
    mujoco = pytest.importorskip("mujoco")
    path = with_dynamics(tmp_path, base, damping, [0.0] * len(damping), positive_inertia=True)
    s = load_system(path)
    m = mujoco.MjModel.from_xml_path(str(path))
    np.testing.assert_array_equal(m.dof_damping, damping)
    m.opt.gravity[:] = [0.0, 0.0, -s.gravity]
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    m.opt.timestep = s.dt
    d = mujoco.MjData(m)
    sim = Simulator(s, integrator="rk4")
    rng = np.random.default_rng(0)
    q, v = rng.uniform(-1, 1, s.n), rng.uniform(-2, 2, s.n)
    d.qpos[:], d.qvel[:] = q, v
    for _ in range(50):
        tau = rng.uniform(-1, 1, s.n)
        d.qfrc_applied[:] = tau
        mujoco.mj_step(m, d)
        r = sim.step(q, v, tau)
        q, v = r.q, r.v
        np.testing.assert_allclose(d.qvel, v, atol=1e-10)
        np.testing.assert_allclose(s.wrap(d.qpos.copy()), q, atol=1e-10)
