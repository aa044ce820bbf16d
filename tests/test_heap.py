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
