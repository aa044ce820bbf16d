"""One control step: the receiver's latest state in, the valve command out, fail-safe.

:class:`Controller.step` is called at the loop's fixed rate with the newest
:class:`ReceiverState` (or ``None`` when nothing was ever received) and the loop's clock. It

1. extrapolates the antenna along its heading at its speed from the instant the fix was
   received to now (the fix's age); :meth:`Prescription.rates_at` then leads by the sprayer's
   latency, so the command is for the canopy the nozzles reach when it takes effect;
2. applies the fail-safe rules, in this order (the first that holds names the reason):

   ========== ==============================================================================
   ``silent`` no receiver state for longer than ``hold_s`` → off
   ``jump``   a position more than ``jump_m`` beyond where the last one predicts, or the
              receiver's time going backwards → the safe state for ``hold_s``, reported once
   ``fix``    no RTK-fixed solution (quality 4) for longer than ``hold_s`` → the safe state
              (off by default), with a warning; inside ``hold_s`` the last fixed solution is
              extrapolated
   ``stopped`` speed below ``min_speed_m_s`` → off
   ``outside`` the antenna outside the prescription's block (plus ``margin_m``) → off
   ========== ==============================================================================

   and resumes by itself on the first cycle where none holds. ``plan`` is the reason when the
   plan itself says off (a gap, a turn at the headland).

A warning is emitted once when a condition starts (not every cycle; silence before the
first solution is the start, not a fault) and once, as info, when it
ends, through ``on_event(level, message)``.

Times are seconds on the loop's clock (monotonic); ``time_s`` of a command is the host's UTC
POSIX time the loop passes in.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ReceiverState", "Command", "Controller", "RTK_FIXED", "REASONS"]

RTK_FIXED = 4
"""GGA fix quality of an RTK-fixed solution."""

REASONS = ("plan", "silent", "jump", "fix", "stopped", "outside")
"""Why a command is off (``""`` when it sprays)."""

_A = 6378137.0
_E2 = 6.69437999014e-3


@dataclass(frozen=True, slots=True)
class ReceiverState:
    """The receiver's latest solution.

    Attributes
    ----------
    t_s : float
        Loop clock (monotonic s) when the solution's last sentence arrived.
    time_s : float
        Receiver time of the solution (UTC seconds of day or POSIX s; only its differences
        are used, a wrap at midnight is allowed).
    lat_deg, lon_deg : float
        Main antenna, WGS-84 degrees.
    heading_deg : float
        Vehicle heading, degrees clockwise from true north.
    speed_m_s : float
        Ground speed, m/s.
    fix_quality : int
        GGA fix quality (0 none, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float …).
    """

    t_s: float
    time_s: float
    lat_deg: float
    lon_deg: float
    heading_deg: float
    speed_m_s: float
    fix_quality: int


@dataclass(slots=True)
class Command:
    """One valve command and what it was for.

    ``flow_l_min`` (S,) is per nozzle in the sprayer file's order (sides × nozzles, lowest
    first); ``on`` is true when any nozzle sprays. ``lat_deg``/``lon_deg`` is the antenna
    position the command was computed for (extrapolated to the time it takes effect, NaN when
    unknown), ``lead_s`` how far ahead of its fix that is (fix age + latency, s),
    ``fix_quality`` the receiver's (-1 when silent), ``reason`` why it is off (:data:`REASONS`,
    ``""`` when spraying).
    """

    time_s: float
    seq: int
    flow_l_min: np.ndarray
    on: bool
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    heading_deg: float = math.nan
    speed_m_s: float = math.nan
    fix_quality: int = -1
    lead_s: float = math.nan
    reason: str = ""


def offset_latlon(lat_deg: float, lon_deg: float, heading_deg: float, dist_m: float
                  ) -> tuple[float, float]:
    """Move ``dist_m`` metres along ``heading_deg`` from a WGS-84 point (local ellipsoid radii;
    exact to well under a millimetre over the few metres a control step extrapolates)."""
    if dist_m == 0.0:
        return lat_deg, lon_deg
    phi = math.radians(lat_deg)
    s2 = math.sin(phi) ** 2
    w = math.sqrt(1.0 - _E2 * s2)
    m_rad = _A * (1.0 - _E2) / w ** 3  # meridian radius
    n_rad = _A / w  # prime vertical radius
    h = math.radians(heading_deg)
    dlat = dist_m * math.cos(h) / m_rad
    dlon = dist_m * math.sin(h) / (n_rad * math.cos(phi))
    return lat_deg + math.degrees(dlat), lon_deg + math.degrees(dlon)


def distance_m(lat0: float, lon0: float, lat1: float, lon1: float) -> float:
    """Local flat-earth distance between two close WGS-84 points (m)."""
    phi = math.radians(0.5 * (lat0 + lat1))
    s2 = math.sin(phi) ** 2
    w = math.sqrt(1.0 - _E2 * s2)
    dn = math.radians(lat1 - lat0) * _A * (1.0 - _E2) / w ** 3
    de = math.radians(lon1 - lon0) * _A / w * math.cos(phi)
    return math.hypot(dn, de)


@dataclass
class Controller:
    """The control step (see the module notes).

    Parameters
    ----------
    rx : Prescription
        The loaded prescription (``rates_at``, ``to_row``, the block's bounds).
    rate_hz : float
        Command rate; a command is held ``1 / rate_hz`` s: the lookup takes the plan's flow
        at the middle of the canopy passed in that time.
    hold_s : float
        How long a lost / degraded fix or a silent receiver is bridged before the safe state.
    min_speed_m_s : float
        Below this the sprayer counts as stopped.
    jump_m : float
        A position this far beyond the one the previous solution predicts is a jump.
    margin_m : float
        How far outside the block's rectangle still counts as inside (the headland turn).
    safe_l_min : ndarray (S,), optional
        Flows of the safe state on a lost fix (default: all off).
    on_event : callable ``(level, message)``
        Warnings when a condition starts, info when it ends.
    """

    rx: object
    rate_hz: float = 20.0
    hold_s: float = 1.0
    min_speed_m_s: float = 0.2
    jump_m: float = 10.0
    margin_m: float = 5.0
    safe_l_min: np.ndarray | None = None
    on_event: Callable[[str, str], None] = lambda level, msg: None
    seq: int = 0
    counts: dict = field(default_factory=lambda: {r: 0 for r in REASONS})
    _last: ReceiverState | None = None
    _last_fixed: ReceiverState | None = None
    _unsafe_until: float = -math.inf
    _active: set = field(default_factory=set)
    _far_checked: bool = False
    _pos_now: tuple = (math.nan, math.nan)

    def __post_init__(self) -> None:
        n = int(self.rx.n_sections)
        self._off = np.zeros(n)
        safe = np.zeros(n) if self.safe_l_min is None else np.asarray(self.safe_l_min, float)
        if safe.shape != (n,):
            raise ValueError(f"safe_l_min needs {n} flows, got {safe.shape}")
        self._safe = safe
        self.period_s = 1.0 / float(self.rate_hz)
        # the speeds at which the prescription's check found the dose met (None: not checked,
        # or not met at any speed, which the start of `spray` already warns about)
        check = (getattr(self.rx, "meta", None) or {}).get("dose_check") or {}
        meets = check.get("meets_m_s")
        self._dose_m_s = (float(meets[0]), float(meets[1])) if meets else None
        self._dose_by_speed = check.get("within_80_120_pct_by_speed") or {}
        self._dose_out = False

    # ------------------------------------------------------------------ conditions
    def _flag(self, name: str, active: bool, message: str = "") -> None:
        if active and name not in self._active:
            self._active.add(name)
            self.on_event("warning", message)
        elif not active and name in self._active:
            self._active.discard(name)
            self.on_event("info", f"{name}: cleared, spraying resumes as planned")

    def _check_new(self, s: ReceiverState, now_s: float) -> None:
        """Jump and time checks on a state not seen before."""
        prev = self._last
        self._last = s
        if not self._far_checked and math.isfinite(s.lat_deg) and math.isfinite(s.lon_deg):
            self._far_checked = True
            self._check_block(s)
        if prev is None:
            if s.fix_quality == RTK_FIXED:
                self._last_fixed = s
            return
        dt = s.time_s - prev.time_s
        if dt < -43200.0:  # midnight wrap of a time of day
            dt += 86400.0
        if dt < 0.0:
            self._unsafe_until = now_s + self.hold_s
            self.on_event("warning", f"receiver time went backwards by {-dt:.3f} s: nozzles "
                          f"to the safe state for {self.hold_s:g} s")
            self._last_fixed = None
            return
        ref = self._last_fixed if self._last_fixed is not None else prev
        if not (math.isfinite(s.lat_deg) and math.isfinite(s.lon_deg)):
            return
        dt_ref = s.time_s - ref.time_s
        if dt_ref < -43200.0:
            dt_ref += 86400.0
        lat_p, lon_p = offset_latlon(ref.lat_deg, ref.lon_deg, ref.heading_deg,
                                     _finite(ref.speed_m_s) * max(dt_ref, 0.0))
        miss = distance_m(lat_p, lon_p, s.lat_deg, s.lon_deg)
        if miss > self.jump_m and math.isfinite(ref.lat_deg):
            self._unsafe_until = now_s + self.hold_s
            self.on_event("warning", f"position jumped {miss:.1f} m from where the last fix "
                          f"predicts: nozzles to the safe state for {self.hold_s:g} s")
            self._last_fixed = None
        if s.fix_quality == RTK_FIXED:
            self._last_fixed = s

    def _check_block(self, s: ReceiverState) -> None:
        x, y = self.rx.to_row(s.lat_deg, s.lon_deg)
        d = math.hypot(max(self.rx.bx0 - x, 0.0, x - self.rx.bx1),
                       max(self.rx.by0 - y, 0.0, y - self.rx.by1))
        if d > 1000.0:
            self.on_event("warning", f"the receiver is {d / 1000:.1f} km from the "
                          "prescription's block: a prescription for another block? "
                          "(nozzles stay off outside it)")

    def _inside(self, lat: float, lon: float) -> bool:
        x, y = self.rx.to_row(lat, lon)
        m = self.margin_m
        return (self.rx.bx0 - m <= float(x) <= self.rx.bx1 + m
                and self.rx.by0 - m <= float(y) <= self.rx.by1 + m)

    # ------------------------------------------------------------------ step
    def step(self, state: ReceiverState | None, now_s: float, time_s: float) -> Command:
        """The command for this cycle.

        Parameters
        ----------
        state : ReceiverState or None
            The receiver's newest solution (the same object again when nothing new came).
        now_s : float
            Loop clock (monotonic s), the same clock as ``state.t_s``.
        time_s : float
            Host UTC POSIX time, stamped on the command.
        """
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        if state is not None and state is not self._last:
            self._check_new(state, now_s)
        cmd = Command(time_s=time_s, seq=self.seq, flow_l_min=self._off, on=False)
        if state is not None:
            cmd.fix_quality = int(state.fix_quality)
        reason = self._reason(state, now_s, cmd)
        for name in ("silent", "fix"):
            # before the receiver was ever heard, silence is the start, not a fault
            if name == "fix" or self._last is not None:
                self._flag(name, reason == name, _MESSAGES[name].format(hold=self.hold_s))
        if reason:
            cmd.reason = reason
            if reason in ("jump", "fix"):
                cmd.flow_l_min = self._safe.copy()
        else:
            cmd.flow_l_min = self._held_flows(cmd.heading_deg, cmd.speed_m_s)
        cmd.on = bool(np.any(cmd.flow_l_min > 0.0))
        if self._dose_m_s is not None and cmd.on:
            self._check_dose_speed(cmd.speed_m_s)
        if not cmd.on and not cmd.reason:
            cmd.reason = "plan"
        self.counts[cmd.reason or "plan"] += 0 if cmd.on else 1
        return cmd

    def _check_dose_speed(self, v: float) -> None:
        """Once per excursion (0.05 m/s past the range, back when inside it): spraying at a
        speed at which the prescription's nozzles cannot hold the dose."""
        lo, hi = self._dose_m_s
        if not self._dose_out and (v < lo - 0.05 or v > hi + 0.05):
            self._dose_out = True
            near = min(self._dose_by_speed, key=lambda k: abs(float(k) - v), default=None)
            got = (f" ({self._dose_by_speed[near]:.1f} % of the map's canopy within 80–120 % "
                   f"at {near} m/s)") if near is not None else ""
            self.on_event("warning", f"speed {v:.2f} m/s: the nozzles hold the dose from "
                          f"{lo:g} to {hi:g} m/s only{got}")
        elif self._dose_out and lo <= v <= hi:
            self._dose_out = False
            self.on_event("info", f"speed {v:.2f} m/s: back where the nozzles hold the dose")

    def _held_flows(self, heading_deg: float, v: float) -> np.ndarray:
        """Flows for the canopy the nozzles pass while this command is held (one period): the
        plan's flow at the middle of that stretch. The litres are the plan's on average, and a
        canopy's start or end is met within half a stretch either way (widening every nozzle's
        spell to both ends of the stretch, as before, sprayed half a stretch into every gap on
        each side: 3 cm at 1.2 m/s and 20 Hz, 5 cm at 2 m/s)."""
        lat, lon = self._pos_now
        lat_m, lon_m = offset_latlon(lat, lon, heading_deg, 0.5 * v * self.period_s)
        return self.rx.rates_at(lat_m, lon_m, heading_deg, v)

    def _reason(self, state: ReceiverState | None, now_s: float, cmd: Command) -> str:
        if state is None or now_s - state.t_s > self.hold_s:
            return "silent"
        if now_s < self._unsafe_until:
            return "jump"
        src = state if state.fix_quality == RTK_FIXED else self._last_fixed
        if src is None or now_s - src.t_s > self.hold_s:
            return "fix"
        age = now_s - src.t_s
        v = _finite(src.speed_m_s)
        # the position now (the lookup leads it by the latency itself) and at the effect time
        lat, lon = offset_latlon(src.lat_deg, src.lon_deg, src.heading_deg, v * age)
        self._pos_now = (lat, lon)
        cmd.lat_deg, cmd.lon_deg = offset_latlon(lat, lon, src.heading_deg,
                                                 v * float(self.rx.latency))
        cmd.heading_deg, cmd.speed_m_s = src.heading_deg, v
        cmd.lead_s = age + float(self.rx.latency)
        if v < self.min_speed_m_s:
            return "stopped"
        if not self._inside(lat, lon):
            return "outside"
        return ""


def _finite(v: float) -> float:
    return v if math.isfinite(v) else 0.0


_MESSAGES = {
    "silent": "receiver silent for more than {hold:g} s: all nozzles off",
    "fix": "no RTK-fixed solution for more than {hold:g} s: all nozzles to the safe state",
}
