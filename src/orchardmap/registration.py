"""Registration of a drive to a reference map: a translation of the poses per time window.

Two RTK drives of the same orchard do not put its crowns in the same place: each fix carries a
slowly wandering error (centimetres, correlated over seconds), so the same crown surface sits a
centimetre or two apart in their maps. Inside a crown that changes nothing, but across a crown
surface a shift of 2 cm through a 0.25 m voxel moves a tenth of the density contrast from one
voxel into its neighbour, and voxel-by-voxel comparisons (several drives of one orchard, a drive
against last season's map) see that instead of the canopy.

``build --register-to MAP`` first reads the drive without rays (a sample of its georeferenced
points), then estimates, for every ``window_s`` of the drive, the translation that puts those
points on the reference map, and builds the map with the poses moved by it (linear in time
between the windows' centres, so every point and every ray gets the correction of its own time).
The drive is built on the reference map's grid (its origin and row bearing).

The translation of a window maximises the likelihood of its points under two fields of the
reference map, jointly (Fisher scoring, a few steps):

- each canopy return under the reference's attenuation λ (1/m per voxel, from its rays;
  trilinear between voxel centres), shifted by t: ``log λ(p + t) − ∫ λ`` over the last metre
  of the return's ray, the Beer–Lambert density of a return. λ is the medium's, whichever
  side or pass saw it, so the maximum sits at the translation between the two drives. (A
  point-count density is not: the reference's counts hold both sides of a row, a window's
  returns one, which moved the estimate by ~2 cm, opposite on the two sides of a row.) The
  reference should be fine (0.1 m): a 0.25 m voxel smears a crown surface, and the likelihood
  keeps too little slope;
- ground points under the reference's terrain grid: ``z + t_z`` against the ground height there
  (Gaussian, with the spread of the window's own residuals), which holds the vertical even where
  a window sees few crowns.

A window with too few canopy returns takes its horizontal translation from its neighbours
(interpolated in time) and the vertical from the ground alone; one with too few of both takes
all of it from its neighbours; a drive with no estimate anywhere gets zero. The correction
moves positions only: the attitude (from the ground plane or the receiver) is not changed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from orchardmap.errors import InputError

__all__ = [
    "DEFAULT_WINDOW_S",
    "PointSample",
    "PoseOffsets",
    "estimate_offsets",
]

#: Length of a registration window, seconds. The simulated RTK error is correlated over ~3 s;
#: a window sees several metres of row on every side of the vehicle whatever the speed.
DEFAULT_WINDOW_S = 2.0

_MIN_CANOPY = 1000

#: The reference voxel size registration is meant for: at 0.25 m the blurred attenuation
#: biases the horizontal translation by up to ~2 cm (docs/voxel-rays.md).
FINE_REFERENCE_M = 0.1

logger = logging.getLogger(__name__)
_MIN_GROUND = 200


@dataclass
class PoseOffsets:
    """Translations to add to the vehicle position, per time window.

    Attributes
    ----------
    time_s : ndarray, shape (W,)
        Window centres, UTC seconds (increasing).
    offset_row_m : ndarray, shape (W, 3)
        Translation in the row frame of ``row_angle_deg`` (x across the rows, y along, z up),
        metres.
    row_angle_deg : float
    """

    time_s: np.ndarray
    offset_row_m: np.ndarray
    row_angle_deg: float

    def row_at(self, time_s) -> np.ndarray:
        """Row-frame translation at ``time_s`` (linear between centres, constant beyond); (N, 3)."""
        t = np.asarray(time_s, np.float64)
        if self.time_s.size == 0:
            return np.zeros(t.shape + (3,))
        return np.stack([np.interp(t, self.time_s, self.offset_row_m[:, d]) for d in range(3)],
                        axis=-1)

    def enu_at(self, time_s) -> np.ndarray:
        """The same translation in ENU metres; (N, 3)."""
        from orchardmap.geo.frames import row2enu

        r = self.row_at(time_s)
        e, n, u = row2enu(r[..., 0], r[..., 1], r[..., 2], self.row_angle_deg)
        return np.stack([e, n, u], axis=-1)

    def apply(self, traj):
        """A copy of ``traj`` (orchardmap.geo.trajectory.Trajectory) with every position epoch
        moved by the translation of its time."""
        return replace(traj, enu_m=traj.enu_m + self.enu_at(traj.time_s))


class PointSample:
    """Every ``stride``-th georeferenced point of a build (its points-file hook): row-frame
    metres (float32), firing time (UTC s) and whether the ground split called it ground."""

    def __init__(self, stride: int = 4) -> None:
        self.stride = int(stride)
        self._seen = 0
        self._xyz: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._g: list[np.ndarray] = []

    def write(self, xyz_row, pts, time_s, is_ground, pass_id) -> None:
        n = xyz_row.shape[0]
        if n == 0:
            return
        first = (-self._seen) % self.stride  # a global stride across the calls
        sel = slice(first, n, self.stride)
        self._seen += n
        self._xyz.append(np.asarray(xyz_row[sel], np.float32))
        self._t.append(np.asarray(time_s[sel], np.float64))
        self._g.append(np.asarray(is_ground[sel], bool))

    def close(self) -> None:
        pass

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xyz_row (N, 3) float32, time_s (N,), is_ground (N,) bool), in the order written."""
        if not self._xyz:
            return np.empty((0, 3), np.float32), np.empty(0), np.empty(0, bool)
        return np.concatenate(self._xyz), np.concatenate(self._t), np.concatenate(self._g)


