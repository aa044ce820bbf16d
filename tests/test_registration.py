"""Registration of a drive to a reference map (orchardmap.registration, build --register-to):
a known translation injected into the poses is found again, the correction moves the poses by
exactly the translation of their time, and the registered build lands on the reference's grid."""

from __future__ import annotations

import numpy as np
import pytest

from orchardmap.errors import InputError
from orchardmap.registration import PoseOffsets

INJECTED_M = np.array([0.03, -0.02, 0.04])  # row frame: across, along, up


def test_pose_offsets_move_the_trajectory_by_their_translation():
    from orchardmap.geo.frames import row2enu
    from orchardmap.geo.trajectory import Trajectory

    t = np.arange(0.0, 10.0, 0.1)
    enu = np.column_stack([t, 2 * t, np.zeros_like(t)])
    traj = Trajectory(origin=(0.0, 0.0, 0.0), time_s=t, enu_m=enu, speed_m_s=np.ones_like(t),
                      heading_time_s=t, heading_deg=np.zeros_like(t),
                      pitch_time_s=np.empty(0), pitch_deg=np.empty(0),
                      roll_time_s=np.empty(0), roll_deg=np.empty(0))
    off = PoseOffsets(np.array([2.0, 6.0]), np.array([[0.0, 0.0, 0.1], [0.04, 0.0, -0.1]]), 30.0)
    moved = off.apply(traj)
    # linear between the centres, constant beyond them
    row = off.row_at(np.array([0.0, 2.0, 4.0, 6.0, 9.0]))
    assert np.allclose(row[:, 2], [0.1, 0.1, 0.0, -0.1, -0.1])
    assert np.allclose(row[:, 0], [0.0, 0.0, 0.02, 0.04, 0.04])
    e, n, u = row2enu(0.02, 0.0, 0.0, 30.0)
    pos, ok = moved.position(np.array([4.0]))
    assert ok.all()
    assert np.allclose(pos[0] - [4.0, 8.0, 0.0], [e, n, u], atol=1e-12)
    assert np.array_equal(traj.enu_m, enu)  # the original is left as it was


FRAMES = 60  # 6 s of the small drive


@pytest.fixture(scope="module")
def reference(sim_small):
    """The first 6 s of the small drive at 0.1 m (rays, terrain), as the reference."""
    from orchardmap.build import run_build
    from orchardmap.config import BuildConfig

    cfg = BuildConfig()
    cfg.voxels.voxel_m = [0.1]
    return run_build(sim_small / "scan.pcap", config=cfg, max_frames=FRAMES).maps[0.1]


def _sample(sim_small, reference, offsets, max_frames=FRAMES):
    from orchardmap.build import accumulate_drive, make_trajectory
    from orchardmap.io.scan import open_scan
    from orchardmap.registration import PointSample, ray_origins_row, reference_grid_config

    cfg = reference_grid_config(None, reference)
    cfg.voxels.rays = False
    cfg.terrain.enabled = False
    track = open_scan(sim_small / "scan.pcap").read_track()
    s = PointSample(4)
    accumulate_drive(sim_small / "scan.pcap", config=cfg, point_sink=s, gnss_track=track,
                     pose_offsets=offsets, max_frames=max_frames, two_pass_sample=1000)
    xyz, t, g = s.arrays()
    traj = make_trajectory(track, cfg)
    if offsets is not None:
        traj = offsets.apply(traj)
    return xyz, t, g, ray_origins_row(traj, cfg, t)


def test_an_injected_translation_is_found(sim_small, reference):
    from orchardmap.registration import estimate_offsets

    injected = PoseOffsets(np.array([0.0]), INJECTED_M[None, :], reference.row_angle_deg)
    xyz, t, g, o = _sample(sim_small, reference, injected)
    off, summary = estimate_offsets(xyz, t, g, reference, origin_row=o, window_s=3.0)
    assert summary["windows"] == 2 and summary["windows_estimated"] == 2
    found = off.offset_row_m
    # every window undoes the injected translation, to millimetres
    assert np.all(np.abs(found + INJECTED_M) < [0.008, 0.008, 0.004]), found
    # the vertical alone, from the terrain grid
    off_z, sz = estimate_offsets(xyz, t, g, reference, origin_row=o, window_s=3.0, axes="z")
    assert sz["axes"] == "z"
    assert np.all(off_z.offset_row_m[:, :2] == 0.0)
    assert np.all(np.abs(off_z.offset_row_m[:, 2] + INJECTED_M[2]) < 0.004)


def test_registered_build_lands_on_the_reference_grid(sim_small, reference, tmp_path):
    from orchardmap.build import run_build

    ref_path = reference.save(tmp_path / "ref.parquet")
    res = run_build(sim_small / "scan.pcap", register_to=ref_path, max_frames=30,
                    register_window_s=3.0)
    m = res.maps[0.25]
    assert m.origin == reference.origin and m.row_angle_deg == reference.row_angle_deg
    reg = res.summary["registration"]
    assert reg["reference"] == str(ref_path) and reg["axes"] == "xyz"
    assert reg["windows_estimated"] >= 1
    # the drive registered to its own map: the translations are (nearly) none
    assert max(reg["max_abs_cm"]) < 0.6
    with pytest.raises(InputError, match="reference map not found"):
        run_build(sim_small / "scan.pcap", register_to=tmp_path / "none.parquet", max_frames=2)
