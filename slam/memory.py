"""Giving freed memory back to the operating system.

numpy arrays of a few hundred kilobytes (a keyframe's RootSIFT, its ASIFT features) come from
glibc's heap once a larger block has been freed (glibc then raises its mmap threshold), and
freeing them leaves holes that the process keeps: its resident set does not shrink, and the
large blocks allocated later (Open3D's fusion grid and mesh-extraction buffers, mapped apart)
cannot reuse them. :func:`return_freed_memory` asks glibc to hand those free pages back
(``malloc_trim``), so that what a run releases before fusion lowers its peak.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's malloc_trim, or None where the C library has none (musl, macOS, Windows)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        trim = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


def return_freed_memory() -> bool:
    """Collect garbage, then return the heap's free pages to the OS. Returns whether the C
    library could be asked (False, and nothing else done, where it has no malloc_trim)."""
    gc.collect()
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
