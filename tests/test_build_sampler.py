"""TileSampler's buffer at its cap: the same sample as the earlier list of per-frame blocks."""

from __future__ import annotations

import numpy as np

from orchardmap.build import _TILE_SAMPLER_SLACK, TileSampler


class _ListSampler(TileSampler):
    """The earlier sampler: a block per frame, concatenated at each shrink."""

    def __init__(self, *a, **k) -> None:
        super().__init__(*a, **k)
        self._pts, self._h = [], []

    def _put(self, pts, h) -> None:
        self._pts.append(np.asarray(pts).astype(np.float32, copy=False))
        self._h.append(h)
        self._n += h.shape[0]

    def shrink(self, k: int) -> None:
        if not self._pts:
            return
        h, pts = np.concatenate(self._h), np.concatenate(self._pts)
        if h.size > k:
            u, cnt = np.unique(h, return_counts=True)
            j = int(np.searchsorted(np.cumsum(cnt), k, side="right"))
            self.threshold = float(u[j]) if j < u.size else self.threshold
            keep = h < self.threshold
            h, pts = h[keep], pts[keep]
        self._pts, self._h, self._n = [pts], [h], h.size

    def sample(self):
        if not self._pts:
            return np.zeros((0, 3), np.float32), np.zeros(0), self.threshold
        self.shrink(self.k)
        return self._pts[0], self._h[0], self.threshold

    def add_sample(self, pts, h, threshold) -> None:
        self.threshold = min(self.threshold, float(threshold))
        self.seen += int(h.shape[0])
        hh = np.concatenate(self._h + [np.asarray(h, np.float64)])
        pp = np.concatenate(self._pts + [np.asarray(pts, np.float32).reshape(-1, 3)])
        keep = hh < self.threshold
        self._pts, self._h, self._n = [pp[keep]], [hh[keep]], int(np.count_nonzero(keep))
        if self._n > 2 * self.k:
            self.shrink(self.k)


def _frames(seed: int, n_frames: int):
    g = np.random.default_rng(seed)
    for f in range(n_frames):
        n = int(g.integers(0, 3000)) if f % 7 else 0
        yield g.normal([f * 0.7, 0.0, 2.0], [1.5, 4.0, 1.0], (n, 3))


def test_buffer_sampler_equals_the_list_sampler_and_holds_its_cap():
    for seed in range(3):
        new, old = TileSampler(5_000), _ListSampler(5_000)
        nbytes = new._p.nbytes + new._hh.nbytes
        assert nbytes == (2 * 5_000 + _TILE_SAMPLER_SLACK) * 20
        for xyz in _frames(seed, 120):
            new.add(xyz)
            old.add(xyz)
        assert new._p.nbytes + new._hh.nbytes == nbytes  # never past its cap
        assert new.threshold == old.threshold < 1 and new.seen == old.seen
        np.testing.assert_array_equal(new.points(), old.sample()[0])
        # a time chunk's sample taken in: the same on both sides
        other = TileSampler(5_000, salt=new.salt)
        for xyz in _frames(seed + 10, 60):
            other.add(xyz)
        pts, h, thr = other.sample()
        new.add_sample(pts, h, thr)
        old.add_sample(pts, h, thr)
        for a, b in zip(new.sample(), old.sample(), strict=True):
            np.testing.assert_array_equal(a, b)


def test_a_block_past_the_slack_grows_the_buffer():
    s, ref = TileSampler(10), _ListSampler(10)
    big = np.random.default_rng(1).uniform(0, 3, (_TILE_SAMPLER_SLACK + 500, 3))
    s.add(big)
    ref.add(big)
    assert s._hh.shape[0] >= big.shape[0]
    np.testing.assert_array_equal(s.points(), ref.sample()[0])
    assert s.threshold == ref.threshold < 1 and s.seen == ref.seen == big.shape[0]
