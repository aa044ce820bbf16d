"""The GNSS receiver's NMEA stream, live: serial, ``udp://[HOST]:PORT`` or ``tcp://HOST:PORT``.

A :class:`GnssLink` is one receive thread. It reads bytes as they arrive, cuts them into
sentences (:class:`~orchardmap.io.nmea.NmeaStreamParser`, checksums not enforced here: a
sentence with a bad checksum is recorded as received and counted by the status), stamps each
with the host time at which its last byte was read (``time.time_ns()``, UTC nanoseconds) and
hands ``(time_ns, src_ip, sentence)`` to a callback. A serial device that disappears (USB
adapter unplugged, pty closed) or a TCP server that drops the connection is reopened every
``retry_s`` until it comes back; each outage is reported once when it starts and once, with its
length, when the link is back.

Bytes that are not part of a sentence (binary RTCM/UBX interleaved on the port, line noise, the
head of a sentence cut by a replug) are skipped and counted; a sentence is never split into two
and never glued to the next.
"""

from __future__ import annotations

import errno
import logging
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from orchardmap.errors import InputError, RecorderError
from orchardmap.io.nmea import NmeaStreamParser

__all__ = ["GnssSpec", "parse_gnss_spec", "GnssLink", "GnssLinkStats"]

log = logging.getLogger(__name__)

_URL = re.compile(r"^(udp|tcp)://(?:\[([^\]]*)\]|([^:/]*))?:(\d+)/?$")


@dataclass(frozen=True)
class GnssSpec:
    """Where the receiver's NMEA comes from.

    Attributes
    ----------
    kind : {"serial", "udp", "tcp"}
    path : str
        Serial device path (``serial``), else ``""``.
    host : str
        Address to bind (``udp``; ``""`` = all interfaces) or to connect to (``tcp``).
    port : int
        UDP/TCP port (0 for serial).
    baud : int
        Serial baud rate.
    """

    kind: str
    path: str = ""
    host: str = ""
    port: int = 0
    baud: int = 115200

    def describe(self) -> str:
        if self.kind == "serial":
            return f"{self.path} @ {self.baud} baud"
        return f"{self.kind}://{self.host or '*'}:{self.port}"


def parse_gnss_spec(spec: str, baud: int = 115200) -> GnssSpec:
    """Parse ``--gnss``: a device path, ``udp://[HOST]:PORT`` or ``tcp://HOST:PORT``.

    >>> parse_gnss_spec("udp://:10110")
    GnssSpec(kind='udp', path='', host='', port=10110, baud=115200)
    >>> parse_gnss_spec("tcp://[::1]:2101").host
    '::1'
    >>> parse_gnss_spec("/dev/ttyUSB0", 921600).describe()
    '/dev/ttyUSB0 @ 921600 baud'
    """
    text = spec.strip()
    if "://" in text:
        m = _URL.match(text)
        if not m:
            raise InputError(f"--gnss {spec!r}: expected udp://[HOST]:PORT or tcp://HOST:PORT")
        kind, host6, host, port = m.group(1), m.group(2), m.group(3), int(m.group(4))
        host = host6 if host6 is not None else (host or "")
        if not 0 < port < 65536:
            raise InputError(f"--gnss {spec!r}: port must be 1..65535")
        if kind == "tcp" and not host:
            raise InputError(f"--gnss {spec!r}: tcp:// needs a host")
        return GnssSpec(kind=kind, host=host, port=port, baud=baud)
    if not text:
        raise InputError("--gnss needs a serial device, udp://[HOST]:PORT or tcp://HOST:PORT")
    if baud <= 0:
        raise InputError(f"--baud must be positive, got {baud}")
    return GnssSpec(kind="serial", path=text, baud=baud)


@dataclass
class GnssLinkStats:
    """Counts of one link. ``gaps`` lists ``(start_time_ns, end_time_ns)`` of every outage (UTC ns;
    ``down_at_end``: the last one lasted until the link was stopped)."""

    sentences: int = 0
    bytes_read: int = 0
    opens: int = 0
    open_failures: int = 0
    gaps: list[tuple[int, int]] = field(default_factory=list)
    connected: bool = False
    down_at_end: bool = False
    last_error: str = ""


SentenceCallback = Callable[[int, str, bytes], None]
EventCallback = Callable[[str, str], None]


