"""Packet-reader throughput: datagrams per CPU second from a recording-layout pcap, against dpkt's
UniversalReader + Ethernet/IP/UDP parse on the same file in the same run, and the 200 k/s target
(an RS-16 sends ~750 packets/s, so 200 k/s is ~270x real time).

Drive for the decode and NMEA pass figures: ``ORCHARDMAP_BENCH_DRIVE`` = a pcap, else
``ORCHARDMAP_BENCH_SIM`` = an ``orchardmap simulate`` output folder (its ``scan.pcap``), else
the bench's own synthetic capture; the rows name the one used. A further row times the run walk
on two LiDAR streams interleaved record by record (no run can form), against the record-by-record
walk. Run: ``python benchmarks/run.py read``.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

N_PACKETS = 40_000
TARGET_PER_S = 200_000
DRIVE_FRAMES = 3000
# what the build's decode pass asks of the decoder (build.run_build without a points file, the
# default range filter)
BUILD_COLUMNS = ("x", "y", "z", "range_m", "intensity", "time_s", "frame")
BUILD_KEEP_RANGE_M = (0.2, 20.0)
BUILD_BATCH_PACKETS = 384
N_INTERLEAVED = 4000


def _drive() -> tuple[Path | None, str]:
    """The drive named by the environment, and how the rows name it (None: not given)."""
    env = os.environ.get("ORCHARDMAP_BENCH_DRIVE")
    if env:
        return Path(env), f"ORCHARDMAP_BENCH_DRIVE={env}"
    env = os.environ.get("ORCHARDMAP_BENCH_SIM")
    if env:
        return Path(env) / "scan.pcap", f"ORCHARDMAP_BENCH_SIM={env}"
    return None, "the bench's synthetic capture"


def _msop_packets(n: int):
    import numpy as np

    from orchardmap.sensors import rs16

    rng = np.random.default_rng(0)
    az = (np.arange(n * 12).reshape(n, 12) * 40) % 36000
    dist = rng.integers(200, 6000, (n, 12, 32))
    return rs16.encode_msop(
        1.7e9 + np.arange(n) * 0.001332, az, dist, rng.integers(0, 255, (n, 12, 32))
    )


def _make_pcap(path: Path) -> int:
    from orchardmap.io.pcapwrite import PcapWriter

    packets = _msop_packets(N_PACKETS)
    nmea = b"$GNHDT,244.17,T*1C\r\n"
    t = 1_700_000_000_000_000_000
    from orchardmap.sensors import rs16

    difop = rs16.encode_difop(time_s=1.7e9, vertical_deg=rs16.NOMINAL_VERTICAL_DEG)
    with PcapWriter(path) as w:
        for i in range(N_PACKETS):
            if i % 750 == 0:
                w.write_lidar(t, difop, port=7788)
            elif i % 75 == 1:
                w.write_nmea(t, nmea)
            else:
                w.write_lidar(t, packets[i].tobytes())
            t += 1_332_000
    return N_PACKETS


def _to_pcapng(src: Path, dst: Path) -> None:
    """The same frames as a nanosecond pcapng (one interface), as Wireshark writes them."""
    import struct

    def block(btype: int, body: bytes) -> bytes:
        body += b"\x00" * (-len(body) % 4)
        return struct.pack("<II", btype, 12 + len(body)) + body + struct.pack("<I", 12 + len(body))

    data = src.read_bytes()
    out = [
        block(0x0A0D0D0A, struct.pack("<IHHq", 0x1A2B3C4D, 1, 0, -1)),
        block(1, struct.pack("<HHI", 1, 0, 65535) + struct.pack("<HH", 9, 1) + b"\x09" + bytes(7)),
    ]
    off = 24
    while off < len(data):
        sec, frac, caplen, _ = struct.unpack_from("<IIII", data, off)
        ts = sec * 1_000_000_000 + frac
        body = struct.pack("<IIIII", 0, ts >> 32, ts & 0xFFFFFFFF, caplen, caplen)
        out.append(block(6, body + data[off + 16 : off + 16 + caplen]))
        off += 16 + caplen
    dst.write_bytes(b"".join(out))


def _best(fn, repeat: int = 3) -> float:
    """Best CPU time of ``repeat`` runs: on a shared machine wall time measures the neighbours."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def _drive_ab(path: Path, repeat: int = 3) -> dict:
    """CPU seconds of the build's decode pass (first DRIVE_FRAMES frames, the build's columns and
    batch) and of the NMEA pass, with same-shape records read in runs and record by record,
    alternating in this process (best of ``repeat``)."""
    from orchardmap.io import packets
    from orchardmap.io.scan import open_scan

    def frames() -> None:
        k = 0
        scan = open_scan(path, batch_packets=BUILD_BATCH_PACKETS)
        for _ in scan.iter_frames(columns=BUILD_COLUMNS, keep_range_m=BUILD_KEEP_RANGE_M):
            k += 1
            if k >= DRIVE_FRAMES:
                break

    def nmea() -> None:
        for _ in packets.iter_nmea(path):
            pass

    best = {}
    try:
        for _ in range(repeat):
            for batched in (True, False):
                packets._BATCHED_READS = batched
                for name, fn in (("frames", frames), ("nmea", nmea)):
                    t = _best(fn, repeat=1)
                    key = (name, batched)
                    best[key] = min(best.get(key, t), t)
    finally:
        packets._BATCHED_READS = True
    return best


