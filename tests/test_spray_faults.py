"""The spray loop in process on a receiver behind a pseudo-terminal (``tty:`` as on the
sprayer) that is unplugged and replugged mid-drive, then jumps 30 m: every fault reported
once, the loop never stops, nothing sprays while the position is unknown, spraying resumes by
itself. The windows are taken from what the loop itself saw (when each solution reached the
feed, when each command was decided), so a loaded machine that delays a thread shifts them but
cannot break the test. Bounded: the loop stops itself once spraying has resumed after the jump,
at most 30 s; the writer thread stops with it."""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest
from test_spray_controller import THETA, latlon, synthetic_rx

from orchardmap.io import nmea_write
from orchardmap.record.gnss_link import GnssLink
from orchardmap.record.replay import NmeaPty
from orchardmap.spray.controller import Controller
from orchardmap.spray.loop import ReceiverFeed, SprayLoop, parse_receiver_spec

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="pty tests need Linux")


class Capture:
    """A valve output that keeps what it is sent (with the loop clock)."""

    def __init__(self):
        self.msgs = []

    def send(self, data: bytes) -> bool:
        self.msgs.append((time.monotonic(), data))
        return True


def test_unplug_replug_and_jump(tmp_path):
    rx = synthetic_rx()
    events = []
    lock = threading.Lock()
    hold_s = 1.0

    def on_event(level, msg):
        with lock:
            events.append((time.monotonic(), level, msg))

    with NmeaPty(tmp_path / "gnss0") as pty:
        feed = ReceiverFeed(on_event=on_event)
        # every new solution: (its stamp t_s, when the feed held it, its row-frame y)
        arrivals = []

        def on_sentence(time_ns, src, line):
            before = feed.state
            feed.on_sentence(time_ns, src, line)
            st = feed.state
            if st is not None and st is not before and st.t_s != getattr(before, "t_s", None):
                arrivals.append((st.t_s, time.monotonic(),
                                 float(rx.to_row(st.lat_deg, st.lon_deg)[1])))

        link = GnssLink(parse_receiver_spec(f"tty:{pty.path}@115200"), on_sentence,
                        on_event, retry_s=0.1)
        ctrl = Controller(rx, hold_s=hold_s, on_event=on_event)
        decided = []  # (loop clock the command was decided at, on, reason)
        step = ctrl.step

        def traced_step(state, now_s, time_s):
            cmd = step(state, now_s, time_s)
            decided.append((now_s, cmd.on, cmd.reason))
            return cmd

        ctrl.step = traced_step
        out = Capture()
        loop = SprayLoop(ctrl, feed, out)
        stop = threading.Event()
        marks = {}

        def drive():
            t0 = time.monotonic()
            k = 0
            while not stop.is_set():
                t = time.monotonic() - t0
                if 1.5 <= t < 3.5:
                    if pty.plugged:
                        marks["unplug"] = time.monotonic()
                        pty.unplug()
                elif not pty.plugged:
                    pty.plug()
                    marks["plug"] = time.monotonic()
                y = 10.0 + 1.5 * t + (30.0 if t >= 5.0 else 0.0)
                if t >= 5.0 and "jump" not in marks:
                    marks["jump"] = time.monotonic()
                lat, lon = latlon(0.0, y)
                ts = 1.75e9 + t
                for s in (nmea_write.gga(ts, lat, lon, 300.0, 0.0, 4, 20, 0.7),
                          nmea_write.hdt(THETA), nmea_write.rmc(ts, lat, lon, 1.5, THETA)):
                    pty.write(s.encode())
                # once the loop sprays again 0.5 s after the jump's hold: done
                if "jump" in marks and any(on and now > marks["jump"] + hold_s + 0.5
                                           for now, on, _ in decided[-5:]):
                    loop.stop()
                k += 1
                stop.wait(max(0.0, t0 + k * 0.1 - time.monotonic()))

        link.start()
        th = threading.Thread(target=drive, daemon=True)
        th.start()
        try:
            loop.run(30.0)
        finally:
            stop.set()
            th.join(2)
            link.stop()
            link.join(2)
    from orchardmap.spray.protocol import decode_json

    cmds = [(t, decode_json(m)) for t, m in out.msgs]
    warns = [m for _, lvl, m in events if lvl == "warning"]
    assert sum("lost" in m for m in warns) == 1
    assert sum("silent" in m for m in warns) == 1
    assert sum("jumped" in m for m in warns) == 1
    assert any("back after" in m for _, _, m in events)
    assert not cmds[-1][1]["on"]  # the stop message
    now = np.array([d[0] for d in decided])
    on = np.array([d[1] for d in decided])
    reason = np.array([d[2] for d in decided])
    # the loop never stopped: a command decided at least every 0.5 s, from before the unplug
    # to after spraying resumed from the jump
    t_unplug, t_plug, t_jump = marks["unplug"], marks["plug"], marks["jump"]
    assert np.diff(now).max() < 0.5 and now[0] < t_unplug and now[-1] > t_jump + hold_s
    stamp = np.array([a[0] for a in arrivals])
    held = np.array([a[1] for a in arrivals])
    # the receiver silent: the last solution before the replug, the first after it
    i_last = int(np.searchsorted(stamp, t_plug)) - 1
    t_last, t_back = stamp[i_last], held[i_last + 1]
    assert t_last < t_unplug + 1.0 and t_back > t_plug
    silent = (now > t_last + hold_s) & (now < t_back)
    assert silent.sum() >= 5 and not on[silent].any() and (reason[silent] == "silent").all()
    # resumes by itself: the first command decided after the first solution back sprays, and
    # that within 1 s of the solution's return
    after = now > t_back
    assert on[after][0] and now[after][0] < t_back + 1.0
    # the jump: from the first command that saw it, the safe state for hold_s, then spraying
    first = int(np.argmax(reason == "jump"))
    assert reason[first] == "jump" and now[first] > t_jump
    t_seen = now[first]
    y = np.array([a[2] for a in arrivals])
    i_jump = int(np.argmax(np.diff(y) > 20.0)) + 1  # the first solution 30 m on
    assert stamp[i_jump] >= t_jump and now[first] < held[i_jump] + 0.5  # seen within 0.5 s
    unsafe = (now >= t_seen) & (now < t_seen + hold_s)
    assert unsafe.sum() >= 5 and not on[unsafe].any() and (reason[unsafe] == "jump").all()
    resumed = now >= t_seen + hold_s
    assert on[resumed][0] and now[resumed][0] < t_seen + hold_s + 0.5


