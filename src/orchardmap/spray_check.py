"""A prescription sprayed on a simulated orchard, scored against the simulator's truth.

The sprayer drives every alley of the plan in each planned direction along the true alley
centre line at the planned speed; every ``dt_s`` (20 Hz) the controller asks
:meth:`~orchardmap.prescription.Prescription.rates_at` for the antenna's position (holding
each command ``dt_s``), and each section's command comes out of its nozzle ``latency_s``
later, where the nozzle plane is then: one command sprays the stretch ``[y, y + v·dt_s)`` of
the row (its *segment*). The truth canopy is the crowns' and branches' ellipsoid envelopes
(crowns cut at their base), heights above the true soil; each section faces the near half of
one row (from the row's centre line to the alley) in its nozzle band.

- ``coverage_pct``: canopy volume of the band in the faced half that a segment under an
  ``on`` command passed over (per direction and band; the worst band is what counts), from
  the envelopes sampled on a ``grid_m`` grid.
- ``into_empty_pct``: the share of all sprayed volume that went into plan cells without
  canopy. A cell is one section's band × the faced half × one plan window along the row
  (``window_m``, default the plan's step); it holds canopy when any envelope reaches into it
  (exact: ellipsoid against box, not a sample grid). A segment's volume is split over the
  windows it spans by length.
- ``gaps``: a missing-tree gap is the free stretch of a row half around a planting position
  without a tree, between the nearest envelopes on either side (crowns and branches, at
  their widest in that half); gaps wider than ``min_gap_m`` count. A *command in the gap*
  is an ``on`` command for a plan window lying wholly inside that free stretch, more than
  ``edge_tol_m`` (default the map's voxel) from both edges: a command whose window covers a
  neighbouring crown's true edge is the crown's, not the gap's, and the map places an edge
  only to its voxel (the returns of a crown's edge scatter a few centimetres across it with
  the ranging noise). Also reported: the length the delivered spray ran into each gap and
  how far past the nearer edge it reached (the switching resolution: window, 20 Hz hold and
  map voxel).
- ``saving_pct``: against every nozzle at full flow while the nozzle plane is in the block.

Frames: the truth's row frame is taken to the map's through WGS-84 (both origins and
bearings are known), so the map's own row-angle error counts against it; the envelopes keep
their axes (the two bearings differ by hundredths of a degree).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError

__all__ = ["check_drive", "truth_bodies", "truth_canopy", "truth_cells", "truth_gaps"]


def _soil(truth: dict, x, y):
    g = truth["ground"]
    z = float(g["sx"]) * x + float(g["sy"]) * y - float(g["offset"])
    for amp, kx, ky, ph in g["waves"]:
        z = z + amp * np.sin(kx * x + ky * y + ph)
    return z


def truth_bodies(truth: dict) -> dict:
    """The canopy envelopes of a simulator truth, its own row frame.

    Returns
    -------
    dict of ndarray
        ``centre`` (B, 3) m, ``axes`` (B, 3) semi-axes m, ``base_z`` (B,) the cut below
        which a crown holds nothing (−inf for branches), ``slot`` (B,) the tree slot index in
        ``truth["trees"]`` a crown belongs to (−1 for branches).
    """
    centre, axes, base, slot = [], [], [], []
    for n, t in enumerate(truth["trees"]):
        c = t.get("crown")
        if not t.get("present", True) or not c:
            continue
        centre.append(c["centre_row"]), axes.append(c["semi_axes_m"])
        base.append(float(c["base_z_row"])), slot.append(n)
    for b in truth.get("branches") or []:
        centre.append(b["centre_row"]), axes.append(b["semi_axes_m"])
        base.append(-np.inf), slot.append(-1)
    return {"centre": np.asarray(centre, np.float64).reshape(-1, 3),
            "axes": np.asarray(axes, np.float64).reshape(-1, 3),
            "base_z": np.asarray(base, np.float64), "slot": np.asarray(slot, np.int64)}


def _row_centres(truth: dict) -> np.ndarray:
    return np.array([np.median([t["x_row"] for t in truth["trees"] if t["row"] == r])
                     for r in sorted({t["row"] for t in truth["trees"]})])


def truth_canopy(truth: dict, grid_m: float = 0.1):
    """Sample points of the true canopy envelope, sim row frame.

    Returns
    -------
    dict of ndarray
        ``x, y, z`` (m), ``z_ag`` (m above the true soil), ``row`` (int; the row whose centre
        line is nearest), ``volume_m3`` per point (grid_m³).
    """
    bodies = truth_bodies(truth)
    xs, ys, zs = [], [], []
    for centre, axes, base in zip(bodies["centre"], bodies["axes"], bodies["base_z"], strict=True):
        lo = np.floor((centre - axes) / grid_m) * grid_m + grid_m / 2
        axes_grid = [np.arange(lo[d], centre[d] + axes[d], grid_m) for d in range(3)]
        gx, gy, gz = np.meshgrid(*axes_grid, indexing="ij")
        inside = (((gx - centre[0]) / axes[0]) ** 2 + ((gy - centre[1]) / axes[1]) ** 2
                  + ((gz - centre[2]) / axes[2]) ** 2 <= 1.0) & (gz >= base)
        xs.append(gx[inside]), ys.append(gy[inside]), zs.append(gz[inside])
    x, y, z = (np.concatenate(a) for a in (xs, ys, zs))
    # branches overlap crowns: count each grid point once
    key = np.unique(np.floor(np.column_stack([x, y, z]) / grid_m).astype(np.int64), axis=0)
    x, y, z = ((key[:, d] + 0.5) * grid_m for d in range(3))
    row_centres = _row_centres(truth)
    r = np.clip(np.searchsorted((row_centres[1:] + row_centres[:-1]) / 2, x), 0,
                row_centres.size - 1)
    return {"x": x, "y": y, "z": z, "z_ag": z - _soil(truth, x, y), "row": r,
            "row_x": row_centres, "volume_m3": np.full(x.size, grid_m**3)}


def _halves(bodies_map: dict, row_x_m: np.ndarray, half_width_m: float):
    """Each body against the two row halves next to its row: (body index, alley, half,
    x_lo, x_hi) per candidate (half 0 = the row's +x side, facing the alley after it)."""
    cx = bodies_map["centre"][:, 0]
    r = np.clip(np.searchsorted((row_x_m[1:] + row_x_m[:-1]) / 2, cx), 0, row_x_m.size - 1)
    b = np.arange(cx.size)
    body = np.r_[b, b]
    rr = np.r_[r, r]
    half = np.r_[np.zeros(b.size, int), np.ones(b.size, int)]
    alley = np.where(half == 0, rr, rr - 1)
    x_lo = np.where(half == 0, row_x_m[rr], row_x_m[rr] - half_width_m)
    x_hi = np.where(half == 0, row_x_m[rr] + half_width_m, row_x_m[rr])
    keep = (alley >= 0) & (alley < row_x_m.size - 1)
    return body[keep], alley[keep], half[keep], x_lo[keep], x_hi[keep], rr[keep]


def truth_cells(truth: dict, bodies_map: dict, row_x_m: np.ndarray, band_lo_m, band_hi_m,
                window_m: float, w0: int, n_windows: int) -> np.ndarray:
    """Which plan cells hold true canopy: (A alleys, 2 halves, W windows, N bands) bool.

    Window ``w`` spans ``(w0 + w)·window_m + [0, window_m)`` along the row (map frame); a
    half spans from the row's centre line half a row spacing towards its alley; a band is
    ``[band_lo_m, band_hi_m)`` above the true soil. Exact for axis-aligned ellipsoids: the
    envelope's highest and lowest points over the cell's footprint are at the footprint
    point nearest its centre, so the vertical extent there decides the bands it reaches.

    ``bodies_map``: :func:`truth_bodies` with ``centre`` in the map's row frame and
    ``centre_sim`` in the truth's (for the soil).
    """
    lo, hi = np.asarray(band_lo_m, float), np.asarray(band_hi_m, float)
    spacing = float(np.median(np.diff(row_x_m))) if row_x_m.size > 1 else 4.0
    out = np.zeros((row_x_m.size - 1, 2, n_windows, lo.size), bool)
    body, alley, half, x_lo, x_hi, _ = _halves(bodies_map, row_x_m, spacing / 2)
    c = bodies_map["centre"][body]
    a = bodies_map["axes"][body]
    base = bodies_map["base_z"][body]
    cs = bodies_map["centre_sim"][body]
    w_first = np.floor((c[:, 1] - a[:, 1]) / window_m).astype(np.int64)
    n_w = int(np.ceil(2 * a[:, 1].max() / window_m)) + 2 if body.size else 0
    w = w_first[:, None] + np.arange(n_w)[None, :]  # (C, K)
    y_lo, y_hi = w * window_m, (w + 1) * window_m
    dx = np.clip(c[:, 0], x_lo, x_hi) - c[:, 0]
    dy = np.clip(c[:, 1:2], y_lo, y_hi) - c[:, 1:2]
    r2 = (dx[:, None] / a[:, 0:1]) ** 2 + (dy / a[:, 1:2]) ** 2
    s = np.sqrt(np.clip(1.0 - r2, 0.0, None))
    z_top = cs[:, 2:3] + a[:, 2:3] * s  # heights in the truth's frame (its soil, its base)
    z_bot = np.maximum(cs[:, 2:3] - a[:, 2:3] * s, base[:, None])
    # the soil under that nearest point (truth frame: offsets are frame-independent here)
    soil = _soil(truth, cs[:, 0:1] + dx[:, None], cs[:, 1:2] + dy)
    top, bot = z_top - soil, z_bot - soil
    reach = (r2 < 1.0) & (z_top > z_bot)
    idx = w - w0
    reach &= (idx >= 0) & (idx < n_windows)
    for n in range(lo.size):
        m = reach & (top > lo[n]) & (bot < hi[n])
        ci, ki = np.nonzero(m)
        out[alley[ci], half[ci], idx[ci, ki], n] = True
    return out


def truth_gaps(truth: dict, bodies_map: dict, row_x_m: np.ndarray, slot_y_m: np.ndarray,
               min_gap_m: float = 1.0) -> list[dict]:
    """The missing-tree gaps per row half (see the module notes), map frame.

    ``slot_y_m``: each tree slot's planting position along the row in the map frame
    (``truth["trees"]`` order). Returns one dict per (missing slot, faced half) whose free
    stretch is wider than ``min_gap_m``: ``slot``, ``row`` (0-based), ``alley``, ``half``,
    ``y_lo_m``, ``y_hi_m`` (the neighbouring envelopes' edges), ``width_m``.
    """
    trees = truth["trees"]
    rows = sorted({t["row"] for t in trees})
    spacing = float(np.median(np.diff(row_x_m))) if row_x_m.size > 1 else 4.0
    body, alley, half, x_lo, x_hi, rr = _halves(bodies_map, row_x_m, spacing / 2)
    c = bodies_map["centre"][body]
    a = bodies_map["axes"][body]
    base = bodies_map["base_z"][body]
    cz = bodies_map["centre_sim"][body][:, 2]  # the base cut is in the truth's frame
    # widest along the row inside the half: at the footprint's x nearest the centre, and at
    # the base when the cut is above the centre
    fx = ((np.clip(c[:, 0], x_lo, x_hi) - c[:, 0]) / a[:, 0]) ** 2
    fz = np.where(base > cz, ((base - cz) / a[:, 2]) ** 2, 0.0)
    half_len = a[:, 1] * np.sqrt(np.clip(1.0 - fx - fz, 0.0, None))
    b_lo, b_hi = c[:, 1] - half_len, c[:, 1] + half_len
    valid = half_len > 0
    out = []
    for n, t in enumerate(trees):
        if t.get("present", True):
            continue
        r = rows.index(t["row"])
        ys = float(slot_y_m[n])
        for h in (0, 1):
            al = r if h == 0 else r - 1
            if not 0 <= al < row_x_m.size - 1:
                continue
            m = valid & (rr == r) & (half == h)
            below = b_hi[m & (b_lo < ys)]
            above = b_lo[m & (b_hi > ys)]
            # canopy over the planting position itself (a branch): the free stretch is the
            # one between the envelopes that do not cover it
            inside = m & (b_lo <= ys) & (b_hi >= ys)
            if inside.any():
                continue  # no free space at the slot in this half
            g_lo = float(below.max()) if below.size else -np.inf
            g_hi = float(above.min()) if above.size else np.inf
            if not (np.isfinite(g_lo) and np.isfinite(g_hi)) or g_hi - g_lo <= min_gap_m:
                continue
            out.append({"slot": n, "row": r, "alley": al, "half": h, "y_lo_m": g_lo,
                        "y_hi_m": g_hi, "width_m": g_hi - g_lo})
    return out


def _sim_to_map(truth: dict, vmap_meta: dict, x, y, z):
    from orchardmap.geo.frames import geodetic2row, row2geodetic

    o = truth["origin"]
    lat, lon, h = row2geodetic(x, y, z, o["lat"], o["lon"], o["h"], truth["row_angle_deg"])
    m = vmap_meta["origin"]
    return geodetic2row(lat, lon, h, m["lat"], m["lon"], m["h"], vmap_meta["row_angle_deg"])


def _map_to_geo(meta: dict, x, y):
    from orchardmap.geo.frames import row2geodetic

    o = meta["origin"]
    lat, lon, _ = row2geodetic(x, y, np.zeros(np.shape(x)), o["lat"], o["lon"], o["h"],
                               meta["row_angle_deg"])
    return np.asarray(lat), np.asarray(lon)


def _window_shares(seg_lo, seg_hi, window_m: float, w0: int, n_w: int, max_span: int):
    """Per segment, the windows it spans and the share of its length in each:
    (T, K) window index (−1 outside ``[0, n_w)``) and (T, K) share."""
    first = np.floor(seg_lo / window_m).astype(np.int64)
    k = np.arange(max_span + 1)
    w = first[:, None] + k[None, :]
    ov = np.clip(np.minimum(seg_hi[:, None], (w + 1) * window_m)
                 - np.maximum(seg_lo[:, None], w * window_m), 0.0, None)
    share = ov / np.maximum(seg_hi - seg_lo, 1e-12)[:, None]
    idx = w - w0
    idx = np.where((idx >= 0) & (idx < n_w) & (share > 0), idx, -1)
    return idx, share


def check_drive(rx_dir, truth_dir, *, dt_s: float = 0.05, grid_m: float = 0.1,
                min_gap_m: float = 1.0, window_m: float | None = None,
                edge_tol_m: float | None = None) -> dict:
    """Spray the prescription in ``rx_dir`` on the simulated drive's truth; the scores.

    ``truth_dir``: the simulated drive folder (``truth.json``). Returns a JSON-able dict.
    """
    from orchardmap.prescription import Prescription

    rx = Prescription.load(rx_dir)
    meta = rx.meta
    if window_m is None:
        window_m = float(meta["step_m"])
    if edge_tol_m is None:
        edge_tol_m = float(meta.get("map_voxel_m", 0.1))
    sp = meta["sprayer"]
    truth_path = Path(truth_dir) / "truth.json"
    if not truth_path.is_file():
        raise InputError(f"no truth.json in {truth_dir}")
    truth = json.loads(truth_path.read_text())
    can = truth_canopy(truth, grid_m)
    cx, cy, _ = (np.asarray(a) for a in _sim_to_map(truth, meta, can["x"], can["y"], can["z"]))
    row_x_sim = can["row_x"]
    n_rows = row_x_sim.size
    rx_map, _, _ = _sim_to_map(truth, meta, row_x_sim, np.zeros(n_rows), np.zeros(n_rows))
    row_x_map = np.array([np.median(cx[can["row"] == r]) if (can["row"] == r).any() else
                          float(rx_map[r]) for r in range(n_rows)])
    true_alleys = (row_x_map[1:] + row_x_map[:-1]) / 2.0
    lo = np.array([n["band_low_m"] for n in sp["nozzles"]])
    hi = np.array([n["band_high_m"] for n in sp["nozzles"]])
    n_noz = lo.size
    band = np.full(cx.size, -1)
    for n in range(n_noz):
        band[(can["z_ag"] >= lo[n]) & (can["z_ag"] < hi[n])] = n
    row = can["row"]
    east = cx >= row_x_map[row]
    alley_of = np.where(east, row, row - 1)  # the alley facing the point's half
    half_of = np.where(east, 0, 1)
    faced = (alley_of >= 0) & (alley_of < true_alleys.size) & (band >= 0)
    v_plan = float(meta["planned_speed_m_s"])
    lat_s, lever = float(meta["latency_s"]), float(meta["lever_arm_y_m"])
    sides = sp["sides"]
    y_lo = float(np.min(cy[faced])) - 2.0
    y_hi = float(np.max(cy[faced])) + 2.0
    # the envelopes in the map frame; the cells they reach; the gaps
    bodies = truth_bodies(truth)
    bc = np.column_stack(_sim_to_map(truth, meta, *bodies["centre"].T))
    bodies_map = {**bodies, "centre": bc, "centre_sim": bodies["centre"]}
    w0 = int(math.floor((y_lo - 12.0) / window_m))
    n_w = int(math.ceil((y_hi + 12.0) / window_m)) - w0
    occ = truth_cells(truth, bodies_map, row_x_map, lo, hi, window_m, w0, n_w)
    slots = truth["trees"]
    sx = np.array([float(t["x_row"]) for t in slots])
    sy = np.array([float(t["y_row"]) for t in slots])
    _, slot_y, _ = (np.asarray(a) for a in _sim_to_map(truth, meta, sx, sy, np.zeros(sx.size)))
    gaps = truth_gaps(truth, bodies_map, row_x_map, slot_y, min_gap_m)
    # plan windows wholly inside a gap that are on (the table, every direction)
    y0, step, n_win = float(meta["y0_m"]), float(meta["step_m"]), rx.n_windows
    win_lo = y0 + np.arange(n_win) * step
    plan_alleys = np.asarray(meta["alleys_x_m"])
    gap_cmds = np.zeros(len(gaps), int)
    for gi, g in enumerate(gaps):
        pa = int(np.argmin(np.abs(plan_alleys - true_alleys[g["alley"]])))
        inside = ((win_lo >= g["y_lo_m"] + edge_tol_m)
                  & (win_lo + step <= g["y_hi_m"] - edge_tol_m))
        for di, direction in enumerate(meta["directions"]):
            left_half = 0 if direction > 0 else 1
            for s_i in range(rx.n_sections):
                h = left_half if sides[s_i // n_noz] == "left" else 1 - left_half
                if h == g["half"]:
                    gap_cmds[gi] += int((rx.table[pa, di, inside, s_i] > 0).sum())
    gap_len = np.zeros(len(gaps))
    gap_reach = np.zeros(len(gaps))
    tot_vol = tot_uni = tot_empty = 0.0
    covered_vol = np.zeros((len(meta["directions"]), n_noz))
    band_vol = np.zeros((len(meta["directions"]), n_noz))
    max_span = int(math.ceil(v_plan * dt_s / window_m)) + 1
    for di, direction in enumerate(meta["directions"]):
        hdg = (meta["row_angle_deg"] + (0.0 if direction > 0 else 180.0)) % 360.0
        for a, xa in enumerate(true_alleys):
            # antenna positions from well before to well after the block
            start, end = (y_lo - 8.0, y_hi + 8.0) if direction > 0 else (y_hi + 8.0, y_lo - 8.0)
            n_t = int(abs(end - start) / (v_plan * dt_s)) + 1
            ya = start + direction * v_plan * dt_s * np.arange(n_t)
            lat, lon = _map_to_geo(meta, np.full(n_t, xa), ya)
            q = rx.rates_at(lat, lon, np.full(n_t, hdg), np.full(n_t, v_plan),
                            hold_s=dt_s)  # (T, S)
            # the command at t leaves the nozzles at t + latency, where the nozzle plane is
            y_from = ya + direction * (lever + v_plan * lat_s)
            y_to = y_from + direction * v_plan * dt_s
            seg_lo, seg_hi = np.minimum(y_from, y_to), np.maximum(y_from, y_to)
            in_block = (seg_hi > y_lo + 2.0) & (seg_lo < y_hi - 2.0)
            vol = q * dt_s / 60.0
            uni = np.asarray(meta["flow_max_l_min"])[None, :] * dt_s / 60.0 * in_block[:, None]
            tot_vol += float(vol.sum())
            tot_uni += float(uni.sum())
            widx, wshare = _window_shares(seg_lo, seg_hi, window_m, w0, n_w, max_span)
            order = np.argsort(seg_lo)
            left_half = 0 if direction > 0 else 1
            for s_i in range(q.shape[1]):
                side = sides[s_i // n_noz]
                nz = s_i % n_noz
                half = left_half if side == "left" else 1 - left_half
                pts = faced & (alley_of == a) & (band == nz) & (half_of == half)
                on = q[:, s_i] > 0
                band_vol[di, nz] += float(can["volume_m3"][pts].sum())
                if pts.any():
                    # a point is covered if an on-segment spans its y
                    yy = cy[pts]
                    k = np.searchsorted(seg_lo[order], yy, side="right") - 1
                    k = np.clip(k, 0, n_t - 1)
                    hit = on[order][k] & (seg_hi[order][k] >= yy)
                    covered_vol[di, nz] += float(can["volume_m3"][pts][hit].sum())
                # volume into cells without canopy, split over the windows a segment spans
                has = np.where(widx >= 0, occ[a, half, np.maximum(widx, 0), nz], False)
                tot_empty += float((vol[:, s_i][:, None] * wshare * ~has)[on].sum())
                for gi, g in enumerate(gaps):
                    if g["alley"] != a or g["half"] != half:
                        continue
                    ov_lo = np.maximum(seg_lo, g["y_lo_m"])
                    ov_hi = np.minimum(seg_hi, g["y_hi_m"])
                    sprayed = on & (ov_hi > ov_lo)
                    if not sprayed.any():
                        continue
                    gap_len[gi] = max(gap_len[gi], float((ov_hi - ov_lo)[sprayed].sum()))
                    # how far past the nearer edge the spray reached
                    reach = np.minimum(ov_hi[sprayed] - g["y_lo_m"], g["y_hi_m"] - ov_lo[sprayed])
                    gap_reach[gi] = max(gap_reach[gi], float(reach.max()))
    cov = np.where(band_vol > 0, 100 * covered_vol / np.maximum(band_vol, 1e-12), np.nan)
    n_dirs = len(meta["directions"])
    slots_in_gaps = sorted({g["slot"] for g in gaps})
    slots_cmd = sorted({g["slot"] for g, c in zip(gaps, gap_cmds, strict=True) if c > 0})
    return {
        "dose": meta["dose"], "sprayer": sp["name"],
        "coverage_pct_per_band": [[None if math.isnan(c) else round(float(c), 3) for c in r]
                                  for r in cov],
        "coverage_pct_worst_band": round(float(np.nanmin(cov)), 3),
        "coverage_pct_all": round(float(100 * covered_vol.sum() / band_vol.sum()), 3),
        "canopy_volume_in_bands_m3": round(float(band_vol.sum() / n_dirs), 3),
        "gaps_wider_than_m": min_gap_m,
        "gaps": len(slots_in_gaps),
        "gap_halves": len(gaps),
        "gaps_with_command": len(slots_cmd),
        "gap_commands": int(gap_cmds.sum()), "gap_edge_tol_m": edge_tol_m,
        "gap_spray_reach_max_m": round(float(gap_reach.max(initial=0.0)), 3),
        "gap_sprayed_max_m": round(float(gap_len.max(initial=0.0)), 3),
        "gap_detail": [{"slot": g["slot"], "row": g["row"] + 1, "half": g["half"],
                        "y_lo_m": round(g["y_lo_m"], 3), "y_hi_m": round(g["y_hi_m"], 3),
                        "width_m": round(g["width_m"], 3), "commands": int(c),
                        "sprayed_m": round(float(ln), 3), "reach_m": round(float(rc), 3)}
                       for g, c, ln, rc in zip(gaps, gap_cmds, gap_len, gap_reach, strict=True)],
        "volume_l": round(tot_vol / n_dirs, 3), "uniform_volume_l": round(tot_uni / n_dirs, 3),
        "saving_pct": round(100 * (1 - tot_vol / tot_uni), 2) if tot_uni else None,
        "into_empty_pct": round(100 * tot_empty / tot_vol, 3) if tot_vol else 0.0,
        "window_m": window_m,
        "directions": list(meta["directions"]), "alleys": int(true_alleys.size),
        "dt_s": dt_s, "grid_m": grid_m,
    }
