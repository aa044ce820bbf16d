"""NMEA-0183 parsing and the GNSS track of a drive.

Three layers, each usable on its own:

- :func:`parse_sentence` turns one line into a :class:`Sentence` (checksum verified, fields
  decoded into values with units in their names). Any talker (GP, GN, GL, GA, BD, GB, GQ …).
  Decoded: GGA, RMC, VTG, ZDA, HDT, THS, TRA (UniStrong/ComNav attitude), PASHR (OxTS /
  Applanix-style attitude), SkyTraq ``PSTI,030`` / ``035`` / ``036`` and Trimble ``PTNL,AVR``.
  Other well-formed sentences come back with ``known = False``.
- :class:`NmeaStreamParser` cuts arbitrary byte chunks (serial, UDP, TCP) into complete
  sentences, keeping partial lines between chunks and resynchronising on garbage.
- :class:`TrackBuilder` collects sentences into a :class:`GnssTrack`: one row per GGA epoch
  with position, heights, fix quality, heading / pitch / roll and speed / course attached to
  their epoch. :func:`read_nmea_log` does all of this for a log file.

Conventions: times are UTC POSIX seconds (``time_s``); GGA carries only the time of day, the
date comes from RMC / ZDA / PSTI (the receiver), else from the host capture time, else from a
date given by the caller. Heights: ``alt_msl_m`` is GGA's altitude above the geoid (MSL),
``height_m`` the WGS-84 ellipsoidal height, ``alt_msl_m + geoid_sep_m`` (gpsd's ``altHAE``).
Heading: degrees clockwise from true north (main → slave antenna for dual-antenna receivers);
pitch positive nose up, roll positive right side down, degrees. Speed over ground in m/s.

Bad input never stops the parse: sentences with a bad checksum, malformed or unknown sentences
and garbage bytes are skipped and counted in ``stats``.
"""

from __future__ import annotations

import datetime as _dt
import gzip
import logging
import math
import os
import warnings
import zlib
from array import array
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from orchardmap.errors import InputError, NmeaChecksumError, NmeaError

__all__ = [
    "Sentence",
    "parse_sentence",
    "NmeaStreamParser",
    "TrackBuilder",
    "GnssTrack",
    "read_nmea_log",
    "iter_log_lines",
    "KNOWN_KINDS",
    "TRACK_COLUMNS",
    "FIX_NAMES",
    "RMC_MODE_QUALITY",
]

log = logging.getLogger(__name__)

#: GGA fix quality (NMEA 0183) → short name.
FIX_NAMES = {
    0: "invalid",
    1: "GPS",
    2: "DGPS",
    3: "PPS",
    4: "RTK fixed",
    5: "RTK float",
    6: "dead reckoning",
    7: "manual",
    8: "simulation",
}

NAN = float("nan")
KNOTS_TO_M_S = 1852.0 / 3600.0
KMH_TO_M_S = 1.0 / 3.6
_DAY_S = 86400.0
_HALF_DAY_S = 43200.0
#: Longest sentence accepted. NMEA-0183 allows 82 characters; proprietary sentences
#: (SkyTraq PSTI,033, u-blox PUBX) run longer, so allow generously but bounded.
MAX_SENTENCE_CHARS = 512

#: Sentence kinds this module decodes into values.
KNOWN_KINDS = (
    "GGA", "RMC", "VTG", "ZDA", "HDT", "THS", "TRA", "PASHR",
    "PSTI,030", "PSTI,035", "PSTI,036", "PTNL,AVR",
)  # fmt: skip

#: Columns of a :class:`GnssTrack`, in order.
TRACK_COLUMNS = (
    "time_s", "lat_deg", "lon_deg", "height_m", "alt_msl_m", "fix_quality", "satellites",
    "hdop", "heading_deg", "pitch_deg", "roll_deg", "speed_m_s", "course_deg", "host_time_s",
)  # fmt: skip


# --------------------------------------------------------------------------------------------
# One sentence
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Sentence:
    """One checksum-verified NMEA sentence.

    Attributes
    ----------
    talker : str
        Talker id (``"GN"``, ``"GP"`` …); ``"P"`` for proprietary sentences.
    kind : str
        Sentence type: ``"GGA"``, ``"HDT"`` …; proprietary ones with their sub-type,
        ``"PASHR"``, ``"PSTI,036"``, ``"PTNL,AVR"``.
    fields : tuple of str
        Raw data fields after the address field (for PSTI / PTNL including the sub-type).
    values : dict
        Decoded values with units in the keys (``lat_deg``, ``time_of_day_s`` …); missing
        fields are NaN (floats) or -1 (counts). Empty for kinds not decoded.
    raw : str
        The sentence as received, without line terminator.
    """

    talker: str
    kind: str
    fields: tuple[str, ...]
    values: dict[str, Any]
    raw: str

    @property
    def known(self) -> bool:
        """True when this module decodes the sentence's kind."""
        return self.kind in _DECODERS


def _xor(data: bytes) -> int:
    value = 0
    for byte in data:
        value ^= byte
    return value


def _float(text: str) -> float:
    if not text:
        return NAN
    try:
        value = float(text)
    except ValueError:
        raise NmeaError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise NmeaError(f"not a finite number: {text!r}")
    return value


def _int(text: str) -> int:
    if not text:
        return -1
    try:
        return int(text)
    except ValueError:
        try:
            value = float(text)  # some receivers print "08.0" or "4.0"
        except ValueError:
            raise NmeaError(f"not an integer: {text!r}") from None
        if not math.isfinite(value) or value != int(value):
            raise NmeaError(f"not an integer: {text!r}") from None
        return int(value)


def _time_of_day(text: str) -> float:
    """``hhmmss[.sss]`` → seconds since 00:00 UTC; NaN when empty."""
    if not text:
        return NAN
    if len(text) < 6 or not text[:6].isdigit():
        raise NmeaError(f"malformed time {text!r}")
    try:
        second = float(text[4:])
    except ValueError:
        raise NmeaError(f"malformed time {text!r}") from None
    hour = int(text[0:2])
    minute = int(text[2:4])
    if hour > 23 or minute > 59 or not 0.0 <= second < 61.0:
        raise NmeaError(f"time out of range {text!r}")
    return hour * 3600 + minute * 60 + second


def _angle(text: str, hemisphere: str, positive: str, negative: str, max_deg: float) -> float:
    """``[d]ddmm.mmmm`` + hemisphere → signed degrees."""
    if not text or not hemisphere:
        return NAN
    try:
        value = float(text)
    except ValueError:
        raise NmeaError(f"malformed coordinate {text!r}") from None
    if not 0.0 <= value <= max_deg * 100.0:  # also rejects nan / inf
        raise NmeaError(f"coordinate out of range {text!r}")
    degrees = value // 100.0
    minutes = value - degrees * 100.0  # exact: both terms have the same magnitude
    if minutes >= 60.0:
        raise NmeaError(f"minutes out of range in {text!r}")
    result = degrees + minutes * (1.0 / 60.0)
    if hemisphere == negative:
        return -result
    if hemisphere != positive:
        raise NmeaError(f"bad hemisphere {hemisphere!r}")
    return result


def _ddmmyy(text: str) -> int | None:
    """``ddmmyy`` → days since 1970-01-01 (two-digit years 80–99 → 19xx, else 20xx)."""
    if not text:
        return None
    if len(text) != 6 or not text.isdigit():
        raise NmeaError(f"malformed date {text!r}")
    day, month, year = int(text[0:2]), int(text[2:4]), int(text[4:6])
    year += 1900 if year >= 80 else 2000
    return _days(year, month, day)


def _days(year: int, month: int, day: int) -> int:
    try:
        return (_dt.date(year, month, day) - _dt.date(1970, 1, 1)).days
    except ValueError:
        raise NmeaError(f"invalid date {year:04d}-{month:02d}-{day:02d}") from None


def _get(fields: tuple[str, ...], index: int) -> str:
    return fields[index] if index < len(fields) else ""