class GnssLink(threading.Thread):
    """Receive thread for one NMEA source.

    Parameters
    ----------
    spec : GnssSpec
        The source.
    on_sentence : callable ``(time_ns, src_ip, sentence)``
        Called from this thread for every whole sentence; ``src_ip`` is the sender's IPv4
        address for UDP/TCP and ``""`` for a serial port.
    on_event : callable ``(level, message)``, optional
        ``level`` is ``"warning"`` (link lost) or ``"info"`` (link opened / back, with the gap).
    retry_s : float
        Seconds between reopen attempts.
    """

    def __init__(
        self,
        spec: GnssSpec,
        on_sentence: SentenceCallback,
        on_event: EventCallback | None = None,
        *,
        retry_s: float = 0.25,
    ) -> None:
        super().__init__(name=f"gnss-{spec.kind}", daemon=True)
        self.spec = spec
        self.on_sentence = on_sentence
        self.on_event = on_event or (lambda level, msg: None)
        self.retry_s = retry_s
        self.stats = GnssLinkStats()
        self.parser = NmeaStreamParser(verify=False)
        #: Partial sentences lost when the link went down.
        self.cut_sentences = 0
        self._stop_event = threading.Event()
        self._down_since_ns: int | None = None

    # -- control ---------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop_event.set()

    def check_openable(self) -> None:
        """Raise :class:`RecorderError` if the source cannot be opened now (a clear start error)."""
        try:
            handle = self._open()
        except OSError as exc:
            raise RecorderError(f"cannot open GNSS source {self.spec.describe()}: {exc}") from exc
        self._close(handle)

    # -- thread body -----------------------------------------------------------------------
    def run(self) -> None:
        while not self._stop_event.is_set():
            try:
                handle = self._open()
            except OSError as exc:
                self.stats.open_failures += 1
                self._mark_down(str(exc))
                self._stop_event.wait(self.retry_s)
                continue
            self.stats.opens += 1
            self.stats.connected = True
            self._mark_up()
            try:
                self._pump(handle)
            except OSError as exc:
                self._mark_down(str(exc) or type(exc).__name__)
            finally:
                self.stats.connected = False
                self._close(handle)
                self._reset_parser()
        if self._down_since_ns is not None:
            self.stats.gaps.append((self._down_since_ns, time.time_ns()))
            self.stats.down_at_end = True
            self._down_since_ns = None

    def _mark_down(self, reason: str) -> None:
        if self._down_since_ns is None and not self._stop_event.is_set():
            self._down_since_ns = time.time_ns()
            self.stats.last_error = reason
            self.on_event("warning", f"GNSS link {self.spec.describe()} lost ({reason}); reopening")

    def _mark_up(self) -> None:
        if self._down_since_ns is None:
            self.on_event("info", f"GNSS link {self.spec.describe()} open")
            return
        now = time.time_ns()
        self.stats.gaps.append((self._down_since_ns, now))
        gap_s = (now - self._down_since_ns) * 1e-9
        self._down_since_ns = None
        self.on_event("info", f"GNSS link {self.spec.describe()} back after a {gap_s:.1f} s gap")

    # -- transports ------------------------------------------------------------------------
    def _open(self):
        kind = self.spec.kind
        if kind == "serial":
            import serial

            try:
                # exclusive: a second recorder (or gpsd) on the same port would steal bytes.
                return serial.Serial(self.spec.path, self.spec.baud, timeout=0.2, exclusive=True)
            except (serial.SerialException, ValueError) as exc:
                raise OSError(str(exc)) from exc
        if kind == "udp":
            family = socket.AF_INET6 if ":" in self.spec.host else socket.AF_INET
            sock = socket.socket(family, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self.spec.host, self.spec.port))
            sock.settimeout(0.2)
            return sock
        sock = socket.create_connection((self.spec.host, self.spec.port), timeout=2.0)
        sock.settimeout(0.2)
        return sock

    @staticmethod
    def _close(handle) -> None:
        try:
            handle.close()
        except OSError:
            pass

    @property
    def skipped_bytes(self) -> int:
        """Bytes that were not part of any sentence (binary messages, noise, cut sentences)."""
        return self.parser.stats["bytes_dropped"]

    def _reset_parser(self) -> None:
        # The tail of a sentence cut by the outage will never come: drop what is buffered.
        rest = self.parser.flush()
        self.cut_sentences += len(rest)
        self.parser.stats["bytes_dropped"] += sum(len(r) for r in rest)

    def _emit(self, data: bytes, src_ip: str, *, whole: bool = False) -> None:
        now = time.time_ns()
        self.stats.bytes_read += len(data)
        lines = self.parser.feed(data)
        if whole:  # a datagram holds whole sentences, the last one maybe without CR LF
            lines += self.parser.flush()
        for line in lines:
            self.stats.sentences += 1
            self.on_sentence(now, src_ip, line + b"\r\n")

    def _pump(self, handle) -> None:
        kind = self.spec.kind
        stop = self._stop_event
        if kind == "serial":
            import serial

            while not stop.is_set():
                try:
                    data = handle.read(max(1, handle.in_waiting))
                except serial.SerialException as exc:
                    raise OSError(errno.EIO, str(exc)) from exc
                except TypeError as exc:  # pyserial on a closed/vanished fd
                    raise OSError(errno.EIO, str(exc)) from exc
                if data:
                    self._emit(data, "")
            return
        if kind == "udp":
            while not stop.is_set():
                try:
                    data, addr = handle.recvfrom(65535)
                except TimeoutError:
                    continue
                self._emit(data, addr[0], whole=True)
            return
        peer = handle.getpeername()[0]
        while not stop.is_set():
            try:
                data = handle.recv(65536)
            except TimeoutError:
                continue
            if not data:
                raise OSError(errno.ECONNRESET, "connection closed by the receiver")
            self._emit(data, peer)
