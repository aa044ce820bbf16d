"""The build pipeline: configuration, self-check helpers, bad input on the real recordings,
and the whole build on the simulator's small drive against its truth."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from orchardmap.build import (
    BottomKSampler,
    TileSampler,
    map_path_for,
    run_build,
    two_pass_agreement,
)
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


def test_tile_sampler_keeps_whole_tiles_by_their_hash():
    g = np.random.default_rng(5)
    chunks = [
        g.normal([x0, 0.0, 2.0], [1.5, 4.0, 1.0], (3000, 3)) for x0 in np.arange(0, 60, 0.5)
    ]
    chunks.append(g.uniform(-500, 500, (50, 3)))  # spread wide: hashed point by point
    s = TileSampler(20_000, tile_m=1.0)
    for c in chunks:
        s.add(c)
    got = s.points()
    allp = np.concatenate(chunks)
    h = s._hash(allp[:, :2])
    want = allp[h < s.threshold].astype(np.float32)
    assert 10_000 <= len(got) <= 40_000 and s.threshold < 1
    # the same points as hashing every point, in arrival order
    np.testing.assert_array_equal(got, want)


def test_two_pass_agreement_sees_a_shift():
    rng = np.random.default_rng(0)
    n = 60_000
    surf = np.column_stack([rng.uniform(0, 3, n), rng.uniform(0, 1, n), np.zeros(n)])
    a, b = surf[: n // 2], surf[n // 2 :]
    same = two_pass_agreement(a, b)
    assert same["median_nn_m"] == pytest.approx(same["same_direction_median_nn_m"], rel=0.1)
    shifted = two_pass_agreement(a, b + [0.0, 0.0, 0.05])
    assert shifted["median_nn_m"] > 0.045
    assert shifted["mean_offset_row_m"][2] == pytest.approx(0.05, abs=0.005)


# --------------------------------------------------------------------------- bad input, real data


def test_two_pass_agreement_neighbours_match_scipy(monkeypatch):
    import pykdtree.kdtree
    from scipy.spatial import cKDTree

    class ScipyTree:  # scipy's cKDTree behind pykdtree's interface
        def __init__(self, data):
            self.tree = cKDTree(data)

        def query(self, q, k=1, distance_upper_bound=np.inf):
            return self.tree.query(q, k=k, distance_upper_bound=distance_upper_bound)

    g = np.random.default_rng(3)
    a = g.normal([0, 0, 2], 0.4, (30_000, 3)).astype(np.float32)
    b = (g.normal([0, 0, 2], 0.4, (30_000, 3)) + [0.01, 0, 0]).astype(np.float32)
    got = two_pass_agreement(a, b)
    monkeypatch.setattr(pykdtree.kdtree, "KDTree", ScipyTree)
    assert got == two_pass_agreement(a, b)
    assert got["median_nn_m"] is not None
    # the neighbours themselves, not only the rounded statistics
    monkeypatch.undo()
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    for k in (1, 2):
        d, i = pykdtree.kdtree.KDTree(b64).query(a64[:5000], k=k, distance_upper_bound=0.05)
        d_ref, i_ref = cKDTree(b64).query(a64[:5000], k=k, distance_upper_bound=0.05)
        np.testing.assert_array_equal(np.isinf(d), np.isinf(d_ref))
        np.testing.assert_allclose(d[np.isfinite(d)], d_ref[np.isfinite(d_ref)], rtol=1e-12)
        np.testing.assert_array_equal(i[np.isfinite(d)], i_ref[np.isfinite(d_ref)])


def test_lidar_and_gnss_not_overlapping_names_both_ranges(real_data):
    with pytest.raises(TimeRangeError, match=r"LiDAR from 2023-08-03.*GNSS.*2020-03-18"):
        run_build(real_data / HELIOS, nmea_path=real_data / "nmea-gpsd/nmea-rtk.log")


@pytest.mark.parametrize(
    "log,seen",
    [("hemi.log", "GPS: 21"), ("skytraq-PX1172RH_DS.log", "RTK float: 9"), ("rst39.log", "DGPS")],
)
def test_no_rtk_fix_is_a_clear_error(real_data, log, seen):
    with pytest.raises(NoFixError, match=seen):
        run_build(real_data / HELIOS, nmea_path=real_data / "nmea-gpsd" / log)


def test_cli_errors_are_one_line(real_data, tmp_path):
    from orchardmap.cli.app import app

    r = CliRunner().invoke(
        app,
        [
            "build",
            str(real_data / HELIOS),
            "--nmea",
            str(real_data / "nmea-gpsd/hemi.log"),
            "-o",
            str(tmp_path / "m.parquet"),
        ],
    )
    assert r.exit_code == 1
    assert "error: no GNSS epoch with an accepted fix" in r.output
    assert "Traceback" not in r.output
    r = CliRunner().invoke(app, ["build", str(tmp_path / "nope.pcap")])
    assert r.exit_code == 1 and "error:" in r.output


# --------------------------------------------------------------------------- the whole build


@dataclass
class Built:
    summary: dict
    maps: dict


@pytest.fixture(scope="module")
def built(sim_small, tmp_path_factory):
    """One build of the small drive through the command line: two voxel sizes, LAZ, truth."""
    from orchardmap.cli.app import app
    from orchardmap.voxels import VoxelMap

    out = tmp_path_factory.mktemp("build")
    r = CliRunner().invoke(
        app,
        [
            "build",
            str(sim_small / "scan.pcap"),
            "--voxel",
            "0.1",
            "--voxel",
            "0.25",
            "--min-points",
            "1",
            "-o",
            str(out / "map.parquet"),
            "--points",
            str(out / "cloud.laz"),
            "--truth",
            str(sim_small),
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    maps = {v: VoxelMap.load(out / f"map_{v:.2f}.parquet") for v in (0.1, 0.25)}
    return Built(summary, maps), out, sim_small


def test_summary_accounts_for_every_frame_and_point(built):
    res, _, _ = built
    s = res.summary
    fr, pt = s["frames"], s["points"]
    assert fr["used"] > 50
    assert fr["used"] + sum(fr["skipped"].values()) == fr["decoded"]
    assert fr["skipped"]["turn"] > 0  # the headland turn between the two alleys
    assert pt["in"] == pt["kept"] + sum(pt["dropped"].values())
    assert pt["kept"] == pt["ground"] + pt["canopy"]
    assert s["passes"]["passes"] == 2 and s["passes"]["direction"] == [1, -1]
    assert s["clock"]["time_source"] == "lidar"
    json.dumps(s)  # plain JSON


def test_accuracy_against_truth_small(built):
    t = built[0].summary["truth"]
    assert t["ground"]["f1"] >= 0.97
    # two 8 m alleys only: the autosteer wobble is not averaged out (paper preset: see note)
    assert abs(t["row_angle_error_deg"]) < 0.2
    # against the drive's field sheet too, with the sheet's own scatter beside it: 3 rows of
    # 4 trees fix their mean bearing only to a few tenths of a degree
    fs = t["row_angle_field_sheet"]
    assert fs["rows"] == 3 and fs["sem_deg"] == pytest.approx(fs["sd_deg"] / 3 ** 0.5)
    assert 0.05 < fs["sem_deg"] < 1.5
    assert fs["abs_error_deg"] == pytest.approx(
        abs(((built[0].summary["row_angle_deg"] - fs["from_trees_deg"]) + 90) % 180 - 90),
        abs=1e-9)
    assert t["tree_position"]["trees_measured"] >= 8
    assert t["tree_position"]["median_m"] < 0.06
    tp = built[0].summary["self_checks"]["two_pass"]
    assert tp["median_nn_m"] < 0.05
    assert max(abs(v) for v in tp["mean_offset_row_m"]) < 0.02


def test_ground_in_the_map_against_truth_small(built):
    """The terrain grid of the ground returns, filled under the crowns, against the simulator's
    ground (the grass top the returns come from): issue targets 3 cm in the alleys, 6 cm under
    the crowns."""
    from orchardmap.truth import ground_accuracy

    res, _, sim = built
    t = res.summary["terrain"]
    assert t["points"] > 0.9 * res.summary["points"]["ground"] * 0.5
    for v in (0.1, 0.25):
        m = res.maps[v]
        assert m.terrain is not None and m.terrain.points == t["points"]
        acc = ground_accuracy(m, sim)
        assert acc["alleys"]["covered"] == 1.0 and acc["under_crowns"]["covered"] == 1.0
        assert acc["alleys"]["rmse_m"] <= 0.03
        assert acc["under_crowns"]["rmse_m"] <= 0.06
        # the soil is the grass layer (4 cm) lower: the map measures the surface it sees
        soil = ground_accuracy(m, sim, surface="soil")
        assert soil["alleys"]["bias_m"] == pytest.approx(0.04, abs=0.015)


def test_maps_share_the_work_and_carry_the_contract_metadata(built):
    import pyarrow.parquet as pq

    from orchardmap.build import input_sha256
    from orchardmap.voxels import VoxelMap

    res, out, sim = built
    canopy = res.summary["points"]["canopy"]
    for v in (0.1, 0.25):
        path = out / f"map_{v:.2f}.parquet"
        tbl = pq.read_table(path)
        assert set(tbl.column_names) >= {
            "i",
            "j",
            "k",
            "count",
            "mean_intensity",
            "frames",
            "passes",
            "z_min_m",
            "z_max_m",
        }
        meta = json.loads(tbl.schema.metadata[b"orchardmap"])
        assert meta["voxel_m"] == v
        assert set(meta["origin"]) == {"lat", "lon", "h"}
        assert meta["row_angle_deg"] == pytest.approx(res.summary["row_angle_deg"])
        assert meta["input_sha256"] == input_sha256(sim / "scan.pcap")
        assert meta["config"]["range_filter"]["max_m"] == 20.0
        assert "row" in meta["frames"] and "build_summary" in meta
        # min_points 1: every canopy point is in exactly one voxel of each map
        assert int(tbl["count"].to_numpy().sum()) == canopy
        # ray-only rows hold null point statistics (format 3): the paper's map is the
        # occupied rows, which hold none
        occ = tbl.filter(tbl["occupied"])
        assert occ["passes"].null_count == 0 and occ["passes"].to_numpy().max() == 2
        m = VoxelMap.load(path)
        # with rays the file also holds the free-space voxels rays entered
        assert len(m) == int(tbl["occupied"].to_numpy().sum())
        assert tbl.num_rows == len(m.ray_voxels()["i"])
    assert (
        pq.read_table(out / "map_0.10.parquet").num_rows
        > pq.read_table(out / "map_0.25.parquet").num_rows
    )
    # each size's own voxel work is timed apart from the shared work, for the voxel-size study
    t = res.summary["time"]
    assert set(t["voxels_by_size_s"]) == {"0.10", "0.25"}
    own = sum(t["voxels_by_size_s"].values())
    # a size's own work: its points and its ray walk
    assert 0 < own <= t["stages_s"]["voxels"] + t["stages_s"].get("rays", 0.0) + 1e-3


def test_points_file_is_utm_and_matches_the_map(built):
    import laspy
    from pyproj import Transformer

    from orchardmap.geo.frames import geodetic2row

    res, out, _ = built
    las = laspy.read(out / "cloud.laz")
    s = res.summary
    assert las.header.version.minor == 4 and las.header.point_format.id == 6
    assert las.header.parse_crs().to_epsg() == 32650
    assert len(las.points) == s["points"]["kept"]
    cls = np.asarray(las.classification)
    assert set(np.unique(cls)) == {2, 5}
    assert int((cls == 5).sum()) == s["points"]["canopy"]
    assert {"pass_id", "frame", "ring", "range_m"} <= set(las.point_format.extra_dimension_names)
    vlr = [v for v in las.header.vlrs if v.user_id == "orchardmap"][0]
    meta = json.loads(vlr.record_data)
    assert meta["row_angle_deg"] == pytest.approx(s["row_angle_deg"])
    assert meta["config"]["mount"]["roll_deg"] == -45.0
    # back to the row frame independently (pyproj inverse UTM, pymap3d ENU): the canopy points
    # fall in the 0.25 m map's voxels with its counts
    can = np.flatnonzero(cls == 5)[::7]  # a subsample keeps the test quick
    lon, lat = Transformer.from_crs(32650, 4326, always_xy=True).transform(
        np.asarray(las.x)[can], np.asarray(las.y)[can]
    )
    o = s["origin"]
    x, y, z = geodetic2row(
        lat, lon, np.asarray(las.z)[can], o["lat"], o["lon"], o["h"], s["row_angle_deg"]
    )
    m = res.maps[0.25]
    cnt = m.count_at(x, y, z)
    assert np.mean(cnt > 0) > 0.995  # the mm LAS grid moves a few points over a voxel face


def test_fix_gap_frames_are_skipped_and_counted(sim_small, tmp_path):
    from orchardmap.io.nmea_write import checksum
    from orchardmap.io.scan import open_scan

    lines = [
        d.payload.decode().strip()
        for k, d in open_scan(sim_small / "scan.pcap").iter_classified()
        if k == "nmea"
    ]
    gga = [i for i, ln in enumerate(lines) if ln[3:6] == "GGA"]
    lost = set(gga[60:90])  # 3 s of the first pass without RTK
    out = []
    for i, ln in enumerate(lines):
        if i in lost:
            f = ln[1 : ln.index("*")].split(",")
            f[6] = "1"
            body = ",".join(f)
            ln = f"${body}*{checksum(body)}"
        out.append(ln)
    log = tmp_path / "gnss.nmea"
    log.write_text("\n".join(out) + "\n")
    res = run_build(sim_small / "scan.pcap", nmea_path=log, max_frames=120)
    s = res.summary
    assert s["frames"]["skipped"]["fix_gap"] >= 25
    assert s["gnss"]["fix_gaps"] == 1
    assert s["points"]["dropped"]["fix_gap"] > 0


def test_lidar_clock_off_is_detected(sim_small):
    cfg = load_config(
        overrides={"decode": {"lidar_time_offset_s": 2.0}, "row_angle": {"row_angle_deg": 12.75}}
    )
    res = run_build(sim_small / "scan.pcap", config=cfg, max_frames=40)
    c = res.summary["clock"]
    assert c["lidar_minus_gnss_s"] == pytest.approx(2.0, abs=0.05)
    assert "host" in c["problem"]


def test_host_time_option_puts_host_times_on_the_gnss_clock(sim_small):
    cfg = load_config(
        overrides={"decode": {"time_source": "host"}, "row_angle": {"row_angle_deg": 12.75}}
    )
    res = run_build(sim_small / "scan.pcap", config=cfg, max_frames=60)
    c = res.summary["clock"]
    assert c["time_source"] == "host"
    # the simulated host stamps NMEA a few ms after its epoch: the correction is that small
    assert c["host_time_corrected_by_s"] == pytest.approx(c["gnss_minus_host_s"])
    assert abs(c["host_time_corrected_by_s"]) < 0.1
    assert res.summary["frames"]["used"] > 0


def test_build_without_a_points_file_gives_the_same_maps(built):
    # without --points the decoder hands the build columns instead of packed point records
    b, _out, sim = built
    cfg = load_config(None, {"voxels": {"voxel_m": [0.1, 0.25], "min_points": 1}})
    res = run_build(sim / "scan.pcap", config=cfg, truth_dir=sim)
    assert res.summary["frames"] == b.summary["frames"]
    assert res.summary["points"] == b.summary["points"]
    for v in (0.1, 0.25):
        a, m = res.maps[v], b.maps[v]
        for col in ("i", "j", "k", "count", "mean_intensity", "frames", "passes", "z_min_m"):
            np.testing.assert_array_equal(getattr(a, col), getattr(m, col), err_msg=col)


@pytest.mark.parametrize("window_m", [(0.2, 20.0), (19.8, 20.0)])
def test_range_filter_in_the_decoder_changes_nothing(sim_small, monkeypatch, window_m):
    """The decoder's keep_range_m (with its per-frame out-of-range times) gives the build
    exactly what filtering every point itself gives: maps, counts, skip reasons, time span.
    The narrow window leaves whole frames with nothing in range."""
    import pandas as pd

    from orchardmap.io.scan import Scan

    cfg = load_config(
        None, {"range_filter": {"min_m": window_m[0], "max_m": window_m[1]}, "voxels": {
            "min_points": 1, "rays": False}}
    )
    scan = sim_small / "scan.pcap"
    cropped = run_build(scan, config=cfg)
    decoded = Scan.iter_frames
    monkeypatch.setattr(
        Scan, "iter_frames", lambda self, *, stats=None, columns=None, keep_range_m=None:
        decoded(self, stats=stats, columns=columns),
    )
    plain = run_build(scan, config=cfg)
    a, b = cropped.summary, plain.summary
    assert a["decoder_stats"]["out_of_range"] > 0 == b["decoder_stats"]["out_of_range"]
    for key in ("frames", "points", "row_angle_deg", "lidar_time_range_s", "passes", "ground",
                "self_checks", "attitude"):
        sa, sb = a[key], b[key]
        if key == "ground":
            sa = {k: v for k, v in sa.items() if k != "ms_per_frame"}
            sb = {k: v for k, v in sb.items() if k != "ms_per_frame"}
        assert sa == sb, key
    if window_m[0] > 1:
        assert a["frames"]["skipped"]["empty"] > 0
    for v in cropped.maps:
        pd.testing.assert_frame_equal(cropped.maps[v].to_pandas(), plain.maps[v].to_pandas())


def test_antenna_path_kept_and_the_grass_height_under_it(built):
    """The build keeps the RTK antenna's path (row frame, one fix per 0.5 s) in the map; the
    terrain grid under it less the wheels' level (antenna − the simulated vehicle's 2 m) is
    the simulator's 4 cm grass, which ``prescribe`` takes off the grid."""
    from orchardmap.prescribe import ground_model

    res, _, _ = built
    path = res.summary["path"]
    n = len(path["x_m"])
    assert n == len(path["y_m"]) == len(path["z_m"]) > 20
    for v in (0.1, 0.25):
        assert res.maps[v].build_summary["path"] == path  # in the map file, round trip
    _, desc, rec = ground_model(res.maps[0.1], antenna_height_m=2.0)
    assert rec["samples"] == n and rec["warning"] is None
    assert rec["offset_m"] == pytest.approx(0.04, abs=0.015)
    assert desc.startswith("the map's terrain grid lowered by ")


