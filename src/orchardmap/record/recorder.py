"""Live recorder: LiDAR UDP packets and the receiver's NMEA into one nanosecond pcap.

Threads
-------
* one receive thread per UDP socket (MSOP, DIFOP): a large receive buffer, ``recvmsg_into`` on
  a preallocated buffer, then as many more datagrams as are already queued in the kernel
  (``MSG_DONTWAIT``) before the batch is handed on, which is as close to ``recvmmsg`` as Python
  gets. On Linux the kernel's receive timestamp (``SO_TIMESTAMPNS``), the datagram's destination
  address (``IP_PKTINFO``) and the socket's drop counter (``SO_RXQ_OVFL``) come with every
  datagram as ancillary data, and the thread then sleeps 10 ms, letting the next datagrams gather
  in the socket buffer instead of waking up for each (the stamps stay exact); elsewhere the host
  time is ``time.time_ns()`` right after each receive.
* one :class:`~orchardmap.record.gnss_link.GnssLink` thread for the receiver (serial, UDP, TCP).
* one writer thread: takes batches from a bounded queue (polled every 20 ms, so no wake-up per
  datagram), holds them 60 ms to merge the sockets' streams in receive-time order (each stream
  keeps its arrival order), writes them with :class:`~orchardmap.io.pcapwrite.PcapWriter` and
  flushes + fsyncs at least every ``flush_interval_s`` (0.5 s by default), so a power cut or
  SIGKILL loses at most the last ~0.6 s (flush interval + reorder window + receive coalescing).

Durability
----------
Records are collected in memory and written with ``os.write`` only as whole records, so the
file on disk always ends on a record boundary unless a write is cut by the operating system.
On ``ENOSPC`` / ``EFBIG`` / ``EDQUOT`` the file is truncated back to the last whole record that
reached it, the writer stops for good and :attr:`Recorder.disk_full` is set; the file stays a
valid pcap up to that record.
"""

from __future__ import annotations

import bisect
import errno
import heapq
import ipaddress
import logging
import os
import select
import shutil
import socket
import struct
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

from orchardmap.errors import InputError, RecorderError
from orchardmap.io.pcapwrite import (
    GNSS_IP,
    GNSS_MAC,
    HOST_IP,
    HOST_MAC,
    LIDAR_MAC,
    NMEA_PORT,
    PcapWriter,
)
from orchardmap.record.gnss_link import GnssLink, GnssSpec
from orchardmap.record.status import GnssState, LidarLossEstimator, StatusSnapshot
from orchardmap.sensors.rs16 import MSOP_MAGIC as _MSOP_MAGIC
from orchardmap.sensors.rs16 import PACKET_LEN as _MSOP_LEN

__all__ = ["Recorder", "RecordSummary", "DiskFullError", "WholeRecordFile", "rotated_path"]

log = logging.getLogger(__name__)

