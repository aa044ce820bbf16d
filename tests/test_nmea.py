"""NMEA parser, stream parser and GNSS track: exact values, bad input, dates, time jumps."""

from __future__ import annotations

import datetime as dt
import math
import random
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orchardmap.errors import InputError, NmeaChecksumError, NmeaError, OrchardmapError
from orchardmap.io import nmea_write as w
from orchardmap.io.nmea import (
    KNOWN_KINDS,
    TRACK_COLUMNS,
    NmeaStreamParser,
    TrackBuilder,
    iter_log_lines,
    parse_sentence,
    read_nmea_log,
)

T0 = dt.datetime(2023, 8, 3, 11, 2, 46, tzinfo=dt.UTC).timestamp()  # 1691060566


def _frame(body: str) -> str:
    return f"${body}*{w.checksum(body)}"


# ---- single sentences, exact values ---------------------------------------------------------


def test_gga_exact_values():
    s = parse_sentence(
        "$GPGGA,003832.000,4404.1271062,N,12118.8438377,W,5,14,0.8,1127.630,M,-20.300,M,1.000,0000*74\r\n"
    )
    assert (s.talker, s.kind, s.known) == ("GP", "GGA", True)
    v = s.values
    assert v["time_of_day_s"] == 38 * 60 + 32.0
    assert v["lat_deg"] == pytest.approx(44 + 4.1271062 / 60, abs=1e-13)
    assert v["lon_deg"] == pytest.approx(-(121 + 18.8438377 / 60), abs=1e-13)
    assert (v["fix_quality"], v["satellites"], v["hdop"]) == (5, 14, 0.8)
    assert (v["alt_msl_m"], v["geoid_sep_m"], v["age_s"], v["station_id"]) == (
        1127.63,
        -20.3,
        1.0,
        0,
    )


def test_gga_empty_fields_are_nan_not_errors():
    v = parse_sentence("$GPGGA,,,,,,0,,,,M,,M,,*66").values
    assert (
        math.isnan(v["time_of_day_s"]) and math.isnan(v["lat_deg"]) and math.isnan(v["alt_msl_m"])
    )
    assert v["fix_quality"] == 0 and v["satellites"] == -1


@pytest.mark.parametrize("talker", ["GP", "GN", "GL", "GA", "BD", "GB", "GQ", "GI"])
def test_any_talker(talker):
    s = parse_sentence(
        _frame(f"{talker}GGA,120000.00,4807.0380000,S,01131.0000000,E,4,12,0.7,545.4,M,46.9,M,,")
    )
    assert s.talker == talker and s.kind == "GGA"
    assert s.values["lat_deg"] == pytest.approx(-(48 + 7.038 / 60), abs=1e-13)
    s = parse_sentence(_frame(f"{talker}HDT,1.5,T"))
    assert s.values["heading_deg"] == 1.5


def test_rmc_vtg_zda_exact_values():
    v = parse_sentence(
        "$GNRMC,003832.000,A,4404.1271062,N,12118.8438377,W,000.0,171.0,290322,,,F,V*10"
    ).values
    assert v["valid"] and v["course_deg"] == 171.0 and v["speed_m_s"] == 0.0 and v["mode"] == "F"
    assert v["day"] == (dt.date(2022, 3, 29) - dt.date(1970, 1, 1)).days
    v = parse_sentence(
        "$GPRMC,204133.00,A,4205.735585,N,08802.039368,W,8.904,41.865,190214,,,D*75"
    ).values
    assert v["speed_m_s"] == pytest.approx(8.904 * 1852 / 3600, abs=1e-12)
    assert v["day"] == (dt.date(2014, 2, 19) - dt.date(1970, 1, 1)).days
    v = parse_sentence("$GPVTG,330.63,T,345.26,M,0.00,N,0.00,K,A*20").values
    assert (v["course_deg"], v["speed_m_s"], v["mode"]) == (330.63, 0.0, "A")
    v = parse_sentence(_frame("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K")).values
    assert v["speed_m_s"] == pytest.approx(5.5 * 1852 / 3600)
    v = parse_sentence("$GNZDA,003832.000,29,03,2022,00,00*48").values
    assert v["time_of_day_s"] == 2312.0
    assert v["day"] == (dt.date(2022, 3, 29) - dt.date(1970, 1, 1)).days


