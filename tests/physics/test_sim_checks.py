"""The simulator's guards and bookkeeping, written against mutants that survived the physics
tests (benchmarks/results/mutation/sim.md): non-finite states in q or in v alone, shape
errors naming what is wrong, batched wrapping of revolute but not prismatic coordinates,
``check=False``, and ``rollout``'s arrays."""

import numpy as np
import pytest

from physmbrl.errors import ShapeError, SimulationError
from physmbrl.physics.sim import Simulator, rollout
from physmbrl.physics.system import load_system


@pytest.fixture(scope="module")
def cartpole():
    return load_system("cartpole")


@pytest.mark.parametrize("bad", ["q", "v"])
def test_step_refuses_a_state_non_finite_in_q_or_v_alone(cartpole, bad):
    sim = Simulator(cartpole)

    def integrate(q, v, tau, acc):  # an integration that left only one of q, v non-finite
        q1, v1 = q + 0.1, v + 0.1
        (q1 if bad == "q" else v1)[1] = np.nan
        return q1, v1, 0.0  # (q, v, work dissipated by friction)

    sim._integrate = integrate
    with pytest.raises(SimulationError, match="cartpole: state became non-finite"):
        sim.step(np.zeros(2), np.zeros(2), np.zeros(2))


@pytest.mark.parametrize("bad", ["q", "v"])
def test_finish_batch_names_the_first_bad_row_for_q_or_v_alone(cartpole, bad):
    sim = Simulator(cartpole)
    B = 5
    q, tau = np.zeros((B, 2)), np.zeros((B, 2))
    q1, v1 = np.ones((B, 2)), np.ones((B, 2))
    (q1 if bad == "q" else v1)[3, 0] = np.inf
    (q1 if bad == "q" else v1)[4, 1] = np.nan
    with pytest.raises(SimulationError, match=r"cartpole: 2 state\(s\) of the batch became non-finite "
                                              r"\(first index 3\)"):
        sim.finish_batch(q, tau, q1.copy(), v1.copy())
    res = sim.finish_batch(q, tau, q1.copy(), v1.copy(), check=False)  # the caller's choice
    assert not np.isfinite(res.q if bad == "q" else res.v).all()


def test_step_batch_passes_check_on(cartpole):
    sim = Simulator(cartpole)
    q = np.zeros((2, 2))
    tau = np.array([[0.0, 0.0], [np.nan, 0.0]])
    with pytest.raises(SimulationError, match="first index 1"):
        sim.step_batch(q, q, tau)
    res = sim.step_batch(q, q, tau, check=False)
    assert np.isfinite(res.q[0]).all() and not np.isfinite(res.v[1]).all()


@pytest.mark.parametrize("which", ["q", "v", "tau"])
def test_step_batch_shape_errors_name_the_shapes(cartpole, which):
    sim = Simulator(cartpole)
    arrays = {"q": np.zeros((3, 2)), "v": np.zeros((3, 2)), "tau": np.zeros((3, 2))}
    arrays[which] = np.zeros((3, 3)) if which == "q" else np.zeros((4, 2))
    shapes = ", ".join(str(arrays[k].shape) for k in ("q", "v", "tau"))
    with pytest.raises(ShapeError) as err:
        sim.step_batch(arrays["q"], arrays["v"], arrays["tau"])
    assert str(err.value) == f"step_batch expects q, v, tau of shape (B, 2); got {shapes}"


def test_integer_inputs_are_stepped_as_floats(cartpole):
    sim = Simulator(cartpole)
    a = sim.step_batch(np.array([[0, 3]]), np.array([[1, 0]]), np.array([[2, 0]]))
    b = sim.step_batch(np.array([[0.0, 3.0]]), np.array([[1.0, 0.0]]), np.array([[2.0, 0.0]]))
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.v, b.v)


def test_batched_step_wraps_revolute_not_prismatic(cartpole):
    """A cart beyond x = pi stays where it is; the pole's angle is wrapped to [-pi, pi)."""
    sim = Simulator(cartpole)
    q = np.array([[4.0, np.pi - 1e-4], [-5.0, -np.pi + 1e-4]])
    v = np.array([[1.0, 1.0], [-1.0, -1.0]])
    res = sim.step_batch(q, v, np.zeros((2, 2)))
    single = [sim.step(q[i], v[i], np.zeros(2)) for i in range(2)]
    assert res.q[0, 0] > 4.0 and res.q[1, 0] < -5.0  # the cart moved on, unwrapped
    assert -np.pi <= res.q[0, 1] < -np.pi + 0.1 and np.pi - 0.1 < res.q[1, 1] < np.pi  # the pole wrapped
    for i in range(2):
        np.testing.assert_array_equal(res.q[i], single[i].q)
        assert res.work[i] == single[i].work == 0.0


