"""argparse value types and the help formatter the commands share: a wrong value is a
one-line usage error naming its option, before any work starts.

Every numeric type has an upper bound as well as a lower one: an integer beyond what numpy,
torch or a C ``int`` take would otherwise fail deep inside them ("Overflow when unpacking long
long") after a run directory was made, without naming the option.
"""

from __future__ import annotations

import argparse
import math

SEED_MAX = 2**32 - 1  # numpy's legacy seeding (SB3's set_random_seed) takes [0, 2**32 - 1]
INT_MAX = 2**31 - 1  # counts and sizes: torch.set_num_threads and tensor shapes take a C int
THREADS_MAX = 1024


def _int_in(s: str, low: int | None, high: int, what: str, refusal: str, too_big: str = "must be at most") -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}") from None
    if low is not None and v < low:
        raise argparse.ArgumentTypeError(f"{refusal}, got {v}")
    if v > high:
        raise argparse.ArgumentTypeError(f"{too_big} {high}, got {v}")
    return v


def positive_int(s: str) -> int:
    """argparse type: an integer in [1, 2**31 - 1] (0 or a negative is a one-line usage error)."""
    return _int_in(s, 1, INT_MAX, "a positive integer", "must be at least 1")


def non_negative_int(s: str) -> int:
    """argparse type: an integer in [0, 2**31 - 1]."""
    return _int_in(s, 0, INT_MAX, "a non-negative integer", "must be non-negative")


def bounded_int(s: str) -> int:
    """argparse type: an integer of at most 2**31 - 1 and no lower bound here, for options whose
    lower bound (and its message) the command's own validation owns."""
    return _int_in(s, -INT_MAX, INT_MAX, "an integer", f"must be at least {-INT_MAX}")


def threads_int(s: str) -> int:
    """argparse type: torch intra-op threads, in [1, 1024]."""
    return _int_in(s, 1, THREADS_MAX, "a positive integer", "must be at least 1")


def seed_int(s: str) -> int:
    """argparse type: a seed, an integer in [0, 2**32 - 1] (numpy refuses negative seeds and
    its legacy seeding, used by SB3, larger ones)."""
    return _int_in(s, 0, SEED_MAX, "a non-negative integer", "a seed must be non-negative",
                   "a seed must be at most")


def positive_float(s: str) -> float:
    """argparse type: a finite number > 0 (a time step: nan, inf, 0 and negatives are refused)."""
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {s!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {s}")
    return v


class Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """``(default: ...)`` after an option's help only where there is one to show (not None, not
    a flag's False) and the help does not already say it."""

    def _get_help_string(self, action):
        if (action.default is None or action.default is False or action.default is argparse.SUPPRESS
                or "default" in (action.help or "")):
            return action.help
        return super()._get_help_string(action)
