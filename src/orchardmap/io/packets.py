"""Packet sources: every UDP datagram of a pcap, pcapng or ROS 2 bag, with its host capture time.

:func:`iter_datagrams` is the one entry point. It detects the container from the file's first
bytes (classic pcap in either byte order with microsecond or nanosecond stamps, pcapng, a ROS 2
bag folder, ``.db3`` or ``.mcap``), walks the link layer (Ethernet with 802.1Q/802.1ad tags, Linux
cooked SLL and SLL2, raw IP as DLT 101/12/14/228, BSD loopback DLT 0/108) and yields one
:class:`Datagram` per IPv4/UDP packet. Everything else — ARP, IPv6, TCP, ICMP, IP fragments — is
counted in :class:`ReadStats` as stray and skipped. :func:`classify` then sorts a datagram by
length and magic bytes (and the NMEA port), so that a Velodyne position packet or another sensor's
traffic is never handed to a LiDAR decoder.

Why the classic-pcap and pcapng record walk is done here with :mod:`struct` rather than by
``dpkt.pcap.UniversalReader``: dpkt returns float (or ``Decimal``) timestamps, which cannot hold a
nanosecond UTC stamp exactly (a float64 near 1.7e9 s has a 238 ns step); it builds one Python
object per record header, which alone would halve the throughput; it reads only the first
interface of a pcapng file (its link type and time resolution are applied to every packet); and it
raises ``NeedData`` on a truncated record without saying where. dpkt still parses the pcapng
section and interface blocks here (``SectionHeaderBlock``, ``InterfaceDescriptionBlock`` and
their options), and the tests check every payload and stamp against ``UniversalReader``.

The build's passes (:func:`iter_classified_runs`, :func:`iter_nmea`) read a classic pcap in runs:
from a LiDAR data record, the following records are assumed to have its length, and their
headers (lengths, addresses, ports, magic bytes) are checked with numpy a window of records at
a time; a run of same-shape data records goes to the decoder as one 2-D array. Anything that
does not fit (other lengths, DIFOP, another sensor's interleaved stream, damage) falls back to
the record-by-record walk, and every count comes out the same (``_BATCHED_READS = False``
forces that walk, which the tests compare the runs against). The walk memory-maps a settled
file but its last MiB (see ``_map_file``); a file modified in the last seconds is read.
"""

from __future__ import annotations

import gzip
import logging
import mmap
import os
import socket
import struct
import time
import warnings
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from orchardmap.errors import PcapError, UnknownFormatError

log = logging.getLogger(__name__)

NMEA_PORT = 10110
MSOP_PORT = 6699
DIFOP_PORT = 7788
VLP16_DATA_PORT = 2368
VLP16_POSITION_PORT = 8308

KINDS = ("rs16_msop", "helios_msop", "rs_difop", "vlp16_data", "vlp16_position", "nmea", "stray")
LIDAR_DATA_KINDS = ("rs16_msop", "helios_msop", "vlp16_data")

RS_PACKET_LEN = 1248
VLP16_DATA_LEN = 1206
VLP16_POSITION_LEN = 512
RS16_MSOP_ID = bytes.fromhex("55aa050a5aa550a0")
HELIOS_MSOP_ID = bytes.fromhex("55aa055a")
RS_DIFOP_ID = bytes.fromhex("a5ff005a11115555")
VLP_BLOCK_FLAG = b"\xff\xee"
_NMEA_MAX_LEN = 1024
# link + IPv4 (with options) + UDP headers are well under 256 bytes
_NMEA_MAX_CAPLEN = _NMEA_MAX_LEN + 256

# Link types (https://www.tcpdump.org/linktypes.html).
LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW_12 = 12
LINKTYPE_RAW_14 = 14
LINKTYPE_RAW = 101
LINKTYPE_LOOP = 108
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_LINUX_SLL2 = 276
SUPPORTED_LINKTYPES = {
    LINKTYPE_NULL: "BSD loopback",
    LINKTYPE_ETHERNET: "Ethernet",
    LINKTYPE_RAW_12: "raw IP",
    LINKTYPE_RAW_14: "raw IP",
    LINKTYPE_RAW: "raw IP",
    LINKTYPE_LOOP: "OpenBSD loopback",
    LINKTYPE_LINUX_SLL: "Linux cooked (SLL)",
    LINKTYPE_IPV4: "raw IPv4",
    LINKTYPE_LINUX_SLL2: "Linux cooked v2 (SLL2)",
}

_PCAP_MAGICS = {
    # magic as read little-endian -> (byte order, nanoseconds)
    0xA1B2C3D4: ("<", False),
    0xA1B23C4D: ("<", True),
    0xD4C3B2A1: (">", False),
    0x4D3CB2A1: (">", True),
}
_PCAPNG_SHB = 0x0A0D0D0A
_GZIP_MAGIC = b"\x1f\x8b"
_SQLITE_MAGIC = b"SQLite format 3\x00"
_MCAP_MAGIC = b"\x89MCAP0\r\n"

_ETHERTYPE_IPV4 = 0x0800
_ETHERTYPE_VLAN = (0x8100, 0x88A8, 0x9100)
_CHUNK = 1 << 22
# Larger than any real link-layer frame; a bigger caplen means the record walk lost its place.
_MAX_CAPLEN = 1 << 18

#: Read same-shape records in runs with numpy where the container allows (classic pcap);
#: False walks every record on its own, the reference that the runs must reproduce.
_BATCHED_READS = True
# Payload magics that start a run of LiDAR data records, and their length.
_RUN_MAGICS = (RS16_MSOP_ID, HELIOS_MSOP_ID)
_RUN_PAYLOAD_LEN = RS_PACKET_LEN
# Ethernet + IPv4 (no options) + UDP headers before the payload.
_ETH_UDP_HEADERS = 42
# Records checked at once when a run starts; doubled while the run goes on.
_RUN_WINDOW = 32
_RUN_WINDOW_MAX = 4096
# Data records in one run at most.
_RUN_MAX_RECORDS = 4096

_U16 = struct.Struct("!H")
_IP_FIXED = struct.Struct("!BxHxxHxB")  # ver/ihl, total length, flags/fragment, protocol
_UDP = struct.Struct("!HHH")
# Ethernet II + 20-byte IPv4 + UDP: ethertype, ver/ihl, total length, flags/fragment, protocol,
# source and destination address as one 64-bit word, ports, UDP length.
_ETH_IPV4_UDP = struct.Struct("!12xHBxH2xHxB2xQHHH")


class Datagram(NamedTuple):
    """One UDP datagram as captured.

    Attributes
    ----------
    time_ns : int
        Host capture time, UTC nanoseconds since 1970 (for a ROS bag: the packet's stamp).
    src_ip, dst_ip : str
        Dotted IPv4 addresses.
    src_port, dst_port : int
        UDP ports.
    payload : bytes
        The UDP payload (what the sensor sent).
    """

    time_ns: int
    src_ip: str
    dst_ip: str
    src_port: int
    dst_port: int
    payload: bytes

    @property
    def time_s(self) -> float:
        """Host capture time, UTC seconds (float; use ``time_ns`` where nanoseconds matter)."""
        return self.time_ns * 1e-9


