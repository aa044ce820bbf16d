"""Live recording on the vehicle (``orchardmap record``) and replay of a drive as live sensors
(``orchardmap replay``)."""

from orchardmap.record.gnss_link import GnssSpec, parse_gnss_spec
from orchardmap.record.recorder import DiskFullError, Recorder, RecordSummary
from orchardmap.record.replay import NmeaPty, ReplayStats, replay

__all__ = [
    "GnssSpec",
    "parse_gnss_spec",
    "Recorder",
    "RecordSummary",
    "DiskFullError",
    "replay",
    "ReplayStats",
    "NmeaPty",
]