def test_heading_sentences_exact_values():
    assert parse_sentence("$GNHDT,244.28,T*13").values["heading_deg"] == 244.28
    assert parse_sentence("$GNTHS,244.28,A*11").values == {"heading_deg": 244.28, "mode": "A"}
    assert math.isnan(parse_sentence(_frame("GNTHS,244.28,V")).values["heading_deg"])
    assert math.isnan(parse_sentence("$GPHDT,,T*1B").values["heading_deg"])

    tra = parse_sentence(_frame("GPTRA,083624.00,84.46,-0.19,0.00,4,19,1.00,0004")).values
    assert (tra["heading_deg"], tra["pitch_deg"], tra["roll_deg"]) == (84.46, -0.19, 0.0)
    assert (tra["quality"], tra["satellites"], tra["age_s"], tra["station_id"]) == (4, 19, 1.0, 4)
    assert tra["time_of_day_s"] == 8 * 3600 + 36 * 60 + 24.0
    assert math.isnan(
        parse_sentence(_frame("GPTRA,083624.00,84.46,-0.19,0.00,0,0,,")).values["heading_deg"]
    )

    ashr = parse_sentence(
        "$PASHR,204132.040,010.99,T,+00.41,-00.75,-00.84,0.151,0.088,0.569,1,0*0D"
    )
    assert (ashr.talker, ashr.kind) == ("P", "PASHR")
    v = ashr.values
    assert (v["heading_deg"], v["roll_deg"], v["pitch_deg"], v["heave_m"]) == (
        10.99,
        0.41,
        -0.75,
        -0.84,
    )
    assert (v["roll_std_deg"], v["pitch_std_deg"], v["heading_std_deg"]) == (0.151, 0.088, 0.569)
    assert v["time_of_day_s"] == pytest.approx(20 * 3600 + 41 * 60 + 32.04)
    # Ashtech's PASHR,<subtype> sentences are not attitude
    with pytest.raises(NmeaError):
        parse_sentence(_frame("PASHR,RID,AG,AB00"))

    v = parse_sentence("$PSTI,036,003832.000,290322,244.28,2.77,0.00,R*5D").values
    assert (v["heading_deg"], v["pitch_deg"], v["roll_deg"], v["mode"]) == (244.28, 2.77, 0.0, "R")
    v = parse_sentence(
        "$PSTI,035,003832.000,290322,A,R,-0.815,-0.393,0.044,0.906,244.28,,,,,*17"
    ).values
    assert (v["baseline_e_m"], v["baseline_n_m"], v["baseline_u_m"], v["baseline_m"]) == (
        -0.815,
        -0.393,
        0.044,
        0.906,
    )
    assert v["heading_deg"] == 244.28
    # the baseline vector and its bearing agree (east/north → clockwise from north)
    assert math.degrees(math.atan2(-0.815, -0.393)) % 360 == pytest.approx(244.28, abs=0.05)
    v = parse_sentence(
        "$PSTI,030,003832.000,A,4404.1271062,N,12118.8438377,W,1127.630,-0.00,-0.01,0.02,290322,O,1.000,1.100*32"
    ).values
    assert (
        v["valid"]
        and v["alt_msl_m"] == 1127.63
        and v["vel_n_m_s"] == -0.01
        and v["rtk_ratio"] == 1.1
    )

    avr = parse_sentence(_frame("PTNL,AVR,181059.6,+149.4688,Yaw,+0.0134,Tilt,,,60.191,3,2.5,6"))
    assert (avr.talker, avr.kind) == ("P", "PTNL,AVR")
    v = avr.values
    assert (v["heading_deg"], v["pitch_deg"], v["range_m"], v["quality"], v["satellites"]) == (
        149.4688,
        0.0134,
        60.191,
        3,
        6,
    )
    assert math.isnan(v["roll_deg"]) and v["time_of_day_s"] == pytest.approx(
        18 * 3600 + 10 * 60 + 59.6
    )
    # Trimble prints yaw as −180…+180; heading is 0…360
    assert (
        parse_sentence(_frame("PTNL,AVR,181059.6,-30.0,Yaw,,Tilt,+2.0,Roll,1.0,3,2.5,6")).values[
            "heading_deg"
        ]
        == 330.0
    )


def test_known_kinds_all_decoded():
    assert set(KNOWN_KINDS) == {
        "GGA",
        "RMC",
        "VTG",
        "ZDA",
        "HDT",
        "THS",
        "TRA",
        "PASHR",
        "PSTI,030",
        "PSTI,035",
        "PSTI,036",
        "PTNL,AVR",
    }
    s = parse_sentence("$GNGSA,A,3,05,12,25,29,,,,,,,,,1.7,0.8,1.6,1*32")
    assert s.kind == "GSA" and not s.known and s.values == {}


def test_checksum_and_framing_errors():
    with pytest.raises(NmeaChecksumError):
        parse_sentence("$GNHDT,244.28,T*14")
    with pytest.raises(NmeaChecksumError):
        parse_sentence("$GNHDT,244.29,T*13")
    assert parse_sentence("$GNHDT,244.65,T*1a").values["heading_deg"] == 244.65  # lower-case hex
    for bad in [
        "GNHDT,244.28,T*13",
        "$GNHDT,244.28,T",
        "$GNHDT,244.28,T*1",
        "$GNHDT,244.28,T*XY",
        "",
        "$",
        "$*00",
        b"$GN\xffHDT*00",
        "$GNHDT,24é.28,T*13",
        12345,
    ]:
        with pytest.raises(NmeaError):
            parse_sentence(bad)  # type: ignore[arg-type]
    # good checksum, bad content of a decoded kind
    for body in [
        "GPGGA,256100.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,",
        "GPGGA,120000.00,4867.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,",
        "GPGGA,120000.00,4807.038,X,01131.000,E,1,08,0.9,545.4,M,46.9,M,,",
        "GPGGA,120000.00,4807.038,N,01131.000,E,1,08,abc,545.4,M,46.9,M,,",
        "GPGGA,120000.00,4807.038,N,01131.000,E,1,08,nan,545.4,M,46.9,M,,",
        "GPRMC,120000.00,A,4807.038,N,01131.000,E,0.1,0.0,320123,,,A",
        "GPHDT",
        "PSTI,036,1200",
    ]:
        with pytest.raises(NmeaError):
            parse_sentence(_frame(body))


