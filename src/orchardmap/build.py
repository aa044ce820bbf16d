"""The build pipeline: a drive → georeferenced voxel map(s), streamed frame by frame.

Steps (issue 4, paper §2.2): range filter → per-frame ground split (seeded from the previous
frame) → pose for every point at its own time from the RTK track (+ attitude from the ground
plane or the receiver) → ENU at a fixed origin, rotated to the row frame (row bearing from the
heading histogram) → steady driving only → voxel accumulators (one per voxel size, sharing all
the work before) → map files, optionally the classified point cloud (LAZ, UTM).

Memory stays flat: the GNSS track (small) is read first, then frames stream through; the
voxel accumulators grow with occupied voxels, the self-check samplers are bounded.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import os
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC
from pathlib import Path
from typing import Any

import numpy as np

from orchardmap import __version__
from orchardmap.attitude import AttitudeSmoother, attitude_from_plane, expected_ground_normal_lidar
from orchardmap.chunks import TWO_PASS_SAMPLE
from orchardmap.config import BuildConfig
from orchardmap.errors import InputError, NoFixError, TimeRangeError
from orchardmap.geo.frames import enu2row, frame_definitions, mount_rotation
from orchardmap.geo.rowangle import (
    RowAngle,
    axial_difference_deg,
    row_angle_from_headings,
    row_angle_from_passes,
)
from orchardmap.geo.trajectory import Passes, Trajectory, find_passes
from orchardmap.georef import (
    georeference_on_knots,
    georeference_points,
    knot_times,
    knot_transforms,
)
from orchardmap.heap import RowBuffer, one_arena, release_free_memory

_NO_TIMES = np.empty(0, np.float64)

__all__ = [
    "BuildResult",
    "run_build",
    "map_path_for",
    "BottomKSampler",
    "TileSampler",
    "two_pass_agreement",
    "input_sha256",
    "make_trajectory",
    "prepare_geometry",
]

logger = logging.getLogger(__name__)

#: seconds of frames decoded before a time window (:func:`run_build`'s ``time_windows_s``):
#: the ground tracker seeds each frame with the previous plane and the attitude smoother
#: averages a few frames, both settled well within this
WARMUP_S = 3.0
#: seconds decoded after the last window: the centred attitude average needs the next frames
TAIL_S = 1.0

#: reasons a frame is skipped (summary keys)
SKIP_REASONS = ("outside_gnss_time", "fix_gap", "turn", "unsteady_speed", "empty")


def map_path_for(base: str | Path, voxel_m: float, several: bool) -> Path:
    """Output path of the map of one voxel size: ``map.parquet`` or ``map_0.25.parquet``."""
    base = Path(base)
    if not several:
        return base
    return base.with_name(f"{base.stem}_{voxel_m:.2f}{base.suffix or '.parquet'}")


def input_sha256(path: str | Path) -> str:
    """SHA-256 of a file, or of a folder's files (sorted by relative name)."""
    p = Path(path)
    h = hashlib.sha256()
    files = [p] if p.is_file() else sorted(x for x in p.rglob("*") if x.is_file())
    for f in files:
        if p.is_dir():
            h.update(str(f.relative_to(p)).encode())
        with f.open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


class BottomKSampler:
    """A uniform random sample of at most ``k`` points from a stream (bottom-k random keys).

    >>> s = BottomKSampler(100, seed=1)
    >>> for _ in range(10):
    ...     s.add(np.zeros((50, 3)))
    >>> s.points().shape, s.seen
    ((100, 3), 500)
    """

    def __init__(self, k: int, seed: int = 0) -> None:
        self.k = int(k)
        self.rng = np.random.default_rng(seed)
        self._keys: list[np.ndarray] = []
        self._pts: list[np.ndarray] = []
        self._n = 0
        self.threshold = 1.0
        self.seen = 0

    def add(self, xyz: np.ndarray) -> None:
        n = xyz.shape[0]
        self.seen += n
        if n == 0:
            return
        keys = self.rng.random(n)
        sel = keys < self.threshold
        if not sel.any():
            return
        self._keys.append(keys[sel])
        self._pts.append(np.asarray(xyz[sel], np.float32))
        self._n += int(sel.sum())
        if self._n > 2 * self.k:
            self._shrink()

    def _shrink(self) -> None:
        keys = np.concatenate(self._keys)
        pts = np.concatenate(self._pts)
        if keys.size > self.k:
            part = np.argpartition(keys, self.k)[: self.k]
            self.threshold = float(keys[np.argpartition(keys, self.k)[self.k]])
            keys, pts = keys[part], pts[part]
        self._keys, self._pts, self._n = [keys], [pts], keys.size

    def points(self) -> np.ndarray:
        """The sample, shape (≤ k, 3), in random order."""
        if not self._pts:
            return np.zeros((0, 3), np.float32)
        self._shrink()
        order = np.argsort(self._keys[0])
        return self._pts[0][order]


#: a :class:`TileSampler` lowers its threshold once it holds more than this many times ``k``
#: points. What it holds, and so the pages its buffers have touched, stays within 1.25 k: at
#: 2 k the two samplers of a build went on filling their buffers to 16 MB over a drive's first
#: minutes, so a short drive's build peaked lower than a long one's
TILE_SAMPLER_SLACK = 1.25


class TileSampler:
    """All points of a random subset of ``tile_m`` × ``tile_m`` columns, at most ~``k`` points.

    A tile is kept when a hash of its index falls below a threshold that is lowered (dropping
    tiles) whenever the kept points exceed :data:`TILE_SAMPLER_SLACK` × ``k``: the kept tiles
    keep their full point density, so nearest-neighbour distances inside them are not inflated
    by subsampling, and two samplers with the same ``tile_m`` and ``salt`` keep the same tiles.
    """

    def __init__(self, k: int, tile_m: float = 1.0, salt: int = 0x9E3779B97F4A7C15) -> None:
        self.k = int(k)
        self.tile_m = float(tile_m)
        self.salt = np.uint64(salt & 0xFFFFFFFFFFFFFFFF)
        self.threshold = 1.0
        self._limit = int(TILE_SAMPLER_SLACK * self.k)
        # the kept points and their tiles' hashes: one buffer each (orchardmap.heap.RowBuffer)
        self._pts = RowBuffer((3,), np.float32)
        self._h = RowBuffer((), np.float64)
        self.seen = 0

    def _hash_tiles(self, ij: np.ndarray) -> np.ndarray:
        """Hash of integer tile indices (M, 2) to [0, 1)."""
        with np.errstate(over="ignore"):
            h = (
                (ij[:, 0].astype(np.uint64) * np.uint64(0x9E3779B185EBCA87))
                ^ (ij[:, 1].astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F))
                ^ self.salt
            )
            h ^= h >> np.uint64(31)
            h *= np.uint64(0xBF58476D1CE4E5B9)
            h ^= h >> np.uint64(29)
        return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)

    def _hash(self, xy: np.ndarray) -> np.ndarray:
        return self._hash_tiles(np.floor(xy / self.tile_m).astype(np.int64))

    def add(self, xyz: np.ndarray) -> None:
        n = xyz.shape[0]
        self.seen += n
        if n == 0:
            return
        tx = np.floor(xyz[:, 0] / self.tile_m)
        ty = np.floor(xyz[:, 1] / self.tile_m)
        x0, y0 = tx.min(), ty.min()
        sx, sy = tx.max() - x0 + 1, ty.max() - y0 + 1
        if np.isfinite(sx * sy) and sx * sy <= 4 * n + 64:
            # a frame covers few tiles: hash each tile of its bounding box once, then look
            # the points' tiles up (the same hash values as per point)
            s1 = int(sy)
            grid = np.stack(np.divmod(np.arange(int(sx) * s1), s1), axis=1)
            grid += np.array([x0, y0], np.int64)
            h_tile = self._hash_tiles(grid)
            if not (h_tile < self.threshold).any():
                return
            tx -= x0
            tx *= s1
            tx += ty
            tx -= y0
            h = np.take(h_tile, tx.astype(np.intp))
        else:
            h = self._hash_tiles(np.stack([tx, ty], axis=1).astype(np.int64))
        sel = h < self.threshold
        if sel.any():
            self._pts.append(np.compress(sel, xyz, axis=0))
            self._h.append(h[sel])
            if len(self._h) > self._limit:
                self.shrink(self.k)

    def shrink(self, k: int) -> None:
        """Lower the threshold until at most about ``k`` points are kept."""
        h = self._h.view()
        if h.size > k:
            u, cnt = np.unique(h, return_counts=True)
            cum = np.cumsum(cnt)
            j = int(np.searchsorted(cum, k, side="right"))
            self.threshold = float(u[j]) if j < u.size else self.threshold
            keep = h < self.threshold
            self._pts.keep(keep)
            self._h.keep(keep)

    def points(self) -> np.ndarray:
        self.shrink(self.k)
        return self._pts.view().copy()

    def tiles_below(self, threshold: float, xyz: np.ndarray) -> np.ndarray:
        """Mask of the points whose tile is below ``threshold`` (to align two samplers)."""
        return self._hash(xyz[:, :2]) < threshold

    def sample(self) -> tuple[np.ndarray, np.ndarray, float]:
        """What is kept: points (N, 3) float32, their tiles' hashes (N,) and the threshold
        (every point seen whose tile hashes below it is in)."""
        self.shrink(self.k)
        return self._pts.view().copy(), self._h.view().copy(), self.threshold

    def add_sample(self, pts: np.ndarray, h: np.ndarray, threshold: float) -> None:
        """Take in another sampler's :meth:`sample` (same ``tile_m`` and ``salt``, other
        points: a time chunk): the points of both whose tiles hash below both thresholds."""
        self.threshold = min(self.threshold, float(threshold))
        self.seen += int(h.shape[0])
        self._h.append(np.asarray(h, np.float64).reshape(-1))
        self._pts.append(np.asarray(pts, np.float32).reshape(-1, 3))
        keep = self._h.view() < self.threshold
        self._pts.keep(keep)
        self._h.keep(keep)
        if len(self._h) > self._limit:
            self.shrink(self.k)


def two_pass_check(samplers: dict[int, TileSampler]) -> dict:
    """:func:`two_pass_agreement` of the two pass directions' samplers (keys 1 and -1)."""
    pa, pb = samplers[1].points(), samplers[-1].points()
    # the same tiles on both sides: cut both to the lower of the two thresholds
    thr = min(samplers[1].threshold, samplers[-1].threshold)
    pa = pa[samplers[1].tiles_below(thr, pa)]
    pb = pb[samplers[-1].tiles_below(thr, pb)]
    return two_pass_agreement(pa, pb)


