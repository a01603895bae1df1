"""``physmbrl eval``: average return of a trained MBRL policy (deterministic, tanh(mean))."""

from __future__ import annotations

from .argtypes import Formatter, positive_int, seed_int, threads_int


def register(sub) -> None:
    p = sub.add_parser(
        "eval", help="evaluate the deterministic policy of a `physmbrl train` checkpoint",
        description="Run the deterministic policy (tanh of the actor's mean) of a checkpoint written by "
                    "`physmbrl train` for some episodes on the true system and report the returns.",
        formatter_class=Formatter)
    p.add_argument("checkpoint", help="checkpoint.pt, the run directory holding it, or pretrained:NAME (see `physmbrl pretrained`)")
    p.add_argument("--episodes", type=positive_int, default=10, help="evaluation episodes")
    p.add_argument("--seed", type=seed_int, default=12345, help="seed of the initial-state noise")
    p.add_argument("--threads", type=threads_int, default=1, help="torch intra-op threads")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np
    import torch

    from ..agents.mbrl import evaluate, load_run

    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    torch.set_num_threads(max(1, args.threads))
    from ..pretrained import resolve_run
    run_ = load_run(resolve_run(args.checkpoint))
    returns = evaluate(run_, args.episodes, args.seed)
    c = run_.counters
    print(f"{run_.system.name} mbrl-{run_.config.model}: checkpoint after {c['episode']} learning episodes "
          f"({c['env_steps']} env steps)")
    print("returns      " + " ".join(f"{r:.1f}" for r in returns))
    print(f"average return {np.mean(returns):.2f} ± {np.std(returns):.2f} over {len(returns)} episodes")
    return 0
