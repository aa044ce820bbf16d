"""Coordinate frames: WGS-84 geodetic, local ENU, the row frame, UTM, and the mount rotations.

Conventions (see ``docs/architecture.md`` "Frames and the mount"):

- **Geodetic**: WGS-84 latitude/longitude in degrees, ellipsoidal height in metres.
- **ENU**: East-North-Up in metres at a fixed origin ``(lat0_deg, lon0_deg, h0_m)``.
- **Row frame**: ENU rotated about Up so +y runs along the rows, whose bearing θ is measured
  clockwise from north: ``x_row = e cosθ − n sinθ``, ``y_row = e sinθ + n cosθ``, ``z_row = u``.
- **LiDAR → vehicle**: ``p_vehicle = R_mount · p_lidar + lever_arm_m`` with
  ``R_mount = Rz(yaw) · Ry(pitch) · Rx(roll)`` (standard right-handed rotations).
- **Vehicle → ENU**: ``p_enu = R_yaw(ψ) · Rx(pitch) · Ry(roll) · p_vehicle + antenna_enu``,
  vehicle x right, y forward, z up; ψ the vehicle heading clockwise from north, pitch positive
  nose up, roll positive right side down. ``R_yaw(ψ) = Rz(−ψ)``.

Every function is vectorised: arguments broadcast like numpy arrays.
"""

from __future__ import annotations

import functools

import numpy as np
import pymap3d

from orchardmap.errors import InputError

__all__ = [
    "geodetic2enu",
    "enu2geodetic",
    "enu2row",
    "row2enu",
    "geodetic2row",
    "row2geodetic",
    "utm_epsg",
    "geodetic2utm",
    "utm2geodetic",
    "rot_x",
    "rot_y",
    "rot_z",
    "mount_rotation",
    "vehicle_to_enu_rotation",
    "lidar_to_vehicle",
    "vehicle_to_enu",
    "frame_definitions",
]

WGS84 = pymap3d.Ellipsoid.from_name("wgs84")


# --------------------------------------------------------------------------- geodetic / ENU


def geodetic2enu(lat_deg, lon_deg, h_m, lat0_deg, lon0_deg, h0_m):
    """WGS-84 geodetic → local East-North-Up at a fixed origin.

    Parameters
    ----------
    lat_deg, lon_deg : array_like
        Latitude and longitude, degrees (any broadcastable shape).
    h_m : array_like
        Ellipsoidal height, metres.
    lat0_deg, lon0_deg, h0_m : float
        The ENU origin (degrees, degrees, metres ellipsoidal).

    Returns
    -------
    e, n, u : numpy.ndarray
        East, North, Up in metres, float64, the broadcast shape of the inputs.
    """
    e, n, u = pymap3d.geodetic2enu(
        np.asarray(lat_deg, dtype=np.float64),
        np.asarray(lon_deg, dtype=np.float64),
        np.asarray(h_m, dtype=np.float64),
        float(lat0_deg),
        float(lon0_deg),
        float(h0_m),
        ell=WGS84,
        deg=True,
    )
    return np.asarray(e), np.asarray(n), np.asarray(u)


def enu2geodetic(e, n, u, lat0_deg, lon0_deg, h0_m):
    """Local East-North-Up (metres) at a fixed origin → WGS-84 geodetic.

    Returns
    -------
    lat_deg, lon_deg, h_m : numpy.ndarray
        Degrees, degrees, ellipsoidal metres; the broadcast shape of ``e, n, u``.
    """
    lat, lon, h = pymap3d.enu2geodetic(
        np.asarray(e, dtype=np.float64),
        np.asarray(n, dtype=np.float64),
        np.asarray(u, dtype=np.float64),
        float(lat0_deg),
        float(lon0_deg),
        float(h0_m),
        ell=WGS84,
        deg=True,
    )
    return np.asarray(lat), np.asarray(lon), np.asarray(h)


# --------------------------------------------------------------------------- row frame


