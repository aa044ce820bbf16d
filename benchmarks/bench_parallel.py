"""Time chunks on local worker processes: ``--workers 2`` against one worker, same drive, same
run; peak memory per worker for a drive and for its double.

Drive: ``ORCHARDMAP_BENCH_SIM`` = an ``orchardmap simulate`` folder (a ``paper``-preset drive),
else the ``small`` preset is simulated. Its first ``ORCHARDMAP_BENCH_PARALLEL_S`` seconds
(default 60) are cut into their own file (bench_build.cut_pcap), and for the memory row also
twice that. Chunks of ``ORCHARDMAP_BENCH_CHUNK_S`` (default 15 s, so the short drive has
several). Every build runs in a fresh subprocess calling ``orchardmap.parallel.build_drive``
as the CLI does (map saved); one worker builds the chunks in that process, two in two spawned
worker processes. The rounds alternate one worker / two workers (``ORCHARDMAP_BENCH_ROUNDS``,
default 3) and the speed-up is the ratio of the median wall times; the load average is
reported beside it, since other processes on the machine take their share of the cores (a
quiet machine is the fair measurement: re-run there). Memory: the largest worker process's
peak RSS (``RUSAGE_CHILDREN``) for the drive and its double, two workers each.
Run: ``python benchmarks/run.py parallel``.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

TARGET_SPEEDUP = 1.8

_CHILD = r"""
import json, os, resource, sys, time
from orchardmap.parallel import build_drive
if __name__ == "__main__":
    scan, out, workers, chunk_s = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    l0 = os.getloadavg()[0]
    w0 = time.perf_counter()
    res = build_drive(scan, map_paths={0.25: out}, workers=workers, chunk_s=chunk_s)
    wall = time.perf_counter() - w0
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(json.dumps({"wall_s": wall, "chunks": res.summary["chunks"],
                      "drive_s": res.summary["time"]["drive_seconds"],
                      "cpu_s": me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime,
                      "self_maxrss_kb": me.ru_maxrss, "worker_maxrss_kb": kids.ru_maxrss,
                      "load_before": l0, "load_after": os.getloadavg()[0]}))
"""


def _build(scan: Path, out: Path, workers: int, chunk_s: float) -> dict:
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = dict(os.environ, PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", _CHILD, str(scan), str(out), str(workers),
                        str(chunk_s)], capture_output=True, text=True, env=env, check=False)
    if r.returncode:
        raise RuntimeError(r.stderr[-2000:])
    return json.loads(r.stdout.strip().splitlines()[-1])


def rows() -> list[dict]:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_build import _drive, cut_pcap

    seconds = float(os.environ.get("ORCHARDMAP_BENCH_PARALLEL_S", "60"))
    chunk_s = float(os.environ.get("ORCHARDMAP_BENCH_CHUNK_S", "15"))
    rounds = int(os.environ.get("ORCHARDMAP_BENCH_ROUNDS", "3"))
    out: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        name, full = _drive(tmp)
        drive = tmp / "drive.pcap"
        double = tmp / "double.pcap"
        if not (cut_pcap(full, drive, seconds) and cut_pcap(full, double, 2 * seconds)):
            drive = double = full
        runs: dict[int, list[dict]] = {1: [], 2: []}
        for _ in range(rounds):
            for w in (1, 2):
                runs[w].append(_build(drive, tmp / f"map{w}.parquet", w, chunk_s))
        t1 = statistics.median(r["wall_s"] for r in runs[1])
        t2 = statistics.median(r["wall_s"] for r in runs[2])
        loads = [r["load_before"] for w in runs for r in runs[w]]
        r0 = runs[2][0]
        label = (f"{name}, {r0['drive_s']:.0f} s drive in {r0['chunks']['total']} chunks of "
                 f"{chunk_s:g} s, median of {rounds} rounds")
        out.append({
            "figure": f"build speed-up, --workers 2 vs 1 (wall), {label}; load average "
                      f"{min(loads):.1f}-{max(loads):.1f} on {os.cpu_count()} CPUs "
                      "(re-run on a quiet machine)",
            "value": round(t1 / t2, 3), "unit": "x", "reference": TARGET_SPEEDUP,
            "ratio": round(t1 / t2 / TARGET_SPEEDUP, 3),
        })
        for w, t in ((1, t1), (2, t2)):
            out.append({
                "figure": f"build wall time, --workers {w}, {label} (rounds: "
                          + ", ".join(f"{r['wall_s']:.1f}" for r in runs[w]) + " s)",
                "value": round(t, 2), "unit": "s", "reference": round(t1, 2),
                "ratio": round(t / t1, 3),
            })
        big = _build(double, tmp / "map_double.parquet", 2, chunk_s)
        small = runs[2][0]
        out.append({
            "figure": f"peak RSS of a worker, --workers 2, {big['drive_s']:.0f} s drive "
                      f"({big['chunks']['total']} chunks) vs {small['drive_s']:.0f} s "
                      f"({small['chunks']['total']} chunks) of {name}",
            "value": round(big["worker_maxrss_kb"] / 1024, 1), "unit": "MiB",
            "reference": round(small["worker_maxrss_kb"] / 1024, 1),
            "ratio": round(big["worker_maxrss_kb"] / small["worker_maxrss_kb"], 3),
        })
        out.append({
            "figure": f"peak RSS of the coordinating process (merge and map), --workers 2, "
                      f"{big['drive_s']:.0f} s vs {small['drive_s']:.0f} s drive",
            "value": round(big["self_maxrss_kb"] / 1024, 1), "unit": "MiB",
            "reference": round(small["self_maxrss_kb"] / 1024, 1),
            "ratio": round(big["self_maxrss_kb"] / small["self_maxrss_kb"], 3),
        })
    return out


if __name__ == "__main__":
    for r in rows():
        print(json.dumps(r))
