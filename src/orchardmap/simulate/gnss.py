"""The simulated dual-antenna RTK receiver: error model and the NMEA stream it sends.

Epochs at ``rate_hz`` (10 Hz), aligned to whole tenths of a UTC second. Each epoch reports the
*main antenna* position (the vehicle-frame origin) plus error, and the main → slave bearing
(the vehicle heading plus ``heading_offset_deg``) plus error:

- position error: first-order Gauss–Markov per axis (σ ``sigma_h_m`` east and north,
  ``sigma_v_m`` up, correlation time ``tau_s``) plus white noise of a few millimetres;
- heading error: Gauss–Markov (σ ``sigma_heading_deg``) plus white noise;
- optional spans where the fix drops to RTK float (quality 5, decimetre errors growing as a
  random walk, heading noise × 4) or is lost (quality 0: empty position, no heading).

Sentences per epoch, in the order a receiver prints them over a 115200 baud serial line: GGA,
HDT (or TRA: heading and baseline pitch; roll 0, as a two-antenna baseline cannot see it; or
none: a single-antenna receiver), RMC,
VTG, and ZDA once a second. The host stamps each datagram a few milliseconds after its epoch
(solution latency plus the serial transmission time of the sentences before it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orchardmap.io import nmea_write
from orchardmap.simulate.frames import enu2geodetic, row2enu


@dataclass
class GnssParams:
    """RTK receiver model."""

    rate_hz: float = 10.0
    sigma_h_m: float = 0.012
    sigma_v_m: float = 0.025
    white_h_m: float = 0.003
    white_v_m: float = 0.005
    tau_s: float = 3.0
    sigma_heading_deg: float = 0.12
    white_heading_deg: float = 0.05
    tau_heading_s: float = 2.0
    sigma_pitch_deg: float = 0.3
    heading_sentence: str = "hdt"          # "hdt", "tra" or "none" (single antenna)
    #: With ``heading_sentence="none"``: white noise on each horizontal velocity component
    #: the course over ground is computed from (a receiver's Doppler velocity), m/s.
    sigma_velocity_m_s: float = 0.03
    geoid_sep_m: float = -9.0
    latency_s: float = 0.010
    baud: int = 115200
    #: Spans (start_s, end_s, quality) relative to the first epoch; quality 5 float, 0 lost.
    fix_spans: list = field(default_factory=list)

    def scale_errors(self, factor: float) -> None:
        """Multiply every error σ (position, heading, pitch; Gauss–Markov and white) by
        ``factor``: 0 gives a receiver that reports the truth. The random draws stay the same,
        so a drive keeps its bytes apart from the NMEA."""
        for name in ("sigma_h_m", "sigma_v_m", "white_h_m", "white_v_m", "sigma_heading_deg",
                     "white_heading_deg", "sigma_pitch_deg"):
            setattr(self, name, getattr(self, name) * factor)


def _gauss_markov(rng, n, dt, tau, sigma, dims):
    """First-order Gauss–Markov series (n, dims), stationary with standard deviation sigma."""
    phi = np.exp(-dt / tau)
    w = rng.normal(0.0, 1.0, (n, dims)) * (sigma * np.sqrt(1 - phi * phi))
    out = np.empty((n, dims))
    x = rng.normal(0.0, sigma, dims)
    for i in range(n):  # one step per GNSS epoch (10 Hz)
        if i:
            x = phi * x + w[i]
        out[i] = x
    return out


@dataclass
class GnssEpochs:
    """The receiver's reported epochs and their errors (ENU metres, degrees)."""

    time_s: np.ndarray
    quality: np.ndarray
    enu_true: np.ndarray
    enu_reported: np.ndarray
    heading_true_deg: np.ndarray
    heading_reported_deg: np.ndarray
    pitch_true_deg: np.ndarray
    pitch_reported_deg: np.ndarray
    speed_m_s: np.ndarray
    course_deg: np.ndarray
    satellites: np.ndarray
    hdop: np.ndarray


