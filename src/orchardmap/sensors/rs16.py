"""RoboSense RS-LiDAR-16: packet constants, the slot geometry, packet encoders and the decoder.

The packet layout, timing and geometry follow the manufacturer's driver rs_driver
(``decoder_RS16.hpp``, ``block_iterator.hpp``) and the RS-LiDAR-16 user manual; see
``docs/rs16-packet-format.md`` in the shared notes. The same functions serve the decoder and the
simulator, so a simulated ray is cast along exactly the direction the decoder reconstructs.

LiDAR frame (rs_driver convention): right-handed, z up the spin axis, azimuth 0 on +x, azimuth
growing clockwise seen from above: ``x = d cosω cosα + RX cosα``, ``y = −d cosω sinα − RX sinα``,
``z = d sinω`` (RX = 0.03825 m, the lens centre's offset from the spin axis).
"""

from __future__ import annotations

import numpy as np

from orchardmap.sensors import _robosense as _rs

#: Length of an MSOP (point data) and DIFOP (device info) packet, bytes.
PACKET_LEN = _rs.PACKET_LEN
MSOP_MAGIC = bytes([0x55, 0xAA, 0x05, 0x0A, 0x5A, 0xA5, 0x50, 0xA0])
DIFOP_MAGIC = _rs.DIFOP_MAGIC
BLOCK_ID = bytes([0xFF, 0xEE])
MSOP_TAIL = bytes([0x00, 0xFF])
DIFOP_TAIL = bytes([0x0F, 0xF0])
BLOCKS = _rs.BLOCKS
CHANNELS = _rs.CHANNELS
LASERS = 16
HEADER_LEN = _rs.HEADER_LEN
BLOCK_LEN = 100
#: Model byte (header offset 30) of an RS-LiDAR-16.
MODEL_RS16 = 0x01

#: Duration of one firing sequence of all 16 lasers, seconds (user manual, appendix A).
SEQUENCE_S = 55.5e-6
#: Firing time of each of the 32 channels of a block from the block start, microseconds
#: (single return: channels 16..31 are the next firing sequence; dual: use ``FIRING_US[c % 16]``).
FIRING_US = np.round(np.r_[2.8 * np.arange(16), 55.5 + 2.8 * np.arange(16)], 2).astype(np.float32)
#: Nominal vertical angle of each laser, degrees (8 down, then 8 up).
NOMINAL_VERTICAL_DEG = np.array(
    [-15, -13, -11, -9, -7, -5, -3, -1, 15, 13, 11, 9, 7, 5, 3, 1], dtype=np.float64
)
#: Lens-centre offset from the spin axis, metres (RY is defined by the driver but unused for RS-16).
RX_M = 0.03825
#: Gap between consecutive block azimuths above which the driver assumes an FOV blind zone, 0.01°.
AZ_DIFF_LIMIT_CDEG = 100

_CHAN_AZIS_SINGLE = (FIRING_US / np.float32(SEQUENCE_S * 1e6 * 2)).astype(np.float32)
_CHAN_AZIS_DUAL = (FIRING_US[np.arange(CHANNELS) % 16] / np.float32(SEQUENCE_S * 1e6)).astype(
    np.float32
)
_CHAN_TS_SINGLE = FIRING_US.astype(np.float64) / 1e6
_CHAN_TS_DUAL = FIRING_US[np.arange(CHANNELS) % 16].astype(np.float64) / 1e6

RETURN_MODE_BYTES = {"dual": 0x00, "strongest": 0x01, "single": 0x01, "last": 0x02}


ONE_ROUND = _rs.ONE_ROUND_CDEG
rps_of_rpm = _rs.rps_of_rpm
fov_blind_s = _rs.fov_blind_s


def block_az_diff_cdeg(rpm: int = 600) -> int:
    """Azimuth swept in one firing sequence, 0.01° (20 at 600 rpm)."""
    return int(np.floor(ONE_ROUND * rps_of_rpm(rpm) * SEQUENCE_S + 0.5))


