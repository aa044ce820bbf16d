"""Simulated orchard drive: the same pcap a real drive makes, for an orchard with known truth.

>>> from orchardmap.simulate import preset
>>> cfg = preset("small")
>>> (cfg.orchard.rows, cfg.orchard.row_spacing_m, cfg.lidar.rpm)
(3, 4.5, 600)

Entry points: :func:`simulate_drive` (writes ``scan.pcap``, ``labels.npy``, ``trees.csv``,
``truth.json``, ``poses.npy``), :func:`preset` / :class:`SimConfig`, :func:`build_scene` and
:func:`orchardmap.simulate.lidar.simulate_packets` for tests that need the per-return truth,
:func:`load_truth` and :func:`lidar_to_enu` to georeference decoded points with the true poses.
"""

from orchardmap.simulate.drive import DriveSummary, build_scene, simulate_drive
from orchardmap.simulate.presets import PRESETS, SimConfig, preset
from orchardmap.simulate.truth import lidar_to_enu, load_truth

__all__ = ["DriveSummary", "PRESETS", "SimConfig", "build_scene", "lidar_to_enu", "load_truth",
           "preset", "simulate_drive"]