def test_tile_sampler_holds_at_most_its_slack_over_k():
    """After every add the sampler holds at most TILE_SAMPLER_SLACK × k points (the pages of
    its buffers then stop growing early in a drive; at 2 k they filled for minutes)."""
    from orchardmap.build import TILE_SAMPLER_SLACK

    g = np.random.default_rng(6)
    k = 5_000
    s = TileSampler(k, tile_m=0.5)
    most = 0
    for x0 in np.arange(0, 200, 0.5):
        s.add(g.normal([x0, 0.0, 2.0], [1.0, 3.0, 1.0], (2000, 3)))
        most = max(most, len(s._h))
    assert s.threshold < 0.2
    assert TILE_SAMPLER_SLACK == 1.25 and k < most <= 1.25 * k
    # what its buffers touched: at 2 k they grew to twice this
    assert s._h._buf.shape[0] <= 8192


def test_tile_sampler_slack_does_not_change_the_sample(monkeypatch):
    """When the sampler thins changes nothing it keeps: every thinning keeps all points of the
    tiles hashing below its threshold, and the last one sets the threshold for k."""
    import orchardmap.build as b

    def sample(slack):
        monkeypatch.setattr(b, "TILE_SAMPLER_SLACK", slack)
        g = np.random.default_rng(6)
        s = TileSampler(5_000, tile_m=0.5)
        for x0 in np.arange(0, 120, 0.5):
            s.add(g.normal([x0, 0.0, 2.0], [1.0, 3.0, 1.0], (2000, 3)))
        return s.sample()

    (p1, h1, t1), (p2, h2, t2) = sample(1.25), sample(2.0)
    assert t1 == t2 < 0.3
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(h1, h2)


