"""``orchardmap spray``: follow a prescription on the sprayer (RTK in, valve commands out)."""

from __future__ import annotations

import functools
import json
import signal
import sys
import threading
import time
from pathlib import Path

import typer

HELP = """Follow a prescription on the sprayer: read the RTK receiver, command every nozzle early enough for the sprayer's latency, log what was applied, and turn everything off when the position is not known.

Examples:

  orchardmap spray rx/ --gnss tty:/dev/ttyUSB0@115200 --valves udp://192.168.1.50:5005

  orchardmap spray rx/ --gnss udp://:10110 --valves tty:/dev/ttyUSB1@115200 --valve-format binary --log applied.parquet

  orchardmap replay drive.pcap --nmea-udp 10110 &  orchardmap spray rx/ --gnss udp://127.0.0.1:10110 --valves udp://127.0.0.1:5005 --duration 60

  orchardmap spray rx/ --simulate sims/paper-s1 --speeds varied --log sim/applied.parquet --isoxml

--gnss takes what `orchardmap record` takes (a serial device, tty:DEV@BAUD, udp://[HOST]:PORT, tcp://HOST:PORT), with the same reconnects and warnings; NMEA GGA (position, fix quality), HDT/THS (heading, else RMC/VTG course), RMC/VTG (speed). One valve message a cycle (--rate-hz, default 20), JSON lines or a binary frame, documented in docs/valve-protocol.md. Fail-safe: no RTK-fixed solution for --hold-s (default 1 s) -> all nozzles off (with a warning); outside the block, stopped (below --min-speed) or the receiver silent -> off; a position jump or receiver time going backwards -> off for --hold-s; spraying resumes by itself. The last message on exit is all off.

--log writes the as-applied record: applied.parquet, applied.csv, applied.gpkg (points) and applied.summary.json (volume, time off and why, loop latency); with --isoxml also an ISO 11783-10 TimeLog (applied_taskdata/TASKDATA/).

--simulate SIMDIR drives the simulated orchard of SIMDIR (`orchardmap simulate`) through this same loop over loopback (a pty receiver with its own RTK noise and one fix dropout, UDP valves on 127.0.0.1; --speeds constant or varied: 0.8-2 m/s and one stop) and scores the delivered dose per tree side and nozzle band against the true canopy:

  orchardmap spray rx/ --simulate sims/paper-s1 --speeds varied --json > scores.json"""


def register(app: typer.Typer) -> None:
    app.command("spray", help=HELP)(spray_cmd)


