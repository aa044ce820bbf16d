"""Rays through voxels: per-voxel hits, pulses and path length, and the density estimators.

Every LiDAR firing is a ray from the LiDAR origin at its own pose to its return (or, for a
firing with no return, to the range filter's maximum). Walking each ray through the voxel grid
(Amanatides & Woo's 3-D DDA) gives, per voxel, sums that add across frames, passes and drives:

- ``pulses``: rays that entered the voxel (the ray ending there included),
- ``hits``: rays that ended there on a plant return (ground returns end a ray without a hit),
- ``path_m``: total ray length inside the voxel (for a ray ending there, up to the return),
- ``path_hit_m``: the part of ``path_m`` of the rays that ended there on a hit.

From these, :func:`attenuation_fpl_per_m` is the bias-corrected free-path maximum-likelihood
attenuation of Pimont et al. (2018) as AMAPVox computes it, :func:`pad_m2_m3` the plant area
density ``λ / G`` and :func:`transmittance` the fraction of entering rays that left the voxel.

The walk is the expensive part of a build with rays (tens of voxels per firing, hundreds of
thousands of firings a second of driving), so it is compiled: :func:`_walk_py` in C
(``orchardmap/_walk.c``, built at install; the same sums to the bit, and no numba start-up for
a build), or numba's compilation of it where the extension was not built. It is clipped to the
region that can hold canopy: a height slab around the LiDAR (``below_m`` under it, ``above_m``
over it) and a horizontal reach from it. Clipping is geometric, never by outcome, so it removes
observations but biases no estimate; a ray clipped before its return does not count the hit.

Rays are summed in a dense grid around the vehicle (a window a few metres long, flat memory),
whose touched voxels are flushed into sorted sparse sums (:class:`RaySums`) as the vehicle
moves on; memory grows with the voxels rays reached, not with the drive's length.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

from orchardmap.errors import InputError
from orchardmap.sparse_sums import SparseSums

__all__ = [
    "G_SPHERICAL",
    "RaySums",
    "attenuation_fpl_per_m",
    "pad_m2_m3",
    "pad_uncapped_m2_m3",
    "transmittance",
    "walk_rays",
]

#: Projection coefficient of a spherical leaf angle distribution.
G_SPHERICAL = 0.5

_BITS = 21
_OFF = 1 << (_BITS - 1)
#: voxels of the ray window scanned at a time when it goes into the sparse sums: the touched
#: ones among them (keys and values, about 70 bytes each) and the scan's index, 2.3 MB at most;
#: a whole window at once was 8-9 MB at 0.25 m and 17 MB of index alone at 0.1 m
_FLUSH_VOXELS = 1 << 15

_walk = None  # the walk add_timed calls (:func:`_kernel`)
_numba_walk = None


@contextlib.contextmanager
def _scipy_hidden():
    """Hide scipy from imports for the block, unless it is imported already.

    numba imports scipy when it is imported (a version check) and again when its first compiled
    call sets up the CPU target: ``numba.np.arraymath`` imports ``scipy.linalg.cython_blas``
    to learn whether ``np.convolve`` / ``np.correlate`` may call BLAS (else it uses a loop of
    its own). No kernel here uses either, a build without rays imports no scipy at all, and
    that import is 0.25-0.4 s of CPU, a third to a half of what loading the cached walk costs
    a process. numba's linear algebra imports scipy when a kernel using it is compiled, after
    this block, so nothing else changes.
    """
    import sys

    if "scipy" in sys.modules:
        yield
        return
    sys.modules["scipy"] = None  # import scipy... raises ImportError
    try:
        yield
    finally:
        if "scipy" in sys.modules and sys.modules["scipy"] is None:
            del sys.modules["scipy"]


_WALK_SIGNATURE = ("UniTuple(int64, 4)(float64[::1], float64, float64, float64[:, ::1], "
                   "float64[:, :], boolean[::1], float64, float64, float64, float64, float64, "
                   "int64[::1], int64[::1], float32[::1], float32[::1])")


def _kernel():
    """The compiled walk :meth:`RaySums.add_timed` calls: the C extension's
    (``orchardmap._walk.walk``) where it was built, else numba's (:func:`_numba_kernel`)."""
    global _walk
    if _walk is None:
        try:
            from orchardmap._walk import walk
        except ImportError:
            walk = _numba_kernel()
        _walk = walk
    return _walk


