"""Where a simulated drive's block bearing error comes from: the RTK positions' drift along
each pass, the trunk bases found, and which trees the direction fit saw.

    python benchmarks/bearing_budget.py --drive sims/citrus-0 --drive sims/s2:maps/s2.parquet

The block bearing is scored (benchmarks/inventory_accuracy.py) against the shared direction
through the simulator's planted trunks. Its error splits into:

- ``rtk_deg``: the direction through the true trunks, each moved across its row by the RTK
  position error (the NMEA in scan.pcap against the simulator's poses.npy) of the two passes
  beside its row at its place along the row, averaged, less the true direction. The receiver's
  error drifts (Gauss-Markov, 1.2 cm, 3 s in the simulator): a pass of 24 s leans by a few
  hundredths of a degree, and the map holds each trunk where its passes put it; nothing in
  the map tells one pass's lean from the trunks' own.
- ``bases_deg``: the same plain fit through the trunks found (matched to true ones within
  0.5 m), less the true direction: what the found bases' errors add, the RTK part included.
- ``selection_deg``: the reported error less ``bases_deg``: trees the fit left out or
  trimmed, and the fit's own trimming.
- ``final_fit_deg``: the block's own direction fit (its trimming included) through every tree
  the inventory reports, at its final base, less the true direction.
- ``top``: the trees whose across-row base error turns the plain fit most (linearised
  contribution ``(v - v_row) * e_u / sum (v - v_row)^2``, degrees) with that error (cm).

Signed degrees (clockwise positive). Prints one JSON line per drive and a table. Not part of
``benchmarks/run.py`` (a drive's inventory takes seconds to a minute).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import inventory_accuracy as ia  # noqa: E402

MATCH_RADIUS_M = ia.MATCH_RADIUS_M


def signed_deg(a: float) -> float:
    """``a`` degrees folded to a line's direction: (-90, 90]."""
    return -(((-a + 90.0) % 180.0) - 90.0)


def pass_errors(sim: Path, row_angle_deg: float, min_speed_m_s: float = 0.5,
                min_s: float = 5.0) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """The RTK track's across-row position error along every pass of a simulated drive (the
    NMEA in ``sim/scan.pcap`` against the simulator's ``poses.npy``), as
    :func:`track_passes`. Empty without scan.pcap/poses.npy."""
    from orchardmap.geo import frames
    from orchardmap.io.scan import open_scan

    if not (sim / "scan.pcap").is_file() or not (sim / "poses.npy").is_file():
        return []
    truth = json.loads((sim / "truth.json").read_text())
    o = truth["origin"]
    track = open_scan(sim / "scan.pcap").read_track()
    if len(track) == 0:
        return []
    e, n, _ = frames.geodetic2enu(track.lat_deg, track.lon_deg, track.height_m,
                                  o["lat"], o["lon"], o["h"])
    poses = np.load(sim / "poses.npy")
    t = np.asarray(track.time_s, np.float64)
    te = np.interp(t, poses["time_s"], poses["e"])
    tn = np.interp(t, poses["time_s"], poses["n"])
    return track_passes(t, e, n, te, tn, row_angle_deg, min_speed_m_s, min_s)


def track_passes(t, e, n, true_e, true_n, row_angle_deg: float, min_speed_m_s: float = 0.5,
                 min_s: float = 5.0) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """The across-row position error of a track along every pass: ``(x_m, y_m, err_m)`` per
    pass (``x_m`` the pass's median across position, ``y_m`` its along positions sorted,
    ``err_m`` the measured minus true across position there; row frame at
    ``row_angle_deg``, metres). ``t`` (s), ``e, n`` measured and ``true_e, true_n`` true ENU
    positions (m), shape (n,). Passes are the stretches driven along the rows at
    ``min_speed_m_s`` or faster for ``min_s`` or longer."""
    from orchardmap.geo import frames

    t = np.asarray(t, np.float64)
    ex, _, _ = frames.enu2row(np.asarray(e) - true_e, np.asarray(n) - true_n,
                              np.zeros_like(t), row_angle_deg)
    x, y, _ = frames.enu2row(true_e, true_n, np.zeros_like(t), row_angle_deg)
    along = np.abs(np.gradient(y, t)) >= min_speed_m_s
    seg = np.cumsum(np.r_[0, np.diff(along.astype(np.int64)) != 0])
    out = []
    for k in np.unique(seg[along]):  # a few passes per drive
        m = (seg == k) & along
        if t[m][-1] - t[m][0] < min_s:
            continue
        order = np.argsort(y[m])
        out.append((float(np.median(x[m])), y[m][order], ex[m][order]))
    return out


def rtk_shift(x, y, passes) -> np.ndarray:
    """Across-row RTK error (metres) at each trunk ``(x, y)`` (row frame, metres): the mean of
    the nearest pass on either side at the trunk's along position (one side at the block's
    edge); NaN without passes."""
    x = np.asarray(x, np.float64)
    if not passes:
        return np.full(x.size, np.nan)
    px = np.array([p[0] for p in passes])
    at = np.array([np.interp(y, p[1], p[2]) for p in passes])  # (passes, trunks)
    left = np.where(px[:, None] < x[None, :], px[:, None], -np.inf).argmax(axis=0)
    right = np.where(px[:, None] > x[None, :], px[:, None], np.inf).argmin(axis=0)
    has_l = np.any(px[:, None] < x[None, :], axis=0)
    has_r = np.any(px[:, None] > x[None, :], axis=0)
    cols = np.arange(x.size)
    lv = np.where(has_l, at[left, cols], 0.0)
    rv = np.where(has_r, at[right, cols], 0.0)
    n_sides = has_l.astype(np.float64) + has_r
    return np.where(n_sides > 0, (lv + rv) / np.maximum(n_sides, 1.0), np.nan)


