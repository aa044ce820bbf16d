"""Accuracy of a map against field measurements: tree heights and the row angle (paper §2.3).

Everything here works in the map's **row frame** (docs/architecture.md): ENU at the map's origin
rotated about Up so +y runs along the rows; metres. Field sheets give tree bases either as
WGS-84 ``lat, lon`` or directly as ``x, y`` in that frame.

Two tree-height methods are computed side by side on the same trees:

- **paper** (§2.3.1): all points (ground and canopy) within 0.5 m of the root, max − min z.
- **improved**: the local ground is a robust plane fitted to the *ground* points within
  ``ground_radius_m`` of the root, evaluated at the root and lowered to the lower quartile of its
  inliers (slopes, weeds and the grass the returns come from do not lift it); the canopy top
  is the ``top_rank``-th highest canopy point within ``core_radius_m`` of the trunk axis (a
  spindle's apex sits over its trunk), after splitting off a cluster that floats above a
  vertical gap with its centroid off to one side (a taller neighbour's branch).
  Only if the core holds too few points does the whole crown footprint count: a box
  ``crown_half_width_m`` across the row and, along the row, at most half the spacing to each
  neighbour (capped at ``crown_half_length_m``), so a neighbour's branch counts at most where it
  crosses the midpoint between the trunks. Where the apex is not over the trunk (an open vase's
  hollow centre, a V-trellis's leaders leaning into the alleys) the tree's *cell* counts: the
  canopy points nearer its trunk than any other's, up to half the way to the neighbouring
  rows, whose top is taken when it rises above the core's and above the row neighbours' own
  cores (a neighbour's branch or crown flank never reaches above that neighbour's apex).
- **improved, from the map alone** (no point cloud): the ground under the base from the map's
  terrain grid (``VoxelMap.ground_z_at``), the top as the highest point (``z_max_m``) of the
  voxels within ``core_radius_m`` of the trunk axis, with a neighbour's floating branch split
  off at a vertical gap in the same way.

The metrics follow §2.3.2: RMSE, rRMSE = RMSE / mean(true), MAPE; plus bias (mean of estimate −
true), R² (1 − SS_res/SS_tot against the 1:1 line) and n.

The row-angle check follows Table 1: a straight line (total least squares) through the measured
bases of each row, its bearing clockwise from north folded to [0°, 180°), their mean and sample
SD, against the map's estimate.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError
from orchardmap.voxels import read_map_meta

__all__ = [
    "MapGeo",
    "Trees",
    "HeightParams",
    "read_map_meta",
    "read_map_voxels",
    "map_geo",
    "read_trees",
    "iter_laz_row_frame",
    "PointFeed",
    "TreeHeightAccumulator",
    "tree_heights",
    "voxel_tree_heights",
    "map_ground_at_roots",
    "height_metrics",
    "row_line_bearings",
    "row_angle_check",
    "path_distance_m",
    "detection_metrics",
    "Evaluation",
    "evaluate",
]

log = logging.getLogger(__name__)

GROUND_CLASS = 2
CANOPY_CLASS = 5


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class MapGeo:
    """Where a map lives: origin (WGS-84, ellipsoidal height), row bearing, voxel size."""

    lat0_deg: float
    lon0_deg: float
    h0_m: float
    row_angle_deg: float
    voxel_m: float | None = None


def read_map_voxels(path: str | Path) -> dict[str, np.ndarray]:
    """The voxel columns of a VoxelMap file as numpy arrays (``i, j, k, count, z_min_m, …``)."""
    import pyarrow.parquet as pq

    read_map_meta(path)
    table = pq.read_table(path)
    need = {"i", "j", "k", "count"}
    missing = need - set(table.column_names)
    if missing:
        raise InputError(f"{path}: voxel map lacks columns {sorted(missing)}")
    if "occupied" in table.column_names:
        # maps with rays also hold the free-space voxels rays entered: the canopy map is the
        # occupied rows (docs/voxel-rays.md)
        table = table.filter(table.column("occupied"))
    return {name: table.column(name).to_numpy() for name in table.column_names}


def map_geo(meta: dict) -> MapGeo:
    """:class:`MapGeo` from a map's metadata dict."""
    try:
        origin = meta["origin"]
        return MapGeo(
            lat0_deg=float(origin["lat"]),
            lon0_deg=float(origin["lon"]),
            h0_m=float(origin["h"]),
            row_angle_deg=float(meta["row_angle_deg"]),
            voxel_m=float(meta["voxel_m"]) if meta.get("voxel_m") is not None else None,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"map metadata lacks origin/row_angle_deg ({exc})") from exc


@dataclass
class Trees:
    """Measured trees, one entry per tree (arrays of equal length).

    ``x_m, y_m`` are the base in the row frame; ``e_m, n_m`` the same in ENU (metres).
    """

    tree_id: np.ndarray
    row: np.ndarray
    height_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    e_m: np.ndarray
    n_m: np.ndarray
    skipped: int = 0

    def __len__(self) -> int:
        return len(self.tree_id)

    def row_centres_x(self) -> dict[str, float]:
        """Row label → the row's centre line (median ``x_m`` of its trees), rows sorted."""
        rows = sorted(set(self.row.tolist()))
        return {r: float(np.median(self.x_m[self.row == r])) for r in rows}


def read_trees(path: str | Path, geo: MapGeo) -> Trees:
    """Read a field sheet: ``tree_id,row,lat,lon,height_m`` or ``tree_id,row,x,y,height_m``.

    ``x, y`` (also spelled ``x_m, y_m`` or ``x_row_m, y_row_m``) are metres in the map's row
    frame. Rows with a non-numeric or non-positive height or position are skipped and counted
    (``Trees.skipped``).

    Raises
    ------
    InputError
        The file is missing, unreadable as CSV, lacks the needed columns, or has no usable tree.
    """
    import pandas as pd

    from orchardmap.geo.frames import enu2row, geodetic2enu, row2enu

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such trees file")
    try:
        df = pd.read_csv(path, dtype={"tree_id": str, "row": str})
    except Exception as exc:
        raise InputError(f"{path}: not a readable CSV ({exc})") from exc
    df.columns = [str(c).strip().lower() for c in df.columns]
    xcol = next((c for c in ("x", "x_m", "x_row_m") if c in df.columns), None)
    ycol = next((c for c in ("y", "y_m", "y_row_m") if c in df.columns), None)
    has_ll = {"lat", "lon"} <= set(df.columns)
    if "height_m" not in df.columns or not (has_ll or (xcol and ycol)):
        raise InputError(
            f"{path}: need columns tree_id,row,height_m and lat,lon (or x,y in the map's row "
            f"frame); found {list(df.columns)}"
        )
    if "tree_id" not in df.columns:
        df["tree_id"] = [str(i) for i in range(len(df))]
    if "row" not in df.columns:
        df["row"] = "0"
    height = pd.to_numeric(df["height_m"], errors="coerce").to_numpy(np.float64)
    if has_ll:
        lat = pd.to_numeric(df["lat"], errors="coerce").to_numpy(np.float64)
        lon = pd.to_numeric(df["lon"], errors="coerce").to_numpy(np.float64)
        ok = np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180)
        e, n, _ = geodetic2enu(
            np.where(ok, lat, geo.lat0_deg), np.where(ok, lon, geo.lon0_deg), geo.h0_m,
            geo.lat0_deg, geo.lon0_deg, geo.h0_m,
        )
        x, y, _ = enu2row(e, n, 0.0, geo.row_angle_deg)
    else:
        x = pd.to_numeric(df[xcol], errors="coerce").to_numpy(np.float64)
        y = pd.to_numeric(df[ycol], errors="coerce").to_numpy(np.float64)
        ok = np.isfinite(x) & np.isfinite(y)
        e, n, _ = row2enu(np.where(ok, x, 0), np.where(ok, y, 0), 0.0, geo.row_angle_deg)
    ok &= np.isfinite(height) & (height > 0)
    skipped = int((~ok).sum())
    if skipped:
        log.warning("%s: skipped %d tree rows with a bad position or height", path, skipped)
    if not ok.any():
        raise InputError(f"{path}: no tree with a usable position and height")
    return Trees(
        tree_id=df["tree_id"].astype(str).to_numpy()[ok],
        row=df["row"].astype(str).to_numpy()[ok],
        height_m=height[ok],
        x_m=np.asarray(x, np.float64)[ok],
        y_m=np.asarray(y, np.float64)[ok],
        e_m=np.asarray(e, np.float64)[ok],
        n_m=np.asarray(n, np.float64)[ok],
        skipped=skipped,
    )


