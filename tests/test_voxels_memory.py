"""The map accumulators' memory: sums in sorted blocks (orchardmap.sparse_sums) give the sums
the earlier concatenate-and-sort merge gave, with temporaries bounded by a block."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from orchardmap.rays import RaySums
from orchardmap.sparse_sums import SparseSums

DTYPES = (np.uint32, np.uint32, np.float64, np.float64)


def _sorted_merge(runs):
    """The earlier RaySums merge: every run concatenated, stable-sorted, summed per key with
    reduceat (int64 for the counts, float64 for the paths)."""
    keys = np.concatenate([r[0] for r in runs])
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    out = []
    for c in range(4):
        col = np.concatenate([r[1][c] for r in runs])[order]
        s = np.add.reduceat(col.astype(np.float64 if c >= 2 else np.int64), starts)
        out.append(s.astype(np.uint32) if c < 2 else s)
    return ks[starts], out


def test_sparse_sums_equal_sorted_merge_through_splits_and_settles():
    rng = np.random.default_rng(7)
    s = SparseSums(DTYPES, block=50, young=20)
    runs = []
    for _ in range(400):
        # a moving window of keys, as the ray window's flushes are, and a few far ones
        lo = int(rng.integers(0, 3000))
        k = np.unique(np.r_[rng.integers(lo, lo + 200, 60), rng.integers(0, 10_000, 3)])
        v = [rng.integers(0, 50, k.size), rng.integers(0, 90, k.size),
             rng.integers(0, 1 << 20, k.size) / 1024.0, rng.integers(0, 1 << 20, k.size) / 4096.0]
        runs.append((k, v))
        s.add(k, v)
        if len(runs) == 150:  # a read in between leaves the sums as they were
            mid_k, mid_v = s.arrays()
            ref_k, ref_v = _sorted_merge(runs)
            np.testing.assert_array_equal(mid_k, ref_k)
            for a, b in zip(mid_v, ref_v, strict=True):
                np.testing.assert_array_equal(a, b)
    assert s.stats["settles"] > 10 and s.stats["splits"] > 10
    keys, vals = s.arrays()
    ref_k, ref_v = _sorted_merge(runs)
    assert len(s) == ref_k.size
    np.testing.assert_array_equal(keys, ref_k)
    for a, b in zip(vals, ref_v, strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)


def test_ray_sums_flushed_runs_equal_the_earlier_merge(monkeypatch):
    """A drive's worth of ray windows flushed into the blocks: the same sums, to the bit, as
    the earlier merge of the same flushes (rays from a moving origin through a crown)."""
    runs = []
    add = SparseSums.add

    def keep(self, keys, vals):
        runs.append((keys.copy(), [np.asarray(v).copy() for v in vals]))
        return add(self, keys, vals)

    monkeypatch.setattr(SparseSums, "add", keep)
    rng = np.random.default_rng(3)
    r = RaySums(0.25, below_m=2.0, above_m=3.0, reach_m=4.0, window_m=0.5)
    r._sums = SparseSums(DTYPES, block=4096, young=1024)
    for step in range(60):
        x0 = 0.3 * step
        org = np.array([[x0, 0.0, 1.5]]).repeat(2000, axis=0) + rng.normal(0, 0.02, (2000, 3))
        d = rng.normal(0, 1, (2000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        end = org + d * rng.uniform(0.5, 4.5, (2000, 1))
        r.add(org, end, rng.random(2000) < 0.6)
    keys, vals = r.sparse()
    assert r.stats["flushes"] > 20 and len(runs) > 20
    assert r._sums.stats["settles"] > 3
    ref_k, ref_v = _sorted_merge(runs)
    np.testing.assert_array_equal(keys, ref_k)
    for a, b in zip(vals, ref_v, strict=True):
        np.testing.assert_array_equal(a, b)


def test_sparse_sums_temporaries_bounded_by_a_block():
    """Adding runs to a large table allocates a few blocks' worth at most, never the table
    (the earlier merge made copies of the whole table and of every run waiting for it)."""
    n = 400_000
    s = SparseSums(DTYPES, block=1 << 14, young=1 << 12)
    keys = np.arange(n, dtype=np.int64) * 4
    rng = np.random.default_rng(0)
    # traced from the start: the blocks' memory freed later is memory the trace saw made
    tracemalloc.start()
    try:
        for part in np.array_split(keys, 20):
            m = part.size
            s.add(part, [np.ones(m, np.uint32), np.ones(m, np.uint32), np.ones(m), np.ones(m)])
        table_bytes = s.nbytes
        base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        added = 0
        for _ in range(40):
            lo = int(rng.integers(0, 4 * n - 40_000))
            k = np.unique(rng.integers(lo, lo + 40_000, 3000))
            s.add(k, [np.ones(k.size), np.ones(k.size), np.ones(k.size), np.ones(k.size)])
            added += k.size
        now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert s.stats["settles"] >= 5
    # what is still held grew by the new keys' rows (and first-call imports), not more
    assert now - base < (s.nbytes - table_bytes) + (1 << 21)
    temporaries = peak - now
    per_key = 8 + 4 + 4 + 8 + 8
    # a block of up to twice its size rebuilt (old and new rows) and the run's own arrays
    assert temporaries < 5 * (1 << 14) * per_key, (temporaries, table_bytes)
    assert temporaries < table_bytes / 5
    ks, (h, _, pm, _) = s.arrays()
    assert ks.size == len(s) and np.all(np.diff(ks) > 0)
    assert int(h.sum()) == n + added and float(pm.sum()) == n + added
    assert np.isin(keys, ks).all()


@pytest.mark.parametrize("n_runs", [0, 1])
def test_sparse_sums_empty_and_one_run(n_runs):
    s = SparseSums(DTYPES)
    if n_runs:
        s.add(np.array([5, 9], np.int64), [[1, 2], [3, 4], [0.5, 0.25], [0.0, 1.0]])
    keys, vals = s.arrays()
    assert keys.dtype == np.int64 and [v.dtype for v in vals] == [np.dtype(d) for d in DTYPES]
    assert keys.tolist() == ([5, 9] if n_runs else [])
    if n_runs:
        assert vals[1].tolist() == [3, 4] and vals[2].tolist() == [0.5, 0.25]


def _earlier_point_merge(chunks):
    """The earlier point accumulator's merge of reduced chunks ``(keys, count, isum, zmin,
    zmax, frame_id, pass_id)``: every chunk concatenated in arrival order, stable-sorted, and
    per voxel the counts and intensity sums added (cumulative sums), the z extremes taken,
    and a frame (pass) counted at each entry whose id is not the entry's before it."""
    keys = np.concatenate([c[0] for c in chunks])
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    first = np.r_[True, ks[1:] != ks[:-1]]
    starts = np.flatnonzero(first)
    ends = np.r_[starts[1:], ks.size] - 1

    def group_sums(v):
        cs = np.cumsum(v, dtype=np.int64 if v.dtype.kind in "biu" else np.float64)
        return np.diff(np.r_[cs.dtype.type(0), cs[ends]])

    def cat(c):
        return np.concatenate([ch[c] for ch in chunks])[order]

    out = {"keys": ks[starts], "count": group_sums(cat(1)).astype(np.uint32),
           "isum": group_sums(cat(2)),
           "zmin": np.minimum.reduceat(cat(3), starts), "zmax": np.maximum.reduceat(cat(4), starts)}
    sizes = [c[0].size for c in chunks]
    for name, c in (("frames", 5), ("passes", 6)):
        ids = np.repeat([ch[c] for ch in chunks], sizes)[order]
        contrib = np.ones(ks.size, np.uint32)
        contrib[1:][(ids[1:] == ids[:-1]) & ~first[1:]] = 0
        out[name] = group_sums(contrib).astype(np.uint32)
    return out


