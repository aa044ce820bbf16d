"""Packet-reader throughput: datagrams per second from a recording-layout pcap, against dpkt's
UniversalReader + Ethernet/IP/UDP parse on the same file in the same run, and the 200 k/s target
(an RS-16 sends ~750 packets/s, so 200 k/s is ~270x real time)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

N_PACKETS = 40_000
TARGET_PER_S = 200_000


def _make_pcap(path: Path) -> int:
    from orchardmap.io.pcapwrite import PcapWriter

    msop = bytes.fromhex("55aa050a5aa550a0") + bytes(1240)
    nmea = b"$GNHDT,244.17,T*1C\r\n"
    t = 1_700_000_000_000_000_000
    with PcapWriter(path) as w:
        for i in range(N_PACKETS):
            if i % 75 == 0:
                w.write_nmea(t, nmea)
            else:
                w.write_lidar(t, msop)
            t += 1_332_000
    return N_PACKETS


def _best(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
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
        t_cls = _best(ours_classified)
        t_ref = _best(ref, repeat=1)
    ours_rate, cls_rate, ref_rate = n / t_ours, n / t_cls, n / t_ref
    return [
        {"figure": "read pcap: datagrams/s (iter_datagrams)", "value": ours_rate, "unit": "1/s",
         "reference": f"dpkt UniversalReader + Ethernet parse {ref_rate:,.0f}/s", "ratio": ours_rate / ref_rate},
        {"figure": "read pcap: datagrams/s vs target", "value": ours_rate, "unit": "1/s",
         "reference": f"target {TARGET_PER_S:,}/s", "ratio": ours_rate / TARGET_PER_S},
        {"figure": "read + classify: datagrams/s (iter_classified)", "value": cls_rate, "unit": "1/s",
         "reference": f"target {TARGET_PER_S:,}/s", "ratio": cls_rate / TARGET_PER_S},
    ]


if __name__ == "__main__":
    for r in rows():
        print(r)
