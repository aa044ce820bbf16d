"""Vehicle roll and pitch from the per-frame ground plane (beyond the paper's Figs. 12–13).

On flat ground with a level vehicle the ground normal seen by the LiDAR is the vehicle's up
axis taken back through the mount, ``R_mountᵀ · (0, 0, 1)``. A tilted vehicle sees the ground
normal, in the vehicle frame, as ``(Rx(pitch) · Ry(roll))ᵀ · (0, 0, 1) =
(−sin roll · cos pitch, sin pitch, cos roll · cos pitch)`` (docs/architecture.md conventions:
pitch positive nose up, roll positive right side down), which inverts to
``pitch = asin(n_y)``, ``roll = atan2(−n_x, n_z)``.

The plane measures the tilt relative to the ground the LiDAR sees (a few metres ahead); on a
sloping orchard the build adds the terrain's own tilt under the vehicle, from a plane through
the RTK path (:meth:`orchardmap.geo.trajectory.Trajectory.terrain_attitude_deg`,
``attitude.terrain_from_track``).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

__all__ = [
    "expected_ground_normal_lidar",
    "attitude_from_plane",
    "AttitudeSmoother",
]


def expected_ground_normal_lidar(mount_rotation) -> np.ndarray:
    """Ground normal in the LiDAR frame for a level vehicle on flat ground, shape (3,).

    >>> from orchardmap.geo.frames import mount_rotation
    >>> np.round(expected_ground_normal_lidar(mount_rotation(-45.0)), 4).tolist()
    [0.0, -0.7071, 0.7071]
    """
    return np.asarray(mount_rotation, dtype=np.float64).T @ np.array([0.0, 0.0, 1.0])


def attitude_from_plane(plane_lidar, mount_rotation) -> tuple[float, float]:
    """Vehicle pitch and roll (degrees) from a ground plane in the LiDAR frame.

    Parameters
    ----------
    plane_lidar : array_like, shape (4,)
        ``(a, b, c, d)`` with ``(a, b, c)`` the plane's unit normal (pointing up), LiDAR frame.
    mount_rotation : array_like, shape (3, 3)
        ``R_mount`` (LiDAR → vehicle).

    Returns
    -------
    pitch_deg, roll_deg : float
        NaN when the plane is not finite.

    >>> from orchardmap.geo.frames import mount_rotation, rot_x
    >>> r = mount_rotation(-45.0)
    >>> n_vehicle = rot_x(-2.0) @ [0, 0, 1]          # vehicle pitched 2° nose up
    >>> p, q = attitude_from_plane(np.r_[r.T @ n_vehicle, -1.5], r)
    >>> round(p, 6), abs(round(q, 6))
    (2.0, 0.0)
    """
    pl = np.asarray(plane_lidar, dtype=np.float64)
    if pl.shape[0] < 3 or not np.all(np.isfinite(pl[:3])):
        return float("nan"), float("nan")
    n = np.asarray(mount_rotation, dtype=np.float64) @ pl[:3]
    norm = np.linalg.norm(n)
    if norm == 0:
        return float("nan"), float("nan")
    n = n / norm
    if n[2] < 0:
        n = -n
    pitch = float(np.rad2deg(np.arcsin(np.clip(n[1], -1.0, 1.0))))
    roll = float(np.rad2deg(np.arctan2(-n[0], n[2])))
    return pitch, roll


class AttitudeSmoother:
    """Centred moving average of per-frame attitude estimates, with a fixed delay.

    Push one estimate per frame (NaN when the frame's plane is not trusted); once ``window // 2``
    later frames are in, the smoothed value of an earlier frame is released. Untrusted frames
    are filled from their neighbours (or 0 when none is trusted).

    Parameters
    ----------
    window : int
        Frames averaged (odd values centre exactly).
    max_tilt_deg : float
        Estimates with ``|pitch|`` or ``|roll|`` above this are treated as untrusted.

    >>> s = AttitudeSmoother(3)
    >>> [s.push(t, p, 0.0) for t, p in [(0.0, 1.0), (0.1, 2.0), (0.2, 3.0)]]
    [[], [(0.0, 1.5, 0.0)], [(0.1, 2.0, 0.0)]]
    >>> s.flush()
    [(0.2, 2.5, 0.0)]
    """

    def __init__(self, window: int = 3, max_tilt_deg: float = 15.0) -> None:
        self.window = max(1, int(window))
        self.half = self.window // 2
        self.max_tilt_deg = float(max_tilt_deg)
        self._t: deque[float] = deque()
        self._p: deque[float] = deque()
        self._r: deque[float] = deque()
        self._pending = 0  # frames pushed but not yet released
        self.untrusted = 0
        self._last = (0.0, 0.0)

    @property
    def delay(self) -> int:
        """Frames held back before a smoothed value is released."""
        return self.half

    def push(
        self, time_s: float, pitch_deg: float, roll_deg: float
    ) -> list[tuple[float, float, float]]:
        """Add a frame's estimate; returns the ``(time_s, pitch_deg, roll_deg)`` released."""
        ok = (
            np.isfinite(pitch_deg)
            and np.isfinite(roll_deg)
            and abs(pitch_deg) <= self.max_tilt_deg
            and abs(roll_deg) <= self.max_tilt_deg
        )
        if not ok:
            self.untrusted += 1
            pitch_deg, roll_deg = float("nan"), float("nan")
        self._t.append(float(time_s))
        self._p.append(float(pitch_deg))
        self._r.append(float(roll_deg))
        self._pending += 1
        out = []
        while self._pending > self.half:
            out.append(self._release(len(self._t) - self._pending))
        return out

    def flush(self) -> list[tuple[float, float, float]]:
        """Release every remaining frame (end of the stream)."""
        out = []
        while self._pending > 0:
            out.append(self._release(len(self._t) - self._pending))
        return out

    def reset(self) -> None:
        """Drop the history (after a gap); pending frames must be flushed first."""
        self._t.clear()
        self._p.clear()
        self._r.clear()
        self._pending = 0

    def _release(self, i: int) -> tuple[float, float, float]:
        lo = max(0, i - self.half)
        hi = min(len(self._t), i + self.half + 1)
        good = [k for k in range(lo, hi) if math.isfinite(self._p[k])]
        if 0 < len(good) < 8:
            # a handful of floats a frame: plain Python costs a tenth of building arrays, and
            # below 8 values np.mean adds them in this same order (pairwise above)
            val = (
                sum(self._p[k] for k in good) / len(good),
                sum(self._r[k] for k in good) / len(good),
            )
            self._last = val
        elif good:
            val = (
                float(np.mean([self._p[k] for k in good])),
                float(np.mean([self._r[k] for k in good])),
            )
            self._last = val
        else:
            val = self._last
        t = self._t[i]
        self._pending -= 1
        # keep only what later frames' windows still need
        while len(self._t) - self._pending > self.half:
            self._t.popleft()
            self._p.popleft()
            self._r.popleft()
        return (t, val[0], val[1])
