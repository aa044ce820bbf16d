"""Inventory and guidance accuracy on simulated drives: trees found (precision/recall), base
position, height from the map alone, missing trees, row bearing, alley centre lines — each
against the simulator's truth (truth.json), per drive.

    python benchmarks/inventory_accuracy.py --drive sims/paper-s1 --drive sims/s2:maps/s2.parquet
    python benchmarks/inventory_accuracy.py --shapes pear hedgerow vineyard --seeds 3 --out out/inv
    python benchmarks/inventory_accuracy.py --shapes vase citrus --seeds 0 --rows 4 --length-m 40

The shape presets drive 3 rows of 24 m; a bearing from rows that short is limited by the trunk
bases themselves (~3 cm per trunk over 16-24 m with 5-8 trees per row is ~0.05-0.1 deg), while
real blocks run 100 m and more: ``--rows 4 --length-m 40`` gives each shape rows of a more
realistic length (about 4x the simulation and build cost of the preset).

A ``--drive`` folder holds a simulated drive (scan.pcap, truth.json) and its 0.1 m map
(``map.parquet`` beside it, else built there). ``--shapes`` simulates and builds into
OUT/<shape>-<seed>/ (reused when present). Long (minutes per drive): not part of
``benchmarks/run.py``. Prints one JSON line per drive and a table.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

MATCH_RADIUS_M = 0.5


def _ensure_map(sim: Path, mp: Path) -> Path:
    from orchardmap.build import run_build
    from orchardmap.config import load_config

    if not mp.is_file():
        run_build(sim / "scan.pcap", config=load_config(None, {"voxels": {"voxel_m": [0.1]}}),
                  map_paths={0.1: mp})
    return mp


def _fold_deg(a: float) -> float:
    """|a| folded to a line's direction: [0, 90] degrees."""
    return abs(((a + 90.0) % 180.0) - 90.0)


def true_rows(x, y, row) -> dict:
    """The planted rows' lines from the true trunk bases ``x, y`` (metres, a row frame: y
    roughly along the rows) and their row numbers: the shared direction (``angle``, radians
    from +y towards +x; plain total least squares of all rows, an offset per row), each row's
    offset across that direction (``offset``, sorted across), each row's own TLS direction
    (``row_angle``) and the alley centres half-way between neighbouring rows and half the median
    row spacing outside the outer ones (``alleys``)."""
    from orchardmap.inventory import common_direction

    ids = np.unique(row)
    rows = [(x[row == r], y[row == r]) for r in ids]
    ang, _ = common_direction(rows, iterations=1)
    off = np.array([float(np.mean(u * math.cos(ang) - v * math.sin(ang))) for u, v in rows])
    own = np.array([common_direction([rw], iterations=1)[0] for rw in rows])
    order = np.argsort(off)
    off, own = off[order], own[order]
    sp = float(np.median(np.diff(off))) if off.size >= 2 else math.nan
    alleys = np.r_[off[0] - sp / 2, (off[1:] + off[:-1]) / 2, off[-1] + sp / 2]
    return {"angle": ang, "offset": off, "row_angle": own, "alleys": alleys}


