"""Blocks of a farm from its drives' trajectories, or from polygons a user gives.

A *pass* here is a straight run of one drive: moving (≥ ``min_speed_m_s``), heading steady
(no more than ``max_turn_deg`` between the epochs ``window_s`` before and after), at least
``min_pass_m`` long. Passes of all drives (ENU at one farm origin) are linked when their axial
bearings agree within ``bearing_tol_deg``, one's centre lies within ``max_gap_m`` of the
other's line across it, and they overlap along the line by at least ``min_overlap`` of the
shorter: the alleys of one block. A connected group of at least ``min_passes`` passes is a
block; a lone straight stretch (a farm track between blocks, a straight bit running out of a
headland) never is. Given polygons, a pass belongs to the polygon holding its centre when it
runs along the block (within ``bearing_tol_deg`` of the given bearing, else of the bearing
most of the inside passes' length shares: a bend of the farm track crossing the polygon does
not); passes outside every
polygon are grouped as above into blocks of their own (with a warning).

Per block: the row bearing from its passes by the build's method (:func:`block_row_angle`: the
headings of their epochs by default), an origin (the first fix of its earliest pass, rounded as the
build rounds a first-fix origin), an outline (the outermost pass lines ± half the alley
spacing, the pass ends), and per drive the time windows that hold its passes there (the turns
between them included; the build keeps only steady straight driving anyway).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError
from orchardmap.geo.frames import enu2geodetic, geodetic2enu
from orchardmap.geo.rowangle import row_angle_from_headings, row_angle_from_passes
from orchardmap.geo.trajectory import default_origin

log = logging.getLogger(__name__)


@dataclass
class BlockParams:
    """How passes and blocks are found (metres, seconds, degrees)."""

    min_speed_m_s: float = 0.3
    window_s: float = 0.5
    max_turn_deg: float = 2.0
    min_pass_m: float = 4.0
    bearing_tol_deg: float = 3.0
    max_gap_m: float = 12.0
    min_overlap: float = 0.5
    min_passes: int = 2
    #: A drive farther than this from every block of the other drives is another farm.
    far_m: float = 500.0
    #: Time around a drive's passes in a block, seconds (the ground tracker's warm-up).
    pad_s: float = 1.0
    #: Passes of one drive in one block less than this apart share one time window, seconds.
    join_s: float = 120.0
    #: The block's row bearing as a single drive's build estimates it (``row_angle.method``):
    #: ``histogram``, the headings of the passes' epochs; ``passes``, the driven lines'
    #: common direction (total least squares).
    row_angle_method: str = "histogram"
    #: ``row_angle.bin_deg`` and ``row_angle.refine_halfwidth_deg`` of the histogram method.
    bin_deg: float = 0.5
    refine_halfwidth_deg: float = 3.0


@dataclass
class DriveTrack:
    """One drive's usable epochs in ENU at the farm origin."""

    name: str
    path: Path
    time_s: np.ndarray
    enu_m: np.ndarray
    heading_deg: np.ndarray
    speed_m_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    h_m: np.ndarray
    date: str
    #: ENU origin of ``enu_m`` (lat, lon, h) and the GNSS track read (GnssTrack)
    origin: tuple = ()
    track: object = None


@dataclass
class Pass:
    drive: int
    i0: int
    i1: int              # epochs i0..i1-1
    t0_s: float
    t1_s: float
    centre: np.ndarray   # (2,) ENU
    bearing_deg: float   # axial, [0, 180)
    length_m: float
    block: int = -1


@dataclass
class Block:
    """A block: name, row bearing (degrees clockwise from north, [0, 180)), origin
    ``{lat, lon, h}``, outline as (N, 2) lon/lat corners (closed), the drives (indices) with
    their time windows ``{drive: [(t0_s, t1_s), ...]}``, and how it was found."""

    name: str
    row_angle_deg: float
    origin: dict
    outline_lonlat: np.ndarray
    windows: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    passes: int = 0
    source: str = "found"
    warnings: list[str] = field(default_factory=list)


def _axial(deg):
    return np.mod(deg, 180.0)


