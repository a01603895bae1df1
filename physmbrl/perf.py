"""Process-level performance settings for CPU training.

glibc's malloc serves the (1024, 256) float64 activations of a behaviour batch (2 MiB) with
fresh ``mmap`` pages and returns them on free, so every such tensor pays page faults again,
a large share of a behaviour batch (docs/results.md).  Keeping large blocks on the heap
(high mmap and trim thresholds) removes that cost; the math is unchanged.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_done = False


def tune_malloc() -> bool:
    """Keep freed large blocks for reuse (glibc only; a no-op elsewhere).  Idempotent."""
    global _done
    if _done or not sys.platform.startswith("linux"):
        return _done
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = (libc.mallopt(_M_MMAP_THRESHOLD, 1 << 25) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30) == 1
              and libc.mallopt(_M_TOP_PAD, 1 << 26) == 1)
    except (OSError, AttributeError):  # not glibc (e.g. musl)
        ok = False
    _done = ok
    return ok
