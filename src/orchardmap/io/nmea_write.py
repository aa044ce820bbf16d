"""NMEA-0183 sentence writer: checksums, framing and the sentences an RTK heading receiver sends.

Every formatter returns one complete sentence as ``str``: ``$``, the body, ``*hh`` (XOR checksum,
two upper-case hex digits) and CR LF. Times are UTC POSIX seconds (``time_s``); the time of day
(and for RMC/ZDA the date) is taken from them. Angles are degrees, heading clockwise from true
north. Positions are WGS-84 degrees, written as ``ddmm.mmmmmmmm`` / ``dddmm.mmmmmmmm`` with
``minute_decimals`` digits (8 by default: 1e-8 arc-minute is 0.02 mm, below any RTK noise), as
high-precision RTK receivers print them.

The writer never produces a time of day of ``60.00`` s or a minute of ``60.0``: values are rounded
once, as integers, before they are split into fields.

>>> checksum("GNHDT,244.28,T")
'13'
>>> hdt(244.28)
'$GNHDT,244.28,T*13\\r\\n'
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from orchardmap.errors import InputError

__all__ = [
    "KNOTS_PER_M_S",
    "checksum",
    "sentence",
    "format_time",
    "format_lat",
    "format_lon",
    "gga",
    "rmc",
    "vtg",
    "zda",
    "hdt",
    "ths",
    "tra",
    "pashr",
    "psti036",
    "ptnl_avr",
]

#: Knots per metre per second (1 kn = 1852 m / 3600 s, exact).
KNOTS_PER_M_S = 3600.0 / 1852.0
_SECONDS_PER_DAY = 86400


def checksum(body: str | bytes) -> str:
    """XOR checksum of a sentence body (the characters between ``$`` and ``*``).

    Parameters
    ----------
    body : str or bytes
        Sentence content without the leading ``$`` (or ``!``) and without ``*hh``.

    Returns
    -------
    str
        Two upper-case hexadecimal digits.

    >>> checksum("GPGGA,003832.000,4404.1271062,N,12118.8438377,W,5,14,0.8,1127.630,M,"
    ...          "-20.300,M,1.000,0000")
    '74'
    """
    data = body.encode("ascii") if isinstance(body, str) else bytes(body)
    value = 0
    for byte in data:
        value ^= byte
    return f"{value:02X}"


def sentence(talker: str, kind: str, fields: Iterable[object]) -> str:
    """Frame one sentence: ``$`` + talker + kind + ``,`` fields + ``*hh`` + CR LF.

    Parameters
    ----------
    talker : str
        Talker id (``"GN"``, ``"GP"`` …) or ``"P"`` for proprietary sentences; may be empty when
        ``kind`` already holds the full address (``"PASHR"``).
    kind : str
        Sentence formatter (``"GGA"``, ``"HDT"``, ``"ASHR"`` …).
    fields : iterable
        Field values; ``None`` becomes an empty field, everything else ``str(value)``.

    Returns
    -------
    str
        The framed sentence, ending in ``"\\r\\n"``.

    Raises
    ------
    InputError
        When a field contains a character NMEA reserves (``$ * , ! \\r \\n``) or is not ASCII.

    >>> sentence("GN", "THS", ["244.28", "A"])
    '$GNTHS,244.28,A*11\\r\\n'
    """
    parts = []
    for value in fields:
        text = "" if value is None else str(value)
        if any(c in text for c in "$*,!\r\n") or not text.isascii():
            raise InputError(f"NMEA field {text!r} contains a reserved or non-ASCII character")
        parts.append(text)
    body = ",".join([f"{talker}{kind}", *parts])
    return f"${body}*{checksum(body)}\r\n"


def _check_finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise InputError(f"{name} must be finite, got {value}")
    return value


def _split_time(time_s: float, decimals: int) -> tuple[int, int, int, int, int]:
    """(day number since 1970-01-01, hour, minute, second, fraction as integer) after rounding."""
    time_s = _check_finite("time_s", time_s)
    scale = 10**decimals
    ticks = round(time_s * scale)
    day, tod = divmod(ticks, _SECONDS_PER_DAY * scale)
    seconds, fraction = divmod(tod, scale)
    hour, rest = divmod(seconds, 3600)
    minute, second = divmod(rest, 60)
    return day, hour, minute, second, fraction


def format_time(time_s: float, decimals: int = 2) -> str:
    """UTC time of day as ``hhmmss.ss`` (``decimals`` fractional digits; 0 gives ``hhmmss``).

    >>> format_time(1690000000.125, 3)
    '042640.125'
    >>> format_time(86399.996)
    '000000.00'
    """
    _, hour, minute, second, fraction = _split_time(time_s, decimals)
    text = f"{hour:02d}{minute:02d}{second:02d}"
    return f"{text}.{fraction:0{decimals}d}" if decimals > 0 else text


def _civil_from_days(day: int) -> tuple[int, int, int]:
    """(year, month, day) of a day number since 1970-01-01 (proleptic Gregorian)."""
    import datetime as _dt

    date = _dt.date(1970, 1, 1) + _dt.timedelta(days=day)
    return date.year, date.month, date.day


def _format_angle(
    value_deg: float, degree_digits: int, hemispheres: str, decimals: int
) -> tuple[str, str]:
    hemisphere = hemispheres[0] if value_deg >= 0 else hemispheres[1]
    scale = 10**decimals
    ticks = round(abs(value_deg) * 60 * scale)  # in 10^-decimals arc-minutes
    degrees, minute_ticks = divmod(ticks, 60 * scale)
    minutes, fraction = divmod(minute_ticks, scale)
    text = f"{degrees:0{degree_digits}d}{minutes:02d}"
    if decimals > 0:
        text += f".{fraction:0{decimals}d}"
    return text, hemisphere


def format_lat(lat_deg: float, decimals: int = 8) -> tuple[str, str]:
    """Latitude as (``ddmm.mmmmmmmm``, ``N``/``S``).

    >>> format_lat(-33.5, 4)
    ('3330.0000', 'S')
    """
    lat_deg = _check_finite("lat_deg", lat_deg)
    if not -90.0 <= lat_deg <= 90.0:
        raise InputError(f"lat_deg must be within [-90, 90], got {lat_deg}")
    return _format_angle(lat_deg, 2, "NS", decimals)


def format_lon(lon_deg: float, decimals: int = 8) -> tuple[str, str]:
    """Longitude as (``dddmm.mmmmmmmm``, ``E``/``W``); wrapped to [-180, 180).

    >>> format_lon(-121.31406396, 7)
    ('12118.8438376', 'W')
    """
    lon_deg = _check_finite("lon_deg", lon_deg)
    lon_deg = (lon_deg + 180.0) % 360.0 - 180.0
    return _format_angle(lon_deg, 3, "EW", decimals)


def _num(value: float | None, decimals: int, name: str, signed: bool = False) -> str | None:
    if value is None:
        return None
    value = _check_finite(name, value)
    text = f"{value:+.{decimals}f}" if signed else f"{value:.{decimals}f}"
    if text.lstrip("+-").strip("0.") == "":  # avoid "-0.00"
        text = ("+" if signed else "") + f"{0.0:.{decimals}f}"
    return text


def _heading(heading_deg: float, decimals: int) -> str:
    heading_deg = _check_finite("heading_deg", heading_deg) % 360.0
    text = f"{heading_deg:.{decimals}f}"
    if float(text) >= 360.0:
        text = f"{0.0:.{decimals}f}"
    return text


def gga(
    time_s: float,
    lat_deg: float,
    lon_deg: float,
    alt_msl_m: float,
    geoid_sep_m: float,
    fix_quality: int,
    satellites: int,
    hdop: float,
    age_s: float | None = None,
    station_id: int | None = None,
    *,
    talker: str = "GN",
    time_decimals: int = 2,
    minute_decimals: int = 8,
) -> str:
    """GGA: time, position, fix quality, satellites, HDOP, altitude above MSL, geoid separation.

    Parameters
    ----------
    time_s : float
        UTC POSIX seconds of the epoch (only the time of day is written).
    lat_deg, lon_deg : float
        WGS-84 latitude / longitude of the antenna, degrees.
    alt_msl_m : float
        Orthometric height (above the geoid / MSL), metres. Ellipsoidal height is
        ``alt_msl_m + geoid_sep_m``.
    geoid_sep_m : float
        Geoid separation (geoid above the WGS-84 ellipsoid), metres.
    fix_quality : int
        0 invalid, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 dead reckoning …
    satellites : int
        Satellites used.
    hdop : float
        Horizontal dilution of precision.
    age_s : float, optional
        Age of differential corrections, seconds.
    station_id : int, optional
        Differential reference station id (0–4095), written as four digits.

    >>> gga(1648514312.0, 44.06878510333, -121.31406396167, 1127.63, -20.3, 5, 14, 0.8, 1.0, 0,
    ...     talker="GP", time_decimals=3, minute_decimals=7)
    '$GPGGA,003832.000,4404.1271062,N,12118.8438377,W,5,14,0.8,1127.630,M,-20.300,M,1.000,0000*74\\r\\n'
    """
    lat, ns = format_lat(lat_deg, minute_decimals)
    lon, ew = format_lon(lon_deg, minute_decimals)
    fields = [
        format_time(time_s, time_decimals),
        lat,
        ns,
        lon,
        ew,
        int(fix_quality),
        f"{int(satellites):02d}",
        _num(hdop, 1, "hdop"),
        _num(alt_msl_m, 3, "alt_msl_m"),
        "M",
        _num(geoid_sep_m, 3, "geoid_sep_m"),
        "M",
        _num(age_s, 3 if time_decimals >= 3 else 1, "age_s"),
        None if station_id is None else f"{int(station_id):04d}",
    ]
    return sentence(talker, "GGA", fields)


def rmc(
    time_s: float,
    lat_deg: float,
    lon_deg: float,
    speed_m_s: float,
    course_deg: float | None,
    valid: bool = True,
    mode: str = "R",
    *,
    talker: str = "GN",
    time_decimals: int = 2,
    minute_decimals: int = 8,
    nav_status: str | None = None,
) -> str:
    """RMC: time, date, status, position, speed over ground (knots), course (true).

    ``mode`` is the NMEA 2.3 mode indicator (A autonomous, D differential, R RTK fixed,
    F RTK float, E dead reckoning, N not valid); ``nav_status`` (NMEA 4.1, e.g. ``"V"``) is
    appended only when given.

    >>> rmc(1648514312.0, 44.06878510333, -121.31406396167, 0.0, 171.0, mode="F", talker="GN",
    ...     time_decimals=3, minute_decimals=7, nav_status="V")
    '$GNRMC,003832.000,A,4404.1271062,N,12118.8438377,W,0.000,171.00,290322,,,F,V*20\\r\\n'
    """
    day, *_ = _split_time(time_s, time_decimals)
    year, month, mday = _civil_from_days(day)
    lat, ns = format_lat(lat_deg, minute_decimals)
    lon, ew = format_lon(lon_deg, minute_decimals)
    speed_kn = _check_finite("speed_m_s", speed_m_s) * KNOTS_PER_M_S
    fields = [
        format_time(time_s, time_decimals),
        "A" if valid else "V",
        lat,
        ns,
        lon,
        ew,
        _num(speed_kn, 3, "speed_m_s"),
        None if course_deg is None else _heading(course_deg, 2),
        f"{mday:02d}{month:02d}{year % 100:02d}",
        None,
        None,
        mode,
    ]
    if nav_status is not None:
        fields.append(nav_status)
    return sentence(talker, "RMC", fields)


def vtg(course_deg: float | None, speed_m_s: float, mode: str = "R", *, talker: str = "GN") -> str:
    """VTG: course over ground (true; magnetic left empty) and speed in knots and km/h.

    >>> vtg(171.0, 1.0, "D")
    '$GNVTG,171.00,T,,M,1.944,N,3.600,K,D*2C\\r\\n'
    """
    speed = _check_finite("speed_m_s", speed_m_s)
    fields = [
        None if course_deg is None else _heading(course_deg, 2),
        "T",
        None,
        "M",
        _num(speed * KNOTS_PER_M_S, 3, "speed_m_s"),
        "N",
        _num(speed * 3.6, 3, "speed_m_s"),
        "K",
        mode,
    ]
    return sentence(talker, "VTG", fields)


def zda(time_s: float, *, talker: str = "GN", time_decimals: int = 2) -> str:
    """ZDA: UTC time of day, day, month, four-digit year, local zone 00:00.

    >>> zda(1648514312.0, time_decimals=3)
    '$GNZDA,003832.000,29,03,2022,00,00*48\\r\\n'
    """
    day, *_ = _split_time(time_s, time_decimals)
    year, month, mday = _civil_from_days(day)
    fields = [
        format_time(time_s, time_decimals),
        f"{mday:02d}",
        f"{month:02d}",
        f"{year:04d}",
        "00",
        "00",
    ]
    return sentence(talker, "ZDA", fields)


def hdt(heading_deg: float, *, talker: str = "GN", decimals: int = 2) -> str:
    """HDT: true heading, degrees clockwise from north.

    >>> hdt(25.5, talker="GP")
    '$GPHDT,25.50,T*37\\r\\n'
    """
    return sentence(talker, "HDT", [_heading(heading_deg, decimals), "T"])


def ths(
    heading_deg: float | None, mode: str = "A", *, talker: str = "GN", decimals: int = 2
) -> str:
    """THS: true heading and its mode (A autonomous, E estimated, M manual, S simulator, V invalid).

    >>> ths(244.65)
    '$GNTHS,244.65,A*18\\r\\n'
    """
    value = None if heading_deg is None else _heading(heading_deg, decimals)
    return sentence(talker, "THS", [value, mode])


def tra(
    time_s: float,
    heading_deg: float,
    pitch_deg: float,
    roll_deg: float,
    quality: int,
    satellites: int,
    age_s: float,
    station_id: int,
    *,
    talker: str = "GP",
    time_decimals: int = 2,
) -> str:
    """TRA (UniStrong / ComNav dual-antenna attitude): heading, pitch, roll of the baseline.

    Fields: ``hhmmss.ss, heading, pitch, roll, QF, satellites, age, station id``. ``quality``
    (QF) is 0 invalid, 1 single point, 2 pseudorange differential, 4 fixed, 5 float. The talker
    is ``GP`` as those receivers send it.

    >>> tra(1690000000.0, 84.46, -0.19, 0.0, 4, 19, 1.0, 4)
    '$GPTRA,042640.00,84.46,-0.19,0.00,4,19,1.00,0004*58\\r\\n'
    """
    fields = [
        format_time(time_s, time_decimals),
        _heading(heading_deg, 2),
        _num(pitch_deg, 2, "pitch_deg"),
        _num(roll_deg, 2, "roll_deg"),
        int(quality),
        f"{int(satellites):02d}",
        _num(age_s, 2, "age_s"),
        f"{int(station_id):04d}",
    ]
    return sentence(talker, "TRA", fields)


def pashr(
    time_s: float,
    heading_deg: float,
    roll_deg: float,
    pitch_deg: float,
    heave_m: float = 0.0,
    roll_std_deg: float | None = None,
    pitch_std_deg: float | None = None,
    heading_std_deg: float | None = None,
    gnss_quality: int = 2,
    ins_status: int = 1,
    *,
    time_decimals: int = 3,
) -> str:
    """PASHR (TSS/Applanix-style attitude, sent by OxTS, Applanix, many INS): true heading,
    roll, pitch, heave and their standard deviations.

    Fields: ``hhmmss.sss, heading, T, roll, pitch, heave, roll σ, pitch σ, heading σ,
    GNSS quality (0 none, 1 GNSS, 2 RTK), INS status``. Roll positive right side down, pitch
    positive nose up, degrees.

    >>> pashr(1392842492.0, 10.51, 0.39, -0.79, -0.84, 0.151, 0.075, 0.555, 1, 0)
    '$PASHR,204132.000,010.51,T,+00.39,-00.79,-00.84,0.151,0.075,0.555,1,0*03\\r\\n'
    """

    def signed(value: float, name: str) -> str:
        value = _check_finite(name, value)
        text = f"{abs(value):05.2f}"
        sign = "-" if value < 0 and float(text) != 0.0 else "+"
        return sign + text

    heading = _heading(heading_deg, 2).zfill(6)
    fields = [
        format_time(time_s, time_decimals),
        heading,
        "T",
        signed(roll_deg, "roll_deg"),
        signed(pitch_deg, "pitch_deg"),
        signed(heave_m, "heave_m"),
        _num(roll_std_deg, 3, "roll_std_deg"),
        _num(pitch_std_deg, 3, "pitch_std_deg"),
        _num(heading_std_deg, 3, "heading_std_deg"),
        int(gnss_quality),
        int(ins_status),
    ]
    return sentence("P", "ASHR", fields)


def psti036(
    time_s: float,
    heading_deg: float,
    pitch_deg: float,
    roll_deg: float,
    mode: str = "R",
    *,
    time_decimals: int = 3,
) -> str:
    """SkyTraq ``$PSTI,036``: time, date, heading, pitch, roll, mode (N, A, D, E, F, R …).

    >>> psti036(1648514312.0, 244.28, 2.77, 0.0)
    '$PSTI,036,003832.000,290322,244.28,2.77,0.00,R*5D\\r\\n'
    """
    day, *_ = _split_time(time_s, time_decimals)
    year, month, mday = _civil_from_days(day)
    fields = [
        "036",
        format_time(time_s, time_decimals),
        f"{mday:02d}{month:02d}{year % 100:02d}",
        _heading(heading_deg, 2),
        _num(pitch_deg, 2, "pitch_deg"),
        _num(roll_deg, 2, "roll_deg"),
        mode,
    ]
    return sentence("P", "STI", fields)


def ptnl_avr(
    time_s: float,
    yaw_deg: float,
    tilt_deg: float | None,
    roll_deg: float | None,
    range_m: float,
    quality: int,
    pdop: float,
    satellites: int,
    *,
    time_decimals: int = 1,
) -> str:
    """Trimble ``$PTNL,AVR``: yaw (heading), tilt (pitch), roll of the antenna baseline.

    Fields: ``hhmmss.s, +yaw, Yaw, +tilt, Tilt, +roll, Roll, range, quality (0 none,
    1 autonomous, 2 RTK float, 3 RTK fix, 4 DGPS), PDOP, satellites``. A two-antenna system
    gives yaw and either tilt or roll; the other is left empty.

    >>> ptnl_avr(1690000000.0, 149.4688, 0.0134, None, 60.191, 3, 2.5, 6)
    '$PTNL,AVR,042640.0,+149.4688,Yaw,+0.0134,Tilt,,,60.191,3,2.5,6*06\\r\\n'
    """

    def angle(value: float | None, name: str) -> str | None:
        return None if value is None else _num(value, 4, name, signed=True)

    fields = [
        "AVR",
        format_time(time_s, time_decimals),
        angle(yaw_deg, "yaw_deg"),
        "Yaw",
        angle(tilt_deg, "tilt_deg"),
        "Tilt",
        angle(roll_deg, "roll_deg"),
        "Roll" if roll_deg is not None else None,
        _num(range_m, 3, "range_m"),
        int(quality),
        _num(pdop, 1, "pdop"),
        int(satellites),
    ]
    return sentence("P", "TNL", fields)
