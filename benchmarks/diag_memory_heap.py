"""The heap's state along one build (glibc only): where does RSS less the map grow?

Builds one scan with ``run_build``'s defaults (0.25 m, rays) and, every ``--every`` decoded
frames, logs the frame, VmHWM / VmRSS / RssAnon / RssFile (``/proc/self/status``), glibc's
``mallinfo2`` (bytes in use, free bytes the heap keeps, bytes in mmapped blocks: every
arena) and the self-checks' sampled points. A thread sampling every 10 ms gives the frame
where the peak while driving was set and what was resident then; the steps after the frame
loop (the sink's close, the self-checks, the terrain's finish) log what is resident on
entering and leaving. The last line is the peak of each, CPU and minor page faults.

Run: ``python benchmarks/diag_memory_heap.py SCAN.pcap [--every 200] [--release-mib 32]``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import resource
import sys


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]


def _status() -> dict:
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            key = line.split(":")[0]
            if key in ("RssAnon", "RssFile", "VmRSS", "VmHWM"):
                out[key] = int(line.split()[1]) / 1024
    return out


def _arenas(libc) -> list[dict]:
    """Each glibc arena's size, free bytes and free bytes in chunks of 256 KiB or more
    (``malloc_info``'s XML), MB."""
    import os
    import tempfile
    import xml.etree.ElementTree as ET

    fd, path = tempfile.mkstemp(suffix=".xml")
    os.close(fd)
    try:
        fp = libc.fopen(path.encode(), b"w")
        libc.malloc_info(0, fp)
        libc.fclose(fp)
        root = ET.parse(path).getroot()
    finally:
        os.unlink(path)
    out = []
    for heap in root.findall("heap"):
        tot = {t.get("type"): int(t.get("size")) for t in heap.findall("total")}
        sysm = {t.get("type"): int(t.get("size")) for t in heap.findall("system")}
        # free chunks in the bins by size (the top chunk, the heap's unused end, is apart)
        edges = (1 << 16, 1 << 18, 1 << 20, 1 << 22)
        binned = [0.0] * (len(edges) + 1)
        for sz in heap.iter("size"):
            binned[sum(int(sz.get("from")) >= e for e in edges)] += int(sz.get("total"))
        free = tot.get("fast", 0) + tot.get("rest", 0)
        out.append({"nr": int(heap.get("nr")), "size": round(sysm.get("current", 0) / 2**20, 1),
                    "free": round(free / 2**20, 1),
                    "top": round((free - sum(binned)) / 2**20, 1),
                    "binned_lt64k_256k_1m_4m_more": [round(b / 2**20, 1) for b in binned]})
    return out


def _anon_huge_mb() -> float:
    with open("/proc/self/smaps_rollup") as f:
        for line in f:
            if line.startswith("AnonHugePages:"):
                return int(line.split()[1]) / 1024
    return 0.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scan")
    ap.add_argument("--every", type=int, default=200)
    ap.add_argument("--from-frame", type=int, default=0, help="log only from this frame on")
    ap.add_argument("--out", default="/tmp/diag_memory_heap.parquet")
    ap.add_argument("--release-mib", type=float, default=None,
                    help="recording MiB walked between page hand-backs (default: the reader's)")
    ap.add_argument("--arenas", action="store_true",
                    help="log every arena's size and free bytes (malloc_info) at each line")
    a = ap.parse_args()
    if a.release_mib is not None:
        import orchardmap.io.packets as P
        P._RELEASE_BYTES = int(a.release_mib * 2**20)
    import time

    import orchardmap.build as B
    from orchardmap.config import BuildConfig

    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = _MallInfo2
    libc.fopen.restype = ctypes.c_void_p
    libc.fopen.argtypes = [ctypes.c_char_p, ctypes.c_char_p]
    libc.fclose.argtypes = [ctypes.c_void_p]
    libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
    state: dict = {}
    orig_init = B.TileSampler.__init__

    def init(self, *x, **k):
        orig_init(self, *x, **k)
        state.setdefault("samplers", []).append(self)
    B.TileSampler.__init__ = init
    orig_acc_init = B._Accumulate.__init__

    def acc_init(self, *x, **k):
        orig_acc_init(self, *x, **k)
        state["acc"] = self
    B._Accumulate.__init__ = acc_init

    def sums_mb() -> float:
        # the map's sums as bench_memory counts them: the accumulators less the ray window,
        # and the terrain's bins (key, count and µm sum)
        acc = state.get("acc")
        if acc is None:
            return 0.0
        held = 0
        for a_ in acc.accs.values():
            held += a_.memory_bytes
            if a_.rays is not None and a_.rays._grid is not None:
                held -= sum(x.nbytes for x in a_.rays._grid[3])
        t = acc.terrain_acc
        return (held + (0 if t is None else 24 * len(t._sums))) / 2**20
    peak: dict = {}

    def log(frame):
        m = libc.mallinfo2()
        row = {"frame": frame, **_status(),
               "heap_in_use": (m.uordblks) / 2**20, "heap_free_kept": m.fordblks / 2**20,
               "mmapped": m.hblkhd / 2**20, "arena": m.arena / 2**20,
               "main_top": m.keepcost / 2**20,
               "maxrss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
               "sampled_pts": sum(len(s._h) for s in state.get("samplers", [])),
               "sums": sums_mb()}
        row["in_use_less_sums"] = row["heap_in_use"] - row["sums"]
        row["anon_huge"] = _anon_huge_mb()
        for k, v in row.items():
            peak[k] = max(peak.get(k, 0), v)
        line = {k: round(v, 1) for k, v in row.items()}
        if a.arenas:
            line["arenas"] = _arenas(libc)
        print(json.dumps(line), flush=True)

    def progress(decoded, _total):
        if decoded % a.every == 0 and decoded >= a.from_frame:
            log(decoded)
    import threading

    hwm = {"VmHWM": 0.0, "frame": 0}
    cur = {"frame": 0}
    done = threading.Event()

    def sample():
        # where the high-water mark rises: the frame and what was resident then
        while not done.is_set():
            st = _status()
            if st["VmRSS"] > hwm.get("VmRSS", 0):
                # what the resident memory was made of then: the heap's bytes in use less the
                # map's sums, its free bytes kept, its mmapped blocks, and the self-checks'
                # sampled points' bytes (float32 xyz and a float64 hash each)
                m = libc.mallinfo2()
                try:
                    sums = sums_mb()
                except (TypeError, RuntimeError):  # a block being rebuilt by the walk thread
                    sums = float("nan")
                hwm.update(st, frame=cur["frame"], sums=sums,
                           in_use_less_sums=m.uordblks / 2**20 - sums,
                           heap_free_kept=m.fordblks / 2**20, mmapped=m.hblkhd / 2**20,
                           sampled_mb=20 * sum(len(s._h) for s in state.get("samplers", []))
                           / 2**20)
            done.wait(0.01)
    threading.Thread(target=sample, daemon=True).start()
    orig_progress = progress

    def progress(decoded, _total):  # noqa: F811
        cur["frame"] = decoded
        orig_progress(decoded, _total)
    orig_fin = B.finish_maps

    def fin(*x, **k):
        done.set()
        print(json.dumps({"rss_peak_while_driving": hwm}), flush=True)
        return orig_fin(*x, **k)
    B.finish_maps = fin
    import orchardmap.terrain as T

    def traced(owner, name):
        # the high-water mark and what is resident on entering and leaving a step after the
        # frame loop
        fn = getattr(owner, name)

        def wrap(*x, **k):
            print(json.dumps({"enter": name, **_status()}), flush=True)
            r = fn(*x, **k)
            print(json.dumps({"leave": name, **_status()}), flush=True)
            return r
        setattr(owner, name, wrap)
    traced(B._Accumulate, "close")
    traced(B, "two_pass_check")
    traced(T.TerrainAccumulator, "finish")
    cpu0 = time.process_time()
    B.run_build(a.scan, config=BuildConfig(), map_paths={0.25: a.out}, progress=progress)
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"peak": {k: round(v, 1) for k, v in peak.items()},
                      "cpu_s": round(time.process_time() - cpu0, 2), "utime_s": ru.ru_utime,
                      "stime_s": ru.ru_stime, "minflt": ru.ru_minflt}), flush=True)


if __name__ == "__main__":
    sys.exit(main())
