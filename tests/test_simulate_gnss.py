"""Simulated RTK stream and vehicle attitude: NMEA parsed back (own parser and pynmeagps), error
statistics, fix drop-outs, bumpy/slope attitude, frames cross-checked against orchardmap.geo."""

from __future__ import annotations

import numpy as np
import pytest

from orchardmap.simulate import build_scene, lidar_to_enu, preset
from orchardmap.simulate.frames import enu2geodetic, geodetic2enu
from orchardmap.simulate.gnss import GnssParams, make_epochs, nmea_records


def _stream(cfg):
    scene = build_scene(cfg)
    origin = (cfg.lat_deg, cfg.lon_deg, cfg.h_m)
    ep = make_epochs(scene.grid, cfg.row_angle_deg, cfg.gnss, np.random.default_rng(5))
    recs = nmea_records(ep, origin, cfg.gnss, np.random.default_rng(6))
    return scene, ep, recs


@pytest.fixture(scope="module")
def paper_stream():
    return _stream(preset("paper"))


def test_nmea_round_trip_through_track_builder(paper_stream):
    from orchardmap.io.nmea import TrackBuilder

    scene, ep, recs = paper_stream
    cfg = scene.cfg
    tb = TrackBuilder()
    for t_ns, data in recs:
        tb.feed(data, host_time_s=t_ns * 1e-9)
    track = tb.finish()
    assert len(track.time_s) == len(ep.time_s)
    assert np.allclose(track.time_s, ep.time_s, atol=1e-6)
    assert np.all(track.fix_quality == 4)
    e, n, u = geodetic2enu(track.lat_deg, track.lon_deg, track.height_m, cfg.lat_deg,
                           cfg.lon_deg, cfg.h_m)
    assert np.abs(np.c_[e, n] - ep.enu_reported[:, :2]).max() < 1e-3
    assert np.abs(u - ep.enu_reported[:, 2]).max() < 1e-3   # GGA altitude has 1 mm digits
    d = (track.heading_deg - ep.heading_reported_deg + 180) % 360 - 180
    assert np.abs(d).max() <= 0.005 + 1e-9
    # Host stamps: a few ms after the epoch.
    lag = track.host_time_s - track.time_s
    assert np.all((lag > 0.005) & (lag < 0.06))


def test_error_statistics_match_the_receiver_model(paper_stream):
    _, ep, _ = paper_stream
    err = ep.enu_reported - ep.enu_true
    sh = np.hypot(err[:, 0], err[:, 1]).std()
    assert 0.008 < err[:, 0].std() < 0.02 and 0.008 < err[:, 1].std() < 0.02
    assert 0.015 < err[:, 2].std() < 0.035
    assert sh < 0.03
    dh = (ep.heading_reported_deg - ep.heading_true_deg + 180) % 360 - 180
    assert 0.07 < dh.std() < 0.25
    # The GNSS heading is the vehicle's heading (baseline on the vehicle's y axis).
    moving = ep.speed_m_s > 0.5
    dc = (ep.course_deg[moving] - ep.heading_true_deg[moving] + 180) % 360 - 180
    assert np.median(np.abs(dc)) < 1.0