class DatagramRun:
    """Consecutive UDP datagrams of one stream whose records have the same shape, read at once.

    Every datagram of a run has the same addresses, ports and payload length, and its payload
    opens with the same magic bytes, so :func:`classify` gives all of them one kind. The
    payloads are a read-only view into the reader's buffer (the memory-mapped file or a chunk
    read from it) when the run is one stretch of records, and a writable copy when NMEA
    sentences captured between its records split it into stretches. A view is read before
    the next item is asked for: the reader hands the pages behind it back to the kernel as it
    walks on (a view kept and read later faults them in again, and they stay resident).

    Attributes
    ----------
    time_ns : (n,) int64
        Host capture times, UTC nanoseconds since 1970.
    src_ip, dst_ip : str
        Dotted IPv4 addresses.
    src_port, dst_port : int
        UDP ports.
    payloads : (n, L) uint8
        The UDP payloads, one row per datagram.
    """

    __slots__ = ("time_ns", "src_ip", "dst_ip", "src_port", "dst_port", "payloads")

    def __init__(self, time_ns, src_ip, dst_ip, src_port, dst_port, payloads) -> None:
        self.time_ns = time_ns
        self.src_ip = src_ip
        self.dst_ip = dst_ip
        self.src_port = src_port
        self.dst_port = dst_port
        self.payloads = payloads

    def __len__(self) -> int:
        return self.payloads.shape[0]

    @property
    def time_s(self) -> np.ndarray:
        """Host capture times, UTC seconds (float64, as :attr:`Datagram.time_s` of each)."""
        return self.time_ns.astype(np.float64) * 1e-9

    def datagrams(self) -> Iterator[Datagram]:
        """The run as single :class:`Datagram` objects."""
        for t, p in zip(self.time_ns.tolist(), self.payloads, strict=True):
            yield Datagram(t, self.src_ip, self.dst_ip, self.src_port, self.dst_port, p.tobytes())


@dataclass
class ReadStats:
    """Counts gathered while reading one input.

    Attributes
    ----------
    container : str
        ``pcap``, ``pcapng``, ``rosbag2`` (set by the reader).
    link_types : Counter
        Records per link-layer type name.
    records : int
        Link-layer records (or bag packets) read.
    datagrams : int
        IPv4/UDP datagrams yielded.
    by_port : Counter
        Datagrams per UDP destination port.
    by_kind : Counter
        Datagrams per :func:`classify` kind (filled by :func:`iter_classified`).
    stray : Counter
        Skipped traffic by reason (``arp``, ``ipv6``, ``tcp``, ``ip_fragment`` …) plus ``udp`` for
        datagrams that no reader wants.
    problems : Counter
        Damage found, by name (``truncated``, ``snapped_record``, ``bad_ip_header`` …).
    truncated_at : int or None
        Byte offset of the first incomplete record of a truncated capture.
    first_time_ns, last_time_ns : int or None
        Host time span of the records read.
    """

    container: str = ""
    link_types: Counter = field(default_factory=Counter)
    records: int = 0
    datagrams: int = 0
    by_port: Counter = field(default_factory=Counter)
    by_kind: Counter = field(default_factory=Counter)
    stray: Counter = field(default_factory=Counter)
    problems: Counter = field(default_factory=Counter)
    truncated_at: int | None = None
    first_time_ns: int | None = None
    last_time_ns: int | None = None

    @property
    def stray_total(self) -> int:
        """Records skipped as traffic no reader wants."""
        return sum(self.stray.values())

    def to_dict(self) -> dict:
        """Plain JSON-able dict of every count."""
        return {
            "container": self.container,
            "link_types": dict(self.link_types),
            "records": self.records,
            "datagrams": self.datagrams,
            "by_port": {str(k): v for k, v in sorted(self.by_port.items())},
            "by_kind": dict(self.by_kind),
            "stray": dict(self.stray),
            "problems": dict(self.problems),
            "truncated_at": self.truncated_at,
            "first_time_ns": self.first_time_ns,
            "last_time_ns": self.last_time_ns,
        }


def classify(datagram: Datagram) -> str:
    """Sort a datagram by payload length, magic bytes and port.

    Returns one of ``rs16_msop``, ``helios_msop``, ``rs_difop``, ``vlp16_data``,
    ``vlp16_position``, ``nmea``, ``stray``.

    >>> classify(Datagram(0, "1.1.1.1", "2.2.2.2", 10110, 10110, b"$GPHDT,1.0,T*00\\r\\n"))
    'nmea'
    >>> classify(Datagram(0, "1.1.1.1", "2.2.2.2", 6699, 6699, b"\\x55\\xaa" + bytes(1246)))
    'stray'
    """
    return classify_payload(datagram.payload, datagram.dst_port)


def classify_payload(payload: bytes, dst_port: int) -> str:
    """:func:`classify` on a bare payload and its UDP destination port."""
    n = len(payload)
    if n == RS_PACKET_LEN:
        if payload.startswith(RS16_MSOP_ID):
            return "rs16_msop"
        if payload.startswith(HELIOS_MSOP_ID):
            return "helios_msop"
        if payload.startswith(RS_DIFOP_ID):
            return "rs_difop"
        return "stray"
    if n == VLP16_DATA_LEN:
        # Twelve 100-byte blocks, each opening with the flag 0xFFEE (little-endian on the wire).
        if payload[0:2] == VLP_BLOCK_FLAG and payload[1100:1102] == VLP_BLOCK_FLAG:
            return "vlp16_data"
        return "stray"
    if n == VLP16_POSITION_LEN and dst_port == VLP16_POSITION_PORT:
        return "vlp16_position"
    if 6 <= n <= _NMEA_MAX_LEN and payload[0] in b"$!" and payload.isascii():
        return "nmea"
    return "stray"


def detect_container(path: str | os.PathLike[str]) -> str:
    """The container of ``path``: ``pcap``, ``pcapng`` or ``rosbag2``.

    Raises
    ------
    UnknownFormatError
        The file is none of these (or cannot be opened).
    """
    p = Path(path)
    if p.is_dir():
        if (p / "metadata.yaml").is_file() or any(p.glob("*.db3")) or any(p.glob("*.mcap")):
            return "rosbag2"
        raise UnknownFormatError(
            f"{p}: a folder, but not a ROS 2 bag (no metadata.yaml, .db3 or .mcap)"
        )
    try:
        with open(p, "rb") as f:
            head = f.read(16)
    except OSError as exc:
        raise UnknownFormatError(f"{p}: cannot open ({exc.strerror or exc})") from exc
    if head.startswith(_GZIP_MAGIC):
        # a compressed capture (tcpdump -w - | gzip, Wireshark's .pcap.gz / .pcapng.gz)
        with _SafeGzip(p) as g:
            inner = g.read(16)
        if len(inner) >= 4:
            magic = struct.unpack_from("<I", inner)[0]
            if magic in _PCAP_MAGICS:
                return "pcap"
            if magic == _PCAPNG_SHB:
                return "pcapng"
        raise UnknownFormatError(f"{p}: gzip file that holds no pcap or pcapng")
    if len(head) >= 4:
        magic = struct.unpack_from("<I", head)[0]
        if magic in _PCAP_MAGICS:
            return "pcap"
        if magic == _PCAPNG_SHB:
            return "pcapng"
    if head.startswith(_SQLITE_MAGIC) or head.startswith(_MCAP_MAGIC):
        return "rosbag2"
    if head.startswith(b"#ROSBAG V2.0"):
        raise UnknownFormatError(
            f"{p}: a ROS 1 bag; convert it to ROS 2 first "
            f"(rosbags-convert --src {p.name} --dst DIR)"
        )
    raise UnknownFormatError(f"{p}: not a pcap, pcapng or ROS 2 bag (first bytes {head[:8].hex()})")


