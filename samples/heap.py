"""glibc's heap kept grown between the frames of a real-time loop.

SIFT's detection took 26-27 ms a frame in some processes and 11 ms in others, on the same frames: glibc
trimmed the heap after each frame and grew it again in the next, and every regrowth faulted its pages in
anew (1,858 ``brk`` calls in 48 frames; docs/RESULTS.md, Speed). Padding the heap's top keeps those pages
between frames, whatever describes the keypoints. Only the samples do this: a library should not change
its host process's allocator.
"""

from __future__ import annotations

import ctypes
import platform

M_TOP_PAD = -2  # glibc's malloc.h
TOP_PAD_BYTES = 100 * 2**20  # more than a frame's detection and description allocate at once


def keep_heap_grown(pad_bytes: int = TOP_PAD_BYTES) -> bool:
    """Have glibc keep ``pad_bytes`` spare at the top of the heap when it grows or trims it, as the
    ``MALLOC_TOP_PAD_`` environment variable does at start-up. Returns whether it was set: False on other C
    libraries (macOS, Windows, musl), where nothing changes."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    return mallopt is not None and mallopt(M_TOP_PAD, ctypes.c_int(pad_bytes)) == 1
