"""Machinery shared by the RoboSense mechanical decoders (RS-16, Helios): trig tables, block
interpolation, Cartesian conversion, YMD/temperature fields, and the streaming frame assembler.

Everything here follows the manufacturer's driver (rs_driver) semantics: azimuths stay integer
hundredths of a degree, interpolated with float32 arithmetic and truncated, never wrapped; trig
comes from float32 tables of ``sin``/``cos`` evaluated in double precision at every 0.01°.
"""

from __future__ import annotations

import numpy as np

ONE_ROUND_CDEG = 36000

_DEG = np.arange(ONE_ROUND_CDEG, dtype=np.float64) * (np.pi / 18000.0)
#: float32 cos/sin of every whole 0.01° azimuth, as the driver's trig table (index = azimuth mod 36000).
COS_TABLE = np.cos(_DEG).astype(np.float32)
SIN_TABLE = np.sin(_DEG).astype(np.float32)
del _DEG


def table_trig(azimuth_cdeg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 ``(cos, sin)`` of integer azimuths in 0.01°, any value (wrapped for the lookup)."""
    idx = np.asarray(azimuth_cdeg)
    if idx.dtype.kind not in "iu":
        idx = idx.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= ONE_ROUND_CDEG):
        idx = np.mod(idx, ONE_ROUND_CDEG)
    return COS_TABLE[idx], SIN_TABLE[idx]


def interpolate_blocks(
    block_azimuth_cdeg: np.ndarray,
    *,
    chan_azis: np.ndarray,
    chan_ts_s: np.ndarray,
    nominal_az_diff: int,
    block_step_s: float,
    blind_step_s: float,
    az_diff_limit: int = 100,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-slot azimuth and time offset for packets of blocks (rs_driver's block iterators).

    Parameters
    ----------
    block_azimuth_cdeg : (N, B) integer
        Block azimuths, 0.01°.
    chan_azis : (C,) float32
        Fraction of the block's azimuth step at which each channel fires.
    chan_ts_s : (C,) float64
        Seconds from the block start to each channel's firing.
    nominal_az_diff : int
        Azimuth step used for the last block and across gaps larger than ``az_diff_limit``.
    block_step_s, blind_step_s : float
        Time from one block to the next; across a gap (FOV blind zone) ``blind_step_s``.

    Returns
    -------
    azimuth_cdeg : (N, B, C) int32
        ``block_az + int(float32(az_diff) * chan_azis)``, not wrapped.
    offset_s : (N, B, C) float64
        Seconds from the packet time to each firing.
    """
    az = np.asarray(block_azimuth_cdeg).astype(np.int32, copy=False)
    if az.ndim != 2:
        raise ValueError("block_azimuth_cdeg must have shape (N, blocks)")
    diff = np.diff(az, axis=1)
    diff = np.where(diff < 0, diff + ONE_ROUND_CDEG, diff)
    gap = diff > az_diff_limit
    diff = np.where(gap, nominal_az_diff, diff)
    step = np.where(gap, blind_step_s, block_step_s)
    n = az.shape[0]
    diffs = np.concatenate([diff, np.full((n, 1), nominal_az_diff, np.int32)], axis=1)
    block_ts = np.concatenate([np.zeros((n, 1)), np.cumsum(step, axis=1)], axis=1)
    frac = (diffs.astype(np.float32)[:, :, None] * np.asarray(chan_azis, np.float32)).astype(np.int32)
    azimuth = az[:, :, None] + frac
    offset = block_ts[:, :, None] + np.asarray(chan_ts_s, np.float64)
    return azimuth, offset


def cartesian_rx(
    range_m: np.ndarray,
    cos_vert: np.ndarray,
    sin_vert: np.ndarray,
    azimuth_cdeg: np.ndarray,
    lens_azimuth_cdeg: np.ndarray | None,
    rx_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z (float32, LiDAR frame) with the driver's lens-centre term.

    ``x = d cosω cosα + RX cosα₀``, ``y = −d cosω sinα − RX sinα₀``, ``z = d sinω`` where α is the
    final azimuth and α₀ the azimuth before the per-laser horizontal correction (the same for RS-16).
    ``cos_vert``/``sin_vert`` broadcast against ``range_m``.
    """
    d = np.asarray(range_m, np.float32)
    ca, sa = table_trig(azimuth_cdeg)
    if lens_azimuth_cdeg is None:
        ca0, sa0 = ca, sa
    else:
        ca0, sa0 = table_trig(lens_azimuth_cdeg)
    rx = np.float32(rx_m)
    dc = d * cos_vert
    x = dc * ca + rx * ca0
    y = -dc * sa - rx * sa0
    z = d * sin_vert
    return x, y, z


def vertical_trig(vertical_deg) -> tuple[np.ndarray, np.ndarray]:
    """float32 cos/sin of vertical angles in degrees, evaluated in double precision."""
    rad = np.radians(np.asarray(vertical_deg, np.float64))
    return np.cos(rad).astype(np.float32), np.sin(rad).astype(np.float32)


def rank_ring(vertical_deg) -> np.ndarray:
    """Ring of each laser: the number of lasers with a smaller vertical angle (0 = lowest)."""
    v = np.asarray(vertical_deg, np.float64)
    order = np.argsort(v, kind="stable")
    ring = np.empty(v.shape[0], np.uint8)
    ring[order] = np.arange(v.shape[0], dtype=np.uint8)
    return ring


def decode_temperature_c(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """Header temperature (rs_driver ``parseTempInLe``): bytes → °C, resolution 0.0625."""
    b0 = np.asarray(b0, np.int32)
    b1 = np.asarray(b1, np.int32)
    t = ((b1 & 0x7F) << 5) + (b0 >> 3)
    return np.where(b1 & 0x80, -t, t) * 0.0625


def encode_temperature(temperature_c) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`decode_temperature_c` (nearest 0.0625 °C); returns the two bytes."""
    t = np.rint(np.abs(np.asarray(temperature_c, np.float64)) / 0.0625).astype(np.int64)
    if np.any(t >= 1 << 12):
        raise ValueError("temperature out of the header's range (|t| < 256 °C)")
    neg = np.asarray(temperature_c) < 0
    b0 = ((t & 0x1F) << 3).astype(np.uint8)
    b1 = (((t >> 5) & 0x7F) | np.where(neg, 0x80, 0)).astype(np.uint8)
    return b0, b1


def decode_ymd_s(fields: np.ndarray) -> np.ndarray:
    """UTC seconds from (N, 10) uint8 YMD timestamps (year−2000, month, day, h, m, s, ms BE, µs BE).

    The fields are read as UTC (``timegm``); impossible dates give NaN.
    """
    f = np.asarray(fields, np.int64)
    year = f[:, 0] + 2000
    month = f[:, 1]
    day = f[:, 2]
    ok = (month >= 1) & (month <= 12) & (day >= 1) & (day <= 31) & (f[:, 3] < 24) & (f[:, 4] < 60)
    ok &= f[:, 5] < 61
    m = np.where(ok, month, 1)
    d = np.where(ok, day, 1)
    months = ((year - 1970) * 12 + (m - 1)).astype("datetime64[M]")
    days = months.astype("datetime64[D]").astype(np.int64) + (d - 1)
    sec = days * 86400 + f[:, 3] * 3600 + f[:, 4] * 60 + f[:, 5]
    ms = (f[:, 6] << 8) | f[:, 7]
    us = (f[:, 8] << 8) | f[:, 9]
    out = sec.astype(np.float64) + (ms * 1000 + us) * 1e-6
    return np.where(ok, out, np.nan)


def encode_ymd(time_s) -> np.ndarray:
    """(N, 10) uint8 YMD timestamp fields for UTC seconds (rounded to the microsecond)."""
    t = np.atleast_1d(np.asarray(time_s, np.float64))
    total_us = np.rint(t * 1e6).astype(np.int64)
    sec = total_us // 1_000_000
    frac = total_us - sec * 1_000_000
    day = sec // 86400
    sod = sec - day * 86400
    dt_d = day.astype("datetime64[D]")
    dt_m = dt_d.astype("datetime64[M]")
    year = dt_d.astype("datetime64[Y]").astype(np.int64) + 1970
    if np.any((year < 2000) | (year > 2255)):
        raise ValueError("YMD timestamps cover the years 2000..2255 only")
    out = np.empty((t.shape[0], 10), np.uint8)
    out[:, 0] = year - 2000
    out[:, 1] = dt_m.astype(np.int64) % 12 + 1
    out[:, 2] = (dt_d - dt_m.astype("datetime64[D]")).astype(np.int64) + 1
    out[:, 3] = sod // 3600
    out[:, 4] = (sod // 60) % 60
    out[:, 5] = sod % 60
    ms = frac // 1000
    us = frac % 1000
    out[:, 6] = ms >> 8
    out[:, 7] = ms & 0xFF
    out[:, 8] = us >> 8
    out[:, 9] = us & 0xFF
    return out