def _axial_diff(a, b):
    d = np.mod(np.asarray(a) - np.asarray(b) + 90.0, 180.0) - 90.0
    return np.abs(d)


def _axial_mean(deg, w=None) -> float:
    a = np.radians(2.0 * np.asarray(deg, float))
    w = np.ones_like(a) if w is None else np.asarray(w, float)
    return float(np.degrees(np.arctan2((w * np.sin(a)).sum(), (w * np.cos(a)).sum())) / 2) % 180


def find_passes(tracks: list[DriveTrack], p: BlockParams) -> list[Pass]:
    """Straight runs of every drive, in drive then time order."""
    out: list[Pass] = []
    for d, tr in enumerate(tracks):
        t, hd, v = tr.time_s, tr.heading_deg, tr.speed_m_s
        n = t.size
        if n < 3:
            continue
        # heading change across ±window_s (by time, so gaps do not fake a straight run)
        lo = np.searchsorted(t, t - p.window_s)
        hi = np.minimum(np.searchsorted(t, t + p.window_s, side="right") - 1, n - 1)
        turn = np.abs(np.mod(hd[hi] - hd[lo] + 180.0, 360.0) - 180.0)
        ok = np.isfinite(v) & (v >= p.min_speed_m_s) & np.isfinite(turn) & (turn <= p.max_turn_deg)
        gap = np.r_[False, np.diff(t) > 1.5]
        edges = np.diff(np.r_[0, ok.astype(np.int8), 0])
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        for s, e in zip(starts, ends, strict=True):
            cut = s + np.flatnonzero(gap[s + 1:e]) + 1
            for a, b in zip(np.r_[s, cut], np.r_[cut, e], strict=True):
                if b - a < 3:
                    continue
                xy = tr.enu_m[a:b, :2]
                bearing = _axial_mean(hd[a:b])
                u = np.array([math.sin(math.radians(bearing)), math.cos(math.radians(bearing))])
                along = xy @ u
                length = float(along.max() - along.min())
                if length < p.min_pass_m:
                    continue
                out.append(Pass(d, int(a), int(b), float(t[a]), float(t[b - 1]),
                                xy.mean(axis=0), bearing, length))
    return out


def _linked(a: Pass, b: Pass, p: BlockParams) -> bool:
    if _axial_diff(a.bearing_deg, b.bearing_deg) > p.bearing_tol_deg:
        return False
    br = math.radians(_axial_mean([a.bearing_deg, b.bearing_deg]))
    u = np.array([math.sin(br), math.cos(br)])
    nrm = np.array([u[1], -u[0]])
    d = b.centre - a.centre
    if abs(float(d @ nrm)) > p.max_gap_m:
        return False
    a0, a1 = -a.length_m / 2, a.length_m / 2
    c = float(d @ u)
    b0, b1 = c - b.length_m / 2, c + b.length_m / 2
    overlap = min(a1, b1) - max(a0, b0)
    # of the longer: a block's alleys run the same length; a short stub on a long track,
    # or the track's straight bit beside a block, is not an alley of it
    return overlap >= p.min_overlap * max(a.length_m, b.length_m)


def _lines(ps: list[Pass]) -> int:
    """Distinct driven lines (offsets across more than ``1 m`` apart) among ``ps``."""
    br = math.radians(_axial_mean([q.bearing_deg for q in ps]))
    nrm = np.array([math.cos(br), -math.sin(br)])
    off = np.sort([float(q.centre @ nrm) for q in ps])
    return 1 + int(np.count_nonzero(np.diff(off) > 1.0))


