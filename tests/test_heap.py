"""orchardmap.heap: the allocator's free pages handed back (glibc), a no-op elsewhere."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from orchardmap import heap


def test_no_glibc_is_a_no_op(monkeypatch):
    monkeypatch.setattr(heap, "_malloc_trim", lambda: None)
    assert heap.release_free_memory() == 0
    assert heap.release_free_memory(measure=True) == 0


@pytest.mark.skipif(not sys.platform.startswith("linux") or heap._malloc_trim() is None,
                    reason="glibc's malloc_trim only")
def test_freed_heap_pages_are_released():
    # 64 KiB blocks come from the heap, not from mmaps of their own; keeping every 16th
    # leaves the freed ones between live blocks, where the heap's top cannot shrink
    blocks = [np.ones(8192) for _ in range(1024)]  # 64 MiB, touched
    keep = blocks[::16]
    del blocks
    before = heap.resident_anon_bytes()
    released = heap.release_free_memory(measure=True)
    assert before > 0
    assert released > 24 * 2**20, released
    assert sum(int(b.sum()) for b in keep) == 64 * 8192  # the live blocks are untouched


def test_one_arena_no_glibc_is_a_no_op(monkeypatch):
    monkeypatch.setattr(heap, "_mallopt", lambda: None)
    assert heap.one_arena() is False


def _arenas() -> int:
    """glibc's arenas in this process (``malloc_info``'s heaps)."""
    import ctypes
    import os
    import tempfile

    libc = ctypes.CDLL("libc.so.6")
    libc.fopen.restype = ctypes.c_void_p
    libc.fopen.argtypes = [ctypes.c_char_p, ctypes.c_char_p]
    libc.fclose.argtypes = [ctypes.c_void_p]
    libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
    fd, path = tempfile.mkstemp()
    os.close(fd)
    try:
        fp = libc.fopen(path.encode(), b"w")
        libc.malloc_info(0, fp)
        libc.fclose(fp)
        with open(path) as f:
            return f.read().count("<heap nr=")
    finally:
        os.unlink(path)


@pytest.mark.skipif(not sys.platform.startswith("linux") or heap._mallopt() is None,
                    reason="glibc's mallopt only")
def test_one_arena_new_threads_take_the_main_heap():
    import threading

    def allocate(out):
        # small blocks: a thread's own arena would take them (not an mmap of their own)
        out.append([np.ones(1000) for _ in range(200)])

    assert heap.one_arena() is True
    before = _arenas()
    kept: list = []
    threads = [threading.Thread(target=allocate, args=(kept,)) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(kept) == 3 and all(float(a.sum()) == 1000 for a in kept[2])
    assert _arenas() == before
