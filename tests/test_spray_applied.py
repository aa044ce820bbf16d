"""The as-applied record's writer process: the rows as handed over, and none lost when the spray
process is killed before it closes the record. Bounded: a few hundred rows, one child process."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
import time

import numpy as np
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from orchardmap.spray.applied import AppliedLog
from orchardmap.spray.controller import Command


def _cmd(k: int) -> Command:
    flows = np.round(np.arange(4) * 0.25 + 0.001 * k, 3) * (k % 3 != 0)
    return Command(1.7e9 + 0.02 * k, k + 1, flows, bool(flows.any()), 45.0 + 1e-6 * k,
                   7.0 - 1e-6 * k, 20.0, 1.5, 4 if k % 7 else 5, 0.31,
                   "" if flows.any() else ("plan" if k % 2 else "fix"))


def test_record_rows_as_handed_over(tmp_path):
    log = AppliedLog(tmp_path / "a.parquet", ["left 1", "left 2", "right 1", "right 2"], 0.02,
                     chunk=50)
    for k in range(173):
        log.add(_cmd(k), 0.1 * k)
    s = log.close({"x": 1})
    t = pq.read_table(tmp_path / "a.parquet")
    assert pq.ParquetFile(tmp_path / "a.parquet").metadata.num_row_groups == 4  # 50 50 50 23
    assert t.num_rows == 173 and s["commands"] == 173 and s["x"] == 1
    d = t.to_pydict()
    assert d["seq"] == list(range(1, 174))
    assert d["reason"][:4] == ["fix", "", "", "plan"]
    assert d["fix_quality"][7] == 5 and d["fix_quality"][8] == 4
    assert d["time_s"][100] == 1.7e9 + 2.0
    np.testing.assert_allclose(d["flow_l_min_right_2"][1], np.float32(0.751))
    np.testing.assert_allclose(d["cycle_ms"][10], 1.0, rtol=1e-6)
    vol = sum(float(np.sum(_cmd(k).flow_l_min)) for k in range(173)) * 0.02 / 60
    assert math.isclose(s["volume_l"], round(vol, 4))
    assert pacsv.read_csv(tmp_path / "a.csv").num_rows == 173


def test_no_row_lost_when_the_spray_process_is_killed(tmp_path):
    # the spray process hands 1234 commands over and is killed (no close): the writer reads
    # the pipe to its end and closes Parquet and CSV properly
    code = textwrap.dedent(f"""
        import os, signal
        import numpy as np
        from orchardmap.spray.applied import AppliedLog
        from orchardmap.spray.controller import Command
        log = AppliedLog({str(tmp_path / "a.parquet")!r}, ["a", "b", "c", "d"], 0.02)
        for k in range(1234):
            log.add(Command(1.7e9 + 0.02 * k, k + 1, np.full(4, 0.5), True), 0.2)
        print(len(log._pending), flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == -9, r.stderr
    assert int(r.stdout) == 0  # all of it was in the pipe
    t_end = time.monotonic() + 60
    while True:  # the writer finishes by itself (the file is complete when it closes it)
        try:
            t = pq.read_table(tmp_path / "a.parquet")
            break
        except (OSError, ValueError):
            assert time.monotonic() < t_end, "the writer did not close the record"
            time.sleep(0.05)
    assert t.num_rows == 1234 and t.column("seq").to_pylist() == list(range(1, 1235))
    assert pacsv.read_csv(tmp_path / "a.csv").num_rows == 1234
