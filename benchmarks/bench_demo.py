"""The one-command demo as a user runs it (``orchardmap demo --json`` in a fresh process:
simulate the ``demo`` drive → build 0.1/0.25/0.5 m → evaluate → report) against the 60 s the
issue allows on a 2-core machine, with each step's wall and CPU time, the CPU time of the
command and its simulator workers, how loaded the machine was (load average against its
CPUs), and the demo's figures against the thresholds. Run: ``python benchmarks/run.py demo``
(``ORCHARDMAP_BENCH_DEMO_PRESET=small`` for the quick drive).
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEMO_BUDGET_S = 60.0


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def rows() -> list[dict]:
    exe = shutil.which("orchardmap", path=str(Path(sys.executable).parent)) or "orchardmap"
    ncpu = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        load0 = os.getloadavg()[0]
        k0, t0 = _children_cpu_s(), time.perf_counter()
        preset = os.environ.get("ORCHARDMAP_BENCH_DEMO_PRESET", "demo")
        run = subprocess.run([exe, "demo", str(Path(tmp) / "demo"), "--json", "--preset", preset],
                             check=True, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        cpu, kids = 0.0, _children_cpu_s() - k0  # the command and, joined by it, its workers
        load1 = os.getloadavg()[0]
        s = json.loads(run.stdout)
        tm = s["timing_s"]
    out = [
        {"figure": f"demo wall time ({preset} preset)", "value": round(wall, 2), "unit": "s",
         "reference": f"budget {DEMO_BUDGET_S:g} s", "ratio": round(wall / DEMO_BUDGET_S, 3)},
        {"figure": "demo CPU time (the command + its simulator workers)",
         "value": round(cpu + kids, 2), "unit": "s",
         "reference": f"{ncpu} CPUs x demo wall time", "ratio": round((cpu + kids) / wall / ncpu,
                                                                       3)},
        {"figure": "machine load average (1 min) at start / end of the demo",
         "value": f"{load0:.1f} / {load1:.1f}", "unit": "", "reference": f"{ncpu} CPUs",
         "ratio": round(max(load0, load1) / ncpu, 2)},
    ]
    cpu_steps = s.get("timing_cpu_s") or {}
    for step in ("simulate", "build", "evaluate_and_report", "prescribe"):
        out.append({"figure": f"demo step: {step}", "value": tm.get(step), "unit": "s",
                    "reference": "demo wall time",
                    "ratio": round(tm.get(step, 0.0) / wall, 3)})
        if step in cpu_steps:
            # CPU time holds on a loaded machine, where the wall time is what else runs
            out.append({"figure": f"demo step CPU (user + system): {step}",
                        "value": cpu_steps[step], "unit": "s",
                        "reference": "the demo's CPU time",
                        "ratio": round(cpu_steps[step] / max(cpu_steps.get("total", 0.0), 1e-9),
                                       3)})
    # what runs beside what: the build's threads, the second process of the evaluation step
    threads = ((s.get("build") or {}).get("time") or {}).get("thread_cpu_seconds") or {}
    for name, v in threads.items():
        out.append({"figure": f"demo build CPU on thread: {name}", "value": v, "unit": "s",
                    "reference": "the build step's CPU",
                    "ratio": round(v / max(cpu_steps.get("build", 0.0), 1e-9), 3)})
    for step, v in (s.get("timing_side_cpu_s") or {}).items():
        out.append({"figure": f"demo step CPU in the second process: {step}", "value": v,
                    "unit": "s", "reference": "the step's CPU",
                    "ratio": round(v / max(cpu_steps.get(step, 0.0), 1e-9), 3)})
    feed = s.get("timing_point_feed") or {}
    if feed:
        # the height accumulator took the build's points in memory on a thread beside it
        out.append({"figure": "demo height accumulator's thread CPU (beside the build)",
                    "value": feed["thread_cpu_s"], "unit": "s",
                    "reference": "the build step's CPU",
                    "ratio": round(feed["thread_cpu_s"] / max(cpu_steps.get("build", 0.0),
                                                              1e-9), 3)})
        out.append({"figure": "demo wait for the height accumulator after the build",
                    "value": feed["wait_after_build_s"], "unit": "s",
                    "reference": "demo wall time",
                    "ratio": round(feed["wait_after_build_s"] / wall, 3)})
    out.append({"figure": "demo improved height RMSE", "value": round(s["improved"]["rmse_m"], 4),
                "unit": "m", "reference": "paper's method, same trees",
                "ratio": round(s["improved"]["rmse_m"] / s["paper"]["rmse_m"], 3)})
    ra = s["row_angle"]
    out.append({"figure": "demo row-angle error against the field sheet",
                "value": round(ra["abs_error_deg"], 4), "unit": "deg",
                "reference": f"the sheet's SE of the mean {ra['sem_deg']:.4f} deg "
                             f"(per-row SD {ra['sd_deg']:.4f}, {ra['rows']} rows)",
                "ratio": round(ra["abs_error_deg"] / ra["sem_deg"], 3)})
    truth = (s.get("build") or {}).get("truth") or {}
    if truth.get("row_angle_error_deg") is not None:
        out.append({"figure": "demo row-angle error against the simulated truth",
                    "value": round(abs(truth["row_angle_error_deg"]), 4), "unit": "deg",
                    "reference": "threshold 0.1 deg",
                    "ratio": round(abs(truth["row_angle_error_deg"]) / 0.1, 3)})
    return out