def two_pass_agreement(
    a: np.ndarray,
    b: np.ndarray,
    *,
    query_points: int = 20000,
    max_distance_m: float = 0.25,
    voxel_m: float = 0.25,
    min_each: int = 10,
    seed: int = 0,
) -> dict:
    """Agreement of canopy points seen by passes in opposite directions.

    ``a`` and ``b`` are full-density points of the same tiles (:class:`TileSampler`). The
    comparison is restricted to the canopy both directions saw well: voxels (``voxel_m``)
    holding at least ``min_each`` points of each. From a random subset of ``a``'s points there,
    the median nearest-neighbour distance (pykdtree) to ``b`` is the agreement; the same
    statistic against ``a`` itself with the query point left out is the sampling floor; the
    mean neighbour offset shows a systematic shift (lever arm, heading offset, clock offset).
    """
    # pykdtree: the same exact neighbours as scipy's cKDTree, without the 0.3 s import of
    # scipy.spatial that every build would pay
    from pykdtree.kdtree import KDTree

    out: dict[str, Any] = {"points_a": int(len(a)), "points_b": int(len(b))}
    if len(a) < 100 or len(b) < 100:
        out["median_nn_m"] = None
        return out
    a = np.ascontiguousarray(a, np.float64)
    b = np.ascontiguousarray(b, np.float64)
    k3 = np.floor(np.concatenate([a, b]) / voxel_m).astype(np.int64)
    k3 -= k3.min(axis=0)
    span = k3.max(axis=0) + 1
    packed = (k3[:, 0] * span[1] + k3[:, 1]) * span[2] + k3[:, 2]
    _, inv = np.unique(packed, return_inverse=True)
    inv = inv.reshape(-1)
    ca = np.bincount(inv[: len(a)], minlength=inv.max() + 1)
    cb = np.bincount(inv[len(a) :], minlength=inv.max() + 1)
    both = (ca >= min_each) & (cb >= min_each)
    ia = np.flatnonzero(both[inv[: len(a)]])
    out["shared_voxels"] = int(both.sum())
    out["shared_fraction_a"] = round(float(ia.size / len(a)), 4)
    if ia.size < 50:
        out["median_nn_m"] = None
        return out
    rng = np.random.default_rng(seed)
    qi = rng.choice(ia, size=min(query_points, ia.size), replace=False)
    q = a[qi]  # fancy indexing: a new C-contiguous array, as pykdtree needs
    d, i = KDTree(b).query(q, distance_upper_bound=max_distance_m)
    ok = np.isfinite(d)
    d0, _ = KDTree(a).query(q, k=2, distance_upper_bound=max_distance_m)
    d0 = d0[:, 1]
    ok0 = np.isfinite(d0)
    out.update(
        median_nn_m=round(float(np.median(d[ok])), 4) if ok.any() else None,
        same_direction_median_nn_m=round(float(np.median(d0[ok0])), 4) if ok0.any() else None,
        query_points=int(q.shape[0]),
    )
    if ok.any():
        off = b[i[ok]] - q[ok]
        out["mean_offset_row_m"] = [round(float(v), 4) for v in off.mean(axis=0)]
    return out


@dataclass
class Geometry:
    """Everything fixed before the frames stream: trajectory, row angle, passes, mount."""

    traj: Trajectory
    row: RowAngle
    passes: Passes
    r_mount: np.ndarray
    lever_arm_m: np.ndarray
    expected_normal: np.ndarray
    row_alternative: RowAngle | None = None


def antenna_path_summary(traj: Trajectory, row_angle_deg: float, every_s: float = 0.5) -> dict:
    """The RTK antenna's path in the map's row frame, one fixed epoch per ``every_s``:
    ``x_m``, ``y_m``, ``z_m`` (lists, cm rounded; z = 0 at the first fix). The mapping
    vehicle's wheels stand on the soil an antenna height below it, which ``prescribe`` sets
    against the terrain grid (the top of the ground returns: the grass)."""
    t = np.asarray(traj.time_s, np.float64)
    if t.size == 0:
        return {"every_s": every_s, "x_m": [], "y_m": [], "z_m": []}
    _, first = np.unique(np.floor((t - t[0]) / every_s), return_index=True)
    e, n, u = np.asarray(traj.enu_m, np.float64)[first].T
    x, y, z = enu2row(e, n, u, row_angle_deg)
    return {"every_s": every_s, **{k: np.round(np.asarray(a, np.float64), 2).tolist()
                                   for k, a in (("x_m", x), ("y_m", y), ("z_m", z))}}


def make_trajectory(track, cfg: BuildConfig) -> Trajectory:
    """The trajectory of the usable (RTK-fixed) epochs; raises :class:`NoFixError` if none."""
    if track is None or len(getattr(track, "time_s", ())) == 0:
        raise NoFixError("no GNSS epochs: the input holds no NMEA; give the log with --nmea")
    g = cfg.georef
    origin = None if g.origin is None else (g.origin.lat, g.origin.lon, g.origin.h)
    return Trajectory.from_track(
        track,
        fix_qualities=tuple(g.fix_qualities),
        max_gap_s=g.max_gap_s,
        heading_offset_deg=cfg.mount.heading_offset_deg,
        origin=origin,
        origin_round_deg=g.origin_round_deg,
        origin_round_m=g.origin_round_m,
    )


def prepare_geometry(track_or_traj, cfg: BuildConfig) -> Geometry:
    """Trajectory, row angle and passes from a GNSS track (see :func:`run_build`)."""
    traj = (
        track_or_traj
        if isinstance(track_or_traj, Trajectory)
        else make_trajectory(track_or_traj, cfg)
    )
    ra = cfg.row_angle
    hd = traj.heading_at_epochs() if ra.row_angle_deg is None else None
    if ra.row_angle_deg is not None:
        row = RowAngle(
            float(ra.row_angle_deg) % 180.0,
            float("nan"),
            0,
            0,
            float("nan"),
            float("nan"),
            method="given",
        )
    else:
        moving = np.isfinite(traj.speed_m_s) & (traj.speed_m_s >= ra.min_speed_m_s)
        try:
            row = row_angle_from_headings(
                hd[moving], bin_deg=ra.bin_deg, refine_halfwidth_deg=ra.refine_halfwidth_deg
            )
        except InputError as exc:
            raise InputError(f"{exc}; give the row bearing with --row-angle") from None
    st = cfg.steady

    def _passes(angle):
        return find_passes(
            traj,
            angle,
            max_heading_dev_deg=st.max_heading_dev_deg,
            min_pass_s=st.min_pass_s,
            min_speed_m_s=st.min_speed_m_s,
            speed_band=st.speed_band,
            steady_enabled=st.enabled,
        )

    passes = _passes(row.row_angle_deg)
    alt = None
    if ra.row_angle_deg is None and passes.count:
        # straight driving only: headings within 2° of the first estimate (no turn entries)
        dev = np.abs(axial_difference_deg(hd, row.row_angle_deg))
        sel = passes.pass_id * (passes.steady & (dev <= 2.0))
        try:
            alt = row_angle_from_passes(traj.enu_m, sel)
        except InputError:
            alt = None
        if alt is not None and ra.method == "passes":
            row, alt = alt, row
            passes = _passes(row.row_angle_deg)
    row_alt = alt
    m = cfg.mount
    r = mount_rotation(m.roll_deg, m.pitch_deg, m.yaw_deg)
    return Geometry(
        traj,
        row,
        passes,
        r,
        np.asarray(m.lever_arm_m, np.float64),
        expected_ground_normal_lidar(r),
        row_alt,
    )


@dataclass
class BuildResult:
    """What :func:`run_build` made: one map per voxel size and the summary."""

    maps: dict[float, Any]
    summary: dict
    paths: dict[float, Path] = field(default_factory=dict)


def _xyz_of(
    frame: np.ndarray, mask: np.ndarray | None, idx: np.ndarray | None = None
) -> np.ndarray:
    """``(N, 3)`` float32 x, y, z of the records of ``frame`` where ``mask`` (all when None;
    ``idx``: the positions of ``mask``, when known).

    The packed record layout leaves the float fields unaligned, where numpy gathers them
    field by field slowly; x, y, z are the first 12 bytes of a record, so the kept records'
    first 12 bytes are copied as one opaque item each instead (same values). A
    :class:`~orchardmap.sensors._stream.ColumnFrame` has them as three contiguous columns.
    """
    if isinstance(frame, dict):
        cols = (frame["x"], frame["y"], frame["z"])
        if mask is None:
            xyz = np.empty((cols[0].shape[0], 3), np.float32)
            for j, c in enumerate(cols):
                xyz[:, j] = c
            return xyz
        # positions once, then one gather per column (faster than compressing each column)
        idx = np.flatnonzero(mask) if idx is None else idx
        xyz = np.empty((idx.shape[0], 3), np.float32)
        for j, c in enumerate(cols):
            np.take(c, idx, out=xyz[:, j])
        return xyz
    f = frame.dtype.fields
    n = frame.shape[0]
    if (
        frame.flags.c_contiguous
        and all(f[k][0] == np.dtype("<f4") and f[k][1] == 4 * j for j, k in enumerate("xyz"))
        and n
    ):
        v = np.ndarray((n,), dtype="V12", buffer=frame, strides=(frame.dtype.itemsize,))
        v = np.ascontiguousarray(v) if mask is None else np.compress(mask, v)
        return v.view("<f4").reshape(-1, 3)
    xyz = np.column_stack([frame["x"], frame["y"], frame["z"]]).astype(np.float32, copy=False)
    return xyz if mask is None else xyz[mask]


def _terrain_points(p: _Pending, cfg: BuildConfig) -> np.ndarray:
    """Mask of a frame's kept ground returns the terrain grid takes (within its range)."""
    return p.keep & p.is_ground & (p.pts["range_m"] <= cfg.terrain.max_range_m)


def _out_of_range_times(frame) -> np.ndarray:
    """Times of the returns the decoder dropped for the range filter (empty when it did not)."""
    t = getattr(frame, "out_of_range_time_s", None)
    return _NO_TIMES if t is None else t


class _Kept:
    """The range-kept points of a frame without copying its (packed) record array.

    ``frame`` is a POINT_DTYPE record array or a ColumnFrame (string keys only).

    ``kept["intensity"]`` is that column of the kept points (gathered once, then cached);
    ``kept[index]`` the POINT_DTYPE records at those positions among the kept points.
    """

    __slots__ = ("frame", "idx", "_cols")

    def __init__(self, frame: np.ndarray, idx: np.ndarray | None) -> None:
        self.frame = frame
        self.idx = idx  # positions of the kept points in ``frame``; None: all of them
        self._cols: dict[str, np.ndarray] = {}

    def __getitem__(self, key):
        if isinstance(key, str):
            col = self._cols.get(key)
            if col is None:
                col = self.frame[key]
                if self.idx is not None:
                    col = col[self.idx]
                self._cols[key] = col
            return col
        key = np.asarray(key)
        if key.dtype == bool:
            key = np.flatnonzero(key)
        pos = key if self.idx is None else self.idx[key]
        if isinstance(self.frame, dict):
            # a column frame: the columns at those positions (read by name like records)
            return {name: col[pos] for name, col in self.frame.items()}
        return self.frame[pos]


