"""One recorded drive as a :class:`Scan`: LiDAR frames, the GNSS track and a summary of both.

:func:`open_scan` takes any input a user brings — the project's one-pcap recording, a LiDAR-only
pcap/pcapng (Wireshark, RSView) with a separate NMEA log beside it, a ROS 2 bag of RoboSense or
Velodyne packets with or without NMEA topics, or an NMEA log alone — and gives

* :meth:`Scan.iter_frames` — the sensor decoder run over the LiDAR datagrams (frames of
  :data:`~orchardmap.points.POINT_DTYPE`, streamed);
* :meth:`Scan.read_track` — the :class:`~orchardmap.io.nmea.GnssTrack` from the capture's NMEA
  datagrams (port 10110 or any NMEA-looking datagram), the bag's ``nmea_msgs`` topic, or the
  separate log;
* :meth:`Scan.summary` — everything ``orchardmap info`` shows, from one pass over the input.

Only one LiDAR stream is decoded: the first data packet's kind and source (address and port)
choose it, and data packets of any other LiDAR are counted as stray (``other_lidar``).
"""

from __future__ import annotations

import calendar
import logging
import os
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from orchardmap.errors import (
    InputError,
    MissingDependencyError,
    OrchardmapError,
    UnknownFormatError,
)
from orchardmap.io.packets import (
    LIDAR_DATA_KINDS,
    Datagram,
    DatagramRun,
    ReadStats,
    classify_payload,
    detect_container,
    iter_classified,
    iter_classified_runs,
)
from orchardmap.sensors import KIND_TO_SENSOR, SENSORS

log = logging.getLogger(__name__)

SENSOR_TO_KIND = {v: k for k, v in KIND_TO_SENSOR.items()}
#: decoders that take ``columns=`` (frames as ColumnFrame of those fields)
COLUMN_SENSORS = frozenset({"rs16", "helios16p"})
ROBOSENSE = ("rs16", "helios16p")
# A pause in the LiDAR stream longer than this (a whole revolution at 10 Hz) counts as a gap.
LIDAR_GAP_S = 0.1
_CLOCK_SAMPLES = 4096
_DATA_LENGTHS = (1248, 1206)
_NMEA_SNIFF = 1 << 16


