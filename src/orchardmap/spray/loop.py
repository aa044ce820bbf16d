"""The spray loop: the receiver's NMEA in, one valve message out every cycle, the record kept.

Threads: the :class:`~orchardmap.record.gnss_link.GnssLink` receive thread (the same inputs,
reconnects and warnings as ``orchardmap record``) updates a :class:`ReceiverFeed`; the loop
thread wakes at a fixed rate on the monotonic clock, runs
:meth:`~orchardmap.spray.controller.Controller.step` on the newest state, sends the message and
hands the command to the as-applied record. A cycle's own latency (wake → message sent) is
measured every cycle; a wake later than one period is a missed cycle (counted, the schedule
skips ahead rather than bursting). On stop an all-off command is sent last.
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
from orchardmap.spray import protocol
from orchardmap.spray.applied import AppliedLog
from orchardmap.spray.controller import Command, Controller, ReceiverState

__all__ = ["ReceiverFeed", "ValveSpec", "parse_receiver_spec", "parse_valve_spec",
           "ValveOutput", "SprayLoop"]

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
    # how late each wake was (wake - its scheduled time): counts in 0.5 ms bins, the last bin
    # everything from LATE_BINS_MS on; and the missed ones, (loop clock s, late s)
    late_hist: np.ndarray = field(default_factory=lambda: np.zeros(LATE_BINS, np.int64))
    late_max_ms: float = 0.0
    missed_at: list[tuple[float, float]] = field(default_factory=list)

    def late_percentile_ms(self, q: float) -> float:
        """The ``q``-th percentile of the wake lateness (ms, to the 0.5 ms bin's top, at most the
        largest lateness seen)."""
        c = np.cumsum(self.late_hist)
        if c[-1] == 0:
            return math.nan
        return min((int(np.searchsorted(c, q / 100.0 * c[-1])) + 1) * LATE_BIN_MS,
                   self.late_max_ms)


LATE_BIN_MS = 0.5
LATE_BINS = 200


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

    def run(self, duration_s: float | None = None,
            on_cycle: Callable[[LoopStats], None] | None = None) -> LoopStats:
        """Loop until :meth:`stop` (or ``duration_s``); the last message sent is all off."""
        import gc
        import sys

        period = self.ctrl.period_s
        st = self.stats
        encode = protocol.encode
        # A woken loop thread gets the interpreter from a busy one within 0.5 ms instead of
        # 5 ms; the objects alive at the start (modules, the prescription) are left out of
        # the collector's passes, whose full sweeps over them took tens of milliseconds.
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, 0.0005))
        gc.collect()
        gc.freeze()
        t_start = self.clock()
        t_next = t_start
        try:
            while not self.stop_event.is_set():
                if duration_s is not None and t_next - t_start >= duration_s:
                    break
                wait = t_next - self.clock()
                if wait > 0:
                    self.stop_event.wait(wait)
                t0 = self.clock()
                late = t0 - t_next
                st.late_hist[min(max(int(late * (1e3 / LATE_BIN_MS)), 0), LATE_BINS - 1)] += 1
                if late * 1e3 > st.late_max_ms:
                    st.late_max_ms = late * 1e3
                if late > period:  # slept through at least one whole cycle
                    skipped = int(late / period)
                    st.missed += skipped
                    st.missed_at.append((t0, late))
                    t_next += skipped * period
                cmd = self.ctrl.step(self.feed.state, t0, time.time())
                self.out.send(encode(self.fmt, cmd.time_s, cmd.seq, cmd.flow_l_min, cmd.on))
                cycle_ms = (self.clock() - t0) * 1e3
                st.cycles += 1
                st.seq = cmd.seq
                st.last = cmd
                st.cycle_ms.append(cycle_ms)
                if self.record is not None:
                    self.record.add(cmd, cycle_ms)
                if on_cycle is not None:
                    on_cycle(st)
                t_next += period
        finally:
            self._all_off()
            gc.unfreeze()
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


def open_link(spec: GnssSpec, feed: ReceiverFeed, on_event) -> GnssLink:
    """The receive thread for ``spec`` (not started), feeding ``feed``."""
    return GnssLink(spec, feed.on_sentence, on_event)
