"""System and simulator against physics that does not come from this code.

Closed-form mass matrices and gravity vectors (textbook Lagrangian mechanics of rods with
the constants of README.md, Systems), small-oscillation periods from the linearised equations, energy
conservation and the work-energy balance.
"""


import numpy as np
import pytest
import scipy.linalg

from conftest import load
from physmbrl import paper
from physmbrl.errors import UnsupportedJointError, URDFError
from physmbrl.physics.sim import Simulator, rollout
from physmbrl.physics.system import URDF_DIR, System, load_system

G = 9.8
m, l, r = 0.1, 1.0, 0.5  # uniform rod (README.md, Systems)
I = m * l**2 / 12.0
MC = 1.0  # cart


def acrobot_closed_form(q):
    q1, q2 = q
    c2 = np.cos(q2)
    M = np.array([
        [2 * I + m * r**2 + m * (l**2 + r**2 + 2 * l * r * c2), I + m * (r**2 + l * r * c2)],
        [I + m * (r**2 + l * r * c2), I + m * r**2],
    ])
    # V = m g r cos q1 + m g (l cos q1 + r cos(q1 + q2)), heights measured upward
    Gv = np.array([-m * G * r * np.sin(q1) - m * G * (l * np.sin(q1) + r * np.sin(q1 + q2)),
                   -m * G * r * np.sin(q1 + q2)])
    return M, Gv


def cartpole_closed_form(q):
    _, th = q
    M = np.array([[MC + m, m * r * np.cos(th)], [m * r * np.cos(th), I + m * r**2]])
    Gv = np.array([0.0, -m * G * r * np.sin(th)])
    return M, Gv


def rod_chain_closed_form(q, cart, g, v=None):
    """M(q), G(q), V(q) and C(q, v) v of a planar chain, derived by hand (no Pinocchio).

    An optional cart (prismatic along +x, mass MC, no rotational inertia) carries a chain of
    uniform rods (mass m, length l, centre at r = l/2 from the joint, I = m l^2 / 12 about
    it).  Rod k has the absolute angle theta_k = sum of the revolute q up to k (0 upright)
    and its centre at c_k = x e_x + sum_{j<k} l u_j + r u_k with u_j = (sin theta_j,
    cos theta_j) in (horizontal, up).  Differentiating by hand, du_j/dtheta_j = (cos, -sin)
    and theta_j depends (with slope 1) on every revolute q_i with i <= j, so

        dc_k/dq_i = sum_{i<=j<k} l du_j + r du_k   (i <= k),   dc_k/dx = e_x,
        dtheta_k/dq_i = 1 (i <= k),

    M = MC e_x e_x^T + sum_k [m Jc_k^T Jc_k + I Jw_k^T Jw_k], V = m g sum_k height(c_k),
    G = dV/dq = m g sum_k (vertical row of Jc_k), and, as du_j/dt = -omega_j u_j,
    C v = sum_k m Jc_k^T a_k with a_k = -(sum_{j<k} l omega_j^2 u_j + r omega_k^2 u_k)
    (the rotation is planar, so the rods' I omega x omega term vanishes).
    """
    q = np.asarray(q, float)
    n = len(q)
    rev = np.arange(1 if cart else 0, n)  # generalised index of each rod's joint
    theta = np.cumsum(q[rev])
    u = np.stack([np.sin(theta), np.cos(theta)], axis=1)
    du = np.stack([np.cos(theta), -np.sin(theta)], axis=1)
    omega = np.cumsum(np.asarray(v, float)[rev]) if v is not None else np.zeros(len(rev))
    M, Gv, V, Cv = np.zeros((n, n)), np.zeros(n), 0.0, np.zeros(n)
    if cart:
        M[0, 0] += MC  # the cart moves at height 0: no potential energy
    for k in range(len(rev)):
        Jc, Jw = np.zeros((2, n)), np.zeros(n)
        if cart:
            Jc[0, 0] = 1.0
        for i in range(k + 1):
            Jc[:, rev[i]] = l * du[i:k].sum(axis=0) + r * du[k]
            Jw[rev[i]] = 1.0
        M += m * Jc.T @ Jc + I * np.outer(Jw, Jw)
        V += m * g * (l * u[:k, 1].sum() + r * u[k, 1])
        Gv += m * g * Jc[1]
        a = -(l * (omega[:k, None] ** 2 * u[:k]).sum(axis=0) + r * omega[k] ** 2 * u[k])
        Cv += m * Jc.T @ a
    return M, Gv, V, Cv