def test_rollout_arrays_and_errors(cartpole):
    sim = Simulator(cartpole)
    T = 7
    tau = np.zeros((T, 2))
    tau[:, 0] = 1.0
    out = rollout(sim, [0.0, 0.3], [0.0, 0.0], tau)
    assert set(out) == {"q", "v", "tau", "work", "dissipated", "energy"}
    assert not out["dissipated"].any()  # the cartpole's URDF has no <dynamics>
    assert out["q"].shape == out["v"].shape == (T + 1, 2) and out["energy"].shape == (T + 1,)
    assert out["work"].shape == (T,) and out["tau"].shape == (T, 2)
    np.testing.assert_array_equal(out["tau"], tau)
    assert np.isfinite(out["v"]).all()  # every row written, none left uninitialised
    # the energy balance holds step by step with these arrays
    dE = np.diff(out["energy"])
    np.testing.assert_allclose(dE, out["work"], atol=1e-8)
    with pytest.raises(ShapeError, match="q0 must have 2 entries"):
        rollout(sim, [0.0], [0.0, 0.0], tau)
    with pytest.raises(ShapeError, match="v0 must have 2 entries"):
        rollout(sim, [0.0, 0.0], [0.0], tau)
    with pytest.raises(ShapeError, match=r"q0 must have 2 entries .*got shape \(3, 2\)"):
        rollout(sim, np.zeros((3, 2)), [0.0, 0.0], tau)  # one start state, not a batch


def test_unknown_integrator_names_the_choices(cartpole):
    with pytest.raises(ValueError, match=r"integrator must be one of .*rk4.*rk2.*, got 'euler'"):
        Simulator(cartpole, integrator="euler")


def test_batched_step_of_continuous_joints_equals_single_steps(erd_double_pendulum_continuous):
    """Continuous joints (Pinocchio's (cos, sin) configuration) in the batched ABA path too;
    the single step is itself checked against the revolute twin in test_system.py."""
    import warnings

    from physmbrl.physics.system import System

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its position limits are ignored (warned)
        s = System(erd_double_pendulum_continuous)
    assert s.has_continuous
    sim = Simulator(s)
    rng = np.random.default_rng(0)
    q, v, tau = rng.uniform(-3, 3, (4, 2)), rng.uniform(-2, 2, (4, 2)), rng.uniform(-1, 1, (4, 2))
    res = sim.step_batch(q, v, tau)
    for i in range(4):
        one = sim.step(q[i], v[i], tau[i])
        np.testing.assert_allclose(res.q[i], one.q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.v[i], one.v, rtol=0, atol=1e-12)


# -- step's and System's own input checks (user-experience audit) ----------------------------
@pytest.mark.parametrize("which", ["q", "v", "tau"])
@pytest.mark.parametrize("bad", [np.zeros(1), np.zeros(3), np.zeros((1, 2)), 0.0])
def test_step_shape_errors_name_the_argument_and_shapes(cartpole, which, bad):
    """Not Pinocchio's 'From file: .../aba.hxx' (nor a Boost.Python ArgumentError)."""
    sim = Simulator(cartpole)
    arrays = {"q": np.zeros(2), "v": np.zeros(2), "tau": np.zeros(2), which: bad}
    with pytest.raises(ShapeError) as err:
        sim.step(arrays["q"], arrays["v"], arrays["tau"])
    assert str(err.value) == (f"cartpole: step expects {which} of shape (2,) (cart_slider, pole1_joint), "
                              f"got shape {np.shape(bad)}")


def test_step_accepts_array_likes(cartpole):
    sim = Simulator(cartpole)
    ref = sim.step(np.array([0.0, 3.0]), np.array([1.0, 0.0]), np.array([2.0, 0.0]))
    for q, v, tau in (([0, 3], [1, 0], [2, 0]), ((0.0, 3.0), [1.0, 0.0], np.array([2, 0])),
                      (np.array([0, 3], np.float32), np.array([1, 0]), [2.0, 0.0])):
        res = sim.step(q, v, tau)
        np.testing.assert_array_equal(res.q, ref.q)
        np.testing.assert_array_equal(res.v, ref.v)
        assert res.work == ref.work


@pytest.mark.parametrize("bad, expect", [("q", "the input state is non-finite, in q"),
                                         ("v", "the input state is non-finite, in v"),
                                         ("tau", "the input torque is non-finite, in tau"),
                                         ("q+tau", "the input state and torque are non-finite, in q, tau")])
def test_step_names_a_non_finite_input(cartpole, bad, expect):
    """A NaN/inf given to step is reported as such, not as a state that 'became' non-finite."""
    sim = Simulator(cartpole)
    arrays = {"q": np.zeros(2), "v": np.zeros(2), "tau": np.zeros(2)}
    for k, x in zip(bad.split("+"), (np.nan, np.inf)):
        arrays[k][0] = x
    with pytest.raises(SimulationError) as err:
        sim.step(arrays["q"], arrays["v"], arrays["tau"])
    assert str(err.value).startswith(f"cartpole: {expect} (q=")
    assert "became" not in str(err.value)


