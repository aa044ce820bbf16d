"""The controller's lookup: ``Prescription.load("rx/").rates_at(lat, lon, heading_deg, speed)``.

A :class:`Prescription` holds the plan's flow table (alley × direction × canopy window × section)
and the geometry to find the entry for a sprayer position: the map's origin and row bearing (a
local affine lat/lon → row-frame transform, exact to well under a millimetre over a block), the
alleys' centre lines, the windows along them, the antenna → nozzle lever arm and the latency.

What :meth:`Prescription.rates_at` does for a position:

1. lat/lon → row frame; the alley whose centre line is within a quarter row spacing, else off;
2. heading within 30° of the row bearing → direction +1, of its reverse → −1; else off (the
   plan is for driving along the rows), and off if that direction was not planned;
3. the nozzle plane sits ``lever_arm_y`` ahead of the antenna; the command sent now is for the
   canopy the nozzles reach after the latency, ``speed · latency`` further on (the lead);
4. that canopy window's flows; off outside the block (the nozzles before the first or past
   the last canopy window, or the antenna beyond the outer rows) or when standing (speed
   ≤ 0.05 m/s) — nothing is extrapolated;
5. modulated doses (``volume``, ``leaf-area`` with PWM valves) scale the flow with
   ``speed / planned_speed`` (the same litres per m³ at any speed), clamped to the nozzle's
   range (under its minimum: off, or the minimum, as the sprayer file says).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError

__all__ = ["Prescription", "scale_flows"]

_HEADING_TOL_DEG = 30.0
_MIN_SPEED_M_S = 0.05
_SCALARS = (float, int, np.floating, np.integer)


class Prescription:
    """Flow lookup for a sprayer position (see the module notes).

    Parameters
    ----------
    table_l_min : ndarray (A, D, W, S) float
        Flow per alley, planned direction, canopy window (``y0_m + [w, w+1)·step_m``, in +y
        order whatever the direction) and section (L/min; 0 = off).
    meta : dict
        ``origin`` {lat, lon, h}, ``row_angle_deg``, ``alleys_x_m``, ``directions``, ``y0_m``,
        ``step_m``, ``row_spacing_m``, ``boundary_xy_m``, ``lever_arm_y_m``, ``latency_s``,
        ``planned_speed_m_s``, ``dose``, ``valve``, ``flow_min_l_min``/``flow_max_l_min`` (per
        section), ``below_min``, ``sections`` (names).
    """

    def __init__(self, table_l_min: np.ndarray, meta: dict) -> None:
        self.table = np.ascontiguousarray(table_l_min, np.float64)
        self.meta = meta
        self.n_sections = self.table.shape[3]
        self.alleys_x = np.asarray(meta["alleys_x_m"], np.float64)
        self.directions = tuple(int(d) for d in meta["directions"])
        self._dir_index = {d: i for i, d in enumerate(self.directions)}
        self.y0 = float(meta["y0_m"])
        self.step = float(meta["step_m"])
        self.n_windows = self.table.shape[2]
        self.lever_y = float(meta["lever_arm_y_m"])
        self.latency = float(meta["latency_s"])
        self.v_plan = float(meta["planned_speed_m_s"])
        self.tol_x = float(meta["row_spacing_m"]) / 4.0
        b = np.asarray(meta["boundary_xy_m"], np.float64)
        self.bx0, self.bx1 = float(b[:, 0].min()), float(b[:, 0].max())
        self.by0, self.by1 = float(b[:, 1].min()), float(b[:, 1].max())
        self.theta = float(meta["row_angle_deg"])
        self.modulated = meta["dose"] != "on-off" and meta["valve"] == "pwm"
        self.fmin = np.asarray(meta["flow_min_l_min"], np.float64)
        self.fmax = np.asarray(meta["flow_max_l_min"], np.float64)
        self.below_min = meta.get("below_min", "off")
        # faster than planned the boom pressure rises with the speed, up to the sprayer's
        # pressure_max_bar: the nozzles' flow range grows by up to this factor
        self.flow_scale_max = float(meta.get("flow_scale_max", 1.0))
        self._alleys = self.alleys_x.tolist()
        self._off = np.zeros(self.n_sections)
        self._affine()

    def _affine(self) -> None:
        """Row-frame x, y as an affine function of (lat, lon) about the block's centre."""
        from orchardmap.geo.frames import row2geodetic

        o = self.meta["origin"]
        cx = (self.bx0 + self.bx1) / 2.0
        cy = (self.by0 + self.by1) / 2.0
        d = 50.0
        xs = np.array([cx, cx + d, cx])
        ys = np.array([cy, cy, cy + d])
        lat, lon, _ = row2geodetic(xs, ys, 0.0, o["lat"], o["lon"], o["h"], self.theta)
        lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
        # columns: d(lat, lon)/dx and /dy; invert to d(x, y)/d(lat, lon)
        jac = np.array([[lat[1] - lat[0], lat[2] - lat[0]],
                        [lon[1] - lon[0], lon[2] - lon[0]]]) / d
        self._inv = np.linalg.inv(jac)
        self._lat0, self._lon0 = float(lat[0]), float(lon[0])
        self._cx, self._cy = cx, cy
        (self._a, self._b), (self._c, self._e) = self._inv.tolist()

    # ------------------------------------------------------------------ geometry
    def to_row(self, lat_deg, lon_deg) -> tuple[np.ndarray, np.ndarray]:
        """WGS-84 lat/lon (degrees) → the map's row frame x, y (m)."""
        dlat = np.asarray(lat_deg, np.float64) - self._lat0
        dlon = np.asarray(lon_deg, np.float64) - self._lon0
        return (self._cx + self._a * dlat + self._b * dlon,
                self._cy + self._c * dlat + self._e * dlon)

    # ------------------------------------------------------------------ lookup
    def rates_at(self, lat_deg, lon_deg, heading_deg, speed_m_s, hold_s: float = 0.0
                 ) -> np.ndarray:
        """Flow of every section (L/min, 0 = off) for the sprayer's antenna position now.

        Parameters
        ----------
        lat_deg, lon_deg : float or array_like (M,)
            Main antenna position, WGS-84 degrees.
        heading_deg : float or array_like (M,)
            Vehicle heading, degrees clockwise from north.
        speed_m_s : float or array_like (M,)
            Ground speed, m/s (sets the lead and, for modulated doses, the flow).
        hold_s : float
            How long the command is held (the controller's refresh period, s): the flows are
            the largest over the canopy the nozzles pass in that time (up to
            ``speed · hold_s`` further on), so a window's start is not missed between two
            refreshes. 0: the canopy at the lead point only.

        Returns
        -------
        ndarray
            (S,) for scalar inputs, else (M, S); sections in the plan's order.
        """
        if all(isinstance(a, _SCALARS) for a in (lat_deg, lon_deg, heading_deg, speed_m_s)):
            return self._rates_one(float(lat_deg), float(lon_deg), float(heading_deg),
                                   float(speed_m_s), float(hold_s))
        lat, lon, hdg, v = np.broadcast_arrays(*(np.asarray(a, np.float64).ravel() for a in
                                                 (lat_deg, lon_deg, heading_deg, speed_m_s)))
        x, y = self.to_row(lat, lon)
        ai = np.searchsorted((self.alleys_x[1:] + self.alleys_x[:-1]) / 2.0, x)
        ok = np.abs(x - self.alleys_x[ai]) <= self.tol_x
        ok &= (x >= self.bx0) & (x <= self.bx1)
        delta = (hdg - self.theta + 180.0) % 360.0 - 180.0
        fwd = np.abs(delta) <= _HEADING_TOL_DEG
        back = np.abs(delta) >= 180.0 - _HEADING_TOL_DEG
        direction = np.where(fwd, 1, -1)
        di = np.full(lat.shape, -1)
        for d, i in self._dir_index.items():
            di[(direction == d) & (fwd | back)] = i
        ok &= di >= 0
        ok &= v > _MIN_SPEED_M_S
        yc = y + direction * (self.lever_y + v * self.latency)
        w = np.floor((yc - self.y0) / self.step)
        w2 = np.floor((yc + direction * v * hold_s - self.y0) / self.step)
        in_a = (w >= 0) & (w < self.n_windows)
        in_b = (w2 >= 0) & (w2 < self.n_windows)
        ok &= (in_a | in_b) & np.isfinite(w) & np.isfinite(w2)
        dd = np.maximum(di, 0)
        out = np.where((ok & in_a)[:, None],
                       self.table[ai, dd, np.clip(np.nan_to_num(w), 0, self.n_windows - 1)
                                  .astype(np.intp)], 0.0)
        if hold_s > 0:
            other = np.where((ok & in_b)[:, None],
                             self.table[ai, dd, np.clip(np.nan_to_num(w2), 0,
                                                        self.n_windows - 1).astype(np.intp)],
                             0.0)
            np.maximum(out, other, out=out)
        out[~ok] = 0.0
        if self.modulated:
            out = self._scale(out, (v / self.v_plan)[:, None])
        return out

    def pressure_factor(self, speed_m_s):
        """The nozzles' flow range at ``speed_m_s`` relative to the planned speed's: the
        boom pressure stays at the working pressure up to the planned speed and rises with the
        speed beyond it (flow ∝ √pressure ∝ speed), at most to ``flow_scale_max``."""
        return np.clip(np.asarray(speed_m_s, np.float64) / self.v_plan, 1.0, self.flow_scale_max)

    def _scale(self, rate: np.ndarray, factor) -> np.ndarray:
        return scale_flows(rate, factor, self.fmin, self.fmax, self.flow_scale_max,
                           self.below_min)

    def _rates_one(self, lat: float, lon: float, hdg: float, v: float, hold_s: float
                   ) -> np.ndarray:
        """:meth:`rates_at` for one position, in plain float arithmetic (a control loop's
        single call)."""
        dlat, dlon = lat - self._lat0, lon - self._lon0
        x = self._cx + self._a * dlat + self._b * dlon
        y = self._cy + self._c * dlat + self._e * dlon
        if not (self.bx0 <= x <= self.bx1 and v > _MIN_SPEED_M_S):
            return self._off.copy()
        ai = 0
        best = abs(x - self._alleys[0])
        for i in range(1, len(self._alleys)):
            dist = abs(x - self._alleys[i])
            if dist < best:
                ai, best = i, dist
        if best > self.tol_x:
            return self._off.copy()
        delta = (hdg - self.theta + 180.0) % 360.0 - 180.0
        if abs(delta) <= _HEADING_TOL_DEG:
            direction = 1
        elif abs(delta) >= 180.0 - _HEADING_TOL_DEG:
            direction = -1
        else:
            return self._off.copy()
        di = self._dir_index.get(direction)
        if di is None:
            return self._off.copy()
        yc = y + direction * (self.lever_y + v * self.latency)
        w = math.floor((yc - self.y0) / self.step)
        w2 = math.floor((yc + direction * v * hold_s - self.y0) / self.step)
        in_a, in_b = 0 <= w < self.n_windows, 0 <= w2 < self.n_windows
        if not (in_a or in_b):
            return self._off.copy()
        out = self.table[ai, di, w].copy() if in_a else self._off.copy()
        if w2 != w and in_b:
            np.maximum(out, self.table[ai, di, w2], out=out)
        if self.modulated:
            out = self._scale_one(out, v / self.v_plan)
        return out

    def _scale_one(self, rate: np.ndarray, factor: float) -> np.ndarray:
        g = min(max(factor, 1.0), self.flow_scale_max)
        fmin = self.fmin * g if g != 1.0 else self.fmin
        q = np.minimum(rate * factor, self.fmax * g if g != 1.0 else self.fmax)
        low = (q > 0) & (q < fmin)
        if low.any():
            q[low] = fmin[low] if self.below_min == "min" else 0.0
        return q

    # ------------------------------------------------------------------ files
    @classmethod
    def from_plan(cls, plan, vmap) -> Prescription:
        """From a :class:`~orchardmap.prescribe.Plan` and its map (origin, row bearing)."""
        if vmap.origin is None:
            raise InputError("the voxel map has no origin: cannot place a prescription")
        nd = len(plan.directions)
        table = np.zeros_like(plan.rate_l_min)
        for d in range(nd):
            table[:, d, plan.window_index(d)] = plan.rate_l_min[:, d]
        return cls(table, prescription_meta(plan, vmap))

    @classmethod
    def load(cls, folder) -> Prescription:
        """Read ``plan.parquet`` (written by ``orchardmap prescribe``) from ``folder`` (or the
        file itself)."""
        import pyarrow.parquet as pq

        path = Path(folder)
        if path.is_dir():
            path = path / "plan.parquet"
        if not path.is_file():
            raise InputError(f"no prescription plan at {path}")
        try:
            table = pq.read_table(path)
            meta = json.loads(table.schema.metadata[b"orchardmap_rx"])
        except Exception as exc:  # pyarrow / json raise several types
            raise InputError(f"{path}: not a prescription plan ({exc})") from exc
        cols = {c: table.column(c).to_numpy() for c in
                ("alley", "direction", "window", "section", "rate_l_min")}
        shape = (len(meta["alleys_x_m"]), len(meta["directions"]), int(meta["n_windows"]),
                 len(meta["sections"]))
        grid = np.zeros(shape)
        di = np.searchsorted(np.array(sorted(meta["directions"])), cols["direction"])
        order = np.argsort(meta["directions"])  # sorted position -> planned index
        grid[cols["alley"], order[di], cols["window"], cols["section"]] = cols["rate_l_min"]
        return cls(grid, meta)


