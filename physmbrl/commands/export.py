"""``physmbrl export``: a weights-only pretrained artifact of a trained run; see :mod:`physmbrl.pretrained`."""

from __future__ import annotations

from .argtypes import Formatter, bounded_int, seed_int


def register(sub) -> None:
    p = sub.add_parser(
        "export", help="write a small weights-only artifact of a trained MBRL run (pretrained:NAME)",
        description="Write a pretrained artifact of a `physmbrl train` run: its networks (dynamics, reward, "
                    "actor, critic), config, URDF and the URDF's sha256, metrics.csv and the average return "
                    "measured now with the deterministic policy. No replay buffer, no optimiser state; read "
                    "with torch.load(weights_only=True). Put it in physmbrl/pretrained/ to ship it, or give "
                    "its path anywhere a run is taken as pretrained:NAME once it is installed there.",
        formatter_class=Formatter)
    p.add_argument("run", metavar="RUN_DIR", help="run directory of `physmbrl train`")
    p.add_argument("--name", default=None, help="artifact name (default: the --out file's stem)")
    p.add_argument("--out", required=True, help="artifact file to write (NAME.pt)")
    p.add_argument("--episodes", type=bounded_int, default=10, help="evaluation episodes for the recorded return")
    p.add_argument("--seed", type=seed_int, default=12345, help="seed of those episodes (eval's default)")
    p.set_defaults(func=run)


def run(args) -> int:
    import torch

    from ..pretrained import export

    torch.set_num_threads(1)
    art = export(args.run, args.out, name=args.name, episodes=args.episodes, seed=args.seed)
    m, c = art["measured"], art["counters"]
    print(f"{args.out}: {art['name']} ({art['system']} {art['method']}, {c['env_steps']} env steps), "
          f"average return {m['mean']:.1f} over {m['episodes']} episodes")
    return 0
