"""Ground split: exact planes, the normal constraint, seeding, determinism, bad input.

Synthetic frames are ray-cast here: an RS-16-like fan (16 beams, -15..+15 deg) on the paper's
45-degree mount (roll -45 deg about the vehicle x axis), 1.5 m above a ground that may be
tilted or wavy, with spherical crowns and trunks on both sides of the alley.
"""

from __future__ import annotations

import numpy as np
import pytest

from orchardmap.errors import InputError
from orchardmap.ground import (
    GroundTracker,
    fit_plane_lstsq,
    plane_distance_m,
    segment_ground,
)


def _rx(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


R_MOUNT = _rx(-45.0)  # p_vehicle = R_MOUNT @ p_lidar
UP_LIDAR = R_MOUNT.T @ np.array([0.0, 0.0, 1.0])
HEIGHT_M = 1.5


def _ground_z(x, y, slope_x, wave_m):
    return -HEIGHT_M + slope_x * x + wave_m * np.sin(y / 2.5) * np.cos(x / 3.0)


def synth_frame(seed=0, *, slope_x=0.0, wave_m=0.0, trees=True, n_az=1800, noise_m=0.02,
                y0=0.0):
    """One frame: (xyz_lidar (N,3), label (N,) 1 ground / 2 trunk / 3 canopy)."""
    rng = np.random.default_rng(seed)
    elev = np.radians(np.linspace(-15, 15, 16))
    az = np.radians(np.arange(n_az) * 360.0 / n_az)
    w, a = np.meshgrid(elev, az, indexing="ij")
    d_l = np.stack([np.cos(w) * np.cos(a), -np.cos(w) * np.sin(a), np.sin(w)], -1).reshape(-1, 3)
    d_v = d_l @ R_MOUNT.T
    # Ground: fixed-point on t with the flat solution as start.
    t_g = np.full(len(d_v), np.inf)
    down = d_v[:, 2] < -1e-3
    t = np.where(down, -HEIGHT_M / np.where(down, d_v[:, 2], -1), 0.0)
    for _ in range(8):
        p = t[:, None] * d_v
        gz = _ground_z(p[:, 0], p[:, 1] + y0, slope_x, wave_m)
        t = np.where(down, gz / np.where(down, d_v[:, 2], -1), 0.0)
    t_g[down] = t[down]
    t_g[(t_g <= 0) | ~np.isfinite(t_g)] = np.inf
    best_t = t_g.copy()
    label = np.where(np.isfinite(t_g), 1, 0)
    if trees:
        ys = np.arange(-20, 21, 2.0) - (y0 % 2.0)
        for side in (-2.25, 2.25):
            for yc in ys:
                # crown: sphere radius 1.0 centred 2.3 m above ground
                c = np.array([side, yc, -HEIGHT_M + 2.3])
                b = d_v @ c
                disc = b**2 - (c @ c - 1.0**2)
                tc = np.where(disc > 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
                tc[tc <= 0] = np.inf
                hit = tc < best_t
                best_t[hit] = tc[hit]
                label[hit] = 3
                # trunk: vertical cylinder radius 0.08 from the ground to 1.3 m
                dx, dy = d_v[:, 0], d_v[:, 1]
                qa = dx**2 + dy**2
                qb = -2 * (side * dx + yc * dy)
                qc = side**2 + yc**2 - 0.08**2
                disc = qb**2 - 4 * qa * qc
                tt = np.where(disc > 0, (-qb - np.sqrt(np.maximum(disc, 0))) / (2 * qa + 1e-12),
                              np.inf)
                z = tt * d_v[:, 2]
                gz = -HEIGHT_M + slope_x * side
                ok = (tt > 0) & (z > gz) & (z < gz + 1.3)
                tt[~ok] = np.inf
                hit = tt < best_t
                best_t[hit] = tt[hit]
                label[hit] = 2
    keep = np.isfinite(best_t) & (best_t > 0.2) & (best_t < 20.0)
    r = best_t[keep] + rng.normal(0, noise_m, np.count_nonzero(keep))
    xyz_l = d_l[keep] * r[:, None]
    return xyz_l, label[keep]


def f1(pred: np.ndarray, truth: np.ndarray) -> float:
    tp = np.count_nonzero(pred & truth)
    fp = np.count_nonzero(pred & ~truth)
    fn = np.count_nonzero(~pred & truth)
    return 2 * tp / max(1, 2 * tp + fp + fn)


@pytest.fixture(scope="module")
def frame():
    return synth_frame(0)


def tilted_plane_points():
    """200 points on the plane with unit normal ``n`` at distance 1.2 from the origin."""
    g = np.random.default_rng(3)
    n = np.array([0.1, -0.7, 0.7])
    n /= np.linalg.norm(n)
    u = np.cross(n, [1, 0, 0])
    v = np.cross(n, u)
    return n, g.normal(size=(200, 1)) * u + g.normal(size=(200, 1)) * v - 1.2 * n


def test_fit_plane_exact():
    n, pts = tilted_plane_points()
    p = fit_plane_lstsq(pts)
    if p[:3] @ n < 0:
        p = -p
    np.testing.assert_allclose(p, np.r_[n, 1.2], atol=1e-12)
    np.testing.assert_allclose(plane_distance_m(pts, p), 0, atol=1e-12)
    assert np.all(np.isnan(fit_plane_lstsq(np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2.0]]))))