def _enu_from_pyproj(lat, lon, h, lat0, lon0, h0):
    """WGS-84 → ECEF by pyproj (EPSG:4979 → 4978), then the textbook ECEF → ENU rotation:
    written here so that it shares nothing with orchardmap or pymap3d."""
    import pyproj

    to_ecef = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    x, y, z = to_ecef.transform(np.asarray(lon, float), np.asarray(lat, float),
                                np.asarray(h, float))
    x0, y0, z0 = to_ecef.transform(lon0, lat0, h0)
    la, lo = np.radians(lat0), np.radians(lon0)
    d = np.stack([np.asarray(x) - x0, np.asarray(y) - y0, np.asarray(z) - z0])
    r = np.array([[-np.sin(lo), np.cos(lo), 0.0],
                  [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
                  [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])
    return r @ d


def test_pynmeagps_reads_every_sentence(paper_stream):
    """Every sentence of the drive through pynmeagps (checksums validated): the values it reads
    are the simulated epochs' (ENU through pyproj, heading, speed, time of day, date)."""
    from conftest import require_module

    pynmeagps = require_module("pynmeagps")
    scene, ep, recs = paper_stream
    cfg = scene.cfg
    by_id: dict[str, list] = {}
    for _, data in recs:
        msg = pynmeagps.NMEAReader.parse(data, validate=pynmeagps.VALCKSUM)
        by_id.setdefault(msg.msgID, []).append(msg)
    assert set(by_id) == {"GGA", "HDT", "RMC", "VTG", "ZDA"}
    n = len(ep.time_s)
    assert len(by_id["GGA"]) == len(by_id["HDT"]) == len(by_id["RMC"]) == len(by_id["VTG"]) == n
    gga = by_id["GGA"]
    assert all(m.quality == 4 for m in gga)
    lat = np.array([m.lat for m in gga])
    lon = np.array([m.lon for m in gga])
    h = np.array([m.alt + m.sep for m in gga])
    enu = _enu_from_pyproj(lat, lon, h, cfg.lat_deg, cfg.lon_deg, cfg.h_m)
    # 1e-8 arc-minute digits (0.02 mm), altitude in mm
    assert np.abs(enu[:2].T - ep.enu_reported[:, :2]).max() < 1e-3
    assert np.abs(enu[2] - ep.enu_reported[:, 2]).max() < 1e-3
    tod = np.array([m.time.hour * 3600 + m.time.minute * 60 + m.time.second
                    + m.time.microsecond * 1e-6 for m in gga])
    assert np.abs(tod - ep.time_s % 86400).max() < 0.005 + 1e-6  # hundredths of a second
    rmc = by_id["RMC"]
    assert np.array_equal([m.lat for m in rmc], lat) and np.array_equal([m.lon for m in rmc], lon)
    # speed: the true one plus the receiver model's 1 cm/s noise, the same in RMC and VTG
    spd = np.array([m.spd for m in rmc]) * 1852 / 3600
    sogk = np.array([m.sogk for m in by_id["VTG"]]) / 3.6
    assert np.abs(spd - sogk).max() < 0.5e-3 * 1852 / 3600 + 0.5e-3 / 3.6 + 1e-9
    assert np.abs(spd - ep.speed_m_s).max() < 0.06 and 0.005 < np.std(spd - ep.speed_m_s) < 0.02
    hdt = np.array([m.headingT for m in by_id["HDT"]])
    d = (hdt - ep.heading_reported_deg + 180) % 360 - 180
    assert np.abs(d).max() <= 0.005 + 1e-9
    import datetime as dt

    day = dt.datetime.fromtimestamp(float(ep.time_s[0]), dt.UTC).date()
    z = by_id["ZDA"][0]
    assert (z.year, z.month, z.day) == (day.year, day.month, day.day)
    assert abs(len(by_id["ZDA"]) - (ep.time_s[-1] - ep.time_s[0])) <= 2  # 1 Hz


def test_fix_dropouts_float_and_lost():
    from orchardmap.io.nmea import TrackBuilder

    cfg = preset("small")
    cfg.gnss = GnssParams(heading_sentence="tra", fix_spans=[(3.0, 6.0, 5), (8.0, 9.0, 0)])
    scene, ep, recs = _stream(cfg)
    rel = ep.time_s - ep.time_s[0]
    assert np.all(ep.quality[(rel >= 3) & (rel < 6)] == 5)
    assert np.all(ep.quality[(rel >= 8) & (rel < 9)] == 0)
    err = np.linalg.norm(ep.enu_reported - ep.enu_true, axis=1)
    assert err[(rel >= 4) & (rel < 6)].mean() > 3 * err[rel < 3].mean()
    lost_t = {round(float(t), 1) for t in ep.time_s[ep.quality == 0]}
    tb = TrackBuilder()
    for t_ns, data in recs:
        if data[3:6] in (b"TRA",):
            tod = data.split(b",")[1].decode()
            sec = int(tod[:2]) * 3600 + int(tod[2:4]) * 60 + float(tod[4:])
            assert round(sec, 1) not in {round(t % 86400, 1) for t in lost_t}
        tb.feed(data, host_time_s=t_ns * 1e-9)
    track = tb.finish()
    q = np.asarray(track.fix_quality)
    assert {0, 4, 5} <= set(np.unique(q).tolist())
    assert np.all(np.isnan(np.asarray(track.lat_deg)[q == 0]))
    # TRA carries the baseline pitch.
    assert np.isfinite(np.asarray(track.pitch_deg)[q == 4]).all()


def test_bumpy_and_slope_tilt_the_vehicle():
    flat = build_scene(preset("paper")).grid
    bumpy = build_scene(preset("bumpy")).grid
    slope = build_scene(preset("slope")).grid
    m = flat.alley >= 0
    assert np.degrees(np.abs(flat.roll[m])).max() < 2.0
    rb, pb = np.degrees(bumpy.roll[bumpy.alley >= 0]), np.degrees(bumpy.pitch[bumpy.alley >= 0])
    assert rb.std() > 1.0 and pb.std() > 0.5
    # 8 % across the rows: a steady ~4.6° roll whose sign flips with the driving direction.
    ms = slope.alley >= 0
    up = ms & (np.abs(np.cos(slope.heading_row)) > 0.99) & (np.cos(slope.heading_row) > 0)
    assert abs(np.degrees(np.median(slope.roll[up])) - np.degrees(np.arctan(-0.08))) < 0.7
    assert abs(np.degrees(np.median(slope.pitch[up])) - np.degrees(np.arctan(0.04))) < 0.7


def test_frames_agree_with_orchardmap_geo():
    """The simulator's own mount/vehicle transform against orchardmap.geo.frames."""
    from orchardmap.geo import frames
    rng = np.random.default_rng(2)
    n = 500
    t = np.sort(rng.uniform(0, 10, n))
    poses = np.zeros(1001, dtype=[("time_s", "<f8"), ("e", "<f8"), ("n", "<f8"), ("u", "<f8"),
                                  ("heading_deg", "<f8"), ("pitch_deg", "<f8"),
                                  ("roll_deg", "<f8")])
    poses["time_s"] = np.linspace(0, 10, 1001)
    poses["e"] = rng.normal(0, 10) + poses["time_s"]
    poses["n"] = rng.normal(0, 10) + 0.3 * poses["time_s"]
    poses["u"] = 2.0 + 0.01 * np.sin(poses["time_s"])
    poses["heading_deg"] = (350.0 + 3.0 * poses["time_s"]) % 360.0   # wraps through north
    poses["pitch_deg"] = 2.0 * np.sin(poses["time_s"])
    poses["roll_deg"] = -3.0 * np.cos(poses["time_s"])
    mount = {"roll_deg": -45.0, "pitch_deg": 1.0, "yaw_deg": -2.0, "lever_arm_m": [0.1, 0.8, -0.5]}
    truth = {"poses": poses, "mount": mount}
    xyz = rng.normal(0, 5, (n, 3))
    ours = lidar_to_enu(xyz, t, truth)
    tp = poses["time_s"]
    head = np.degrees(np.interp(t, tp, np.unwrap(np.radians(poses["heading_deg"]))))
    pv = frames.lidar_to_vehicle(xyz, frames.mount_rotation(-45.0, 1.0, -2.0), mount["lever_arm_m"])
    ant = np.stack([np.interp(t, tp, poses[c]) for c in "enu"], 1)
    theirs = frames.vehicle_to_enu(pv, head, np.interp(t, tp, poses["pitch_deg"]),
                                   np.interp(t, tp, poses["roll_deg"]), ant)
    assert np.abs(ours - theirs).max() < 1e-9


def test_row_frame_geodesy_round_trip():
    """The simulator's ENU → geodetic, checked with pyproj's ECEF (not pymap3d's inverse)."""
    e = np.array([0.0, 30.0, -12.5, 400.0])
    n = np.array([0.0, 100.0, 40.0, -250.0])
    u = np.array([0.0, 2.0, -1.0, 15.0])
    lat, lon, h = enu2geodetic(e, n, u, 40.18, 116.97, 23.0)
    assert np.abs(_enu_from_pyproj(lat, lon, h, 40.18, 116.97, 23.0)
                  - np.array([e, n, u])).max() < 1e-6
    back = geodetic2enu(lat, lon, h, 40.18, 116.97, 23.0)
    assert np.abs(np.array(back) - np.array([e, n, u])).max() < 1e-6


def test_rtk_error_scale_keeps_the_draws(paper_stream):
    """``GnssParams.scale_errors``: 0 reports the truth; 0.5 halves every error exactly (the
    same random draws, so the rest of a drive keeps its bytes)."""
    import copy

    scene, ep, _ = paper_stream
    cfg = scene.cfg
    for f in (0.0, 0.5):
        gp = copy.deepcopy(cfg.gnss)
        gp.scale_errors(f)
        e2 = make_epochs(scene.grid, cfg.row_angle_deg, gp, np.random.default_rng(5))
        assert np.allclose(e2.enu_reported - e2.enu_true, f * (ep.enu_reported - ep.enu_true),
                           atol=1e-12)
        dh = (e2.heading_reported_deg - e2.heading_true_deg + 180) % 360 - 180
        dh0 = (ep.heading_reported_deg - ep.heading_true_deg + 180) % 360 - 180
        assert np.allclose(dh, f * dh0, atol=1e-9)
        assert np.allclose(e2.pitch_reported_deg - e2.pitch_true_deg,
                           f * (ep.pitch_reported_deg - ep.pitch_true_deg), atol=1e-12)
