"""``physmbrl simulate``: run the true simulator on a URDF and save the trajectory.

Trajectory file (``--out``, NumPy ``.npz``, format version 1):

=============  ===========  ===================================================
key            shape        meaning
=============  ===========  ===================================================
t              (T+1,)       time [s]
q, v           (T+1, n)     joint positions (angles wrapped to [-pi, pi)) and velocities
action         (T, m)       actions in [-1, 1] per actuator (m may be 0)
tau            (T, n)       joint torques / forces applied over each step
work           (T,)         work done by the actuators over each step [J]
energy         (T+1,)       total mechanical energy T + V [J]
reward         (T,)         task reward of the state reached by each step
joint_names    (n,)         joint names, root to tip
urdf, system   ()           the URDF path and the robot's name
dt, format     ()           the time step and the format version (1)
=============  ===========  ===================================================
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

POLICIES = ("zero", "random", "sine")
DIVERGED = 1e8  # |q| or |v| beyond this is reported as a diverging simulation


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="simulate a URDF with the exact dynamics and save the trajectory",
        description="Simulate a URDF with Pinocchio's exact dynamics (RK4 on ABA), print a summary "
                    "and optionally save the trajectory (.npz) and a plot (.png).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("urdf", help="URDF file, or the name of a paper system (e.g. acrobot)")
    p.add_argument("--steps", type=int, default=1000, help="number of control steps")
    p.add_argument("--dt", type=float, default=None,
                   help="time step [s]; default: the URDF's <physmbrl dt>, else 0.01")
    p.add_argument("--policy", choices=POLICIES, default="zero",
                   help="actions: zero (passive), random (uniform in [-1, 1]), sine (0.5 Hz, phase-shifted per actuator)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial-state noise and the random policy")
    p.add_argument("--q0", type=float, nargs="+", default=None, metavar="Q",
                   help="initial joint positions, one per joint (default: the task's hanging-down start)")
    p.add_argument("--v0", type=float, nargs="+", default=None, metavar="V",
                   help="initial joint velocities, one per joint (default: zero)")
    p.add_argument("--integrator", choices=("rk4", "rk2"), default="rk4", help="integration scheme")
    p.add_argument("--out", default=None, metavar="TRAJ.npz", help="write the trajectory here")
    p.add_argument("--plot", default=None, metavar="TRAJ.png", help="draw joint positions and energy here")
    p.set_defaults(func=run)


def policy_actions(policy: str, steps: int, m: int, dt: float, rng: np.random.Generator) -> np.ndarray:
    if policy == "zero" or m == 0:
        return np.zeros((steps, m))
    if policy == "random":
        return rng.uniform(-1.0, 1.0, (steps, m))
    t = np.arange(steps)[:, None] * dt
    return np.sin(2 * np.pi * 0.5 * t + np.arange(m)[None, :] * np.pi / 2)


def simulate(system, steps: int, policy: str = "zero", seed: int = 0, q0=None, v0=None,
             dt: float | None = None, integrator: str = "rk4") -> dict:
    """Simulate and return the trajectory dictionary described in the module docstring."""
    from ..errors import ShapeError, SimulationError
    from ..sim import Simulator
    from ..tasks import SwingUpTask

    if steps < 1:
        raise ShapeError(f"--steps must be at least 1, got {steps}")
    task = SwingUpTask(system)
    sim = Simulator(system, dt=dt, integrator=integrator)
    rng = np.random.default_rng(seed)
    q, v = task.initial_state(rng)
    if q0 is not None:
        q = system.wrap(system.check_q(q0, "--q0"))
    if v0 is not None:
        v = system.check_q(v0, "--v0").copy()
    if not (np.isfinite(q).all() and np.isfinite(v).all()):
        raise SimulationError("the initial state contains NaN or inf")
    actions = policy_actions(policy, steps, system.n_actuators, sim.dt, rng)
    torques = system.torques(actions) if system.n_actuators else np.zeros((steps, system.n))
    Q = np.empty((steps + 1, system.n))
    V = np.empty_like(Q)
    W = np.empty(steps)
    R = np.empty(steps)
    Q[0], V[0] = q, v
    for k in range(steps):
        res = sim.step(q, v, torques[k])
        q, v = res.q, res.v
        if np.abs(q).max() > DIVERGED or np.abs(v).max() > DIVERGED:
            raise SimulationError(f"the simulation diverged at step {k + 1} (|v| = {np.abs(v).max():.3g}); "
                                  f"try a smaller --dt than {sim.dt}")
        Q[k + 1], V[k + 1], W[k] = q, v, res.work
        R[k] = task.reward(q, v)
    E = np.array([system.energy(a, b) for a, b in zip(Q, V)])
    return {"t": np.arange(steps + 1) * sim.dt, "q": Q, "v": V, "action": actions, "tau": torques,
            "work": W, "energy": E, "reward": R, "joint_names": np.array(system.joint_names),
            "urdf": str(system.path), "system": system.name, "dt": sim.dt, "format": 1}


def energy_scale(traj) -> float:
    """A physical energy scale for relative drift: the spread of kinetic + potential energy."""
    E = traj["energy"]
    return float(max(np.ptp(E), abs(E[0]), 1e-12))


def plot_trajectory(traj: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = traj["t"]
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, name in enumerate(traj["joint_names"]):
        ax[0].plot(t, traj["q"][:, i], label=str(name))
    ax[0].set_ylabel("q [rad or m]")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"{traj['system']}: joint positions and energy")
    W = np.concatenate([[0.0], np.cumsum(traj["work"])])
    ax[1].plot(t, traj["energy"] - traj["energy"][0], label="E(t) - E(0)")
    ax[1].plot(t, W, "--", label="W(t) (actuator work)")
    ax[1].set_ylabel("energy [J]")
    ax[1].set_xlabel("time [s]")
    ax[1].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    from ..system import load_system

    system = load_system(args.urdf, dt=args.dt)
    t0 = time.perf_counter()
    traj = simulate(system, args.steps, args.policy, args.seed, args.q0, args.v0, args.dt, args.integrator)
    wall = time.perf_counter() - t0
    W = np.cumsum(traj["work"])
    balance = traj["energy"][1:] - traj["energy"][0] - W
    scale = energy_scale(traj)
    print(system.describe())
    print(f"steps        {args.steps} (dt {traj['dt']} s, {traj['t'][-1]:.2f} s simulated, {args.integrator})")
    print(f"wall time    {wall:.3f} s ({args.steps / wall:,.0f} steps/s incl. energy and reward)")
    print(f"return       {traj['reward'].sum():.3f}")
    if args.policy == "zero" or system.n_actuators == 0:
        print(f"energy drift {abs(traj['energy'][-1] - traj['energy'][0]):.3e} J "
              f"(relative {abs(traj['energy'][-1] - traj['energy'][0]) / scale:.3e}, passive run)")
    else:
        print(f"energy balance max |E(t) - E(0) - W(t)| = {np.abs(balance).max():.3e} J "
              f"(relative {np.abs(balance).max() / scale:.3e})")
    if args.out:
        np.savez(args.out, **traj)
        print(f"trajectory   {args.out}")
    if args.plot:
        plot_trajectory(traj, args.plot)
        print(f"plot         {args.plot}")
    sys.stdout.flush()
    return 0