def score(sim: Path, mp: Path) -> dict:
    """Every inventory/guidance figure of one drive against its truth."""
    from orchardmap.geo.frames import enu2row
    from orchardmap.guidance import plan_guidance
    from orchardmap.inventory import find_inventory, match_trees
    from orchardmap.voxels import VoxelMap

    truth = json.loads((sim / "truth.json").read_text())
    vmap = VoxelMap.load(mp)
    inv = find_inventory(vmap)
    t = inv.trees
    trees = truth["trees"]
    lat = np.array([x["lat"] for x in trees])
    lon = np.array([x["lon"] for x in trees])
    h = np.array([x["h"] for x in trees])
    present = np.array([x["present"] for x in trees])
    true_h = np.array([x["height_m"] if x["height_m"] is not None else math.nan for x in trees],
                      np.float64)
    tx, ty, _ = vmap.geodetic2row(lat, lon, h)
    found = ~t["missing"]
    m = match_trees(np.column_stack([tx[present], ty[present]]),
                    np.column_stack([t["x"][found], t["y"][found]]), MATCH_RADIUS_M)
    ok = m >= 0
    tp = int(ok.sum())
    off = np.hypot(tx[present][ok] - t["x"][found][m[ok]], ty[present][ok] - t["y"][found][m[ok]])
    dh = t["height_m"][found][m[ok]] - true_h[present][ok]
    dh = dh[np.isfinite(dh)]
    mm = match_trees(np.column_stack([tx[~present], ty[~present]]),
                     np.column_stack([t["x"][t["missing"]], t["y"][t["missing"]]]),
                     MATCH_RADIUS_M)
    # Rows and alleys against the planted trunks: the simulator jitters every trunk about its
    # design position (planting_sigma_m, both coordinates), so the rows it planted run along the
    # lines of their trunks, not along the design bearing (on 3 rows of 16 m with 4 cm the two
    # differ by ~0.07 deg RMS, more than the 0.05 deg target). The true lines are the same fit
    # the inventory makes of the trunks it finds (one shared direction, an offset per row),
    # without trimming; the design bearing's error is reported beside it.
    theta = float(truth["row_angle_deg"])
    orch = truth["orchard"]
    map_angle = float(vmap.row_angle_deg)
    tr = true_rows(tx[present], ty[present], np.array([x["row"] for x in trees])[present])
    true_bearing = map_angle + math.degrees(tr["angle"])
    bearings = [r["block_bearing_deg"] for r in inv.rows]
    g = plan_guidance(inv)
    ca, sa = math.cos(tr["angle"]), math.sin(tr["angle"])
    row_err = []
    for r in inv.rows:
        ex, ey, _ = enu2row(np.array(r["end_e"]), np.array(r["end_n"]), np.zeros(2), map_angle)
        q = float(np.mean(ex * ca - ey * sa))
        k = int(np.argmin(np.abs(tr["offset"] - q)))
        row_err.append(_fold_deg(r["bearing_deg"] - (map_angle + math.degrees(tr["row_angle"][k]))))
    dev = []
    for a in g.alleys:
        s = np.linspace(0, 1, 21)
        en = np.array(a.a_en)[None, :] * (1 - s[:, None]) + np.array(a.b_en)[None, :] * s[:, None]
        x, y, _ = enu2row(en[:, 0], en[:, 1], np.zeros(s.size), map_angle)
        q = x * ca - y * sa
        c = tr["alleys"][np.argmin(np.abs(tr["alleys"] - q.mean()))]
        dev.append(q - c)
    dev = np.concatenate(dev) if dev else np.zeros(0)
    return {
        "drive": str(sim), "training": truth.get("training", "spindle"),
        "preset": truth.get("preset"), "seed": truth.get("seed"),
        "trees_true": int(present.sum()), "found": int(found.sum()), "matched": tp,
        "precision": tp / max(int(found.sum()), 1), "recall": tp / max(int(present.sum()), 1),
        "base_median_m": float(np.median(off)) if off.size else math.nan,
        "base_p90_m": float(np.percentile(off, 90)) if off.size else math.nan,
        "height_rmse_m": float(np.sqrt(np.mean(dh ** 2))) if dh.size else math.nan,
        "height_bias_m": float(np.mean(dh)) if dh.size else math.nan,
        "missing_true": int((~present).sum()), "missing_found": int(t["missing"].sum()),
        "missing_matched": int((mm >= 0).sum()),
        "rows_true": int(orch["rows"]), "rows_found": len(inv.rows),
        "block_bearing_error_deg": (_fold_deg(float(np.mean(bearings)) - true_bearing)
                                    if bearings else math.nan),
        "block_bearing_error_design_deg": (_fold_deg(float(np.mean(bearings)) - theta)
                                           if bearings else math.nan),
        "planted_vs_design_deg": _fold_deg(true_bearing - theta),
        "row_bearing_error_max_deg": float(max(row_err)) if row_err else math.nan,
        "alleys": len(g.alleys),
        "alley_rms_m": float(np.sqrt(np.mean(dev ** 2))) if dev.size else math.nan,
        "ground_source": inv.ground_source,
    }


