"""The loop's schedule (absolute deadlines, what a missed cycle is), the reference loop and the
real-time set-up's messages when the system does not permit it."""

from __future__ import annotations

import threading
import time

import pytest

from orchardmap.spray import realtime
from orchardmap.spray.loop import Deadlines, LoopStats, reference_loop


def test_deadlines_count_skipped_and_late_sent_cycles():
    now = [0.0]
    st = LoopStats()
    d = Deadlines(0.02, lambda: now[0], st, threading.Event())
    d.start(0.0)

    def cycle(wake, sent):
        now[0] = wake
        assert d.sleep(1.0)
        now[0] = sent
        d.sent(sent)
        return d.k_run

    assert cycle(0.0, 0.001) == 0
    assert cycle(0.0205, 0.021) == 1  # 0.5 ms late: not missed
    # cycle 2 (due 0.04) slept through: cycle 3 (due 0.06) is sent at once, cycle 2 is missed
    assert cycle(0.0655, 0.066) == 3
    assert st.missed == 1 and st.missed_at == [(0.066, pytest.approx(0.026))]
    # cycle 4 woke on time but its command went out after cycle 5's deadline: missed
    assert cycle(0.08, 0.1005) == 4
    assert st.missed == 2
    # cycle 5 is due at its own deadline (0.1, already passed), not 0.1005 + 0.02: no drift
    assert cycle(0.1005, 0.101) == 5
    assert d.t_due == pytest.approx(0.1)
    assert st.missed == 2 and st.cycles == 5 and len(st.missed_at) == 2
    # the lateness tails: wakes after their deadline, sends after the first deadline since
    # the previous send (from one period on: missed)
    assert st.tail() == {"wake_gt_5_ms": 1, "wake_gt_10_ms": 1, "wake_gt_20_ms": 1,
                         "sent_gt_5_ms": 2, "sent_gt_10_ms": 2, "sent_gt_20_ms": 2}
    assert st.late_spans == [(0.04, pytest.approx(0.026)), (0.08, pytest.approx(0.0205))]


def test_deadlines_stop_at_duration():
    now = [0.0]
    st = LoopStats()
    d = Deadlines(0.25, lambda: now[0], st, threading.Event())
    d.start(0.0)
    n = 0
    while True:
        now[0] = d.t_start + d.k * d.period_s
        if not d.sleep(1.0):
            break
        d.sent(now[0])
        n += 1
    assert n == 4 and st.missed == 0


def test_reference_loop_sleeps_to_absolute_deadlines():
    t0 = time.monotonic()
    st = reference_loop(50.0, 0.3)
    elapsed = time.monotonic() - t0
    assert 0.26 <= elapsed < 5.0  # 15 deadlines 20 ms apart, the last at 0.28 s
    assert 1 <= st.cycles <= 15 and st.late_hist.sum() == st.cycles


def test_enter_realtime_reports_what_is_not_permitted(monkeypatch):
    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(realtime.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime, "_mlockall", lambda: "Cannot allocate memory")
    res = realtime.enter_realtime(50)
    assert not res.fifo and not res.locked and not res.pinned
    assert len(res.problems) == 2
    assert "SCHED_FIFO 50" in res.problems[0] and "CAP_SYS_NICE" in res.problems[0]
    assert "normal priority" in res.problems[0]
    assert "mlockall: Cannot allocate memory" in res.problems[1]
    assert "memlock" in res.problems[1]
    bad = realtime.enter_realtime(0)
    assert bad.problems == ["real-time priority 0: must be 1..99"]


def test_others_below_loop_leaves_the_loop_alone_at_its_priority(monkeypatch):
    me = threading.get_native_id()
    # thread id -> (policy, priority): the loop, a library thread and the receiver at the
    # loop's priority, one above it, one already below, one at normal scheduling
    fifo, other = realtime.os.SCHED_FIFO, realtime.os.SCHED_OTHER
    table = {me: (fifo, 50), 11: (fifo, 50), 12: (fifo, 50), 13: (fifo, 60), 14: (fifo, 40),
             15: (other, 0)}
    set_to = {}

    def getscheduler(tid):
        return table[me if tid == 0 else tid][0]

    def getparam(tid):
        return realtime.os.sched_param(table[me if tid == 0 else tid][1])

    def setscheduler(tid, policy, param):
        set_to[tid] = (policy, param.sched_priority)

    monkeypatch.setattr(realtime.os, "sched_getscheduler", getscheduler)
    monkeypatch.setattr(realtime.os, "sched_getparam", getparam)
    monkeypatch.setattr(realtime.os, "sched_setscheduler", setscheduler)
    monkeypatch.setattr(realtime.os, "listdir", lambda path: [str(t) for t in table])
    monkeypatch.setattr(realtime, "_comm", lambda tid: f"t{tid}")
    assert realtime.others_below_loop() == ["t11 11", "t12 12", "t13 13"]
    assert set_to == {11: (fifo, 49), 12: (fifo, 49), 13: (fifo, 49)}
    # at normal scheduling: nothing
    table[me] = (other, 0)
    set_to.clear()
    assert realtime.others_below_loop() == [] and set_to == {}
