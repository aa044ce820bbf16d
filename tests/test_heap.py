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


def test_row_buffer_appends_and_thins_in_one_array():
    """Rows appended and thinned hold what a list of per-frame arrays held, in order, in
    one array made again only when its capacity doubles."""
    rng = np.random.default_rng(4)
    buf = heap.RowBuffer((3,), np.float32, capacity=16)
    ref = np.zeros((0, 3), np.float32)
    arrays, total = {id(buf._buf)}, 0
    for step in range(300):
        rows = rng.normal(size=(int(rng.integers(0, 200)), 3))
        buf.append(rows)
        total += rows.shape[0]
        ref = np.concatenate([ref, rows.astype(np.float32)])
        arrays.add(id(buf._buf))
        if step % 40 == 39:
            mask = rng.random(len(buf)) < 0.3
            buf.keep(mask)
            ref = ref[mask]
        assert len(buf) == ref.shape[0]
    np.testing.assert_array_equal(buf.view(), ref)
    assert buf.view().dtype == np.float32
    assert len(arrays) <= int(np.log2(total / 16)) + 2, len(arrays)
    scalars = heap.RowBuffer((), np.float64)
    scalars.append(np.arange(5.0))
    scalars.keep(np.array([True, False, True, False, True]))
    assert scalars.view().tolist() == [0.0, 2.0, 4.0]


def test_tile_sampler_keeps_what_per_frame_lists_kept():
    """The self-checks' sampler in one buffer keeps the points, hashes and threshold the
    earlier per-frame lists kept (the same sample, to the bit)."""
    from orchardmap.build import TILE_SAMPLER_SLACK, TileSampler

    k = 3000
    s = TileSampler(k, tile_m=0.5)
    rng = np.random.default_rng(8)
    pts, hs, thr = [], [], 1.0
    for f in range(120):
        xyz = rng.uniform(0, 1, (int(rng.integers(50, 900)), 3)) * [20, 4, 3] + [0.3 * f, 0, 0]
        s.add(xyz)
        # the earlier sampler: each frame's kept points appended to lists, concatenated at
        # a shrink
        h = s._hash(xyz[:, :2])
        sel = h < thr
        pts.append(xyz[sel].astype(np.float32))
        hs.append(h[sel])
        if sum(a.size for a in hs) > int(TILE_SAMPLER_SLACK * k):
            hh, pp = np.concatenate(hs), np.concatenate(pts)
            u, cnt = np.unique(hh, return_counts=True)
            j = int(np.searchsorted(np.cumsum(cnt), k, side="right"))
            thr = float(u[j]) if j < u.size else thr
            keep = hh < thr
            pts, hs = [pp[keep]], [hh[keep]]
        assert s.threshold == thr
    got_p, got_h, got_t = s.sample()
    hh, pp = np.concatenate(hs), np.concatenate(pts)
    u, cnt = np.unique(hh, return_counts=True)
    j = int(np.searchsorted(np.cumsum(cnt), k, side="right"))
    thr = float(u[j]) if j < u.size else thr
    keep = hh < thr
    assert got_t == thr < 1.0
    np.testing.assert_array_equal(got_h, hh[keep])
    np.testing.assert_array_equal(got_p, pp[keep])
