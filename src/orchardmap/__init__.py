"""orchardmap: georeferenced 3D voxel canopy prescription maps from a LiDAR + RTK orchard drive.

The verbs most users need, importable from the package root (loaded on first use, so that
``import orchardmap`` stays light):

- :func:`open_scan` — a recording (pcap, pcapng, ROS 2 bag, with an optional NMEA log):
  ``.iter_frames()``, ``.read_track()``, ``.summary()``.
- :func:`run_build` — a drive to voxel maps (and the classified point cloud).
- :class:`VoxelMap` — load, save and query a map (row frame or lat/lon/h).
- :func:`orchardmap.evaluate.evaluate` — tree heights and row angle against a field sheet.
- :func:`simulate_drive` / :func:`preset` — a simulated drive with known truth.
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

_LAZY = {
    "open_scan": "orchardmap.io.scan",
    "iter_datagrams": "orchardmap.io.packets",
    "read_nmea_log": "orchardmap.io.nmea",
    "make_decoder": "orchardmap.sensors",
    "iter_frames": "orchardmap.sensors",
    "run_build": "orchardmap.build",
    "BuildConfig": "orchardmap.config",
    "load_config": "orchardmap.config",
    "VoxelMap": "orchardmap.voxels",
    "simulate_drive": "orchardmap.simulate",
    "preset": "orchardmap.simulate",
    "POINT_DTYPE": "orchardmap.points",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'orchardmap' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
