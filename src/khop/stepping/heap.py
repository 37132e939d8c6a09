"""Freed memory handed back to the operating system between a run's phases.

glibc keeps freed blocks of its heap for reuse, and serves arrays up to its
mmap threshold (which grows to 32 MiB as large blocks are freed) from that
heap.  After a set-up or a run has freed gigabytes of such arrays, the
process still holds them: its resident set stays at the phase's peak while
the next phase (the output's per-agent work, another process on the same
machine) needs the room.  ``malloc_trim(0)`` returns the free pages; it
costs milliseconds.  Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_free_memory"]


@functools.cache
def _trim():
    name = ctypes.util.find_library("c")
    try:
        function = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc: nothing to hand back this way
        return None
    if function is not None:
        function.argtypes, function.restype = [ctypes.c_size_t], ctypes.c_int
    return function


def release_free_memory() -> None:
    """Hand the heap's free pages back to the system (glibc's ``malloc_trim``), if it can."""
    trim = _trim()
    if trim is not None:
        trim(0)