def _trilinear(grid, lo, voxel_m, p):
    """Trilinear value (N,) and gradient (N, 3, per metre) at row-frame points ``p`` (N, 3) of a
    dense voxel field ``grid`` whose cell ``[0, 0, 0]`` is voxel ``lo`` (values at the centres);
    points outside read 0."""
    u = p / voxel_m - 0.5 - lo
    i0 = np.floor(u).astype(np.int64)
    f = u - i0
    nx, ny, nz = grid.shape
    val = np.zeros(p.shape[0])
    grad = np.zeros(p.shape)
    for a in (0, 1):
        wx, dwx = (f[:, 0], 1.0) if a else (1.0 - f[:, 0], -1.0)
        ii = i0[:, 0] + a
        for b in (0, 1):
            wy, dwy = (f[:, 1], 1.0) if b else (1.0 - f[:, 1], -1.0)
            jj = i0[:, 1] + b
            for c in (0, 1):
                wz, dwz = (f[:, 2], 1.0) if c else (1.0 - f[:, 2], -1.0)
                kk = i0[:, 2] + c
                inside = ((ii >= 0) & (ii < nx) & (jj >= 0) & (jj < ny) & (kk >= 0)
                          & (kk < nz))
                v = np.where(inside, grid[np.clip(ii, 0, nx - 1), np.clip(jj, 0, ny - 1),
                                          np.clip(kk, 0, nz - 1)], 0.0)
                val += wx * wy * wz * v
                grad[:, 0] += dwx * wy * wz * v
                grad[:, 1] += wx * dwy * wz * v
                grad[:, 2] += wx * wy * dwz * v
    return val, grad / voxel_m


class _Field:
    """The reference's attenuation λ (1/m) per observed voxel, sorted by key; dense blocks of
    it on demand."""

    def __init__(self, reference) -> None:
        from orchardmap.voxels import pack_keys

        t = reference.ray_voxels()
        lam = np.nan_to_num(np.asarray(t["attenuation_per_m"], np.float64))
        keys = pack_keys(t["i"], t["j"], t["k"])
        order = np.argsort(keys)
        self.keys, self.lam = keys[order], np.maximum(lam[order], 0.0)
        self.voxel_m = float(reference.voxel_m)

    def block(self, p_lo, p_hi):
        from orchardmap.voxels import pack_keys

        lo = np.floor(p_lo / self.voxel_m).astype(np.int64) - 2
        hi = np.floor(p_hi / self.voxel_m).astype(np.int64) + 3
        ii, jj, kk = np.meshgrid(*(np.arange(a, b) for a, b in zip(lo, hi, strict=True)),
                                 indexing="ij")
        k = pack_keys(ii.ravel(), jj.ravel(), kk.ravel())
        pos = np.minimum(np.searchsorted(self.keys, k), self.keys.size - 1)
        v = np.where(self.keys[pos] == k, self.lam[pos], 0.0)
        return v.reshape(ii.shape), lo


def _ground_term(pg, gz_at):
    """The window's ground residuals to the reference terrain (inliers) and their variance."""
    if pg.shape[0] < _MIN_GROUND:
        return None
    r = pg[:, 2] - gz_at(pg[:, 0], pg[:, 1])
    r = r[np.isfinite(r)]
    if r.size < _MIN_GROUND:
        return None
    med = np.median(r)
    mad = 1.4826 * np.median(np.abs(r - med))
    inl = r[np.abs(r - med) <= max(3.0 * mad, 0.02)]
    if inl.size < _MIN_GROUND:
        return None
    return inl, max(float(np.var(inl)), 1e-6)


