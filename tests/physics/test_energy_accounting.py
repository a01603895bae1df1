"""The energy accounting of a simulated trajectory (physmbrl.physics.energy) and the trajectory
it is computed on (physmbrl.physics.trajectory.simulate): the checks ``physmbrl simulate``
prints and warns on, now callable without the command."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from physmbrl.errors import ShapeError, SimulationError
from physmbrl.physics.energy import (UNRELIABLE_ENERGY, check_finite_accounting, energy_balance, energy_error,
                                     energy_scale)
from physmbrl.physics.system import load_system
from physmbrl.physics.trajectory import MAX_STEPS, simulate, trajectory_bytes


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=1, max_size=20), st.floats(-5, 5))
def test_balance_is_zero_for_an_exact_account(work, e0):
    """E(t) = E(0) + W(t) - W_diss(t) exactly: the balance vanishes whatever the numbers."""
    W = np.array(work)
    D = np.abs(W[::-1]) * 0.5
    E = e0 + np.concatenate([[0.0], np.cumsum(W) - np.cumsum(D)])
    traj = {"energy": E, "work": W, "dissipated": D}
    np.testing.assert_allclose(energy_balance(traj), 0.0, atol=1e-9)


def test_error_is_relative_to_the_energy_spread():
    traj = {"energy": np.array([1.0, 3.0, 2.0]), "work": np.array([0.0, 0.0])}  # no "dissipated": zero
    assert energy_scale(traj) == 2.0  # the spread, larger than |E(0)| = 1
    np.testing.assert_array_equal(energy_balance(traj), [2.0, 1.0])
    assert energy_error(traj) == 1.0 > UNRELIABLE_ENERGY


def test_check_finite_accounting_names_the_quantity_and_step():
    s = load_system("pendulum")
    ok = np.zeros(3)
    check_finite_accounting(s, np.zeros(4), ok, ok, ok)  # all finite: nothing said
    with pytest.raises(SimulationError, match=r"the dissipated work at step 2 is not a finite number \(nan\)"):
        check_finite_accounting(s, np.zeros(4), ok, np.array([0.0, np.nan, 0.0]), ok)
    with pytest.raises(SimulationError, match="the energy of the initial state is not a finite number"):
        check_finite_accounting(s, np.array([np.inf, 0, 0, 0]), ok, ok, ok)


def test_simulate_matches_the_simulator_and_balances_energy():
    from physmbrl.physics.sim import Simulator
    from physmbrl.tasks import SwingUpTask

    s = load_system("acrobot")
    traj = simulate(s, 40, "sine", seed=1)
    sim = Simulator(s)
    q, v = SwingUpTask(s).initial_state(np.random.default_rng(1))
    for k in range(40):
        r = sim.step(q, v, traj["tau"][k])
        q, v = r.q, r.v
    np.testing.assert_array_equal(traj["q"][-1], q)  # the same ops in the same order
    np.testing.assert_array_equal(traj["v"][-1], v)
    assert energy_error(traj) < 1e-5


def test_simulate_refuses_too_many_steps_with_the_memory_it_would_need():
    s = load_system("pendulum")
    assert trajectory_bytes(MAX_STEPS + 1, 1, 1) == 8 * ((MAX_STEPS + 2) * 4 + (MAX_STEPS + 1) * 5)
    with pytest.raises(ShapeError, match=r"the maximum is 10,000,000 \(the trajectory alone would need 720 MB"):
        simulate(s, MAX_STEPS + 1)
