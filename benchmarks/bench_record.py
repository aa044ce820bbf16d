"""Recorder throughput and cost on loopback.

* Sustained loss-free rate: ``orchardmap record`` runs as its own process; this process sends
  RS-16 MSOP packets to it at a fixed rate for a few seconds, stepping the rate up until a packet
  is missing from the file (or the kernel reports a drop). Target: ≥ 15,000 packets/s, ten times
  the RS-16's dual-return rate.
* CPU at the real RS-16 rate: 750.75 MSOP packets/s, a DIFOP a second and 30 NMEA sentences/s
  (GGA + RMC + HDT at 10 Hz over UDP), the recorder's user + system CPU over the window
  (``/proc/PID/stat``), in percent of one core.

Run: ``python benchmarks/run.py record`` (about 40 s).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_PPS = 15_000
RATES = (15_000, 20_000, 30_000, 40_000, 55_000, 75_000)
STEP_S = 3.0


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Recorder:
    def __init__(self, tmp: Path, *args: str) -> None:
        self.out = tmp / f"bench-{time.monotonic_ns()}.pcap"
        self.summary = self.out.with_suffix(".json")
        from orchardmap.record._testdrive import free_udp_ports

        (self.port,) = free_udp_ports(1)
        cmd = [
            sys.executable,
            "-m",
            "orchardmap",
            "record",
            "-o",
            str(self.out),
            "--bind",
            "127.0.0.1",
            "--msop-port",
            str(self.port),
            "--difop-port",
            "0",
            "--summary-json",
            str(self.summary),
            "--status-every",
            "3600",
            *args,
        ]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        while not self.out.exists():
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError("recorder did not start")
            time.sleep(0.05)
        time.sleep(0.5)

    def stop(self) -> dict:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(60)
        summary = json.loads(self.summary.read_text())
        for f in summary["files"]:
            os.unlink(f)
        self.summary.unlink()
        return summary


def _send_at(
    sock: socket.socket, addr, packets: list[bytes], rate: float, seconds: float, extra=None
) -> int:
    """Send ``rate`` packets/s (cycling through ``packets``) for ``seconds``; returns the count."""
    n = int(rate * seconds)
    chunk = max(1, int(rate / 1000))
    t0 = time.perf_counter()
    sent = 0
    m = len(packets)
    while sent < n:
        due = t0 + sent / rate
        ahead = due - time.perf_counter()
        if ahead > 0:
            time.sleep(ahead)
        for i in range(sent, min(n, sent + chunk)):
            sock.sendto(packets[i % m], addr)
        sent = min(n, sent + chunk)
        if extra is not None:
            extra(time.perf_counter() - t0)
    return sent


def _loss_free_rate(tmp: Path, packets: list[bytes]) -> tuple[float, float, list[str]]:
    best, cpu_at_best, notes = 0.0, float("nan"), []
    for rate in RATES:
        rec = _Recorder(tmp)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
        c0, t0 = _cpu_s(rec.proc.pid), time.perf_counter()
        sent = _send_at(sock, ("127.0.0.1", rec.port), packets, rate, STEP_S)
        achieved = sent / (time.perf_counter() - t0)
        time.sleep(1.0)
        cpu = (_cpu_s(rec.proc.pid) - c0) / (time.perf_counter() - t0)
        sock.close()
        s = rec.stop()
        ok = s["msop_packets"] == sent and s["kernel_drops"] == 0
        notes.append(
            f"{rate}/s (sent {achieved:.0f}/s): recorded {s['msop_packets']}/{sent}, "
            f"kernel drops {s['kernel_drops']}, CPU {100 * cpu:.0f} %"
        )
        if not ok:
            break
        if achieved > best:
            best, cpu_at_best = achieved, cpu
        if achieved < 0.9 * rate:  # this process cannot send faster on this machine
            notes.append("sender-limited: the recorder kept up with everything sent")
            break
    return best, cpu_at_best, notes


def _cpu_at_rs16_rate(tmp: Path, seconds: float = 10.0) -> float:
    from orchardmap.io import nmea_write
    from orchardmap.record._testdrive import PACKET_S, free_udp_ports, msop_packets
    from orchardmap.sensors import rs16

    (nmea_port,) = free_udp_ports(1)
    rec = _Recorder(tmp, "--gnss", f"udp://127.0.0.1:{nmea_port}")
    n = int(seconds / PACKET_S) + 10
    _, pkts = msop_packets(n)
    packets = [p.tobytes() for p in pkts]
    difop = rs16.encode_difop(time_s=1.75e9)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    state = {"nmea": 0, "difop": 0}

    def extra(elapsed: float) -> None:
        while state["nmea"] < elapsed * 10:
            t = 1.75e9 + state["nmea"] / 10
            for s in (
                nmea_write.gga(t, 39.9, 116.3, 50, -8, 4, 21, 0.7),
                nmea_write.rmc(t, 39.9, 116.3, 1, 35),
                nmea_write.hdt(35.0),
            ):
                sock.sendto(s.encode(), ("127.0.0.1", nmea_port))
            state["nmea"] += 1
        while state["difop"] < elapsed:
            sock.sendto(difop, ("127.0.0.1", rec.port))
            state["difop"] += 1

    c0, t0 = _cpu_s(rec.proc.pid), time.perf_counter()
    _send_at(sock, ("127.0.0.1", rec.port), packets, 1 / PACKET_S, seconds, extra)
    cpu = (_cpu_s(rec.proc.pid) - c0) / (time.perf_counter() - t0)
    sock.close()
    rec.stop()
    return cpu


def rows() -> list[dict]:
    from orchardmap.record._testdrive import msop_packets

    _, pkts = msop_packets(4096)
    packets = [p.tobytes() for p in pkts]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        best, cpu_best, notes = _loss_free_rate(tmp, packets)
        cpu_rs16 = _cpu_at_rs16_rate(tmp)
    for note in notes:
        print(f"  bench_record: {note}", file=sys.stderr)
    return [
        {
            "figure": "record: sustained loss-free rate, loopback (MSOP packets/s, 3 s steps)",
            "value": round(best),
            "unit": "packets/s",
            "reference": f"target {TARGET_PPS}",
            "ratio": round(best / TARGET_PPS, 2),
        },
        {
            "figure": "record: recorder CPU at that rate",
            "value": round(100 * cpu_best, 1),
            "unit": "% of one core",
            "reference": "one core = 100",
            "ratio": round(cpu_best, 3),
        },
        {
            "figure": "record: recorder CPU at the RS-16 rate (750.75 pkt/s + 30 NMEA/s)",
            "value": round(100 * cpu_rs16, 1),
            "unit": "% of one core",
            "reference": "one core = 100",
            "ratio": round(cpu_rs16, 3),
        },
    ]


if __name__ == "__main__":
    for row in rows():
        print(row)