def test_the_gnss_track_is_not_held_through_the_frames(sim_small, monkeypatch):
    # the trajectory is what the frames need; the track read from the recording (its size in
    # proportion to the drive's length) is let go before the first frame
    import weakref

    from orchardmap.build import accumulate_drive
    from orchardmap.io.scan import Scan

    read = Scan.read_track
    refs = []

    def read_track(self, **kw):
        track = read(self, **kw)
        refs.append(weakref.ref(track))
        return track

    monkeypatch.setattr(Scan, "read_track", read_track)
    alive = []
    accumulate_drive(sim_small / "scan.pcap", max_frames=20,
                     progress=lambda n, _b: alive.append(refs[0]() is not None))
    assert refs and alive and not any(alive)


def test_background_worker_holds_at_most_two_waiting_calls():
    # every call waiting holds a frame: the queue's bound is what the frames cost at most
    import threading

    from orchardmap.build import _Worker

    gate = threading.Event()
    w = _Worker("test-worker")
    taken = []

    def fill():
        for i in range(6):
            w.submit(gate.wait)
            taken.append(i)

    t = threading.Thread(target=fill, daemon=True)
    t.start()
    t.join(0.5)
    held = len(taken)
    gate.set()
    t.join(5)
    w.join()
    assert 2 <= held <= 3, held  # one running, two waiting (the first may not be taken yet)
    assert len(taken) == 6