class _SafeGzip:
    """A gzip file whose reads stop (with ``error`` set) at damage instead of raising, so that
    everything decompressed before a cut-off or corrupt stream is kept."""

    _PIECE = 1 << 18

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._f = gzip.open(path, "rb")
        self.error: str | None = None

    def read(self, n: int = -1) -> bytes:
        if self.error is not None:
            return b""
        out = []
        left = n if n >= 0 else 1 << 62
        while left > 0:
            try:
                piece = self._f.read(min(left, self._PIECE))
            except (EOFError, OSError, zlib.error) as exc:
                self.error = f"gzip stream damaged ({exc})"
                break
            if not piece:
                break
            out.append(piece)
            left -= len(piece)
        return b"".join(out)

    def seek(self, offset: int) -> None:
        try:
            self._f.seek(offset)
        except (EOFError, OSError, zlib.error) as exc:
            self.error = f"gzip stream damaged ({exc})"

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> _SafeGzip:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def iter_datagrams(
    path: str | os.PathLike[str], *, stats: ReadStats | None = None
) -> Iterator[Datagram]:
    """Every IPv4/UDP datagram of a capture, in file order.

    Parameters
    ----------
    path : path
        pcap (µs or ns, either byte order), pcapng, or a ROS 2 bag (folder, ``.db3`` or ``.mcap``).
    stats : ReadStats, optional
        Filled while iterating: records, datagrams per port and per :func:`classify` kind, stray
        traffic, problems.

    Yields
    ------
    Datagram
        Host time in UTC nanoseconds, addresses, ports and payload.

    Raises
    ------
    UnknownFormatError, PcapError, RosbagError
        The input cannot be read at all. A truncated capture is not an error: every complete
        record is yielded, then a :class:`UserWarning` names the byte offset where it ends.
    """
    for _kind, d in iter_classified(path, stats=stats):
        yield d


def iter_classified(
    path: str | os.PathLike[str], *, stats: ReadStats | None = None
) -> Iterator[tuple[str, Datagram]]:
    """``(classify(d), d)`` for every datagram of :func:`iter_datagrams` (same arguments)."""
    return _classified(path, ReadStats() if stats is None else stats, runs=False)


def iter_classified_runs(
    path: str | os.PathLike[str], *, stats: ReadStats | None = None
) -> Iterator[tuple[str, Datagram | DatagramRun]]:
    """:func:`iter_classified`, with runs of same-shape LiDAR data records read at once.

    In a classic pcap (plain or gzip) of untagged Ethernet, consecutive RS-16 or Helios data
    records of one stream come as one :class:`DatagramRun` ``(kind, run)``; everything else (other
    lengths, NMEA, DIFOP, damaged records, other containers) as ``(kind, datagram)``. Every
    datagram comes once and every count in ``stats`` is that of :func:`iter_classified`; the
    order is that of :func:`iter_classified` too, except that NMEA sentences captured between
    the records of a run come right after the run (in their own order).
    """
    return _classified(path, ReadStats() if stats is None else stats, runs=_BATCHED_READS)


def _classified(
    path: str | os.PathLike[str], stats: ReadStats, runs: bool
) -> Iterator[tuple[str, Datagram | DatagramRun]]:
    by_kind = stats.by_kind
    stray = stats.stray
    for d in _iter_raw(path, stats, runs=runs):
        if d.__class__ is DatagramRun:
            # a run shares the payload length and magic bytes that classify() reads, and those
            # are of LiDAR data (never stray)
            kind = classify_payload(d.payloads[0].tobytes(), d.dst_port)
            by_kind[kind] += len(d)
            yield kind, d
            continue
        kind = classify_payload(d.payload, d.dst_port)
        by_kind[kind] += 1
        if kind == "stray":
            stray["udp"] += 1
        yield kind, d


def _iter_raw(
    path: str | os.PathLike[str], stats: ReadStats, runs: bool = False
) -> Iterator[Datagram | DatagramRun]:
    kind = detect_container(path)
    stats.container = kind
    if kind == "rosbag2":
        from orchardmap.io.rosbag import iter_bag_datagrams

        yield from iter_bag_datagrams(path, stats=stats)
        return
    with open(path, "rb") as raw:
        gz = raw.read(2) == _GZIP_MAGIC
        raw.seek(0)
        f = _SafeGzip(path) if gz else raw
        with f:
            if gz:
                stats.container += ".gz"
            if kind == "pcap":
                yield from _iter_pcap(f, stats, str(path), runs=runs)
            else:
                yield from _iter_pcapng(f, stats, str(path))
            if gz and f.error:
                stats.problems["gzip_damaged"] += 1
                warnings.warn(
                    f"{path}: {f.error}; every record before the damage was read", stacklevel=2
                )


# --------------------------------------------------------------------------------------------
# link layer -> IPv4 -> UDP


def _link_offset(linktype: int) -> int | None:
    """Fixed header length before the IP header, or None when the link type is unsupported."""
    if linktype in (LINKTYPE_RAW, LINKTYPE_RAW_12, LINKTYPE_RAW_14, LINKTYPE_IPV4):
        return 0
    if linktype in (LINKTYPE_NULL, LINKTYPE_LOOP):
        return 4
    if linktype == LINKTYPE_ETHERNET:
        return 14
    if linktype == LINKTYPE_LINUX_SLL:
        return 16
    if linktype == LINKTYPE_LINUX_SLL2:
        return 20
    return None


def _ethertype_reason(etype: int) -> str:
    """The stray count a frame of a non-IPv4 ethertype goes to."""
    return "arp" if etype == 0x0806 else "ipv6" if etype == 0x86DD else "other_ethertype"


