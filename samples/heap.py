"""glibc's heap kept grown between the frames of a real-time loop.

SIFT's detection took 26-27 ms a frame in some processes and 11 ms in others, on the same frames: glibc
trimmed the heap after each frame and grew it again in the next, and every regrowth faulted its pages in
anew (1,858 ``brk`` calls in 48 frames; docs/RESULTS.md, Speed). Blocks above glibc's mmap threshold
(128 KiB once any of these options is set) are mapped and unmapped on every call, as a frame's pyramid
images and patch arrays are. Raising the threshold and the trim threshold and padding the heap's top keeps
those pages between frames, whatever describes the keypoints. Only the samples do this: a library should
not change its host process's allocator.
"""

from __future__ import annotations

import ctypes
import platform

# glibc's malloc.h
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
# a frame's detection and description allocate less at once; measured on track.py's frames (docs/RESULTS.md,
# Speed): SIFT's detection in a fast-network process 11.9 ms a frame with all three, 13.0-14.1 ms with the
# pad alone, 15.2-27.9 ms with none
SETTINGS = {M_TOP_PAD: 100 * 2**20, M_MMAP_THRESHOLD: 32 * 2**20, M_TRIM_THRESHOLD: 256 * 2**20}


def keep_heap_grown() -> bool:
    """Have glibc serve blocks of up to 32 MiB from the heap and keep up to 256 MiB of it free rather than
    give it back, as the ``MALLOC_TOP_PAD_``, ``MALLOC_MMAP_THRESHOLD_`` and ``MALLOC_TRIM_THRESHOLD_``
    environment variables would at start-up. Returns whether every setting took: False on other C libraries
    (macOS, Windows, musl), where nothing changes."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is None:
        return False
    return all([mallopt(option, ctypes.c_int(value)) == 1 for option, value in SETTINGS.items()])
