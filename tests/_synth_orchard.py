"""A small synthetic orchard in the row frame, independent of the simulator, for evaluate/report
tests: trees with known heights, a tilted ground, grass, and one taller tree's branch reaching over
a shorter neighbour. Also writers for the two file contracts (VoxelMap Parquet, build LAZ)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

ORIGIN = {"lat": 40.18, "lon": 116.97, "h": 50.0}
ROW_ANGLE_DEG = 12.75


def make_orchard(seed=0, rows=3, per_row=8, spacing_m=1.5, row_spacing_m=4.5, slope=(0.04, 0.06),
                 overhang=True, missing=()):
    """Return (trees dict, points dict) in the row frame, metres."""
    rng = np.random.default_rng(seed)
    tx, ty, th, trow, tid = [], [], [], [], []
    for r in range(rows):
        for t in range(per_row):
            tx.append(r * row_spacing_m)
            ty.append(t * spacing_m)
            th.append(rng.uniform(3.0, 4.5))
            trow.append(r + 1)
            tid.append(f"R{r + 1}T{t + 1:02d}")
    tx, ty, th = np.array(tx), np.array(ty), np.array(th)

    def ground_z(x, y):
        return slope[0] * x + slope[1] * y

    xs, ys, zs, gs = [], [], [], []
    # ground with a little grass noise
    gx = rng.uniform(-2.5, (rows - 1) * row_spacing_m + 2.5, 60000)
    gy = rng.uniform(-1.5, (per_row - 1) * spacing_m + 1.5, 60000)
    gz = ground_z(gx, gy) + np.abs(rng.normal(0, 0.015, gx.size))
    xs.append(gx), ys.append(gy), zs.append(gz), gs.append(np.ones(gx.size, bool))
    present = np.ones(tx.size, bool)
    present[list(missing)] = False
    for x0, y0, h, here in zip(tx, ty, th, present, strict=True):
        if not here:
            continue
        base = ground_z(x0, y0)
        a = 0.5 * h * 0.7  # vertical semi-axis of the crown
        rad = 0.6
        zc = base + h - a
        u = rng.uniform(0, 2 * np.pi, 4000)
        v = np.arccos(rng.uniform(-0.2, 1.0, 4000))  # upper part of the ellipsoid mostly
        cx = x0 + rad * np.sin(v) * np.cos(u)
        cy = y0 + rad * np.sin(v) * np.sin(u)
        cz = zc + a * np.cos(v)
        # the true top is on the apex (v = 0): make sure it is sampled
        cx = np.r_[cx, np.full(5, x0)]
        cy = np.r_[cy, np.full(5, y0)]
        cz = np.r_[cz, np.full(5, base + h)]
        trunk_z = rng.uniform(base + 0.2, zc - a * 0.2, 300)
        xs += [cx, np.full(300, x0)]
        ys += [cy, np.full(300, y0)]
        zs += [cz, trunk_z]
        gs += [np.zeros(cz.size, bool), np.zeros(300, bool)]
    if overhang:
        # the tallest tree of row 1 reaches over its next neighbour with a porous ellipsoidal
        # branch floating just above the neighbour's top, centred 0.5 m off its axis
        r1 = np.flatnonzero(tx == 0)
        tall = r1[np.argmax(th[r1][:-1])]
        nb = tall + 1
        top_nb = ground_z(tx[nb], ty[nb]) + th[nb]
        ax_, ay_, az_ = 0.25, 0.4, 0.15
        u = rng.uniform(-1, 1, (3000, 3))
        u = u[(u**2).sum(axis=1) <= 1][:600]
        xs.append(tx[nb] + ax_ * u[:, 0])
        ys.append(ty[nb] - 0.5 + ay_ * u[:, 1])
        zs.append(top_nb + 0.05 + az_ + az_ * u[:, 2])
        gs.append(np.zeros(len(u), bool))
    pts = {
        "x": np.concatenate(xs),
        "y": np.concatenate(ys),
        "z": np.concatenate(zs) + rng.normal(0, 0.01, sum(len(z) for z in zs)),
        "ground": np.concatenate(gs),
    }
    trees = {"tree_id": tid, "row": trow, "x": tx, "y": ty, "height_m": th,
             "ground_z": ground_z(tx, ty), "present": present, "crown_half_length_m": 0.6}
    return trees, pts


def write_trees_csv(path: Path, trees, latlon: bool = True) -> Path:
    from orchardmap.geo.frames import row2geodetic

    lines = ["tree_id,row,lat,lon,height_m" if latlon else "tree_id,row,x,y,height_m"]
    if latlon:
        lat, lon, _ = row2geodetic(trees["x"], trees["y"], 0.0, ORIGIN["lat"], ORIGIN["lon"],
                                   ORIGIN["h"], ROW_ANGLE_DEG)
        for i, t in enumerate(trees["tree_id"]):
            lines.append(f"{t},{trees['row'][i]},{lat[i]:.9f},{lon[i]:.9f},{trees['height_m'][i]:.3f}")
    else:
        for i, t in enumerate(trees["tree_id"]):
            lines.append(f"{t},{trees['row'][i]},{trees['x'][i]:.4f},{trees['y'][i]:.4f},"
                         f"{trees['height_m'][i]:.3f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def write_voxel_map(path: Path, x, y, z, voxel_m: float, min_points: int = 5, extra_meta=None):
    """A VoxelMap-shaped Parquet file (columns and metadata per docs/architecture.md)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    ijk = np.floor(np.column_stack([x, y, z]) / voxel_m).astype(np.int64)
    uniq, inv, cnt = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    zmin = np.full(len(uniq), np.inf)
    zmax = np.full(len(uniq), -np.inf)
    np.minimum.at(zmin, inv, z)
    np.maximum.at(zmax, inv, z)
    keep = cnt >= min_points
    meta = {"voxel_m": voxel_m, "origin": ORIGIN, "row_angle_deg": ROW_ANGLE_DEG, "frames": {},
            "config": {"voxel_m": voxel_m}, "version": "test", "input_sha256": "0" * 64,
            "build_summary": {"frames": 0}}
    meta.update(extra_meta or {})
    table = pa.table({
        "i": uniq[keep, 0].astype(np.int32), "j": uniq[keep, 1].astype(np.int32),
        "k": uniq[keep, 2].astype(np.int32), "count": cnt[keep].astype(np.uint32),
        "mean_intensity": np.zeros(keep.sum(), np.float32),
        "frames": np.ones(keep.sum(), np.uint32), "passes": np.ones(keep.sum(), np.uint16),
        "z_min_m": zmin[keep].astype(np.float32), "z_max_m": zmax[keep].astype(np.float32),
    })
    table = table.replace_schema_metadata({"orchardmap": json.dumps(meta)})
    pq.write_table(table, path)
    return path


