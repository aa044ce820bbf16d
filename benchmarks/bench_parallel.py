"""Time chunks on local worker processes: ``--workers 2`` against one worker, same drive, same
run; peak memory per worker for a drive and for its double.

Drive: ``ORCHARDMAP_BENCH_SIM`` = an ``orchardmap simulate`` folder (a ``paper``-preset drive),
else the ``small`` preset is simulated. Its first ``ORCHARDMAP_BENCH_PARALLEL_S`` seconds
(default 60) are cut into their own file (bench_build.cut_pcap), and for the memory row also
twice that. Chunks of ``ORCHARDMAP_BENCH_CHUNK_S`` (default 15 s, so the short drive has
several). Every build runs in a fresh subprocess calling ``orchardmap.parallel.build_drive``
as the CLI does (map saved). One worker builds the chunks in sequence in that process,
two in two spawned worker processes; both build a chunk with one thread per numeric library
(orchardmap.threads), so their ratio is the scaling. The plain one-process build
(``run_build``, the libraries' own thread pools) is measured beside them. The rounds
alternate one worker / two workers / plain (``ORCHARDMAP_BENCH_ROUNDS``, default 3) and the
speed-ups are ratios of the median wall times; the load average is reported beside them,
since other processes on the machine take their share of the cores (a quiet machine is the
fair measurement: re-run there). The CPU per chunk (one worker) is what a projection to more
workers starts from (docs/parallel.md). Memory: the largest worker process's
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
from orchardmap.build import run_build
if __name__ == "__main__":
    scan, out, workers, chunk_s = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    l0 = os.getloadavg()[0]
    w0 = time.perf_counter()
    if workers == 0:  # the plain one-process build, the libraries' own thread pools
        res = run_build(scan, map_paths={0.25: out})
        chunks = {"total": 1}
    else:
        res = build_drive(scan, map_paths={0.25: out}, workers=workers, chunk_s=chunk_s)
        chunks = res.summary["chunks"]
    wall = time.perf_counter() - w0
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(json.dumps({"wall_s": wall, "chunks": chunks,
                      "drive_s": res.summary["time"]["drive_seconds"],
                      "chunk_cpu_s": res.summary["time"].get("chunk_cpu_seconds"),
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
        # 0: the plain one-process build; 1: one worker (the chunks in sequence in this
        # process, one thread per library, as in a worker); 2: two worker processes
        runs: dict[int, list[dict]] = {0: [], 1: [], 2: []}
        for _ in range(rounds):
            for w in (1, 2, 0):
                runs[w].append(_build(drive, tmp / f"map{w}.parquet", w, chunk_s))
        med = {w: statistics.median(r["wall_s"] for r in runs[w]) for w in runs}
        t0, t1, t2 = med[0], med[1], med[2]
        loads = [x for w in runs for r in runs[w] for x in (r["load_before"], r["load_after"])]
        load = (f"load average {min(loads):.1f}-{max(loads):.1f} on {os.cpu_count()} CPUs "
                "(other processes take their share of the cores: re-run on a quiet machine)")
        r0 = runs[2][0]
        label = (f"{name}, {r0['drive_s']:.0f} s drive in {r0['chunks']['total']} chunks of "
                 f"{chunk_s:g} s, median of {rounds} rounds")
        out.append({
            "figure": f"build speed-up, --workers 2 vs one worker (wall; both one thread per "
                      f"library), {label}; {load}",
            "value": round(t1 / t2, 3), "unit": "x", "reference": TARGET_SPEEDUP,
            "ratio": round(t1 / t2 / TARGET_SPEEDUP, 3),
        })
        out.append({
            "figure": f"build speed-up, --workers 2 vs the plain one-process build (wall; "
                      f"the libraries' own thread pools), {label}; {load}",
            "value": round(t0 / t2, 3), "unit": "x", "reference": TARGET_SPEEDUP,
            "ratio": round(t0 / t2 / TARGET_SPEEDUP, 3),
        })
        what = {0: "the plain one-process build", 1: "one worker", 2: "--workers 2"}
        for w in (1, 2, 0):
            cpu = statistics.median(r["cpu_s"] for r in runs[w])
            out.append({
                "figure": f"build wall time, {what[w]}, {label} (rounds: "
                          + ", ".join(f"{r['wall_s']:.1f}" for r in runs[w])
                          + f" s; CPU median {cpu:.1f} s)",
                "value": round(med[w], 2), "unit": "s", "reference": round(t1, 2),
                "ratio": round(med[w] / t1, 3),
            })
        per_chunk = statistics.median(r["chunk_cpu_s"] / r["chunks"]["total"] for r in runs[1])
        out.append({
            "figure": f"CPU per chunk of {chunk_s:g} s, one worker (the chunk's own build, "
                      f"warm-up and tail decoded included), {label}",
            "value": round(per_chunk, 2), "unit": "s", "reference": chunk_s,
            "ratio": round(per_chunk / chunk_s, 3),
        })
        big = _build(double, tmp / "map_double.parquet", 2, chunk_s)  # memory: one round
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