# ---- stream parser ----------------------------------------------------------------------------


def _sample_stream() -> bytes:
    out = []
    for k in range(50):
        t = T0 + 0.1 * k
        out += [
            w.gga(t, 48.1 + k * 1e-6, 11.2, 500.0, 47.0, 4, 20, 0.6),
            w.hdt(10.0 + k),
            w.rmc(t, 48.1, 11.2, 1.0, 10.0),
        ]
    return "".join(out).encode()


def test_stream_parser_any_chunking_gives_the_same_sentences():
    data = _sample_stream()
    whole = NmeaStreamParser().feed(data)
    assert len(whole) == 150 and whole[0].startswith(b"$GNGGA")
    rng = random.Random(1)
    for _ in range(20):
        p = NmeaStreamParser()
        got: list[bytes] = []
        i = 0
        while i < len(data):
            n = rng.randint(1, 200)
            got += p.feed(data[i : i + n])
            i += n
        got += p.flush()
        assert got == whole
        assert p.stats["bytes_dropped"] == 0 and p.stats["sentences"] == 150


def test_stream_parser_resyncs_on_garbage_and_counts():
    good = w.hdt(1.0).encode()
    bad_ck = b"$GNHDT,2.00,T*00\r\n"
    data = (
        b"\xb5b\x01\x07\x00\x00"
        + good
        + b"$GNGGA,12"
        + good
        + bad_ck
        + b"noise\n"
        + w.hdt(3.0).strip().encode()
    )
    p = NmeaStreamParser()
    out = p.feed(data)
    assert out == [good.strip(), good.strip()]
    assert p.stats["partial_dropped"] == 1 and p.stats["bad_checksum"] == 1
    assert p.stats["bytes_dropped"] == 6 + len(b"$GNGGA,12") + len(bad_ck.strip()) + len(b"noise")
    assert p.flush() == [w.hdt(3.0).strip().encode()]
    # an endless line without terminator is bounded
    p = NmeaStreamParser()
    assert p.feed(b"$" + b"A" * 2000) == [] and p.stats["malformed"] == 1
    with pytest.raises(InputError):
        p.feed("text")  # type: ignore[arg-type]


# ---- track building ---------------------------------------------------------------------------


def _drive(
    n: int = 20,
    t0: float = T0,
    dt_s: float = 0.1,
    date_kind: str = "rmc",
    heading: str = "hdt_after",
):
    lines = []
    for k in range(n):
        t = t0 + dt_s * k
        lat, lon = 48.1 + k * 1e-6, 11.2 + k * 2e-6
        if heading == "hdt_before":
            lines.append(w.hdt(100.0 + k))
        lines.append(w.gga(t, lat, lon, 500.0 + 0.01 * k, 47.5, 4, 20, 0.6, 1.0, 7))
        if date_kind == "rmc":
            lines.append(w.rmc(t, lat, lon, 1.5, 45.0))
        elif date_kind == "zda":
            lines.append(w.zda(t))
        if heading == "hdt_after":
            lines.append(w.hdt(100.0 + k))
        elif heading == "tra":
            lines.append(w.tra(t, 100.0 + k, 1.0, -2.0, 4, 20, 1.0, 7))
    return lines


@pytest.mark.parametrize("date_kind", ["rmc", "zda"])
def test_track_from_writer_round_trip(date_kind):
    b = TrackBuilder()
    for line in _drive(date_kind=date_kind):
        b.feed(line.encode())
    tr = b.finish()
    assert len(tr) == 20 and tr.stats["date_source"] == "receiver"
    assert list(tr.columns()) == list(TRACK_COLUMNS)
    np.testing.assert_allclose(tr.time_s, T0 + 0.1 * np.arange(20), atol=1e-6)
    np.testing.assert_allclose(tr.lat_deg, 48.1 + np.arange(20) * 1e-6, atol=1e-10)
    np.testing.assert_allclose(tr.height_m, 547.5 + 0.01 * np.arange(20), atol=1e-9)
    np.testing.assert_allclose(tr.alt_msl_m, 500.0 + 0.01 * np.arange(20), atol=1e-9)
    np.testing.assert_allclose(tr.heading_deg, 100.0 + np.arange(20), atol=1e-9)
    assert tr.stats["heading_sources"] == {"HDT": 20} and not tr.stats["pitch_roll_available"]
    assert (tr.fix_quality == 4).all() and (tr.satellites == 20).all()
    if date_kind == "rmc":
        np.testing.assert_allclose(tr.speed_m_s, 1.5, atol=1e-3)
        np.testing.assert_allclose(tr.course_deg, 45.0)
    assert tr.stats["time_gaps"] == 0 and tr.stats["time_backwards"] == 0
    assert tr.stats["nominal_interval_s"] == pytest.approx(0.1)
    assert np.isnan(tr.host_time_s).all()


