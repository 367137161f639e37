"""samples/heap.py: glibc keeps the freed top of its heap once asked, and other C libraries are left alone."""

import ctypes
import platform
import subprocess
import sys

import pytest

from tests.helpers import REPO

sys.path.insert(0, str(REPO / "samples"))
import heap  # noqa: E402

# the heap's size (mallinfo2's arena) after about 50 MB of malloc'd blocks were freed
PROBE = """
import ctypes, sys
sys.path.insert(0, sys.argv[2])
from heap import keep_heap_grown
fields = ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")
class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in fields]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
if sys.argv[1] == "pad":
    assert keep_heap_grown()
blocks = [bytearray(100_000) for _ in range(500)]  # beyond the thread caches, below the mmap threshold
del blocks
print(libc.mallinfo2().arena)
"""


def heap_after_free(mode: str) -> int:
    done = subprocess.run(
        [sys.executable, "-c", PROBE, mode, str(REPO / "samples")], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return int(done.stdout)


@pytest.mark.skipif(
    platform.libc_ver()[0] != "glibc" or not hasattr(ctypes.CDLL(None), "mallinfo2"),
    reason="needs glibc 2.33 or later (mallinfo2)",
)
def test_glibc_keeps_the_freed_heap_once_padded():
    assert heap_after_free("none") < 20 * 2**20  # trimmed back after the frees
    assert heap_after_free("pad") > 45 * 2**20  # kept for the next frame


def test_other_c_libraries_are_left_alone(monkeypatch):
    monkeypatch.setattr(platform, "libc_ver", lambda: ("musl", "1.2"))
    assert heap.keep_heap_grown() is False
    monkeypatch.setattr(platform, "libc_ver", lambda: ("glibc", "2.39"))
    monkeypatch.setattr(platform, "system", lambda: "Darwin")
    assert heap.keep_heap_grown() is False
