"""Observations, rewards, initial states (README.md, Systems) on hand-computed states; the
gymnasium environments."""

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import load
from physmbrl import paper
from physmbrl.env import (BACKGROUND, JOINT_COLOUR, LINK_COLOUR, RAIL_COLOUR, FrameRenderer, PhysmbrlEnv,
                          PhysmbrlVectorEnv, gym_ids, register_paper_envs)
from physmbrl.physics.system import bundled_systems
from physmbrl.errors import ShapeError
from physmbrl.tasks import SwingUpTask, tolerance

OBS_SIZES = {"reacher": 6, "pendulum": 3, "cartpole": 5, "cart2pole": 8, "acrobot": 6, "cart3pole": 11, "acro3bot": 9}


def task(name):
    return SwingUpTask(load(name))


def test_tolerance_is_dm_control_gaussian():
    assert tolerance(0.0, 20.0) == 1.0
    assert tolerance(20.0, 20.0) == pytest.approx(0.1)
    assert tolerance(-20.0, 20.0) == pytest.approx(0.1)
    assert tolerance(10.0, 20.0) == pytest.approx(0.1 ** 0.25)  # exp(-(x*s)^2/2), s = sqrt(-2 ln 0.1)


@pytest.mark.parametrize("name", paper.SYSTEMS)
def test_observation_sizes(name):
    t = task(name)
    assert t.obs_dim == OBS_SIZES[name]
    assert t.observation(np.zeros(t.system.n), np.zeros(t.system.n)).shape == (OBS_SIZES[name],)


def test_cartpole_observation_layout():
    t = task("cartpole")
    obs = t.observation(np.array([0.3, 0.5]), np.array([1.0, 2.0]))
    np.testing.assert_allclose(obs, [0.3, np.cos(0.5), np.sin(0.5), 1.0, 2.0])
    q, v = t.state_from_observation(obs)
    np.testing.assert_allclose(q, [0.3, 0.5])
    np.testing.assert_allclose(v, [1.0, 2.0])


def test_cart3pole_observation_layout():
    t = task("cart3pole")
    q = np.array([-1.0, 0.1, 0.2, 0.3])
    v = np.array([4.0, 5.0, 6.0, 7.0])
    expect = [-1.0, np.cos(0.1), np.sin(0.1), np.cos(0.2), np.sin(0.2), np.cos(0.3), np.sin(0.3), 4, 5, 6, 7]
    np.testing.assert_allclose(t.observation(q, v), expect)


@pytest.mark.parametrize("name", paper.SYSTEMS)
def test_upright_at_rest_is_reward_one(name):
    t = task(name)
    n = t.system.n
    assert t.reward(np.zeros(n), np.zeros(n)) == pytest.approx(1.0)


@pytest.mark.parametrize("name", paper.SYSTEMS)
def test_hanging_is_reward_zero(name):
    t = task(name)
    q = np.zeros(t.system.n)
    q[t.system.revolute_idx[0]] = np.pi  # every link hangs: absolute angles all pi
    assert t.upright(q) == pytest.approx(0.0, abs=1e-15)
    assert t.reward(q, np.zeros(t.system.n)) == pytest.approx(0.0, abs=1e-15)


def test_acrobot_terms_by_hand():
    t = task("acrobot")
    # q2 = pi/2: link 1 upright (1), link 2 horizontal (1/2) -> upright 0.75
    assert t.upright(np.array([0.0, np.pi / 2])) == pytest.approx(0.75)
    # relative rates (10, 10) are absolute rates (10, 20): the faster link gives tolerance 0.1
    assert t.small_velocity(np.array([10.0, 10.0])) == pytest.approx((1 + 0.1) / 2)
    # one link spinning at 20 rad/s the other way round: (-20, 20) -> absolute (-20, 0)
    assert t.small_velocity(np.array([-20.0, 20.0])) == pytest.approx(0.55)
    assert t.centered(np.zeros(2)) == 1.0  # no cart
    q, v = np.array([0.0, np.pi / 2]), np.array([10.0, 10.0])
    assert t.reward(q, v) == pytest.approx(0.75 * 0.55)


