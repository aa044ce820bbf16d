"""Cost of the rays: the default build (rays) against the same build without rays, same run.

Drive: ``ORCHARDMAP_BENCH_RAYS_SIM`` (an ``orchardmap simulate`` folder), else the ``small``
preset with 12 trees per row (a 46 s drive: on the preset's 22 s, numba's once-per-process
start-up was a quarter of what the rays cost) simulated into a temporary folder. Each build is
``run_build`` with its defaults (the ray walk on a thread of its own, as ``orchardmap build``
builds a chunk) in a fresh subprocess (its peak RSS is its own): the whole drive with and
without rays in ``ORCHARDMAP_BENCH_RAYS_ROUNDS`` (5) alternating rounds, its first half with
and without rays twice, alternating (and the first quarter once with rays, for memory).
``ORCHARDMAP_BENCH_RAYS_ALT`` (a JSON of config overrides, e.g.
``{"voxels": {"ray_above_m": 5.0}}``) adds a third build with rays to every round, so another
setting is measured against the default in the same run. Target ≥ 0.5 in CPU (CPU seconds
are what a machine whose cores all build chunks pays, and they mean something on a loaded
machine), given three ways:

- marginal, per second of driving: ``(cpu_off_whole − cpu_off_half) / (cpu_on_whole −
  cpu_on_half)``. What a drive of any real length pays: the one-off start-up (imports, the
  walk's loading, the map's write) cancels out of the differences. A real hectare is about
  30 minutes of driving, where the one-off start-up is nothing.
- the same inside each build of the whole drive: CPU of the drive pass's second half (from
  its middle frame to where the maps are made), without rays / with rays. It needs no half
  builds, so one build's load does not enter it twice.
- per build: CPU without rays / CPU with rays of the whole drive, start-up included, the
  median of the rounds' ratios (each round's two builds ran next to each other) with their
  range and the machine (CPU model, cores, load average), and the one-off start-up of the
  compiled walk (the C extension's import; without it numba's import and its cached walk)
  measured apart beside it. The marginal and memory figures take the best of the builds of
  each kind.

The wall-clock ratio of the same builds is given beside (there the walk may get a second
core). Memory: peak RSS of the build with rays while it drives (up to where the maps are made
from the sums) less the map's accumulators (which grow with the area driven, as the map
must), the whole drive against its first half and the half against the first quarter (flat
in drive length = 1); the whole build's peaks and the accumulators beside.
Run: ``python benchmarks/run.py rays``.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

TARGET_SPEED_RATIO = 0.5

_CHILD = r"""
import json, resource, sys, time
import orchardmap.build as B
from orchardmap.build import run_build
from orchardmap.config import BuildConfig, merge_overrides
# the peak RSS of the drive's pass alone, before the maps are made from the sums (whose
# temporaries scale with the map, that is with the area driven)
stream_kb = []
_finish_maps = B.finish_maps
def _finish(*a, **k):
    stream_kb.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    stream_cpu.append(time.process_time() - cpu0)
    return _finish_maps(*a, **k)
B.finish_maps = _finish
# CPU (all threads) after every 10th frame: the second half of the drive's pass alone, inside
# one build, has neither the start-up nor the maps' making in it
stream_cpu, at_frame = [], {}
def _progress(frames, _):
    if frames % 10 == 0:
        at_frame[frames] = time.process_time() - cpu0
cfg = merge_overrides(BuildConfig(), {"voxels": {"rays": sys.argv[3] == "1"}})
if len(sys.argv) > 4:
    cfg = merge_overrides(cfg, json.loads(sys.argv[4]))
