"""Decoded points to and from files: Parquet, CSV and LAS/LAZ, written frame by frame.

Every format keeps every :data:`~orchardmap.points.POINT_DTYPE` column:

* **Parquet** — one column per field with the same dtype; row groups of about a million points.
* **CSV** — a header line of the field names, one point per line.
* **LAS/LAZ** — LAS 1.4, point format 6 (LAZ compressed through lazrs when the name ends in
  ``.laz``). ``x, y, z`` are the LiDAR-frame metres at 0.1 mm resolution (the file holds no CRS:
  these are sensor coordinates), ``intensity`` the sensor's 0–255 value, ``return_number`` the
  return (1/2), ``gps_time`` the adjusted standard GPS time (GPS seconds − 1e9) of ``time_s``;
  ``range_m, ring, azimuth_deg, time_s, frame, packet, slot`` are extra dimensions of their own
  dtype, so :func:`read_points` gives back the exact array (x, y, z within 0.05 mm).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError
from orchardmap.points import POINT_DTYPE

FORMATS = {".parquet": "parquet", ".pq": "parquet", ".csv": "csv", ".las": "las", ".laz": "laz"}
LAS_SCALE_M = 0.0001
LAS_EXTRA = ("range_m", "ring", "azimuth_deg", "time_s", "frame", "packet", "slot")
_ROW_GROUP = 1 << 20

# GPS − UTC in seconds from each date on (IERS Bulletin C); GPS time began 1980-01-06.
_LEAP_UTC_S = np.array(
    [915148800, 1136073600, 1230768000, 1341100800, 1435708800, 1483228800], np.float64
)
_LEAP_GPS_MINUS_UTC = np.array([13, 14, 15, 16, 17, 18], np.float64)
GPS_EPOCH_UTC_S = 315964800.0


def utc2gps_adjusted(time_s: np.ndarray) -> np.ndarray:
    """UTC POSIX seconds to LAS adjusted standard GPS time (GPS seconds since 1980-01-06 − 1e9).

    >>> float(utc2gps_adjusted(np.array([1700000000.0]))[0])
    384035218.0
    """
    t = np.asarray(time_s, np.float64)
    idx = np.searchsorted(_LEAP_UTC_S, t, side="right") - 1
    leap = np.where(idx >= 0, _LEAP_GPS_MINUS_UTC[np.clip(idx, 0, None)], 13.0)
    return t - GPS_EPOCH_UTC_S + leap - 1e9


def point_format(path: str | os.PathLike[str]) -> str:
    """``parquet``, ``csv``, ``las`` or ``laz`` from the file name.

    Raises
    ------
    InputError
        Any other suffix.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise InputError(f"{path}: point files must end in .parquet, .csv, .las or .laz")
    return FORMATS[suffix]


class PointWriter:
    """Append POINT_DTYPE arrays to one file; memory stays bounded by one row group.

    Parameters
    ----------
    path : path
        Output; the format follows the suffix (see :func:`point_format`).

    Examples
    --------
    >>> import tempfile, os
    >>> from orchardmap.points import empty_points
    >>> d = tempfile.mkdtemp()
    >>> with PointWriter(os.path.join(d, "p.csv")) as w:
    ...     w.write(empty_points(2))
    >>> len(read_points(os.path.join(d, "p.csv")))
    2
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.format = point_format(path)
        self.points_written = 0
        self._pending: list[np.ndarray] = []
        self._pending_n = 0
        self._writer = None
        if self.format == "las" or self.format == "laz":
            import laspy

            header = laspy.LasHeader(point_format=6, version="1.4")
            header.scales = np.array([LAS_SCALE_M] * 3)
            header.offsets = np.zeros(3)
            header.add_extra_dims(
                [
                    laspy.ExtraBytesParams(name=n, type=POINT_DTYPE[n].newbyteorder("="))
                    for n in LAS_EXTRA
                ]
            )
            header.generating_software = "orchardmap decode"
            self._header = header
            self._writer = laspy.open(
                self.path, mode="w", header=header, do_compress=self.format == "laz"
            )

    def write(self, points: np.ndarray) -> None:
        """Append one array of POINT_DTYPE points (e.g. one frame)."""
        if points.dtype != POINT_DTYPE:
            raise InputError(f"points must have POINT_DTYPE, not {points.dtype}")
        if len(points) == 0:
            return
        self._pending.append(points)
        self._pending_n += len(points)
        if self._pending_n >= _ROW_GROUP:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        pts = np.concatenate(self._pending)
        self._pending, self._pending_n = [], 0
        if self.format == "parquet":
            import pyarrow.parquet as pq

            table = _table(pts)
            if self._writer is None:
                self._writer = pq.ParquetWriter(self.path, table.schema, compression="zstd")
            self._writer.write_table(table)
        elif self.format == "csv":
            import pyarrow.csv as pc

            table = _table(pts)
            if self._writer is None:
                self._writer = pc.CSVWriter(self.path, table.schema)
            self._writer.write_table(table)
        else:
            self._writer.write_points(_las_points(pts, self._header))
        self.points_written += len(pts)

    def close(self) -> None:
        """Write what is pending and close the file (an empty file with the header if no points)."""
        self._flush()
        if self._writer is None:
            table = _table(np.zeros(0, POINT_DTYPE))
            if self.format == "parquet":
                import pyarrow.parquet as pq

                pq.write_table(table, self.path)
            else:
                import pyarrow.csv as pc

                pc.write_csv(table, self.path)
            return
        self._writer.close()
        self._writer = None

    def __enter__(self) -> PointWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_points(frames: Iterable[np.ndarray], path: str | os.PathLike[str]) -> int:
    """Write an iterable of POINT_DTYPE arrays to ``path``; returns the number of points."""
    w = PointWriter(path)
    try:
        for f in frames:
            w.write(f)
    finally:
        w.close()
    return w.points_written


def _table(pts: np.ndarray):
    import pyarrow as pa

    return pa.table({name: pa.array(np.ascontiguousarray(pts[name])) for name in POINT_DTYPE.names})


def _las_points(pts: np.ndarray, header):
    import laspy

    rec = laspy.ScaleAwarePointRecord.zeros(len(pts), header=header)
    rec.x = pts["x"].astype(np.float64)
    rec.y = pts["y"].astype(np.float64)
    rec.z = pts["z"].astype(np.float64)
    rec.intensity = pts["intensity"].astype(np.uint16)
    ret = np.clip(pts["return"], 1, 15).astype(np.uint8)
    rec.return_number = ret
    rec.number_of_returns = ret
    rec.gps_time = utc2gps_adjusted(pts["time_s"])
    for n in LAS_EXTRA:
        rec[n] = pts[n]
    return rec


def read_points(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a file written by :class:`PointWriter` back into one POINT_DTYPE array.

    Raises
    ------
    InputError
        The file is missing, of another suffix, or lacks a POINT_DTYPE column.
    """
    fmt = point_format(path)
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        if fmt == "parquet":
            import pyarrow.parquet as pq

            cols = pq.read_table(p)
            return _from_columns({n: cols.column(n).to_numpy() for n in cols.column_names})
        if fmt == "csv":
            import pyarrow.csv as pc

            t = pc.read_csv(p)
            return _from_columns({n: t.column(n).to_numpy() for n in t.column_names})
        import laspy

        las = laspy.read(p)
        cols = {n: np.asarray(las[n]) for n in LAS_EXTRA}
        cols.update(
            x=np.asarray(las.x),
            y=np.asarray(las.y),
            z=np.asarray(las.z),
            intensity=np.asarray(las.intensity),
            **{"return": np.asarray(las.return_number)},
        )
        return _from_columns(cols)
    except InputError:
        raise
    except Exception as exc:  # pyarrow / laspy raise their own types on damaged files
        raise InputError(f"{p}: cannot read points ({exc})") from exc


