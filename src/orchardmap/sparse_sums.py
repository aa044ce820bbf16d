"""Per-voxel sums in sorted blocks: what a streaming map accumulator holds, with bounded
temporaries.

A map's accumulator holds one row of sums per voxel it has seen, keyed by a sorted int64
key. Its sums arrive in sorted runs of distinct keys (a flush of the ray window, a frame's
terrain bins), most of them keys it already holds. :class:`SparseSums` adds a run's values
to the keys it holds in place, and gathers the keys it does not hold in a small sorted run
of its own (the young run). When the young run is full, its keys are inserted into the
blocks whose key range they fall in: disjoint keys, so nothing is added there, only moved.
A block that grows past twice its size is split into pieces of about its size.

Memory: the sums themselves (a row per key), the young run (at most ``young`` keys, in
buffers made once and filled in place) and the temporaries of rebuilding one block or of
moving the young run's rows: all bounded by the block size, none by the number of keys
held. A concatenate-and-sort merge of pending runs into one sorted table (the earlier
accumulators) needs temporaries of several times the table, and the runs waiting for it
repeat most keys (a voxel is in a dozen windows of a drive).

Each key's values are added in the order of the runs, one run at a time (a sequential sum),
whatever the blocks' state: the sums do not depend on the block and young sizes. A
``combine`` other than adding (the point sums' z extremes and distinct frames) is applied
the same way, run by run.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BLOCK_BYTES", "SparseSums", "block_keys"]

#: bytes of a block's keys and sums (its default size): rebuilding and splitting a block makes
#: temporaries of up to about four blocks on top of the sums, and a map of a few hundred MB is
#: still a few hundred blocks
BLOCK_BYTES = 1 << 20


def block_keys(dtypes) -> int:
    """Keys per block of :data:`BLOCK_BYTES` with an int64 key and these columns' dtypes."""
    return BLOCK_BYTES // (8 + sum(np.dtype(d).itemsize for d in dtypes))


def _add_columns(cols: list[np.ndarray], pos: np.ndarray, vals: list[np.ndarray]) -> None:
    """The default combine: each column's values added at ``pos`` (distinct positions)."""
    for col, v in zip(cols, vals, strict=True):
        col[pos] += v