def test_fit_plane_far_from_origin():
    # centred accumulation: the normal does not suffer from where the points lie
    n, pts = tilted_plane_points()
    p = fit_plane_lstsq(pts + [4e5, -6e6, 2e3])
    np.testing.assert_allclose(p[:3] * np.sign(p[:3] @ n), n, atol=1e-9)


def test_fit_plane_bits_do_not_depend_on_blas_threads():
    """A frame's ground holds more than 10 000 points, where OpenBLAS splits a dot product
    over its threads: the plane (and the attitude, and so every ray of the map) must be the
    same bits with one thread or several (it was not: one ray-only voxel's path sum of a farm
    part differed between a worker process and the test process)."""
    from threadpoolctl import threadpool_info, threadpool_limits

    g = np.random.default_rng(5)
    xy = g.uniform(-8.0, 8.0, (30_000, 2))
    pts = np.column_stack([xy, 0.02 * xy[:, 0] - 1.5 + g.normal(0, 0.03, len(xy))])
    pts = pts.astype(np.float32)
    planes = []
    for n in (1, max(2, *(i["num_threads"] for i in threadpool_info()))):
        with threadpool_limits(limits=n):
            planes.append(fit_plane_lstsq(pts).tobytes())
    assert planes[0] == planes[1]


def test_float32_frame_as_float64(frame):
    # the build passes float32 frames: scored in float32, the same split as in float64
    xyz, _ = frame
    a = segment_ground(xyz, expected_normal=UP_LIDAR, seed=3)
    b = segment_ground(xyz.astype(np.float32), expected_normal=UP_LIDAR, seed=3)
    assert np.count_nonzero(a.is_ground != b.is_ground) <= 2
    np.testing.assert_allclose(b.plane, a.plane, atol=1e-6)
    assert b.height_m.dtype == np.float64
    np.testing.assert_allclose(b.height_m, a.height_m, atol=1e-5)
    x = xyz.astype(np.float32)
    x[::7] = np.nan
    c = segment_ground(x, expected_normal=UP_LIDAR, seed=3)
    assert not c.is_ground[::7].any() and np.isnan(c.height_m[::7]).all()
    assert np.isfinite(np.delete(c.height_m, np.s_[::7])).all()


def test_flat_ground_recovers_mount_plane(frame):
    xyz, lab = frame
    res = segment_ground(xyz, expected_normal=UP_LIDAR, seed=1)
    # Ground is z_vehicle = -1.5 -> in the LiDAR frame normal UP_LIDAR, d = +1.5.
    np.testing.assert_allclose(res.plane[:3], UP_LIDAR, atol=2e-3)
    assert res.plane[3] == pytest.approx(HEIGHT_M, abs=0.01)
    assert res.normal_angle_deg < 0.2
    assert f1(res.is_ground, lab == 1) > 0.97
    assert res.iterations < 200  # early stopping, far below max_iterations


def test_without_expected_normal_orients_towards_sensor(frame):
    xyz, lab = frame
    res = segment_ground(xyz, seed=5)
    assert res.plane[3] > 0
    assert res.plane[:3] @ UP_LIDAR > 0.99
    assert np.isnan(res.normal_angle_deg)


def test_deterministic_for_seed(frame):
    xyz, _ = frame
    a = segment_ground(xyz, expected_normal=UP_LIDAR, seed=7)
    b = segment_ground(xyz, expected_normal=UP_LIDAR, seed=7)
    np.testing.assert_array_equal(a.is_ground, b.is_ground)
    np.testing.assert_array_equal(a.plane, b.plane)
    assert a.iterations == b.iterations