def _window_offset(pc, dc, pg, gz_at, field, iterations, max_step_m, path_m, steps_n):
    """Fisher scoring of one window's translation t (row frame, metres).

    ``pc`` (N, 3) canopy returns with ``dc`` (N, 3) their rays' unit directions (None: no
    canopy term), ``pg`` ground returns. The canopy term is the Beer–Lambert log-likelihood of
    each return under the reference's attenuation shifted by t, over the last ``path_m`` of its
    ray (``steps_n`` samples): ``log λ(p + t) − ∫ λ``; the ground term the Gaussian misfit of
    ``z + t_z`` to the reference terrain. Returns (t (3,), se (3,)) or None."""
    t = np.zeros(3)
    ground = _ground_term(pg, gz_at)
    if ground is not None:
        t[2] = -float(np.mean(ground[0]))
    use_canopy = field is not None and dc is not None and pc.shape[0] >= _MIN_CANOPY
    if ground is None and not use_canopy:
        return None
    if not use_canopy:
        inl, var = ground
        t[:2] = np.nan  # left to the neighbouring windows
        return t, np.array([np.nan, np.nan, np.sqrt(var / inl.size)])
    ds = path_m / steps_n
    back = (np.arange(steps_n) + 0.5) * ds
    samples = pc[:, None, :] - back[None, :, None] * dc[:, None, :]  # (N, S, 3)
    flat = samples.reshape(-1, 3)
    margin = 3 * max_step_m * iterations
    grid, lo = field.block(np.minimum(pc.min(0), flat.min(0)) - margin,
                           np.maximum(pc.max(0), flat.max(0)) + margin)
    eps = 0.01
    info = np.eye(3)
    for _ in range(iterations):  # a few Newton steps per window, not per point
        v_end, g_end = _trilinear(grid, lo, field.voxel_m, pc + t)
        _, g_path = _trilinear(grid, lo, field.voxel_m, flat + t)
        g_i = g_end / (v_end + eps)[:, None] - ds * g_path.reshape(samples.shape).sum(axis=1)
        score = g_i.sum(axis=0)
        info = g_i.T @ g_i
        if ground is not None:
            inl, var = ground
            score[2] -= float(np.sum(inl + t[2])) / var
            info[2, 2] += inl.size / var
        step = np.linalg.solve(info + np.eye(3) * 1e-9 * max(np.trace(info), 1.0), score)
        step = np.clip(step, -max_step_m, max_step_m)
        t = t + step
        if np.max(np.abs(step)) < 1e-4:
            break
    se = np.sqrt(np.maximum(np.diag(np.linalg.pinv(info)), 0.0))
    return t, se


