"""The voxel-size trade-off of paper §3.2, in numbers: for each voxel size, how many voxels and
bytes the map takes, how long it took to build, how well the map alone gives tree height, and how
many of the true gaps between trees (missing trees and inter-crown gaps) show as empty columns.

All positions are in the map's row frame (metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError

__all__ = ["Gaps", "true_gaps", "gaps_from_truth", "gap_columns_empty", "voxel_study"]


@dataclass
class Gaps:
    """True gaps along the rows: centre (row frame, m), width along the row (m) and kind."""

    x_m: np.ndarray
    y_m: np.ndarray
    width_m: np.ndarray
    kind: np.ndarray  # "missing" (a tree slot without a tree) or "between" (crowns not touching)

    def __len__(self) -> int:
        return len(self.x_m)


def true_gaps(
    row, x_m, y_m, present, crown_half_length_m, min_width_m: float = 0.0
) -> Gaps:
    """Gaps from a true tree list: missing slots, and free space between neighbouring crowns.

    Parameters
    ----------
    row : array_like, shape (n,)
        Row of each tree slot.
    x_m, y_m : array_like, shape (n,)
        Crown centre (or base) of each slot, row frame, metres.
    present : array_like of bool, shape (n,)
        False where the slot has no tree.
    crown_half_length_m : array_like, shape (n,)
        Crown half-extent along the row (m) of each slot.
    min_width_m : float
        Inter-crown gaps narrower than this are left out.
    """
    row = np.asarray(row)
    x = np.asarray(x_m, np.float64)
    y = np.asarray(y_m, np.float64)
    present = np.asarray(present, bool)
    hl = np.asarray(crown_half_length_m, np.float64)
    gx = [x[~present]]
    gy = [y[~present]]
    # a missing slot's gap spans from the previous crown's edge to the next one's
    gw = [np.full((~present).sum(), np.nan)]
    kinds = [np.full((~present).sum(), "missing", dtype=object)]
    order = np.lexsort((y, row))
    r, xs, ys, hs, ps = row[order], x[order], y[order], hl[order], present[order]
    # neighbouring slots that both hold a tree (a missing slot is its own kind of gap)
    same = (r[1:] == r[:-1]) & ps[1:] & ps[:-1]
    free = (ys[1:] - hs[1:]) - (ys[:-1] + hs[:-1])
    sel = same & (free > min_width_m)
    gx.append((xs[1:] + xs[:-1])[sel] / 2.0)
    gy.append(((ys[1:] - hs[1:]) + (ys[:-1] + hs[:-1]))[sel] / 2.0)
    gw.append(free[sel])
    kinds.append(np.full(sel.sum(), "between", dtype=object))
    # the missing slots' widths: free space between the present neighbours' crowns
    miss_w = gw[0]
    for n, idx in enumerate(np.flatnonzero(~present)):
        m = (row == row[idx]) & present
        lo = y[m & (y < y[idx])]
        hi = y[m & (y > y[idx])]
        if lo.size and hi.size:
            a = np.flatnonzero(m & (y == lo.max()))[0]
            b = np.flatnonzero(m & (y == hi.min()))[0]
            miss_w[n] = (y[b] - hl[b]) - (y[a] + hl[a])
    return Gaps(np.concatenate(gx), np.concatenate(gy), np.concatenate(gw),
                np.concatenate(kinds).astype(str))


def gaps_from_truth(truth: dict, geo=None, min_width_m: float = 0.05) -> Gaps:
    """:class:`Gaps` from a simulator ``truth.json`` (``orchardmap simulate``).

    Uses its ``trees`` list (every slot: ``row``, ``x_row``, ``y_row``, ``present`` and, for a
    tree, ``crown.centre_row`` and ``crown.semi_axes_m``); an inter-crown gap that one of the
    ``branches`` spans is no gap and is left out.

    Inter-crown gaps narrower than ``min_width_m`` (crowns that all but touch) are left out.
    The truth's row frame is its own (``origin``, ``row_angle_deg``); with ``geo`` (a
    :class:`~orchardmap.evaluate.MapGeo`) the gap centres are taken into the map's row frame.

    Raises
    ------
    InputError
        The truth lacks a usable tree list.
    """
    trees = truth.get("trees")
    if not isinstance(trees, list) or not trees:
        raise InputError("truth.json has no 'trees' list")
    try:
        row = np.array([int(t["row"]) for t in trees])
        present = np.array([bool(t.get("present", True)) for t in trees])
        x = np.array([float((t.get("crown") or {}).get("centre_row", [t["x_row"]])[0])
                      for t in trees])
        y = np.array([float(((t.get("crown") or {}).get("centre_row") or [0, t["y_row"]])[1])
                      for t in trees])
        hl = np.array([float(((t.get("crown") or {}).get("semi_axes_m") or [0, 0.0])[1])
                       for t in trees])
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"truth.json trees lack row/x_row/y_row/crown ({exc})") from exc
    gaps = true_gaps(row, x, y, present, hl, min_width_m=min_width_m)
    br = truth.get("branches") or []
    if br and len(gaps):
        c = np.array([b["centre_row"] for b in br], np.float64)
        a = np.array([b["semi_axes_m"] for b in br], np.float64)
        inside = ((np.abs(gaps.x_m[:, None] - c[None, :, 0]) <= a[None, :, 0])
                  & (np.abs(gaps.y_m[:, None] - c[None, :, 1]) <= a[None, :, 1])).any(axis=1)
        keep = ~(inside & (gaps.kind == "between"))
        gaps = Gaps(gaps.x_m[keep], gaps.y_m[keep], gaps.width_m[keep], gaps.kind[keep])
    if geo is not None and len(gaps):
        from orchardmap.geo.frames import geodetic2row, row2geodetic

        try:
            o = truth["origin"]
            lat, lon, h = row2geodetic(gaps.x_m, gaps.y_m, 0.0, float(o["lat"]), float(o["lon"]),
                                       float(o["h"]), float(truth["row_angle_deg"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"truth.json lacks origin/row_angle_deg ({exc})") from exc
        x, y, _ = geodetic2row(lat, lon, h, geo.lat0_deg, geo.lon0_deg, geo.h0_m,
                               geo.row_angle_deg)
        gaps = Gaps(np.asarray(x), np.asarray(y), gaps.width_m, gaps.kind)
    return gaps


def gap_columns_empty(
    voxels: dict, voxel_m: float, gaps: Gaps, ground_z_m, min_height_m: float = 0.5
) -> np.ndarray:
    """Whether the voxel column at each gap's centre holds no voxel above the ground band.

    Parameters
    ----------
    voxels : dict
        Columns ``i, j, k`` (row-frame indices).
    voxel_m : float
        Voxel edge, metres.
    gaps : Gaps
        Gap centres.
    ground_z_m : float or array_like, shape (n_gaps,)
        Ground height at each gap (row-frame z, m).
    min_height_m : float
        Voxels whose top face is at most this high above the ground (grass, weeds) are ignored.

    Returns
    -------
    numpy.ndarray of bool, shape (n_gaps,)
    """
    s = float(voxel_m)
    i = np.asarray(voxels["i"], np.int64)
    j = np.asarray(voxels["j"], np.int64)
    k = np.asarray(voxels["k"], np.int64)
    gi = np.floor(gaps.x_m / s).astype(np.int64)
    gj = np.floor(gaps.y_m / s).astype(np.int64)
    ground = np.broadcast_to(np.asarray(ground_z_m, np.float64), gi.shape)
    if gi.size == 0:
        return np.zeros(0, bool)
    # highest voxel top per (i, j) column, looked up by a sorted key
    shift = np.int64(1 << 31)
    key = (i + shift) * (np.int64(1) << 32) + (j + shift)
    order = np.argsort(key, kind="stable")
    ks, top = key[order], (k[order] + 1) * s
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    ukey = ks[starts]
    col_top = np.maximum.reduceat(top, starts) if ks.size else np.zeros(0)
    gkey = (gi + shift) * (np.int64(1) << 32) + (gj + shift)
    pos = np.searchsorted(ukey, gkey)
    found = (pos < ukey.size) & (ukey[np.minimum(pos, max(ukey.size - 1, 0))] == gkey)
    ctop = np.where(found, col_top[np.minimum(pos, max(col_top.size - 1, 0))], -np.inf)
    return ctop <= ground + min_height_m


def _build_seconds(meta: dict) -> float | None:
    """The build's wall time from a map's metadata (shared by every size built in one run)."""
    try:
        return float(meta["build_summary"]["time"]["seconds"])
    except (KeyError, TypeError, ValueError):
        return None


def _own_voxel_seconds(meta: dict, voxel_m: float) -> float | None:
    """Seconds the build spent on this voxel size alone (accumulating its voxels)."""
    try:
        by_size = meta["build_summary"]["time"]["voxels_by_size_s"]
        return float(by_size[f"{voxel_m:.2f}"])
    except (KeyError, TypeError, ValueError):
        return None


def _alone_seconds(meta: dict, voxel_m: float) -> float | None:
    """Build time of this size as if built alone: the run's time less the other sizes' own work."""
    total = _build_seconds(meta)
    try:
        by_size = meta["build_summary"]["time"]["voxels_by_size_s"]
    except (KeyError, TypeError):
        return None
    if total is None or f"{voxel_m:.2f}" not in by_size:
        return None
    return total - sum(float(t) for k, t in by_size.items() if k != f"{voxel_m:.2f}")


def voxel_study(
    maps: list[dict],
    trees,
    ground_z_m: np.ndarray,
    gaps: Gaps | None = None,
) -> list[dict]:
    """One row per voxel size: voxels, file size, build time, height error, gaps seen empty.

    Parameters
    ----------
    maps : list of dict
        Each with ``path`` (the VoxelMap file) and optionally ``build_s`` (seconds; default the
        build time in the map's metadata — one run builds every size, so they share it).
    trees : orchardmap.evaluate.Trees
        The measured trees.
    ground_z_m : numpy.ndarray, shape (n_trees,)
        Local ground under each tree (from the point cloud), row-frame z.
    gaps : Gaps, optional
        The true gaps (from a simulator's truth).

    Returns
    -------
    list of dict
        Keys ``voxel_m, voxels, file_bytes, build_s`` (the whole run, shared by every size built
        in it), ``voxel_s`` (this size's own voxel work), ``build_alone_s`` (the shared work plus
        this size's: the build time of this size alone), ``rays`` (the map holds ray sums;
        their walk is in ``voxel_s``), ``height_rmse_m, height_mape_pct,
        height_bias_m, height_n, gaps_total, gaps_empty, missing_trees_total,
        missing_trees_empty``.
    """
    from scipy.spatial import cKDTree

    from orchardmap.evaluate import (
        height_metrics,
        map_geo,
        read_map_meta,
        read_map_voxels,
        voxel_tree_heights,
    )

    gz = None
    if gaps is not None and len(gaps):
        # ground at each gap from the nearest tree with a ground estimate (the same for every map)
        g_ok = np.isfinite(ground_z_m)
        if g_ok.any():
            kd = cKDTree(np.column_stack([trees.x_m[g_ok], trees.y_m[g_ok]]))
            _, nn = kd.query(np.column_stack([gaps.x_m, gaps.y_m]))
            gz = np.asarray(ground_z_m)[g_ok][nn]
        else:
            gz = np.zeros(len(gaps))
        betw = gaps.kind == "between"
        miss = gaps.kind == "missing"
    rows = []
    for m in maps:
        path = Path(m["path"])
        meta = read_map_meta(path)
        geo = map_geo(meta)
        vox = read_map_voxels(path)
        s = float(geo.voxel_m)
        h = voxel_tree_heights(vox, s, trees, ground_z_m)
        hm = height_metrics(trees.height_m, h["voxel_top_m"])
        row = {
            "voxel_m": s,
            "voxels": int(len(vox["i"])),
            "file_bytes": int(path.stat().st_size),
            "build_s": m.get("build_s", _build_seconds(meta)),
            "voxel_s": _own_voxel_seconds(meta, s),
            # the ray walk is most of a size's own work: a size built without it is cheap
            "rays": bool(meta.get("rays")),
            "build_alone_s": _alone_seconds(meta, s),
            "height_rmse_m": hm["rmse_m"],
            "height_mape_pct": hm["mape_pct"],
            "height_bias_m": hm["bias_m"],
            "height_n": hm["n"],
            "gaps_total": None, "gaps_empty": None,
            "missing_trees_total": None, "missing_trees_empty": None,
        }
        if gz is not None:
            empty = gap_columns_empty(vox, s, gaps, gz)
            row.update(gaps_total=int(betw.sum()), gaps_empty=int((empty & betw).sum()),
                       missing_trees_total=int(miss.sum()),
                       missing_trees_empty=int((empty & miss).sum()))
        rows.append({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                     for k, v in row.items()})
    return rows
