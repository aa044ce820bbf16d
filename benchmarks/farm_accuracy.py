"""Farm-preset figures: every block found, each block's row angle and tree positions against the
simulator's truth, and a build worker's peak memory against the length of drive it builds.

    python benchmarks/farm_accuracy.py --farm out/farm --out out/farm-built
    python benchmarks/farm_accuracy.py --simulate --farm out/farm --out out/farm-built
    python benchmarks/farm_accuracy.py --simulate --seed 1 --farm out/farm1 --out out/farm1-built

``--farm`` is a simulated farm (``orchardmap simulate DIR --preset farm``; ``--simulate``
writes it first). The farm is built into ``--out`` (reused when ``farm.json`` is there) at
0.1 m (the inventory finds trunks best there). Per true block: the found block holding all its
trees, the bearing error (map row angle − true bearing), and the inventory's trees
(``benchmarks/inventory_accuracy.score``: found trunk bases matched one-to-one to the true
bases within 0.5 m). Memory: one drive's part of one block, the first half of its window and
all of it, each in a fresh process (its own ``VmHWM``).
Long (minutes): not part of ``benchmarks/run.py``. Prints JSON lines and a table.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import resource
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _peak_rss_child(q, drive, cfg_json, windows, origin, row_angle):
    from orchardmap.build import run_build
    from orchardmap.config import BuildConfig

    cfg = BuildConfig.model_validate(cfg_json)
    cfg.georef.origin = origin
    cfg.row_angle.row_angle_deg = row_angle
    res = run_build(drive, config=cfg, time_windows_s=windows)
    frames = res.summary["frames"]["used"]
    q.put((_own_peak_rss_mb(), frames))


def _own_peak_rss_mb() -> float:
    """This process's own peak RSS, MiB. Not ``ru_maxrss``: Linux carries that over an
    ``execve`` from the parent, so a spawned child reports the parent's peak when it is larger."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def peak_rss_mb(drive, cfg, windows, origin, row_angle) -> tuple[float, int]:
    """Peak resident memory (MiB) and frames used of one windowed build in a fresh process."""
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_peak_rss_child,
                    args=(q, str(drive), cfg.model_dump(mode="json"), windows, origin,
                          row_angle))
    p.start()
    out = q.get()
    p.join()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--farm", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--simulate", action="store_true")
    ap.add_argument("--seed", type=int, default=0, help="Seed of --simulate (0)")
    ap.add_argument("--workers", type=int, default=1, help="Processes building the parts (1)")
    ap.add_argument("--voxel", type=float, default=0.1)
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--memory-only", action="store_true")
    ap.add_argument("--memory-voxel", type=float, default=0.25,
                    help="Voxel size of the memory runs (the build's default)")
    a = ap.parse_args(argv)
    import shapely
    from inventory_accuracy import score

    from orchardmap.config import load_config
    from orchardmap.export.gis import read_gpkg_layer
    from orchardmap.farm.build import build_farm, voxel_file_name

    if a.simulate:
        from orchardmap.simulate.farm import farm_preset, simulate_farm

        fc = farm_preset("farm")
        fc.seed = a.seed
        simulate_farm(a.farm, fc)
    cfg = load_config(None, {"voxels": {"voxel_m": [a.voxel]}})
    if a.memory_only:
        rows = []
    if not (a.out / "farm.json").is_file():
        build_farm([a.farm], a.out, config=cfg, keep_work=True, workers=a.workers)
    built = json.loads((a.out / "farm.json").read_text())
    truth = json.loads((a.farm / "farm.json").read_text())
    geoms, cols = read_gpkg_layer(a.out / "blocks.gpkg", "blocks")
    rows = []
    for tb in ([] if a.memory_only else truth["blocks"]):
        tdir = a.farm / tb["truth"]
        trees = [t for t in json.loads((tdir / "truth.json").read_text())["trees"]
                 if t["present"]]
        pts = shapely.points([t["lon"] for t in trees], [t["lat"] for t in trees])
        hit = [k for k, g in enumerate(geoms) if shapely.contains(g, pts).all()]
        row = {"block": tb["name"], "crown": tb["crown"], "true_bearing_deg": tb["row_angle_deg"],
               "found": len(hit) == 1}
        if len(hit) == 1:
            k = hit[0]
            name = str(cols["name"][k])
            bearing = float(cols["bearing_deg"][k])
            row.update(found_as=name, bearing_deg=bearing,
                       bearing_error_deg=abs((bearing - tb["row_angle_deg"] + 90) % 180 - 90),
                       drives=str(cols["drives"][k]))
            mp = a.out / name / voxel_file_name(a.voxel)
            s = score(tdir, mp)
            row.update({f"inv_{key}": s[key] for key in
                        ("trees_true", "found", "matched", "precision", "recall",
                         "base_median_m", "base_p90_m", "block_bearing_error_deg")})
        rows.append(row)
        print(json.dumps(row))
    found_blocks = len(built["blocks"])
    print(json.dumps({"true_blocks": len(truth["blocks"]), "found_blocks": found_blocks,
                      "warnings": built["warnings"], "failed": built["failed"]}))
    if not a.no_memory:
        # one drive's part of the first block: the first half of its window, then all of it
        # (the same grid and bearing: only the length of drive differs)
        b0 = built["blocks"][0]
        drive = next(iter(b0["drives"]))
        dpath = next(d["path"] for d in built["drives"] if d["name"] == drive)
        (w0, w1), = [tuple(w) for w in b0["drives"][drive]][:1]
        half = [(w0, (w0 + w1) / 2)]
        full = [(w0, w1)]
        mcfg = load_config(None, {"voxels": {"voxel_m": [a.memory_voxel]}})
        m1, f1 = peak_rss_mb(dpath, mcfg, half, b0["origin"], b0["row_angle_deg"])
        m2, f2 = peak_rss_mb(dpath, mcfg, full, b0["origin"], b0["row_angle_deg"])
        mem = {"drive": drive, "block": b0["name"], "voxel_m": a.memory_voxel,
               "half_s": round((w1 - w0) / 2, 1), "half_frames": f1, "half_peak_mb": round(m1, 1),
               "full_s": round(w1 - w0, 1), "full_frames": f2, "full_peak_mb": round(m2, 1),
               "peak_ratio": round(m2 / m1, 3), "frames_ratio": round(f2 / max(f1, 1), 3)}
        print(json.dumps(mem))
    print("\nblock  crown   bearing err deg  trees matched/true  base median / p90 cm")
    for r in rows:
        if r["found"]:
            print(f"{r['block']:5}  {r['crown']:7} {r['bearing_error_deg']:8.3f}"
                  f"          {r['inv_matched']}/{r['inv_trees_true']}"
                  f"               {100 * r['inv_base_median_m']:.1f} / "
                  f"{100 * r['inv_base_p90_m']:.1f}")
        else:
            print(f"{r['block']:5}  not found")
    return 0 if all(r["found"] for r in rows) else 1


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
