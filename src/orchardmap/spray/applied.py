"""The as-applied record: every valve command with the position it was for, and a summary.

:class:`AppliedLog` takes one :class:`~orchardmap.spray.controller.Command` a cycle and streams
them to ``applied.parquet`` (row groups of ``chunk`` commands, flat memory) and ``applied.csv``
from a writer thread (a flush never delays a control cycle);
:meth:`AppliedLog.close` adds ``applied.gpkg`` (layer ``applied``: one WGS-84 point per command
with a known position, the same columns) and returns the summary, also written as
``applied.summary.json``.

Columns: ``time_s`` (UTC POSIX s the command was sent), ``seq``, ``lat_deg``/``lon_deg`` (the
antenna where the command takes effect), ``heading_deg``, ``speed_m_s``, ``fix_quality``,
``lead_s`` (fix age + latency), ``on``, ``reason`` (why off, ``""`` when spraying),
``cycle_ms`` (the loop's own time for the cycle), then one ``flow_l_min_<section>`` per nozzle
in the sprayer file's order (``left_1`` … lowest first).

The summary: commands, time spraying and off per reason (each command is held one period),
delivered volume (L, the sum of flow × period), loop latency percentiles and missed cycles.
"""

from __future__ import annotations

import json
import queue
import threading
from pathlib import Path

import numpy as np

from orchardmap.spray.controller import REASONS, Command

__all__ = ["AppliedLog", "section_columns"]


def section_columns(sections) -> list[str]:
    """``flow_l_min_left_1`` … for the prescription's section names."""
    return ["flow_l_min_" + str(s).replace(" ", "_") for s in sections]


