"""argparse value types and the help formatter the commands share: a wrong value is a
one-line usage error naming its option, before any work starts."""

from __future__ import annotations

import argparse


def _int_at_least(s: str, low: int, what: str, refusal: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}") from None
    if v < low:
        raise argparse.ArgumentTypeError(f"{refusal}, got {v}")
    return v


def positive_int(s: str) -> int:
    """argparse type: an integer >= 1 (0 or a negative is a one-line usage error)."""
    return _int_at_least(s, 1, "a positive integer", "must be at least 1")


def seed_int(s: str) -> int:
    """argparse type: a seed, an integer >= 0 (numpy refuses negative seeds)."""
    return _int_at_least(s, 0, "a non-negative integer", "a seed must be non-negative")


class Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """``(default: ...)`` after an option's help only where there is one to show (not None, not
    a flag's False) and the help does not already say it."""

    def _get_help_string(self, action):
        if (action.default is None or action.default is False or action.default is argparse.SUPPRESS
                or "default" in (action.help or "")):
            return action.help
        return super()._get_help_string(action)
