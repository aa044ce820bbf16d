"""What a simulated sprayer drive delivered, scored against the simulator's true canopy.

Inputs: the drive's true path (:class:`~orchardmap.spray.simdrive.Drive`), the valve messages
as the valve board received them (arrival time on the monotonic clock, flow per nozzle), the
prescription, and the simulator's ``truth.json``.

Each message takes effect ``latency_s`` (the sprayer file's valve + link latency) after it
arrived and holds until the next one takes effect, at most 0.5 s (a valve board's watchdog,
docs/valve-protocol.md). Every :data:`~orchardmap.spray.simdrive.DT_S` (10 ms) each nozzle
delivers ``flow · dt`` litres where its nozzle plane is (the true antenna plus the lever arm
along the true heading), onto the near half of the row its side faces (the alley is the
antenna's, the heading within 30° of the rows). The true canopy (the crowns' and branches'
ellipsoid envelopes on a ``grid_m`` grid, heights above the true soil, each point its tree's)
is binned per (row, half, nozzle band, ``grid_m`` along the row); the litres of a bin go to the
trees whose canopy is in it, in proportion to their volume there, and litres in a bin with no
canopy count as into empty space.

- ``dose``: per tree side and nozzle band, litres / m³ of true canopy, against the sprayer's
  ``dose_l_m3``; ``within_80_120_pct`` is the share of the true canopy volume (in the sprayer's
  bands, on the halves an alley faces) whose unit got 80–120 % of the target;
- ``gaps``: missing-tree gaps wider than ``min_gap_m`` (between the neighbours' crown envelopes):
  the length of the gap the nozzle plane crossed with any nozzle facing it open, in all and
  more than ``edge_m`` from either crown;
- ``saving_pct``: against uniform spraying (every nozzle at its full flow) over the same path
  in the block at the plan's speed (a uniform sprayer's litres per metre, whatever the speed);
- the same scores for the plan itself (``plan``): the prescription's flows for the true
  position and speed with a perfect, instant controller, so a shortfall can be told apart as
  the plan's or the loop's.
"""

from __future__ import annotations

import math

import numpy as np

from orchardmap.spray.simdrive import DT_S, Drive, true_rows

__all__ = ["truth_canopy_trees", "effective_flows", "plan_flows", "score_drive"]

_HEADING_TOL_DEG = 30.0
_WATCHDOG_S = 0.5


def _soil(truth: dict, x, y):
    g = truth["ground"]
    z = float(g["sx"]) * x + float(g["sy"]) * y - float(g["offset"])
    for amp, kx, ky, ph in g["waves"]:
        z = z + amp * np.sin(kx * x + ky * y + ph)
    return z


def truth_canopy_trees(truth: dict, grid_m: float = 0.1, z_top_m: float = math.inf) -> dict:
    """The true canopy envelope on a ``grid_m`` grid, each point with its tree.

    Returns
    -------
    dict of ndarray (P,)
        ``x, y`` (sim row frame, m), ``z_ag`` (above the true soil, m), ``tree`` (index into
        ``truth["trees"]``), ``row`` (0-based, the nearest row centre line). A point inside
        two bodies counts once, for the first (crowns before branches).
    """
    ids = {t.get("tree_id"): i for i, t in enumerate(truth["trees"])}
    bodies = []
    for i, t in enumerate(truth["trees"]):
        c = t.get("crown")
        if t.get("present", True) and c:
            bodies.append((np.asarray(c["centre_row"], float), np.asarray(c["semi_axes_m"], float),
                           float(c["base_z_row"]), i))
    for b in truth.get("branches") or []:
        owner = ids.get(b.get("owner_tree_id"), ids.get(b.get("over_tree_id"), 0))
        bodies.append((np.asarray(b["centre_row"], float), np.asarray(b["semi_axes_m"], float),
                       -np.inf, owner))
    keys, owners = [], []
    for centre, axes, base, owner in bodies:
        lo = np.floor((centre - axes) / grid_m).astype(np.int64)
        hi = np.ceil((centre + axes) / grid_m).astype(np.int64)
        g = np.meshgrid(*(np.arange(lo[d], hi[d]) for d in range(3)), indexing="ij")
        c = [(g[d] + 0.5) * grid_m for d in range(3)]
        inside = (sum(((c[d] - centre[d]) / axes[d]) ** 2 for d in range(3)) <= 1.0) & (
            c[2] >= base)
        keys.append(np.column_stack([g[d][inside] for d in range(3)]))
        owners.append(np.full(int(inside.sum()), owner))
    k = np.concatenate(keys)
    own = np.concatenate(owners)
    k, first = np.unique(k, axis=0, return_index=True)
    own = own[first]
    x, y, z = ((k[:, d] + 0.5) * grid_m for d in range(3))
    z_ag = z - _soil(truth, x, y)
    keep = z_ag < z_top_m
    x, y, z_ag, own = x[keep], y[keep], z_ag[keep], own[keep]
    rows_x = true_rows(truth)
    row = np.clip(np.searchsorted((rows_x[1:] + rows_x[:-1]) / 2, x), 0, rows_x.size - 1)
    return {"x": x, "y": y, "z_ag": z_ag, "tree": own, "row": row, "rows_x": rows_x,
            "grid_m": grid_m}


