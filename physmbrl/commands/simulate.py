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
dissipated     (T,)         work dissipated by joint friction over each step [J] (>= 0)
energy         (T+1,)       total mechanical energy T + V [J]
reward         (T,)         task reward of the state reached by each step
joint_names    (n,)         joint names, root to tip
urdf, system   ()           the URDF path and the robot's name
dt, format     ()           the time step and the format version (1)
=============  ===========  ===================================================

Checks.  ``--steps`` is at most :data:`MAX_STEPS` (refused before anything is allocated, with
the memory the run would need).  ``--q0``/``--v0`` must be finite, one per joint
(:meth:`physmbrl.physics.system.System.check_initial`).  ``--out`` and ``--plot`` are checked before
simulating (:func:`output_path`): a directory, a missing parent directory (not created) or a
parent that is a file, or a file that cannot be written is refused; a name without ``.npz`` (``--plot``:
without a suffix) gets it appended, as NumPy (Matplotlib) would, and the summary prints the
path actually written.  An existing file at that path is overwritten, as before.  When the
run's own energy check (the relative error of the energy balance
``E(t) - E(0) = W_actuators(t) - W_dissipated(t)``, maximum over the run; for a passive,
frictionless run that is the energy drift) exceeds :data:`UNRELIABLE_ENERGY`, a
one-line warning on stderr says that the integration is unreliable at this dt (exit code 0).
A state that diverges (beyond :data:`DIVERGED`) or becomes non-finite, or an energy, work or
reward that overflows, ends the run with one line naming the step and the likely cause
(:func:`physmbrl.physics.sim.divergence_cause`: a smaller --dt only where that would help) and exit
code 2; nothing is written.
"""

from __future__ import annotations

from .argtypes import Formatter, seed_int
import sys
import time
from pathlib import Path

import numpy as np

from ..physics.friction import DEFAULT_COULOMB_SMOOTHING

POLICIES = ("zero", "random", "sine")
DIVERGED = 1e8  # |q| or |v| beyond this is a divergence: physmbrl.physics.sim.DIVERGED (not imported: --help stays fast)
MAX_STEPS = 10_000_000  # 0.9 GB of trajectory for the acrobot, 3.2 GB for the 9-DoF Panda
# Relative energy error (see energy_error) above which the integration is called unreliable.
# Passive runs of every URDF in urdf/ at its default dt stay below 0.025 (1000 steps from the
# default start, from near upright and from q = 2 rad); the pendulum at dt = 1 s reaches 0.42.
UNRELIABLE_ENERGY = 0.1


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="simulate a URDF with the exact dynamics and save the trajectory",
        description="Simulate a URDF with Pinocchio's exact dynamics (RK4 on ABA), print a summary "
                    "and optionally save the trajectory (.npz) and a plot (.png).",
        formatter_class=Formatter)
    p.add_argument("urdf", help="URDF file, or the name of a paper system (e.g. acrobot)")
    p.add_argument("--steps", type=int, default=1000, help=f"number of control steps (at most {MAX_STEPS:,})")
    p.add_argument("--dt", type=float, default=None,
                   help="time step [s]; default: the URDF's <physmbrl dt>, else 0.01")
    p.add_argument("--policy", choices=POLICIES, default="zero",
                   help="actions: zero (passive), random (uniform in [-1, 1]), sine (0.5 Hz, phase-shifted per actuator)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the initial-state noise and the random policy")
    p.add_argument("--q0", type=float, nargs="+", default=None, metavar="Q",
                   help="initial joint positions, one per joint, in URDF joint order: rad for revolute, m for "
                        "prismatic joints (default: the task's hanging-down start)")
    p.add_argument("--v0", type=float, nargs="+", default=None, metavar="V",
                   help="initial joint velocities, one per joint: rad/s or m/s (default: zero)")
    p.add_argument("--integrator", choices=("rk4", "rk2"), default="rk4", help="integration scheme")
    p.add_argument("--coulomb-smoothing", type=float, default=DEFAULT_COULOMB_SMOOTHING, metavar="EPS",
                   help="velocity eps [rad/s or m/s] of the joints' smoothed Coulomb friction f tanh(v / eps) "
                        "(only for URDFs whose <dynamics> has friction; a smaller eps is stiffer and may need "
                        "a smaller --dt)")
    p.add_argument("--out", default=None, metavar="TRAJ.npz", help="write the trajectory here (.npz appended if missing)")
    p.add_argument("--plot", default=None, metavar="TRAJ.png",
                   help="draw joint positions and the energy balance here (.png appended if the name has no suffix)")
    p.set_defaults(func=run)


def policy_actions(policy: str, steps: int, m: int, dt: float, rng: np.random.Generator) -> np.ndarray:
    if policy == "zero" or m == 0:
        return np.zeros((steps, m))
    if policy == "random":
        return rng.uniform(-1.0, 1.0, (steps, m))
    t = np.arange(steps)[:, None] * dt
    return np.sin(2 * np.pi * 0.5 * t + np.arange(m)[None, :] * np.pi / 2)


def divergence_advice(system, q, dt: float, integrator: str, coulomb_smoothing: float) -> str:
    """What to change after a divergence: where joint friction is too stiff for the explicit step
    (:func:`physmbrl.physics.sim.friction_advice`), the joint and a time step that would be stable, and
    the Coulomb smoothing where the Coulomb part dominates; else a smaller --dt."""
    from ..physics.sim import friction_advice

    return friction_advice(system, q, dt, integrator, coulomb_smoothing) or f"try a smaller --dt than {dt}"


def simulate(system, steps: int, policy: str = "zero", seed: int = 0, q0=None, v0=None,
             dt: float | None = None, integrator: str = "rk4",
             coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING) -> dict:
    """Simulate and return the trajectory dictionary described in the module docstring."""
    from ..errors import ShapeError, SimulationError
    from ..physics.sim import Simulator, beyond, divergence_cause
    from ..tasks import SwingUpTask

    if steps < 1:
        raise ShapeError(f"--steps must be at least 1, got {steps}")
    if steps > MAX_STEPS:
        need = trajectory_bytes(steps, system.n, system.n_actuators)
        raise ShapeError(f"--steps {steps} is too many: the maximum is {MAX_STEPS:,} "
                         f"(the trajectory alone would need {_human_bytes(need)} of memory)")
    task = SwingUpTask(system)
    sim = Simulator(system, dt=dt, integrator=integrator, coulomb_smoothing=coulomb_smoothing)
    rng = np.random.default_rng(seed)
    q, v = task.initial_state(rng)
    if q0 is not None:
        q = system.wrap(system.check_initial(q0, "--q0", bound=DIVERGED))
    if v0 is not None:
        v = system.check_initial(v0, "--v0", bound=DIVERGED).copy()
    actions = policy_actions(policy, steps, system.n_actuators, sim.dt, rng)
    torques = system.torques(actions) if system.n_actuators else np.zeros((steps, system.n))
    Q = np.empty((steps + 1, system.n))
    V = np.empty_like(Q)
    W = np.empty(steps)
    D = np.empty(steps)
    R = np.empty(steps)
    Q[0], V[0] = q, v
    with np.errstate(all="ignore"):  # non-finite results are reported below, not as numpy warnings
        for k in range(steps):
            try:
                res = sim.step(q, v, torques[k])
            except SimulationError:
                res = None
            if res is None or beyond(res.q, res.v):
                big = "non-finite" if res is None or not np.isfinite([*res.q, *res.v]).all() else \
                    f"|v| = {np.abs(res.v).max():.3g}"
                raise SimulationError(f"the simulation diverged at step {k + 1} ({big}); "
                                      + divergence_cause(sim, q, v, torques[k], steps * sim.dt))
            q, v = res.q, res.v
            Q[k + 1], V[k + 1], W[k], D[k] = q, v, res.work, res.dissipated
            R[k] = task.reward(q, v)
        E = np.array([system.energy(a, b) for a, b in zip(Q, V)])
    _check_finite_results(system, E, W, D, R)
    return {"t": np.arange(steps + 1) * sim.dt, "q": Q, "v": V, "action": actions, "tau": torques,
            "work": W, "dissipated": D, "energy": E, "reward": R, "joint_names": np.array(system.joint_names),
            "urdf": str(system.path), "system": system.name, "dt": sim.dt, "format": 1}


def _check_finite_results(system, E, W, D, R) -> None:
    """The states stayed finite and bounded, yet the energy, work or reward may overflow (huge
    masses, lengths or efforts that the load checks let through): refuse rather than report NaN."""
    from ..errors import SimulationError

    for name, a, first in (("energy", E, 0), ("actuator work", W, 1), ("dissipated work", D, 1),
                           ("reward", R, 1)):
        bad = np.flatnonzero(~np.isfinite(a))
        if len(bad):
            at = "of the initial state" if bad[0] + first == 0 else f"at step {bad[0] + first}"
            raise SimulationError(f"{system.path}: the {name} {at} is not a finite number ({a[bad[0]]}) "
                                  "although the state is: the URDF's masses, inertias, lengths or efforts "
                                  "overflow double precision; check their values")


def trajectory_bytes(steps: int, n: int, m: int) -> int:
    """Bytes of the arrays of a trajectory of ``steps`` steps (float64): t, q, v, energy over
    steps + 1 states, action, tau, work, dissipated, reward over the steps."""
    return 8 * ((steps + 1) * (2 * n + 2) + steps * (m + n + 3))


def _human_bytes(b: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if b < 1000 or unit == "PB":
            return f"{b:.3g} {unit}"
        b /= 1000
    return f"{b:.3g} EB"  # not reached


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


def output_path(path: str, suffix: str | None, option: str) -> Path:
    """The file that ``--out``/``--plot`` (or lyapunov's ``--csv``) will really write, checked
    before any computation so that a run never fails at its end.

    NumPy's ``savez`` appends ``.npz`` to a name without it, Matplotlib's ``savefig`` appends
    ``.png`` to a name without a suffix: the same is done here so that the printed path is
    the written one (``suffix=None``: the name is kept as given).  A directory is refused, and
    so is a parent directory that does not exist or is a file: it is not created, as cp or tar
    would not.  Then the file is probed: an existing one is opened for appending (which
    changes nothing), a new one is created and removed again; an error there (read-only file
    system, permissions) is refused with its reason.
    """
    if path.endswith(("/", "\\")) or Path(path).is_dir():
        example = Path(path) / ("traj" + suffix if suffix else "out." + option.lstrip("-"))  # out.csv, out.html
        raise IsADirectoryError(f"{option} {path} is a directory; give a file name, e.g. {example}")
    if suffix == ".npz":
        if not path.endswith(".npz"):
            path += ".npz"
    elif suffix is None:
        pass
    elif Path(path).suffix == "":
        path += suffix
    else:
        fmt = Path(path).suffix[1:].lower()
        import matplotlib
        matplotlib.use("Agg")
        from matplotlib.backend_bases import FigureCanvasBase
        formats = FigureCanvasBase.get_supported_filetypes()
        if fmt not in formats:
            raise ValueError(f"{option} {path}: Matplotlib cannot write '.{fmt}' files "
                             f"(supported: {', '.join('.' + x for x in sorted(formats))})")
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"{option} {path} is a directory; give a file name")
    if p.parent.exists() and not p.parent.is_dir():
        raise NotADirectoryError(f"{option} {path}: {p.parent} is a file, not a directory")
    if not p.parent.is_dir():
        raise FileNotFoundError(f"{option} {path}: the directory {p.parent} does not exist "
                                "(it is not created; make it first)")
    _probe_writable(p, option)
    return p


def _probe_writable(p: Path, option: str) -> None:
    """Refuse a file that cannot be written, without changing an existing one or leaving a new one."""
    import os

    try:
        if p.exists():
            if not p.is_file():
                raise ValueError(f"{option} {p} exists and is not a regular file")
            with open(p, "ab"):  # appending nothing: neither truncated nor touched
                pass
        else:
            os.close(os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            os.unlink(p)
    except OSError as err:
        raise PermissionError(f"{option} {p}: cannot write there ({err.strerror or err})") from None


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
    if np.any(traj["dissipated"]):
        D = np.concatenate([[0.0], np.cumsum(traj["dissipated"])])
        ax[1].plot(t, -D, ":", label="-W_diss(t) (joint friction)")
        ax[1].plot(t, W - D, "-.", label="W(t) - W_diss(t)")
    ax[1].set_ylabel("energy [J]")
    ax[1].set_xlabel("time [s]")
    ax[1].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    from ..physics.system import load_system

    system = load_system(args.urdf, dt=args.dt)
    out = output_path(args.out, ".npz", "--out") if args.out else None
    plot = output_path(args.plot, ".png", "--plot") if args.plot else None
    t0 = time.perf_counter()
    traj = simulate(system, args.steps, args.policy, args.seed, args.q0, args.v0, args.dt, args.integrator,
                    args.coulomb_smoothing)
    wall = time.perf_counter() - t0
    balance = energy_balance(traj)
    scale = energy_scale(traj)
    passive = (args.policy == "zero" or system.n_actuators == 0) and not system.has_friction
    print(system.describe())
    print(f"steps        {args.steps} (dt {traj['dt']} s, {traj['t'][-1]:.2f} s simulated, {args.integrator})")
    print(f"wall time    {wall:.3f} s ({args.steps / wall:,.0f} steps/s incl. energy and reward)")
    print(f"return       {traj['reward'].sum():.3f} (sum of the swing-up task's rewards)")
    if passive:
        print(f"energy drift {abs(traj['energy'][-1] - traj['energy'][0]):.3e} J "
              f"(relative {abs(traj['energy'][-1] - traj['energy'][0]) / scale:.3e}, passive run)")
    elif system.has_friction:
        print(f"dissipated   {traj['dissipated'].sum():.4g} J by joint friction, actuator work "
              f"{traj['work'].sum():.4g} J")
        print(f"energy balance max |E(t) - E(0) - W(t) + W_diss(t)| = {np.abs(balance).max():.3e} J "
              f"(relative {np.abs(balance).max() / scale:.3e})")
    else:
        print(f"energy balance max |E(t) - E(0) - W(t)| = {np.abs(balance).max():.3e} J "
              f"(relative {np.abs(balance).max() / scale:.3e})")
    if out is not None:
        np.savez(out, **traj)
        print(f"trajectory   {out}")
    if plot is not None:
        plot_trajectory(traj, str(plot))
        print(f"plot         {plot}")
    sys.stdout.flush()
    err = energy_error(traj)
    if err > UNRELIABLE_ENERGY:
        what = "energy drift" if passive else "energy balance error"
        print(f"physmbrl simulate: warning: the integration is unreliable at dt = {traj['dt']:g} s: "
              f"the {what} reaches {err:.0%} of the energy scale (threshold {UNRELIABLE_ENERGY:.0%}); "
              + divergence_advice(system, traj["q"][0], traj["dt"], args.integrator, args.coulomb_smoothing),
              file=sys.stderr)
    return 0
