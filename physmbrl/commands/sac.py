"""``physmbrl sac``: the Soft Actor-Critic baseline (stable-baselines3) on a URDF system.

Writes a run directory in the layout of :mod:`physmbrl.runs.directory` (config.json, metrics.csv,
tb/, checkpoint.pt, DONE) plus the training state (tensors), the replay buffer
(.npz) and the weights-only ``policy.pt``; see :mod:`physmbrl.agents.sac` for the protocol and
the checkpoint format. Nothing is unpickled, by ``--resume`` and ``--export-policy`` included.
"""

from __future__ import annotations

import argparse

from .argtypes import Formatter, bounded_int, positive_int, seed_int, threads_int

DEFAULT_STEPS = 1_000_000  # SACConfig.steps; kept here so that --help imports no torch


def _int_list(s: str) -> list[int]:
    try:
        return [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers like 256,256, got {s!r}")


def add_sac_options(p: argparse.ArgumentParser) -> None:
    """The SAC hyperparameters as options (shared with ``physmbrl sweep``)."""
    from ..agents.sac import SACConfig  # light: no torch/SB3 at import

    d = SACConfig()
    g = p.add_argument_group("SAC hyperparameters (defaults: the original SAC paper)")
    g.add_argument("--lr", type=float, default=d.learning_rate, help="Adam learning rate of actor, critics and entropy coefficient")
    g.add_argument("--buffer-size", type=bounded_int, default=d.buffer_size, help="replay buffer capacity (transitions)")
    g.add_argument("--batch-size", type=bounded_int, default=d.batch_size, help="minibatch size")
    g.add_argument("--tau", type=float, default=d.tau, help="target-network Polyak coefficient")
    g.add_argument("--gamma", type=float, default=d.gamma, help="discount factor")
    g.add_argument("--train-freq", type=bounded_int, default=d.train_freq, help="environment steps between updates")
    g.add_argument("--gradient-steps", type=bounded_int, default=d.gradient_steps, help="gradient steps per update")
    g.add_argument("--learning-starts", type=bounded_int, default=d.learning_starts,
                   help="environment steps of uniform random actions before the first update")
    g.add_argument("--ent-coef", default=d.ent_coef,
                   help="entropy coefficient: 'auto' (learned), 'auto_0.1' (learned, initial 0.1) or a number")
    g.add_argument("--target-entropy", default=d.target_entropy, help="'auto' = -dim(action) or a number")
    g.add_argument("--net-arch", type=_int_list, default=d.net_arch, metavar="H1,H2",
                   help="hidden layer sizes of actor and critics")


def sac_config_from_args(args, steps: int, seed: int):
    from ..agents.sac import SACConfig
    from ..devices import resolve_device

    return SACConfig(steps=steps, seed=seed, eval_episodes=args.eval_episodes,
                     checkpoint_every=args.checkpoint_every, threads=args.threads,
                     learning_rate=args.lr, buffer_size=args.buffer_size, batch_size=args.batch_size,
                     tau=args.tau, gamma=args.gamma, train_freq=args.train_freq,
                     gradient_steps=args.gradient_steps, learning_starts=args.learning_starts,
                     ent_coef=str(args.ent_coef), target_entropy=str(args.target_entropy),
                     net_arch=list(args.net_arch), device=resolve_device(args.device or "cpu"))


def register(sub) -> None:
    p = sub.add_parser(
        "sac", help="train the SAC baseline (stable-baselines3) on a URDF system",
        description="Train Soft Actor-Critic (stable-baselines3) on the swing-up task of a URDF system. "
                    "After every episode (1000 steps) the deterministic policy is evaluated on a separate "
                    "environment; metrics.csv and TensorBoard (OUT/tb) get eval_return against env_steps, "
                    "as for `physmbrl train`. Checkpoints hold the training state (networks, optimisers, counters, "
                    "random generators: tensors, read with torch.load(weights_only=True)), the replay buffer "
                    "(.npz, read with allow_pickle=False) and policy.pt, the deterministic actor's weights "
                    "alone, which every analysis command (report, lyapunov) reads. No file is unpickled.",
        formatter_class=Formatter)
    p.add_argument("urdf", nargs="?", default=None,
                   help="URDF file, or the name of a paper system (e.g. pendulum); not needed with --resume "
                        "or --export-policy")
    p.add_argument("--steps", type=positive_int, default=None,
                   help=f"total environment steps, a positive multiple of the episode length (1000); default "
                        f"{DEFAULT_STEPS}, with --resume: the run's own budget (a larger value extends it)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of SB3, the environment and the evaluations")
    p.add_argument("--out", default=None, help="run directory (default: runs/sac_<system>_s<seed>)")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the run in DIR from its last checkpoint (its config.json gives URDF and options), bit "
                        "for bit as if it had not stopped. Runs of an older physmbrl (SB3's pickled model.zip "
                        "and replay_buffer.pkl) are refused, never unpickled: retrain them")
    p.add_argument("--export-policy", default=None, metavar="RUN_DIR",
                   help="write policy.pt (the weights-only deterministic actor that report and lyapunov read) "
                        "for a SAC run made before physmbrl sac wrote it, then exit. It reads only the tensors "
                        "of the checkpoint (of an older run: the policy.pth tensors inside SB3's model.zip, "
                        "with weights_only), never its pickled data")
    p.add_argument("--eval-episodes", type=positive_int, default=1,
                   help="deterministic evaluation episodes after each episode")
    p.add_argument("--checkpoint-every", type=positive_int, default=10,
                   help="episodes between checkpoints (training state + the whole replay buffer: about "
                        "(16 obs_dim + 4 act_dim + 12) bytes x --buffer-size, 64 MB for pendulum at 1e6)")
    p.add_argument("--threads", type=threads_int, default=1, help="torch threads")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None,
                   help="where SB3's networks run: cpu (default), cuda, or auto (cuda when torch sees a GPU); "
                        "may change on --resume")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_sac_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from ..agents.sac import SACRun, existing_run_message
    from ..physics.system import resolve_urdf
    from ..errors import PhysmbrlError
    from ..runs.directory import CHECKPOINT, DONE, RunDir

    if args.export_policy:
        if args.resume or args.urdf:
            raise PhysmbrlError("--export-policy RUN_DIR takes no URDF and no --resume")
        from ..agents.sac import export_policy
        path, written = export_policy(args.export_policy)
        print(f"{'wrote' if written else 'already there:'} {path}")
        return 0
    if args.resume:
        from ..agents.sac import resume_config
        device = None
        if args.device is not None:  # where it runs is not what it is: it may change on resume
            from ..devices import resolve_device
            device = resolve_device(args.device)
        urdf, cfg = resume_config(args.resume, steps=args.steps, device=device)
        out = args.resume
    else:
        if args.urdf is None:
            raise PhysmbrlError("give a URDF (or a system name such as pendulum), or --resume DIR")
        urdf = str(resolve_urdf(args.urdf))
        if not Path(urdf).is_file():
            raise PhysmbrlError(f"no such URDF or paper system: {args.urdf}")
        cfg = sac_config_from_args(args, DEFAULT_STEPS if args.steps is None else args.steps, args.seed)
        out = args.out or f"runs/sac_{Path(urdf).stem}_s{args.seed}"
        if (Path(out) / CHECKPOINT).exists() or (Path(out) / DONE).exists():  # looked at, not created
            raise PhysmbrlError(existing_run_message(out))
    res = SACRun(urdf, out, cfg, resume=bool(args.resume), progress=not args.no_progress).run()
    rows = RunDir(out).read_metrics()
    if rows:
        best = max(rows, key=lambda r: r["eval_return"])
        print(f"run dir      {out}")
        print(f"episodes     {len(rows)} ({rows[-1]['env_steps']} env steps, {rows[-1]['wall_time']:.0f} s)")
        print(f"eval return  last {rows[-1]['eval_return']:.1f}, best {best['eval_return']:.1f} "
              f"at {best['env_steps']} env steps")
    if res["status"] == "done":
        print(f"{out} was already complete (DONE); nothing to do")
    return 0