def _need(fields: tuple[str, ...], count: int, kind: str) -> None:
    if len(fields) < count:
        raise NmeaError(f"{kind}: {len(fields)} fields, expected at least {count}")


def _dec_gga(f: tuple[str, ...]) -> dict[str, Any]:
    _need(f, 9, "GGA")
    return {
        "time_of_day_s": _time_of_day(f[0]),
        "lat_deg": _angle(f[1], f[2], "N", "S", 90.0),
        "lon_deg": _angle(f[3], f[4], "E", "W", 180.0),
        "fix_quality": _int(f[5]),
        "satellites": _int(f[6]),
        "hdop": _float(f[7]),
        "alt_msl_m": _float(f[8]),
        "geoid_sep_m": _float(_get(f, 10)),
        "age_s": _float(_get(f, 12)),
        "station_id": _int(_get(f, 13)),
    }


def _dec_rmc(f: tuple[str, ...]) -> dict[str, Any]:
    _need(f, 9, "RMC")
    speed_kn = _float(f[6])
    return {
        "time_of_day_s": _time_of_day(f[0]),
        "valid": f[1] == "A",
        "lat_deg": _angle(f[2], f[3], "N", "S", 90.0),
        "lon_deg": _angle(f[4], f[5], "E", "W", 180.0),
        "speed_m_s": speed_kn * KNOTS_TO_M_S,
        "course_deg": _float(f[7]),
        "day": _ddmmyy(f[8]),
        "mode": _get(f, 11),
    }


def _dec_vtg(f: tuple[str, ...]) -> dict[str, Any]:
    _need(f, 1, "VTG")
    if len(f) >= 7 and f[1] in ("T", ""):  # NMEA 2.3+: course,T,course,M,knots,N,kmh,K[,mode]
        course, knots, kmh, mode = f[0], f[4], _get(f, 6), _get(f, 8)
    else:  # pre-2.3 short form: course true, course magnetic, knots, km/h
        course, knots, kmh, mode = f[0], _get(f, 2), _get(f, 3), ""
    speed = _float(knots) * KNOTS_TO_M_S
    if math.isnan(speed):
        speed = _float(kmh) * KMH_TO_M_S
    return {"course_deg": _float(course), "speed_m_s": speed, "mode": mode}


def _dec_zda(f: tuple[str, ...]) -> dict[str, Any]:
    _need(f, 4, "ZDA")
    day = None
    if f[1] and f[2] and f[3]:
        day = _days(_int(f[3]), _int(f[2]), _int(f[1]))
    return {"time_of_day_s": _time_of_day(f[0]), "day": day}


def _dec_hdt(f: tuple[str, ...]) -> dict[str, Any]:
    _need(f, 1, "HDT")
    return {"heading_deg": _float(f[0])}


def _dec_ths(f: tuple[str, ...]) -> dict[str, Any]:
    _need(f, 1, "THS")
    mode = _get(f, 1)
    heading = _float(f[0])
    return {"heading_deg": NAN if mode == "V" else heading, "mode": mode}


def _dec_tra(f: tuple[str, ...]) -> dict[str, Any]:
    # $GPTRA,hhmmss.ss,heading,pitch,roll,QF,satellites,age,station*hh (UniStrong / ComNav)
    _need(f, 5, "TRA")
    quality = _int(f[4])
    valid = quality > 0
    return {
        "time_of_day_s": _time_of_day(f[0]),
        "heading_deg": _float(f[1]) if valid else NAN,
        "pitch_deg": _float(f[2]) if valid else NAN,
        "roll_deg": _float(f[3]) if valid else NAN,
        "quality": quality,
        "satellites": _int(_get(f, 5)),
        "age_s": _float(_get(f, 6)),
        "station_id": _int(_get(f, 7)),
    }


def _dec_pashr(f: tuple[str, ...]) -> dict[str, Any]:
    # OxTS / Applanix / TSS-style: time, heading, T, roll, pitch, heave, σroll, σpitch, σheading,
    # GNSS quality, INS status. Ashtech's PASHR,<ALPHA>,… sub-sentences are not attitude.
    if not f or not f[0][:1].isdigit():
        raise NmeaError("PASHR: not an attitude sentence")
    _need(f, 5, "PASHR")
    return {
        "time_of_day_s": _time_of_day(f[0]),
        "heading_deg": _float(f[1]),
        "roll_deg": _float(f[3]),
        "pitch_deg": _float(f[4]),
        "heave_m": _float(_get(f, 5)),
        "roll_std_deg": _float(_get(f, 6)),
        "pitch_std_deg": _float(_get(f, 7)),
        "heading_std_deg": _float(_get(f, 8)),
        "gnss_quality": _int(_get(f, 9)),
        "ins_status": _int(_get(f, 10)),
    }


def _dec_psti030(f: tuple[str, ...]) -> dict[str, Any]:
    # 030,time,status,lat,N,lon,E,alt MSL,vE,vN,vU,ddmmyy,mode,RTK age,RTK ratio
    _need(f, 13, "PSTI,030")
    valid = f[2] == "A" and f[12] != "N"
    v_e, v_n = _float(f[8]), _float(f[9])
    return {
        "time_of_day_s": _time_of_day(f[1]),
        "valid": valid,
        "lat_deg": _angle(f[3], f[4], "N", "S", 90.0),
        "lon_deg": _angle(f[5], f[6], "E", "W", 180.0),
        "alt_msl_m": _float(f[7]),
        "vel_e_m_s": v_e,
        "vel_n_m_s": v_n,
        "vel_u_m_s": _float(f[10]),
        "day": _ddmmyy(f[11]),
        "mode": _get(f, 12),
        "rtk_age_s": _float(_get(f, 13)),
        "rtk_ratio": _float(_get(f, 14)),
    }


def _dec_psti035(f: tuple[str, ...]) -> dict[str, Any]:
    # 035,time,ddmmyy,status,mode,E,N,U,baseline length,baseline course (moving-base heading)
    _need(f, 11, "PSTI,035")
    valid = f[3] == "A"
    return {
        "time_of_day_s": _time_of_day(f[1]),
        "day": _ddmmyy(f[2]),
        "valid": valid,
        "mode": f[4],
        "baseline_e_m": _float(f[5]),
        "baseline_n_m": _float(f[6]),
        "baseline_u_m": _float(f[7]),
        "baseline_m": _float(f[8]),
        "heading_deg": _float(f[9]) if valid else NAN,
    }


def _dec_psti036(f: tuple[str, ...]) -> dict[str, Any]:
    # 036,time,ddmmyy,heading,pitch,roll,mode (N invalid, A, D, E, F float, R fixed …)
    _need(f, 7, "PSTI,036")
    mode = f[6]
    valid = mode not in ("N", "")
    return {
        "time_of_day_s": _time_of_day(f[1]),
        "day": _ddmmyy(f[2]),
        "heading_deg": _float(f[3]) if valid else NAN,
        "pitch_deg": _float(f[4]) if valid else NAN,
        "roll_deg": _float(f[5]) if valid else NAN,
        "mode": mode,
    }


def _dec_avr(f: tuple[str, ...]) -> dict[str, Any]:
    # AVR,time,yaw,Yaw,tilt,Tilt,roll,Roll,range,quality,PDOP,satellites (Trimble)
    _need(f, 10, "PTNL,AVR")
    quality = _int(f[9])
    valid = quality > 0
    return {
        "time_of_day_s": _time_of_day(f[1]),
        "heading_deg": _float(f[2]) % 360.0 if valid else NAN,
        "pitch_deg": _float(f[4]) if valid else NAN,
        "roll_deg": _float(f[6]) if valid else NAN,
        "range_m": _float(f[8]),
        "quality": quality,
        "pdop": _float(_get(f, 10)),
        "satellites": _int(_get(f, 11)),
    }


_DECODERS = {
    "GGA": _dec_gga,
    "RMC": _dec_rmc,
    "VTG": _dec_vtg,
    "ZDA": _dec_zda,
    "HDT": _dec_hdt,
    "THS": _dec_ths,
    "TRA": _dec_tra,
    "PASHR": _dec_pashr,
    "PSTI,030": _dec_psti030,
    "PSTI,035": _dec_psti035,
    "PSTI,036": _dec_psti036,
    "PTNL,AVR": _dec_avr,
}


