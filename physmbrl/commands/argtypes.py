"""argparse value types, the output-file check and the help formatter the commands share: a
wrong value is a one-line usage error naming its option, before any work starts.

Every numeric type has an upper bound as well as a lower one: an integer beyond what numpy,
torch or a C ``int`` take would otherwise fail deep inside them ("Overflow when unpacking long
long") after a run directory was made, without naming the option.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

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


def output_path(path: str, suffix: str | None, option: str) -> Path:
    """The file that ``--out``/``--plot`` (or lyapunov's ``--csv``) will really write, checked
    before any computation so that a run never fails at its end.

    NumPy's ``savez`` appends ``.npz`` to a name without it, Matplotlib's ``savefig`` appends
    ``.png`` to a name without a suffix: the same is done here so that the printed path is
    the written one (``suffix=None``: the name is kept as given).  A directory is refused, and
    so is a parent directory that does not exist or is a file: it is not created, as cp or tar
    would not.  Then the file is probed: an existing one is opened for appending (which
    changes nothing), a new one is created and removed again; an error there (read-only file
    system, permissions) is refused with its reason.
    """
    if path.endswith(("/", "\\")) or Path(path).is_dir():
        example = Path(path) / ("traj" + suffix if suffix else "out." + option.lstrip("-"))  # out.csv, out.html
        raise IsADirectoryError(f"{option} {path} is a directory; give a file name, e.g. {example}")
    if suffix == ".npz":
        if not path.endswith(".npz"):
            path += ".npz"
    elif suffix is None:
        pass
    elif Path(path).suffix == "":
        path += suffix
    else:
        fmt = Path(path).suffix[1:].lower()
        import matplotlib
        matplotlib.use("Agg")
        from matplotlib.backend_bases import FigureCanvasBase
        formats = FigureCanvasBase.get_supported_filetypes()
        if fmt not in formats:
            raise ValueError(f"{option} {path}: Matplotlib cannot write '.{fmt}' files "
                             f"(supported: {', '.join('.' + x for x in sorted(formats))})")
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"{option} {path} is a directory; give a file name")
    if p.parent.exists() and not p.parent.is_dir():
        raise NotADirectoryError(f"{option} {path}: {p.parent} is a file, not a directory")
    if not p.parent.is_dir():
        raise FileNotFoundError(f"{option} {path}: the directory {p.parent} does not exist "
                                "(it is not created; make it first)")
    _probe_writable(p, option)
    return p


def _probe_writable(p: Path, option: str) -> None:
    """Refuse a file that cannot be written, without changing an existing one or leaving a new one."""
    import os

    try:
        if p.exists():
            if not p.is_file():
                raise ValueError(f"{option} {p} exists and is not a regular file")
            with open(p, "ab"):  # appending nothing: neither truncated nor touched
                pass
        else:
            os.close(os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            os.unlink(p)
    except OSError as err:
        raise PermissionError(f"{option} {p}: cannot write there ({err.strerror or err})") from None