def test_cart_terms_by_hand():
    t = task("cartpole")
    assert t.centered(np.array([0.0, 0.0])) == 1.0
    assert t.centered(np.array([2.0, 0.0])) == pytest.approx(0.55)  # tolerance 0.1 at the margin
    assert t.centered(np.array([-1.0, 0.0])) == pytest.approx((1 + 0.1 ** 0.25) / 2)
    assert t.centered(np.array([2.5, 0.0])) == pytest.approx(0.1)  # off the rail
    # the cart's velocity does not count in small_velocity, only the pole's
    assert t.small_velocity(np.array([100.0, 0.0])) == 1.0
    q, v = np.array([2.5, np.pi / 2]), np.array([0.0, 20.0])
    assert t.reward(q, v) == pytest.approx(0.5 * 0.55 * 0.1)


def test_reward_batched_equals_single(rng):
    t = task("cart2pole")
    Q, V = rng.normal(size=(50, 3)) * 2, rng.normal(size=(50, 3)) * 10
    batch = t.reward(Q, V)
    np.testing.assert_allclose(batch, [t.reward(q, v) for q, v in zip(Q, V)])


@pytest.mark.parametrize("name", paper.SYSTEMS)
def test_initial_state_statistics(name):
    t = task(name)
    rng = np.random.default_rng(0)
    Q, V = map(np.array, zip(*(t.initial_state(rng) for _ in range(2000))))
    assert np.all(V == 0)
    s = t.system
    first = s.revolute_idx[0]
    dev = np.mod(Q[:, first], 2 * np.pi) - np.pi  # deviation from pi
    assert abs(dev.mean()) < 0.002 and dev.std() == pytest.approx(0.01, rel=0.1)
    others = [i for i in range(s.n) if i != first]
    if others:
        assert np.abs(Q[:, others].mean(0)).max() < 0.002
        np.testing.assert_allclose(Q[:, others].std(0), 0.01, rtol=0.1)
    assert np.all(Q[:, s.revolute_idx] >= -np.pi) and np.all(Q[:, s.revolute_idx] < np.pi)


# -- environments -------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", gym_ids())
def test_check_env(env_id):
    """gymnasium's checker, its render checks included (made through the registry, as it needs
    the spec to remake the environment in each declared render mode)."""
    env = gym.make(env_id, render_mode="rgb_array").unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    # the only complaint: the observation bounds are infinite (velocities are unbounded)
    assert {str(w.message) for w in caught if "infinity" not in str(w.message)} == set()
    assert env.metadata["render_modes"] == ["rgb_array"]
    assert env.metadata["render_fps"] == pytest.approx(1.0 / env.system.dt)


def test_env_episode_and_reproducibility():
    env = PhysmbrlEnv("acrobot")
    obs1, _ = env.reset(seed=3)
    obs2, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs1, obs2)
    total, steps = 0.0, 0
    while True:
        obs, r, term, trunc, info = env.step(np.array([0.5]))
        total += r
        steps += 1
        assert not term and 0.0 <= r <= 1.0
        if trunc:
            break
    assert steps == 1000


def test_env_step_matches_simulator_and_task():
    env = PhysmbrlEnv("cartpole")
    env.reset(seed=0)
    q, v = env.state
    obs, r, *_ , info = env.step(np.array([2.0]))  # clipped to 1 -> 10 N on the cart
    np.testing.assert_allclose(info["tau"], [10.0, 0.0])
    res = env.sim.step(q, v, np.array([10.0, 0.0]))
    np.testing.assert_allclose(obs, env.task.observation(res.q, res.v))
    assert r == pytest.approx(env.task.reward(res.q, res.v))


def test_wrong_action_shape_is_a_clear_error():
    env = PhysmbrlEnv("cart3pole")
    env.reset(seed=0)
    with pytest.raises(ShapeError, match=r"shape \(2,\).*cart_slider.*pole3_joint"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0.0]))