class AppliedLog:
    """Stream commands to Parquet and CSV; GeoPackage and summary on :meth:`close`.

    Parameters
    ----------
    path : path
        The Parquet file (``applied.parquet``); CSV, GeoPackage and summary go beside it with
        the same stem.
    sections : list of str
        Section names in the sprayer file's order.
    period_s : float
        How long each command is held (1 / rate).
    chunk : int
        Commands per Parquet row group.
    """

    def __init__(self, path, sections, period_s: float, *, chunk: int = 500) -> None:
        import pyarrow as pa
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.path.with_suffix(".csv")
        self.gpkg_path = self.path.with_suffix(".gpkg")
        self.summary_path = self.path.with_name(self.path.stem + ".summary.json")
        self.flow_cols = section_columns(sections)
        self.period_s = float(period_s)
        self.chunk = int(chunk)
        self._rows: list[tuple] = []
        fields = [pa.field("time_s", pa.float64()), pa.field("seq", pa.uint32()),
                  pa.field("lat_deg", pa.float64()), pa.field("lon_deg", pa.float64()),
                  pa.field("heading_deg", pa.float32()), pa.field("speed_m_s", pa.float32()),
                  pa.field("fix_quality", pa.int8()), pa.field("lead_s", pa.float32()),
                  pa.field("on", pa.bool_()), pa.field("reason", pa.string()),
                  pa.field("cycle_ms", pa.float32())]
        fields += [pa.field(c, pa.float32()) for c in self.flow_cols]
        self.schema = pa.schema(fields)
        self._pq = pq.ParquetWriter(self.path, self.schema)
        self._csv = pacsv.CSVWriter(self.csv_path, self.schema)
        # the files are written by a thread, so a flush never delays a control cycle
        self._queue: queue.Queue = queue.Queue()
        self._error: BaseException | None = None
        self._writer = threading.Thread(target=self._write_loop, name="applied-writer",
                                        daemon=True)
        self._writer.start()
        self.n = 0
        self.volume_l = 0.0
        self.on_cycles = 0
        self.off_cycles = {r: 0 for r in REASONS}
        self.cycle_ms: list[float] = []
        self.missed = 0
        self.closed = False

    def add(self, cmd: Command, cycle_ms: float) -> None:
        """Append one command and the loop's time for its cycle (ms)."""
        flows = np.asarray(cmd.flow_l_min, np.float64)
        self._rows.append((cmd.time_s, cmd.seq, cmd.lat_deg, cmd.lon_deg, cmd.heading_deg,
                           cmd.speed_m_s, cmd.fix_quality, cmd.lead_s, cmd.on, cmd.reason,
                           cycle_ms, *flows.tolist()))
        self.n += 1
        self.volume_l += float(flows.sum()) * self.period_s / 60.0
        if cmd.on:
            self.on_cycles += 1
        else:
            self.off_cycles[cmd.reason or "plan"] += 1
        self.cycle_ms.append(cycle_ms)
        if len(self._rows) >= self.chunk:
            self._flush()

    def _flush(self) -> None:
        if self._rows:
            self._queue.put(self._rows)
            self._rows = []

    def _write_loop(self) -> None:
        import pyarrow as pa

        _below_real_time()
        while True:
            rows = self._queue.get()
            if rows is None:
                return
            try:
                cols = list(zip(*rows, strict=True))
                arrays = [pa.array(c, type=f.type) for c, f in zip(cols, self.schema,
                                                                  strict=True)]
                table = pa.Table.from_arrays(arrays, schema=self.schema)
                self._pq.write_table(table)
                self._csv.write_table(table)
            except BaseException as exc:  # noqa: BLE001 - re-raised by close()
                self._error = exc

    def summary(self) -> dict:
        """Counts, times, volume and loop latency so far."""
        ms = np.asarray(self.cycle_ms, np.float64)
        p = self.period_s
        return {
            "commands": self.n, "period_s": p, "volume_l": round(self.volume_l, 4),
            "time_on_s": round(self.on_cycles * p, 3),
            "time_off_s": {r: round(c * p, 3) for r, c in self.off_cycles.items() if c},
            "cycle_ms": ({"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                          "max": float(ms.max())} if ms.size else {}),
            "missed_cycles": self.missed,
        }

    def close(self, extra: dict | None = None) -> dict:
        """Flush, write the GeoPackage and the summary (``extra`` merged in); returns it."""
        if self.closed:
            return self.summary()
        self._flush()
        self._queue.put(None)
        self._writer.join()
        self._pq.close()
        self._csv.close()
        self.closed = True
        if self._error is not None:
            raise OSError(f"as-applied record {self.path}: {self._error}") from self._error
        self._write_gpkg()
        out = self.summary()
        out.update(extra or {})
        self.summary_path.write_text(json.dumps(out, indent=2))
        return out

    def _write_gpkg(self) -> None:
        import pyarrow.parquet as pq
        import shapely
        from pyogrio.raw import write

        first = True
        for batch in pq.ParquetFile(self.path).iter_batches(batch_size=50_000):
            cols = {n: batch.column(n).to_numpy(zero_copy_only=False) for n in batch.schema.names}
            ok = np.isfinite(cols["lat_deg"]) & np.isfinite(cols["lon_deg"])
            if not ok.any():
                continue
            pts = shapely.points(cols["lon_deg"][ok], cols["lat_deg"][ok])
            names = [n for n in cols if n not in ("lat_deg", "lon_deg")]
            arrays = [_gis(cols[n][ok]) for n in names]
            write(self.gpkg_path, shapely.to_wkb(pts), arrays, names, layer="applied",
                  driver="GPKG", geometry_type="Point", crs="EPSG:4326",
                  append=not first)
            first = False


def _below_real_time() -> None:
    """Under a real-time policy (``chrt -f``), put the calling (writer) thread one priority
    below the loop: at the loop's own priority it would run to completion ahead of a woken
    control cycle on the same core, and at normal scheduling it could hold the interpreter
    lock while the other processes on that core keep it from running (the loop then waits
    for it: 172 missed 50 Hz cycles in 10 minutes)."""
    import os

    if not hasattr(os, "sched_getscheduler"):
        return
    try:
        policy = os.sched_getscheduler(0)
        if policy in (os.SCHED_FIFO, os.SCHED_RR):
            prio = os.sched_getparam(0).sched_priority
            lowest = os.sched_get_priority_min(policy)
            os.sched_setscheduler(0, policy, os.sched_param(max(lowest, prio - 1)))
    except OSError:
        pass


def _gis(a: np.ndarray) -> np.ndarray:
    if a.dtype == np.bool_:
        return a.astype(np.int8)
    if a.dtype == np.uint32:
        return a.astype(np.int64)
    return a
