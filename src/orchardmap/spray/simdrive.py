"""A sprayer drive over a simulated orchard, played to ``orchardmap spray`` over loopback.

:func:`make_drive` lays the sprayer's true path in the simulator's row frame: a serpentine over
the alleys (the centre lines between the true rows), each straight pass from ``margin_m``
before the first crown to ``margin_m`` past the last one, joined by half-circle headland turns
at 1 m/s. Speeds: ``"constant"`` (the plan's speed everywhere) or ``"varied"`` (targets stepping
through 0.8–2 m/s along the passes, accelerations ≤ 0.5 m/s², and one stop of 3 s in the
canopy). One fix dropout (GGA quality 0, no position, for ``dropout_s``) over the canopy.

:class:`SimReceiver` is the receiver: a pseudo-terminal (``tty:`` to ``spray``, as a serial
receiver on the sprayer) that a thread writes GGA, HDT, RMC and VTG into at 10 Hz, the
positions with their own RTK error (Gauss–Markov, σ 12 mm, τ 3 s, plus 3 mm white; heading
σ 0.12° plus 0.05° white), written 10 ms after each epoch on the monotonic clock.

:class:`ValveListener` is the valve board: a UDP socket on 127.0.0.1 that keeps every message
with its arrival time (monotonic s); it stops by itself (0.2 s timeouts, a stop event).

Times: ``t_s`` of the drive is seconds from its start (``t0`` on the monotonic clock, set when
the receiver starts); positions are the main antenna, metres in the simulator's row frame
(``x`` across the rows, ``y`` along them), heading in degrees from the row direction +y.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from orchardmap.io import nmea_write

__all__ = ["Drive", "make_drive", "SimReceiver", "ValveListener", "true_rows"]

DT_S = 0.01
"""Time step of the drive's true path (s)."""

VARIED_SPEEDS_M_S = (1.2, 0.8, 2.0, 1.0, 1.6, 2.0, 0.8, 1.4)
"""Target speeds of the ``varied`` drive, one per stretch of the passes (cycled)."""

_ACCEL_M_S2 = 0.5
_TURN_SPEED_M_S = 1.0
_STOP_S = 3.0


@dataclass
class Drive:
    """The sprayer's true path, sampled every :data:`DT_S`.

    Attributes
    ----------
    t_s, x_m, y_m, heading_row_deg, speed_m_s : ndarray (K,)
        Time from the start, antenna position (sim row frame), heading from +y (degrees,
        clockwise), ground speed.
    alley : ndarray (K,) int
        The alley being driven (−1 in a turn).
    alleys_x_m : ndarray (A,)
        The true alley centre lines' x.
    dropout_s : (float, float)
        The fix dropout's start and end (drive time).
    stop_s : (float, float) or None
        When the sprayer stood still (speed 0).
    """

    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_row_deg: np.ndarray
    speed_m_s: np.ndarray
    alley: np.ndarray
    alleys_x_m: np.ndarray
    dropout_s: tuple[float, float]
    stop_s: tuple[float, float] | None
    speeds: str = "constant"
    meta: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def at(self, t_s) -> dict:
        """Position, heading and speed at drive times ``t_s`` (linear interpolation)."""
        t = np.asarray(t_s, np.float64)
        h = np.unwrap(np.radians(self.heading_row_deg))
        return {"x": np.interp(t, self.t_s, self.x_m), "y": np.interp(t, self.t_s, self.y_m),
                "heading_row_deg": np.degrees(np.interp(t, self.t_s, h)) % 360.0,
                "speed": np.interp(t, self.t_s, self.speed_m_s)}


def true_rows(truth: dict) -> np.ndarray:
    """Row centre lines' x (sim row frame, m), in row order: the median trunk x of each row."""
    rows = sorted({int(t["row"]) for t in truth["trees"]})
    return np.array([np.median([float(t["x_row"]) for t in truth["trees"]
                                if int(t["row"]) == r]) for r in rows])


def _canopy_y(truth: dict) -> tuple[float, float]:
    lo, hi = math.inf, -math.inf
    for t in truth["trees"]:
        c = t.get("crown")
        if t.get("present", True) and c:
            lo = min(lo, c["centre_row"][1] - c["semi_axes_m"][1])
            hi = max(hi, c["centre_row"][1] + c["semi_axes_m"][1])
    if not math.isfinite(lo):
        from orchardmap.errors import InputError

        raise InputError("truth.json has no standing tree with a crown")
    return lo, hi