def detect_input(path: str | os.PathLike[str]) -> str:
    """What ``path`` is: ``pcap``, ``pcapng``, ``rosbag2``, ``nmea`` (a text log), ``voxelmap``
    (Parquet with orchardmap map metadata) or ``points`` (a point file: Parquet, LAS/LAZ, or a
    CSV whose header names x, y, z).

    Raises
    ------
    UnknownFormatError
        None of these.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".parquet" and p.is_file():
        return "voxelmap" if _has_map_metadata(p) else "points"
    if suffix in (".las", ".laz") and p.is_file():
        return "points"
    if suffix == ".csv" and p.is_file() and _csv_has_xyz(p):
        return "points"
    try:
        return detect_container(p)
    except UnknownFormatError as exc:
        if not p.is_file() or "ROS 1 bag" in str(exc):
            raise
    if _looks_like_nmea(p):
        return "nmea"
    raise UnknownFormatError(f"{p}: not a pcap, pcapng, ROS 2 bag or NMEA log")


def _has_map_metadata(p: Path) -> bool:
    import pyarrow.parquet as pq

    try:
        return b"orchardmap" in (pq.read_schema(p).metadata or {})
    except Exception:  # not readable as Parquet: let the map reader report it
        return True


def _csv_has_xyz(p: Path) -> bool:
    try:
        with open(p, "rb") as f:
            head = f.readline(4096).decode("ascii", "replace")
    except OSError:
        return False
    names = {c.strip().strip('"') for c in head.split(",")}
    return {"x", "y", "z"} <= names


def _looks_like_nmea(p: Path) -> bool:
    """Mostly printable text with sentence starts (after an optional host time or tag block)."""
    try:
        if p.suffix.lower() == ".gz":
            import gzip

            with gzip.open(p, "rb") as f:
                head = f.read(_NMEA_SNIFF)
        else:
            with open(p, "rb") as f:
                head = f.read(_NMEA_SNIFF)
    except (OSError, EOFError, ValueError, zlib.error):  # gzip: BadGzipFile, EOFError, zlib
        return False
    if not head:
        return False
    sample = head[:4096]
    text = sum(1 for b in sample if 32 <= b < 127 or b in (9, 10, 13))
    if text < 0.95 * len(sample):
        return False
    starts = (b",$", b" $", b"\t$", b"\\$", b",!", b" !")
    return any(
        line.lstrip()[:1] in (b"$", b"!") or any(s in line for s in starts)
        for line in head.splitlines()[:400]
    )


def open_scan(
    path: str | os.PathLike[str],
    *,
    nmea_path: str | os.PathLike[str] | None = None,
    sensor: str = "auto",
    **decoder_options: Any,
) -> Scan:
    """Open a recording for decoding.

    Parameters
    ----------
    path : path
        pcap, pcapng, ROS 2 bag (folder, ``.db3``, ``.mcap``) or an NMEA log.
    nmea_path : path, optional
        A separate NMEA log for the GNSS track (replaces NMEA found in ``path``).
    sensor : {"auto", "rs16", "helios16p", "vlp16"}
        LiDAR model; ``auto`` takes the first LiDAR data packet's kind.
    **decoder_options
        Passed to :func:`orchardmap.sensors.make_decoder` (``time_source``, ``min_range_m`` …).

    Raises
    ------
    InputError, UnknownFormatError
        Unknown sensor name, missing file, or an input of no known kind.

    Examples
    --------
    >>> scan = open_scan("drive.pcap")                                   # doctest: +SKIP
    >>> for frame in scan.iter_frames(): ...                             # doctest: +SKIP
    >>> track = scan.read_track()                                        # doctest: +SKIP
    """
    if sensor not in ("auto", *SENSORS):
        raise InputError(f"sensor must be one of auto, {', '.join(SENSORS)}; got {sensor!r}")
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    kind = detect_input(p)
    if kind in ("voxelmap", "points"):
        raise InputError(
            f"{p}: a {'voxel map' if kind == 'voxelmap' else 'point file'}, not a recording"
        )
    n = None
    if nmea_path is not None:
        n = Path(nmea_path)
        if not n.is_file():
            raise InputError(f"{n}: no such NMEA log")
    return Scan(p, kind, n, sensor, dict(decoder_options))


class Scan:
    """A recording opened by :func:`open_scan` (see there); reading happens in the methods."""

    def __init__(
        self,
        path: Path,
        input_kind: str,
        nmea_path: Path | None,
        sensor: str,
        decoder_options: dict,
    ) -> None:
        self.path = path
        self.input_kind = input_kind
        self.nmea_path = nmea_path
        self.sensor = sensor
        self.decoder_options = decoder_options
        #: stats of the last pass (:class:`ReadStats`) and the decoder of the last iter_frames
        self.read_stats: ReadStats | None = None
        self.decoder = None

    def __repr__(self) -> str:
        extra = f", nmea_path={str(self.nmea_path)!r}" if self.nmea_path else ""
        return f"Scan({str(self.path)!r}, {self.input_kind}, sensor={self.sensor!r}{extra})"

    # ---- raw streams ----------------------------------------------------------------------

    def iter_classified(self, stats: ReadStats | None = None) -> Iterator[tuple[str, Datagram]]:
        """``(kind, datagram)`` for every datagram of the input (nothing for an NMEA log)."""
        stats = ReadStats() if stats is None else stats
        self.read_stats = stats
        if self.input_kind == "nmea":
            stats.container = "nmea"
            return iter(())
        return iter_classified(self.path, stats=stats)

    def _lidar_selector(self, stats: ReadStats) -> Callable[[str, Datagram], str | None]:
        """A filter: ``(kind, datagram) -> "data" | "difop" | None`` for the chosen LiDAR stream."""
        state: dict[str, Any] = {
            "kind": SENSOR_TO_KIND.get(self.sensor),
            "source": None,
            "difop_src": None,
        }
        stray = stats.stray

        def select(kind: str, d: Datagram) -> str | None:
            if kind in LIDAR_DATA_KINDS:
                if state["kind"] is None:
                    state["kind"] = kind
                if kind != state["kind"]:
                    stray["other_lidar"] += 1
                    return None
                src = (d.src_ip, d.dst_port)
                if state["source"] is None:
                    state["source"] = src
                elif src != state["source"]:
                    stray["other_lidar"] += 1
                    return None
                return "data"
            if (
                kind == "stray"
                and state["source"] is not None
                and len(d.payload) in _DATA_LENGTHS
                and (d.src_ip, d.dst_port) == state["source"]
            ):
                # A damaged data packet of the chosen stream still goes to the decoder, which
                # skips and counts it, so that ``packet`` stays the ordinal of every data packet.
                stray["udp"] -= 1
                if not stray["udp"]:
                    del stray["udp"]
                stats.problems["damaged_lidar_packet"] += 1
                return "data"
            if kind == "rs_difop" and state["kind"] in (None, "rs16_msop", "helios_msop"):
                src = state["source"][0] if state["source"] else None
                if state["difop_src"] is None:
                    state["difop_src"] = d.src_ip
                if d.src_ip != state["difop_src"] or (src is not None and d.src_ip != src):
                    stray["other_lidar"] += 1
                    return None
                return "difop"
            return None

        def select_run(kind: str, run: DatagramRun) -> str | None:
            # what select() gives each datagram of a run (one kind, one source), at once
            if state["kind"] is None:
                state["kind"] = kind
            src = (run.src_ip, run.dst_port)
            if kind == state["kind"] and state["source"] is None:
                state["source"] = src
            if kind != state["kind"] or src != state["source"]:
                stray["other_lidar"] += len(run)
                return None
            return "data"

        select.state = state  # type: ignore[attr-defined]
        select.run = select_run  # type: ignore[attr-defined]
        return select

    # ---- frames ---------------------------------------------------------------------------

    def iter_frames(
        self, *, stats: ReadStats | None = None, columns=None, keep_range_m=None,
        no_returns: bool = False, host_time_from_s: float | None = None,
    ) -> Iterator[np.ndarray]:
        """Decoded frames (POINT_DTYPE arrays, LiDAR frame, metres, UTC seconds), streamed.

        The last, unfinished frame is flushed at the end. ``self.decoder`` holds the decoder
        (its ``stats`` and ``info``) once iteration has started. With ``columns`` (POINT_DTYPE
        field names) a RoboSense decoder hands out each frame as a
        :class:`orchardmap.sensors._stream.ColumnFrame` of those fields only (no packed
        records); other sensors still give POINT_DTYPE arrays. With ``columns`` also,
        ``keep_range_m=(min, max)`` has such a decoder drop the returns outside that range
        (metres, the float32 test ``min <= range_m <= max``) and count them in each frame's
        ``out_of_range``; ``no_returns=True`` has it hand out each frame's firings without a
        usable return (``no_return_time_s``, ``no_return_dir``) for the ray walk.
        ``host_time_from_s``: data packets captured (host clock, UTC seconds) before this are
        not decoded (a time chunk of a build starts there; DIFOPs still are); the packets
        decoded keep the numbers (``packet``) they have in a decode of the whole input.

        Raises
        ------
        InputError
            The input holds no packets of the (chosen) LiDAR.
        """
        make_decoder = _make_decoder_function()
        stats = ReadStats() if stats is None else stats
        select = self._lidar_selector(stats)
        decoder = None
        feed_run = None
        held: list[Datagram] = []  # DIFOPs seen before the first data packet

        def start(kind: str) -> list:
            nonlocal decoder, feed_run
            sensor = KIND_TO_SENSOR[kind]
            opts = dict(self.decoder_options)
            if columns is not None and sensor in COLUMN_SENSORS:
                opts["columns"] = columns
                if keep_range_m is not None:
                    opts["keep_range_m"] = keep_range_m
                if no_returns:
                    opts["no_returns"] = True
            decoder = make_decoder(sensor, **opts)
            self.decoder = decoder
            feed_run = getattr(decoder, "feed_packets", None)
            frames = []
            for h in held:
                frames += decoder.feed(h.time_s, h.payload)
            held.clear()
            return frames

        self.read_stats = stats
        if self.input_kind == "nmea":
            stats.container = "nmea"
            classified = iter(())
        else:
            # runs of same-shape data packets come at once; NMEA (not read here) may come after
            # the run it arrived in, everything else in capture order
            classified = iter_classified_runs(self.path, stats=stats)
        # data packets passed over before the first one decoded: the decoder numbers the
        # others as in a decode of the whole stream (truth labels are looked up by packet).
        # Once decoding has begun every packet is fed, so the numbers stay exact.
        unfed = 0
        for kind, d in classified:
            if d.__class__ is DatagramRun:
                if select.run(kind, d) is None:
                    continue
                if host_time_from_s is not None and decoder is None:
                    ts = d.time_s
                    if ts[-1] < host_time_from_s:
                        unfed += ts.shape[0]
                        continue
                    if ts[0] < host_time_from_s:
                        at = int(np.argmax(ts >= host_time_from_s))
                        unfed += at
                        d = DatagramRun(d.time_ns[at:], d.src_ip, d.dst_ip, d.src_port,
                                        d.dst_port, d.payloads[at:])
                if decoder is None:
                    yield from start(kind)
                    if unfed:
                        decoder.skip_packets(unfed)
                if feed_run is not None:
                    yield from feed_run(d.time_s, d.payloads)
                else:
                    for t, p in zip(d.time_s.tolist(), d.payloads, strict=True):
                        yield from decoder.feed(t, p.tobytes())
                continue
            role = select(kind, d)
            if role is None:
                continue
            if (role == "data" and host_time_from_s is not None and decoder is None
                    and d.time_s < host_time_from_s):
                unfed += 1
                continue
            if decoder is None:
                if role == "difop":
                    held.append(d)
                    continue
                yield from start(kind)
                if unfed:
                    decoder.skip_packets(unfed)
            yield from decoder.feed(d.time_s, d.payload)
        if decoder is None:
            want = self.sensor if self.sensor != "auto" else "LiDAR"
            found = ", ".join(f"{k} {v}" for k, v in stats.by_kind.items()) or "none"
            raise InputError(f"{self.path}: no {want} data packets (datagrams found: {found})")
        yield from decoder.finish()

    # ---- GNSS -----------------------------------------------------------------------------

    def read_track(self, **builder_options: Any):
        """The GNSS track: from ``nmea_path`` if given, else the NMEA in the input, else the
        RMC in a VLP-16's position packets (its GPS input; ``stats["source"]`` is then
        ``"vlp16_position"``: one epoch per distinct sentence, no height).

        Parameters
        ----------
        **builder_options
            ``date``, ``geoid_sep_m``, ``max_interp_gap_s`` for
            :class:`~orchardmap.io.nmea.TrackBuilder`.

        Returns
        -------
        GnssTrack
            Possibly empty (``len(track) == 0``) when the input has no NMEA.
        """
        from orchardmap.io.nmea import TrackBuilder, read_nmea_log

        if self.nmea_path is not None:
            return read_nmea_log(self.nmea_path, **builder_options)
        if self.input_kind == "nmea":
            return read_nmea_log(self.path, **builder_options)
        from orchardmap.io.packets import iter_nmea
        from orchardmap.sensors.vlp16 import position_sentence

        builder = TrackBuilder(**builder_options)
        gps_input = None  # from position packets; used only if the capture has no NMEA epoch
        last = None
        self.read_stats = ReadStats()
        for d in iter_nmea(self.path, stats=self.read_stats, position_packets=True):
            if classify_payload(d.payload, d.dst_port) != "vlp16_position":
                builder.feed(d.payload, host_time_s=d.time_s)
                continue
            text = position_sentence(d.payload)
            # the sensor repeats the receiver's latest sentence in every packet (~150 a
            # second): the first packet that carries a sentence stamps it
            if text is None or text == last:
                continue
            last = text
            if gps_input is None:
                gps_input = TrackBuilder(**builder_options, rmc_epochs=True)
            gps_input.feed(text, host_time_s=d.time_s)
        track = builder.finish()
        if len(track) == 0 and gps_input is not None:
            track = gps_input.finish()
            track.stats["source"] = "vlp16_position"
        return track

    # ---- summary --------------------------------------------------------------------------

    def summary(
        self, *, decode: bool = True, progress: Callable[[int], None] | None = None
    ) -> dict:
        """Everything ``orchardmap info`` shows, from one pass over the input.

        Parameters
        ----------
        decode : bool
            Run the LiDAR decoder too (frames, points, return mode and rpm as decoded, decoder
            problems). Without it only packet headers are read.
        progress : callable, optional
            Called with the number of datagrams read so far, every 4096 datagrams.

        Returns
        -------
        dict
            JSON-able: ``input``, ``container``, ``duration_s``, ``ports``, ``kinds``, ``lidar``
            (sensor, packets, DIFOP, return mode, rpm, frames, points, clock offset), ``nmea``
            (sentences by type, fix-quality counts, heading, gaps), ``problems`` (list of
            ``{"problem", "count", "detail"}``) and the reader's raw ``read_stats``.
        """
        from orchardmap.io.nmea import TrackBuilder

        stats = ReadStats()
        select = self._lidar_selector(stats)
        lidar = _LidarTally(self.decoder_options, decode)
        builder = TrackBuilder() if self.nmea_path is None else None
        count = 0
        for kind, d in self.iter_classified(stats):
            count += 1
            if progress is not None and count % 4096 == 0:
                progress(count)
            if kind == "nmea":
                if builder is not None:
                    builder.feed(d.payload, host_time_s=d.time_s)
                continue
            role = select(kind, d)
            if role is not None:
                lidar.add(kind, role, d)
        if progress is not None:
            progress(count)
        lidar.finish()

        if self.nmea_path is not None or self.input_kind == "nmea":
            from orchardmap.io.nmea import read_nmea_log

            track = read_nmea_log(self.nmea_path or self.path)
            nmea_source = str(self.nmea_path or self.path)
        else:
            track = builder.finish()
            nmea_source = "capture" if len(track) or track.stats.get("sentences") else None
        out: dict[str, Any] = {
            "input": str(self.path),
            "input_kind": self.input_kind,
            "container": stats.container,
            "bytes": _size(self.path),
            "records": stats.records,
            "datagrams": stats.datagrams,
            "host_time_start_s": None
            if stats.first_time_ns is None
            else stats.first_time_ns * 1e-9,
            "host_time_end_s": None if stats.last_time_ns is None else stats.last_time_ns * 1e-9,
            "duration_s": (
                None
                if stats.first_time_ns is None
                else (stats.last_time_ns - stats.first_time_ns) * 1e-9
            ),
            "ports": {str(k): v for k, v in sorted(stats.by_port.items())},
            "kinds": dict(stats.by_kind),
            "sensors_found": sorted(
                {KIND_TO_SENSOR[k] for k in stats.by_kind if k in KIND_TO_SENSOR}
            ),
            "lidar": lidar.report(select.state),  # type: ignore[attr-defined]
            "nmea": _nmea_report(track, nmea_source),
        }
        if self.input_kind == "rosbag2":
            from orchardmap.io.rosbag import list_topics

            try:
                out["topics"] = list_topics(self.path)
            except OrchardmapError as exc:  # the messages were read; only the index failed
                out["topics"] = None
                stats.problems["unreadable_topic_list"] += 1
                log.warning("%s: %s", self.path, exc)
        if out["duration_s"] is None and len(track):
            out["duration_s"] = float(track.time_s[-1] - track.time_s[0])
        out["problems"] = _problems(stats, lidar, track, out)
        out["read_stats"] = stats.to_dict()
        return _jsonable(out)


def _make_decoder_function():
    try:
        from orchardmap.sensors import make_decoder
    except ImportError as exc:
        raise MissingDependencyError(f"the LiDAR decoders cannot be loaded ({exc})") from exc
    return make_decoder


def _size(p: Path) -> int:
    if p.is_dir():
        return sum(f.stat().st_size for f in p.iterdir() if f.is_file())
    return p.stat().st_size


# --------------------------------------------------------------------------------------------
# LiDAR side of the summary


def _header_time_s(kind: str, payload: bytes, host_s: float) -> float | None:
    """The LiDAR's own clock in a data packet header, UTC seconds (None if unset/invalid)."""
    try:
        if kind == "rs16_msop":
            y, mo, d, h, mi, s = payload[20:26]
            ms, us = struct.unpack_from(">HH", payload, 26)
            if not (1 <= mo <= 12 and 1 <= d <= 31 and h < 24 and mi < 60 and s < 61):
                return None
            return calendar.timegm((2000 + y, mo, d, h, mi, s)) + ms * 1e-3 + us * 1e-6
        if kind == "helios_msop":
            sec = int.from_bytes(payload[20:26], "big")
            us = int.from_bytes(payload[26:30], "big")
            return sec + us * 1e-6 if sec > 0 else None
        if kind == "vlp16_data":
            # microseconds past the hour: take the hour of the host clock nearest to it
            toh = struct.unpack_from("<I", payload, 1200)[0] * 1e-6
            if toh >= 3600.0:
                return None
            from orchardmap.sensors._stream import resolve_hour_s

            return float(resolve_hour_s(toh, host_s))
    except (ValueError, OverflowError, struct.error):
        return None
    return None