def spray_cmd(
    rx_dir: Path = typer.Argument(..., metavar="RX", help="Prescription folder from "
                                  "`orchardmap prescribe` (plan.parquet)."),
    gnss: str = typer.Option(None, "--gnss", help="Receiver: tty:DEV@BAUD, a device path, "
                             "udp://[HOST]:PORT or tcp://HOST:PORT."),
    valves: str = typer.Option(None, "--valves", help="udp://HOST:PORT or tty:DEV[@BAUD]."),
    baud: int = typer.Option(115200, help="Serial baud rate of --gnss (tty:DEV@BAUD wins)."),
    valve_format: str = typer.Option("json", "--valve-format", help="json | binary"),
    rate_hz: float = typer.Option(20.0, "--rate-hz", help="Valve commands per second."),
    log_path: Path = typer.Option(None, "--log", help="As-applied record (.parquet; CSV, "
                                  "GeoPackage and summary beside it)."),
    hold_s: float = typer.Option(1.0, "--hold-s", help="Seconds a lost fix or a silent "
                                 "receiver is bridged before the safe state."),
    min_speed: float = typer.Option(0.2, "--min-speed", help="Below this (m/s): stopped, off."),
    jump_m: float = typer.Option(10.0, "--jump-m", help="A position this far off the "
                                 "predicted one is a jump."),
    duration: float = typer.Option(None, help="Stop after this many seconds."),
    status_every: float = typer.Option(1.0, help="Seconds between status lines."),
    simulate: Path = typer.Option(None, "--simulate", help="A simulated drive folder "
                                  "(`orchardmap simulate`, truth.json): drive its orchard "
                                  "through this loop over loopback and score the dose."),
    speeds: str = typer.Option("constant", "--speeds", help="--simulate: constant (the "
                               "plan's speed) or varied (0.8-2 m/s and one stop)."),
    alleys: int = typer.Option(None, "--alleys", help="--simulate: drive only the first N "
                               "alleys."),
    seed: int = typer.Option(12, "--seed", help="--simulate: the receiver's error draw."),
    json_out: bool = typer.Option(False, "--json", help="--simulate: the scores as JSON on "
                                  "stdout."),
    isoxml: bool = typer.Option(False, "--isoxml", help="With --log: also the as-applied "
                                "record as an ISOXML TimeLog (<log>_taskdata/TASKDATA/)."),
    realtime: bool = typer.Option(False, "--realtime", help="Run the loop under SCHED_FIFO "
                                  "(--rt-priority) with its memory locked (needs root or "
                                  "CAP_SYS_NICE + CAP_IPC_LOCK; otherwise a warning and normal "
                                  "priority)."),
    rt_priority: int = typer.Option(50, "--rt-priority", help="--realtime: SCHED_FIFO "
                                    "priority 1-99."),
    cpu: int = typer.Option(None, "--cpu", help="Pin the loop to this core (best: one kept "
                            "free with isolcpus=)."),
) -> None:
    from orchardmap.cli.info import cli_errors
    from orchardmap.errors import InputError

    with cli_errors():
        if not 0 < rate_hz <= 200:
            raise InputError(f"--rate-hz must be in (0, 200], got {rate_hz}")
        if not hold_s > 0:
            raise InputError(f"--hold-s must be positive, got {hold_s}")
        if duration is not None and not duration > 0:
            raise InputError(f"--duration must be a positive number of seconds, got {duration}")
        if isoxml and log_path is None:
            raise InputError("--isoxml needs --log (the TimeLog is written beside it)")
        if not 1 <= rt_priority <= 99:
            raise InputError(f"--rt-priority must be 1..99, got {rt_priority}")
        rt = {"realtime": realtime, "rt_priority": rt_priority, "cpu": cpu}
        if simulate is not None:
            from orchardmap.cli.spray_sim import print_scores, simulate_spray

            scores = simulate_spray(rx_dir, simulate, speeds=speeds, alleys=alleys, seed=seed,
                                    rate_hz=rate_hz, log_path=log_path,
                                    valve_format=valve_format, hold_s=hold_s,
                                    min_speed=min_speed, jump_m=jump_m,
                                    status_every=status_every,
                                    spray=functools.partial(_spray, **rt), isoxml=isoxml)
            print_scores(scores, json_out)
            return
        if gnss is None or valves is None:
            raise InputError("give --gnss and --valves (or --simulate SIMDIR)")
        summary = _spray(rx_dir, gnss, valves, baud, valve_format, rate_hz, log_path, hold_s,
                         min_speed, jump_m, duration, status_every, isoxml=isoxml, **rt)
    _print_summary(summary)


def _spray(rx_dir, gnss, valves, baud, valve_format, rate_hz, log_path, hold_s, min_speed,
           jump_m, duration, status_every, *, isoxml: bool = False, realtime: bool = False,
           rt_priority: int = 50, cpu: int | None = None) -> dict:
    rt = None
    if realtime or cpu is not None:
        # before any thread starts: the loop's threads inherit the policy and the core
        from orchardmap.spray.realtime import enter_realtime

        rt = enter_realtime(rt_priority if realtime else None, cpu, lock_memory=realtime)
        for msg in rt.problems:
            typer.secho(f"warning: {msg}", fg=typer.colors.YELLOW, err=True)
    try:
        return _spray_loop(rx_dir, gnss, valves, baud, valve_format, rate_hz, log_path,
                           hold_s, min_speed, jump_m, duration, status_every, isoxml=isoxml)
    finally:
        if rt is not None:
            from orchardmap.spray.realtime import leave_realtime

            leave_realtime(rt)