def _numba_kernel():
    """The walk compiled by numba (cached on disk); compiled or loaded on first use.

    The first compiled function of a process sets up numba's typing and target (and loads the
    walk from the disk cache). It is made here, for the one signature :meth:`RaySums.add_timed`
    calls, while scipy is hidden (:func:`_scipy_hidden`).
    """
    global _numba_walk
    if _numba_walk is None:
        with _scipy_hidden():
            from numba import njit

            # numpy's error model: no zero-division checks (every division is guarded)
            # one signature, loaded eagerly: the ends in any layout (the georeferencing gives
            # them column-major), so no batch is copied to suit the kernel
            walk = njit(_WALK_SIGNATURE, cache=True, nogil=True, error_model="numpy")(_walk_py)
        _numba_walk = walk
    return _numba_walk


def warm_up() -> None:
    """Load the compiled walk now (without the C extension: numba's start-up), e.g. before a
    build starts its threads."""
    _kernel()


def _walk_py(time_s, k0, kdt, kb, end, hit, below_m, above_m, reach_m, voxel_m, lim_m, lo,
             shape, acc_pp, acc_hh):  # pragma: no cover - compiled by numba
    """DDA walk of rays ``org[r] → end[r]`` into the dense grid ``lo + [0, shape)``.

    ``orchardmap/_walk.c`` is this function in C, operation for operation: a change here is a
    change there (tests/test_rays.py compares their sums bit for bit, both of its builds). It
    refuses (ValueError) a grid this function walks: ``lo`` beyond ±2**50 cells on an axis
    (and no knot, or ``shape`` beyond 2**40 cells); :meth:`RaySums._place` keeps ``lo`` and
    ``lo + shape`` within ±2**20 cells, so a build never meets those limits.

    The origin of ray r is ``kb`` (K, 3) interpolated linearly at ``time_s[r]`` on the uniform
    knots ``k0 + kdt * [0, K)`` (the LiDAR origin of the georeferencing); end: (N, 3) float64
    row-frame metres; hit: (N,) bool (the end is a plant return). The ray is cut to the
    height slab ``[z_origin - below_m, z_origin + above_m]``, at ``reach_m`` horizontal
    distance and at the grid box. Adds to ``acc_pp`` (float32, flat: cell c of the C order of
    ``shape`` holds pulses at 2c and path_m at 2c + 1, so every voxel step writes 8 bytes) and
    ``acc_hh`` (the same layout for hits and path_hit_m: the ray's last voxel on a hit).
    A ray whose time is not finite or whose end is not inside ``±lim_m`` on every axis (NaN
    included) is skipped, as if it were not in the batch. Returns (voxel steps, rays cut
    before their end, rays skipped, hits among the rays not skipped).
    """
    n = end.shape[0]
    nk = kb.shape[0]
    inv = 1.0 / voxel_m
    nx, ny, nz = shape[0], shape[1], shape[2]
    lx, ly, lz = lo[0], lo[1], lo[2]
    bx0, by0, bz0 = lx * voxel_m, ly * voxel_m, lz * voxel_m
    bx1, by1, bz1 = (lx + nx) * voxel_m, (ly + ny) * voxel_m, (lz + nz) * voxel_m
    syz = ny * nz
    # unsigned compares: a step below 0 wraps to a huge value, one test per bound
    unx, uny, unz = np.uint64(nx), np.uint64(ny), np.uint64(nz)
    steps = 0
    cut = 0
    skipped = 0
    hits = 0
    big = 1e300
    for r in range(n):
        exr, eyr, ezr = end[r, 0], end[r, 1], end[r, 2]
        if not (abs(exr) < lim_m and abs(eyr) < lim_m and abs(ezr) < lim_m
                and math.isfinite(time_s[r])):
            skipped += 1
            continue
        if hit[r]:
            hits += 1
        u = (time_s[r] - k0) / kdt
        ki = int(math.floor(u))
        if ki < 0:
            ki = 0
        if ki > nk - 2:
            ki = nk - 2
        if ki < 0:
            ox, oy, oz = kb[0, 0], kb[0, 1], kb[0, 2]
        else:
            f = u - ki
            ox = kb[ki, 0] + f * (kb[ki + 1, 0] - kb[ki, 0])
            oy = kb[ki, 1] + f * (kb[ki + 1, 1] - kb[ki, 1])
            oz = kb[ki, 2] + f * (kb[ki + 1, 2] - kb[ki, 2])
        z_lo = oz - below_m
        z_hi = oz + above_m
        dx, dy, dz = exr - ox, eyr - oy, ezr - oz
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not (length > 0.0):
            continue
        t1 = 1.0
        if dz > 0.0:
            t1 = min(t1, (z_hi - oz) / dz, (bz1 - oz) / dz)
        elif dz < 0.0:
            t1 = min(t1, (z_lo - oz) / dz, (bz0 - oz) / dz)
        h = math.sqrt(dx * dx + dy * dy)
        if h * t1 > reach_m:
            t1 = reach_m / h
        if dx > 0.0:
            t1 = min(t1, (bx1 - ox) / dx)
        elif dx < 0.0:
            t1 = min(t1, (bx0 - ox) / dx)
        if dy > 0.0:
            t1 = min(t1, (by1 - oy) / dy)
        elif dy < 0.0:
            t1 = min(t1, (by0 - oy) / dy)
        if not (t1 > 0.0):
            continue
        clipped = t1 < 1.0
        if clipped:
            cut += 1
        ix = int(math.floor(ox * inv))
        iy = int(math.floor(oy * inv))
        iz = int(math.floor(oz * inv))
        cx, cy, cz = ix - lx, iy - ly, iz - lz
        if cx < 0 or cy < 0 or cz < 0 or cx >= nx or cy >= ny or cz >= nz:
            continue
        # the end voxel's cell (-1 when outside the grid, or when the ray is clipped)
        end_cell = -1
        if not clipped:
            ex = int(math.floor(exr * inv)) - lx
            ey = int(math.floor(eyr * inv)) - ly
            ez = int(math.floor(ezr * inv)) - lz
            if 0 <= ex < nx and 0 <= ey < ny and 0 <= ez < nz:
                end_cell = (ex * ny + ey) * nz + ez
        if dx > 0.0:
            tdx = voxel_m / abs(dx)
            tmx = ((ix + 1) * voxel_m - ox) / dx
            sx = 1
            dcx = syz
        elif dx < 0.0:
            tdx = voxel_m / abs(dx)
            tmx = (ix * voxel_m - ox) / dx
            sx = -1
            dcx = -syz
        else:
            tdx = big
            tmx = big
            sx = -1
            dcx = -syz
        if dy > 0.0:
            tdy = voxel_m / abs(dy)
            tmy = ((iy + 1) * voxel_m - oy) / dy
            sy = 1
            dcy = nz
        elif dy < 0.0:
            tdy = voxel_m / abs(dy)
            tmy = (iy * voxel_m - oy) / dy
            sy = -1
            dcy = -nz
        else:
            tdy = big
            tmy = big
            sy = -1
            dcy = -nz
        if dz > 0.0:
            tdz = voxel_m / abs(dz)
            tmz = ((iz + 1) * voxel_m - oz) / dz
            sz = 1
        elif dz < 0.0:
            tdz = voxel_m / abs(dz)
            tmz = (iz * voxel_m - oz) / dz
            sz = -1
        else:
            tdz = big
            tmz = big
            sz = -1
        cell = (cx * ny + cy) * nz + cz
        t = 0.0
        inside = True
        cx0, cy0, cz0 = cx, cy, cz
        # The axis the ray crosses next is as good as random from step to step, and its
        # branches are what the walk costs. One decision tree (two compares, then the step
        # of that axis in a branch of its own) predicts better than choosing the axis with
        # two compares and then branching again on it: 0.88x the walk's CPU, the same
        # choices (ties as before: x before y before z). The ray's last voxel is added after
        # the loop, and the voxel steps are counted from the cell moves.
        while True:
            if tmy < tmx:
                if tmz < tmy:
                    tn = tmz
                    if tn >= t1 or cell == end_cell:
                        break
                    seg = (tn - t) * length
                    if seg < 0.0:
                        seg = 0.0
                    uc = np.uint64(2 * cell)
                    acc_pp[uc] += 1.0
                    acc_pp[uc + np.uint64(1)] += seg
                    t = tn
                    cz += sz
                    if np.uint64(cz) >= unz:
                        inside = False
                        break
                    cell += sz
                    tmz += tdz
                else:
                    tn = tmy
                    if tn >= t1 or cell == end_cell:
                        break
                    seg = (tn - t) * length
                    if seg < 0.0:
                        seg = 0.0
                    uc = np.uint64(2 * cell)
                    acc_pp[uc] += 1.0
                    acc_pp[uc + np.uint64(1)] += seg
                    t = tn
                    cy += sy
                    if np.uint64(cy) >= uny:
                        inside = False
                        break
                    cell += dcy
                    tmy += tdy
            else:
                if tmz < tmx:
                    tn = tmz
                    if tn >= t1 or cell == end_cell:
                        break
                    seg = (tn - t) * length
                    if seg < 0.0:
                        seg = 0.0
                    uc = np.uint64(2 * cell)
                    acc_pp[uc] += 1.0
                    acc_pp[uc + np.uint64(1)] += seg
                    t = tn
                    cz += sz
                    if np.uint64(cz) >= unz:
                        inside = False
                        break
                    cell += sz
                    tmz += tdz
                else:
                    tn = tmx
                    if tn >= t1 or cell == end_cell:
                        break
                    seg = (tn - t) * length
                    if seg < 0.0:
                        seg = 0.0
                    uc = np.uint64(2 * cell)
                    acc_pp[uc] += 1.0
                    acc_pp[uc + np.uint64(1)] += seg
                    t = tn
                    cx += sx
                    if np.uint64(cx) >= unx:
                        inside = False
                        break
                    cell += dcx
                    tmx += tdx
        if inside:
            seg = (t1 - t) * length
            if seg < 0.0:
                seg = 0.0
            uc = np.uint64(2 * cell)
            acc_pp[uc] += 1.0
            acc_pp[uc + np.uint64(1)] += seg
            if hit[r] and not clipped:
                acc_hh[uc] += 1.0
                acc_hh[uc + np.uint64(1)] += seg
        steps += abs(cx - cx0) + abs(cy - cy0) + abs(cz - cz0) + (1 if inside else 0)
    return steps, cut, skipped, hits