_DISK_FULL_ERRNOS = {errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", errno.ENOSPC)}

# Linux socket options the socket module does not export (asm-generic/socket.h, in.h).
_LINUX = sys.platform.startswith("linux")
_SO_TIMESTAMPNS = 35
_SO_RCVBUFFORCE = 33 if _LINUX else socket.SO_RCVBUF
# Below this a few hundred ms of stall at the RS-16 dual-return rate overflows the socket.
_MIN_GOOD_RCVBUF = 4 * 1024 * 1024
_SO_RXQ_OVFL = 40
_IP_PKTINFO = 8
_TIMESPEC = struct.Struct("@qq")
_U32 = struct.Struct("@I")
_PKTINFO = struct.Struct("@i4s4s")
# How long a receive thread with kernel timestamps lets datagrams gather before it drains the
# socket, and how often the writer looks for new batches, seconds.
_RX_COALESCE_S = 0.01
_WRITER_PERIOD_S = 0.02
# How long the writer holds records to merge the streams of different sockets in time order, ns.
_REORDER_NS = 60_000_000
# pcap record header + Ethernet + IPv4 + UDP headers around every payload.
_RECORD_OVERHEAD = 16 + 14 + 20 + 8


class DiskFullError(RecorderError):
    """The disk (or the file-size limit) is full: nothing more can be written."""


class WholeRecordFile:
    """A write-only file that reaches the disk in whole records.

    :class:`PcapWriter` calls :meth:`write` once per record (and once for the global header);
    each call is kept in memory and marked as a record boundary. :meth:`flush` writes everything
    pending with ``os.write`` and ``fsync``. If the disk is full part-way, the file is truncated
    back to the last whole record that made it and :class:`DiskFullError` is raised.

    Parameters
    ----------
    path : path
        Created or truncated.
    fsync : bool
        ``fsync`` after every flush (on by default: the point is to survive a power cut).
    """

    def __init__(self, path: str | os.PathLike[str], *, fsync: bool = True) -> None:
        self.path = Path(path)
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise RecorderError(f"cannot create {self.path}: {exc.strerror or exc}") from exc
        self._fsync = fsync
        if fsync:
            _fsync_dir(self.path.parent)
        self._pending = bytearray()
        self._bounds: list[int] = []
        #: Bytes in the file, always a whole number of records.
        self.committed = 0
        self.closed = False
        self.failed = False
        #: Records that were received but could not be written (disk full).
        self.records_lost = 0

    @property
    def pending(self) -> int:
        return len(self._pending)

    def write(self, data: bytes) -> int:
        if self.failed:
            raise DiskFullError(f"{self.path}: disk full, no more records are written")
        self._pending += data
        self._bounds.append(len(self._pending))
        return len(data)

    def fileno(self) -> int:
        return self._fd

    def flush(self) -> None:
        if self.failed or not self._pending:
            return
        done = 0
        error: OSError | None = None
        # A copy, so no buffer export of the bytearray outlives this call (not even in a traceback).
        view = memoryview(bytes(self._pending))
        try:
            while done < len(view):
                done += os.write(self._fd, view[done:])
            if self._fsync:
                os.fsync(self._fd)
        except OSError as exc:
            error = exc
        if error is not None:
            if error.errno not in _DISK_FULL_ERRNOS:
                raise RecorderError(
                    f"writing {self.path} failed: {error.strerror or error}"
                ) from error
            self._truncate_to_whole(done, error)
        self.committed += done
        self._pending.clear()
        self._bounds.clear()

    def _truncate_to_whole(self, done: int, exc: OSError) -> None:
        i = bisect.bisect_right(self._bounds, done)
        keep = self._bounds[i - 1] if i else 0
        size = self.committed + keep
        self.failed = True
        try:
            os.ftruncate(self._fd, size)
            os.fsync(self._fd)
        except OSError:
            log.warning("could not truncate %s back to %d bytes", self.path, size)
        lost = len(self._pending) - keep
        self.records_lost = len(self._bounds) - i
        self.committed = size
        self._pending.clear()
        self._bounds.clear()
        raise DiskFullError(
            f"{self.path}: {exc.strerror or 'disk full'}; file kept readable at {size} bytes "
            f"(last whole record); {self.records_lost} received records ({lost} bytes) not written"
        ) from exc

    def close(self) -> None:
        if self.closed:
            return
        try:
            self.flush()
        finally:
            self.closed = True
            os.close(self._fd)


def _fsync_dir(folder: Path) -> None:
    """Make a new file's directory entry durable too (else a power cut can lose the whole file)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def rotated_path(path: str | os.PathLike[str], index: int) -> Path:
    """File ``index`` of a rotated recording: ``drive.pcap``, ``drive-0001.pcap``, …

    >>> str(rotated_path("out/drive.pcap", 0)), str(rotated_path("out/drive.pcap", 12))
    ('out/drive.pcap', 'out/drive-0012.pcap')
    """
    p = Path(path)
    if index == 0:
        return p
    return p.with_name(f"{p.stem}-{index:04d}{p.suffix or '.pcap'}")


@dataclass
class RecordSummary:
    """What a recording session wrote and what went wrong (all counts since the start)."""

    files: list[str] = field(default_factory=list)
    bytes_written: int = 0
    duration_s: float = 0.0
    lidar_packets: int = 0
    msop_packets: int = 0
    difop_packets: int = 0
    other_lidar_packets: int = 0
    filtered_packets: int = 0
    lidar_lost_estimate: int = 0
    lidar_time_jumps: int = 0
    kernel_drops: int = 0
    nmea_sentences: int = 0
    nmea_bad: int = 0
    nmea_skipped_bytes: int = 0
    gnss_gaps: list[tuple[float, float]] = field(default_factory=list)
    gnss_reopens: int = 0
    gnss_down_at_end: bool = False
    disk_full: bool = False
    records_not_written: int = 0
    stop_reason: str = ""
    error: str = ""
    timestamps: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


class _UdpReceiver(threading.Thread):
    """Receive thread for one UDP port.

    Hands on batches ``(kind, [(time_ns, src_ip, src_port, dst_ip, dst_port, payload), …])``.
    """

    def __init__(
        self,
        kind: str,
        sock: socket.socket,
        out: _BatchQueue,
        stop: threading.Event,
        *,
        lidar_ip: str | None,
        dst_ip: str,
        batch_max: int = 512,
    ) -> None:
        super().__init__(name=f"recv-{kind}", daemon=True)
        self.kind = kind
        self.sock = sock
        self.out = out
        self.stop_event = stop
        self.lidar_ip = lidar_ip
        self.dst_ip = dst_ip
        self.batch_max = batch_max
        self.filtered = 0
        self.kernel_drops = 0
        self.last_rx_ns = 0
        self.kernel_timestamps = False
        self.error = ""
        self._anc = 0
        if _LINUX:
            self._anc = (
                socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(4) + socket.CMSG_SPACE(12)
            )
            self.kernel_timestamps = _try_setsockopt(sock, socket.SOL_SOCKET, _SO_TIMESTAMPNS)
            _try_setsockopt(sock, socket.SOL_SOCKET, _SO_RXQ_OVFL)
            _try_setsockopt(sock, socket.IPPROTO_IP, _IP_PKTINFO)

    def run(self) -> None:
        buf = bytearray(65536)
        view = memoryview(buf)
        bufs = [buf]
        sock = self.sock
        anc = self._anc
        poller = select.poll()
        poller.register(sock.fileno(), select.POLLIN)
        dontwait = socket.MSG_DONTWAIT
        port = sock.getsockname()[1]
        lidar_ip = self.lidar_ip
        default_dst = self.dst_ip
        stop = self.stop_event
        while not stop.is_set():
            if not poller.poll(200):
                continue
            batch = []
            while True:
                try:
                    n, ancdata, _flags, addr = sock.recvmsg_into(bufs, anc, dontwait)
                except BlockingIOError:
                    break
                except OSError as exc:
                    if exc.errno in (errno.EINTR, errno.ECONNREFUSED):
                        continue
                    if str(exc) != self.error:  # once per kind of error, not once per poll
                        log.warning("%s socket error: %s", self.kind, exc)
                    self.error = str(exc)
                    time.sleep(0.05)
                    break
                t_ns = 0
                dst = default_dst
                for level, ctype, data in ancdata:
                    if level == socket.SOL_SOCKET:
                        if ctype == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
                            sec, nsec = _TIMESPEC.unpack_from(data)
                            t_ns = sec * 1_000_000_000 + nsec
                        elif ctype == _SO_RXQ_OVFL and len(data) >= 4:
                            self.kernel_drops = _U32.unpack_from(data)[0]
                    elif ctype == _IP_PKTINFO and len(data) >= _PKTINFO.size:
                        dst = socket.inet_ntoa(_PKTINFO.unpack_from(data)[2])
                if not t_ns:
                    t_ns = time.time_ns()
                if lidar_ip is not None and addr[0] != lidar_ip:
                    self.filtered += 1
                    continue
                batch.append((t_ns, addr[0], addr[1], dst, port, view[:n].tobytes()))
                if len(batch) >= self.batch_max:
                    self._hand_over(batch)
                    batch = []
            if batch:
                self._hand_over(batch)
            if self.kernel_timestamps:
                # The kernel stamps each datagram as it arrives, so waking up for every one
                # would only cost CPU: let a few milliseconds of traffic gather in the socket
                # buffer (megabytes; far more than a few ms at any LiDAR rate) and take it at once.
                time.sleep(_RX_COALESCE_S)

    def _hand_over(self, batch: list) -> None:
        self.last_rx_ns = batch[-1][0]
        self.out.put((self.kind, batch), self.stop_event)


def _try_setsockopt(sock: socket.socket, level: int, opt: int) -> bool:
    try:
        sock.setsockopt(level, opt, 1)
        return True
    except OSError:
        return False


def _by_time(entry: tuple) -> int:
    return entry[0]


class _FrameBuilder:
    """Ethernet/IPv4/UDP frames byte-identical to :func:`~orchardmap.io.pcapwrite.udp_frame`,
    several times faster: per address pair, the Ethernet header, packed addresses and the
    constant part of the IPv4 checksum are computed once; per datagram only the lengths, the IP
    identification and the checksum change.

    >>> from orchardmap.io.pcapwrite import udp_frame
    >>> fb = _FrameBuilder()
    >>> f = fb.frame(b"hi", "10.0.0.1", "10.0.0.2", 1, 2, LIDAR_MAC, HOST_MAC, 7)
    >>> f == udp_frame(b"hi", src_ip="10.0.0.1", dst_ip="10.0.0.2", src_port=1, dst_port=2, ip_id=7)
    True
    """

    _IP = struct.Struct("!BBHHHBBH4s4sHHHH")

    def __init__(self) -> None:
        self._cache: dict[tuple, tuple[bytes, bytes, bytes, int]] = {}

    def frame(
        self,
        payload: bytes,
        src_ip: str,
        dst_ip: str,
        src_port: int,
        dst_port: int,
        src_mac: bytes,
        dst_mac: bytes,
        ip_id: int,
    ) -> bytes:
        key = (src_ip, dst_ip, src_mac, dst_mac)
        hit = self._cache.get(key)
        if hit is None:
            src = ipaddress.IPv4Address(src_ip).packed
            dst = ipaddress.IPv4Address(dst_ip).packed
            # Constant 16-bit words of the header: version/IHL/TOS, flags, TTL/protocol, addresses.
            const = 0x4500 + 0x4000 + (64 << 8 | 17) + sum(struct.unpack("!4H", src + dst))
            hit = (dst_mac + src_mac + b"\x08\x00", src, dst, const)
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = hit
        eth, src, dst, const = hit
        n = len(payload)
        if n > 0xFFFF - 28:
            raise ValueError(f"UDP payload of {n} bytes does not fit one IPv4 datagram")
        ip_id &= 0xFFFF
        total = const + 28 + n + ip_id
        while total >> 16:
            total = (total & 0xFFFF) + (total >> 16)
        header = self._IP.pack(
            0x45,
            0,
            28 + n,
            ip_id,
            0x4000,
            64,
            17,
            ~total & 0xFFFF,
            src,
            dst,
            src_port,
            dst_port,
            8 + n,
            0,
        )
        return eth + header + payload


class _BatchQueue:
    """Bounded FIFO of batches between the receive threads and the writer.

    A plain ``deque`` (appends and pops are atomic) polled by the writer every few milliseconds:
    no condition variable, so no wake-up per datagram. When full, :meth:`put` waits (it never
    drops what was received): a stalled writer makes the kernel buffer fill, and any loss then
    shows up in the kernel's drop counter.
    """

    def __init__(self, max_batches: int) -> None:
        self._items: deque = deque()
        self.max_batches = max_batches

    def put(self, item, stop: threading.Event) -> None:
        while len(self._items) >= self.max_batches:
            if stop.is_set():
                return
            time.sleep(0.001)
        self._items.append(item)

    def pop(self):
        """The oldest batch, or None."""
        try:
            return self._items.popleft()
        except IndexError:
            return None

    def __len__(self) -> int:
        return len(self._items)


class Recorder:
    """Record LiDAR UDP packets (MSOP + DIFOP ports) and NMEA into one pcap (optionally rotated).

    Parameters
    ----------
    output : path
        First file; rotated files follow :func:`rotated_path`.
    msop_port, difop_port : int
        UDP ports the LiDAR sends to (RoboSense defaults 6699 / 7788). ``difop_port=0`` skips it.
    bind_ip : str
        Local address to listen on (``""`` = every interface).
    lidar_ip : str, optional
        Keep only datagrams from this source address (others are counted as filtered).
    gnss : GnssSpec, optional
        The receiver's NMEA source.
    rotate_mb : float, optional
        Start a new file before a record would take the current one past this many megabytes
        (10⁶ bytes; a file holds at least one record).
    flush_interval_s : float
        Longest time a received packet waits in memory before it is written and fsynced.
    overwrite : bool
        Replace an existing ``output`` (else :class:`RecorderError`); rotated files never
        replace existing ones unless this is set.
    rcvbuf_bytes : int
        Requested receive buffer per socket (64 MiB: over a second of datagrams at 20,000/s,
        to ride out the process being descheduled). Without ``CAP_NET_ADMIN`` the kernel caps it
        at ``net.core.rmem_max``; raise that with ``sysctl -w net.core.rmem_max=67108864``.
    """

    def __init__(
        self,
        output: str | os.PathLike[str],
        *,
        msop_port: int = 6699,
        difop_port: int = 7788,
        bind_ip: str = "",
        lidar_ip: str | None = None,
        gnss: GnssSpec | None = None,
        rotate_mb: float | None = None,
        flush_interval_s: float = 0.5,
        rcvbuf_bytes: int = 64 * 1024 * 1024,
        queue_batches: int = 20000,
        overwrite: bool = False,
    ) -> None:
        if rotate_mb is not None and rotate_mb <= 0:
            raise InputError(f"--rotate-mb must be positive, got {rotate_mb}")
        for name, port in (("--msop-port", msop_port), ("--difop-port", difop_port)):
            if not 0 <= int(port) <= 65535 or (name == "--msop-port" and port == 0):
                raise InputError(f"{name} must be a UDP port (1..65535), got {port}")
        for name, addr in (("--lidar-ip", lidar_ip), ("--bind", bind_ip)):
            if addr:
                try:
                    ipaddress.IPv4Address(addr)
                except ValueError as exc:
                    raise InputError(f"{name} must be an IPv4 address, got {addr!r}") from exc
        if not 0 < flush_interval_s <= 1.0:
            raise InputError("flush_interval_s must be within (0, 1] s")
        self.output = Path(output)
        self.overwrite = overwrite
        self.msop_port = msop_port
        self.difop_port = difop_port
        self.bind_ip = bind_ip
        self.lidar_ip = lidar_ip
        self.gnss_spec = gnss
        self.rotate_bytes = None if rotate_mb is None else int(rotate_mb * 1e6)
        self.flush_interval_s = flush_interval_s
        self.rcvbuf_bytes = rcvbuf_bytes
        self.rcvbuf_granted = 0
        self._queue = _BatchQueue(queue_batches)
        self._stop_rx = threading.Event()
        self._stop_writer = threading.Event()
        self._writer_done = threading.Event()
        self._receivers: list[_UdpReceiver] = []
        self._gnss: GnssLink | None = None
        self._writer_thread: threading.Thread | None = None
        self._file: WholeRecordFile | None = None
        self._pcap: PcapWriter | None = None
        self.files: list[Path] = []
        self._closed_bytes = 0
        self.loss = LidarLossEstimator()
        self._loss_pending: list[bytes] = []
        self._pending_records = 0
        self._frames = _FrameBuilder()
        self._ip_id = 0
        self.gnss_state = GnssState()
        self.msop_packets = 0
        self.difop_packets = 0
        self.other_packets = 0
        self.disk_full = False
        self.error = ""
        self.events: deque[tuple[float, str, str]] = deque(maxlen=1000)
        self._events_lock = threading.Lock()
        self._t0 = 0.0
        self._t_end = 0.0
        self._rate_prev = (0.0, 0, 0)
        self._rates = (0.0, 0.0)
        self._started = False
        self._free_cache = (0.0, -1)

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> None:
        """Open the sockets, the serial/network GNSS link and the first file; start the threads."""
        if self._started:
            raise RecorderError("recorder already started")
        socks = []
        try:
            for kind, port in (("msop", self.msop_port), ("difop", self.difop_port)):
                if port:
                    socks.append((kind, self._open_socket(port)))
            if self.gnss_spec is not None:
                self._gnss = GnssLink(self.gnss_spec, self._on_sentence, self._event)
                if self.gnss_spec.kind == "udp":
                    self._gnss.check_openable()
            self.output.parent.mkdir(parents=True, exist_ok=True)
            self._open_file(0)
        except BaseException:
            for _, s in socks:
                s.close()
            raise
        dst_ip = self.bind_ip or HOST_IP
        for kind, sock in socks:
            rx = _UdpReceiver(
                kind, sock, self._queue, self._stop_rx, lidar_ip=self.lidar_ip, dst_ip=dst_ip
            )
            self._receivers.append(rx)
        self._t0 = time.monotonic()
        self._rate_prev = (self._t0, 0, 0)
        self._writer_thread = threading.Thread(
            target=self._writer_loop, name="pcap-writer", daemon=True
        )
        self._writer_thread.start()
        for rx in self._receivers:
            rx.start()
        if self._gnss is not None:
            self._gnss.start()
        self._started = True
        self._event(
            "info",
            f"recording to {self.output} (receive buffer {self.rcvbuf_granted} bytes, "
            f"host time from {self._host_time_source()})",
        )
        if self._receivers and self.rcvbuf_granted < _MIN_GOOD_RCVBUF:
            self._event(
                "warning",
                f"UDP receive buffer is only {self.rcvbuf_granted} bytes (net.core.rmem_max); a "
                "stall of the recorder loses packets sooner. Run as root or raise it: "
                "sysctl -w net.core.rmem_max=67108864",
            )

    def _open_socket(self, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # SO_RCVBUFFORCE (root / CAP_NET_ADMIN) may exceed net.core.rmem_max; else it caps.
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, self.rcvbuf_bytes)
            except OSError:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf_bytes)
            self.rcvbuf_granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            sock.bind((self.bind_ip, port))
        except OSError as exc:
            sock.close()
            raise RecorderError(
                f"cannot listen on UDP {self.bind_ip or '*'}:{port}: {exc.strerror or exc}"
            ) from exc
        return sock

    def _open_file(self, index: int) -> None:
        path = rotated_path(self.output, index)
        if index == 0 and path.exists() and not self.overwrite:
            raise RecorderError(f"{path} exists; choose another name or pass --overwrite")
        while index and path.exists() and not self.overwrite:  # never clobber an earlier drive
            index += 1
            path = rotated_path(self.output, index)
        self._file = WholeRecordFile(path)
        self._pcap = PcapWriter(self._file)
        self.files.append(path)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the writer stopped on its own (disk full, write error); True if it did."""
        return self._writer_done.wait(timeout)

    @property
    def writer_stopped(self) -> bool:
        return self._writer_done.is_set()

    def stop(self, reason: str = "stopped") -> RecordSummary:
        """Stop receiving, write and fsync all that was received, close the file; summarise."""
        if self._started:
            if self._gnss is not None:
                self._gnss.stop()
            self._stop_rx.set()
            for rx in self._receivers:
                rx.join(timeout=2.0)
            if self._gnss is not None:
                self._gnss.join(timeout=2.0)
            self._stop_writer.set()
            if self._writer_thread is not None:
                self._writer_thread.join(timeout=30.0)
            for rx in self._receivers:
                rx.sock.close()
            self._started = False
            self._t_end = time.monotonic()
        return self.summary(reason)

    # -- callbacks from the receive threads ------------------------------------------------
    def _on_sentence(self, time_ns: int, src_ip: str, line: bytes) -> None:
        self._queue.put(("nmea", [(time_ns, src_ip, line)]), self._stop_writer)

    def _event(self, level: str, message: str) -> None:
        getattr(log, level if level in ("info", "warning", "error") else "info")(message)
        with self._events_lock:
            self.events.append((time.time(), level, message))

    def pop_events(self) -> list[tuple[float, str, str]]:
        """Events (``(unix_time, level, message)``) since the last call."""
        with self._events_lock:
            out = list(self.events)
            self.events.clear()
        return out

    # -- writer ----------------------------------------------------------------------------
    def _writer_loop(self) -> None:
        q = self._queue
        last_flush = time.monotonic()
        # Records wait per stream until the wall clock is _REORDER_NS past their receive stamp;
        # the released prefixes of all streams are merged by stamp, so datagrams of different
        # sockets reach the file in time order. A stream is only ever cut into prefixes, so it
        # keeps its own arrival order whatever its stamps say, and a record held over a second
        # (by the monotonic clock: a wall clock stepped back) goes out regardless.
        pending: dict[str, deque] = {}
        try:
            while True:
                stopping = self._stop_writer.is_set()  # read before draining: nothing left behind
                mono = time.monotonic()
                item = q.pop()
                while item is not None:
                    kind, batch = item
                    stream = pending.setdefault(kind, deque())
                    stream.extend((mono, rec[0], kind, rec) for rec in batch)
                    self._pending_records += len(batch)
                    item = q.pop()
                wall_limit = time.time_ns() - _REORDER_NS
                mono_limit = mono - 1.0
                released = []
                for stream in pending.values():
                    out = []
                    while stream and (
                        stopping or stream[0][1] <= wall_limit or stream[0][0] <= mono_limit
                    ):
                        _h, t, kind, rec = stream.popleft()
                        out.append((t, kind, rec))
                    if out:
                        released.append(out)
                if released:
                    entries = (
                        released[0]
                        if len(released) == 1
                        else list(heapq.merge(*released, key=_by_time))
                    )
                    self._pending_records -= len(entries)
                    self._write_entries(entries)
                if time.monotonic() - last_flush >= self.flush_interval_s:
                    self._flush()
                    last_flush = time.monotonic()
                if stopping:
                    break
                time.sleep(_WRITER_PERIOD_S)
            self._flush()
            self._close_file()
        except DiskFullError as exc:
            self.disk_full = True
            self.error = str(exc)
            self._event("error", f"disk full: recording stopped. {exc}")
            self._close_file()
        except Exception as exc:  # keep what is on disk; report instead of dying silently
            self.error = f"{type(exc).__name__}: {exc}"
            self._event("error", f"writer failed: {self.error}")
            try:
                self._close_file()
            except Exception:
                pass
        finally:
            self._writer_done.set()
            self._drain_discard()

    def _drain_discard(self) -> None:
        # After a disk-full stop the receive threads may still hand over batches; take them so
        # they never block, until the recorder is stopped.
        while not (self._stop_rx.is_set() and len(self._queue) == 0):
            if self._queue.pop() is None:
                time.sleep(0.05)

    def _write_entries(self, entries: list[tuple]) -> None:
        """Write ``(time_ns, kind, record)`` entries in order; count them per kind."""
        pcap = self._pcap
        frame = self._frames.frame
        limit = self.rotate_bytes
        msop = other = difop = 0
        for _t, kind, rec in entries:
            if kind == "nmea":
                time_ns, src_ip, payload = rec
                self.gnss_state.feed(time_ns, payload)
                addr = (src_ip or GNSS_IP, HOST_IP, NMEA_PORT, NMEA_PORT, GNSS_MAC)
            else:
                time_ns, src_ip, src_port, dst_ip, dst_port, payload = rec
                addr = (src_ip, dst_ip, src_port, dst_port, LIDAR_MAC)
            if limit is not None and self._full_after(pcap, len(payload), limit):
                self._rotate()
                pcap = self._pcap
            self._ip_id += 1
            pcap.write_frame(time_ns, frame(payload, *addr, HOST_MAC, self._ip_id))
            if kind == "msop":
                if len(payload) == _MSOP_LEN and payload[:8] == _MSOP_MAGIC:
                    msop += 1
                else:
                    other += 1
                self._loss_pending.append(payload)
            elif kind != "nmea":
                difop += 1
        self.msop_packets += msop
        self.other_packets += other
        self.difop_packets += difop
        # The loss estimate runs in numpy; a call per datagram would cost more than the datagram,
        # so payloads are gathered and estimated in chunks (at least at every flush).
        if len(self._loss_pending) >= 512:
            self._estimate_loss()

    def _estimate_loss(self) -> None:
        if self._loss_pending:
            self.loss.feed(self._loss_pending)
            self._loss_pending = []

    @staticmethod
    def _full_after(pcap: PcapWriter, payload_len: int, limit: int) -> bool:
        """Would one more record of ``payload_len`` take the file past ``limit`` bytes?"""
        if pcap.frames_written == 0:
            return False
        return pcap.bytes_written + _RECORD_OVERHEAD + payload_len > limit

    def _flush(self) -> None:
        # WholeRecordFile.flush writes and fsyncs; PcapWriter.flush would fsync a second time.
        self._estimate_loss()
        if self._file is not None and not self._file.closed:
            self._file.flush()

    def _close_file(self) -> None:
        f = self._file
        if f is None or f.closed:
            return
        try:
            f.close()
        finally:
            self._closed_bytes += f.committed

    def _rotate(self) -> None:
        self._flush()
        self._close_file()
        self._open_file(len(self.files))
        self._event("info", f"rotated to {self.files[-1]}")

    # -- status ----------------------------------------------------------------------------
    def _lidar_packets(self) -> int:
        return self.msop_packets + self.difop_packets + self.other_packets

    def _kernel_drops(self) -> int:
        return sum(r.kernel_drops for r in self._receivers)

    def _host_time_source(self) -> str:
        if any(r.kernel_timestamps for r in self._receivers):
            return "kernel (SO_TIMESTAMPNS)"
        return "time.time_ns()"

    def _free_bytes(self) -> int:
        now = time.monotonic()
        if now - self._free_cache[0] > 1.0:
            try:
                free = shutil.disk_usage(self.output.parent or ".").free
            except OSError:
                free = -1
            self._free_cache = (now, free)
        return self._free_cache[1]

    def snapshot(self) -> StatusSnapshot:
        """The current status (rates are averaged since the previous call)."""
        now = time.monotonic()
        t_prev, lidar_prev, nmea_prev = self._rate_prev
        lidar = self._lidar_packets()
        nmea = self.gnss_state.sentences
        if now - t_prev >= 0.5:
            self._rates = (
                (lidar - lidar_prev) / (now - t_prev),
                (nmea - nmea_prev) / (now - t_prev),
            )
            self._rate_prev = (now, lidar, nmea)
        wall_ns = time.time_ns()
        last_lidar = max((r.last_rx_ns for r in self._receivers), default=0)
        f = self._file
        current = (f.committed + f.pending) if f is not None and not f.closed else 0
        gnss = self._gnss
        return StatusSnapshot(
            elapsed_s=(self._t_end or now) - self._t0 if self._t0 else 0.0,
            lidar_packets=lidar,
            lidar_pps=self._rates[0],
            lidar_lost=self.loss.lost,
            lidar_loss_fraction=self.loss.loss_fraction,
            difop_packets=self.difop_packets,
            kernel_drops=self._kernel_drops(),
            nmea_sentences=nmea,
            nmea_per_s=self._rates[1],
            nmea_bad=self.gnss_state.bad,
            fix_quality=self.gnss_state.fix_quality,
            satellites=self.gnss_state.satellites,
            heading_deg=self.gnss_state.heading_deg,
            gnss_enabled=gnss is not None,
            gnss_connected=bool(gnss and gnss.stats.connected),
            gnss_gaps=len(gnss.stats.gaps) if gnss else 0,
            lidar_silent_s=(wall_ns - last_lidar) * 1e-9 if last_lidar else float("inf"),
            gnss_silent_s=(wall_ns - self.gnss_state.last_time_ns) * 1e-9
            if self.gnss_state.last_time_ns
            else float("inf"),
            file_path=str(self.files[-1]) if self.files else "",
            file_bytes=current,
            total_bytes=self._closed_bytes + current,
            files=len(self.files),
            free_bytes=self._free_bytes(),
            queued=len(self._queue) + self._pending_records,
            disk_full=self.disk_full,
        )

    def summary(self, reason: str = "") -> RecordSummary:
        gnss = self._gnss
        end = self._t_end or time.monotonic()
        f = self._file
        current = f.committed if f is not None and not f.closed else 0
        return RecordSummary(
            files=[str(p) for p in self.files],
            bytes_written=self._closed_bytes + current,
            duration_s=end - self._t0 if self._t0 else 0.0,
            lidar_packets=self._lidar_packets(),
            msop_packets=self.msop_packets,
            difop_packets=self.difop_packets,
            other_lidar_packets=self.other_packets,
            filtered_packets=sum(r.filtered for r in self._receivers),
            lidar_lost_estimate=self.loss.lost,
            lidar_time_jumps=self.loss.time_jumps,
            kernel_drops=self._kernel_drops(),
            nmea_sentences=self.gnss_state.sentences,
            nmea_bad=self.gnss_state.bad,
            nmea_skipped_bytes=gnss.skipped_bytes if gnss else 0,
            gnss_gaps=[(a * 1e-9, b * 1e-9) for a, b in gnss.stats.gaps] if gnss else [],
            gnss_reopens=max(0, gnss.stats.opens - 1) if gnss else 0,
            gnss_down_at_end=bool(gnss and gnss.stats.down_at_end),
            disk_full=self.disk_full,
            records_not_written=f.records_lost if f is not None else 0,
            stop_reason="disk full" if self.disk_full else reason,
            error=self.error,
            timestamps=self._host_time_source(),
        )