def test_serial_valve_output_binary_frames():
    import os
    import tty

    from orchardmap.spray import protocol
    from orchardmap.spray.loop import ValveOutput, parse_valve_spec

    master, slave = os.openpty()
    tty.setraw(slave)
    events = []
    try:
        out = ValveOutput(parse_valve_spec(f"tty:{os.ttyname(slave)}@115200"),
                          lambda lvl, m: events.append(m))
        frames = [protocol.encode_binary(1.7e9 + k, k, np.arange(16) * 0.25 * k, k % 2 == 1)
                  for k in range(3)]
        for f in frames:
            assert out.send(f)
        want = b"".join(frames)
        got = b""
        deadline = time.monotonic() + 5.0
        while len(got) < len(want) and time.monotonic() < deadline:
            got += os.read(master, 4096)
        assert got == want
        n = len(frames[0])
        dec = [protocol.decode_binary(got[i:i + n]) for i in range(0, len(got), n)]
        assert [d["seq"] for d in dec] == [0, 1, 2] and dec[1]["on"] and not dec[2]["on"]
        np.testing.assert_allclose(dec[2]["flow_l_min"], np.arange(16) * 0.5)
        out.close()
        assert not events
    finally:
        os.close(master)
        os.close(slave)
    # a device that is not there: warned once, every send refused, no exception
    out = ValveOutput(parse_valve_spec("tty:/dev/nonexistent-valves@115200"),
                      lambda lvl, m: events.append(m))
    assert not out.send(frames[0]) and not out.send(frames[0])
    assert len(events) == 1 and "failed" in events[0]