def walk_rays(origin_row, end_row, hit, voxel_m: float, *, below_m: float = 1e9,
              above_m: float = 1e9, reach_m: float = 1e9):
    """Walk rays through a voxel grid and return their sparse per-voxel sums.

    A convenience around the compiled walk for tests and one-off use (the build streams
    through :class:`RaySums`).

    Parameters
    ----------
    origin_row, end_row : ndarray, shape (N, 3)
        Ray starts (LiDAR origin) and ends (return, or the range limit), row frame, metres.
    hit : ndarray of bool, shape (N,)
        The ray ends on a plant return (counts a hit in its last voxel).
    voxel_m : float
        Voxel edge, metres.
    below_m, above_m, reach_m : float
        Clip each ray to ``z_origin - below_m <= z <= z_origin + above_m`` and to ``reach_m``
        horizontal distance from its origin.

    Returns
    -------
    dict
        ``i, j, k`` (int32), ``hits, pulses`` (uint32), ``path_m, path_hit_m`` (float64), one
        entry per voxel any ray entered, sorted by (i, j, k).
    """
    org = np.asarray(origin_row, np.float64)
    end = np.asarray(end_row, np.float64)
    if org.size and end.shape == org.shape:
        # a window just large enough for these rays
        d = end - org
        reach_m = min(reach_m, float(np.hypot(d[:, 0], d[:, 1]).max()) + voxel_m)
        below_m = min(below_m, float(max(-d[:, 2].min(), 0.0)) + voxel_m)
        above_m = min(above_m, float(max(d[:, 2].max(), 0.0)) + voxel_m)
        span = org.max(axis=0) - org.min(axis=0)
        window_m = float(max(span.max(), voxel_m))
    else:
        window_m = 1.0
    s = RaySums(voxel_m, below_m=below_m, above_m=above_m, reach_m=reach_m, window_m=window_m)
    s.add(org, end, hit)
    return s.result()


