"""Time chunks on local worker processes: ``--workers 2`` against one worker, same drive, same
run; where the wall time goes; peak memory per worker for a drive and for its first half.

Drive: ``ORCHARDMAP_BENCH_SIM`` = an ``orchardmap simulate`` folder (a ``paper``-preset drive),
else the ``small`` preset is simulated. Its first ``ORCHARDMAP_BENCH_PARALLEL_S`` seconds
(default 60) are cut into their own file (bench_build.cut_pcap), and for the memory rows also
half that. Chunks of ``ORCHARDMAP_BENCH_CHUNK_S`` (default 15 s, so the short drive has
several). Every build runs in a fresh subprocess calling ``orchardmap.parallel.build_drive``
as the CLI does (map saved). One worker builds the chunks in sequence in that process, two
in two worker processes forked from the pool's fork server; both build a chunk with one
thread per numeric library (orchardmap.threads), so their ratio is the scaling. The plain
one-process build (``run_build``) is measured beside them. The rounds alternate one worker /
two workers / plain (``ORCHARDMAP_BENCH_ROUNDS``, default 3) and the speed-ups are ratios of
the median wall times; the load average is reported beside them, since other processes on
the machine take their share of the cores (a quiet machine is the fair measurement: re-run
there). The timeline rows (the median round of one and of two workers, from the build's
``summary["chunks"]["timeline"]``) split the wall time into the serial part before the first
chunk begins (the drive plan; the workers' start), the pool (each worker's busy and idle
time) and the serial part after the last chunk ends (last folds, self-checks, map written),
and give the Amdahl bound of the one-worker timeline. CPU: the build process's, its ended
children's and its fork server's (its own and its reaped workers', from /proc). The CPU per
chunk (one worker) is what a projection to more workers starts from (docs/parallel.md).
Memory: a worker's own peak RSS (reported by each chunk) and the coordinating process's, for
the drive and its first half, two workers each.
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
from orchardmap.parallel import build_drive, timeline_summary
from orchardmap.build import run_build


def forked_cpu_s():
    # CPU of this process's children still running (a fork server: its own and that of the
    # workers it forked and reaped), which RUSAGE_CHILDREN does not hold yet; Linux only
    tick, me, total = os.sysconf("SC_CLK_TCK"), str(os.getpid()), 0.0
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                f = open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if f[1] == me:
                total += sum(int(x) for x in f[11:15]) / tick
    return total


if __name__ == "__main__":
    scan, out, workers, chunk_s = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    l0 = os.getloadavg()[0]
    w0 = time.perf_counter()
    if workers == 0:  # the plain one-process build, the libraries' own thread pools
        res = run_build(scan, map_paths={0.25: out})
        chunks, tl = {"total": 1}, {}
    else:
        res = build_drive(scan, map_paths={0.25: out}, workers=workers, chunk_s=chunk_s)
        chunks = res.summary["chunks"]
        tl = timeline_summary(chunks.get("timeline") or {})
    wall = time.perf_counter() - w0
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    forked = forked_cpu_s() if os.path.isdir("/proc") else 0.0
    rss = [w["max_rss_mib"] for w in tl.get("workers", [])] if workers > 1 else []
    print(json.dumps({"wall_s": wall, "chunks": {k: chunks.get(k) for k in ("total", "built")},
                      "drive_s": res.summary["time"]["drive_seconds"],
                      "chunk_cpu_s": res.summary["time"].get("chunk_cpu_seconds"),
                      "cpu_s": me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime
                      + forked, "self_cpu_s": me.ru_utime + me.ru_stime,
                      "self_maxrss_kb": me.ru_maxrss,
                      "worker_maxrss_mib": max(rss) if rss else None, "timeline": tl,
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


def _median_run(runs: list[dict]) -> dict:
    """The round of median wall time (the lower middle one of an even count)."""
    return sorted(runs, key=lambda r: r["wall_s"])[(len(runs) - 1) // 2]


def _timeline_text(t: dict) -> str:
    """A build's timeline (orchardmap.parallel.timeline_summary) in words."""
    ws = t.get("workers") or []
    busy = "/".join(f"{w['busy_s']:.1f}" for w in ws)
    idle = "/".join(f"{w['idle_s']:.1f}" for w in ws)
    start = "/".join(f"{w['startup_s']:.2f}" for w in ws)
    scpu = "/".join(f"{w['startup_cpu_s']:.2f}" for w in ws)
    ccpu = "/".join(f"{w['cpu_s']:.1f}" for w in ws)
    return (f"plan {t['plan_s']:.2f} s, first chunk of each worker begins at {start} s "
            f"(worker CPU before it {scpu} s); pool {t['pool_s']:.1f} s (busy {busy} s, "
            f"idle {idle} s; chunks' CPU {ccpu} s); after the last chunk "
            f"{t['serial_after_s']:.2f} s (last folds, self-checks, map finished and "
            f"written); coordinator CPU "
            f"{t['coordinator_cpu_s']:.1f} s (folding {t['coordinator_fold_cpu_s']:.1f} s)")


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
        half = tmp / "half.pcap"
        if not (cut_pcap(full, drive, seconds) and cut_pcap(full, half, seconds / 2)):
            drive = half = full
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
                          + f" s; CPU median {cpu:.1f} s, the workers' and their fork "
                          "server's included)",
                "value": round(med[w], 2), "unit": "s", "reference": round(t1, 2),
                "ratio": round(med[w] / t1, 3),
            })
        # where the wall time goes (the median round of each): the serial part (before the
        # first chunk begins and after the last one ends) against the whole
        for w in (1, 2):
            r = _median_run(runs[w])
            t = r["timeline"]
            if not t:
                continue
            serial = t["serial_before_s"] + t["serial_after_s"]
            out.append({
                "figure": f"timeline, {what[w]} ({r['wall_s']:.1f} s wall, {label}): "
                          + _timeline_text(t) + "; value: the serial part (before the first "
                          "chunk and after the last), reference: the wall time",
                "value": round(serial, 2), "unit": "s", "reference": round(t["wall_s"], 2),
                "ratio": round(serial / t["wall_s"], 3),
            })
        t = _median_run(runs[1])["timeline"]
        if t:
            # Amdahl with the one-worker timeline: its serial part stays, its chunks halve
            bound = t["wall_s"] / (t["serial_before_s"] + t["serial_after_s"] + t["pool_s"] / 2)
            out.append({
                "figure": "speed-up of two workers if the one-worker build's chunks were "
                          "shared perfectly and its serial part stayed (Amdahl, from the "
                          f"one-worker timeline), {label}",
                "value": round(bound, 3), "unit": "x", "reference": TARGET_SPEEDUP,
                "ratio": round(bound / TARGET_SPEEDUP, 3),
            })
        per_chunk = statistics.median(r["chunk_cpu_s"] / r["chunks"]["total"] for r in runs[1])
        out.append({
            "figure": f"CPU per chunk of {chunk_s:g} s, one worker (the chunk's own build, "
                      f"warm-up and tail decoded included), {label}",
            "value": round(per_chunk, 2), "unit": "s", "reference": chunk_s,
            "ratio": round(per_chunk / chunk_s, 3),
        })
        small = _build(half, tmp / "map_half.parquet", 2, chunk_s)  # memory: one round
        big = _median_run(runs[2])
        if big["worker_maxrss_mib"] and small["worker_maxrss_mib"]:
            out.append({
                "figure": f"peak RSS of a worker, --workers 2, {big['drive_s']:.0f} s drive "
                          f"({big['chunks']['total']} chunks) vs {small['drive_s']:.0f} s "
                          f"({small['chunks']['total']} chunks) of {name} (a worker's own "
                          "peak, the pages it shares with its fork server included)",
                "value": round(big["worker_maxrss_mib"], 1), "unit": "MiB",
                "reference": round(small["worker_maxrss_mib"], 1),
                "ratio": round(big["worker_maxrss_mib"] / small["worker_maxrss_mib"], 3),
            })
        out.append({
            "figure": f"peak RSS of the coordinating process (plan, fold and map), --workers 2, "
                      f"{big['drive_s']:.0f} s vs {small['drive_s']:.0f} s drive",
            "value": round(big["self_maxrss_kb"] / 1024, 1), "unit": "MiB",
            "reference": round(small["self_maxrss_kb"] / 1024, 1),
            "ratio": round(big["self_maxrss_kb"] / small["self_maxrss_kb"], 3),
        })
    return out


if __name__ == "__main__":
    for r in rows():
        print(json.dumps(r))