def effective_flows(drive: Drive, arrivals_s: np.ndarray, flows_l_min: np.ndarray,
                    latency_s: float) -> np.ndarray:
    """Flow of every nozzle (K, S) at the drive's samples from the messages received.

    ``arrivals_s`` (M,): arrival times in drive time (s from the drive's start); ``flows_l_min``
    (M, S). Each takes effect ``latency_s`` after arrival and holds until the next, at most
    0.5 s.
    """
    eff = np.asarray(arrivals_s, np.float64) + latency_s
    k = np.searchsorted(eff, drive.t_s, side="right") - 1
    ok = k >= 0
    kk = np.clip(k, 0, max(len(eff) - 1, 0))
    out = np.zeros((drive.t_s.size, flows_l_min.shape[1]))
    if len(eff):
        ok &= drive.t_s - eff[kk] <= _WATCHDOG_S
        out[ok] = flows_l_min[kk[ok]]
    return out


def plan_flows(drive: Drive, rx, truth: dict, min_speed_m_s: float = 0.2) -> np.ndarray:
    """The prescription's flows (K, S) at each sample for the true position, heading and speed
    with an instant, perfect controller (the command for the canopy the nozzles face at ``t``
    is issued at ``t − latency`` from the antenna there), off below ``min_speed_m_s`` as the
    controller's stop rule is (crawling into or out of a stop, the nozzles' least flow would
    otherwise dose the canopy there many times over)."""
    from orchardmap.geo.frames import row2geodetic

    q = drive.at(drive.t_s - rx.latency)
    o = truth["origin"]
    lat, lon, _ = row2geodetic(q["x"], q["y"], np.zeros(q["x"].size), o["lat"], o["lon"],
                               o["h"], float(truth["row_angle_deg"]))
    hdg = (q["heading_row_deg"] + float(truth["row_angle_deg"])) % 360.0
    out = rx.rates_at(np.asarray(lat), np.asarray(lon), hdg, q["speed"], hold_s=0.0)
    out[np.asarray(q["speed"]) < min_speed_m_s] = 0.0
    return out


def _faced(drive: Drive, tol_x: float, n_rows: int):
    """Per sample: alley (−1 none), the (row, half) the left and the right side face."""
    ax = drive.alleys_x_m
    ai = np.argmin(np.abs(drive.x_m[:, None] - ax[None, :]), axis=1)
    ok = np.abs(drive.x_m - ax[ai]) <= tol_x
    delta = (drive.heading_row_deg + 180.0) % 360.0 - 180.0
    fwd = np.abs(delta) <= _HEADING_TOL_DEG
    back = np.abs(delta) >= 180.0 - _HEADING_TOL_DEG
    ok &= fwd | back
    # alley a lies between rows a and a+1 (of the drive's true rows); half 1 = east (x ≥ row)
    # +y: the left side faces row a's east half, the right side row a+1's west half
    left_row = np.where(fwd, ai, ai + 1)
    left_half = np.where(fwd, 1, 0)
    right_row = np.where(fwd, ai + 1, ai)
    right_half = 1 - left_half
    a = np.where(ok, ai, -1)
    ok_rows = (left_row < n_rows) & (right_row < n_rows)
    a = np.where(ok_rows, a, -1)
    return a, (left_row, left_half), (right_row, right_half)


