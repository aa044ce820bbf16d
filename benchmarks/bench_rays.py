"""Cost of the rays: the default build (rays) against the same build without rays, same run.

Drive: ``ORCHARDMAP_BENCH_SIM`` (an ``orchardmap simulate`` folder) or the ``small`` preset
simulated into a temporary folder. Each build runs in a fresh subprocess (its peak RSS is its
own), alternating rays on / off twice; the CPU time of ``run_build`` (decode to saved map) is
the best of the two. Speed ratio = CPU without rays / CPU with rays (target ≥ 0.5); the part of
the difference paid once per build (numba and its cached walk) is measured apart. Memory:
peak RSS of the build with rays on the first half of the drive against the whole drive (flat
in drive length = 1; the map itself grows with the area driven, reported beside it).
Run: ``python benchmarks/run.py rays``.
"""

from __future__ import annotations

import json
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
cpu0 = time.process_time()
res = run_build(sys.argv[1], config=cfg, map_paths={0.25: sys.argv[2]})
cpu = time.process_time() - cpu0
ru = resource.getrusage(resource.RUSAGE_SELF)
s = res.summary
print(json.dumps({"cpu_s": cpu, "drive_s": s["time"]["drive_seconds"],
                  "maxrss_kb": ru.ru_maxrss,
                  "acc_bytes": sum(v["accumulator_bytes"] for v in s["voxels"].values()),
                  "rays": s.get("rays", {})}))
"""


# CPU of what a build with rays pays once, whatever the drive's length: importing numba and
# loading the cached compiled walk (numba sets up its typing and target registries and imports
# scipy.linalg on the first call of any compiled function)
_START = r"""
import resource, json
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
import numpy as np
import orchardmap.build
c0 = cpu()
from orchardmap.rays import RaySums
RaySums(0.25).add_timed(np.zeros(1), 0.0, 1.0, np.zeros((2, 3)), np.ones((1, 3)), np.ones(1, bool))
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


def rows() -> list[dict]:
    from bench_build import _drive, cut_pcap  # the same drive as the build bench

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        name, scan = _drive(tmp)
        runs: dict[bool, list[dict]] = {True: [], False: []}
        for rays in (False, True, False, True):
            runs[rays].append(_run(scan, tmp / "map.parquet", rays))
        on = min(runs[True], key=lambda r: r["cpu_s"])
        off = min(runs[False], key=lambda r: r["cpu_s"])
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
