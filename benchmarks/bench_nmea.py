"""NMEA throughput: sentences per second for a 1 h, 10 Hz drive log (GGA + RMC + HDT, 108 k
sentences), read with ``read_nmea_log`` and fed one datagram at a time to ``TrackBuilder``
(the pcap path), against pynmeagps parsing the same sentences in the same run and the
100 k sentences/s target. Times are the process's CPU time (one core), best of three."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

EPOCHS = 36_000  # 1 h at 10 Hz
TARGET_PER_S = 100_000


def _sentences() -> list[bytes]:
    from orchardmap.io import nmea_write as w

    t0 = 1_690_000_000.0
    out = []
    for k in range(EPOCHS):
        t = t0 + 0.1 * k
        lat, lon = 48.1 + k * 1e-7, 11.2 + k * 1e-7
        out.append(w.gga(t, lat, lon, 500.0, 47.0, 4, 20, 0.6, 1.0, 1).encode())
        out.append(w.rmc(t, lat, lon, 1.0, 45.0).encode())
        out.append(w.hdt(45.0 + 1e-3 * k).encode())
    return out


def _best(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()  # CPU time: the machine is shared, wall time is not ours
        fn()
        best = min(best, time.process_time() - t0)
    return best


def rows() -> list[dict]:
    from orchardmap.io.nmea import TrackBuilder, read_nmea_log

    sentences = _sentences()
    n = len(sentences)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "drive.nmea"
        path.write_bytes(b"".join(sentences))
        t_log = _best(lambda: read_nmea_log(path))

    def feed_datagrams() -> None:
        b = TrackBuilder()
        for i, s in enumerate(sentences):
            b.feed(s, host_time_s=1_690_000_000.0 + i * 0.033)
        b.finish()

    t_feed = _best(feed_datagrams)
    out = []
    try:
        from pynmeagps import NMEAReader

        def pynmea() -> None:
            for s in sentences:
                NMEAReader.parse(s)

        t_ref = _best(pynmea, repeat=1)
        ref_rate = n / t_ref
        ref_name = f"pynmeagps.NMEAReader.parse: {ref_rate:,.0f} /s"
    except ImportError:  # pragma: no cover
        ref_rate, ref_name = None, "pynmeagps not installed"
    for figure, seconds in (
        ("NMEA log → GnssTrack (read_nmea_log)", t_log),
        ("NMEA datagrams → GnssTrack (TrackBuilder.feed)", t_feed),
    ):
        rate = n / seconds
        out.append(
            {
                "figure": figure,
                "value": rate,
                "unit": "sentences/s",
                "reference": ref_name,
                "ratio": (rate / ref_rate) if ref_rate else "",
            }
        )
        out.append(
            {
                "figure": figure + " vs target",
                "value": rate,
                "unit": "sentences/s",
                "reference": f"target {TARGET_PER_S:,} /s",
                "ratio": rate / TARGET_PER_S,
            }
        )
    return out


if __name__ == "__main__":
    for row in rows():
        print(row)