cpu0, wall0 = time.process_time(), time.perf_counter()
res = run_build(sys.argv[1], config=cfg, map_paths={0.25: sys.argv[2]}, progress=_progress)
cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
ru = resource.getrusage(resource.RUSAGE_SELF)
s = res.summary
print(json.dumps({"cpu_s": cpu, "wall_s": wall, "drive_s": s["time"]["drive_seconds"],
                  "maxrss_kb": ru.ru_maxrss, "stream_kb": stream_kb[0],
                  "stream_cpu_s": stream_cpu[0], "at_frame": at_frame,
                  "acc_bytes": sum(v["accumulator_bytes"] for v in s["voxels"].values()),
                  "ray_thread_cpu_s": s["time"].get("thread_cpu_seconds", {}).get("rays"),
                  "rays": s.get("rays", {})}))
"""


# CPU of what a build with rays pays once, whatever the drive's length: loading the compiled
# walk (the C extension; where it was not built, importing numba and loading its cached walk:
# numba sets up its typing and target registries on the first call of any compiled function)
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


def _run(scan: Path, out_map: Path, rays: bool, overrides: str | None = None) -> dict:
    args = [sys.executable, "-c", _CHILD, str(scan), str(out_map), "1" if rays else "0"]
    out = subprocess.run(args + ([overrides] if overrides else []), check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _machine() -> str:
    """CPU model and cores of the machine the builds ran on."""
    from yardstick import machine

    m = machine()
    return f"{m['cpu'] or 'CPU'}, {m['cpus']} cores"


def _load() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


TREES_PER_ROW = 12


def _drive(tmp: Path, env_name: str = "ORCHARDMAP_BENCH_RAYS_SIM") -> tuple[str, Path]:
    """The drive to build: the simulated drive named by the environment variable
    ``env_name``, else the small preset with ``TREES_PER_ROW`` trees per row simulated into
    ``tmp``. Its name and its scan.pcap."""
    env = os.environ.get(env_name)
    if env:
        return Path(env).name, Path(env) / "scan.pcap"
    from orchardmap.simulate.drive import simulate_drive
    from orchardmap.simulate.presets import preset

    cfg = preset("small")
    cfg.orchard.trees_per_row = TREES_PER_ROW
    simulate_drive(tmp / "sim", cfg)
    return f"small preset, {TREES_PER_ROW} trees per row", tmp / "sim" / "scan.pcap"


def _best(runs: list[dict]) -> dict:
    return min(runs, key=lambda r: r["cpu_s"])


def rows() -> list[dict]:
    from bench_build import cut_pcap

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        name, scan = _drive(tmp)
        runs: dict[tuple[str, bool], list[dict]] = {}
        alt = os.environ.get("ORCHARDMAP_BENCH_RAYS_ALT") or None
        n_rounds = max(1, int(os.environ.get("ORCHARDMAP_BENCH_RAYS_ROUNDS", "5")))

        def build(part: str, src: Path, rays: bool | str) -> dict:
            r = _run(src, tmp / f"{part}.parquet", rays is not False,
                     alt if rays == "alt" else None)
            runs.setdefault((part, rays), []).append(r)
            return r

        load0 = _load()
        rounds = []  # (without, with, alt) CPU seconds of the whole drive, one round each
        ray_cpu = []  # the ray walk's thread CPU seconds of the builds with rays
        first = build("whole", scan, False)
        drive_s = first["drive_s"]
        cuts = {"whole": scan}
        for part, frac in (("half", 0.5), ("quarter", 0.25)):
            cuts[part] = tmp / f"{part}.pcap"
            cut_pcap(scan, cuts[part], drive_s * frac)
        # alternating, so load drifting during the run falls on both sides alike
        arms = [True, "alt"] if alt else [True]
        for n in range(n_rounds):
            order = [False] + arms if n % 2 == 0 else arms[::-1] + [False]
            got = {a: first if (n == 0 and a is False) else build("whole", scan, a)
                   for a in order}
            rounds.append({a: got[a]["cpu_s"] for a in order})
            ray_cpu.append({a: got[a].get("ray_thread_cpu_s") for a in arms})
            if n < 2:  # the half drive twice each, alternating
                for rays in (False, True) if n == 0 else (True, False):
                    build("half", cuts["half"], rays)
        build("quarter", cuts["quarter"], True)
        load1 = _load()
    start_s = min(_start_cpu_s() for _ in range(2))
    on, off = _best(runs["whole", True]), _best(runs["whole", False])
    h_on, h_off = _best(runs["half", True]), _best(runs["half", False])
    q_on = _best(runs["quarter", True])
    wall_on = min(r["wall_s"] for r in runs["whole", True])
    wall_off = min(r["wall_s"] for r in runs["whole", False])
    # per build: each round's ratio (its builds ran side by side), the median over the rounds
    per_round = sorted(r[False] / r[True] for r in rounds)
    ratio = float(statistics.median(per_round))
    # the CPU one more second of driving costs: what a drive of any length pays, the one-off
    # start-up (imports, numba's set-up, the map's write) cancelled out of the difference
    half_s = drive_s - h_on["drive_s"]
    d_on = (on["cpu_s"] - h_on["cpu_s"]) / half_s
    d_off = (off["cpu_s"] - h_off["cpu_s"]) / half_s
    marginal = d_off / d_on if d_on > 0 else float("nan")

    def second_half(r: dict) -> float:
        # CPU of the drive pass's second half (frames from the middle one to the end)
        frames = sorted(int(f) for f in r["at_frame"])
        mid = frames[len(frames) // 2]
        return r["stream_cpu_s"] - r["at_frame"][str(mid)]

    sh_on = min(second_half(r) for r in runs["whole", True])
    sh_off = min(second_half(r) for r in runs["whole", False])
    steps = on["rays"].get("by_voxel_size", {}).get("0.25", {}).get("voxel_steps", 0)

    def rest_mb(r: dict) -> float:
        return (r["stream_kb"] * 1024 - r["acc_bytes"]) / 2**20

    out = [
        {
            "figure": f"build speed with rays / without per second of driving, one core "
                      f"(marginal CPU: whole minus first half), {name} ({drive_s:.0f} s drive)",
            "value": round(marginal, 3),
            "unit": "x",
            "reference": TARGET_SPEED_RATIO,
            "ratio": round(marginal / TARGET_SPEED_RATIO, 3),
        },
        {
            "figure": "  CPU per second of driving with rays / without",
            "value": round(d_on, 4),
            "unit": "s/s",
            "reference": round(d_off, 4),
            "ratio": round(d_on / d_off, 3) if d_off > 0 else "",
        },
        {
            "figure": "  the same within each build: CPU of the drive pass's second half "
                      "(no start-up, no map making), without / with rays",
            "value": round(sh_off / sh_on, 3) if sh_on > 0 else float("nan"),
            "unit": "x",
            "reference": f"{sh_on:.2f} s with rays, {sh_off:.2f} s without",
            "ratio": round(sh_off / sh_on / TARGET_SPEED_RATIO, 3) if sh_on > 0 else "",
        },
        {
            "figure": f"build speed with rays / without per build (CPU, one-off start-up "
                      f"included), {drive_s:.0f} s drive: median of {len(rounds)} rounds",
            "value": round(ratio, 3),
            "unit": "x",
            "reference": TARGET_SPEED_RATIO,
            "ratio": round(ratio / TARGET_SPEED_RATIO, 3),
        },
        {
            "figure": f"  the rounds' ratios (range {per_round[0]:.3f}-{per_round[-1]:.3f}); "
                      f"{_machine()}, load average {load0:.1f} at the start, {load1:.1f} "
                      "at the end",
            "value": ", ".join(f"{r[False] / r[True]:.3f}" for r in rounds),
            "unit": "x",
            "reference": "",
            "ratio": "",
        },
        {
            "figure": "  the same builds' speed ratio in wall-clock time (shared machine)",
            "value": round(wall_off / wall_on, 3),
            "unit": "x",
            "reference": f"{wall_on:.2f} s with rays, {wall_off:.2f} s without",
            "ratio": "",
        },
        {
            "figure": "  build CPU with rays / without, whole drive",
            "value": round(on["cpu_s"], 2),
            "unit": "s",
            "reference": round(off["cpu_s"], 2),
            "ratio": round(on["cpu_s"] / off["cpu_s"], 3),
        },
        {
            "figure": "  build CPU with rays / without, first half",
            "value": round(h_on["cpu_s"], 2),
            "unit": "s",
            "reference": round(h_off["cpu_s"], 2),
            "ratio": round(h_on["cpu_s"] / h_off["cpu_s"], 3),
        },
        {
            "figure": "  ray-walk voxel steps per CPU second added",
            "value": round(steps / max(on["cpu_s"] - off["cpu_s"], 1e-9)),
            "unit": "steps/s",
            "reference": "",
            "ratio": "",
        },
        {
            "figure": "  one-off start-up per build with rays: load the compiled walk (C; "
                      "numba's import and cached walk without it) (CPU; against what the rays "
                      "add to the whole drive)",
            "value": round(start_s, 2),
            "unit": "s",
            "reference": round(on["cpu_s"] - off["cpu_s"], 2),
            "ratio": round(start_s / max(on["cpu_s"] - off["cpu_s"], 1e-9), 3),
        },
        {
            "figure": "build peak RSS with rays while driving (before the maps are made), "
                      "less the map accumulators, whole drive vs first half (flat = 1)",
            "value": round(rest_mb(on), 1),
            "unit": "MB",
            "reference": round(rest_mb(h_on), 1),
            "ratio": round(rest_mb(on) / rest_mb(h_on), 3),
        },
        {
            "figure": "  the same, first half vs first quarter",
            "value": round(rest_mb(h_on), 1),
            "unit": "MB",
            "reference": round(rest_mb(q_on), 1),
            "ratio": round(rest_mb(h_on) / rest_mb(q_on), 3),
        },
        {
            "figure": "  build peak RSS with rays, making the maps included (their "
                      "temporaries scale with the map), whole vs half",
            "value": round(on["maxrss_kb"] / 1024, 1),
            "unit": "MB",
            "reference": round(h_on["maxrss_kb"] / 1024, 1),
            "ratio": round(on["maxrss_kb"] / h_on["maxrss_kb"], 3),
        },
        {
            "figure": "  map accumulators (grow with the area driven), whole vs half",
            "value": round(on["acc_bytes"] / 2**20, 2),
            "unit": "MB",
            "reference": round(h_on["acc_bytes"] / 2**20, 2),
            "ratio": round(on["acc_bytes"] / max(h_on["acc_bytes"], 1), 3),
        },
        {
            "figure": "  build peak RSS without rays while driving, less its accumulators, "
                      "whole vs half",
            "value": round(rest_mb(off), 1),
            "unit": "MB",
            "reference": round(rest_mb(h_off), 1),
            "ratio": round(rest_mb(off) / rest_mb(h_off), 3),
        },
    ]
    if alt:
        per_alt = [r[False] / r["alt"] for r in rounds]
        rel = [r["alt"] / r[True] for r in rounds]
        out.append({
            "figure": f"  the same per build with {alt} (median of the rounds; each round's "
                      f"ratios: {', '.join(f'{x:.3f}' for x in per_alt)}); reference: the "
                      "default's median",
            "value": round(float(statistics.median(per_alt)), 3),
            "unit": "x",
            "reference": round(ratio, 3),
            "ratio": round(float(statistics.median(per_alt)) / ratio, 3),
        })
        thr = [r["alt"] / r[True] for r in ray_cpu if r.get("alt") and r.get(True)]
        if thr:
            out.append({
                "figure": f"  the ray walk's thread CPU with {alt} / the default, same round "
                          "(median; range)",
                "value": round(float(statistics.median(thr)), 3),
                "unit": "x",
                "reference": f"{min(thr):.3f}-{max(thr):.3f}",
                "ratio": "",
            })
        out.append({
            "figure": f"  build CPU with {alt} / the default, same round (median; range)",
            "value": round(float(statistics.median(rel)), 3),
            "unit": "x",
            "reference": f"{min(rel):.3f}-{max(rel):.3f}",
            "ratio": "",
        })
    return out
