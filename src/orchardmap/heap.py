"""Handing the allocator's freed pages back to the system during a long build.

A build's frames make and free many temporaries of 1–6 MB (decoded firings, georeferenced
points, the ray window's flushes). glibc's allocator keeps what is freed inside its heaps for
the next request: on the paper drive 50–70 MB of free heap stay resident while driving.
``malloc_trim(0)`` returns the free pages of every heap (``MADV_DONTNEED``; the chunks stay
the allocator's, and a later use maps zeroed pages again). The build calls it twice: once
when the drive's NMEA track is read (parsing it frees temporaries in proportion to the drive's
length, which the frames would otherwise work among), and once when the frame loop is over:
the self-checks' and the terrain's temporaries then come on top of what is live, not on top
of the kept free heap as well (that sum set the peak of a long drive, and it grew with the
map). Calling it between frames does not lower the peak (the frames use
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

import numpy as np

__all__ = ["RowBuffer", "one_arena", "release_free_memory", "resident_anon_bytes"]

#: glibc's ``mallopt`` parameter for the most arenas (malloc.h)
_M_ARENA_MAX = -8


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


@functools.cache
def _mallopt():
    """glibc's ``mallopt`` or None (not Linux, or not glibc)."""
    if _malloc_trim() is None:
        return None
    fn = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    fn.argtypes = [ctypes.c_int, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


def one_arena() -> bool:
    """Let the threads started from now on allocate from the main heap (glibc's
    ``mallopt(M_ARENA_MAX, 1)``), not each from an arena of its own.

    A thread's arena keeps its own free memory for its own next requests: the ray walk's
    thread and the frames' thread each held a working set of freed buffers (16–24 MB and
    40–50 MB on the paper drive). In one heap, either thread's freed buffers serve the other.
    Threads already given an arena keep it. Returns True when set; False (nothing done)
    without glibc.
    """
    fn = _mallopt()
    return fn is not None and bool(fn(_M_ARENA_MAX, 1))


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


class RowBuffer:
    """Rows appended in place to one array whose capacity doubles, and thinned in place.

    What a build keeps for long from each frame (the self-checks' sampled points) held as a
    list of per-frame arrays puts hundreds of small blocks among the frames' temporaries,
    each living for hundreds of frames: the heap's freed buffers around them are cut into
    pieces the next frames' buffers do not fit, and the heap grows. One buffer is one block,
    made again only when its capacity doubles.

    Parameters
    ----------
    row_shape : tuple of int
        Shape of a row (``()`` for scalars, ``(3,)`` for points).
    dtype : dtype
        The rows' dtype (appended rows are cast to it).
    """

    def __init__(self, row_shape: tuple[int, ...], dtype, *, capacity: int = 1024) -> None:
        self._buf = np.empty((max(int(capacity), 1), *row_shape), dtype)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, rows: np.ndarray) -> None:
        """Append rows (M, *row_shape)."""
        m = rows.shape[0]
        n = self._n + m
        if n > self._buf.shape[0]:
            grown = np.empty((max(2 * self._buf.shape[0], n), *self._buf.shape[1:]),
                             self._buf.dtype)
            grown[:self._n] = self._buf[:self._n]
            self._buf = grown
        self._buf[self._n:n] = rows
        self._n = n

    def view(self) -> np.ndarray:
        """The rows held (a view: appending or thinning changes it)."""
        return self._buf[:self._n]

    def keep(self, mask: np.ndarray) -> None:
        """Keep the rows where ``mask`` (len(self),) is True, in their order."""
        kept = self._buf[:self._n][mask]
        self._n = kept.shape[0]
        self._buf[:self._n] = kept