def _row_crowns(truth: dict, rows_x: np.ndarray) -> dict:
    """Per row index (nearest true row centre line): the present crowns' along-row extents,
    ``(lo, hi)`` arrays (m, sim row frame), sorted by centre."""
    out: dict = {}
    for t in truth["trees"]:
        c = t.get("crown")
        if not (t.get("present", True) and c):
            continue
        cx, cy = float(c["centre_row"][0]), float(c["centre_row"][1])
        ay = float(c["semi_axes_m"][1])
        r = int(np.argmin(np.abs(rows_x - cx)))
        out.setdefault(r, []).append((cy, cy - ay, cy + ay))
    return {r: (np.array([v[1] for v in sorted(lst)]), np.array([v[2] for v in sorted(lst)]),
                np.array([v[0] for v in sorted(lst)])) for r, lst in out.items()}


def _gap_bounds(crowns, y_m: float, width_m: float) -> tuple[float, float]:
    """The gap around the missing slot at ``y_m``: from the end of the last crown before it to
    the start of the first after it; ``y_m ± width_m / 2`` where a side has no crown."""
    lo, hi = y_m - width_m / 2, y_m + width_m / 2
    if crowns is None:
        return lo, hi
    c_lo, c_hi, c_y = crowns
    before, after = c_y < y_m, c_y > y_m
    if before.any():
        lo = float(c_hi[before].max())
    if after.any():
        hi = float(c_lo[after].min())
    return lo, hi


