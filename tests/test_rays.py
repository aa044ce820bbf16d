"""Rays through voxels: the walk, the estimators, the map's observed states, merging, formats."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from orchardmap.errors import InputError
from orchardmap.rays import (
    RaySums,
    attenuation_fpl_per_m,
    pad_m2_m3,
    pad_uncapped_m2_m3,
    transmittance,
    walk_rays,
)
from orchardmap.voxels import (
    KEY_LIMIT,
    STATE_EMPTY,
    STATE_PLANT,
    STATE_UNOBSERVED,
    VoxelAccumulator,
    VoxelMap,
    map_info,
    merge_maps,
)


def _brute_voxels(o, e, v, n=200_000):
    """Voxels a segment passes, in order, by dense sampling (independent of the DDA)."""
    t = (np.arange(n) + 0.5) / n
    p = o[None, :] + t[:, None] * (e - o)[None, :]
    ijk = np.floor(p / v).astype(np.int64)
    keep = np.r_[True, np.any(ijk[1:] != ijk[:-1], axis=1)]
    length = np.linalg.norm(e - o)
    cells = ijk[keep]
    starts = np.flatnonzero(keep)
    seg = np.diff(np.r_[starts, n]) * length / n
    return cells, seg


def test_walk_axis_ray_exact_paths():
    r = walk_rays(np.array([[0.05, 0.05, 0.05]]), np.array([[1.05, 0.05, 0.05]]),
                  np.array([True]), 0.25)
    assert r["i"].tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(r["path_m"], [0.2, 0.25, 0.25, 0.25, 0.05], atol=1e-12)
    assert r["pulses"].tolist() == [1] * 5
    assert r["hits"].tolist() == [0, 0, 0, 0, 1]
    np.testing.assert_allclose(r["path_hit_m"], [0, 0, 0, 0, 0.05], atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_walk_matches_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    o = rng.uniform(-2, 2, 3)
    e = o + rng.normal(size=3) * 3
    r = walk_rays(o[None], e[None], np.array([False]), 0.3)
    cells, seg = _brute_voxels(o, e, 0.3)
    got = np.stack([r["i"], r["j"], r["k"]], axis=1)
    order = np.lexsort(cells.T[::-1])
    np.testing.assert_array_equal(got, cells[order])
    np.testing.assert_allclose(r["path_m"], seg[order], atol=3 * np.linalg.norm(e - o) / 2e5)
    assert r["hits"].sum() == 0 and r["pulses"].sum() == len(cells)


def test_walk_clips_to_slab_and_reach():
    o = np.array([[0.01, 0.01, 0.01]])
    up = walk_rays(o, np.array([[0.01, 0.01, 10.0]]), np.array([True]), 0.5, above_m=2.0)
    side = walk_rays(o, np.array([[10.0, 0.01, 0.01]]), np.array([True]), 0.5, reach_m=3.0)
    # the vertical ray stops at z = 2.01 (slab), the horizontal one at x = 3.01 (reach):
    # neither reaches its return, so neither counts a hit
    assert up["path_m"].sum() == pytest.approx(2.0) and up["k"].max() == 4
    assert side["path_m"].sum() == pytest.approx(3.0) and side["i"].max() == 6
    assert up["hits"].sum() == 0 and side["hits"].sum() == 0


def test_bias_corrected_mle_reduces_to_one_minus_one_over_n():
    # N rays with the same path z through a voxel, N_I of them intercepted at the same z:
    # AMAPVox's unbiased FPL MLE is N_I / (N z) * (1 - 1/N)
    n, ni, z = 40, 10, 0.25
    lam = attenuation_fpl_per_m(ni, n, n * z, ni * z)
    assert lam == pytest.approx(ni / (n * z) * (1 - 1 / n), rel=1e-12)
    assert pad_m2_m3(ni, n, n * z, ni * z) == pytest.approx(2 * lam)
    assert np.isnan(pad_m2_m3(ni, 4, n * z, ni * z))  # fewer than 5 pulses: untrusted
    assert pad_m2_m3(40, 40, 1.0, 1.0) == 5.0  # capped
    assert transmittance(ni, n) == pytest.approx(0.75)
    assert np.isnan(attenuation_fpl_per_m(0, 0, 0.0, 0.0))


def test_uncapped_pad_sums_without_bias_at_few_pulses():
    """A dense voxel (PAD 6 m²/m³, over the 5 cap) seen by 5 to 80 rays of 0.25 m path: the
    mean of the uncapped estimates is the truth at every pulse count, the capped mean falls
    short, and the more so the fewer the rays (what a faster drive gives a voxel)."""
    rng = np.random.default_rng(11)
    lam, z, reps = 3.0, 0.25, 40_000
    capped_mean = []
    for n in (5, 20, 80):
        x = rng.exponential(1 / lam, (reps, n))
        hit = x < z
        path = np.minimum(x, z)
        args = (hit.sum(1), np.full(reps, n), path.sum(1), (path * hit).sum(1))
        assert np.mean(pad_uncapped_m2_m3(*args)) == pytest.approx(2 * lam, rel=0.02)
        capped_mean.append(float(np.mean(pad_m2_m3(*args))))
    assert capped_mean[0] < capped_mean[1] < capped_mean[2] < 5.0
    assert np.isnan(pad_uncapped_m2_m3(1, 4, 1.0, 0.1))  # below min_pulses: unobserved
    assert pad_uncapped_m2_m3(40, 40, 1.0, 1.0) == pytest.approx(2 * 39.0)  # no cap


def test_pad_of_a_beer_lambert_medium():
    """Rays through a homogeneous turbid box (μ = 1.5 /m) stop after exponential free paths:
    the voxels' bias-corrected estimates average μ / G."""
    rng = np.random.default_rng(3)
    mu, v = 1.5, 0.25
    lo, hi = np.array([1.0, -1.0, -1.0]), np.array([3.0, 1.0, 1.0])
    n = 400_000
    o = np.zeros((n, 3))
    d = np.column_stack([np.ones(n), rng.uniform(-0.45, 0.45, n), rng.uniform(-0.45, 0.45, n)])
    d /= np.linalg.norm(d, axis=1)[:, None]
    with np.errstate(divide="ignore"):
        t0 = np.max(np.minimum((lo - o) / d, (hi - o) / d), axis=1)
        t1 = np.min(np.maximum((lo - o) / d, (hi - o) / d), axis=1)
    s = rng.exponential(1 / mu, n)
    hit = s < (t1 - t0)
    tend = np.where(hit, t0 + s, 6.0)
    r = walk_rays(o, d * tend[:, None], hit, v)
    centre = (np.stack([r["i"], r["j"], r["k"]], axis=1) + 0.5) * v
    inside = np.all((centre > lo + v) & (centre < hi - v), axis=1) & (r["pulses"] >= 200)
    pad = pad_m2_m3(r["hits"], r["pulses"], r["path_m"], r["path_hit_m"], max_pad=100)
    assert inside.sum() > 100
    assert np.median(pad[inside]) == pytest.approx(mu / 0.5, rel=0.05)
    outside = np.all((centre < lo) | (centre > hi), axis=1) & (r["pulses"] >= 5)
    assert np.all(pad[outside] == 0)