@pytest.mark.parametrize("backend", ["casadi", "pinocchio"])
def test_vector_env_equals_single_envs(backend):
    venv = PhysmbrlVectorEnv("acro3bot", 4, backend=backend)
    assert venv.backend == backend
    obs, _ = venv.reset(seed=1)
    singles = []
    for k in range(4):
        e = PhysmbrlEnv("acro3bot")
        e.reset()
        e.set_state(*map(lambda x: x[k], venv.task.state_from_observation(obs)))
        singles.append(e)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, (4, 2))
        obs, rew, term, trunc, _ = venv.step(a)
        for k, e in enumerate(singles):
            o, r, *_ = e.step(a[k])
            np.testing.assert_allclose(obs[k], o, atol=1e-12)
            assert rew[k] == pytest.approx(r, abs=1e-12)


def test_vector_env_resets_together():
    venv = PhysmbrlVectorEnv("pendulum", 3, task=None)
    venv.task.episode_length = 5
    venv.reset(seed=0)
    for t in range(5):
        obs, _, _, trunc, info = venv.step(np.zeros((3, 1)))
    assert trunc.all() and "final_obs" in info
    np.testing.assert_allclose(obs[:, 0], -1.0, atol=1e-3)  # new episode: hanging again


def test_registered_ids():
    register_paper_envs()
    env = gym.make("physmbrl/Acrobot-v0")
    assert env.observation_space.shape == (6,)


def test_gym_ids_name_every_bundled_system():
    """The ids kept from before (name.capitalize()) for the paper's seven; CamelCase for the
    damped variants."""
    ids = gym_ids()
    assert list(ids)[:7] == [f"physmbrl/{n.capitalize()}-v0" for n in paper.SYSTEMS]
    assert sorted(ids.values()) == bundled_systems()
    assert ids["physmbrl/PendulumDamped-v0"] == "pendulum_damped"
    assert ids["physmbrl/Cart3pole-v0"] == "cart3pole"


def _python(code: str) -> subprocess.CompletedProcess:
    root = Path(__file__).resolve().parents[2]
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"})


def test_importing_physmbrl_env_registers_every_id():
    """In a fresh interpreter: `import physmbrl.env` alone (was: NamespaceNotFound until
    register_paper_envs() was called); gymnasium's `module:id` form with no import at all."""
    p = _python("import gymnasium as gym, physmbrl.env\n"
                "ids = [s for s in gym.registry if s.startswith('physmbrl/')]\n"
                "print(sorted(ids))\n"
                "gym.make('physmbrl/Acrobot-v0').reset(seed=0)\n"
                "gym.make('physmbrl/PendulumDamped-v0').reset(seed=0)\n")
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == str(sorted(gym_ids()))
    p = _python("import gymnasium as gym\n"
                "env = gym.make('physmbrl.env:physmbrl/Cartpole-v0')\n"
                "print(env.unwrapped.system.name, env.reset(seed=0)[0].shape)\n")
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["cartpole", "(5,)"]


def test_registration_is_idempotent():
    before = {k: v for k, v in gym.registry.items() if k.startswith("physmbrl/")}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium warns when an id is overridden
        register_paper_envs()
        register_paper_envs()
    assert {k: v for k, v in gym.registry.items() if k.startswith("physmbrl/")} == before


# -- rendering ------------------------------------------------------------------------------
def _at(frame, renderer, x, z):
    """The colour of the pixel at world point (x, z)."""
    col, row = renderer.to_pixels(np.array([x, z])).astype(int)
    return tuple(int(c) for c in frame[row, col])


@pytest.fixture(scope="module")
def pendulum_env():
    env = PhysmbrlEnv("pendulum", render_mode="rgb_array")
    env.reset(seed=0)
    return env


def test_upright_pendulum_is_drawn_above_its_pivot(pendulum_env):
    env = pendulum_env
    env.set_state(np.zeros(1), np.zeros(1))
    frame = env.render()
    assert frame.shape == (360, 480, 3) and frame.dtype == np.uint8
    r = env._renderer
    assert _at(frame, r, 0.0, 0.0) == JOINT_COLOUR  # the pivot
    for z in (0.3, 0.5, 0.9):  # the link, above the pivot
        assert _at(frame, r, 0.0, z) == LINK_COLOUR
        assert _at(frame, r, 0.0, -z) == BACKGROUND
    env.set_state(np.array([np.pi - 1e-9]), np.zeros(1))  # hanging: the other way round
    hanging = env.render()
    assert _at(hanging, r, 0.0, -0.5) == LINK_COLOUR and _at(hanging, r, 0.0, 0.5) == BACKGROUND
    assert (hanging != frame).any(axis=-1).sum() > 100