def test_heading_before_gga_uses_host_times():
    # a receiver that sends HDT first in each 10 Hz burst: host times put it with the next GGA
    b = TrackBuilder()
    for k, line in enumerate(_drive(heading="hdt_before", date_kind="none")):
        burst = k // 2
        b.feed(line, host_time_s=T0 + 0.1 * burst + 0.003 * (k % 2) + 0.02)
    tr = b.finish()
    np.testing.assert_allclose(tr.heading_deg, 100.0 + np.arange(20))
    assert tr.stats["date_source"] == "host"
    np.testing.assert_allclose(tr.time_s, T0 + 0.1 * np.arange(20), atol=1e-6)
    np.testing.assert_allclose(tr.host_time_s, T0 + 0.1 * np.arange(20) + 0.023, atol=1e-6)


def test_attitude_with_time_and_interpolation_across_north():
    b = TrackBuilder()
    b.feed(w.zda(T0))
    for k in range(5):
        b.feed(w.gga(T0 + k * 0.1, 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6))
    # 25 Hz attitude, heading crossing north: 358, 359, 0, 1 … (1° per 40 ms)
    for k in range(12):
        b.feed(w.pashr(T0 + 0.02 + k * 0.04, (358.0 + k) % 360.0, 0.1 * k, -0.1 * k))
    tr = b.finish()
    # samples at 0.02 + 0.04 k s with heading 358 + k: epoch 0.1 is sample 2 (360 → 0),
    # epoch 0.2 lies halfway between samples 4 (2°) and 5 (3°), epoch 0.3 is sample 7
    assert math.isnan(tr.heading_deg[0])  # before the first sample
    assert (tr.heading_deg[1] + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-6)
    assert tr.heading_deg[2] == pytest.approx(2.5, abs=1e-6)
    assert tr.heading_deg[3] == pytest.approx(5.0, abs=1e-6)
    assert tr.heading_deg[4] == pytest.approx(7.5, abs=1e-6)
    assert (tr.roll_deg[2], tr.pitch_deg[2]) == (
        pytest.approx(0.45, abs=1e-6),
        pytest.approx(-0.45, abs=1e-6),
    )
    assert (tr.roll_deg[3], tr.pitch_deg[3]) == (
        pytest.approx(0.7, abs=1e-9),
        pytest.approx(-0.7, abs=1e-9),
    )
    assert tr.stats["heading_sources"]["attitude_at_epoch"] == 2
    assert tr.stats["heading_sources"]["attitude_interpolated"] == 2
    assert tr.stats["heading_sources"]["attitude_sentences"] == {"PASHR": 12}


def test_tra_and_psti_attach_to_their_epoch():
    b = TrackBuilder()
    for line in _drive(heading="tra"):
        b.feed(line)
    tr = b.finish()
    np.testing.assert_allclose(tr.heading_deg, 100.0 + np.arange(20))
    np.testing.assert_allclose(tr.pitch_deg, 1.0)
    np.testing.assert_allclose(tr.roll_deg, -2.0)
    assert tr.stats["heading_sources"]["attitude_at_epoch"] == 20


def test_midnight_rollover_date_from_rmc_before_midnight():
    t0 = dt.datetime(2023, 8, 3, 23, 59, 59, tzinfo=dt.UTC).timestamp()
    b = TrackBuilder()
    b.feed(w.rmc(t0, 48.0, 11.0, 1.0, 0.0))  # the only date: 2023-08-03
    for k in range(20):
        b.feed(w.gga(t0 + 0.1 * k, 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6))
    tr = b.finish()
    np.testing.assert_allclose(tr.time_s, t0 + 0.1 * np.arange(20), atol=1e-6)
    assert tr.stats["rollovers"] == 1 and tr.stats["time_backwards"] == 0


def test_midnight_rollover_date_after_midnight_and_given_date():
    t0 = dt.datetime(2023, 12, 31, 23, 59, 59, tzinfo=dt.UTC).timestamp()
    lines = [w.gga(t0 + 0.5 * k, 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6) for k in range(6)]
    b = TrackBuilder()
    for line in lines:
        b.feed(line)
    b.feed(w.zda(t0 + 2.5))  # 2024-01-01 00:00:01.5, sent after the rollover
    tr = b.finish()
    np.testing.assert_allclose(tr.time_s, t0 + 0.5 * np.arange(6), atol=1e-6)
    b = TrackBuilder(date="2023-12-31")
    for line in lines:
        b.feed(line)
    tr = b.finish()
    assert tr.stats["date_source"] == "given"
    np.testing.assert_allclose(tr.time_s, t0 + 0.5 * np.arange(6), atol=1e-6)
    with pytest.raises(InputError):
        TrackBuilder(date="31/12/2023")


def test_no_date_warns_and_gives_time_of_day():
    b = TrackBuilder()
    b.feed(w.gga(T0, 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6))
    with pytest.warns(UserWarning, match="no date"):
        tr = b.finish()
    assert tr.stats["date_source"] == "none"
    assert tr.time_s[0] == pytest.approx(T0 % 86400)


def test_time_jumps_backwards_and_gaps_are_counted():
    times = [T0 + 0.1 * k for k in range(30)]
    times += [T0 + 100.0 + 0.1 * k for k in range(10)]  # a 97 s gap
    times += [T0 + 50.0 + 0.1 * k for k in range(10)]  # a backward jump
    b = TrackBuilder()
    b.feed(w.zda(T0))
    for t in times:
        b.feed(w.gga(t, 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6))
    b.feed(w.gga(times[-1], 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6))  # a repeated epoch
    tr = b.finish()
    assert len(tr) == 50 and tr.stats["duplicate_epochs"] == 1
    assert tr.stats["time_backwards"] == 1
    assert tr.stats["time_gaps"] == 1
    assert tr.stats["gaps"][0]["gap_s"] == pytest.approx(97.1, abs=1e-6)
    mono = tr.monotonic()
    assert len(mono) == 40 and np.all(np.diff(mono.time_s) > 0)


