"""Frame assembly shared by every streaming LiDAR decoder: split by azimuth, numbered, flushed."""

from __future__ import annotations

import numpy as np

from orchardmap.points import POINT_DTYPE

ONE_ROUND_CDEG = 36000
_VOID = np.dtype((np.void, POINT_DTYPE.itemsize))


def concat_points(parts: list[np.ndarray]) -> np.ndarray:
    """Concatenate POINT_DTYPE arrays (through a void view: one memcpy instead of per field)."""
    parts = [p for p in parts if p.shape[0]]
    if not parts:
        return np.empty(0, POINT_DTYPE)
    if len(parts) == 1:
        return parts[0]
    return np.concatenate([p.view(_VOID) for p in parts]).view(POINT_DTYPE)


class FrameAssembler:
    """Numbers blocks into frames and hands out each frame once it is complete.

    A new frame starts at the first block whose azimuth crosses ``split_cdeg`` (the driver's
    ``SplitStrategyByAngle``: with ``prev`` unwrapped by −36000 when the azimuth decreases,
    ``prev < split <= azimuth``). The first frame is whatever precedes the first crossing.
    """

    def __init__(self, split_cdeg: int):
        self.split_cdeg = int(split_cdeg)
        self.prev_az = int(split_cdeg)
        self.frame = 0
        self.pending: list[np.ndarray] = []
        self.frames_out = 0

    def block_frames(self, block_az: np.ndarray) -> np.ndarray:
        """Frame index (uint32) of each block, in stream order (1-D azimuths in 0.01°)."""
        az = np.asarray(block_az, np.int32).reshape(-1)
        if az.size == 0:
            return np.empty(0, np.uint32)
        prev = np.empty_like(az)
        prev[0] = self.prev_az
        prev[1:] = az[:-1]
        prev = np.where(az < prev, prev - ONE_ROUND_CDEG, prev)
        cross = (prev < self.split_cdeg) & (self.split_cdeg <= az)
        self.prev_az = int(az[-1])
        return (self.frame + np.cumsum(cross)).astype(np.uint32)

    def emit(
        self, points: np.ndarray, point_frame: np.ndarray, last_frame: int
    ) -> list[np.ndarray]:
        """Add a batch of points (frame indices non-decreasing); return the frames it completed."""
        frames: list[np.ndarray] = []
        start = 0
        while self.frame < last_frame:
            end = int(np.searchsorted(point_frame, self.frame, side="right"))
            self.pending.append(points[start:end])
            frames.append(self.close())
            start = end
        self.pending.append(points[start:])
        return frames

    def close(self) -> np.ndarray:
        frame = concat_points(self.pending)
        self.pending = []
        self.frame += 1
        self.frames_out += 1
        return frame

    def flush(self) -> list[np.ndarray]:
        """The last, unfinished frame (if it holds any point)."""
        if any(p.shape[0] for p in self.pending):
            return [self.close()]
        self.pending = []
        return []


def resolve_hour_s(seconds_past_hour: np.ndarray, host_s: np.ndarray) -> np.ndarray:
    """UTC seconds from a time within the hour, taking the hour that puts it nearest the host time.

    Where the host time is unknown (NaN) the result is the time within the hour itself.
    """
    sph = np.asarray(seconds_past_hour, np.float64)
    host = np.asarray(host_s, np.float64)
    base = np.floor(host / 3600.0) * 3600.0
    t = base + sph
    t = np.where(t - host > 1800.0, t - 3600.0, t)
    t = np.where(host - t > 1800.0, t + 3600.0, t)
    return np.where(np.isfinite(host), t, sph)
