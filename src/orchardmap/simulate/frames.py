"""Row frame ↔ ENU ↔ WGS-84 for the simulator (its own code, cross-checked against orchardmap.geo).

Row frame: ENU rotated about Up so +y runs along the rows (bearing θ clockwise from north):
``x = e cosθ − n sinθ``, ``y = e sinθ + n cosθ``, ``z = u``; inversely
``e = x cosθ + y sinθ``, ``n = −x sinθ + y cosθ``. Geodetic conversions use pymap3d (WGS-84).
"""

from __future__ import annotations

import numpy as np
import pymap3d


def row2enu(x, y, z, row_angle_deg: float):
    """Row frame → ENU (metres)."""
    th = np.radians(row_angle_deg)
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    return x * np.cos(th) + y * np.sin(th), -x * np.sin(th) + y * np.cos(th), np.asarray(z, float)


def enu2row(e, n, u, row_angle_deg: float):
    """ENU → row frame (metres)."""
    th = np.radians(row_angle_deg)
    e = np.asarray(e, np.float64)
    n = np.asarray(n, np.float64)
    return e * np.cos(th) - n * np.sin(th), e * np.sin(th) + n * np.cos(th), np.asarray(u, float)


def enu2geodetic(e, n, u, lat0_deg: float, lon0_deg: float, h0_m: float):
    """ENU (m) at the origin → WGS-84 latitude, longitude (degrees), ellipsoidal height (m)."""
    lat, lon, h = pymap3d.enu2geodetic(np.asarray(e, float), np.asarray(n, float),
                                       np.asarray(u, float), lat0_deg, lon0_deg, h0_m, deg=True)
    return np.asarray(lat), np.asarray(lon), np.asarray(h)


def geodetic2enu(lat_deg, lon_deg, h_m, lat0_deg: float, lon0_deg: float, h0_m: float):
    """WGS-84 → ENU (m) at the origin."""
    e, n, u = pymap3d.geodetic2enu(np.asarray(lat_deg, float), np.asarray(lon_deg, float),
                                   np.asarray(h_m, float), lat0_deg, lon0_deg, h0_m, deg=True)
    return np.asarray(e), np.asarray(n), np.asarray(u)