class RaySums:
    """Streaming per-voxel ray sums (``hits, pulses, path_m, path_hit_m``) in the row frame.

    Parameters
    ----------
    voxel_m : float
        Voxel edge, metres.
    below_m, above_m : float
        Height slab walked around each ray's origin (the LiDAR), metres below / above it.
    reach_m : float
        Horizontal distance from the origin beyond which a ray is not walked, metres.
    window_m : float
        The dense grid follows the vehicle: it is flushed to the sparse sums when a ray's
        origin is more than this far (horizontally) from where the grid was placed.

    Notes
    -----
    Memory: the dense window (``(2 (reach + window) / voxel)² · (slab / voxel)`` voxels of 16
    bytes) plus 32 bytes per voxel any ray reached.
    """

    def __init__(self, voxel_m: float, *, below_m: float = 3.0, above_m: float = 5.0,
                 reach_m: float = 10.0, window_m: float = 2.0) -> None:
        voxel_m = float(voxel_m)
        if not (voxel_m > 0 and math.isfinite(voxel_m)):
            raise InputError(f"voxel_m must be a positive number; got {voxel_m}")
        self.voxel_m = voxel_m
        self.below_m = float(below_m)
        self.above_m = float(above_m)
        self.reach_m = float(reach_m)
        self.window_m = float(window_m)
        self._grid = None  # (lo (3,) int64, shape (3,) int64, anchor (3,), arrays)
        # hits, pulses, path_m, path_hit_m per voxel: sorted blocks, added to in place
        self._sums = SparseSums((np.uint32, np.uint32, np.float64, np.float64))
        self.stats = {"rays": 0, "rays_hit": 0, "rays_cut": 0, "voxel_steps": 0,
                      "rays_skipped_out_of_range": 0, "flushes": 0}

    # ------------------------------------------------------------------ input
    def add(self, origin_row, end_row, hit) -> int:
        """Walk a batch of rays (shapes as in :func:`walk_rays`); returns the voxel steps."""
        org = np.ascontiguousarray(origin_row, np.float64)
        if org.ndim != 2 or org.shape[1] != 3:
            raise InputError(f"ray origins must have shape (N, 3); got {org.shape}")
        # each ray its own knot: the interpolation at integer times gives the origins exactly
        return self.add_timed(np.arange(org.shape[0], dtype=np.float64), 0.0, 1.0, org,
                              end_row, hit)

    def add_timed(self, time_s, knot0_s: float, knot_dt_s: float, knot_origin_row, end_row,
                  hit) -> int:
        """Walk rays whose origins move with time: ``knot_origin_row`` (K, 3) are the LiDAR
        origins (row frame, metres) at the uniform knots ``knot0_s + knot_dt_s * [0, K)``,
        ray r starts at their linear interpolation at ``time_s[r]`` and ends at
        ``end_row[r]``. Returns the voxel steps."""
        kb = np.ascontiguousarray(knot_origin_row, np.float64)
        # any layout: the walk reads the ends through their strides (no copy of the batch)
        end = np.asarray(end_row, np.float64)
        t = np.ascontiguousarray(time_s, np.float64).reshape(-1)
        if end.ndim != 2 or end.shape[1] != 3 or kb.ndim != 2 or kb.shape[1] != 3 or not kb.size:
            raise InputError(f"ray ends and origins must have shape (N, 3); got {end.shape} "
                             f"and {kb.shape}")
        hit = np.ascontiguousarray(hit, np.bool_).reshape(-1)
        if not (knot_dt_s > 0):
            raise InputError(f"knot spacing must be positive; got {knot_dt_s} s")
        if hit.shape[0] != end.shape[0] or t.shape[0] != end.shape[0]:
            raise InputError(f"{hit.shape[0]} hit flags and {t.shape[0]} times for "
                             f"{end.shape[0]} rays")
        if end.shape[0] == 0:
            return 0
        # the walk's one signature takes writeable arrays: a read-only input (a memory-mapped
        # file, a broadcast view, zero-copy Arrow data) is copied once
        kb, end, t, hit = (a if a.flags.writeable else a.copy() for a in (kb, end, t, hit))
        v = self.voxel_m
        lim = float(_OFF - 1) * v
        if not (np.abs(kb).max() < lim):
            self.stats["rays_skipped_out_of_range"] += int(end.shape[0])
            return 0
        self._place(kb)
        lo, shape, _, (acc_pp, acc_hh) = self._grid
        # rays with an end past the key limit or a time that is not finite are skipped (and
        # counted) by the walk itself
        steps, cut, skipped, hits = _kernel()(
            t, float(knot0_s), float(knot_dt_s), kb, end, hit, self.below_m, self.above_m,
            self.reach_m, v, lim, lo, shape, acc_pp.reshape(-1), acc_hh.reshape(-1))
        self.stats["rays"] += int(end.shape[0] - skipped)
        self.stats["rays_hit"] += int(hits)
        self.stats["rays_cut"] += int(cut)
        self.stats["rays_skipped_out_of_range"] += int(skipped)
        self.stats["voxel_steps"] += int(steps)
        return int(steps)

    def _place(self, org: np.ndarray) -> None:
        """Make sure the dense grid covers these origins' slabs and reach (flush if not)."""
        omin, omax = org.min(axis=0), org.max(axis=0)
        if self._grid is not None:
            _, _, (a_lo, a_hi), _ = self._grid
            if np.all(omin >= a_lo) and np.all(omax <= a_hi):
                return
            self.flush()
        v = self.voxel_m
        w = min(self.window_m, 1e4)
        # origins may wander ``w`` horizontally and ``w / 4`` vertically before a flush
        a_lo = np.array([omin[0] - w, omin[1] - w, omin[2] - w / 4])
        a_hi = np.array([omax[0] + w, omax[1] + w, omax[2] + w / 4])
        reach = min(self.reach_m, 1e4)
        box_lo = a_lo - np.array([reach, reach, min(self.below_m, 1e4)])
        box_hi = a_hi + np.array([reach, reach, min(self.above_m, 1e4)])
        lo = np.floor(box_lo / v).astype(np.int64)
        hi = np.floor(box_hi / v).astype(np.int64) + 1
        lo = np.maximum(lo, -_OFF)
        hi = np.minimum(hi, _OFF)
        shape = hi - lo
        n = int(np.prod(shape))
        if n > 200_000_000:
            raise InputError(f"ray window of {tuple(shape.tolist())} voxels at {v} m is too "
                             "large; lower voxels.ray_reach_m or the slab")
        # float32 sums: counts are exact to 2**24 rays per voxel and window. Pulses and path
        # apart from hits and hit path: each voxel step touches 8 bytes, and the half of the
        # window every step runs through fits the caches twice as well
        self._grid = (lo, shape, (a_lo, a_hi),
                      (np.zeros((n, 2), np.float32), np.zeros((n, 2), np.float32)))

    def flush(self) -> None:
        """Move the dense window's touched voxels into the sparse sums."""
        if self._grid is None:
            return
        lo, shape, _, (acc_pp, acc_hh) = self._grid
        self._grid = None
        self.stats["flushes"] += 1
        # keys ascending (C order of the grid) and distinct: added in place where held, no
        # pending copies of the window (a voxel is in a dozen windows) and no merge of the
        # whole map (orchardmap.sparse_sums). The window is scanned in slices of
        # _FLUSH_VOXELS voxels and its touched voxels added slice by slice: each key is in one
        # slice, so the sums are the same, and the temporaries are a slice's, not the window's
        n = acc_pp.shape[0]
        for s in range(0, n, _FLUSH_VOXELS):
            part = np.flatnonzero(acc_pp[s:s + _FLUSH_VOXELS, 0])
            if part.size == 0:
                continue
            part += s
            rest, ck = np.divmod(part, shape[2])
            ci, cj = np.divmod(rest, shape[1])
            keys = (((ci + lo[0] + _OFF) << (2 * _BITS)) | ((cj + lo[1] + _OFF) << _BITS)
                    | (ck + lo[2] + _OFF))
            pp, hh = acc_pp[part], acc_hh[part]
            vals = (hh[:, 0].astype(np.uint32), pp[:, 0].astype(np.uint32),
                    pp[:, 1].astype(np.float64), hh[:, 1].astype(np.float64))
            self._sums.add(keys, vals)

    # ------------------------------------------------------------------ output
    @property
    def memory_bytes(self) -> int:
        """Bytes of the sparse sums and the dense window."""
        n = self._sums.nbytes
        if self._grid is not None:
            n += sum(a.nbytes for a in self._grid[3])
        return int(n)

    def sparse(self) -> tuple[np.ndarray, list[np.ndarray]]:
        """Packed voxel keys (sorted, int64, as :func:`orchardmap.voxels.pack_keys`) and
        ``[hits, pulses, path_m, path_hit_m]``, everything so far."""
        self.flush()
        return self._sums.arrays()

    def set_sparse(self, keys: np.ndarray, vals) -> None:
        """Hold exactly these sums (``keys`` sorted and distinct; values as :meth:`sparse`),
        after flushing the window."""
        self.flush()
        self._sums.set(keys, vals)

    def result(self) -> dict:
        """The sums as columns (see :func:`walk_rays`)."""
        from orchardmap.voxels import unpack_keys

        keys, (h, p, pm, ph) = self.sparse()
        i, j, k = unpack_keys(keys)
        return {"i": i, "j": j, "k": k, "hits": h, "pulses": p, "path_m": pm, "path_hit_m": ph}


