"""What the recorder shows while it runs: LiDAR rate and estimated loss, GNSS state, warnings.

Loss is estimated from the packets themselves: an RS-16 MSOP packet carries the time of its first
firing (header offset 20, YMD + ms + µs) and twelve block azimuths, so a gap in the packet time
(or, with no usable time, in the first block's azimuth) of *k* packet periods means *k − 1*
packets never arrived. The period is learnt from the stream (median spacing), so single and dual
return modes and any motor speed need no configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orchardmap.errors import NmeaError
from orchardmap.io.nmea import FIX_NAMES, parse_sentence
from orchardmap.sensors import _robosense as _rs
from orchardmap.sensors import rs16

__all__ = [
    "LidarLossEstimator",
    "GnssState",
    "StatusSnapshot",
    "status_warnings",
    "format_status",
    "FIX_NAMES",
]

RTK_FIXED = 4
_NOMINAL_PERIOD_S = rs16.BLOCKS * 2 * rs16.SEQUENCE_S  # single return, 1.332 ms
_MAX_GAP_S = 5.0  # a longer jump is a clock step (PPS lock), not lost packets


class LidarLossEstimator:
    """Count RS-16 MSOP packets and estimate how many were lost between them.

    Feed batches of payloads in arrival order (:meth:`feed`); anything that is not an RS-16
    MSOP packet (1248 bytes, the RS-16 MSOP magic) is counted in ``other`` and ignored —
    Helios-16P packets too: their magic differs, and the estimate covers the RS-16 only.

    Attributes
    ----------
    packets : int
        MSOP packets seen.
    lost : int
        Packets estimated missing from gaps in packet time / azimuth.
    time_jumps : int
        Backward or > 5 s forward steps of the packet clock (not counted as loss).
    period_s : float
        Learnt packet period, seconds.
    """

    def __init__(self) -> None:
        self.packets = 0
        self.lost = 0
        self.other = 0
        self.time_jumps = 0
        self.period_s = _NOMINAL_PERIOD_S
        self.az_step_cdeg = 0.0
        self._learnt = False
        self._last_t = math.nan
        self._last_az = -1

    @property
    def loss_fraction(self) -> float:
        """``lost / (packets + lost)`` (0 before any packet)."""
        total = self.packets + self.lost
        return self.lost / total if total else 0.0

    def feed(self, payloads: list[bytes]) -> None:
        """Account for one batch of datagram payloads (vectorised over the batch)."""
        msop = [p for p in payloads if len(p) == rs16.PACKET_LEN and p[:4] == rs16.MSOP_MAGIC[:4]]
        self.other += len(payloads) - len(msop)
        if not msop:
            return
        arr = np.frombuffer(b"".join(msop), np.uint8).reshape(len(msop), rs16.PACKET_LEN)
        t = _rs.decode_ymd_s(arr[:, 20:30])
        az = (arr[:, 44].astype(np.int64) << 8) | arr[:, 45]
        t_all = np.concatenate([[self._last_t], t])
        az_all = np.concatenate([[self._last_az], az])
        self.packets += len(msop)
        self._last_t = float(t[-1])
        self._last_az = int(az[-1])
        dt = np.diff(t_all)
        daz = np.mod(np.diff(az_all), 36000).astype(np.float64)
        daz[az_all[:-1] < 0] = np.nan
        good_t = np.isfinite(dt) & (dt > 0) & (dt < _MAX_GAP_S)
        self.time_jumps += int(np.count_nonzero(np.isfinite(dt) & ~good_t))
        self._learn(dt[good_t], daz[np.isfinite(daz) & (daz > 0)])
        lost_t = np.where(good_t, np.rint(dt / self.period_s) - 1.0, 0.0)
        # Packets with no usable time (clock not set, NaN date) fall back on the azimuth step.
        use_az = ~np.isfinite(dt) & np.isfinite(daz) & (self.az_step_cdeg > 0)
        lost_az = np.where(
            use_az, np.rint(np.nan_to_num(daz) / max(self.az_step_cdeg, 1.0)) - 1.0, 0.0
        )
        self.lost += int(np.clip(lost_t, 0, None).sum() + np.clip(lost_az, 0, None).sum())

    def _learn(self, dt: np.ndarray, daz: np.ndarray) -> None:
        if dt.size >= 8:
            period = float(np.median(dt))
            if not self._learnt:
                self.period_s = period
                self._learnt = True
            else:
                self.period_s = 0.9 * self.period_s + 0.1 * period
        if daz.size >= 8:
            step = float(np.median(daz))
            self.az_step_cdeg = (
                step if self.az_step_cdeg == 0 else 0.9 * self.az_step_cdeg + 0.1 * step
            )


@dataclass
class GnssState:
    """The receiver as the status line shows it, updated one sentence at a time.

    Sentences are parsed with :func:`orchardmap.io.nmea.parse_sentence`; those that fail
    (checksum, malformed fields) are counted in ``bad``. Fix quality and satellites come from
    GGA, heading from any heading sentence (HDT, THS, TRA, PASHR, PSTI, PTNL,AVR).
    """

    sentences: int = 0
    bad: int = 0
    fix_quality: int = -1
    satellites: int = -1
    heading_deg: float = math.nan
    last_time_ns: int = 0
    kinds: dict[str, int] = field(default_factory=dict)

    def feed(self, time_ns: int, line: bytes) -> bool:
        """Account for one sentence; returns False (and counts it bad) if it does not parse."""
        self.sentences += 1
        self.last_time_ns = time_ns
        try:
            s = parse_sentence(line)
        except NmeaError:
            self.bad += 1
            return False
        self.kinds[s.kind] = self.kinds.get(s.kind, 0) + 1
        v = s.values
        if s.kind == "GGA":
            self.fix_quality = max(int(v.get("fix_quality", -1)), 0)
            self.satellites = int(v.get("satellites", -1))
        heading = v.get("heading_deg")
        if heading is not None and math.isfinite(heading):
            self.heading_deg = float(heading)
        return True


@dataclass
class StatusSnapshot:
    """One reading of the recorder's state (all counts since the start)."""

    elapsed_s: float = 0.0
    lidar_packets: int = 0
    lidar_pps: float = 0.0
    lidar_lost: int = 0
    lidar_loss_fraction: float = 0.0
    difop_packets: int = 0
    kernel_drops: int = 0
    nmea_sentences: int = 0
    nmea_per_s: float = 0.0
    nmea_bad: int = 0
    fix_quality: int = -1
    satellites: int = -1
    heading_deg: float = math.nan
    gnss_enabled: bool = False
    gnss_connected: bool = False
    gnss_gaps: int = 0
    lidar_silent_s: float = math.inf
    gnss_silent_s: float = math.inf
    file_path: str = ""
    file_bytes: int = 0
    total_bytes: int = 0
    files: int = 0
    free_bytes: int = -1
    queued: int = 0
    disk_full: bool = False


