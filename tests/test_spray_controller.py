"""The control step on synthetic receiver states against a synthetic prescription whose flows
are known exactly per 0.25 m window."""

from __future__ import annotations

import math

import numpy as np
import pytest

from orchardmap.geo.frames import row2geodetic
from orchardmap.prescription import Prescription
from orchardmap.spray.controller import Controller, ReceiverState, distance_m, offset_latlon

ORIGIN = {"lat": 45.0, "lon": 7.0, "h": 300.0}
THETA = 20.0  # row bearing, degrees from north
STEP = 0.25
N_WIN = 400  # windows y in [0, 100) m
LATENCY = 0.3
LEVER_Y = -2.0


def synthetic_rx() -> Prescription:
    """One alley at x = 0 between rows at ±1.5 m, both directions, 2 sections.

    Section 0 sprays 1 + w/1000 L/min in window w except windows 120..159 (a 10 m gap, y in
    [30, 40) m); section 1 sprays only in windows 200..239 (y in [50, 60) m)."""
    table = np.zeros((1, 2, N_WIN, 2))
    w = np.arange(N_WIN)
    table[0, :, :, 0] = 1.0 + w / 1000.0
    table[0, :, 120:160, 0] = 0.0
    table[0, :, 200:240, 1] = 2.0
    meta = {"origin": ORIGIN, "row_angle_deg": THETA, "alleys_x_m": [0.0],
            "directions": [1, -1], "y0_m": 0.0, "step_m": STEP, "n_windows": N_WIN,
            "row_spacing_m": 3.0,
            "boundary_xy_m": [[-1.5, 0.0], [1.5, 0.0], [1.5, 100.0], [-1.5, 100.0]],
            "lever_arm_y_m": LEVER_Y, "latency_s": LATENCY, "planned_speed_m_s": 1.5,
            "dose": "on-off", "valve": "on-off", "flow_min_l_min": [0.5, 0.5],
            "flow_max_l_min": [3.0, 3.0], "below_min": "off", "sections": ["left 1", "left 2"]}
    return Prescription(table, meta)


@pytest.fixture(scope="module")
def rx():
    return synthetic_rx()


def latlon(x, y):
    lat, lon, _ = row2geodetic(np.atleast_1d(float(x)), np.atleast_1d(float(y)), 0.0,
                               ORIGIN["lat"], ORIGIN["lon"], ORIGIN["h"], THETA)
    return float(np.asarray(lat)[0]), float(np.asarray(lon)[0])


def state(t, y, v=1.5, q=4, x=0.0, hdg=THETA, time_s=None):
    lat, lon = latlon(x, y)
    return ReceiverState(t_s=t, time_s=1000.0 + t if time_s is None else time_s, lat_deg=lat,
                         lon_deg=lon, heading_deg=hdg, speed_m_s=v, fix_quality=q)


def expected(y_ant, v, direction=1, hold_s=0.05):
    """Flows from the table at the window the nozzles reach after the latency (over the held
    cycle), computed here from the table's definition."""
    yc = y_ant + direction * (LEVER_Y + v * LATENCY)

    def table(y):
        w = math.floor(y / STEP)
        if not 0 <= w < N_WIN:
            return np.zeros(2)
        return np.array([0.0 if 120 <= w < 160 else 1.0 + w / 1000.0,
                         2.0 if 200 <= w < 240 else 0.0])

    # the middle of the held stretch
    return table(yc + direction * v * hold_s / 2)


def run(ctrl, states, t_end, t0=0.0):
    """Step at the controller's rate; ``states`` maps arrival time -> state."""
    out, cur = [], None
    arrivals = sorted(states.items())
    k = 0
    n = round((t_end - t0) * ctrl.rate_hz)
    for i in range(n):
        now = t0 + i / ctrl.rate_hz
        while k < len(arrivals) and arrivals[k][0] <= now + 1e-9:
            cur = arrivals[k][1]
            k += 1
        out.append((now, ctrl.step(cur, now, 1.7e9 + now)))
    return out


def test_geodesy_helpers():
    lat, lon = latlon(0.0, 0.0)
    lat2, lon2 = offset_latlon(lat, lon, THETA, 10.0)
    x, y = synthetic_rx().to_row(lat2, lon2)
    assert abs(float(x)) < 1e-3 and abs(float(y) - 10.0) < 1e-3
    assert distance_m(lat, lon, lat2, lon2) == pytest.approx(10.0, abs=1e-3)


def test_command_follows_plan_with_fix_age_and_latency(rx):
    ctrl = Controller(rx)
    v = 1.5
    for y_fix in (10.0, 29.0, 35.0, 52.0, 70.3):
        for age in (0.0, 0.04, 0.12):
            s = state(5.0, y_fix, v)
            ctrl._last = s  # a consistent stream: no jump check between these probes
            ctrl._last_fixed = s
            cmd = ctrl.step(s, 5.0 + age, 0.0)
            want = expected(y_fix + v * age, v)
            np.testing.assert_allclose(cmd.flow_l_min, want)
            assert cmd.on == bool(want.any())
            # the position it was for: the fix moved on by its age and the latency
            x, y = rx.to_row(cmd.lat_deg, cmd.lon_deg)
            assert float(y) == pytest.approx(y_fix + v * (age + LATENCY), abs=2e-3)
            assert cmd.lead_s == pytest.approx(age + LATENCY)
            assert cmd.reason == ("" if want.any() else "plan")


def test_reverse_direction_and_gap_off(rx):
    ctrl = Controller(rx)
    s = state(0.0, 45.0, 1.2, hdg=THETA + 180.0)
    cmd = ctrl.step(s, 0.0, 0.0)
    np.testing.assert_allclose(cmd.flow_l_min, expected(45.0, 1.2, -1))
    # in the gap, driving +y: section 0 off, section 1 off -> off for the plan
    s = state(0.0, 33.0, 1.5)
    c2 = Controller(rx)
    cmd = c2.step(s, 0.0, 0.0)
    assert not cmd.on and cmd.reason == "plan"