class _LidarTally:
    """Counts over the chosen LiDAR stream, with an optional decoder run."""

    def __init__(self, decoder_options: dict, decode: bool) -> None:
        self.decoder_options = decoder_options
        self.decode = decode
        self.decoder = None
        self.decoder_error: str | None = None
        self.data = 0
        self.difop = 0
        self.held: list[Datagram] = []
        self.frames = 0
        self.points = 0
        self.returns: Counter = Counter()
        self.offsets: list[float] = []
        self.no_clock = 0
        self.prev_t: int | None = None
        self.gaps = 0
        self.gap_max_s = 0.0
        self.backwards = 0
        self.first_az: list[int] = []
        self.wraps = 0
        self.prev_az: int | None = None
        self.prev_t_for_rate: int | None = None
        self.az_advance_cdeg = 0
        self.az_time_ns = 0
        self.vlp_modes: Counter = Counter()
        self.kind: str | None = None
        self.damaged = 0

    def add(self, kind: str, role: str, d: Datagram) -> None:
        if role == "difop":
            self.difop += 1
            if self.decode:
                if self.decoder is None and self.decoder_error is None:
                    self.held.append(d)
                else:
                    self._feed(d)
            return
        if kind == "stray":  # a damaged packet of the stream: only the decoder sees it
            self.damaged += 1
            if self.decode and self.decoder is not None:
                self._feed(d)
            return
        self.kind = kind
        self.data += 1
        # host-clock continuity
        if self.prev_t is not None:
            dt = d.time_ns - self.prev_t
            if dt < 0:
                self.backwards += 1
            elif dt > LIDAR_GAP_S * 1e9:
                self.gaps += 1
                self.gap_max_s = max(self.gap_max_s, dt * 1e-9)
        self.prev_t = d.time_ns
        # LiDAR clock against the host clock (spread samples over the whole drive)
        if self.data <= _CLOCK_SAMPLES or self.data % 64 == 0:
            t = _header_time_s(kind, d.payload, d.time_s)
            if t is None:
                self.no_clock += 1
            else:
                self.offsets.append(t - d.time_s)
        # revolutions from the first block's azimuth wrapping
        p = d.payload
        az = (p[44] << 8 | p[45]) if kind != "vlp16_data" else (p[2] | p[3] << 8)
        if self.prev_az is not None:
            step = az - self.prev_az
            if step < -18000:
                self.wraps += 1
                step += 36000
            # unwrapped advance while the stream is continuous, for the rotation rate
            if 0 <= step < 9000 and self.prev_t_for_rate is not None:
                dt = d.time_ns - self.prev_t_for_rate
                if 0 < dt <= LIDAR_GAP_S * 1e9:
                    self.az_advance_cdeg += step
                    self.az_time_ns += dt
        self.prev_az = az
        self.prev_t_for_rate = d.time_ns
        if kind == "vlp16_data":
            self.vlp_modes[p[1204]] += 1
        if self.decode:
            if self.decoder is None and self.decoder_error is None:
                try:
                    self.decoder = _make_decoder_function()(
                        KIND_TO_SENSOR[kind], **self.decoder_options
                    )
                except Exception as exc:  # a decoder that is missing or refuses its options
                    self.decoder_error = f"{type(exc).__name__}: {exc}"
                    log.warning("no decoder for %s: %s", kind, exc)
                for h in self.held:
                    self._feed(h)
                self.held.clear()
            self._feed(d)

    def _feed(self, d: Datagram) -> None:
        if self.decoder is None:
            return
        self._count(self.decoder.feed(d.time_s, d.payload))

    def _count(self, frames) -> None:
        for f in frames:
            self.frames += 1
            self.points += len(f)
            if len(f):
                r, c = np.unique(f["return"], return_counts=True)
                for a, b in zip(r.tolist(), c.tolist(), strict=True):
                    self.returns[int(a)] += int(b)

    def finish(self) -> None:
        if self.decoder is not None:
            self._count(self.decoder.finish())

    def report(self, state: dict) -> dict:
        kind = self.kind or state.get("kind")
        out: dict[str, Any] = {
            "sensor": KIND_TO_SENSOR.get(kind) if kind else None,
            "source": None
            if state.get("source") is None
            else f"{state['source'][0]} -> port {state['source'][1]}",
            "data_packets": self.data,
            "damaged_data_packets": self.damaged,
            "difop_packets": self.difop,
            "difop_present": self.difop > 0 if kind in ("rs16_msop", "helios_msop") else None,
            "revolutions_from_headers": self.wraps + (1 if self.data else 0),
            "rpm_from_headers": (self.az_advance_cdeg / 36000.0) / (self.az_time_ns * 1e-9) * 60.0
            if self.az_time_ns > 0
            else None,
            "host_gaps": self.gaps,
            "host_gap_max_s": self.gap_max_s,
            "host_time_backwards": self.backwards,
        }
        if self.offsets:
            off = np.asarray(self.offsets)
            out["lidar_minus_host_s"] = float(np.median(off))
            out["lidar_minus_host_spread_s"] = float(np.percentile(off, 95) - np.percentile(off, 5))
        else:
            out["lidar_minus_host_s"] = None
        if kind == "vlp16_data" and self.vlp_modes:
            mode = self.vlp_modes.most_common(1)[0][0]
            out["return_mode"] = {0x37: "strongest", 0x38: "last", 0x39: "dual"}.get(
                mode, f"0x{mode:02x}"
            )
        if self.decode:
            out["decoded"] = self.decoder is not None
            if self.decoder_error:
                out["decoder_error"] = self.decoder_error
            out["frames"] = self.frames
            out["points"] = self.points
            out["points_by_return"] = {str(k): v for k, v in sorted(self.returns.items())}
            if self.decoder is not None:
                info = dict(getattr(self.decoder, "info", {}) or {})
                out["decoder_info"] = info
                out["decoder_stats"] = dict(getattr(self.decoder, "stats", {}) or {})
                for key in ("rpm", "return_mode", "difop_present"):
                    if info.get(key) is not None:
                        out[key] = info[key]
        if out.get("rpm") is None and out["rpm_from_headers"] is not None:
            # no DIFOP (VLP-16, RSView recordings): the rate the azimuths advance at
            out["rpm"] = round(out["rpm_from_headers"])
        return out