def _split(line: str | bytes) -> tuple[str, str]:
    """Check framing and checksum; return (body, text) of a sentence."""
    if isinstance(line, (bytes, bytearray, memoryview)):
        raw = bytes(line).strip()
        if not raw.isascii():
            raise NmeaError("sentence contains non-ASCII bytes")
        text = raw.decode("ascii")
    elif isinstance(line, str):
        text = line.strip()
        if not text.isascii():
            raise NmeaError("sentence contains non-ASCII characters")
    else:
        raise NmeaError(f"expected str or bytes, got {type(line).__name__}")
    if len(text) < 4 or text[0] not in "$!":
        raise NmeaError(f"not an NMEA sentence: {text[:40]!r}")
    if len(text) > MAX_SENTENCE_CHARS:
        raise NmeaError(f"sentence longer than {MAX_SENTENCE_CHARS} characters")
    star = text.rfind("*")
    if star < 0 or len(text) - star != 3:
        raise NmeaError(f"no checksum: {text[:40]!r}")
    body = text[1:star]
    try:
        expected = int(text[star + 1 :], 16)
    except ValueError:
        raise NmeaError(f"malformed checksum {text[star:]!r}") from None
    if _xor(body.encode("ascii")) != expected:
        raise NmeaChecksumError(f"checksum mismatch: {text[:60]!r}")
    return body, text


def _address(parts: list[str]) -> tuple[str, str, tuple[str, ...]]:
    address = parts[0]
    if not address or not address.isalnum():
        raise NmeaError(f"malformed address field {address!r}")
    if address[0] == "P":
        if address in ("PSTI", "PTNL") and len(parts) > 1:
            return "P", f"{address},{parts[1]}", tuple(parts[1:])
        return "P", address, tuple(parts[1:])
    if len(address) < 3:
        raise NmeaError(f"malformed address field {address!r}")
    return address[:2], address[2:], tuple(parts[1:])


def parse_sentence(line: str | bytes) -> Sentence:
    """Parse and verify one NMEA-0183 sentence.

    Parameters
    ----------
    line : str or bytes
        One sentence, ``$…*hh``, with or without the CR LF terminator.

    Returns
    -------
    Sentence
        Talker, kind, raw fields and (for the kinds in :data:`KNOWN_KINDS`) decoded values.

    Raises
    ------
    NmeaChecksumError
        The ``*hh`` checksum does not match.
    NmeaError
        Anything else malformed: no ``$``, no checksum, non-ASCII, a field of a decoded kind
        that is not a number / time / coordinate.

    Examples
    --------
    >>> s = parse_sentence("$GNHDT,244.28,T*13")
    >>> s.talker, s.kind, s.values["heading_deg"]
    ('GN', 'HDT', 244.28)
    >>> parse_sentence("$PSTI,036,003832.000,290322,244.28,2.77,0.00,R*5D").values["pitch_deg"]
    2.77
    """
    body, text = _split(line)
    return _decode(body, text)


def _decode(body: str, text: str) -> Sentence:
    talker, kind, fields = _address(body.split(","))
    decoder = _DECODERS.get(kind)
    if decoder is None:
        return Sentence(talker, kind, fields, {}, text)
    try:
        values = decoder(fields)
    except NmeaError:
        raise
    except (ValueError, IndexError, OverflowError) as exc:  # any other malformed field
        raise NmeaError(f"{kind}: {exc}") from None
    return Sentence(talker, kind, fields, values, text)


_HEX = np.full(256, -1, dtype=np.int16)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEX[_c] = 10 + _i


def _verify_block(lines: list[bytes]) -> np.ndarray:
    """Framing and checksum of many stripped lines at once.

    Returns an int8 array: 0 good, 1 bad checksum, 2 malformed (no ``$``/``!``, no ``*hh``,
    non-ASCII, too short or too long).
    """
    n = len(lines)
    status = np.full(n, 2, dtype=np.int8)
    if n == 0:
        return status
    lengths = np.fromiter(map(len, lines), dtype=np.int64, count=n)
    stars = np.fromiter((line.rfind(b"*") for line in lines), dtype=np.int64, count=n)
    ascii_ok = np.fromiter(map(bytes.isascii, lines), dtype=bool, count=n)
    joined = np.frombuffer(b"".join(lines), dtype=np.uint8)
    offsets = np.zeros(n, dtype=np.int64)
    np.cumsum(lengths[:-1], out=offsets[1:])
    framed = (
        ascii_ok
        & (lengths >= 4)
        & (lengths <= MAX_SENTENCE_CHARS)
        & (stars >= 2)
        & (lengths - stars == 3)
    )
    idx = np.flatnonzero(framed)
    if len(idx) == 0:
        return status
    first = joined[offsets[idx]]
    start_ok = (first == ord("$")) | (first == ord("!"))
    idx = idx[start_ok]
    if len(idx) == 0:
        return status
    hi = _HEX[joined[offsets[idx] + stars[idx] + 1]]
    lo = _HEX[joined[offsets[idx] + stars[idx] + 2]]
    hex_ok = (hi >= 0) & (lo >= 0)
    idx, hi, lo = idx[hex_ok], hi[hex_ok], lo[hex_ok]
    if len(idx) == 0:
        return status
    body_start = offsets[idx] + 1
    body_end = offsets[idx] + stars[idx]
    bounds = np.empty(2 * len(idx), dtype=np.int64)
    bounds[0::2] = body_start
    bounds[1::2] = body_end
    # reduceat over [start, end) pairs; a trailing index equal to len(joined) is not allowed
    padded = np.concatenate([joined, np.zeros(1, dtype=np.uint8)])
    xor = np.bitwise_xor.reduceat(padded, bounds)[0::2]
    xor = np.where(body_end > body_start, xor, 0)
    status[idx] = np.where(xor == (hi * 16 + lo), 0, 1)
    return status


# --------------------------------------------------------------------------------------------
# Byte stream → sentences
# --------------------------------------------------------------------------------------------


