"""Georeferencing: LiDAR-frame points at their own firing times → the row frame.

For a point fired at time ``t``::

    p_row = Rz(θ) · (R_v(t) · (R_mount · p_lidar + lever_arm_m) + a(t))

with ``R_mount`` and ``lever_arm_m`` the extrinsic (docs/architecture.md), ``R_v(t) =
R_yaw(ψ(t)) · Rx(pitch(t)) · Ry(roll(t))`` and ``a(t)`` the main antenna's ENU position from the
trajectory, θ the row bearing. The pose is evaluated on a grid of knots (``knot_dt_s`` apart)
across the frame and the combined affine transform ``p_row = M(t) p_lidar + b(t)`` is
interpolated linearly between knots: every point gets the pose of its own time (motion
compensation) at the cost of one 3×3 transform per point. The pose between GNSS epochs is
itself linear in time, so the knots add no error beyond the rotation-matrix chord
(< 1e-6 relative at 10 ms).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from orchardmap.geo.frames import rot_z, vehicle_to_enu_rotation

__all__ = [
    "knot_times", "knot_transforms", "apply_transforms", "georeference_points",
    "georeference_on_knots",
]

AttitudeFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def knot_times(time_s: np.ndarray, knot_dt_s: float = 0.01) -> np.ndarray:
    """Knot times covering ``[min(time_s), max(time_s)]``, at most ``knot_dt_s`` apart; (K,)."""
    t0, t1 = float(np.min(time_s)), float(np.max(time_s))
    k = max(1, int(np.ceil((t1 - t0) / knot_dt_s)))
    return t0 + (t1 - t0) * np.arange(k + 1) / k


def knot_transforms(
    knots_s: np.ndarray,
    traj,
    *,
    mount_rotation: np.ndarray,
    lever_arm_m,
    row_angle_deg: float,
    attitude: AttitudeFn | None = None,
):
    """Affine LiDAR → row-frame transforms at the knots.

    Parameters
    ----------
    knots_s : ndarray, shape (K,)
        Times, UTC seconds.
    traj : orchardmap.geo.trajectory.Trajectory
    mount_rotation : ndarray, shape (3, 3)
        ``R_mount``.
    lever_arm_m : array_like, shape (3,)
        LiDAR origin in the vehicle frame, metres.
    row_angle_deg : float
        Row bearing θ, degrees clockwise from north.
    attitude : callable, optional
        ``attitude(times) -> (pitch_deg, roll_deg)`` of the vehicle; level when omitted.

    Returns
    -------
    m : ndarray, shape (K, 3, 3)
    b : ndarray, shape (K, 3)
        ``p_row = m[k] @ p_lidar + b[k]`` at knot ``k``, metres.
    valid : ndarray of bool, shape (K,)
        Position and heading were both covered by the track at the knot.
    """
    pos, okp = traj.position(knots_s)
    hd, okh = traj.heading(knots_s)
    if attitude is None:
        pitch = roll = np.zeros_like(knots_s)
    else:
        pitch, roll = attitude(knots_s)
    valid = okp & okh
    hd = np.where(valid, hd, 0.0)
    pos = np.where(valid[:, None], pos, 0.0)
    rv = vehicle_to_enu_rotation(hd, pitch, roll)
    rrow = rot_z(row_angle_deg)
    m = rrow @ rv @ np.asarray(mount_rotation, dtype=np.float64)
    enu = rv @ np.asarray(lever_arm_m, dtype=np.float64) + pos
    b = enu @ rrow.T
    return m, b, valid


def apply_transforms(
    xyz: np.ndarray,
    time_s: np.ndarray,
    knots_s: np.ndarray,
    m: np.ndarray,
    b: np.ndarray,
    ordered: bool | None = None,
) -> np.ndarray:
    """Apply knot transforms, linearly interpolated in time, to every point.

    Parameters
    ----------
    xyz : ndarray, shape (N, 3)
        LiDAR-frame points, metres.
    time_s : ndarray, shape (N,)
        Their firing times, inside ``[knots_s[0], knots_s[-1]]``.
    knots_s, m, b
        From :func:`knot_times` / :func:`knot_transforms`.
    ordered : bool, optional
        Whether the times are in knot order (found out when omitted). Points taken from a
        frame must follow the frame's way, so that each gets the same float32 arithmetic
        whichever subset it is transformed with.

    Returns
    -------
    ndarray of float64, shape (N, 3)
        Row-frame metres.
    """
    n = xyz.shape[0]
    if n == 0:
        return np.empty((0, 3), dtype=np.float64)
    nk = knots_s.size
    x = np.asarray(xyz)
    if nk == 1 or knots_s[-1] <= knots_s[0]:
        return x.astype(np.float64) @ m[0].T + b[0]
    u, k = _knot_interval(np.asarray(time_s, np.float64), knots_s)
    f = u - k
    if ordered is None:
        ordered = _in_knot_order(k)
    # p = [Mᵀ; dMᵀ; b; db]ᵀ · [x; f x; 1; f] within knot interval j, f its fraction there.
    # float32, points along columns (contiguous rows): the knots' first translation b0 is
    # taken out first, so values stay small (1e-7 relative over < 50 m is under 0.01 mm)
    b0 = b[0].copy()
    f32 = f.astype(np.float32)
    big = np.empty((8, n), dtype=np.float32)
    big[0:3] = x.T
    np.multiply(big[0:3], f32, out=big[3:6])
    big[6] = 1.0
    big[7] = f32
    w = np.empty((nk - 1, 3, 8), dtype=np.float32)
    w[:, :, 0:3] = m[:-1]
    w[:, :, 3:6] = m[1:] - m[:-1]
    w[:, :, 6] = b[:-1] - b0
    w[:, :, 7] = b[1:] - b[:-1]
    if ordered:
        # time-ordered frame: the knot intervals are slices; no per-point gather
        edges = np.searchsorted(k, np.arange(nk), side="left")
        out3 = np.empty((3, n), dtype=np.float32)
        for j in range(nk - 1):  # one product per knot interval (~10 per frame)
            a, e = edges[j], edges[j + 1]
            if e > a:
                np.matmul(w[j], big[:, a:e], out=out3[:, a:e])
    else:
        out3 = np.einsum("nij,jn->in", w[k], big)
    return np.add(out3.T, b0)


def _knot_interval(t: np.ndarray, knots_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position ``u`` of each time on the (uniform, ≥ 2) knots and its interval ``k``."""
    nk = knots_s.size
    dt = (knots_s[-1] - knots_s[0]) / (nk - 1)
    u = (t - knots_s[0]) / dt
    # np.minimum/np.maximum: np.clip's wrapper costs more than the work on a frame's points
    return u, np.minimum(np.maximum(u.astype(np.int64), 0), nk - 2)


