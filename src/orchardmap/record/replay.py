"""Play a recording back as the live sensors would send it.

LiDAR datagrams go to a UDP address at their recorded pace (scaled by ``speed``); NMEA sentences
go to a pseudo-terminal (:class:`NmeaPty`: the recorder opens its slave side as a serial port)
or as UDP datagrams. The recording is streamed, so a drive of any length replays in flat memory.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import select
import socket
import sys
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from orchardmap.errors import InputError, RecorderError
from orchardmap.io.packets import ReadStats, classify, iter_datagrams
from orchardmap.io.pcapwrite import NMEA_PORT

__all__ = ["NmeaPty", "ReplayStats", "replay"]

log = logging.getLogger(__name__)

_LIDAR_KINDS = {"rs16_msop", "helios_msop", "rs_difop", "vlp16_data", "vlp16_position"}


class NmeaPty:
    """A pseudo-terminal that plays the receiver's serial port.

    The slave side (``/dev/pts/N``) is set to raw mode so CR LF pass untouched; the master side
    is non-blocking, so a recorder that is not reading never stalls the replay (a sentence that
    does not fit within 50 ms is dropped and counted). With ``link`` a symlink at that path
    follows the current slave, as udev's ``/dev/serial/by-id/…`` names follow a USB adapter:
    :meth:`unplug` closes the terminal (the reader sees the device vanish), :meth:`plug` opens a
    new one and points the link at it.

    Parameters
    ----------
    link : path, optional
        Stable path to maintain as a symlink to the current slave device.
    """

    def __init__(self, link: str | os.PathLike[str] | None = None) -> None:
        self.link = Path(link) if link is not None else None
        self._lock = threading.Lock()
        self._master = -1
        self._slave = -1
        self.slave_path = ""
        self.written = 0
        self.dropped = 0
        self.plug()

    @property
    def path(self) -> str:
        """The path a serial reader should open (the link if any, else the slave device)."""
        return str(self.link) if self.link is not None else self.slave_path

    @property
    def plugged(self) -> bool:
        return self._master >= 0

    def plug(self) -> None:
        """Open a (new) pseudo-terminal and point the link at it."""
        with self._lock:
            if self._master >= 0:
                return
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._master, self._slave = master, slave
            self.slave_path = os.ttyname(slave)
            if self.link is not None:
                tmp = self.link.with_name(self.link.name + ".tmp")
                try:
                    tmp.unlink()
                except FileNotFoundError:
                    pass
                os.symlink(self.slave_path, tmp)
                os.replace(tmp, self.link)

    def unplug(self) -> None:
        """Close the terminal: its reader gets an I/O error or EOF, as with a pulled USB cable."""
        with self._lock:
            for fd in (self._master, self._slave):
                if fd >= 0:
                    os.close(fd)
            self._master = self._slave = -1

    def write(self, data: bytes, *, timeout_s: float = 0.05) -> bool:
        """Write one sentence; False (and counted in ``dropped``) if unplugged or still full after
        ``timeout_s`` (a reader that is not reading must not stall the LiDAR stream)."""
        with self._lock:
            if self._master < 0:
                self.dropped += 1
                return False
            view = memoryview(data)
            deadline = time.monotonic() + timeout_s
            while view:
                try:
                    view = view[os.write(self._master, view) :]
                    continue
                except BlockingIOError:
                    pass
                except OSError as exc:
                    if exc.errno != errno.EIO:
                        raise
                    break
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([], [self._master], [], left)[1]:
                    break
            if view:
                # Nothing of it, or a cut sentence the reader's parser will drop.
                self.dropped += 1
                return False
            self.written += 1
            return True

    def unread(self) -> int:
        """Bytes written that the reader has not taken yet (-1 if unknown)."""
        with self._lock:
            if self._slave < 0:
                return 0
            try:
                buf = fcntl.ioctl(self._slave, termios.FIONREAD, b"\0\0\0\0")
            except OSError:
                return -1
            return int.from_bytes(buf, sys.byteorder)

    def drain(self, timeout_s: float = 1.0) -> bool:
        """Wait until the reader has taken everything written (closing the terminal earlier
        would throw the rest away); True if it did within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        # Written bytes pass the kernel's flip buffer before the slave counts them as readable:
        # only an empty queue seen twice, some milliseconds apart, means the reader has them all.
        empty_seen = 0
        while empty_seen < 2:
            time.sleep(0.02)
            empty_seen = empty_seen + 1 if self.unread() <= 0 else 0
            if empty_seen < 2 and time.monotonic() >= deadline:
                return False
        return True

    def close(self, drain_s: float = 1.0) -> None:
        """Give the reader up to ``drain_s`` to take what is buffered, then close."""
        if self.plugged and drain_s > 0:
            self.drain(drain_s)
        self.unplug()
        if self.link is not None and self.link.is_symlink():
            self.link.unlink()

    def __enter__(self) -> NmeaPty:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class ReplayStats:
    """What a replay sent. Times are the recording's (UTC ns) and the wall clock's (s)."""

    lidar_sent: int = 0
    msop_sent: int = 0
    difop_sent: int = 0
    nmea_sent: int = 0
    nmea_dropped: int = 0
    skipped: int = 0
    send_errors: int = 0
    first_time_ns: int = 0
    last_time_ns: int = 0
    wall_s: float = 0.0
    max_late_s: float = 0.0
    stopped: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