def reacher_closed_form(q):
    return rod_chain_closed_form(q, cart=False, g=0.0)[:2]  # horizontal plane: G = 0


def cart2pole_closed_form(q):
    return rod_chain_closed_form(q, cart=True, g=G)[:2]


def cart3pole_closed_form(q):
    return rod_chain_closed_form(q, cart=True, g=G)[:2]


def acro3bot_closed_form(q):
    return rod_chain_closed_form(q, cart=False, g=G)[:2]


CHAINS = {  # name: (has a cart, g) for rod_chain_closed_form
    "reacher": (False, 0.0), "cartpole": (True, G), "cart2pole": (True, G),
    "cart3pole": (True, G), "acrobot": (False, G), "acro3bot": (False, G),
}


def test_rod_chain_reference_is_self_consistent(rng):
    """The generic hand derivation reproduces the textbook 2-DoF forms above, its G is the
    gradient of its V and its C v matches the Christoffel symbols of its M (finite
    differences), so the reference of the tests below is checked without Pinocchio."""
    for _ in range(20):
        q2 = rng.uniform(-np.pi, np.pi, 2)
        for cart, textbook in ((False, acrobot_closed_form), (True, cartpole_closed_form)):
            M, Gv, _, _ = rod_chain_closed_form(q2, cart, G)
            M0, G0 = textbook(q2)
            np.testing.assert_allclose(M, M0, atol=1e-14, rtol=0)
            np.testing.assert_allclose(Gv, G0, atol=1e-14, rtol=0)
        for cart, n in ((True, 3), (True, 4), (False, 3)):
            q, v, h = rng.uniform(-np.pi, np.pi, n), rng.normal(size=n), 1e-6
            _, Gv, _, Cv = rod_chain_closed_form(q, cart, G, v)
            plus = [rod_chain_closed_form(q + e, cart, G) for e in np.eye(n) * h]
            minus = [rod_chain_closed_form(q - e, cart, G) for e in np.eye(n) * h]
            dV = [(a[2] - b[2]) / (2 * h) for a, b in zip(plus, minus)]
            np.testing.assert_allclose(Gv, dV, atol=1e-8, rtol=0)
            dM = np.array([(a[0] - b[0]) / (2 * h) for a, b in zip(plus, minus)])  # dM[k] = dM/dq_k
            # C v = Mdot v - 1/2 d(v^T M v)/dq
            Cv_fd = np.einsum("kij,k,j->i", dM, v, v) - 0.5 * np.einsum("kij,i,j->k", dM, v, v)
            np.testing.assert_allclose(Cv, Cv_fd, atol=1e-8, rtol=0)


@pytest.mark.parametrize("name, closed_form", [
    ("acrobot", acrobot_closed_form), ("cartpole", cartpole_closed_form),
    ("reacher", reacher_closed_form), ("cart2pole", cart2pole_closed_form),
    ("cart3pole", cart3pole_closed_form), ("acro3bot", acro3bot_closed_form)])
