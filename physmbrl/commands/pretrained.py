"""``physmbrl pretrained``: the shipped pretrained models, usable as ``pretrained:NAME``."""

from __future__ import annotations

from .argtypes import Formatter


def register(sub) -> None:
    p = sub.add_parser(
        "pretrained", help="list the shipped pretrained models (use them as pretrained:NAME)",
        description="List the pretrained models shipped with physmbrl. Every command that takes a run "
                    "(eval, replay, analyze, lyapunov) accepts pretrained:NAME, e.g. "
                    "`physmbrl eval pretrained:acrobot-mbrl-lnn --episodes 5`.",
        formatter_class=Formatter)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..pretrained import available

    rows = available()
    if not rows:
        print("no pretrained models are installed")
        return 0
    print(f"{'name':<26} {'system':<10} {'method':<9} {'env steps':>10} {'return':>8}  size")
    for r in rows:
        print(f"{r.name:<26} {r.system:<10} {r.method:<9} {r.env_steps:>10} {r.measured_return:>8.1f}  "
              f"{r.size_bytes / 1024:.0f} KiB   (average over {r.measured_episodes} episodes)")
    return 0
