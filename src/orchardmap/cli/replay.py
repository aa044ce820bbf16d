"""``orchardmap replay``: send a recording as the live LiDAR and receiver would."""

from __future__ import annotations

import signal
import sys
import threading

import typer

HELP = """Play a recording back as live sensors: LiDAR UDP at the recorded pace, NMEA to a pty or UDP.

Examples:

  orchardmap replay drive.pcap --nmea-pty

  orchardmap replay drive.pcap --to 127.0.0.1 --msop-port 6699 --speed 2 --nmea-udp 10110

  orchardmap replay drive.pcap --nmea-pty --pty-link /tmp/gnss0

  orchardmap record -o again.pcap --gnss /tmp/gnss0   (in a second terminal)

With --nmea-pty the slave path of the pseudo-terminal is printed on
stdout first (one line, "nmea-pty: /dev/pts/N"), so a recorder can open
it as the receiver's serial port.
"""


def register(app: typer.Typer) -> None:
    app.command("replay", help=HELP)(replay_cmd)


def replay_cmd(
    recording: str = typer.Argument(..., help="pcap / pcapng / ROS 2 bag to play."),
    speed: float = typer.Option(
        1.0, help="Pace relative to the recording; 0 = as fast as possible."
    ),
    to: str = typer.Option("127.0.0.1", "--to", help="Address the LiDAR datagrams go to."),
    msop_port: int = typer.Option(
        None, help="Destination port of MSOP packets (default: as recorded)."
    ),
    difop_port: int = typer.Option(
        None, help="Destination port of DIFOP packets (default: as recorded)."
    ),
    nmea_pty: bool = typer.Option(False, "--nmea-pty", help="Write NMEA to a new pseudo-terminal."),
    pty_link: str = typer.Option(
        None, help="With --nmea-pty: keep a symlink to the pty at this path."
    ),
    nmea_udp: int = typer.Option(
        None, "--nmea-udp", help="Send NMEA as UDP datagrams to this port."
    ),
    wait: float = typer.Option(0.0, help="Seconds to wait after opening the pty before sending."),
) -> None:
    from orchardmap.cli.info import cli_errors

    with cli_errors():
        _replay(recording, speed, to, msop_port, difop_port, nmea_pty, pty_link, nmea_udp, wait)


def _replay(recording, speed, to, msop_port, difop_port, nmea_pty, pty_link, nmea_udp, wait):
    from orchardmap.errors import InputError
    from orchardmap.record.replay import NmeaPty, replay

    if nmea_pty and nmea_udp is not None:
        raise InputError("choose one of --nmea-pty and --nmea-udp")
    stop = threading.Event()

    def on_signal(_signum, _frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    pty = NmeaPty(pty_link) if nmea_pty else None
    try:
        if pty is not None:
            print(f"nmea-pty: {pty.path}", flush=True)
            if pty_link:
                print(f"nmea-pty-device: {pty.slave_path}", flush=True)
        if wait > 0:
            stop.wait(wait)
        stats = replay(
            recording,
            to_ip=to,
            msop_port=msop_port,
            difop_port=difop_port,
            speed=speed,
            nmea_pty=pty,
            nmea_udp_port=nmea_udp,
            stop=stop,
        )
    finally:
        if pty is not None:
            pty.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(
        f"sent {stats.lidar_sent} LiDAR datagrams ({stats.msop_sent} MSOP, {stats.difop_sent} DIFOP) and "
        f"{stats.nmea_sent} NMEA sentences in {stats.wall_s:.1f} s"
        + (f"; {stats.nmea_dropped} NMEA dropped (no reader)" if stats.nmea_dropped else "")
        + (f"; {stats.send_errors} send errors" if stats.send_errors else "")
        + (f"; {stats.skipped} other datagrams skipped" if stats.skipped else "")
        + (f"; late by up to {stats.max_late_s * 1e3:.1f} ms" if stats.max_late_s > 0.005 else "")
        + ("; stopped early" if stats.stopped else ""),
        file=sys.stderr,
    )
