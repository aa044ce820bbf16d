"""Sparse voxel map in the row frame: streaming accumulator, the map file, lookups.

Grid: fixed, anchored at the ENU origin of the map, in the row frame (metres):
``(i, j, k) = floor(p_row / voxel_m)``; voxel ``(i, j, k)`` spans
``[i, i + 1) * voxel_m`` in x_row and likewise in y and z. Maps with the same origin and row
angle line up voxel for voxel.

:class:`VoxelAccumulator` takes points chunk by chunk (a frame at a time) and keeps per
occupied voxel: point count, intensity sum, distinct frames and passes that saw it, and the
lowest / highest point. Memory grows with the number of occupied voxels, not with points:
each chunk is reduced to its distinct voxels (one sort of int64 codes), the voxels the map
already holds are updated in place (a binary search in its sorted keys), and the new ones are
merged into the sorted key arrays once they add up to twice as many entries as the map holds.

:class:`VoxelMap` is the finished map; :meth:`VoxelMap.save` writes one Parquet file with the
columns and the ``orchardmap`` JSON metadata of ``docs/architecture.md``, readable with plain
pyarrow or pandas.
"""

from __future__ import annotations

import json
import logging
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchardmap import __version__
from orchardmap.errors import InputError
from orchardmap.sparse_sums import SparseSums, block_keys

__all__ = [
    "FORMAT_VERSION",
    "KEY_LIMIT",
    "RAY_COLUMNS",
    "STATE_EMPTY",
    "SUM_COLUMNS",
    "STATE_PLANT",
    "STATE_UNOBSERVED",
    "VoxelAccumulator",
    "VoxelMap",
    "map_info",
    "merge_maps",
    "pack_keys",
    "unpack_keys",
    "voxel_indices",
]

logger = logging.getLogger(__name__)

_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
KEY_LIMIT = _OFF
"""Voxel indices must lie in ``[-KEY_LIMIT, KEY_LIMIT)`` (±1 048 576 voxels per axis)."""

#: the point sums' young run: voxels not in their blocks yet, inserted into them when full
_MERGE_MIN = 1 << 11
#: pending pass-through voxels before a merge of :meth:`VoxelAccumulator.add_rays`' counts
_RAY_MERGE_MIN = 1 << 16
_META_FIELDS = {"origin", "row_angle_deg", "frame_definitions", "config", "version",
                "input_sha256", "build_summary", "extra", "ray_params"}

COLUMNS = {
    "i": "int32",
    "j": "int32",
    "k": "int32",
    "count": "uint32",
    "mean_intensity": "float32",
    "frames": "uint32",
    "passes": "uint16",
    "z_min_m": "float32",
    "z_max_m": "float32",
}
"""The map file's columns and their types (``docs/architecture.md``)."""

FORMAT_VERSION = 4
"""Map file format: 1 (no ``format_version`` key) = points only; 2 = with the ray sums;
3 = the same rows and sums in the lean layout of docs/voxel-rays.md (ray-only voxels store
null point statistics, no ``pad_m2_m3`` column, delta and byte-split encodings); 4 = the float
sums as the accumulator holds them (``intensity_sum``, ``path_m``, ``path_hit_m`` in float64),
so maps merged from files are the map built in one go, bit for bit. Older files read with
``intensity_sum = mean_intensity × count`` and their float32 path sums."""

SUM_COLUMNS = {"intensity_sum": "float64"}
"""Sums behind a derived file column (``mean_intensity`` = ``intensity_sum / count``), kept so
maps merge exactly; files before format 4 lack them (recomputed from the derived column)."""

#: point statistics a voxel without points stores as null in a format-3 file, with the value
#: they read back as (what the accumulator and merge_maps give a voxel no point fell in)
_NULL_WITHOUT_POINTS = {"mean_intensity": 0.0, "intensity_sum": 0.0, "frames": 0, "passes": 0,
                        "z_min_m": np.nan, "z_max_m": np.nan}

RAY_COLUMNS = {
    "hits": "uint32",
    "pulses": "uint32",
    "path_m": "float64",
    "path_hit_m": "float64",
}
"""Per-voxel ray sums (``orchardmap.rays``): mergeable by addition (path lengths in float64,
as summed, from format 4 on)."""

#: voxel states (``state`` column, :meth:`VoxelMap.state_at`)
STATE_UNOBSERVED, STATE_EMPTY, STATE_PLANT = 0, 1, 2


def pack_keys(i, j, k) -> np.ndarray:
    """Pack voxel indices into one int64 key whose order is the lexicographic (i, j, k) order.

    Parameters
    ----------
    i, j, k : array_like of int
        Voxel indices, each in ``[-KEY_LIMIT, KEY_LIMIT)``.

    Returns
    -------
    ndarray of int64

    >>> unpack_keys(pack_keys([-3, 0], [2, 5], [1, -1]))[0].tolist()
    [-3, 0]
    """
    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    k = np.asarray(k, dtype=np.int64)
    return ((i + _OFF) << (2 * _BITS)) | ((j + _OFF) << _BITS) | (k + _OFF)


def unpack_keys(keys) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`pack_keys`: ``(i, j, k)`` as int32 arrays."""
    keys = np.asarray(keys, dtype=np.int64)
    i = ((keys >> (2 * _BITS)) & _MASK) - _OFF
    j = ((keys >> _BITS) & _MASK) - _OFF
    k = (keys & _MASK) - _OFF
    return i.astype(np.int32), j.astype(np.int32), k.astype(np.int32)


def voxel_indices(xyz_row: np.ndarray, voxel_m: float) -> np.ndarray:
    """Voxel indices ``floor(p_row / voxel_m)`` of points, int64 array (N, 3).

    >>> voxel_indices(np.array([[0.1, -0.1, 0.25]]), 0.25).tolist()
    [[0, -1, 1]]
    """
    return np.floor(np.asarray(xyz_row, dtype=np.float64) / voxel_m).astype(np.int64)


def _keys_of(x, y, z, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Keys of points and a mask of those inside the key range (others get key -1)."""
    q, ok = _grid_indices(np.column_stack([x, y, z]), voxel_m)
    keys = _pack(q)
    if ok is None:
        return keys, np.ones(keys.shape[0], bool)
    keys[~ok] = -1
    return keys, ok


