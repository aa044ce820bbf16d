"""Across-row residuals of the trunk bases that set each block's bearing, against the
simulator's true trunks: the bases handed to the block's last ``common_direction`` (the
fit through every tree the block reports, ``_refit_to_reported``), each matched to its
nearest true trunk, in the frame of that fit. Median, RMS and largest absolute residual
(cm), and the block's bearing error, per drive.

    python benchmarks/inventory_bases.py SIMDIR:MAP.parquet [SIMDIR:MAP.parquet ...]
    python benchmarks/inventory_bases.py --without-columns SIMDIR:MAP.parquet   # thin trunks
        at the trunk band's peak and centroid, as before the solid columns

Long (a map and an inventory per drive): not part of ``benchmarks/run.py``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def residuals(sim: Path, mp: Path, columns: bool = True) -> dict:
    """The bases' across-row residuals (metres, (n,)) and the block bearing error (degrees)
    of one drive's first block."""
    import orchardmap.inventory as inv
    from orchardmap.geo.frames import row2enu
    from orchardmap.voxels import VoxelMap

    rec: dict = {}
    saved = (inv.common_direction, inv._analyse_block, inv._column_centres,
             inv._refit_to_reported)

    def direction(rows, *a, **k):
        rec["rows"] = [(np.array(u), np.array(v)) for u, v in rows]
        return saved[0](rows, *a, **k)

    def refit(block, reported, bearing_deg):
        # the last fit runs in the block's refined frame, not the one it was analysed in
        rec["frame"] = bearing_deg
        return saved[3](block, reported, bearing_deg)

    def block(b, bearing, *a, **k):
        rec["frame"] = bearing
        out = saved[1](b, bearing, *a, **k)
        if out is not None:
            rec["last"] = (rec["frame"], rec["rows"], out[0].bearing_deg)
        return out

    inv.common_direction, inv._analyse_block = direction, block
    inv._refit_to_reported = refit
    if not columns:
        # every find kept where it was found (no move; no column looked for, so none taken
        # for a bare weed)
        inv._column_centres = lambda tu, tv, *a, **k: inv.ColumnCentres(
            np.array(tu, np.float64), np.array(tv, np.float64), np.zeros(len(tv), bool),
            np.zeros(len(tv), bool), False, np.zeros(len(tv), bool))
    try:
        vmap = VoxelMap.load(mp)
        inv.find_inventory(vmap)
    finally:
        (inv.common_direction, inv._analyse_block, inv._column_centres,
         inv._refit_to_reported) = saved
    truth = json.loads((sim / "truth.json").read_text())
    trees = [t for t in truth["trees"] if t["present"]]
    tx, ty, _ = vmap.geodetic2row(np.array([t["lat"] for t in trees]),
                                  np.array([t["lon"] for t in trees]),
                                  np.array([t["h"] for t in trees]))
    te, tn, _ = row2enu(tx, ty, np.zeros(tx.size), vmap.row_angle_deg)
    bearing, rows, found_deg = rec["last"]
    tu, tv = inv._rotate(np.asarray(te), np.asarray(tn), bearing)
    rid = np.array([t["row"] for t in trees])
    true_rows = [(tu[rid == r], tv[rid == r]) for r in np.unique(rid)]
    ang, _ = saved[0](true_rows, iterations=1)
    du = []
    for u, v in rows:
        d = np.hypot(u[:, None] - tu[None, :], v[:, None] - tv[None, :])
        du.append(u - tu[d.argmin(axis=1)])
    true_deg = bearing + math.degrees(ang)
    return {"du_m": np.concatenate(du) if du else np.zeros(0),
            "bearing_error_deg": abs(((found_deg - true_deg) + 90.0) % 180.0 - 90.0)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drives", nargs="+", help="SIMDIR:MAP.parquet")
    ap.add_argument("--without-columns", action="store_true")
    args = ap.parse_args(argv)
    print("drive | median cm | RMS cm | largest cm | bearing error deg")
    for spec in args.drives:
        sim, _, mp = spec.partition(":")
        r = residuals(Path(sim), Path(mp or Path(sim) / "map.parquet"),
                      columns=not args.without_columns)
        a = np.abs(r["du_m"]) * 100
        print(f"{Path(sim).name} | {np.median(a):.2f} | {np.sqrt(np.mean(a ** 2)):.2f} | "
              f"{a.max():.1f} | {r['bearing_error_deg']:.4f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