# ---------------------------------------------------------------------- estimators
def attenuation_fpl_per_m(hits, pulses, path_m, path_hit_m) -> np.ndarray:
    """Bias-corrected free-path maximum-likelihood attenuation λ (1/m) per voxel.

    Pimont, F., Allard, D., Soma, M., Dupuy, J.-L. (2018). Estimators and confidence intervals
    for plant area density at voxel scale with T-LiDAR. *Remote Sensing of Environment* 215,
    343–370; the estimator AMAPVox names ``attenuation_FPL_unbiasedMLE``. With every beam of
    unit section (one ray per firing, single return), AMAPVox's sums reduce to::

        λ = N_I / Σz  −  Σ_{i ∈ I} z_i / (Σz)²

    where ``N_I`` is the number of rays intercepted in the voxel (``hits``), ``Σz`` the free
    path of all rays inside it (``path_m``; for an intercepted ray, up to the return) and
    ``Σ_{i∈I} z_i`` that of the intercepted ones (``path_hit_m``). The first term is the
    (biased) MLE of an exponential free path with censoring; the second removes its
    first-order bias (for equal paths ``z`` it is the familiar factor ``1 − 1/N``).

    Parameters
    ----------
    hits, pulses, path_m, path_hit_m : array_like, same shape
        The voxel sums.

    Returns
    -------
    ndarray of float64
        λ in 1/m; NaN where no ray entered (``pulses == 0`` or no path).
    """
    h = np.asarray(hits, np.float64)
    p = np.asarray(pulses, np.float64)
    z = np.asarray(path_m, np.float64)
    zh = np.asarray(path_hit_m, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = h / z - zh / (z * z)
    return np.where((p > 0) & (z > 0), np.maximum(lam, 0.0), np.nan)


def pad_m2_m3(hits, pulses, path_m, path_hit_m, *, g: float = G_SPHERICAL,
              max_pad: float = 5.0, min_pulses: int = 5) -> np.ndarray:
    """Plant area density ``λ / G`` (m²/m³), capped at ``max_pad``, NaN below ``min_pulses``.

    ``G = 0.5`` is the projection of a spherical (random) leaf angle distribution; the cap and
    the minimum number of pulses are AMAPVox's defaults (``pad.max = 5``, ``pulse.min = 5``).
    """
    lam = attenuation_fpl_per_m(hits, pulses, path_m, path_hit_m)
    pad = np.minimum(lam / float(g), float(max_pad))
    return np.where(np.asarray(pulses) >= int(min_pulses), pad, np.nan)


def pad_uncapped_m2_m3(hits, pulses, path_m, path_hit_m, *, g: float = G_SPHERICAL,
                       min_pulses: int = 5) -> np.ndarray:
    """Plant area density ``λ / G`` (m²/m³) without the cap, NaN below ``min_pulses``: the
    estimate to add up over many voxels (plant area of a tree, a block: ``Σ pad · voxel
    volume``).

    The bias-corrected free-path estimator is unbiased in the mean at any number of pulses
    (from two) and stays finite when every ray that entered a voxel stopped in it, because it
    divides by the path the rays travelled, never by a transmittance. The cap of
    :func:`pad_m2_m3` bounds a single voxel's noise for display and lookups, but it cuts the
    upper tail of every voxel's spread: a sum of capped values loses the area of the voxels
    denser than the cap and, below it, loses more the fewer rays a voxel got (the faster the
    drive). The uncapped estimates add up to an unbiased total whatever the driving speed.
    """
    lam = attenuation_fpl_per_m(hits, pulses, path_m, path_hit_m)
    return np.where(np.asarray(pulses) >= int(min_pulses), lam / float(g), np.nan)


def transmittance(hits, pulses) -> np.ndarray:
    """Fraction of the rays entering a voxel that left it, ``1 − hits / pulses``; NaN unseen."""
    h = np.asarray(hits, np.float64)
    p = np.asarray(pulses, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(p > 0, 1.0 - h / p, np.nan)
