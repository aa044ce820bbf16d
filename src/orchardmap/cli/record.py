"""``orchardmap record``: LiDAR UDP packets and the receiver's NMEA into one pcap, live."""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

import typer

HELP = """Record the LiDAR and the RTK receiver into one pcap, live on the vehicle.

Examples:

  orchardmap record -o drive.pcap --gnss /dev/ttyUSB0 --baud 115200

  orchardmap record -o drive.pcap --lidar-ip 192.168.1.200 --gnss udp://:10110 --rotate-mb 2000

  orchardmap record -o bench.pcap --msop-port 6699 --duration 60

LiDAR datagrams are kept as captured (real source address and ports),
NMEA sentences as UDP datagrams to port 10110, each stamped with its
host receive time in nanoseconds. The file is flushed and fsynced every
0.5 s, so a power cut loses at most the last second. Ctrl-C or SIGTERM
stops cleanly and prints a summary. A full disk stops the writing and
leaves the file readable up to its last whole packet (exit code 1).
A serial receiver that is unplugged is reopened as soon as it is back
(the gap is reported); point --gnss at a stable name such as
/dev/serial/by-id/… so the replugged device is found again.

On the vehicle: run as root (or with CAP_NET_ADMIN), or raise
net.core.rmem_max (sysctl -w net.core.rmem_max=67108864), so the 64 MiB
receive buffers ride out stalls; the serial port needs the user in the
dialout group.
"""


def register(app: typer.Typer) -> None:
    app.command("record", help=HELP)(record)


def record(
    output: str = typer.Option(
        ..., "--output", "-o", help="The pcap to write (rotated files: NAME-0001.pcap, …)."
    ),
    msop_port: int = typer.Option(6699, help="UDP port of the LiDAR's point packets (MSOP)."),
    difop_port: int = typer.Option(
        7788, help="UDP port of the LiDAR's device packets (DIFOP); 0 = none."
    ),
    lidar_ip: str = typer.Option(None, help="Keep only LiDAR datagrams from this source address."),
    bind: str = typer.Option("", help="Local address to listen on (default: every interface)."),
    gnss: str = typer.Option(
        None,
        help="NMEA source: a serial device (/dev/ttyUSB0), udp://[HOST]:PORT or tcp://HOST:PORT.",
    ),
    baud: int = typer.Option(115200, help="Serial baud rate of --gnss."),
    duration: float = typer.Option(None, help="Stop after this many seconds."),
    rotate_mb: float = typer.Option(None, help="Start a new file every N megabytes."),
    status_every: float = typer.Option(
        10.0, help="Seconds between status lines when stderr is not a terminal."
    ),
    summary_json: str = typer.Option(None, help="Also write the summary to this JSON file."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
) -> None:
    import logging

    from rich.console import Console
    from rich.live import Live
    from rich.text import Text

    from orchardmap.record.gnss_link import parse_gnss_spec
    from orchardmap.record.recorder import Recorder
    from orchardmap.record.status import format_status, status_warnings

    # Events are shown on the status display; keep the logger from printing them a second time.
    rec_log = logging.getLogger("orchardmap.record")
    rec_log.propagate = False
    rec_log.addHandler(logging.NullHandler())
    from orchardmap.cli.info import cli_errors
    from orchardmap.errors import InputError

    with cli_errors():  # bad options: ``error: …`` and exit 1, before anything is opened
        if duration is not None and not duration > 0:
            raise InputError(f"--duration must be a positive number of seconds, got {duration}")
        if not status_every > 0:
            raise InputError(f"--status-every must be positive, got {status_every}")
        spec = parse_gnss_spec(gnss, baud) if gnss else None
        rec = Recorder(
            output,
            msop_port=msop_port,
            difop_port=difop_port,
            bind_ip=bind,
            lidar_ip=lidar_ip,
            gnss=spec,
            rotate_mb=rotate_mb,
            overwrite=overwrite,
        )
    err = Console(stderr=True, highlight=False)
    stop = threading.Event()
    reason = {"why": "duration reached" if duration else "stopped"}

    def on_signal(signum, _frame):
        reason["why"] = signal.Signals(signum).name
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rec.start()
    t_start = time.monotonic()
    shown_warnings: set[str] = set()
    live = (
        Live(Text(""), console=err, refresh_per_second=4, transient=False)
        if err.is_terminal
        else None
    )
    next_plain = 0.0
    try:
        if live is not None:
            live.start()
        while not stop.is_set():
            stop.wait(0.25)
            for _t, level, message in rec.pop_events():
                _line(err, live, f"[{level}] {message}")
            snap = rec.snapshot()
            warns = status_warnings(snap)
            # Print each warning once when it appears ("silent for 1.3 s" counts as one warning).
            keys = {w.split(" for ")[0]: w for w in warns}
            for key in sorted(set(keys) - shown_warnings):
                _line(err, live, f"[warning] {keys[key]}")
            shown_warnings = set(keys)
            text = format_status(snap)
            if live is not None:
                live.update(
                    Text(
                        text + ("  ⚠ " + "; ".join(warns) if warns else ""),
                        style="yellow" if warns else "",
                    )
                )
            elif time.monotonic() >= next_plain:
                print(text, file=sys.stderr, flush=True)
                next_plain = time.monotonic() + status_every
            if rec.writer_stopped:
                reason["why"] = "disk full" if rec.disk_full else "write error"
                break
            if duration is not None and time.monotonic() - t_start >= duration:
                break
    finally:
        summary = rec.stop(reason["why"])
        if live is not None:
            live.stop()
        for s, h in old.items():
            signal.signal(s, h)
    for _t, level, message in rec.pop_events():
        print(f"[{level}] {message}", file=sys.stderr)
    _print_summary(summary)
    if summary_json:
        with open(summary_json, "w") as f:
            json.dump(summary.to_dict(), f, indent=2)
    if summary.disk_full or summary.error:
        raise typer.Exit(1)


def _line(err, live, text: str) -> None:
    if live is not None:
        live.console.print(text)
    else:
        print(text, file=sys.stderr, flush=True)


def _print_summary(s) -> None:
    lines = [
        f"recorded {s.duration_s:.1f} s to {', '.join(s.files)} ({s.bytes_written / 1e6:.1f} MB); stop: {s.stop_reason}",
        f"  LiDAR: {s.lidar_packets} packets received ({s.msop_packets} MSOP, {s.difop_packets} DIFOP"
        + (f", {s.other_lidar_packets} other" if s.other_lidar_packets else "")
        + f"), est. lost {s.lidar_lost_estimate}, kernel drops {s.kernel_drops}"
        + (f", filtered {s.filtered_packets}" if s.filtered_packets else ""),
        f"  NMEA: {s.nmea_sentences} sentences, {s.nmea_bad} bad, {s.nmea_skipped_bytes} stray bytes skipped",
    ]
    for n, (a, b) in enumerate(s.gnss_gaps, 1):
        open_end = (
            " (still down at the stop)" if s.gnss_down_at_end and n == len(s.gnss_gaps) else ""
        )
        lines.append(
            f"  GNSS gap: {b - a:.1f} s from {time.strftime('%H:%M:%S', time.gmtime(a))} UTC{open_end}"
        )
    if s.records_not_written:
        lines.append(f"  {s.records_not_written} received records could not be written (disk full)")
    if s.error:
        lines.append(f"  {s.error}")
    print("\n".join(lines), file=sys.stderr)
