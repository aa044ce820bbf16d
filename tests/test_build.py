"""The build pipeline: configuration, self-check helpers, bad input on the real recordings,
and the whole build on the simulator's small drive against its truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from orchardmap.build import BottomKSampler, map_path_for, run_build, two_pass_agreement
from orchardmap.config import BuildConfig, load_config
from orchardmap.errors import ConfigError, NoFixError, TimeRangeError

HELIOS = "robosense-helios16p-nebula/helios_from_nebula_bag.DERIVED.pcap"


# --------------------------------------------------------------------------- config


def test_config_precedence_defaults_file_flags(tmp_path):
    d = BuildConfig()
    assert d.range_filter.min_m == 0.2 and d.range_filter.max_m == 20.0
    assert d.mount.roll_deg == -45.0 and d.mount.lever_arm_m == (0.0, 0.8, -0.5)
    assert d.georef.fix_qualities == [4]
    assert d.voxels.voxel_m == [0.25] and d.voxels.min_points == 5
    toml = tmp_path / "b.toml"
    toml.write_text("[range_filter]\nmax_m = 15.0\n[voxels]\nmin_points = 3\nvoxel_m = [0.1]\n")
    c = load_config(toml, {"voxels": {"min_points": 7, "voxel_m": None}})
    assert c.range_filter.max_m == 15.0  # file over default
    assert c.voxels.min_points == 7  # flag over file
    assert c.voxels.voxel_m == [0.1]  # None flag leaves the file's value
    yml = tmp_path / "b.yaml"
    yml.write_text("mount:\n  lever_arm_m: [0.1, 0.7, -0.4]\n  heading_offset_deg: 90\n")
    c = load_config(yml)
    assert c.mount.lever_arm_m == (0.1, 0.7, -0.4) and c.mount.heading_offset_deg == 90
    # round trip through the JSON stored in every map
    assert BuildConfig.model_validate(c.to_json_dict()) == c


@pytest.mark.parametrize(
    "text,match",
    [
        ("[range_filter]\nmax_m = 0.1\n", "max_m"),
        ("[voxels]\nvoxel_m = [-1]\n", "voxel"),
        ("[nonsense]\na = 1\n", "nonsense"),
        ("[range_filter\n", "b.toml"),
    ],
)
def test_bad_config_is_a_config_error(tmp_path, text, match):
    p = tmp_path / "b.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_map_path_for_several_sizes():
    assert map_path_for("out/map.parquet", 0.25, False) == Path("out/map.parquet")
    assert map_path_for("out/map.parquet", 0.1, True) == Path("out/map_0.10.parquet")


# --------------------------------------------------------------------------- self-check helpers


def test_bottom_k_sampler_is_uniform_and_bounded():
    s = BottomKSampler(1000, seed=3)
    for i in range(100):
        s.add(np.full((500, 3), float(i)))
    pts = s.points()
    assert pts.shape == (1000, 3) and s.seen == 50_000
    # uniform over the stream: the mean chunk index is near 49.5
    assert abs(pts[:, 0].mean() - 49.5) < 3


def test_two_pass_agreement_sees_a_shift():
    rng = np.random.default_rng(0)
    surf = np.column_stack([rng.uniform(0, 10, 400_000), rng.uniform(0, 3, 400_000),
                            np.zeros(400_000)])
    rng.shuffle(surf)
    a, b = surf[:200_000], surf[200_000:]
    same = two_pass_agreement(a, b)
    assert same["median_nn_m"] == pytest.approx(same["same_direction_median_nn_m"], rel=0.1)
    shifted = two_pass_agreement(a, b + [0.0, 0.0, 0.05])
    assert shifted["median_nn_m"] > 0.045
    assert shifted["mean_offset_row_m"][2] == pytest.approx(0.05, abs=0.005)


# --------------------------------------------------------------------------- bad input, real data


def test_lidar_and_gnss_not_overlapping_names_both_ranges(real_data):
    with pytest.raises(TimeRangeError, match=r"LiDAR from 2023-08-03.*GNSS.*2020-03-18"):
        run_build(real_data / HELIOS, nmea_path=real_data / "nmea-gpsd/nmea-rtk.log")


@pytest.mark.parametrize("log,seen", [("hemi.log", "GPS: 21"),
                                      ("skytraq-PX1172RH_DS.log", "RTK float: 9"),
                                      ("rst39.log", "DGPS")])
def test_no_rtk_fix_is_a_clear_error(real_data, log, seen):
    with pytest.raises(NoFixError, match=seen):
        run_build(real_data / HELIOS, nmea_path=real_data / "nmea-gpsd" / log)


def test_cli_errors_are_one_line(real_data, tmp_path):
    from orchardmap.cli.app import app

    r = CliRunner().invoke(app, ["build", str(real_data / HELIOS), "--nmea",
                                 str(real_data / "nmea-gpsd/hemi.log"), "-o",
                                 str(tmp_path / "m.parquet")])
    assert r.exit_code == 1
    assert "error: no GNSS epoch with an accepted fix" in r.output
    assert "Traceback" not in r.output
    r = CliRunner().invoke(app, ["build", str(tmp_path / "nope.pcap")])
    assert r.exit_code == 1 and "error:" in r.output