def test_mass_matrix_and_gravity_closed_form(name, closed_form, rng):
    s = load(name)
    n_cart = int(CHAINS[name][0])
    for _ in range(200):
        q = rng.uniform(-np.pi, np.pi, s.n) * np.array([3.0] * n_cart + [1.0] * (s.n - n_cart))
        M, Gv = closed_form(q)
        np.testing.assert_allclose(s.mass_matrix(q), M, atol=1e-12, rtol=0)
        np.testing.assert_allclose(s.gravity_vector(q), Gv, atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", list(CHAINS))
def test_energies_and_nonlinear_effects_closed_form(name, rng):
    """T = 1/2 v^T M v, V (datum: every centre at the origin's height) and C(q, v) v + G(q)
    against the hand derivation, at random states of every rod chain."""
    s = load(name)
    cart, g = CHAINS[name]
    for _ in range(50):
        q, v = rng.uniform(-np.pi, np.pi, s.n) * 2, rng.normal(size=s.n) * 3
        M, Gv, V, Cv = rod_chain_closed_form(q, cart, g, v)
        assert s.kinetic_energy(q, v) == pytest.approx(0.5 * v @ M @ v, abs=1e-12)
        assert s.potential_energy(q) == pytest.approx(V, abs=1e-12)
        np.testing.assert_allclose(s.nonlinear_effects(q, v), Cv + Gv, atol=1e-12, rtol=0)


def test_acrobot_energies_closed_form(rng):
    s = load("acrobot")
    for _ in range(50):
        q, v = rng.normal(size=2), rng.normal(size=2)
        M, _ = acrobot_closed_form(q)
        V = m * G * r * np.cos(q[0]) + m * G * (l * np.cos(q[0]) + r * np.cos(q[0] + q[1]))
        assert s.kinetic_energy(q, v) == pytest.approx(0.5 * v @ M @ v, abs=1e-12)
        assert s.potential_energy(q) == pytest.approx(V, abs=1e-12)


def test_structure_of_paper_systems():
    expect = {  # kinds root to tip, actuated scales
        "reacher": ("RR", [0.1, 0.1], 0.02, 0.0),
        "pendulum": ("R", [2.0], 0.02, 9.8),
        "cartpole": ("PR", [10.0], 0.01, 9.8),
        "cart2pole": ("PRR", [10.0], 0.01, 9.8),
        "acrobot": ("RR", [1.75], 0.01, 9.8),
        "cart3pole": ("PRRR", [10.0, 1.0], 0.01, 9.8),
        "acro3bot": ("RRR", [0.5, 2.0], 0.01, 9.8),
    }
    for name, (kinds, scales, dt, g) in expect.items():
        s = load(name)
        assert "".join(k[0].upper() for k in s.joint_kinds) == kinds
        np.testing.assert_array_equal(s.scales, scales)
        assert s.dt == dt and s.gravity == g
    assert list(load("acrobot").actuated_idx) == [1]
    assert list(load("cart3pole").actuated_idx) == [0, 3]
    assert list(load("acro3bot").actuated_idx) == [0, 2]


def test_pendulum_is_a_point_mass():
    s = load("pendulum")
    for q in np.linspace(-3, 3, 7):
        np.testing.assert_allclose(s.mass_matrix([q]), [[1.0]], atol=1e-14)
        np.testing.assert_allclose(s.gravity_vector([q]), [-1.0 * G * 1.0 * np.sin(q)], atol=1e-12)


def _zero_crossing_times(t, x):
    idx = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    return t[idx] - x[idx] * (t[idx + 1] - t[idx]) / (x[idx + 1] - x[idx])


def test_pendulum_small_oscillation_period():
    s = load("pendulum")
    sim = Simulator(s, dt=0.001)
    amp = 1e-3
    tr = rollout(sim, [np.pi + amp], [0.0], np.zeros((6000, 1)))
    t = np.arange(len(tr["q"])) * sim.dt
    dev = np.mod(tr["q"][:, 0], 2 * np.pi) - np.pi  # deviation from hanging
    periods = np.diff(_zero_crossing_times(t, dev))
    T0 = 2 * np.pi / np.sqrt(G / 1.0)
    np.testing.assert_allclose(periods, T0 * (1 + amp**2 / 16), rtol=1e-6)


def test_double_pendulum_normal_modes():
    """Passive acrobot hanging down: periods of both normal modes from (K - w^2 M0) x = 0."""
    s = load("acrobot")
    # Linearisation about q = (pi, 0): M0 from the closed form, K = Hessian of V.
    M0, _ = acrobot_closed_form([np.pi, 0.0])
    K = G * np.array([[m * r + m * l + m * r, m * r], [m * r, m * r]])
    w2, modes = scipy.linalg.eigh(K, M0)
    sim = Simulator(s, dt=0.001)
    for k in range(2):
        x0 = 1e-4 * modes[:, k] / np.abs(modes[:, k]).max()
        T0 = 2 * np.pi / np.sqrt(w2[k])
        steps = int(3.2 * T0 / sim.dt)
        tr = rollout(sim, np.array([np.pi, 0.0]) + x0, [0.0, 0.0], np.zeros((steps, 2)))
        t = np.arange(steps + 1) * sim.dt
        dev = np.mod(tr["q"][:, 1] + np.pi, 2 * np.pi) - np.pi
        periods = np.diff(_zero_crossing_times(t, dev))
        assert len(periods) >= 2
        np.testing.assert_allclose(periods, T0, rtol=1e-5)


def _swing_start(s):
    """A genuine swing near the task's start: hanging, every pole pushed 0.1 rad off."""
    q = 0.1 * s.revolute.astype(float)
    q[s.revolute_idx[0]] += np.pi
    v = np.ones(s.n) if s.gravity == 0 else np.zeros(s.n)  # the reacher needs a push
    return q, v


def _horizontal_release(s):
    q = np.zeros(s.n)
    q[s.revolute_idx[0]] = np.pi / 2
    return q, (np.ones(s.n) if s.gravity == 0 else np.zeros(s.n))


@pytest.mark.parametrize("name", paper.SYSTEMS)
def test_energy_conserved_in_passive_runs(name, rng):
    s = load(name)
    sim = Simulator(s)
    q, v = _swing_start(s)
    steps = int(round(10.0 / s.dt))
    tr = rollout(sim, q, v, np.zeros((steps, s.n)))
    kinetic = np.array([s.kinetic_energy(a, b) for a, b in zip(tr["q"], tr["v"])])
    scale = kinetic.max()  # the energy that moves around; E(0) itself depends on the datum
    assert scale > 1e-3
    drift = np.abs(tr["energy"] - tr["energy"][0]).max() / scale
    assert drift <= 1e-6, f"{name}: relative energy drift {drift:.2e} over 10 s"


def _energy_residuals(s, q, v, torques, refinements):
    """max |E(t) - E(0) - W(t)| for the same torque signal at dt / k, k in refinements."""
    out = []
    for k in refinements:
        sim = Simulator(s, dt=s.dt / k)
        tr = rollout(sim, q, v, np.repeat(torques, k, axis=0))
        W = np.concatenate([[0.0], np.cumsum(tr["work"])])
        out.append((np.abs(tr["energy"] - tr["energy"][0] - W).max(), np.abs(W).max()))
    return out


@pytest.mark.parametrize("name", paper.SYSTEMS)
def test_energy_balance_of_driven_runs(name, rng):
    """Random actions for 2 s from the task's start: E(t) - E(0) = W(t) within RK4's error,
    i.e. the residual is small against the work done and shrinks ~16x each time dt halves."""
    s = load(name)
    torques = s.torques(rng.uniform(-1, 1, (int(2.0 / s.dt), s.n_actuators)))
    (r1, work), (r2, _), (r4, _) = _energy_residuals(s, *_swing_start(s), torques, [1, 2, 4])
    assert work > 1e-3  # the actuators really did work
    assert r1 / work <= 1e-4, f"{name}: residual {r1:.2e} J against {work:.2e} J of work"
    assert r1 / r2 > 10 and (r2 / r4 > 10 or r4 < 1e-12 * work), (r1, r2, r4)


@pytest.mark.parametrize("name", ["acrobot", "cart3pole", "acro3bot"])
def test_energy_errors_of_violent_runs_are_rk4_truncation(name, rng):
    """Released from horizontal (|v| reaches 20-50 rad/s) the drift is larger, but it is
    RK4's truncation error: it shrinks ~16x each time dt halves, driven or passive."""
    s = load(name)
    steps = int(1.0 / s.dt)
    for torques in (np.zeros((steps, s.n)), s.torques(rng.uniform(-1, 1, (steps, s.n_actuators)))):
        (r1, _), (r2, _), (r4, _) = _energy_residuals(s, *_horizontal_release(s), torques, [1, 2, 4])
        assert r1 / r2 > 10 and r2 / r4 > 10, (r1, r2, r4)


@pytest.mark.parametrize("name", list(paper.SYSTEMS) + ["erd"])
def test_mass_matrix_spd(name, rng, erd_double_pendulum):
    s = load(erd_double_pendulum if name == "erd" else name)
    for _ in range(100):
        q = rng.uniform(-np.pi, np.pi, s.n) * 2
        M = s.mass_matrix(q)
        np.testing.assert_array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0


def test_batched_step_equals_single_step(rng):
    for name in ("pendulum", "acrobot", "cart3pole"):
        s = load(name)
        sim = Simulator(s)
        B = 64
        Q, V = rng.uniform(-3, 3, (B, s.n)), rng.normal(size=(B, s.n))
        T = s.torques(rng.uniform(-1, 1, (B, s.n_actuators)))
        res = sim.step_batch(Q, V, T)
        for b in range(0, B, 7):
            one = sim.step(Q[b], V[b], T[b])
            np.testing.assert_allclose(res.q[b], one.q, atol=1e-13)
            np.testing.assert_allclose(res.v[b], one.v, atol=1e-13)
            assert res.work[b] == pytest.approx(one.work, abs=1e-14)


def test_angles_wrapped_prismatic_not():
    s = load("cartpole")
    sim = Simulator(s)
    res = sim.step(np.array([5.0, np.pi - 1e-4]), np.array([0.0, 5.0]), np.zeros(2))
    assert -np.pi <= res.q[1] < np.pi and res.q[1] < 0  # crossed pi, wrapped
    assert res.q[0] == pytest.approx(5.0, abs=1e-3)  # the cart is not wrapped


def test_continuous_joints_match_revolute(erd_double_pendulum, erd_double_pendulum_continuous, rng):
    a, b = load(erd_double_pendulum), load(erd_double_pendulum_continuous)
    assert b.has_continuous and not a.has_continuous and b.model.nq == 4
    sa, sb = Simulator(a), Simulator(b)
    for _ in range(20):
        q, v = rng.uniform(-3, 3, 2), rng.normal(size=2)
        np.testing.assert_allclose(a.mass_matrix(q), b.mass_matrix(q), atol=1e-14)
        ra, rb = sa.step(q, v, np.zeros(2)), sb.step(q, v, np.zeros(2))
        np.testing.assert_allclose(ra.q, rb.q, atol=1e-12)
        np.testing.assert_allclose(ra.v, rb.v, atol=1e-12)


def test_damping_in_a_published_urdf_is_read(erd_double_pendulum):
    """example-robot-data's double pendulum declares <dynamics damping="0.05"/> on both joints:
    simulated now (tests/physics/test_friction.py), no longer warned about and dropped."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = System(erd_double_pendulum)
    assert not [w for w in caught if "damping" in str(w.message)]
    np.testing.assert_array_equal(s.friction.damping, [0.05, 0.05])
    np.testing.assert_array_equal(s.friction.coulomb, [0.0, 0.0])


# -- refused input ----------------------------------------------------------------------
URDF_FLOATING = """<robot name="flyer"><link name="world"/><link name="body">
<inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
<joint name="free_base" type="floating"><parent link="world"/><child link="body"/></joint></robot>"""

URDF_PLANAR = URDF_FLOATING.replace('"floating"', '"planar"').replace("free_base", "plane_joint")


def test_floating_base_refused(tmp_path):
    p = tmp_path / "f.urdf"
    p.write_text(URDF_FLOATING)
    with pytest.raises(UnsupportedJointError, match="free_base.*floating.*supports revolute"):
        System(p)


def test_planar_joint_refused(tmp_path):
    p = tmp_path / "p.urdf"
    p.write_text(URDF_PLANAR)
    with pytest.raises(UnsupportedJointError, match="plane_joint"):
        System(p)


def test_malformed_and_missing(tmp_path):
    with pytest.raises(URDFError, match="not found"):
        System(tmp_path / "nope.urdf")
    p = tmp_path / "bad.urdf"
    p.write_text("<robot><link name='a'>")
    with pytest.raises(URDFError, match="malformed"):
        System(p)
    p.write_text("<notarobot/>")
    with pytest.raises(URDFError, match="expected <robot>"):
        System(p)


def test_describe_keeps_its_columns_aligned_for_long_joint_names(tmp_path):
    text = (URDF_DIR / "acrobot.urdf").read_text().replace("link1_joint", "shoulder_lift_joint_long")
    (tmp_path / "long.urdf").write_text(text)
    rows = load_system(tmp_path / "long.urdf").describe().splitlines()[1:]
    assert [r.split()[0] for r in rows] == ["shoulder_lift_joint_long", "link2_joint"]
    assert len({r.index("revolute") for r in rows}) == 1, rows


def test_system_takes_a_bundled_name_as_load_system_does():
    s = System("acrobot")
    assert s.path == URDF_DIR / "acrobot.urdf" and s.n == 2
    with pytest.raises(URDFError, match="did you mean 'acrobot'"):
        System("acroboot")