class NmeaStreamParser:
    """Cut a byte stream into complete NMEA sentences.

    Feed arbitrary chunks (as read from a serial port, UDP datagrams, a TCP stream); get back
    the complete sentences they finish. Partial lines are kept for the next chunk; bytes that
    cannot belong to a sentence (binary protocol messages, line noise) are dropped and counted,
    and the parser resynchronises on the next ``$`` / ``!``.

    Parameters
    ----------
    verify : bool
        Drop (and count) sentences whose checksum is wrong or missing. Default True.

    Attributes
    ----------
    stats : dict
        ``sentences`` yielded, ``bytes_in``, ``bytes_dropped``, ``bad_checksum``,
        ``malformed`` (no checksum, non-ASCII, too long), ``partial_dropped`` (a sentence cut
        off by a new ``$`` before its end).

    Examples
    --------
    >>> p = NmeaStreamParser()
    >>> p.feed(b"\\x00\\xff$GNHDT,24")
    []
    >>> p.feed(b"4.28,T*13\\r\\n$GNTHS")
    [b'$GNHDT,244.28,T*13']
    >>> p.stats["bytes_dropped"]
    2
    """

    def __init__(self, *, verify: bool = True) -> None:
        self.verify = verify
        self._buffer = bytearray()
        self.stats: dict[str, int] = {
            "sentences": 0,
            "bytes_in": 0,
            "bytes_dropped": 0,
            "bad_checksum": 0,
            "malformed": 0,
            "partial_dropped": 0,
        }

    def feed(self, chunk: bytes) -> list[bytes]:
        """Add bytes; return the complete sentences (without line terminator) they finish."""
        if not isinstance(chunk, (bytes, bytearray, memoryview)):
            raise InputError(f"NmeaStreamParser.feed expects bytes, got {type(chunk).__name__}")
        chunk = bytes(chunk)
        self.stats["bytes_in"] += len(chunk)
        buf = self._buffer
        buf += chunk
        out: list[bytes] = []
        pos = 0
        n = len(buf)
        while pos < n:
            start = _find_start(buf, pos)
            if start < 0:
                self.stats["bytes_dropped"] += _non_eol(buf, pos, n)
                pos = n
                break
            if start > pos:
                self.stats["bytes_dropped"] += _non_eol(buf, pos, start)
            end = _find_end(buf, start + 1)
            nxt = _find_start(buf, start + 1, end if end >= 0 else n)
            if nxt >= 0:  # a new sentence begins before this one ended: drop the fragment
                self.stats["partial_dropped"] += 1
                self.stats["bytes_dropped"] += nxt - start
                pos = nxt
                continue
            if end < 0:
                if n - start > MAX_SENTENCE_CHARS:
                    self.stats["malformed"] += 1
                    self.stats["bytes_dropped"] += n - start
                    pos = n
                else:
                    pos = start
                break
            line = bytes(buf[start:end])
            pos = end + 1
            self._accept(line, out)
        del buf[:pos]
        return out

    def _accept(self, line: bytes, out: list[bytes]) -> None:
        if not line.isascii() or len(line) > MAX_SENTENCE_CHARS:
            self.stats["malformed"] += 1
            self.stats["bytes_dropped"] += len(line)
            return
        if self.verify:
            star = line.rfind(b"*")
            if star < 0 or len(line) - star != 3:
                self.stats["malformed"] += 1
                self.stats["bytes_dropped"] += len(line)
                return
            try:
                expected = int(line[star + 1 :], 16)
            except ValueError:
                self.stats["malformed"] += 1
                self.stats["bytes_dropped"] += len(line)
                return
            if _xor(line[1:star]) != expected:
                self.stats["bad_checksum"] += 1
                self.stats["bytes_dropped"] += len(line)
                return
        self.stats["sentences"] += 1
        out.append(line)

    def flush(self) -> list[bytes]:
        """At the end of the stream: return a last unterminated sentence if it is complete."""
        rest = bytes(self._buffer).strip()
        self._buffer.clear()
        out: list[bytes] = []
        if rest:
            if rest[:1] in (b"$", b"!"):
                self._accept(rest, out)
            else:
                self.stats["bytes_dropped"] += len(rest)
        return out


def _non_eol(buf: bytearray, start: int, stop: int) -> int:
    """Bytes in buf[start:stop] other than line terminators."""
    return len(bytes(buf[start:stop]).translate(None, b"\r\n"))


def _find_start(buf: bytearray, pos: int, end: int | None = None) -> int:
    stop = len(buf) if end is None else end
    a = buf.find(b"$", pos, stop)
    b = buf.find(b"!", pos, stop)
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


def _find_end(buf: bytearray, pos: int) -> int:
    a = buf.find(b"\r", pos)
    b = buf.find(b"\n", pos)
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


# --------------------------------------------------------------------------------------------
# The GNSS track
# --------------------------------------------------------------------------------------------


@dataclass
class GnssTrack:
    """One row per GNSS epoch (GGA time), columns as equal-length numpy arrays.

    Attributes
    ----------
    time_s : ndarray of float64, shape (n,)
        UTC POSIX seconds of the epoch.
    lat_deg, lon_deg : ndarray of float64
        WGS-84 latitude / longitude of the (main) antenna, degrees; NaN without a position.
    height_m : ndarray of float64
        Ellipsoidal (WGS-84) height, metres: ``alt_msl_m + geoid separation``. NaN when the
        receiver sends no geoid separation and none was given.
    alt_msl_m : ndarray of float64
        GGA altitude above mean sea level (the geoid), metres.
    fix_quality : ndarray of int8
        GGA quality: 0 invalid, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 dead reckoning …
    satellites : ndarray of int16
        Satellites used (-1 when not sent).
    hdop : ndarray of float32
    heading_deg, pitch_deg, roll_deg : ndarray of float64
        Attitude at the epoch (heading clockwise from true north; pitch nose up, roll right side
        down), degrees, NaN where no attitude sentence covers the epoch.
    speed_m_s, course_deg : ndarray of float64
        Speed and course over ground (RMC / VTG / PSTI,030).
    host_time_s : ndarray of float64
        Host capture time of the GGA sentence (NaN where absent).
    stats : dict
        Counts: sentences by kind, talkers, bad checksums, malformed / unknown sentences,
        fix-quality counts, heading / pitch-roll availability and sources, time gaps and
        backward jumps, midnight rollovers, where the date came from.
    """

    time_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    height_m: np.ndarray
    alt_msl_m: np.ndarray
    fix_quality: np.ndarray
    satellites: np.ndarray
    hdop: np.ndarray
    heading_deg: np.ndarray
    pitch_deg: np.ndarray
    roll_deg: np.ndarray
    speed_m_s: np.ndarray
    course_deg: np.ndarray
    host_time_s: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    def columns(self) -> dict[str, np.ndarray]:
        """The columns as a dict (name → array), in :data:`TRACK_COLUMNS` order."""
        return {name: getattr(self, name) for name in TRACK_COLUMNS}

    def to_pandas(self):  # noqa: ANN201 - pandas is an optional import here
        """The columns as a :class:`pandas.DataFrame`."""
        import pandas as pd

        return pd.DataFrame(self.columns())

    def select(self, mask: np.ndarray) -> GnssTrack:
        """Rows where ``mask`` (bool or index array) holds; stats are kept as they were."""
        return GnssTrack(
            **{name: getattr(self, name)[mask] for name in TRACK_COLUMNS}, stats=self.stats
        )

    def monotonic(self) -> GnssTrack:
        """Rows whose time is later than every earlier row (drops backward jumps), for
        interpolation in time."""
        t = self.time_s
        if len(t) == 0:
            return self
        running = np.maximum.accumulate(t)
        keep = np.ones(len(t), dtype=bool)
        keep[1:] = t[1:] > running[:-1]
        return self.select(keep)


#: RMC mode indicator (NMEA 2.3+, field 12) → GGA fix quality, for epochs made from RMC alone.
RMC_MODE_QUALITY = {"N": 0, "A": 1, "D": 2, "P": 3, "R": 4, "F": 5, "E": 6, "M": 7, "S": 8}


def _rmc_as_epoch(v: dict[str, Any]) -> dict[str, Any]:
    """A valid RMC's values as the GGA fields an epoch takes (no height, satellites or HDOP)."""
    return {
        "time_of_day_s": v["time_of_day_s"],
        "lat_deg": v["lat_deg"],
        "lon_deg": v["lon_deg"],
        "alt_msl_m": NAN,
        "geoid_sep_m": NAN,
        "fix_quality": RMC_MODE_QUALITY.get((v.get("mode") or "A")[:1], 1),
        "satellites": -1,
        "hdop": NAN,
    }


#: Sentences of one receiver output burst arrive within this time of each other (host clock)
#: when the epoch interval is not known yet.
_BURST_S = 0.05

#: values per epoch of each cycle-attached (timeless) sentence kind
_SLOT_WIDTH = {"HDT": 1, "THS": 1, "VTG": 2}


def _wrap_day(dt: float) -> float:
    return (dt + _HALF_DAY_S) % _DAY_S - _HALF_DAY_S


