"""The as-applied record as an ISO 11783-10 TimeLog: ``TASKDATA.XML`` + ``TLG00001.XML`` + ``.BIN``.

:func:`write_timelog` turns ``applied.parquet`` (:mod:`orchardmap.spray.applied`) into a
``TASKDATA`` folder a farm management system imports as a completed task:

- ``TASKDATA.XML`` (v4.3, validated against the official schema): the sprayer as a device
  (``DVC``: a device element and one section element per nozzle, with its offsets from the main
  antenna, DDI 134/135/136), a task (status 4, completed) with its working time (``TIM``, type
  4 effective) and the reference to the time log (``TLG``);
- ``TLG00001.XML``, the binary's header: one ``TIM`` whose empty attributes say what each
  record holds, a ``PTN`` (position north, east, status) and the ``DLV``\\s;
- ``TLG00001.BIN``: one record per command, little-endian: ``u32`` milliseconds since midnight
  and ``u16`` days since 1980-01-01 (UTC), ``i32`` latitude and longitude × 10⁷ (degrees),
  ``u8`` position status, ``u8`` number of values, then per value ``u8`` its DLV index and
  ``i32`` the value.

The values (DDI, element, unit):

====== ========== ===============================================================
DDI    element    value
====== ========== ===============================================================
141    device     Actual Work State: 1 spraying, 0 off
161+k  device     Actual Condensed Work State (sections 16k+1 … 16k+16): 2 bits a
                  section, the first section in the lowest bits, 01 on, 00 off,
                  11 not installed
397    device     Actual Speed, mm/s
37     section    Actual Volume Per Time Application Rate, mm³/s (1 L/min =
                  16 666.7 mm³/s), one per nozzle in the sprayer file's order
====== ========== ===============================================================

Position status from the GGA fix quality: 4 RTK fixed → 4, 5 float → 5, 1 → 1, 2 → 2,
0 → 0; a command without a receiver solution (silent) gets status 15 (not available) and the
last known position (the binary has no empty position). The header and the task's ``TIM``
hold times in UTC.

:func:`read_timelog` reads such a folder back through the ``isoxml`` package (task, time log
reference and the header's ``TIM``/``PTN``/``DLV``) and decodes the binary by the header.
"""

from __future__ import annotations

import datetime as dt
import warnings
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from orchardmap.errors import InputError
from orchardmap.export import isoxml as ix

__all__ = ["write_timelog", "read_timelog", "header_for_schema", "DDI_WORK_STATE",
           "DDI_CONDENSED_WORK_STATE", "DDI_ACTUAL_SPEED", "DDI_ACTUAL_VOLUME_PER_TIME",
           "L_MIN_TO_MM3_S"]

DDI_WORK_STATE = 141
DDI_CONDENSED_WORK_STATE = 161
DDI_ACTUAL_SPEED = 397
DDI_ACTUAL_VOLUME_PER_TIME = 37
L_MIN_TO_MM3_S = 1e6 / 60.0
_EPOCH_1980 = dt.datetime(1980, 1, 1, tzinfo=dt.UTC)
_STATUS = {4: 4, 5: 5, 1: 1, 2: 2, 0: 0, 3: 3, 6: 6, 7: 7, 8: 8}