def make_drive(truth: dict, *, speeds: str = "constant", v_plan_m_s: float = 1.2,
               alleys: int | None = None, margin_m: float = 4.0, dropout_s: float = 2.5
               ) -> Drive:
    """The sprayer's true path over the orchard in ``truth`` (see the module notes).

    ``alleys``: drive only the first so many alleys (a short drive for tests).
    """
    from orchardmap.errors import InputError

    if speeds not in ("constant", "varied"):
        raise InputError(f"--speeds {speeds!r}: use constant or varied")
    rows_x = true_rows(truth)
    if rows_x.size < 2:
        raise InputError("the simulated orchard needs at least two rows for an alley")
    ax = (rows_x[1:] + rows_x[:-1]) / 2.0
    if alleys is not None:
        ax = ax[:max(1, int(alleys))]
    y_lo, y_hi = _canopy_y(truth)
    ys, ye = y_lo - margin_m, y_hi + margin_m
    # the path as a dense polyline (5 mm apart) with its pass index (-1 on turns)
    pts, tag = [], []
    step = 0.005
    n_straight = int(math.ceil((ye - ys) / step)) + 1
    for a, x in enumerate(ax):
        fwd = a % 2 == 0
        yy = np.linspace(ys, ye, n_straight) if fwd else np.linspace(ye, ys, n_straight)
        pts.append(np.column_stack([np.full(n_straight, x), yy]))
        tag.append(np.full(n_straight, a))
        if a + 1 < ax.size:
            r = (ax[a + 1] - x) / 2.0
            n_arc = int(math.ceil(math.pi * r / step))
            phi = np.linspace(0.0, math.pi, n_arc + 2)[1:-1]
            cx = x + r
            cy = ye if fwd else ys
            sgn = 1.0 if fwd else -1.0
            pts.append(np.column_stack([cx - r * np.cos(phi), cy + sgn * r * np.sin(phi)]))
            tag.append(np.full(phi.size, -1))
    p = np.concatenate(pts)
    tags = np.concatenate(tag)
    seg = np.hypot(*np.diff(p, axis=0).T)
    s_path = np.concatenate([[0.0], np.cumsum(seg)])
    pass_len = ye - ys
    straight = tags >= 0
    # distance along the straight passes only (for the speed schedule and the events)
    s_str = np.concatenate([[0.0], np.cumsum(seg * straight[1:])])
    total_str = float(s_str[-1])
    n_pass = ax.size
    # events: the stop and the dropout over the canopy (a pass's middle), on straights
    stop_pass, drop_pass = (0, 0) if n_pass == 1 else (min(1, n_pass - 1), n_pass - 1)
    frac_c = (y_lo + 0.5 * (y_hi - y_lo) - ys) / pass_len
    s_stop = (stop_pass + min(0.95, frac_c + 0.25 * (y_hi - y_lo) / pass_len)) * pass_len
    s_drop = (drop_pass + frac_c - 0.15 * (y_hi - y_lo) / pass_len) * pass_len
    # integrate the speed schedule
    v = v_plan_m_s if speeds == "constant" else VARIED_SPEEDS_M_S[0]
    s = 0.0
    t_list, s_list, v_list = [0.0], [0.0], [v]
    stopped_at = None
    stop_span = None
    stretch = total_str / (2 * n_pass + 1)
    k = 0
    path_end = float(s_path[-1])
    while s < path_end:
        k += 1
        i = min(int(np.searchsorted(s_path, s, side="right")) - 1, s_path.size - 1)
        on_straight = straight[i]
        ss = float(s_str[i])
        if speeds == "constant":
            target = v_plan_m_s
        elif not on_straight:
            target = _TURN_SPEED_M_S
        else:
            target = VARIED_SPEEDS_M_S[int(ss / stretch) % len(VARIED_SPEEDS_M_S)]
        if speeds == "varied" and stop_span is None:
            # brake so as to stand still at s_stop
            d_left = s_stop - ss if on_straight else math.inf
            if 0.0 <= d_left < v * v / (2 * _ACCEL_M_S2) + 0.02 or (d_left < 0 and v > 0):
                target = 0.0
            if stopped_at is None and v <= 1e-9 and ss >= s_stop - 0.5:
                stopped_at = k * DT_S
            if stopped_at is not None:
                target = 0.0
                if k * DT_S - stopped_at >= _STOP_S:
                    stop_span = (stopped_at, k * DT_S)
        dv = float(np.clip(target - v, -_ACCEL_M_S2 * DT_S, _ACCEL_M_S2 * DT_S))
        v_new = max(v + dv, 0.0)
        s += 0.5 * (v + v_new) * DT_S
        v = v_new
        t_list.append(k * DT_S)
        s_list.append(min(s, path_end))
        v_list.append(v)
        if k > 10_000_000:  # a drive of more than a day: a bad truth
            raise InputError("the simulated drive does not end")
    t = np.asarray(t_list)
    sd = np.asarray(s_list)
    x = np.interp(sd, s_path, p[:, 0])
    y = np.interp(sd, s_path, p[:, 1])
    # heading from the path's direction (ahead 5 cm), sim row frame: clockwise from +y
    sa = np.minimum(sd + 0.05, path_end)
    sb = np.maximum(sa - 0.1, 0.0)
    dx = np.interp(sa, s_path, p[:, 0]) - np.interp(sb, s_path, p[:, 0])
    dy = np.interp(sa, s_path, p[:, 1]) - np.interp(sb, s_path, p[:, 1])
    hdg = np.degrees(np.arctan2(dx, dy)) % 360.0
    idx = np.clip(np.searchsorted(s_path, sd, side="right") - 1, 0, tags.size - 1)
    # the dropout's time: when the antenna passes s_drop on the straights
    s_str_t = np.interp(sd, s_path, s_str)
    t_drop = float(np.interp(s_drop, s_str_t, t))
    return Drive(t, x, y, hdg, np.asarray(v_list), tags[idx], ax,
                 (t_drop, t_drop + float(dropout_s)), stop_span, speeds,
                 {"v_plan_m_s": v_plan_m_s, "margin_m": margin_m, "y_canopy_m": [y_lo, y_hi]})


