"""Whole build: throughput as a multiple of real time on one core, and peak memory vs drive length.

Drive: ``ORCHARDMAP_BENCH_SIM`` = an existing ``orchardmap simulate`` output folder (use a
``paper``-preset drive: about 6 minutes), else the ``small`` preset is simulated into a
temporary folder (24 s of drive, so the "5-minute" run is the whole, shorter drive).

Each build runs in a fresh subprocess (``run_build`` on the first 1 and 5 minutes of frames,
``--max-frames``), so peak RSS (``ru_maxrss``) is that build's alone. Throughput is drive
seconds over the build's CPU seconds (one core; the machine may be shared, so wall time is
reported beside it). Per-stage shares of the wall time come from the build summary (CPU-time
clocks are too slow on this kind of sandbox to read per frame).
Run: ``python benchmarks/run.py build``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

TARGET_X_REAL_TIME = 30.0
#: RS-16 single return: 288,288 points/s; 30x real time is 8.6 M raw points/s
TARGET_POINTS_PER_S = 30 * 288_288

_CHILD = r"""
import json, resource, sys
from orchardmap.build import run_build
res = run_build(sys.argv[1], max_frames=int(sys.argv[2]))
s = res.summary
print(json.dumps({"time": s["time"], "points_in": s["points"]["in"],
                  "frames": s["frames"]["decoded"],
                  "voxels": {k: v["voxels"] for k, v in s["voxels"].items()},
                  "acc_bytes": sum(v["accumulator_bytes"] for v in s["voxels"].values()),
                  "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def _run(scan: Path, frames: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(scan), str(frames)],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _drive() -> tuple[str, Path, tempfile.TemporaryDirectory | None]:
    env = os.environ.get("ORCHARDMAP_BENCH_SIM")
    if env:
        return Path(env).name, Path(env) / "scan.pcap", None
    from orchardmap.simulate.drive import simulate_drive
    from orchardmap.simulate.presets import preset

    tmp = tempfile.TemporaryDirectory()
    simulate_drive(tmp.name, preset("small"))
    return "small preset", Path(tmp.name) / "scan.pcap", tmp


def rows() -> list[dict]:
    name, scan, tmp = _drive()
    try:
        one = _run(scan, 600)
        five = _run(scan, 3000)
    finally:
        if tmp is not None:
            tmp.cleanup()
    out = []
    for label, r in (("1 min", one), ("5 min", five)):
        t = r["time"]
        drive = t["drive_seconds"]
        cpu = t["cpu_seconds"]
        out.append(
            {
                "figure": f"build x real time, one core (CPU), {label} of {name} "
                f"({drive:.0f} s drive)",
                "value": round(drive / cpu, 2),
                "unit": "x",
                "reference": TARGET_X_REAL_TIME,
                "ratio": round(drive / cpu / TARGET_X_REAL_TIME, 3),
            }
        )
        out.append(
            {
                "figure": f"build raw points/s, one core (CPU), {label}",
                "value": round(r["points_in"] / cpu),
                "unit": "points/s",
                "reference": TARGET_POINTS_PER_S,
                "ratio": round(r["points_in"] / cpu / TARGET_POINTS_PER_S, 3),
            }
        )
        out.append(
            {
                "figure": f"build x real time, wall clock (shared machine), {label}",
                "value": round(drive / t["seconds"], 2),
                "unit": "x",
                "reference": TARGET_X_REAL_TIME,
                "ratio": round(drive / t["seconds"] / TARGET_X_REAL_TIME, 3),
            }
        )
        for stage, sec in t.get("stages_s", {}).items():
            out.append(
                {
                    "figure": f"  {stage} share of wall time, {label}",
                    "value": round(sec / t["seconds"], 3),
                    "unit": "of wall",
                    "reference": "",
                    "ratio": "",
                }
            )
    m1 = one["maxrss_kb"] / 1024
    m5 = five["maxrss_kb"] / 1024
    out.append(
        {
            "figure": "build peak RSS, 1 min",
            "value": round(m1, 1),
            "unit": "MB",
            "reference": "",
            "ratio": "",
        }
    )
    out.append(
        {
            "figure": "build peak RSS, 5 min vs 1 min (flat = 1)",
            "value": round(m5, 1),
            "unit": "MB",
            "reference": round(m1, 1),
            "ratio": round(m5 / m1, 3),
        }
    )
    # what may grow: the map itself (occupied voxels of the area driven), not the points
    g_rss = m5 - m1
    g_acc = (five["acc_bytes"] - one["acc_bytes"]) / 2**20
    out.append(
        {
            "figure": "  RSS growth 1 -> 5 min vs voxel map growth (area driven)",
            "value": round(g_rss, 1),
            "unit": "MB",
            "reference": round(g_acc, 1),
            "ratio": round(g_rss / g_acc, 2) if g_acc > 0 else "",
        }
    )
    out.append(
        {
            "figure": "  voxels 1 min / 5 min",
            "value": str(one["voxels"]),
            "unit": "",
            "reference": str(five["voxels"]),
            "ratio": "",
        }
    )
    return out
