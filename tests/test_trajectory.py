"""Trajectory from a GNSS track: interpolation, gaps, heading wrap, passes and steady driving."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from orchardmap.errors import NoFixError
from orchardmap.geo.frames import enu2geodetic, geodetic2enu
from orchardmap.geo.trajectory import Trajectory, default_origin, find_passes, interp_gapped

LAT0, LON0, H0 = 40.1, 116.3, 45.0
T0 = 1_700_000_000.0


def serpentine(
    theta=12.75, n_pass=4, length_m=40.0, speed=1.0, spacing=4.5, rate_hz=10.0, turn_s=8.0
):
    """Epochs of a drive up and down alleys along bearing theta, with U-turns at the ends."""
    t_list, e_list, n_list, h_list = [], [], [], []
    th = np.deg2rad(theta)
    along = np.array([np.sin(th), np.cos(th)])
    across = np.array([np.cos(th), -np.sin(th)])
    t = T0
    dt = 1.0 / rate_hz
    for p in range(n_pass):
        d = 1 if p % 2 == 0 else -1
        s = np.arange(0, length_m, speed * dt)
        start = 0.0 if d > 0 else length_m
        for si in s:
            xy = (start + d * si) * along + p * spacing * across
            t_list.append(t)
            e_list.append(xy[0])
            n_list.append(xy[1])
            h_list.append(90.0 + theta if d > 0 else theta + 180.0)
            t += dt
        # semicircular U-turn to the next alley
        end = (start + d * length_m) * along + p * spacing * across
        centre = end + 0.5 * spacing * across
        for a in np.linspace(0, np.pi, int(turn_s * rate_hz), endpoint=False):
            r = -0.5 * spacing * across
            rot = np.array([[np.cos(a), np.sin(a) * d], [-np.sin(a) * d, np.cos(a)]])
            xy = centre + rot @ r
            t_list.append(t)
            e_list.append(xy[0])
            n_list.append(xy[1])
            h_list.append(np.nan)
            t += dt
    e = np.array(e_list)
    n = np.array(n_list)
    time = np.array(t_list)
    # heading along the motion (the U-turn's too)
    de = np.gradient(e)
    dn = np.gradient(n)
    heading = np.rad2deg(np.arctan2(de, dn)) % 360
    lat, lon, h = enu2geodetic(e, n, np.zeros_like(e), LAT0, LON0, H0)
    m = time.size
    return SimpleNamespace(
        time_s=time,
        lat_deg=lat,
        lon_deg=lon,
        height_m=h,
        alt_msl_m=h,
        fix_quality=np.full(m, 4.0),
        satellites=np.full(m, 20.0),
        hdop=np.full(m, 0.7),
        heading_deg=heading,
        pitch_deg=np.full(m, np.nan),
        roll_deg=np.full(m, np.nan),
        speed_m_s=np.full(m, np.nan),
        course_deg=np.full(m, np.nan),
        host_time_s=np.full(m, np.nan),
    )


def test_interp_gapped():
    tk = np.array([0.0, 1.0, 2.0, 5.0])
    v = np.array([0.0, 10.0, 20.0, 50.0])
    out, ok = interp_gapped([0.5, 1.5, 3.0, -1.0, 2.0, 5.0, 6.0], tk, v, 1.5)
    assert ok.tolist() == [True, True, False, False, True, True, False]
    assert out[:2].tolist() == [5.0, 15.0]
    assert out[4] == 20.0 and out[5] == 50.0
    assert np.isnan(out[2])
    out2, ok2 = interp_gapped([0.25], tk, np.c_[v, -v], 1.5)
    assert out2.tolist() == [[2.5, -2.5]]


def test_default_origin_rounds():
    assert default_origin(40.1234567, 116.7654321, 45.4) == (40.12346, 116.76543, 45.0)


def test_from_track_positions_and_origin():
    trk = serpentine()
    tr = Trajectory.from_track(trk)
    lat0, lon0, h0 = default_origin(trk.lat_deg[0], trk.lon_deg[0], trk.height_m[0])
    assert tr.origin == (lat0, lon0, h0)
    e, n, u = geodetic2enu(trk.lat_deg, trk.lon_deg, trk.height_m, *tr.origin)
    np.testing.assert_allclose(tr.enu_m, np.c_[e, n, u], atol=1e-9)
    # midway between epochs: the mean position
    tq = 0.5 * (trk.time_s[10] + trk.time_s[11])
    p, ok = tr.position([tq])
    assert ok[0]
    np.testing.assert_allclose(p[0], 0.5 * (tr.enu_m[10] + tr.enu_m[11]), atol=1e-9)
    # speed derived from positions (no VTG): 1 m/s on the straight
    assert np.median(tr.speed_m_s) == pytest.approx(1.0, abs=0.02)
    assert tr.stats["epochs_used"] == trk.time_s.size


def test_heading_interpolates_across_north():
    m = 4
    trk = SimpleNamespace(
        time_s=T0 + np.arange(m) * 0.1,
        lat_deg=np.full(m, LAT0),
        lon_deg=np.full(m, LON0),
        height_m=np.full(m, H0),
        fix_quality=np.full(m, 4.0),
        heading_deg=np.array([358.0, 2.0, 6.0, 354.0]),
    )
    tr = Trajectory.from_track(trk, heading_offset_deg=1.0)
    h, ok = tr.heading(T0 + np.array([0.05, 0.15, 0.25]))
    assert ok.all()
    # offset subtracted: 357 → 1 crosses north through 359, not through 180
    np.testing.assert_allclose(h, [359.0, 3.0, 359.0], atol=1e-4)


def test_only_rtk_fixed_and_gaps():
    trk = serpentine(n_pass=1)
    q = trk.fix_quality.copy()
    q[100:130] = 5.0  # 3 s of RTK float
    trk.fix_quality = q
    tr = Trajectory.from_track(trk, max_gap_s=0.5)
    assert tr.stats["epochs_used"] == trk.time_s.size - 30
    assert tr.stats["fix_gaps"] == 1
    tq = trk.time_s[[50, 115, 200]]
    assert tr.covered(tq).tolist() == [True, False, True]
    # float accepted on request
    tr2 = Trajectory.from_track(trk, fix_qualities=(4, 5))
    assert tr2.covered(tq).all()


def test_no_rtk_fix_is_a_clear_error():
    trk = serpentine(n_pass=1)
    trk.fix_quality = np.where(np.arange(trk.time_s.size) % 2, 1.0, 5.0)
    with pytest.raises(NoFixError, match="RTK fixed.*RTK float"):
        Trajectory.from_track(trk)


def test_receiver_attitude_and_slope():
    trk = serpentine(n_pass=1)
    m = trk.time_s.size
    trk.pitch_deg = np.full(m, 2.0)
    trk.roll_deg = np.full(m, -1.0)
    # climbing 5 % along the first pass
    s = np.arange(m) * 0.1
    trk.height_m = H0 + 0.05 * np.minimum(s, 40.0)
    tr = Trajectory.from_track(trk)
    assert tr.has_attitude
    p, r = tr.receiver_attitude(trk.time_s[5:7])
    np.testing.assert_allclose(p, 2.0)
    np.testing.assert_allclose(r, -1.0)
    slope = tr.along_track_slope_deg(trk.time_s[100:300])
    np.testing.assert_allclose(slope, np.rad2deg(np.arctan(0.05)), atol=0.01)


def test_passes_and_steady_driving():
    trk = serpentine(n_pass=4)
    tr = Trajectory.from_track(trk)
    ps = find_passes(tr, 12.75)
    assert ps.count == 4
    assert ps.direction.tolist() == [1, -1, 1, -1]
    np.testing.assert_allclose(ps.speed_m_s, 1.0, atol=0.02)
    # turns are in no pass
    per_pass = 400
    turn = per_pass + 40
    pid, steady = ps.label(trk.time_s[[10, turn, per_pass + 80 + 10]])
    assert pid.tolist() == [1, 0, 2]
    assert steady.tolist() == [True, False, True]


def test_speed_change_is_not_steady():
    trk = serpentine(n_pass=1, length_m=60.0)
    e, n, _ = geodetic2enu(trk.lat_deg, trk.lon_deg, trk.height_m, LAT0, LON0, H0)
    # slow down to half speed over the middle of the pass by stretching time
    dt = np.full(trk.time_s.size, 0.1)
    dt[200:300] = 0.2
    trk.time_s = T0 + np.r_[0.0, np.cumsum(dt[:-1])]
    tr = Trajectory.from_track(trk)
    ps = find_passes(tr, 12.75, speed_band=0.2)
    assert ps.count == 1
    _, steady = ps.label(trk.time_s[[100, 250, 450]])
    assert steady.tolist() == [True, False, True]


def test_terrain_plane_from_the_path_gives_cross_slope():
    trk = serpentine(n_pass=4)
    e, n, _ = geodetic2enu(trk.lat_deg, trk.lon_deg, trk.height_m, LAT0, LON0, H0)
    ge, gn = 0.05, -0.02
    lat, lon, h = enu2geodetic(e, n, ge * e + gn * n, LAT0, LON0, H0)
    trk.lat_deg, trk.lon_deg, trk.height_m = lat, lon, h
    tr = Trajectory.from_track(trk, origin=(LAT0, LON0, H0))
    g = tr.terrain_gradient()
    assert g == pytest.approx((ge, gn), abs=2e-4)
    t = trk.time_s[[50]]
    psi = np.deg2rad(tr.heading(t)[0][0])
    pitch, roll = tr.terrain_attitude_deg(t)
    fwd = ge * np.sin(psi) + gn * np.cos(psi)
    right = ge * np.cos(psi) - gn * np.sin(psi)
    assert pitch[0] == pytest.approx(np.rad2deg(np.arctan(fwd)), abs=0.02)
    # right side lower (right < 0) is positive roll
    assert roll[0] == pytest.approx(-np.rad2deg(np.arctan(right)), abs=0.02)
    # one straight pass cannot see the slope across it: no gradient claimed
    one = Trajectory.from_track(serpentine(n_pass=1, turn_s=0.1), origin=(LAT0, LON0, H0))
    assert one.terrain_gradient() == (0.0, 0.0)
