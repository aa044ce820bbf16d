"""Tree-height accuracy on every training system: simulate → build (0.25 m, with the cloud) →
evaluate, per shape and seed; the paper's and the improved method against the field sheet
(what ``orchardmap evaluate`` prints) and against the simulator's true heights.

    python benchmarks/shapes_accuracy.py --seeds 7 8 --out out/shapes          # all shapes
    python benchmarks/shapes_accuracy.py --shapes vase v-trellis --seeds 7 8 --rows 2 --length-m 18

A drive's simulation and build are kept in OUT/<shape>-<seed>/ and reused when present (delete
the folder to redo it). Long (a few minutes per drive): not part of ``benchmarks/run.py``.

``--fast``: no pcap, build or field sheet: two short rows of each shape driven on both sides,
cast with the true poses (``orchardmap.simulate.shapes.true_cloud``), true trunk positions,
heights against the truth (seconds per seed; the method alone, without the build's errors).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def run_one(out: Path, shape: str, seed: int, workers: int = 1, rows: int | None = None,
            length_m: float | None = None) -> dict:
    """Simulate (if needed), build (if needed) and evaluate one drive; per-tree arrays."""
    from orchardmap.build import run_build
    from orchardmap.config import load_config
    from orchardmap.evaluate import evaluate
    from orchardmap.simulate import load_truth, preset, simulate_drive

    sim = out / "sim"
    if not (sim / "truth.json").is_file():
        simulate_drive(sim, preset(shape, seed=seed, rows=rows, length_m=length_m),
                       workers=workers)
    mp, cloud = out / "map_0.25.parquet", out / "cloud.laz"
    if not (mp.is_file() and cloud.is_file()):
        run_build(sim / "scan.pcap", config=load_config(None, {"voxels": {"voxel_m": [0.25]}}),
                  map_paths={0.25: mp}, points_path=cloud)
    ev = evaluate(mp, sim / "trees.csv", cloud)
    truth = load_truth(sim)
    true_h = {str(t["tree_id"]): t["height_m"] for t in truth["trees"] if t["present"]}
    true_m = np.array([true_h[i] for i in ev.trees.tree_id])
    return {"sheet_m": ev.trees.height_m, "true_m": true_m,
            "paper_m": ev.per_tree["paper_m"], "improved_m": ev.per_tree["improved_m"]}


def fast_config(shape: str, seed: int):
    """Two short rows of ``shape`` (3 or 5 trees), driven on both sides (3 alleys)."""
    from orchardmap.simulate import preset
    from orchardmap.simulate.presets import apply_crown

    cfg = apply_crown(preset("small"), shape)
    cfg.seed = seed
    cfg.orchard.rows = 2
    cfg.orchard.trees_per_row = 3 if cfg.orchard.plant_spacing_m > 3 else 5
    cfg.vehicle.alleys = (-1, 0, 1)
    cfg.vehicle.headland_m = 1.5
    cfg.vehicle.speed_m_s = 1.5
    return cfg


def run_fast(shape: str, seed: int) -> dict:
    """Both methods on ``true_cloud`` of :func:`fast_config` (true trunks; vs the truth)."""
    from orchardmap.evaluate import Trees, tree_heights
    from orchardmap.simulate.orchard import LABEL_GROUND
    from orchardmap.simulate.shapes import true_cloud

    scene, xyz, lab = true_cloud(fast_config(shape, seed))
    o = scene.orchard
    m = o.present
    trees = Trees(tree_id=np.arange(m.sum()).astype(str), row=o.row[m].astype(str),
                  height_m=o.height_m[m], x_m=o.base_x[m], y_m=o.base_y[m], e_m=o.base_x[m],
                  n_m=o.base_y[m])
    res = tree_heights(trees, xyz[:, 0], xyz[:, 1], xyz[:, 2], lab == LABEL_GROUND)
    return {"sheet_m": o.height_m[m], "true_m": o.height_m[m], "paper_m": res["paper_m"],
            "improved_m": res["improved_m"]}


def rmse(a, b) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    return float(np.sqrt(np.mean((a[ok] - b[ok]) ** 2))) if ok.any() else math.nan


def main(argv=None) -> int:
    from orchardmap.simulate.presets import CROWNS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", nargs="*", default=list(CROWNS))
    ap.add_argument("--seeds", nargs="*", type=int, default=[7, 8])
    ap.add_argument("--out", type=Path, default=Path("out/shapes"))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--rows", type=int, default=None, help="rows (default: the preset's)")
    ap.add_argument("--length-m", type=float, default=None, help="row length (default 24 m)")
    ap.add_argument("--fast", action="store_true", help="true-pose clouds, no build")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    for shape in args.shapes:
        cols = {k: [] for k in ("sheet_m", "true_m", "paper_m", "improved_m")}
        for seed in args.seeds:
            r = run_fast(shape, seed) if args.fast else run_one(
                args.out / f"{shape}-{seed}", shape, seed, args.workers, args.rows, args.length_m)
            for k in cols:
                cols[k].append(r[k])
        c = {k: np.concatenate(v) for k, v in cols.items()}
        rows.append({
            "shape": shape, "seeds": args.seeds, "trees": int(c["true_m"].size),
            "paper_rmse_m": rmse(c["paper_m"], c["sheet_m"]),
            "improved_rmse_m": rmse(c["improved_m"], c["sheet_m"]),
            "improved_rmse_vs_truth_m": rmse(c["improved_m"], c["true_m"]),
            "improved_bias_m": float(np.nanmean(c["improved_m"] - c["true_m"])),
            "improved_max_abs_err_m": float(np.nanmax(np.abs(c["improved_m"] - c["true_m"]))),
            "improved_missing": int(np.count_nonzero(~np.isfinite(c["improved_m"]))),
        })
        if not args.json:
            r = rows[-1]
            print(f"{shape:10s} trees {r['trees']:4d}  paper {r['paper_rmse_m']:.3f}  improved "
                  f"{r['improved_rmse_m']:.3f} (truth {r['improved_rmse_vs_truth_m']:.3f}, bias "
                  f"{r['improved_bias_m']:+.3f}, max {r['improved_max_abs_err_m']:.3f}, "
                  f"missing {r['improved_missing']})", flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