def _spray_loop(rx_dir, gnss, valves, baud, valve_format, rate_hz, log_path, hold_s,
                min_speed, jump_m, duration, status_every, *, isoxml: bool = False) -> dict:
    import logging

    from orchardmap.prescription import Prescription
    from orchardmap.record.gnss_link import GnssLink
    from orchardmap.spray.applied import AppliedLog
    from orchardmap.spray.controller import Controller
    from orchardmap.spray.loop import (
        ReceiverFeed,
        SprayLoop,
        ValveOutput,
        parse_receiver_spec,
        parse_valve_spec,
    )

    logging.getLogger("orchardmap.record").propagate = False
    rx = Prescription.load(rx_dir)
    gspec = parse_receiver_spec(gnss, baud)
    vspec = parse_valve_spec(valves)
    lock = threading.Lock()
    events: list[tuple[float, str, str]] = []

    printer = _Printer()

    def event(level: str, message: str) -> None:
        with lock:
            events.append((time.time(), level, message))
        colour = typer.colors.YELLOW if level == "warning" else None
        printer.put(f"{'warning' if level == 'warning' else 'info'}: {message}", colour)

    # the prescription's own check: a sprayer that cannot deliver its dose on this canopy
    for msg in (rx.meta.get("dose_check") or {}).get("warnings", []):
        event("warning", f"prescription: {msg}")
    feed = ReceiverFeed(on_event=event)
    ctrl = Controller(rx, rate_hz=rate_hz, hold_s=hold_s, min_speed_m_s=min_speed,
                      jump_m=jump_m, on_event=event)
    out = ValveOutput(vspec, event)
    record = AppliedLog(log_path, rx.meta["sections"], 1.0 / rate_hz) if log_path else None
    link = GnssLink(gspec, feed.on_sentence, event)
    if gspec.kind == "udp":
        link.check_openable()
    loop = SprayLoop(ctrl, feed, out, record, fmt=valve_format)
    main = threading.current_thread() is threading.main_thread()
    if main:
        prev = signal.signal(signal.SIGINT, lambda *_: loop.stop())
        prev_term = signal.signal(signal.SIGTERM, lambda *_: loop.stop())
    last_status = [time.monotonic()]
    tty = sys.stderr.isatty()

    def on_cycle(st) -> None:
        now = time.monotonic()
        if now - last_status[0] < status_every:
            return
        last_status[0] = now
        # the loop only hands a snapshot over; the printer thread formats and writes it (a
        # terminal or a pipe that is slow to take a line must not hold a control cycle)
        ms, st.cycle_ms = st.cycle_ms, []
        snap = (st.seq, st.last, ms, st.missed, feed.sentences, feed.bad,
                None if record is None else record.volume_l)
        printer.put(lambda: _status_line(*snap), None, status=tty)

    from orchardmap.spray.realtime import describe_scheduling

    typer.echo(f"spray: {rx_dir} ({rx.n_sections} nozzles), receiver {gspec.describe()}, "
               f"valves {vspec.describe()} ({valve_format}) at {rate_hz:g} Hz; "
               f"{describe_scheduling()}", err=True)
    link.start()
    printer.start()
    try:
        st = loop.run(duration, on_cycle)
    finally:
        printer.close()
        if main:
            signal.signal(signal.SIGINT, prev)
            signal.signal(signal.SIGTERM, prev_term)
        link.stop()
        link.join(2.0)
        out.close()
    extra = {"missed_cycles": st.missed, "valve_sends_failed": out.failed,
             "nmea_sentences": feed.sentences, "nmea_bad": feed.bad,
             "gnss_gaps_s": [round((b - a) * 1e-9, 2) for a, b in link.stats.gaps],
             "warnings": [m for _, lvl, m in events if lvl == "warning"]}
    if record is not None:
        record.missed = st.missed
        out = record.close(extra) | {"log": str(log_path)}
        if isoxml:
            from orchardmap.export.isoxml_timelog import write_timelog

            folder = write_timelog(log_path, rx.meta, Path(log_path).with_name(
                Path(log_path).stem + "_taskdata"))
            out["isoxml"] = str(folder)
        return out
    return {"commands": st.cycles, **extra}


