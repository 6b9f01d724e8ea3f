"""The C allocator's settings for ctbench's processes: freed arrays keep their pages.

glibc serves every allocation above its mmap threshold (at most 32 MB) with a fresh ``mmap`` and
gives it back with ``munmap`` when it is freed, so the next array of that size is zero-filled by
the kernel again, a page fault every 4 KiB. The pipeline allocates and frees arrays of millions
of points at every stage and every SLAM iteration, and on the 2-core machine a fresh page costs
about 17 times what copying into a touched one does (160 MB: 0.26 s against 0.015 s). With
``mmap`` off for the heap and its top trimmed only beyond 2 GB, a freed array's pages are used
again by the next one. The arithmetic does not change, only where the arrays live: the corrected
trajectory is the same to the bit, in 22 % less wall time and 20 % less CPU time on the demo's
correction, for 17 % more peak memory (docs/speed.md).
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_MAX = -4
TRIM_THRESHOLD_BYTES = 2**31 - 1
"""Free memory at the top of the heap beyond this is given back to the system."""
TOP_PAD_BYTES = 64 << 20
"""The heap grows by at least this much at a time (fewer system calls)."""


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None)
    except OSError:
        return None


def keep_freed_memory() -> bool:
    """Set glibc's allocator for this process as the module doc says; True if it was set (False
    on other C libraries and systems, where nothing changes)."""
    mallopt = getattr(_libc(), "mallopt", None)
    if mallopt is None:
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(
        mallopt(_M_MMAP_MAX, 0)
        and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
        and mallopt(_M_TOP_PAD, TOP_PAD_BYTES)
    )


def release_freed_memory() -> bool:
    """Give the pages of every freed block back to the system (glibc's ``malloc_trim(0)``); True
    if it did. Between the stages of one process (``ctbench run``): the next stage's first
    arrays are mapped afresh, but the process's peak memory stays that of its largest stage
    instead of the sum of what the stages held."""
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is None:
        return False
    trim.argtypes = (ctypes.c_size_t,)
    trim.restype = ctypes.c_int
    trim(0)
    return True
