"""A short synthetic RS-16 + NMEA stream for the recorder's tests and benchmark, and free
loopback UDP ports to run them on.

Real packet layouts (RS-16 MSOP/DIFOP from :mod:`orchardmap.sensors.rs16`, NMEA from
:mod:`orchardmap.io.nmea_write`) with made-up content: the LiDAR spins at 600 rpm in single-return
mode (≈750.75 packets/s), the receiver sends GGA + RMC + HDT at ``nmea_hz``.
"""

from __future__ import annotations

import os
import socket

import numpy as np

from orchardmap.io import nmea_write
from orchardmap.io.pcapwrite import PcapWriter
from orchardmap.sensors import rs16

PACKET_S = rs16.BLOCKS * 2 * rs16.SEQUENCE_S


def free_udp_ports(n: int) -> list[int]:
    """``n`` different UDP ports on 127.0.0.1 that were free a moment ago."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def msop_packets(
    n: int, *, start_time_s: float = 1.75e9, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` consecutive MSOP packets: (header times (n,) s, packets (n, 1248) uint8)."""
    rng = np.random.default_rng(seed)
    t = start_time_s + np.arange(n) * PACKET_S
    az = (np.arange(n)[:, None] * 480 + np.arange(12)[None, :] * 40) % 36000
    dist = rng.integers(0, 4000, size=(n, 12, 32), dtype=np.uint16)
    inten = rng.integers(0, 255, size=(n, 12, 32), dtype=np.uint8)
    return t, rs16.encode_msop(t, az, dist, inten)


def write_test_drive(
    path: str | os.PathLike[str],
    duration_s: float = 3.0,
    *,
    start_time_s: float = 1.75e9,
    nmea_hz: float = 10.0,
    seed: int = 0,
) -> dict:
    """Write a recording-layout pcap of ``duration_s`` seconds; returns counts of what it holds."""
    n = int(duration_s / PACKET_S)
    t, pkts = msop_packets(n, start_time_s=start_time_s, seed=seed)
    host_ns = np.rint((t + PACKET_S + 0.0004) * 1e9).astype(np.int64)
    events: list[tuple[int, int, bytes]] = [
        (int(h), 0, pkts[i].tobytes()) for i, h in enumerate(host_ns)
    ]
    for k in range(int(duration_s) + 1):
        ts = start_time_s + k
        events.append((int(ts * 1e9) + 300_000, 1, rs16.encode_difop(time_s=ts)))
    n_epochs = int(duration_s * nmea_hz)
    lat0, lon0 = 39.9, 116.3
    for k in range(n_epochs):
        ts = start_time_s + k / nmea_hz
        lat = lat0 + 1e-6 * k
        lon = lon0 + 1e-6 * k
        t_ns = int(round(ts * 1e9)) + 20_000_000
        for j, s in enumerate(
            (
                nmea_write.gga(ts, lat, lon, 50.0, -8.0, 4, 21, 0.7, 1.0, 1),
                nmea_write.rmc(ts, lat, lon, 1.0, 35.0),
                nmea_write.hdt(35.0 + 0.01 * k),
            )
        ):
            events.append((t_ns + j * 200_000, 2, s.encode("ascii")))
    events.sort(key=lambda e: e[0])
    with PcapWriter(path) as w:
        for t_ns, kind, payload in events:
            if kind == 0:
                w.write_lidar(t_ns, payload, port=6699)
            elif kind == 1:
                w.write_lidar(t_ns, payload, port=7788)
            else:
                w.write_nmea(t_ns, payload)
        w.flush()
    return {"msop": n, "difop": int(duration_s) + 1, "nmea": 3 * n_epochs}