def test_bad_sentences_are_counted_never_raised():
    b = TrackBuilder()
    b.feed(w.zda(T0))
    b.feed(w.gga(T0, 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6))
    b.feed(b"$GNHDT,244.28,T*14")  # bad checksum
    b.feed(b"\x00\xff garbage")
    b.feed(_frame("GPGGA,256100.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"))
    b.feed(_frame("GNGSV,1,1,00"))
    b.feed(object())  # type: ignore[arg-type]
    tr = b.finish()
    assert tr.stats["bad_checksum"] == 1
    assert tr.stats["malformed"] == 2
    assert tr.stats["invalid_fields"] == 1
    assert tr.stats["unknown"] == 1 and tr.stats["sentences"]["GSV"] == 1
    assert len(tr) == 1


def test_geoid_fallback_and_pandas():
    line = _frame("GPGGA,204132.10,4205.733715,N,08802.040978,W,2,08,1.0,221.921,M,,,3,0138")
    b = TrackBuilder(date="2014-02-19", geoid_sep_m=-33.83)
    b.feed(line)
    tr = b.finish()
    assert tr.height_m[0] == pytest.approx(221.921 - 33.83)
    assert tr.stats["geoid_sep_missing"] == 1
    df = tr.to_pandas()
    assert list(df.columns) == list(TRACK_COLUMNS) and len(df) == 1


# ---- log files --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "fmt",
    [
        lambda t: f"{t:.3f} ",
        lambda t: f"{t:.6f}\t",
        lambda t: f"{t:.3f},",
        lambda t: f"{int(t * 1000)} ",
        lambda t: dt.datetime.fromtimestamp(t, dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z ",
        lambda t: dt.datetime.fromtimestamp(t, dt.UTC).isoformat() + "\t",
        lambda t: (
            "[" + dt.datetime.fromtimestamp(t, dt.UTC).strftime("%Y-%m-%d %H:%M:%S.%f") + "] "
        ),
    ],
)
def test_log_with_host_timestamps(tmp_path, fmt):
    path = tmp_path / "drive.nmea"
    rows = ["# recorded by a test", '{"class":"VERSION","release":"3.25"}']
    for k in range(10):
        t = T0 + 0.1 * k
        host = t + 0.25
        rows.append(fmt(host) + w.gga(t, 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6).strip())
        rows.append(fmt(host + 0.004) + w.hdt(5.0 * k).strip())
    rows.append("this line is noise")
    path.write_text("\n".join(rows) + "\n")
    tr = read_nmea_log(path)
    assert tr.stats["date_source"] == "host"
    np.testing.assert_allclose(tr.time_s, T0 + 0.1 * np.arange(10), atol=1e-6)
    np.testing.assert_allclose(tr.host_time_s, T0 + 0.1 * np.arange(10) + 0.25, atol=1e-3)
    np.testing.assert_allclose(tr.heading_deg, 5.0 * np.arange(10))
    assert (
        tr.stats["comment_lines"] == 1
        and tr.stats["json_lines"] == 1
        and tr.stats["garbage_lines"] == 1
    )
    assert tr.stats["bad_host_time"] == 0


def test_log_missing_file_and_mixed_bad_lines(tmp_path):
    with pytest.raises(InputError):
        read_nmea_log(tmp_path / "absent.nmea")
    path = tmp_path / "bad.nmea"
    path.write_bytes(
        w.zda(T0).encode()
        + w.gga(T0, 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6).encode()
        + b"$GNHDT,244.28,T*14\r\n$GNHDT,24\xff.28,T*13\r\n$GN*\r\n"
        + b"XYZ $GNHDT,1.00,T*1A\r\n\x00\x01\x02\r\n"
    )
    tr = read_nmea_log(path)
    assert len(tr) == 1 and tr.stats["bad_checksum"] == 1 and tr.stats["malformed"] == 2
    assert tr.stats["bad_host_time"] == 1 and tr.stats["garbage_lines"] == 1
    assert tr.heading_deg[0] == 1.0
    assert sum(1 for _ in iter_log_lines(path)) == 6


