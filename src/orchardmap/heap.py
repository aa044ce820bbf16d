"""Handing the allocator's freed pages back to the system during a long build.

A build's frames make and free many temporaries of 1–6 MB (decoded firings, georeferenced
points, the ray window's flushes). glibc's allocator keeps what is freed inside its heaps for
the next request: on the paper drive 50–70 MB of free heap stay resident while driving.
``malloc_trim(0)`` returns the free pages of every heap (``MADV_DONTNEED``; the chunks stay
the allocator's, and a later use maps zeroed pages again). The build calls it once, when the
frame loop is over: the self-checks' and the terrain's temporaries then come on top of what
is live, not on top of the kept free heap as well (that sum set the peak of a long drive,
and it grew with the map). Calling it between frames does not lower the peak (the frames use
the free heap again within a few seconds) and costs page faults (2.3× as many every 300
frames).

Only glibc on Linux has it: elsewhere (musl, macOS, Windows) :func:`release_free_memory`
does nothing and returns 0.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys

__all__ = ["release_free_memory", "resident_anon_bytes"]


@functools.cache
def _malloc_trim():
    """glibc's ``malloc_trim`` or None (not Linux, or not glibc)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        fn = libc.malloc_trim
    except (OSError, AttributeError):  # musl and others: no malloc_trim
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


def resident_anon_bytes() -> int:
    """The process's resident anonymous memory (``RssAnon``), bytes; 0 where unknown."""
    try:
        with open(f"/proc/{os.getpid()}/status", "rb") as f:
            for line in f:
                if line.startswith(b"RssAnon:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def release_free_memory(*, measure: bool = False) -> int:
    """Hand the allocator's free pages back to the system (glibc's ``malloc_trim(0)``).

    Returns the bytes of resident anonymous memory released when ``measure`` (read from
    ``/proc``, so other threads' allocations meanwhile enter the figure), else 1 when glibc
    released something and 0 when not. A no-op returning 0 where there is no glibc.
    """
    fn = _malloc_trim()
    if fn is None:
        return 0
    if not measure:
        return int(fn(0))
    before = resident_anon_bytes()
    fn(0)
    return max(before - resident_anon_bytes(), 0)