def _utm_to_row_affine(epsg: int, geo: MapGeo, bounds_en: tuple[float, float, float, float]):
    """Fit ``row = A · [E, N, h − h0, 1]`` to exact conversions over the data's extent.

    Over an orchard (< a few km) UTM → ENU is affine to well under a millimetre horizontally;
    the vertical gets the Earth-curvature drop ``d²/2R`` as a quadratic term. The fit is checked
    against exact conversions and the function falls back to ``None`` if it is off by > 1 mm.
    """
    from orchardmap.geo.frames import geodetic2row, utm2geodetic

    e0, n0, e1, n1 = bounds_en
    pad = 10.0
    ge, gn = np.meshgrid(np.linspace(e0 - pad, e1 + pad, 7), np.linspace(n0 - pad, n1 + pad, 7))
    ge, gn = ge.ravel(), gn.ravel()
    gh = np.tile([geo.h0_m - 20.0, geo.h0_m + 20.0], len(ge) // 2 + 1)[: len(ge)]
    lat, lon = utm2geodetic(ge, gn, epsg)
    x, y, z = geodetic2row(lat, lon, gh, geo.lat0_deg, geo.lon0_deg, geo.h0_m, geo.row_angle_deg)
    ce, cn = (e0 + e1) / 2.0, (n0 + n1) / 2.0
    de, dn, dh = ge - ce, gn - cn, gh - geo.h0_m
    design = np.column_stack([de, dn, dh, np.ones_like(de), de * de, dn * dn, de * dn])
    coef, *_ = np.linalg.lstsq(design, np.column_stack([x, y, z]), rcond=None)
    resid = np.abs(design @ coef - np.column_stack([x, y, z])).max()
    if not np.isfinite(resid) or resid > 1e-3:
        return None
    return ce, cn, coef


@dataclass
class _Chunk:
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray
    ground: np.ndarray
    pass_id: np.ndarray | None
    gps_time: np.ndarray


def _read_ahead(chunks: Iterator[_Chunk], on_chunk=None, depth: int = 2) -> Iterator[_Chunk]:
    """``chunks`` read on a thread of their own, up to ``depth`` ahead of the consumer, and
    handed to ``on_chunk`` there after being queued: reading and scaling the cloud (file reads
    and numpy, which release the GIL) overlap the height accumulator's work. The chunks come
    in their order, so every sum is as when read inline; an error in the reader is raised
    here."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    end = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for c in chunks:
                if not put(c):
                    return
                if on_chunk is not None:
                    on_chunk(c)
            put(end)
        except BaseException as exc:  # raised again in the consumer
            put(exc)

    t = threading.Thread(target=run, name="orchardmap-cloud-reader", daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is end:
                break
            if isinstance(item, BaseException):
                raise item
            yield item
        t.join()
    finally:
        stop.set()


def iter_laz_row_frame(
    path: str | Path, geo: MapGeo, *, chunk_points: int = 2_000_000
) -> Iterator[_Chunk]:
    """Stream a georeferenced LAS/LAZ cloud (UTM, per the architecture) into the row frame.

    Yields chunks with ``x_m, y_m, z_m`` (float64 metres, row frame), ``ground`` (bool,
    classification 2), ``pass_id`` (uint16 or ``None``) and ``gps_time``.

    Raises
    ------
    InputError
        The file is missing or not LAS/LAZ, or its CRS is not a WGS-84 UTM zone.
    """
    import laspy

    from orchardmap.geo.frames import geodetic2row, utm2geodetic, utm_epsg

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such point-cloud file")
    try:
        reader = laspy.open(str(path))
    except Exception as exc:
        raise InputError(f"{path}: not a LAS/LAZ file ({exc})") from exc
    with reader:
        header = reader.header
        epsg = None
        try:
            crs = header.parse_crs()
            epsg = crs.to_epsg() if crs is not None else None
        except Exception:  # a CRS VLR laspy/pyproj cannot parse: fall back to the origin's zone
            epsg = None
        if epsg is None:
            epsg = utm_epsg(geo.lat0_deg, geo.lon0_deg)
        if not (32601 <= epsg <= 32660 or 32701 <= epsg <= 32760):
            raise InputError(f"{path}: CRS EPSG:{epsg} is not a WGS-84 UTM zone")
        mins, maxs = header.mins, header.maxs
        affine = _utm_to_row_affine(epsg, geo, (mins[0], mins[1], maxs[0], maxs[1]))
        dims = set(header.point_format.dimension_names)
        has_pass = "pass_id" in dims
        for pts in reader.chunk_iterator(chunk_points):
            e = np.asarray(pts.x, np.float64)
            n = np.asarray(pts.y, np.float64)
            h = np.asarray(pts.z, np.float64)
            if affine is not None:
                ce, cn, coef = affine
                de, dn, dh = e - ce, n - cn, h - geo.h0_m
                de2, dn2, dedn = de * de, dn * dn, de * dn
                x, y, z = (
                    coef[0, c] * de + coef[1, c] * dn + coef[2, c] * dh + coef[3, c]
                    + coef[4, c] * de2 + coef[5, c] * dn2 + coef[6, c] * dedn
                    for c in range(3)
                )
            else:
                lat, lon = utm2geodetic(e, n, epsg)
                x, y, z = geodetic2row(
                    lat, lon, h, geo.lat0_deg, geo.lon0_deg, geo.h0_m, geo.row_angle_deg
                )
            cls = np.asarray(pts.classification)
            yield _Chunk(
                x_m=x,
                y_m=y,
                z_m=z,
                ground=cls == GROUND_CLASS,
                pass_id=np.asarray(pts["pass_id"]) if has_pass else None,
                gps_time=np.asarray(pts.gps_time, np.float64),
            )


# --------------------------------------------------------------------------- tree heights


@dataclass(frozen=True)
class HeightParams:
    """Parameters of both tree-height methods (metres)."""

    paper_radius_m: float = 0.5
    ground_radius_m: float = 1.5
    crown_half_width_m: float = 1.0
    crown_half_length_m: float = 1.0
    top_rank: int = 3
    top_buffer: int = 32
    core_radius_m: float = 0.3
    core_buffer: int = 1024
    overhang_gap_m: float = 0.02
    overhang_offset_m: float = 0.12
    overhang_density: float = 0.05
    overhang_min_points: int = 3
    overhang_gap_spacings: float = 10.0
    ground_buffer: int = 4096
    ground_min_points: int = 10
    axis_rise_m: float = 0.15
    seed: int = 0
    # The tree's cell (points nearer its trunk than any other's, up to half the way to the
    # neighbouring rows): its top replaces the core's when the apex is not over the trunk.
    cell_max_half_m: float = 3.0
    cell_along_frac: float = 0.8
    cell_rise_m: float = 0.1
    cell_neighbour_margin_m: float = 0.05


def _first_per_group(group: np.ndarray, key: np.ndarray, m: int) -> np.ndarray:
    """Indices of the ``m`` entries with the smallest ``key`` in every ``group``."""
    if group.size == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort((key, group))
    g = group[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    rank = np.arange(g.size) - np.repeat(starts, np.diff(np.r_[starts, g.size]))
    return order[rank < m]


class _BestPerGroup:
    """The ``m`` entries with the smallest key in each of ``n_groups`` groups, fed in chunks.

    A per-group admission threshold (the ``m``-th key once a group is full) drops most of a new
    chunk before the merge, so the cost stays near one comparison per point.
    """

    def __init__(self, n_groups: int, m: int, width: int):
        self.n_groups, self.m = n_groups, m
        self.group = np.zeros(0, np.int64)
        self.key = np.zeros(0)
        self.payload = np.zeros((0, width))
        self._thresh = np.full(n_groups, np.inf)

    def add(self, group: np.ndarray, key: np.ndarray, payload: np.ndarray) -> None:
        ok = key < self._thresh[group]
        if not ok.any():
            return
        group, key, payload = group[ok], key[ok], payload[ok]
        if group.size > 4 * self.m:
            keep = self._coarse_cut(group, key)
            if keep is not None:
                group, key, payload = group[keep], key[keep], payload[keep]
        self.group = np.concatenate([self.group, group])
        self.key = np.concatenate([self.key, key])
        self.payload = np.concatenate([self.payload, payload])
        sel = _first_per_group(self.group, self.key, self.m)
        self.group, self.key, self.payload = self.group[sel], self.key[sel], self.payload[sel]
        cnt = np.bincount(self.group, minlength=self.n_groups)
        worst = np.full(self.n_groups, -np.inf)
        np.maximum.at(worst, self.group, self.key)
        self._thresh = np.where(cnt >= self.m, worst, np.inf)

    def _coarse_cut(self, group: np.ndarray, key: np.ndarray) -> np.ndarray | None:
        """Entries of a new batch that can still be among their group's ``m`` smallest.

        Keys are binned (bins monotone in the key); per group, every bin up to the one where
        the batch alone reaches ``m`` entries is kept whole, so the kept set holds each group's
        ``m`` smallest with all their ties, in the batch's order: the sort that follows picks
        exactly what it would from the whole batch, at a fraction of the entries."""
        lo, hi = float(key.min()), float(key.max())
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            return None
        nb = int(min(1024, max(16, (1 << 21) // self.n_groups)))
        b = np.minimum(((key - lo) * (nb / (hi - lo))).astype(np.int64), nb - 1)
        cum = np.cumsum(np.bincount(group * nb + b, minlength=self.n_groups * nb)
                        .reshape(self.n_groups, nb), axis=1)
        full = cum[:, -1] >= self.m
        cut = np.where(full, np.argmax(cum >= self.m, axis=1), nb - 1)
        return b <= cut[group]


def _candidate_distances(x: np.ndarray, y: np.ndarray, xy: np.ndarray,
                         cand: np.ndarray) -> np.ndarray:
    """(N, k) distances (m) from each point to its candidate trees (``cand`` rows; the value
    ``len(xy)`` is no candidate, at infinity); non-finite distances are infinite. Compiled
    (``orchardmap._evaluate_kernel``); numpy gives the same bits where numba is missing."""
    try:
        from orchardmap._evaluate_kernel import candidate_distances
    except ImportError:
        xy_pad = np.vstack([xy, [np.inf, np.inf]])
        dist = np.hypot(x[:, None] - xy_pad[cand, 0], y[:, None] - xy_pad[cand, 1])
        dist[~np.isfinite(dist)] = np.inf
        return dist
    return candidate_distances(np.ascontiguousarray(x, np.float64),
                               np.ascontiguousarray(y, np.float64),
                               np.ascontiguousarray(xy[:, 0], np.float64),
                               np.ascontiguousarray(xy[:, 1], np.float64),
                               np.ascontiguousarray(cand, np.int64))


def _row_neighbour_gaps(trees: Trees) -> tuple[np.ndarray, np.ndarray]:
    """Distance along the row (y) to the previous and next tree of the same row (inf at ends)."""
    prev = np.full(len(trees), np.inf)
    nxt = np.full(len(trees), np.inf)
    order = np.lexsort((trees.y_m, trees.row))
    r, y = trees.row[order], trees.y_m[order]
    same = r[1:] == r[:-1]
    d = np.diff(y)
    nxt_sorted = np.where(same, d, np.inf)
    nxt[order[:-1]] = nxt_sorted
    prev[order[1:]] = nxt_sorted
    return prev, nxt


def _row_neighbours(trees: Trees) -> tuple[np.ndarray, np.ndarray]:
    """Index of the previous and next tree along the same row (-1 at the row's ends)."""
    n = len(trees)
    prev = np.full(n, -1, np.int64)
    nxt = np.full(n, -1, np.int64)
    order = np.lexsort((trees.y_m, trees.row))
    same = trees.row[order][1:] == trees.row[order][:-1]
    nxt[order[:-1][same]] = order[1:][same]
    prev[order[1:][same]] = order[:-1][same]
    return prev, nxt


def _cell_half_width(trees: Trees, params: HeightParams) -> np.ndarray:
    """Per tree, half the distance across to the nearest neighbouring row's centre line
    (capped at ``cell_max_half_m``; the cap alone for a single row), metres."""
    centres = trees.row_centres_x()
    rx = np.array(list(centres.values()))
    half = np.full(len(trees), params.cell_max_half_m)
    if rx.size < 2:
        return half
    own = np.array([centres[r] for r in trees.row])
    d = np.abs(own[:, None] - rx[None, :])
    d[d < 1e-9] = np.inf
    return np.minimum(half, d.min(axis=1) / 2.0)


def _crown_footprints(trees: Trees, params: HeightParams):
    """Tree bases as an (n, 2) array, a k-d tree over them, and how far each crown footprint
    reaches back (``lo``) and forward (``hi``) along the row: half the gap to the neighbour,
    capped at ``crown_half_length_m``."""
    from scipy.spatial import cKDTree

    xy = np.column_stack([trees.x_m, trees.y_m])
    prev, nxt = _row_neighbour_gaps(trees)
    lo = np.minimum(prev / 2.0, params.crown_half_length_m)
    hi = np.minimum(nxt / 2.0, params.crown_half_length_m)
    return xy, cKDTree(xy), lo, hi


class TreeHeightAccumulator:
    """Streaming per-tree state for both height methods; memory bounded by the tree count.

    Feed chunks of row-frame points with :meth:`feed`, then read :meth:`result`.

    Parameters
    ----------
    trees : Trees
        The measured trees (bases in the row frame).
    params : HeightParams
        Method parameters.
    n_passes : int, optional
        If > 0, also keep a top buffer per (tree, pass) for per-pass heights (``pass_id`` must
        then be given to :meth:`feed`; ids ≥ ``n_passes`` are ignored).
    """

    def __init__(self, trees: Trees, params: HeightParams = HeightParams(), n_passes: int = 0):
        self.trees = trees
        self.p = params
        self.n = len(trees)
        self.n_passes = int(n_passes)
        self._xy, self._kd, self._lo, self._hi = _crown_footprints(trees, params)
        prev, nxt = _row_neighbour_gaps(trees)
        self._cell_w = _cell_half_width(trees, params)
        # along the row, short of the midpoint: a taller neighbour's crown reaching over it
        # is that neighbour's flank, not this tree's top
        self._cell_lo = np.minimum(prev / 2.0 * params.cell_along_frac, params.cell_max_half_m)
        self._cell_hi = np.minimum(nxt / 2.0 * params.cell_along_frac, params.cell_max_half_m)
        cell_reach = math.hypot(float(self._cell_w.max()),
                                float(max(self._cell_lo.max(), self._cell_hi.max())))
        self._reach = max(params.ground_radius_m, params.paper_radius_m,
                          math.hypot(params.crown_half_width_m, params.crown_half_length_m),
                          cell_reach)
        # candidate trees per 0.25 m cell: every tree within reach of any point of the cell
        self._cell = 0.25
        self._g0 = self._xy.min(axis=0) - self._reach
        g1 = self._xy.max(axis=0) + self._reach
        self._gshape = np.ceil((g1 - self._g0) / self._cell).astype(np.int64) + 1
        gi, gj = np.meshgrid(np.arange(self._gshape[0]), np.arange(self._gshape[1]),
                             indexing="ij")
        centres = self._g0 + (np.column_stack([gi.ravel(), gj.ravel()]) + 0.5) * self._cell
        self._k = min(self.n, 6)
        d, cand = self._kd.query(centres, k=self._k,
                                 distance_upper_bound=self._reach + self._cell * 0.7072)
        if self._k == 1:
            d, cand = d[:, None], cand[:, None]
        self._cand = np.where(np.isfinite(d), cand, self.n)
        self.paper_max = np.full(self.n, -np.inf)
        self.paper_min = np.full(self.n, np.inf)
        self.paper_n = np.zeros(self.n, np.int64)
        self.canopy_n = np.zeros(self.n, np.int64)
        self.ground_n = np.zeros(self.n, np.int64)
        self._top = _BestPerGroup(self.n, params.top_buffer, 1)
        self._cell_top = _BestPerGroup(self.n, params.top_buffer, 1)
        self._core = _BestPerGroup(self.n, params.core_buffer, 3)
        # z histogram of every tree's crown-core points (count and dx, dy sums per bin): finds a
        # neighbour's branch even when it holds more points than the core buffer
        self._hbin = 0.02
        self._hz0 = -25.0
        self._hnb = 4000
        self._hn = np.zeros(self.n * self._hnb)
        self._hdx = np.zeros(self.n * self._hnb)
        self._hdy = np.zeros(self.n * self._hnb)
        self._pass = _BestPerGroup(self.n * max(self.n_passes, 1), params.top_buffer, 1)
        self._pass_n = np.zeros(self.n * max(self.n_passes, 1), np.int64)
        self._ground = _BestPerGroup(self.n, params.ground_buffer, 3)
        self._rng = np.random.default_rng(params.seed)
        self.points_in = 0

    def feed(self, x_m, y_m, z_m, ground, pass_id=None) -> None:
        """Add points (row frame, metres; ``ground`` bool per point; optional ``pass_id``)."""
        x = np.asarray(x_m, np.float64)
        y = np.asarray(y_m, np.float64)
        z = np.asarray(z_m, np.float64)
        ground = np.asarray(ground, bool)
        self.points_in += x.size
        if x.size == 0:
            return
        ci = np.floor((x - self._g0[0]) / self._cell).astype(np.int64)
        cj = np.floor((y - self._g0[1]) / self._cell).astype(np.int64)
        keep = (ci >= 0) & (ci < self._gshape[0]) & (cj >= 0) & (cj < self._gshape[1])
        if not keep.any():
            return
        cand = self._cand[ci[keep] * self._gshape[1] + cj[keep]]
        has = cand[:, 0] < self.n
        keep[keep] = has
        cand = cand[has]
        if not keep.any():
            return
        x, y, z, ground = x[keep], y[keep], z[keep], ground[keep]
        if pass_id is not None:
            pass_id = np.asarray(pass_id)[keep]
        # paper: every point within the radius of a root, whatever its class (updated in
        # place); improved, ground: the ground points within ground_radius_m of each root
        t_near, gt, gi = self._candidate_pass(x, y, z, ground, cand)
        if gt.size:
            self.ground_n += np.bincount(gt, minlength=self.n)
            dxyz = np.column_stack([x[gi] - self._xy[gt, 0], y[gi] - self._xy[gt, 1], z[gi]])
            self._ground.add(gt, self._rng.random(gt.size), dxyz)
        # improved, canopy top: nearest root only, inside its crown footprint
        t = t_near
        dx = x - self._xy[t, 0]
        dy = y - self._xy[t, 1]
        cell = (~ground & (np.abs(dx) <= self._cell_w[t]) & (dy >= -self._cell_lo[t])
                & (dy <= self._cell_hi[t]))
        if cell.any():
            self._cell_top.add(t[cell], -z[cell], z[cell, None])
        m = (
            ~ground
            & (np.abs(dx) <= self.p.crown_half_width_m)
            & (dy >= -self._lo[t])
            & (dy <= self._hi[t])
        )
        if m.any():
            tt, zz, dxm, dym = t[m], z[m], dx[m], dy[m]
            self.canopy_n += np.bincount(tt, minlength=self.n)
            self._top.add(tt, -zz, zz[:, None])
            c = np.hypot(dxm, dym) <= self.p.core_radius_m
            if c.any():
                self._core.add(tt[c], -zz[c], np.column_stack([zz[c], dxm[c], dym[c]]))
                hb = np.floor((zz[c] - self._hz0) / self._hbin).astype(np.int64)
                okb = (hb >= 0) & (hb < self._hnb)
                hg = tt[c][okb] * self._hnb + hb[okb]
                size = self._hn.size
                self._hn += np.bincount(hg, minlength=size)
                self._hdx += np.bincount(hg, weights=dxm[c][okb], minlength=size)
                self._hdy += np.bincount(hg, weights=dym[c][okb], minlength=size)
            if self.n_passes and pass_id is not None:
                # per pass: the crown core only, with how many core points the pass saw
                pid = pass_id[m].astype(np.int64)
                ok = c & (pid >= 0) & (pid < self.n_passes)
                g = tt[ok] * self.n_passes + pid[ok]
                self._pass_n += np.bincount(g, minlength=self._pass_n.size)
                self._pass.add(g, -zz[ok], zz[ok, None])

    def _candidate_pass(self, x, y, z, ground, cand):
        """Per point over its candidate trees (``cand``, (N, k)): update the paper method's
        max/min z and counts, and return the nearest candidate (N,) and the ground points
        within ``ground_radius_m`` of a root as (tree, point index) pairs. Compiled
        (``orchardmap._evaluate_kernel.candidate_pass``: one pass, no (N, k) arrays); this
        numpy gives the same results where numba is missing."""
        pr, gr = self.p.paper_radius_m, self.p.ground_radius_m
        try:
            from orchardmap._evaluate_kernel import candidate_pass
        except ImportError:
            return self._candidate_pass_numpy(x, y, z, ground, cand)
        return candidate_pass(x, y, z, ground, self._xy[:, 0].copy(), self._xy[:, 1].copy(),
                              np.ascontiguousarray(cand, np.int64), pr, gr, self.paper_max,
                              self.paper_min, self.paper_n)

    def _candidate_pass_numpy(self, x, y, z, ground, cand):
        """:meth:`_candidate_pass` in numpy (the reference of the compiled pass)."""
        dist = _candidate_distances(x, y, self._xy, cand)
        t_near = cand[np.arange(cand.shape[0]), np.argmin(dist, axis=1)]
        for col in range(cand.shape[1]):
            m = dist[:, col] <= self.p.paper_radius_m
            if m.any():
                t = cand[m, col]
                np.maximum.at(self.paper_max, t, z[m])
                np.minimum.at(self.paper_min, t, z[m])
                self.paper_n += np.bincount(t, minlength=self.n)
        gt, gi = [], []
        for col in range(cand.shape[1]):
            m = ground & (dist[:, col] <= self.p.ground_radius_m)
            gt.append(cand[m, col])
            gi.append(np.flatnonzero(m))
        return t_near, np.concatenate(gt), np.concatenate(gi)

    def _ground_at_roots(self) -> np.ndarray:
        """Robust plane through each tree's ground reservoir, evaluated at the root (z, m)."""
        out = np.full(self.n, np.nan)
        order = np.argsort(self._ground.group, kind="stable")
        tree = self._ground.group[order]
        d = self._ground.payload[order]
        bounds = np.searchsorted(tree, np.arange(self.n + 1))
        for t in range(self.n):  # one small fit per tree, not per point
            a, b = bounds[t], bounds[t + 1]
            if b - a < self.p.ground_min_points:
                continue
            out[t] = _robust_plane_at_origin(d[a:b, 0], d[a:b, 1], d[a:b, 2])
        return out

    def _core_top(self) -> tuple[np.ndarray, np.ndarray]:
        """Crown top over the trunk axis, with a neighbour's branch above it split off.

        In the z histogram (2 cm bins) of the canopy points within ``core_radius_m`` of the
        root, a vertical gap of at least ``overhang_gap_m`` (bins under ``overhang_density`` of
        the densest one count as empty; so, too, does any run of empty bins) and of at least
        ``overhang_gap_spacings`` times the mean vertical spacing of the 10 cm of points below
        it (in a sparse core a gap of a few cm is chance), with at least
        ``overhang_min_points`` above it whose
        centroid lies more than ``overhang_offset_m`` from that of the top 10 cm below it and
        farther off the axis, marks a branch from a neighbour floating over this tree's apex (on
        the axis): the points above the topmost such gap are dropped. Returns the top z and
        the number of points dropped per tree.
        """
        top = np.full(self.n, np.nan)
        dropped = np.zeros(self.n, np.int64)
        order = np.lexsort((self._core.key, self._core.group))
        tree = self._core.group[order]
        zbuf = self._core.payload[order, 0]
        bounds = np.searchsorted(tree, np.arange(self.n + 1))
        k = self.p.top_rank
        nb, w = self._hnb, self._hbin
        gap_bins = max(1, int(round(self.p.overhang_gap_m / w)))
        look = max(1, int(round(0.1 / w)))  # the top 10 cm below a gap
        hn = self._hn.reshape(self.n, nb)
        hdx = self._hdx.reshape(self.n, nb)
        hdy = self._hdy.reshape(self.n, nb)
        for t in range(self.n):  # one histogram per tree
            zs = zbuf[bounds[t]:bounds[t + 1]]  # highest first
            if zs.size < k:
                continue
            # a bin counts as occupied above a few % of the densest bin: the thin layer of
            # noise between a floating branch and the apex below it does not bridge the gap
            # (and, as well, plain empty runs: a neighbour's branch seen as a few points far
            # above an apex whose own top bins are sparse)
            thr = max(2.0, self.p.overhang_density * float(hn[t].max()))
            cut_bin = None
            top_any = int(np.flatnonzero(hn[t] > 0).max())
            cand, cgap = [], []
            for level in (thr, 1.0):
                dense = np.flatnonzero(hn[t] >= level)
                # non-dense bins above each dense bin, up to the next dense bin (or the top)
                gaps = np.r_[dense[1:], top_any + 1] - dense - 1
                sel = gaps >= gap_bins
                cand.append(dense[sel])
                cgap.append(gaps[sel])
            cand, cgap = np.concatenate(cand), np.concatenate(cgap)
            if cand.size:
                order = np.lexsort((-cgap, -cand))  # top down
                for lo_top, gap in zip(cand[order], cgap[order], strict=True):
                    if (top_any - lo_top) * w > 1.5:
                        break
                    above = slice(lo_top + 1, nb)
                    below = slice(max(lo_top - look + 1, 0), lo_top + 1)
                    na, nbl = hn[t, above].sum(), hn[t, below].sum()
                    if (na < self.p.overhang_min_points or nbl <= 0
                            or hn[t, : lo_top + 1].sum() < k):
                        continue
                    # in a sparse core (a dense crown's top seen past its shoulder) gaps of a
                    # few cm are chance: a gap counts only when it spans several times the
                    # mean vertical spacing of the points just below it
                    if gap * w < self.p.overhang_gap_spacings * look * w / nbl:
                        continue
                    ca = (hdx[t, above].sum() / na, hdy[t, above].sum() / na)
                    cb = (hdx[t, below].sum() / nbl, hdy[t, below].sum() / nbl)
                    apart = math.hypot(ca[0] - cb[0], ca[1] - cb[1])
                    if apart > self.p.overhang_offset_m and math.hypot(*ca) > math.hypot(*cb):
                        cut_bin = int(lo_top) + 1
                        break
            if cut_bin is None:
                top[t] = zs[k - 1]
                continue
            z_cut = self._hz0 + cut_bin * w
            below_cut = zs[zs < z_cut]
            dropped[t] = int(hn[t, cut_bin:].sum())
            if below_cut.size >= k:
                top[t] = below_cut[k - 1]
            else:  # the buffer holds only the branch: read the top from the histogram
                cum = np.cumsum(hn[t, :cut_bin][::-1])
                j = int(np.searchsorted(cum, k))
                top[t] = self._hz0 + (cut_bin - j) * w - w / 2
        return top, dropped

    def _off_axis_top(self, core_top: np.ndarray,
                      dropped: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Top of the tree's cell where the crown's apex is not over its trunk.

        The cell's top (``top_rank``-th highest canopy point nearer this trunk than any other,
        up to half the way to the neighbouring rows and ``cell_along_frac`` of the way to the
        midpoint with the row neighbours) replaces the crown core's when it rises more than
        ``cell_rise_m`` above it, above the cores of the row neighbours (by
        ``cell_neighbour_margin_m``) and above any branch the core split off as floating over
        it (``dropped`` points): an open vase's or a V-trellis's leaders, not a neighbour's
        branch or crown flank, which do not reach above that neighbour's own apex. For the same
        reason a cluster the core split off as a branch is kept when it stands above the row
        neighbours' cores. Returns the tops and which trees took the cell's.
        """
        cell = self._ranked_top(self._cell_top.group, self._cell_top.payload[:, 0], self.n)
        prev, nxt = _row_neighbours(self.trees)
        pad = np.r_[core_top, np.nan]
        nb = np.fmax(pad[prev], pad[nxt])  # -1 -> the NaN pad
        nb = np.where(np.isfinite(nb), nb, -np.inf)
        rises = cell > core_top + self.p.cell_rise_m
        above = cell > nb + self.p.cell_neighbour_margin_m
        # where the core split off a floating branch, the cell's top must also rise above
        # that branch (else the cell's top is the branch itself)
        core_all = self._ranked_top(self._core.group, self._core.payload[:, 0], self.n)
        over_branch = (dropped == 0) | (cell > core_all + self.p.cell_rise_m)
        take = np.isfinite(cell) & (~np.isfinite(core_top) | (rises & above & over_branch))
        top = np.where(take, cell, core_top)
        # a "branch" the core split off that stands above every row neighbour's apex is no
        # neighbour's: this crown's own sparse top (a round crown seen past its shoulder)
        own = ~take & (dropped > 0) & (core_all > nb + self.p.cell_neighbour_margin_m)
        return np.where(own, core_all, top), take

    def _ranked_top(self, group: np.ndarray, z: np.ndarray, n_groups: int) -> np.ndarray:
        out = np.full(n_groups, np.nan)
        if group.size == 0:
            return out
        order = np.lexsort((-z, group))
        g, zs = group[order], z[order]
        starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
        counts = np.diff(np.r_[starts, g.size])
        pick = starts + np.minimum(self.p.top_rank, counts) - 1
        out[g[starts]] = zs[pick]
        return out

    def result(self) -> dict[str, np.ndarray]:
        """Per-tree arrays (metres, NaN where a method had too few points).

        Keys: ``paper_m``, ``improved_m``, ``ground_z_m``, ``top_z_m``, ``paper_points``,
        ``canopy_points``, ``ground_points``; with passes also ``pass_height_m`` (the crown
        core's top from that pass's points alone) and ``pass_core_points``, both of shape
        (n_trees, n_passes).
        """
        paper = np.where(self.paper_n >= 2, self.paper_max - self.paper_min, np.nan)
        ground = self._ground_at_roots()
        foot_top = self._ranked_top(self._top.group, self._top.payload[:, 0], self.n)
        core_top, dropped = self._core_top()
        top = np.where(np.isfinite(core_top), core_top, foot_top)
        top, from_cell = self._off_axis_top(top, dropped)
        out = {
            "paper_m": paper,
            "improved_m": top - ground,
            "ground_z_m": ground,
            "top_z_m": top,
            "paper_points": self.paper_n.copy(),
            "canopy_points": self.canopy_n.copy(),
            "ground_points": self.ground_n.copy(),
            "footprint_top_z_m": foot_top,
            "overhang_points_dropped": dropped,
            "apex_off_trunk": from_cell,
        }
        if self.n_passes:
            ptop = self._ranked_top(self._pass.group, self._pass.payload[:, 0],
                                    self.n * self.n_passes)
            out["pass_height_m"] = ptop.reshape(self.n, self.n_passes) - ground[:, None]
            out["pass_core_points"] = self._pass_n.reshape(self.n, self.n_passes)
        return out


def _robust_plane_at_origin(dx: np.ndarray, dy: np.ndarray, z: np.ndarray,
                            lower_quantile: float = 0.25) -> float:
    """Soil height at (0, 0) from ground returns: a trimmed least-squares plane, lowered to the
    ``lower_quantile`` of its inlier residuals.

    Ground returns come off the top of grass and low weeds, while a tower ruler stands on the
    soil; trimming drops weeds and stray points, and the lower quartile of what remains (rather
    than the mean) comes closest to the soil without chasing the ranging noise's low tail.
    Slopes get a small ridge so a one-sided or line-like footprint does not tip the plane.
    """
    keep = np.ones(z.size, bool)
    ridge = 1e-2
    coef = np.array([float(np.median(z)), 0.0, 0.0])
    resid = z - coef[0]
    for _ in range(4):
        a = np.column_stack([np.ones(keep.sum()), dx[keep], dy[keep]])
        ata = a.T @ a + np.diag([0.0, ridge, ridge]) * keep.sum()
        coef = np.linalg.solve(ata, a.T @ z[keep])
        resid = z - (coef[0] + coef[1] * dx + coef[2] * dy)
        mad = 1.4826 * np.median(np.abs(resid[keep])) + 1e-3
        new_keep = np.abs(resid) <= 2.5 * mad
        if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return float(coef[0] + np.quantile(resid[keep], lower_quantile))


def tree_heights(
    trees: Trees,
    x_m: np.ndarray,
    y_m: np.ndarray,
    z_m: np.ndarray,
    ground: np.ndarray,
    params: HeightParams = HeightParams(),
) -> dict[str, np.ndarray]:
    """Both height estimates for in-memory row-frame points; see :class:`TreeHeightAccumulator`.

    Parameters
    ----------
    trees : Trees
        Measured trees.
    x_m, y_m, z_m : numpy.ndarray, shape (n,)
        Points in the row frame, metres.
    ground : numpy.ndarray of bool, shape (n,)
        True for ground points.

    Returns
    -------
    dict
        Per-tree ``paper_m``, ``improved_m``, ``ground_z_m``, ``top_z_m`` (metres) and counts.
    """
    acc = TreeHeightAccumulator(trees, params)
    acc.feed(x_m, y_m, z_m, ground)
    return acc.result()


def voxel_tree_heights(
    voxels: dict[str, np.ndarray],
    voxel_m: float,
    trees: Trees,
    ground_z_m: np.ndarray | None = None,
    params: HeightParams = HeightParams(),
) -> dict[str, np.ndarray]:
    """Tree heights read from a voxel map alone (as a sprayer reading the map would).

    Parameters
    ----------
    voxels : dict
        Columns ``i, j, k`` (int, row-frame indices) and optionally ``z_min_m, z_max_m``.
    voxel_m : float
        Voxel edge, metres.
    trees : Trees
        Measured trees.
    ground_z_m : numpy.ndarray, shape (n_trees,), optional
        Local ground under each root (e.g. from :func:`tree_heights`); without it the lowest
        occupied voxel of the footprint stands in (the map holds canopy only).

    Returns
    -------
    dict
        ``voxel_top_m``: top face of the highest voxel in the crown footprint minus the ground;
        ``zmax_m``: highest ``z_max_m`` there minus the ground; ``paper_m``: over voxel columns
        whose centre lies within ``paper_radius_m`` of the root, top face − bottom face (or
        ``z_max_m`` − ``z_min_m``). All metres, NaN where no voxel is found.
    """
    s = float(voxel_m)
    i = np.asarray(voxels["i"], np.int64)
    j = np.asarray(voxels["j"], np.int64)
    k = np.asarray(voxels["k"], np.int64)
    cx, cy = (i + 0.5) * s, (j + 0.5) * s
    top_face = (k + 1) * s
    bottom_face = k * s
    zmax = np.asarray(voxels.get("z_max_m", top_face), np.float64)
    zmin = np.asarray(voxels.get("z_min_m", bottom_face), np.float64)
    n = len(trees)
    xy, kd, lo, hi = _crown_footprints(trees, params)
    dist, t = kd.query(np.column_stack([cx, cy]), k=1)
    tc = np.minimum(t, n - 1)
    dx = cx - xy[tc, 0]
    dy = cy - xy[tc, 1]
    # a voxel belongs to the footprint if its centre does, widened by half a voxel
    half = s / 2.0
    foot = (
        (np.abs(dx) <= params.crown_half_width_m + half)
        & (dy >= -lo[tc] - half)
        & (dy <= hi[tc] + half)
    )
    near = dist <= max(params.paper_radius_m, half * math.sqrt(2))

    def group_max(mask, val):
        out = np.full(n, -np.inf)
        np.maximum.at(out, tc[mask], val[mask])
        return np.where(np.isfinite(out), out, np.nan)

    def group_min(mask, val):
        out = np.full(n, np.inf)
        np.minimum.at(out, tc[mask], val[mask])
        return np.where(np.isfinite(out), out, np.nan)

    if ground_z_m is None:
        ground = group_min(foot, zmin)
    else:
        ground = np.asarray(ground_z_m, np.float64)
    npts = np.asarray(voxels["count"] if "count" in voxels else np.ones(k.shape), np.float64)
    core_top = _voxel_core_top(cx, cy, zmin, zmax, k, npts, dist, tc, xy, voxel_m, params)
    return {
        "voxel_top_m": group_max(foot, top_face) - ground,
        "zmax_m": group_max(foot, zmax) - ground,
        "paper_m": group_max(near, zmax) - group_min(near, zmin),
        "core_m": core_top - ground,
    }


# --------------------------------------------------------------------------- map-alone top
def map_ground_at_roots(map_path: str | Path, trees: Trees) -> np.ndarray | None:
    """Ground height under each tree base from the map's terrain grid (row frame, metres;
    NaN outside it), or None when the map has none (built before it was stored)."""
    from orchardmap.voxels import _read_terrain

    terrain = _read_terrain(Path(map_path))
    if terrain is None:
        return None
    return terrain.ground_z_at(trees.x_m, trees.y_m)


def _voxel_core_top(cx, cy, zmin, zmax, kk, npts, dist, tree, xy, voxel_m,
                    params) -> np.ndarray:
    """Crown top over each trunk axis from the voxels alone (row frame z, metres; NaN: none).

    The voxels whose centres lie within ``core_radius_m`` of the root (at least the column
    holding the root) form the crown core; its top is their highest ``z_max_m`` (each voxel
    keeps its highest point). A neighbour's branch floating over the apex is split off as in
    the point-cloud method (:meth:`TreeHeightAccumulator._core_top`): going down from the top,
    a vertical gap of at least ``overhang_gap_m`` between the voxels' point ranges
    ``[z_min_m, z_max_m]`` (within 1.5 m of the top), with the voxels above it centred more
    than ``overhang_offset_m`` away from those in the 10 cm below it and farther off the axis,
    drops what lies above the gap. Without such a gap, :func:`_layer_dip_top` looks for the
    apex by layers, and a core column topping the column over the trunk by more than
    ``axis_rise_m`` is taken for a branch (the column over the trunk gives the top).
    """
    p = params
    n_trees = xy.shape[0]
    core = dist <= max(p.core_radius_m, voxel_m * math.sqrt(0.5))
    out = np.full(n_trees, np.nan)
    idx = np.flatnonzero(core)
    if idx.size == 0:
        return out
    order = idx[np.lexsort((-zmax[idx], tree[idx]))]
    t_sorted = tree[order]
    bounds = np.searchsorted(t_sorted, np.arange(n_trees + 1))
    for t in range(n_trees):  # one small column of voxels per tree
        sel = order[bounds[t]:bounds[t + 1]]
        if sel.size == 0:
            continue
        top, lo = zmax[sel], zmin[sel]  # highest first
        # lowest z reached by everything above each voxel, walking down
        reach = np.minimum.accumulate(lo)
        gaps = np.flatnonzero(reach[:-1] - top[1:] >= p.overhang_gap_m)
        cut = None
        for g in gaps:  # top down
            if top[0] - top[g + 1] > 1.5:
                break
            above = sel[: g + 1]
            z_gap = top[g + 1]
            below = sel[g + 1:][top[g + 1:] >= z_gap - 0.1]
            ca = np.array([cx[above].mean(), cy[above].mean()]) - xy[t]
            cb = np.array([cx[below].mean(), cy[below].mean()]) - xy[t]
            apart = math.hypot(*(ca - cb))
            if apart > p.overhang_offset_m and math.hypot(*ca) > math.hypot(*cb):
                cut = g + 1
                break
        if cut is not None:
            out[t] = top[cut]
            continue
        layered = _layer_dip_top(sel, cx, cy, zmax, kk, npts, xy[t], voxel_m, p)
        if layered is not None:
            out[t] = layered
            continue
        # a crown's top only falls away from its axis: a core column standing far above the
        # column over the trunk holds something else (a branch sharing its voxels)
        near = dist[sel] <= dist[sel].min() + 1e-9
        axis_top = float(top[near].max())
        out[t] = axis_top if top[0] - axis_top > p.axis_rise_m else top[0]
    return out


def _layer_dip_top(sel, cx, cy, zmax, kk, npts, root_xy, voxel_m, p) -> float | None:
    """The apex under a floating branch that shares voxels with it (no gap between the voxels'
    point ranges, as at 0.25 m): by layers of the crown core, going down, a crown only widens,
    so a layer much sparser than the one above it, with denser ones below, whose upper layers
    are centred off the axis (the branch), is where the tree's apex is. Returns its top: the
    highest point of that layer's voxels that do not reach up into the layer above, else the
    layer's middle; None when no layer qualifies.
    """
    k = kk[sel]
    layers, inv = np.unique(-k, return_inverse=True)  # top layer first
    n_l = layers.size
    if n_l < 3:
        return None
    wv = npts[sel].astype(np.float64)
    cnt = np.bincount(inv, weights=wv, minlength=n_l)  # points per layer
    sx = np.bincount(inv, weights=wv * (cx[sel] - root_xy[0]), minlength=n_l)
    sy = np.bincount(inv, weights=wv * (cy[sel] - root_xy[1]), minlength=n_l)
    k_top = -layers[0]
    for m in range(1, n_l - 1):
        if (k_top - (-layers[m])) * voxel_m > 1.5:
            break
        if not (cnt[m] < 0.5 * cnt[m - 1] and cnt[m + 1] > cnt[m]):
            continue
        n_above = cnt[:m].sum()
        if n_above < p.overhang_min_points:
            continue
        ca = np.array([sx[:m].sum(), sy[:m].sum()]) / n_above
        cb = np.array([sx[m + 1], sy[m + 1]]) / cnt[m + 1]
        if (math.hypot(*(ca - cb)) > max(p.overhang_offset_m, voxel_m / 2)
                and math.hypot(*ca) > math.hypot(*cb)):
            km = -layers[m]
            in_m = sel[inv == m]
            own = zmax[in_m] < (km + 1) * voxel_m - 0.01
            return float(zmax[in_m][own].max()) if own.any() else (km + 0.5) * voxel_m
    return None


# --------------------------------------------------------------------------- metrics


def height_metrics(true_m, est_m) -> dict[str, float | int]:
    """Paper §2.3.2 metrics of estimates against true heights; NaN estimates are left out.

    Returns
    -------
    dict
        ``rmse_m``, ``rrmse_pct`` (RMSE / mean true × 100), ``mape_pct``, ``bias_m`` (mean of
        estimate − true), ``r2`` (1 − SS_res / SS_tot), ``n`` (trees scored), ``n_missing``.

    >>> m = height_metrics([4.0, 3.0, 5.0], [4.3, 2.7, 5.0])
    >>> round(m["rmse_m"], 6), round(m["mape_pct"], 4), m["n"]
    (0.244949, 5.8333, 3)
    """
    y = np.asarray(true_m, np.float64)
    yh = np.asarray(est_m, np.float64)
    ok = np.isfinite(y) & np.isfinite(yh)
    n = int(ok.sum())
    out: dict[str, float | int] = {"n": n, "n_missing": int(y.size - n)}
    if n == 0:
        out.update(rmse_m=math.nan, rrmse_pct=math.nan, mape_pct=math.nan,
                   bias_m=math.nan, r2=math.nan)
        return out
    y, yh = y[ok], yh[ok]
    err = yh - y
    rmse = float(np.sqrt(np.mean(err**2)))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    out.update(
        rmse_m=rmse,
        rrmse_pct=float(rmse / y.mean() * 100.0),
        mape_pct=float(np.mean(np.abs(err / y)) * 100.0),
        bias_m=float(err.mean()),
        r2=float(1.0 - np.sum(err**2) / ss_tot) if ss_tot > 0 else math.nan,
    )
    return out


# --------------------------------------------------------------------------- row angle


def _fold_deg(a):
    return np.mod(a, 180.0)


def _angle_diff_deg(a: float, b: float) -> float:
    """Smallest difference between two line bearings (mod 180°), degrees, ≥ 0."""
    d = (a - b) % 180.0
    return float(min(d, 180.0 - d))


def row_line_bearings(e_m, n_m, row) -> dict[str, float]:
    """Bearing of a total-least-squares line through each row's tree bases.

    Parameters
    ----------
    e_m, n_m : array_like, shape (n,)
        Tree bases, ENU metres.
    row : array_like, shape (n,)
        Row label per tree.

    Returns
    -------
    dict
        Row label → bearing in degrees clockwise from north, folded to [0, 180). Rows with
        fewer than 2 distinct trees are left out.
    """
    e = np.asarray(e_m, np.float64)
    n = np.asarray(n_m, np.float64)
    row = np.asarray(row).astype(str)
    out: dict[str, float] = {}
    labels = sorted(set(row.tolist()), key=lambda s: (len(s), s))
    for label in labels:  # one 2×2 eigen-problem per row
        m = row == label
        if m.sum() < 2:
            continue
        pe, pn = e[m] - e[m].mean(), n[m] - n[m].mean()
        cov = np.array([[pe @ pe, pe @ pn], [pe @ pn, pn @ pn]])
        w, v = np.linalg.eigh(cov)
        if w[1] <= 0:
            continue
        de, dn = v[:, 1]
        out[label] = float(_fold_deg(math.degrees(math.atan2(de, dn))))
    return out


def _circular_mean_sd_deg(bearings: np.ndarray) -> tuple[float, float]:
    """Mean and sample SD of line bearings (mod 180°), taken around the circular mean."""
    b = np.asarray(bearings, np.float64)
    ang = np.deg2rad(2 * b)
    mean = math.degrees(math.atan2(np.sin(ang).mean(), np.cos(ang).mean())) / 2.0 % 180.0
    dev = (b - mean + 90.0) % 180.0 - 90.0
    sd = float(np.std(dev, ddof=1)) if b.size > 1 else math.nan
    return float((mean + dev.mean()) % 180.0), sd


def row_angle_check(trees: Trees, estimated_deg: float) -> dict:
    """Table 1 of the paper: per-row bearings from the measured trees against the map's angle.

    Returns
    -------
    dict
        ``per_row_deg`` {row: bearing}, ``from_trees_deg`` (mean), ``sd_deg`` (sample SD of
        the rows' bearings), ``sem_deg`` (standard error of that mean, SD/√rows: the sheet's
        own uncertainty, which an error against it cannot resolve below), ``estimated_deg``,
        ``abs_error_deg`` (mod 180°), ``rows`` (count).
    """
    per_row = row_line_bearings(trees.e_m, trees.n_m, trees.row)
    if not per_row:
        return {"per_row_deg": {}, "from_trees_deg": math.nan, "sd_deg": math.nan,
                "sem_deg": math.nan, "estimated_deg": float(estimated_deg),
                "abs_error_deg": math.nan, "rows": 0}
    mean, sd = _circular_mean_sd_deg(np.array(list(per_row.values())))
    return {
        "per_row_deg": per_row,
        "from_trees_deg": mean,
        "sd_deg": sd,
        "sem_deg": sd / math.sqrt(len(per_row)) if len(per_row) > 1 else math.nan,
        "estimated_deg": float(estimated_deg),
        "abs_error_deg": _angle_diff_deg(float(estimated_deg), mean),
        "rows": len(per_row),
    }


# --------------------------------------------------------------------------- LiDAR path


def path_distance_m(trees: Trees, path_x_m=None, path_y_m=None) -> np.ndarray:
    """Horizontal distance (m) from each tree base to the nearest point of the LiDAR's path.

    With no path given, the alley centre lines midway between neighbouring rows (and half a
    row spacing outside the outer rows) stand in for it.
    """
    if path_x_m is not None and len(path_x_m):
        from scipy.spatial import cKDTree

        kd = cKDTree(np.column_stack([path_x_m, path_y_m]))
        d, _ = kd.query(np.column_stack([trees.x_m, trees.y_m]))
        return d
    rx = np.sort(list(trees.row_centres_x().values()))
    if rx.size < 2:
        return np.full(len(trees), math.nan)
    mids = (rx[1:] + rx[:-1]) / 2.0
    sp = float(np.median(np.diff(rx)))
    alleys = np.r_[rx[0] - sp / 2, mids, rx[-1] + sp / 2]
    return np.abs(trees.x_m[:, None] - alleys[None, :]).min(axis=1)


def detection_metrics(trees: Trees, inv, radius_m: float | None = None) -> tuple[dict, dict]:
    """Measured trees against the inventory's trees found in the map (both in the map's row
    frame): one-to-one matches within ``radius_m`` (default: 0.4 of the planting spacing,
    at most 0.5 m), nearest pairs first.

    Precision counts only found trees inside the measured stretch of rows (rows with a matched
    tree, within half a spacing of the measured ends), so a sheet of some rows does not count
    the other rows' trees as false. Returns ``(metrics, per_tree)``: ``metrics`` has
    ``precision, recall, f1, measured, found, matched, false_found, base_offset_median_m,
    base_offset_p90_m, height`` (the inventory's height from the map against the sheet) and
    ``missing_found``; ``per_tree`` has ``found_tree_id`` (0 = not found), ``base_offset_m``
    and ``found_height_m`` per measured tree.
    """
    from orchardmap.inventory import match_trees

    t = inv.trees
    found = ~t["missing"]
    fx, fy = t["x"][found], t["y"][found]
    spacing = [b.plant_spacing_m for b in inv.blocks if math.isfinite(b.plant_spacing_m)]
    if radius_m is None:
        radius_m = min(0.5, 0.4 * float(np.median(spacing))) if spacing else 0.5
    match = match_trees(np.column_stack([trees.x_m, trees.y_m]), np.column_stack([fx, fy]),
                        radius_m)
    ok = match >= 0
    frow = t["row"][found]
    fid = t["tree_id"][found]
    # found trees inside the measured stretch of each row
    inside = np.zeros(fx.size, bool)
    half = 0.5 * (float(np.median(spacing)) if spacing else 1.0)
    for r in np.unique(frow[match[ok]]):
        ys = fy[match[ok]][frow[match[ok]] == r]
        inside |= (frow == r) & (fy >= ys.min() - half) & (fy <= ys.max() + half)
    n_found = int(inside.sum())
    matched = int(ok.sum())
    off = np.full(len(trees), np.nan)
    off[ok] = np.hypot(trees.x_m[ok] - fx[match[ok]], trees.y_m[ok] - fy[match[ok]])
    fh = np.full(len(trees), np.nan)
    fh[ok] = t["height_m"][found][match[ok]]
    prec = matched / n_found if n_found else math.nan
    rec = matched / len(trees) if len(trees) else math.nan
    f1 = 2 * prec * rec / (prec + rec) if prec + rec > 0 else math.nan
    metrics = {
        "precision": prec, "recall": rec, "f1": f1, "measured": len(trees), "found": n_found,
        "matched": matched, "false_found": n_found - matched, "radius_m": radius_m,
        "base_offset_median_m": float(np.nanmedian(off)) if ok.any() else math.nan,
        "base_offset_p90_m": float(np.nanpercentile(off, 90)) if ok.any() else math.nan,
        "height": height_metrics(trees.height_m, fh),
        "missing_found": int(np.count_nonzero(t["missing"])),
        "rows_found": len(inv.rows),
        "ground_source": inv.ground_source,
    }
    fid_of = np.zeros(len(trees), np.int64)
    fid_of[ok] = fid[match[ok]]
    per_tree = {"found_tree_id": fid_of,
                "base_offset_m": off, "found_height_m": fh}
    return metrics, per_tree


# --------------------------------------------------------------------------- points in memory


class PointFeed:
    """The build's points handed to the height accumulator as they are georeferenced, instead
    of through a points file: the build calls :meth:`begin` once its grid is known and then
    :meth:`write` with every kept point, in frame order (the interface of the build's points
    file; ``run_build(point_sink=...)``), and the accumulator works on a thread of its own
    while the build goes on. Chunks of ``chunk_points`` points in the build's order reach the
    accumulator as a points file's chunks would (:func:`iter_laz_row_frame`), so the reservoirs
    draw the same keys; the coordinates are the build's float64 row frame, not the file's
    millimetres in UTM read back (the heights differ from a file's by about a millimetre).

    Parameters
    ----------
    trees_path : path
        The field sheet (read in the build's frame at :meth:`begin`).
    params : HeightParams
    n_passes : int
        As :class:`TreeHeightAccumulator`'s.
    on_trees : callable, optional
        ``on_trees(trees)`` at :meth:`begin` returns a ``chunk -> None`` callback called with
        every chunk (a :class:`_Chunk`), before the accumulator sees it (figure samples).
    progress : callable, optional
        Called with the number of points in each chunk once accumulated.
    """

    def __init__(self, trees_path: str | Path, params: HeightParams | None = None, *,
                 n_passes: int = 0, on_trees=None, progress=None,
                 chunk_points: int = 2_000_000, depth: int = 2) -> None:
        self.trees_path = Path(trees_path)
        self.params = params or HeightParams()
        self.n_passes, self.on_trees, self.progress = int(n_passes), on_trees, progress
        self.chunk_points, self.depth = int(chunk_points), int(depth)
        self.geo: MapGeo | None = None
        self.trees: Trees | None = None
        self.acc: TreeHeightAccumulator | None = None
        self.points = 0
        self.cpu_s = 0.0  # the accumulating thread's CPU seconds, once closed
        self._parts: list[tuple] = []
        self._buffered = 0
        self._thread = None
        self._error: BaseException | None = None

    def begin(self, origin, row_angle_deg: float) -> None:
        """The build's grid: origin ``(lat, lon, h)`` (degrees, ellipsoidal m) and row bearing
        (degrees). Reads the field sheet in that frame and starts the accumulating thread."""
        import queue
        import threading

        self.geo = MapGeo(float(origin[0]), float(origin[1]), float(origin[2]),
                          float(row_angle_deg))
        self.trees = read_trees(self.trees_path, self.geo)
        self.acc = TreeHeightAccumulator(self.trees, self.params, n_passes=self.n_passes)
        self.chunk_callback = self.on_trees(self.trees) if self.on_trees is not None else None
        self._q: queue.Queue = queue.Queue(maxsize=self.depth)
        self._thread = threading.Thread(target=self._run, name="orchardmap-point-feed",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            c = self._q.get()
            if c is None:
                break
            if self._error is not None:
                continue
            try:
                if self.chunk_callback is not None:
                    self.chunk_callback(c)
                self.acc.feed(c.x_m, c.y_m, c.z_m, c.ground, c.pass_id)
                if self.progress is not None:
                    self.progress(c.x_m.size)
            except BaseException as exc:  # raised again by write() or close()
                self._error = exc
        self.cpu_s = time.thread_time()

    def write(self, xyz_row, pts, time_s, is_ground, pass_id) -> None:
        """Kept points of one frame: ``xyz_row`` (N, 3) float64 row frame (m), ``time_s`` (N,)
        UTC s, ``is_ground`` (N,) bool, ``pass_id`` (N,); ``pts`` (the records) is not read."""
        if self._thread is None:
            raise RuntimeError("PointFeed.write before begin")
        if self._error is not None:
            self.close()
        n = int(xyz_row.shape[0])
        if n == 0:
            return
        self._parts.append((xyz_row, np.asarray(time_s, np.float64),
                            np.asarray(is_ground, bool), np.asarray(pass_id, np.uint16)))
        self._buffered += n
        self.points += n
        while self._buffered >= self.chunk_points:
            self._emit(self.chunk_points)

    def _emit(self, n: int) -> None:
        """Cut the first ``n`` buffered points into a chunk and queue it."""
        from orchardmap.io.pointfile import utc2gps_adjusted

        xyz = np.concatenate([p[0] for p in self._parts])
        t = np.concatenate([p[1] for p in self._parts])
        g = np.concatenate([p[2] for p in self._parts])
        pid = np.concatenate([p[3] for p in self._parts])
        rest = xyz.shape[0] - n
        self._parts = [(xyz[n:], t[n:], g[n:], pid[n:])] if rest else []
        self._buffered = rest
        self._q.put(_Chunk(x_m=np.ascontiguousarray(xyz[:n, 0]),
                           y_m=np.ascontiguousarray(xyz[:n, 1]),
                           z_m=np.ascontiguousarray(xyz[:n, 2]), ground=g[:n],
                           pass_id=pid[:n], gps_time=utc2gps_adjusted(t[:n])))

    def close(self) -> None:
        """Hand over the last points and wait for the accumulator; raise its first error."""
        if self._thread is not None:
            if self._buffered and self._error is None:
                self._emit(self._buffered)
            self._q.put(None)
            self._thread.join()
            self._thread = None
        if self._error is not None:
            err, self._error = self._error, None
            raise err


# --------------------------------------------------------------------------- one call


@dataclass
class Evaluation:
    """Everything :func:`evaluate` found: metrics, per-tree table, row angle, inputs."""

    metrics: dict
    per_tree: dict[str, np.ndarray]
    row_angle: dict
    trees: Trees
    geo: MapGeo
    meta: dict
    inputs: dict = field(default_factory=dict)
    inventory: object = None  # orchardmap.inventory.Inventory of the map (detect=True)

    def summary(self) -> dict:
        """The ``--json`` document: ``paper``, ``improved``, ``row_angle`` and more."""
        out = dict(self.metrics)
        out["row_angle"] = self.row_angle
        out["trees"] = len(self.trees)
        out["trees_skipped"] = self.trees.skipped
        out["inputs"] = self.inputs
        return _jsonable(out)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [_jsonable(v) for v in obj.tolist()]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def evaluate(
    map_path: str | Path,
    trees_path: str | Path,
    points_path: str | Path | None = None,
    *,
    trees: Trees | None = None,
    params: HeightParams = HeightParams(),
    path_xy_m: tuple[np.ndarray, np.ndarray] | None = None,
    n_passes: int = 0,
    on_chunk=None,
    progress=None,
    detect: bool = True,
    detect_map_path: str | Path | None = None,
    feed: PointFeed | None = None,
) -> Evaluation:
    """Score a map against a field sheet (and its point cloud, when given).

    Parameters
    ----------
    map_path : path
        VoxelMap Parquet file (gives origin, row angle, voxels).
    trees_path : path
        Field sheet (see :func:`read_trees`).
    points_path : path, optional
        The build's georeferenced LAZ (``build --points``). Without it both methods run on the
        voxel map alone, as a sprayer reads it: the ground from the map's terrain grid
        (``VoxelMap.ground_z_at`` at each base), the top from the crown core's voxels
        (:func:`_voxel_core_top`); a map without a terrain grid falls back to the lowest
        voxel of each crown footprint (``metrics["ground_source"]`` says which).
    trees : Trees, optional
        ``trees_path`` already read with this map's geometry (:func:`read_trees`); read here
        without it.
    path_xy_m : (x, y) arrays, optional
        The LiDAR's path in the row frame, metres (for the distance in Fig. 13).
    n_passes : int
        If > 0, also estimate each tree's height from each pass's points alone
        (``per_tree["pass_height_m"]``, shape (n_trees, n_passes); pass ids ≥ n_passes ignored).
    on_chunk : callable, optional
        Called with every point chunk read from ``points_path`` (to collect figure samples in
        the same pass).
    progress : callable, optional
        Called with the number of points read after each chunk.
    detect : bool
        Also find the trees in the map alone (:func:`orchardmap.inventory.find_inventory`)
        and score them against the sheet (``metrics["detection"]``, see
        :func:`detection_metrics`).
    detect_map_path : path, optional
        The map to find the trees in (default ``map_path``; a 0.1 m map finds trunks best).
    feed : PointFeed, optional
        The build's points, already accumulated while the map was built (instead of
        ``points_path``; closed here). Its frame must be the map's.

    Returns
    -------
    Evaluation
    """
    meta = read_map_meta(map_path)
    geo = map_geo(meta)
    if feed is not None:
        feed.close()
        fg = feed.geo
        if fg is None or (fg.lat0_deg, fg.lon0_deg, fg.h0_m, fg.row_angle_deg) != (
                geo.lat0_deg, geo.lon0_deg, geo.h0_m, geo.row_angle_deg):
            raise InputError(f"{map_path}: the points fed were not in this map's frame "
                             "(origin/row angle differ)")
        trees = feed.trees
    if trees is None:
        trees = read_trees(trees_path, geo)
    voxels = read_map_voxels(map_path)
    per_tree: dict[str, np.ndarray] = {"height_m": trees.height_m}
    source = "voxels"
    ground_z = None
    if feed is not None:
        res = feed.acc.result()
        per_tree.update(res)
        source = "points"
        ground_z = res["ground_z_m"]
    elif points_path is not None:
        acc = TreeHeightAccumulator(trees, params, n_passes=n_passes)
        for chunk in _read_ahead(iter_laz_row_frame(points_path, geo), on_chunk):
            acc.feed(chunk.x_m, chunk.y_m, chunk.z_m, chunk.ground, chunk.pass_id)
            if progress is not None:
                progress(chunk.x_m.size)
        res = acc.result()
        per_tree.update(res)
        source = "points"
        ground_z = res["ground_z_m"]
    from_points = points_path is not None or feed is not None
    ground_source = "points" if from_points else "lowest voxel"
    if not from_points:
        ground_z = map_ground_at_roots(map_path, trees)
        if ground_z is not None:
            ground_source = "map terrain"
            per_tree["ground_z_m"] = ground_z
        else:
            log.warning("%s: no terrain grid in the map; heights from the map alone stand on "
                        "the lowest voxel of each crown footprint (rebuild for the ground)",
                        map_path)
    vox = voxel_tree_heights(voxels, geo.voxel_m or 0.25, trees, ground_z, params)
    if not from_points:
        per_tree["paper_m"] = vox["paper_m"]
        if ground_source == "map terrain":
            # the crown core over the trunk, on the map's own ground
            per_tree["improved_m"] = np.where(np.isfinite(vox["core_m"]), vox["core_m"],
                                              vox["zmax_m"])
        else:
            per_tree["improved_m"] = vox["zmax_m"]
    per_tree["voxel_top_m"] = vox["voxel_top_m"]
    px, py = path_xy_m if path_xy_m is not None else (None, None)
    per_tree["path_distance_m"] = path_distance_m(trees, px, py)
    metrics = {
        "paper": height_metrics(trees.height_m, per_tree["paper_m"]),
        "improved": height_metrics(trees.height_m, per_tree["improved_m"]),
        "voxel_top": height_metrics(trees.height_m, per_tree["voxel_top_m"]),
        "height_source": source,
        "ground_source": ground_source,
    }
    inv = None
    if detect:
        from orchardmap.inventory import find_inventory
        from orchardmap.voxels import VoxelMap

        dm = detect_map_path or map_path
        dmeta = read_map_meta(dm)
        if dm != map_path and (map_geo(dmeta).row_angle_deg != geo.row_angle_deg
                               or dmeta.get("origin") != meta.get("origin")):
            raise InputError(f"{dm}: not in the frame of {map_path} (origin/row angle differ)")
        inv = find_inventory(VoxelMap.load(dm))
        metrics["detection"], det = detection_metrics(trees, inv)
        metrics["detection"]["map"] = str(dm)
        per_tree.update(det)
    ra = row_angle_check(trees, geo.row_angle_deg)
    inputs = {"map": str(map_path), "trees": str(trees_path),
              "points": (str(points_path) if points_path else
                         "in memory, from the build" if feed is not None else None),
              "voxel_m": geo.voxel_m, "params": params.__dict__}
    return Evaluation(metrics, per_tree, ra, trees, geo, meta, inputs, inv)