def _grid_indices(xyz: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Offset voxel indices ``floor(p / voxel_m) + _OFF`` as int64 (3, N), and a mask.

    The mask (None when every point qualifies) marks the finite points inside the key range;
    the others get index 0 and must be dropped by the caller.
    """
    f = np.empty((3, xyz.shape[0]), np.float64)
    np.multiply(xyz.T, 1.0 / voxel_m, out=f)
    np.floor(f, out=f)
    lim = float(_OFF)
    ok = None
    lo, hi = f.min(), f.max()
    if not (lo >= -lim and hi < lim):  # NaN compares False, so non-finite points are out too
        ok = np.all((f >= -lim) & (f < lim), axis=0)
        f[:, ~ok] = 0.0
    f += _OFF
    return f.astype(np.int64), ok


#: queries from which a lookup sorts them first (a binary search of sorted queries walks the
#: map's keys in order, cache-friendly; random ones miss the cache at every step)
_SORT_QUERIES_FROM = 4096


def _search(keys: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``np.searchsorted(keys, q)`` for sorted ``keys``, sorting many queries first."""
    if q.shape[0] < _SORT_QUERIES_FROM:
        return np.searchsorted(keys, q)
    order = np.argsort(q)
    pos = np.empty(q.shape[0], np.intp)
    pos[order] = np.searchsorted(keys, q[order])
    return pos


def _pack(q: np.ndarray) -> np.ndarray:
    return (q[0] << (2 * _BITS)) | (q[1] << _BITS) | q[2]


def _group_starts(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Runs of equal values in a sorted (non-empty) array: mask of each run's first element
    and the positions of those firsts."""
    first = np.empty(a.shape[0], bool)
    first[0] = True
    np.not_equal(a[1:], a[:-1], out=first[1:])
    return first, np.flatnonzero(first)


def _group_sums(values: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Per-run sums of ``values`` (sorted into runs whose last positions are ``ends``): int64
    for integer values, float64 otherwise."""
    cs = np.cumsum(values, dtype=np.int64 if values.dtype.kind in "biu" else np.float64)
    return np.diff(np.r_[cs.dtype.type(0), cs[ends]])


#: bits of a chunk-local voxel number in the sort codes of :func:`_reduce_sorted_codes`
_LOCAL_BITS = 23


def _reduce_sorted_codes(q: np.ndarray, z32: np.ndarray, inten_u8: np.ndarray):
    """One chunk's distinct voxels with count, intensity sum and z range, from one sort.

    Each point becomes one int64 code ``local voxel | z (order-preserving bits) | intensity``,
    so a plain sort of the codes groups the voxels with each voxel's points in z order: the
    lowest and highest z are the first and last of a group, and the intensities read back
    from the low byte. None when the chunk spans more than 2**23 voxels (caller falls back).
    """
    lo = q.min(axis=1)
    span = q.max(axis=1) - lo + 1
    if int(span[0]) * int(span[1]) * int(span[2]) > (1 << _LOCAL_BITS):
        return None
    local = (q[0] - lo[0]) * span[1]
    local += q[1] - lo[1]
    local *= span[2]
    local += q[2] - lo[2]
    zb = z32.view(np.int32).astype(np.int64)
    # IEEE floats sort as sign-magnitude integers: flip the negatives' magnitude bits
    zb ^= (zb >> 31) & 0x7FFFFFFF
    zb += 1 << 31
    code = local << 40
    code |= zb << 8
    code |= inten_u8
    code.sort()
    vox = code >> 40
    m = code.shape[0]
    starts = _group_starts(vox)[1]
    nu = starts.shape[0]
    ends = np.empty_like(starts)
    ends[:-1] = starts[1:]
    ends[-1] = m
    counts = (ends - starts).astype(np.uint32)
    ends -= 1
    isum = np.add.reduceat(code & 0xFF, starts).astype(np.float64)
    # first and last code of each voxel: its lowest and highest z
    zc = (np.concatenate([code[starts], code[ends]]) >> 8) & 0xFFFFFFFF
    zc -= 1 << 31
    zc ^= (zc >> 31) & 0x7FFFFFFF
    zr = zc.astype(np.int32).view(np.float32)
    lv = vox[starts]
    rest, k = np.divmod(lv, span[2])
    i, j = np.divmod(rest, span[1])
    u = (i + lo[0]) << (2 * _BITS)
    u |= (j + lo[1]) << _BITS
    u |= k + lo[2]
    return u, counts, isum, zr[:nu], zr[nu:]


def _reduce_argsort(q: np.ndarray, z32: np.ndarray, inten: np.ndarray):
    """:func:`_reduce_sorted_codes` for any intensity values (argsort and group sums)."""
    keys = _pack(q)
    m = keys.shape[0]
    order = np.argsort(keys)
    ks = keys[order]
    new, starts = _group_starts(ks)
    nu = starts.shape[0]
    # reduceat is slow per segment; bincount and ufunc.at on group numbers are not.
    grp = np.empty(m, np.intp)
    grp[order] = np.cumsum(new) - 1
    counts = np.bincount(grp, minlength=nu).astype(np.uint32)
    isum = np.bincount(grp, weights=np.asarray(inten, np.float64), minlength=nu)
    zmin = np.full(nu, np.inf, np.float32)
    zmax = np.full(nu, -np.inf, np.float32)
    np.minimum.at(zmin, grp, z32)
    np.maximum.at(zmax, grp, z32)
    return ks[starts], counts, isum, zmin, zmax


def _union_sorted(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two sorted, distinct key arrays → their sorted union and where each of ``a`` and
    ``b`` sits in it."""
    if a.size == 0:
        return b, np.zeros(0, np.intp), np.arange(b.size)
    pos = np.searchsorted(a, b)
    hit = pos < a.size
    hit[hit] = a[pos[hit]] == b[hit]
    keys = np.insert(a, pos[~hit], b[~hit])
    return keys, np.searchsorted(keys, a), np.searchsorted(keys, b)


def _add_at(n: int, ia: np.ndarray, a: np.ndarray, ib: np.ndarray, b: np.ndarray,
            dtype) -> np.ndarray:
    """``a`` (at ``ia``) plus ``b`` (at ``ib``) in an array of ``n``; integer counts summed
    in int64 and checked against ``dtype``'s limit."""
    wide = np.int64 if np.issubdtype(np.dtype(dtype), np.integer) else np.float64
    out = np.zeros(n, wide)
    out[ia] = a
    out[ib] += np.asarray(b, wide)
    if wide is np.int64 and n and int(out.max()) > np.iinfo(dtype).max:
        raise InputError(f"a voxel sum passes the {np.dtype(dtype).name} limit "
                         f"({int(out.max())}); build the drive in parts and keep them apart")
    return out.astype(dtype, copy=False)


def _combine_points(cols: list[np.ndarray], pos: np.ndarray, vals: list[np.ndarray]) -> None:
    """A chunk's statistics folded into the held voxels at ``pos`` (distinct positions):
    :data:`_POINT_COLUMNS` order. Counts and intensity sums added, z extremes kept, and a
    frame or pass counted when it is not the voxel's last one (then it is)."""
    count, isum, zmin, zmax, frames, passes, last_frame, last_pass = cols
    v_count, v_isum, v_zmin, v_zmax, _, _, v_frame, v_pass = vals
    count[pos] += v_count
    isum[pos] += v_isum
    zmin[pos] = np.minimum(zmin[pos], v_zmin)
    zmax[pos] = np.maximum(zmax[pos], v_zmax)
    frames[pos] += last_frame[pos] != v_frame
    last_frame[pos] = v_frame
    passes[pos] += last_pass[pos] != v_pass
    last_pass[pos] = v_pass


#: the point sums' columns (after the int64 key), as the accumulator's sorted blocks hold them
_POINT_COLUMNS = {"count": np.uint32, "isum": np.float64, "zmin": np.float32,
                  "zmax": np.float32, "frames": np.uint32, "passes": np.uint32,
                  "last_frame": np.int64, "last_pass": np.int64}
#: the point sums' block: voxels per block (split at twice this), about BLOCK_BYTES
_POINT_BLOCK = block_keys(_POINT_COLUMNS.values())


class VoxelAccumulator:
    """Streaming voxel statistics of row-frame points.

    Parameters
    ----------
    voxel_m : float
        Voxel edge, metres (> 0).

    Notes
    -----
    Distinct frames and passes are counted by remembering, per voxel, the last frame / pass
    that saw it: a frame may be added in several chunks, but the chunks of one frame must
    follow each other (frames in stream order), and likewise for passes. A frame id that
    comes back after other frames is counted again (and warned about once); a pass id that
    comes back to a voxel after another pass saw it (only possible in the one frame where
    two passes meet) is counted again too.

    Memory: 52 bytes per occupied voxel, held in sorted blocks (:class:`SparseSums`): a
    chunk's voxels already held are updated in place, new ones wait in a young run of at most
    ``_MERGE_MIN`` voxels (in buffers made once), and temporaries are bounded by a block, not
    by the map. Plus 12 bytes per voxel any ray crossed when :meth:`add_rays` is used (free
    space included, so that is the large part).

    >>> acc = VoxelAccumulator(0.5)
    >>> acc.add(np.array([[0.1, 0.1, 0.1], [0.2, 0.3, 0.4], [1.1, 0, 0]]), [10, 20, 30], 0, 0)
    3
    >>> acc.add(np.array([[0.3, 0.2, 0.1]]), [30], 1, 0)
    1
    >>> m = acc.finish(min_points=1)
    >>> m.count.tolist(), m.frames.tolist(), m.mean_intensity.tolist()
    ([3, 1], [2, 1], [20.0, 30.0])
    """

    def __init__(self, voxel_m: float) -> None:
        voxel_m = float(voxel_m)
        if not (voxel_m > 0 and math.isfinite(voxel_m)):
            raise InputError(f"voxel_m must be a positive number; got {voxel_m}")
        self.voxel_m = voxel_m
        self._pts = SparseSums(tuple(_POINT_COLUMNS.values()), block=_POINT_BLOCK,
                               young=_MERGE_MIN, combine=_combine_points)
        self._ray_keys = np.zeros(0, np.int64)
        self._ray_count = np.zeros(0, np.uint32)
        self._ray_pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._ray_pending_n = 0
        self._rays_seen = False
        self.rays = None  # RaySums once enable_rays() is called
        self._seen_frames_max = -1
        self._current_frame: int | None = None
        self._warned_order = False
        self.stats = {"points_in": 0, "points_added": 0, "skipped_nonfinite": 0,
                      "skipped_out_of_range": 0, "chunks": 0, "merges": 0, "rays": 0,
                      "ray_samples": 0, "rays_skipped": 0}

    # ------------------------------------------------------------------ input
    def add(self, xyz_row, intensity=None, frame_id: int = 0, pass_id: int = 0) -> int:
        """Add a chunk of points seen by one frame of one pass.

        Parameters
        ----------
        xyz_row : ndarray, shape (N, 3), float
            Points in the row frame, metres.
        intensity : array_like, shape (N,), optional
            Intensity per point (sensor units); zeros when None.
        frame_id : int
            Frame (revolution) the points come from.
        pass_id : int
            Pass (one drive along an alley) the points come from.

        Returns
        -------
        int
            Points added (non-finite ones and those beyond the key range are skipped and
            counted in :attr:`stats`).
        """
        xyz = np.asarray(xyz_row)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise InputError(f"points must have shape (N, 3); got {xyz.shape}")
        n = xyz.shape[0]
        if intensity is None:
            inten = np.zeros(n, np.uint8)
        else:
            # 8-bit intensities (what the sensors send) take the one-sort reduction
            inten = np.asarray(intensity).reshape(-1)
            if inten.dtype != np.uint8:
                inten = inten.astype(np.float64)
            if inten.shape[0] != n:
                raise InputError(f"intensity has {inten.shape[0]} values for {n} points")
        frame_id = int(frame_id)
        pass_id = int(pass_id)
        self._check_order(frame_id)
        self.stats["points_in"] += n
        if n == 0:
            return 0
        q, ok = _grid_indices(xyz, self.voxel_m)
        z = xyz[:, 2]
        if ok is not None:
            finite = np.isfinite(xyz).all(axis=1)
            self.stats["skipped_nonfinite"] += int(np.count_nonzero(~finite))
            self.stats["skipped_out_of_range"] += int(np.count_nonzero(finite & ~ok))
            q, z, inten = q[:, ok], z[ok], inten[ok]
        m = q.shape[1]
        if m == 0:
            return 0
        z32 = z.astype(np.float32)
        z32 += 0.0  # -0.0 -> +0.0: the sort codes would order the two zeros
        red = _reduce_sorted_codes(q, z32, inten) if inten.dtype == np.uint8 else None
        if red is None:
            red = _reduce_argsort(q, z32, inten)
        self._accumulate(*red, frame_id, pass_id)
        self.stats["points_added"] += m
        self.stats["chunks"] += 1
        return m

    def _accumulate(self, u, counts, isum, zmin, zmax, frame_id: int, pass_id: int) -> None:
        """Fold one chunk's distinct voxels (sorted keys ``u``) into the map: voxels held are
        updated in place, in arrival order (:func:`_combine_points`); a new voxel starts with
        the chunk's statistics, one frame and one pass."""
        n = u.shape[0]
        one = np.ones(n, np.uint32)
        self._pts.add(u, [counts, isum, zmin, zmax, one, one, np.full(n, frame_id, np.int64),
                          np.full(n, pass_id, np.int64)])
        self.stats["merges"] = self._pts.stats["settles"]

    def _table(self) -> dict[str, np.ndarray]:
        """The point sums as whole arrays (``keys`` sorted, then :data:`_POINT_COLUMNS`): the
        blocks' own, so read them, or add more, not both."""
        keys, cols = self._pts.arrays()
        self.stats["merges"] = self._pts.stats["settles"]
        return {"keys": keys, **dict(zip(_POINT_COLUMNS, cols, strict=True))}

    def add_rays(self, origin_row, xyz_row, *, max_crossings: int = 1 << 21) -> int:
        """Count the voxels each ray passes through before it stops (free-space traversal).

        A ray runs straight from the sensor at ``origin_row`` to its return at ``xyz_row``;
        every voxel it crosses before the return's own voxel gets one pass-through. The
        traversal is exact (the voxel-boundary crossings of all rays are computed at once and
        sorted along each ray, as in Amanatides & Woo's walk). With the hits of :meth:`add`,
        this gives a density ``hits / (hits + pass-throughs)`` per voxel that does not depend
        on how long the vehicle stayed near it.

        Parameters
        ----------
        origin_row : array_like, shape (3,) or (N, 3)
            Sensor position (the LiDAR origin) in the row frame, metres.
        xyz_row : ndarray, shape (N, 3)
            Returns of the rays in the row frame, metres (every return of the frame, ground
            included: a ray that passed a crown and stopped on the ground counts for the crown).
        max_crossings : int
            Boundary crossings handled at once (bounds the memory of one call).

        Returns
        -------
        int
            Pass-throughs counted.
        """
        xyz = np.asarray(xyz_row, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise InputError(f"points must have shape (N, 3); got {xyz.shape}")
        org = np.asarray(origin_row, dtype=np.float64)
        if org.shape == (3,):
            org = np.broadcast_to(org, xyz.shape)
        if org.shape != xyz.shape:
            raise InputError(f"origin_row must have shape (3,) or {xyz.shape}; got {org.shape}")
        self._rays_seen = True
        v = self.voxel_m
        lim = float(_OFF)
        i0 = np.floor(org / v)
        i1 = np.floor(xyz / v)
        ok = np.all((i0 >= -lim) & (i0 < lim) & (i1 >= -lim) & (i1 < lim), axis=1)
        self.stats["rays_skipped"] += int(np.count_nonzero(~ok))
        if not ok.all():
            xyz, org, i0, i1 = xyz[ok], org[ok], i0[ok], i1[ok]
        n = xyz.shape[0]
        self.stats["rays"] += n
        if n == 0:
            return 0
        d = xyz - org
        i0 = i0.astype(np.int64)
        i1 = i1.astype(np.int64)
        n_ax = np.abs(i1 - i0)  # boundary crossings per axis, (N, 3)
        n_ray = n_ax.sum(axis=1)
        ends = np.cumsum(n_ray)
        total = 0
        lo = 0
        while lo < n:
            base = ends[lo - 1] if lo else 0
            hi = max(int(np.searchsorted(ends, base + max_crossings, side="right")), lo + 1)
            if ends[hi - 1] > base:
                total += self._traverse(org[lo:hi], d[lo:hi], i0[lo:hi], n_ax[lo:hi])
            lo = hi
        self.stats["ray_samples"] += total
        if self._ray_pending_n >= max(_RAY_MERGE_MIN, 2 * self._ray_keys.shape[0]):
            self._merge_rays()
        return total

    def _traverse(self, org, d, i0, n_ax) -> int:
        """Pass-through keys of a block of rays (parameters as prepared by :meth:`add_rays`).

        Each boundary crossing moves the ray into the next voxel along one axis, i.e. adds
        ``±stride`` to the packed key; sorted by their place along the ray, the running sum of
        those steps names the voxel before every crossing, which is the voxel passed through.
        """
        v = self.voxel_m
        nr = org.shape[0]
        strides = (1 << (2 * _BITS), 1 << _BITS, 1)
        rays, ts, steps = [], [], []
        for a in range(3):
            na = n_ax[:, a]
            m = int(na.sum())
            if m == 0:
                continue
            ray = np.repeat(np.arange(nr), na)
            s = np.arange(m) - np.repeat(np.cumsum(na) - na, na)
            da = d[ray, a]
            pos = da > 0
            # boundary index: i0 + 1 + s going up, i0 - s going down
            b = np.where(pos, i0[ray, a] + 1 + s, i0[ray, a] - s) * v
            rays.append(ray)
            ts.append((b - org[ray, a]) / da)  # fraction of the ray, in (0, 1]
            steps.append(np.where(pos, strides[a], -strides[a]))
        ray = np.concatenate(rays)
        t = np.clip(np.concatenate(ts), 0.0, 1.0)
        order = np.argsort(ray + t * 0.999999)
        ray = ray[order]
        step = np.concatenate(steps)[order]
        csum = np.cumsum(step)
        first = _group_starts(ray)[1]
        # steps taken before this crossing within its ray
        before = csum - step
        before -= np.repeat(before[first], np.diff(np.r_[first, ray.shape[0]]))
        key0 = pack_keys(*i0.T)
        keys = key0[ray] + before
        u, c = np.unique(keys, return_counts=True)
        self._ray_pending.append((u, c.astype(np.uint32)))
        self._ray_pending_n += u.shape[0]
        return int(keys.size)

    def ray_counts(self) -> tuple[np.ndarray, np.ndarray]:
        """Every voxel rays passed through so far: indices (R, 3) int32 and counts (R,) uint32."""
        self._merge_rays()
        return np.stack(unpack_keys(self._ray_keys), axis=1), self._ray_count.copy()

    def _merge_rays(self) -> None:
        if not self._ray_pending:
            return
        keys = np.concatenate([self._ray_keys] + [p[0] for p in self._ray_pending])
        cnt = np.concatenate([self._ray_count] + [p[1] for p in self._ray_pending])
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        starts = _group_starts(keys)[1]
        ends = np.r_[starts[1:], keys.shape[0]] - 1
        self._ray_count = _group_sums(cnt[order], ends).astype(np.uint32)
        self._ray_keys = keys[starts]
        self._ray_pending = []
        self._ray_pending_n = 0

    # ------------------------------------------------------------------ rays (issue 10)
    def enable_rays(self, *, below_m: float = 3.0, above_m: float = 5.0, reach_m: float = 10.0,
                    window_m: float = 2.0) -> None:
        """Sum every ray given to :meth:`add_ray_batch` (``hits, pulses, path_m, path_hit_m``
        per voxel, see :class:`orchardmap.rays.RaySums` for the clipping parameters)."""
        from orchardmap.rays import RaySums

        self.rays = RaySums(self.voxel_m, below_m=below_m, above_m=above_m, reach_m=reach_m,
                            window_m=window_m)

    def add_ray_batch(self, origin_row, end_row, hit) -> int:
        """Walk rays (row frame, metres; ``hit``: the end is a plant return); voxel steps."""
        if self.rays is None:
            self.enable_rays()
        return self.rays.add(origin_row, end_row, hit)

    def add_ray_batch_timed(self, time_s, knot0_s, knot_dt_s, knot_origin_row, end_row,
                            hit) -> int:
        """:meth:`add_ray_batch` with origins interpolated in time
        (:meth:`orchardmap.rays.RaySums.add_timed`)."""
        if self.rays is None:
            self.enable_rays()
        return self.rays.add_timed(time_s, knot0_s, knot_dt_s, knot_origin_row, end_row, hit)

    def _check_order(self, frame_id: int) -> None:
        if frame_id != self._current_frame:
            if frame_id <= self._seen_frames_max and not self._warned_order:
                warnings.warn(
                    f"frame {frame_id} added again after frame {self._current_frame}: "
                    "distinct-frame counts may count it twice", stacklevel=3,
                )
                self._warned_order = True
            self._current_frame = frame_id
            self._seen_frames_max = max(self._seen_frames_max, frame_id)

    # ------------------------------------------------------------------ output
    def __len__(self) -> int:
        return len(self._pts)

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the per-voxel arrays (after merging what :meth:`add_rays` left
        pending)."""
        self._merge_rays()
        return self._pts.nbytes + self._ray_keys.nbytes + self._ray_count.nbytes + (
            0 if self.rays is None else self.rays.memory_bytes)

    # ------------------------------------------------------------------ sums (chunks, merges)
    #: the point sums' columns and dtypes, as :meth:`sums` gives them
    POINT_SUMS = {"keys": np.int64, "count": np.uint32, "isum": np.float64, "zmin": np.float32,
                  "zmax": np.float32, "frames": np.uint32, "passes": np.uint32}
    #: the ray sums' columns and dtypes (with rays)
    RAY_SUMS = {"ray_keys": np.int64, "hits": np.uint32, "pulses": np.uint32,
                "path_m": np.float64, "path_hit_m": np.float64}

    def sums(self) -> dict[str, np.ndarray]:
        """Everything so far as per-voxel sums: :data:`POINT_SUMS` (``keys`` sorted, packed
        as :func:`pack_keys`) and, with rays, :data:`RAY_SUMS` (``ray_keys`` sorted).

        The arrays are the accumulator's own (contiguous, not copied): read them, or add
        more to the accumulator, not both.
        """
        t = self._table()
        cols = {name: t[name] for name in self.POINT_SUMS}
        if self.rays is not None:
            rk, (h, p, pm, ph) = self.rays.sparse()
            cols.update(ray_keys=rk, hits=h, pulses=p, path_m=pm, path_hit_m=ph)
        return {k: np.ascontiguousarray(v) for k, v in cols.items()}

    @classmethod
    def from_sums(cls, voxel_m: float, sums: dict[str, np.ndarray], *,
                  ray_params: dict | None = None) -> VoxelAccumulator:
        """An accumulator holding the sums of :meth:`sums` (rays when ``sums`` has
        ``ray_keys``, walked with ``ray_params``: ``below_m``, ``above_m``, ``reach_m``).
        Points or rays added after it count as new frames and passes."""
        acc = cls(voxel_m)
        acc.add_sums(sums, ray_params=ray_params)
        return acc

    def add_sums(self, sums: dict[str, np.ndarray], *, ray_params: dict | None = None) -> None:
        """Add another accumulator's :meth:`sums` to these, voxel by voxel: counts and sums
        added (this one's first, so a fixed order of calls gives the same bits), extremes
        combined. :class:`InputError` when a count would pass its dtype's limit."""
        t = self._table()
        keys, ia, ib = _union_sorted(t["keys"], np.asarray(sums["keys"], np.int64))
        out = {name: _add_at(keys.size, ia, t[name], ib, sums[name], self.POINT_SUMS[name])
               for name in ("count", "isum", "frames", "passes")}
        zmin = np.full(keys.size, np.inf, np.float32)
        zmax = np.full(keys.size, -np.inf, np.float32)
        zmin[ia], zmax[ia] = t["zmin"], t["zmax"]
        zmin[ib] = np.minimum(zmin[ib], np.asarray(sums["zmin"], np.float32))
        zmax[ib] = np.maximum(zmax[ib], np.asarray(sums["zmax"], np.float32))
        del t
        # the frames and passes of the added sums are not these: a later add starts anew
        never = np.full(keys.size, -1, np.int64)
        self._pts.set(keys, [out["count"], out["isum"], zmin, zmax, out["frames"],
                             out["passes"], never, never.copy()])
        if "ray_keys" not in sums:
            return
        if self.rays is None:
            rp = ray_params or {}
            self.enable_rays(**{k: float(rp[k]) for k in ("below_m", "above_m", "reach_m")
                                if rp.get(k) is not None})
        r = self.rays
        rk, vals = r.sparse()
        keys, ia, ib = _union_sorted(rk, np.asarray(sums["ray_keys"], np.int64))
        r.set_sparse(keys, [_add_at(keys.size, ia, v, ib, sums[name], self.RAY_SUMS[name])
                            for v, name in zip(vals, ("hits", "pulses", "path_m", "path_hit_m"),
                                               strict=True)])

    def finish(self, min_points: int = 5, **metadata) -> VoxelMap:
        """The map of voxels holding at least ``min_points`` points.

        Parameters
        ----------
        min_points : int
            Voxels with fewer points are dropped (the paper: 5).
        **metadata
            :class:`VoxelMap` metadata fields (``origin``, ``row_angle_deg``,
            ``frame_definitions``, ``config``, ``input_sha256``, ``build_summary``).

        Returns
        -------
        VoxelMap
        """
        if int(min_points) < 0:
            raise InputError(f"min_points must be >= 0; got {min_points}")
        if "frames" in metadata:
            metadata["frame_definitions"] = metadata.pop("frames")
        unknown = set(metadata) - _META_FIELDS
        if unknown:
            raise InputError(f"unknown voxel map metadata {sorted(unknown)}; "
                             f"use {', '.join(sorted(_META_FIELDS))}")
        t = self._table()
        keep = t["count"] >= int(min_points)
        i, j, k = unpack_keys(t["keys"][keep])
        cnt = t["count"][keep]
        mean_i = (t["isum"][keep] / np.maximum(cnt, 1)).astype(np.float32)
        passes = np.minimum(t["passes"][keep], np.iinfo(np.uint16).max).astype(np.uint16)
        rays_through = None
        if self._rays_seen:
            self._merge_rays()
            kk = t["keys"][keep]
            pos = np.minimum(np.searchsorted(self._ray_keys, kk), max(len(self._ray_keys) - 1, 0))
            rays_through = np.zeros(kk.shape[0], np.uint32)
            if len(self._ray_keys):
                found = self._ray_keys[pos] == kk
                rays_through[found] = self._ray_count[pos[found]]
        summary = dict(metadata.pop("build_summary", None) or {})
        ray_params = dict(metadata.pop("ray_params", None) or {})
        stats = dict(self.stats, voxels_total=int(t["keys"].shape[0]),
                     ray_voxels=int(self._ray_keys.shape[0]),
                     voxels_kept=int(np.count_nonzero(keep)), min_points=int(min_points))
        ray_cols, free = ({}, None) if self.rays is None else self._finish_rays(t, keep)
        if self.rays is not None:
            ray_params = dict(ray_params, min_points=int(min_points),
                              stats=dict(self.rays.stats))
        return VoxelMap(
            voxel_m=self.voxel_m, i=i, j=j, k=k, count=cnt, mean_intensity=mean_i,
            intensity_sum=t["isum"][keep], frames=t["frames"][keep], passes=passes,
            z_min_m=t["zmin"][keep], z_max_m=t["zmax"][keep],
            rays_through=rays_through, build_summary=summary, voxel_stats=stats,
            free=free, ray_params=ray_params if self.rays is not None else None,
            **ray_cols, **metadata,
        )

    def _finish_rays(self, t: dict, keep: np.ndarray) -> tuple[dict, dict]:
        """Ray sums of the kept (occupied) voxels of the point sums ``t`` (:meth:`_table`),
        and every other voxel a ray entered with its sums and point statistics (count 0
        where no point fell)."""
        rkeys, (rh, rp, rpm, rph) = self.rays.sparse()
        okeys = t["keys"][keep]
        # occupied voxels: their ray sums (0 where no ray was walked through them)
        pos = np.searchsorted(rkeys, okeys)
        posc = np.minimum(pos, max(rkeys.size - 1, 0))
        found = (rkeys[posc] == okeys) if rkeys.size else np.zeros(okeys.size, bool)
        cols = {}
        for name, src in zip(RAY_COLUMNS, (rh, rp, rpm, rph), strict=True):
            v = np.zeros(okeys.size, RAY_COLUMNS[name])
            v[found] = src[posc[found]]
            cols[name] = v
        # the rest: ray voxels that are not occupied, with the points they hold (if any)
        rest = np.ones(rkeys.size, bool)
        rest[posc[found]] = False
        fk = rkeys[rest]
        pkeys = t["keys"]
        pp = np.searchsorted(pkeys, fk)
        ppc = np.minimum(pp, max(pkeys.size - 1, 0))
        pf = (pkeys[ppc] == fk) if pkeys.size else np.zeros(fk.size, bool)
        n = fk.size
        cnt = np.zeros(n, np.uint32)
        cnt[pf] = t["count"][ppc[pf]]
        isum = np.zeros(n)
        isum[pf] = t["isum"][ppc[pf]]
        zmin = np.full(n, np.nan, np.float32)
        zmax = np.full(n, np.nan, np.float32)
        zmin[pf] = t["zmin"][ppc[pf]]
        zmax[pf] = t["zmax"][ppc[pf]]
        frames = np.zeros(n, np.uint32)
        frames[pf] = t["frames"][ppc[pf]]
        passes = np.zeros(n, np.uint16)
        passes[pf] = np.minimum(t["passes"][ppc[pf]], np.iinfo(np.uint16).max)
        fi, fj, fkk = unpack_keys(fk)
        free = {"i": fi, "j": fj, "k": fkk, "count": cnt,
                "mean_intensity": (isum / np.maximum(cnt, 1)).astype(np.float32),
                "intensity_sum": isum,
                "frames": frames, "passes": passes, "z_min_m": zmin, "z_max_m": zmax,
                "hits": rh[rest].astype(np.uint32), "pulses": rp[rest].astype(np.uint32),
                "path_m": rpm[rest].astype(np.float64), "path_hit_m": rph[rest].astype(np.float64)}
        return cols, free


@dataclass
class VoxelMap:
    """A finished voxel map: one row per occupied voxel, sorted by (i, j, k), plus metadata.

    Attributes
    ----------
    voxel_m : float
        Voxel edge, metres.
    i, j, k : ndarray of int32, shape (M,)
        Voxel indices in the row frame.
    count : ndarray of uint32, shape (M,)
        Points in the voxel.
    mean_intensity : ndarray of float32, shape (M,)
    frames : ndarray of uint32, shape (M,)
        Distinct frames that saw the voxel.
    passes : ndarray of uint16, shape (M,)
        Distinct passes that saw the voxel.
    z_min_m, z_max_m : ndarray of float32, shape (M,)
        Lowest / highest point in the voxel, row frame (= ENU up), metres.
    rays_through : ndarray of uint32, shape (M,), optional
        Rays that passed through the voxel without stopping in it (when the build counted
        them, :meth:`VoxelAccumulator.add_rays`); saved as the extra column ``rays_through``.
    origin : dict
        ``{"lat": deg, "lon": deg, "h": m}`` (WGS-84, ellipsoidal), or None.
    row_angle_deg : float
        Row bearing, degrees clockwise from north.
    frame_definitions : dict
        The frame conventions (saved as the metadata key ``frames``).
    config, build_summary, voxel_stats, extra : dict
        Build configuration, the build's summary, the accumulator's counts, other metadata.
    version, input_sha256 : str
    hits, pulses : ndarray of uint32, shape (M,), optional
    path_m, path_hit_m : ndarray of float64, shape (M,), optional
        Ray sums of the occupied voxels (:mod:`orchardmap.rays`); None in a map without rays.
    free : dict of ndarray, optional
        Every other voxel a ray entered: the same columns (``count`` 0 where no point fell,
        NaN z), sorted by (i, j, k). With the occupied rows, the observed grid.
    ray_params : dict, optional
        ``min_pulses``, ``pad_max_m2_m3``, ``leaf_projection_g``, the clipping and the walk's
        counts (metadata key ``rays``); None in a map without rays.
    format_version : int
        :data:`FORMAT_VERSION` for new maps; 1 for maps written before it existed.
    terrain : TerrainGrid or None
        The terrain grid of the ground returns (:mod:`orchardmap.terrain`), saved in the same
        file; read it with :meth:`ground_z_at` and :meth:`height_above_ground`.
    """

    voxel_m: float
    i: np.ndarray
    j: np.ndarray
    k: np.ndarray
    count: np.ndarray
    mean_intensity: np.ndarray
    frames: np.ndarray
    passes: np.ndarray
    z_min_m: np.ndarray
    z_max_m: np.ndarray
    rays_through: np.ndarray | None = None
    origin: dict | None = None
    row_angle_deg: float = 0.0
    frame_definitions: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    version: str = __version__
    input_sha256: str | None = None
    build_summary: dict = field(default_factory=dict)
    voxel_stats: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    hits: np.ndarray | None = None
    pulses: np.ndarray | None = None
    path_m: np.ndarray | None = None
    path_hit_m: np.ndarray | None = None
    free: dict | None = None
    ray_params: dict | None = None
    format_version: int = FORMAT_VERSION
    source: str | None = None
    #: Intensity sums (M,) float64 behind ``mean_intensity``; None: ``mean_intensity × count``
    #: (a map file before format 4).
    intensity_sum: np.ndarray | None = None
    #: The ground in the map (:class:`orchardmap.terrain.TerrainGrid`); None in maps built
    #: without it (before the terrain grid existed).
    terrain: Any = None

    def __post_init__(self) -> None:
        self.voxel_m = float(self.voxel_m)
        if not (self.voxel_m > 0 and math.isfinite(self.voxel_m)):
            raise InputError(f"voxel_m must be a positive number; got {self.voxel_m}")
        for name, dtype in COLUMNS.items():
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=dtype))
        if self.intensity_sum is None:
            self.intensity_sum = self.mean_intensity.astype(np.float64) * self.count
        self.intensity_sum = np.ascontiguousarray(self.intensity_sum, dtype=np.float64)
        if self.rays_through is not None:
            self.rays_through = np.ascontiguousarray(self.rays_through, dtype=np.uint32)
        self._init_rays()
        n = self.i.shape[0]
        for name in self._columns():
            if getattr(self, name).shape != (n,):
                raise InputError(f"voxel column {name!r} has shape {getattr(self, name).shape}, "
                                 f"expected ({n},)")
        if self.origin is not None:
            try:
                self.origin = {key: float(self.origin[key]) for key in ("lat", "lon", "h")}
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(f"origin must have lat, lon, h; got {self.origin!r}") from exc
        self.row_angle_deg = float(self.row_angle_deg)
        _check_key_limit(self.i, self.j, self.k, self.voxel_m)
        self._keys = pack_keys(self.i, self.j, self.k)
        if n > 1 and not np.all(self._keys[1:] > self._keys[:-1]):
            order = np.argsort(self._keys, kind="stable")
            ks = self._keys[order]
            if np.any(ks[1:] == ks[:-1]):
                raise InputError("voxel map holds the same voxel twice")
            for name in self._columns():
                setattr(self, name, getattr(self, name)[order])
            self._keys = ks

    def _columns(self) -> list[str]:
        return (list(COLUMNS) + list(SUM_COLUMNS)
                + (["rays_through"] if self.rays_through is not None else [])
                + (list(RAY_COLUMNS) if self.hits is not None else []))

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return int(self.i.shape[0])

    def occupied_voxels(self) -> np.ndarray:
        """Voxel indices (M, 3) int32, sorted by (i, j, k)."""
        return np.stack([self.i, self.j, self.k], axis=1)

    def centres(self) -> np.ndarray:
        """Voxel centres (M, 3) float64, row frame, metres."""
        return (self.occupied_voxels().astype(np.float64) + 0.5) * self.voxel_m

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Row-frame box ``(lo, hi)`` (each (3,) float64, metres) spanned by the voxels' faces.

        Raises
        ------
        InputError
            The map is empty.
        """
        if len(self) == 0:
            raise InputError("empty voxel map has no bounds")
        ijk = self.occupied_voxels()
        return ijk.min(axis=0) * self.voxel_m, (ijk.max(axis=0) + 1.0) * self.voxel_m

    # ------------------------------------------------------------------ lookups
    def index_at(self, x_row, y_row, z_row) -> np.ndarray:
        """Row of the voxel holding each point, or -1 where no voxel is occupied.

        Parameters
        ----------
        x_row, y_row, z_row : array_like
            Row-frame coordinates, metres (broadcast together).

        Returns
        -------
        ndarray of int64, the broadcast shape
        """
        x, y, z = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                        for a in (x_row, y_row, z_row)))
        keys, ok = _keys_of(x.ravel(), y.ravel(), z.ravel(), self.voxel_m)
        pos = _search(self._keys, keys)
        pos_c = np.minimum(pos, max(len(self) - 1, 0))
        hit = ok & (pos < len(self))
        if len(self):
            hit &= self._keys[pos_c] == keys
        return np.where(hit, pos_c, -1).reshape(x.shape)

    def density(self) -> np.ndarray:
        """Hits per ray that reached the voxel, ``count / (count + rays_through)``, (M,) float64.

        Independent of driving speed, unlike ``count``. NaN for every voxel when the map was
        built without ray counts.
        """
        c = self.count.astype(np.float64)
        if self.rays_through is None:
            return np.full(c.shape, np.nan)
        return c / np.maximum(c + self.rays_through, 1.0)

    def lookup(self, x_row, y_row, z_row, column: str = "count", fill=0) -> np.ndarray:
        """Value of ``column`` at row-frame points; ``fill`` where no voxel is occupied."""
        if column not in self._columns():
            raise InputError(f"unknown voxel column {column!r}; one of "
                             f"{', '.join(self._columns())}")
        idx = self.index_at(x_row, y_row, z_row)
        values = getattr(self, column)
        out = values[np.maximum(idx, 0)] if len(self) else np.zeros(idx.shape, values.dtype)
        return np.where(idx >= 0, out, np.asarray(fill).astype(values.dtype))

    def count_at(self, x_row, y_row, z_row) -> np.ndarray:
        """Point count of the voxel at each row-frame point (0 where empty), uint32.

        >>> m = VoxelMap(0.5, [0], [1], [2], [7], [0.0], [1], [1], [1.1], [1.4])
        >>> m.count_at([0.1, 0.1], [0.7, 0.7], [1.2, 2.0]).tolist()
        [7, 0]
        """
        return self.lookup(x_row, y_row, z_row, "count", 0)

    def occupied(self, x_row, y_row, z_row) -> np.ndarray:
        """True where the row-frame point falls in an occupied voxel."""
        return self.index_at(x_row, y_row, z_row) >= 0

    def _row_from_geodetic(self, lat_deg, lon_deg, h_m):
        if self.origin is None:
            raise InputError("voxel map has no origin; cannot look up by lat/lon")
        from orchardmap.geo.frames import geodetic2row

        o = self.origin
        return geodetic2row(lat_deg, lon_deg, h_m, o["lat"], o["lon"], o["h"], self.row_angle_deg)

    def count_at_geodetic(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        """Point count at WGS-84 positions (degrees, degrees, ellipsoidal metres)."""
        return self.count_at(*self._row_from_geodetic(lat_deg, lon_deg, h_m))

    def occupied_geodetic(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        """True where the WGS-84 position falls in an occupied voxel."""
        return self.occupied(*self._row_from_geodetic(lat_deg, lon_deg, h_m))

    def geodetic2row(self, lat_deg, lon_deg, h_m):
        """WGS-84 → this map's row frame, metres ``(x_row, y_row, z_row)``."""
        return self._row_from_geodetic(lat_deg, lon_deg, h_m)

    # ------------------------------------------------------------------ ground (terrain grid)
    def _terrain_or_raise(self):
        if self.terrain is None:
            where = getattr(self, "_path", None)
            raise InputError(
                (f"{where}: " if where else "")
                + "this map has no terrain grid (built before the ground was stored in the map, "
                "or with terrain.enabled = false): rebuild it with `orchardmap build` to read "
                "the ground")
        return self.terrain

    def ground_z_at(self, x_row, y_row) -> np.ndarray:
        """Ground height under row-frame positions, metres (row frame, z = ENU up).

        From the terrain grid's ground returns, filled under the crowns from the alleys
        (:mod:`orchardmap.terrain`).

        Parameters
        ----------
        x_row, y_row : array_like
            Row-frame positions, metres (broadcast together).

        Returns
        -------
        ndarray of float64, the broadcast shape
            NaN outside the grid and beyond its fill reach.

        Raises
        ------
        InputError
            The map has no terrain grid.
        """
        return self._terrain_or_raise().ground_z_at(x_row, y_row)

    def height_above_ground(self, x_row, y_row, z_row) -> np.ndarray:
        """Height of row-frame points above the ground under them, metres (NaN: unknown)."""
        x, y, z = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                        for a in (x_row, y_row, z_row)))
        return z - self.ground_z_at(x, y)

    def voxel_heights_above_ground(self) -> np.ndarray:
        """Height of every voxel's centre above the ground, (M,) float64 metres (NaN:
        unknown), in the order of :meth:`occupied_voxels`."""
        c = self.centres()
        return self.height_above_ground(c[:, 0], c[:, 1], c[:, 2])

    def ground_h_at_geodetic(self, lat_deg, lon_deg) -> np.ndarray:
        """Ellipsoidal height (WGS-84, metres) of the ground at latitude/longitude (degrees)."""
        if self.origin is None:
            raise InputError("voxel map has no origin; cannot look up by lat/lon")
        from orchardmap.geo.frames import row2geodetic

        lat, lon = np.broadcast_arrays(np.asarray(lat_deg, np.float64),
                                       np.asarray(lon_deg, np.float64))
        o = self.origin
        h = np.full(lat.shape, o["h"])
        # the row frame's z is the origin's Up, not the local ellipsoidal height: two steps
        # put the ground point under (lat, lon) to well under a millimetre
        for _ in range(2):
            x, y, _z = self._row_from_geodetic(lat, lon, h)
            zg = self.ground_z_at(x, y)
            la, lo, h = row2geodetic(x, y, zg, o["lat"], o["lon"], o["h"], self.row_angle_deg)
        return h

    @staticmethod
    def _pop_terrain_metadata(meta: dict) -> dict | None:
        from orchardmap.terrain import TERRAIN_META_KEY

        raw = meta.pop(TERRAIN_META_KEY.encode(), None)
        return None if raw is None else {TERRAIN_META_KEY: raw}

    def _terrain_schema_metadata(self) -> dict:
        if self.terrain is None:
            return {}
        from orchardmap.terrain import TERRAIN_META_KEY

        return {TERRAIN_META_KEY: self.terrain.to_bytes()}

    # ------------------------------------------------------------------ file
    def metadata(self) -> dict:
        """The ``orchardmap`` JSON metadata of the map file."""
        meta = dict(self.extra)
        meta.update(
            voxel_m=self.voxel_m,
            origin=self.origin,
            row_angle_deg=self.row_angle_deg,
            frames=self.frame_definitions,
            config=self.config,
            version=self.version,
            input_sha256=self.input_sha256,
            build_summary=self.build_summary,
            voxel_stats=self.voxel_stats,
            voxels=len(self),
            format_version=FORMAT_VERSION,
            rays=self.ray_params if self.has_rays else None,
        )
        return meta

    def to_arrow(self):
        """The map as a ``pyarrow.Table`` with the file's schema metadata.

        With rays, the rows are the occupied voxels and every other voxel a ray entered,
        sorted by (i, j, k), with ``occupied``, the ray sums and ``state``; a voxel without
        points holds nulls in the point statistics but ``count`` (docs/voxel-rays.md).
        """
        import pyarrow as pa

        if self.has_rays:
            table = pa.table(_lean_ray_columns(self.ray_voxels()))
        else:
            table = pa.table({name: getattr(self, name) for name in self._columns()})
        meta = json.dumps(self.metadata(), default=_json_default, allow_nan=True)
        schema_meta = {"orchardmap": meta}
        schema_meta.update(self._terrain_schema_metadata())
        return table.replace_schema_metadata(schema_meta)

    # ------------------------------------------------------------------ rays (issue 10)
    def _init_rays(self) -> None:
        given = [getattr(self, c) is not None for c in RAY_COLUMNS]
        if any(given) and not all(given):
            raise InputError(f"ray columns come together: {', '.join(RAY_COLUMNS)}")
        if all(given):
            for name, dtype in RAY_COLUMNS.items():
                setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=dtype))
            params = {"min_pulses": 5, "pad_max_m2_m3": 5.0, "leaf_projection_g": 0.5}
            params.update(self.ray_params or {})
            self.ray_params = params
            free = dict(self.free or {})
            names = list(COLUMNS) + list(RAY_COLUMNS) + list(SUM_COLUMNS)
            nf = len(free["i"]) if free else 0
            for name in names:
                dtype = COLUMNS.get(name) or RAY_COLUMNS.get(name) or SUM_COLUMNS[name]
                v = free.get(name)
                if v is None and name == "intensity_sum":
                    v = (np.asarray(free["mean_intensity"], np.float32).astype(np.float64)
                         * np.asarray(free["count"], np.uint32))
                if v is None:
                    v = np.full(nf, np.nan if name.startswith("z_") else 0, dtype)
                free[name] = np.ascontiguousarray(v, dtype=dtype)
                if free[name].shape != (nf,):
                    raise InputError(f"free voxel column {name!r} has shape {free[name].shape}")
            fk = pack_keys(free["i"], free["j"], free["k"])
            if nf > 1 and not np.all(fk[1:] > fk[:-1]):
                order = np.argsort(fk, kind="stable")
                free = {k: v[order] for k, v in free.items()}
            self.free = free
        else:
            self.free = None
            self.ray_params = None
        self._ray_table: dict | None = None

    @property
    def has_rays(self) -> bool:
        """Whether the map holds the ray sums (plant area density, observed state)."""
        return self.hits is not None

    def lacks(self) -> list[str]:
        """What this map lacks compared with a current one (column / feature names)."""
        out = [] if self.has_rays else list(RAY_COLUMNS) + ["pad_m2_m3", "state"]
        return out + (["terrain"] if self.terrain is None else [])

    def _require_rays(self, what: str) -> None:
        if not self.has_rays:
            src = f"{self.source}: " if self.source else ""
            why = ("written before rays (format_version 1)" if self.format_version < 2
                   else "built with voxels.rays off")
            raise InputError(f"{src}{what} needs ray sums, which this map lacks "
                             f"({', '.join(RAY_COLUMNS)}; {why}): rebuild it with orchardmap build")

    def ray_voxels(self) -> dict[str, np.ndarray]:
        """Every voxel of the observed grid (occupied ones and those rays entered), sorted by
        (i, j, k): the file's columns plus ``occupied`` (bool), ``pad_m2_m3`` (float32, NaN
        unobserved, capped), ``pad_uncapped_m2_m3`` (float64, NaN unobserved: the estimate to
        sum over many voxels, :func:`orchardmap.rays.pad_uncapped_m2_m3`), ``state`` (uint8),
        ``transmittance`` and ``attenuation_per_m`` (float64).

        Raises
        ------
        InputError
            The map has no ray sums (one line naming what it lacks).
        """
        self._require_rays("plant area density")
        if self._ray_table is None:
            from orchardmap.rays import (
                attenuation_fpl_per_m,
                pad_uncapped_m2_m3,
                transmittance,
            )

            t, keys = self._observed_grid()
            t["pad_m2_m3"] = self._pad(t).astype(np.float32)
            p = self.ray_params
            t["pad_uncapped_m2_m3"] = pad_uncapped_m2_m3(
                t["hits"], t["pulses"], t["path_m"], t["path_hit_m"],
                g=p["leaf_projection_g"], min_pulses=p["min_pulses"])
            t["state"] = self._state(t)
            t["transmittance"] = transmittance(t["hits"], t["pulses"])
            t["attenuation_per_m"] = attenuation_fpl_per_m(t["hits"], t["pulses"], t["path_m"],
                                                           t["path_hit_m"])
            self._ray_table = t
            self._ray_keys = keys
        return self._ray_table

    def _observed_grid(self) -> tuple[dict, np.ndarray]:
        """The occupied and the other ray voxels as one table sorted by key, and the keys."""
        names = list(COLUMNS) + list(SUM_COLUMNS) + list(RAY_COLUMNS)
        g = getattr(self, "_file_grid", None)
        self._file_grid = None
        if g is not None:
            # a loaded file: its rows are the observed grid already, in key order (checked)
            keys = pack_keys(g["i"], g["j"], g["k"])
            if keys.size < 2 or bool(np.all(keys[1:] > keys[:-1])):
                return {n: g[n] for n in names + ["occupied"]}, keys
        f = self.free
        t = {n: np.concatenate([getattr(self, n), f[n]]) for n in names}
        t["occupied"] = np.r_[np.ones(len(self), bool), np.zeros(len(f["i"]), bool)]
        keys = np.concatenate([self._keys, pack_keys(f["i"], f["j"], f["k"])])
        order = np.argsort(keys, kind="stable")
        t = {n: v[order] for n, v in t.items()}
        keys = keys[order]
        if keys.size > 1 and np.any(keys[1:] == keys[:-1]):
            raise InputError("voxel map holds the same voxel as occupied and free")
        return t, keys

    def _pad(self, t: dict) -> np.ndarray:
        from orchardmap.rays import pad_m2_m3

        p = self.ray_params
        return pad_m2_m3(t["hits"], t["pulses"], t["path_m"], t["path_hit_m"],
                         g=p["leaf_projection_g"], max_pad=p["pad_max_m2_m3"],
                         min_pulses=p["min_pulses"])

    def _state(self, t: dict) -> np.ndarray:
        seen = t["pulses"] >= int(self.ray_params["min_pulses"])
        return np.where(seen, np.where(t["hits"] > 0, STATE_PLANT, STATE_EMPTY),
                        STATE_UNOBSERVED).astype(np.uint8)

    def pad_m2_m3(self) -> np.ndarray:
        """Plant area density of the occupied voxels (rows of this map), (M,) float64 m²/m³,
        NaN where unobserved (too few pulses)."""
        self._require_rays("plant area density")
        return self._pad({c: getattr(self, c) for c in RAY_COLUMNS}).astype(np.float64)

    def _ray_lookup(self, x_row, y_row, z_row) -> np.ndarray:
        """Row of :meth:`ray_voxels` at each row-frame point, -1 outside the observed grid."""
        self.ray_voxels()
        x, y, z = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                        for a in (x_row, y_row, z_row)))
        keys, ok = _keys_of(x.ravel(), y.ravel(), z.ravel(), self.voxel_m)
        rk = self._ray_keys
        pos = _search(rk, keys)
        posc = np.minimum(pos, max(rk.size - 1, 0))
        hit = ok & (pos < rk.size)
        if rk.size:
            hit &= rk[posc] == keys
        return np.where(hit, posc, -1).reshape(x.shape)

    def pad_at(self, x_row, y_row, z_row) -> np.ndarray:
        """Plant area density (m²/m³, float64) at row-frame points; NaN where unobserved
        (never 0: an unseen voxel is not an empty one).

        Raises
        ------
        InputError
            The map has no ray sums.
        """
        idx = self._ray_lookup(x_row, y_row, z_row)
        pad = self._ray_table["pad_m2_m3"].astype(np.float64)
        out = pad[np.maximum(idx, 0)] if pad.size else np.full(idx.shape, np.nan)
        return np.where(idx >= 0, out, np.nan)

    def state_at(self, x_row, y_row, z_row) -> np.ndarray:
        """Voxel state (uint8) at row-frame points: :data:`STATE_UNOBSERVED` (0, also outside
        the observed grid), :data:`STATE_EMPTY` (1) or :data:`STATE_PLANT` (2)."""
        idx = self._ray_lookup(x_row, y_row, z_row)
        st = self._ray_table["state"]
        out = st[np.maximum(idx, 0)] if st.size else np.zeros(idx.shape, np.uint8)
        return np.where(idx >= 0, out, STATE_UNOBSERVED).astype(np.uint8)

    def pad_at_geodetic(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        """:meth:`pad_at` at WGS-84 positions (degrees, degrees, ellipsoidal metres)."""
        return self.pad_at(*self._row_from_geodetic(lat_deg, lon_deg, h_m))

    def state_at_geodetic(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        """:meth:`state_at` at WGS-84 positions (degrees, degrees, ellipsoidal metres)."""
        return self.state_at(*self._row_from_geodetic(lat_deg, lon_deg, h_m))

    def to_pandas(self):
        """The voxel columns as a ``pandas.DataFrame``."""
        return self.to_arrow().to_pandas()

    def save(self, path) -> Path:
        """Write the map to one Parquet file (zstd); returns the path."""
        import pyarrow.parquet as pq

        path = Path(path)
        table = self.to_arrow()
        meta = dict(table.schema.metadata or {})
        terrain = self._pop_terrain_metadata(meta)
        try:
            with pq.ParquetWriter(path, table.replace_schema_metadata(meta).schema,
                                  **_writer_options(table)) as writer:
                writer.write_table(table.replace_schema_metadata(meta))
                if terrain is not None:
                    # the file's key-value metadata only: in the schema, pyarrow would store it
                    # a second time in its serialised copy (ARROW:schema)
                    writer.add_key_value_metadata(terrain)
        except OSError as exc:
            raise InputError(f"{path}: cannot write voxel map ({exc})") from exc
        return path

    @classmethod
    def load(cls, path) -> VoxelMap:
        """Read a map file written by :meth:`save`.

        Raises
        ------
        InputError
            Missing file, not Parquet, no ``orchardmap`` metadata, or columns missing.
        """
        import pyarrow.parquet as pq

        path = Path(path)
        if path.is_dir() and (path / "_map.parquet").is_file():
            from orchardmap.tiles import load_tiled  # a tiled map folder (docs/farm.md)

            return load_tiled(path)
        meta = read_map_meta(path)
        try:
            table = pq.read_table(path)
        except Exception as exc:  # pyarrow raises several types for a damaged file
            raise InputError(f"{path}: cannot read voxel map ({exc})") from exc
        missing = [c for c in COLUMNS if c not in table.column_names]
        if missing:
            raise InputError(f"{path}: voxel map lacks columns {missing}")
        cols = {c: table.column(c).to_numpy() for c in COLUMNS}
        sums = [c for c in SUM_COLUMNS if c in table.column_names]
        for c in sums:
            cols[c] = _filled_column(table, c)
        if "rays_through" in table.column_names:
            cols["rays_through"] = table.column("rays_through").to_numpy()
        if "voxel_m" not in meta:
            raise InputError(f"{path}: voxel map metadata lacks voxel_m")
        fmt = int(meta.get("format_version") or 1)
        if fmt > FORMAT_VERSION:
            raise InputError(f"{path}: map format_version {fmt} is newer than this orchardmap "
                             f"reads ({FORMAT_VERSION}); update orchardmap")
        ray_names = list(RAY_COLUMNS) + ["occupied"]
        grid = None
        if all(c in table.column_names for c in ray_names):
            occ = table.column("occupied").to_numpy(zero_copy_only=False).astype(bool)
            allc = {c: _filled_column(table, c) for c in list(COLUMNS) + list(RAY_COLUMNS)}
            allc.update({c: _filled_column(table, c) for c in sums})
            if "intensity_sum" not in allc:  # before format 4
                allc["intensity_sum"] = (allc["mean_intensity"].astype(np.float64)
                                         * allc["count"])
            cols = {c: v[occ] for c, v in allc.items()}
            cols["free"] = {c: v[~occ] for c, v in allc.items()}
            cols["ray_params"] = meta.get("rays") or {}
            grid = dict(allc, occupied=occ)
        elif fmt >= 2 and meta.get("rays"):
            raise InputError(f"{path}: voxel map lacks the ray columns "
                             f"{[c for c in ray_names if c not in table.column_names]}")
        known = {"voxel_m", "origin", "row_angle_deg", "frames", "config", "version",
                 "input_sha256", "build_summary", "voxel_stats", "voxels", "format_version",
                 "rays"}
        vmap = cls(
            format_version=fmt, source=str(path),
            voxel_m=meta["voxel_m"], origin=meta.get("origin"),
            row_angle_deg=meta.get("row_angle_deg") or 0.0,
            frame_definitions=meta.get("frames") or {}, config=meta.get("config") or {},
            version=meta.get("version") or "", input_sha256=meta.get("input_sha256"),
            build_summary=meta.get("build_summary") or {},
            voxel_stats=meta.get("voxel_stats") or {},
            extra={k: v for k, v in meta.items() if k not in known},
            terrain=_read_terrain(path),
            **cols,
        )
        vmap._path = str(path)
        if grid is not None:
            vmap._file_grid = grid
        return vmap


def _lean_ray_columns(t: dict) -> dict:
    """The file columns of a map with rays (format 3) from :meth:`VoxelMap.ray_voxels`.

    A voxel without points stores null point statistics (``count`` stays, 0) and a voxel
    without hits a null ``path_hit_m``, where the value is the one :func:`_filled_column` reads
    back (so the round trip is exact). ``pad_m2_m3`` is not stored: it is recomputed from the
    sums on load.
    """
    import pyarrow as pa

    names = list(COLUMNS) + list(SUM_COLUMNS) + ["occupied"] + list(RAY_COLUMNS) + ["state"]
    cols = {}
    for name in names:
        v = np.asarray(t[name])
        fill = _NULL_WITHOUT_POINTS.get(name)
        if name == "path_hit_m":
            mask = (t["hits"] == 0) & (v == 0) & ~np.signbit(v)
        elif fill is None:
            mask = None
        elif isinstance(fill, float) and math.isnan(fill):
            mask = (t["count"] == 0) & np.isnan(v)
        else:
            mask = (t["count"] == 0) & (v == fill)
            if v.dtype.kind == "f":
                mask &= ~np.signbit(v)
        cols[name] = pa.array(v, mask=mask) if mask is not None and mask.any() else pa.array(v)
    return cols


def _filled_column(table, name: str) -> np.ndarray:
    """A map file column as numpy, its nulls read as the value they stand for."""
    import pyarrow.compute as pc

    dtype = COLUMNS.get(name) or RAY_COLUMNS.get(name) or SUM_COLUMNS.get(name)
    col = table.column(name)
    if col.null_count:
        fill = 0 if name == "path_hit_m" else _NULL_WITHOUT_POINTS.get(name)
        if fill is None:
            raise InputError(f"voxel map column {name!r} holds nulls")
        col = pc.fill_null(col, np.array(fill, dtype=dtype).item())
    out = col.to_numpy()
    return out.astype(dtype, copy=False) if dtype is not None else out


def _writer_options(table) -> dict:
    """Parquet writer options of the map file: zstd, and for a map with rays the encodings
    that fit its columns (docs/voxel-rays.md): sorted indices and counts as deltas, floats
    split by byte; dictionaries only for the flags and the state."""
    import pyarrow as pa

    names = table.column_names
    if "occupied" not in names:
        return {"compression": "zstd"}
    # integers as deltas, not byte-split: pyarrow reads byte-split integers only from 16 on
    enc = {}
    for f in table.schema:
        if f.name in ("i", "j", "k", "count", "frames", "passes"):
            enc[f.name] = "DELTA_BINARY_PACKED"
        elif pa.types.is_floating(f.type):
            enc[f.name] = "BYTE_STREAM_SPLIT"
        elif pa.types.is_integer(f.type) and f.name in RAY_COLUMNS:
            enc[f.name] = "DELTA_BINARY_PACKED"
    return {"compression": "zstd", "compression_level": 6,
            "use_dictionary": [n for n in names if n not in enc], "column_encoding": enc}


def _check_key_limit(i, j, k, voxel_m: float) -> None:
    """Refuse voxel indices outside ``[-KEY_LIMIT, KEY_LIMIT)``, naming the extent."""
    if not len(i):
        return
    ext = [(int(np.min(a)), int(np.max(a))) for a in (i, j, k)]
    if all(-KEY_LIMIT <= lo and hi < KEY_LIMIT for lo, hi in ext):
        return
    span = ", ".join(f"{n} {lo}..{hi}" for n, (lo, hi) in zip("ijk", ext, strict=True))
    raise InputError(f"voxel indices span {span}: past the key limit ±{KEY_LIMIT} "
                     f"(±{KEY_LIMIT * voxel_m:,.0f} m from the origin at {voxel_m:g} m voxels)")


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _read_terrain(path: Path):
    """The terrain grid saved in a map file, or None (maps built before it existed)."""
    import pyarrow.parquet as pq

    from orchardmap.terrain import TERRAIN_META_KEY, TerrainGrid

    key = TERRAIN_META_KEY.encode()
    try:
        raw = (pq.read_metadata(path).metadata or {}).get(key)
        if raw is None:  # a table written with the grid in its schema
            raw = (pq.read_schema(path).metadata or {}).get(key)
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise InputError(f"{path}: cannot read the map's metadata ({exc})") from exc
    return None if raw is None else TerrainGrid.from_bytes(raw)


def read_map_meta(path: str | Path) -> dict:
    """The ``orchardmap`` JSON metadata of a VoxelMap Parquet file (raises ``InputError``)."""
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such map file")
    try:
        schema = pq.read_schema(path)
    except Exception as exc:  # pyarrow raises several types for a bad file
        raise InputError(f"{path}: not a Parquet voxel map ({exc})") from exc
    raw = (schema.metadata or {}).get(b"orchardmap")
    if raw is None:
        raise InputError(f"{path}: Parquet file without orchardmap metadata (not a voxel map)")
    try:
        meta = json.loads(raw)
    except ValueError as exc:
        raise InputError(f"{path}: orchardmap metadata is not JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise InputError(f"{path}: orchardmap metadata is not a JSON object")
    return meta


def map_info(path) -> dict:
    """Summary of a map file for ``orchardmap info map.parquet --json``.

    Reads the metadata and the index columns only.

    Returns
    -------
    dict
        ``path``, ``voxel_m``, ``row_angle_deg``, ``origin`` (``lat``, ``lon``, ``h``),
        ``voxels``, ``points`` (sum of counts), ``bounds`` (row frame, metres:
        ``x_min_m`` … ``z_max_m``; plus ``lat_min`` … ``lon_max`` of the horizontal box
        when the map has an origin), ``version``, ``input_sha256``, ``config`` and
        ``build_summary``; ``terrain`` (``cell_m``, ``bin_m``, ``bins``, ``points``; None for
        a map without a terrain grid).
    """
    import pyarrow.parquet as pq

    path = Path(path)
    meta = read_map_meta(path)
    names = pq.read_schema(path).names
    ray_file = "occupied" in names and "state" in names
    try:
        table = pq.read_table(path, columns=["i", "j", "k", "count"]
                              + (["occupied", "state"] if ray_file else []))
    except Exception as exc:
        raise InputError(f"{path}: cannot read voxel map columns ({exc})") from exc
    fmt = int(meta.get("format_version") or 1)
    rays_info = None
    if ray_file:
        st = table.column("state").to_numpy()
        rays_info = {"observed_grid_voxels": int(table.num_rows),
                     "unobserved": int(np.count_nonzero(st == STATE_UNOBSERVED)),
                     "empty": int(np.count_nonzero(st == STATE_EMPTY)),
                     "plant": int(np.count_nonzero(st == STATE_PLANT)),
                     "params": meta.get("rays")}
        occ = table.column("occupied").to_numpy(zero_copy_only=False).astype(bool)
        table = table.filter(occ)
    voxel_m = float(meta.get("voxel_m") or 0.0)
    info = {
        "path": str(path),
        "voxel_m": voxel_m,
        "row_angle_deg": meta.get("row_angle_deg"),
        "origin": meta.get("origin"),
        "voxels": table.num_rows,
        "points": int(np.sum(table.column("count").to_numpy(), dtype=np.int64)),
        "bounds": None,
        "version": meta.get("version"),
        "input_sha256": meta.get("input_sha256"),
        "frames": meta.get("frames"),
        "config": meta.get("config"),
        "build_summary": meta.get("build_summary"),
        "voxel_stats": meta.get("voxel_stats"),
        "format_version": fmt,
        "rays": rays_info,
        "lacks": ([] if ray_file else list(RAY_COLUMNS) + ["pad_m2_m3", "state"])
        + ([] if _read_terrain(path) is not None else ["terrain"]),
    }
    if table.num_rows and voxel_m > 0:
        ijk = np.stack([table.column(c).to_numpy().astype(np.int64) for c in "ijk"], axis=1)
        lo = ijk.min(axis=0) * voxel_m
        hi = (ijk.max(axis=0) + 1.0) * voxel_m
        b = {f"{ax}_{w}_m": float(v) for w, vals in (("min", lo), ("max", hi))
             for ax, v in zip("xyz", vals, strict=True)}
        origin = meta.get("origin")
        if origin:
            from orchardmap.geo.frames import row2geodetic

            xs = np.array([lo[0], hi[0], hi[0], lo[0]])
            ys = np.array([lo[1], lo[1], hi[1], hi[1]])
            lat, lon, _ = row2geodetic(xs, ys, np.zeros(4), origin["lat"], origin["lon"],
                                       origin["h"], meta.get("row_angle_deg") or 0.0)
            b.update(lat_min=float(lat.min()), lat_max=float(lat.max()),
                     lon_min=float(lon.min()), lon_max=float(lon.max()))
        info["bounds"] = b
    terrain = _read_terrain(path)
    info["terrain"] = None if terrain is None else {
        "cell_m": terrain.cell_m, "bin_m": terrain.bin_m, "bins": len(terrain),
        "points": terrain.points}
    return info


def merge_maps(maps, *, min_points: int | None = None) -> VoxelMap:
    """One map from several (drives, chunks, machines) on the same grid, by summing.

    ``count``, ``hits``, ``pulses``, ``path_m``, ``path_hit_m`` and the intensity sums add;
    ``z_min_m``/``z_max_m`` take the extremes; ``frames`` and ``passes`` add (distinct counts
    of different drives). Density and state are recomputed from the sums, and a voxel is
    occupied when its summed count reaches ``min_points`` (the maps' own by default). Voxels a
    map dropped (fewer points than ``min_points`` and no ray) are not recovered.

    Raises
    ------
    InputError
        No maps, different voxel sizes, origins or row angles, or some maps with ray sums and
        some without.
    """
    maps = list(maps)
    if not maps:
        raise InputError("merge_maps needs at least one map")
    m0 = maps[0]
    for m in maps[1:]:
        if m.voxel_m != m0.voxel_m:
            raise InputError(f"cannot merge maps of {m0.voxel_m} m and {m.voxel_m} m voxels")
        if m.row_angle_deg != m0.row_angle_deg or m.origin != m0.origin:
            raise InputError("cannot merge maps on different grids (origin or row angle differ); "
                             "build them with the same --origin and --row-angle")
    rays = [m.has_rays for m in maps]
    if any(rays) and not all(rays):
        raise InputError("cannot merge maps with and without ray sums: rebuild the older ones")
    if min_points is None:
        min_points = int((m0.ray_params or {}).get("min_points")
                         or m0.voxel_stats.get("min_points") or 5)
    names = list(COLUMNS) + list(SUM_COLUMNS) + (list(RAY_COLUMNS) if rays[0] else [])
    parts = [m.ray_voxels() if rays[0] else {n: getattr(m, n) for n in names} for m in maps]
    cat = {n: np.concatenate([p[n] for p in parts]) for n in names}
    keys = pack_keys(cat["i"], cat["j"], cat["k"])
    u, inv = np.unique(keys, return_inverse=True)
    inv = inv.reshape(-1)
    nu = u.size

    def total(v, dtype):
        return np.bincount(inv, weights=np.asarray(v, np.float64), minlength=nu).astype(dtype)

    cnt = total(cat["count"], np.uint32)
    # the float sums add in map order, as the chunks of one build add in chunk order
    isum = total(cat["intensity_sum"], np.float64)
    zmin = np.full(nu, np.inf, np.float32)
    zmax = np.full(nu, -np.inf, np.float32)
    np.fmin.at(zmin, inv, cat["z_min_m"])
    np.fmax.at(zmax, inv, cat["z_max_m"])
    zmin[~np.isfinite(zmin)] = np.nan
    zmax[~np.isfinite(zmax)] = np.nan
    i, j, k = unpack_keys(u)
    out = {"i": i, "j": j, "k": k, "count": cnt,
           "mean_intensity": (isum / np.maximum(cnt, 1)).astype(np.float32),
           "intensity_sum": isum,
           "frames": total(cat["frames"], np.uint32),
           "passes": np.minimum(total(cat["passes"], np.int64), 65535).astype(np.uint16),
           "z_min_m": zmin, "z_max_m": zmax}
    if rays[0]:
        out["hits"] = total(cat["hits"], np.uint32)
        out["pulses"] = total(cat["pulses"], np.uint32)
        out["path_m"] = total(cat["path_m"], np.float64)
        out["path_hit_m"] = total(cat["path_hit_m"], np.float64)
    occ = cnt >= int(min_points)
    main = {n: v[occ] for n, v in out.items()}
    free = {n: v[~occ] for n, v in out.items()} if rays[0] else None
    params = dict(m0.ray_params or {}, min_points=int(min_points)) if rays[0] else None
    terrain = None
    if all(m.terrain is not None for m in maps):
        terrain = maps[0].terrain
        for m in maps[1:]:
            terrain = terrain.merge(m.terrain)
    return VoxelMap(
        terrain=terrain,
        voxel_m=m0.voxel_m, origin=m0.origin, row_angle_deg=m0.row_angle_deg,
        frame_definitions=m0.frame_definitions, config=m0.config,
        input_sha256=None, build_summary={"merged": [m.input_sha256 for m in maps]},
        voxel_stats={"min_points": int(min_points), "merged_maps": len(maps)},
        free=free, ray_params=params, **main,
    )
