"""Spray loop cycle cost with a whole-orchard-sized prescription, one core.

The prescription is synthetic but of a whole orchard's size: 40 alleys 4 m apart, both
directions, 300 m rows at 0.25 m (1200 windows), 16 nozzles, random flows with 30 % off. A
cycle is what the loop does every period: the controller step (fail-safe checks, extrapolation,
lookup), the JSON encoding, a UDP send to 127.0.0.1 and the as-applied record (Parquet + CSV).
The reference in the same run is the bare minimum a cycle must do anyway: encoding a fixed
message and the same UDP send. Then the real loop runs paced at 20 Hz for
``ORCHARDMAP_BENCH_SPRAY_20HZ_S`` seconds (default: as the 50 Hz run) and at 50 Hz for
``ORCHARDMAP_BENCH_SPRAY_S`` seconds (default 20; 60 for development, 600 for the 10-minute
figure) with a receiver thread parsing 10 Hz NMEA (GGA, HDT, RMC through
``ReceiverFeed.on_sentence``, as the receive thread does); missed cycles are counted by the loop
(a cycle whose command was not sent before the next cycle's deadline, docs/spray.md).

Beside the 50 Hz loop, in the same run, a reference process runs
:func:`orchardmap.spray.loop.reference_loop`: the same absolute-deadline schedule with nothing
in its cycles, at the same scheduling (it inherits the policy, priority and cores). Its misses
are the machine's; the rows give the spray loop's misses, the reference's, both loops' lateness
tails (cycles woken and sent more than 5, 10, 20 ms late), how many of the spray loop's late
cycles overlapped a reference cycle sent more than 2 ms late, and how many of each had
hypervisor steal on the core (``/proc/stat``, sampled every 5 ms by a third process at normal
priority), with the load average before and after. A last row gives the loop's process
during the 50 Hz run: its memory system calls (mmap, munmap, mremap, brk, mprotect, madvise),
thread by thread, counted by ``perf stat`` where perf is installed, and every thread's
scheduling and page faults (``/proc/self/task``).

``ORCHARDMAP_BENCH_SPRAY_REALTIME=50`` puts the benchmark under SCHED_FIFO 50 with its memory
locked (:func:`orchardmap.spray.realtime.enter_realtime`, what ``spray --realtime`` does) and
``ORCHARDMAP_BENCH_SPRAY_CPU=1`` pins it to core 1 (the sprayer computer's deployment: real-time
priority on a core of its own). The rows name the scheduling the process ran under.
Targets (issue): p99 <= 5 ms per cycle at 20 Hz; no missed cycle in 10 minutes at 50 Hz.
Run: ``python benchmarks/run.py spray``; the 10-minute figure::

    ORCHARDMAP_BENCH_SPRAY_S=600 ORCHARDMAP_BENCH_SPRAY_20HZ_S=60 \
    ORCHARDMAP_BENCH_SPRAY_REALTIME=50 ORCHARDMAP_BENCH_SPRAY_CPU=1 \
    PYTHONPATH=src python benchmarks/run.py spray
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

N_CYCLES = 20_000
N_ALLEYS, N_WIN, N_SEC = 40, 1200, 16


def _rx():
    from orchardmap.prescription import Prescription

    g = np.random.default_rng(0)
    table = g.uniform(0.6, 3.2, (N_ALLEYS, 2, N_WIN, N_SEC))
    table[g.random(table.shape) < 0.3] = 0.0
    alleys = 2.0 + 4.0 * np.arange(N_ALLEYS)
    meta = {"origin": {"lat": 45.0, "lon": 7.0, "h": 300.0}, "row_angle_deg": 20.0,
            "alleys_x_m": alleys.tolist(), "directions": [1, -1], "y0_m": 0.0,
            "step_m": 0.25, "n_windows": N_WIN, "row_spacing_m": 4.0,
            "boundary_xy_m": [[0, 0], [4 * N_ALLEYS, 0], [4 * N_ALLEYS, 300], [0, 300]],
            "lever_arm_y_m": -3.6, "latency_s": 0.3, "planned_speed_m_s": 1.5,
            "dose": "volume", "valve": "on-off", "flow_min_l_min": [0.6] * N_SEC,
            "flow_max_l_min": [3.2] * N_SEC, "below_min": "off",
            "sections": [f"{s} {n + 1}" for s in ("left", "right") for n in range(8)]}
    return Prescription(table, meta)


def _states(rx, n: int, rate_hz: float):
    """A fix every 2nd cycle along the alleys, both directions, 1.5 m/s."""
    from orchardmap.geo.frames import row2geodetic
    from orchardmap.spray.controller import ReceiverState

    t = np.arange(n) / rate_hz
    t_fix = np.floor(t * 10) / 10
    y = (5.0 + 1.5 * t_fix) % 290
    x = rx.alleys_x[(np.arange(n) // 4000) % N_ALLEYS]
    o = rx.meta["origin"]
    lat, lon, _ = row2geodetic(x, y, 0.0, o["lat"], o["lon"], o["h"], rx.theta)
    out, prev = [], None
    for k in range(n):
        if prev is None or t_fix[k] != prev.time_s:
            prev = ReceiverState(float(t_fix[k]), float(t_fix[k]), float(lat[k]), float(lon[k]),
                                 rx.theta, 1.5, 4)
        out.append(prev)
    return t, out


def _cycles(rx, tmp: Path):
    from orchardmap.spray import protocol
    from orchardmap.spray.applied import AppliedLog
    from orchardmap.spray.controller import Controller

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    addr = sink.getsockname()
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t, states = _states(rx, N_CYCLES, 20.0)
    ctrl = Controller(rx, rate_hz=20.0)
    log = AppliedLog(tmp / "applied.parquet", rx.meta["sections"], 0.05)
    ours = np.empty(N_CYCLES)
    ref = np.empty(N_CYCLES)
    fixed = np.full(N_SEC, 1.234)
    clock = time.perf_counter
    on = 0
    for k in range(N_CYCLES):
        c0 = clock()
        cmd = ctrl.step(states[k], float(t[k]), 1.7e9 + t[k])
        out.sendto(protocol.encode_json(cmd.time_s, cmd.seq, cmd.flow_l_min, cmd.on), addr)
        ours[k] = clock() - c0
        log.add(cmd, ours[k] * 1e3)
        ours[k] = clock() - c0
        on += cmd.on
        c0 = clock()
        out.sendto(protocol.encode_json(1.7e9, k, fixed, True), addr)
        ref[k] = clock() - c0
        if k % 64 == 0:
            try:
                while True:
                    sink.recv(65535)
            except BlockingIOError:
                pass
    log.close()
    sink.close()
    out.close()
    return ours * 1e3, ref * 1e3, on / N_CYCLES


def _paced(rx, seconds: float, rate_hz: float = 50.0, reference: bool = False):
    from orchardmap.spray.applied import AppliedLog
    from orchardmap.spray.controller import Controller
    from orchardmap.spray.loop import SprayLoop, ValveOutput, ValveSpec

    with _loopback_drive(rx, seconds) as (port, feed), tempfile.TemporaryDirectory() as tmp:
        log = AppliedLog(Path(tmp) / "a.parquet", rx.meta["sections"], 1 / rate_hz)
        loop = SprayLoop(Controller(rx, rate_hz=rate_hz), feed,
                         ValveOutput(ValveSpec("udp", "127.0.0.1", port), lambda *a: None), log)
        # the reference's deadlines are the loop's own: a stall of the machine that makes one
        # miss a cycle makes the other miss the same one
        ref = _start_reference(rate_hz, seconds) if reference else None
        sampler = _steal_sampler(seconds + 3.0, Path(tmp) / "steal.json")
        perf = perf_memory_start(os.getpid()) if reference else None
        # the first deadline once everything is started (a deadline passed while the
        # reference process was still importing was the spray loop's first, false, miss)
        t_start = time.monotonic() + 0.5 if reference else None
        if ref is not None:
            ref.stdin.write(f"{t_start!r}\n")
            ref.stdin.flush()
        threads0 = thread_table()
        counting = perf_memory_switch(perf, True)
        load0 = os.getloadavg()
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        st = loop.run(seconds, t_start=t_start)
        threads1 = thread_table()
        if ref is not None:
            # Both loops' schedules are over: out of their real-time class before anything
            # else. Each loop's wind-down (this process's record and counters, the
            # reference's exit with its locked memory unmapped) at the loops' priority on
            # their core could hold the other's last cycle (a quiet 10-minute run's only miss
            # was the spray loop's last cycle, 28.1 ms late at 599.98 s).
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        load1 = os.getloadavg()
        counting = perf_memory_switch(perf, False) and counting
        # the loop's process during the run: (where perf can count them) its memory system
        # calls, thread by thread, and its threads' scheduling and page faults
        summ_memory = perf_memory_stop(perf)  # stopped and cleaned up even if it never acked
        if not counting:
            summ_memory = None
        summ_threads = thread_faults(threads0, threads1)
        summ = log.close()
        summ["load"] = (load0, load1)
        summ["threads"] = summ_threads
        summ["below"] = loop.below
        summ["t_start"] = t_start if t_start is not None else math.nan
        summ["memory_syscalls"] = summ_memory
        samples = None
        if sampler is not None:
            sampler.wait()
            try:
                samples = json.loads((Path(tmp) / "steal.json").read_text())
            except (OSError, ValueError):
                samples = None
        if ref is not None:
            out, _ = ref.communicate(timeout=30)
            summ["reference"] = json.loads(out.splitlines()[-1])
    if ref is not None:
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError:
            pass
    summ["stolen"] = _stolen(st.missed_at, samples)
    summ["steal_samples"] = samples
    return st, summ


@contextlib.contextmanager
def _loopback_drive(rx, seconds: float):
    """The paced loop's surroundings over loopback: a UDP valve sink on 127.0.0.1 drained by a
    thread, and a :class:`ReceiverFeed` fed the drive's NMEA by another (:func:`_nmea_feeder`).
    Yields (sink port, feed); stops both threads and closes the sink on exit."""
    from orchardmap.spray.loop import ReceiverFeed

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(0.2)
    feed = ReceiverFeed()
    stop = threading.Event()
    feeder = _nmea_feeder(rx, feed, seconds, stop)

    def drain():
        while not stop.is_set():
            try:
                sink.recv(65535)
            except TimeoutError:
                continue

    ths = [threading.Thread(target=f, name=f.__name__, daemon=True) for f in (feeder, drain)]
    for th in ths:
        th.start()
    try:
        yield sink.getsockname()[1], feed
    finally:
        stop.set()
        for th in ths:
            th.join(1)
        sink.close()


def _nmea_feeder(rx, feed, seconds: float, stop: threading.Event):
    """A receiver thread's body: every 0.1 s a GGA, HDT and RMC along :func:`_states`'s track,
    as text through :meth:`ReceiverFeed.on_sentence` (the NMEA parse a receive thread does in
    the loop's process, on its interpreter lock)."""
    from orchardmap.io import nmea_write

    _, states = _states(rx, int(seconds * 10) + 20, 10.0)
    lines = [[x.encode() for x in (
        nmea_write.gga(1.7e9 + s.time_s, s.lat_deg, s.lon_deg, 300.0, 0.0, 4, 20, 0.7),
        nmea_write.hdt(s.heading_deg),
        nmea_write.rmc(1.7e9 + s.time_s, s.lat_deg, s.lon_deg, s.speed_m_s, s.heading_deg))]
        for s in states]

    def feeder():
        t0 = time.monotonic()
        for k, epoch in enumerate(lines):
            if stop.wait(max(0.0, t0 + 0.1 * k - time.monotonic())):
                return
            for line in epoch:
                feed.on_sentence(time.time_ns(), "", line)

    return feeder


_REFERENCE = r"""
import json, os, sys, time
from orchardmap.spray import realtime
from orchardmap.spray.loop import reference_loop
rate_hz, seconds = float(sys.argv[1]), float(sys.argv[2])
if sys.argv[3] == "1":
    realtime._mlockall()
print("ready", flush=True)
t_start = float(sys.stdin.readline())
st = reference_loop(rate_hz, seconds, t_start)
scheduling = realtime.describe_scheduling()
os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # its exit below the loops
print(json.dumps({"cycles": st.cycles, "missed": st.missed, "missed_at": st.missed_at,
                  "late_p99_ms": st.late_percentile_ms(99), "late_max_ms": st.late_max_ms,
                  "tail": st.tail(), "late": st.late_spans,
                  "gc_ms_max": st.gc_ms_max, "start_margin_ms": st.start_margin_ms,
                  "scheduling": scheduling}))
"""


def _start_reference(rate_hz: float, seconds: float):
    """The reference loop in its own process (the same policy, priority and cores as this
    thread, inherited; memory locked if this process's is), started and ready: its first
    deadline (monotonic s) is the line then written to its stdin."""
    import subprocess
    import sys

    lock = "memory locked" in _describe()
    proc = subprocess.Popen([sys.executable, "-c", _REFERENCE, str(rate_hz), str(seconds),
                             "1" if lock else "0"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    if proc.stdout.readline().strip() != "ready":
        raise RuntimeError("the reference loop did not start")
    return proc


_SAMPLER = r"""
import json, os, sys, time
os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # not the loop's real-time class
os.sched_setaffinity(0, range(os.cpu_count()))
line, seconds, out = sys.argv[1], float(sys.argv[2]), sys.argv[3]
f = open("/proc/stat")
rows = []
t_end = time.monotonic() + seconds
while time.monotonic() < t_end:
    f.seek(0)
    for text in f:
        parts = text.split()
        if parts[0] == line:
            rows.append((time.monotonic(), int(parts[8])))  # steal, in clock ticks
            break
    time.sleep(0.005)
json.dump({"hz": os.sysconf("SC_CLK_TCK"), "rows": rows}, open(out, "w"))
"""


def _steal_sampler(seconds: float, out: Path):
    """A process sampling the hypervisor's steal time of the loop's core (its ``/proc/stat``
    line; the whole machine's when the process may run on several cores) every 5 ms, at normal
    priority, on the monotonic clock the loop uses; None where there is no /proc/stat."""
    import subprocess
    import sys

    if not Path("/proc/stat").is_file():
        return None
    cores = sorted(os.sched_getaffinity(0))
    line = f"cpu{cores[0]}" if len(cores) == 1 else "cpu"
    return subprocess.Popen([sys.executable, "-c", _SAMPLER, line, str(seconds), str(out)])


_POLICIES = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR",
                                          "SCHED_BATCH", "SCHED_IDLE") if hasattr(os, n)}
MEMORY_SYSCALLS = ("mmap", "munmap", "mremap", "brk", "mprotect", "madvise")


def thread_table() -> dict[int, dict]:
    """Every thread of this process now: ``{tid: {"name", "sched", "minflt", "majflt"}}``
    (the Python thread's name where there is one, else the kernel's ``comm``; policy,
    priority and cores; minor and major page faults so far, ``/proc/self/task/<tid>/stat``).
    Empty where there is no ``/proc``."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    out = {}
    try:
        tids = sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                text = f.read()
            with open(f"/proc/self/task/{tid}/comm") as f:
                comm = f.read().strip()
            pol = os.sched_getscheduler(tid)
            prio = os.sched_getparam(tid).sched_priority
            cores = ",".join(str(c) for c in sorted(os.sched_getaffinity(tid)))
        except OSError:  # the thread ended meanwhile
            continue
        fields = text[text.rindex(")") + 2:].split()
        name = _POLICIES.get(pol, str(pol))
        out[tid] = {"name": names.get(tid, comm),
                    "sched": f"{name} {prio}, cores {cores}" if prio else f"{name}, cores {cores}",
                    "minflt": int(fields[7]), "majflt": int(fields[9])}
    return out


def thread_faults(before: dict, after: dict) -> list[dict]:
    """The threads alive at the end, each with its scheduling and the minor and major page
    faults it took between the two :func:`thread_table` readings (a thread started between
    them counts from 0, marked ``new``)."""
    out = []
    for tid, a in after.items():
        b = before.get(tid)
        out.append({"name": a["name"], "sched": a["sched"],
                    "minflt": a["minflt"] - (b["minflt"] if b else 0),
                    "majflt": a["majflt"] - (b["majflt"] if b else 0), "new": b is None})
    return out


def perf_memory_start(pid: int):
    """``perf stat`` ready to count, thread by thread, the memory system calls (mmap, munmap,
    mremap, brk, mprotect, madvise: each takes the process's ``mmap_lock`` for writing) and the
    page faults of process ``pid``, its events off until :func:`perf_memory_switch` turns them
    on; at normal priority on every core (it inherits the caller's real-time class). None where
    perf is missing or cannot attach."""
    import shutil
    import subprocess

    exe = shutil.which("perf")
    if exe is None:
        return None
    out = tempfile.NamedTemporaryFile("w+", suffix=".perf.csv", delete=False)
    out.close()
    events = [f"syscalls:sys_enter_{s}" for s in MEMORY_SYSCALLS] + ["major-faults",
                                                                     "minor-faults"]
    ctl_r, ctl_w = os.pipe()
    ack_r, ack_w = os.pipe()
    try:
        proc = subprocess.Popen([exe, "stat", "-x,", "--per-thread", "-D", "-1", "--control",
                                 f"fd:{ctl_r},{ack_w}", "-e", ",".join(events), "-p", str(pid),
                                 "-o", out.name], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                pass_fds=(ctl_r, ack_w))
    except OSError:
        proc = None
    os.close(ctl_r)
    os.close(ack_w)
    if proc is not None:
        try:
            os.sched_setscheduler(proc.pid, os.SCHED_OTHER, os.sched_param(0))
            os.sched_setaffinity(proc.pid, range(os.cpu_count() or 1))
        except (OSError, AttributeError):
            pass
        time.sleep(0.3)  # attached
    if proc is None or proc.poll() is not None:
        os.close(ctl_w)
        os.close(ack_r)
        os.unlink(out.name)
        return None
    return proc, out.name, ctl_w, ack_r


def perf_memory_switch(handle, on: bool) -> bool:
    """Turn :func:`perf_memory_start`'s counting on or off (waits for perf's
    acknowledgement, at most 2 s); False when perf did not acknowledge."""
    import select

    if handle is None:
        return False
    _, _, ctl_w, ack_r = handle
    try:
        os.write(ctl_w, b"enable\n" if on else b"disable\n")
        if not select.select([ack_r], [], [], 2.0)[0]:
            return False
        return os.read(ack_r, 16).startswith(b"ack")
    except OSError:
        return False


def perf_memory_stop(handle) -> dict | None:
    """Stop perf; what it counted while on: ``{"total": {event: n}, "threads": {"comm-tid":
    {event: n}}}`` (events ``mmap`` … ``madvise``, ``major-faults``, ``minor-faults``; only
    threads with a count); None when nothing was counted."""
    import signal

    if handle is None:
        return None
    proc, path, ctl_w, ack_r = handle
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=10)
    except Exception:  # noqa: BLE001 - a perf that does not stop is killed, nothing counted
        proc.kill()
        proc.wait()
    os.close(ctl_w)
    os.close(ack_r)
    try:
        text = Path(path).read_text()
    finally:
        os.unlink(path)
    total: dict[str, int] = {}
    threads: dict[str, dict[str, int]] = {}
    for line in text.splitlines():
        parts = line.split(",")
        if len(parts) < 4 or not parts[1].strip().isdigit():
            continue
        who, n, event = parts[0], int(parts[1]), parts[3].removeprefix("syscalls:sys_enter_")
        total[event] = total.get(event, 0) + n
        if n:
            threads.setdefault(who, {})[event] = n
    return {"total": total, "threads": threads} if total else None


def memory_text(threads: list[dict], memory: dict | None) -> str:
    """One line: every thread's scheduling and page faults during the run, and the memory
    system calls counted by perf (or that perf was not available)."""
    th = "; ".join(f"{t['name']}{' (new)' if t['new'] else ''} [{t['sched']}] "
                   f"{t['minflt']} minor / {t['majflt']} major faults" for t in threads)
    if memory is None:
        sys_text = "memory system calls not counted (no perf)"
    else:
        tot = memory["total"]
        calls = sum(tot.get(s, 0) for s in MEMORY_SYSCALLS)
        per = ", ".join(f"{who}: " + " ".join(f"{e} {n}" for e, n in ev.items())
                        for who, ev in memory["threads"].items()) or "none"
        sys_text = (f"memory system calls (perf: {' '.join(MEMORY_SYSCALLS)}) {calls} in all, "
                    f"by thread: {per}")
    return f"threads of the loop's process during the run: {th}; {sys_text}"


def _stolen(missed_at, samples: dict | None) -> tuple[int, float]:
    """(late cycles, ``(sent s, s since the first missed deadline)``, during which the
    hypervisor took time from the loop's core, that core's steal as a share of the run's
    time)."""
    if not samples or len(samples["rows"]) < 2:
        return 0, math.nan
    t, ticks = (np.array(c, np.float64) for c in zip(*samples["rows"], strict=True))
    n = 0
    for t_sent, late_s in missed_at:
        a = max(int(np.searchsorted(t, t_sent - late_s - 0.01, side="right")) - 1, 0)
        b = min(int(np.searchsorted(t, t_sent + 0.01)), t.size - 1)
        n += ticks[b] > ticks[a]
    share = (ticks[-1] - ticks[0]) / samples["hz"] / (t[-1] - t[0])
    return int(n), float(share)


def _overlaps(missed_at, spans, tol_s: float) -> np.ndarray:
    """For each of ``missed_at``'s late spans ``[sent - late, sent]``, whether it overlaps
    (within ``tol_s``) one of the other loop's ``spans`` ``(deadline, late)``,
    ``[deadline, deadline + late]`` (its cycles sent more than 2 ms late: a stall that starts
    during a spray cycle's work reaches the reference, asleep then, only as a late wake at the
    next deadline). (n,) bool."""
    o = np.array(spans or [(math.inf, 0.0)], np.float64)
    o_start, o_end = o[:, 0], o[:, 0] + o[:, 1]
    return np.array([bool(np.any((o_start - tol_s <= t_sent) & (t_sent - late_s <= o_end + tol_s)))
                     for t_sent, late_s in missed_at], bool)


def _coincide(missed_at, spans, tol_s: float) -> int:
    """How many of ``missed_at``'s late spans overlap one of ``spans`` (:func:`_overlaps`)."""
    return int(np.count_nonzero(_overlaps(missed_at, spans, tol_s)))


def _own(missed_at, spans, tol_s: float, t_start: float) -> list[tuple[float, float]]:
    """``missed_at``'s late cycles that overlap none of ``spans`` (:func:`_overlaps`):
    (s from the first deadline to the missed deadline, ms from it to the send)."""
    hit = _overlaps(missed_at, spans, tol_s)
    return [(round(t_sent - late_s - t_start, 2), round(1e3 * late_s, 1))
            for (t_sent, late_s), h in zip(missed_at, hit, strict=True) if not h]


def _tail(t: dict) -> str:
    return ", ".join(f"{t[f'{k}_gt_{m}_ms']}" for k in ("wake", "sent") for m in (5, 10, 20))


def _describe() -> str:
    from orchardmap.spray.realtime import describe_scheduling

    return describe_scheduling()


def scheduling() -> str:
    """How this process is scheduled: policy, priority or nice, allowed cores, memory locked;
    entering real-time first if ``ORCHARDMAP_BENCH_SPRAY_REALTIME`` asks (a problem is
    printed and the benchmark goes on as it can)."""
    prio = os.environ.get("ORCHARDMAP_BENCH_SPRAY_REALTIME")
    cpu = os.environ.get("ORCHARDMAP_BENCH_SPRAY_CPU")
    if prio or cpu:
        import sys

        from orchardmap.spray.realtime import enter_realtime

        if prio:
            for msg in enter_realtime(int(prio), int(cpu) if cpu else None).problems:
                print(f"bench_spray: {msg}", file=sys.stderr)
        else:
            os.sched_setaffinity(0, {int(cpu)})
    return _describe()


def _load(pair) -> str:
    (a, b) = pair
    return (f"load average {a[0]:.2f} / {a[1]:.2f} / {a[2]:.2f} before, {b[0]:.2f} / "
            f"{b[1]:.2f} / {b[2]:.2f} after (1 / 5 / 15 min, 2 cores)")


def rows() -> list[dict]:
    sched = scheduling()
    rx = _rx()
    with tempfile.TemporaryDirectory() as tmp:
        ours, ref, on = _cycles(rx, Path(tmp))
    p99, p99_ref = float(np.percentile(ours, 99)), float(np.percentile(ref, 99))
    seconds = float(os.environ.get("ORCHARDMAP_BENCH_SPRAY_S", "20"))
    seconds_20 = float(os.environ.get("ORCHARDMAP_BENCH_SPRAY_20HZ_S", str(seconds)))
    st20, summ20 = _paced(rx, seconds_20, 20.0)
    st50, summ50 = _paced(rx, seconds, 50.0, reference=True)
    p99_20 = summ20["cycle_ms"]["p99"]
    stolen50, steal50 = summ50["stolen"]
    rl = summ50["reference"]
    ref_stolen, _ = _stolen(rl["missed_at"], summ50["steal_samples"])
    n_late, n_ref_late = len(st50.missed_at), len(rl["missed_at"])
    at_ref = _coincide(st50.missed_at, rl["late"], 0.001)
    own = _own(st50.missed_at, rl["late"], 0.001, summ50["t_start"])
    ref_at_spray = _coincide(rl["missed_at"], st50.late_spans, 0.001)
    tails = (f"lateness tail, cycles woken / sent > 5, 10, 20 ms late: spray loop "
             f"{_tail(st50.tail())}; reference loop {_tail(rl['tail'])}")
    load = _load(summ50["load"])
    mem50 = summ50["memory_syscalls"]
    return [
        {"figure": f"spray cycle back to back, {N_CYCLES} cycles, {N_ALLEYS}x{N_WIN}x{N_SEC} "
                   f"prescription, {on:.0%} on: p99 (p50 {np.median(ours):.3f} ms against "
                   f"{np.median(ref):.3f} ms) [{sched}]",
         "value": p99, "unit": "ms",
         "reference": f"encode + UDP send alone p99 {p99_ref:.3f} ms", "ratio": p99 / p99_ref},
        {"figure": f"spray loop paced at 20 Hz for {seconds_20:g} s: cycle p99 (target <= 5 ms)"
                   f" [{sched}]",
         "value": p99_20, "unit": "ms",
         "reference": f"encode + UDP send alone p99 {p99_ref:.3f} ms (back to back); "
                      f"cycle max {summ20['cycle_ms']['max']:.3f} ms, {st20.missed} missed of "
                      f"{st20.cycles}",
         "ratio": p99_20 / p99_ref},
        {"figure": f"spray loop paced at 50 Hz for {seconds:g} s: missed cycles (target 0 "
                   f"in 600 s) [{sched}]", "value": st50.missed, "unit": "cycles",
         "reference": f"reference loop (the same deadlines, empty cycles, same scheduling, "
                      f"same run, at the same time) missed {rl['missed']} ({rl['cycles']} "
                      f"cycles run) [{rl['scheduling']}]; {tails}; "
                      f"spray loop {st50.cycles} cycles run, cycle p99 "
                      f"{summ50['cycle_ms']['p99']:.3f} ms, max "
                      f"{summ50['cycle_ms']['max']:.3f} ms; wake late p99 "
                      f"{st50.late_percentile_ms(99):.1f} ms, p99.9 "
                      f"{st50.late_percentile_ms(99.9):.1f} ms, max {st50.late_max_ms:.1f} ms "
                      f"(reference max {rl['late_max_ms']:.1f} ms); young collection max "
                      f"{st50.gc_ms_max:.2f} ms; {load}",
         "ratio": st50.missed / rl["missed"] if rl["missed"] else ""},
        {"figure": f"spray loop paced at 50 Hz for {seconds:g} s: late cycles (with misses) "
                   f"while the reference loop was on time (its own) [{sched}]",
         "value": n_late - at_ref, "unit": "late cycles",
         "reference": f"{n_late} late cycles ({st50.missed} missed) in the spray loop, "
                      f"{at_ref} of them while the reference was > 2 ms late (same deadlines; "
                      f"it had {n_ref_late} late cycles, {rl['missed']} missed; {ref_at_spray} "
                      f"of those while the spray loop was > 2 ms late); the spray loop's own "
                      f"(s from the first deadline, ms from the missed deadline to the send): "
                      f"{own or 'none'}; ready {st50.start_margin_ms:.0f} ms before its first "
                      f"deadline (reference {rl.get('start_margin_ms', math.nan):.0f} ms); "
                      f"{tails}",
         "ratio": (n_late - at_ref) / n_late if n_late else ""},
        {"figure": f"spray loop paced at 50 Hz for {seconds:g} s: late cycles with no "
                   f"hypervisor steal on the loop's core [{sched}]",
         "value": n_late - stolen50, "unit": "late cycles",
         "reference": f"{stolen50} of the spray loop's {n_late} late cycles and {ref_stolen} of "
                      f"the reference's {n_ref_late} while the hypervisor took the core "
                      f"(/proc/stat steal); steal {100 * steal50:.1f} % of the core's time in "
                      f"the run; {load}",
         "ratio": (n_late - stolen50) / n_late if n_late else ""},
        {"figure": f"spray loop paced at 50 Hz for {seconds:g} s: memory system calls "
                   f"(mmap, munmap, mremap, brk, mprotect, madvise) in the loop's process "
                   f"during the run [{sched}]",
         "value": ("not counted" if mem50 is None else
                   sum(mem50["total"].get(c, 0) for c in MEMORY_SYSCALLS)),
         "unit": "calls",
         "reference": f"{memory_text(summ50['threads'], mem50)}; put one priority below the "
                      f"loop at its start: {', '.join(summ50['below']) or 'none'}; page "
                      f"faults of the whole "
                      f"process {sum(t['minflt'] for t in summ50['threads'])} minor, "
                      f"{sum(t['majflt'] for t in summ50['threads'])} major; {st50.missed} "
                      f"missed",
         "ratio": ""},
    ]

if __name__ == "__main__":
    for r in rows():
        print(r)
