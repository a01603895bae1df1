"""``physmbrl lyapunov``: finite-time maximal Lyapunov exponent of a system under a policy.

Method (details in :mod:`physmbrl.analysis.finite_time`): each episode starts in the task's
initial state and is simulated as the environment does (RK4, actions clipped, zero-order
hold); a tangent vector is carried along by the exact derivative of that closed-loop step,
dPhi/ds + dPhi/da . da/ds (Pinocchio's analytic derivatives, torch autodiff through the
deterministic actor), renormalised every step.  The finite-time MLE of the episode is the
mean log growth per second from the start until the goal is reached: the first step from
which the task's upright term stays >= 0.95 for 0.5 s, or the whole episode if never.
Without ``--checkpoint`` the system is passive (zero action).
"""

from __future__ import annotations

import sys

from .argtypes import Formatter, bounded_int, output_path, positive_int, seed_int


def register(sub) -> None:
    p = sub.add_parser(
        "lyapunov", help="finite-time maximal Lyapunov exponent under a trained policy (or passive)",
        description="Finite-time maximal Lyapunov exponent (MLE) of a URDF system under the deterministic "
                    "policy of a checkpoint (physmbrl train or physmbrl sac), or passive (zero action) without "
                    "one. Each episode starts in the task's initial state; the exponent is averaged from the "
                    "start until the goal is reached (the upright reward term stays >= --upright for "
                    "--hold-time seconds), or over the whole episode if it never is. Prints the MLE of each "
                    "episode and mean +- std, and plots the running estimates. --spectrum K gives the K "
                    "leading exponents (Benettin QR).",
        formatter_class=Formatter)
    p.add_argument("urdf", help="URDF file, or the name of a paper system (e.g. pendulum)")
    p.add_argument("--checkpoint", default=None, metavar="CKPT",
                   help="checkpoint.pt or run directory of a trained policy, or pretrained:NAME; omit for the passive system")
    p.add_argument("--episodes", type=positive_int, default=10, help="episodes (different initial-state noise)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the initial states and initial tangent vectors")
    p.add_argument("--episode-length", type=positive_int, default=None,
                   help="steps per episode (default: the task's, 1000)")
    p.add_argument("--integrator", choices=("rk4", "rk2"), default="rk4",
                   help="the simulator's integration scheme (the tangent map is its exact derivative)")
    p.add_argument("--upright", type=float, default=0.95, help="goal: threshold on the upright reward term")
    p.add_argument("--hold-time", type=float, default=0.5, help="goal: seconds the threshold must hold")
    p.add_argument("--spectrum", type=bounded_int, default=1, metavar="K",
                   help="number of leading exponents (1 = MLE only; 2n = the full spectrum)")
    p.add_argument("--q0", type=float, nargs="+", default=None, metavar="Q",
                   help="start every episode here (joint positions) instead of the task's initial state")
    p.add_argument("--v0", type=float, nargs="+", default=None, metavar="V",
                   help="initial joint velocities with --q0 (default zero)")
    p.add_argument("--plot", default=None, metavar="OUT.png", help="plot the running estimate of each episode")
    p.add_argument("--csv", default=None, metavar="OUT.csv", help="write the per-episode results")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np
    import torch

    from ..analysis.finite_time import GoalRule, finite_time_mle
    from ..physics.system import load_system

    torch.set_num_threads(1)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    if not 0 < args.upright <= 1.0 or args.hold_time < 0:
        raise ValueError("--upright must lie in (0, 1] and --hold-time be non-negative")
    system = load_system(args.urdf)
    if not 1 <= args.spectrum <= 2 * system.n:  # before a checkpoint is loaded
        raise ValueError(f"--spectrum must be between 1 and the state dimension 2n = {2 * system.n} of "
                         f"{system.name}, got {args.spectrum}")
    if args.v0 is not None and args.q0 is None:
        raise ValueError("--v0 needs --q0 (without --q0 every episode starts in the task's initial state)")
    if args.q0 is not None:  # the checks simulate makes, before a checkpoint is loaded
        q0 = system.check_initial(args.q0, "--q0")
        v0 = system.check_initial(args.v0 if args.v0 is not None else np.zeros(system.n), "--v0")
    csv_path = output_path(args.csv, None, "--csv") if args.csv else None  # before the computation
    plot_path = output_path(args.plot, ".png", "--plot") if args.plot else None
    policy, label = None, "passive (zero action)"
    if args.checkpoint:
        from ..analysis.policies import load_policy_for
        from ..pretrained import resolve_run
        loaded = load_policy_for(resolve_run(args.checkpoint), system)
        policy = loaded.policy
        label = f"{loaded.method} policy from {args.checkpoint}"
    if system.n_actuators == 0 and policy is not None:
        raise ValueError(f"{system.name} has no actuator")
    init = None
    if args.q0 is not None:
        init = (np.tile(system.wrap(q0), (args.episodes, 1)), np.tile(v0, (args.episodes, 1)))
    goal = GoalRule(args.upright, args.hold_time)
    res = finite_time_mle(system, policy, episodes=args.episodes, seed=args.seed, k=args.spectrum,
                          integrator=args.integrator, goal=goal, episode_length=args.episode_length,
                          initial_states=init, progress=not args.no_progress)
    print(system.describe())
    print(f"policy       {label}")
    print(f"goal         {goal.describe()} (K = {goal.hold_steps(system.dt)} steps)")
    print(f"{'episode':>7} {'MLE [1/s]':>10} {'reached':>8} {'t* [s]':>7} {'return':>8} {'whole ep.':>10}"
          + (f"  leading {args.spectrum} exponents" if args.spectrum > 1 else ""))
    for e in range(len(res.mle)):
        extra = "  " + " ".join(f"{x:+.4f}" for x in res.exponents[e]) if args.spectrum > 1 else ""
        print(f"{e:>7} {res.mle[e]:>+10.4f} {'yes' if res.reached[e] else 'no':>8} "
              f"{res.goal_step[e] * res.dt:>7.2f} {res.returns[e]:>8.1f} {res.whole_episode[e]:>+10.4f}{extra}")
    print(f"finite-time MLE {res.mean:+.4f} ± {res.std:.4f} 1/s (mean ± std over {len(res.mle)} episodes; "
          f"goal reached in {int(res.reached.sum())}); over whole episodes {np.mean(res.whole_episode):+.4f} ± "
          f"{np.std(res.whole_episode):.4f}")
    if csv_path:
        res.write_csv(csv_path)
        print(f"csv          {csv_path}")
    if plot_path:
        from ..viz.plots import plot_running_mle
        plot_running_mle(res, f"{system.name}: finite-time MLE, {label}", str(plot_path))
        print(f"plot         {plot_path}")
    sys.stdout.flush()
    return 0