def _make_frame_parser(linktype: int, stats: ReadStats):
    """A function ``(buf, start, end) -> (src_ip, dst_ip, src_port, dst_port, payload) | None``.

    ``buf[start:end]`` is one captured link-layer frame. None means skipped (and counted).
    """
    stray = stats.stray
    problems = stats.problems
    u16 = _U16.unpack_from
    ip_fixed = _IP_FIXED.unpack_from
    udp = _UDP.unpack_from
    ntoa = socket.inet_ntoa
    ip_cache: dict[bytes, str] = {}

    def addr(raw: bytes) -> str:
        s = ip_cache.get(raw)
        if s is None:
            if len(ip_cache) > 4096:
                ip_cache.clear()
            s = ip_cache[raw] = ntoa(raw)
        return s

    def ip_udp(buf: bytes, o: int, end: int):
        if end - o < 20:
            if end - o >= 1 and buf[o] >> 4 == 6:
                stray["ipv6"] += 1
            else:
                problems["short_ip_header"] += 1
            return None
        vihl, total_len, frag, proto = ip_fixed(buf, o)
        if vihl >> 4 != 4:
            if vihl >> 4 == 6:
                stray["ipv6"] += 1
            else:
                problems["bad_ip_header"] += 1
            return None
        ihl = (vihl & 0x0F) * 4
        if ihl < 20 or total_len < ihl:
            problems["bad_ip_header"] += 1
            return None
        if frag & 0x3FFF:  # more-fragments flag or a fragment offset
            stray["ip_fragment"] += 1
            return None
        if proto != 17:
            stray["tcp" if proto == 6 else "icmp" if proto == 1 else "other_ip"] += 1
            return None
        ip_end = o + total_len
        if ip_end > end:
            # VLP-16 position packets claim an IP length of 1234 in a 554-byte frame; the UDP
            # length is right, so trust it when it fits what was captured.
            problems["ip_length_exceeds_frame"] += 1
            ip_end = end
        u = o + ihl
        if ip_end - u < 8:
            problems["bad_udp_header"] += 1
            return None
        sport, dport, ulen = udp(buf, u)
        if ulen < 8 or u + ulen > ip_end:
            problems["bad_udp_length"] += 1
            return None
        return (
            addr(buf[o + 12 : o + 16]),
            addr(buf[o + 16 : o + 20]),
            sport,
            dport,
            buf[u + 8 : u + ulen],
        )

    if linktype == LINKTYPE_ETHERNET:
        fast = _ETH_IPV4_UDP.unpack_from
        pair_cache: dict[int, tuple[str, str]] = {}

        def parse(buf: bytes, start: int, end: int):
            # Fast path: untagged Ethernet, IPv4 without options, unfragmented UDP — one unpack.
            if end - start >= 42:
                etype, vihl, total_len, frag, proto, addrs, sport, dport, ulen = fast(buf, start)
                if (
                    etype == 0x0800
                    and vihl == 0x45
                    and proto == 17
                    and not frag & 0x3FFF
                    and 8 <= ulen <= total_len - 20
                    and start + 14 + total_len <= end
                ):
                    pair = pair_cache.get(addrs)
                    if pair is None:
                        if len(pair_cache) > 4096:
                            pair_cache.clear()
                        raw = addrs.to_bytes(8, "big")
                        pair = pair_cache[addrs] = (ntoa(raw[:4]), ntoa(raw[4:]))
                    return pair[0], pair[1], sport, dport, buf[start + 42 : start + 34 + ulen]
            if end - start < 14:
                problems["short_frame"] += 1
                return None
            o = start + 12
            etype = u16(buf, o)[0]
            for _ in range(2):  # up to two stacked tags (802.1Q inside 802.1ad)
                if etype not in _ETHERTYPE_VLAN:
                    break
                o += 4
                if end - o < 2:
                    problems["short_frame"] += 1
                    return None
                etype = u16(buf, o)[0]
            if etype != _ETHERTYPE_IPV4:
                stray[_ethertype_reason(etype)] += 1
                return None
            return ip_udp(buf, o + 2, end)

        return parse

    if linktype in (LINKTYPE_LINUX_SLL, LINKTYPE_LINUX_SLL2):
        proto_at = 14 if linktype == LINKTYPE_LINUX_SLL else 0
        hdr = _link_offset(linktype)

        def parse(buf: bytes, start: int, end: int):
            if end - start < hdr:
                problems["short_frame"] += 1
                return None
            etype = u16(buf, start + proto_at)[0]
            if etype != _ETHERTYPE_IPV4:
                stray[_ethertype_reason(etype)] += 1
                return None
            return ip_udp(buf, start + hdr, end)

        return parse

    hdr = _link_offset(linktype)
    if hdr is None:
        return None

    def parse(buf: bytes, start: int, end: int):
        # raw IP and loopback: the IP version nibble tells v4 from v6 (the loopback AF word is in
        # the capturing host's byte order, so it is not worth decoding)
        if end - start < hdr:
            problems["short_frame"] += 1
            return None
        return ip_udp(buf, start + hdr, end)

    return parse


# --------------------------------------------------------------------------------------------
# classic pcap


def _note_time(stats: ReadStats, first: int | None, last: int | None) -> None:
    if first is not None and (stats.first_time_ns is None or first < stats.first_time_ns):
        stats.first_time_ns = first
    if last is not None and (stats.last_time_ns is None or last > stats.last_time_ns):
        stats.last_time_ns = last


def _truncated(stats: ReadStats, name: str, offset: int, missing: str) -> None:
    stats.problems["truncated"] += 1
    if stats.truncated_at is None:
        stats.truncated_at = offset
    warnings.warn(
        f"{name}: capture truncated at byte offset {offset} ({missing}); "
        f"every complete record before it was read",
        stacklevel=3,
    )


_RESYNC_WINDOW = 1 << 20
_RESYNC_LIMIT = 64 << 20


def _skipped(stats: ReadStats, name: str, bad: int, good: int) -> None:
    stats.problems["resync"] += 1
    stats.problems["skipped_bytes"] += good - bad
    warnings.warn(
        f"{name}: damaged record at byte offset {bad}; skipped {good - bad} bytes to the next "
        f"good record at byte offset {good}",
        stacklevel=3,
    )


def _resync_pcap(
    f: BinaryIO, start: int, order: str, nano: bool, last_sec: int | None
) -> int | None:
    """File offset of the next place where two record headers in a row look right, or None."""
    frac_max = 1_000_000_000 if nano else 1_000_000
    rec = struct.Struct(order + "IIII").unpack_from

    def plausible(sec: int, frac: int, caplen: int, origlen: int) -> bool:
        return (
            caplen <= _MAX_CAPLEN
            and caplen <= origlen <= 4 * _MAX_CAPLEN
            and frac < frac_max
            and (last_sec is None or abs(sec - last_sec) < 7 * 86400)
        )

    offset = start
    while offset - start < _RESYNC_LIMIT:
        f.seek(offset)
        window = f.read(_RESYNC_WINDOW + _MAX_CAPLEN + 32)
        at_eof = len(window) < _RESYNC_WINDOW + _MAX_CAPLEN + 32
        limit = min(_RESYNC_WINDOW, max(0, len(window) - 15))
        for i in _header_candidates(window, limit, order, frac_max, last_sec).tolist():
            h = rec(window, i)
            nxt = i + 16 + h[2]
            if at_eof and nxt == len(window):
                return offset + i
            if nxt + 16 <= len(window) and plausible(*rec(window, nxt)):
                return offset + i
        if at_eof:
            return None
        offset += _RESYNC_WINDOW
    return None


