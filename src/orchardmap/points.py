"""The decoded point layout shared by every LiDAR decoder.

A frame of decoded points is a 1-D numpy structured array of :data:`POINT_DTYPE`:

========== ======= ==========================================================================
field      dtype   meaning
========== ======= ==========================================================================
x, y, z    float32 metres, LiDAR frame (RoboSense driver convention: x = d cosω cosα,
                   y = −d cosω sinα, z = d sinω, plus the RX lens offset; z along the spin axis)
range_m    float32 measured distance along the beam, metres
intensity  uint8   reflectivity as reported by the sensor
ring       uint8   beam index ordered by vertical angle, 0 = lowest beam
azimuth_deg float32 horizontal angle of the firing, degrees, [0, 360)
time_s     float64 firing time, UTC seconds since 1970 (POSIX)
frame      uint32  frame (revolution) index in the stream, 0-based
return     uint8   1 = first (strongest) return, 2 = second return (dual-return mode)
packet     uint32  0-based ordinal of the data packet (MSOP) in the input stream, counted
                   whether or not that packet decoded: traces every point to its packet
slot       uint16  position in the packet: block * 32 + channel (RoboSense), block * 32 +
                   channel (Velodyne); with ``packet`` it keys per-return truth labels
========== ======= ==========================================================================
"""

import numpy as np

POINT_DTYPE = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("range_m", "<f4"),
        ("intensity", "u1"),
        ("ring", "u1"),
        ("azimuth_deg", "<f4"),
        ("time_s", "<f8"),
        ("frame", "<u4"),
        ("return", "u1"),
        ("packet", "<u4"),
        ("slot", "<u2"),
    ]
)


def empty_points(n: int = 0) -> np.ndarray:
    """A zero-filled point array of length ``n`` with :data:`POINT_DTYPE`.

    >>> empty_points(3).dtype == POINT_DTYPE
    True
    """
    return np.zeros(n, dtype=POINT_DTYPE)