def test_normal_constraint_rejects_wall():
    # A big vertical wall (more points than the ground) must not win when constrained.
    g = np.random.default_rng(4)
    ground = np.c_[g.uniform(-6, 6, (2000, 2)), g.normal(-1.5, 0.01, 2000)]
    wall = np.c_[np.full(5000, 3.0) + g.normal(0, 0.01, 5000), g.uniform(-6, 6, 5000),
                 g.uniform(-1.2, 3, 5000)]
    pts = np.r_[ground, wall]
    truth = np.r_[np.ones(2000, bool), np.zeros(5000, bool)]
    free = segment_ground(pts, seed=0)
    assert abs(free.plane[0]) > 0.99  # unconstrained: the wall
    con = segment_ground(pts, expected_normal=(0, 0, 1), max_normal_angle_deg=5, seed=0)
    assert con.plane[2] > 0.999
    assert f1(con.is_ground, truth) > 0.99
    assert con.rejected > 0


def test_tilted_ground_within_cone():
    xyz, lab = synth_frame(1, slope_x=np.tan(np.radians(6)))
    res = segment_ground(xyz, expected_normal=UP_LIDAR, max_normal_angle_deg=10, seed=0)
    assert res.normal_angle_deg == pytest.approx(6.0, abs=0.3)
    assert f1(res.is_ground, lab == 1) > 0.97


def test_seed_plane_used_and_cheap(frame):
    xyz, lab = frame
    first = segment_ground(xyz, expected_normal=UP_LIDAR, seed=0)
    only_seed = segment_ground(xyz, expected_normal=UP_LIDAR, seed_plane=first.plane,
                               max_iterations=1, seed=0)
    assert only_seed.seeded and only_seed.iterations == 1
    np.testing.assert_allclose(only_seed.plane, first.plane, atol=1e-3)
    again = segment_ground(xyz, expected_normal=UP_LIDAR, seed_plane=first.plane, seed=0)
    # a good seed sets the stopping bound below one batch, and no more is drawn
    assert again.seeded and again.iterations < 64
    np.testing.assert_allclose(again.plane, first.plane, atol=1e-3)


def test_tracker_reproducible_and_seeded():
    frames = [synth_frame(s, y0=0.3 * s)[0] for s in range(3)]
    runs = []
    for _ in range(2):
        tr = GroundTracker(UP_LIDAR, seed=11)
        runs.append([tr.segment(f) for f in frames])
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a.is_ground, b.is_ground)
    assert [r.seeded for r in runs[0]][1:] == [True, True]


def test_paper_method_literal_and_mixed_samples(frame):
    xyz, lab = frame
    res = segment_ground(xyz, method="paper", max_iterations=300, seed=0)
    assert res.method == "paper" and res.iterations == 300
    assert res.is_ground.sum() == res.inliers
    # 50-point samples are almost never all ground on a half-canopy frame: the literal method
    # settles on a plane through the crowns, 3-point samples find the ground (measured F1 0.34
    # against 0.998)
    three = segment_ground(xyz, method="paper", ransac_n=3, max_iterations=300, seed=0)
    assert three.inliers >= 0.9 * res.inliers
    assert f1(res.is_ground, lab == 1) < 0.6 and f1(three.is_ground, lab == 1) > 0.99


def test_local_pass_follows_wavy_ground():
    xyz, lab = synth_frame(2, wave_m=0.35)
    flat, local = [], []
    for seed in range(4):
        flat.append(f1(segment_ground(xyz, expected_normal=UP_LIDAR, seed=seed).is_ground,
                       lab == 1))
        res = segment_ground(xyz, expected_normal=UP_LIDAR, seed=seed, local_cell_m=2.0)
        assert res.local_cells > 10
        local.append(f1(res.is_ground, lab == 1))
    # measured: plane 0.93, local pass 0.98 (mean of seeds 0-3)
    assert np.mean(flat) < 0.95
    assert np.mean(local) > 0.975 and min(local) > 0.965


def test_bad_input():
    with pytest.raises(InputError):
        segment_ground(np.zeros((10, 2)))
    with pytest.raises(InputError):
        segment_ground(np.zeros((10, 3)), method="nope")
    with pytest.raises(InputError):
        segment_ground(np.zeros((10, 3)), ransac_n=2)
    with pytest.raises(InputError):
        segment_ground(np.zeros((10, 3)), expected_normal=(0, 0, 0))
    with pytest.raises(InputError):
        segment_ground(np.zeros((10, 3)), seed_plane=(0, 0, 1))
    # too few points / all NaN: no plane, nothing is ground, no exception
    res = segment_ground(np.full((5, 3), np.nan))
    assert not res.ok and not res.is_ground.any()
    res = segment_ground(np.zeros((2, 3)))
    assert not res.ok
    # degenerate (all identical) points: no exception
    res = segment_ground(np.ones((100, 3)), expected_normal=(0, 0, 1), max_iterations=64)
    assert not res.ok and not res.is_ground.any()


