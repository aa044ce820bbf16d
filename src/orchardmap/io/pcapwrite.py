"""Write the orchardmap recording layout: one nanosecond pcap of Ethernet/IPv4/UDP frames.

The layout (what ``orchardmap record`` and ``orchardmap simulate`` write, and what every pcap tool
opens): LiDAR datagrams as the sensor sent them (RoboSense MSOP to port 6699, DIFOP to 7788),
and each NMEA sentence as one UDP datagram to port 10110 (the registered NMEA-0183 port), every
frame stamped with its host receive time in nanoseconds (pcap magic ``0xa1b23c4d``).
"""

from __future__ import annotations

import ipaddress
import os
import struct
from typing import BinaryIO

PCAP_MAGIC_NS = 0xA1B23C4D
LINKTYPE_ETHERNET = 1
SNAPLEN = 65535

MSOP_PORT = 6699
DIFOP_PORT = 7788
NMEA_PORT = 10110

# RoboSense factory defaults: the sensor at 192.168.1.200 sends to the host at 192.168.1.102.
LIDAR_IP = "192.168.1.200"
HOST_IP = "192.168.1.102"
# NMEA datagrams are written as if the receiver sent them from its own address on the same LAN.
GNSS_IP = "192.168.1.201"
LIDAR_MAC = bytes.fromhex("40ecfa000001")
GNSS_MAC = bytes.fromhex("02000000c001")
HOST_MAC = bytes.fromhex("02000000a001")

_GLOBAL_HEADER = struct.Struct("<IHHiIII")
_RECORD_HEADER = struct.Struct("<IIII")
_ETH_IPV4 = b"\x08\x00"


def _ip_checksum(header: bytes) -> int:
    total = sum(struct.unpack(f"!{len(header) // 2}H", header))
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


def udp_frame(
    payload: bytes,
    *,
    src_ip: str,
    dst_ip: str,
    src_port: int,
    dst_port: int,
    src_mac: bytes = LIDAR_MAC,
    dst_mac: bytes = HOST_MAC,
    ip_id: int = 0,
) -> bytes:
    """One Ethernet II / IPv4 / UDP frame holding ``payload`` (UDP checksum 0, allowed on IPv4).

    >>> f = udp_frame(b"hi", src_ip="10.0.0.1", dst_ip="10.0.0.2", src_port=1, dst_port=2)
    >>> len(f) == 14 + 20 + 8 + 2
    True
    """
    udp_len = 8 + len(payload)
    ip_len = 20 + udp_len
    if ip_len > 0xFFFF:
        raise ValueError(f"UDP payload of {len(payload)} bytes does not fit one IPv4 datagram")
    src = ipaddress.IPv4Address(src_ip).packed
    dst = ipaddress.IPv4Address(dst_ip).packed
    ip_wo_sum = struct.pack(
        "!BBHHHBBH4s4s", 0x45, 0, ip_len, ip_id & 0xFFFF, 0x4000, 64, 17, 0, src, dst
    )
    ip_header = ip_wo_sum[:10] + struct.pack("!H", _ip_checksum(ip_wo_sum)) + ip_wo_sum[12:]
    udp_header = struct.pack("!HHHH", src_port, dst_port, udp_len, 0)
    return dst_mac + src_mac + _ETH_IPV4 + ip_header + udp_header + payload


class PcapWriter:
    """Append Ethernet frames to a nanosecond-resolution pcap file.

    Parameters
    ----------
    file : path or binary file object
        Opened for writing (a path is created or truncated).
    """

    def __init__(self, file: str | os.PathLike[str] | BinaryIO) -> None:
        if isinstance(file, (str, os.PathLike)):
            self._file: BinaryIO = open(file, "wb")  # noqa: SIM115 - closed in close()
            self._owns = True
        else:
            self._file = file
            self._owns = False
        self._file.write(_GLOBAL_HEADER.pack(PCAP_MAGIC_NS, 2, 4, 0, 0, SNAPLEN, LINKTYPE_ETHERNET))
        self._ip_id = 0
        self.frames_written = 0
        self.bytes_written = _GLOBAL_HEADER.size

    def write_frame(self, time_ns: int, frame: bytes) -> None:
        """Write one captured frame stamped ``time_ns`` (UTC nanoseconds since 1970)."""
        sec, nsec = divmod(int(time_ns), 1_000_000_000)
        record = _RECORD_HEADER.pack(sec, nsec, len(frame), len(frame)) + frame
        self._file.write(record)
        self.frames_written += 1
        self.bytes_written += len(record)

    def write_udp(
        self,
        time_ns: int,
        payload: bytes,
        *,
        src_ip: str,
        dst_ip: str,
        src_port: int,
        dst_port: int,
        src_mac: bytes = LIDAR_MAC,
        dst_mac: bytes = HOST_MAC,
    ) -> None:
        """Write one UDP datagram as an Ethernet/IPv4/UDP frame."""
        self._ip_id = (self._ip_id + 1) & 0xFFFF
        frame = udp_frame(
            payload,
            src_ip=src_ip,
            dst_ip=dst_ip,
            src_port=src_port,
            dst_port=dst_port,
            src_mac=src_mac,
            dst_mac=dst_mac,
            ip_id=self._ip_id,
        )
        self.write_frame(time_ns, frame)

    def write_lidar(self, time_ns: int, payload: bytes, *, port: int = MSOP_PORT,
                    src_ip: str = LIDAR_IP, src_port: int | None = None) -> None:
        """Write a LiDAR datagram (MSOP or DIFOP) as the sensor sends it to the host."""
        self.write_udp(time_ns, payload, src_ip=src_ip, dst_ip=HOST_IP,
                       src_port=port if src_port is None else src_port, dst_port=port)

    def write_nmea(self, time_ns: int, sentence: bytes | str, *, src_ip: str = GNSS_IP) -> None:
        """Write one NMEA sentence (with or without its CR LF) as a datagram to port 10110."""
        data = sentence.encode("ascii") if isinstance(sentence, str) else sentence
        if not data.endswith(b"\r\n"):
            data = data.rstrip(b"\r\n") + b"\r\n"
        self.write_udp(time_ns, data, src_ip=src_ip, dst_ip=HOST_IP, src_port=NMEA_PORT,
                       dst_port=NMEA_PORT, src_mac=GNSS_MAC)

    def flush(self) -> None:
        """Push buffered frames to the operating system (and to disk with ``os.fsync``)."""
        self._file.flush()
        try:
            os.fsync(self._file.fileno())
        except (OSError, AttributeError, ValueError):
            pass

    def close(self) -> None:
        if self._owns and not self._file.closed:
            self._file.close()

    def __enter__(self) -> PcapWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