class SparseSums:
    """Sorted, distinct int64 keys with one sum per key and column.

    Parameters
    ----------
    dtypes : sequence of dtype
        The columns' dtypes (sums are added in them: integer sums wrap at their limit).
    block : int, optional
        Keys per block (a block is split when it passes twice this). Default: as many as
        make :data:`BLOCK_BYTES` with the key and the columns.
    young : int
        Keys the young run holds before they go into the blocks.
    combine : callable, optional
        ``combine(columns, pos, vals)`` folds a run's values for keys already held into the
        held ``columns`` (each an array, changed in place) at the distinct positions ``pos``;
        ``vals`` are the run's columns for those keys, in order. Default: every column
        added. A key not held yet is kept with its run's values as they are.
    """

    def __init__(self, dtypes, *, block: int | None = None, young: int = 1 << 15,
                 combine=None) -> None:
        self.dtypes = tuple(np.dtype(d) for d in dtypes)
        if block is None:
            block = block_keys(self.dtypes)
        self.block = max(int(block), 1)
        self.young_cap = max(int(young), 1)
        self._combine = _add_columns if combine is None else combine
        self._blocks: list[list[np.ndarray]] = []  # [keys, *columns], key ranges in order
        self._fences = np.zeros(0, np.int64)  # the first key of each block but the first
        # the young run lives in buffers of its capacity, made once: rebuilt at every run
        # with new keys, new arrays each time would sit among the caller's temporaries
        self._ybuf: list[np.ndarray] | None = None
        self._yn = 0
        self.stats = {"runs": 0, "settles": 0, "splits": 0}

    def _empty(self) -> list[np.ndarray]:
        return [np.zeros(0, np.int64)] + [np.zeros(0, d) for d in self.dtypes]

    @property
    def _young(self) -> list[np.ndarray]:
        """The young run's keys and columns (views of its buffers)."""
        if self._ybuf is None:
            return self._empty()
        return [a[:self._yn] for a in self._ybuf]

    def __len__(self) -> int:
        return int(sum(b[0].size for b in self._blocks) + self._yn)

    @property
    def nbytes(self) -> int:
        """Bytes of the keys and sums held (blocks and young run; not the young run's
        buffers' spare capacity, a fixed size)."""
        return int(sum(a.nbytes for b in (*self._blocks, self._young) for a in b))

    # ------------------------------------------------------------------ input
    def _add_found(self, part: list[np.ndarray], keys: np.ndarray, vals: list[np.ndarray]):
        """Combine the values of ``keys`` that ``part`` holds into it in place; the mask of
        those held."""
        pk = part[0]
        if pk.size == 0:
            return np.zeros(keys.size, bool)
        pos = np.searchsorted(pk, keys)
        np.minimum(pos, pk.size - 1, out=pos)
        found = pk[pos] == keys
        if found.all():
            self._combine(part[1:], pos, vals)
        elif found.any():
            self._combine(part[1:], pos[found], [v[found] for v in vals])
        return found

    def add(self, keys: np.ndarray, vals) -> None:
        """Add a run: ``keys`` (M,) int64, sorted and distinct, and one (M,) array of values
        per column (cast to the column's dtype)."""
        keys = np.asarray(keys, np.int64)
        if keys.size == 0:
            return
        vals = [np.asarray(v, d) for v, d in zip(vals, self.dtypes, strict=True)]
        self.stats["runs"] += 1
        if not self._blocks:
            held = np.zeros(keys.size, bool)
        elif len(self._blocks) == 1:
            held = self._add_found(self._blocks[0], keys, vals)
        else:
            held = np.zeros(keys.size, bool)
            bounds = np.searchsorted(keys, self._fences).tolist()
            for blk, s, e in zip(self._blocks, [0, *bounds], [*bounds, keys.size], strict=True):
                if s < e:
                    held[s:e] = self._add_found(blk, keys[s:e], [v[s:e] for v in vals])
        if held.any():
            miss = ~held
            if not miss.any():
                return
            keys, vals = keys[miss], [v[miss] for v in vals]
        if self._yn:
            found = self._add_found(self._young, keys, vals)
            if found.any():
                new = ~found
                if not new.any():
                    return
                keys, vals = keys[new], [v[new] for v in vals]
        young = self._young
        at = np.searchsorted(young[0], keys)
        n_old = self._yn
        n = n_old + keys.size
        if n >= self.young_cap:
            self._settle([np.insert(a, at, x) for a, x in zip(young, [keys, *vals],
                                                              strict=True)])
            return
        if self._ybuf is None:
            self._ybuf = [np.empty(self.young_cap, a.dtype) for a in young]
        # in place: the young run's rows from the first new key on move up past the new
        # keys before them, and the new rows go into the gaps
        dest = at + np.arange(keys.size)
        first = int(at[0])
        moved = np.arange(first, n_old)
        moved += np.searchsorted(at, moved, side="right")
        for buf, x in zip(self._ybuf, [keys, *vals], strict=True):
            buf[moved] = buf[first:n_old].copy()  # the source overlaps where it goes
            buf[dest] = x
        self._yn = n

    def _split(self, part: list[np.ndarray]) -> list[list[np.ndarray]]:
        n = part[0].size
        if n <= 2 * self.block:
            return [part]
        self.stats["splits"] += 1
        pieces = -(-n // self.block)
        edges = np.linspace(0, n, pieces + 1).astype(np.int64)
        return [[a[s:e].copy() for a in part] for s, e in zip(edges[:-1], edges[1:],
                                                             strict=True)]

    def _settle(self, young: list[np.ndarray] | None = None) -> None:
        """Insert the young run's keys (or those of ``young``, a sorted run of keys the
        blocks do not hold, the young run's among them) into the blocks (disjoint keys: only
        moved)."""
        if young is None:  # copied out of its buffers, which take the next keys
            young = [a.copy() for a in self._young]
        yk = young[0]
        self._yn = 0
        if yk.size == 0:
            return
        self.stats["settles"] += 1
        if not self._blocks:
            blocks = self._split(young)
        else:
            bounds = np.r_[0, np.searchsorted(yk, self._fences), yk.size]
            blocks = []
            for b, blk in enumerate(self._blocks):
                s, e = int(bounds[b]), int(bounds[b + 1])
                if s == e:
                    blocks.append(blk)
                    continue
                at = np.searchsorted(blk[0], yk[s:e])
                merged = [np.insert(a, at, y[s:e]) for a, y in zip(blk, young, strict=True)]
                self._blocks[b] = None  # the old block's memory goes before the next is made
                del blk
                blocks.extend(self._split(merged))
        self._blocks = blocks
        self._fences = np.array([b[0][0] for b in blocks[1:]], np.int64)

    # ------------------------------------------------------------------ output
    def arrays(self) -> tuple[np.ndarray, list[np.ndarray]]:
        """Every key (sorted) and each column's sums, as whole arrays. The blocks become
        views of them: adding more afterwards changes them (read them, or add more, not
        both)."""
        self._settle()
        if not self._blocks:
            e = self._empty()
            return e[0], e[1:]
        if len(self._blocks) == 1:
            out = self._blocks[0]
        else:
            out = [np.concatenate([b[c] for b in self._blocks])
                   for c in range(len(self.dtypes) + 1)]
        self.set(out[0], out[1:])
        return out[0], out[1:]

    def set(self, keys: np.ndarray, vals) -> None:
        """Hold exactly these sums (``keys`` sorted and distinct), as blocks viewing them
        (no copy: a block rebuilt later gets arrays of its own, and the given arrays are
        freed once no block views them)."""
        keys = np.asarray(keys, np.int64)
        cols = [keys] + [np.asarray(v, d) for v, d in zip(vals, self.dtypes, strict=True)]
        self._yn = 0
        n = keys.size
        if n == 0:
            self._blocks, self._fences = [], np.zeros(0, np.int64)
            return
        edges = list(range(0, n, self.block)) + [n]
        self._blocks = [[a[s:e] for a in cols] for s, e in zip(edges[:-1], edges[1:],
                                                               strict=True)]
        self._fences = np.array([b[0][0] for b in self._blocks[1:]], np.int64)