def make_epochs(grid, row_angle_deg: float, gp: GnssParams, rng: np.random.Generator,
                heading_offset_deg: float = 0.0) -> GnssEpochs:
    """Reported epochs over the pose grid's time span."""
    dt = 1.0 / gp.rate_hz
    first = np.ceil(grid.time_s[0] * gp.rate_hz) / gp.rate_hz
    n = int(np.floor((grid.time_s[-1] - first) * gp.rate_hz)) + 1
    t = np.round(first + np.arange(n) * dt, 6)
    q = grid.interp(t)
    enu = np.stack(row2enu(q["x"], q["y"], q["z"], row_angle_deg), axis=1)
    heading = (np.degrees(q["heading_row"]) + row_angle_deg + heading_offset_deg) % 360.0
    # Baseline pitch = vehicle pitch (the baseline lies on the vehicle's y axis).
    pitch = np.degrees(q["pitch"])
    err = _gauss_markov(rng, n, dt, gp.tau_s, 1.0, 3) * [gp.sigma_h_m, gp.sigma_h_m, gp.sigma_v_m]
    err += rng.normal(0.0, 1.0, (n, 3)) * [gp.white_h_m, gp.white_h_m, gp.white_v_m]
    herr = _gauss_markov(rng, n, dt, gp.tau_heading_s, gp.sigma_heading_deg, 1)[:, 0]
    herr += rng.normal(0.0, gp.white_heading_deg, n)
    perr = rng.normal(0.0, gp.sigma_pitch_deg, n)
    quality = np.full(n, 4, np.int64)
    rel = t - t[0]
    for start, end, qual in gp.fix_spans:
        m = (rel >= start) & (rel < end)
        quality[m] = int(qual)
        if qual == 5 and m.any():
            k = int(m.sum())
            walk = np.cumsum(rng.normal(0.0, 0.02, (k, 3)), axis=0) + rng.normal(0, 0.08, 3)
            err[m] += walk * [1.0, 1.0, 1.5]
            herr[m] *= 4.0
    spd = np.interp(t, grid.time_s, grid.speed_m_s)
    # Course over ground from the antenna's own motion.
    tp = np.clip(t + 0.05, grid.time_s[0], grid.time_s[-1])
    tm = np.clip(t - 0.05, grid.time_s[0], grid.time_s[-1])
    qp, qm = grid.interp(tp), grid.interp(tm)
    de, dn, _ = row2enu(qp["x"] - qm["x"], qp["y"] - qm["y"], 0.0, row_angle_deg)
    sats = np.clip(np.rint(19 + 3 * np.sin(rel / 97.0) + rng.normal(0, 0.4, n)), 8, 32)
    sats = sats.astype(np.int64)
    if gp.heading_sentence == "none":
        # a single antenna's course is all the heading there is: give it the receiver's
        # velocity noise (drawn last, and only here, so every other drive keeps its bytes)
        noise = rng.normal(0.0, gp.sigma_velocity_m_s, (2, n)) * np.maximum(tp - tm, 1e-9)
        de, dn = de + noise[0], dn + noise[1]
    course = np.degrees(np.arctan2(de, dn)) % 360.0
    course = np.where(spd > 0.05, course, np.nan)
    hdop = np.round(0.7 + 0.1 * np.sin(rel / 61.0), 1)
    return GnssEpochs(t, quality, enu, enu + err, heading, (heading + herr) % 360.0,
                      pitch, pitch + perr, spd, course, sats, hdop)


def nmea_records(ep: GnssEpochs, origin: tuple[float, float, float], gp: GnssParams,
                 rng: np.random.Generator) -> list[tuple[int, bytes]]:
    """(host time ns, sentence bytes) of every NMEA datagram, in time order."""
    lat, lon, h = enu2geodetic(ep.enu_reported[:, 0], ep.enu_reported[:, 1],
                               ep.enu_reported[:, 2], *origin)
    out: list[tuple[int, bytes]] = []
    byte_s = 10.0 / gp.baud
    last_course = None
    for i in range(ep.time_s.shape[0]):  # one iteration per 0.1 s epoch, not per point
        t = float(ep.time_s[i])
        qual = int(ep.quality[i])
        lost = qual == 0
        mode = {4: "R", 5: "F", 0: "N"}.get(qual, "D")
        sentences = []
        if lost:
            sentences.append(nmea_write.sentence("GN", "GGA", [
                nmea_write.format_time(t), None, None, None, None, 0, "00", "99.9",
                None, None, None, None, None, None]))
        else:
            sentences.append(nmea_write.gga(
                t, lat[i], lon[i], h[i] - gp.geoid_sep_m, gp.geoid_sep_m, qual,
                int(ep.satellites[i]), float(ep.hdop[i]), 1.0, 4))
            if gp.heading_sentence == "tra":
                sentences.append(nmea_write.tra(t, float(ep.heading_reported_deg[i]),
                                                float(ep.pitch_reported_deg[i]), 0.0, qual,
                                                int(ep.satellites[i]), 1.0, 4))
            elif gp.heading_sentence == "hdt":
                sentences.append(nmea_write.hdt(float(ep.heading_reported_deg[i])))
        course = None if not np.isfinite(ep.course_deg[i]) else float(ep.course_deg[i])
        if course is not None:
            last_course = course
        if lost:
            sentences.append(nmea_write.sentence("GN", "RMC", [
                nmea_write.format_time(t), "V", None, None, None, None, None, None,
                _ddmmyy(t), None, None, "N"]))
        else:
            spd = float(ep.speed_m_s[i]) + float(rng.normal(0, 0.01))
            spd = max(spd, 0.0)
            sentences.append(nmea_write.rmc(t, lat[i], lon[i], spd,
                                            course if course is not None else last_course,
                                            mode=mode))
            sentences.append(nmea_write.vtg(course if course is not None else last_course, spd,
                                            mode))
        if abs(t - round(t)) < 1e-6:
            sentences.append(nmea_write.zda(t))
        host = t + gp.latency_s + float(rng.uniform(0.0, 0.003))
        for s in sentences:
            data = s.encode("ascii")
            host += len(data) * byte_s
            out.append((int(round(host * 1e9)), data))
    return out


def _ddmmyy(t: float) -> str:
    import datetime as dt

    d = dt.datetime.fromtimestamp(t, tz=dt.UTC)
    return d.strftime("%d%m%y")


def gprmc_for_difop(t: float, lat: float, lon: float) -> str:
    """The $GPRMC line a PPS/GPS-synced RS-16 copies into its DIFOP."""
    return nmea_write.rmc(t, lat, lon, 0.0, None, talker="GP", minute_decimals=4).strip()
