"""The simulated RS-16: firing times and azimuths, beam directions, returns, MSOP packets.

Every ray is cast along exactly the direction, from exactly the point and at exactly the time
that the project's decoder reconstructs for its slot: block azimuths come from the rotor phase
(600 rpm), slot azimuths and firing offsets from :func:`orchardmap.sensors.rs16.slot_azimuth_time`
(integer 0.01°, the driver's interpolation), vertical angles are the ones the DIFOP carries
(0.0001°), and the beam leaves the lens centre ``RX·(cosα, −sinα, 0)``. A decoded return is
therefore ``RX·(cosα, −sinα, 0) + d·(cosω cosα, −cosω sinα, sinω)`` with ``d`` the simulated
range quantised to the wire resolution: noise-free, decoded xyz lie within 1 mm of the simulated
return (float32 arithmetic) and within resolution/2 (+1 mm) of the true surface hit.

Ranging noise is Gaussian (``range_sigma_m``, 2 cm by default: the RS-16's "±2 cm"), intensity
follows the material reflectivity and the incidence angle, and weak echoes (grazing, far) drop out
with a probability from a simple link budget. Dual return traces two halves of the footprint;
echoes closer than ``echo_separation_m`` merge, the stronger goes to channels 0–15.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orchardmap.sensors import rs16
from orchardmap.simulate.orchard import (
    LABEL_CANOPY,
    LABEL_GROUND,
    LABEL_NONE,
    LABEL_TRUNK,
    LABEL_WEED,
)
from orchardmap.simulate.raycast import cast_rays
from orchardmap.simulate.vehicle import lidar_rays_to_row

#: A real unit's calibrated vertical angles (ROS driver's rs_lidar_16 angle.csv), degrees.
CALIBRATED_VERTICAL_DEG = np.array([
    -14.9994, -12.9766, -10.9894, -8.9750, -6.9734, -4.9900, -2.9946, -0.9918,
    14.9860, 12.9630, 10.9756, 8.9960, 6.9945, 5.0113, 2.9803, 1.0133,
])

#: Material reflectivity (0..1) by label.
REFLECTIVITY = {LABEL_GROUND: 0.22, LABEL_TRUNK: 0.30, LABEL_CANOPY: 0.45, LABEL_WEED: 0.50}
#: The same indexed by label (0 for no return).
_REFLECTIVITY_BY_LABEL = np.zeros(max(REFLECTIVITY) + 1)
_REFLECTIVITY_BY_LABEL[list(REFLECTIVITY)] = list(REFLECTIVITY.values())


@dataclass
class LidarParams:
    """RS-16 settings."""

    rpm: int = 600
    return_mode: str = "single"           # "single" (strongest) or "dual"
    calibration: str = "calibrated"       # "calibrated" (DIFOP table) or "nominal"
    range_sigma_m: float = 0.02
    distance_resolution_m: float = 0.005
    min_range_m: float = 0.4
    max_range_m: float = 150.0
    echo_separation_m: float = 0.6
    temperature_c: float = 38.0
    difop_period_s: float = 1.0
    phase0_deg: float = 137.0
    host_latency_s: float = 0.00012
    host_jitter_s: float = 0.00003
    extras: dict = field(default_factory=dict)

    @property
    def dual(self) -> bool:
        return self.return_mode == "dual"

    @property
    def packet_period_us(self) -> int:
        """Packet spacing in µs: 12 blocks of 111 µs (single) or 55.5 µs (dual)."""
        return 666 if self.dual else 1332

    def vertical_deg(self) -> np.ndarray:
        """Vertical angles as the decoder will have them (DIFOP resolution 0.0001°)."""
        v = CALIBRATED_VERTICAL_DEG if self.calibration == "calibrated" \
            else rs16.NOMINAL_VERTICAL_DEG
        return np.sign(v) * np.rint(np.abs(v) * 1e4) / 1e4

    def difop_vertical_deg(self):
        """What the DIFOP carries: the table in use (calibrated or nominal)."""
        return self.vertical_deg()


def block_azimuths(block_time_s: np.ndarray, t0_s: float, lp: LidarParams) -> np.ndarray:
    """Encoder azimuth (0.01°, 0..35999) of each block from the rotor phase at its start."""
    rev_per_s = lp.rpm / 60.0
    phase_cdeg = lp.phase0_deg * 100.0 + 36000.0 * rev_per_s * (block_time_s - t0_s)
    return (np.rint(phase_cdeg).astype(np.int64) % 36000).astype(np.int64)


def packet_geometry(k: np.ndarray, t0_us: int, lp: LidarParams):
    """Header times (int µs), block azimuths (P, 12), slot azimuths and firing times (P, 12, 32)."""
    k = np.asarray(k, np.int64)
    t_us = t0_us + k * lp.packet_period_us
    block_step_s = rs16.SEQUENCE_S if lp.dual else 2 * rs16.SEQUENCE_S
    bt = t_us[:, None] * 1e-6 + np.arange(12) * block_step_s
    az = block_azimuths(bt, t0_us * 1e-6, lp)
    az_slot, off = rs16.slot_azimuth_time(az, dual=lp.dual, rpm=lp.rpm)
    fire_s = t_us[:, None, None] * 1e-6 + off
    return t_us, az, az_slot, fire_s


_AZ = np.radians(np.arange(36000) * 0.01)
_COS_AZ, _SIN_AZ = np.cos(_AZ), np.sin(_AZ)
del _AZ


def lidar_rays(az_slot: np.ndarray, lasers: np.ndarray, vertical_deg: np.ndarray):
    """Beam origins (lens centre) and unit directions in the LiDAR frame, (N, 3) each.

    Azimuths are integer 0.01° (any value; taken modulo 360°), trig in double precision.
    """
    idx = np.mod(az_slot, 36000)
    ca, sa = _COS_AZ[idx], _SIN_AZ[idx]
    w = np.radians(vertical_deg)
    cw, sw = np.cos(w)[lasers], np.sin(w)[lasers]
    origin = np.stack([rs16.RX_M * ca, -rs16.RX_M * sa, np.zeros_like(ca)], axis=-1)
    direction = np.stack([cw * ca, -cw * sa, sw], axis=-1)
    return origin, direction


@dataclass
class PacketBatch:
    """Simulated MSOP packets and their truth."""

    header_us: np.ndarray     # (P,) int64 UTC µs of each packet's first firing
    host_ns: np.ndarray       # (P,) int64 host capture time
    payload: np.ndarray       # (P, 1248) uint8
    labels: np.ndarray        # (P, 384) uint8
    owner: np.ndarray         # (P, 384) int32: slot of the tree (-1 none)
    truth_range_m: np.ndarray  # (P, 384) float64: noise-free range of the return (NaN none)


def simulate_packets(k: np.ndarray, t0_us: int, lp: LidarParams, orchard, grid, mount,
                     rng: np.random.Generator, *, noise: bool = True) -> PacketBatch:
    """Cast every firing of packets ``k`` and encode them as MSOP packets.

    Parameters
    ----------
    k : (P,) int
        Packet ordinals (packet k's header time is ``t0_us + k * packet_period_us``).
    orchard, grid, mount
        The scene (:class:`~orchardmap.simulate.orchard.Orchard`), the true pose grid
        (:class:`~orchardmap.simulate.vehicle.PoseGrid`) and the LiDAR mount.
    noise : bool
        False: no ranging noise and no drop-outs (for checking the geometry).
    """
    t_us, az, az_slot, fire_s = packet_geometry(k, t0_us, lp)
    p = t_us.shape[0]
    vert = lp.vertical_deg()
    chans = 16 if lp.dual else 32
    az_c = az_slot[:, :, :chans].reshape(-1)
    fire_c = fire_s[:, :, :chans].reshape(-1)
    lasers = np.tile(np.arange(chans) % 16, p * 12)
    o_l, u_l = lidar_rays(az_c, lasers, vert)
    origin, direction = lidar_rays_to_row(grid, mount, fire_c, o_l, u_l)
    sub = 2 if lp.dual else 1
    res = cast_rays(orchard, origin, direction, rng, sub_beams=sub)

    t = res.t
    label = res.label
    refl = _REFLECTIVITY_BY_LABEL[label]
    cos = np.clip(res.cos_incidence, 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        strength = refl * (0.3 + 0.7 * cos) * np.minimum(1.0, (20.0 / t) ** 2)
        snr = refl * cos * (40.0 / t) ** 2
    if lp.dual:
        strength = strength * 0.6
    if noise:
        detect = rng.random(t.shape) < 1.0 - np.exp(-snr / 0.01)
        measured = t + rng.normal(0.0, lp.range_sigma_m, t.shape)
        inten = strength * 255.0 * (1.0 + rng.normal(0.0, 0.08, t.shape))
    else:
        detect = np.isfinite(t)
        measured = t.copy()
        inten = strength * 255.0
    ok = detect & np.isfinite(t) & (measured >= lp.min_range_m) & (measured <= lp.max_range_m)
    owner = np.where(ok, res.owner, -1)
    truth = np.where(ok, t, np.nan)

    if lp.dual:
        # Two echoes per firing: merge when too close, the stronger one first.
        a_ok, b_ok = ok[:, 0], ok[:, 1]
        with np.errstate(invalid="ignore"):
            sep = np.abs(measured[:, 0] - measured[:, 1])
        close = a_ok & b_ok & (sep < lp.echo_separation_m)
        # A merged echo keeps the nearer (first) stop with the combined strength.
        first_is_a = np.where(close, t[:, 0] <= t[:, 1], inten[:, 0] >= inten[:, 1])
        first_is_a = np.where(a_ok & ~b_ok, True, np.where(b_ok & ~a_ok, False, first_is_a))
        inten = np.where(close[:, None], (inten[:, 0] + inten[:, 1])[:, None] / 1.2, inten)
        ok = ok.copy()
        ok[close] = np.where(first_is_a[close, None], [True, False], [False, True])
        order = np.where(first_is_a[:, None], [0, 1], [1, 0])
        rows = np.arange(t.shape[0])[:, None]
        measured, inten, label, owner, truth, ok = (
            a[rows, order] for a in (measured, inten, label, owner, truth, ok))
        # Slot order in a dual block: first echoes (channels 0..15), then second (16..31).
        def per_slot(a):
            a = a.reshape(p, 12, 16, 2)
            return np.concatenate([a[..., 0], a[..., 1]], axis=2).reshape(p, 384)
    else:
        def per_slot(a):
            return a.reshape(p, 384)

    raw = np.where(ok, np.rint(measured / lp.distance_resolution_m), 0).astype(np.int64)
    raw = np.clip(raw, 0, 0xFFFF)
    inten_u8 = np.where(ok, np.clip(np.rint(inten), 1, 255), 0).astype(np.uint8)
    label = np.where(ok, label, LABEL_NONE).astype(np.uint8)
    owner = np.where(ok, owner, -1)
    truth = np.where(ok, truth, np.nan)
    raw_s = per_slot(raw)
    payload = rs16.encode_msop(t_us * 1e-6, az, raw_s.reshape(p, 12, 32),
                               per_slot(inten_u8).reshape(p, 12, 32),
                               temperature_c=lp.temperature_c)
    # Host capture: the packet leaves after its last firing, plus latency and jitter.
    span_us = lp.packet_period_us
    jitter = rng.exponential(lp.host_jitter_s, p) if noise else np.zeros(p)
    host_ns = (t_us + span_us) * 1000 + np.rint((lp.host_latency_s + jitter) * 1e9).astype(np.int64)
    return PacketBatch(header_us=t_us, host_ns=host_ns, payload=payload,
                       labels=per_slot(label), owner=per_slot(owner).astype(np.int32),
                       truth_range_m=per_slot(truth))


__all__ = [
    "CALIBRATED_VERTICAL_DEG",
    "LidarParams",
    "PacketBatch",
    "block_azimuths",
    "lidar_rays",
    "packet_geometry",
    "simulate_packets",
    "LABEL_CANOPY",
    "LABEL_GROUND",
    "LABEL_TRUNK",
    "LABEL_WEED",
]