# --------------------------------------------------------------------------------------------
# NMEA side and the problem list


def _nmea_report(track, source: str | None) -> dict:
    st = dict(track.stats)
    n = len(track)
    heading = track.heading_deg
    out: dict[str, Any] = {
        "source": source,
        "epochs": n,
        "sentences": st.get("sentences", {}),
        "talkers": st.get("talkers", {}),
        "fix_quality": {str(k): v for k, v in st.get("fix_quality", {}).items()},
        "heading_available": bool(n and np.isfinite(heading).any()),
        "heading_epochs": int(np.isfinite(heading).sum()) if n else 0,
        "pitch_roll_available": bool(st.get("pitch_roll_available", False)),
        "date_source": st.get("date_source"),
        "nominal_interval_s": st.get("nominal_interval_s"),
    }
    if n:
        out["time_start_s"] = float(track.time_s[0])
        out["time_end_s"] = float(track.time_s[-1])
        host = track.host_time_s
        ok = np.isfinite(host)
        out["gnss_minus_host_s"] = (
            float(np.median(track.time_s[ok] - host[ok])) if ok.any() else None
        )
    out["stats"] = st
    return out


def _problems(stats: ReadStats, lidar: _LidarTally, track, summary: dict) -> list[dict]:
    probs: list[dict] = []

    def add(name: str, count: int, detail: str = "") -> None:
        if count:
            probs.append({"problem": name, "count": int(count), "detail": detail})

    p = stats.problems
    add(
        "truncated capture",
        p.get("truncated", 0),
        f"incomplete record at byte offset {stats.truncated_at}"
        if stats.truncated_at is not None
        else "",
    )
    add(
        "corrupt packet blocks",
        p.get("corrupt_block", 0),
        "pcapng blocks that overrun their length",
    )
    add(
        "damaged records skipped",
        p.get("resync", 0),
        f"{p.get('skipped_bytes', 0)} bytes skipped to the next good record",
    )
    add("records cut short (snap length)", p.get("snapped_record", 0))
    for key in (
        "bad_ip_header",
        "short_ip_header",
        "bad_udp_header",
        "bad_udp_length",
        "short_frame",
        "unknown_interface",
        "unsupported_link_type",
        "bad_message",
        "bad_message_definition",
    ):
        add(key.replace("_", " "), p.get(key, 0))
    if not summary["lidar"].get("decoder_stats"):  # else the decoder's own counts say it
        add(
            "damaged LiDAR data packets",
            p.get("damaged_lidar_packet", 0),
            "right length and port, wrong magic: skipped by the decoder",
        )
    add(
        "IP length larger than the frame",
        p.get("ip_length_exceeds_frame", 0),
        "UDP length trusted (VLP-16 position packets do this)",
    )
    add("packets without timestamp", p.get("no_timestamp", 0), "pcapng simple packet blocks")
    for reason, n in sorted(stats.stray.items()):
        detail = {
            "udp": "UDP datagrams of no known sensor",
            "other_lidar": "packets of a second LiDAR stream",
            "ip_fragment": "IP fragments are not reassembled",
        }.get(reason, "ignored")
        add(f"stray traffic: {reason}", n, detail)
    add(
        "stray traffic: vlp16_position",
        stats.by_kind.get("vlp16_position", 0),
        "Velodyne position packets: their RMC is the GNSS track when the capture has no other "
        "NMEA",
    )
    add("LiDAR host-time gaps", lidar.gaps, f"longest {lidar.gap_max_s:.3f} s (> {LIDAR_GAP_S} s)")
    add("LiDAR host time going backwards", lidar.backwards)
    if lidar.data:
        add("LiDAR packets without a valid header clock", lidar.no_clock)
        off = summary["lidar"].get("lidar_minus_host_s")
        if off is not None and abs(off) > 1.0:
            add("LiDAR clock not synchronised", 1, f"LiDAR − host = {off:+.3f} s")
        if lidar.kind in ("rs16_msop", "helios_msop") and lidar.difop == 0:
            add("no DIFOP packet", 1, "nominal vertical angles used")
        for key, n in (summary["lidar"].get("decoder_stats") or {}).items():
            if key.startswith("bad_") or key.startswith("skipped"):
                add(
                    f"LiDAR {key.replace('_', ' ')}",
                    n if isinstance(n, int) else 0,
                    "packets skipped by the decoder",
                )
        if lidar.decoder_error:
            add("LiDAR decoder unavailable", 1, lidar.decoder_error)
    st = track.stats
    add("NMEA bad checksums", st.get("bad_checksum", 0), "sentences skipped")
    add("NMEA malformed sentences", st.get("malformed", 0))
    add("NMEA invalid fields", st.get("invalid_fields", 0))
    add("NMEA GGA without time", st.get("gga_without_time", 0))
    add("NMEA duplicate epochs", st.get("duplicate_epochs", 0))
    add(
        "GNSS time gaps",
        st.get("time_gaps", 0),
        f"longest {float(st.get('time_gap_max_s') or 0):.3f} s",
    )
    add("GNSS time going backwards", st.get("time_backwards", 0))
    add("NMEA garbage lines", st.get("garbage_lines", 0))
    fq = st.get("fix_quality", {}) or {}
    add("GNSS epochs without a fix", int(fq.get(0, fq.get("0", 0)) or 0), "fix quality 0")
    return probs


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    return str(obj)