class TrackBuilder:
    """Collect NMEA sentences into a :class:`GnssTrack`.

    Each GGA with a time opens an epoch. Sentences with their own time (RMC, ZDA, TRA, PASHR,
    PSTI, PTNL,AVR) are matched to the epoch of the same time; attitude and speed between
    epochs are interpolated (heading on the circle) when two samples bracket the epoch within
    ``max_interp_gap_s``. Sentences without a time (HDT, THS, VTG) belong to the receiver's
    output cycle, which starts with GGA: they go to the latest epoch (as gpsd reports them),
    or, when host capture times show they arrived in the next output burst (more than half an
    epoch interval, or 50 ms before the interval is known, after the latest GGA), to the next
    epoch. One of each kind per epoch is
    kept; those before the first epoch are counted as ``unattached``.

    Heading per epoch, first available of: an attitude sentence at the epoch's time (TRA,
    PSTI,036, PTNL,AVR, PASHR), HDT, THS, PSTI,035 moving-base bearing, attitude interpolated
    between neighbouring samples.

    Parameters
    ----------
    date : datetime.date or str, optional
        UTC date of the first epoch (``"YYYY-MM-DD"``) when neither the receiver (RMC / ZDA /
        PSTI) nor host capture times give one.
    geoid_sep_m : float, optional
        Geoid separation to use where GGA leaves that field empty (some receivers, e.g. OxTS,
        do); otherwise ``height_m`` is NaN there.
    max_interp_gap_s : float
        Longest gap between two samples across which attitude / speed are interpolated.
    gap_factor : float
        An epoch interval longer than ``gap_factor`` times the median interval (and longer
        than the median by at least 50 ms) counts as a time gap.
    rmc_epochs : bool
        Each valid RMC opens an epoch instead (for a receiver that sends RMC alone, such as the
        one wired to a Velodyne's GPS input): position from the RMC, no height (NaN), fix
        quality from its mode indicator (:data:`RMC_MODE_QUALITY`; GPS when it has none).

    Examples
    --------
    >>> from orchardmap.io import nmea_write as w
    >>> b = TrackBuilder()
    >>> b.feed(w.gga(1690000000.0, 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6))
    >>> b.feed(w.hdt(123.4)); b.feed(w.zda(1690000000.0))
    >>> track = b.finish()
    >>> float(track.time_s[0]), float(track.height_m[0]), float(track.heading_deg[0])
    (1690000000.0, 547.0, 123.4)
    """

    def __init__(
        self,
        *,
        date: _dt.date | str | None = None,
        geoid_sep_m: float | None = None,
        max_interp_gap_s: float = 1.0,
        gap_factor: float = 2.5,
        rmc_epochs: bool = False,
    ) -> None:
        self.rmc_epochs = bool(rmc_epochs)
        if isinstance(date, str):
            try:
                date = _dt.date.fromisoformat(date)
            except ValueError:
                raise InputError(f"date must be YYYY-MM-DD, got {date!r}") from None
        self._given_day = None if date is None else (date - _dt.date(1970, 1, 1)).days
        self._geoid_sep_m = None if geoid_sep_m is None else float(geoid_sep_m)
        self.max_interp_gap_s = float(max_interp_gap_s)
        self.gap_factor = float(gap_factor)
        self.stats: dict[str, Any] = {
            "sentences": {},
            "talkers": {},
            "bad_checksum": 0,
            "malformed": 0,
            "unknown": 0,
            "invalid_fields": 0,
            "gga_without_time": 0,
            "duplicate_epochs": 0,
            "unattached": 0,
            "repeated_in_epoch": 0,
        }
        self._malformed_examples: list[str] = []
        self._kind_counts: dict[str, int] = self.stats["sentences"]
        self._talker_counts: dict[str, int] = self.stats["talkers"]
        self._buf: list[bytes] = []
        self._buf_hosts: list[float | None] = []
        # per-epoch columns
        # per-epoch columns (compact typed arrays: a long drive stays small)
        self._trel = array("d")  # seconds: time of day + whole days since the first epoch
        self._lat = array("d")
        self._lon = array("d")
        self._alt = array("d")
        self._sep = array("d")
        self._fix = array("b")
        self._sats = array("h")
        self._hdop = array("d")
        self._host = array("d")
        # cycle-attached (timeless) values, at most one per epoch and kind, in epoch order:
        # kind -> (epoch indices, values flat, _SLOT_WIDTH per epoch). Typed arrays, not a dict
        # of tuples: those were about seven Python objects per epoch (key, tuple and floats),
        # freed together at the end among the parse's longer-lived objects, which then held
        # pymalloc's arenas in proportion to the drive's length for the rest of the build
        # (4 MiB on a 22-minute drive)
        self._slots: dict[str, tuple[array, array]] = {
            k: (array("q"), array("d")) for k in _SLOT_WIDTH}
        self._pending: dict[str, tuple[tuple[float, ...], float]] = {}
        # timed samples, flat rows: (t_rel, heading, pitch, roll), (t_rel, heading),
        # (t_rel, speed, course), (t_rel, speed, course)
        self._att = array("d")
        self._b035 = array("d")
        self._rmc = array("d")
        self._p030 = array("d")
        self._att_sources: dict[str, int] = {}
        # date anchors (an RMC or ZDA every epoch on most receivers), flat rows as the timed
        # samples: (epochs so far, t_rel, day number)
        self._anchors = array("d")
        self._ref: tuple[float, float] | None = None  # (time of day, t_rel) of the last GGA
        self._rollovers = 0

    # ---- input -----------------------------------------------------------------------------

    def feed(
        self, sentence_bytes: bytes | str | Sentence, host_time_s: float | None = None
    ) -> None:
        """Add one sentence (or a datagram / line block holding several).

        Parameters
        ----------
        sentence_bytes : bytes, str or Sentence
            ``$…*hh`` with or without CR LF; several sentences separated by line breaks are
            taken one by one. Bad sentences are counted in ``stats`` and skipped, never raised.
        host_time_s : float, optional
            Host capture time (UTC POSIX seconds) of this sentence.

        Notes
        -----
        Sentences are buffered and verified in blocks; ``stats`` is complete after
        :meth:`finish`.
        """
        if isinstance(sentence_bytes, Sentence):
            self._flush()
            self._add(sentence_bytes, host_time_s)
            return
        if isinstance(sentence_bytes, bytes):
            data = sentence_bytes
        elif isinstance(sentence_bytes, (bytearray, memoryview)):
            data = bytes(sentence_bytes)
        elif isinstance(sentence_bytes, str):
            data = sentence_bytes.encode("utf-8", "replace")  # non-ASCII fails verification
        else:
            self._bad("malformed", f"not bytes or str: {type(sentence_bytes).__name__}")
            return
        data = data.strip()
        if not data:
            return
        buf = self._buf
        hosts = self._buf_hosts
        if b"\n" in data or b"\r" in data:
            for line in data.splitlines():
                line = line.strip()
                if line[:1] == b"\\":
                    line, tag_host = _tag_block(line)
                    buf.append(line)
                    hosts.append(tag_host if host_time_s is None else host_time_s)
                elif line:
                    buf.append(line)
                    hosts.append(host_time_s)
        elif data[:1] == b"\\":
            line, tag_host = _tag_block(data)
            buf.append(line)
            hosts.append(tag_host if host_time_s is None else host_time_s)
        else:
            buf.append(data)
            hosts.append(host_time_s)
        if len(buf) >= _BLOCK_LINES:
            self._flush()

    def _feed_lines(self, lines: list[bytes], hosts: list[float | None]) -> None:
        """Stripped lines and their host times, verified and decoded as one block."""
        self._flush()
        _feed_block(self, lines, hosts)

    def _flush(self) -> None:
        # Sentences are buffered and verified in blocks (numpy checksums); nothing depends on
        # them before finish(), so the deferral is invisible.
        if self._buf:
            lines, hosts = self._buf, self._buf_hosts
            self._buf, self._buf_hosts = [], []
            _feed_block(self, lines, hosts)

    def _feed_verified(self, text: str, host_time_s: float | None) -> None:
        """A line whose framing and checksum were already verified (see _verify_block)."""
        star = text.rfind("*")
        try:
            sentence = _decode(text[1:star], text)
        except NmeaError as exc:
            self._bad("invalid_fields", str(exc))
            return
        self._add(sentence, host_time_s)

    def feed_many(
        self,
        sentences: Iterable[bytes | str | Sentence],
        host_times_s: Iterable[float | None] | None = None,
    ) -> None:
        """Feed several sentences (optionally with one host time each)."""
        if host_times_s is None:
            for s in sentences:
                self.feed(s)
        else:
            for s, t in zip(sentences, host_times_s, strict=True):
                self.feed(s, t)

    def _bad(self, key: str, message: str) -> None:
        self.stats[key] += 1
        if len(self._malformed_examples) < 5:
            self._malformed_examples.append(message)

    def _trel_of(self, tod: float) -> float:
        if self._ref is None:
            return tod
        ref_tod, ref_trel = self._ref
        return ref_trel + _wrap_day(tod - ref_tod)

    def _add(self, s: Sentence, host_time_s: float | None) -> None:
        kind = s.kind
        counts = self._kind_counts
        counts[kind] = counts.get(kind, 0) + 1
        talkers = self._talker_counts
        talkers[s.talker] = talkers.get(s.talker, 0) + 1
        v = s.values
        if kind not in _DECODERS:
            self.stats["unknown"] += 1
            return
        if kind == "GGA":
            self._add_gga(v, host_time_s)
        elif kind == "HDT":
            self._slot("HDT", (v["heading_deg"],), host_time_s)
        elif kind == "THS":
            self._slot("THS", (v["heading_deg"],), host_time_s)
        elif kind == "VTG":
            if v["mode"] == "N":
                self._slot("VTG", (NAN, NAN), host_time_s)
            else:
                self._slot("VTG", (v["speed_m_s"], v["course_deg"]), host_time_s)
        else:
            tod = v.get("time_of_day_s", NAN)
            if math.isnan(tod):
                return
            trel = self._trel_of(tod)
            day = v.get("day")
            if kind == "RMC" and not v["valid"]:
                day = None  # receivers print placeholder dates (060180 …) before a fix
            if day is not None:
                self._anchors.extend((len(self._trel), trel, int(day)))
                if self._ref is None:  # a date sentence before any GGA sets the time reference
                    self._ref = (tod, trel)
            if kind == "RMC":
                if v["valid"]:
                    if self.rmc_epochs:
                        self._add_gga(_rmc_as_epoch(v), host_time_s)
                    self._rmc.extend((trel, v["speed_m_s"], v["course_deg"]))
            elif kind in ("TRA", "PASHR", "PSTI,036", "PTNL,AVR"):
                if not math.isnan(v["heading_deg"]) or not math.isnan(v["pitch_deg"]):
                    self._att.extend((trel, v["heading_deg"], v["pitch_deg"], v["roll_deg"]))
                    self._att_sources[kind] = self._att_sources.get(kind, 0) + 1
            elif kind == "PSTI,035":
                if not math.isnan(v["heading_deg"]):
                    self._b035.extend((trel, v["heading_deg"]))
            elif kind == "PSTI,030":
                if v["valid"] and not math.isnan(v["vel_e_m_s"]):
                    ve, vn = v["vel_e_m_s"], v["vel_n_m_s"]
                    course = math.degrees(math.atan2(ve, vn)) % 360.0
                    self._p030.extend((trel, math.hypot(ve, vn), course))

    def _add_gga(self, v: dict[str, Any], host_time_s: float | None) -> None:
        tod = v["time_of_day_s"]
        if math.isnan(tod):
            self.stats["gga_without_time"] += 1
            return
        if self._ref is not None:
            ref_tod, ref_trel = self._ref
            if self._trel and abs(tod - ref_tod) < 1e-6 and abs(ref_trel - self._trel[-1]) < 1e-9:
                # the same epoch again (another talker, or a repeated sentence)
                self.stats["duplicate_epochs"] += 1
                return
            raw = tod - ref_tod
            if raw < -_HALF_DAY_S:
                self._rollovers += 1
        trel = self._trel_of(tod)
        self._ref = (tod, trel)
        index = len(self._trel)
        self._trel.append(trel)
        self._lat.append(v["lat_deg"])
        self._lon.append(v["lon_deg"])
        self._alt.append(v["alt_msl_m"])
        self._sep.append(v["geoid_sep_m"])
        q = v["fix_quality"]
        self._fix.append(q if 0 <= q <= 127 else 0)
        sats = v["satellites"]
        self._sats.append(sats if -1 <= sats <= 32767 else -1)
        self._hdop.append(v["hdop"])
        host = NAN if host_time_s is None else float(host_time_s)
        self._host.append(host)
        if self._pending:
            for kind, (value, sent) in self._pending.items():
                if index == 0 and (math.isnan(host) or host - sent > _BURST_S):
                    self.stats["unattached"] += 1  # the tail of a cycle before the log began
                    continue
                self._put_slot(kind, index, value)
            self._pending.clear()

    def _slot(self, kind: str, value: tuple[float, ...], host_time_s: float | None) -> None:
        current = len(self._trel) - 1
        if host_time_s is not None:
            if current < 0:
                self._pending[kind] = (value, host_time_s)
                return
            epoch_host = self._host[current]
            if not math.isnan(epoch_host):
                interval = self._trel[current] - self._trel[current - 1] if current > 0 else 0.0
                limit = 0.5 * interval if interval > 0 else _BURST_S
                if host_time_s - epoch_host > limit:
                    # arrived in the next output burst, before that burst's GGA
                    self._pending[kind] = (value, host_time_s)
                    return
        elif current < 0:
            self.stats["unattached"] += 1
            return
        held = self._slots[kind][0]
        if held and held[-1] == current:
            self.stats["repeated_in_epoch"] += 1  # keep the first of the epoch
            return
        self._put_slot(kind, current, value)

    def _put_slot(self, kind: str, index: int, value: tuple[float, ...]) -> None:
        """Attach ``value`` to epoch ``index`` (the latest: indices only grow)."""
        idx, val = self._slots[kind]
        idx.append(index)
        val.extend(value)

    # ---- output ----------------------------------------------------------------------------

    def finish(self) -> GnssTrack:
        """Build the track from everything fed so far (the builder can keep being fed)."""
        self._flush()
        n = len(self._trel)
        trel = np.array(self._trel, dtype=np.float64)
        stats = dict(self.stats)
        stats["sentences"] = dict(self.stats["sentences"])
        stats["talkers"] = dict(self.stats["talkers"])
        stats["epochs"] = n
        stats["rollovers"] = self._rollovers
        if self._malformed_examples:
            stats["examples"] = list(self._malformed_examples)

        base_s, date_source = self._day_base(trel)
        stats["date_source"] = date_source
        time_s = trel + base_s

        alt = np.array(self._alt, dtype=np.float64)
        sep = np.array(self._sep, dtype=np.float64)
        missing_sep = np.isnan(sep) & ~np.isnan(alt)
        stats["geoid_sep_missing"] = int(missing_sep.sum())
        if self._geoid_sep_m is not None:
            sep = np.where(np.isnan(sep), self._geoid_sep_m, sep)

        heading, pitch, roll, sources = self._attitude(trel)
        speed, course = self._motion(trel)

        fix = np.array(self._fix, dtype=np.int8)
        values, counts = np.unique(fix, return_counts=True)
        stats["fix_quality"] = {int(q): int(c) for q, c in zip(values, counts, strict=True)}
        n_heading = int(np.count_nonzero(~np.isnan(heading)))
        stats["heading_available"] = n_heading > 0
        stats["heading_epochs"] = n_heading
        stats["heading_sources"] = sources
        stats["pitch_roll_available"] = bool(np.any(~np.isnan(pitch)) or np.any(~np.isnan(roll)))
        stats.update(_time_stats(time_s, self.gap_factor))

        track = GnssTrack(
            time_s=time_s,
            lat_deg=np.array(self._lat, dtype=np.float64),
            lon_deg=np.array(self._lon, dtype=np.float64),
            height_m=alt + sep,
            alt_msl_m=alt,
            fix_quality=fix,
            satellites=np.array(self._sats, dtype=np.int16),
            hdop=np.array(self._hdop, dtype=np.float32),
            heading_deg=heading,
            pitch_deg=pitch,
            roll_deg=roll,
            speed_m_s=speed,
            course_deg=course,
            host_time_s=np.array(self._host, dtype=np.float64),
            stats=stats,
        )
        return track

    def _day_base(self, trel: np.ndarray) -> tuple[np.ndarray | float, str]:
        """Seconds to add to t_rel (per epoch) for UTC POSIX time, and where the date came from."""
        n = len(trel)
        if self._anchors:
            anchors = np.array(self._anchors, dtype=np.float64).reshape(-1, 3)
            a_epochs = anchors[:, 0].astype(np.int64)
            a_trel, a_day = anchors[:, 1], anchors[:, 2]
            # anchor time of day = t_rel mod day; a whole number of days separates t_rel and UTC
            a_base_days = np.round((a_day * _DAY_S + np.mod(a_trel, _DAY_S) - a_trel) / _DAY_S)
            if n == 0:
                return 0.0, "receiver"
            # per epoch: the latest anchor seen before the epoch was opened (else the first)
            idx = np.searchsorted(a_epochs, np.arange(n), side="right") - 1
            idx = np.clip(idx, 0, len(a_epochs) - 1)
            return a_base_days[idx] * _DAY_S, "receiver"
        host = np.array(self._host, dtype=np.float64)
        has_host = ~np.isnan(host)
        if np.any(has_host):
            days = np.round((host[has_host] - trel[has_host]) / _DAY_S)
            return float(np.median(days)) * _DAY_S, "host"
        if self._given_day is not None:
            return float(self._given_day) * _DAY_S, "given"
        if n:
            warnings.warn(
                "NMEA has no date (no RMC/ZDA/PSTI, no host time, no date given): "
                "times are seconds since 1970-01-01 plus the time of day",
                stacklevel=3,
            )
        return 0.0, "none"

    def _attitude(
        self, trel: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
        n = len(trel)
        heading = np.full(n, np.nan)
        pitch = np.full(n, np.nan)
        roll = np.full(n, np.nan)
        source = np.zeros(n, dtype=np.int8)  # 0 none, 1 exact, 2 HDT, 3 THS, 4 PSTI035, 5 interp
        exact_mask = np.zeros(n, dtype=bool)
        interp_h = interp_p = interp_r = None
        if self._att and n:
            att = np.array(self._att, dtype=np.float64).reshape(-1, 4)
            att = att[np.argsort(att[:, 0], kind="stable")]
            ex_idx, ex_ok = _exact_match(att[:, 0], trel)
            exact_mask = ex_ok
            heading[ex_ok] = att[ex_idx[ex_ok], 1] % 360.0
            pitch[ex_ok] = att[ex_idx[ex_ok], 2]
            roll[ex_ok] = att[ex_idx[ex_ok], 3]
            source[ex_ok & ~np.isnan(heading)] = 1
            interp_h = _interp(att[:, 0], att[:, 1], trel, self.max_interp_gap_s, circular=True)
            interp_p = _interp(att[:, 0], att[:, 2], trel, self.max_interp_gap_s)
            interp_r = _interp(att[:, 0], att[:, 3], trel, self.max_interp_gap_s)
        for code, kind in ((2, "HDT"), (3, "THS")):
            idx, val = self._slot_arrays(kind)
            if idx.size:
                take = np.isnan(heading[idx]) & ~np.isnan(val)
                heading[idx[take]] = val[take] % 360.0
                source[idx[take]] = code
        if self._b035 and n:
            b = np.array(self._b035, dtype=np.float64).reshape(-1, 2)
            b = b[np.argsort(b[:, 0], kind="stable")]
            bi, bok = _exact_match(b[:, 0], trel)
            take = bok & np.isnan(heading)
            heading[take] = b[bi[take], 1] % 360.0
            source[take] = 4
        if interp_h is not None:
            take = np.isnan(heading) & ~np.isnan(interp_h)
            heading[take] = interp_h[take]
            source[take] = 5
            fill = ~exact_mask
            pitch[fill] = interp_p[fill]
            roll[fill] = interp_r[fill]
        names = {
            1: "attitude_at_epoch",
            2: "HDT",
            3: "THS",
            4: "PSTI,035",
            5: "attitude_interpolated",
        }
        counts = {
            names[c]: int(k)
            for c, k in zip(*np.unique(source, return_counts=True), strict=True)
            if c
        }
        if self._att_sources:
            counts["attitude_sentences"] = dict(self._att_sources)
        return heading, pitch, roll, counts

    def _slot_arrays(self, kind: str) -> tuple[np.ndarray, np.ndarray]:
        """A cycle-attached kind's epoch indices (M,) int64 and values (M,) float64 (HDT,
        THS: heading, degrees) or (M, 2) (VTG: speed m/s, course degrees)."""
        idx, val = self._slots[kind]
        vals = np.array(val, dtype=np.float64)
        return (np.array(idx, dtype=np.int64),
                vals if _SLOT_WIDTH[kind] == 1 else vals.reshape(-1, _SLOT_WIDTH[kind]))

    def _motion(self, trel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(trel)
        speed = np.full(n, np.nan)
        course = np.full(n, np.nan)
        rmc = np.array(self._rmc, dtype=np.float64).reshape(-1, 3)
        if len(rmc) and n:
            rmc = rmc[np.argsort(rmc[:, 0], kind="stable")]
            i, ok = _exact_match(rmc[:, 0], trel)
            speed[ok] = rmc[i[ok], 1]
            course[ok] = rmc[i[ok], 2]
        idx, val = self._slot_arrays("VTG")
        if idx.size:
            take = np.isnan(speed[idx]) & ~np.isnan(val[:, 0])
            speed[idx[take]] = val[take, 0]
            take_c = np.isnan(course[idx]) & ~np.isnan(val[:, 1])
            course[idx[take_c]] = val[take_c, 1]
        if self._p030 and n:
            p = np.array(self._p030, dtype=np.float64).reshape(-1, 3)
            p = p[np.argsort(p[:, 0], kind="stable")]
            i, ok = _exact_match(p[:, 0], trel)
            take = ok & np.isnan(speed)
            speed[take] = p[i[take], 1]
            course[take & np.isnan(course)] = p[i[take & np.isnan(course)], 2]
        if len(rmc) and n:
            s = _interp(rmc[:, 0], rmc[:, 1], trel, self.max_interp_gap_s)
            c = _interp(rmc[:, 0], rmc[:, 2], trel, self.max_interp_gap_s, circular=True)
            take = np.isnan(speed)
            speed[take] = s[take]
            take = np.isnan(course)
            course[take] = c[take]
        return speed, course


_MATCH_TOL_S = 1.5e-3


def _exact_match(t_samples: np.ndarray, t_epochs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the sample at each epoch's time (within 1.5 ms) and whether there is one."""
    m = len(t_samples)
    i = np.clip(np.searchsorted(t_samples, t_epochs), 0, m - 1)
    j = np.clip(i - 1, 0, m - 1)
    di = np.abs(t_samples[i] - t_epochs)
    dj = np.abs(t_samples[j] - t_epochs)
    best = np.where(dj < di, j, i)
    ok = np.minimum(di, dj) <= _MATCH_TOL_S
    return best, ok


def _interp(
    t: np.ndarray, v: np.ndarray, at: np.ndarray, max_gap_s: float, circular: bool = False
) -> np.ndarray:
    """Linear interpolation of samples (t, v) at times ``at``; NaN outside, across gaps longer
    than ``max_gap_s`` or next to NaN samples. ``circular`` interpolates degrees on the circle."""
    good = ~np.isnan(v)
    t = t[good]
    v = v[good]
    out = np.full(len(at), np.nan)
    if len(t) == 0:
        return out
    if len(t) >= 2:
        keep = np.ones(len(t), dtype=bool)
        keep[1:] = np.diff(t) > 0  # interpolation needs strictly increasing times
        t, v = t[keep], v[keep]
    i = np.searchsorted(t, at, side="right")
    inside = (i > 0) & (i < len(t))
    exact = np.zeros(len(at), dtype=bool)
    k = np.clip(i - 1, 0, len(t) - 1)
    exact = np.abs(t[k] - at) <= _MATCH_TOL_S
    out[exact] = v[k[exact]] % 360.0 if circular else v[k[exact]]
    sel = inside & ~exact
    if np.any(sel):
        lo = i[sel] - 1
        hi = i[sel]
        span = t[hi] - t[lo]
        ok = span <= max_gap_s
        frac = (at[sel] - t[lo]) / np.where(span > 0, span, 1.0)
        if circular:
            dv = (v[hi] - v[lo] + 180.0) % 360.0 - 180.0
            val = (v[lo] + frac * dv) % 360.0
        else:
            val = v[lo] + frac * (v[hi] - v[lo])
        res = np.where(ok, val, np.nan)
        out[np.flatnonzero(sel)] = res
    return out


def _time_stats(time_s: np.ndarray, gap_factor: float) -> dict[str, Any]:
    out: dict[str, Any] = {
        "time_backwards": 0,
        "time_gaps": 0,
        "time_gap_max_s": 0.0,
        "nominal_interval_s": NAN,
        "gaps": [],
        "duration_s": 0.0,
    }
    if len(time_s) < 2:
        return out
    dt = np.diff(time_s)
    positive = dt[dt > 0]
    nominal = float(np.median(positive)) if len(positive) else NAN
    out["nominal_interval_s"] = round(nominal, 6) if math.isfinite(nominal) else NAN
    out["time_backwards"] = int(np.count_nonzero(dt < 0))
    if math.isfinite(nominal):
        threshold = max(gap_factor * nominal, nominal + 0.05)
        gap_idx = np.flatnonzero(dt > threshold)
        out["time_gaps"] = int(len(gap_idx))
        out["time_gap_max_s"] = float(dt[gap_idx].max()) if len(gap_idx) else 0.0
        out["gaps"] = [
            {"after_time_s": float(time_s[i]), "gap_s": float(dt[i])}
            for i in gap_idx[np.argsort(-dt[gap_idx])][:10]
        ]
    out["duration_s"] = float(np.nanmax(time_s) - np.nanmin(time_s))
    return out


# --------------------------------------------------------------------------------------------
# Log files
# --------------------------------------------------------------------------------------------


def _host_time(prefix: str) -> float | None:
    """Parse a per-line host timestamp: POSIX seconds or ISO-8601 (``…Z`` / offset / naive UTC)."""
    text = prefix.strip().strip("[]()<>").strip().rstrip(",;:\t ").strip()
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        pass
    else:
        if not math.isfinite(value):
            return None
        if value > 1e14:  # nanoseconds
            return value / 1e9
        if value > 1e11:  # milliseconds
            return value / 1e3
        return value
    try:
        stamp = _dt.datetime.fromisoformat(text.replace(" ", "T", 1) if "T" not in text else text)
    except ValueError:
        return None
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=_dt.UTC)
    return stamp.timestamp()


def iter_log_lines(
    path: str | os.PathLike[str], stats: dict[str, int] | None = None
) -> Iterator[tuple[bytes, float | None]]:
    """Stream the sentences of an NMEA log: ``(sentence bytes, host time or None)``.

    Accepts plain sentence logs, and lines with a host timestamp before the sentence
    (``1690000000.123 $GPGGA…``, ``2023-08-03T11:02:46.123Z,$GPGGA…``, tab separated …) and
    NMEA 4.x tag blocks (``\\c:1690000000*hh\\$GPGGA…``, their ``c:`` time as host time).
    gpsd-style ``#`` comment lines and JSON lines are skipped and counted in ``stats``
    (``comment_lines``, ``json_lines``, ``garbage_lines``, ``lines``).
    """
    counters = stats if stats is not None else {}
    for key in ("lines", "comment_lines", "json_lines", "garbage_lines", "bad_host_time"):
        counters.setdefault(key, 0)
    try:
        if os.fspath(path).endswith(".gz"):
            handle = gzip.open(path, "rb")
        else:
            handle = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise InputError(f"cannot open NMEA log {os.fspath(path)!r}: {exc.strerror}") from exc
    with handle:
        for raw in _lines_until_damage(handle, path):
            counters["lines"] += 1
            line = raw.strip()
            if not line:
                continue
            first = line[:1]
            if first == b"#":
                counters["comment_lines"] += 1
                continue
            if first == b"{" or first == b"[" and line.endswith(b"]") and b"$" not in line:
                counters["json_lines"] += 1
                continue
            if first in (b"$", b"!"):
                yield line, None
                continue
            if first == b"\\":
                sentence, host = _tag_block(line)
                if sentence:
                    yield sentence, host
                else:
                    counters["garbage_lines"] += 1
                continue
            start = _first_start(line)
            if start < 0:
                counters["garbage_lines"] += 1
                continue
            host = _host_time(line[:start].decode("latin-1"))
            if host is None:
                counters["bad_host_time"] += 1
            yield line[start:], host


def _lines_until_damage(handle, path) -> Iterator[bytes]:  # noqa: ANN001 - file object
    """Lines of a (possibly gzip) file; a damaged or cut-off gzip stream ends with a warning."""
    try:
        yield from handle
    except (EOFError, OSError, zlib.error) as exc:
        warnings.warn(
            f"{os.fspath(path)}: NMEA log damaged or cut off ({exc}); read up to there",
            stacklevel=4,
        )


def _tag_block(line: bytes) -> tuple[bytes, float | None]:
    """Split an NMEA 4.x tag block off a line: ``\\c:1690000000,s:GP01*hh\\$GPGGA…``.

    Returns the sentence (empty when the tag block is not closed) and the tag block's UNIX time
    ``c:`` (seconds or milliseconds) when its own checksum holds, else None.
    """
    end = line.find(b"\\", 1)
    if end < 0:
        return b"", None
    tag = line[1:end]
    sentence = line[end + 1 :].strip()
    star = tag.rfind(b"*")
    if star < 0 or len(tag) - star != 3:
        return sentence, None
    try:
        if _xor(tag[:star]) != int(tag[star + 1 :], 16):
            return sentence, None
    except ValueError:
        return sentence, None
    for item in tag[:star].split(b","):
        if item[:2] == b"c:":
            return sentence, _host_time(item[2:].decode("latin-1"))
    return sentence, None


def _first_start(line: bytes) -> int:
    a = line.find(b"$")
    b = line.find(b"!")
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


def read_nmea_log(
    path: str | os.PathLike[str],
    *,
    date: _dt.date | str | None = None,
    geoid_sep_m: float | None = None,
    max_interp_gap_s: float = 1.0,
) -> GnssTrack:
    """Read an NMEA log file into a :class:`GnssTrack`.

    Parameters
    ----------
    path : path-like
        Plain sentences (``.gz`` compressed or not), one a line, optionally each with a host
        timestamp before it (POSIX seconds or ISO-8601, space / tab / comma separated) or an
        NMEA 4.x tag block. ``#`` comment and JSON lines (gpsd logs) are skipped.
    date, geoid_sep_m, max_interp_gap_s
        As for :class:`TrackBuilder`.

    Returns
    -------
    GnssTrack
        ``stats`` also holds the line counts (``lines``, ``comment_lines``, ``json_lines``,
        ``garbage_lines``).

    Raises
    ------
    InputError
        The file cannot be opened.
    """
    builder = TrackBuilder(date=date, geoid_sep_m=geoid_sep_m, max_interp_gap_s=max_interp_gap_s)
    line_stats: dict[str, int] = {}
    block: list[bytes] = []
    hosts: list[float | None] = []
    for sentence, host in iter_log_lines(path, line_stats):
        block.append(sentence)
        hosts.append(host)
        if len(block) >= _BLOCK_LINES:
            builder._feed_lines(block, hosts)
            block, hosts = [], []
    builder._feed_lines(block, hosts)
    track = builder.finish()
    track.stats.update(line_stats)
    return track


_BLOCK_LINES = 8192


def _feed_block(builder: TrackBuilder, lines: list[bytes], hosts: list[float | None]) -> None:
    status = _verify_block(lines)
    for line, host, code in zip(lines, hosts, status.tolist(), strict=True):
        if code == 0:
            builder._feed_verified(line.decode("ascii"), host)
        elif code == 1:
            builder.stats["bad_checksum"] += 1
        else:
            builder._bad("malformed", f"not a complete sentence: {line[:40]!r}")