def status_warnings(
    snap: StatusSnapshot, *, silence_s: float = 1.0, low_disk_bytes: int = 500_000_000
) -> list[str]:
    """Warnings the operator must see now (empty when all is well).

    Silence of the LiDAR or the receiver for over ``silence_s``, a lost GNSS link, a fix below
    RTK fixed, less than ``low_disk_bytes`` free, a full disk.

    >>> s = StatusSnapshot(elapsed_s=5, lidar_silent_s=0.1, gnss_enabled=True, gnss_connected=True,
    ...                    gnss_silent_s=2.5, fix_quality=5)
    >>> status_warnings(s)
    ['receiver silent for 2.5 s', 'fix RTK float (below RTK fixed)']
    """
    out = []
    if snap.disk_full:
        out.append("disk full: recording stopped, file kept readable")
    elif 0 <= snap.free_bytes < low_disk_bytes:
        out.append(f"disk nearly full: {_size(snap.free_bytes)} left")
    if snap.elapsed_s > silence_s and snap.lidar_silent_s > silence_s:
        out.append(
            "LiDAR silent"
            if math.isinf(snap.lidar_silent_s)
            else f"LiDAR silent for {snap.lidar_silent_s:.1f} s"
        )
    if snap.gnss_enabled:
        if not snap.gnss_connected and snap.elapsed_s > silence_s:
            out.append("GNSS link down")
        elif snap.elapsed_s > silence_s and snap.gnss_silent_s > silence_s:
            out.append(
                "receiver silent"
                if math.isinf(snap.gnss_silent_s)
                else f"receiver silent for {snap.gnss_silent_s:.1f} s"
            )
        if snap.fix_quality >= 0 and snap.fix_quality != RTK_FIXED:
            name = FIX_NAMES.get(snap.fix_quality, str(snap.fix_quality))
            out.append(f"fix {name} (below RTK fixed)")
    return out


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} TB"


def format_status(snap: StatusSnapshot) -> str:
    """One status line.

    >>> print(format_status(StatusSnapshot(elapsed_s=12.0, lidar_packets=9000, lidar_pps=750.2,
    ...       lidar_lost=3, lidar_loss_fraction=0.00033, gnss_enabled=True, nmea_per_s=30.0,
    ...       fix_quality=4, heading_deg=123.45, satellites=21, file_bytes=11_500_000,
    ...       free_bytes=20_000_000_000)))
    00:00:12 LiDAR 750 pkt/s lost 3 (0.03%) | NMEA 30.0/s RTK fixed hdg 123.5° sats 21 | file 11.5 MB free 20.0 GB
    """
    secs = int(snap.elapsed_s)
    parts = [
        f"{secs // 3600:02d}:{secs // 60 % 60:02d}:{secs % 60:02d}",
        f"LiDAR {snap.lidar_pps:.0f} pkt/s lost {snap.lidar_lost} "
        f"({100 * snap.lidar_loss_fraction:.2f}%)",
    ]
    if snap.kernel_drops:
        parts[-1] += f" kernel drops {snap.kernel_drops}"
    line = " ".join(parts)
    if snap.gnss_enabled:
        fix = FIX_NAMES.get(snap.fix_quality, "no fix") if snap.fix_quality >= 0 else "no GGA"
        hdg = f"{snap.heading_deg:.1f}°" if math.isfinite(snap.heading_deg) else "—"
        sats = str(snap.satellites) if snap.satellites >= 0 else "—"
        line += f" | NMEA {snap.nmea_per_s:.1f}/s {fix} hdg {hdg} sats {sats}"
        if snap.nmea_bad:
            line += f" bad {snap.nmea_bad}"
    line += f" | file {_size(snap.file_bytes)}"
    if snap.files > 1:
        line += f" ({snap.files} files, {_size(snap.total_bytes)})"
    if snap.free_bytes >= 0:
        line += f" free {_size(snap.free_bytes)}"
    return line