@dataclass
class _Pending:
    seq: int
    frame_no: int
    pts: _Kept  # range-kept points (columns of the frame's POINT_DTYPE records)
    time_s: np.ndarray  # corrected times
    is_ground: np.ndarray
    height_m: np.ndarray  # signed height above the frame's ground plane
    pass_id: np.ndarray
    keep: np.ndarray  # steady (or steadiness off)
    t_mid: float
    xyz: np.ndarray  # (N, 3) LiDAR-frame metres of ``pts``
    labels: np.ndarray | None = None  # truth labels of ``pts`` (with --truth)
    # firings without a usable return, for the ray walk (times corrected, LiDAR-frame unit
    # directions, steady like ``keep``)
    nr_time_s: np.ndarray | None = None
    nr_dir: np.ndarray | None = None
    nr_keep: np.ndarray | None = None
    # points of ``pts`` inside the build's time windows (None: no windows; ``keep`` holds
    # them already), and whether the frame has any firing there (else it only warms up the
    # ground tracker and the attitude smoother)
    win: np.ndarray | None = None
    counted: bool = True
    # with rays: the no-return firings' knots and transforms and the ray origins' knots,
    # posed with the frame's own knots in one knot_transforms call (``_Accumulate._poses``)
    ray_poses: tuple | None = None


class _Worker:
    """One background thread running submitted calls in order (a bounded queue keeps memory
    flat: at most ``depth`` calls wait). The ray walk and the points file run here, beside the
    decode/ground/voxel stream: their compiled kernel and PROJ transform release the GIL, so a
    one-stream build uses a second core. Every call runs in submission order on one thread,
    so the sums and the file are the same bytes as when run inline. An exception in a call is
    raised again by the next :meth:`submit` or by :meth:`join`.

    ``depth`` 2: a waiting call holds its frame (1–3 MB with its georeferenced points), and
    the queue is full whenever the walk falls behind (a busy machine): at 4, the frames waiting
    added up to 8 MB to the build's peak at those moments, more often the longer the drive."""

    def __init__(self, name: str, depth: int = 2) -> None:
        import queue
        import threading

        self._q: Any = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self.cpu_s = 0.0  # the thread's CPU seconds, once joined
        self.name = name
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                self.cpu_s = time.thread_time()
                return
            if self._error is None:
                try:
                    item[0](*item[1])
                except BaseException as exc:  # raised again in the submitting thread
                    self._error = exc
            item = None  # hold no frame while waiting

    def submit(self, fn: Callable, *args) -> None:
        if self._error is not None:
            self.join()
        self._q.put((fn, args))

    def stop(self) -> None:
        """Let the thread end after the calls already submitted (without waiting)."""
        if self._thread.is_alive():
            self._q.put(None)

    def join(self) -> None:
        """Wait for every submitted call; raise the first error one of them raised."""
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join()
        if self._error is not None:
            err, self._error = self._error, None
            raise err


class _CloudWriter:
    """Georeferenced classified LAZ/LAS (docs/architecture.md point-cloud contract)."""

    def __init__(
        self, path: Path, origin, row_angle_deg: float, config: dict | None = None
    ) -> None:
        import laspy
        from pyproj import CRS, Transformer

        from orchardmap.geo.frames import utm_epsg

        self.path = Path(path)
        lat0, lon0, h0 = origin
        self.epsg = utm_epsg(lat0, lon0)
        zone = self.epsg % 100
        south = " +south" if self.epsg // 100 == 327 else ""
        # ENU at the origin → ECEF → geodetic → UTM, one PROJ pipeline (exact, in C)
        self._tf = Transformer.from_pipeline(
            f"+proj=pipeline +step +inv +proj=topocentric +ellps=WGS84 +lat_0={lat0!r} "
            f"+lon_0={lon0!r} +h_0={h0!r} +step +inv +proj=cart +ellps=WGS84 "
            f"+step +proj=utm +zone={zone}{south} +ellps=WGS84"
        )
        th = np.deg2rad(row_angle_deg)
        self._c, self._s = np.cos(th), np.sin(th)
        e0, n0 = self._tf.transform(0.0, 0.0, 0.0)[:2]
        hdr = laspy.LasHeader(point_format=6, version="1.4")
        hdr.offsets = np.array(
            [np.floor(e0 / 1000) * 1000, np.floor(n0 / 1000) * 1000, np.floor(h0)]
        )
        hdr.scales = np.array([0.001, 0.001, 0.001])
        hdr.add_crs(CRS.from_epsg(self.epsg))
        hdr.add_extra_dims(
            [
                laspy.ExtraBytesParams(name="pass_id", type=np.uint16),
                laspy.ExtraBytesParams(name="frame", type=np.uint32),
                laspy.ExtraBytesParams(name="ring", type=np.uint8),
                laspy.ExtraBytesParams(name="range_m", type=np.float32),
            ]
        )
        meta = {
            "origin": {"lat": lat0, "lon": lon0, "h": h0},
            "row_angle_deg": row_angle_deg,
            "frames": frame_definitions(),
            "config": config or {},
            "version": __version__,
        }
        hdr.vlrs.append(
            laspy.VLR(
                user_id="orchardmap",
                record_id=1,
                description="build metadata (JSON)",
                record_data=json.dumps(meta).encode(),
            )
        )
        self._hdr = hdr
        self._w = laspy.open(
            str(self.path), mode="w", header=hdr, do_compress=self.path.suffix.lower() == ".laz"
        )
        self.points = 0

    def write(self, xyz_row, pts, time_s, is_ground, pass_id) -> None:
        import laspy

        from orchardmap.io.pointfile import utc2gps_adjusted

        n = xyz_row.shape[0]
        if n == 0:
            return
        x, y = xyz_row[:, 0], xyz_row[:, 1]
        e = x * self._c + y * self._s
        nn = -x * self._s + y * self._c
        ue, un, uh = self._tf.transform(e, nn, xyz_row[:, 2])
        rec = laspy.ScaleAwarePointRecord.zeros(n, header=self._hdr)
        rec.x, rec.y, rec.z = ue, un, uh
        rec.intensity = pts["intensity"].astype(np.uint16) * 257
        rec.return_number = np.clip(pts["return"], 1, 15)
        rec.number_of_returns = np.clip(pts["return"], 1, 15)
        rec.classification = np.where(is_ground, 2, 5).astype(np.uint8)
        rec.gps_time = utc2gps_adjusted(time_s)
        rec.pass_id = pass_id
        rec.frame = pts["frame"]
        rec.ring = pts["ring"]
        rec.range_m = pts["range_m"]
        self._w.write_points(rec)
        self.points += n

    def close(self) -> None:
        self._w.close()


class _Tee:
    """The points file and a point sink, fed the same points in the same order."""

    def __init__(self, *sinks) -> None:
        self.sinks = sinks

    def write(self, *args) -> None:
        for s in self.sinks:
            s.write(*args)


@dataclass
class _Taken:
    """A frame the intake let through: its firings' GNSS times, the range filter's mask,
    its firings inside the time windows (None: no windows), passes and steadiness."""

    frame: Any
    t: np.ndarray  # (N,) s, GNSS clock
    rng_ok: np.ndarray  # (N,) bool
    n_ok: int
    win: np.ndarray | None
    counted: bool  # any firing inside the windows
    pid: np.ndarray
    keep: np.ndarray


class _Intake:
    """The first stage of a frame: its times on the GNSS clock (the decoder's clock checked
    on the first frame), the range filter, the time windows, and whether it can be used
    (GNSS time and coverage, a pass, steady driving). :meth:`frame` counts what it drops in
    ``counts``, ``skipped``, ``pts_drop`` and ``ray_counts`` and says what to do with it."""

    STOP = "stop"  # past the last window: the stream ends here

    def __init__(self, cfg: BuildConfig, scan, geo: Geometry, windows, decode_s, *,
                 gnss_minus_host, counts: Counter, skipped: Counter, pts_drop: Counter,
                 ray_counts: Counter, lidar_range: list) -> None:
        self.cfg, self.scan, self.windows = cfg, scan, windows
        self.traj, self.passes = geo.traj, geo.passes
        self.decode_from_s, self.decode_until_s = decode_s
        self.gnss_minus_host = gnss_minus_host
        self.counts, self.skipped, self.pts_drop = counts, skipped, pts_drop
        self.ray_counts, self.lidar_range = ray_counts, lidar_range
        self.use_rays = bool(cfg.voxels.rays)
        self.rmin, self.rmax = cfg.range_filter.min_m, cfg.range_filter.max_m
        self.t_lo, self.t_hi = self.traj.time_range_s
        self.time_offset = float(cfg.decode.lidar_time_offset_s)
        self.clock: dict[str, Any] = {"gnss_minus_host_s": gnss_minus_host,
                                      "lidar_time_offset_s": self.time_offset}
        self._clock_checked = False

    def _check_clock(self) -> None:
        """The decoder's time source, once: host capture times move to the GNSS clock; a
        LiDAR clock far from the GNSS clock is reported."""
        self._clock_checked = True
        info, clock, gmh = self.scan.decoder.info, self.clock, self.gnss_minus_host
        clock["time_source"] = info.get("time_source")
        lmh = info.get("lidar_minus_host_s")
        clock["lidar_minus_host_s"] = lmh
        if info.get("time_source") == "host" and gmh is not None:
            # host capture times on the GNSS clock
            self.time_offset += gmh
            clock["host_time_corrected_by_s"] = gmh
        if lmh is not None and gmh is not None:
            lmg = lmh + self.time_offset - gmh
            clock["lidar_minus_gnss_s"] = round(lmg, 6)
            if abs(lmg) > self.cfg.decode.max_clock_offset_s and info.get("time_source") != "host":
                clock["problem"] = (
                    f"LiDAR clock is {lmg:+.3f} s from the GNSS clock; "
                    "use --time-source host (or decode.lidar_time_offset_s)"
                )
                logger.warning(clock["problem"])

    def frame(self, frame) -> _Taken | str | None:
        """A :class:`_Taken`; :data:`STOP`; a skip reason (``outside_gnss_time``,
        ``fix_gap``, ``turn``, ``unsteady_speed``, ``empty``: the frame breaks the ground
        tracking and attitude smoothing); or None (nothing in it, or only before the
        windows' warm-up)."""
        cfg, windows, counts = self.cfg, self.windows, self.counts
        n0 = frame.shape[0]
        # returns the decoder dropped for the range filter: they count, and take part in the
        # frame's time span and steadiness, as when the build filtered them itself
        t_out = _out_of_range_times(frame)
        n_out = t_out.shape[0]
        if n0 + n_out == 0:
            if windows is None:
                self.skipped["empty"] += 1
            return None
        if not self._clock_checked and self.scan.decoder is not None:
            self._check_clock()
        time_offset = self.time_offset
        t = np.asarray(frame["time_s"], np.float64) + time_offset
        if n_out:
            t_out = t_out + time_offset
        tf0 = min(float(t.min(initial=np.inf)), float(t_out.min(initial=np.inf)))
        tf1 = max(float(t.max(initial=-np.inf)), float(t_out.max(initial=-np.inf)))
        range_m = frame["range_m"]
        rng_ok = (range_m >= self.rmin) & (range_m <= self.rmax)
        n_ok = int(np.count_nonzero(rng_ok))
        win = None  # firings of this frame inside the time windows (None: no windows)
        if windows is not None:
            if tf1 < self.decode_from_s:
                return None
            if tf0 >= self.decode_until_s:
                return self.STOP
            win = _in_windows(t, windows)
            n_win_out = int(np.count_nonzero(_in_windows(t_out, windows))) if n_out else 0
            n_win = int(np.count_nonzero(win))
            n_win_ok = int(np.count_nonzero(rng_ok & win))
            counted = n_win + n_win_out > 0
        else:
            n_win, n_win_out, n_win_ok, counted = n0, n_out, n_ok, True
        if counted:
            counts["points_in"] += n_win + n_win_out
            self.lidar_range[0] = min(self.lidar_range[0], tf0)
            self.lidar_range[1] = max(self.lidar_range[1], tf1)
            counts["points_in_range"] += n_win_ok
            self.pts_drop["range"] += int(n_win - n_win_ok) + n_win_out
        reason = None
        if tf1 < self.t_lo or tf0 > self.t_hi:
            reason = "outside_gnss_time"
        elif not self.traj.covered(np.array([tf0, 0.5 * (tf0 + tf1), tf1])).all():
            reason = "fix_gap"
        pid = keep = None
        if reason is None:
            pid, steady = self.passes.label(t)
            keep = steady if cfg.steady.enabled else np.ones(n0, bool)
            any_keep, any_pass = bool(keep.any()), bool((pid > 0).any())
            if n_out and not (any_keep and any_pass):
                pid_o, steady_o = self.passes.label(t_out)
                any_keep = any_keep or not cfg.steady.enabled or bool(steady_o.any())
                any_pass = any_pass or bool((pid_o > 0).any())
            if not any_keep:
                reason = "turn" if not any_pass else "unsteady_speed"
        if reason is None and n_ok == 0:
            reason = "empty"
        if reason is not None:
            if counted:
                if self.use_rays and reason in ("outside_gnss_time", "fix_gap"):
                    nr_t = getattr(frame, "no_return_time_s", _NO_TIMES)
                    n_nr = (nr_t.shape[0] if win is None else
                            int(np.count_nonzero(_in_windows(nr_t + time_offset, windows))))
                    self.ray_counts["skipped_unknown_pose"] += n_win_ok + n_nr
                self.skipped[reason] += 1
                self.pts_drop[reason] += n_win_ok
            return reason
        if win is not None:
            # the frame takes part in the ground tracking and attitude smoothing as a whole,
            # but only its firings inside the windows reach the sums
            keep = keep & win
        return _Taken(frame, t, rng_ok, n_ok, win, counted, pid, keep)