@settings(max_examples=40, deadline=None)
@given(theta=st.floats(-np.pi, np.pi))
def test_pendulum_link_points_along_its_angle(pendulum_env, theta):
    """theta = 0 upright, positive towards +x: the link's midpoint is link-coloured, the point
    opposite it about the pivot is background."""
    env = pendulum_env
    env.set_state(np.array([theta]), np.zeros(1))
    frame = env.render()
    s, c = 0.6 * np.sin(theta), 0.6 * np.cos(theta)
    assert _at(frame, env._renderer, s, c) == LINK_COLOUR
    assert _at(frame, env._renderer, -s, -c) == BACKGROUND


def test_cart_systems_show_the_cart_on_its_rail():
    env = PhysmbrlEnv("cartpole", render_mode="rgb_array")
    env.reset(seed=0)
    env.set_state(np.array([1.0, 0.0]), np.zeros(2))
    frame = env.render()
    r = env._renderer
    assert _at(frame, r, 1.0, 0.0) == JOINT_COLOUR          # the cart, moved to x = 1
    assert _at(frame, r, -1.0, 0.0) == RAIL_COLOUR          # the rail, where the cart is not
    assert _at(frame, r, 1.0, 0.6) == LINK_COLOUR           # the pole, upright on the cart
    assert _at(frame, r, 0.0, 0.6) == BACKGROUND
    env.set_state(np.array([-1.0, 0.0]), np.zeros(2))
    assert _at(env.render(), r, 1.0, 0.0) == RAIL_COLOUR   # the cart has left x = 1


def test_acrobot_second_link_follows_its_joint():
    env = PhysmbrlEnv("acrobot", render_mode="rgb_array")
    env.reset(seed=0)
    env.set_state(np.array([0.0, np.pi / 2]), np.zeros(2))  # first link up, second towards +x
    frame = env.render()
    r = env._renderer
    assert _at(frame, r, 0.0, 0.5) == LINK_COLOUR and _at(frame, r, 0.5, 1.0) == LINK_COLOUR
    assert _at(frame, r, 0.0, 1.5) == BACKGROUND and _at(frame, r, 0.0, 1.0) == JOINT_COLOUR


def test_render_modes_and_misuse():
    with pytest.raises(ValueError, match=r"render_mode must be None or one of \['rgb_array'\], got 'human'"):
        PhysmbrlEnv("pendulum", render_mode="human")
    env = PhysmbrlEnv("pendulum", render_mode="rgb_array")
    with pytest.raises(RuntimeError, match="call reset"):
        env.render()
    plain = PhysmbrlEnv("pendulum")
    plain.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert plain.render() is None


def test_renderer_view_holds_the_whole_chain_and_rail():
    """The fixed view: every link point of any pose, and the cart anywhere on its usable rail,
    stays inside the frame."""
    for name in ("acro3bot", "cart3pole"):
        env = PhysmbrlEnv(name)
        r = FrameRenderer(env.system, cart_limit=env.task.cart_limit)
        rng = np.random.default_rng(0)
        for _ in range(50):
            q = rng.uniform(-np.pi, np.pi, env.system.n)
            if r.has_cart:
                q[0] = rng.uniform(-2.0, 2.0)
            px = r.to_pixels(env.system.link_positions(q)[:, [0, 2]])
            assert (px >= 0).all() and (px[:, 0] < r.width).all() and (px[:, 1] < r.height).all()


@pytest.mark.parametrize("name", paper.SYSTEMS)
def test_single_state_fast_path_equals_vectorised(name, rng):
    t = task(name)
    for _ in range(50):
        q = rng.uniform(-4, 4, t.system.n)
        v = rng.normal(size=t.system.n) * 15
        obs, r = t.observation_and_reward(q, v)
        np.testing.assert_allclose(obs, t.observation(q, v), atol=1e-15)
        assert r == pytest.approx(t.reward(q, v), abs=1e-14)


