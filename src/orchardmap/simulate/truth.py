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
from orchardmap.simulate.vehicle import Mount, vehicle_rotation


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
    r_mount = Mount(m["roll_deg"], m["pitch_deg"], m["yaw_deg"]).rotation()
    p_vehicle = np.asarray(xyz_lidar, np.float64) @ r_mount.T + np.asarray(m["lever_arm_m"])
    # The simulator's vehicle rotation, with the ENU heading in place of the row-frame one.
    r_vehicle = vehicle_rotation(heading, pitch, roll)
    return np.einsum("nij,nj->ni", r_vehicle, p_vehicle) + ant