def replay(
    path: str | os.PathLike[str],
    *,
    to_ip: str = "127.0.0.1",
    msop_port: int | None = None,
    difop_port: int | None = None,
    speed: float = 1.0,
    nmea_pty: NmeaPty | None = None,
    nmea_udp_port: int | None = None,
    nmea_to_ip: str | None = None,
    stop: threading.Event | None = None,
    on_progress: Callable[[ReplayStats], None] | None = None,
    read_stats: ReadStats | None = None,
) -> ReplayStats:
    """Send the datagrams of a recording at their recorded pace.

    Parameters
    ----------
    path : path
        A recording: pcap / pcapng / ROS 2 bag, anything
        :func:`~orchardmap.io.packets.iter_datagrams` reads.
    to_ip : str
        Where the LiDAR datagrams go.
    msop_port, difop_port : int, optional
        Destination ports for MSOP and DIFOP packets (default: the recorded ports). Other LiDAR
        datagrams (VLP-16) keep their recorded port.
    speed : float
        Pace relative to the recording (2.0 = twice as fast); ``0`` sends as fast as possible.
    nmea_pty : NmeaPty, optional
        Write NMEA sentences here.
    nmea_udp_port : int, optional
        Send NMEA sentences as UDP datagrams to ``(nmea_to_ip or to_ip, nmea_udp_port)``.
    stop : threading.Event, optional
        Set it to end the replay early.
    on_progress : callable, optional
        Called with the running stats about every 0.5 s of wall time.

    Returns
    -------
    ReplayStats
    """
    if speed < 0:
        raise InputError(f"--speed must be ≥ 0, got {speed}")
    for flag, port in (("--msop-port", msop_port), ("--difop-port", difop_port),
                       ("--nmea-udp", nmea_udp_port)):
        if port is not None and not 1 <= int(port) <= 65535:
            raise InputError(f"{flag} must be a UDP port (1..65535), got {port}")
    stats = ReplayStats()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
    except OSError:
        pass
    nmea_addr = None if nmea_udp_port is None else (nmea_to_ip or to_ip, int(nmea_udp_port))
    t_wall0 = 0.0
    t_rec0 = None
    next_progress = 0.0
    perf = time.perf_counter
    try:
        for dg in iter_datagrams(path, stats=read_stats):
            if stop is not None and stop.is_set():
                stats.stopped = True
                break
            kind = classify(dg)
            is_nmea = kind == "nmea" or dg.dst_port == NMEA_PORT
            if not is_nmea and kind not in _LIDAR_KINDS:
                stats.skipped += 1
                continue
            if t_rec0 is None:
                t_rec0 = dg.time_ns
                t_wall0 = perf()
                stats.first_time_ns = dg.time_ns
            stats.last_time_ns = dg.time_ns
            if speed > 0:
                due = t_wall0 + (dg.time_ns - t_rec0) * 1e-9 / speed
                ahead = due - perf()
                if ahead > 0.0005:
                    time.sleep(ahead)
                elif -ahead > stats.max_late_s:
                    stats.max_late_s = -ahead
            if is_nmea:
                if nmea_pty is not None:
                    if nmea_pty.write(dg.payload):
                        stats.nmea_sent += 1
                    else:
                        stats.nmea_dropped += 1
                elif nmea_addr is not None:
                    _send(sock, dg.payload, nmea_addr, stats)
                    stats.nmea_sent += 1
                continue
            port = dg.dst_port
            if kind in ("rs16_msop", "helios_msop"):
                port = msop_port or port
                stats.msop_sent += 1
            elif kind == "rs_difop":
                port = difop_port or port
                stats.difop_sent += 1
            if _send(sock, dg.payload, (to_ip, port), stats):
                stats.lidar_sent += 1
            if on_progress is not None and perf() >= next_progress:
                stats.wall_s = perf() - t_wall0
                on_progress(stats)
                next_progress = perf() + 0.5
    except OSError as exc:
        raise RecorderError(f"replay of {path} failed: {exc.strerror or exc}") from exc
    finally:
        sock.close()
    stats.wall_s = perf() - t_wall0 if t_rec0 is not None else 0.0
    return stats


def _send(sock: socket.socket, payload: bytes, addr: tuple[str, int], stats: ReplayStats) -> bool:
    try:
        sock.sendto(payload, addr)
        return True
    except OSError as exc:
        # Nothing listening yet (ECONNREFUSED from a previous datagram's ICMP) or a full buffer:
        # count it and go on, as a sensor on the wire would.
        if exc.errno in (errno.ECONNREFUSED, errno.ENOBUFS, errno.EAGAIN, errno.EHOSTUNREACH):
            stats.send_errors += 1
            return False
        raise