def estimate_offsets(
    xyz_row: np.ndarray,
    time_s: np.ndarray,
    is_ground: np.ndarray,
    reference,
    *,
    origin_row: np.ndarray | None = None,
    window_s: float = DEFAULT_WINDOW_S,
    iterations: int = 8,
    max_offset_m: float = 0.5,
    max_step_m: float = 0.05,
    path_m: float = 1.0,
    path_steps: int = 10,
    max_canopy_points: int = 20_000,
    axes: str = "xyz",
) -> tuple[PoseOffsets, dict]:
    """Per-window translations that put a drive's points on a reference map.

    Parameters
    ----------
    xyz_row : ndarray, shape (N, 3)
        The drive's georeferenced returns on the reference's grid (row frame, metres).
    time_s : ndarray, shape (N,)
        Their firing times, UTC seconds.
    is_ground : ndarray of bool, shape (N,)
    reference : orchardmap.voxels.VoxelMap
        The map to register to: its rays' attenuation per voxel (a map without rays gives
        the vertical only) and its terrain grid.
    origin_row : ndarray, shape (N, 3), optional
        The LiDAR origin of each return's ray (row frame, metres); without it, vertical only.
    window_s : float
        Window length, seconds.
    iterations, max_step_m
        Fisher-scoring steps per window and the largest step, metres.
    max_offset_m : float
        A window whose translation comes out larger is refused (left to its neighbours).
    path_m, path_steps
        The stretch of each canopy ray before its return whose attenuation enters the
        likelihood, metres, and its samples.
    max_canopy_points : int
        Canopy returns used per window at most (evenly strided).
    axes : ``"xyz"`` or ``"z"``
        Estimate the whole translation, or the vertical only (from the ground).

    Returns
    -------
    offsets : PoseOffsets
        Translations to add to the poses (row frame of the reference).
    summary : dict
        Windows estimated and filled, the translations' median and largest magnitude per axis
        (cm), their median standard error (cm), and every window's ``[t, dx, dy, dz]`` (cm).
    """
    if not window_s > 0:
        raise InputError(f"registration window must be positive, got {window_s} s")
    if axes not in ("xyz", "z"):
        raise InputError(f"registration axes must be xyz or z, got {axes!r}")
    if len(reference) == 0:
        raise InputError("the reference map has no occupied voxels to register to")
    field = None
    if axes == "xyz" and origin_row is not None and not reference.lacks():
        field = _Field(reference)
    terrain = getattr(reference, "terrain", None)
    if terrain is not None:
        surface = terrain.surface()

        def gz_at(x, y):
            return surface.z_at(x, y)
    else:
        def gz_at(x, y):
            return np.full(np.shape(x), np.nan)
    t = np.asarray(time_s, np.float64)
    p = np.asarray(xyz_row, np.float64)
    g = np.asarray(is_ground, bool)
    o = None if origin_row is None else np.asarray(origin_row, np.float64)
    ok = np.isfinite(t) & np.all(np.isfinite(p), axis=1)
    if o is not None:
        ok &= np.all(np.isfinite(o), axis=1)
    t, p, g = t[ok], p[ok], g[ok]
    if o is not None:
        o = o[ok]
    if t.size == 0:
        raise InputError("no georeferenced points to register")
    t0 = float(t.min())
    nwin = max(1, int(np.ceil((float(t.max()) - t0) / window_s + 1e-9)))
    w = np.minimum(((t - t0) / window_s).astype(np.int64), nwin - 1)
    order = np.argsort(w, kind="stable")
    bounds = np.searchsorted(w[order], np.arange(nwin + 1))
    centres = np.full(nwin, np.nan)
    offs = np.full((nwin, 3), np.nan)
    ses = np.full((nwin, 3), np.nan)
    refused = 0
    for k in range(nwin):  # one small solve per window of seconds
        idx = order[bounds[k]:bounds[k + 1]]
        if idx.size == 0:
            continue
        centres[k] = float(np.mean(t[idx]))
        ci = idx[~g[idx]]
        if ci.size > max_canopy_points:
            ci = ci[:: int(np.ceil(ci.size / max_canopy_points))]
        dc = None
        if field is not None:
            d = p[ci] - o[ci]
            dc = d / np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]
        res = _window_offset(p[ci], dc, p[idx[g[idx]]], gz_at, field, iterations, max_step_m,
                             path_m, path_steps)
        if res is None:
            continue
        tk, se = res
        if np.nanmax(np.abs(tk)) > max_offset_m:
            refused += 1
            continue
        offs[k], ses[k] = tk, se
    if axes == "z" or field is None:
        offs[:, :2] = np.where(np.isfinite(offs[:, 2:3]), 0.0, np.nan)
    has_t = np.isfinite(centres)
    estimated = np.isfinite(offs)
    filled = offs.copy()
    for d in range(3):  # windows without an estimate take their neighbours' (in time)
        e = estimated[:, d] & has_t
        if e.any():
            filled[:, d] = np.interp(np.where(has_t, centres, 0.0), centres[e], offs[e, d])
        else:
            filled[:, d] = 0.0
    cent, fo = centres[has_t], filled[has_t]
    offsets = PoseOffsets(cent, fo, float(reference.row_angle_deg))
    full = np.isfinite(ses).all(axis=1)
    cm = np.round(fo * 100, 2)
    summary = {
        "window_s": float(window_s),
        "axes": "xyz" if field is not None else "z",
        "windows": int(has_t.sum()),
        "windows_estimated": int(estimated.all(axis=1).sum()),
        "windows_refused": int(refused),
        "points": int(t.size),
        "ground_points": int(g.sum()),
        "median_abs_cm": np.round(np.median(np.abs(fo), axis=0) * 100, 2).tolist()
        if fo.size else [0.0, 0.0, 0.0],
        "max_abs_cm": np.round(np.max(np.abs(fo), axis=0) * 100, 2).tolist()
        if fo.size else [0.0, 0.0, 0.0],
        "median_se_cm": np.round(np.median(ses[full], axis=0) * 100, 3).tolist()
        if full.any() else None,
        "offsets_t_dx_dy_dz_cm": [[round(float(a), 2), *map(float, b)]
                                  for a, b in zip(cent, cm, strict=True)],
    }
    return offsets, summary