def slot_azimuth_time(
    block_azimuth_cdeg, *, dual: bool, rpm: int = 600, fov_cdeg=(0, ONE_ROUND)
) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth and time of every slot (block, channel) of RS-16 packets, exactly as rs_driver.

    Parameters
    ----------
    block_azimuth_cdeg : array_like, shape (N, 12), integer
        Block azimuths of N packets, 0.01°, 0..35999.
    dual : bool
        Dual-return layout (each block one firing sequence, channels 16..31 the second echo).
    rpm : int
        Motor speed from the DIFOP (sets the nominal azimuth step and the blind-zone time).
    fov_cdeg : (start, end)
        FOV from the DIFOP, 0.01°; only matters across a blind zone.

    Returns
    -------
    azimuth_cdeg : ndarray, shape (N, 12, 32), int32
        ``block_az + int(float32(az_diff) * CHAN_AZIS[c])``, truncated, not wrapped (may exceed
        35999). ``az_diff`` is the step to the next block (+36000 when it wraps); for the last
        block,
        and across gaps over 100 (0.01°), the nominal step (2 × 20 single, 20 dual at 600 rpm).
    offset_s : ndarray, shape (N, 12, 32), float64
        Seconds from the packet's header time (the first firing) to each firing: block offsets of
        111 µs (single) / 55.5 µs (dual), the blind-zone time across a gap, plus the firing offset.
    """
    nominal = block_az_diff_cdeg(rpm)
    if dual:
        return _rs.interpolate_blocks(
            block_azimuth_cdeg,
            chan_azis=_CHAN_AZIS_DUAL,
            chan_ts_s=_CHAN_TS_DUAL,
            nominal_az_diff=nominal,
            block_step_s=SEQUENCE_S,
            blind_step_s=fov_blind_s(fov_cdeg, rpm),
            az_diff_limit=AZ_DIFF_LIMIT_CDEG,
        )
    return _rs.interpolate_blocks(
        block_azimuth_cdeg,
        chan_azis=_CHAN_AZIS_SINGLE,
        chan_ts_s=_CHAN_TS_SINGLE,
        nominal_az_diff=2 * nominal,
        block_step_s=2 * SEQUENCE_S,
        blind_step_s=fov_blind_s(fov_cdeg, rpm),
        az_diff_limit=AZ_DIFF_LIMIT_CDEG,
    )


def ring_of_laser(vertical_deg=NOMINAL_VERTICAL_DEG) -> np.ndarray:
    """Ring of each laser, (16,) uint8: rank by vertical angle, 0 = lowest beam.

    >>> ring_of_laser().tolist()
    [0, 1, 2, 3, 4, 5, 6, 7, 15, 14, 13, 12, 11, 10, 9, 8]
    """
    return _rs.rank_ring(vertical_deg)


def cartesian(range_m, vertical_deg, azimuth_cdeg, *, rx_m: float = RX_M):
    """LiDAR-frame x, y, z (float32 metres) of returns, per rs_driver (§8, with the RX lens term).

    Parameters
    ----------
    range_m : array_like, float
        Measured distance, metres.
    vertical_deg : array_like, float, broadcastable to ``range_m``
        Vertical angle of the beam, degrees (full precision; trig in double, then float32).
    azimuth_cdeg : array_like, integer, same shape as ``range_m``
        Azimuth in 0.01° as from :func:`slot_azimuth_time` (any integer; trig table lookup).

    Returns
    -------
    x, y, z : ndarray, float32

    >>> x, y, z = cartesian(10.0, -15.0, 10020)
    >>> print(f"{float(x):.5f} {float(y):.5f} {float(z):.5f}")
    -1.71728 -9.54424 -2.58819
    """
    cv, sv = _rs.vertical_trig(vertical_deg)
    return _rs.cartesian_rx(range_m, cv, sv, azimuth_cdeg, None, rx_m)


def encode_msop(header_time_s, block_azimuth_cdeg, distance_raw, intensity, *, temperature_c=40.0):
    """Build RS-16 MSOP packets.

    Parameters
    ----------
    header_time_s : array_like, shape (N,)
        UTC seconds of each packet's first firing (written as the YMD header time, µs resolution).
    block_azimuth_cdeg : array_like, shape (N, 12), 0..35999
    distance_raw : array_like, shape (N, 12, 32), uint16
        Distance in units of the distance resolution (0.005 m by default); 0 = no return.
    intensity : array_like, shape (N, 12, 32), uint8
    temperature_c : float or (N,)
        Header temperature, °C (resolution 0.0625).

    Returns
    -------
    ndarray, shape (N, 1248), uint8
    """
    t = np.atleast_1d(np.asarray(header_time_s, np.float64))
    n = t.shape[0]
    az = np.asarray(block_azimuth_cdeg, np.int64).reshape(n, BLOCKS)
    if np.any((az < 0) | (az >= ONE_ROUND)):
        raise ValueError("block azimuths must be in 0..35999")
    dist = np.asarray(distance_raw)
    if np.any(dist < 0) or np.any(dist > 0xFFFF):
        raise ValueError("distance_raw must fit in uint16")
    dist = dist.astype(np.uint16).reshape(n, BLOCKS, CHANNELS)
    inten = np.asarray(intensity).astype(np.uint8).reshape(n, BLOCKS, CHANNELS)
    out = np.zeros((n, PACKET_LEN), np.uint8)
    out[:, 0:8] = np.frombuffer(MSOP_MAGIC, np.uint8)
    out[:, 20:30] = _rs.encode_ymd(t)
    out[:, 30] = MODEL_RS16
    b0, b1 = _rs.encode_temperature(np.broadcast_to(np.asarray(temperature_c, np.float64), (n,)))
    out[:, 38] = b0
    out[:, 39] = b1
    blocks = out[:, HEADER_LEN : HEADER_LEN + BLOCKS * BLOCK_LEN].reshape(n, BLOCKS, BLOCK_LEN)
    blocks[:, :, 0] = 0xFF
    blocks[:, :, 1] = 0xEE
    blocks[:, :, 2] = az >> 8
    blocks[:, :, 3] = az & 0xFF
    chans = blocks[:, :, 4:].reshape(n, BLOCKS, CHANNELS, 3)
    chans[..., 0] = dist >> 8
    chans[..., 1] = dist & 0xFF
    chans[..., 2] = inten
    out[:, 1246:1248] = np.frombuffer(MSOP_TAIL, np.uint8)
    return out


_FW_1CM = bytes([0x00, 0x55, 0xAA, 0x5A, 0x00])
_FW_05CM = bytes([0x00, 0x00, 0x04, 0x11, 0x00])
_FW_BOTTOM = bytes([0x08, 0x02, 0x09, 0x00, 0x00])


def encode_difop(
    *,
    time_s: float,
    rpm: int = 600,
    return_mode: str = "single",
    vertical_deg=None,
    distance_resolution_m: float = 0.005,
    fov_cdeg=(0, ONE_ROUND),
    gprmc: str = "",
    serial: bytes = b"\x00" * 6,
) -> bytes:
    """Build an RS-16 DIFOP packet (1248 bytes).

    Parameters
    ----------
    time_s : float
        UTC seconds written as the DIFOP's YMD time.
    rpm : int
        Motor speed.
    return_mode : {"single", "strongest", "last", "dual"}
        Byte 300: dual 0x00, strongest 0x01 ("single" is written as strongest), last 0x02.
    vertical_deg : None or (16,) degrees
        Calibrated vertical angles, stored as 3-byte unsigned 0.0001° with the sign implied by the
        laser (0..7 down, 8..15 up). ``None`` writes the erased-flash pattern (all 0xFF) of a unit
        whose angles were never flashed.
    distance_resolution_m : {0.005, 0.01}
        Chosen through the top-board firmware bytes 41..43 (the ROS driver's rule).
    fov_cdeg : (start, end), 0.01°
    gprmc : str
        The ASCII $GPRMC copy (up to 86 characters).
    serial : bytes
        6-byte serial number.
    """
    if return_mode not in RETURN_MODE_BYTES:
        raise ValueError(f"return_mode must be one of {sorted(RETURN_MODE_BYTES)}")
    p = bytearray(PACKET_LEN)
    p[0:8] = DIFOP_MAGIC
    p[8:10] = int(rpm).to_bytes(2, "big")
    p[10:14] = bytes([192, 168, 1, 200])
    p[14:18] = bytes([192, 168, 1, 102])
    p[18:24] = bytes([0x40, 0x2C, 0x76, 0x08, 0x4A, 0xCC])
    p[24:26] = (6699).to_bytes(2, "big")
    p[26:28] = (7788).to_bytes(2, "big")
    p[32:34] = int(fov_cdeg[0]).to_bytes(2, "big")
    p[34:36] = int(fov_cdeg[1]).to_bytes(2, "big")
    if np.isclose(distance_resolution_m, 0.01):
        p[40:45] = _FW_1CM
    elif np.isclose(distance_resolution_m, 0.005):
        p[40:45] = _FW_05CM
    else:
        raise ValueError("distance_resolution_m must be 0.005 or 0.01")
    p[45:50] = _FW_BOTTOM
    serial = bytes(serial)
    if len(serial) != 6:
        raise ValueError("serial must be 6 bytes")
    p[292:298] = serial
    p[300] = RETURN_MODE_BYTES[return_mode]
    p[303:313] = _rs.encode_ymd([time_s])[0].tobytes()
    g = gprmc.encode("ascii")[:86]
    p[382 : 382 + len(g)] = g
    if vertical_deg is None:
        p[1165:1213] = b"\xff" * 48
    else:
        v = np.asarray(vertical_deg, np.float64).reshape(LASERS)
        if np.any(v[:8] > 0) or np.any(v[8:] < 0):
            raise ValueError("vertical angles: lasers 0..7 must point down (<= 0), 8..15 up (>= 0)")
        raw = np.rint(np.abs(v) * 1e4).astype(np.int64)
        if np.any(raw >= 1 << 24):
            raise ValueError("vertical angle out of range")
        for i, r in enumerate(raw):
            p[1165 + 3 * i : 1168 + 3 * i] = int(r).to_bytes(3, "big")
    p[1246:1248] = DIFOP_TAIL
    return bytes(p)


# --------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------

_RES_1CM_FIRMWARE = {b"\x00\x00\x00", b"\xff\xff\xff", b"\x55\xaa\x5a", b"\xe9\x01\x00"}
_ECHO_NAMES = {0x00: "dual", 0x01: "strongest", 0x02: "last"}


def distance_resolution_of_firmware(top_firmware: bytes) -> float:
    """Distance LSB in metres from the DIFOP top-board firmware bytes 40..44 (ROS driver rule).

    >>> distance_resolution_of_firmware(bytes([0, 0x55, 0xAA, 0x5A, 0]))
    0.01
    >>> distance_resolution_of_firmware(bytes([0, 0, 4, 0x11, 0]))
    0.005
    """
    return 0.01 if bytes(top_firmware[1:4]) in _RES_1CM_FIRMWARE else 0.005


def parse_difop(payload: bytes) -> dict:
    """Parse an RS-16 DIFOP packet.

    Returns
    -------
    dict
        ``rpm``; ``fov_cdeg`` (start, end); ``return_mode`` ("dual", "strongest", "last" or
        "single" for any other byte) and ``return_mode_byte``; ``distance_resolution_m`` (from
        the firmware bytes); ``flashed`` (the ROS driver's check: bytes 1165..1168 not all
        0x00/0xFF); ``vertical_deg`` ((16,) degrees at 0.0001°, or None when not flashed or
        implausible); ``horizontal_cdeg`` (zeros: RS-16 has no horizontal offsets);
        ``time_s`` (UTC, NaN if invalid); ``gprmc`` (str); ``serial`` (hex str);
        ``top_firmware``/``bottom_firmware`` (hex str); ``lidar_ip``; ``msop_port``; ``difop_port``.

    Raises
    ------
    orchardmap.errors.DecodeError
        Wrong length or magic.
    """
    from orchardmap.errors import DecodeError

    p = bytes(payload)
    if len(p) != PACKET_LEN:
        raise DecodeError(f"DIFOP packet has {len(p)} bytes, expected {PACKET_LEN}")
    if p[:8] != DIFOP_MAGIC:
        raise DecodeError("not a RoboSense DIFOP packet (magic bytes differ)")
    region = np.frombuffer(p, np.uint8, 48, 1165).astype(np.int64)
    flashed = not all(b in (0x00, 0xFF) for b in p[1165:1169])
    vertical = None
    if flashed:
        raw = (region[0::3] << 16) | (region[1::3] << 8) | region[2::3]
        v = raw * 1e-4
        v[:8] *= -1.0
        if np.all(np.abs(v) <= 90.0):
            vertical = v
    rm = p[300]
    return {
        "rpm": _rs.be16(p, 8),
        "fov_cdeg": (_rs.be16(p, 32), _rs.be16(p, 34)),
        "return_mode": _ECHO_NAMES.get(rm, "single"),
        "return_mode_byte": rm,
        "distance_resolution_m": distance_resolution_of_firmware(p[40:45]),
        "flashed": flashed,
        "vertical_deg": vertical,
        "horizontal_cdeg": np.zeros(LASERS, np.int32),
        "time_s": float(_rs.decode_ymd_s(np.frombuffer(p, np.uint8, 10, 303)[None, :])[0]),
        "gprmc": p[382:468].split(b"\x00", 1)[0].decode("ascii", "replace").strip(),
        "serial": p[292:298].hex(),
        "top_firmware": p[40:45].hex(),
        "bottom_firmware": p[45:50].hex(),
        "lidar_ip": ".".join(str(b) for b in p[10:14]),
        "msop_port": _rs.be16(p, 24),
        "difop_port": _rs.be16(p, 26),
    }


def header_time_s(fields: np.ndarray) -> np.ndarray:
    """UTC seconds of RS-16 MSOP headers from their (N, 10) YMD fields (read as UTC, timegm)."""
    return _rs.decode_ymd_s(fields)


def header_temperature_c(packet: np.ndarray) -> np.ndarray:
    """Header temperature in °C of (N, 1248) MSOP packets (resolution 0.0625 °C)."""
    pk = np.atleast_2d(packet)
    return _rs.decode_temperature_c(pk[:, 38], pk[:, 39])


MODEL = _rs.MechModel(
    name="rs16",
    msop_magic=MSOP_MAGIC,
    header_time_s=header_time_s,
    firing_us=FIRING_US,
    block_us=np.float32(55.5),
    rx_m=RX_M,
    resolution_m=0.005,
    min_range_m=0.4,
    max_range_m=230.0,
    echo_modes=_ECHO_NAMES,
    parse_difop=parse_difop,
    nominal_vertical_deg=NOMINAL_VERTICAL_DEG,
    single_blocks_are_sequence_pairs=True,
    dual_blocks_in_pairs=False,
)


class Rs16Decoder(_rs.RoboSenseDecoder):
    """Streaming RS-LiDAR-16 decoder: ``feed(time_s, payload) -> frames``, ``finish()``.

    Parameters
    ----------
    time_source : {"auto", "lidar", "host"}
        Point times from the MSOP header clock (UTC, PPS/GPRMC-synchronised units), or from the
        host capture time minus the packet's span (the first firing). ``auto`` (default) uses the
        lidar clock unless its median offset from the host clock over the first batch exceeds
        ``clock_tolerance_s`` (1 s). ``info["lidar_minus_host_s"]`` reports the median offset.
    min_range_m, max_range_m : float
        Range window (default 0.4–230 m, rs_driver's current RS-16 constants); raw 0 = no return.
    split_azimuth_deg : float
        A new frame starts at the first block whose azimuth crosses this angle (default 0).
    return_mode : {"auto", "single", "dual"}
        ``auto`` follows the DIFOP return-mode byte (single until a DIFOP is seen).
    distance_resolution_m : float, optional
        Override the DIFOP firmware rule (0.005 m without DIFOP).
    vertical_deg : (16,) float, optional
        Override the vertical-angle calibration (else DIFOP; else nominal with a warning).
    calibration_csv : path, optional
        rs_driver angle file (``vert,horiz`` degrees per line, truncated to 0.01° as the driver).
    batch_packets : int
        Packets decoded together (numpy batch); memory stays O(batch).
    wait_for_difop_packets : int
        Packets held back while waiting for the first DIFOP (sent once a second) before
        falling back to the nominal angles.

    Points are dense (no NaN placeholders), in packet, block, channel order. Fields ``packet``
    (0-based ordinal of every non-DIFOP datagram fed) and ``slot`` (block*32 + channel) trace
    each point to its packet. Packets with a wrong length, magic, block id or an azimuth over
    35999 are skipped and counted in ``stats``.

    ``stats``: ``packets``, ``decoded``, ``bad_length``, ``bad_magic``, ``bad_block_id``,
    ``bad_azimuth``, ``bad_time``, ``difop``, ``bad_difop``, ``points``, ``frames``.
    ``info``: ``sensor``, ``difop_present``, ``rpm`` (``rpm_assumed`` without DIFOP),
    ``return_mode``, ``dual``, ``fov_cdeg``, ``distance_resolution_m``, ``calibration_source``
    (difop | file | user | nominal), ``vertical_deg``, ``time_source``, ``lidar_minus_host_s``,
    ``temperature_c`` (last header), ``gprmc``, ``serial``, ``difop_time_s``, ``range_window_m``.

    Examples
    --------
    >>> dec = Rs16Decoder(vertical_deg=NOMINAL_VERTICAL_DEG, time_source="lidar")
    >>> az = (np.arange(24) * 40 % 36000).reshape(2, 12)
    >>> dist, inten = np.full((2, 12, 32), 2000), np.ones((2, 12, 32))
    >>> pk = encode_msop([1.7e9, 1.7e9 + 1.332e-3], az, dist, inten)
    >>> frames = [f for p in pk for f in dec.feed(None, p.tobytes())] + dec.finish()
    >>> [len(f) for f in frames], float(frames[0]["range_m"][0])
    ([768], 10.0)
    """

    def __init__(self, **options):
        super().__init__(MODEL, **options)
