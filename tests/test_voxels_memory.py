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
