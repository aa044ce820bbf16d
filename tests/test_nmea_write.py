"""NMEA writer: checksums against real receiver output, exact fields, rounding edges."""

from __future__ import annotations

import pytest

from orchardmap.errors import InputError
from orchardmap.io import nmea_write as w


def _real_sentences(real_data):
    for path in sorted((real_data / "nmea-gpsd").glob("*.log")):
        for line in path.read_text(errors="replace").splitlines():
            if line.startswith("$") and "*" in line:
                yield line


def test_checksum_matches_every_real_sentence(real_data):
    n = 0
    for line in _real_sentences(real_data):
        body, _, check = line[1:].rpartition("*")
        assert w.checksum(body) == check.strip().upper(), line
        n += 1
    assert n > 1000


def test_sentence_framing_and_reserved_characters():
    assert w.sentence("GN", "HDT", ["244.28", "T"]) == "$GNHDT,244.28,T*13\r\n"
    assert w.sentence("GN", "THS", [None, "V"]).startswith("$GNTHS,,V*")
    for bad in ("a,b", "a*b", "$", "é"):
        with pytest.raises(InputError):
            w.sentence("GN", "TXT", [bad])


def test_real_receiver_lines_reproduced_exactly():
    # From the SkyTraq PX1172RH and OxTS logs of the gpsd regression suite.
    assert w.gga(
        1648514312.0,
        44 + 4.1271062 / 60,
        -(121 + 18.8438377 / 60),
        1127.63,
        -20.3,
        5,
        14,
        0.8,
        1.0,
        0,
        talker="GP",
        time_decimals=3,
        minute_decimals=7,
    ) == (
        "$GPGGA,003832.000,4404.1271062,N,12118.8438377,W,5,14,0.8,1127.630,M,-20.300,M,1.000,0000*74\r\n"
    )
    assert w.zda(1648514312.0, time_decimals=3) == "$GNZDA,003832.000,29,03,2022,00,00*48\r\n"
    assert w.ths(244.28) == "$GNTHS,244.28,A*11\r\n"
    assert w.hdt(244.65) == "$GNHDT,244.65,T*1A\r\n"
    assert (
        w.psti036(1648514313.0, 244.65, 1.48, 0.0)
        == "$PSTI,036,003833.000,290322,244.65,1.48,0.00,R*5A\r\n"
    )
    assert w.pashr(1392842492.04, 10.99, 0.41, -0.75, -0.84, 0.151, 0.088, 0.569, 1, 0) == (
        "$PASHR,204132.040,010.99,T,+00.41,-00.75,-00.84,0.151,0.088,0.569,1,0*0D\r\n"
    )


def test_rounding_never_gives_sixty():
    # 59.9999999999 arc-minutes must carry into the degree, 23:59:59.996 into the next day.
    lat, ns = w.format_lat(10.99999999999999, 8)
    assert (lat, ns) == ("1100.00000000", "N")
    assert w.format_time(86399.996, 2) == "000000.00"
    assert w.zda(86399.996).startswith("$GNZDA,000000.00,02,01,1970")
    assert w.hdt(359.999) == w.hdt(0.0)
    assert w.format_lon(180.0, 2) == ("18000.00", "W")  # wrapped to -180
    assert w.format_lat(-0.0000000001, 4) == ("0000.0000", "S")


def test_units_speed_course_and_precision():
    s = w.vtg(90.0, 10.0)
    fields = s[1 : s.index("*")].split(",")
    assert float(fields[5]) == pytest.approx(10.0 * 3600 / 1852, abs=1e-3)
    assert float(fields[7]) == pytest.approx(36.0)
    lat, _ = w.format_lat(48.123456789)
    # 8 decimals of arc-minute: 1e-8' = 1.9e-5 m
    assert abs((48 + float(lat[2:]) / 60) - 48.123456789) < 1e-10


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_values_rejected(bad):
    with pytest.raises(InputError):
        w.gga(0.0, bad, 0.0, 0.0, 0.0, 4, 10, 1.0)
    with pytest.raises(InputError):
        w.hdt(bad)
    with pytest.raises(InputError):
        w.zda(bad)
    with pytest.raises(InputError):
        w.format_lat(91.0)