def _interleaved_ab(tmp: Path, repeat: int = 5) -> dict:
    """CPU seconds of iter_classified_runs over ``N_INTERLEAVED`` records of two RS-16 streams
    (other source addresses) taking turns record by record, run walk and record-by-record walk
    alternating in this process (best of ``repeat``)."""
    from orchardmap.io import packets
    from orchardmap.io.pcapwrite import PcapWriter

    path = tmp / "interleaved.pcap"
    pk = _msop_packets(N_INTERLEAVED)
    with PcapWriter(path) as w:
        for i in range(N_INTERLEAVED):
            ip = "192.168.1.200" if i % 2 else "192.168.1.201"
            w.write_lidar(1_700_000_000_000_000_000 + i * 666_000, pk[i].tobytes(), src_ip=ip)

    def walk() -> None:
        for _ in packets.iter_classified_runs(path):
            pass

    best = {}
    settled = packets._MAP_SETTLED_S
    packets._MAP_SETTLED_S = 0.0  # just written: map it as a settled file would be
    try:
        for _ in range(repeat):
            for batched in (True, False):
                packets._BATCHED_READS = batched
                t = _best(walk, repeat=1)
                best[batched] = min(best.get(batched, t), t)
    finally:
        packets._BATCHED_READS = True
        packets._MAP_SETTLED_S = settled
    return best


