"""Cost of the rays: the default build (rays) against the same build without rays, same run.

Drive: ``ORCHARDMAP_BENCH_RAYS_SIM`` (an ``orchardmap simulate`` folder), else the ``small``
preset with 12 trees per row (a 46 s drive: on the preset's 22 s, numba's once-per-process
start-up was a quarter of what the rays cost) simulated into a temporary folder. Each build is
``run_build`` with its defaults (the ray walk on a thread of its own, as ``orchardmap build``
builds a chunk) in a fresh subprocess (its peak RSS is its own), alternating rays off / on
twice; each figure is the best of the two. Speed ratio = CPU without rays / CPU with rays
(target ≥ 0.5: CPU seconds are what a machine whose cores all build chunks pays, and they
mean something on a loaded machine); the wall-clock ratio of the same builds is given beside
it (there the walk may get a second core), as is the part of the difference paid once per
build (numba and its cached walk). Memory: peak RSS of the build with rays on the first half of
the drive against the whole drive (flat in drive length = 1; the map itself grows with the
area driven, reported beside it).
Run: ``python benchmarks/run.py rays``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

TARGET_SPEED_RATIO = 0.5

_CHILD = r"""
import json, resource, sys, time
from orchardmap.build import run_build
from orchardmap.config import BuildConfig, merge_overrides
cfg = merge_overrides(BuildConfig(), {"voxels": {"rays": sys.argv[3] == "1"}})
cpu0, wall0 = time.process_time(), time.perf_counter()
res = run_build(sys.argv[1], config=cfg, map_paths={0.25: sys.argv[2]})
cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
ru = resource.getrusage(resource.RUSAGE_SELF)
s = res.summary
print(json.dumps({"cpu_s": cpu, "wall_s": wall, "drive_s": s["time"]["drive_seconds"],
                  "maxrss_kb": ru.ru_maxrss,
                  "acc_bytes": sum(v["accumulator_bytes"] for v in s["voxels"].values()),
                  "rays": s.get("rays", {})}))
"""


# CPU of what a build with rays pays once, whatever the drive's length: importing numba and
# loading the cached compiled walk (numba sets up its typing and target registries on the first
# call of any compiled function)
_START = r"""
import resource, json
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
import numpy as np
import orchardmap.build
c0 = cpu()
from orchardmap.rays import warm_up
warm_up()
print(json.dumps({"cpu_s": cpu() - c0}))
"""


def _start_cpu_s() -> float:
    out = subprocess.run([sys.executable, "-c", _START], check=True, capture_output=True,
                         text=True)
    return float(json.loads(out.stdout.strip().splitlines()[-1])["cpu_s"])


def _run(scan: Path, out_map: Path, rays: bool) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, str(scan), str(out_map),
                          "1" if rays else "0"], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


TREES_PER_ROW = 12


def _drive(tmp: Path) -> tuple[str, Path]:
    env = os.environ.get("ORCHARDMAP_BENCH_RAYS_SIM")
    if env:
        return Path(env).name, Path(env) / "scan.pcap"
    from orchardmap.simulate.drive import simulate_drive
    from orchardmap.simulate.presets import preset

    cfg = preset("small")
    cfg.orchard.trees_per_row = TREES_PER_ROW
    simulate_drive(tmp / "sim", cfg)
    return f"small preset, {TREES_PER_ROW} trees per row", tmp / "sim" / "scan.pcap"


def rows() -> list[dict]:
    from bench_build import cut_pcap

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        name, scan = _drive(tmp)
        runs: dict[bool, list[dict]] = {True: [], False: []}
        for rays in (False, True, False, True):
            runs[rays].append(_run(scan, tmp / "map.parquet", rays))
        on = min(runs[True], key=lambda r: r["cpu_s"])
        off = min(runs[False], key=lambda r: r["cpu_s"])
        wall_on = min(r["wall_s"] for r in runs[True])
        wall_off = min(r["wall_s"] for r in runs[False])
        drive_s = on["drive_s"]
        half = tmp / "half.pcap"
        cut_pcap(scan, half, drive_s / 2)
        h = _run(half, tmp / "half.parquet", True)
    start_s = min(_start_cpu_s() for _ in range(2))
    ratio = off["cpu_s"] / on["cpu_s"]
    steps = on["rays"].get("by_voxel_size", {}).get("0.25", {}).get("voxel_steps", 0)
    return [
        {
            "figure": f"build speed with rays / without, one core (CPU), {name} "
                      f"({drive_s:.0f} s drive)",
            "value": round(ratio, 3),
            "unit": "x",
            "reference": TARGET_SPEED_RATIO,
            "ratio": round(ratio / TARGET_SPEED_RATIO, 3),
        },
        {
            "figure": "  the same builds' speed ratio in wall-clock time (shared machine)",
            "value": round(wall_off / wall_on, 3),
            "unit": "x",
            "reference": f"{wall_on:.2f} s with rays, {wall_off:.2f} s without",
            "ratio": "",
        },
        {
            "figure": "  build CPU with rays / without",
            "value": round(on["cpu_s"], 2),
            "unit": "s",
            "reference": round(off["cpu_s"], 2),
            "ratio": round(on["cpu_s"] / off["cpu_s"], 3),
        },
        {
            "figure": "  ray-walk voxel steps per CPU second added",
            "value": round(steps / max(on["cpu_s"] - off["cpu_s"], 1e-9)),
            "unit": "steps/s",
            "reference": "",
            "ratio": "",
        },
        {
            "figure": "  of which once per build: import numba, load the cached walk (CPU)",
            "value": round(start_s, 2),
            "unit": "s",
            "reference": round(on["cpu_s"] - off["cpu_s"], 2),
            "ratio": round(start_s / max(on["cpu_s"] - off["cpu_s"], 1e-9), 3),
        },
        {
            "figure": "build peak RSS with rays, whole drive vs first half (flat = 1)",
            "value": round(on["maxrss_kb"] / 1024, 1),
            "unit": "MB",
            "reference": round(h["maxrss_kb"] / 1024, 1),
            "ratio": round(on["maxrss_kb"] / h["maxrss_kb"], 3),
        },
        {
            "figure": "  map accumulators (grow with the area driven), whole vs half",
            "value": round(on["acc_bytes"] / 2**20, 2),
            "unit": "MB",
            "reference": round(h["acc_bytes"] / 2**20, 2),
            "ratio": round(on["acc_bytes"] / max(h["acc_bytes"], 1), 3),
        },
        {
            "figure": "  build peak RSS without rays (numba/LLVM and the ray window apart)",
            "value": round(off["maxrss_kb"] / 1024, 1),
            "unit": "MB",
            "reference": "",
            "ratio": "",
        },
    ]
