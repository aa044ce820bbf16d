"""What stalls the 50 Hz spray loop: a traced short run beside the reference loop.

The benchmark's 50 Hz loop (bench_spray: the whole-orchard prescription, a receiver thread
feeding 10 Hz fixes, a UDP sink, the as-applied record) runs for ``seconds`` with, in its
``on_cycle``, a trace of every cycle: its deadline, wake, send and end (monotonic s), and each
thread's ``/proc/self/task/<tid>/schedstat`` (ns on the CPU, ns waiting on the run queue). A
reference process (:func:`orchardmap.spray.loop.reference_loop`'s schedule, empty cycles, same
scheduling, the same deadlines) records every wake more than 1 ms late. Printed: both loops'
lateness tails (wake and send > 5 / 10 / 20 ms) and, for each spray cycle sent more than
2 ms late, what happened between the previous cycle's end and its send: wake lateness, work
(wake → sent), the loop thread's time on the CPU and on the run queue and its page faults
(minor, major), the other threads' time on the CPU, and the reference's worst lateness (its
send after its deadline) in a cycle overlapping it. And for the whole run: the loop thread's
page faults (and in how many cycles), every thread of the process with its scheduling and
page faults, and the memory system calls (mmap, munmap, mremap, brk, mprotect, madvise) of
each thread, counted by ``perf stat`` where perf is installed
(:func:`bench_spray.perf_memory_start`).

Usage (as root for the real-time variables)::

    ORCHARDMAP_BENCH_SPRAY_REALTIME=50 ORCHARDMAP_BENCH_SPRAY_CPU=1 \
    PYTHONPATH=src python benchmarks/diag_spray_stalls.py 120
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_spray  # noqa: E402

_REFERENCE = r"""
import json, sys, time
from orchardmap.spray import realtime
from orchardmap.spray.loop import Deadlines, LoopStats, _quiet_gc, _restore_gc, _young_gc
import threading
rate_hz, seconds = float(sys.argv[1]), float(sys.argv[2])
if sys.argv[3] == "1":
    realtime._mlockall()
print("ready", flush=True)
t_start = float(sys.stdin.readline())
st = LoopStats()
sched = Deadlines(1.0 / rate_hz, time.monotonic, st, threading.Event())
late = []
gc_state = _quiet_gc()
sched.start(t_start)
clock = time.monotonic
while sched.sleep(seconds):
    t = clock()
    sched.sent(t)
    if t - sched.t_due > 1e-3:
        late.append((sched.t_due, sched.t_wake - sched.t_due, t - sched.t_due))
    if st.cycles % 50 == 0:
        _young_gc(st, clock)
_restore_gc(gc_state)
print(json.dumps({"cycles": st.cycles, "missed": st.missed, "tail": st.tail(),
                  "late": late, "scheduling": realtime.describe_scheduling()}))