def test_mass_matrix_and_energy_check_shapes_and_take_lists(cartpole):
    s = cartpole
    np.testing.assert_array_equal(s.mass_matrix([0, 0.3]), s.mass_matrix(np.array([0.0, 0.3])))
    assert s.energy([0, 0.3], [1, 0]) == s.energy(np.array([0.0, 0.3]), np.array([1.0, 0.0]))
    for bad in (np.zeros(1), np.zeros((3, 2)), 0.0):
        with pytest.raises(ShapeError) as err:
            s.mass_matrix(bad)
        assert str(err.value) == (f"cartpole: mass_matrix expects q of shape (2,) (cart_slider, pole1_joint), "
                                  f"got shape {np.shape(bad)}")
    for bad in (np.zeros(1), np.zeros((3, 3)), np.zeros((2, 3, 2)), 0.0):
        with pytest.raises(ShapeError) as err:
            s.energy(bad, bad)
        assert str(err.value) == (f"cartpole: energy expects q of shape (2,) or (B, 2) (cart_slider, pole1_joint), "
                                  f"got shape {np.shape(bad)}")
    for q, v in ((np.zeros(2), np.zeros(3)), (np.zeros(2), np.zeros(1)), (np.zeros((3, 2)), np.zeros((2, 2)))):
        with pytest.raises(ShapeError) as err:  # (3, 2) with (2, 2) was zipped into 2 energies
            s.energy(q, v)
        assert str(err.value) == f"cartpole: energy expects v of the shape of q {q.shape}, got shape {v.shape}"


@pytest.mark.parametrize("method, args", [
    ("gravity_vector", ("q",)), ("nonlinear_effects", ("q", "v")), ("acceleration", ("q", "v", "tau")),
    ("kinetic_energy", ("q", "v")), ("potential_energy", ("q",)), ("link_positions", ("q",)),
])
def test_every_single_state_quantity_checks_shapes_and_takes_lists(cartpole, method, args):
    f = getattr(cartpole, method)
    good = {"q": [0.1, 0.3], "v": [1.0, -0.5], "tau": [2.0, 0.0]}
    np.testing.assert_array_equal(f(*(good[a] for a in args)),
                                  f(*(np.array(good[a]) for a in args)))
    for wrong in args:  # each argument in turn with one entry too many
        call = [np.zeros(3) if a == wrong else np.array(good[a]) for a in args]
        with pytest.raises(ShapeError) as err:
            f(*call)
        assert str(err.value) == (f"cartpole: {method} expects {wrong} of shape (2,) (cart_slider, pole1_joint), "
                                  "got shape (3,)")


def test_beyond_counts_nan_and_inf_as_diverged():
    """The old divergence test |v|.max() > 1e8 is False for NaN: a NaN state passed it."""
    from physmbrl.physics.sim import DIVERGED, beyond

    assert not beyond(np.zeros(2), np.array([0.0, DIVERGED]))
    assert beyond(np.zeros(2), np.array([0.0, 1.01 * DIVERGED]))
    assert beyond(np.array([np.nan, 0.0]), np.zeros(2)) and beyond(np.zeros(2), np.array([np.inf, 0.0]))


def test_divergence_cause_blames_dt_only_when_sub_steps_help():
    from physmbrl.physics.sim import divergence_cause

    s = load_system("pendulum")
    sim = Simulator(s, dt=0.01)
    # a plain pendulum step from a sane state: sub-steps stay bounded, so dt is the advice
    assert divergence_cause(sim, [3.0], [0.0], [0.0]).startswith("try a smaller --dt than 0.01 (the same step")
    # a state that is already NaN: no sub-step can help, and nothing actuated to name
    msg = divergence_cause(sim, [np.nan], [0.0], [0.0])
    assert msg.startswith("try a much smaller --dt than 0.01 (even 64 sub-steps of the step diverge)")


def test_check_initial_is_finite_and_shaped(cartpole):
    np.testing.assert_array_equal(cartpole.check_initial([0.5, 1.0], "--q0"), [0.5, 1.0])
    with pytest.raises(ShapeError, match=r"^--q0 must have 2 entries \(cart_slider, pole1_joint\), got shape \(3,\)$"):
        cartpole.check_initial([0, 0, 0], "--q0")
    with pytest.raises(ShapeError, match=r"^--v0 has NaN for joint 'cart_slider'"):
        cartpole.check_initial([np.nan, 0], "--v0")
    with pytest.raises(ShapeError, match=r"--q0 has 2e\+08 for joint 'pole1_joint' \(beyond 1e\+08"):
        cartpole.check_initial([0, 2e8], "--q0", bound=1e8)
