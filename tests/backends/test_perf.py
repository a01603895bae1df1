"""physmbrl.perf.tune_malloc: large blocks come from the heap (no mmap page faults)."""

import subprocess
import sys

import pytest

PROBE = """
import ctypes
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
def mmapped_while_holding_4mib():
    before = libc.mallinfo2().hblks
    p = libc.malloc(4 << 20)
    during = libc.mallinfo2().hblks
    libc.free(p)
    return during - before
print(mmapped_while_holding_4mib())
from physmbrl.perf import tune_malloc
assert tune_malloc() and tune_malloc()
print(mmapped_while_holding_4mib())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_tune_malloc_keeps_large_blocks_off_mmap():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["1", "0"]  # before: one mmapped block for 4 MiB; after tuning: none