def test_streaming_window_equals_one_batch():
    rng = np.random.default_rng(5)
    n = 20_000
    o = np.column_stack([np.zeros(n), np.linspace(0, 30, n), np.full(n, 1.5)])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    e = o + d * rng.uniform(0.5, 6, n)[:, None]
    hit = rng.random(n) < 0.4
    one = walk_rays(o, e, hit, 0.25)
    s = RaySums(0.25, below_m=1e3, above_m=1e3, reach_m=7.0, window_m=2.0)
    for a in range(0, n, 1000):
        s.add(o[a:a + 1000], e[a:a + 1000], hit[a:a + 1000])
    two = s.result()
    assert s.stats["flushes"] > 5
    for c in ("i", "j", "k", "hits", "pulses"):
        np.testing.assert_array_equal(one[c], two[c])
    np.testing.assert_allclose(one["path_m"], two["path_m"], rtol=1e-5, atol=1e-6)


def test_two_timed_walks_into_one_window_are_one_walk_to_the_bit():
    """The build walks a frame's returns, then its no-return firings, into the same window:
    that must add to every voxel exactly what one walk of both concatenated adds."""
    rng = np.random.default_rng(8)
    n = 6000
    t = np.sort(rng.uniform(0.0, 0.1, n))
    kb = np.column_stack([np.linspace(0, 0.2, 11), np.zeros(11), np.full(11, 1.5)])
    d = rng.normal(size=(n, 3))
    e = kb[5] + d / np.linalg.norm(d, axis=1)[:, None] * rng.uniform(0.5, 20, n)[:, None]
    hit = rng.random(n) < 0.4
    one, two = RaySums(0.25), RaySums(0.25)
    one.add_timed(t, 0.0, 0.01, kb, e, hit)
    for part in (slice(0, 3500), slice(3500, n)):
        two.add_timed(t[part], 0.0, 0.01, kb, e[part], hit[part])
    a, b = one.result(), two.result()
    assert one.stats == two.stats and a["pulses"].sum() > 10 * n
    for c in a:
        assert a[c].tobytes() == b[c].tobytes(), c


def test_compiled_walk_equals_the_walk_run_as_python_to_the_bit():
    """The compiled walk (flat unsigned cell indices, wrapping bound checks) against the same
    source run by the interpreter, on rays leaving the window on every side and clipped."""
    from orchardmap import rays

    rng = np.random.default_rng(4)
    n = 60
    t = np.sort(rng.uniform(0.0, 0.05, n))
    kb = np.array([[0.3, 0.2, 1.5], [0.35, 0.2, 1.5], [0.4, 0.21, 1.52], [0.45, 0.2, 1.5],
                   [0.5, 0.22, 1.5], [0.55, 0.2, 1.49]])
    d = rng.normal(size=(n, 3))
    e = kb[2] + d / np.linalg.norm(d, axis=1)[:, None] * rng.uniform(0.3, 6, n)[:, None]
    hit = rng.random(n) < 0.5
    lo, shape = np.array([-8, -9, -2], np.int64), np.array([17, 18, 14], np.int64)
    args = (t, 0.0, 0.01, kb, e, hit, 1.0, 1.5, 2.0, 0.25, 1e9, lo, shape)
    out = []
    for walk in (rays._kernel(), rays._walk_py):
        pp = np.zeros(2 * int(np.prod(shape)), np.float32)
        hh = np.zeros_like(pp)
        res = walk(*args, pp, hh)
        out.append((tuple(int(x) for x in res), pp.tobytes(), hh.tobytes()))
    assert out[0][0][1] > 0 and out[0][0] == out[1][0]
    assert out[0][1] == out[1][1] and out[0][2] == out[1][2]


@pytest.fixture(scope="module")
def c_walk():
    """The C walk (``orchardmap._walk``, built at install); under ``CI=true`` it must be there."""
    from conftest import require_module

    return require_module("orchardmap._walk").walk


@pytest.fixture(scope="module")
def c_walks(c_walk):
    """Both builds of the C walk: the one the processor picks (AVX2 where it has it) and the
    baseline build, which a machine with AVX2 would otherwise never run."""
    from orchardmap import _walk

    return c_walk, _walk.walk_baseline


def _compare_walks(c_walks, cases):
    """Walk every case (an argument tuple without the accumulators) with numba's walk and each
    C build, batch after batch into accumulators of their own per grid size; after every batch
    the counts returned and every byte of both accumulators must be numba's. Returns numba's
    counts per case and its accumulators {2 * cells: (acc_pp, acc_hh)}."""
    from orchardmap import rays

    walks = (rays._numba_kernel(), *c_walks)
    acc = {}
    counts = []
    for i, args in enumerate(cases):
        size = 2 * int(np.prod(args[-1]))
        got = []
        for w in walks:
            pp, hh = acc.setdefault((w, size), (np.zeros(size, np.float32),
                                                np.zeros(size, np.float32)))
            got.append((tuple(int(x) for x in w(*args, pp, hh)), pp.tobytes(), hh.tobytes()))
        for build, g in zip(("walk", "walk_baseline"), got[1:], strict=True):
            assert g[0] == got[0][0], (i, build)
            assert g[1] == got[0][1] and g[2] == got[0][2], (i, build)
        counts.append(got[0][0])
    return counts, {size: a for (w, size), a in acc.items() if w is walks[0]}