def test_fix_dropout_holds_then_safe_then_resumes(rx):
    events = []
    ctrl = Controller(rx, on_event=lambda lvl, m: events.append((lvl, m)))
    v = 1.5
    states = {}
    for i in range(200):  # 10 Hz fixes, a 3 s degraded (float) period from t = 5 s
        t = i * 0.1
        states[t] = state(t, 5.0 + v * t, v, q=5 if 5.0 <= t < 8.0 else 4)
    cmds = run(ctrl, states, 19.0)
    off_fix = [t for t, c in cmds if c.reason == "fix"]
    # bridged for hold_s (extrapolating the last fixed), safe within one cycle after it
    assert off_fix[0] == pytest.approx(4.9 + 1.0 + 0.05, abs=0.051)
    assert off_fix[-1] < 8.0
    assert all(not c.on for t, c in cmds if c.reason == "fix")
    first_back = min(t for t, c in cmds if t >= 8.0 and c.reason != "fix")
    assert first_back == pytest.approx(8.0, abs=1e-9)  # resumes on the first fixed solution
    warn = [m for lvl, m in events if lvl == "warning"]
    assert len(warn) == 1 and "RTK-fixed" in warn[0]
    assert any(lvl == "info" and m.startswith("fix") for lvl, m in events)
    # during the bridge the command still follows the plan at the extrapolated position
    for t, c in cmds:
        if 5.0 <= t < 5.9:
            np.testing.assert_allclose(c.flow_l_min, expected(5.0 + v * t, v))


def test_safe_state_flows_are_used_on_lost_fix(rx):
    ctrl = Controller(rx, safe_l_min=np.array([0.0, 1.0]))
    cmds = run(ctrl, {0.0: state(0.0, 10.0, q=1)}, 2.0)
    fixes = [c for _, c in cmds if c.reason == "fix"]
    assert fixes and all(np.array_equal(c.flow_l_min, [0.0, 1.0]) for c in fixes)


def test_silent_stopped_outside(rx):
    events = []
    ctrl = Controller(rx, on_event=lambda lvl, m: events.append((lvl, m)))
    assert ctrl.step(None, 0.0, 0.0).reason == "silent"
    events.clear()
    s = state(0.0, 20.0)
    cmds = run(ctrl, {0.0: s}, 2.0)
    reasons = [c.reason for _, c in cmds]
    assert reasons[:21] == [""] * 21 and set(reasons[21:]) == {"silent"}
    warns = [m for lvl, m in events if lvl == "warning"]
    assert len(warns) == 1 and "silent" in warns[0]
    c = Controller(rx)
    assert c.step(state(0.0, 20.0, v=0.1), 0.0, 0.0).reason == "stopped"
    c = Controller(rx)
    assert c.step(state(0.0, 20.0, x=9.0), 0.0, 0.0).reason == "outside"
    c = Controller(rx)
    assert c.step(state(0.0, 130.0), 0.0, 0.0).reason == "outside"


def test_jump_and_time_backwards_made_safe_once(rx):
    events = []
    ctrl = Controller(rx, on_event=lambda lvl, m: events.append((lvl, m)))
    v = 1.5
    states = {}
    for i in range(100):
        t = i * 0.1
        y = 5.0 + v * t + (30.0 if t >= 3.0 else 0.0)  # a 30 m jump at 3 s, then consistent
        states[t] = state(t, y, v)
    cmds = run(ctrl, states, 9.0)
    jump = [t for t, c in cmds if c.reason == "jump"]
    assert jump[0] == pytest.approx(3.0) and jump[-1] == pytest.approx(3.95)
    assert all(not c.on for t, c in cmds if c.reason == "jump")
    warns = [m for lvl, m in events if lvl == "warning"]
    assert len(warns) == 1 and "jumped 30.0 m" in warns[0]
    # time backwards
    events.clear()
    ctrl = Controller(rx, on_event=lambda lvl, m: events.append((lvl, m)))
    states = {i * 0.1: state(i * 0.1, 5.0 + v * i * 0.1, v,
                             time_s=1000.0 + i * 0.1 - (5.0 if i >= 20 else 0.0))
              for i in range(60)}
    cmds = run(ctrl, states, 5.0)
    back = [t for t, c in cmds if c.reason == "jump"]
    assert back[0] == pytest.approx(2.0) and back[-1] == pytest.approx(2.95)
    warns = [m for lvl, m in events if lvl == "warning"]
    assert len(warns) == 1 and "backwards by 4.900 s" in warns[0]


def test_another_block_reported_once(rx):
    events = []
    ctrl = Controller(rx, on_event=lambda lvl, m: events.append((lvl, m)))
    nofix = ReceiverState(0.0, 0.0, math.nan, math.nan, math.nan, math.nan, 0)
    assert ctrl.step(nofix, 0.0, 0.0).reason == "fix"  # a receiver without a position yet
    far = ReceiverState(0.0, 0.0, 46.0, 7.0, THETA, 1.5, 4)
    for i in range(5):
        cmd = ctrl.step(far, i * 0.05, 0.0)
        assert not cmd.on and cmd.reason == "outside"
    assert sum("another block" in m for _, m in events) == 1


def test_midnight_wrap_is_not_backwards(rx):
    ctrl = Controller(rx)
    a = state(0.0, 10.0, time_s=86399.95)
    b = state(0.1, 10.15, time_s=0.05)
    ctrl.step(a, 0.0, 0.0)
    assert ctrl.step(b, 0.1, 0.0).reason == ""