def guidance_figure(sim: Path, mp: Path, path: Path) -> Path:
    """The alley-line figure: trees found, fitted rows, alley centre lines, headlands, block
    boundary and the serpentine drive plan (ENU at the map origin), with each alley's
    deviation from the true centre line in centimetres."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from orchardmap.guidance import plan_guidance
    from orchardmap.inventory import find_inventory
    from orchardmap.voxels import VoxelMap

    inv = find_inventory(VoxelMap.load(mp))
    g = plan_guidance(inv)
    r = score(sim, mp)
    fig, ax = plt.subplots(figsize=(8, 9))
    for b in g.boundaries:
        ax.plot(*b["ring_en"].T, color="k", lw=1, label="block boundary")
    for h in g.headlands:
        ax.fill(*h["ring_en"].T, color="0.85", zorder=0)
    ax.plot(*g.plan_en.T, color="tab:orange", lw=0.8, ls="--", label="drive plan")
    for a in g.alleys:
        ax.plot([a.a_en[0], a.b_en[0]], [a.a_en[1], a.b_en[1]], color="tab:blue", lw=2)
    for row in inv.rows:
        ax.plot(row["end_e"], row["end_n"], color="tab:green", lw=0.8)
    t = inv.trees
    f = ~t["missing"]
    ax.scatter(t["e"][f], t["n"][f], s=8, c="tab:green", label="trees found")
    ax.scatter(t["e"][~f], t["n"][~f], s=30, marker="x", c="tab:red", label="missing")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{r['preset']} seed {r['seed']}: {len(g.alleys)} alley lines, "
                 f"{r['alley_rms_m'] * 100:.1f} cm RMS from the true centres", fontsize=10)
    handles, labels = ax.get_legend_handles_labels()
    keep = dict(zip(labels, handles, strict=True))
    ax.legend(keep.values(), keep.keys(), loc="lower right", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drive", action="append", default=[],
                    help="simulated drive folder (map.parquet beside it, built if absent), or "
                    "DRIVE:MAP for a map elsewhere")
    ap.add_argument("--shapes", nargs="*", default=[])
    ap.add_argument("--seeds", nargs="*", type=int, default=[0])
    ap.add_argument("--out", type=Path, default=Path("out/inventory"))
    ap.add_argument("--figure", type=Path, help="draw the alley-line figure of the first drive")
    ap.add_argument("--rows", type=int, default=None, help="rows per shape drive (preset's)")
    ap.add_argument("--length-m", type=float, default=None,
                    help="row length of the shape drives, metres (the preset's 24 m)")
    args = ap.parse_args(argv)
    jobs = []
    for d in args.drive:
        sim, _, mp = d.partition(":")
        jobs.append((Path(sim), Path(mp) if mp else Path(sim) / "map.parquet"))
    for shape in args.shapes:
        for seed in args.seeds:
            from orchardmap.simulate import preset, simulate_drive

            size = "" if args.rows is None and args.length_m is None else \
                f"-r{args.rows or 'p'}-l{args.length_m or 'p'}"
            d = args.out / f"{shape}-{seed}{size}"
            if not (d / "truth.json").is_file():
                simulate_drive(d, preset(shape, seed=seed, rows=args.rows,
                                         length_m=args.length_m))
            jobs.append((d, d / "map.parquet"))
    rows = []
    for sim, mp in jobs:
        r = score(sim, _ensure_map(sim, mp))
        print(json.dumps(r))
        rows.append(r)
    if args.figure is not None and jobs:
        print("figure:", guidance_figure(jobs[0][0], jobs[0][1], args.figure))
    cols = ["preset", "training", "seed", "trees_true", "precision", "recall", "base_median_m",
            "height_rmse_m", "missing_true", "missing_matched", "missing_found",
            "block_bearing_error_deg", "block_bearing_error_design_deg", "planted_vs_design_deg",
            "row_bearing_error_max_deg", "alley_rms_m"]
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(f"{r[c]:.4f}" if isinstance(r[c], float) else str(r[c]) for c in cols))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