def _from_columns(cols: dict) -> np.ndarray:
    missing = [n for n in POINT_DTYPE.names if n not in cols]
    if missing:
        raise InputError(f"point file lacks columns {missing}")
    n = len(cols["x"])
    out = np.zeros(n, POINT_DTYPE)
    for name in POINT_DTYPE.names:
        out[name] = cols[name]
    return out


def point_file_info(path: str | os.PathLike[str]) -> dict:
    """Summary of a point file for ``orchardmap info``: points, columns, bounds, frames, time.

    Works for the files :class:`PointWriter` writes and for other LAS/LAZ files (such as the
    georeferenced cloud of ``orchardmap build``), reading headers and column statistics only
    where the format allows.

    Raises
    ------
    InputError
        Unknown suffix, missing or unreadable file.
    """
    fmt = point_format(path)
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        if fmt in ("las", "laz"):
            return _las_info(p, fmt)
        if fmt == "parquet":
            import pyarrow.parquet as pq

            table = pq.read_table(p)
        else:
            import pyarrow.csv as pc

            table = pc.read_csv(p)
    except InputError:
        raise
    except Exception as exc:  # pyarrow / laspy raise their own types on damaged files
        raise InputError(f"{p}: cannot read points ({exc})") from exc
    return _columns_info(p, fmt, table)


def _range(values: np.ndarray) -> list | None:
    if values.size == 0:
        return None
    lo, hi = values.min(), values.max()
    return [lo.item(), hi.item()]


def _columns_info(p: Path, fmt: str, table) -> dict:
    cols = {n: table.column(n).to_numpy() for n in table.column_names if n in POINT_DTYPE.names}
    out: dict = {
        "path": str(p),
        "format": fmt,
        "points": table.num_rows,
        "columns": list(table.column_names),
        "point_dtype_columns": all(n in table.column_names for n in POINT_DTYPE.names),
    }
    for name, key in (
        ("x", "x_m"),
        ("y", "y_m"),
        ("z", "z_m"),
        ("range_m", "range_m"),
        ("frame", "frames"),
        ("time_s", "time_s"),
        ("ring", "rings"),
    ):
        if name in cols:
            out[key] = _range(np.asarray(cols[name]))
    if "frame" in cols and len(cols["frame"]):
        out["frame_count"] = int(np.unique(cols["frame"]).size)
    if "return" in cols and len(cols["return"]):
        r, c = np.unique(cols["return"], return_counts=True)
        out["points_by_return"] = {str(int(a)): int(b) for a, b in zip(r, c, strict=True)}
    return out


def _las_info(p: Path, fmt: str) -> dict:
    import laspy

    with laspy.open(p) as f:
        h = f.header
        try:
            crs = h.parse_crs()
        except Exception:  # a damaged or unknown CRS record is reported as absent
            crs = None
        extra = list(h.point_format.extra_dimension_names)
        return {
            "path": str(p),
            "format": fmt,
            "points": int(h.point_count),
            "las_version": f"{h.version.major}.{h.version.minor}",
            "point_format": int(h.point_format.id),
            "crs": None if crs is None else crs.to_string(),
            "mins": [float(v) for v in h.mins],
            "maxs": [float(v) for v in h.maxs],
            "scales": [float(v) for v in h.scales],
            "extra_dimensions": extra,
            "generating_software": h.generating_software,
        }