def _gauss_markov(rng, n, dt, tau, sigma, dims):
    phi = math.exp(-dt / tau)
    w = rng.normal(0.0, sigma * math.sqrt(1 - phi * phi), (n, dims))
    out = np.empty((n, dims))
    x = rng.normal(0.0, sigma, dims)
    for i in range(n):  # one step per 10 Hz epoch
        if i:
            x = phi * x + w[i]
        out[i] = x
    return out


class SimReceiver:
    """The drive's RTK receiver behind a pseudo-terminal (see the module notes).

    Parameters
    ----------
    drive : Drive
    truth : dict
        The simulated orchard (``origin``, ``row_angle_deg``).
    seed : int
        The receiver's own error draw.
    rate_hz : float
        Epochs per second.
    """

    def __init__(self, drive: Drive, truth: dict, *, seed: int = 12, rate_hz: float = 10.0,
                 latency_s: float = 0.010) -> None:
        self.drive = drive
        self.rate_hz = rate_hz
        self.latency_s = latency_s
        rng = np.random.default_rng(seed)
        n = int(drive.duration_s * rate_hz) + 1
        self.epoch_s = np.arange(n) / rate_hz
        err = _gauss_markov(rng, n, 1 / rate_hz, 3.0, 0.012, 2)
        err += rng.normal(0.0, 0.003, (n, 2))
        herr = _gauss_markov(rng, n, 1 / rate_hz, 2.0, 0.12, 1)[:, 0]
        herr += rng.normal(0.0, 0.05, n)
        theta = float(truth["row_angle_deg"])
        o = truth["origin"]
        # the error is east/north; the row frame is rotated by theta
        c, s_ = math.cos(math.radians(theta)), math.sin(math.radians(theta))
        ex, ny = err[:, 0], err[:, 1]
        dx = c * ex - s_ * ny
        dy = s_ * ex + c * ny
        self._err = (dx, dy, herr, rng.normal(0.0, 0.01, n))
        self._theta, self._origin = theta, o
        self.lat_deg, self.lon_deg = np.zeros(n), np.zeros(n)
        self.heading_deg, self.course_deg, self.speed_m_s = np.zeros(n), np.zeros(n), np.zeros(n)
        self.measured_s = self.epoch_s.copy()  # drive time each epoch's solution is for
        self._solve(np.arange(n), self.epoch_s)
        self.quality = np.full(n, 4)
        d0, d1 = drive.dropout_s
        self.quality[(self.epoch_s >= d0) & (self.epoch_s < d1)] = 0
        self.h_m = float(o["h"])
        self.t0 = math.nan  # monotonic start, set by start()
        self.t0_utc = math.nan
        self.written_utc = np.full(n, np.nan)  # host UTC time each epoch was written
        self.late_s = np.full(n, np.nan)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.pty = None

    def _solve(self, i: np.ndarray, t_s: np.ndarray) -> None:
        """Epochs ``i``'s solutions for the drive at ``t_s`` (s), with their own errors."""
        from orchardmap.geo.frames import row2geodetic

        dx, dy, herr, verr = (e[i] for e in self._err)
        q = self.drive.at(t_s)
        o, theta = self._origin, self._theta
        lat, lon, _ = row2geodetic(q["x"] + dx, q["y"] + dy, np.zeros(len(i)), o["lat"],
                                   o["lon"], o["h"], theta)
        self.lat_deg[i], self.lon_deg[i] = np.asarray(lat), np.asarray(lon)
        self.heading_deg[i] = (q["heading_row_deg"] + theta + herr) % 360.0
        self.course_deg[i] = (q["heading_row_deg"] + theta) % 360.0
        self.speed_m_s[i] = np.maximum(q["speed"] + verr, 0.0)
        self.measured_s[i] = t_s

    def __enter__(self) -> SimReceiver:
        from orchardmap.record.replay import NmeaPty

        self.pty = NmeaPty()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
        if self.pty is not None:
            self.pty.unplug()

    @property
    def path(self) -> str:
        return self.pty.path

    def start(self, delay_s: float = 0.3) -> None:
        """Start writing; the drive begins ``delay_s`` from now (the loop starts meanwhile)."""
        self.t0 = time.monotonic() + delay_s
        self.t0_utc = time.time() + delay_s
        self._thread = threading.Thread(target=self._run, name="sim-receiver", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def sentences(self, i: int, utc_s: float) -> list[str]:
        """The NMEA of epoch ``i`` (receiver time ``utc_s``)."""
        if self.quality[i] == 0:
            return [nmea_write.sentence("GN", "GGA", [nmea_write.format_time(utc_s), None, None,
                                                      None, None, 0, "00", "99.9", None, None,
                                                      None, None, None, None]),
                    nmea_write.sentence("GN", "RMC", [nmea_write.format_time(utc_s), "V",
                                                      None, None, None, None, None, None,
                                                      None, None, None, "N"])]
        lat, lon = float(self.lat_deg[i]), float(self.lon_deg[i])
        v = float(self.speed_m_s[i])
        cog = float(self.course_deg[i])
        return [nmea_write.gga(utc_s, lat, lon, self.h_m + 9.0, -9.0, 4, 20, 0.7, 1.0, 1),
                nmea_write.hdt(float(self.heading_deg[i])),
                nmea_write.rmc(utc_s, lat, lon, v, cog),
                nmea_write.vtg(cog, v)]

    def _run(self) -> None:
        for i, te in enumerate(self.epoch_s):
            due = self.t0 + te + self.latency_s
            wait = due - time.monotonic()
            if wait > 0 and self._stop.wait(wait):
                return
            if self._stop.is_set():
                return
            late = time.monotonic() - due
            self.late_s[i] = late
            self.written_utc[i] = time.time()
            if late > 1e-3:
                # this thread woke late (a loaded computer): the solution is the drive's when
                # it is written, as a receiver's own clock would make it, not one that is
                # late by this thread's scheduling (the loop would put the sprayer behind)
                te = te + late
                self._solve(np.array([i]), np.array([te]))
            for s in self.sentences(i, self.t0_utc + te):
                self.pty.write(s.encode("ascii"))


_SO_TIMESTAMPNS = 35  # Linux; SCM_TIMESTAMPNS is the same number


def _real_to_mono() -> float:
    """``time.time() - time.monotonic()`` (s), from a try whose two monotonic readings around
    the UTC one are within 20 µs (not interrupted between them)."""
    best = math.inf
    for _ in range(20):
        a = time.monotonic()
        r = time.time()
        b = time.monotonic()
        if b - a < 2e-5:
            return r - 0.5 * (a + b)
        best = min(best, r - b)
    return best


class ValveListener:
    """UDP valve board on 127.0.0.1 (an ephemeral port): every message with its arrival time.

    ``messages``: list of ``(monotonic_s, decoded dict)``; bad datagrams are counted in ``bad``.
    """

    def __init__(self, fmt: str = "json") -> None:
        self.fmt = fmt
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        # the kernel's receive time of each datagram (SO_TIMESTAMPNS, Linux): this thread,
        # woken late on a loaded computer, would stamp the messages late
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            self._kernel_time = True
        except OSError:
            self._kernel_time = False
        self._real_to_mono = _real_to_mono()
        self.messages: list[tuple[float, dict]] = []
        self.bad = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="valve-listener", daemon=True)

    def __enter__(self) -> ValveListener:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def _run(self) -> None:
        from orchardmap.errors import InputError
        from orchardmap.spray import protocol

        dec = protocol.decode_json if self.fmt == "json" else protocol.decode_binary
        while not self._stop.is_set():
            try:
                data, anc, _, _ = self.sock.recvmsg(65536, socket.CMSG_SPACE(16))
            except TimeoutError:
                continue
            except OSError:
                return
            t = time.monotonic()
            for level, kind, raw in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(raw) >= 16:
                    sec, ns = struct.unpack_from("qq", raw)
                    t = sec + ns * 1e-9 - self._real_to_mono
            try:
                self.messages.append((t, dec(data)))
            except InputError:
                self.bad += 1
