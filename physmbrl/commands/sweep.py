"""``physmbrl sweep``: a grid of (system, method, seed) runs as Ray tasks; see :mod:`physmbrl.experiments.grid`."""

from __future__ import annotations

from .argtypes import Formatter, bounded_int, positive_int


def register(sub) -> None:
    p = sub.add_parser(
        "sweep", help="run a grid of systems x methods x seeds on Ray (idempotent, resumable)",
        description="Run every (system, method, seed) as one Ray task, on a local Ray instance (default) or "
                    "a cluster (--address). Layout OUT/<system>/<method>/seed<k>/, one run directory each "
                    "(config.json, metrics.csv, tb/, checkpoints, sweep.log). Running the same sweep again "
                    "skips finished runs (DONE), resumes killed ones from their checkpoints and retries failed "
                    "ones; a failing run never stops the others. Ends with a summary table (also OUT/summary.csv); "
                    "exit code 1 if any run failed.",
        formatter_class=Formatter)
    p.add_argument("--systems", required=True,
                   help="comma-separated paper systems or URDF paths, e.g. acrobot,cart3pole")
    p.add_argument("--methods", default="mbrl-lnn,mbrl-dnn,sac",
                   help="comma-separated methods: mbrl-lnn, mbrl-dnn and mbrl-dlnn (physmbrl train --model lnn|dnn|dlnn), "
                        "sac (physmbrl sac)")
    p.add_argument("--seeds", default="0-4", help="seeds: a range 0-4, a list 0,2,5, or both 0-2,7")
    p.add_argument("--episodes", type=positive_int, default=None,
                   help="learning episodes per MBRL run after its 10 random ones (physmbrl train --episodes); "
                        "default: the paper's budget minus 10, 115 to 1990 by system and model (MBRL-DLNN: the MBRL-LNN's; "
                        "a damped system: its undamped one's)")
    p.add_argument("--steps", type=positive_int, default=None,
                   help="environment steps per SAC run, a positive multiple of 1000 (default: the paper's, "
                        "1.25 M or 10 M)")
    p.add_argument("--out", required=True, help="sweep directory")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--address", default=None,
                       help="Ray cluster to join, e.g. ray://head:10001 or auto; OUT must be on a file system "
                            "every node sees, with physmbrl installed on every node")
    where.add_argument("--local", action="store_true",
                       help="start a local Ray instance (the default; ignores RAY_ADDRESS)")
    p.add_argument("--cpus-per-run", type=float, default=1,
                   help="CPUs Ray reserves per run; torch threads are set to match (rounded, at least 1)")
    p.add_argument("--num-cpus", type=positive_int, default=None,
                   help="CPUs of the local Ray instance (default: all of this machine's)")
    p.add_argument("--train-args", default="", metavar="'ARGS'",
                   help="extra options for every `physmbrl train` run, one quoted string")
    p.add_argument("--sac-args", default="", metavar="'ARGS'",
                   help="extra options for every `physmbrl sac` run, e.g. '--eval-episodes 5'")
    p.add_argument("--dry-run", action="store_true",
                   help="print the plan: each run's budget, whether it would be skipped, resumed or started, "
                        "and the command line it would run; then exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    import os
    import shlex
    from pathlib import Path

    from ..experiments import grid as sw
    from ..errors import PhysmbrlError

    if args.cpus_per_run <= 0:
        raise PhysmbrlError("--cpus-per-run must be positive")
    systems = sw.parse_list(args.systems, "systems")
    methods = sw.parse_list(args.methods, "methods")
    seeds = sw.parse_seeds(args.seeds)
    # every method that runs `physmbrl train` (mbrl-lnn, mbrl-dnn, mbrl-dlnn) gets --train-args
    extra = {m: shlex.split(args.train_args) for m in sw.METHODS if m.startswith("mbrl-")}
    extra["sac"] = shlex.split(args.sac_args)
    check_run_args(shlex.split(args.train_args), extra["sac"])
    threads = max(1, int(round(args.cpus_per_run)))
    specs = sw.plan(args.out, systems, methods, seeds, episodes=args.episodes, steps=args.steps,
                    threads=threads, extra=extra)
    if args.dry_run:
        # runs at a time on the local Ray instance (a cluster's capacity is not known here)
        local = args.local or not (args.address or os.environ.get("RAY_ADDRESS"))
        slots = max(1, int((args.num_cpus or os.cpu_count() or 1) // args.cpus_per_run)) if local else None
        for line in sw.describe_plan(specs, runs_at_once=slots):
            print(line)
        return 0
    address = None if args.local else (args.address or os.environ.get("RAY_ADDRESS") or None)
    print(f"sweep: {len(specs)} runs ({len(systems)} systems x {len(methods)} methods x {len(seeds)} seeds) "
          f"on {'Ray at ' + address if address else 'a local Ray instance'}, {args.cpus_per_run:g} CPU per run",
          flush=True)
    rows = sw.run_sweep(specs, args.out, address=address, cpus_per_run=args.cpus_per_run,
                        num_cpus=args.num_cpus, progress=not args.no_progress,
                        config={"systems": systems, "methods": methods, "seeds": seeds,
                                "cpus_per_run": args.cpus_per_run, "address": address})
    print(sw.format_table(rows))
    print(f"summary: {Path(args.out) / 'summary.csv'}")
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        print(f"{len(failed)} run(s) failed; their logs: " + ", ".join(f"{r['path']}/sweep.log" for r in failed))
    return 1 if failed else 0


# The options the sweep sets itself on each run's command line (dest: where they come from).
# Given again in --train-args/--sac-args they would win (argparse keeps the last), so every seed
# of a sweep trained with one seed, or in another directory than the sweep looks in.
OWN_OPTIONS = {
    "train": {"seed": "--seeds", "out": "--out", "resume": "the run directory's state",
              "episodes": "--episodes", "model": "--methods", "threads": "--cpus-per-run"},
    "sac": {"seed": "--seeds", "out": "--out", "resume": "the run directory's state", "steps": "--steps",
            "threads": "--cpus-per-run", "export_policy": None},  # None: not a training option at all
}


def check_run_args(train_args: list[str], sac_args: list[str]) -> None:
    """Parse and validate --train-args and --sac-args as `physmbrl train` and `physmbrl sac`
    would, so that a typo fails the sweep at once, in one line, instead of every run.

    Options the sweep sets itself (:data:`OWN_OPTIONS`) are refused in any form the command's
    own parser accepts (``--seed 9``, ``--seed=9``, an abbreviation such as ``--see 9``): the
    extra options are parsed with that parser into a namespace whose own-option fields hold a
    marker, and a field that lost its marker was given."""
    import argparse

    from ..agents.mbrl.config import MBRLConfig
    from ..errors import PhysmbrlError
    from . import sac, train

    class Parser(argparse.ArgumentParser):
        def error(self, message):
            raise PhysmbrlError(f"{flag}: {message}")

    root = Parser(prog="physmbrl")
    sub = root.add_subparsers()
    train.register(sub)
    sac.register(sub)
    unset = object()
    for flag, command, extra in (("--train-args", "train", train_args), ("--sac-args", "sac", sac_args)):
        if not extra:
            continue
        parser = sub.choices[command]
        own = OWN_OPTIONS[command]
        given = parser.parse_args(["pendulum", *extra], argparse.Namespace(**dict.fromkeys(own, unset)))
        for dest, source in own.items():
            if getattr(given, dest) is not unset:
                option = next(a.option_strings[0] for a in parser._actions if a.dest == dest)
                why = (f"is set by the sweep for each run (from {source})" if source else
                       f"does not train (`physmbrl {command} {option}` is a command of its own)")
                raise PhysmbrlError(f"{flag}: {option} {why}; leave it out of {flag}")
        ns = root.parse_args([command, "pendulum", *extra])
        try:
            if command == "train":
                MBRLConfig(**{**train._given(ns), "urdf": "pendulum"}).validate()
            else:
                sac.sac_config_from_args(ns, sac.DEFAULT_STEPS, 0).validate()
        except ValueError as err:
            raise PhysmbrlError(f"{flag}: {err}") from None
