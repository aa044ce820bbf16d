"""RoboSense Helios-16P, decoded the way tier4/nebula's ``RobosenseHelios16P`` decoder does.

nebula ports rs_driver's mechanical decoder; its Helios-16P path differs from the RS-16 in the
constants only: a 4-byte MSOP id ``55 AA 05 5A``, a UTC header time (6-byte seconds + 4-byte
microseconds, big-endian, at bytes 20..29), 0.25 cm distance LSB, lens offset RX = 0.03498 m,
its own firing table (block duration 55.56 µs), 16 lasers indexed ``channel % 16``, the generic
single-return block iterator (one firing sequence per block, 55.56 µs apart, last block's azimuth
step = the nominal 20 at 600 rpm) and block pairs in dual return. Angles come from the DIFOP
(sign byte + big-endian uint16 in 0.01°, vertical and horizontal) or from nebula's CSV
calibration file (``vert_deg,horiz_deg`` per line, truncated to 0.01° from float32).

Same LiDAR frame as the RS-16 (rs_driver convention): ``x = d cosω cosα + RX cosα₀``,
``y = −d cosω sinα − RX sinα₀``, ``z = d sinω``, α the azimuth after the per-laser horizontal
offset and α₀ before it. Default range window 0.2–200 m (the window nebula's reference run used).
"""

from __future__ import annotations

import numpy as np

from orchardmap.sensors import _robosense as _rs

PACKET_LEN = _rs.PACKET_LEN
MSOP_MAGIC = bytes([0x55, 0xAA, 0x05, 0x5A])
DIFOP_MAGIC = _rs.DIFOP_MAGIC
#: Firing times of the 32 channels from the block start, µs (nebula ``calcParam``).
FIRING_US = np.array(
    [0.00, 3.15, 6.30, 9.45, 13.26, 17.08, 20.56, 23.71,
     26.53, 27.77, 31.49, 32.73, 36.46, 38.94, 41.42, 43.91,
     55.56, 58.70, 61.85, 65.00, 68.82, 72.64, 76.12, 79.27,
     82.08, 83.32, 87.05, 88.29, 92.01, 94.50, 96.98, 99.46],
    dtype=np.float32,
)  # fmt: skip
BLOCK_US = np.float32(55.56)
RX_M = 0.03498
DISTANCE_RESOLUTION_M = 0.0025
#: Model byte (header offset 30) values: 0x06 Helios(-5515), 0x07 Helios-16P.
MODEL_BYTES = (0x06, 0x07)
#: Vertical angles used when no calibration is available: the reference unit's DIFOP, degrees.
NOMINAL_VERTICAL_DEG = np.array(
    [14.94, 13.03, 10.92, 8.90, 6.96, 5.46, 3.98, 2.67,
     1.33, 0.0, -1.33, -2.67, -3.96, -5.23, -6.63, -8.01],
)  # fmt: skip

_ECHO_NAMES = {0x00: "dual", 0x04: "strongest", 0x05: "last", 0x06: "nearest"}


def header_time_s(fields: np.ndarray) -> np.ndarray:
    """UTC seconds from (N, 10) uint8 header fields: 6-byte BE seconds + 4-byte BE µs."""
    f = np.asarray(fields, np.uint64)
    sec = np.zeros(f.shape[0], np.uint64)
    for i in range(6):
        sec = (sec << np.uint64(8)) | f[:, i]
    us = np.zeros(f.shape[0], np.uint64)
    for i in range(6, 10):
        us = (us << np.uint64(8)) | f[:, i]
    out = sec.astype(np.float64) + us.astype(np.float64) * 1e-6
    return np.where(us < 1_000_000, out, np.nan)


def _angles(p: bytes, off: int, count: int) -> np.ndarray | None:
    a = np.frombuffer(p, np.uint8, 3 * count, off).reshape(count, 3).astype(np.int32)
    if np.any(a[:, 0] == 0xFF):
        return None
    v = (a[:, 1] << 8) | a[:, 2]
    v = np.where(a[:, 0] != 0, -v, v)
    if np.any((v < -9000) | (v >= 9000)):
        return None
    return v


def parse_difop(payload: bytes) -> dict:
    """Parse a Helios DIFOP packet (rpm, FOV, return mode, the first 16 lasers' angles, GPRMC).

    Raises :class:`orchardmap.errors.DecodeError` on a wrong length or magic.
    """
    from orchardmap.errors import DecodeError

    p = bytes(payload)
    if len(p) != PACKET_LEN:
        raise DecodeError(f"DIFOP packet has {len(p)} bytes, expected {PACKET_LEN}")
    if p[:8] != DIFOP_MAGIC:
        raise DecodeError("not a RoboSense DIFOP packet (magic bytes differ)")
    vert = _angles(p, 468, 32)
    horiz = _angles(p, 564, 32)
    ok = vert is not None and horiz is not None
    rm = p[300]
    return {
        "rpm": _rs.be16(p, 8),
        "fov_cdeg": (_rs.be16(p, 32), _rs.be16(p, 34)),
        "return_mode": _ECHO_NAMES.get(rm, "strongest"),
        "return_mode_byte": rm,
        "distance_resolution_m": None,
        "flashed": ok,
        "vertical_deg": vert[:16] / 100.0 if ok else None,
        "horizontal_cdeg": horiz[:16].astype(np.int32) if ok else None,
        "vertical_deg_all": vert / 100.0 if ok else None,
        "time_s": None,
        "gprmc": p[382:468].split(b"\x00", 1)[0].decode("ascii", "replace").strip(),
        "serial": p[292:298].hex(),
        "lidar_ip": ".".join(str(b) for b in p[10:14]),
        "msop_port": _rs.be16(p, 24),
        "difop_port": _rs.be16(p, 26),
    }


MODEL = _rs.MechModel(
    name="helios16p",
    msop_magic=MSOP_MAGIC,
    header_time_s=header_time_s,
    firing_us=FIRING_US,
    block_us=BLOCK_US,
    rx_m=RX_M,
    resolution_m=DISTANCE_RESOLUTION_M,
    min_range_m=0.2,
    max_range_m=200.0,
    echo_modes=_ECHO_NAMES,
    parse_difop=parse_difop,
    nominal_vertical_deg=NOMINAL_VERTICAL_DEG,
    single_blocks_are_sequence_pairs=False,
    dual_blocks_in_pairs=True,
)


class Helios16PDecoder(_rs.RoboSenseDecoder):
    """Streaming Helios-16P decoder; same options and outputs as
    :class:`orchardmap.sensors.rs16.Rs16Decoder` (``calibration_csv`` takes nebula's CSV)."""

    def __init__(self, **options):
        super().__init__(MODEL, **options)
