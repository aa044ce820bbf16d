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
        self._buf: np.ndarray | None = None
        self._fill = 0
        self._cap_hint = 32768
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

    def emit(self, points: np.ndarray, point_frame: np.ndarray, last_frame: int) -> list:
        """Add a batch of points (frame indices non-decreasing); return the frames it completed."""
        cols = {name: points[name] for name in POINT_DTYPE.names}
        return self.emit_columns(cols, point_frame, last_frame)

    def emit_columns(self, cols: dict, point_frame: np.ndarray, last_frame: int) -> list:
        """Like :meth:`emit` from columns (field name -> array of the batch's length, or scalar).

        The fields are written straight into the open frame's buffer, so a point is written once
        whichever batch its frame started in.
        """
        frames: list[np.ndarray] = []
        n = point_frame.shape[0]
        start = 0
        while True:
            if self.frame >= last_frame:
                end = n
            else:
                end = int(np.searchsorted(point_frame, self.frame, side="right"))
            if end > start:
                self._append(cols, start, end)
            if self.frame >= last_frame:
                return frames
            frames.append(self.close())
            start = end

    def _append(self, cols: dict, a: int, b: int) -> None:
        k = b - a
        need = self._fill + k
        if self._buf is None or need > self._buf.shape[0]:
            old = 0 if self._buf is None else self._buf.shape[0]
            buf = np.empty(max(need, self._cap_hint, 2 * old), POINT_DTYPE)
            if self._fill:
                buf[: self._fill] = self._buf[: self._fill]
            self._buf = buf
        seg = self._buf[self._fill : need]
        for name, v in cols.items():
            seg[name] = v[a:b] if isinstance(v, np.ndarray) else v
        self._fill = need

    def close(self) -> np.ndarray:
        n = self._fill
        if self._buf is None or n == 0:
            frame = np.empty(0, POINT_DTYPE)
        else:
            # give the slack back (realloc shrinks in place): the frame owns exactly its points
            frame = self._buf
            if n < frame.shape[0]:
                frame.resize(n, refcheck=False)
        if n:
            self._cap_hint = max(1024, int(n * 1.15))
        self._buf = None
        self._fill = 0
        self.frame += 1
        self.frames_out += 1
        return frame

    def flush(self) -> list[np.ndarray]:
        """The last, unfinished frame (if it holds any point)."""
        if self._fill:
            return [self.close()]
        return []

    @property
    def pending_points(self) -> int:
        """Points of the open (unfinished) frame."""
        return self._fill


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