def scale_flows(rate_l_min, factor, fmin_l_min, fmax_l_min, flow_scale_max: float = 1.0,
                below_min: str = "off") -> np.ndarray:
    """A modulated plan's flows (L/min, ``(..., S)`` with the sections' ``fmin``/``fmax``
    last) at ``factor`` = speed / planned speed: the same litres per m³ at any speed, within
    the nozzles' range at the boom pressure that speed allows (it rises past the planned
    speed, up to ``flow_scale_max``); under the least flow off, or the least flow."""
    g = np.clip(factor, 1.0, flow_scale_max)
    fmax, fmin = np.asarray(fmax_l_min) * g, np.asarray(fmin_l_min) * g
    q = np.minimum(np.asarray(rate_l_min) * factor, fmax)
    low = (q > 0) & (q < fmin)
    if below_min == "min":
        return np.where(low, fmin, q)
    return np.where(low, 0.0, q)


def prescription_meta(plan, vmap) -> dict:
    """The geometry and sprayer facts :class:`Prescription` needs, as JSON types."""
    sp = plan.sprayer
    return {
        "origin": dict(vmap.origin), "row_angle_deg": float(vmap.row_angle_deg),
        "alleys_x_m": plan.block.alleys_x_m.tolist(), "rows_x_m": plan.block.rows_x_m.tolist(),
        "directions": list(plan.directions), "y0_m": float(plan.cells.y0_m),
        "step_m": float(plan.cells.step_m), "n_windows": int(plan.n_stations),
        "map_voxel_m": float(vmap.voxel_m),
        "row_spacing_m": plan.block.row_spacing_m,
        "boundary_xy_m": plan.block.boundary_xy_m.tolist(),
        "lever_arm_y_m": float(sp.lever_arm_m[1]), "latency_s": float(sp.latency_s),
        "planned_speed_m_s": float(sp.planned_speed_m_s), "dose": plan.dose,
        "valve": sp.valve.kind, "below_min": sp.below_min,
        "flow_min_l_min": np.tile(sp.min_flow_l_min(), len(sp.sides)).tolist(),
        "flow_max_l_min": np.tile(sp.column("flow_max_l_min"), len(sp.sides)).tolist(),
        "flow_scale_max": sp.flow_scale_max,
        "sections": [f"{side} {n + 1}" for side in sp.sides for n in range(sp.n_nozzles)],
        "sprayer": sp.model_dump(mode="json"),
        "dose_check": getattr(plan, "dose_check", None),
    }
