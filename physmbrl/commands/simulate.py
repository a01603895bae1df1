"""``physmbrl simulate``: run the true simulator on a URDF and save the trajectory.

The simulation and the trajectory file's format (``--out``, NumPy ``.npz``) are
:mod:`physmbrl.physics.trajectory`; the energy balance and its check are
:mod:`physmbrl.physics.energy`.

Checks.  ``--steps`` is at most :data:`~physmbrl.physics.trajectory.MAX_STEPS` (refused before
anything is allocated, with the memory the run would need).  ``--q0``/``--v0`` must be finite,
one per joint (:meth:`physmbrl.physics.system.System.check_initial`).  ``--out`` and ``--plot``
are checked before simulating (:func:`physmbrl.commands.argtypes.output_path`): a directory, a
missing parent directory (not created) or a parent that is a file, or a file that cannot be
written is refused; a name without ``.npz`` (``--plot``: without a suffix) gets it appended, as
NumPy (Matplotlib) would, and the summary prints the path actually written.  An existing file
at that path is overwritten, as before.  When the run's own energy check
(:func:`physmbrl.physics.energy.energy_error`: the relative error of the energy balance
``E(t) - E(0) = W_actuators(t) - W_dissipated(t)``, maximum over the run; for a passive,
frictionless run that is the energy drift) exceeds
:data:`~physmbrl.physics.energy.UNRELIABLE_ENERGY`, a one-line warning on stderr says that the
integration is unreliable at this dt (exit code 0).  A state that diverges or becomes
non-finite, or an energy, work or reward that overflows, ends the run with one line naming the
step and the likely cause (:func:`physmbrl.physics.sim.divergence_cause`: a smaller --dt only
where that would help) and exit code 2; nothing is written.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from ..physics.friction import DEFAULT_COULOMB_SMOOTHING
from ..physics.trajectory import MAX_STEPS, POLICIES
from .argtypes import Formatter, output_path, seed_int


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


def run(args) -> int:
    from ..physics.energy import UNRELIABLE_ENERGY, energy_balance, energy_error, energy_scale
    from ..physics.sim import divergence_advice
    from ..physics.system import load_system
    from ..physics.trajectory import simulate
    from ..viz.plots import plot_trajectory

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