def write_laz(path: Path, pts, pass_id=None):
    """A build-style LAZ: LAS 1.4 pf 6, UTM coordinates of the origin's zone, CRS WKT VLR."""
    import laspy
    from pyproj import CRS

    from orchardmap.geo.frames import geodetic2utm, row2geodetic, utm_epsg

    lat, lon, h = row2geodetic(pts["x"], pts["y"], pts["z"], ORIGIN["lat"], ORIGIN["lon"],
                               ORIGIN["h"], ROW_ANGLE_DEG)
    epsg = utm_epsg(ORIGIN["lat"], ORIGIN["lon"])
    e, n, _ = geodetic2utm(lat, lon, epsg)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.offsets = [np.floor(e.min()), np.floor(n.min()), np.floor(h.min())]
    header.scales = [0.001, 0.001, 0.001]
    header.add_extra_dims([laspy.ExtraBytesParams("pass_id", np.uint16)])
    header.add_crs(CRS.from_epsg(epsg))
    las = laspy.LasData(header)
    las.x, las.y, las.z = e, n, h
    las.classification = np.where(pts["ground"], 2, 5).astype(np.uint8)
    las.gps_time = np.arange(e.size, dtype=np.float64) * 1e-5
    las.pass_id = (np.zeros(e.size) if pass_id is None else pass_id).astype(np.uint16)
    las.write(str(path), laz_backend=laspy.LazBackend.Lazrs)
    return path
