"""The as-applied record: every valve command with the position it was for, and a summary.

:class:`AppliedLog` takes one :class:`~orchardmap.spray.controller.Command` a cycle and passes
it, packed into a fixed-size binary record, through a pipe to a writer process of its own that
streams ``applied.parquet`` (row groups of ``chunk`` commands, flat memory) and ``applied.csv``;
:meth:`AppliedLog.close` adds ``applied.gpkg`` (layer ``applied``: one WGS-84 point per command
with a known position, the same columns) and returns the summary, also written as
``applied.summary.json``.

Why a process: a writer *thread* shares the interpreter lock with the control loop, and
pyarrow's conversion of a chunk holds it in one C call for milliseconds (the loop, woken on
its deadline, waited for it: 5.8 ms late with the writer 24 ms on the CPU, in a traced run).
In its own process the writer only shares the CPUs, which the kernel takes from it the moment
the loop wakes. The loop's part is a ``struct.pack`` and a non-blocking ``os.write`` (what the
pipe cannot take at once is kept in order and sent on the next cycles, never blocking the
loop). No command handed over is lost when the spray process dies: the writer reads the pipe
to its end, writes every row and closes the files properly (it ignores SIGINT and SIGTERM, which
a terminal or a service manager sends to the whole group, and stops at the end of the pipe).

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
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np

from orchardmap.spray.controller import REASONS, Command

__all__ = ["AppliedLog", "section_columns", "record_dtype"]

_REASON_CODES = ("", *REASONS)
_CODE = {r: i for i, r in enumerate(_REASON_CODES)}
_HEAD = "<dIddffbf?Bf"
_HEAD_NAMES = ("time_s", "seq", "lat_deg", "lon_deg", "heading_deg", "speed_m_s",
               "fix_quality", "lead_s", "on", "reason", "cycle_ms")
_PIPE_BYTES = 1 << 20  # F_SETPIPE_SZ: 1 MB, ~6 000 commands of 16 nozzles
_F_SETPIPE_SZ = 1031


def section_columns(sections) -> list[str]:
    """``flow_l_min_left_1`` … for the prescription's section names."""
    return ["flow_l_min_" + str(s).replace(" ", "_") for s in sections]


def record_dtype(n_sections: int) -> np.dtype:
    """The packed little-endian record of one command on the pipe (``struct`` ``<dIddffbf?Bf``
    then ``n_sections`` float32 flows; ``reason`` as its index in ``("", *REASONS)``)."""
    f = [("time_s", "<f8"), ("seq", "<u4"), ("lat_deg", "<f8"), ("lon_deg", "<f8"),
         ("heading_deg", "<f4"), ("speed_m_s", "<f4"), ("fix_quality", "i1"), ("lead_s", "<f4"),
         ("on", "?"), ("reason", "u1"), ("cycle_ms", "<f4")]
    return np.dtype(f + [(f"q{i}", "<f4") for i in range(n_sections)])


class AppliedLog:
    """Hand commands to the writer process (Parquet and CSV); GeoPackage and summary on
    :meth:`close`.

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
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.path.with_suffix(".csv")
        self.gpkg_path = self.path.with_suffix(".gpkg")
        self.summary_path = self.path.with_name(self.path.stem + ".summary.json")
        self.flow_cols = section_columns(sections)
        self.period_s = float(period_s)
        self.chunk = int(chunk)
        for p in (self.path, self.csv_path):  # an unwritable place fails here, not later
            with open(p, "wb"):
                pass
        self._pack = struct.Struct(_HEAD + "f" * len(self.flow_cols)).pack
        self._proc = _start_writer(self.path, self.flow_cols, self.chunk)
        self._fd = self._proc.stdin.fileno()
        os.set_blocking(self._fd, False)
        try:
            import fcntl

            fcntl.fcntl(self._fd, _F_SETPIPE_SZ, _PIPE_BYTES)
        except (ImportError, OSError):
            pass
        self._pending = bytearray()  # what the pipe could not take yet, in order
        self._error: BaseException | None = None
        self.n = 0
        self.volume_l = 0.0
        self.on_cycles = 0
        self.off_cycles = {r: 0 for r in REASONS}
        self.cycle_ms: list[float] = []
        self.missed = 0
        self.closed = False

    def add(self, cmd: Command, cycle_ms: float) -> None:
        """Append one command and the loop's time for its cycle (ms); never blocks."""
        flows = cmd.flow_l_min.tolist() if isinstance(cmd.flow_l_min, np.ndarray) else [
            float(q) for q in cmd.flow_l_min]
        self._pending += self._pack(cmd.time_s, cmd.seq & 0xFFFFFFFF, cmd.lat_deg, cmd.lon_deg,
                                    cmd.heading_deg, cmd.speed_m_s,
                                    max(-128, min(127, int(cmd.fix_quality))), cmd.lead_s,
                                    bool(cmd.on), _CODE.get(cmd.reason, 0), cycle_ms, *flows)
        self._send()
        self.n += 1
        self.volume_l += sum(flows) * self.period_s / 60.0
        if cmd.on:
            self.on_cycles += 1
        else:
            self.off_cycles[cmd.reason or "plan"] += 1
        self.cycle_ms.append(cycle_ms)

    def _send(self) -> None:
        if not self._pending or self._error is not None:
            return
        try:
            n = os.write(self._fd, self._pending)
        except BlockingIOError:
            return
        except OSError as exc:  # the writer is gone: reported by close()
            self._error = exc
            return
        del self._pending[:n]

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
        """Hand over the rest, wait for the writer, write the GeoPackage and the summary
        (``extra`` merged in); returns it."""
        if self.closed:
            return self.summary()
        self.closed = True
        if self._error is None and self._pending:
            os.set_blocking(self._fd, True)
            try:
                self._proc.stdin.write(self._pending)
                self._pending.clear()
            except OSError as exc:
                self._error = exc
        try:
            self._proc.stdin.close()
        except OSError as exc:
            self._error = self._error or exc
        err = self._proc.stderr.read().decode(errors="replace").strip()
        self._proc.stderr.close()
        if self._proc.wait() != 0 or self._error is not None:
            why = err.splitlines()[-1] if err else str(self._error or "writer failed")
            raise OSError(f"as-applied record {self.path}: {why}")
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


