"""Frame assembly shared by every streaming LiDAR decoder: split by azimuth, numbered, flushed."""

from __future__ import annotations

import numpy as np

from orchardmap.points import POINT_DTYPE

ONE_ROUND_CDEG = 36000
_VOID = np.dtype((np.void, POINT_DTYPE.itemsize))
_NO_TIMES = np.empty(0, np.float64)
_NO_TIMES.flags.writeable = False


def concat_points(parts: list[np.ndarray]) -> np.ndarray:
    """Concatenate POINT_DTYPE arrays (through a void view: one memcpy instead of per field)."""
    parts = [p for p in parts if p.shape[0]]
    if not parts:
        return np.empty(0, POINT_DTYPE)
    if len(parts) == 1:
        return parts[0]
    return np.concatenate([p.view(_VOID) for p in parts]).view(POINT_DTYPE)


_NO_DIRS = np.empty((0, 3), np.float32)


class ColumnFrame(dict):
    """A decoded frame as columns: field name -> 1-D array (POINT_DTYPE field dtypes).

    What a decoder built with ``columns=(...)`` hands out instead of a POINT_DTYPE record
    array: ``frame["x"]``, ``frame.shape`` and ``len(frame)`` read as on the record array, but
    only the asked-for fields are present and each is contiguous. ``out_of_range_time_s``
    holds the firing times (UTC s) of the frame's returns the decoder dropped for its
    ``keep_range_m`` (empty without one); ``out_of_range`` is their number.
    With a decoder's ``no_returns=True``, ``no_return_time_s`` (M,) and ``no_return_dir``
    (M, 3) float32 unit vectors (LiDAR frame) are the frame's firings without a usable return:
    no echo (distance 0) or one beyond the kept range (see ``orchardmap.rays``).
    """

    __slots__ = ("shape", "out_of_range_time_s", "no_return_time_s", "no_return_dir")

    def __init__(self, cols: dict, n: int, out_of_range_time_s: np.ndarray | None = None,
                 no_returns: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        super().__init__(cols)
        self.shape = (int(n),)
        self.out_of_range_time_s = _NO_TIMES if out_of_range_time_s is None else out_of_range_time_s
        if no_returns is None:
            self.no_return_time_s, self.no_return_dir = _NO_TIMES, _NO_DIRS
        else:
            self.no_return_time_s, self.no_return_dir = no_returns

    @property
    def out_of_range(self) -> int:
        return int(self.out_of_range_time_s.shape[0])

    def __len__(self) -> int:
        return self.shape[0]


def check_columns(columns) -> tuple[str, ...] | None:
    """``columns`` as a tuple of POINT_DTYPE field names (None: full records)."""
    if columns is None:
        return None
    from orchardmap.errors import ConfigError

    cols = tuple(dict.fromkeys(str(c) for c in columns))
    bad = [c for c in cols if c not in POINT_DTYPE.names]
    if bad or not cols:
        raise ConfigError(
            f"columns must name fields of {', '.join(POINT_DTYPE.names)} (got {list(columns)})"
        )
    return cols


class FrameAssembler:
    """Numbers blocks into frames and hands out each frame once it is complete.

    A new frame starts at the first block whose azimuth crosses ``split_cdeg`` (the driver's
    ``SplitStrategyByAngle``: with ``prev`` unwrapped by −36000 when the azimuth decreases,
    ``prev < split <= azimuth``). The first frame is whatever precedes the first crossing.
    With ``columns`` (field names) the frames are :class:`ColumnFrame` of those fields only.
    """

    def __init__(self, split_cdeg: int, columns=None):
        self.split_cdeg = int(split_cdeg)
        self.columns = check_columns(columns)
        self.prev_az = int(split_cdeg)
        self.frame = 0
        self._buf: np.ndarray | None = None
        self._fill = 0
        self._cap_hint = 32768
        self.frames_out = 0
        self._dropped: dict[int, list[np.ndarray]] = {}  # frame -> times of dropped returns
        self._no_ret: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}  # frame -> (t, dir)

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

    def count_dropped(self, frame_of_dropped: np.ndarray, time_s: np.ndarray) -> None:
        """Note returns a decoder dropped: the frame of each (from :meth:`block_frames`, non-
        decreasing) and its time; each column frame carries them as ``out_of_range_time_s``."""
        frames, first = np.unique(frame_of_dropped, return_index=True)
        ends = [*first[1:].tolist(), frame_of_dropped.shape[0]]
        for f, a, b in zip(frames.tolist(), first.tolist(), ends, strict=True):
            self._dropped.setdefault(f, []).append(time_s[a:b])

    def note_no_returns(self, frame_of: np.ndarray, time_s: np.ndarray, dirs: np.ndarray) -> None:
        """Note firings without a usable return (frame of each, non-decreasing; time; unit
        direction (M, 3)); each column frame carries its own as ``no_return_time_s/_dir``."""
        frames, first = np.unique(frame_of, return_index=True)
        ends = [*first[1:].tolist(), frame_of.shape[0]]
        for f, a, b in zip(frames.tolist(), first.tolist(), ends, strict=True):
            self._no_ret.setdefault(f, []).append((time_s[a:b], dirs[a:b]))

    def _no_returns(self) -> tuple[np.ndarray, np.ndarray] | None:
        parts = self._no_ret.pop(self.frame, None) if self._no_ret else None
        if parts is None:
            return None
        if len(parts) == 1:
            return parts[0]
        return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))

    def _dropped_times(self) -> np.ndarray | None:
        parts = self._dropped.pop(self.frame, None) if self._dropped else None
        if parts is None:
            return None
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def emit(self, points: np.ndarray, point_frame: np.ndarray, last_frame: int) -> list:
        """Add a batch of points (frame indices non-decreasing); return the frames it completed."""
        cols = {name: points[name] for name in POINT_DTYPE.names}
        return self.emit_columns(cols, point_frame, last_frame)

    def emit_columns(self, cols: dict, point_frame: np.ndarray, last_frame: int) -> list:
        """Like :meth:`emit` from columns (field name -> array of the batch's length, or scalar).

        A frame that starts and ends in this batch gets slices of the batch's arrays; one that
        spans batches is written straight into the open frame's buffer, so a point is written
        once whichever batch its frame started in.
        """
        frames: list[np.ndarray] = []
        n = point_frame.shape[0]
        start = 0
        # the frame number in the array's own dtype: a Python int would have the whole array
        # converted for every search
        as_frame = point_frame.dtype.type
        while True:
            if self.frame >= last_frame:
                end = n
            else:
                end = int(np.searchsorted(point_frame, as_frame(self.frame), side="right"))
                if self.columns is not None and not self._fill:
                    # the whole frame is in this batch: its columns are slices of the batch's
                    frames.append(self._slice_frame(cols, start, end))
                    start = end
                    continue
            if end > start:
                self._append(cols, start, end)
            if self.frame >= last_frame:
                return frames
            frames.append(self.close())
            start = end

    def emit_records(self, records: np.ndarray, point_frame: np.ndarray, last_frame: int) -> list:
        """Like :meth:`emit` for a decoder that packs POINT_DTYPE records itself: each frame's
        points are copied as whole records (one memcpy a run, not a pass per field)."""
        if self.columns is not None:
            return self.emit(records, point_frame, last_frame)
        frames: list[np.ndarray] = []
        n = point_frame.shape[0]
        start = 0
        as_frame = point_frame.dtype.type
        while True:
            if self.frame >= last_frame:
                end = n
            else:
                end = int(np.searchsorted(point_frame, as_frame(self.frame), side="right"))
            if end > start:
                k = end - start
                need = self._fill + k
                if self._buf is None or need > self._buf.shape[0]:
                    old = 0 if self._buf is None else self._buf.shape[0]
                    buf = np.empty(max(need, self._cap_hint, 2 * old), POINT_DTYPE)
                    if self._fill:
                        buf[: self._fill].view(_VOID)[...] = self._buf[: self._fill].view(_VOID)
                    self._buf = buf
                self._buf[self._fill : need].view(_VOID)[...] = records[start:end].view(_VOID)
                self._fill = need
            if self.frame >= last_frame:
                return frames
            frames.append(self.close())
            start = end

    def _next_hint(self, n: int) -> int:
        # room for the next frame: frames of one stream vary (the first is partial, a split
        # inside a packet run alternates long and short ones), so the hint decays slowly
        # instead of following the last frame down; the slack costs nothing (untouched
        # pages are never faulted in, and closing gives it back)
        return max(1024, int(n * 1.15), int(self._cap_hint * 0.9))

    def _append(self, cols: dict, a: int, b: int) -> None:
        if self.columns is not None:
            self._append_columns(cols, a, b)
            return
        k = b - a
        need = self._fill + k
        if self._buf is None or need > self._buf.shape[0]:
            old = 0 if self._buf is None else self._buf.shape[0]
            buf = np.empty(max(need, self._cap_hint, 2 * old), POINT_DTYPE)
            if self._fill:  # one memcpy (a record-to-record assignment copies field by field)
                buf[: self._fill].view(_VOID)[...] = self._buf[: self._fill].view(_VOID)
            self._buf = buf
        seg = self._buf[self._fill : need]
        for name, v in cols.items():
            seg[name] = v[a:b] if isinstance(v, np.ndarray) else v
        self._fill = need

    def _append_columns(self, cols: dict, a: int, b: int) -> None:
        k = b - a
        need = self._fill + k
        bufs = self._buf
        if bufs is None or need > bufs[self.columns[0]].shape[0]:
            old = 0 if bufs is None else bufs[self.columns[0]].shape[0]
            cap = max(need, self._cap_hint, 2 * old)
            new = {name: np.empty(cap, POINT_DTYPE.fields[name][0]) for name in self.columns}
            if self._fill:
                for name, arr in new.items():
                    arr[: self._fill] = bufs[name][: self._fill]
            self._buf = bufs = new
        f = self._fill
        for name in self.columns:
            v = cols[name]
            bufs[name][f:need] = v[a:b] if isinstance(v, np.ndarray) else v
        self._fill = need

    def _slice_frame(self, cols: dict, a: int, b: int) -> ColumnFrame:
        """Close a frame that lies wholly in one batch, without copying its columns."""
        k = b - a
        out = {}
        for name in self.columns:
            want = POINT_DTYPE.fields[name][0]
            v = cols[name]
            if isinstance(v, np.ndarray):
                v = v[a:b]
                if v.dtype != want:
                    v = v.astype(want)
            else:
                v = np.full(k, v, want)
            out[name] = v
        if k:
            self._cap_hint = self._next_hint(k)
        dropped = self._dropped_times()
        no_ret = self._no_returns()
        self.frame += 1
        self.frames_out += 1
        return ColumnFrame(out, k, dropped, no_ret)

    def close(self) -> np.ndarray:
        if self.columns is not None:
            return self._close_columns()
        n = self._fill
        if self._buf is None or n == 0:
            frame = np.empty(0, POINT_DTYPE)
        else:
            # give the slack back (realloc shrinks in place): the frame owns exactly its points
            frame = self._buf
            if n < frame.shape[0]:
                frame.resize(n, refcheck=False)
        if n:
            self._cap_hint = self._next_hint(n)
        self._buf = None
        self._fill = 0
        self.frame += 1
        self.frames_out += 1
        return frame

    def _close_columns(self) -> ColumnFrame:
        n = self._fill
        bufs = self._buf
        if bufs is None or n == 0:
            cols = {name: np.empty(0, POINT_DTYPE.fields[name][0]) for name in self.columns}
        else:
            cols = {}
            for name, arr in bufs.items():
                if n < arr.shape[0]:
                    arr.resize(n, refcheck=False)
                cols[name] = arr
            self._cap_hint = self._next_hint(n)
        self._buf = None
        self._fill = 0
        dropped = self._dropped_times()
        no_ret = self._no_returns()
        self.frame += 1
        self.frames_out += 1
        return ColumnFrame(cols, n, dropped, no_ret)

    def flush(self) -> list[np.ndarray]:
        """The last, unfinished frame (if it holds any point, or any dropped return)."""
        if self._fill or self._dropped.get(self.frame) or self._no_ret.get(self.frame):
            return [self.close()]
        return []

    @property
    def pending_points(self) -> int:
        """Points of the open (unfinished) frame."""
        return self._fill