def _walk_cases(rng, n=4000):
    """Argument tuples of the walk (without the accumulators) for every kind of ray: clipped by
    the slab, the reach and the grid box, leaving the grid, starting outside it, ending in it,
    on voxel faces, along axes, of zero length, past ``lim_m``, with non-finite ends or times,
    times outside the knots, ends in C, Fortran and strided layouts, one knot."""
    v = 0.25
    lo, shape = np.array([-8, -9, -2], np.int64), np.array([17, 18, 14], np.int64)
    cases = []
    for k in range(12):
        nk = 1 if k == 5 else 7
        kdt = 1.0 if k % 3 == 0 else 0.01
        kb = np.array([0.3, 0.2, 1.5]) + np.cumsum(rng.normal(scale=0.08, size=(nk, 3)), axis=0)
        t = np.sort(rng.uniform(-0.3, nk + 0.3, n) * kdt)
        d = rng.normal(size=(n, 3))
        d[: n // 8, rng.integers(0, 3)] = 0.0  # in a plane of two axes
        d[n // 8: n // 6, :2] = 0.0  # vertical
        dist = rng.uniform(0.0, 7.0, n) if k % 2 else rng.exponential(1.5, n)
        e = kb[min(2, nk - 1)] + d / np.linalg.norm(d, axis=1)[:, None] * dist[:, None]
        e[n // 6: n // 5] = np.round(e[n // 6: n // 5] / v) * v  # on voxel faces
        if kdt == 1.0:  # integer times: the origin is a knot exactly, the end on it
            i = rng.integers(0, nk, 40)
            t[:40] = i
            e[:40] = kb[i]
        bad = rng.choice(n, 30, replace=False)
        e[bad[:8], rng.integers(0, 3)] = np.nan
        e[bad[8:14], 0] = 40.0  # past lim_m below
        t[bad[14:20]] = np.nan
        t[bad[20:24]] = np.inf
        t[bad[24:30]] = -np.inf
        hit = rng.random(n) < 0.6
        layout = k % 3
        if layout == 1:
            e = np.asfortranarray(e)
        elif layout == 2:
            wide = np.zeros((n, 5))
            wide[:, 1:4] = e
            e = wide[:, 1:4]  # rows 40 bytes apart
        below, above, reach = ((1.0, 1.5, 2.0), (3.0, 3.5, 10.0), (1e9, 1e9, 1e9))[k % 3]
        cases.append((t, 0.0, kdt, kb, e, hit, below, above, reach, v, 30.0, lo, shape))
    return cases


def _pathological_walk_cases(rng, n=3 * 128 + 7):
    """Argument tuples of the walk for inputs a build never gives it, named by what they hold:
    signed zeros, coordinates past int64's range in cells, non-finite knots, knot coordinates
    past int64's range or NaN, non-finite or negative clips, grids at ±2**50 cells, origins in
    and out of the grid in one block."""
    v = 0.25
    lo, shape = np.array([-8, -9, -2], np.int64), np.array([17, 18, 14], np.int64)
    inf, nan = np.inf, np.nan
    base = np.array([0.3, 0.2, 1.5])
    kb7 = base + np.cumsum(rng.normal(scale=0.08, size=(7, 3)), axis=0)
    t7 = np.sort(rng.uniform(-0.3, 7.3, n) * 0.01)
    hit = rng.random(n) < 0.6

    def ends(origin, scale=2.0):
        return origin + rng.normal(size=(n, 3)) * scale

    clip = (1.0, 1.5, 2.0, v, 30.0)
    cases = {}
    # -0.0: origins exactly -0.0 (one knot; the first of two at time 0, its step down), ends
    # of -0.0, 0.0 and face coordinates per axis
    pick = np.array([-0.0, 0.0, -v, v, 0.1, -0.3, -0.0, -0.0])
    zero_e = pick[rng.integers(0, len(pick), (n, 3))]
    for name, kb, t in (("-0.0 one knot", np.full((1, 3), -0.0), t7),
                        ("-0.0 two knots", np.array([[-0.0, -0.0, -0.0], [-0.5, -0.5, -0.5]]),
                         np.where(rng.random(n) < 0.5, 0.0, t7))):
        cases[name] = (t, 0.0, 0.01, kb, zero_e, hit, *clip, lo, shape)
    # |x / voxel| >= 2**62 (and about it): past floor's int64 range, on both signs
    huge = v * np.array([2.0**62, -(2.0**62), 2.0**62 - 1024, -(2.0**62) + 1024, 2.0**63,
                         -(2.0**63), 1.5 * 2.0**63, 1e30, -1e300, 2.0**61])
    huge_e = ends(kb7[2])
    ax = rng.integers(0, 3, n)
    sel = rng.random(n) < 0.6
    huge_e[sel, ax[sel]] = huge[rng.integers(0, len(huge), sel.sum())]
    cases["huge ends"] = (t7, 0.0, 0.01, kb7, huge_e, hit, 1e300, 1e300, 1e300, v, inf, lo,
                          shape)
    huge_kb = np.repeat(kb7, 2, axis=0)[:7]
    huge_kb[1::2, [0, 2]] = huge[[0, 5]]
    huge_kb[4, 1] = huge[3]
    cases["huge knots"] = (t7, 0.0, 0.01, huge_kb, ends(kb7[2]), hit, 1e300, 1e300, 1e300, v,
                           inf, lo, shape)
    # inf and NaN knots, between finite ones
    bad_kb = kb7.copy()
    bad_kb[1, 0], bad_kb[4, 1], bad_kb[5, 2], bad_kb[6] = inf, nan, -inf, [nan, inf, -inf]
    cases["non-finite knots"] = (t7, 0.0, 0.01, bad_kb, ends(kb7[2]), hit, *clip, lo, shape)
    # knot coordinates u = (t - k0) / kdt past int64's range (tiny kdt), about 2**62.5, NaN
    # (kdt 0 at t = k0, NaN k0 or kdt), infinite (kdt 0) and -0.0 (infinite kdt)
    for name, t, k0, kdt in (("u past int64", t7, 0.0, 1e-300),
                             ("u about 2**62.5", np.abs(t7) + 0.01, 0.0, 0.01 / 2**62.5),
                             ("u NaN, inf: kdt 0", np.where(sel, 0.02, t7), 0.02, 0.0),
                             ("u NaN: k0 NaN", t7, nan, 0.01),
                             ("u NaN: kdt NaN", t7, 0.0, nan),
                             ("u -0.0: kdt inf", t7, 0.03, inf),
                             ("u: kdt negative", t7, 0.0, -0.01)):
        cases[name] = (t, k0, kdt, kb7, ends(kb7[2]), hit, *clip, lo, shape)
    # the clips non-finite, negative or zero
    for below, above, reach, lim in ((nan, 1.5, 2.0, 30.0), (1.0, nan, 2.0, 30.0),
                                     (1.0, 1.5, nan, 30.0), (-1.0, 1.5, 2.0, 30.0),
                                     (1.0, -1.0, 2.0, 30.0), (1.0, 1.5, -2.0, 30.0),
                                     (inf, inf, inf, inf), (-inf, -inf, -inf, 30.0),
                                     (1.0, 1.5, 0.0, 30.0), (0.0, 0.0, 2.0, 30.0),
                                     (1.0, 1.5, 2.0, nan), (1.0, 1.5, 2.0, -inf),
                                     (1.0, 1.5, 2.0, 0.0)):
        cases[f"clips {below} {above} {reach} {lim}"] = (
            t7, 0.0, 0.01, kb7, ends(kb7[2], 4.0), hit, below, above, reach, v, lim, lo, shape)
    # grids at exactly +-2**50 cells (the most the C walk takes), origins inside them
    for corner in ((2**50, 2**50, 2**50), (-(2**50), -(2**50), -(2**50)), (2**50, -(2**50), 0)):
        far_lo = np.array(corner, np.int64)
        kb = (far_lo + shape / 2) * v + rng.normal(scale=0.08, size=(7, 3))
        cases[f"lo {corner}"] = (t7, 0.0, 0.01, kb, ends(kb[2]), hit, 3.0, 3.5, 10.0, v, inf,
                                 far_lo, shape)
    # one knot a ray: origins in and out of the grid (past it on one axis) mixed in each block
    org = ends(base, 1.0)
    out = rng.random(n) < 0.5
    org[out, ax[out]] += np.where(rng.random(out.sum()) < 0.5, -6.0, 6.0)
    cases["origins in and out"] = (np.arange(n, dtype=np.float64), 0.0, 1.0, org,
                                   org + rng.normal(size=(n, 3)) * 2.0, hit, 3.0, 3.5, 10.0, v,
                                   30.0, lo, shape)
    return cases


def test_c_walk_equals_the_numba_walk_to_the_bit(c_walks):
    """Both C builds against numba's compilation of ``_walk_py``: every count returned and
    every byte of both float32 accumulators equal, batch by batch into the same accumulators."""
    cases = _walk_cases(np.random.default_rng(11))
    counts, acc = _compare_walks(c_walks, cases)
    steps, cut, skipped, hits = np.sum(counts, axis=0).tolist()
    assert skipped == 30 * len(cases) and cut > 5000 and hits > 10000 and steps > 100_000
    pp, hh = acc[2 * int(np.prod(cases[0][-1]))]
    assert np.count_nonzero(hh[0::2]) > 1000 and hh[0::2].sum() <= pp[0::2].sum()


def test_c_walk_equals_the_numba_walk_on_pathological_input(c_walks):
    """Both C builds against numba's walk on what no build gives the walk (signed zeros,
    coordinates past int64's range in cells, non-finite knots and clips, NaN or huge knot
    coordinates, grids at ±2**50 cells, origins in and out of the grid in one block): every
    count and accumulator byte equal, and each kind of case reaching the code it is for."""
    cases = _pathological_walk_cases(np.random.default_rng(3))
    counts = dict(zip(cases, _compare_walks(c_walks, list(cases.values()))[0], strict=True))
    n = len(cases["-0.0 one knot"][0])
    for name in ("-0.0 one knot", "-0.0 two knots", "huge ends", "lo (1125899906842624, "
                 "1125899906842624, 1125899906842624)", "origins in and out", "clips inf inf "
                 "inf inf", "clips 1.0 1.5 nan 30.0", "clips nan 1.5 2.0 30.0"):
        assert counts[name][0] > n, name  # walked
    assert counts["huge ends"][1] > n // 2  # the huge ends cut at the grid box
    for name in ("u past int64", "u NaN: k0 NaN", "u NaN: kdt NaN", "clips 1.0 1.5 2.0 nan",
                 "clips 1.0 1.5 2.0 -inf", "clips 1.0 1.5 2.0 0.0"):
        assert counts[name][0] == 0, name  # nothing walked
    for name in ("clips 1.0 1.5 2.0 nan", "clips 1.0 1.5 2.0 -inf", "clips 1.0 1.5 2.0 0.0"):
        assert counts[name][2] == n, name  # every ray skipped
    # cut at the grid box, then not walked: their origins are outside every grid
    assert counts["huge knots"][0] == 0 and counts["huge knots"][1] > 0
    assert 0 < counts["non-finite knots"][0] and counts["origins in and out"][2] == 0


def test_c_walk_in_blocks_equals_the_numba_walk_to_the_bit(c_walks):
    """The C walk sets rays up a block at a time: batches of every length around the block
    (none, one, a block less one, a block, a block and one, more blocks and a part), with and
    without bad rays at a block's edges and at the batch's last ray, a block whose rays are
    all skipped, one whose rays are all walked, and batches whose grid holds no origin
    (nothing walked, every ray counted): every count and accumulator byte of both builds equal
    to numba's walk."""
    from conftest import require_module

    from orchardmap import rays

    block = require_module("orchardmap._walk").BLOCK
    rng = np.random.default_rng(5)
    cases = []
    for k, args in enumerate(_walk_cases(rng, 3 * block + 5)):
        t, k0, kdt, kb, e, hit, *rest, lo, shape = args
        lengths = (0, 1, block - 1, block, block + 1, 3 * block + 5)
        n = lengths[k] if k < 6 else lengths[-1] if k < 8 else lengths[k - 7]
        t, e = t[:n].copy(), np.array(e[:n])
        if k == 5 or k >= 8:  # bad rays at the edges of the blocks and last in the batch
            at = [i for i in (block - 1, block, 2 * block - 1, n - 1) if i < n]
            for kind, i in enumerate(at, start=k):
                if kind % 3 == 0:
                    e[i, kind % 2] = np.nan
                elif kind % 3 == 1:
                    t[i] = np.inf if kind % 2 else np.nan
                else:
                    e[i, 2] = 40.0  # past lim_m
        if k == 6:  # the second block all skipped, the third all walked (ends near origins)
            e[block:2 * block, 1] = np.nan
            t[2 * block:3 * block] = np.linspace(kdt, 2 * kdt, block)
            e[2 * block:3 * block] = kb[1] + rng.normal(scale=0.3, size=(block, 3))
        if k == 7:  # the grid far from every origin
            lo = lo + np.array([100, 0, 0])
        cases.append((t, k0, kdt, kb, e, hit[:n], *rest, lo, shape))
    walked, _ = _compare_walks(c_walks, cases)
    assert walked[0] == (0, 0, 0, 0) and walked[6][2] >= block and walked[6][0] > 4 * block
    assert walked[7][0] == 0 and walked[7][1] > 0 and walked[7][3] > 0
    assert walked[5][0] > 10 * block and sum(w[0] for w in walked[8:]) > block
    # the bad rays, those placed at the blocks' edges included, skipped and counted
    lim_m = cases[0][10]
    assert [w[2] for w in walked] == [
        int(np.count_nonzero(~(np.all(np.abs(c[4]) < lim_m, axis=1) & np.isfinite(c[0]))))
        for c in cases]
    assert walked[8][2] == 1 and walked[11][2] >= 2 and walked[5][2] >= 4
    # of case 6, the second block skipped whole, and each ray of the third walked (a ray is
    # walked when it takes a voxel step: one ray at a time)
    t, k0, kdt, kb, e, hit, *rest, lo, shape = cases[6]
    numba_walk = rays._numba_kernel()
    acc = np.zeros(2 * int(np.prod(shape)), np.float32)
    part = slice(block, 2 * block)
    assert numba_walk(t[part], k0, kdt, kb, e[part], hit[part], *rest, lo, shape, acc,
                      acc.copy())[2] == block
    for i in range(2 * block, 3 * block):
        assert numba_walk(t[i:i + 1], k0, kdt, kb, e[i:i + 1], hit[i:i + 1], *rest, lo, shape,
                          acc, acc.copy())[0] > 0, i


def test_c_walk_refuses_arrays_it_cannot_read(c_walks):
    t, k0, kdt, kb, e, hit, *rest, lo, shape = _walk_cases(np.random.default_rng(0), 50)[1]
    pp = np.zeros(2 * int(np.prod(shape)), np.float32)
    hh = np.zeros_like(pp)
    for c_walk in c_walks:
        assert c_walk(t, k0, kdt, kb, e, hit, *rest, lo, shape, pp, hh)[0] > 0
        with pytest.raises(TypeError, match="acc_pp"):
            c_walk(t, k0, kdt, kb, e, hit, *rest, lo, shape, pp.astype(np.float64), hh)
        with pytest.raises(TypeError, match="end"):
            c_walk(t, k0, kdt, kb, e[:, :2], hit, *rest, lo, shape, pp, hh)
        with pytest.raises(TypeError, match="kb"):
            c_walk(t, k0, kdt, np.asfortranarray(kb), e, hit, *rest, lo, shape, pp, hh)
        with pytest.raises(TypeError, match="lo"):
            c_walk(t, k0, kdt, kb, e, hit, *rest, lo.astype(np.int32), shape, pp, hh)
        with pytest.raises(ValueError, match="hit flags"):
            c_walk(t, k0, kdt, kb, e, hit[:-1], *rest, lo, shape, pp, hh)
        with pytest.raises(ValueError, match="cells"):
            c_walk(t, k0, kdt, kb, e, hit, *rest, lo, shape, pp, hh[:-1])
        with pytest.raises(ValueError, match="knots"):
            c_walk(t, k0, kdt, kb[:0], e, hit, *rest, lo, shape, pp, hh)
        for past in (2**50 + 1, -(2**50) - 1, 2**51):  # +-2**50 walks (the pathological test)
            far_lo = lo.copy()
            far_lo[1] = past
            with pytest.raises(ValueError, match="lo"):
                c_walk(t, k0, kdt, kb, e, hit, *rest, far_lo, shape, pp, hh)
        ro = pp.copy()
        ro.flags.writeable = False
        with pytest.raises((TypeError, ValueError, BufferError)):
            c_walk(t, k0, kdt, kb, e, hit, *rest, lo, shape, ro, hh)


def test_a_build_with_rays_walks_in_c_and_imports_no_numba(c_walk, sim_small, tmp_path):
    """The first frames of the default build (rays on), in a fresh process: the C walk walked
    them and numba was never imported (its start-up is what the C walk spares a build)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    import orchardmap

    code = ("import sys; from orchardmap.build import run_build; from orchardmap import rays; "
            f"r = run_build({str(sim_small / 'scan.pcap')!r}, max_frames=40, "
            f"map_paths={{0.25: {str(tmp_path / 'map.parquet')!r}}}); "
            "print(r.summary['rays']['by_voxel_size']['0.25']['voxel_steps'] > 0, "
            "rays._walk.__module__, 'numba' in sys.modules, 'llvmlite' in sys.modules)")
    env = dict(os.environ, PYTHONPATH=str(Path(orchardmap.__file__).resolve().parents[1]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env)
    assert out.stdout.split() == ["True", "orchardmap._walk", "False", "False"]


def test_walk_skips_bad_rays_and_reads_ends_in_any_layout():
    """Rays with a NaN or past-the-key-limit end or a NaN time are skipped and counted by the
    walk itself, leaving exactly the sums of the good rays; column-major ends (what the
    georeferencing gives) walk to the same bytes as row-major ones."""
    rng = np.random.default_rng(7)
    n = 40
    t = np.sort(rng.uniform(0.0, 0.05, n))
    kb = np.array([[0.3, 0.2, 1.5], [0.4, 0.25, 1.5], [0.5, 0.3, 1.51], [0.6, 0.3, 1.5],
                   [0.7, 0.35, 1.5], [0.8, 0.4, 1.49]])
    e = kb[2] + rng.normal(size=(n, 3)) * 2.0
    hit = rng.random(n) < 0.5
    bad_e, bad_t = e.copy(), t.copy()
    bad_e[3, 1] = np.nan
    bad_e[10, 2] = 1e12  # past the key limit
    bad_t[17] = np.nan
    good = np.ones(n, bool)
    good[[3, 10, 17]] = False

    def walk(tt, ee, hh):
        s = RaySums(0.25, below_m=3.0, above_m=5.0, reach_m=10.0, window_m=2.0)
        s.add_timed(tt, 0.0, 0.01, kb, ee, hh)
        keys, vals = s.sparse()
        return [keys.tobytes()] + [v.tobytes() for v in vals], s.stats

    ref, ref_st = walk(t[good], e[good], hit[good])
    got, st = walk(bad_t, np.asfortranarray(bad_e), hit)
    assert got == ref
    assert st["rays_skipped_out_of_range"] == 3 and st["rays"] == n - 3
    assert st["rays_hit"] == int(np.count_nonzero(hit[good])) == ref_st["rays_hit"]
    assert st["voxel_steps"] == ref_st["voxel_steps"] > n
    assert walk(t, np.asfortranarray(e), hit)[0] == walk(t, np.ascontiguousarray(e), hit)[0]
    # read-only inputs (a memory-mapped file, a broadcast view) walk to the same bytes
    ro_e, ro_t, ro_h = e.copy(), t.copy(), hit.copy()
    for a in (ro_e, ro_t, ro_h):
        a.flags.writeable = False
    assert walk(ro_t, ro_e, ro_h)[0] == walk(t, e, hit)[0]
    one = np.broadcast_to(e[:1], (5, 3))
    assert walk(t[:5], one, hit[:5])[0] == walk(t[:5], np.repeat(e[:1], 5, axis=0), hit[:5])[0]


def test_loading_the_walk_imports_no_scipy_and_leaves_it_importable():
    import os
    import subprocess
    import sys
    from pathlib import Path

    import orchardmap

    code = ("import sys; from orchardmap.rays import warm_up; warm_up(); "
            "print('scipy' in sys.modules); import scipy.linalg; print(scipy.linalg.norm([3, 4]))")
    env = dict(os.environ, PYTHONPATH=str(Path(orchardmap.__file__).resolve().parents[1]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env)
    assert out.stdout.split() == ["False", "5.0"]


def _ray_map(seed=0, halves=False):
    """Occupied canopy in a box, rays from the side: a map with plant, empty and unseen."""
    rng = np.random.default_rng(seed)
    n = 30_000
    o = np.column_stack([np.zeros(n), rng.uniform(0, 1, n), np.full(n, 1.0)])
    d = np.column_stack([np.ones(n), rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n)])
    d /= np.linalg.norm(d, axis=1)[:, None]
    hit = rng.random(n) < 0.5
    tend = np.where(hit, rng.uniform(2.0, 2.5, n), 4.0)
    e = o + d * tend[:, None]
    parts = [slice(0, n // 2), slice(n // 2, n)] if halves else [slice(0, n)]
    maps = []
    for sl in parts:
        acc = VoxelAccumulator(0.5)
        acc.enable_rays(below_m=10, above_m=10, reach_m=10)
        acc.add(e[sl][hit[sl]], None, 0, 1)
        acc.add_ray_batch(o[sl], e[sl], hit[sl])
        maps.append(acc.finish(min_points=5, origin={"lat": 40.0, "lon": 116.0, "h": 20.0},
                               row_angle_deg=10.0, ray_params={"min_pulses": 5}))
    return maps


def test_map_states_and_lookups_round_trip(tmp_path):
    (m,) = _ray_map()
    assert m.has_rays and len(m) > 0
    t = m.ray_voxels()
    assert np.all(t["hits"] <= t["pulses"])
    # every voxel with a plant return and enough pulses is "plant"; rays' free path "empty"
    assert STATE_PLANT in t["state"] and STATE_EMPTY in t["state"]
    p = m.save(tmp_path / "m.parquet")
    back = VoxelMap.load(p)
    assert back.format_version == 4 and back.has_rays
    # the lean layout reads back exactly: every column of the occupied rows and of the grid
    for name in back._columns():
        a, b = getattr(m, name), getattr(back, name)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    tb = back.ray_voxels()
    for name, v in t.items():
        assert v.dtype == tb[name].dtype and v.tobytes() == tb[name].tobytes(), name
    # in the file: no point statistics where no point fell, no path_hit_m where no hit
    table = pq.read_table(p)
    no_pts = int(np.count_nonzero(t["count"] == 0))
    assert no_pts > 0 and table.column("z_min_m").null_count == no_pts
    assert table.column("frames").null_count == no_pts
    assert table.column("count").null_count == 0
    assert table.column("path_hit_m").null_count == int(np.count_nonzero(t["hits"] == 0))
    assert "pad_m2_m3" not in table.column_names  # recomputed from the sums
    # a format-2 file (every row full, pad_m2_m3 stored) still loads to the same map
    import pyarrow as pa

    names = ["i", "j", "k", "count", "mean_intensity", "frames", "passes", "z_min_m", "z_max_m",
             "occupied", "hits", "pulses", "path_m", "path_hit_m", "pad_m2_m3", "state"]
    meta = json.loads(table.schema.metadata[b"orchardmap"])
    meta["format_version"] = 2
    pq.write_table(pa.table({n: t[n] for n in names}).replace_schema_metadata(
        {"orchardmap": json.dumps(meta)}), tmp_path / "v2.parquet", compression="zstd")
    v2 = VoxelMap.load(tmp_path / "v2.parquet")
    assert v2.format_version == 2
    for name, v in t.items():
        assert v.tobytes() == v2.ray_voxels()[name].tobytes(), name
    # lookups: an empty voxel on the rays' way, a plant voxel, and far away (unobserved)
    x = np.array([1.2, 2.2, 50.0])
    y = np.array([0.5, 0.5, 50.0])
    z = np.array([1.0, 1.0, 1.0])
    st = back.state_at(x, y, z)
    pad = back.pad_at(x, y, z)
    assert st.tolist() == [STATE_EMPTY, STATE_PLANT, STATE_UNOBSERVED]
    assert pad[0] == 0.0 and pad[1] > 0 and np.isnan(pad[2])
    # many points at once (the queries are sorted first) answer as small batches do
    rng = np.random.default_rng(2)
    q = [rng.uniform(-1, 5, 20_000), rng.uniform(-1, 2, 20_000), rng.uniform(-1, 3, 20_000)]
    small = [np.concatenate([f(*(a[c:c + 1000] for a in q)) for c in range(0, 20_000, 1000)])
             for f in (back.state_at, back.pad_at, back.count_at)]
    np.testing.assert_array_equal(back.state_at(*q), small[0])
    np.testing.assert_array_equal(back.pad_at(*q), small[1])
    np.testing.assert_array_equal(back.count_at(*q), small[2])
    assert len(set(small[0].tolist())) == 3
    # plain readers: the occupied rows are the old map, without nulls
    assert table.num_rows == len(t["i"])
    occ = table.filter(table.column("occupied"))
    assert occ.num_rows == len(m)
    assert sum(occ.column(c).null_count for c in occ.column_names) == 0
    np.testing.assert_array_equal(occ.column("z_max_m").to_numpy(), m.z_max_m)
    from orchardmap.evaluate import read_map_voxels

    assert len(read_map_voxels(p)["i"]) == len(m)
    info = map_info(p)
    assert info["voxels"] == len(m) and info["format_version"] == 4
    assert info["lacks"] == ["terrain"]  # rays present; this synthetic map has no ground
    assert info["rays"]["plant"] == int(np.count_nonzero(t["state"] == STATE_PLANT))


def test_merge_by_sums_equals_one_map(tmp_path):
    (whole,) = _ray_map(halves=False)
    a, b = _ray_map(halves=True)
    merged = merge_maps([a, b])
    # maps read back from their files merge to the same bytes as the maps in memory
    la, lb = (VoxelMap.load(m.save(tmp_path / f"{n}.parquet")) for n, m in (("a", a), ("b", b)))
    from_files = merge_maps([la, lb]).ray_voxels()
    for c, v in merged.ray_voxels().items():
        assert v.tobytes() == from_files[c].tobytes(), c
    tw, tm = whole.ray_voxels(), merged.ray_voxels()
    for c in ("i", "j", "k", "count", "hits", "pulses", "state"):
        np.testing.assert_array_equal(tw[c], tm[c])
    np.testing.assert_allclose(tw["path_m"], tm["path_m"], rtol=1e-5)
    np.testing.assert_allclose(tw["pad_m2_m3"], tm["pad_m2_m3"], rtol=1e-4, equal_nan=True)
    np.testing.assert_array_equal(whole.count, merged.count)  # occupied from summed counts
    with pytest.raises(InputError, match="different grids"):
        c = _ray_map()[0]
        c.row_angle_deg = 11.0
        merge_maps([a, c])


def test_old_map_loads_and_says_what_it_lacks(tmp_path):
    old = VoxelMap(0.5, [0], [1], [2], [7], [0.0], [1], [1], [1.1], [1.4])
    p = old.save(tmp_path / "old.parquet")
    # a map written before rays: no format_version key, no ray columns
    table = pq.read_table(p)
    meta = json.loads(table.schema.metadata[b"orchardmap"])
    del meta["format_version"], meta["rays"]
    pq.write_table(table.replace_schema_metadata({"orchardmap": json.dumps(meta)}), p)
    m = VoxelMap.load(p)
    assert m.format_version == 1 and not m.has_rays
    assert m.count_at([0.1], [0.7], [1.2]).tolist() == [7]
    with pytest.raises(InputError) as exc:
        m.pad_at([0.1], [0.7], [1.2])
    msg = str(exc.value)
    assert "\n" not in msg and "format_version 1" in msg and "pulses" in msg
    assert str(p) in msg
    info = map_info(p)
    assert info["format_version"] == 1 and "pulses" in info["lacks"]


def test_key_limit_refused_with_extent():
    with pytest.raises(InputError, match=r"i 0\.\.1048581, j 0\.\.0, k 0\.\.0: past the key limit"):
        VoxelMap(0.1, [0, KEY_LIMIT + 5], [0, 0], [0, 0], [5, 5], [0, 0], [1, 1], [1, 1],
                 [0, 0], [0, 0])


def test_timed_walk_refuses_a_knot_spacing_that_is_not_positive():
    s = RaySums(0.25)
    with pytest.raises(InputError, match="knot spacing must be positive"):
        s.add_timed(np.zeros(1), 0.0, 0.0, np.zeros((2, 3)), np.ones((1, 3)), np.ones(1, bool))
    assert s.stats["rays"] == 0


@pytest.fixture(scope="module")
def sim_map(sim_small, tmp_path_factory):
    """The default build (rays on, 0.25 m) of the small simulated drive, saved and loaded."""
    from orchardmap.build import run_build

    out = tmp_path_factory.mktemp("rays_build") / "map.parquet"
    res = run_build(sim_small / "scan.pcap", map_paths={0.25: out})
    return res, VoxelMap.load(out), sim_small


def test_build_rays_summary_and_sums(sim_map):
    res, m, _ = sim_map
    r = res.summary["rays"]
    assert r["enabled"] and r["no_return_firings"].startswith("walked")
    walked = r["by_voxel_size"]["0.25"]
    assert walked["rays"] == r["returns"] + r["no_return"] > 0
    # canopy returns are the hits the walk was given
    assert walked["rays_hit"] == res.summary["points"]["canopy"]
    # the small drive has a fix gap: firings without a pose are skipped and counted
    assert res.summary["frames"]["skipped"]["fix_gap"] > 0 and r["skipped_unknown_pose"] > 0
    t = m.ray_voxels()
    assert np.all(t["hits"] <= t["pulses"])
    assert int(t["pulses"].sum()) == walked["voxel_steps"]
    assert m.format_version == 4 and m.has_rays
    assert set(np.unique(t["state"]).tolist()) == {STATE_UNOBSERVED, STATE_EMPTY, STATE_PLANT}
    # hits sit where the canopy points are: occupied voxels were entered, but for those past
    # the rays' clip (beyond 10 m of horizontal reach)
    assert np.mean(m.pulses > 0) > 0.9
    assert np.all(m.hits <= m.count)


def test_build_pad_against_the_simulator_truth(sim_map):
    from orchardmap.simulate.truth import true_ground_z, true_plant_area_density

    _, m, sim = sim_map
    t = m.ray_voxels()
    c = (np.stack([t["i"], t["j"], t["k"]], axis=1) + 0.5) * m.voxel_m
    hag = c[:, 2] - true_ground_z(sim, c[:, 0], c[:, 1], frame=m)
    zone = (t["state"] != STATE_UNOBSERVED) & (hag > 0.55) & (t["pulses"] >= 5)
    zone &= (t["pulses"] >= 20) | (t["count"] > 0)
    idx = np.flatnonzero(zone)
    idx = np.sort(np.random.default_rng(0).choice(idx, min(idx.size, 6000), replace=False))
    truth = true_plant_area_density(sim, m.voxel_m, t["i"][idx], t["j"][idx], t["k"][idx],
                                    frame=m)
    est = t["pad_m2_m3"][idx].astype(np.float64)
    r2 = 1 - np.sum((est - truth) ** 2) / np.sum((truth - truth.mean()) ** 2)
    assert r2 >= 0.7
    plant = truth > 0
    # summed plant area of the sampled crown voxels: the cap at 5 m²/m³ (true PAD reaches 6)
    # takes a few per cent off, no more
    assert est[plant].sum() / truth[plant].sum() == pytest.approx(0.95, abs=0.07)


def test_decoder_hands_out_no_return_firings():
    """Distance 0 and returns beyond the kept range come out as firings with a time and a unit
    direction: the direction of the same slot's return when it has one."""
    import warnings

    from orchardmap.sensors import make_decoder
    from orchardmap.sensors.rs16 import encode_msop

    n = 120  # packets: 1440 blocks, over two frames at 10 Hz
    t0 = 1_663_210_800.0
    az = (np.arange(n * 12).reshape(n, 12) * 20) % 36000
    rng = np.random.default_rng(0)
    dist = np.full((n, 12, 32), int(10.0 / 0.005), np.uint16)
    none = rng.random(dist.shape) < 0.3
    far = (~none) & (rng.random(dist.shape) < 0.1)
    dist_nr = np.where(none, 0, np.where(far, int(25.0 / 0.005), dist)).astype(np.uint16)
    inten = np.full(dist.shape, 50, np.uint8)
    times = t0 + np.arange(n) * 1.2e-3

    def decode(d, **opts):
        pk = encode_msop(times, az, d, inten)
        dec = make_decoder("rs16", columns=("x", "y", "z", "time_s", "range_m"),
                           keep_range_m=(0.2, 20.0), **opts)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            frames = []
            for i in range(n):
                frames += dec.feed(times[i], bytes(pk[i]))
            frames += dec.finish()
        return frames, dec

    full, _ = decode(dist)
    part, dec = decode(dist_nr, no_returns=True)
    nr_t = np.concatenate([f.no_return_time_s for f in part])
    nr_d = np.concatenate([f.no_return_dir for f in part])
    assert nr_t.size == int(none.sum() + far.sum()) == dec.stats["no_return"]
    np.testing.assert_allclose(np.linalg.norm(nr_d, axis=1), 1.0, atol=1e-5)
    # the same firings' returns in the all-return decode: same times, directions along them
    ft = np.concatenate([f["time_s"] for f in full])
    fx = np.column_stack([np.concatenate([f[c] for f in full]) for c in "xyz"])
    order = np.argsort(ft, kind="stable")
    pos = order[np.minimum(np.searchsorted(ft[order], nr_t), ft.size - 1)]
    assert np.all(ft[pos] == nr_t)
    unit = fx[pos] / np.linalg.norm(fx[pos], axis=1)[:, None]
    assert np.max(np.linalg.norm(unit - nr_d, axis=1)) < 0.01  # the optical-centre offset
    # without the option nothing rides along
    plain, _ = decode(dist_nr)
    assert sum(f.no_return_time_s.size for f in plain) == 0


def test_default_slab_keeps_every_plant_voxel_and_counts_canopy_above_it(sim_small, caplog):
    """The default slab (rays walked to 3.5 m over the LiDAR) clips by geometry: on the small
    drive (trees to 4.5 m, LiDAR 1.5 m up) every voxel with a hit at 5 m gets the same sums
    to the bit, and only voxels above the crowns drop out. A slab below the crowns leaves
    occupied voxels without rays: the summary counts them and the build warns."""
    import logging

    from orchardmap.build import run_build
    from orchardmap.config import BuildConfig, merge_overrides
    from orchardmap.voxels import pack_keys

    assert BuildConfig().voxels.ray_above_m == 3.5

    def build(above_m):
        cfg = merge_overrides(BuildConfig(), {"voxels": {"ray_above_m": above_m}})
        res = run_build(sim_small / "scan.pcap", config=cfg, max_frames=50)
        ((_, vm),) = res.maps.items()
        return res.summary, vm

    s35, m35 = build(3.5)
    s50, m50 = build(5.0)
    t35, t50 = m35.ray_voxels(), m50.ray_voxels()
    k35 = pack_keys(t35["i"], t35["j"], t35["k"])
    k50 = pack_keys(t50["i"], t50["j"], t50["k"])
    hit = t50["hits"] > 0
    pos = np.searchsorted(k35, k50[hit])
    assert np.array_equal(k35[pos], k50[hit])
    for c in ("hits", "pulses", "path_m", "path_hit_m"):
        assert t35[c][pos].tobytes() == t50[c][hit].tobytes(), c
    assert 0.6 * k50.size < k35.size < 0.95 * k50.size  # the voxels over the crowns are gone
    assert s35["voxels"]["0.25"]["occupied_unobserved"] == s50["voxels"]["0.25"][
        "occupied_unobserved"] == int(np.count_nonzero(m35.pulses < 5))
    with caplog.at_level(logging.WARNING, logger="orchardmap.build"):
        s05, m05 = build(0.5)  # rays walked to 0.5 m over the LiDAR only: crowns cut
    n = s05["voxels"]["0.25"]["occupied_unobserved"]
    assert n == int(np.count_nonzero(m05.pulses < 5)) > 0.05 * len(m05)
    assert any("occupied voxels" in r.getMessage() and "ray_above_m" in r.getMessage()
               for r in caplog.records)