def _dlv_list(n_sections: int) -> list[tuple[int, str]]:
    """(DDI, element) per DLV index; sections are DET2 …"""
    out = [(DDI_WORK_STATE, "DET1")]
    out += [(DDI_CONDENSED_WORK_STATE + k, "DET1") for k in range((n_sections + 15) // 16)]
    out.append((DDI_ACTUAL_SPEED, "DET1"))
    out += [(DDI_ACTUAL_VOLUME_PER_TIME, f"DET{s + 2}") for s in range(n_sections)]
    return out


def _record_dtype(n_dlv: int) -> np.dtype:
    fields = [("ms", "<u4"), ("day", "<u2"), ("north", "<i4"), ("east", "<i4"),
              ("status", "u1"), ("n", "u1")]
    for i in range(n_dlv):
        fields += [(f"i{i}", "u1"), (f"v{i}", "<i4")]
    return np.dtype(fields)


def _condensed(on: np.ndarray, n_sections: int) -> np.ndarray:
    """(R, ceil(S/16)) int32 condensed work states from per-section on (R, S)."""
    blocks = (n_sections + 15) // 16
    out = np.zeros((on.shape[0], blocks), np.int64)
    for k in range(blocks):
        v = np.zeros(on.shape[0], np.int64)
        for j in range(16):
            s = 16 * k + j
            bits = np.where(on[:, s], 1, 0) if s < n_sections else np.full(on.shape[0], 3)
            v |= bits.astype(np.int64) << (2 * j)
        out[:, k] = v
    # int32 on the wire: the top section's "not installed" bits set the sign bit
    return out.astype(np.uint32).view(np.int32).astype(np.int64)


def write_timelog(applied_parquet, rx_meta: dict, outdir, *, designator: str = "spray"
                  ) -> Path:
    """Write the ``TASKDATA`` folder for ``applied_parquet`` under ``outdir``; returns it.

    ``rx_meta``: the prescription's metadata (``Prescription.meta``: ``sections``, ``sprayer``,
    ``latency_s``).
    """
    import pyarrow.parquet as pq

    try:
        t = pq.read_table(applied_parquet)
    except Exception as exc:  # pyarrow raises several types
        raise InputError(f"{applied_parquet}: not an as-applied record ({exc})") from exc
    cols = t.column_names
    flow_cols = [c for c in cols if c.startswith("flow_l_min_")]
    sections = list(rx_meta["sections"])
    if len(flow_cols) != len(sections):
        raise InputError(f"{applied_parquet}: {len(flow_cols)} flow columns, the prescription "
                         f"has {len(sections)} sections")
    n = t.num_rows
    if n == 0:
        raise InputError(f"{applied_parquet}: no commands to log")
    time_s = t.column("time_s").to_numpy()
    lat = t.column("lat_deg").to_numpy().astype(np.float64)
    lon = t.column("lon_deg").to_numpy().astype(np.float64)
    q = t.column("fix_quality").to_numpy().astype(np.int64)
    v = np.nan_to_num(t.column("speed_m_s").to_numpy().astype(np.float64))
    flows = np.column_stack([t.column(c).to_numpy().astype(np.float64) for c in flow_cols])
    if not np.all(np.isfinite(time_s)) or np.any(np.diff(time_s) < -1.0):
        raise InputError(f"{applied_parquet}: command times are not increasing")
    known = np.isfinite(lat) & np.isfinite(lon)
    status = np.array([_STATUS.get(int(x), 15) for x in q], np.uint8)
    status[~known] = 15
    # the last known position where none (none yet: the first known one)
    idx = np.where(known, np.arange(n), -1)
    np.maximum.accumulate(idx, out=idx)
    if known.any():
        first = int(np.argmax(known))
        idx[idx < 0] = first
        lat_w, lon_w = lat[idx], lon[idx]
    else:
        lat_w = lon_w = np.zeros(n)
    days = np.floor((time_s - _EPOCH_1980.timestamp()) / 86400.0)
    ms = np.rint((time_s - _EPOCH_1980.timestamp() - days * 86400.0) * 1000.0)
    wrap = ms >= 86_400_000
    days[wrap] += 1
    ms[wrap] -= 86_400_000
    dlvs = _dlv_list(len(sections))
    rec = np.zeros(n, _record_dtype(len(dlvs)))
    rec["ms"], rec["day"] = ms.astype(np.uint32), days.astype(np.uint16)
    rec["north"] = np.rint(lat_w * 1e7).astype(np.int32)
    rec["east"] = np.rint(lon_w * 1e7).astype(np.int32)
    rec["status"], rec["n"] = status, len(dlvs)
    on = flows > 0
    values = [on.any(axis=1).astype(np.int64)]
    cond = _condensed(on, len(sections))
    values += [cond[:, k] for k in range(cond.shape[1])]
    values.append(np.rint(v * 1000.0).astype(np.int64))
    values += [np.rint(flows[:, s] * L_MIN_TO_MM3_S).astype(np.int64)
               for s in range(len(sections))]
    for i, val in enumerate(values):
        rec[f"i{i}"] = i
        rec[f"v{i}"] = val
    # TASKDATA.XML: device, task with its time and the time log
    sp = rx_meta["sprayer"]
    lever = sp.get("lever_arm_m", [0.0, 0.0, 0.0])
    offsets = []
    for side in sp["sides"]:
        sign = -1.0 if side == "left" else 1.0
        for nz in sp["nozzles"]:
            # x forward and y right of the main antenna, z the nozzle's height above ground
            offsets.append([lever[1] * 1000.0, (lever[0] + sign * nz["lateral_m"]) * 1000.0,
                            nz["height_m"] * 1000.0])
    dvc, _ = ix.device("DVC1", str(sp.get("name", "sprayer")), np.rint(offsets),
                       section_names=sections,
                       latency_ms=int(round(float(rx_meta.get("latency_s", 0.0)) * 1000)))
    start = dt.datetime.fromtimestamp(float(time_s[0]), tz=dt.UTC)
    stop = dt.datetime.fromtimestamp(float(time_s[-1]), tz=dt.UTC)
    tim = ix.element("TIM", {"A": _xml_time(start), "B": _xml_time(stop), "D": 4})
    tsk = ix.element("TSK", {"A": "TSK1", "B": designator[:32], "G": 4},
                     [tim, ix.element("TLG", {"A": "TLG00001", "C": 1})])
    root = ix.taskdata_root(4)
    root.append(dvc)
    root.append(tsk)
    folder = ix.write_taskdata(root, outdir)
    header = ET.Element("TIM", {"A": "", "D": "4"})
    ET.SubElement(header, "PTN", {"A": "", "B": "", "D": ""})
    for ddi, det in dlvs:
        ET.SubElement(header, "DLV", {"A": f"{ddi:04X}", "B": "", "C": det})
    ET.indent(header, space=" ")
    (folder / "TLG00001.XML").write_bytes(b'<?xml version="1.0" encoding="UTF-8"?>\n'
                                           + ET.tostring(header, encoding="utf-8"))
    (folder / "TLG00001.BIN").write_bytes(rec.tobytes())
    return folder


def _xml_time(t: dt.datetime) -> str:
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


def read_timelog(taskdata_dir) -> dict:
    """Read a ``TASKDATA`` folder's first time log back (through the ``isoxml`` package).

    Returns
    -------
    dict
        ``task`` (the isoxml task), ``time_s`` (R,) UTC POSIX s, ``lat_deg``, ``lon_deg``,
        ``status`` (R,), ``dlv`` list of (DDI, element id) and ``values`` (R, V) int64 in the
        header's DLV order.

    Raises
    ------
    InputError
        No task with a time log, a header the binary does not match, records of differing
        lengths (this reader takes one layout for the whole log).
    """
    try:
        import isoxml.models.base.v4 as iso4
        from isoxml.util.isoxml_io import isoxml_from_path
    except ImportError as exc:
        from orchardmap.errors import MissingDependencyError

        raise MissingDependencyError("reading a TimeLog back needs the isoxml package: "
                                     "pip install isoxml") from exc
    from xsdata.formats.dataclass.parsers import XmlParser
    from xsdata.formats.dataclass.parsers.config import ParserConfig

    folder = Path(taskdata_dir)
    task_data, bins = isoxml_from_path(folder)
    tasks = [t for t in task_data.tasks if t.time_logs]
    if not tasks:
        raise InputError(f"{folder}: no task with a time log")
    name = tasks[0].time_logs[0].filename
    head_path = next((p for p in folder.iterdir() if p.name.upper() == f"{name}.XML"), None)
    if head_path is None or name not in bins:
        raise InputError(f"{folder}: time log {name} lacks its .XML header or .BIN")
    parser = XmlParser(ParserConfig(fail_on_unknown_properties=False,
                                    fail_on_unknown_attributes=False))
    with warnings.catch_warnings():
        # the header's empty attributes ("in the binary") are no valid values
        warnings.simplefilter("ignore")
        tim = parser.from_bytes(head_path.read_bytes(), iso4.Time)
    if tim.start not in ("", None) and not isinstance(tim.start, str):
        raise InputError(f"{head_path}: a fixed start time is not supported by this reader")
    ptn = tim.positions[0] if tim.positions else None
    fields = [("ms", "<u4"), ("day", "<u2")]
    pos_fields = (("north", "<i4"), ("east", "<i4"), ("up", "<i4"), ("status", "u1"),
                  ("pdop", "<u2"), ("hdop", "<u2"), ("number_of_satellites", "u1"),
                  ("gps_utc_time", "<u4"), ("gps_utc_date", "<u2"))
    if ptn is not None:
        fields += [(f, d) for f, d in pos_fields if getattr(ptn, f) == ""]
    dlv = [(int.from_bytes(d.process_data_ddi, "big"), d.device_element_id_ref)
           for d in tim.data_log_values]
    fields.append(("n", "u1"))
    for i in range(len(dlv)):
        fields += [(f"i{i}", "u1"), (f"v{i}", "<i4")]
    dtype = np.dtype(fields)
    raw = bins[name]
    if len(raw) % dtype.itemsize:
        raise InputError(f"{name}.BIN: {len(raw)} bytes is no whole number of "
                         f"{dtype.itemsize}-byte records")
    rec = np.frombuffer(raw, dtype)
    if rec.size and (np.any(rec["n"] != len(dlv)) or any(
            np.any(rec[f"i{i}"] != i) for i in range(len(dlv)))):
        raise InputError(f"{name}.BIN: records with some of the values only are not "
                         "supported by this reader")
    time_s = (_EPOCH_1980.timestamp() + rec["day"].astype(np.float64) * 86400.0
              + rec["ms"].astype(np.float64) / 1000.0)
    out = {"task": tasks[0], "time_s": time_s, "dlv": dlv,
           "values": (np.column_stack([rec[f"v{i}"].astype(np.int64) for i in range(len(dlv))])
                      if dlv else np.zeros((rec.size, 0), np.int64))}
    if "north" in dtype.names:
        out["lat_deg"] = rec["north"].astype(np.float64) * 1e-7
        out["lon_deg"] = rec["east"].astype(np.float64) * 1e-7
    if "status" in dtype.names:
        out["status"] = rec["status"].copy()
    return out


def header_for_schema(header_xml: bytes) -> bytes:
    """The header with its empty attributes given placeholder values of their type, so the
    structure can be checked against the TaskFile schema (an empty attribute is how the
    standard marks a value as in the binary, and no schema type takes it)."""
    root = ET.fromstring(header_xml)
    fill = {("TIM", "A"): "2000-01-01T00:00:00", ("PTN", "A"): "0", ("PTN", "B"): "0",
            ("PTN", "C"): "0", ("PTN", "D"): "0", ("DLV", "B"): "0"}
    for el in root.iter():
        for k, val in list(el.attrib.items()):
            if val == "":
                el.set(k, fill.get((el.tag, k), "0"))
    return ET.tostring(root, encoding="utf-8")