def test_nan_rows_never_ground(frame):
    xyz, _ = frame
    x = xyz.copy()
    x[::10] = np.nan
    res = segment_ground(x, expected_normal=UP_LIDAR, seed=0)
    assert not res.is_ground[::10].any()
    assert res.is_ground.sum() > 0


@pytest.fixture(scope="module")
def sim_frames(sim_small):
    """Decoded, range-filtered frames of the simulated small drive with their truth labels."""
    from orchardmap.sensors import iter_frames

    folder = sim_small

    labels = np.load(folder / "labels.npy")
    out = []
    for k, fr in enumerate(iter_frames(folder / "scan.pcap")):
        r = fr["range_m"]
        fr = fr[(r >= 0.2) & (r <= 20.0)]
        if k % 4 or len(fr) < 1000:
            continue
        out.append((np.c_[fr["x"], fr["y"], fr["z"]].astype(np.float64),
                    labels[fr["packet"], fr["slot"]]))
    return out


def test_simulated_drive_f1(sim_frames):
    from orchardmap.geo.frames import mount_rotation

    up = mount_rotation(-45.0, 0.0, 0.0).T @ np.array([0.0, 0.0, 1.0])
    tr = GroundTracker(up, seed=0)
    tp = fp = fn = 0
    for xyz, lab in sim_frames:
        valid = lab != 0
        pred = tr.segment(xyz).is_ground[valid]
        truth = lab[valid] == 1
        tp += np.count_nonzero(pred & truth)
        fp += np.count_nonzero(pred & ~truth)
        fn += np.count_nonzero(~pred & truth)
    # measured on the small preset: 0.994 (weeds and trunk feet within 0.2 m are the misses)
    assert 2 * tp / (2 * tp + fp + fn) > 0.98
    # the paper's literal method with its 50-point samples (essentially never all ground) finds
    # the wrong plane on the drive; with 3-point samples it finds the ground (measured over all
    # 55 frames: F1 0.57 against 0.99)
    score = {}
    for n in (50, 3):
        tp = fp = fn = 0
        for xyz, lab in sim_frames[::9]:
            valid = lab != 0
            pred = segment_ground(xyz, method="paper", ransac_n=n, max_iterations=300,
                                  seed=0).is_ground[valid]
            truth = lab[valid] == 1
            tp += np.count_nonzero(pred & truth)
            fp += np.count_nonzero(pred & ~truth)
            fn += np.count_nonzero(~pred & truth)
        score[n] = 2 * tp / (2 * tp + fp + fn)
    assert score[50] < 0.8 and score[3] > 0.98, score


def _local_pass_reference(xyz, h, plane, thr, cell_m, min_cell_points, max_offset_m,
                          quantile=0.1):
    """The local pass spelt out cell by cell (float64 throughout)."""
    n = plane[:3]
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    cu = np.floor(xyz @ u / cell_m).astype(int)
    cv = np.floor(xyz @ v / cell_m).astype(int)
    offset = np.zeros(len(xyz))
    used = 0
    for key in set(zip(cu.tolist(), cv.tolist(), strict=True)):
        in_cell = (cu == key[0]) & (cv == key[1])
        cand = np.sort(h[in_cell & (np.abs(h) < max_offset_m)])
        if len(cand) >= min_cell_points:
            offset[in_cell] = cand[int(quantile * (len(cand) - 1))]
            used += 1
    return np.abs(h - offset) < thr, used


def test_local_pass_matches_cell_by_cell():
    from orchardmap.ground import _local_pass

    xyz, _ = synth_frame(2, wave_m=0.35, n_az=600)
    res = segment_ground(xyz, expected_normal=UP_LIDAR, seed=0)
    for cell_m in (0.7, 2.0):
        got = _local_pass(xyz, res.height_m, res.plane, 0.2, cell_m, 10, 0.6)
        want = _local_pass_reference(xyz, res.height_m, res.plane, 0.2, cell_m, 10, 0.6)
        assert got[1] == want[1] > 10
        # cell edges may fall differently for a point within rounding of an edge
        assert np.count_nonzero(got[0] != want[0]) <= 2
    # no point near the plane: nothing to follow, the plane stays
    far = _local_pass(xyz, res.height_m + 5.0, res.plane, 0.2, 2.0, 10, 0.6)
    assert far[1] == 0 and not far[0].any()