def group_passes(passes: list[Pass], p: BlockParams) -> list[list[int]]:
    """Connected groups of linked passes (indices), each of at least ``min_passes``."""
    n = len(passes)
    parent = list(range(n))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):  # passes number in the hundreds: pairs are cheap
        for j in range(i + 1, n):
            if _linked(passes[i], passes[j], p):
                parent[root(i)] = root(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(root(i), []).append(i)
    # side by side: a track driven twice (two drives leaving a block the same way) is one line
    return [g for g in groups.values()
            if len(g) >= p.min_passes and _lines([passes[i] for i in g]) >= 2]


def _windows(tr_time: np.ndarray, ps: list[Pass], p: BlockParams) -> list[tuple[float, float]]:
    ps = sorted(ps, key=lambda q: q.t0_s)
    out: list[list[float]] = []
    for q in ps:
        if out and q.t0_s - out[-1][1] <= p.join_s:
            out[-1][1] = max(out[-1][1], q.t1_s)
        else:
            out.append([q.t0_s, q.t1_s])
    lo, hi = float(tr_time[0]), float(tr_time[-1])
    return [(max(lo, a - p.pad_s), min(hi, b + p.pad_s)) for a, b in out]


def _trim_windows(blocks: list[Block]) -> None:
    """A drive's windows in different blocks must not overlap: where two do, both end at the
    middle of their overlap."""
    drives = {d for b in blocks for d in b.windows}
    for d in drives:
        items = sorted(((w, b) for b in blocks for w in b.windows.get(d, [])),
                       key=lambda x: x[0][0])
        for k in range(len(items) - 1):
            (a0, a1), ba = items[k]
            (b0, b1), bb = items[k + 1]
            if a1 > b0:
                mid = (a1 + b0) / 2
                ba.windows[d][ba.windows[d].index((a0, a1))] = (a0, mid)
                bb.windows[d][bb.windows[d].index((b0, b1))] = (mid, b1)
                items[k] = ((a0, mid), ba)
                items[k + 1] = ((mid, b1), bb)


def block_row_angle(ps: list[Pass], tracks: list[DriveTrack], p: BlockParams) -> float:
    """Row bearing of a block's passes ``ps`` (degrees, [0, 180)) by ``p.row_angle_method``.

    ``histogram`` (the default, as for one drive): the headings of every drive's straight
    epochs there. On a block of short rows it is the steadier of the two: a pass's mean
    heading averages the heading sensor's error over the pass, while a line fitted through
    12–15 m of positions turns with the few centimetres the positions wander in that time
    (farm preset, seeds 0 and 1: 0.005–0.078° against 0.044–0.108° over six passes a block).
    ``passes``: the driven lines' common direction (total least squares), free of a heading
    offset the configuration does not correct; the headings when no pass is long enough.
    """
    hd = np.concatenate([tracks[q.drive].heading_deg[q.i0:q.i1] for q in ps])
    if p.row_angle_method == "passes":
        enu = np.concatenate([tracks[q.drive].enu_m[q.i0:q.i1, :2] for q in ps])
        pid = np.concatenate([np.full(q.i1 - q.i0, k + 1) for k, q in enumerate(ps)])
        try:
            return float(row_angle_from_passes(enu, pid).row_angle_deg) % 180.0
        except InputError:
            pass
    return float(row_angle_from_headings(hd, bin_deg=p.bin_deg,
                                         refine_halfwidth_deg=p.refine_halfwidth_deg)
                 .row_angle_deg) % 180.0


def _make_block(name: str, idx: list[int], passes: list[Pass], tracks: list[DriveTrack],
                farm_origin, p: BlockParams, row_angle_deg: float | None = None,
                origin: dict | None = None, outline=None, source: str = "found") -> Block:
    ps = [passes[i] for i in idx]
    if row_angle_deg is None:
        row_angle_deg = block_row_angle(ps, tracks, p)
    if origin is None:
        first = min(ps, key=lambda q: (tracks[q.drive].time_s[0], q.t0_s))
        tr = tracks[first.drive]
        lat, lon, h = default_origin(float(tr.lat_deg[first.i0]), float(tr.lon_deg[first.i0]),
                                     float(tr.h_m[first.i0]))
        origin = {"lat": lat, "lon": lon, "h": h}
    if outline is None:
        br = math.radians(row_angle_deg)
        u = np.array([math.sin(br), math.cos(br)])
        nrm = np.array([u[1], -u[0]])
        xs, ys = [], []
        for q in ps:
            xy = tracks[q.drive].enu_m[q.i0:q.i1, :2]
            xs.append(float(np.median(xy @ nrm)))
            ys += [float((xy @ u).min()), float((xy @ u).max())]
        xs_u = np.unique(np.round(np.sort(xs), 1))
        gaps = np.diff(xs_u)
        gaps = gaps[gaps > 1.0]
        half = float(np.median(gaps)) / 2 if gaps.size else 2.0
        x0, x1 = min(xs) - half, max(xs) + half
        y0, y1 = min(ys), max(ys)
        cx = np.array([x0, x1, x1, x0, x0])
        cy = np.array([y0, y0, y1, y1, y0])
        e = cx * nrm[0] + cy * u[0]
        n = cx * nrm[1] + cy * u[1]
        lat, lon, _ = enu2geodetic(e, n, np.zeros(5), *farm_origin)
        outline = np.column_stack([lon, lat])
    blk = Block(name, row_angle_deg, origin, np.asarray(outline, float), passes=len(ps),
                source=source)
    for d in sorted({q.drive for q in ps}):
        blk.windows[d] = _windows(tracks[d].time_s, [q for q in ps if q.drive == d], p)
    for i in idx:
        passes[i].block = -2  # placed
    return blk


def find_blocks(tracks: list[DriveTrack], farm_origin, p: BlockParams | None = None,
                given: list[dict] | None = None) -> tuple[list[Block], list[str]]:
    """Blocks of the drives ``tracks`` (ENU at ``farm_origin``), and the warnings.

    ``given``: polygons as dicts ``{name, outline_lonlat (N, 2), row_angle_deg?, origin?}``;
    passes outside all of them make blocks of their own (each with a warning).
    """
    import shapely

    p = p or BlockParams()
    passes = find_passes(tracks, p)
    warnings: list[str] = []
    blocks: list[Block] = []
    if given:
        lat0, lon0, h0 = farm_origin
        for g in given:
            poly = shapely.Polygon(np.asarray(g["outline_lonlat"], float))
            idx = []
            for i, q in enumerate(passes):
                lat, lon, _ = enu2geodetic(q.centre[0], q.centre[1], 0.0, lat0, lon0, h0)
                if poly.covers(shapely.Point(float(lon), float(lat))):
                    idx.append(i)
            # alleys only: the block's bearing (given, else the passes' length-weighted
            # axial mean), not a bend of the farm track that crosses the polygon
            if idx:
                ref = g.get("row_angle_deg")
                if ref is None:
                    # the bearing most of the inside passes' length agrees with
                    b = np.array([passes[i].bearing_deg for i in idx])
                    w = np.array([passes[i].length_m for i in idx])
                    near = _axial_diff(b[:, None], b[None, :]) <= p.bearing_tol_deg
                    best = int(np.argmax(near @ w))
                    ref = _axial_mean(b[near[best]], w[near[best]])
                idx = [i for i in idx if _axial_diff(passes[i].bearing_deg, ref)
                       <= p.bearing_tol_deg]
            if not idx:
                warnings.append(f"block {g['name']}: no drive passes through it")
                continue
            blocks.append(_make_block(g["name"], idx, passes, tracks, farm_origin, p,
                                      g.get("row_angle_deg"), g.get("origin"),
                                      g["outline_lonlat"], source="given"))
    rest = [i for i, q in enumerate(passes) if q.block == -1]
    sub = [passes[i] for i in rest]
    taken = {b.name for b in blocks}
    found = []
    for grp in group_passes(sub, p):
        idx = [rest[k] for k in grp]
        found.append(idx)
    # named in the order they were first driven
    found.sort(key=lambda idx: min((tracks[passes[i].drive].time_s[0], passes[i].t0_s)
                                   for i in idx))
    k = 1
    new_blocks = []
    for idx in found:
        while f"block{k}" in taken:
            k += 1
        name = f"block{k}"
        taken.add(name)
        new_blocks.append(_make_block(name, idx, passes, tracks, farm_origin, p))
        if given:
            msg = (f"{name}: passes of {', '.join(tracks[d].name for d in new_blocks[-1].windows)}"
                   " lie outside every given block; they make a block of their own")
            new_blocks[-1].warnings.append(msg)
            warnings.append(msg)
    blocks += new_blocks
    # a drive none of whose blocks any other drive shares, far from all other blocks
    if len(tracks) > 1:
        for d, tr in enumerate(tracks):
            own = [b for b in blocks if d in b.windows]
            if not own or any(len(b.windows) > 1 for b in own):
                continue
            others = [b for b in blocks if d not in b.windows]
            if not others:
                continue
            c_own = np.mean(tr.enu_m[:, :2], axis=0)
            dist = min(_block_distance_m(b, c_own, farm_origin) for b in others)
            if dist > p.far_m:
                msg = (f"{tr.name}: {dist / 1000:.1f} km from every block of the other drives "
                       f"(another farm?); it makes {', '.join(b.name for b in own)} of its own")
                for b in own:
                    b.warnings.append(msg)
                warnings.append(msg)
    _trim_windows(blocks)
    for d, tr in enumerate(tracks):
        if not any(d in b.windows for b in blocks):
            warnings.append(f"{tr.name}: no straight passes side by side (no block); skipped")
    return blocks, warnings


def _block_distance_m(b: Block, xy: np.ndarray, farm_origin) -> float:
    lon, lat = b.outline_lonlat[:, 0], b.outline_lonlat[:, 1]
    e, n, _ = geodetic2enu(lat, lon, np.full(lat.size, farm_origin[2]), *farm_origin)
    return float(np.min(np.hypot(e - xy[0], n - xy[1])))


def read_blocks_file(path: str | Path) -> list[dict]:
    """Polygons of a ``--blocks`` file (GeoPackage or GeoJSON, WGS-84 lon/lat): dicts with
    ``name`` (column ``name`` or ``block``, else ``block<k>``), ``outline_lonlat`` and, when
    the file has them (a ``blocks.gpkg`` a farm build wrote), ``row_angle_deg`` and
    ``origin``, so a later build keeps the blocks' grids."""
    import shapely

    path = Path(path)
    if not path.is_file():
        raise InputError(f"--blocks {path}: no such file")
    try:
        if path.suffix.lower() in (".geojson", ".json"):
            import json

            doc = json.loads(path.read_text())
            feats = doc.get("features", []) if isinstance(doc, dict) else []
            geoms = [shapely.geometry.shape(f["geometry"]) for f in feats]
            cols_rows = [f.get("properties") or {} for f in feats]
        else:
            import pyogrio

            from orchardmap.export.gis import read_gpkg_layer

            layers = pyogrio.list_layers(str(path))
            layer = "blocks" if "blocks" in [str(x[0]) for x in layers] else str(layers[0][0])
            geoms, cols = read_gpkg_layer(path, layer)
            cols_rows = [{c: v[k] for c, v in cols.items()} for k in range(len(geoms))]
    except InputError:
        raise
    except Exception as exc:  # pyogrio, shapely and json raise several types
        raise InputError(f"--blocks {path}: cannot read polygons ({exc})") from exc
    out = []
    for k, (g, row) in enumerate(zip(geoms, cols_rows, strict=True)):
        if g is None or g.is_empty:
            continue
        if g.geom_type == "MultiPolygon":
            g = max(g.geoms, key=lambda q: q.area)
        if g.geom_type != "Polygon":
            raise InputError(f"--blocks {path}: feature {k + 1} is a {g.geom_type}, not a "
                             "polygon")
        name = str(row.get("name") or row.get("block") or f"block{k + 1}")
        item = {"name": name, "outline_lonlat": np.asarray(g.exterior.coords, float)[:, :2]}
        ra = row.get("bearing_deg")
        if ra is not None and np.isfinite(float(ra)):
            item["row_angle_deg"] = float(ra)
        if all(row.get(c) is not None for c in ("origin_lat", "origin_lon", "origin_h")):
            item["origin"] = {"lat": float(row["origin_lat"]), "lon": float(row["origin_lon"]),
                              "h": float(row["origin_h"])}
        out.append(item)
    if not out:
        raise InputError(f"--blocks {path}: no polygons")
    names = [b["name"] for b in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"--blocks {path}: block names repeat: {', '.join(dup)}")
    return out