class _Ground:
    """The second stage: the range-filtered points of a frame split into ground and the rest
    by the tracker (each frame's plane seeds the next), their height above it, the ground
    split scored against the truth labels, the frame's attitude from its plane. Makes the
    :class:`_Pending` frame the attitude queue holds."""

    def __init__(self, cfg: BuildConfig, geo: Geometry, tracker, *, windows, use_ground: bool,
                 want_no_returns: bool, truth, gscore, ground_stats: dict,
                 stage: Counter) -> None:
        self.cfg, self.geo, self.tracker, self.windows = cfg, geo, tracker, windows
        self.use_ground, self.want_no_returns = use_ground, want_no_returns
        self.truth, self.gscore = truth, gscore
        self.ground_stats, self.stage = ground_stats, stage

    def frame(self, f: _Taken, seq: int, time_offset: float):
        """``(pending frame, pitch_deg, roll_deg)`` (NaN without a ground attitude)."""
        from orchardmap.ground import plane_distance_m

        frame, counted, win, n0 = f.frame, f.counted, f.win, f.frame.shape[0]
        ridx = None if f.n_ok == n0 else np.flatnonzero(f.rng_ok)
        pts = _Kept(frame, ridx)
        tk = f.t if ridx is None else f.t[ridx]
        xyz = _xyz_of(frame, None if ridx is None else f.rng_ok, ridx)
        g0 = time.perf_counter()
        res = self.tracker.segment(xyz)
        self.stage["ground"] += time.perf_counter() - g0
        gs = self.ground_stats
        if counted:
            gs["frames"] += 1
            gs["iterations_sum"] += int(res.iterations)
        is_ground = np.asarray(res.is_ground, bool)
        if res.ok:
            if counted:
                gs["inlier_fraction_sum"] += float(res.inlier_fraction)
            if res.height_m is not None:
                height = res.height_m
            else:
                height = plane_distance_m(xyz, res.plane)
        else:
            gs["failed"] += int(counted)
            height = np.full(xyz.shape[0], np.nan)
        labels = None
        if self.gscore is not None:
            labels = self.truth.point_labels(pts["packet"], pts["slot"])
            if win is None:
                self.gscore.add(is_ground, labels)
            else:  # the points of the windows only, as for every other count
                w = win if ridx is None else win[ridx]
                self.gscore.add(is_ground[w], labels[w])
        t_mid = float(0.5 * (tk.min() + tk.max()))
        p = _Pending(
            seq,
            int(frame["frame"][0]),
            pts,
            tk,
            is_ground,
            height,
            f.pid if ridx is None else np.take(f.pid, ridx),
            f.keep if ridx is None else np.take(f.keep, ridx),
            t_mid,
            xyz,
            labels,
            win=None if win is None else (win if ridx is None else np.take(win, ridx)),
            counted=counted,
        )
        if self.want_no_returns:
            nr_t = getattr(frame, "no_return_time_s", _NO_TIMES)
            if nr_t.size:
                nr_t = nr_t + time_offset
                _, steady_nr = self.geo.passes.label(nr_t)
                p.nr_time_s = nr_t
                p.nr_dir = frame.no_return_dir
                p.nr_keep = steady_nr if self.cfg.steady.enabled else np.ones(nr_t.size, bool)
                if self.windows is not None:
                    p.nr_keep = p.nr_keep & _in_windows(nr_t, self.windows)
        pitch = roll = np.nan
        if self.use_ground and res.ok:
            pitch, roll = attitude_from_plane(res.plane, self.geo.r_mount)
        return p, pitch, roll


class _AttitudeQueue:
    """Frames wait here until the smoothed attitude of their neighbours is known (a centred
    average), then leave in order; :meth:`fn_for` gives a frame's attitude function.

    ``released`` holds the smoothed ``(time, pitch, roll)`` by frame sequence number.
    """

    def __init__(self, traj, att_cfg, *, use_ground: bool, use_receiver: bool,
                 receiver_pitch: bool, receiver_roll: bool) -> None:
        self.traj = traj
        self.att_cfg = att_cfg
        self.use_ground = use_ground
        self.use_receiver = use_receiver
        self.receiver_pitch = receiver_pitch
        self.receiver_roll = receiver_roll
        self.smoother = AttitudeSmoother(att_cfg.smoothing_frames, att_cfg.max_tilt_deg)
        self.pending: deque[_Pending] = deque()
        self.released: dict[int, tuple[float, float, float]] = {}
        self._seq_of_time: dict[float, int] = {}
        self.last_seq_time: float | None = None

    def fn_for(self, p: _Pending):
        """``fn(times) -> (pitch_deg, roll_deg)`` for the frame (None: no attitude)."""
        traj, released = self.traj, self.released
        use_receiver, use_ground = self.use_receiver, self.use_ground
        receiver_pitch, receiver_roll = self.receiver_pitch, self.receiver_roll
        if use_receiver and (not use_ground or (receiver_pitch and receiver_roll)):
            return traj.receiver_attitude
        if not use_ground:
            return None
        keys = [s for s in (p.seq - 1, p.seq, p.seq + 1) if s in released]
        tt = np.array([released[s][0] for s in keys])
        pp = np.array([released[s][1] for s in keys])
        rr = np.array([released[s][2] for s in keys])
        terrain_from_track = self.att_cfg.terrain_from_track

        def fn(times):
            pitch = np.interp(times, tt, pp)
            roll = np.interp(times, tt, rr)
            if terrain_from_track:
                tp, tr_ = traj.terrain_attitude_deg(times)
                pitch = pitch + tp
                roll = roll + tr_
            if use_receiver:
                # the receiver's pitch where it sends one; its roll only when it measures it
                rp, rr_ = traj.receiver_attitude(times)
                pitch = rp if receiver_pitch else pitch
                roll = rr_ if receiver_roll else roll
            return pitch, roll

        return fn

    def push(self, p: _Pending, pitch_deg: float, roll_deg: float) -> None:
        """Queue a frame with its own (unsmoothed) attitude estimate."""
        self.pending.append(p)
        if self.use_ground:
            self._seq_of_time[p.t_mid] = p.seq
            self._take(self.smoother.push(p.t_mid, pitch_deg, roll_deg))
            self.last_seq_time = p.t_mid

    def ready(self, final: bool = False) -> Iterator[_Pending]:
        """The frames whose neighbours' attitudes are known (every queued one if ``final``)."""
        while self.pending:
            p = self.pending[0]
            if not final and self.use_ground and (p.seq + 1) not in self.released:
                break
            self.pending.popleft()
            yield p
            for s in [s for s in self.released if s < p.seq - 1]:
                del self.released[s]

    def gap(self) -> Iterator[_Pending]:
        """A skipped frame ends the sequence: every queued frame leaves, smoothing restarts."""
        if self.last_seq_time is None:
            return
        self._take(self.smoother.flush())
        yield from self.ready(final=True)
        self.smoother.reset()
        self.released.clear()
        self.last_seq_time = None

    def finish(self) -> Iterator[_Pending]:
        if self.use_ground:
            self._take(self.smoother.flush())
        yield from self.ready(final=True)

    def _take(self, items) -> None:
        # smoothed (time, pitch, roll) of frames, filed under their sequence numbers
        for t, pi, ro in items:
            self.released[self._seq_of_time.pop(t)] = (t, pi, ro)


