"""Memory of the default build (rays) in drive length: is the peak while driving flat?

Drive: ``ORCHARDMAP_BENCH_MEMORY_SIM`` (an ``orchardmap simulate`` folder, e.g. the 372 s
paper drive), else the ``small`` preset with 12 trees per row (a 46 s drive, as
``bench_rays``), simulated into a temporary folder. Its first quarter and half are cut with
``bench_build.cut_pcap``. Each part is built once with ``run_build``'s defaults (0.25 m, rays,
the walk on a thread of its own) in a fresh subprocess, so its peak RSS is its own.

What is measured, per build:

- the peak RSS *while driving*: the process's high-water mark (``ru_maxrss``) when the frame
  loop is over (the terrain grid's finish, or without one the maps' making from the sums,
  ``finish_maps``; both make whole arrays of the map's size once);
- the map's sums at that point: the voxel accumulators' per-voxel rows (point counts and ray
  sums) and the terrain grid's bins, without the ray window (which is a fixed size). These
  grow with the area driven, as the map must, and are subtracted: what is left is what flat
  in drive length means (ratio 1 for twice the drive);
- the anonymous and file-backed resident memory's peaks (sampled every 50 ms): the
  file-backed part is the libraries and the recording's mapped pages (released as read).

Each recording's pages are dropped from the page cache before its build (``_evict``), so the
whole drive and its cuts are read alike, from the disk.

Ratios only (whole / half, half / quarter); no timed assertion.
Run: ``python benchmarks/run.py memory``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

_CHILD = r"""
import json, resource, sys, threading, time
import orchardmap.build as B
import orchardmap.terrain as T
from orchardmap.config import BuildConfig

peak = {"RssAnon": 0.0, "RssFile": 0.0}
done = threading.Event()
def sample():
    while not done.is_set():
        with open("/proc/self/status") as f:
            for line in f:
                key = line.split(":")[0]
                if key in peak:
                    peak[key] = max(peak[key], int(line.split()[1]) / 1024)
        done.wait(0.05)