def _point_chunks(seed=5, frames=300):
    """Reduced chunks as a drive gives them: a moving patch of voxels, two chunks a frame,
    passes of 60 frames, and a frame that comes back after others."""
    rng = np.random.default_rng(seed)
    chunks = []
    for f in range(frames):
        fid = f if f != 200 else 150
        for _ in range(2):
            lo = 40 * f
            k = np.unique(rng.integers(lo, lo + 3000, int(rng.integers(1, 400))))
            z0 = rng.normal(1.5, 1.0, k.size).astype(np.float32)
            chunks.append((k, rng.integers(1, 9, k.size).astype(np.uint32),
                           rng.integers(0, 2000, k.size).astype(np.float64), z0,
                           z0 + rng.uniform(0, 0.25, k.size).astype(np.float32), fid,
                           f // 60))
    return chunks


@pytest.mark.parametrize(("young", "block"), [(1 << 11, 1 << 15), (64, 256)])
def test_point_sums_equal_the_earlier_merge(monkeypatch, young, block):
    """The point accumulator's sorted blocks give every column the earlier merge gave, to
    the bit, through young-run settles and block splits, and with a read in between."""
    import orchardmap.voxels as vx

    monkeypatch.setattr(vx, "_MERGE_MIN", young)
    monkeypatch.setattr(vx, "_POINT_BLOCK", block)
    chunks = _point_chunks()
    acc = vx.VoxelAccumulator(0.25)
    for n, c in enumerate(chunks):
        acc._accumulate(*c)
        if n == 301:
            mid, ref = acc.sums(), _earlier_point_merge(chunks[:302])
            for name in ref:
                np.testing.assert_array_equal(mid[name], ref[name], err_msg=name)
    got, ref = acc.sums(), _earlier_point_merge(chunks)
    assert len(acc) == ref["keys"].size
    for name in ref:
        assert got[name].dtype == np.dtype(vx.VoxelAccumulator.POINT_SUMS[name]), name
        np.testing.assert_array_equal(got[name], ref[name], err_msg=name)
    assert acc.stats["merges"] == acc._pts.stats["settles"] > (10 if young < 100 else 0)
    if block < 1000:
        assert acc._pts.stats["splits"] > 5


def test_point_sums_temporaries_bounded():
    """Adding a drive's chunks to a large point table allocates a block's worth at most,
    never the table (the earlier merge copied the table and every chunk waiting for it)."""
    import orchardmap.voxels as vx

    acc = vx.VoxelAccumulator(0.25)
    n = 300_000
    keys = np.arange(n, dtype=np.int64) * 3
    for part in np.array_split(keys, 30):
        m = part.size
        acc._accumulate(part, np.ones(m, np.uint32), np.ones(m), np.zeros(m, np.float32),
                        np.ones(m, np.float32), 0, 0)
    chunks = _point_chunks(seed=9, frames=200)
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        for k, *rest in chunks:
            acc._accumulate(k * 7 % (3 * n), *rest)
        now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    table_bytes = acc._pts.nbytes
    assert acc._pts.stats["settles"] >= 3
    assert peak - base < table_bytes / 4, (peak - base, table_bytes)
    per_key = 8 + 4 + 8 + 4 + 4 + 4 + 4 + 8 + 8
    assert peak - now < 5 * vx._POINT_BLOCK * per_key
    assert int(acc.sums()["count"].sum()) == n + sum(int(c[1].sum()) for c in chunks)


def test_young_run_buffers_made_once():
    """The young run takes new keys in place, in buffers made once: the same arrays from the
    first run with new keys to the last, through settles, and the sums as a fresh table's."""
    s = SparseSums(DTYPES, block=500, young=300)
    rng = np.random.default_rng(11)
    runs, bufs = [], None
    for _ in range(200):
        k = np.unique(rng.integers(0, 20_000, 25))
        v = [np.ones(k.size), np.arange(k.size), k / 8.0, np.ones(k.size)]
        runs.append((k, v))
        s.add(k, v)
        if bufs is None:
            bufs = [id(a) for a in s._ybuf]
        assert [id(a) for a in s._ybuf] == bufs
    assert s.stats["settles"] > 10
    ref_k, ref_v = _sorted_merge(runs)
    keys, vals = s.arrays()
    np.testing.assert_array_equal(keys, ref_k)
    for a, b in zip(vals, ref_v, strict=True):
        np.testing.assert_array_equal(a, b)


def test_default_blocks_are_a_megabyte_whatever_the_columns():
    """A block's keys and sums are about BLOCK_BYTES: the ray sums' (32 bytes a key) and the
    terrain's (24) as the point sums' (52). Rebuilding and splitting a block makes temporaries
    of a few blocks, so a block of 4 MB (the ray sums' 2**17 keys) put 17 MB on a build's peak."""
    from orchardmap.sparse_sums import BLOCK_BYTES
    from orchardmap.terrain import TerrainAccumulator
    from orchardmap.voxels import VoxelAccumulator

    for s in (RaySums(0.25)._sums, TerrainAccumulator()._sums, VoxelAccumulator(0.25)._pts):
        row = 8 + sum(d.itemsize for d in s.dtypes)
        assert BLOCK_BYTES // 2 < s.block * row <= BLOCK_BYTES


def _worst_temporary_bytes(calls) -> int:
    """The most any of ``calls`` (zero-argument callables, run in order) allocated above what
    was held before and after it (tracemalloc): growth that stays is not a temporary."""
    worst = 0
    tracemalloc.start()
    try:
        for call in calls:
            tracemalloc.reset_peak()
            now0 = tracemalloc.get_traced_memory()[0]
            call()
            now1, peak = tracemalloc.get_traced_memory()
            worst = max(worst, peak - max(now0, now1))
    finally:
        tracemalloc.stop()
    return worst


def test_ray_sums_split_temporaries_bounded_by_the_default_block():
    """Filling the ray sums through many settles and splits with the default block: what the
    adds allocate on top of the sums stays under 8 MB (at 2**17 keys a block, 18 MB)."""
    s = RaySums(0.25)._sums
    rng = np.random.default_rng(1)
    ones = np.ones(5000)

    def add(step):
        k = np.unique(rng.integers(0, 4_000_000, 5000)) * 3 + step % 3
        return lambda: s.add(k, [ones[:k.size]] * 4)

    worst = _worst_temporary_bytes(add(step) for step in range(300))
    assert s.stats["splits"] > 10 and s.nbytes > 40 * 2**20
    assert worst < 8 * 2**20, worst


def test_ray_flush_in_pieces_gives_the_same_sums(monkeypatch):
    """The ray window moved into the sums in pieces: the same keys and sums, to the bit, as
    the whole window at once, and the flush's temporaries a piece's."""
    import orchardmap.rays as rays

    def drive(piece):
        monkeypatch.setattr(rays, "_FLUSH_VOXELS", piece)
        rng = np.random.default_rng(4)
        r = RaySums(0.1, below_m=2.0, above_m=3.0, reach_m=6.0, window_m=0.5)
        peaks = []
        for step in range(12):
            org = np.array([[0.4 * step, 0.0, 1.5]]).repeat(20_000, axis=0)
            d = rng.normal(0, 1, (20_000, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            end = org + d * rng.uniform(0.5, 6.0, (20_000, 1))
            r.add(org, end, rng.random(20_000) < 0.5)
            if r._grid is not None and step % 3 == 2:
                tracemalloc.start()
                try:
                    r.flush()
                    now, peak = tracemalloc.get_traced_memory()
                    peaks.append(peak - now)  # above the sums the flush added
                finally:
                    tracemalloc.stop()
        return r.sparse(), max(peaks), r.stats["flushes"]

    shipped = rays._FLUSH_VOXELS
    (k1, v1), peak_whole, f1 = drive(1 << 30)
    for piece in (1 << 12, shipped):
        (k2, v2), peak_pieces, f2 = drive(piece)
        assert f1 == f2 > 6 and k1.size > 100_000
        np.testing.assert_array_equal(k1, k2)
        for a, b in zip(v1, v2, strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        assert peak_pieces < peak_whole / 2, (piece, peak_pieces, peak_whole)


def test_terrain_buffer_temporaries_bounded():
    """A drive's ground returns summed into the terrain's bins: what an add allocates above
    what is held stays under 7 MB (4.6 MB here; a buffer of 2**18 made 13.8 MB)."""
    from orchardmap.terrain import TerrainAccumulator

    t = TerrainAccumulator(0.25)
    rng = np.random.default_rng(2)

    def add(f):
        # a frame's ground returns: a 6 x 20 m patch moving along the drive
        p = rng.uniform(0, 1, (20_000, 3)) * [6, 20, 0.05] + [0.1 * f, 0, 0]
        return lambda: t.add(p)

    worst = _worst_temporary_bytes(add(f) for f in range(1500))
    assert t.points == 1500 * 20_000 and t._sums.stats["runs"] > 20
    assert worst < 7 * 2**20, worst
