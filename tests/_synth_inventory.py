"""Synthetic voxel maps of orchard blocks with known trees, independent of the simulator and of
orchardmap.inventory: trunks (vertical cylinders), porous ellipsoid crowns, weeds, flat ground
split off (as the build does), blocks at any bearing. For the inventory and guidance tests."""

from __future__ import annotations

import math

import numpy as np

from orchardmap.voxels import VoxelMap

ORIGIN = {"lat": 40.18, "lon": 116.97, "h": 25.0}
GROUND_U = -2.0  # ground height in the map's frame (origin at the antenna)


def block_trees(bearing_deg, rows=4, per_row=12, spacing_m=1.5, row_spacing_m=4.5,
                offset_en=(0.0, 0.0), missing=(), small=(), seed=0, height_m=(3.3, 4.2)):
    """Tree table of one block: ENU base (e, n), height, present, small, row (1-based)."""
    rng = np.random.default_rng(seed)
    t = math.radians(bearing_deg)
    along = np.array([math.sin(t), math.cos(t)])
    across = np.array([math.cos(t), -math.sin(t)])
    r = np.repeat(np.arange(rows), per_row)
    k = np.tile(np.arange(per_row), rows)
    pos = (np.asarray(offset_en)[None, :] + (r * row_spacing_m)[:, None] * across[None, :]
           + (k * spacing_m)[:, None] * along[None, :])
    pos += rng.normal(0, 0.02, pos.shape)
    h = rng.uniform(*height_m, r.size)
    present = np.ones(r.size, bool)
    present[list(missing)] = False
    is_small = np.zeros(r.size, bool)
    is_small[list(small)] = True
    h[is_small] = 1.4
    return {"e": pos[:, 0], "n": pos[:, 1], "height_m": h, "present": present,
            "small": is_small, "row": r + 1, "bearing_deg": bearing_deg,
            "row_spacing_m": row_spacing_m, "spacing_m": spacing_m}


def points_of(trees, seed=1, weeds=True):
    """Non-ground returns (ENU metres) of the trees: trunk surface, crown, weeds."""
    rng = np.random.default_rng(seed)
    out = []
    for e, n, h, ok in zip(trees["e"], trees["n"], trees["height_m"], trees["present"],
                           strict=True):
        if not ok:
            continue
        base = 0.75 if h > 2 else 0.45
        # trunk: radius 6 cm, from 0.2 m to into the crown
        m = 600
        a = rng.uniform(0, 2 * np.pi, m)
        zt = rng.uniform(0.2, base + 0.2, m)
        out.append(np.column_stack([e + 0.06 * np.cos(a), n + 0.06 * np.sin(a), zt]))
        # crown: ellipsoid (0.6 across/along, from base to h), porous volume fill
        m = 6000
        p = rng.normal(size=(m, 3))
        p /= np.linalg.norm(p, axis=1)[:, None]
        p *= rng.uniform(0.6, 1.0, m)[:, None] ** (1 / 3)
        cz = (base + h) / 2
        az = (h - base) / 2
        out.append(np.column_stack([e + 0.6 * p[:, 0], n + 0.65 * p[:, 1], cz + az * p[:, 2]]))
    if weeds and len(trees["e"]):
        m = 25 * len(trees["e"])
        i = rng.integers(0, len(trees["e"]), m)
        out.append(np.column_stack([trees["e"][i] + rng.uniform(-1, 1, m),
                                    trees["n"][i] + rng.uniform(-0.7, 0.7, m),
                                    rng.uniform(0.2, 0.4, m)]))
    if not out:
        return np.zeros((0, 3))
    pts = np.vstack(out)
    pts[:, 2] += GROUND_U
    return pts


def voxel_map(points_enu, row_angle_deg, voxel_m=0.1, min_points=1) -> VoxelMap:
    """Voxelise ENU points into a VoxelMap in the row frame of ``row_angle_deg``."""
    from orchardmap.geo.frames import enu2row

    x, y, z = enu2row(points_enu[:, 0], points_enu[:, 1], points_enu[:, 2], row_angle_deg)
    ijk = np.floor(np.column_stack([x, y, z]) / voxel_m).astype(np.int64)
    keys, inv, cnt = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    zmin = np.full(keys.shape[0], np.inf)
    zmax = np.full(keys.shape[0], -np.inf)
    np.minimum.at(zmin, inv, z)
    np.maximum.at(zmax, inv, z)
    keep = cnt >= min_points
    n = int(keep.sum())
    return VoxelMap(voxel_m, keys[keep, 0].astype(np.int32), keys[keep, 1].astype(np.int32),
                    keys[keep, 2].astype(np.int32), cnt[keep].astype(np.uint32),
                    np.zeros(n, np.float32), np.ones(n, np.uint32), np.ones(n, np.uint16),
                    zmin[keep].astype(np.float32), zmax[keep].astype(np.float32),
                    origin=dict(ORIGIN), row_angle_deg=row_angle_deg,
                    config={"ground": {"distance_threshold_m": 0.2}})


def true_ground(x, y):
    return np.full(np.broadcast(np.asarray(x), np.asarray(y)).shape, GROUND_U)


def disc_footprint(axis_uv, radius_m=0.1, v_m=0.1):
    """The voxel columns (centres on a ``v_m`` grid, 0.9 m square about the origin) a solid
    trunk of ``radius_m`` at ``axis_uv`` (metres, across and along) reaches, and the share of
    each column's footprint it fills (10 x 10 samples per footprint): ``(cu, cw, fill)``."""
    g = np.arange(-0.45, 0.46, v_m) + 0.05
    cu, cw = [a.ravel() for a in np.meshgrid(g, g, indexing="ij")]
    s = (np.arange(10) + 0.5) / 10 * v_m - v_m / 2
    su, sw = [a.ravel() for a in np.meshgrid(s, s, indexing="ij")]
    inside = ((cu[:, None] + su[None, :] - axis_uv[0]) ** 2
              + (cw[:, None] + sw[None, :] - axis_uv[1]) ** 2) <= radius_m ** 2
    fill = inside.mean(axis=1)
    keep = fill > 0
    return cu[keep], cw[keep], fill[keep]
