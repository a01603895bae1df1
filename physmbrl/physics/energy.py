"""The energy accounting of a simulated trajectory, and the checks made on it.

A trajectory (the dict of :func:`physmbrl.physics.trajectory.simulate`) carries the total
mechanical energy ``energy`` of every state, the actuators' ``work`` and the friction's
``dissipated`` work over every step.  With a zero-order hold and the simulator's work
quadrature (:mod:`physmbrl.physics.sim`) the balance ``E(t) - E(0) = W_actuators(t) -
W_dissipated(t)`` holds up to the integrator's error alone, so its residual is the run's own
measure of how reliable the integration was at its time step.
"""

from __future__ import annotations

import numpy as np

from ..errors import SimulationError

# Relative energy error (see energy_error) above which the integration is called unreliable.
# Passive runs of every URDF in urdf/ at its default dt stay below 0.025 (1000 steps from the
# default start, from near upright and from q = 2 rad); the pendulum at dt = 1 s reaches 0.42.
UNRELIABLE_ENERGY = 0.1


def energy_scale(traj) -> float:
    """A physical energy scale for relative drift: the spread of kinetic + potential energy."""
    E = traj["energy"]
    return float(max(np.ptp(E), abs(E[0]), 1e-12))


def energy_balance(traj) -> np.ndarray:
    """E(t) - E(0) - W_actuators(t) + W_dissipated(t), t = 1..T: zero up to the integrator's error."""
    E = traj["energy"]
    return E[1:] - E[0] - np.cumsum(traj["work"]) + np.cumsum(traj.get("dissipated", 0.0))


def energy_error(traj) -> float:
    """The run's energy check: max |:func:`energy_balance`| relative to :func:`energy_scale`
    (for a passive, frictionless run, the energy drift)."""
    return float(np.abs(energy_balance(traj)).max() / energy_scale(traj))


def check_finite_accounting(system, E, W, D, R) -> None:
    """The states stayed finite and bounded, yet the energy, work or reward may overflow (huge
    masses, lengths or efforts that the load checks let through): refuse rather than report NaN."""
    for name, a, first in (("energy", E, 0), ("actuator work", W, 1), ("dissipated work", D, 1),
                           ("reward", R, 1)):
        bad = np.flatnonzero(~np.isfinite(a))
        if len(bad):
            at = "of the initial state" if bad[0] + first == 0 else f"at step {bad[0] + first}"
            raise SimulationError(f"{system.path}: the {name} {at} is not a finite number ({a[bad[0]]}) "
                                  "although the state is: the URDF's masses, inertias, lengths or efforts "
                                  "overflow double precision; check their values")