def _status_line(seq, c, cycle_ms, missed, sentences, bad, volume_l) -> str:
    import numpy as np

    ms = np.asarray(cycle_ms)
    q = "-" if c is None or c.fix_quality < 0 else str(c.fix_quality)
    n_on = 0 if c is None else int(np.count_nonzero(c.flow_l_min))
    n = 0 if c is None else len(c.flow_l_min)
    state = "on" if c is not None and c.on else f"off ({c.reason if c else '-'})"
    v = "-" if c is None or c.speed_m_s != c.speed_m_s else f"{c.speed_m_s:.2f} m/s"
    vol = f"  {volume_l:.2f} L" if volume_l is not None else ""
    lat = (f"cycle p50 {np.percentile(ms, 50):.2f} ms p99 {np.percentile(ms, 99):.2f} ms"
           if ms.size else "cycle -")
    return (f"seq {seq}  fix {q}  {v}  {state} {n_on}/{n}{vol}  {lat}  missed {missed}"
            f"  nmea {sentences} bad {bad}")


class _Printer:
    """Writes the status line and the warnings to stderr from a thread of its own, so that
    the loop's thread never waits on a terminal or a pipe: :meth:`put` only queues (a text,
    or a function making it, formatted here); a status line on a terminal is rewritten in
    place."""

    def __init__(self) -> None:
        import queue

        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._th = threading.Thread(target=self._run, name="spray-status", daemon=True)
        self._in_place = False

    def start(self) -> None:
        self._th.start()

    def put(self, text, colour=None, *, status: bool = False) -> None:
        if self._th.is_alive():
            self._q.put((text, colour, status))
        else:  # before the loop starts and after it ends: at once
            self._write(text, colour, status)

    def _write(self, text, colour, status: bool) -> None:
        line = text() if callable(text) else text
        if status:
            typer.echo("\r" + line + "\x1b[K", err=True, nl=False)
            self._in_place = True
            return
        if self._in_place:
            typer.echo("", err=True)
            self._in_place = False
        typer.secho(line, fg=colour, err=True)

    def _run(self) -> None:
        from orchardmap.spray.realtime import below_loop

        below_loop()
        while True:
            item = self._q.get()
            if item is None:
                return
            self._write(*item)

    def close(self) -> None:
        """Write what is queued and stop."""
        if self._th.is_alive():
            self._q.put(None)
            self._th.join(5.0)
        if self._in_place:
            typer.echo("", err=True)
            self._in_place = False


def _print_summary(s: dict) -> None:
    off = ", ".join(f"{k} {v:.1f} s" for k, v in s.get("time_off_s", {}).items()) or "none"
    lat = s.get("cycle_ms") or {}
    typer.echo(f"{s.get('commands', 0)} commands, {s.get('volume_l', 0.0):.2f} L applied, "
               f"on {s.get('time_on_s', 0.0):.1f} s, off: {off}")
    if lat:
        typer.echo(f"loop cycle p50 {lat['p50']:.3f} ms, p99 {lat['p99']:.3f} ms, max "
                   f"{lat['max']:.3f} ms; missed cycles {s.get('missed_cycles', 0)}")
    if "log" in s:
        typer.echo(f"as-applied: {s['log']} (+ .csv, .gpkg, .summary.json)")
    if "isoxml" in s:
        typer.echo(f"ISOXML TimeLog: {s['isoxml']} (TASKDATA.XML, TLG00001.XML/.BIN)")
    typer.echo(json.dumps({k: s[k] for k in ("nmea_sentences", "nmea_bad", "gnss_gaps_s")
                           if k in s}))