class _Accumulate:
    """The last stage of a frame: georeference what something reads, add the canopy to the
    voxel sums of every size, walk the rays, add the ground returns to the terrain grid, feed
    the self-check samplers, the points file and the truth checks. Counts go to ``counts``,
    ``pts_drop`` and ``ray_counts``, seconds to ``stage`` and ``voxel_s``."""

    def __init__(self, cfg: BuildConfig, *, geo: Geometry, row_angle: float, accs: dict,
                 terrain_acc, samplers: dict, writer, truth, tcent, trunk_label,
                 counts: Counter, pts_drop: Counter, ray_counts: Counter, stage: Counter,
                 voxel_s: dict, att_log: np.ndarray, use_ground: bool,
                 overlap: bool = False) -> None:
        import weakref

        self.cfg, self.geo, self.row_angle = cfg, geo, row_angle
        self.traj, self.passes = geo.traj, geo.passes
        self.use_rays, self.rmax = bool(cfg.voxels.rays), cfg.range_filter.max_m
        self.accs, self.terrain_acc, self.samplers = accs, terrain_acc, samplers
        self.writer, self.truth, self.tcent, self.TRUNK = writer, truth, tcent, trunk_label
        self.counts, self.pts_drop = counts, pts_drop
        self.stage, self.voxel_s, self.att_log = stage, voxel_s, att_log
        self.use_ground = use_ground
        # the ray walk's counts and seconds are its own (it may run on a thread of its own),
        # added to the caller's by :meth:`close`
        self._ray_counts_out, self.ray_counts = ray_counts, Counter()
        self._ray_s = dict.fromkeys(accs, 0.0)
        self._rays_bg = self._cloud_bg = None
        self.thread_cpu_s: dict[str, float] = {}  # background threads' CPU seconds
        if overlap and self.use_rays and any(a.rays is not None for a in accs.values()):
            self._rays_bg = _Worker("orchardmap-rays")
            weakref.finalize(self, self._rays_bg.stop)
        if overlap and writer is not None:
            self._cloud_bg = _Worker("orchardmap-points-file")
            weakref.finalize(self, self._cloud_bg.stop)

    def close(self) -> None:
        """Wait for the background ray walk and points file; add their counts and seconds."""
        for w, name in ((self._rays_bg, "rays"), (self._cloud_bg, "points_file")):
            if w is not None:
                w.join()
                self.thread_cpu_s[name] = w.cpu_s
        self._rays_bg = self._cloud_bg = None
        self._ray_counts_out.update(self.ray_counts)
        self.ray_counts.clear()
        for size, s in self._ray_s.items():
            self.voxel_s[size] += s
            self._ray_s[size] = 0.0

    def frame(self, p: _Pending, fn) -> None:
        """Georeference what something reads of one frame and add it to every sum."""
        c0 = time.perf_counter()
        # only the points something reads are georeferenced: the canopy (map, self-checks),
        # every kept point for the points file, the true trunk points for the self.truth check
        band_truth = None
        tmask = _terrain_points(p, self.cfg) if self.terrain_acc is not None else None
        if self.truth is not None and self.tcent is not None and self.truth.labels is not None:
            band_truth = p.labels == self.TRUNK
        if self.writer is not None:
            need = p.keep
        else:
            # with rays every kept return ends a ray (ground ones too): all are georeferenced
            need = p.keep if self.use_rays else p.keep & ~p.is_ground
            if band_truth is not None:
                need |= p.keep & band_truth
            if tmask is not None:
                need |= tmask
        idx = np.flatnonzero(need)
        xyz_sel, valid = self._poses(p, idx, fn)
        if fn is not None and self.use_ground and p.counted:
            a = fn(np.array([p.t_mid]))
            pa, ro = float(a[0][0]), float(a[1][0])
            self.att_log[:] += (1.0, pa, pa * pa, ro, ro * ro)
        c1 = time.perf_counter()
        self.stage["georef"] += c1 - c0
        keep = valid & p.keep
        if p.win is None:
            self.pts_drop["fix_gap"] += int(np.count_nonzero(~valid))
            self.pts_drop["not_steady"] += int(np.count_nonzero(valid & ~p.keep))
        else:
            self.pts_drop["fix_gap"] += int(np.count_nonzero(~valid & p.win))
            self.pts_drop["not_steady"] += int(np.count_nonzero(valid & ~p.keep & p.win))
        canopy = keep & ~p.is_ground
        n_keep = int(np.count_nonzero(keep))
        n_canopy = int(np.count_nonzero(canopy))
        self.counts["points_kept"] += n_keep
        self.counts["points_ground"] += n_keep - n_canopy
        self.counts["points_canopy"] += n_canopy
        if not n_keep:
            return
        self.counts["frames_used"] += 1
        if self.use_rays:
            if self._rays_bg is not None:
                self._rays_bg.submit(self._rays, p, xyz_sel, idx, valid, fn)
            else:
                self._rays(p, xyz_sel, idx, valid, fn)
            c1 = time.perf_counter()
        pid = p.pass_id
        sel_canopy = canopy[idx]  # which of the georeferenced points are canopy
        every = n_canopy == idx.shape[0]
        cidx = idx if every else idx[sel_canopy]
        if cidx.size:
            cp = pid[cidx]
            # np.take along axis 0: several times faster than fancy row indexing
            xc = xyz_sel if every else np.take(xyz_sel, np.flatnonzero(sel_canopy), axis=0)
            ic = p.pts["intensity"][cidx]
            one_pass = bool(cp[0] == cp[-1]) and bool(np.all(cp == cp[0]))
            for v in cp[:1] if one_pass else np.unique(cp):
                if one_pass:
                    xs, it = xc, ic
                else:
                    j = np.flatnonzero(cp == v)
                    xs, it = np.take(xc, j, axis=0), ic[j]
                for size, acc in self.accs.items():
                    a0 = time.perf_counter()
                    acc.add(xs, it, p.frame_no, int(v))
                    self.voxel_s[size] += time.perf_counter() - a0
            c2 = time.perf_counter()
            self.stage["voxels"] += c2 - c1
            if self.passes.count:
                if one_pass:
                    s0 = int(self.passes.direction[max(int(cp[0]) - 1, 0)])
                    for s in (1, -1):
                        self.samplers[s].add(xc if s == s0 else xc[:0])
                else:
                    d = self.passes.direction[np.maximum(cp.astype(np.int64) - 1, 0)]
                    for s in (1, -1):
                        self.samplers[s].add(np.take(xc, np.flatnonzero(d == s), axis=0))
            self.stage["self_checks"] += time.perf_counter() - c2
        if self.terrain_acc is not None:
            c5 = time.perf_counter()
            tsel = tmask[idx] & valid[idx]
            self.terrain_acc.add(np.compress(tsel, xyz_sel, axis=0))
            self.stage["terrain"] += time.perf_counter() - c5
        if self.writer is not None:
            kv = valid[idx]  # idx holds every kept point here
            k = idx[kv]
            args = (xyz_sel[kv], p.pts[k], p.time_s[k], p.is_ground[k], pid[k])
            if self._cloud_bg is not None:
                self._cloud_bg.submit(self._write_points, *args)
            else:
                self._write_points(*args)
        if self.truth is not None and self.tcent is not None:
            if band_truth is not None:
                # the points truly on a trunk: where the build put them vs the true trunk axis
                band = keep & band_truth
            else:
                band = keep & ~p.is_ground & (p.height_m > 0.25) & (p.height_m < 0.55)
            self.tcent.add(np.compress(band[idx], xyz_sel[:, :2], axis=0))

    def _pose_args(self, fn) -> dict:
        """The georeferencing's keyword arguments of this drive (mount, lever arm, row frame)
        with the attitude function ``fn``."""
        return {"mount_rotation": self.geo.r_mount, "lever_arm_m": self.geo.lever_arm_m,
                "row_angle_deg": self.row_angle, "attitude": fn}

    def _poses(self, p: _Pending, idx, fn):
        """The frame's points at ``idx`` georeferenced (``georeference_points``). With rays,
        the no-return firings' knots and the ray origins' knots are posed in the same
        knot_transforms call and kept in ``p.ray_poses`` for the walk: per frame that call
        costs its overhead, not its ~30 knots. Same arithmetic as posing each apart."""
        t_nr = None
        if self.use_rays and p.nr_time_s is not None and p.nr_time_s.size and p.xyz.shape[0]:
            t_nr = p.nr_time_s if p.nr_keep.all() else p.nr_time_s[p.nr_keep]
        if t_nr is None or not t_nr.shape[0]:
            return georeference_points(p.xyz, p.time_s, self.traj, index=idx,
                                       **self._pose_args(fn))
        knots_f = knot_times(p.time_s)
        lo, hi = float(t_nr.min()), float(t_nr.max())
        knots_nr = knot_times(np.array([lo, hi]))  # knot_times(t_nr): only its ends decide
        # the origins' knots span every ray's time: the kept returns' (all of them while the
        # frame's knots all have a pose, checked in _walk) and the no-return firings'
        if p.keep.any():
            tk = p.time_s[p.keep]
            lo, hi = min(lo, float(tk.min())), max(hi, float(tk.max()))
        knots_o = knot_times(np.array([lo, hi]))
        m, b, kv = knot_transforms(np.concatenate([knots_f, knots_nr, knots_o]), self.traj,
                                   **self._pose_args(fn))
        nf, n1 = knots_f.size, knots_f.size + knots_nr.size
        dt = float(knots_o[1] - knots_o[0]) if knots_o.size > 1 else 1.0
        p.ray_poses = (knots_nr, m[nf:n1], b[nf:n1], kv[nf:n1],
                       (float(knots_o[0]), dt, b[n1:]) if kv[:nf].all() else None)
        return georeference_on_knots(p.xyz, p.time_s, knots_f, m[:nf], b[:nf], kv[:nf],
                                     index=idx)

    def _write_points(self, *args) -> None:
        c0 = time.perf_counter()
        self.writer.write(*args)
        self.stage["points_file"] += time.perf_counter() - c0

    def _rays(self, p: _Pending, xyz_sel, idx, valid, fn) -> None:
        """Every kept firing of the frame as a ray from the LiDAR origin at its own pose: to
        its return (a hit unless ground), or for no return, to the range filter's maximum."""
        r0 = time.perf_counter()
        self._walk(p, xyz_sel, idx, valid, fn)
        self.stage["rays"] += time.perf_counter() - r0

    def _walk(self, p: _Pending, xyz_sel, idx, valid, fn) -> None:
        # the returns, then the no-return firings: two walks into the same window in that
        # order add to every voxel what one walk of both concatenated adds, to the bit, without
        # copying the returns' ends (usually every georeferenced point) into a batch of both
        kv = (valid & p.keep)[idx]
        n_ret = int(np.count_nonzero(kv))
        every = n_ret == kv.shape[0]
        ti = idx if every else idx[kv]
        parts = [(p.time_s[ti], xyz_sel if every else xyz_sel[kv], ~p.is_ground[ti])]
        self.ray_counts["returns"] += n_ret
        self.ray_counts["skipped_unknown_pose"] += int(np.count_nonzero(p.keep & ~valid))
        if p.nr_time_s is not None and p.nr_time_s.size:
            nr_keep = p.nr_keep
            if nr_keep.all():
                t_nr, d = p.nr_time_s, p.nr_dir * np.float32(self.rmax)
            else:
                sel = np.flatnonzero(nr_keep)
                t_nr, d = p.nr_time_s[sel], p.nr_dir[sel] * np.float32(self.rmax)
        else:
            t_nr = None
        origins = None
        if t_nr is not None and t_nr.shape[0]:
            if p.ray_poses is not None:
                # posed by _poses in the frame's own knot_transforms call
                knots_nr, m_nr, b_nr, kv_nr, origins = p.ray_poses
                e_nr, v_nr = georeference_on_knots(d, t_nr, knots_nr, m_nr, b_nr, kv_nr)
            else:  # a frame of no-return firings only
                e_nr, v_nr = georeference_points(d, t_nr, self.traj, **self._pose_args(fn))
            n_nr = int(np.count_nonzero(v_nr))
            self.ray_counts["no_return"] += n_nr
            self.ray_counts["skipped_unknown_pose"] += v_nr.shape[0] - n_nr
            if n_nr < v_nr.shape[0]:
                e_nr, t_nr = e_nr[v_nr], t_nr[v_nr]
                origins = None  # the span may shrink to the firings with a pose: posed again
            if n_nr:
                parts.append((t_nr, e_nr, np.zeros(n_nr, bool)))
        parts = [q for q in parts if q[0].shape[0]]
        if not parts:
            return
        if origins is not None:
            k0, kdt, kb = origins
        else:
            # the knots span every ray's time: only the first and last time decide them
            t_span = np.array([min(float(q[0].min()) for q in parts),
                               max(float(q[0].max()) for q in parts)])
            k0, kdt, kb = _lidar_origin_knots(t_span, self.traj, self.geo, self.row_angle, fn)
        for size, acc in self.accs.items():
            if acc.rays is None:
                continue
            a0 = time.perf_counter()
            for t, e, h in parts:
                acc.add_ray_batch_timed(t, k0, kdt, kb, e, h)
            self._ray_s[size] += time.perf_counter() - a0