"""


class _Threads:
    """Every thread of this process and its schedstat file, read with one ``pread`` each."""

    def __init__(self) -> None:
        names = {t.native_id: t.name for t in threading.enumerate()}
        self.tids = sorted(int(t) for t in os.listdir("/proc/self/task"))
        self.names = [names.get(t, f"tid {t}") for t in self.tids]
        self.fds = [os.open(f"/proc/self/task/{t}/schedstat", os.O_RDONLY) for t in self.tids]
        self.last = np.zeros((len(self.tids), 2), np.int64)

    def read(self, out: np.ndarray) -> None:
        """``out`` (T, 2): ns on the CPU, ns on the run queue, per thread (a thread that has
        ended keeps its last reading)."""
        for i, fd in enumerate(self.fds):
            try:
                a, b, _ = os.pread(fd, 64, 0).split()
            except OSError:
                out[i] = self.last[i]
                continue
            out[i, 0], out[i, 1] = int(a), int(b)
        self.last = out

    def close(self) -> None:
        for fd in self.fds:
            os.close(fd)


def run(seconds: float, rate_hz: float = 50.0, *, with_record: bool = True) -> dict:
    from orchardmap.spray.applied import AppliedLog
    from orchardmap.spray.controller import Controller
    from orchardmap.spray.loop import SprayLoop, ValveOutput, ValveSpec

    sched_desc = bench_spray.scheduling()
    rx = bench_spray._rx()
    n = int(seconds * rate_hz) + 2
    with bench_spray._loopback_drive(rx, seconds) as (port, feed), \
            tempfile.TemporaryDirectory() as tmp:
        log = (AppliedLog(Path(tmp) / "a.parquet", rx.meta["sections"], 1 / rate_hz)
               if with_record else None)
        loop = SprayLoop(Controller(rx, rate_hz=rate_hz), feed,
                         ValveOutput(ValveSpec("udp", "127.0.0.1", port), lambda *a: None), log)
        time.sleep(0.2)
        thr = _Threads()
        times = np.full((n, 4), np.nan)  # due, wake, sent, end
        ss = np.zeros((n, len(thr.tids), 2), np.int64)
        flt = np.zeros((n, 2), np.int64)  # the loop thread's minor, major page faults so far
        k = [0]
        usage, who = resource.getrusage, resource.RUSAGE_THREAD

        def on_cycle(_st):
            i = k[0]
            if i < n:
                s = loop.sched
                times[i] = (s.t_due, s.t_wake, s.t_sent, time.monotonic())
                thr.read(ss[i])
                u = usage(who)
                flt[i] = (u.ru_minflt, u.ru_majflt)
                k[0] = i + 1

        lock = "memory locked" in bench_spray._describe()
        ref = subprocess.Popen([sys.executable, "-c", _REFERENCE, str(rate_hz), str(seconds),
                                "1" if lock else "0"], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)
        assert ref.stdout.readline().strip() == "ready"
        perf = bench_spray.perf_memory_start(os.getpid())
        t_start = time.monotonic() + 0.5
        ref.stdin.write(f"{t_start!r}\n")
        ref.stdin.flush()
        threads0 = bench_spray.thread_table()
        counting = bench_spray.perf_memory_switch(perf, True)
        load0 = os.getloadavg()
        st = loop.run(seconds, on_cycle, t_start=t_start)
        load1 = os.getloadavg()
        counting = bench_spray.perf_memory_switch(perf, False) and counting
        memory = bench_spray.perf_memory_stop(perf)
        memory = memory if counting else None
        threads = bench_spray.thread_faults(threads0, bench_spray.thread_table())
        if log is not None:
            log.close()
        out, _ = ref.communicate(timeout=60)
        rl = json.loads(out.splitlines()[-1])
        thr.close()
    m = k[0]
    times, ss, flt = times[:m], ss[:m], flt[:m]
    main = thr.tids.index(threading.main_thread().native_id)
    ref = np.array(rl["late"] or [(np.nan, np.nan, np.nan)], np.float64)
    rows = []
    for i in range(m):
        due, wake, sent, _ = times[i]
        if sent - due <= 2e-3:
            continue
        d = (ss[i] - ss[max(i - 1, 0)]) / 1e6
        f = flt[i] - flt[max(i - 1, 0)]
        others = {thr.names[j]: round(float(d[j, 0]), 2) for j in range(len(thr.tids))
                  if j != main and d[j, 0] > 0.05}
        # the reference's late cycles whose span [deadline, sent] overlaps this one's
        hit = (ref[:, 0] <= sent) & (ref[:, 0] + ref[:, 2] >= due)
        r = (None, float(ref[hit, 2].max())) if hit.any() else None
        rows.append({"due_s": round(due - t_start, 3), "wake_late_ms": round(1e3 * (wake - due), 2),
                     "work_ms": round(1e3 * (sent - wake), 2),
                     "loop_cpu_ms": round(float(d[main, 0]), 2),
                     "loop_runqueue_ms": round(float(d[main, 1]), 2),
                     "loop_faults": [int(f[0]), int(f[1])],
                     "others_cpu_ms": others,
                     "reference_late_ms": None if r is None else round(1e3 * r[1], 2)})
    own = [r for r in rows if r["reference_late_ms"] is None]
    busy = [r for r in own if any(v > 1.0 for v in r["others_cpu_ms"].values())]
    summary = {"spray_sent_gt_2_ms": len(rows), "not_late_in_reference": len(own),
               "of_those_another_thread_ran_gt_1_ms": len(busy),
               "their_worst_sent_late_ms": max((r["wake_late_ms"] + r["work_ms"] for r in busy),
                                               default=0.0),
               "others_worst_sent_late_ms": max((r["wake_late_ms"] + r["work_ms"] for r in own
                                                 if r not in busy), default=0.0)}
    return {"scheduling": sched_desc, "own_late": summary, "seconds": seconds,
            "record": with_record,
            "load": (load0, load1), "spray": {"cycles": st.cycles, "missed": st.missed,
                                              "tail": st.tail()},
            "reference": {"cycles": rl["cycles"], "missed": rl["missed"], "tail": rl["tail"]},
            "threads": thr.names, "late_cycles": rows,
            # the loop thread's page faults while it ran (minor, major: each cycle's since the
            # previous one's end), every thread's scheduling and faults, the memory calls
            "loop_faults": {"minor": int(flt[-1, 0] - flt[0, 0]) if m else 0,
                            "major": int(flt[-1, 1] - flt[0, 1]) if m else 0,
                            "cycles_with_faults": int(np.count_nonzero(
                                np.diff(flt, axis=0).sum(axis=1))) if m > 1 else 0},
            "memory": bench_spray.memory_text(threads, memory), "below_loop": loop.below,
            "memory_syscalls": memory}


if __name__ == "__main__":
    secs = float(sys.argv[1]) if len(sys.argv) > 1 else 60.0
    res = run(secs, with_record="--no-record" not in sys.argv)
    print(json.dumps({k: v for k, v in res.items() if k != "late_cycles"}, indent=1))
    for r in res["late_cycles"]:
        print(json.dumps(r))