def _header_candidates(
    window: bytes, limit: int, order: str, frac_max: int, last_sec: int | None
) -> np.ndarray:
    """Sorted offsets below ``limit`` whose 16 bytes could be a pcap record header (vectorised
    over the four byte alignments of 32-bit words)."""
    found = []
    for a in range(4):
        m = (len(window) - a) // 4
        if m < 4:
            continue
        w = np.frombuffer(window, np.dtype(order + "u4"), count=m, offset=a).astype(np.int64)
        sec, frac, cap, orig = w[:-3], w[1:-2], w[2:-1], w[3:]
        ok = (cap <= _MAX_CAPLEN) & (cap <= orig) & (orig <= 4 * _MAX_CAPLEN) & (frac < frac_max)
        if last_sec is not None:
            ok &= np.abs(sec - last_sec) < 7 * 86400
        idx = a + 4 * np.flatnonzero(ok)
        found.append(idx[idx < limit])
    if not found:
        return np.zeros(0, np.int64)
    return np.sort(np.concatenate(found))


_PCAPNG_BLOCK_TYPES = {1, 2, 3, 4, 5, 6, 9, 10, _PCAPNG_SHB, 0x00000BAD, 0x40000BAD}
_PCAPNG_BLOCK_TYPE_LIST = np.array(sorted(_PCAPNG_BLOCK_TYPES), np.int64)


