"""samples/heap.py: glibc keeps the freed top of its heap once asked, and other C libraries are left alone."""

import ctypes
import platform
import subprocess
import sys

import pytest

from tests.helpers import REPO

sys.path.insert(0, str(REPO / "samples"))
import heap  # noqa: E402

# the bytes glibc has mapped apart from its heap (mallinfo2's hblkhd) while 25 blocks of 2 MB are held, and
# the heap's size (arena) once they and about 50 MB of 100 kB blocks are freed
PROBE = """
import ctypes, sys
sys.path.insert(0, sys.argv[2])
from heap import keep_heap_grown
fields = ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")
class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in fields]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
if sys.argv[1] == "keep":
    assert keep_heap_grown()
large = [bytearray(2_000_000) for _ in range(25)]  # above glibc's default mmap threshold (128 KiB)
mapped = libc.mallinfo2().hblkhd
del large
small = [bytearray(100_000) for _ in range(500)]  # beyond the thread caches, below the mmap threshold
del small
print(mapped, libc.mallinfo2().arena)
"""


def heap_figures(mode: str) -> tuple[int, int]:
    done = subprocess.run(
        [sys.executable, "-c", PROBE, mode, str(REPO / "samples")], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    mapped, arena = map(int, done.stdout.split())
    return mapped, arena


@pytest.mark.skipif(
    platform.libc_ver()[0] != "glibc" or not hasattr(ctypes.CDLL(None), "mallinfo2"),
    reason="needs glibc 2.33 or later (mallinfo2)",
)
def test_glibc_serves_large_blocks_from_the_heap_and_keeps_it_once_asked():
    mapped, arena = heap_figures("none")
    assert mapped > 45 * 2**20 and arena < 20 * 2**20  # each large block mapped apart; the heap trimmed back
    mapped, arena = heap_figures("keep")
    assert mapped < 5 * 2**20 and arena > 45 * 2**20  # on the heap (what start-up mapped aside), kept


def test_other_c_libraries_are_left_alone(monkeypatch):
    monkeypatch.setattr(platform, "libc_ver", lambda: ("musl", "1.2"))
    assert heap.keep_heap_grown() is False
    monkeypatch.setattr(platform, "libc_ver", lambda: ("glibc", "2.39"))
    monkeypatch.setattr(platform, "system", lambda: "Darwin")
    assert heap.keep_heap_grown() is False