class BufferedDecoder:
    """What every batching decoder shares: its counts and the end-of-stream flush.

    A subclass keeps ``_counts`` (Counter of decoded/bad_*/points/…), ``_packets`` (data
    datagrams fed), ``_n`` (packets buffered, not yet decoded), ``_frames`` (a
    :class:`FrameAssembler`) and implements ``_decode_buffered() -> list`` (decode the buffer).
    """

    @property
    def stats(self) -> dict:
        """Counts: packets (data datagrams fed), decoded, bad_* (skipped), points, frames, and
        the sensor's own (e.g. ``difop``)."""
        out = dict(self._counts)
        out["packets"] = self._packets
        out["frames"] = self._frames.frames_out
        return out

    def skip_packets(self, n: int) -> None:
        """``n`` data packets of the stream were passed over, not fed (a time chunk starts
        later): the packets fed next keep the numbers (``packet``) they would have had.
        Counted in ``stats["packets"]`` and ``stats["unfed"]``."""
        self._packets += int(n)
        self._counts["unfed"] = self._counts.get("unfed", 0) + int(n)

    def finish(self) -> list:
        """Decode what is buffered and flush the last, unfinished frame."""
        frames = self._decode_buffered() if self._n else []
        frames += self._frames.flush()
        return frames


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