def _start_writer(path: Path, flow_cols: list[str], chunk: int) -> subprocess.Popen:
    """The writer process (:func:`writer_main`), reading records on its stdin. It imports this
    package from where this process did."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH")
                                                  else []))
    args = json.dumps({"path": str(path), "flow_cols": flow_cols, "chunk": chunk,
                       "loop_cores": sorted(_cores())})
    code = "from orchardmap.spray.applied import writer_main; writer_main()"
    return subprocess.Popen([sys.executable, "-c", code, args], stdin=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                            bufsize=0)


def _cores() -> set[int]:
    try:
        return os.sched_getaffinity(0)
    except (AttributeError, OSError):
        return set()


def writer_main() -> None:
    """The writer process: records from stdin to Parquet and CSV until the pipe ends."""
    import signal

    # the end of the pipe is the only stop: Ctrl-C or a service manager's SIGTERM to the
    # group must not cut the record short
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    cfg = json.loads(sys.argv[1])
    _off_the_loop(set(cfg["loop_cores"]))
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    flow_cols, chunk = cfg["flow_cols"], int(cfg["chunk"])
    dt = record_dtype(len(flow_cols))
    fields = [pa.field("time_s", pa.float64()), pa.field("seq", pa.uint32()),
              pa.field("lat_deg", pa.float64()), pa.field("lon_deg", pa.float64()),
              pa.field("heading_deg", pa.float32()), pa.field("speed_m_s", pa.float32()),
              pa.field("fix_quality", pa.int8()), pa.field("lead_s", pa.float32()),
              pa.field("on", pa.bool_()), pa.field("reason", pa.string()),
              pa.field("cycle_ms", pa.float32())]
    fields += [pa.field(c, pa.float32()) for c in flow_cols]
    schema = pa.schema(fields)
    reasons = np.array(_REASON_CODES, dtype=object)
    path = Path(cfg["path"])
    pw = pq.ParquetWriter(path, schema)
    cw = pacsv.CSVWriter(path.with_suffix(".csv"), schema)
    fd = sys.stdin.fileno()
    buf = bytearray()
    size = dt.itemsize

    def write(recs: np.ndarray) -> None:
        cols = [recs[n] for n in _HEAD_NAMES[:9]]
        cols += [reasons[np.minimum(recs["reason"], len(reasons) - 1)], recs["cycle_ms"]]
        cols += [recs[f"q{i}"] for i in range(len(flow_cols))]
        table = pa.Table.from_arrays([pa.array(c, type=f.type) for c, f in
                                      zip(cols, schema, strict=True)], schema=schema)
        pw.write_table(table)
        cw.write_table(table)

    try:
        while True:
            data = os.read(fd, 1 << 16)
            if data:
                buf += data
            n = len(buf) // size
            take = n if not data else n // chunk * chunk  # at the end: the rest
            if take:
                recs = np.frombuffer(bytes(buf[:take * size]), dt)
                del buf[:take * size]
                for a in range(0, take, chunk):
                    write(recs[a:a + chunk])
            if not data:
                break
    finally:  # the CSV first: a complete Parquet file means a complete record
        cw.close()
        pw.close()


def _off_the_loop(loop_cores: set[int]) -> None:
    """The writer at normal scheduling (it inherits a real-time loop's policy) and, when the
    loop is pinned to one core of several, on the other cores."""
    try:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        n = os.cpu_count() or 1
        if len(loop_cores) == 1 and n > 1:
            os.sched_setaffinity(0, set(range(n)) - loop_cores)
    except (AttributeError, OSError):
        pass


def _gis(a: np.ndarray) -> np.ndarray:
    if a.dtype == np.bool_:
        return a.astype(np.int8)
    if a.dtype == np.uint32:
        return a.astype(np.int64)
    return a