def test_block_reader_equals_sentence_by_sentence_parse(real_data, tmp_path):
    """The block path (numpy checksums) and parse_sentence (Python checksum) agree."""
    corrupted = tmp_path / "corrupted.log"
    rng = random.Random(7)
    lines = (real_data / "nmea-gpsd" / "skytraq-PX1172RH_DS.log").read_bytes().splitlines()
    for i in rng.sample(range(len(lines)), 40):
        if lines[i]:
            j = rng.randrange(len(lines[i]))
            lines[i] = lines[i][:j] + bytes([rng.randrange(32, 127)]) + lines[i][j + 1 :]
    corrupted.write_bytes(b"\n".join(lines))
    for path in [*sorted((real_data / "nmea-gpsd").glob("*.log")), corrupted]:
        fast = read_nmea_log(path)
        b = TrackBuilder()
        bad = {"bad_checksum": 0, "other": 0}
        for line, host in iter_log_lines(path):
            try:
                sentence = parse_sentence(line)
            except NmeaChecksumError:
                bad["bad_checksum"] += 1
                continue
            except NmeaError:
                bad["other"] += 1
                continue
            b.feed(sentence, host)
        slow = b.finish()
        for name in TRACK_COLUMNS:
            np.testing.assert_array_equal(
                getattr(fast, name), getattr(slow, name), err_msg=f"{path.name} {name}"
            )
        for key in ("sentences", "unknown", "fix_quality", "heading_sources"):
            assert fast.stats[key] == slow.stats[key]
        assert fast.stats["bad_checksum"] == bad["bad_checksum"]
        assert fast.stats["malformed"] + fast.stats["invalid_fields"] == bad["other"]
        if path == corrupted:
            assert bad["bad_checksum"] > 10


# ---- property-based: garbage and round trips --------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120))
def test_arbitrary_bytes_raise_only_nmea_errors(data):
    try:
        parse_sentence(data)
    except NmeaError:
        pass
    framed = b"$" + data.replace(b"*", b"") + b"*" + w.checksum(data.replace(b"*", b"")).encode()
    try:
        parse_sentence(framed)
    except NmeaError:
        pass


_BODIES = [
    "GNGGA,003832.000,4404.1271062,N,12118.8438377,W,5,14,0.8,1127.630,M,-20.300,M,1.000,0000",
    "GNRMC,003832.000,A,4404.1271062,N,12118.8438377,W,000.0,171.0,290322,,,F,V",
    "PASHR,204132.040,010.99,T,+00.41,-00.75,-00.84,0.151,0.088,0.569,1,0",
    "PSTI,036,003832.000,290322,244.28,2.77,0.00,R",
    "PSTI,030,003832.000,A,4404.1271062,N,12118.8438377,W,1127.630,-0.00,-0.01,0.02,290322,O,1.000,1.100",
    "PTNL,AVR,181059.6,+149.4688,Yaw,+0.0134,Tilt,,,60.191,3,2.5,6",
    "GPTRA,083624.00,84.46,-0.19,0.00,4,19,1.00,0004",
    "GNVTG,171.0,T,,M,000.0,N,000.0,K,D",
    "GNZDA,003832.000,29,03,2022,00,00",
]


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(_BODIES), st.data())
def test_mutated_valid_sentences_with_fixed_checksum(body, data):
    """Field-level garbage that passes the checksum: only NmeaError, or a decoded sentence."""
    chars = list(body)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(chars) - 1))
        chars[i] = data.draw(
            st.sampled_from(list("0123456789.,-+ENSWAVRT*$e ") + ["", "99", "\x7f"])
        )
    mutated = "".join(chars).replace("*", "").replace("$", "")
    try:
        s = parse_sentence(_frame(mutated))
    except NmeaError:
        return
    for value in s.values.values():
        if isinstance(value, float):
            assert not math.isinf(value)
    b = TrackBuilder(date="2022-03-29")
    b.feed(s)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        b.finish()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.binary(max_size=60), max_size=30), st.integers(0, 2**32 - 1))
def test_garbage_into_stream_and_builder_never_raises(chunks, seed):
    rng = random.Random(seed)
    good = [w.gga(T0 + k, 48.0, 11.0, 500.0, 47.0, 4, 20, 0.6).encode() for k in range(5)]
    stream = b"".join(c + (good[rng.randrange(5)] if rng.random() < 0.5 else b"") for c in chunks)
    p = NmeaStreamParser()
    b = TrackBuilder(date="2023-08-03")
    try:
        i = 0
        while i < len(stream):
            n = rng.randint(1, 64)
            for sentence in p.feed(stream[i : i + n]):
                b.feed(sentence, host_time_s=rng.choice([None, T0]))
            i += n
        for sentence in p.flush():
            b.feed(sentence)
        b.feed(stream)
        b.finish()
    except OrchardmapError as exc:  # pragma: no cover - a failure shows which
        pytest.fail(f"raised {exc!r}")