@pytest.mark.parametrize("backend", ["casadi", "pinocchio"])
def test_vector_env_non_finite_state_is_a_clear_error(backend):
    from physmbrl.errors import SimulationError
    venv = PhysmbrlVectorEnv("acrobot", 3, backend=backend)
    venv.reset(seed=0)
    venv._v[1, 0] = np.nan
    with pytest.raises(SimulationError, match=r"1 state\(s\) of the batch became non-finite \(first index 1\)"):
        venv.step(np.zeros((3, 1)))


# -- input checks of the environments (user-experience audit) ---------------------------------
def test_set_state_refuses_non_finite_and_batched_states():
    env = PhysmbrlEnv("acrobot")
    env.reset(seed=0)
    before = env.state
    for q, v, what in (([np.nan, 0.0], [0.0, 0.0], "q"), ([0.0, 0.0], [np.inf, 0.0], "v"),
                       ([0.0, -np.inf], [np.nan, 0.0], "q")):
        with pytest.raises(ValueError, match=rf"^acrobot: {what} contains NaN or inf: \["):
            env.set_state(np.array(q), np.array(v))
    with pytest.raises(ShapeError, match=r"^q must have 2 entries \(link1_joint, link2_joint\), got shape \(3, 2\)$"):
        env.set_state(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ShapeError, match=r"^v must have 2 entries .*got shape \(1, 2\)$"):
        env.set_state(np.zeros(2), np.zeros((1, 2)))
    for a, b in zip(env.state, before):  # a refused state leaves the old one
        np.testing.assert_array_equal(a, b)
    env.step(np.zeros(1))


def test_reset_options_are_checked():
    env = PhysmbrlEnv("acrobot")
    with pytest.raises(ValueError,
                       match=r"^acrobot: unknown reset option\(s\) \['q0'\]; the options are \['q', 'v'\]$"):
        env.reset(options={"q0": [np.nan, 0.0]})
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) \['v0', 'x'\]"):
        env.reset(options={"q": [0.0, 0.0], "x": 1, "v0": [0.0, 0.0]})
    with pytest.raises(ValueError, match="reset option 'v' needs 'q'"):
        env.reset(options={"v": [1.0, 0.0]})
    with pytest.raises(ValueError, match="acrobot: q contains NaN or inf"):
        env.reset(options={"q": [np.nan, 0.0]})
    obs, _ = env.reset(options={"q": [0.0, 0.5], "v": [1.0, 0.0]})
    np.testing.assert_allclose(obs, env.task.observation(np.array([0.0, 0.5]), np.array([1.0, 0.0])))
    env.reset(options={})  # what gymnasium's env checker passes
    venv = PhysmbrlVectorEnv("acrobot", 2, backend="pinocchio")
    with pytest.raises(ValueError, match=r"PhysmbrlVectorEnv.reset takes no options, got \['q'\]"):
        venv.reset(options={"q": np.zeros((2, 2))})
    venv.reset(seed=0, options={})


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_vector_env_refuses_non_finite_actions_like_the_single_env(bad):
    venv = PhysmbrlVectorEnv("acrobot", 4, backend="pinocchio")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"^acrobot: 4 action\(s\) of the batch contain NaN or inf \(first index 0"):
        venv.step(np.full((4, 1), bad))
    a = np.zeros((4, 1))
    a[2, 0] = bad
    with pytest.raises(ValueError, match=r"1 action\(s\) of the batch contain NaN or inf \(first index 2"):
        venv.step(a)
    assert venv._t == 0 and np.isfinite(venv._q).all()  # nothing stepped
    venv.step(np.zeros((4, 1)))


@pytest.mark.parametrize("num_envs", [-3, 0, 2.5, "4", None])
def test_vector_env_num_envs_must_be_a_positive_integer(num_envs):
    with pytest.raises(ValueError, match=rf"^num_envs must be an integer >= 1, got {re.escape(repr(num_envs))}$"):
        PhysmbrlVectorEnv("acrobot", num_envs, backend="pinocchio")


def test_vector_env_num_envs_takes_numpy_integers():
    assert PhysmbrlVectorEnv("acrobot", np.int64(2), backend="pinocchio").num_envs == 2
