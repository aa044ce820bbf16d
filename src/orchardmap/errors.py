"""Error types. Every error orchardmap raises on bad input derives from :class:`OrchardmapError`.

Subclasses also inherit the matching built-in (``ValueError``, ``OSError``, ``ImportError``) so
callers that catch those keep working. The CLI turns any ``OrchardmapError`` into a one-line
message and exit code 1, never a traceback.
"""


class OrchardmapError(Exception):
    """Root of every error orchardmap raises on purpose."""


class InputError(OrchardmapError, ValueError):
    """An input file or argument cannot be used as given."""


class UnknownFormatError(InputError):
    """A file is not of any format orchardmap reads."""


class PcapError(InputError):
    """A pcap/pcapng file cannot be read (bad header, unsupported link type)."""


class RosbagError(InputError):
    """A ROS 2 bag cannot be read, or holds no topic orchardmap understands."""


class DecodeError(InputError):
    """A LiDAR packet cannot be decoded (wrong length, magic or layout)."""


class NmeaError(InputError):
    """An NMEA sentence cannot be parsed."""


class NmeaChecksumError(NmeaError):
    """An NMEA sentence's checksum does not match its content."""


class NoFixError(OrchardmapError):
    """No usable GNSS (RTK) fix for the time span needed."""


class TimeRangeError(OrchardmapError):
    """Two inputs do not overlap in time, or a clock is far off."""


class ConfigError(InputError):
    """A configuration file or value is invalid."""


class MissingDependencyError(OrchardmapError, ImportError):
    """An optional package is needed; the message names it and how to install it."""


class RecorderError(OrchardmapError, OSError):
    """Recording cannot start or go on (port in use, device missing, disk full)."""