def line_direction(x, y, row) -> float:
    """The rows' shared direction through the points ``(x, y)`` (metres; ``row`` their row
    numbers, (n,)): plain total least squares, an offset per row (radians from +y towards
    +x)."""
    from orchardmap.inventory import common_direction

    ids = np.unique(row)
    return common_direction([(x[row == r], y[row == r]) for r in ids], iterations=1)[0]


def budget(sim: Path, mp: Path) -> dict:
    """The bearing error budget of one drive (signed degrees; see the module docstring)."""
    from orchardmap.inventory import find_inventory, match_trees
    from orchardmap.voxels import VoxelMap

    truth = json.loads((sim / "truth.json").read_text())
    vmap = VoxelMap.load(mp)
    inv = find_inventory(vmap)
    trees = [t for t in truth["trees"] if t["present"]]
    lat = np.array([t["lat"] for t in trees])
    lon = np.array([t["lon"] for t in trees])
    h = np.array([t["h"] for t in trees])
    row = np.array([t["row"] for t in trees])
    tx, ty, _ = vmap.geodetic2row(lat, lon, h)
    map_angle = float(vmap.row_angle_deg)
    ang_t = line_direction(tx, ty, row)
    true_bearing = map_angle + math.degrees(ang_t)
    bearings = [r["block_bearing_deg"] for r in inv.rows]
    actual = signed_deg(float(np.mean(bearings)) - true_bearing) if bearings else math.nan
    found = ~inv.trees["missing"]
    fx, fy = inv.trees["x"][found], inv.trees["y"][found]
    m = match_trees(np.column_stack([tx, ty]), np.column_stack([fx, fy]), MATCH_RADIUS_M)
    ok = m >= 0
    ca, sa = math.cos(ang_t), math.sin(ang_t)
    # found minus true, across the true direction (metres)
    eu = np.full(tx.size, np.nan)
    eu[ok] = (fx[m[ok]] - tx[ok]) * ca - (fy[m[ok]] - ty[ok]) * sa
    bases = math.degrees(line_direction(fx[m[ok]], fy[m[ok]], row[ok]) - ang_t) if ok.any() \
        else math.nan
    # the row frame of the simulator's truth (poses, passes) is at its own row angle
    sim_angle = float(truth["row_angle_deg"])
    passes = pass_errors(sim, sim_angle)
    sx, sy = np.array([t["x_row"] for t in trees]), np.array([t["y_row"] for t in trees])
    shift = rtk_shift(sx, sy, passes)
    if np.isfinite(shift).all():
        # the across shift in the simulator's row frame, carried into the map's (they differ
        # by the map's own row angle: a few degrees at most)
        d = math.radians(map_angle - sim_angle)
        rx = tx + shift * math.cos(d)
        ry = ty + shift * math.sin(d)
        rtk = math.degrees(line_direction(rx, ry, row) - ang_t)
    else:
        rtk = math.nan
    # the block's direction fit (trimming and all) through every tree the inventory reports,
    # at its final base, in its own rows
    frow = np.asarray(inv.trees["row"])[found]
    if frow.size:
        from orchardmap.inventory import common_direction

        ids = np.unique(frow)
        final = math.degrees(common_direction([(fx[frow == r], fy[frow == r]) for r in ids])[0]
                             - ang_t)
    else:
        final = math.nan
    along = tx * sa + ty * ca
    vbar = np.array([np.mean(along[ok & (row == r)]) if np.any(ok & (row == r)) else 0.0
                     for r in np.unique(row)])  # per row
    dv = along - vbar[np.searchsorted(np.unique(row), row)]
    s = float(np.sum(dv[ok] ** 2))
    contrib = np.where(ok, np.degrees(dv * np.nan_to_num(eu) / max(s, 1e-12)), 0.0)
    top = np.argsort(-np.abs(contrib))[:3]
    return {
        "drive": str(sim), "actual_deg": actual, "bases_deg": bases, "rtk_deg": rtk,
        "selection_deg": actual - bases, "final_fit_deg": final, "passes": len(passes),
        "top": [{"tree_id": int(trees[i]["tree_id"]), "row": int(row[i]),
                 "e_u_cm": round(float(eu[i]) * 100, 1), "deg": round(float(contrib[i]), 4)}
                for i in top if ok[i]],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drive", action="append", default=[], required=True,
                    help="simulated drive folder (map.parquet beside it), or DRIVE:MAP")
    args = ap.parse_args(argv)
    rows = []
    for d in args.drive:
        sim, _, mp = d.partition(":")
        r = budget(Path(sim), Path(mp) if mp else Path(sim) / "map.parquet")
        print(json.dumps(r), flush=True)
        rows.append(r)
    print("drive | actual ° | bases ° | rtk ° | selection ° | largest tree (cm, °)")
    for r in rows:
        t = r["top"][0] if r["top"] else {"e_u_cm": math.nan, "deg": math.nan}
        print(f"{r['drive']} | {r['actual_deg']:+.4f} | {r['bases_deg']:+.4f} | "
              f"{r['rtk_deg']:+.4f} | {r['selection_deg']:+.4f} | "
              f"{t['e_u_cm']:+.1f}, {t['deg']:+.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