threading.Thread(target=sample, daemon=True).start()
out = {}
def drive_ends():
    # the frame loop is over: the terrain grid's finish (or, without one, the maps) is next
    if "stream_kb" not in out:
        out["stream_kb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        out["anon_mb"], out["file_mb"] = peak["RssAnon"], peak["RssFile"]
_terrain_finish = T.TerrainAccumulator.finish
def terrain_finish(self):
    drive_ends()
    return _terrain_finish(self)
T.TerrainAccumulator.finish = terrain_finish
_finish_maps = B.finish_maps
def finish(sums, *a, **k):
    drive_ends()
    window = acc = 0
    for a_ in sums.accs.values():
        acc += a_.memory_bytes
        if a_.rays is not None and a_.rays._grid is not None:
            window += sum(x.nbytes for x in a_.rays._grid[3])
    t = sums.terrain
    # what the terrain accumulator held per bin while driving: key, count and µm sum (int64)
    terrain = 0 if t is None else 24 * int(t.count.size)
    out["sums_bytes"] = acc - window + terrain
    out["terrain_bytes"], out["window_bytes"] = terrain, window
    return _finish_maps(sums, *a, **k)
B.finish_maps = finish
cpu0 = time.process_time()
res = B.run_build(sys.argv[1], config=BuildConfig(), map_paths={0.25: sys.argv[2]})
done.set()
out["cpu_s"] = time.process_time() - cpu0
ru = resource.getrusage(resource.RUSAGE_SELF)
out["minflt"], out["stime_s"] = ru.ru_minflt, ru.ru_stime
out["maxrss_kb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
out["drive_s"] = res.summary["time"]["drive_seconds"]
print(json.dumps(out))
"""

def _evict(path: Path) -> None:
    """Drop the recording's pages from the page cache (where the system allows), so every
    build reads its recording the same way, from the disk. A file read from the disk comes
    into the page cache in large folios, which the build's memory map takes in 2 MB at a
    time, where a file just written (the cut quarter and half) comes in small pages: the
    recording's mapped pages then peaked 2-3 MB higher in the whole drive's build than in
    the cuts' builds, a difference of how the files came into the cache, not of the build."""
    if not hasattr(os, "posix_fadvise"):
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)  # written pages must be clean to be dropped
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    except OSError:
        pass
    finally:
        os.close(fd)


def _run(scan: Path, out_map: Path) -> dict:
    _evict(scan)
    out = subprocess.run([sys.executable, "-c", _CHILD, str(scan), str(out_map)], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _drive(tmp: Path) -> tuple[str, Path]:
    """bench_rays' drive (``ORCHARDMAP_BENCH_MEMORY_SIM`` names another)."""
    from bench_rays import _drive as rays_drive

    return rays_drive(tmp, "ORCHARDMAP_BENCH_MEMORY_SIM")


def measure(scan: Path, tmp: Path) -> dict[str, dict]:
    """Build the whole drive and its first half and quarter; each build's figures."""
    from bench_build import cut_pcap

    whole = _run(scan, tmp / "whole.parquet")
    runs = {"whole": whole}
    for part, frac in (("half", 0.5), ("quarter", 0.25)):
        cut = tmp / f"{part}.pcap"
        cut_pcap(scan, cut, whole["drive_s"] * frac)
        runs[part] = _run(cut, tmp / f"{part}.parquet")
    return runs


def _mb(x: float) -> float:
    return round(x / 2**20, 1)


def rows() -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        name, scan = _drive(tmp)
        runs = measure(scan, tmp)
    w, h, q = runs["whole"], runs["half"], runs["quarter"]

    def rest(r: dict) -> float:
        return r["stream_kb"] * 1024 - r["sums_bytes"]

    def anon_rest(r: dict) -> float:
        return r["anon_mb"] * 2**20 - r["sums_bytes"]

    return [
        {
            "figure": f"peak RSS while driving less the map's sums, whole vs first half "
                      f"(flat = 1), {name} ({w['drive_s']:.0f} s drive)",
            "value": _mb(rest(w)),
            "unit": "MB",
            "reference": _mb(rest(h)),
            "ratio": round(rest(w) / rest(h), 3),
        },
        {
            "figure": "  the same, first half vs first quarter",
            "value": _mb(rest(h)),
            "unit": "MB",
            "reference": _mb(rest(q)),
            "ratio": round(rest(h) / rest(q), 3),
        },
        {
            "figure": "  anonymous resident memory's peak while driving less the map's sums, "
                      "whole vs half (sampled)",
            "value": _mb(anon_rest(w)),
            "unit": "MB",
            "reference": _mb(anon_rest(h)),
            "ratio": round(anon_rest(w) / anon_rest(h), 3),
        },
        {
            "figure": "  peak RSS while driving, the map's sums included, whole vs half",
            "value": round(w["stream_kb"] / 1024, 1),
            "unit": "MB",
            "reference": round(h["stream_kb"] / 1024, 1),
            "ratio": round(w["stream_kb"] / h["stream_kb"], 3),
        },
        {
            "figure": "  the same, first half vs first quarter",
            "value": round(h["stream_kb"] / 1024, 1),
            "unit": "MB",
            "reference": round(q["stream_kb"] / 1024, 1),
            "ratio": round(h["stream_kb"] / q["stream_kb"], 3),
        },
        {
            "figure": "  the map's sums (voxel rows and terrain bins: grow with the area "
                      "driven), whole vs half",
            "value": _mb(w["sums_bytes"]),
            "unit": "MB",
            "reference": _mb(h["sums_bytes"]),
            "ratio": round(w["sums_bytes"] / max(h["sums_bytes"], 1), 3),
        },
        {
            "figure": "  the same, first half vs first quarter",
            "value": _mb(h["sums_bytes"]),
            "unit": "MB",
            "reference": _mb(q["sums_bytes"]),
            "ratio": round(h["sums_bytes"] / max(q["sums_bytes"], 1), 3),
        },
        {
            "figure": "  minor page faults of the build (pages handed back and used again show "
                      "here), "
                      "whole vs half",
            "value": w.get("minflt"),
            "unit": "",
            "reference": h.get("minflt"),
            "ratio": round(w["minflt"] / h["minflt"], 3) if h.get("minflt") else None,
        },
        {
            "figure": f"  the build's CPU (quarter {q['cpu_s']:.1f} s), whole vs half",
            "value": round(w["cpu_s"], 1),
            "unit": "s",
            "reference": round(h["cpu_s"], 1),
            "ratio": round(w["cpu_s"] / h["cpu_s"], 3),
        },
        {
            "figure": "  whole build's peak RSS (making the maps included: their "
                      "temporaries scale with the map), whole vs half",
            "value": round(w["maxrss_kb"] / 1024, 1),
            "unit": "MB",
            "reference": round(h["maxrss_kb"] / 1024, 1),
            "ratio": round(w["maxrss_kb"] / h["maxrss_kb"], 3),
        },
    ]