def rows() -> list[dict]:
    import dpkt

    from orchardmap.io.packets import iter_classified, iter_datagrams

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.pcap"
        n = _make_pcap(path)

        def ours():
            k = 0
            for _ in iter_datagrams(path):
                k += 1
            assert k == n

        def ours_classified():
            k = 0
            for _ in iter_classified(path):
                k += 1
            assert k == n

        def ref():
            k = 0
            with open(path, "rb") as f:
                for _ts, frame in dpkt.pcap.UniversalReader(f):
                    udp = dpkt.ethernet.Ethernet(frame).data.data
                    _ = (udp.sport, udp.dport, udp.data)
                    k += 1
            assert k == n

        t_ours = _best(ours)
        ng = Path(tmp) / "bench.pcapng"
        _to_pcapng(path, ng)
        t_ng = _best(lambda: sum(1 for _ in iter_datagrams(ng)))
        t_cls = _best(ours_classified)
        t_ref = _best(ref, repeat=1)

        from orchardmap.io.scan import open_scan
        from orchardmap.sensors import make_decoder

        scan = open_scan(path)
        t_sum = _best(lambda: scan.summary(decode=False), repeat=2)
        payloads = [
            (d.time_s, d.payload)
            for k, d in iter_classified(path)
            if k in ("rs16_msop", "rs_difop")
        ]

        def decoder_only():
            dec = make_decoder("rs16", time_source="host")
            pts = 0
            for t, p in payloads:
                pts += sum(len(f) for f in dec.feed(t, p))
            return pts + sum(len(f) for f in dec.finish())

        def read_and_decode():
            return sum(len(f) for f in open_scan(path, time_source="host").iter_frames())

        n_points = decoder_only()
        t_dec = _best(decoder_only, repeat=2)
        t_all = _best(read_and_decode, repeat=2)
        drive, drive_name = _drive()
        if drive is None:
            drive = path
        elif not drive.is_file():
            raise FileNotFoundError(f"{drive_name}: no such pcap")
        ab = _drive_ab(drive)
        inter = _interleaved_ab(Path(tmp))
    ours_rate, cls_rate, ref_rate = n / t_ours, n / t_cls, n / t_ref
    reader_share = max(0.0, (t_all - t_dec) / t_all)
    return [
        {
            "figure": "read pcap: datagrams/s (iter_datagrams)",
            "value": ours_rate,
            "unit": "1/s",
            "reference": f"dpkt UniversalReader + Ethernet parse {ref_rate:,.0f}/s",
            "ratio": ours_rate / ref_rate,
        },
        {
            "figure": "read pcap: datagrams/s vs target",
            "value": ours_rate,
            "unit": "1/s",
            "reference": f"target {TARGET_PER_S:,}/s",
            "ratio": ours_rate / TARGET_PER_S,
        },
        {
            "figure": "read pcapng: datagrams/s (iter_datagrams)",
            "value": n / t_ng,
            "unit": "1/s",
            "reference": f"target {TARGET_PER_S:,}/s",
            "ratio": n / t_ng / TARGET_PER_S,
        },
        {
            "figure": "read + classify: datagrams/s (iter_classified)",
            "value": cls_rate,
            "unit": "1/s",
            "reference": f"target {TARGET_PER_S:,}/s",
            "ratio": cls_rate / TARGET_PER_S,
        },
        {
            "figure": "info --quick pass: datagrams/s (Scan.summary, no decoding)",
            "value": n / t_sum,
            "unit": "1/s",
            "reference": f"target {TARGET_PER_S:,}/s",
            "ratio": n / t_sum / TARGET_PER_S,
        },
        {
            "figure": "open_scan().iter_frames: RS-16 points/s (read + decode)",
            "value": n_points / t_all,
            "unit": "1/s",
            "reference": f"decoder alone on the same payloads {n_points / t_dec:,.0f}/s",
            "ratio": t_dec / t_all,
        },
        {
            "figure": f"build's decode pass: CPU s, first {DRIVE_FRAMES} frames ({drive_name})",
            "value": ab["frames", True],
            "unit": "s",
            "reference": f"record-by-record walk {ab['frames', False]:.3f} s",
            "ratio": ab["frames", False] / ab["frames", True],
        },
        {
            "figure": f"drive NMEA pass (iter_nmea): CPU s ({drive_name})",
            "value": ab["nmea", True],
            "unit": "s",
            "reference": f"record-by-record walk {ab['nmea', False]:.3f} s",
            "ratio": ab["nmea", False] / ab["nmea", True],
        },
        {
            "figure": f"two interleaved RS-16 streams: iter_classified_runs CPU s "
            f"({N_INTERLEAVED} records)",
            "value": inter[True],
            "unit": "s",
            "reference": f"record-by-record walk {inter[False]:.3f} s",
            "ratio": inter[False] / inter[True],
        },
        {
            "figure": "reader share of read + decode time",
            "value": reader_share,
            "unit": "fraction",
            "reference": "decoder time on pre-read payloads",
            "ratio": reader_share,
        },
    ]


if __name__ == "__main__":
    for r in rows():
        print(r)
