"""``physmbrl train``: model-based RL (the paper's Algorithm 1) with a DNN, LNN or DLNN dynamics model.

Writes a run directory (see :mod:`physmbrl.runs.directory`): config.json, metrics.csv (one row per
learning episode), tb/ (TensorBoard), checkpoint.pt (after every episode, atomically) and
DONE when the budget is spent.  ``--resume DIR`` continues a killed run exactly where its
last checkpoint left it; the resumed run is identical to an uninterrupted one.
"""

from __future__ import annotations

import argparse

from .argtypes import bounded_int, non_negative_int, positive_float, seed_int, threads_int

# Options that are not written as --name-with-dashes of the config field, or need care.
_SKIP = {"urdf", "model", "episodes", "seed", "dtype", "threads", "dt"}
# What --resume may change; every other option must match the run (or be left out).
_RESUMABLE = {"episodes", "threads", "device"}


def register(sub) -> None:
    p = sub.add_parser(
        "train", help="train MBRL (DNN, LNN or DLNN dynamics model) on a URDF system",
        description="Model-based RL of the paper (Algorithm 1): K random episodes, then per episode "
                    "N1 model batches (dynamics + reward, L1), N2 behaviour batches (imagined T-step "
                    "rollouts, lambda-returns, actor-critic) and one environment episode. Defaults are "
                    "the paper's hyperparameters. Metrics: RUN/metrics.csv and RUN/tb (TensorBoard); "
                    "a checkpoint after every episode. One process at a time may write a run directory.")
    # Options default to SUPPRESS, so that `args` holds exactly the options given: --resume
    # must tell "not given" from "given with the default value".
    S = argparse.SUPPRESS
    p.add_argument("urdf", nargs="?", default=None,
                   help="URDF file, or the name of a paper system (e.g. pendulum); not needed with --resume")
    p.add_argument("--model", default=S, metavar="{lnn,dnn,dlnn}", help="dynamics model: lnn (Lagrangian network), dnn (MLP) or dlnn (Lagrangian network with learned "
                        "joint friction D(q) and Coulomb terms) (default: lnn)")
    p.add_argument("--episodes", type=non_negative_int, default=S,
                   help="learning episodes after the random ones (default: 500); with --resume: a new total "
                        "(default there: the run's own)")
    p.add_argument("--seed", type=seed_int, default=S,
                   help="seed of initialisation, sampling and environment resets (default: 0)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="run directory (default: runs/<system>_<model>_s<seed>)")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the run in DIR from its last checkpoint, with the system and hyperparameters "
                        "it was trained with; only --episodes, --threads and --device may change (other options "
                        "must match the run or be left out)")
    p.add_argument("--dtype", default=S, choices=("float64", "float32"), help="floating-point type (default: float32; float64 is the arithmetic of the paper's code)")
    p.add_argument("--threads", type=threads_int, default=S,
                   help="torch intra-op threads (default: 1; 2 splits each batch over both cores of an otherwise "
                        "idle machine, about 1.6x faster; keep 1 when other work holds a core)")
    p.add_argument("--dt", type=positive_float, default=S, metavar="SECONDS",
                   help="control time step of the environment and of the models (default: the system's, its "
                        "URDF's <physmbrl dt> else 0.01); a smaller one where the simulation diverges. Recorded "
                        "in the run; --resume keeps it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("hyperparameters (defaults: the paper's)")
    from ..agents.mbrl.config import MBRLConfig  # torch-free: --help stays fast

    for name, default, doc in MBRLConfig.options():
        if name in _SKIP:
            continue
        flag = "--" + name.replace("_", "-")
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        doc = f"{doc} (default: {shown})".replace("%", "%%")
        if isinstance(default, bool):
            g.add_argument(flag, action="store_true", default=S, help=doc)
        elif isinstance(default, tuple):
            g.add_argument(flag, type=bounded_int, nargs="+", default=S, metavar="N", help=doc)
        else:  # integers: at most 2**31 - 1 here; their lower bounds are MBRLConfig.validate's
            g.add_argument(flag, type=bounded_int if type(default) is int else type(default), default=S, help=doc)
    p.set_defaults(func=run)


def _given(args) -> dict:
    """The MBRLConfig fields given on the command line, as config values."""
    import dataclasses

    from ..agents.mbrl import MBRLConfig

    names = {f.name for f in dataclasses.fields(MBRLConfig)} - {"urdf"}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in vars(args).items() if k in names}


def _check_resume_options(args, given: dict, ck: dict) -> None:
    """Refuse, in one line, options of --resume that would change what the run is (``ck``: the
    run's checkpoint, as the resume read it)."""
    from pathlib import Path

    from ..physics.system import resolve_urdf
    from ..runs.provenance import has_run_urdf

    from ..agents.mbrl import MBRLConfig

    # a field the run's config lacks (it predates the field) holds its default, as the run does
    stored = {**MBRLConfig().to_dict(), **ck["config"]}
    flag = lambda k: "--" + k.replace("_", "-")  # noqa: E731
    show = lambda v: (" ".join(map(str, v)) if isinstance(v, (list, tuple))  # noqa: E731
                      else "not recorded: the system's default" if v is None else str(v))
    bad = [f"{flag(k)} {show(v)} (the run's: {show(stored.get(k))})" for k, v in given.items()
           if k not in _RESUMABLE and (tuple(stored.get(k)) if isinstance(stored.get(k), list) else stored.get(k)) != v]
    if args.urdf is not None:
        if not has_run_urdf(resolve_urdf(args.urdf), ck):
            bad.insert(0, f"URDF {args.urdf} (the run's: {ck.get('urdf', stored.get('urdf'))}, as it was then)")
    if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
        bad.append(f"--out {args.out} (the run's directory is {args.resume})")
    if bad:
        raise ValueError(f"--resume {args.resume} continues the run as it was configured; these differ from it: "
                         f"{'; '.join(bad)}. Only --episodes, --threads and --device may change; start a new run "
                         f"(another --out) to change the others")


def run(args) -> int:
    from pathlib import Path

    from ..agents.mbrl import MBRLConfig, train
    from ..errors import URDFError
    from ..physics.system import load_system, resolve_urdf

    given = _given(args)  # torch's threads are set by train, from the run's (a resume's is in its checkpoint)
    if args.resume:
        if not Path(args.resume).is_dir():
            raise FileNotFoundError(f"--resume {args.resume}: no such run directory")
        from ..devices import resolve_device
        device = resolve_device(given["device"]) if "device" in given else None  # else the run's own
        # the checkpoint is read once, by train, as the run's writer; the options are checked on it
        train(None, args.resume, resume=True, progress=not args.no_progress,
              episodes=given.get("episodes"), threads=given.get("threads"), device=device,
              resume_check=lambda ck: _check_resume_options(args, given, ck))
        return 0
    if args.urdf is None:
        raise URDFError("give a URDF file (or a paper system name), or --resume DIR")
    path = resolve_urdf(args.urdf)
    cfg = MBRLConfig(**{**given, "urdf": str(path)})
    cfg.validate()
    cfg.check_placement()  # --device cuda without a GPU, --backend native on one: one line, no run yet;
    # the kernel is built when the run starts, after its directory is checked
    # Loaded once (its warnings once), early: a missing or bad URDF is one line before any run exists.
    system = load_system(path, dt=cfg.dt)
    out = args.out or f"runs/{system.name}_{cfg.model}_s{cfg.seed}"
    train(cfg, out, resume=False, progress=not args.no_progress, system=system)
    return 0