def _resync_pcapng(f: BinaryIO, start: int, order: str) -> int | None:
    """File offset of the next block whose type is known and whose two lengths agree."""
    hdr = struct.Struct(order + "II").unpack_from
    u32 = struct.Struct(order + "I").unpack_from
    offset = start - (start % 4)  # blocks are 32-bit aligned
    if offset < start:
        offset += 4
    while offset - start < _RESYNC_LIMIT:
        f.seek(offset)
        window = f.read(_RESYNC_WINDOW + _MAX_CAPLEN + 128)
        at_eof = len(window) < _RESYNC_WINDOW + _MAX_CAPLEN + 128
        limit = min(_RESYNC_WINDOW, max(0, len(window) - 11))
        w = np.frombuffer(window, np.dtype(order + "u4"), count=len(window) // 4).astype(np.int64)
        btype, blen = w[:-1], w[1:]
        ok = np.isin(btype, _PCAPNG_BLOCK_TYPE_LIST) & (
            (btype == _PCAPNG_SHB) | ((blen >= 12) & (blen <= _MAX_CAPLEN + 64) & (blen % 4 == 0))
        )
        for k in np.flatnonzero(ok).tolist():
            i = 4 * k
            if i >= limit:
                break
            bt, bl = hdr(window, i)
            if bt == _PCAPNG_SHB:
                # a new section is recognised by its byte-order magic
                if window[i + 8 : i + 12] in (b"\x4d\x3c\x2b\x1a", b"\x1a\x2b\x3c\x4d"):
                    return offset + i
            elif i + bl <= len(window) and u32(window, i + bl - 4)[0] == bl:
                return offset + i
        if at_eof:
            return None
        offset += _RESYNC_WINDOW
    return None


def iter_nmea(
    path: str | os.PathLike[str],
    *,
    stats: ReadStats | None = None,
    position_packets: bool = False,
) -> Iterator[Datagram]:
    """The datagrams :func:`iter_classified` calls ``nmea``, in capture order.

    With ``position_packets`` the ``vlp16_position`` datagrams (a Velodyne's GPS input: an
    RMC inside) come too, in their place in the capture.

    In a plain (uncompressed) pcap a record too long to hold an NMEA sentence is stepped over
    from its record header alone, without parsing its frame — a stretch of records of one
    length at once — so reading the GNSS track of a LiDAR capture costs little more than a walk
    over the record headers; other containers go through :func:`iter_classified`. ``stats``
    then counts the NMEA datagrams only.
    """
    stats = ReadStats() if stats is None else stats
    kind = detect_container(path)
    plain = False
    if kind == "pcap":
        with open(path, "rb") as raw:
            plain = raw.read(2) != _GZIP_MAGIC
    wanted = ("nmea", "vlp16_position") if position_packets else ("nmea",)
    if not plain:
        for k, d in iter_classified(path, stats=stats):
            if k in wanted:
                yield d
        return
    stats.container = kind
    by_kind = stats.by_kind
    with open(path, "rb") as f:
        for d in _iter_pcap(
            f, stats, str(path), skip_caplen_above=_NMEA_MAX_CAPLEN, runs=_BATCHED_READS
        ):
            k = classify_payload(d.payload, d.dst_port)
            if k in wanted:
                by_kind[k] += 1
                yield d


# Bytes (from the start of a record header) that the records of a run share with its first:
# caplen and origlen, then in the frame the ethertype, IP version/IHL, total length,
# flags/fragment offset, protocol, addresses, ports and UDP length. Time stamps, MAC addresses,
# IP identification and checksums may differ.
_RUN_SAME_BYTES = np.r_[8:16, 16 + np.r_[12:15, 16:18, 20:22, 23, 26:40]]
_RUN_MAGIC_BYTES = {
    m: np.r_[_RUN_SAME_BYTES, 16 + _ETH_UDP_HEADERS + np.arange(len(m))] for m in _RUN_MAGICS
}


def _word_mask(same_bytes: np.ndarray) -> np.ndarray:
    """(W,) uint64: record bytes 8.. (from the caplen on) as W 64-bit words in native order,
    all ones over ``same_bytes`` (byte offsets from the record start, each at least 8) and zero
    elsewhere."""
    mask = np.zeros(-(-(int(same_bytes.max()) - 7) // 8) * 8, np.uint8)
    mask[same_bytes - 8] = 0xFF
    return mask.view(np.uint64)


_LENGTH_MASK = _word_mask(np.r_[8:16])
_RUN_MASKS = {m: _word_mask(b) for m, b in _RUN_MAGIC_BYTES.items()}


def _length_run(buf, pos: int, stride: int, ref: int, mask: np.ndarray, limit: int) -> int:
    """Records from ``buf[pos]`` on (at most ``limit``), ``stride`` bytes apart and complete in
    ``buf``, whose bytes under ``mask`` (from :func:`_word_mask`) equal those of the record at
    ``buf[ref]``.

    Records are compared a window at a time, doubled while they all match, so a run that ends
    after ``k`` records costs O(k), not the longest run there could be.
    """
    avail = min(limit, (len(buf) - pos) // stride)
    w = mask.shape[0]
    want = np.ndarray((w,), np.uint64, buf, ref + 8) & mask
    n = 0
    window = _RUN_WINDOW
    while n < avail:
        m = min(window, avail - n)
        words = np.ndarray((m, w), np.uint64, buf, pos + n * stride + 8, (stride, 8))
        same = ((words & mask) == want).all(axis=1)
        k = int(same.argmin())
        if not same[k]:
            return n + k
        n += m
        window = min(2 * window, _RUN_WINDOW_MAX)
    return n


def _same_length_run(buf, pos: int, stride: int) -> int:
    """Records from ``buf[pos]`` on whose caplen and origlen are those of the first, assuming
    each is ``stride`` bytes long (at least 1)."""
    return max(1, _length_run(buf, pos, stride, pos, _LENGTH_MASK, len(buf)))


def _lidar_run(buf, pos: int, stats: ReadStats, parse, rec, u4: np.dtype, frac_mult: int):
    """The run of LiDAR data records that starts at ``buf[pos]`` (an Ethernet record of
    ``_RUN_PAYLOAD_LEN`` payload bytes), or None when there is no run of at least two.

    The run goes on past NMEA sentences between its records: those are held back and handed out
    right after the run (their order among themselves kept); any other record ends it. The walk
    compares the record headers and magic bytes of the run (``_RUN_MAGIC_BYTES``) with the
    first's a window of records at a time, and ends the run at the first that differs, which the
    record-by-record walk then takes. Nothing is counted before the run is known.

    Returns ``(run, held, end, records, last_time_ns)``: the :class:`DatagramRun`, the
    datagrams to hand out after it, the buffer offset after the last record taken, the records
    taken and the time of the last one.
    """
    fast = _ETH_IPV4_UDP.unpack_from
    head = fast(buf, pos + 16)
    etype, vihl, total_len, frag, proto, _a, _sp, _dp, ulen = head
    if not (
        etype == _ETHERTYPE_IPV4
        and vihl == 0x45
        and proto == 17
        and not frag & 0x3FFF
        and ulen == _RUN_PAYLOAD_LEN + 8
        and total_len == ulen + 20
    ):
        return None  # not the per-record parser's fast path, which the run's records all take
    p0 = pos + 16 + _ETH_UDP_HEADERS
    for magic in _RUN_MAGICS:
        if buf[p0 : p0 + len(magic)] == magic:
            break
    else:
        return None
    stride = 16 + _ETH_UDP_HEADERS + _RUN_PAYLOAD_LEN
    if (
        len(buf) - pos < 2 * stride
        or fast(buf, pos + stride + 16) != head
        or rec(buf, pos + stride)[2:] != rec(buf, pos)[2:]
    ):
        # the next record is not of this stream (another sensor's, interleaved): no run, and
        # not even one window of numpy work
        return None
    mask = _RUN_MASKS[magic]
    n = _length_run(buf, pos, stride, pos, mask, _RUN_MAX_RECORDS)
    if n < 2:
        return None
    giga = 1_000_000_000
    size = len(buf)
    starts = [pos]  # first record of each stretch of data records
    counts = [n]
    held: list[tuple[int, Datagram]] = []  # (buffer offset, NMEA datagram) between stretches
    p = pos + n * stride
    while size - p >= 16:
        sec, frac, caplen, origlen = rec(buf, p)
        if caplen > _NMEA_MAX_CAPLEN or caplen != origlen or p + 16 + caplen > size:
            break
        if caplen < 42:
            break
        etype, vihl, total_len, frag, proto, _a, _sp, dport, ulen = fast(buf, p + 16)
        if not (
            etype == _ETHERTYPE_IPV4
            and vihl == 0x45
            and proto == 17
            and not frag & 0x3FFF
            and 8 <= ulen <= total_len - 20
            and 14 + total_len <= caplen
        ):
            break  # the parser would take its slow path (and may count something): not here
        r = parse(buf, p + 16, p + 16 + caplen)
        if classify_payload(r[4], dport) != "nmea":
            break
        held.append((p, Datagram(sec * giga + frac * frac_mult, r[0], r[1], r[2], r[3], r[4])))
        p += 16 + caplen
        total = sum(counts)
        n = _length_run(buf, p, stride, pos, mask, _RUN_MAX_RECORDS - total)
        if n:  # else another sentence may follow
            starts.append(p)
            counts.append(n)
            p += n * stride
            if total + n >= _RUN_MAX_RECORDS:
                break
    n_data = sum(counts)
    src, dst, sport, dport, _payload = parse(buf, pos + 16, pos + stride)
    by_port = stats.by_port
    by_port[dport] += n_data
    for _q, d in held:
        by_port[d.dst_port] += 1
    heads, rows = [], []
    for q, k in zip(starts, counts, strict=True):
        heads.append(np.ndarray((k, 2), u4, buf, q, (stride, 4)))
        rows.append(np.ndarray((k, _RUN_PAYLOAD_LEN), np.uint8, buf, q + p0 - pos, (stride, 1)))
    if len(starts) > 1:
        hdr = np.concatenate(heads)
        payloads = np.concatenate(rows)
    else:
        hdr, payloads = heads[0], rows[0]
    t_ns = hdr[:, 0].astype(np.int64) * giga + hdr[:, 1].astype(np.int64) * frac_mult
    if held and held[-1][0] > starts[-1]:
        t_last = held[-1][1].time_ns
    else:
        t_last = int(t_ns[-1])
    run = DatagramRun(t_ns, src, dst, sport, dport, payloads)
    return run, [d for _q, d in held], p, n_data + len(held), t_last


#: walked bytes of a mapped file after which its pages are handed back to the kernel: the
#: process's resident memory then stays flat however long the file (the pages remain in the
#: page cache; a view into them still reads the same bytes). 1 MiB: the resident part of the
#: recording then swings by a few MiB, so the build's peak RSS does not depend on where in
#: that swing the frames' own peak falls (the madvise calls cost nothing measurable). A file
#: read from the disk is in the page cache in large folios, which a fault maps whole (2 MiB):
#: at 4 MiB the resident part swung between 2 and 8 MB, at 1 MiB between 1 and 4 MB
_RELEASE_BYTES = 1 << 20


def _release_pages(mapped: mmap.mmap, start: int, pos: int) -> int:
    """Drop the mapped pages in ``[start, pos)`` from the process (MADV_DONTNEED); returns the
    new start."""
    end = pos // mmap.PAGESIZE * mmap.PAGESIZE
    if end > start and hasattr(mapped, "madvise") and hasattr(mmap, "MADV_DONTNEED"):
        try:
            mapped.madvise(mmap.MADV_DONTNEED, start, end - start)
        except OSError:  # not supported here: the pages stay, nothing else changes
            return pos
    return end


#: bytes at the end of a file that are read, not memory-mapped
_MAP_TAIL = 1 << 20
#: a file modified less than this many seconds ago (or stamped in the future) is read, not
#: memory-mapped: it may be a recording still being written
_MAP_SETTLED_S = 10.0


def _map_file(f) -> mmap.mmap | None:
    """A plain file but its last ``_MAP_TAIL`` bytes, memory-mapped read-only.

    None for a stream, a small file, a file modified within the last ``_MAP_SETTLED_S``
    seconds (a live recording), or on failure; the walk then reads the file. A mapped page that
    is no longer backed by the file kills the reader with SIGBUS, where a read just comes back
    short or raises OSError. The unmapped tail covers a recorder cutting its file back to the
    last whole record on a full disk; the settled-file rule keeps a file that is still being
    written, and so may be truncated or rewritten, out of the map. What is left: a settled file
    truncated by more than ``_MAP_TAIL`` bytes while it is read (``copytruncate``,
    ``: > file``), or an I/O error under a mapped page (NFS, FUSE, a failing disk), still ends
    the reading process with SIGBUS.
    """
    try:
        fileno = f.fileno()
        st = os.fstat(fileno)
    except (AttributeError, OSError, ValueError):  # gzip streams have no file number
        return None
    size = st.st_size
    if size <= 2 * _MAP_TAIL:
        return None
    age_s = time.time() - st.st_mtime
    if not age_s >= _MAP_SETTLED_S:
        return None
    try:
        return mmap.mmap(fileno, size - _MAP_TAIL, access=mmap.ACCESS_READ)
    except (OSError, ValueError, OverflowError):  # not mappable, or too large
        return None


def _iter_pcap(
    f: BinaryIO,
    stats: ReadStats,
    name: str,
    skip_caplen_above: int | None = None,
    runs: bool = False,
) -> Iterator[Datagram | DatagramRun]:
    """Datagrams of a classic pcap, in record order.

    ``skip_caplen_above``: records longer than this are counted but not parsed. ``runs``: same-
    shape records are handled a run at a time — LiDAR data records (untagged Ethernet, no FCS)
    come out as one :class:`DatagramRun`, skipped records are stepped over together; the
    datagrams and counts are the same as without.
    """
    head = f.read(24)
    if len(head) < 24:
        raise PcapError(f"{name}: pcap global header is {len(head)} bytes, needs 24")
    order, nano = _PCAP_MAGICS[struct.unpack_from("<I", head)[0]]
    _vmaj, _vmin, _tz, _sig, _snaplen, linktype = struct.unpack_from(order + "HHiIII", head, 4)
    # The upper 16 bits of the link-type word may carry FCS flags (pcap spec, "LinkType and
    # additional information").
    fcs_len = 0
    if linktype & 0x04000000:
        fcs_len = ((linktype >> 28) & 0x7) * 2
    linktype &= 0xFFFF
    parse = _make_frame_parser(linktype, stats)
    if parse is None:
        raise PcapError(f"{name}: unsupported pcap link type {linktype}")
    lt_name = SUPPORTED_LINKTYPES[linktype]
    frac_mult = 1 if nano else 1000
    rec = struct.Struct(order + "IIII").unpack_from
    giga = 1_000_000_000
    u4 = np.dtype(order + "u4")
    lidar_runs = runs and skip_caplen_above is None and linktype == LINKTYPE_ETHERNET
    lidar_runs = lidar_runs and not fcs_len
    run_caplen = _ETH_UDP_HEADERS + _RUN_PAYLOAD_LEN

    buf = b""
    pos = 0
    base = 24  # file offset of buf[0]
    mapped = _map_file(f) if runs else None
    if mapped is not None:
        # the walk reads the file's pages in place; reads (at the end, after damage) go on
        # from its end
        buf, pos, base = mapped, 24, 0
        f.seek(len(mapped))
    released = 0  # mapped bytes before this are handed back (see _RELEASE_BYTES)
    records = datagrams = 0
    first = last = None
    # time of the last record that parsed to a datagram: the resync's plausibility window (a
    # garbage "record" read off a misaligned walk must not move it)
    anchor = None
    by_port = stats.by_port
    problems = stats.problems
    try:
        while True:
            if mapped is not None and pos - released >= _RELEASE_BYTES and buf is mapped:
                released = _release_pages(mapped, released, pos)
            if len(buf) - pos < 16:
                chunk = f.read(_CHUNK)
                buf = buf[pos:] + chunk
                base += pos
                pos = 0
                if len(buf) < 16:
                    if buf:
                        _truncated(
                            stats, name, base, f"{len(buf)} bytes of a 16-byte record header"
                        )
                    break
            sec, frac, caplen, origlen = rec(buf, pos)
            if (
                caplen > _MAX_CAPLEN
                or origlen > 4 * _MAX_CAPLEN
                or (anchor is not None and abs(sec - anchor // giga) >= 7 * 86400)
            ):
                # The record walk lost its place (a length no capture has, or a time a week
                # from the last good record's, as the resync judges headers): find the next
                # run of good record headers.
                problems["corrupt_record"] += 1
                bad = base + pos
                good = _resync_pcap(
                    f, bad + 1, order, nano, None if anchor is None else anchor // giga
                )
                if good is None:
                    _truncated(stats, name, bad, f"record header claims {caplen} bytes")
                    break
                _skipped(stats, name, bad, good)
                f.seek(good)
                buf, pos, base = b"", 0, good
                continue
            end = pos + 16 + caplen
            if end > len(buf):
                chunk = f.read(max(_CHUNK, end - len(buf)))
                buf = buf[pos:] + chunk
                base += pos
                end -= pos
                pos = 0
                if end > len(buf):
                    # Either the capture was cut off here, or this header is damaged and good
                    # records follow: only a run of good headers after it tells which.
                    good = _resync_pcap(
                        f, base + 1, order, nano, None if anchor is None else anchor // giga
                    )
                    if good is None:
                        _truncated(
                            stats, name, base, f"record of {caplen} bytes, {len(buf) - 16} present"
                        )
                        break
                    problems["corrupt_record"] += 1
                    _skipped(stats, name, base, good)
                    f.seek(good)
                    buf, pos, base = b"", 0, good
                    continue
            if lidar_runs and caplen == run_caplen and origlen == caplen:
                run = _lidar_run(buf, pos, stats, parse, rec, u4, frac_mult)
                if run is not None:
                    d, held, end, n_rec, t_last = run
                    records += n_rec
                    datagrams += len(d) + len(held)
                    if first is None:
                        first = int(d.time_ns[0])
                    last = anchor = t_last
                    pos = end
                    yield d
                    yield from held
                    continue
            if skip_caplen_above is not None and caplen > skip_caplen_above:
                n = _same_length_run(buf, pos, 16 + caplen) if runs else 1
                records += n
                if first is None:
                    first = sec * giga + frac * frac_mult
                if n > 1:
                    sec, frac = rec(buf, pos + (n - 1) * (16 + caplen))[:2]
                last = sec * giga + frac * frac_mult
                if caplen < origlen:
                    problems["snapped_record"] += n
                pos += n * (16 + caplen)
                continue
            records += 1
            t = sec * giga + frac * frac_mult
            if first is None:
                first = t
            last = t
            if caplen < origlen:
                problems["snapped_record"] += 1
            r = parse(buf, pos + 16, end - fcs_len)
            pos = end
            if r is None:
                continue
            anchor = t
            datagrams += 1
            by_port[r[3]] += 1
            yield Datagram(t, r[0], r[1], r[2], r[3], r[4])
    finally:
        stats.records += records
        stats.datagrams += datagrams
        stats.link_types[lt_name] += records
        _note_time(stats, first, last)


# --------------------------------------------------------------------------------------------
# pcapng


class _Interface(NamedTuple):
    parse: object  # frame parser or None (unsupported link type)
    link_name: str
    ts_mul: int  # ns = ts * ts_mul // ts_div + ts_off_ns
    ts_div: int
    ts_off_ns: int
    fcs_len: int


def _pcapng_interface(block: bytes, little: bool, stats: ReadStats, name: str) -> _Interface:
    import dpkt.pcapng as ng

    try:
        idb = (
            ng.InterfaceDescriptionBlockLE(block) if little else ng.InterfaceDescriptionBlock(block)
        )
    except Exception as exc:  # dpkt raises NeedData/UnpackError/struct.error on damaged options
        raise PcapError(f"{name}: damaged pcapng interface block ({exc})") from exc
    mul, div, off = 1000, 1, 0  # default resolution: microseconds
    fcs_len = 0
    for opt in idb.opts:
        if opt.code == ng.PCAPNG_OPT_IF_TSRESOL and len(opt.data) >= 1:
            v = opt.data[0]
            exp = v & 0x7F
            if v & 0x80:  # negative power of two
                mul, div = 1_000_000_000, 1 << exp
            elif exp <= 9:
                mul, div = 10 ** (9 - exp), 1
            else:
                mul, div = 1, 10 ** (exp - 9)
        elif opt.code == ng.PCAPNG_OPT_IF_TSOFFSET and len(opt.data) >= 8:
            off = struct.unpack("<q" if little else ">q", opt.data[:8])[0] * 1_000_000_000
        elif opt.code == 13 and len(opt.data) >= 1:  # if_fcslen
            fcs_len = opt.data[0]
    parse = _make_frame_parser(idb.linktype, stats)
    if parse is None:
        stats.problems["unsupported_link_type"] += 1
        log.warning(
            "%s: pcapng interface with unsupported link type %d skipped", name, idb.linktype
        )
    return _Interface(
        parse,
        SUPPORTED_LINKTYPES.get(idb.linktype, f"link type {idb.linktype}"),
        mul,
        div,
        off,
        fcs_len,
    )


def _iter_pcapng(f: BinaryIO, stats: ReadStats, name: str) -> Iterator[Datagram]:
    import dpkt.pcapng as ng

    offset = 0
    little = True
    ifaces: list[_Interface] = []
    records = datagrams = 0
    first = last = None
    by_port = stats.by_port
    problems = stats.problems
    epb = struct.Struct("<IIIII")
    spb = struct.Struct("<I")
    opb = struct.Struct("<HHIII")
    hdr8 = struct.Struct("<II")
    read = f.read
    try:
        while True:
            head = read(8)
            if not head:
                break
            if len(head) < 8:
                _truncated(stats, name, offset, f"{len(head)} bytes of a block header")
                break
            btype = struct.unpack_from("<I", head)[0]
            if btype == _PCAPNG_SHB:
                # a new section: its byte-order magic decides how everything after it is read
                bom = read(4)
                if len(bom) < 4:
                    _truncated(stats, name, offset, "section header")
                    break
                little = bom == b"\x4d\x3c\x2b\x1a"
                if not little and bom != b"\x1a\x2b\x3c\x4d":
                    raise PcapError(f"{name}: bad pcapng byte-order magic at byte offset {offset}")
                order = "<" if little else ">"
                epb = struct.Struct(order + "IIIII")
                spb = struct.Struct(order + "I")
                opb = struct.Struct(order + "HHIII")
                hdr8 = struct.Struct(order + "II")
                blen = hdr8.unpack_from(head)[1]
                if blen < 28 or blen % 4 or blen > _MAX_CAPLEN:
                    raise PcapError(
                        f"{name}: bad pcapng section header length {blen} at byte offset {offset}"
                    )
                rest = read(blen - 12)
                if len(rest) < blen - 12:
                    _truncated(stats, name, offset, "section header")
                    break
                try:
                    (ng.SectionHeaderBlockLE if little else ng.SectionHeaderBlock)(
                        head + bom + rest
                    )
                except Exception as exc:
                    raise PcapError(f"{name}: damaged pcapng section header ({exc})") from exc
                ifaces = []
                offset += blen
                continue
            if offset == 0:
                raise PcapError(f"{name}: pcapng file does not open with a section header block")
            btype, blen = hdr8.unpack_from(head)
            body = b""
            damaged = blen < 12 or blen % 4 or blen > _MAX_CAPLEN + 64
            if not damaged:
                body = read(blen - 8)
                if len(body) < blen - 8:
                    _truncated(
                        stats, name, offset, f"block of {blen} bytes, {len(body) + 8} present"
                    )
                    break
                # every block repeats its length at its end
                damaged = spb.unpack_from(body, len(body) - 4)[0] != blen
            if damaged:
                problems["corrupt_record"] += 1
                good = _resync_pcapng(f, offset + 1, "<" if little else ">")
                if good is None:
                    _truncated(stats, name, offset, f"damaged block claiming {blen} bytes")
                    break
                _skipped(stats, name, offset, good)
                f.seek(good)
                offset = good
                continue
            block_offset = offset
            offset += blen
            if btype == 6 or btype == 2:  # enhanced packet block, obsolete packet block
                if len(body) < 24:
                    problems["corrupt_block"] += 1
                    continue
                if btype == 6:
                    iface_id, ts_hi, ts_lo, caplen, origlen = epb.unpack_from(body)
                else:
                    iface_id, _drops, ts_hi, ts_lo, caplen = opb.unpack_from(body)
                    origlen = caplen
                data_start = 20
            elif btype == 3:  # simple packet block: first interface, no time stamp
                if len(body) < 8:
                    problems["corrupt_block"] += 1
                    continue
                iface_id, ts_hi, ts_lo = 0, 0, 0
                origlen = spb.unpack_from(body)[0]
                caplen = min(origlen, len(body) - 8)
                data_start = 4
                problems["no_timestamp"] += 1
            elif btype == 1:  # interface description block
                ifaces.append(_pcapng_interface(head + body, little, stats, name))
                continue
            else:
                continue  # name resolution, statistics, custom and unknown blocks
            if data_start + caplen > len(body) - 4:
                problems["corrupt_block"] += 1
                log.debug("%s: packet block at %d overruns its length", name, block_offset)
                continue
            if iface_id >= len(ifaces):
                problems["unknown_interface"] += 1
                continue
            iface = ifaces[iface_id]
            records += 1
            stats.link_types[iface.link_name] += 1
            t = (((ts_hi << 32) | ts_lo) * iface.ts_mul) // iface.ts_div + iface.ts_off_ns
            if btype != 3:
                if first is None or t < first:
                    first = t
                if last is None or t > last:
                    last = t
            if caplen < origlen:
                problems["snapped_record"] += 1
            if iface.parse is None:
                stats.stray["unsupported_link_type"] += 1
                continue
            r = iface.parse(body, data_start, data_start + caplen - iface.fcs_len)
            if r is None:
                continue
            datagrams += 1
            by_port[r[3]] += 1
            yield Datagram(t, r[0], r[1], r[2], r[3], r[4])
    finally:
        stats.records += records
        stats.datagrams += datagrams
        _note_time(stats, first, last)