def score_drive(drive: Drive, flows_l_min: np.ndarray, rx, truth: dict, *,
                grid_m: float = 0.1, min_gap_m: float = 1.0, edge_m: float = 0.25,
                canopy: dict | None = None, fault_s: tuple[float, float] | None = None
                ) -> dict:
    """Delivered dose, gaps and saving of one flow history (K, S) on ``drive`` (see the
    module notes). ``canopy``: :func:`truth_canopy_trees` already computed. ``fault_s``: a
    drive-time span (the fix dropout and its hold); the units any nozzle faced in it are also
    left out in ``within_80_120_pct_outside_fault``."""
    from orchardmap.voxel_study import gaps_from_truth

    sp = rx.meta["sprayer"]
    lo = np.array([n["band_low_m"] for n in sp["nozzles"]])
    hi = np.array([n["band_high_m"] for n in sp["nozzles"]])
    n_noz = lo.size
    sides = list(sp["sides"])
    k_target = float(sp.get("dose_l_m3", 0.094))
    if canopy is None:
        canopy = truth_canopy_trees(truth, grid_m, z_top_m=float(hi.max()))
    rows_x = canopy["rows_x"]
    n_rows = rows_x.size
    band = np.full(canopy["x"].size, -1)
    for n in range(n_noz):
        band[(canopy["z_ag"] >= lo[n]) & (canopy["z_ag"] < hi[n])] = n
    half = (canopy["x"] >= rows_x[canopy["row"]]).astype(np.int64)
    # halves an alley faces: row r's east half (alley r) and west half (alley r-1)
    n_alleys_all = n_rows - 1
    faced_pt = (band >= 0) & np.where(half == 1, canopy["row"] < n_alleys_all,
                                      canopy["row"] >= 1)
    # driven alleys only (a short drive scores the halves it faces)
    driven = np.zeros(n_rows * 2, bool)
    for a in range(drive.alleys_x_m.size):
        driven[a * 2 + 1] = True  # row a east
        driven[(a + 1) * 2 + 0] = True  # row a+1 west
    faced_pt &= driven[canopy["row"] * 2 + half]
    ybin0 = math.floor(float(min(canopy["y"].min(), drive.y_m.min()) - 5.0) / grid_m)
    n_ybins = int(math.ceil(float(max(canopy["y"].max(), drive.y_m.max()) + 5.0) / grid_m)
                  ) - ybin0 + 1
    vox_v = grid_m ** 3

    def key(row, hf, b, yb):
        return ((row * 2 + hf) * n_noz + b) * n_ybins + yb

    p = np.flatnonzero(faced_pt)
    yb_pt = np.floor(canopy["y"][p] / grid_m).astype(np.int64) - ybin0
    pkey = key(canopy["row"][p], half[p], band[p], yb_pt)
    n_keys = n_rows * 2 * n_noz * n_ybins
    v_bin = np.bincount(pkey, minlength=n_keys) * vox_v
    # units: tree × half × band
    unit = (canopy["tree"][p] * 2 + half[p]) * n_noz + band[p]
    # delivered litres per sample and nozzle plane position
    theta = np.radians(drive.heading_row_deg)
    lever = float(rx.lever_y)
    y_noz = drive.y_m + lever * np.cos(theta)
    a, (lr, lh), (rr, rh) = _faced(drive, float(rx.tol_x), n_rows)
    yb = np.floor(y_noz / grid_m).astype(np.int64) - ybin0
    litres = flows_l_min * (DT_S / 60.0)  # (K, S)
    total_l = float(litres.sum())
    l_key = np.zeros(n_keys)
    unfaced_l = 0.0
    for s_i in range(flows_l_min.shape[1]):
        side = sides[s_i // n_noz]
        b = s_i % n_noz
        row, hf = (lr, lh) if side == "left" else (rr, rh)
        ok = (a >= 0) & (yb >= 0) & (yb < n_ybins)
        kk = key(np.where(ok, row, 0), np.where(ok, hf, 0), b, np.clip(yb, 0, n_ybins - 1))
        l_key += np.bincount(kk[ok], weights=litres[ok, s_i], minlength=n_keys)
        unfaced_l += float(litres[~ok, s_i].sum())
    into_empty_l = float(l_key[v_bin == 0].sum()) + unfaced_l
    # each point's share of its bin's litres
    share = np.where(v_bin[pkey] > 0, l_key[pkey] * vox_v / np.maximum(v_bin[pkey], 1e-12), 0.0)
    n_units = len(truth["trees"]) * 2 * n_noz
    u_l = np.bincount(unit, weights=share, minlength=n_units)
    u_v = np.bincount(unit, minlength=n_units) * vox_v
    has = u_v > 0
    dose = np.where(has, u_l / np.maximum(u_v, 1e-12), np.nan)
    rel = dose / k_target
    within = has & (rel >= 0.8) & (rel <= 1.2)
    v_all = float(u_v.sum())
    hit_fault = np.zeros(n_units, bool)
    if fault_s is not None:
        in_f = (drive.t_s >= fault_s[0]) & (drive.t_s <= fault_s[1]) & (a >= 0)
        bins = np.zeros(n_keys, bool)
        for row, hf in ((lr, lh), (rr, rh)):
            for b in range(n_noz):
                kk = key(row[in_f], hf[in_f], b, np.clip(yb[in_f], 0, n_ybins - 1))
                bins[kk] = True
        hit_fault[unit[bins[pkey]]] = True
    clean = has & ~hit_fault
    per_band = []
    for b in range(n_noz):
        m = has & (np.arange(n_units) % n_noz == b)
        per_band.append({
            "band_m": [float(lo[b]), float(hi[b])], "canopy_m3": round(float(u_v[m].sum()), 3),
            "dose_l_m3": (round(float(u_l[m].sum() / u_v[m].sum()), 5) if m.any() else None),
            "within_80_120_pct": (round(float(100 * u_v[m & within].sum() / u_v[m].sum()), 2)
                                  if m.any() else None),
            "under_80_pct": (round(float(100 * u_v[m & (rel < 0.8)].sum() / u_v[m].sum()), 2)
                             if m.any() else None),
            "over_120_pct": (round(float(100 * u_v[m & (rel > 1.2)].sum() / u_v[m].sum()), 2)
                             if m.any() else None)})
    # gaps of missing trees
    gaps = gaps_from_truth(truth)
    sel = np.flatnonzero((gaps.kind == "missing") & (gaps.width_m > min_gap_m))
    dy = np.abs(np.diff(y_noz, prepend=y_noz[0]))
    left_on = (flows_l_min[:, :n_noz] > 0).any(axis=1)
    right_on = (flows_l_min[:, n_noz:2 * n_noz] > 0).any(axis=1) if len(sides) > 1 else \
        np.zeros(y_noz.size, bool)
    gap_rows = []
    seen_gaps = set()
    crowns = _row_crowns(truth, rows_x)
    for g in sel:
        g_row = int(np.argmin(np.abs(rows_x - gaps.x_m[g])))
        # between the neighbouring crowns' envelopes (two or more missing trees in a row are
        # one gap, listed once; centring it on each missing slot would reach into a crown)
        g_lo, g_hi = _gap_bounds(crowns.get(g_row), float(gaps.y_m[g]), float(gaps.width_m[g]))
        if (g_row, round(g_lo, 3), round(g_hi, 3)) in seen_gaps:
            continue
        seen_gaps.add((g_row, round(g_lo, 3), round(g_hi, 3)))
        facing = (a >= 0) & (((lr == g_row) & left_on) | ((rr == g_row) & right_on))
        faced_at_all = (a >= 0) & ((lr == g_row) | (rr == g_row))
        if not faced_at_all.any():
            continue
        inside = (y_noz >= g_lo) & (y_noz < g_hi)
        inner = (y_noz >= g_lo + edge_m) & (y_noz < g_hi - edge_m)
        gap_rows.append({"row": g_row + 1, "y_m": round(float((g_lo + g_hi) / 2), 2),
                         "width_m": round(float(g_hi - g_lo), 2),
                         "sprayed_m": round(float(dy[facing & inside].sum()), 3),
                         "sprayed_inside_edges_m": round(float(dy[facing & inner].sum()), 3)})
    # saving against uniform at the plan's speed over the same path in the block
    y_lo, y_hi = (float(v) for v in drive.meta["y_canopy_m"])
    in_block = (a >= 0) & (y_noz >= y_lo) & (y_noz <= y_hi)
    fmax = float(np.sum(rx.fmax))
    uniform_l = float(dy[in_block].sum()) / float(rx.v_plan) * fmax / 60.0
    block_l = float(litres[in_block].sum())
    standing = drive.speed_m_s <= 0.0
    # standing for more than 0.5 s (the valves' latency and the receiver's last moving fix)
    still = np.zeros(standing.size, bool)
    if standing.any():
        run_start = np.maximum.accumulate(np.where(~standing, np.arange(standing.size), -1))
        still = standing & ((np.arange(standing.size) - run_start) * DT_S > 0.5)
    # at the nozzles' ceiling: their max flow at the boom pressure the speed allows
    ceiling = np.asarray(rx.fmax)[None, :] * rx.pressure_factor(drive.speed_m_s)[:, None]
    at_max = (flows_l_min >= ceiling - 1e-9) & (flows_l_min > 0)
    return {
        "target_dose_l_m3": k_target,
        "canopy_in_bands_m3": round(v_all, 3),
        "dose_l_m3": round(float(u_l.sum() / v_all), 5) if v_all else None,
        "within_80_120_pct": round(float(100 * u_v[within].sum() / v_all), 2) if v_all else None,
        "within_80_120_pct_outside_fault": (
            round(float(100 * u_v[within & clean].sum() / u_v[clean].sum()), 2)
            if clean.any() else None),
        "canopy_faced_in_fault_m3": round(float(u_v[has & hit_fault].sum()), 3),
        "under_80_pct": round(float(100 * u_v[has & (rel < 0.8)].sum() / v_all), 2),
        "over_120_pct": round(float(100 * u_v[has & (rel > 1.2)].sum() / v_all), 2),
        "per_band": per_band,
        "gaps_wider_than_m": min_gap_m, "gap_edge_m": edge_m, "gaps": gap_rows,
        "gaps_sprayed_inside_edges": int(sum(g["sprayed_inside_edges_m"] > 0 for g in gap_rows)),
        "volume_l": round(total_l, 3), "volume_in_block_l": round(block_l, 3),
        "uniform_volume_l": round(uniform_l, 3),
        "saving_pct": round(100 * (1 - block_l / uniform_l), 2) if uniform_l else None,
        "into_empty_pct": round(100 * into_empty_l / total_l, 2) if total_l else 0.0,
        "litres_while_standing": round(float(litres[standing].sum()), 4),
        "litres_standing_after_0_5_s": round(float(litres[still].sum()), 4),
        "litres_at_max_flow_pct": (round(float(100 * litres[at_max].sum() / total_l), 2)
                                   if total_l else 0.0),
        "_unit_dose": dose, "_unit_volume": u_v, "_unit_fault": hit_fault,
    }