@settings(max_examples=200, deadline=None)
@given(
    t=st.floats(3.2e8, 3.4e9),  # RMC years 1980–2077 (two-digit years: 80–99 → 19xx)
    lat=st.floats(-89.999, 89.999),
    lon=st.floats(-179.999, 179.999),
    alt=st.floats(-400, 9000),
    sep=st.floats(-110, 90),
    heading=st.floats(0, 359.99),
    pitch=st.floats(-90, 90),
    roll=st.floats(-180, 180),
    speed=st.floats(0, 80),
    quality=st.sampled_from([0, 1, 2, 4, 5, 6]),
    talker=st.sampled_from(["GP", "GN", "GL", "GA", "BD", "GB", "GQ"]),
)
def test_writer_parser_round_trip(
    t, lat, lon, alt, sep, heading, pitch, roll, speed, quality, talker
):
    tod = round(t, 2) % 86400
    g = parse_sentence(
        w.gga(t, lat, lon, alt, sep, quality, 12, 0.9, 1.5, 17, talker=talker)
    ).values
    assert g["time_of_day_s"] == pytest.approx(tod, abs=1e-6)
    assert g["lat_deg"] == pytest.approx(lat, abs=1e-9)  # 1e-8 arc-minute digits
    assert g["lon_deg"] == pytest.approx(lon, abs=1e-9)
    # three decimals: an exact tie (0.0625 -> "0.062") is off by half a digit plus the binary
    # representation error of the digits written
    assert g["alt_msl_m"] == pytest.approx(alt, abs=5e-4 + 1e-9)
    assert g["geoid_sep_m"] == pytest.approx(sep, abs=5e-4 + 1e-9)
    assert (g["fix_quality"], g["satellites"], g["station_id"]) == (quality, 12, 17)
    r = parse_sentence(w.rmc(t, lat, lon, speed, heading, talker=talker)).values
    day = int(round(t, 2) // 86400)
    assert r["day"] == day
    assert r["speed_m_s"] == pytest.approx(speed, abs=0.0005 * 1852 / 3600 + 1e-12)
    assert r["course_deg"] == pytest.approx(round(heading, 2) % 360.0, abs=1e-9)
    assert parse_sentence(w.zda(t)).values["day"] == day
    v = parse_sentence(w.vtg(heading, speed)).values
    assert v["speed_m_s"] == pytest.approx(speed, abs=0.0005 * 1852 / 3600 + 1e-12)
    for sentence in (w.hdt(heading), w.ths(heading)):
        h = parse_sentence(sentence).values["heading_deg"]
        assert abs((h - heading + 180) % 360 - 180) <= 0.005 + 1e-9
    a = parse_sentence(w.tra(t, heading, pitch, roll, 4, 12, 1.0, 3)).values
    assert a["pitch_deg"] == pytest.approx(pitch, abs=0.005 + 1e-9) and a[
        "roll_deg"
    ] == pytest.approx(roll, abs=0.005 + 1e-9)
    a = parse_sentence(w.pashr(t, heading, roll, pitch)).values
    assert a["pitch_deg"] == pytest.approx(pitch, abs=0.005 + 1e-9) and a[
        "roll_deg"
    ] == pytest.approx(roll, abs=0.005 + 1e-9)
    a = parse_sentence(w.psti036(t, heading, pitch, roll)).values
    assert a["day"] == int(round(t, 3) // 86400) and a["pitch_deg"] == pytest.approx(
        pitch, abs=0.005 + 1e-9
    )
    a = parse_sentence(w.ptnl_avr(t, heading, pitch, None, 1.2, 3, 1.5, 12)).values
    assert abs((a["heading_deg"] - heading + 180) % 360 - 180) <= 0.00005 + 1e-9


def test_invalid_rmc_date_is_not_used():
    b = TrackBuilder()
    b.feed(_frame("GPRMC,120000.00,V,,,,,,,060180,,,N"))  # placeholder date before a fix
    b.feed(w.gga(T0, 48.0, 11.0, 500.0, 47.0, 1, 5, 2.0))
    b.feed(w.zda(T0))
    tr = b.finish()
    assert tr.time_s[0] == pytest.approx(T0, abs=1e-6)


def _tag(body: str) -> str:
    return f"\\{body}*{w.checksum(body)}\\"


def test_nmea4_tag_blocks_give_host_time(tmp_path):
    rows = [
        _tag(f"c:{int(T0) + 5 + k},s:GP01") + w.gga(T0 + k, 48.0, 11.0, 5.0, 47.0, 4, 9, 1.0)
        for k in range(3)
    ]
    rows.append(_tag("c:1691060570123") + w.hdt(12.5))  # milliseconds
    rows.append("\\c:123*00\\" + w.hdt(99.0))  # bad tag checksum: sentence kept, time not
    rows.append("\\c:123,unterminated" + w.hdt(99.0))
    path = tmp_path / "tagged.nmea"
    path.write_text("".join(rows))
    tr = read_nmea_log(path)
    assert tr.stats["date_source"] == "host" and tr.stats["garbage_lines"] == 1
    np.testing.assert_allclose(tr.host_time_s, T0 + 5 + np.arange(3) - (T0 % 1), atol=1e-6)
    np.testing.assert_allclose(tr.time_s, T0 + np.arange(3), atol=1e-6)
    assert tr.heading_deg[2] == 12.5
    b = TrackBuilder()
    for row in rows:
        b.feed(row.encode())
    tr2 = b.finish()
    np.testing.assert_array_equal(tr2.host_time_s, tr.host_time_s)
    assert tr2.stats["malformed"] == 1


_KINDS = [
    "gga",
    "gga_empty",
    "rmc",
    "rmc_v",
    "vtg",
    "zda",
    "hdt",
    "hdt_empty",
    "ths",
    "tra",
    "pashr",
    "psti036",
    "avr",
]


def _any_sentence(kind: str, t: float, x: float) -> str:
    return {
        "gga": lambda: w.gga(t, 48.0 + x, 11.0, 500.0, 47.0, 4, 20, 0.6),
        "gga_empty": lambda: _frame(f"GNGGA,{w.format_time(t)},,,,,0,00,99.9,,,,,,"),
        "rmc": lambda: w.rmc(t, 48.0, 11.0, abs(x) * 10, (x * 1000) % 360),
        "rmc_v": lambda: _frame(f"GNRMC,{w.format_time(t)},V,,,,,,,010180,,,N"),
        "vtg": lambda: w.vtg((x * 1000) % 360, abs(x)),
        "zda": lambda: w.zda(t),
        "hdt": lambda: w.hdt((x * 1000) % 360),
        "hdt_empty": lambda: "$GPHDT,,T*1B",
        "ths": lambda: w.ths((x * 1000) % 360, "A" if x > 0 else "V"),
        "tra": lambda: w.tra(t, (x * 1000) % 360, x, -x, 4 if x > 0 else 0, 10, 1.0, 1),
        "pashr": lambda: w.pashr(t, (x * 1000) % 360, x, -x),
        "psti036": lambda: w.psti036(t, (x * 1000) % 360, x, -x, "R" if x > 0 else "N"),
        "avr": lambda: w.ptnl_avr(t, (x * 1000) % 360 - 180, x, None, 1.0, 3, 1.5, 10),
    }[kind]()


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(_KINDS),
            st.floats(1.6e9, 1.6e9 + 2 * 86400),
            st.floats(-1.0, 1.0),
            st.one_of(st.none(), st.floats(1.6e9, 1.6e9 + 3 * 86400)),
        ),
        max_size=60,
    ),
    st.sampled_from([None, "2020-09-13"]),
)
def test_any_sequence_of_valid_sentences_builds_a_consistent_track(items, date):
    b = TrackBuilder(date=date)
    n_gga = 0
    for kind, t, x, host in items:
        b.feed(_any_sentence(kind, t, x), host_time_s=host)
        n_gga += kind in ("gga", "gga_empty")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = b.finish()
    n = len(tr)
    assert n <= n_gga and n == n_gga - tr.stats["duplicate_epochs"]
    for name in TRACK_COLUMNS:
        assert getattr(tr, name).shape == (n,)
    finite = np.isfinite(tr.heading_deg)
    assert np.all((tr.heading_deg[finite] >= 0) & (tr.heading_deg[finite] < 360))
    assert np.isfinite(tr.time_s).all()
    assert sum(tr.stats["fix_quality"].values()) == n


