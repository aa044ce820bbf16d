"""Read a simulated drive's truth and georeference LiDAR points with the *true* poses.

This is the simulator's own oracle (independent of ``orchardmap.geo``): a decoded point of the
simulated pcap, taken to ENU with :func:`lidar_to_enu`, lands on the surface the simulator hit
(within the ranging noise and the wire resolution).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError


def load_truth(outdir: str | os.PathLike) -> dict:
    """``truth.json`` of a simulated drive as a dict, with ``poses`` (the pose grid) added.

    Raises
    ------
    InputError
        When ``truth.json`` or ``poses.npy`` is missing or unreadable.
    """
    out = Path(outdir)
    try:
        truth = json.loads((out / "truth.json").read_text())
        truth["poses"] = np.load(out / "poses.npy")
    except (OSError, ValueError) as exc:
        raise InputError(f"{out}: not a simulated drive ({exc})") from exc
    return truth


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1),
                     np.stack([z, s, c], -1)], -2)


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1),
                     np.stack([-s, z, c], -1)], -2)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def lidar_to_enu(xyz_lidar: np.ndarray, time_s: np.ndarray, truth: dict) -> np.ndarray:
    """LiDAR-frame points at their firing times → ENU with the true poses and mount.

    Parameters
    ----------
    xyz_lidar : (N, 3) float
        Points in the LiDAR frame, metres.
    time_s : (N,) float
        Firing times, UTC seconds.
    truth : dict
        From :func:`load_truth`.

    Returns
    -------
    (N, 3) float64
        East, North, Up at the truth's origin, metres.
    """
    poses = truth["poses"]
    m = truth["mount"]
    t = np.asarray(time_s, np.float64)
    tp = poses["time_s"]
    heading = np.interp(t, tp, np.unwrap(np.radians(poses["heading_deg"])))
    pitch = np.interp(t, tp, np.radians(poses["pitch_deg"]))
    roll = np.interp(t, tp, np.radians(poses["roll_deg"]))
    ant = np.stack([np.interp(t, tp, poses[c]) for c in ("e", "n", "u")], axis=-1)
    r_mount = (_rot_z(np.radians(m["yaw_deg"])) @ _rot_y(np.radians(m["pitch_deg"]))
               @ _rot_x(np.radians(m["roll_deg"])))
    p_vehicle = np.asarray(xyz_lidar, np.float64) @ r_mount.T + np.asarray(m["lever_arm_m"])
    # R_yaw(psi) = Rz(-psi): forward (0, 1, 0) maps to (sin psi, cos psi, 0).
    r_vehicle = _rot_z(-heading) @ _rot_x(pitch) @ _rot_y(roll)
    return np.einsum("nij,nj->ni", r_vehicle, p_vehicle) + ant
