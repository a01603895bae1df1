"""Tiny MBRL runs for tests: seconds, not hours.  One base, varied per test file.

``tiny(**over)`` is an ``MBRLConfig``'s keyword arguments; ``tiny_cli(config, **flags)`` the same
run as ``physmbrl train`` options (tuples become several values), with ``flags`` such as
``model="dnn", episodes=1`` before them and ``--no-progress`` at the end.
"""

from __future__ import annotations

BASE = dict(random_episodes=1, model_batches=2, behaviour_batches=1, episode_length=30, horizon=4,
            heldout_every=5, heldout_size=20, eval_episodes=1, actor_hidden=(8, 8), critic_hidden=(8, 8),
            model_hidden=(8, 8), reward_hidden=(8, 8))
PAPER_SHAPED = dict(actor_hidden=(32, 32), critic_hidden=(32, 32), model_hidden=(16, 16), reward_hidden=(16, 16))


def tiny(**over) -> dict:
    return {**BASE, **over}


def tiny_cli(config: dict, skip: tuple[str, ...] = ("eval_episodes", "dtype"), **flags) -> list[str]:
    out: list[str] = []
    for key, value in {**flags, **{k: v for k, v in config.items() if k not in skip}}.items():
        out += [f"--{key.replace('_', '-')}", *map(str, value if isinstance(value, tuple) else (value,))]
    return out + ["--no-progress"]