def test_gzip_log_and_cut_off_gzip(tmp_path):
    import gzip

    data = "".join(_drive(n=50)).encode()
    path = tmp_path / "drive.nmea.gz"
    path.write_bytes(gzip.compress(data))
    assert len(read_nmea_log(path)) == 50
    cut = tmp_path / "cut.nmea.gz"
    cut.write_bytes(gzip.compress(data)[: len(gzip.compress(data)) // 2])
    with pytest.warns(UserWarning, match="cut off"):
        tr = read_nmea_log(cut)
    assert 0 < len(tr) < 50
    bad = tmp_path / "bad.nmea.gz"
    bad.write_bytes(b"not gzip at all")
    with pytest.warns(UserWarning, match="damaged"):
        assert len(read_nmea_log(bad, date="2023-08-03")) == 0


def test_stream_parser_without_verification_and_feed_many():
    p = NmeaStreamParser(verify=False)
    data = b"$GNHDT,244.28,T*14\r\n!AIVDM,1,1,,A,13aEOK?P00PD2wVMdLDRhgvL289?,0*26\r\n"
    assert p.feed(data) == [
        b"$GNHDT,244.28,T*14",
        b"!AIVDM,1,1,,A,13aEOK?P00PD2wVMdLDRhgvL289?,0*26",
    ]
    b = TrackBuilder()
    lines = _drive(n=5)
    b.feed_many(lines, [T0 + 0.1 * (k // 3) for k in range(len(lines))])
    tr = b.finish()
    assert len(tr) == 5 and tr.stats["date_source"] == "receiver"
    np.testing.assert_allclose(tr.host_time_s, T0 + 0.1 * np.arange(5))


def test_track_builder_holds_no_python_objects_per_epoch():
    # HDT and VTG attach to their epoch, and RMC's dates anchor it, in typed arrays: a long
    # drive's parse leaves no objects per epoch, which pymalloc's arenas would keep after
    # they are freed
    import gc
    import sys

    lines = [[w.gga(T0 + 0.1 * k, 48.1 + k * 1e-6, 11.2, 500.0, 47.5, 4, 20, 0.6, 1.0, 7),
              w.hdt(100.0 + k % 200), w.vtg(45.0, 1.5),
              w.rmc(T0 + 0.1 * k, 48.1 + k * 1e-6, 11.2, 1.5, 45.0)] for k in range(3000)]
    b = TrackBuilder()
    for group in lines[:1000]:
        for line in group:
            b.feed(line)
    del group, line
    b.finish()
    gc.collect()
    held = sys.getallocatedblocks()
    for group in lines[1000:]:
        for line in group:
            b.feed(line)
    del group, line
    tr = b.finish()
    gc.collect()
    grown = sys.getallocatedblocks() - held
    assert len(tr) == 3000 and tr.stats["heading_sources"] == {"HDT": 3000}
    np.testing.assert_allclose(tr.heading_deg, 100.0 + np.arange(3000) % 200)
    np.testing.assert_allclose(tr.speed_m_s, 1.5, atol=1e-3)
    np.testing.assert_allclose(tr.course_deg, 45.0)
    assert grown < 500, grown  # per-epoch tuples, floats and ints: about 14 000, and 8 000
    # more with the RMC dates
