"""The spray loop: the receiver's NMEA in, one valve message out every cycle, the record kept.

Threads: the :class:`~orchardmap.record.gnss_link.GnssLink` receive thread (the same inputs,
reconnects and warnings as ``orchardmap record``) updates a :class:`ReceiverFeed`; the loop
thread sleeps to each cycle's absolute deadline on the monotonic clock (:class:`Deadlines`),
runs :meth:`~orchardmap.spray.controller.Controller.step` on the newest state, sends the message
and hands the command to the as-applied record. A cycle's own latency (wake → message sent) is
measured every cycle; a cycle whose command is not sent before the next cycle's deadline is a
missed cycle (counted; a late wake sends the newest due command at once rather than a burst).
On stop an all-off command is sent last. :func:`reference_loop` is the same schedule with
empty cycles, the benchmark's measure of what the machine itself misses.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from orchardmap.errors import InputError, NmeaError
from orchardmap.io.nmea import parse_sentence
from orchardmap.record.gnss_link import GnssLink, GnssSpec, parse_gnss_spec
from orchardmap.spray import protocol, realtime
from orchardmap.spray.applied import AppliedLog
from orchardmap.spray.controller import Command, Controller, ReceiverState

__all__ = ["ReceiverFeed", "ValveSpec", "parse_receiver_spec", "parse_valve_spec",
           "ValveOutput", "SprayLoop", "Deadlines", "reference_loop"]

log = logging.getLogger(__name__)

_UDP = re.compile(r"^udp://(?:\[([^\]]*)\]|([^:/]+)):(\d+)/?$")


def parse_receiver_spec(spec: str, baud: int = 115200) -> GnssSpec:
    """``--gnss``: ``tty:DEV[@BAUD]`` or what ``record --gnss`` takes (a device path,
    ``udp://[HOST]:PORT``, ``tcp://HOST:PORT``).

    >>> parse_receiver_spec("tty:/dev/ttyUSB0@921600").describe()
    '/dev/ttyUSB0 @ 921600 baud'
    """
    text = spec.strip()
    if text.startswith("tty:"):
        dev, _, rate = text[4:].partition("@")
        try:
            baud = int(rate) if rate else baud
        except ValueError:
            raise InputError(f"--gnss {spec!r}: baud rate {rate!r} is not a number") from None
        return parse_gnss_spec(dev, baud)
    return parse_gnss_spec(text, baud)


@dataclass(frozen=True)
class ValveSpec:
    """Where the valve messages go: ``udp`` (host, port) or ``serial`` (path, baud)."""

    kind: str
    host: str = ""
    port: int = 0
    path: str = ""
    baud: int = 115200

    def describe(self) -> str:
        if self.kind == "udp":
            return f"udp://{self.host}:{self.port}"
        return f"{self.path} @ {self.baud} baud"


def parse_valve_spec(spec: str) -> ValveSpec:
    """``--valves``: ``udp://HOST:PORT`` or ``tty:DEV[@BAUD]``.

    >>> parse_valve_spec("udp://192.168.1.50:5005")
    ValveSpec(kind='udp', host='192.168.1.50', port=5005, path='', baud=115200)
    """
    text = spec.strip()
    m = _UDP.match(text)
    if m:
        port = int(m.group(3))
        if not 0 < port < 65536:
            raise InputError(f"--valves {spec!r}: port must be 1..65535")
        return ValveSpec("udp", host=m.group(1) or m.group(2), port=port)
    if text.startswith("tty:") and len(text) > 4:
        dev, _, rate = text[4:].partition("@")
        try:
            baud = int(rate) if rate else 115200
        except ValueError:
            raise InputError(f"--valves {spec!r}: baud rate {rate!r} is not a number") from None
        return ValveSpec("serial", path=dev, baud=baud)
    raise InputError(f"--valves {spec!r}: expected udp://HOST:PORT or tty:DEV[@BAUD]")


EPOCH_BURST_S = 0.05
"""Heading and speed sentences this soon after a GGA belong to its epoch (s)."""


class ReceiverFeed:
    """NMEA sentences → the newest :class:`ReceiverState` (GGA starts a new solution; heading
    from HDT/THS and the other heading sentences, speed and course from RMC/VTG; course over
    ground stands in for the heading when no heading sentence came for a second and the
    sprayer moves faster than 0.5 m/s). Sentences that do not parse are counted and reported
    once (``on_event``); the state is replaced whole, so the loop reads it without a lock."""

    def __init__(self, clock: Callable[[], float] = time.monotonic,
                 on_event: Callable[[str, str], None] = lambda level, msg: None) -> None:
        self.clock = clock
        self.on_event = on_event
        self.state: ReceiverState | None = None
        self.sentences = 0
        self.bad = 0
        self._heading = (math.nan, -math.inf)
        self._speed = (math.nan, math.nan, -math.inf)  # speed, course, at

    def on_sentence(self, time_ns: int, src_ip: str, line: bytes) -> None:
        now = self.clock()
        self.sentences += 1
        try:
            s = parse_sentence(line)
        except NmeaError as exc:
            self.bad += 1
            if self.bad == 1:
                self.on_event("warning", f"NMEA that does not parse skipped ({exc}); "
                              "further ones are only counted")
            return
        v = s.values
        hdg = v.get("heading_deg")
        if hdg is not None and math.isfinite(hdg):
            self._heading = (float(hdg), now)
        if s.kind in ("RMC", "VTG"):
            self._speed = (float(v.get("speed_m_s", math.nan)), float(v.get("course_deg",
                                                                           math.nan)), now)
        if s.kind != "GGA":
            # a receiver sends an epoch's heading and speed after its GGA: they complete the
            # solution just made (otherwise it would carry the previous epoch's, 0.1 s older
            # at 10 Hz: while the sprayer speeds up or slows down its flow lags that much)
            st = self.state
            if (st is not None and now - st.t_s <= EPOCH_BURST_S
                    and (hdg is not None or s.kind in ("RMC", "VTG"))):
                heading, speed = self._heading_speed(now)
                self.state = dataclasses.replace(st, heading_deg=heading, speed_m_s=speed)
            return
        lat, lon = v["lat_deg"], v["lon_deg"]
        q = int(v.get("fix_quality", 0))
        if not (math.isfinite(lat) and math.isfinite(lon)):
            q = 0
        heading, speed = self._heading_speed(now)
        self.state = ReceiverState(t_s=now, time_s=float(v["time_of_day_s"]), lat_deg=lat,
                                   lon_deg=lon, heading_deg=heading, speed_m_s=speed,
                                   fix_quality=q)

    def _heading_speed(self, now: float) -> tuple[float, float]:
        speed, course, at_v = self._speed
        if now - at_v > 1.0:
            speed = math.nan
        heading, at_h = self._heading
        if now - at_h > 1.0:
            heading = course if (math.isfinite(speed) and speed > 0.5) else math.nan
        return heading, speed


class ValveOutput:
    """Send valve messages over UDP or a serial line. A failed send is counted and reported
    once; a serial device that disappears is reopened (at most every ``retry_s``), like the
    GNSS link."""

    def __init__(self, spec: ValveSpec, on_event: Callable[[str, str], None],
                 *, retry_s: float = 0.5) -> None:
        self.spec = spec
        self.on_event = on_event
        self.retry_s = retry_s
        self.sent = 0
        self.failed = 0
        self._down = False
        self._next_try = 0.0
        self._handle = None
        if spec.kind == "udp":
            try:
                info = socket.getaddrinfo(spec.host, spec.port, type=socket.SOCK_DGRAM)[0]
            except OSError as exc:
                raise InputError(f"--valves {spec.describe()}: {exc}") from None
            self._addr = info[4]
            self._handle = socket.socket(info[0], socket.SOCK_DGRAM)
        else:
            self._open_serial()

    def _open_serial(self) -> None:
        import serial

        try:
            # non-blocking writes: with a finite write_timeout pyserial raises a timeout after a
            # complete write when the thread was only descheduled past it (a loaded computer),
            # and the port would be closed and reopened for nothing
            self._handle = serial.Serial(self.spec.path, self.spec.baud, timeout=0,
                                         write_timeout=0, exclusive=True)
        except (serial.SerialException, ValueError, OSError) as exc:
            self._handle = None
            self._mark_down(str(exc))

    def _mark_down(self, reason: str) -> None:
        if not self._down:
            self._down = True
            self.on_event("warning", f"valve output {self.spec.describe()} failed ({reason}); "
                          "retrying")

    def send(self, data: bytes) -> bool:
        try:
            if self.spec.kind == "udp":
                self._handle.sendto(data, self._addr)
            else:
                if self._handle is None:
                    now = time.monotonic()
                    if now < self._next_try:
                        self.failed += 1
                        return False
                    self._next_try = now + self.retry_s
                    self._open_serial()
                    if self._handle is None:
                        self.failed += 1
                        return False
                n = self._handle.write(data)
                if n is not None and n < len(data):  # the line's buffer is full: not sent whole
                    self.failed += 1
                    self._mark_down(f"line congested: {n} of {len(data)} bytes written")
                    return False
        except Exception as exc:  # noqa: BLE001 - OSError, pyserial's SerialException types
            self.failed += 1
            if self.spec.kind == "serial":
                self._close()
            self._mark_down(str(exc) or type(exc).__name__)
            return False
        if self._down:
            self._down = False
            self.on_event("info", f"valve output {self.spec.describe()} back")
        self.sent += 1
        return True

    def _close(self) -> None:
        if self._handle is not None:
            try:
                self._handle.close()
            except Exception:  # noqa: BLE001 - closing a vanished device
                pass
        self._handle = None

    def close(self) -> None:
        self._close()


@dataclass
class LoopStats:
    """What the status line shows, updated every cycle."""

    seq: int = 0
    cycles: int = 0
    missed: int = 0
    last: Command | None = None
    cycle_ms: list[float] = field(default_factory=list)  # since the last status line
    # how late each wake was (wake - its deadline): counts in 0.5 ms bins, the last bin
    # everything from LATE_BINS_MS on; and for every cycle with misses, (loop clock s when its
    # command was sent, s from the first missed deadline to then)
    late_hist: np.ndarray = field(default_factory=lambda: np.zeros(LATE_BINS, np.int64))
    late_max_ms: float = 0.0
    # how late each command was sent after the first deadline since the previous send (the
    # same bins): from one period on, the cycle is missed
    sent_hist: np.ndarray = field(default_factory=lambda: np.zeros(LATE_BINS, np.int64))
    missed_at: list[tuple[float, float]] = field(default_factory=list)
    # every cycle sent more than LATE_SPAN_MS after the first deadline since the previous send:
    # (that deadline, s from it to the send); what the benchmark matches with the reference's
    late_spans: list[tuple[float, float]] = field(default_factory=list)
    gc_ms_max: float = 0.0  # the longest young-generation collection between two cycles
    start_margin_ms: float = 0.0  # how long before the first deadline the loop was ready

    def late_percentile_ms(self, q: float) -> float:
        """The ``q``-th percentile of the wake lateness (ms, to the 0.5 ms bin's top, at most the
        largest lateness seen)."""
        c = np.cumsum(self.late_hist)
        if c[-1] == 0:
            return math.nan
        return min((int(np.searchsorted(c, q / 100.0 * c[-1])) + 1) * LATE_BIN_MS,
                   self.late_max_ms)

    def tail(self, ms=(5.0, 10.0, 20.0)) -> dict:
        """``{"wake_gt_5_ms": n, …, "sent_gt_5_ms": n, …}``: the cycles whose wake (and whose
        send, after the first deadline since the previous send) came more than each of ``ms``
        late (to the 0.5 ms bin)."""
        out = {}
        for name, h in (("wake", self.late_hist), ("sent", self.sent_hist)):
            for m in ms:
                out[f"{name}_gt_{m:g}_ms"] = int(h[int(m / LATE_BIN_MS):].sum())
        return out


LATE_BIN_MS = 0.5
LATE_BINS = 200
LATE_SPAN_MS = 2.0


class SprayLoop:
    """Run the controller at ``rate_hz`` between a GNSS link and a valve output.

    Parameters
    ----------
    controller : Controller
    feed : ReceiverFeed
    output : ValveOutput
    record : AppliedLog, optional
    fmt : {"json", "binary"}
    clock : callable
        Monotonic seconds (the feed's clock).
    """

    def __init__(self, controller: Controller, feed: ReceiverFeed, output: ValveOutput,
                 record: AppliedLog | None = None, *, fmt: str = "json",
                 clock: Callable[[], float] = time.monotonic) -> None:
        if fmt not in protocol.FORMATS:
            raise InputError(f"valve format {fmt!r}: use one of {', '.join(protocol.FORMATS)}")
        self.ctrl = controller
        self.feed = feed
        self.out = output
        self.record = record
        self.fmt = fmt
        self.clock = clock
        self.stats = LoopStats()
        self.stop_event = threading.Event()
        self.below: list[str] = []  # the threads run() put below the loop's priority

    def run(self, duration_s: float | None = None,
            on_cycle: Callable[[LoopStats], None] | None = None, *,
            t_start: float | None = None) -> LoopStats:
        """Loop until :meth:`stop` (or ``duration_s``); the last message sent is all off.

        Cycle ``k``'s deadline is ``t_start + k / rate_hz`` (see :class:`Deadlines`; default
        ``t_start``: now, on the loop's clock); the loop sleeps to it, steps the controller,
        sends and records."""
        import sys

        st = self.stats
        encode = protocol.encode
        sched = Deadlines(self.ctrl.period_s, self.clock, st, self.stop_event)
        self.sched = sched  # its t_due / t_wake / t_sent: for a tracing on_cycle
        # A woken loop thread gets the interpreter from a busy one within 0.5 ms instead of
        # 5 ms. The collector is off while the loop runs (see _quiet_gc); its young
        # generations are collected once a second right after a send.
        # under a real-time policy the loop's thread alone at its priority: the receiver's and
        # the libraries' threads (pyarrow's, started when the prescription was read) one below
        self.below = realtime.others_below_loop()
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, 0.0005))
        gc_state = _quiet_gc()
        every = max(int(round(1.0 / self.ctrl.period_s)), 1)
        sched.start(t_start)
        try:
            while sched.sleep(duration_s):
                t0 = sched.t_wake
                cmd = self.ctrl.step(self.feed.state, t0, time.time())
                self.out.send(encode(self.fmt, cmd.time_s, cmd.seq, cmd.flow_l_min, cmd.on))
                t_sent = self.clock()
                sched.sent(t_sent)
                cycle_ms = (t_sent - t0) * 1e3
                st.seq = cmd.seq
                st.last = cmd
                st.cycle_ms.append(cycle_ms)
                if self.record is not None:
                    self.record.add(cmd, cycle_ms)
                if on_cycle is not None:
                    on_cycle(st)
                if st.cycles % every == 0:
                    _young_gc(st, self.clock)
        finally:
            self._all_off()
            _restore_gc(gc_state)
            sys.setswitchinterval(switch)
        if self.record is not None:
            self.record.missed = st.missed
        return st

    def _all_off(self) -> None:
        seq = (self.ctrl.seq + 1) & 0xFFFFFFFF
        self.ctrl.seq = seq
        self.out.send(protocol.encode(self.fmt, time.time(), seq,
                                      np.zeros(self.ctrl.rx.n_sections), False))

    def stop(self) -> None:
        self.stop_event.set()


class Deadlines:
    """The loop's schedule: cycle ``k`` is due at ``t_start + k * period_s`` (computed from the
    start, never accumulated, so the schedule does not drift), and its command must be sent
    before cycle ``k + 1``'s deadline.

    :meth:`sleep` sleeps to the next due deadline (an absolute ``clock_nanosleep`` on the
    monotonic clock where the loop runs on it). A wake past one or more deadlines sends the
    newest due cycle's command at once and the next one on its own deadline (no burst of
    catch-up commands). **Missed cycle**: a cycle whose command was not sent before the next
    cycle's deadline: the cycles skipped by a late wake, and a cycle whose send completed after
    the next deadline. Counted in ``stats.missed``; ``stats.missed_at`` keeps, for each cycle
    with misses, when it was sent and how long after the first missed deadline.

    Used by :class:`SprayLoop` and by :func:`reference_loop` alike."""

    def __init__(self, period_s: float, clock: Callable[[], float], stats: LoopStats,
                 stop_event: threading.Event) -> None:
        self.period_s = float(period_s)
        self.clock = clock
        self.st = stats
        self.stop_event = stop_event
        self.k = 0  # the next cycle to run
        self.k_run = 0  # the cycle being run (after sleep)
        self.t_due = 0.0  # the first deadline since the last send (after sleep)
        self.t_wake = 0.0
        self.t_sent = 0.0
        self._sleep_until = _absolute_sleep() if clock is time.monotonic else None
        self.t_start = math.nan

    def start(self, t_start: float | None = None) -> None:
        """Cycle 0 is due at ``t_start`` (default: now). ``stats.start_margin_ms``: how long
        before its first deadline the loop was ready (negative: after it, the first cycles
        missed)."""
        now = self.clock()
        self.t_start = now if t_start is None else float(t_start)
        self.st.start_margin_ms = (self.t_start - now) * 1e3

    def sleep(self, duration_s: float | None = None) -> bool:
        """Sleep to the next deadline; False when stopped or ``duration_s`` is over."""
        p = self.period_s
        t_due = self.t_start + self.k * p
        if self.stop_event.is_set() or (duration_s is not None
                                        and self.k * p >= duration_s):
            return False
        while True:
            wait = t_due - self.clock()
            if wait <= 0.0:
                break
            if wait > 0.1:  # a long period: stay responsive to stop()
                if self.stop_event.wait(wait - 0.05):
                    return False
            elif self._sleep_until is not None:
                self._sleep_until(t_due)
            else:
                time.sleep(wait)
        t = self.clock()
        st = self.st
        late = t - t_due
        st.late_hist[min(max(int(late * (1e3 / LATE_BIN_MS)), 0), LATE_BINS - 1)] += 1
        if late * 1e3 > st.late_max_ms:
            st.late_max_ms = late * 1e3
        # the newest cycle whose deadline has passed (a late wake skips the ones before it)
        self.k_run = max(self.k, int((t - self.t_start) / p))
        self.t_due = t_due
        self.t_wake = t
        return True

    def sent(self, t_sent: float) -> None:
        """The command of the cycle :meth:`sleep` woke for was sent at ``t_sent``."""
        st = self.st
        self.t_sent = t_sent
        late = t_sent - self.t_due
        st.sent_hist[min(max(int(late * (1e3 / LATE_BIN_MS)), 0), LATE_BINS - 1)] += 1
        if late * 1e3 > LATE_SPAN_MS:
            st.late_spans.append((self.t_due, late))
        missed = self.k_run - self.k
        if t_sent >= self.t_start + (self.k_run + 1) * self.period_s:
            missed += 1
        if missed:
            st.missed += missed
            st.missed_at.append((t_sent, t_sent - self.t_due))
        st.cycles += 1
        self.k = self.k_run + 1


def _absolute_sleep() -> Callable[[float], None] | None:
    """``sleep_until(t)``: ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` to ``t``
    (``time.monotonic`` seconds; the interpreter lock is released while asleep, the
    ``timespec`` is allocated once); None where libc has no such call."""
    import ctypes
    import ctypes.util
    import sys

    if not sys.platform.startswith("linux"):
        return None
    try:
        # the interpreter's own symbols, libc's among them: ctypes.util.find_library runs
        # `ldconfig -p` in a child process, which forked the loop's whole process (at its
        # real-time priority, on its core) between the schedule's start and its first deadline
        fn = ctypes.CDLL(None, use_errno=True).clock_nanosleep
    except (OSError, AttributeError):
        try:
            fn = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True).clock_nanosleep
        except (OSError, AttributeError):
            return None

    class Timespec(ctypes.Structure):
        _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]

    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(Timespec), ctypes.c_void_p]
    fn.restype = ctypes.c_int
    ts = Timespec()
    ref = ctypes.byref(ts)
    clock_monotonic, timer_abstime = time.CLOCK_MONOTONIC, 1

    def sleep_until(t_s: float) -> None:
        ns = int(t_s * 1e9)
        ts.tv_sec, ts.tv_nsec = divmod(ns, 1_000_000_000)
        fn(clock_monotonic, timer_abstime, ref, None)  # EINTR: the caller re-checks the time

    return sleep_until


def _quiet_gc() -> tuple[bool, tuple[int, int, int]]:
    """No automatic collection while the loop runs: the objects alive at its start (modules,
    the prescription) are frozen out of the collector, whose full passes over them took tens
    of milliseconds, and the automatic collection any thread's allocations could start, at
    any moment, is off. Returns what :func:`_restore_gc` puts back."""
    import gc

    state = (gc.isenabled(), gc.get_threshold())
    gc.collect()
    gc.freeze()
    gc.disable()
    return state


def _young_gc(st: LoopStats, clock: Callable[[], float]) -> None:
    """Collect the young generations (what the loop's cycles and the other threads made since
    the last pass: small) in the slack right after a send; the longest pass is kept."""
    import gc

    t = clock()
    gc.collect(1)
    ms = (clock() - t) * 1e3
    if ms > st.gc_ms_max:
        st.gc_ms_max = ms


def _restore_gc(state: tuple[bool, tuple[int, int, int]]) -> None:
    import gc

    gc.unfreeze()
    gc.set_threshold(*state[1])
    if state[0]:
        gc.enable()


def reference_loop(rate_hz: float, duration_s: float, t_start: float | None = None
                   ) -> LoopStats:
    """The spray loop with nothing in its cycles: the same :class:`Deadlines` (sleep to
    absolute deadlines, the same missed-cycle rule), the same collector settings, run in the
    calling thread at its scheduling. What it misses, the machine missed: run beside the spray
    loop (same priority, same cores), it tells the host's stalls from the loop's own.
    ``t_start`` (monotonic s, default now) places its deadlines, e.g. half a period off the
    spray loop's."""
    st = LoopStats()
    stop = threading.Event()
    sched = Deadlines(1.0 / rate_hz, time.monotonic, st, stop)
    gc_state = _quiet_gc()
    every = max(int(round(rate_hz)), 1)
    clock = time.monotonic
    sched.start(t_start)
    try:
        while sched.sleep(duration_s):
            sched.sent(clock())
            if st.cycles % every == 0:
                _young_gc(st, clock)
    finally:
        _restore_gc(gc_state)
    return st


def open_link(spec: GnssSpec, feed: ReceiverFeed, on_event) -> GnssLink:
    """The receive thread for ``spec`` (not started), feeding ``feed``."""
    return GnssLink(spec, feed.on_sentence, on_event)
