"""``physmbrl replay``: watch a trajectory, and a learned model's imagination beside it, in meshcat.

Sources:

- ``TRAJ.npz`` from ``physmbrl simulate``: the robot replays the trajectory.  With
  ``--run RUN_DIR`` ghosts show that run's learned model imagining from the trajectory's
  states under the trajectory's actions.
- ``RUN_DIR`` (or its ``checkpoint.pt``) of ``physmbrl train``: the true rollout is one
  episode of the run's deterministic policy in the true simulator (``--seed``), or with
  ``--episode K`` the K-th contiguous stretch of transitions in the run's replay buffer (what
  the agent experienced; held-out transitions split episodes into stretches).  Ghosts show
  the run's learned dynamics imagining from the true states with the same actions.

Ghost ``j`` of ``N`` restarts from the true state every ``--horizon`` steps (staggered by
``j * horizon / N`` steps), so the distance between a ghost and the solid robot is the
model's open-loop error after at most ``horizon`` steps (see :mod:`physmbrl.viz.ghosts`).

The sources are read by :func:`physmbrl.physics.trajectory.load_trajectory` and
:mod:`physmbrl.analysis.episodes` (policy rollout, replay-buffer stretch); the ghosts are
:func:`physmbrl.viz.ghosts.imagine_ghosts`; this module parses, checks options and prints.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from .argtypes import Formatter, bounded_int, output_path, seed_int

DEFAULT_HORIZON = 16  # the paper's imagination horizon T
DEFAULT_RUN_GHOSTS = 3


def register(sub) -> None:
    p = sub.add_parser(
        "replay", help="animate a trajectory or a trained run in meshcat (live, or one HTML file)",
        description="Animate a trajectory (.npz from `physmbrl simulate`) or a trained run in meshcat: "
                    "the true robot in its URDF colours and, for a run, translucent violet ghosts "
                    "imagining the same motion with the learned dynamics model. Without --html a "
                    "meshcat server is started on 127.0.0.1 (only) and its URL printed.",
        formatter_class=Formatter)
    p.add_argument("source", metavar="TRAJ.npz|RUN_DIR",
                   help="a trajectory file from `physmbrl simulate`, a run directory (or its checkpoint.pt), or pretrained:NAME")
    p.add_argument("--html", default=None, metavar="OUT.html",
                   help="write one self-contained HTML file (opens without a server or network) instead of serving; "
                        "it shows time, step, reward and return as the animation plays, and a legend")
    p.add_argument("--ghosts", type=bounded_int, default=None, metavar="N",
                   help=f"number of ghost robots showing imagined rollouts; default {DEFAULT_RUN_GHOSTS} "
                        "when a learned model is available, else 0")
    p.add_argument("--horizon", type=bounded_int, default=DEFAULT_HORIZON, metavar="T",
                   help="imagination horizon in steps: each ghost restarts from the true state every T steps")
    p.add_argument("--run", default=None, metavar="RUN_DIR",
                   help="with a TRAJ.npz source: imagine with this run's learned dynamics model")
    p.add_argument("--episode", type=bounded_int, default=None, metavar="K",
                   help="with a run: show the K-th contiguous stretch of its replay buffer (0 = first, "
                        "-1 = last) instead of a fresh rollout of its deterministic policy")
    p.add_argument("--seed", type=seed_int, default=0,
                   help="with a run: seed of the initial state of the policy rollout")
    p.add_argument("--steps", type=bounded_int, default=None, metavar="N",
                   help="show only the first N steps (default: all)")
    p.add_argument("--urdf", default=None,
                   help="URDF to use instead of the one recorded in the trajectory file")
    p.add_argument("--plot", default=None, metavar="ERR.png",
                   help="save state and energy error against imagination step as a PNG (needs ghosts)")
    p.add_argument("--open", action="store_true",
                   help="open the page in the default web browser")
    p.add_argument("--serve-seconds", type=float, default=None, metavar="S",
                   help="live mode: keep the server up for S seconds, then exit (default: until Ctrl-C)")
    p.set_defaults(func=run)


def _load_run(path):
    try:
        from ..agents.mbrl import load_run
    except ImportError as err:
        from ..errors import PhysmbrlError
        raise PhysmbrlError(f"cannot load a run: physmbrl.agents.mbrl is unavailable ({err})") from None
    return load_run(path)


def _is_run(path: Path) -> bool:
    return path.is_dir() or path.suffix == ".pt"


# -- command -------------------------------------------------------------------------------
def run(args) -> int:
    from ..analysis.episodes import policy_rollout, replay_stretch
    from ..errors import PhysmbrlError
    from ..physics.trajectory import load_trajectory
    from ..pretrained import resolve_run
    from ..tasks import SwingUpTask
    from ..viz import imagine_ghosts, replay_scene, rollout_errors, start_server

    args.source, args.run = resolve_run(args.source), args.run and resolve_run(args.run)
    src = Path(args.source)
    if not src.exists():
        raise PhysmbrlError(f"{src}: no such trajectory file or run directory")
    if args.horizon < 1:
        raise PhysmbrlError(f"--horizon must be at least 1, got {args.horizon}")
    if args.ghosts is not None and args.ghosts < 0:
        raise PhysmbrlError(f"--ghosts must be non-negative, got {args.ghosts}")
    if args.html:  # the outputs are checked before anything is computed
        args.html = str(output_path(args.html, None, "--html"))
    if args.plot:
        args.plot = str(output_path(args.plot, ".png", "--plot"))
    model_run = None
    if _is_run(src):
        if args.run:
            raise PhysmbrlError("--run is for a TRAJ.npz source; the source is already a run")
        model_run = _load_run(src)
        if args.episode is None:
            traj = policy_rollout(model_run, args.steps, args.seed)
        else:
            traj = replay_stretch(model_run, args.episode)
        traj["label"] = f"{src}: {traj['label']}"
    else:
        traj = load_trajectory(src, args.urdf)
        if args.run:
            model_run = _load_run(args.run)
            if model_run.system.n != traj["system"].n:
                raise PhysmbrlError(f"--run {args.run} is for {model_run.system.name} ({model_run.system.n} joints), "
                                    f"the trajectory for {traj['system'].name} ({traj['system'].n})")
    system = traj["system"]
    q, v, act = traj["q"], traj["v"], traj["action"]
    if args.steps is not None:
        if args.steps < 1:
            raise PhysmbrlError(f"--steps must be at least 1, got {args.steps}")
        q, v, act = q[:args.steps + 1], v[:args.steps + 1], act[:args.steps]
    n_ghosts = args.ghosts if args.ghosts is not None else (DEFAULT_RUN_GHOSTS if model_run else 0)
    if n_ghosts and model_run is None:
        raise PhysmbrlError("--ghosts needs a learned model: give a run directory as the source, or --run RUN_DIR")
    if args.plot and not n_ghosts:
        raise PhysmbrlError("--plot needs ghosts (a learned model and --ghosts >= 1)")
    ghosts = []
    if n_ghosts:
        task = model_run.task if model_run is not None and hasattr(model_run, "task") else SwingUpTask(system)
        ghosts = imagine_ghosts(model_run.dynamics, task, q, v, act, n_ghosts, args.horizon)
    # the reward of the state reached at each step (the run's task, else the default swing-up)
    reward_task = model_run.task if model_run is not None and hasattr(model_run, "task") else SwingUpTask(system)
    rewards = np.asarray(reward_task.reward(q[1:], v[1:]), float).reshape(-1)
    caption = f"{system.name}: {traj['label']}"
    if n_ghosts:
        caption += f" | violet: learned model, restarted every {args.horizon} steps"
    print(system.describe())
    print(f"trajectory   {len(act)} steps, dt {traj['dt']} s ({traj['label']})")
    if ghosts:
        err = rollout_errors(system, q, v, ghosts)
        print(f"imagination  {n_ghosts} ghost(s), horizon {args.horizon}: mean state error at the horizon "
              f"{err['state_error'][-1]:.4g}, energy error {err['energy_error'][-1]:.4g} J")
        if args.plot:
            from ..viz.plots import plot_rollout_errors
            plot_rollout_errors(err, args.plot, title=f"{system.name}: imagined vs true", dt=traj["dt"])
            print(f"plot         {args.plot}")
    if args.html:
        scene, info = replay_scene(system, q, traj["dt"], ghosts, n_ghosts, caption=caption, rewards=rewards)
        scene.save_html(args.html)
        print(f"animation    {info['frames']} frames at {info['fps']:.0f} fps ({info['duration']:.1f} s)")
        print(f"html         {args.html} ({Path(args.html).stat().st_size / 1e6:.1f} MB, self-contained)")
        if args.open:
            import webbrowser
            webbrowser.open(Path(args.html).resolve().as_uri())
        sys.stdout.flush()
        return 0
    server = start_server()
    try:
        vis = server.visualizer()
        _, info = replay_scene(system, q, traj["dt"], ghosts, n_ghosts, visualizer=vis, caption=caption,
                               rewards=rewards)
        print(f"animation    {info['frames']} frames at {info['fps']:.0f} fps ({info['duration']:.1f} s)")
        print(f"meshcat      {server.web_url} (listening on 127.0.0.1 only; Ctrl-C to stop)")
        sys.stdout.flush()
        if args.open:
            import webbrowser
            webbrowser.open(server.web_url)
        deadline = None if args.serve_seconds is None else time.monotonic() + args.serve_seconds
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        server.close()
    return 0