def reference_grid_config(config, reference):
    """A copy of the build configuration on the reference map's grid (origin, row bearing,
    and a voxel size of the reference among the sizes); a different grid given is refused."""
    from orchardmap.config import BuildConfig, OriginConfig

    cfg = (config or BuildConfig()).model_copy(deep=True)
    o = reference.origin
    if cfg.georef.origin is not None:
        given = (cfg.georef.origin.lat, cfg.georef.origin.lon, cfg.georef.origin.h)
        if any(abs(a - b) > 1e-9 for a, b in zip(given, (o["lat"], o["lon"], o["h"]),
                                                 strict=True)):
            raise InputError(
                f"--origin {given[0]},{given[1]},{given[2]} differs from the reference map's "
                f"origin {o['lat']},{o['lon']},{o['h']}: a registered drive is built on the "
                "reference's grid (leave --origin out)")
    ra = cfg.row_angle.row_angle_deg
    if ra is not None and abs(float(ra) % 180.0 - float(reference.row_angle_deg) % 180.0) > 1e-9:
        raise InputError(
            f"--row-angle {ra} differs from the reference map's {reference.row_angle_deg}: a "
            "registered drive is built on the reference's grid (leave --row-angle out)")
    cfg.georef.origin = OriginConfig(lat=o["lat"], lon=o["lon"], h=o["h"])
    cfg.row_angle.row_angle_deg = float(reference.row_angle_deg)
    return cfg


def ray_origins_row(traj, cfg, time_s) -> np.ndarray:
    """The LiDAR origin (row frame, metres) at ``time_s`` (N,) of a trajectory, level (the
    attitude tilts the origin by millimetres over the lever arm: enough for a ray's
    direction); (N, 3), NaN where the track does not cover the time."""
    from orchardmap.geo.frames import mount_rotation
    from orchardmap.georef import knot_transforms

    m = cfg.mount
    t = np.asarray(time_s, np.float64)
    _, b, valid = knot_transforms(t, traj, mount_rotation=mount_rotation(
        m.roll_deg, m.pitch_deg, m.yaw_deg), lever_arm_m=np.asarray(m.lever_arm_m, float),
        row_angle_deg=float(cfg.row_angle.row_angle_deg))
    b[~valid] = np.nan
    return b


def register_drive(scan_path, reference_path, *, config=None, nmea_path=None,
                   window_s: float = DEFAULT_WINDOW_S, axes: str = "xyz", stride: int = 4,
                   max_frames=None,
                   time_windows_s=None, gnss_track=None):
    """The registration pass of ``build --register-to``: the drive read once without rays on
    the reference's grid (every ``stride``-th kept point sampled), and its per-window
    translations to the reference map.

    Returns
    -------
    config : BuildConfig
        ``config`` on the reference's grid (build the drive with it).
    offsets : PoseOffsets
    summary : dict
        :func:`estimate_offsets`'s summary plus the reference's path and the pass's seconds.
    """
    import time as _time
    from pathlib import Path

    from orchardmap.build import accumulate_drive, make_trajectory
    from orchardmap.io.scan import open_scan
    from orchardmap.voxels import VoxelMap

    t_start = _time.perf_counter()
    path = Path(reference_path)
    if not path.exists():
        raise InputError(f"{path}: reference map not found")
    reference = VoxelMap.load(path)
    cfg = reference_grid_config(config, reference)
    first = cfg.model_copy(deep=True)
    first.voxels.rays = False
    first.terrain.enabled = False
    first.voxels.voxel_m = [float(reference.voxel_m)]
    if gnss_track is None:
        gnss_track = open_scan(scan_path, nmea_path=nmea_path,
                               sensor=cfg.decode.sensor).read_track()
    sample = PointSample(stride)
    accumulate_drive(scan_path, config=first, nmea_path=nmea_path, max_frames=max_frames,
                     time_windows_s=time_windows_s, gnss_track=gnss_track, point_sink=sample,
                     two_pass_sample=1000)
    xyz, t, g = sample.arrays()
    origins = ray_origins_row(make_trajectory(gnss_track, cfg), cfg, t)
    offsets, summary = estimate_offsets(xyz, t, g, reference, origin_row=origins,
                                        window_s=window_s, axes=axes)
    summary = {"reference": str(path), "reference_voxel_m": float(reference.voxel_m),
               "sample_stride": int(stride), **summary,
               "seconds": round(_time.perf_counter() - t_start, 3)}
    if reference.voxel_m > FINE_REFERENCE_M + 1e-9:
        summary["note"] = (
            f"reference voxels of {reference.voxel_m:g} m blur the crown surfaces: the "
            "horizontal translations may be off by a centimetre or two; register to a map "
            f"built at {FINE_REFERENCE_M:g} m (--voxel {FINE_REFERENCE_M:g})")
        logger.warning(summary["note"])
    return cfg, offsets, summary