def enu2row(e, n, u, row_angle_deg):
    """ENU → row frame (+y along the rows, bearing ``row_angle_deg`` clockwise from north).

    Returns
    -------
    x_row, y_row, z_row : numpy.ndarray
        Metres, float64. ``x_row = e cosθ − n sinθ``, ``y_row = e sinθ + n cosθ``, ``z_row = u``.
    """
    t = np.deg2rad(row_angle_deg)
    c, s = np.cos(t), np.sin(t)
    e = np.asarray(e, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    return e * c - n * s, e * s + n * c, np.asarray(u, dtype=np.float64) + 0.0 * e


def row2enu(x_row, y_row, z_row, row_angle_deg):
    """Row frame → ENU; the inverse of :func:`enu2row`. Metres in, metres out."""
    t = np.deg2rad(row_angle_deg)
    c, s = np.cos(t), np.sin(t)
    x = np.asarray(x_row, dtype=np.float64)
    y = np.asarray(y_row, dtype=np.float64)
    return x * c + y * s, -x * s + y * c, np.asarray(z_row, dtype=np.float64) + 0.0 * x


def geodetic2row(lat_deg, lon_deg, h_m, lat0_deg, lon0_deg, h0_m, row_angle_deg):
    """WGS-84 geodetic → row frame at origin ``(lat0, lon0, h0)``; metres, float64."""
    e, n, u = geodetic2enu(lat_deg, lon_deg, h_m, lat0_deg, lon0_deg, h0_m)
    return enu2row(e, n, u, row_angle_deg)


def row2geodetic(x_row, y_row, z_row, lat0_deg, lon0_deg, h0_m, row_angle_deg):
    """Row frame → WGS-84 geodetic (degrees, degrees, ellipsoidal metres)."""
    e, n, u = row2enu(x_row, y_row, z_row, row_angle_deg)
    return enu2geodetic(e, n, u, lat0_deg, lon0_deg, h0_m)


# --------------------------------------------------------------------------- UTM


def utm_epsg(lat_deg: float, lon_deg: float) -> int:
    """EPSG code of the WGS-84 UTM zone holding a position (326zz north, 327zz south).

    Includes the Norway (32V) and Svalbard (31X–37X) exceptions.

    >>> utm_epsg(39.9, 116.4)
    32650
    >>> utm_epsg(-33.9, 18.4)
    32734
    >>> utm_epsg(60.5, 4.0)
    32632
    """
    lat = float(lat_deg)
    lon = float(lon_deg)
    if not (np.isfinite(lat) and np.isfinite(lon)) or abs(lat) > 90:
        raise InputError(f"no UTM zone for lat={lat_deg!r}, lon={lon_deg!r}")
    lon = (lon + 180.0) % 360.0 - 180.0
    zone = int((lon + 180.0) // 6.0) + 1
    zone = min(zone, 60)
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    elif 72.0 <= lat <= 84.0 and lon >= 0.0:
        if lon < 9.0:
            zone = 31
        elif lon < 21.0:
            zone = 33
        elif lon < 33.0:
            zone = 35
        elif lon < 42.0:
            zone = 37
    return (32600 if lat >= 0 else 32700) + zone


@functools.lru_cache(maxsize=16)
def _utm_transformer(epsg: int, inverse: bool):
    from pyproj import Transformer

    if inverse:
        return Transformer.from_crs(epsg, 4326, always_xy=True)
    return Transformer.from_crs(4326, epsg, always_xy=True)


def geodetic2utm(lat_deg, lon_deg, epsg: int | None = None):
    """WGS-84 geodetic → UTM easting/northing (metres) with pyproj.

    Parameters
    ----------
    lat_deg, lon_deg : array_like
        Degrees.
    epsg : int, optional
        The UTM zone's EPSG code; by default the zone of the first position.

    Returns
    -------
    easting_m, northing_m : numpy.ndarray
        Metres, float64.
    epsg : int
        The EPSG code used.
    """
    lat = np.asarray(lat_deg, dtype=np.float64)
    lon = np.asarray(lon_deg, dtype=np.float64)
    if epsg is None:
        epsg = utm_epsg(lat.flat[0], lon.flat[0])
    x, y = _utm_transformer(int(epsg), False).transform(lon, lat)
    return np.asarray(x), np.asarray(y), int(epsg)


def utm2geodetic(easting_m, northing_m, epsg: int):
    """UTM easting/northing (metres, zone ``epsg``) → WGS-84 ``(lat_deg, lon_deg)``."""
    lon, lat = _utm_transformer(int(epsg), True).transform(
        np.asarray(easting_m, dtype=np.float64), np.asarray(northing_m, dtype=np.float64)
    )
    return np.asarray(lat), np.asarray(lon)


# --------------------------------------------------------------------------- rotations


def _stack(rows, shape):
    # element by element into one array: a few µs for the per-frame knots (np.stack of
    # nested lists costs ten times that)
    out = np.empty(shape + (3, 3))
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            out[..., i, j] = v
    return out


def rot_x(angle_deg):
    """Right-handed rotation about x: ``[[1,0,0],[0,c,−s],[0,s,c]]``; shape ``(..., 3, 3)``."""
    a = np.deg2rad(np.asarray(angle_deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack([[o, z, z], [z, c, -s], [z, s, c]], a.shape)


def rot_y(angle_deg):
    """Right-handed rotation about y: ``[[c,0,s],[0,1,0],[−s,0,c]]``; shape ``(..., 3, 3)``."""
    a = np.deg2rad(np.asarray(angle_deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack([[c, z, s], [z, o, z], [-s, z, c]], a.shape)


def rot_z(angle_deg):
    """Right-handed rotation about z: ``[[c,−s,0],[s,c,0],[0,0,1]]``; shape ``(..., 3, 3)``."""
    a = np.deg2rad(np.asarray(angle_deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack([[c, -s, z], [s, c, z], [z, z, o]], a.shape)


def mount_rotation(roll_deg: float = -45.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0):
    """LiDAR → vehicle rotation ``R_mount = Rz(yaw) · Ry(pitch) · Rx(roll)``, shape (3, 3).

    The default is the paper's 45° mount (−45° about x).
    """
    return rot_z(yaw_deg) @ rot_y(pitch_deg) @ rot_x(roll_deg)


def vehicle_to_enu_rotation(heading_deg, pitch_deg=0.0, roll_deg=0.0):
    """Vehicle → ENU rotation ``R_yaw(ψ) · Rx(pitch) · Ry(roll)``, shape ``(..., 3, 3)``.

    Parameters
    ----------
    heading_deg : array_like
        Vehicle heading ψ, degrees clockwise from true north (forward ↦ (sin ψ, cos ψ, 0)).
    pitch_deg : array_like
        Pitch, degrees, positive nose up (rotation about the vehicle's x axis).
    roll_deg : array_like
        Roll, degrees, positive right side down (rotation about the vehicle's y axis).
    """
    heading_deg, pitch_deg, roll_deg = np.broadcast_arrays(
        np.asarray(heading_deg, dtype=np.float64),
        np.asarray(pitch_deg, dtype=np.float64),
        np.asarray(roll_deg, dtype=np.float64),
    )
    return rot_z(-heading_deg) @ rot_x(pitch_deg) @ rot_y(roll_deg)


def lidar_to_vehicle(xyz_lidar, rotation, lever_arm_m):
    """``p_vehicle = R_mount · p_lidar + lever_arm_m``.

    Parameters
    ----------
    xyz_lidar : array_like, shape (N, 3)
        Points in the LiDAR frame, metres.
    rotation : array_like, shape (3, 3)
        ``R_mount`` (see :func:`mount_rotation`).
    lever_arm_m : array_like, shape (3,)
        LiDAR origin in the vehicle frame (from the main antenna), metres.

    Returns
    -------
    numpy.ndarray, shape (N, 3)
        Points in the vehicle frame, metres, float64.
    """
    p = np.asarray(xyz_lidar, dtype=np.float64)
    return p @ np.asarray(rotation, dtype=np.float64).T + np.asarray(lever_arm_m, dtype=np.float64)


def vehicle_to_enu(xyz_vehicle, heading_deg, pitch_deg, roll_deg, antenna_enu):
    """Per-point vehicle → ENU transform, ``R_yaw(ψ) · Rx(pitch) · Ry(roll) · p + antenna``.

    Parameters
    ----------
    xyz_vehicle : array_like, shape (N, 3)
        Points in the vehicle frame, metres.
    heading_deg, pitch_deg, roll_deg : array_like, shape (N,) or scalar
        Vehicle attitude at each point's time, degrees.
    antenna_enu : array_like, shape (N, 3) or (3,)
        Main-antenna position in ENU at each point's time, metres.

    Returns
    -------
    numpy.ndarray, shape (N, 3)
        ENU metres, float64.
    """
    p = np.asarray(xyz_vehicle, dtype=np.float64)
    psi = np.deg2rad(np.asarray(heading_deg, dtype=np.float64))
    th = np.deg2rad(np.asarray(pitch_deg, dtype=np.float64))
    ph = np.deg2rad(np.asarray(roll_deg, dtype=np.float64))
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    # Ry(roll), then Rx(pitch), then R_yaw, written out so no (N, 3, 3) array is built.
    cr, sr = np.cos(ph), np.sin(ph)
    x1 = cr * x + sr * z
    z1 = -sr * x + cr * z
    cp, sp = np.cos(th), np.sin(th)
    y2 = cp * y - sp * z1
    z2 = sp * y + cp * z1
    cy, sy = np.cos(psi), np.sin(psi)
    out = np.empty_like(p)
    out[:, 0] = cy * x1 + sy * y2
    out[:, 1] = -sy * x1 + cy * y2
    out[:, 2] = z2
    out += np.asarray(antenna_enu, dtype=np.float64)
    return out


def frame_definitions() -> dict[str, str]:
    """Plain-text definitions of every frame, stored in each output's metadata."""
    return {
        "lidar": "RoboSense driver convention: x = d cos(w) cos(a), y = -d cos(w) sin(a), "
        "z = d sin(w); z along the spin axis; metres",
        "vehicle": "x right, y forward, z up; origin at the main GNSS antenna phase centre",
        "mount": "p_vehicle = Rz(yaw) Ry(pitch) Rx(roll) p_lidar + lever_arm_m",
        "enu": "WGS-84 East-North-Up at origin (lat, lon, h ellipsoidal)",
        "vehicle_to_enu": "p_enu = R_yaw(heading) Rx(pitch) Ry(roll) p_vehicle + antenna_enu; "
        "R_yaw(psi) = [[cos, sin, 0], [-sin, cos, 0], [0, 0, 1]]; heading clockwise from north, "
        "pitch nose up, roll right side down",
        "row": "x_row = e cos(t) - n sin(t), y_row = e sin(t) + n cos(t), z_row = u; "
        "t = row_angle_deg clockwise from north; +y along the rows",
        "voxel": "(i, j, k) = floor(p_row / voxel_m), grid anchored at the origin",
        "time": "UTC seconds (POSIX)",
    }