def run_build(
    scan_path: str | os.PathLike[str],
    *,
    config: BuildConfig | None = None,
    nmea_path: str | os.PathLike[str] | None = None,
    map_paths: dict[float, Path] | None = None,
    points_path: str | os.PathLike[str] | None = None,
    truth_dir: str | os.PathLike[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
    max_frames: int | None = None,
    two_pass_sample: int = TWO_PASS_SAMPLE,
    time_windows_s: Sequence[tuple[float, float]] | None = None,
    gnss_track: Any = None,
    overlap: bool = True,
    register_to: str | os.PathLike[str] | None = None,
    register_window_s: float | None = None,
    point_sink: Any = None,
) -> BuildResult:
    """Build voxel map(s) from a drive.

    Parameters
    ----------
    scan_path : path
        Recording (pcap, pcapng, ROS 2 bag) with the LiDAR packets (and usually the NMEA).
    config : BuildConfig, optional
        Every stage's settings (defaults when omitted). ``config.voxels.voxel_m`` lists the
        voxel sizes: each gets its own map, all sharing the decode and georeferencing.
    nmea_path : path, optional
        A separate NMEA log.
    map_paths : dict, optional
        ``{voxel_m: path}`` to save each map to; maps are only returned when omitted.
    points_path : path, optional
        Also write the georeferenced, classified cloud (LAS 1.4 / LAZ, UTM of the origin).
    truth_dir : path, optional
        A simulated drive's folder: adds ground-split, row-angle and tree-position accuracy.
    progress : callable, optional
        Called as ``progress(frames_done, lidar_bytes_or_0)`` after every frame.
    max_frames : int, optional
        Stop after this many decoded frames (tests, previews).
    time_windows_s : sequence of (t0, t1), optional
        Build only the firings whose (corrected, UTC seconds) time falls in one of these
        half-open windows ``[t0, t1)`` (sorted, not overlapping). The frames from
        :data:`WARMUP_S` before the first window to :data:`TAIL_S` after the last are decoded
        and run through the ground tracker and the attitude smoother, so a window's firings
        get the same treatment as in a longer build; the frames before are not decoded. The
        grid is the configuration's: give ``georef.origin`` and ``row_angle.row_angle_deg``
        so that builds of different windows share it (else both come from the whole GNSS
        track, which every window reads alike). A window without usable frames gives empty
        maps instead of an error.
    gnss_track : GnssTrack, optional
        The drive's GNSS track, already read (a time-chunked build reads it once).
    overlap : bool
        Walk the rays and write the points file on background threads (one each, in frame
        order: the same bytes as inline), beside the decode, ground split and voxel sums.
    register_to : path, optional
        A reference map: the drive is built on its grid with its poses moved, per
        ``register_window_s`` (default :data:`orchardmap.registration.DEFAULT_WINDOW_S`), by the
        translation that puts its points on the reference (:mod:`orchardmap.registration`; one
        extra pass over the drive without rays). The summary gains ``registration``.
    point_sink : object, optional
        Also receives every kept georeferenced point, as the points file does (see
        :func:`accumulate_drive`; e.g. :class:`orchardmap.evaluate.PointFeed`).

    Returns
    -------
    BuildResult

    Raises
    ------
    NoFixError
        No GNSS epochs, or none with an accepted (RTK-fixed) fix.
    TimeRangeError
        The LiDAR frames and the GNSS track do not overlap in time (both ranges named).
    InputError
        Unreadable input.
    """
    from orchardmap.threads import single_threaded

    # one BLAS thread: the build's products are small and OpenBLAS's idle threads spin on
    # the cores the ray walk and the points file use (same map, see orchardmap.threads)
    with single_threaded():
        offsets = reg_summary = None
        if register_to is not None:
            from orchardmap.registration import DEFAULT_WINDOW_S, register_drive

            config, offsets, reg_summary = register_drive(
                scan_path, register_to, config=config, nmea_path=nmea_path,
                window_s=DEFAULT_WINDOW_S if register_window_s is None else register_window_s,
                max_frames=max_frames, time_windows_s=time_windows_s, gnss_track=gnss_track)
        sums = accumulate_drive(
            scan_path, config=config, nmea_path=nmea_path, points_path=points_path,
            truth_dir=truth_dir, progress=progress, max_frames=max_frames,
            two_pass_sample=two_pass_sample, time_windows_s=time_windows_s,
            gnss_track=gnss_track, overlap=overlap, pose_offsets=offsets,
            point_sink=point_sink,
        )
        if reg_summary is not None:
            sums.summary["registration"] = reg_summary
        return finish_maps(sums, config or BuildConfig(), input_sha256=input_sha256(scan_path),
                           map_paths=map_paths)


def accumulate_drive(
    scan_path: str | os.PathLike[str],
    *,
    config: BuildConfig | None = None,
    nmea_path: str | os.PathLike[str] | None = None,
    points_path: str | os.PathLike[str] | None = None,
    truth_dir: str | os.PathLike[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
    max_frames: int | None = None,
    two_pass_sample: int = TWO_PASS_SAMPLE,
    time_windows_s: Sequence[tuple[float, float]] | None = None,
    gnss_track: Any = None,
    overlap: bool = False,
    pose_offsets: Any = None,
    point_sink: Any = None,
) -> DriveSums:
    """The streaming part of :func:`run_build` (same parameters but ``map_paths``): the
    drive's (or its time windows') sums, before any voxel is dropped. ``pose_offsets``
    (:class:`orchardmap.registration.PoseOffsets`) moves the trajectory's positions before
    anything is georeferenced; ``point_sink`` (an object with the points file's ``write``,
    and optionally ``begin(origin, row_angle_deg)``, called once the grid is known) receives
    every kept georeferenced point, beside the points file if one is written. ``overlap``
    runs the ray walk and the points file on threads of their own (off by default here: a
    time chunk runs in a worker process of a pool that fills the cores already)."""
    from orchardmap.ground import GroundTracker
    from orchardmap.io.scan import open_scan
    from orchardmap.terrain import TerrainAccumulator
    from orchardmap.voxels import VoxelAccumulator

    cfg = config or BuildConfig()
    windows = _windows_array(time_windows_s)
    t_start = time.perf_counter()
    cpu_start = _cpu_s()
    thread_cpu_start = time.thread_time()
    # 384 packets (~0.5 s of RS-16 data) per decoder batch: fewer numpy calls per point than
    # the decoder's default 128; the same points
    dec_opts: dict[str, Any] = {"batch_packets": 384}
    if cfg.decode.time_source != "auto":
        dec_opts["time_source"] = cfg.decode.time_source
    if cfg.decode.calibration_csv is not None:
        dec_opts["calibration_csv"] = cfg.decode.calibration_csv
    scan = open_scan(scan_path, nmea_path=nmea_path, sensor=cfg.decode.sensor, **dec_opts)
    track = scan.read_track() if gnss_track is None else gnss_track
    traj0 = make_trajectory(track, cfg)
    if pose_offsets is not None:
        traj0 = pose_offsets.apply(traj0)
    # GNSS − host clock, from NMEA sentences captured with host times
    host = np.asarray(getattr(track, "host_time_s", np.full(len(track.time_s), np.nan)), float)
    okh = np.isfinite(host) & np.isfinite(track.time_s)
    gnss_minus_host = (
        float(np.median(np.asarray(track.time_s)[okh] - host[okh])) if okh.any() else None
    )
    # the track is not read again (the trajectory holds what the frames need): held through
    # the frames, it would be memory in proportion to the drive's length (1.2 MB on a
    # 22-minute drive). A track passed in (``gnss_track``: a chunk of a parallel build) stays
    # with its caller
    del track, host, okh
    # parsing the whole drive's NMEA leaves freed temporaries in proportion to its length
    # (17 MB at the peak on a 22-minute drive): their pages go back before the frames come
    release_free_memory()
    # the decoder hands the build only the columns it reads (no packed point records); the
    # points file writes whole records
    want_cols = None
    if points_path is None:
        want_cols = ("x", "y", "z", "range_m", "intensity", "time_s", "frame")
        if truth_dir is not None:
            want_cols += ("packet", "slot")
    elif cfg.voxels.rays:
        # the rays need the decoder's no-return firings, which ride on column frames: the
        # columns the points file writes as well
        want_cols = ("x", "y", "z", "range_m", "intensity", "time_s", "frame", "return", "ring")
        if truth_dir is not None:
            want_cols += ("packet", "slot")
    # with columns, a RoboSense decoder applies the range filter itself and counts what it
    # dropped per frame (frame.out_of_range): no compaction of every column here
    keep_range = None if want_cols is None else (cfg.range_filter.min_m, cfg.range_filter.max_m)
    use_rays = bool(cfg.voxels.rays)
    # the no-return firings ride on column frames only (a --points build walks returns only)
    want_no_returns = use_rays and want_cols is not None
    nr_opt = {"no_returns": True} if want_no_returns else {}
    decode_from_s, decode_until_s = -np.inf, np.inf
    if windows is not None:
        decode_from_s = float(windows[0, 0]) - WARMUP_S
        decode_until_s = float(windows[-1, 1]) + TAIL_S
        if cfg.decode.time_source != "lidar" and np.isfinite(decode_from_s):
            # packets are skipped by their capture time before decoding: the firing times
            # are the LiDAR clock (within the decoder's clock tolerance of the host's, else
            # the host's) plus the offsets, so a margin covers both
            slack = abs(gnss_minus_host or 0.0) + 2.0
            nr_opt["host_time_from_s"] = (
                decode_from_s - float(cfg.decode.lidar_time_offset_s) - slack)
    frames_iter = iter(scan.iter_frames(columns=want_cols, keep_range_m=keep_range, **nr_opt))
    first = next(frames_iter, None)
    if windows is None and first is not None and (
            first.shape[0] or _out_of_range_times(first).size):
        t_first = min(
            float(first["time_s"].min()) if first.shape[0] else np.inf,
            float(_out_of_range_times(first).min(initial=np.inf)),
        ) + float(cfg.decode.lidar_time_offset_s)
        lo0, hi0 = traj0.time_range_s
        host_mode = scan.decoder is not None and scan.decoder.info.get("time_source") == "host"
        if host_mode and gnss_minus_host is not None:
            t_first += gnss_minus_host
        if t_first > hi0 + traj0.max_gap_s:
            raise TimeRangeError(
                f"LiDAR and GNSS do not overlap in time: LiDAR from {_fmt_time(t_first)}, "
                f"GNSS (usable epochs) {_fmt_range([lo0, hi0])}"
            )
    geo = prepare_geometry(traj0, cfg)
    traj, passes = geo.traj, geo.passes
    row_angle = geo.row.row_angle_deg

    tracker = GroundTracker(expected_normal=geo.expected_normal, **cfg.ground.tracker_kwargs())
    _check_grid_extent(traj, cfg)
    terrain_acc = (TerrainAccumulator(cfg.terrain.cell_m, cfg.terrain.bin_m)
                   if cfg.terrain.enabled else None)
    accs = {float(v): VoxelAccumulator(float(v)) for v in cfg.voxels.voxel_m}
    ray_counts: Counter[str] = Counter()
    if use_rays:
        ray_sizes = cfg.voxels.ray_voxel_m
        for v, acc in accs.items():
            if ray_sizes is not None and not any(abs(v - float(r)) < 1e-9 for r in ray_sizes):
                continue
            acc.enable_rays(below_m=cfg.voxels.ray_below_m, above_m=cfg.voxels.ray_above_m,
                            reach_m=cfg.voxels.ray_reach_m)
        if any(a.rays is not None for a in accs.values()):
            from orchardmap.rays import warm_up

            # the walk loaded here, on this thread, before the ray walk gets a thread of its
            # own (without the C walk, numba's start-up: it hides scipy from imports while it
            # runs, orchardmap.rays._scipy_hidden)
            warm_up()
    # each size's own voxel work, so the voxel-size study can tell sizes apart (the rest is shared)
    voxel_s = dict.fromkeys(accs, 0.0)
    att_cfg = cfg.attitude
    use_receiver = att_cfg.source == "receiver" or (att_cfg.source == "auto" and traj.has_attitude)
    # a dual-antenna receiver measures pitch along its baseline, not roll: a roll column of
    # zeros (TRA/PASHR "not measured") is not a measurement
    receiver_pitch = traj.pitch_time_s.size > 0 and bool(np.any(traj.pitch_deg != 0))
    receiver_roll = traj.roll_time_s.size > 0 and bool(np.any(traj.roll_deg != 0))
    use_ground = att_cfg.source == "ground" or (
        att_cfg.source == "auto" and not (receiver_pitch and receiver_roll)
    )
    if use_receiver and not (receiver_pitch or receiver_roll):
        use_receiver = False
    smoother = AttitudeSmoother(att_cfg.smoothing_frames, att_cfg.max_tilt_deg)

    truth = None
    gscore = tcent = None
    if truth_dir is not None:
        from orchardmap.truth import TRUNK, GroundScore, load_truth

        truth = load_truth(truth_dir)
        gscore = GroundScore()
        tcent = tree_centroids(truth, traj.origin, row_angle)
    writer = (
        _CloudWriter(Path(points_path), traj.origin, row_angle, cfg.to_json_dict())
        if points_path
        else None
    )
    if point_sink is not None and hasattr(point_sink, "begin"):
        point_sink.begin(traj.origin, row_angle)
    if point_sink is not None and writer is not None:
        point_sink = _Tee(writer, point_sink)
    samplers = {1: TileSampler(two_pass_sample), -1: TileSampler(two_pass_sample)}
    rmax = cfg.range_filter.max_m
    t_lo, t_hi = traj.time_range_s
    skipped: Counter[str] = Counter()
    pts_drop: Counter[str] = Counter()
    counts = Counter()
    lidar_range = [np.inf, -np.inf]
    att_log = np.zeros(5)  # n, Σpitch, Σpitch², Σroll, Σroll² (flat memory)
    ground_stats = {
        "frames": 0,
        "failed": 0,
        "inlier_fraction_sum": 0.0,
        "iterations_sum": 0,
    }
    seq = 0
    decoded = 0

    stage: Counter[str] = Counter()
    queue = _AttitudeQueue(traj, att_cfg, use_ground=use_ground, use_receiver=use_receiver,
                           receiver_pitch=receiver_pitch, receiver_roll=receiver_roll)
    smoother = queue.smoother
    if overlap:
        # the walk's and the points file's threads take from the frames' heap, not each keep
        # a working set of freed buffers of its own (orchardmap.heap.one_arena)
        one_arena()
    sink = _Accumulate(
        cfg, geo=geo, row_angle=row_angle, accs=accs, terrain_acc=terrain_acc,
        samplers=samplers, writer=writer if point_sink is None else point_sink,
        truth=truth, tcent=tcent,
        trunk_label=TRUNK if truth is not None else None, counts=counts, pts_drop=pts_drop,
        ray_counts=ray_counts, stage=stage, voxel_s=voxel_s, att_log=att_log,
        use_ground=use_ground, overlap=overlap,
    )

    intake = _Intake(cfg, scan, geo, windows, (decode_from_s, decode_until_s),
                     gnss_minus_host=gnss_minus_host, counts=counts, skipped=skipped,
                     pts_drop=pts_drop, ray_counts=ray_counts, lidar_range=lidar_range)
    ground = _Ground(cfg, geo, tracker, windows=windows, use_ground=use_ground,
                     want_no_returns=want_no_returns, truth=truth, gscore=gscore,
                     ground_stats=ground_stats, stage=stage)
    # decode → intake → ground → attitude queue → accumulate, one frame at a time
    chained = itertools.chain([] if first is None else [first], frames_iter)
    while True:
        d0 = time.perf_counter()
        frame = next(chained, None)
        stage["decode"] += time.perf_counter() - d0
        if frame is None:
            break
        decoded += 1
        if max_frames is not None and decoded > max_frames:
            break
        taken = intake.frame(frame)
        if taken is _Intake.STOP:
            break
        if isinstance(taken, str):  # skipped: the tracking and smoothing start again after it
            for q in queue.gap():
                sink.frame(q, queue.fn_for(q))
            tracker.reset()
        elif taken is not None:
            p, pitch, roll = ground.frame(taken, seq, intake.time_offset)
            queue.push(p, pitch, roll)
            seq += 1
            for q in queue.ready():
                sink.frame(q, queue.fn_for(q))
        if progress:
            progress(decoded, 0)
    for q in queue.finish():
        sink.frame(q, queue.fn_for(q))
    sink.close()
    # the frames' freed pages back before the self-checks' and the terrain's temporaries, so
    # those add to what is live, not to what the heap kept
    release_free_memory()
    clock = intake.clock
    if writer is not None:
        writer.close()

    frames_used = counts["frames_used"]
    if frames_used == 0 and windows is None:
        if skipped["outside_gnss_time"] and skipped["outside_gnss_time"] == sum(skipped.values()):
            raise TimeRangeError(
                f"LiDAR and GNSS do not overlap in time: LiDAR {_fmt_range(lidar_range)}, "
                f"GNSS (usable epochs) {_fmt_range([t_lo, t_hi])}"
                + (f"; {clock['problem']}" if "problem" in clock else "")
            )
        if decoded == 0:
            raise InputError(f"{scan_path}: no LiDAR frames decoded")
    elapsed = time.perf_counter() - t_start
    cpu = _cpu_s() - cpu_start
    thread_cpu = {"stream": time.thread_time() - thread_cpu_start, **sink.thread_cpu_s}
    drive_s = max(lidar_range[1] - lidar_range[0], 0.0) if np.isfinite(lidar_range[0]) else 0.0

    c4 = time.perf_counter()
    two_pass = two_pass_check(samplers)
    stage["self_checks"] += time.perf_counter() - c4
    summary: dict[str, Any] = {
        "version": __version__,
        "input": str(scan_path),
        "nmea": None if nmea_path is None else str(nmea_path),
        "frames": {
            "decoded": decoded if max_frames is None else min(decoded, max_frames),
            "used": frames_used,
            "skipped": {k: int(skipped.get(k, 0)) for k in SKIP_REASONS},
        },
        "points": {
            "in": int(counts["points_in"]),
            "in_range": int(counts["points_in_range"]),
            "kept": int(counts["points_kept"]),
            "ground": int(counts["points_ground"]),
            "canopy": int(counts["points_canopy"]),
            "dropped": {k: int(v) for k, v in sorted(pts_drop.items())},
        },
        "row_angle": dict(
            geo.row.to_dict(),
            alternative=None if geo.row_alternative is None else geo.row_alternative.to_dict(),
        ),
        "row_angle_deg": row_angle,
        "origin": {"lat": traj.origin[0], "lon": traj.origin[1], "h": traj.origin[2]},
        "passes": passes.summary(),
        "path": antenna_path_summary(traj, row_angle),
        "gnss": dict(traj.stats, heading_source=traj.heading_source),
        "lidar_time_range_s": [float(x) for x in lidar_range]
        if np.isfinite(lidar_range[0])
        else None,
        "clock": clock,
        "attitude": dict(
            _attitude_summary(att_log, use_receiver, use_ground, smoother),
            receiver_pitch=receiver_pitch,
            receiver_roll=receiver_roll,
            terrain_gradient=[round(g, 5) for g in traj.terrain_gradient()],
        ),
        "ground": {
            "method": cfg.ground.method,
            "frames": ground_stats["frames"],
            "failed": ground_stats["failed"],
            "mean_inlier_fraction": round(
                ground_stats["inlier_fraction_sum"] / max(ground_stats["frames"], 1), 4
            ),
            "mean_iterations": round(
                ground_stats["iterations_sum"] / max(ground_stats["frames"], 1), 1
            ),
            "ms_per_frame": round(
                1000 * stage["ground"] / max(ground_stats["frames"], 1), 3
            ),
        },
        "self_checks": {"two_pass": two_pass},
        "rays": _rays_summary(use_rays, want_no_returns and scan.decoder is not None
                              and "no_return" in scan.decoder.stats, ray_counts, accs, rmax)
        if use_rays else {"enabled": False},
        "time": {
            "seconds": round(elapsed, 3),
            "cpu_seconds": round(cpu, 3),
            "drive_seconds": round(drive_s, 3),
            "real_time_factor": round(drive_s / elapsed, 2) if elapsed > 0 else None,
            "real_time_factor_cpu": round(drive_s / cpu, 2) if cpu > 0 else None,
            "points_per_s": round(counts["points_in"] / elapsed) if elapsed > 0 else None,
            "stages_s": {k: round(v, 3) for k, v in sorted(stage.items())},
            "voxels_by_size_s": {f"{v:.2f}": round(t, 3) for v, t in voxel_s.items()},
            # CPU seconds by thread: the stream (decode → voxel sums) and, with ``overlap``,
            # the ray walk's and the points file's own threads
            "thread_cpu_seconds": {k: round(v, 3) for k, v in thread_cpu.items()},
        },
    }
    if scan.decoder is not None:
        summary["decoder"] = {k: v for k, v in scan.decoder.info.items() if k != "vertical_deg"}
        summary["decoder_stats"] = dict(scan.decoder.stats)
    if truth is not None:
        summary["truth"] = truth_summary(
            truth, truth_dir, gscore, tcent, row_angle, traj.origin,
            None if geo.row_alternative is None else geo.row_alternative.to_dict())

    terrain = None
    if terrain_acc is not None:
        terrain = terrain_acc.finish()
        summary["terrain"] = {"cell_m": terrain.cell_m, "bin_m": terrain.bin_m,
                              "bins": len(terrain), "points": terrain.points,
                              "max_range_m": cfg.terrain.max_range_m}
    points_file = None if writer is None else {
        "path": str(writer.path), "points": writer.points, "epsg": writer.epsg}
    return DriveSums(accs, terrain, summary, points_file=points_file,
                     checks=SelfCheckSums(samplers, gscore, tcent), ray_params={
        "min_pulses": cfg.voxels.min_pulses,
        "pad_max_m2_m3": cfg.voxels.pad_max_m2_m3,
        "leaf_projection_g": cfg.voxels.leaf_projection_g,
        "below_m": cfg.voxels.ray_below_m,
        "above_m": cfg.voxels.ray_above_m,
        "reach_m": cfg.voxels.ray_reach_m,
        "range_max_m": float(rmax),
        "no_return_firings": bool(want_no_returns),
    })


@dataclass
class SelfCheckSums:
    """What the self-checks are computed from, mergeable over time chunks: the two pass
    directions' samplers (:func:`two_pass_check`) and, with a truth, the ground split's
    confusion counts and the per-tree trunk sums."""

    samplers: dict[int, TileSampler]
    ground_score: Any = None  # truth.GroundScore
    trees: Any = None  # truth.TreeCentroids


@dataclass
class DriveSums:
    """What the streaming stages of a build (or of one time chunk) end with: the voxel (and
    ray) sums of every voxel size, the terrain grid's sums, the self-checks' sums and the
    build summary."""

    accs: dict[float, Any]  # voxel_m -> VoxelAccumulator
    terrain: Any  # TerrainGrid | None
    summary: dict
    points_file: dict | None = None
    ray_params: dict = field(default_factory=dict)
    checks: SelfCheckSums | None = None


def tree_centroids(truth, origin, row_angle_deg: float):
    """A :class:`~orchardmap.truth.TreeCentroids` of the true trunks in the row frame at
    ``origin`` (lat, lon, h) and ``row_angle_deg``; None without trees."""
    from orchardmap.geo.frames import geodetic2row
    from orchardmap.truth import TreeCentroids

    if not truth.lat_deg.size:
        return None
    tx, ty, _ = geodetic2row(truth.lat_deg, truth.lon_deg,
                             np.full(truth.lat_deg.size, origin[2]), *origin, row_angle_deg)
    return TreeCentroids(tx, ty)


def truth_summary(truth, truth_dir, gscore, tcent, row_angle_deg: float, origin,
                  alternative: dict | None) -> dict:
    """The build summary's ``truth``: the ground split's score, the row angle against the
    truth and the field sheet, the trunk positions (``alternative``: the other row-angle
    estimate, ``{row_angle_deg, method}``)."""
    acc_t: dict[str, Any] = {"ground": gscore.result()}
    if truth.row_angle_deg is not None:
        acc_t["row_angle_error_deg"] = round(
            float(axial_difference_deg(row_angle_deg, truth.row_angle_deg)), 5)
        acc_t["row_angle_true_deg"] = truth.row_angle_deg
        if alternative is not None:
            acc_t["row_angle_alternative_error_deg"] = round(float(axial_difference_deg(
                alternative["row_angle_deg"], truth.row_angle_deg)), 5)
            acc_t["row_angle_alternative_method"] = alternative["method"]
    sheet = _field_sheet_row_angle(Path(truth_dir) / "trees.csv", origin, row_angle_deg)
    if sheet is not None:
        acc_t["row_angle_field_sheet"] = sheet
    if tcent is not None:
        acc_t["tree_position"] = tcent.result()
    return acc_t


def finish_maps(sums: DriveSums, cfg: BuildConfig, *, input_sha256: str | None,
                map_paths: dict[float, Path] | None = None) -> BuildResult:
    """The maps of the sums (voxels with at least ``voxels.min_points`` points), saved to
    ``map_paths`` when given; the summary gains ``voxels``."""
    summary = sums.summary
    maps = {}
    paths = {}
    acc_bytes = {v: acc.memory_bytes for v, acc in sums.accs.items()}
    for v, acc in sums.accs.items():
        vm = acc.finish(
            min_points=cfg.voxels.min_points,
            origin=summary["origin"],
            row_angle_deg=summary["row_angle_deg"],
            frame_definitions=frame_definitions(),
            config=cfg.to_json_dict(),
            input_sha256=input_sha256,
            build_summary=summary,
            ray_params=None if acc.rays is None else dict(sums.ray_params),
        )
        vm.terrain = sums.terrain
        maps[v] = vm
        if map_paths and v in map_paths:
            paths[v] = vm.save(map_paths[v])
    summary["voxels"] = {
        f"{v:.2f}": {
            "voxels": int(len(m)),
            "voxel_m": v,
            "accumulator_bytes": acc_bytes[v],
            "path": str(paths.get(v)) if v in paths else None,
            **_occupied_unobserved(m, cfg),
        }
        for v, m in maps.items()
    }
    if sums.points_file is not None:
        summary["points_file"] = sums.points_file
    return BuildResult(maps, summary, paths)


def _occupied_unobserved(vm, cfg: BuildConfig) -> dict:
    """The occupied voxels (points) of a map with rays that too few rays entered: canopy
    above the ray slab (``voxels.ray_above_m`` over the LiDAR) or beyond its reach has points
    but no density. Warned about from 1 % of the occupied voxels."""
    if getattr(vm, "pulses", None) is None or not len(vm):
        return {}
    n = int(np.count_nonzero(np.asarray(vm.pulses) < cfg.voxels.min_pulses))
    if n >= 0.01 * len(vm):
        logger.warning(
            "%d of %d occupied voxels at %g m got fewer than %d rays and have no density: "
            "canopy above the ray slab (%g m over the LiDAR) or beyond its reach (%g m)? "
            "Raise voxels.ray_above_m / ray_reach_m for taller or wider trees",
            n, len(vm), vm.voxel_m, cfg.voxels.min_pulses, cfg.voxels.ray_above_m,
            cfg.voxels.ray_reach_m)
    return {"occupied_unobserved": n}


def _windows_array(time_windows_s) -> np.ndarray | None:
    """Time windows as a sorted (M, 2) float64 array of ``[t0, t1)``; None for None."""
    if time_windows_s is None:
        return None
    try:
        w = np.asarray([(float(a), float(b)) for a, b in time_windows_s], np.float64)
    except (TypeError, ValueError):
        raise InputError(f"time windows must be (t0, t1) pairs of seconds; got "
                         f"{time_windows_s!r}") from None
    w = w.reshape(-1, 2)
    if not w.size:
        raise InputError("time windows: at least one (t0, t1) window is needed")
    if np.isnan(w).any() or not (w[:, 1] > w[:, 0]).all():
        raise InputError(f"time windows need t0 < t1; got {w.tolist()}")
    w = w[np.argsort(w[:, 0], kind="stable")]
    if (w[1:, 0] < w[:-1, 1]).any():
        raise InputError(f"time windows overlap: {w.tolist()}")
    return w


def _in_windows(time_s: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """Mask of the times (s) inside one of the sorted half-open ``windows`` (M, 2)."""
    pos = np.searchsorted(windows.reshape(-1), time_s, side="right")
    return (pos & 1).astype(bool)


def _check_grid_extent(traj, cfg: BuildConfig) -> None:
    """Refuse a drive whose voxel indices could pass the key limit (naming the extent)."""
    from orchardmap.voxels import KEY_LIMIT

    enu = np.asarray(traj.enu_m, np.float64)
    if enu.size == 0:
        return
    reach = float(cfg.range_filter.max_m)
    h = float(np.nanmax(np.hypot(enu[:, 0], enu[:, 1]))) + reach
    u = float(np.nanmax(np.abs(enu[:, 2]))) + reach
    for v in cfg.voxels.voxel_m:
        if max(h, u) / float(v) >= KEY_LIMIT:
            raise InputError(
                f"the drive reaches {h:,.0f} m horizontally and {u:,.0f} m vertically from the "
                f"map origin: at {v:g} m voxels that passes the key limit ±{KEY_LIMIT} voxels "
                f"(±{KEY_LIMIT * float(v):,.0f} m); use larger voxels or an origin nearer the drive"
            )


def _lidar_origin_knots(time_s, traj, geo, row_angle_deg, attitude):
    """The LiDAR origin in the row frame on uniform knots spanning ``time_s``: the translation
    of the georeferencing transform (``p_row = M p_lidar + b``), which the ray walk
    interpolates per firing. Returns ``(first knot s, knot spacing s, b (K, 3) metres)``."""
    knots = knot_times(time_s)
    _, b, _ = knot_transforms(knots, traj, mount_rotation=geo.r_mount,
                              lever_arm_m=geo.lever_arm_m, row_angle_deg=row_angle_deg,
                              attitude=attitude)
    dt = float(knots[1] - knots[0]) if knots.size > 1 else 1.0
    return float(knots[0]), dt, b


def _rays_summary(use_rays, no_returns, counts, accs, rmax) -> dict:
    """The build summary's ``rays`` entry: what was walked, skipped and how."""
    by_size = {}
    for v, acc in accs.items():
        st = dict(acc.rays.stats) if acc.rays is not None else {}
        by_size[f"{v:.2f}"] = st
    return {
        "enabled": bool(use_rays),
        "no_return_firings": "walked to the range filter maximum" if no_returns
        else "not available from this decoder (e.g. VLP-16): returns only",
        "range_max_m": float(rmax),
        "returns": int(counts["returns"]),
        "no_return": int(counts["no_return"]),
        "skipped_unknown_pose": int(counts["skipped_unknown_pose"]),
        "by_voxel_size": by_size,
    }


def _cpu_s() -> float:
    """CPU seconds of the whole process (all threads), user + system."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _fmt_time(t: float) -> str:
    from datetime import datetime

    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds") + " UTC"


def _fmt_range(r) -> str:
    from datetime import datetime

    if not np.isfinite(r[0]):
        return "(none)"
    a = datetime.fromtimestamp(r[0], UTC).isoformat(timespec="milliseconds")
    b = datetime.fromtimestamp(r[1], UTC).isoformat(timespec="milliseconds")
    return f"{a} – {b} UTC"


def _attitude_summary(log, use_receiver, use_ground, smoother) -> dict:
    src = (
        "receiver pitch, ground-plane roll"
        if use_receiver and use_ground
        else "receiver"
        if use_receiver
        else ("ground" if use_ground else "none")
    )
    out: dict[str, Any] = {"source": src}
    n = log[0]
    if n > 0:
        pm, rm = log[1] / n, log[3] / n
        out.update(
            pitch_mean_deg=round(float(pm), 3),
            pitch_std_deg=round(float(np.sqrt(max(log[2] / n - pm * pm, 0.0))), 3),
            roll_mean_deg=round(float(rm), 3),
            roll_std_deg=round(float(np.sqrt(max(log[4] / n - rm * rm, 0.0))), 3),
            untrusted_frames=int(smoother.untrusted),
        )
    return out


def _field_sheet_row_angle(path: Path, origin, row_angle_deg: float) -> dict | None:
    """The map's row angle against the drive's field sheet (Table 1), with the sheet's own
    uncertainty: the rows' SD and the standard error of their mean. None without a sheet."""
    if not path.is_file():
        return None
    from orchardmap.evaluate import MapGeo, read_trees, row_angle_check

    try:
        trees = read_trees(path, MapGeo(origin[0], origin[1], origin[2], row_angle_deg))
    except InputError as exc:
        logger.warning("field sheet %s not used: %s", path, exc)
        return None
    ra = row_angle_check(trees, row_angle_deg)
    return {k: ra[k] for k in ("from_trees_deg", "abs_error_deg", "sd_deg", "sem_deg", "rows")}
