"""Simulated drive: CPU and wall time per preset against the issue's budgets (small ≤ 15 s on one
core, paper ≤ 3 min), firings cast per CPU second against the RS-16's real-time rate, and output
sizes against what a real RS-16 + RTK recording of the same duration holds.

CPU time (``time.process_time``, one process) is the figure: the machine is shared, so wall time
also measures the neighbours; wall time is reported beside it. Presets run: the comma-separated
list in ``ORCHARDMAP_BENCH_SIM_PRESETS`` (default ``small,paper``; add ``bumpy``, ``slope``, and
``paper2`` for the paper preset on two worker processes).
"""

from __future__ import annotations

import os
import tempfile
import time

BUDGET_S = {"small": 15.0, "paper": 180.0, "bumpy": 180.0, "slope": 180.0, "paper2": 180.0}
#: An RS-16 at 600 rpm, single return: 12 blocks x 111 µs per packet.
PACKETS_PER_S = 1e6 / 1332.0
FIRINGS_PER_S = PACKETS_PER_S * 384
#: Bytes per MSOP packet in the pcap: 16 record header + 14 Ethernet + 20 IP + 8 UDP + 1248.
PCAP_BYTES_PER_PACKET = 16 + 42 + 1248


def _run(name: str) -> list[dict]:
    from orchardmap.simulate import preset, simulate_drive

    workers = 2 if name == "paper2" else 1
    cfg = preset("paper" if name == "paper2" else name)
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        s = simulate_drive(tmp, cfg, workers=workers)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    firings = s.n_msop * 384
    label = f"simulate {name}"
    rows = []
    if workers == 1:
        rows.append({"figure": f"{label}: CPU time, one core", "value": cpu, "unit": "s",
                     "reference": f"budget {BUDGET_S[name]:.0f} s",
                     "ratio": cpu / BUDGET_S[name]})
    rows.append({"figure": f"{label}: wall time ({workers} process{'es' if workers > 1 else ''})",
                 "value": wall, "unit": "s", "reference": f"budget {BUDGET_S[name]:.0f} s",
                 "ratio": wall / BUDGET_S[name]})
    if workers == 1:
        rows.append({"figure": f"{label}: firings cast per CPU second", "value": firings / cpu,
                     "unit": "firings/s", "reference": f"RS-16 real time {FIRINGS_PER_S:,.0f}/s",
                     "ratio": firings / cpu / FIRINGS_PER_S})
        real_pcap = s.duration_s * PACKETS_PER_S * PCAP_BYTES_PER_PACKET
        rows.append({"figure": f"{label}: scan.pcap size ({s.duration_s:.0f} s drive)",
                     "value": s.file_bytes["scan.pcap"] / 1e6, "unit": "MB",
                     "reference": f"RS-16 stream of {s.duration_s:.0f} s: {real_pcap / 1e6:.1f} MB",
                     "ratio": s.file_bytes["scan.pcap"] / real_pcap})
        side_bytes = sum(s.file_bytes[f] for f in ("labels.npy", "truth.json", "poses.npy"))
        rows.append({"figure": f"{label}: labels.npy + truth.json + poses.npy",
                     "value": side_bytes / 1e6, "unit": "MB", "reference": "scan.pcap",
                     "ratio": side_bytes / s.file_bytes["scan.pcap"]})
    return rows


def rows() -> list[dict]:
    names = os.environ.get("ORCHARDMAP_BENCH_SIM_PRESETS", "small,paper").split(",")
    out: list[dict] = []
    for name in (n.strip() for n in names):
        if name in BUDGET_S:
            out.extend(_run(name))
    return out


if __name__ == "__main__":
    for r in rows():
        print(r)
