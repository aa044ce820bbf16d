"""The one-command demo (simulate small → build 0.1/0.25/0.5 m → evaluate → report) against the
60 s the issue allows on this 2-core machine, with each step's wall and CPU time, and the
evaluation's point throughput against the build's (both stream the same drive).
Run: ``python benchmarks/run.py demo``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

DEMO_BUDGET_S = 60.0


def rows() -> list[dict]:
    from orchardmap.demo import run_demo

    with tempfile.TemporaryDirectory() as tmp:
        c0, t0 = time.process_time(), time.perf_counter()
        res = run_demo(Path(tmp) / "demo")
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        s = res["summary"]
        tm = s["timing_s"]
    out = [
        {"figure": "demo wall time (small preset)", "value": round(wall, 2), "unit": "s",
         "reference": f"budget {DEMO_BUDGET_S:g} s", "ratio": round(wall / DEMO_BUDGET_S, 3)},
        {"figure": "demo CPU time (this process)", "value": round(cpu, 2), "unit": "s",
         "reference": "demo wall time", "ratio": round(cpu / wall, 3)},
    ]
    for step in ("simulate", "build", "evaluate_and_report"):
        out.append({"figure": f"demo step: {step}", "value": tm.get(step), "unit": "s",
                    "reference": "demo wall time",
                    "ratio": round(tm.get(step, 0.0) / wall, 3)})
    out.append({"figure": "demo improved height RMSE", "value": round(s["improved"]["rmse_m"], 4),
                "unit": "m", "reference": "paper's method, same trees",
                "ratio": round(s["improved"]["rmse_m"] / s["paper"]["rmse_m"], 3)})
    return out