def _in_knot_order(k: np.ndarray) -> bool:
    return k.shape[0] < 2 or bool(np.all(k[1:] >= k[:-1]))


def georeference_points(
    xyz: np.ndarray,
    time_s: np.ndarray,
    traj,
    *,
    mount_rotation: np.ndarray,
    lever_arm_m,
    row_angle_deg: float,
    attitude: AttitudeFn | None = None,
    knot_dt_s: float = 0.01,
    index: np.ndarray | None = None,
):
    """Row-frame coordinates of LiDAR points, each at the pose of its own time.

    Parameters
    ----------
    xyz : ndarray, shape (N, 3)
        LiDAR-frame points, metres.
    time_s : ndarray, shape (N,)
        Firing times, UTC seconds.
    traj : orchardmap.geo.trajectory.Trajectory
    mount_rotation, lever_arm_m, row_angle_deg, attitude
        See :func:`knot_transforms`.
    knot_dt_s : float
        Knot spacing, seconds.
    index : ndarray of int, shape (M,), optional
        Increasing positions of the only points to transform (the knots still span all
        ``time_s``, so each of them gets exactly the coordinates it gets without ``index``).

    Returns
    -------
    xyz_row : ndarray of float64, shape (N, 3), or (M, 3) with ``index``
        Row-frame metres (NaN where not covered).
    valid : ndarray of bool, shape (N,)
        The pose at the point's time was covered by the track (both neighbouring knots), for
        every point.
    """
    n = xyz.shape[0]
    if n == 0:
        return np.empty((0, 3)), np.zeros(0, bool)
    knots = knot_times(time_s, knot_dt_s)
    m, b, kvalid = knot_transforms(
        knots,
        traj,
        mount_rotation=mount_rotation,
        lever_arm_m=lever_arm_m,
        row_angle_deg=row_angle_deg,
        attitude=attitude,
    )
    return georeference_on_knots(xyz, time_s, knots, m, b, kvalid, index=index)


def georeference_on_knots(
    xyz: np.ndarray,
    time_s: np.ndarray,
    knots: np.ndarray,
    m: np.ndarray,
    b: np.ndarray,
    kvalid: np.ndarray,
    index: np.ndarray | None = None,
):
    """:func:`georeference_points` on knots and transforms already made: ``knots`` must be
    ``knot_times(time_s, ...)`` and ``m, b, kvalid`` its :func:`knot_transforms` (a caller
    that needs other knots too gets them all from one :func:`knot_transforms` call). Same
    arguments otherwise, same results to the bit."""
    n = xyz.shape[0]
    if n == 0:
        return np.empty((0, 3)), np.zeros(0, bool)
    t = np.asarray(time_s, np.float64)
    spread = knots.size > 1 and knots[-1] > knots[0]
    k = _knot_interval(t, knots)[1] if spread and (index is not None or not kvalid.all()) else None
    if index is None:
        out = apply_transforms(xyz, t, knots, m, b)
    else:
        # the frame's order decides the arithmetic (a subset of an unordered frame may be
        # ordered), so each point gets exactly what it gets without ``index``
        ordered = _in_knot_order(k) if spread else None
        out = apply_transforms(
            np.take(xyz, index, axis=0), np.take(t, index), knots, m, b, ordered=ordered
        )
    if kvalid.all():
        return out, np.ones(n, bool)
    nk = knots.size
    if k is None:  # all the points at one time: the first knot interval
        k = np.zeros(n, np.int64)
    valid = kvalid[k] & kvalid[np.minimum(k + 1, nk - 1)]
    out[~(valid if index is None else valid[index])] = np.nan
    return out, valid
