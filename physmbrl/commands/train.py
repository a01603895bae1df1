"""``physmbrl train``: model-based RL (the paper's Algorithm 1) with a DNN or LNN dynamics model.

Writes a run directory (see :mod:`physmbrl.runlog`): config.json, metrics.csv (one row per
learning episode), tb/ (TensorBoard), checkpoint.pt (after every episode, atomically) and
DONE when the budget is spent.  ``--resume DIR`` continues a killed run exactly where its
last checkpoint left it; the resumed run is identical to an uninterrupted one.
"""

from __future__ import annotations

import argparse

# Options that are not written as --name-with-dashes of the config field, or need care.
_SKIP = {"urdf", "model", "episodes", "seed", "dtype", "threads"}


def register(sub) -> None:
    p = sub.add_parser(
        "train", help="train MBRL (DNN or LNN dynamics model) on a URDF system",
        description="Model-based RL of the paper (Algorithm 1): K random episodes, then per episode "
                    "N1 model batches (dynamics + reward, L1), N2 behaviour batches (imagined T-step "
                    "rollouts, lambda-returns, actor-critic) and one environment episode. Defaults are "
                    "the paper's hyperparameters. Metrics: RUN/metrics.csv and RUN/tb (TensorBoard); "
                    "a checkpoint after every episode.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("urdf", nargs="?", default=None,
                   help="URDF file, or the name of a paper system (e.g. pendulum); not needed with --resume")
    p.add_argument("--model", default="lnn", help="dynamics model: lnn (Lagrangian network) or dnn (MLP)")
    p.add_argument("--episodes", type=int, default=None,
                   help="learning episodes after the random ones [500]; with --resume: a new total "
                        "(default there: the run's own)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation, sampling and environment resets")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="run directory (default: runs/<system>_<model>_s<seed>)")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the run in DIR from its last checkpoint (its stored hyperparameters are used; "
                        "only --episodes and --threads may change)")
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"), help="floating-point type")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("hyperparameters (defaults: the paper's)")
    from ..agents.mbrl.config import MBRLConfig  # torch-free: --help stays fast

    for name, default, doc in MBRLConfig.options():
        if name in _SKIP:
            continue
        flag = "--" + name.replace("_", "-")
        if isinstance(default, bool):
            g.add_argument(flag, action="store_true", help=doc)
        elif isinstance(default, tuple):
            g.add_argument(flag, type=int, nargs="+", default=list(default), metavar="N", help=doc)
        else:
            g.add_argument(flag, type=type(default), default=default, help=doc)
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses
    from pathlib import Path

    import torch

    from ..agents.mbrl import MBRLConfig, train
    from ..system import load_system, resolve_urdf
    from ..errors import URDFError

    torch.set_num_threads(max(1, args.threads))
    kw = {}
    for f in dataclasses.fields(MBRLConfig):
        if hasattr(args, f.name):
            v = getattr(args, f.name)
            kw[f.name] = tuple(v) if isinstance(v, list) else v
    if args.resume:
        if not Path(args.resume).is_dir():
            raise FileNotFoundError(f"--resume {args.resume}: no such run directory")
        train(None, args.resume, resume=True, progress=not args.no_progress,
              episodes=args.episodes, threads=args.threads)
        return 0
    if kw.get("episodes") is None:
        kw["episodes"] = MBRLConfig.episodes
    if args.urdf is None:
        raise URDFError("give a URDF file (or a paper system name), or --resume DIR")
    path = resolve_urdf(args.urdf)
    system = load_system(path)  # fails early, with one line, on a missing or bad URDF
    kw["urdf"] = str(path)
    cfg = MBRLConfig(**kw)
    cfg.validate()
    out = args.out or f"runs/{system.name}_{cfg.model}_s{cfg.seed}"
    train(cfg, out, resume=False, progress=not args.no_progress)
    return 0
