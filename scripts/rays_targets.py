"""Score the ray-based plant area density of built maps against speed and against the truth.

Usage (maps built with ``orchardmap build SIM/scan.pcap -o SIM/map.parquet``)::

    python scripts/rays_targets.py speed SIM_0.5 SIM_1.0 SIM_2.0   # one seed, three speeds
    python scripts/rays_targets.py truth SIM [SIM ...]     # against the simulator

``speed``: per-voxel PAD median absolute relative difference between the first and the last
drive (``|a − b| / a``, a = the slowest drive; infinite where a = 0 < b) on voxels with at
least 20 pulses in both and plant in either, and the block totals (Σ PAD · voxel volume
over observed voxels, with the uncapped estimate that sums without bias, and with the capped
per-voxel value for comparison) of every drive relative to the first. Voxel by voxel
comparison needs one grid: build the later drives with the first one's origin and row angle
(``orchardmap build ... --origin LAT,LON,H --row-angle DEG``, the values in its metadata);
maps on different grids are refused.
``truth``: per-voxel PAD R² against the simulator's true PAD (voxel means, crowns and
branches) on the observed voxels of the tree-row strips above the weeds, and per-tree total
plant area (voxels assigned to the nearest tree of their row) against the same truth grid and
against the analytic per-tree area.
Prints one JSON document.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from orchardmap.voxels import STATE_UNOBSERVED, VoxelMap, pack_keys

MIN_PULSES_BOTH = 20


def _map(folder: str) -> VoxelMap:
    return VoxelMap.load(Path(folder) / "map.parquet")


def _same_grid(maps, folders) -> None:
    m0 = maps[0]
    for m, f in zip(maps[1:], folders[1:], strict=True):
        if (m.voxel_m, m.origin, m.row_angle_deg) != (m0.voxel_m, m0.origin, m0.row_angle_deg):
            o = m0.origin
            sys.exit(f"{f}: not on the grid of {folders[0]} (voxel, origin or row angle differ); "
                     f"build it with --origin {o['lat']!r},{o['lon']!r},{o['h']!r} "
                     f"--row-angle {m0.row_angle_deg!r}")


def _edge_breakdown(a, b, ka, ia, ib, pa, pb, rel) -> dict:
    """The per-voxel spread of the voxels with ≥ 100 hits in the slowest drive, in terciles of
    their neighbour contrast (max − min PAD of the 6 face neighbours over the voxel's own, in
    the slowest drive: low inside a crown, high at its surface), against the spread that
    sampling alone would give the same voxels (hits redrawn as Poisson counts at the rate of
    both drives' summed hits over summed path, capped as the map caps)."""
    pad_a = np.nan_to_num(a["pad_m2_m3"].astype(np.float64))
    lo = hi = None
    for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
        kk = pack_keys(a["i"][ia] + d[0], a["j"][ia] + d[1], a["k"][ia] + d[2])
        pos = np.minimum(np.searchsorted(ka, kk), ka.size - 1)
        v = np.where(ka[pos] == kk, pad_a[pos], 0.0)
        lo = v if lo is None else np.minimum(lo, v)
        hi = v if hi is None else np.maximum(hi, v)
    contrast = (hi - lo) / np.maximum(pa, 1e-9)
    za, zb = a["path_m"][ia].astype(np.float64), b["path_m"][ib].astype(np.float64)
    rate = (a["hits"][ia] + b["hits"][ib]) / (za + zb)
    rng = np.random.default_rng(0)
    cap = 2.5  # λ of the 5 m²/m³ cap at G = 0.5
    sa = np.minimum(rng.poisson(rate * za) / za, cap)
    sb = np.minimum(rng.poisson(rate * zb) / zb, cap)
    with np.errstate(divide="ignore", invalid="ignore"):
        srel = np.abs(sa - sb) / sa
    many = a["hits"][ia] >= 100
    q = np.quantile(contrast[many], [1 / 3, 2 / 3])
    out = {}
    terciles = (("inside", contrast <= q[0]),
                ("middle", (contrast > q[0]) & (contrast <= q[1])),
                ("surface", contrast > q[1]))
    for name, m_ in terciles:
        m_ = m_ & many
        out[name] = {"voxels": int(m_.sum()),
                     "median_abs_rel_diff": round(float(np.median(rel[m_])), 4),
                     "sampling_only": round(float(np.median(srel[m_])), 4)}
    return out


def _plant_shift_cm(a, b, voxel_m: float) -> dict:
    """Where each drive puts the plant area: the PAD-weighted centroid of every 3 m (across)
    × 1.5 m (along the row) column of voxels with ≥ 20 pulses, last drive minus first; the
    median and the median absolute deviation of the columns' shifts, cm per axis."""
    def cents(t):
        w = np.nan_to_num(t["pad_uncapped_m2_m3"]) * (t["pulses"] >= MIN_PULSES_BOTH)
        c = (np.stack([t["i"], t["j"], t["k"]], 1) + 0.5) * voxel_m
        key = np.floor(c[:, 0] / 3.0).astype(np.int64) * 100_000 + np.floor(c[:, 1] / 1.5).astype(
            np.int64)
        u, inv = np.unique(key, return_inverse=True)
        wsum = np.bincount(inv, w)
        xyz = np.stack([np.bincount(inv, w * c[:, d]) for d in range(3)], 1) / np.maximum(
            wsum, 1e-12)[:, None]
        return u, xyz, wsum
    ua, ca, wa = cents(a)
    ub, cb, wb = cents(b)
    _, i1, i2 = np.intersect1d(ua, ub, return_indices=True)
    ok = (wa[i1] > 5) & (wb[i2] > 5)  # columns holding more than 5 m² of plant area
    d = (cb[i2] - ca[i1])[ok] * 100
    med = np.median(d, axis=0)
    return {"columns": int(ok.sum()), "median_cm": np.round(med, 2).tolist(),
            "mad_cm": np.round(np.median(np.abs(d - med), axis=0), 2).tolist()}


def speed(folders: list[str]) -> dict:
    maps = [_map(f) for f in folders]
    _same_grid(maps, folders)
    tabs = [m.ray_voxels() for m in maps]
    vol = maps[0].voxel_m ** 3
    a, b = tabs[0], tabs[-1]
    ka = pack_keys(a["i"], a["j"], a["k"])
    kb = pack_keys(b["i"], b["j"], b["k"])
    _, ia, ib = np.intersect1d(ka, kb, return_indices=True)
    sel = (a["pulses"][ia] >= MIN_PULSES_BOTH) & (b["pulses"][ib] >= MIN_PULSES_BOTH)
    pa = a["pad_m2_m3"][ia][sel].astype(np.float64)
    pb = b["pad_m2_m3"][ib][sel].astype(np.float64)
    plant = (pa > 0) | (pb > 0)
    both = pa > 0
    # |a − b| / a over every voxel with plant in either drive (a = 0 < b counts as infinite)
    with np.errstate(divide="ignore"):
        rel = np.abs(pa - pb)[plant] / pa[plant]
    totals = [float(np.nansum(t["pad_uncapped_m2_m3"]) * vol) for t in tabs]
    totals_capped = [float(np.nansum(t["pad_m2_m3"]) * vol) for t in tabs]
    # the per-voxel spread by the slowest drive's hits (sampling noise shrinks as hits grow)
    ha = a["hits"][ia][sel][plant]
    by_hits = {}
    for lo, hi in ((0, 1), (1, 5), (5, 20), (20, 50), (50, 1 << 31)):
        m_ = (ha >= lo) & (ha < hi)
        if m_.any():
            by_hits[f"{lo}-{hi - 1 if hi < 1 << 31 else ''}"] = {
                "voxels": int(m_.sum()), "median_abs_rel_diff": round(float(np.median(rel[m_])), 4)}
    edges = _edge_breakdown(a, b, ka, ia[sel][plant], ib[sel][plant], pa[plant], pb[plant],
                            rel)
    counts = [int(t["count"].sum()) for t in tabs]
    # the same totals over the voxels every drive observed
    keys = [pack_keys(t["i"], t["j"], t["k"])[t["state"] != STATE_UNOBSERVED] for t in tabs]
    common = keys[0]
    for k in keys[1:]:
        common = np.intersect1d(common, k)
    tot_common = []
    for t in tabs:
        k = pack_keys(t["i"], t["j"], t["k"])
        pos = np.searchsorted(k, common)
        tot_common.append(float(np.nansum(t["pad_uncapped_m2_m3"][pos]) * vol))
    return {
        "drives": folders,
        "voxels_compared": int(np.count_nonzero(plant)),
        "voxels_compared_plant_in_slowest": int(np.count_nonzero(plant & both)),
        "median_abs_rel_diff_first_last": round(float(np.median(rel)), 4),
        "median_ratio_last_first": round(float(np.median(pb[plant & both] / pa[plant & both])), 4),
        "median_abs_rel_diff_by_hits_in_first": by_hits,
        "median_abs_rel_diff_by_neighbour_contrast": edges,
        "plant_centroid_shift_last_first_xyz": _plant_shift_cm(a, b, maps[0].voxel_m),
        "block_total_m2": [round(t, 2) for t in totals],
        "block_total_rel_to_first": [round(t / totals[0] - 1, 4) for t in totals],
        "block_total_capped_m2": [round(t, 2) for t in totals_capped],
        "block_total_capped_rel_to_first": [round(t / totals_capped[0] - 1, 4)
                                            for t in totals_capped],
        "block_total_common_observed_m2": [round(t, 2) for t in tot_common],
        "block_total_common_rel_to_first": [round(t / tot_common[0] - 1, 4) for t in tot_common],
        "point_counts": counts,
        "point_count_ratio_first_last": round(counts[0] / max(counts[-1], 1), 2),
    }


def truth(folder: str) -> dict:
    from orchardmap.geo.frames import geodetic2row
    from orchardmap.simulate.truth import (
        sim_truth,
        true_ground_z,
        true_plant_area_density,
        true_tree_plant_area,
    )

    m = _map(folder)
    t = m.ray_voxels()
    v = m.voxel_m
    sim_truth(folder)  # checks the drive's orchard rebuilds (raises otherwise)
    tj = json.loads((Path(folder) / "truth.json").read_text())
    trees = tj["trees"]
    o = m.origin
    lat = np.array([tr["lat"] for tr in trees])
    lon = np.array([tr["lon"] for tr in trees])
    tx, ty, _ = geodetic2row(lat, lon, np.full(lat.size, o["h"]), o["lat"], o["lon"], o["h"],
                             m.row_angle_deg)
    rows = np.array([tr["row"] for tr in trees])
    present = np.array([bool(tr["present"]) for tr in trees])
    cfg = tj["config"]["orchard"]
    spacing, row_sp = cfg["plant_spacing_m"], cfg["row_spacing_m"]
    c = (np.stack([t["i"], t["j"], t["k"]], axis=1) + 0.5) * v
    gz = true_ground_z(folder, c[:, 0], c[:, 1], frame=m)
    hag = c[:, 2] - gz
    # nearest tree slot: row by x, slot by y (the slots' Voronoi cells along each row)
    row_x = np.array([tx[rows == r].mean() for r in np.unique(rows)])
    r_idx = np.argmin(np.abs(c[:, 0][:, None] - row_x[None, :]), axis=1)
    in_strip = np.abs(c[:, 0] - row_x[r_idx]) <= min(1.5, row_sp / 2)
    slot = np.full(c.shape[0], -1)
    for r_i, r in enumerate(np.unique(rows)):
        ids = np.flatnonzero(rows == r)
        sel = r_idx == r_i
        d = np.abs(c[sel, 1][:, None] - ty[ids][None, :])
        near = np.argmin(d, axis=1)
        ok = d[np.arange(near.size), near] <= spacing / 2
        slot[np.flatnonzero(sel)[ok]] = ids[near[ok]]
    canopy_zone = in_strip & (hag > 0.55) & (slot >= 0)
    observed = t["state"] != STATE_UNOBSERVED
    sel = canopy_zone & observed
    true_pad = true_plant_area_density(folder, v, t["i"][sel], t["j"][sel], t["k"][sel], frame=m)
    est = t["pad_m2_m3"][sel].astype(np.float64)
    ss_res = float(np.sum((est - true_pad) ** 2))
    ss_tot = float(np.sum((true_pad - true_pad.mean()) ** 2))
    either = (true_pad > 0) | (est > 0)
    r2_either = 1 - np.sum((est - true_pad)[either] ** 2) / np.sum(
        (true_pad[either] - true_pad[either].mean()) ** 2)
    # per tree: the map's voxels of the tree's cell (unobserved count 0), against the truth
    # grid over every voxel of the same cells (observed or not) and the analytic area
    zone_all = np.flatnonzero(canopy_zone)
    tz = true_plant_area_density(folder, v, t["i"][zone_all], t["j"][zone_all],
                                 t["k"][zone_all], frame=m)
    # voxels of the cells no ray entered are absent from the map: the truth grid over them is
    # the part the map cannot see
    vol = v ** 3
    est_all = np.nan_to_num(t["pad_uncapped_m2_m3"][zone_all].astype(np.float64))
    n = len(trees)
    est_tree = np.bincount(slot[zone_all], weights=est_all * vol, minlength=n)
    capped = np.nan_to_num(t["pad_m2_m3"][zone_all].astype(np.float64))
    capped_tree = np.bincount(slot[zone_all], weights=capped * vol, minlength=n)
    grid_tree = np.bincount(slot[zone_all], weights=tz * vol, minlength=n)
    ana = true_tree_plant_area(folder)
    ana_tree = ana["total_m2"]
    ids = np.flatnonzero(present)
    rel_grid = est_tree[ids] / grid_tree[ids] - 1
    rel_ana = est_tree[ids] / ana_tree[ids] - 1
    rel_capped = capped_tree[ids] / grid_tree[ids] - 1
    return {
        "drive": folder,
        "voxel_m": v,
        "voxels_scored": int(sel.sum()),
        "pad_r2": round(1 - ss_res / ss_tot, 4),
        "pad_r2_plant_in_either": round(float(r2_either), 4),
        "pad_bias_m2_m3": round(float(np.mean(est - true_pad)), 4),
        "trees": int(ids.size),
        "tree_area_rel_err_vs_grid": {
            "max_abs": round(float(np.max(np.abs(rel_grid))), 4),
            "median_abs": round(float(np.median(np.abs(rel_grid))), 4),
            "mean": round(float(np.mean(rel_grid)), 4),
            "within_15pct": int(np.count_nonzero(np.abs(rel_grid) <= 0.15)),
        },
        "tree_area_capped_rel_err_vs_grid": {
            "max_abs": round(float(np.max(np.abs(rel_capped))), 4),
            "mean": round(float(np.mean(rel_capped)), 4),
            "within_15pct": int(np.count_nonzero(np.abs(rel_capped) <= 0.15)),
        },
        "tree_area_rel_err_vs_analytic": {
            "max_abs": round(float(np.max(np.abs(rel_ana))), 4),
            "median_abs": round(float(np.median(np.abs(rel_ana))), 4),
            "mean": round(float(np.mean(rel_ana)), 4),
            "within_15pct": int(np.count_nonzero(np.abs(rel_ana) <= 0.15)),
        },
        "tree_area_m2": {"map": [round(float(x), 2) for x in est_tree[ids]],
                         "truth_grid": [round(float(x), 2) for x in grid_tree[ids]],
                         "truth_analytic": [round(float(x), 2) for x in ana_tree[ids]]},
        "unobserved_fraction_of_truth_area": round(float(
            np.sum(tz[~observed[zone_all]]) / max(np.sum(tz), 1e-12)), 4),
    }


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[0] not in ("speed", "truth"):
        print(__doc__)
        return 2
    if argv[0] == "speed":
        out = speed(argv[1:])
    else:
        out = [truth(f) for f in argv[1:]]
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
