"""Farm builds: blocks from several drives, one grid per block, merge identity, bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from orchardmap.cli.app import app
from orchardmap.errors import InputError

COLS = ("i", "j", "k", "count", "mean_intensity", "frames", "passes", "z_min_m", "z_max_m",
        "hits", "pulses", "path_m", "path_hit_m")


def _truth(farm_dir):
    return json.loads((farm_dir / "farm.json").read_text())


def _same_map(a, b) -> None:
    """Column for column, occupied and ray-only voxels, and the terrain sums."""
    assert a.voxel_m == b.voxel_m and a.origin == b.origin and a.row_angle_deg == b.row_angle_deg
    for c in COLS:
        assert np.array_equal(getattr(a, c), getattr(b, c), equal_nan=True), c
    for c in a.free:
        assert np.array_equal(a.free[c], b.free[c], equal_nan=True), c
    ta, tb = a.terrain, b.terrain
    assert ta is not None and tb is not None
    assert ta.to_bytes() == tb.to_bytes()


def test_farm_small_simulation(farm_small):
    t = _truth(farm_small)
    assert [b["name"] for b in t["blocks"]] == ["A", "B"]
    d1, d2 = t["drives"]
    assert (d1["date"], d2["date"]) == ("2022-09-15", "2022-09-16")
    # each drive: a block, a transit, the other block; the middle alley in both
    assert [p["kind"] for p in d1["pieces"]] == ["block", "transit", "block"]
    assert d1["visits"][0]["alleys"] == [-1, 0] and d2["visits"][1]["alleys"] == [0, 1]
    for d in (d1, d2):
        pcap = farm_small / d["name"] / "scan.pcap"
        labels = np.load(farm_small / d["name"] / "labels.npy", mmap_mode="r")
        assert labels.shape == (d["msop_packets"], 384)
        assert pcap.stat().st_size > 1e6
    # a block's truth folder rebuilds its orchard from the seed (the single-drive layout)
    from orchardmap.simulate.truth import sim_truth

    st = sim_truth(farm_small / "blocks" / "A")
    assert st is not None


def test_blocks_found_with_their_grids(farm_small, farm_small_built):
    import pyogrio
    import shapely

    from orchardmap.export.gis import read_gpkg_layer
    from orchardmap.voxels import VoxelMap

    truth = _truth(farm_small)
    s = json.loads((farm_small_built / "farm.json").read_text())
    assert s["failed"] == [] and s["warnings"] == []
    assert len(s["blocks"]) == 2
    geoms, cols = read_gpkg_layer(farm_small_built / "blocks.gpkg", "blocks")
    assert [str(x) for x in pyogrio.list_layers(str(farm_small_built / "blocks.gpkg"))[:, 0]] \
        == ["blocks"]
    for tb in truth["blocks"]:
        trees = [t for t in json.loads((farm_small / tb["truth"] / "truth.json").read_text())
                 ["trees"] if t["present"]]
        pts = shapely.points([t["lon"] for t in trees], [t["lat"] for t in trees])
        hit = [k for k, g in enumerate(geoms) if shapely.contains(g, pts).all()]
        assert len(hit) == 1, tb["name"]  # one found block holds every tree of the true block
        k = hit[0]
        name = str(cols["name"][k])
        err = abs((cols["bearing_deg"][k] - tb["row_angle_deg"] + 90) % 180 - 90)
        assert err < 0.5, (name, err)  # 2 short passes a drive: the full farm's figure is 0.1
        assert str(cols["drives"][k]) == "drive1,drive2"
        assert str(cols["dates"][k]) == "2022-09-15,2022-09-16"
        assert str(cols["voxel_m"][k]) == "0.25"
        m = VoxelMap.load(farm_small_built / name / "map_0.25.parquet")
        assert m.row_angle_deg == pytest.approx(float(cols["bearing_deg"][k]), abs=1e-12)
        assert m.origin == {"lat": cols["origin_lat"][k], "lon": cols["origin_lon"][k],
                            "h": cols["origin_h"][k]}
        assert [d["name"] for d in m.extra["drives"]] == ["drive1", "drive2"]
        assert [d["date"] for d in m.extra["drives"]] == ["2022-09-15", "2022-09-16"]
        # the map's canopy lies inside its block
        c = m.centres()[m.z_min_m > 1.0]
        from orchardmap.geo.frames import row2geodetic

        lat, lon, _ = row2geodetic(c[:, 0], c[:, 1], c[:, 2], m.origin["lat"], m.origin["lon"],
                                   m.origin["h"], m.row_angle_deg)
        inside = shapely.contains(shapely.buffer(geoms[k], 2e-5), shapely.points(lon, lat))
        assert inside.mean() > 0.99


@pytest.fixture(scope="module")
def separate(farm_small, farm_small_built, tmp_path_factory):
    """Each drive built alone on the together-build's blocks: drive1 in this process (tiled,
    beside a corrupt recording), drive2's two parts on a Dask LocalCluster of two worker
    processes (``--scheduler``)."""
    import distributed

    out = tmp_path_factory.mktemp("farm_separate")
    gpkg = farm_small_built / "blocks.gpkg"
    bad = out / "broken" / "scan.pcap"
    bad.parent.mkdir()
    bad.write_bytes(np.random.default_rng(3).bytes(50_000))
    r1 = CliRunner().invoke(app, ["build", str(farm_small / "drive1" / "scan.pcap"), str(bad),
                                  "--blocks", str(gpkg), "--tile-rows", "20000",
                                  "--workers", "1", "-o", str(out / "f1")])
    assert r1.exit_code == 0, r1.output
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        r2 = CliRunner().invoke(app, ["build", str(farm_small / "drive2"), "--blocks",
                                      str(gpkg), "--scheduler", cluster.scheduler_address,
                                      "-o", str(out / "f2")])
    assert r2.exit_code == 0, r2.output
    return out


def test_parts_ended_in_a_forced_order(farm_small_built):
    """The together-build's four parts ran on two workers and the first ended last (the
    maps it merged are checked against the drives built alone below)."""
    order = json.loads((farm_small_built.parent / "parts_order.json").read_text())
    assert sorted(order) == [0, 1, 2, 3] and order[-1] == 0 and order != sorted(order)


def test_together_equals_separate_and_merged(farm_small_built, separate, tmp_path):
    """Both drives built together (their parts on two worker processes, ending in a forced
    order) against each drive built alone (drive1 in this process, drive2 on a Dask cluster)
    and merged: the same part summaries and maps, column for column."""
    from orchardmap.tiles import is_tiled, load_any_map
    from orchardmap.voxels import VoxelMap

    s = json.loads((farm_small_built / "farm.json").read_text())
    assert len(s["parts"]) == 4 and s["failed"] == []
    s1 = json.loads((separate / "f1" / "farm.json").read_text())
    s2 = json.loads((separate / "f2" / "farm.json").read_text())
    assert len(s1["parts"]) == len(s2["parts"]) == 2 and s2["failed"] == []
    for key, part in [*s1["parts"].items(), *s2["parts"].items()]:
        assert part == s["parts"][key], key  # the same part, built by another executor
    for b in s["blocks"]:
        name = b["name"]
        together = VoxelMap.load(farm_small_built / name / "map_0.25.parquet")
        p1 = separate / "f1" / name / "map_0.25.parquet"
        p2 = separate / "f2" / name / "map_0.25.parquet"
        assert is_tiled(p1) and p2.is_file()
        out = tmp_path / f"{name}.parquet"
        r = CliRunner().invoke(app, ["merge", str(p2), str(p1), "-o", str(out)])
        assert r.exit_code == 0, r.output
        merged = load_any_map(out)  # tiled: an input was
        _same_map(together, merged)
        assert [d["name"] for d in merged.extra["drives"]] == ["drive1", "drive2"]
        # untiled merge of the same maps, in the other order
        out2 = tmp_path / f"{name}_flat.parquet"
        from orchardmap.farm.merge import merge_block_maps

        flat = merge_block_maps([VoxelMap.load(p2), load_any_map(p1)])
        flat.save(out2)
        _same_map(together, VoxelMap.load(out2))


def _drive_and_config(task: dict):
    return task["track"]["name"], task["config"]["voxels"]


def test_dask_parts_get_their_own_drive():
    """On a Dask cluster the parts' tracks and configuration go to the workers once per
    object, and each part gets its own drive's (every part once got the first part's)."""
    import distributed

    from orchardmap.parallel import run_tasks

    tracks = [{"name": "drive1"}, {"name": "drive2"}]
    config = {"voxels": 0.25}
    tasks = [{"index": k, "track": tracks[k % 2], "config": config} for k in range(4)]
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        got = dict(run_tasks(_drive_and_config, tasks, scheduler=client))
    assert got == {0: ("drive1", 0.25), 1: ("drive2", 0.25), 2: ("drive1", 0.25),
                   3: ("drive2", 0.25)}


def test_block_maps_merge_in_drive_order_whatever_their_order(separate):
    """Three maps of one block whose float sums depend on the order they are added in
    (path sums 1, 2**-53, 2**-53 in one voxel): merged in three orders, the same bits (the
    maps are put in drive date and name order first), where adding them as given does not."""
    from orchardmap.farm.merge import merge_block_maps
    from orchardmap.tiles import _columns_of, _like
    from orchardmap.voxels import VoxelMap, merge_maps

    base = VoxelMap.load(next((separate / "f2").glob("*/map_0.25.parquet")))
    main, free = _columns_of(base)
    v = int(np.flatnonzero(free["count"] == 0)[0])  # a voxel only rays reached
    key = tuple(int(free[c][v]) for c in "ijk")
    maps = []
    for k, (path_m, date) in enumerate([(1.0, "2022-09-15"), (2.0**-53, "2022-09-16"),
                                        (2.0**-53, "2022-09-17")]):
        f = dict(free, path_m=free["path_m"].copy())
        f["path_m"][v] = path_m
        maps.append(_like(base, main, f, extra=dict(
            base.extra, drives=[{"name": f"drive{k + 1}", "date": date}])))

    def path_at(m):
        f = m.free
        return f["path_m"][(f["i"] == key[0]) & (f["j"] == key[1]) & (f["k"] == key[2])][0]

    orders = [(0, 1, 2), (2, 1, 0), (1, 2, 0)]
    merged = [merge_block_maps([maps[k] for k in o]) for o in orders]
    as_given = {path_at(merge_maps([maps[k] for k in o])) for o in orders}
    assert as_given == {1.0, 1.0 + 2.0**-52}  # the inputs do depend on the order
    for m in merged:
        assert path_at(m) == 1.0  # 1 + 2**-53 + 2**-53, in date order
        for c in COLS:
            assert getattr(m, c).tobytes() == getattr(merged[0], c).tobytes(), c
        for c in m.free:
            assert m.free[c].tobytes() == merged[0].free[c].tobytes(), c
        assert [d["name"] for d in m.extra["drives"]] == ["drive1", "drive2", "drive3"]


def test_tiled_lookups_read_tiles_on_demand(separate):
    from orchardmap.tiles import TiledMap, load_any_map, read_dataset, tiles_info

    p = next((separate / "f1").glob("*/map_0.25.parquet"))
    whole = load_any_map(p)
    from orchardmap.voxels import VoxelMap

    _same_map(VoxelMap.load(p), whole)  # every command reads a tiled folder whole
    info = tiles_info(p)
    assert info["tile_m"] == 50.0 and len(info["rows"]) >= 2
    assert read_dataset(p).count_rows() == len(whole) + len(whole.free["i"])
    tm = TiledMap(p, cache_tiles=1)
    rng = np.random.default_rng(1)
    q = whole.centres()[rng.integers(0, len(whole), 400)] + rng.normal(0, 0.4, (400, 3))
    assert np.array_equal(tm.count_at(*q.T), whole.count_at(*q.T))
    assert np.array_equal(tm.pad_at(*q.T), whole.pad_at(*q.T), equal_nan=True)
    assert np.array_equal(tm.state_at(*q.T), whole.state_at(*q.T))
    assert tm.tiles_read >= 2
    one = TiledMap(p)
    c = whole.centres()[:1]
    one.count_at(*c.T)
    assert one.tiles_read == 1  # one point, one tile read


def test_newer_replaces_keeps_the_latest_drive(separate, tmp_path):
    from orchardmap.tiles import load_any_map
    from orchardmap.voxels import VoxelMap, merge_maps

    p1 = next((separate / "f1").glob("*/map_0.25.parquet"))
    p2 = separate / "f2" / p1.parent.name / "map_0.25.parquet"
    out = tmp_path / "new.parquet"
    r = CliRunner().invoke(app, ["merge", str(p1), str(p2), "--newer-replaces", "-o",
                                 str(out)])
    assert r.exit_code == 0, r.output
    m = load_any_map(out)
    only2 = merge_maps([VoxelMap.load(p2)])
    for c in COLS:
        assert np.array_equal(getattr(m, c), getattr(only2, c), equal_nan=True), c
    assert [d["name"] for d in m.extra["drives"]] == ["drive2"]


def test_merge_refuses_other_grids_naming_both(farm_small_built, tmp_path):
    from orchardmap.tiles import _like
    from orchardmap.voxels import VoxelMap

    p = next(farm_small_built.glob("*/map_0.25.parquet"))
    m = VoxelMap.load(p)
    cols = {c: getattr(m, c) for c in COLS}
    half = VoxelMap(voxel_m=0.5, origin=m.origin, row_angle_deg=m.row_angle_deg,
                    extra={"drives": [{"name": "drive9", "date": "2023-01-01"}]},
                    **{c: cols[c] for c in COLS[:9]})
    q = tmp_path / "half.parquet"
    half.save(q)
    r = CliRunner().invoke(app, ["merge", str(p), str(q), "-o", str(tmp_path / "x.parquet")])
    assert r.exit_code == 1
    assert str(p) in r.output and str(q) in r.output and "drive9" in r.output
    assert "0.25 m" in r.output and "0.5 m" in r.output
    moved = _like(m, {c: cols[c] for c in COLS}, m.free)
    moved.row_angle_deg = m.row_angle_deg + 1.0
    q2 = tmp_path / "turned.parquet"
    moved.save(q2)
    r = CliRunner().invoke(app, ["merge", str(p), str(q2), "-o", str(tmp_path / "y.parquet")])
    assert r.exit_code == 1 and "different grids" in r.output
    assert str(p) in r.output and str(q2) in r.output


def test_corrupt_drive_is_reported_others_build(separate):
    s = json.loads((separate / "f1" / "farm.json").read_text())
    failed = {f["drive"]: f for f in s["failed"]}
    assert list(failed) == ["broken"] and failed["broken"]["stage"] == "read"
    assert "broken" in failed["broken"]["path"]
    assert [b["built"] for b in s["blocks"]] == [["drive1"], ["drive1"]]
    assert all(b["source"] == "given" for b in s["blocks"])


def test_far_drive_makes_its_own_block(farm_small, farm_small_built):
    import copy

    from orchardmap.config import BuildConfig
    from orchardmap.farm.blocks import find_blocks
    from orchardmap.farm.build import read_tracks
    from orchardmap.farm.drives import drive_names, resolve_drives

    paths = resolve_drives([farm_small])
    tracks, origin = read_tracks(paths, drive_names(paths), BuildConfig(), [])
    far = copy.deepcopy(tracks[0])
    far.name = "elsewhere"
    far.enu_m = far.enu_m + [3000.0, 4000.0, 0.0]  # 5 km away
    far.lat_deg = far.lat_deg + 4000.0 / 111_000.0
    blocks, warnings = find_blocks(tracks + [far], origin)
    assert len(blocks) == 4
    mine = [b for b in blocks if 2 in b.windows]
    assert len(mine) == 2 and all(set(b.windows) == {2} for b in mine)
    assert any("elsewhere" in w and "5.0 km" in w for w in warnings)


def test_given_polygons_name_the_blocks(farm_small, tmp_path):
    from orchardmap.config import BuildConfig
    from orchardmap.farm.blocks import find_blocks, read_blocks_file
    from orchardmap.farm.build import read_tracks
    from orchardmap.farm.drives import drive_names, resolve_drives

    truth = _truth(farm_small)
    feats = [{"type": "Feature", "properties": {"name": f"block-{b['name']}"},
              "geometry": {"type": "Polygon",
                           "coordinates": [[[lon, lat] for lat, lon in b["outline_latlon"]]]}}
             for b in truth["blocks"][:1]]
    gj = tmp_path / "blocks.geojson"
    gj.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    given = read_blocks_file(gj)
    paths = resolve_drives([str(farm_small / "drive*")])
    tracks, origin = read_tracks(paths, drive_names(paths), BuildConfig(), [])
    blocks, warnings = find_blocks(tracks, origin, given=given)
    names = [b.name for b in blocks]
    assert names[0] == "block-A" and blocks[0].source == "given"
    assert set(blocks[0].windows) == {0, 1}
    # block B lies outside the one polygon given: a block of its own, with a warning
    assert len(blocks) == 2 and blocks[1].source == "found"
    assert len(warnings) == 1 and "outside every given block" in warnings[0]
    err = abs((blocks[0].row_angle_deg - truth["blocks"][0]["row_angle_deg"] + 90) % 180 - 90)
    assert err < 0.5
    with pytest.raises(InputError, match="no such file"):
        read_blocks_file(tmp_path / "nope.gpkg")
    bad = tmp_path / "bad.geojson"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="cannot read polygons"):
        read_blocks_file(bad)


def test_single_drive_keeps_the_map_file_build():
    from pathlib import Path

    from orchardmap.cli.farm import is_farm_build

    assert not is_farm_build(["drive.pcap"], Path("map.parquet"), None)
    assert is_farm_build(["a.pcap", "b.pcap"], Path("farm"), None)
    assert is_farm_build(["drive.pcap"], Path("farm/"), None)
    assert is_farm_build(["drives/*.pcap"], Path("farm"), None)


def _track(name, segments, t0=0.0, speed=1.0):
    """A DriveTrack at 10 Hz along line/arc pieces [(x0, y0, x1, y1)] in ENU (straight lines
    joined by whatever the caller lists), stopping 1 s between pieces."""
    from orchardmap.farm.blocks import DriveTrack

    ts, xy, hd, v = [], [], [], []
    t = t0
    for x0, y0, x1, y1 in segments:
        length = float(np.hypot(x1 - x0, y1 - y0))
        n = max(2, int(length / speed * 10))
        s = np.linspace(0, 1, n)
        ts.append(t + s * length / speed)
        xy.append(np.column_stack([x0 + s * (x1 - x0), y0 + s * (y1 - y0)]))
        hd.append(np.full(n, np.degrees(np.arctan2(x1 - x0, y1 - y0)) % 360))
        sp = np.full(n, speed)
        sp[0] = sp[-1] = 0.0
        v.append(sp)
        t = ts[-1][-1] + 1.0
    xy = np.concatenate(xy)
    enu = np.column_stack([xy, np.zeros(len(xy))])
    z = np.zeros(len(xy))
    return DriveTrack(name, Path(f"{name}.pcap"), np.concatenate(ts), enu, np.concatenate(hd),
                      np.concatenate(v), 40.0 + xy[:, 1] / 111e3, 117.0 + xy[:, 0] / 85e3,
                      z + 25.0, "2024-05-01")


def _alleys(x0, bearing_deg, n, spacing=4.0, length=20.0, y0=0.0):
    b = np.radians(bearing_deg)
    u = np.array([np.sin(b), np.cos(b)])
    nrm = np.array([np.cos(b), -np.sin(b)])
    out = []
    for k in range(n):
        a = np.array([x0, y0]) + k * spacing * nrm
        p, q = (a, a + length * u) if k % 2 == 0 else (a + length * u, a)
        out.append((*p, *q))
    return out


def test_transits_never_become_blocks():
    from orchardmap.farm.blocks import find_blocks

    block = _alleys(0.0, 30.0, 4)
    # a long straight track along the block's bearing beside it, driven by both drives, and
    # a short stub in line with an alley beyond its end
    track = [(30.0, -50.0, 30.0 + 100 * np.sin(np.radians(30)), -50 + 100 * np.cos(np.radians(30)))]
    end = block[-1]
    stub = [(end[2], end[3], end[2] + 5 * np.sin(np.radians(210)),
             end[3] + 5 * np.cos(np.radians(210)))]
    d1 = _track("d1", block[:3] + stub + track)
    d2 = _track("d2", track + block[2:], t0=86400.0)
    blocks, warnings = find_blocks([d1, d2], (40.0, 117.0, 25.0))
    assert len(blocks) == 1 and warnings == []
    b = blocks[0]
    assert b.passes == 5 and set(b.windows) == {0, 1}
    assert abs((b.row_angle_deg - 30.0 + 90) % 180 - 90) < 1e-6
    # each drive's window spans its alleys only (±1 s), not the track
    (w0,), (w1,) = b.windows[0], b.windows[1]
    assert w0[0] == pytest.approx(d1.time_s[0], abs=1e-9)
    assert w0[1] < d1.time_s[-1] - 100
    assert w1[0] > d2.time_s[0] + 100


def test_halves_merged_from_files_are_the_map_built_together(small_chunked, tmp_path):
    """The small drive's two time chunks, each made a map and saved to a file, merged by
    ``orchardmap merge``'s code from the files: bit for bit the map of the build that added
    both chunks' sums in memory — every column (the float sums included: the file holds them
    in float64 as summed, from format 4 on), the PAD and states from them, and the terrain."""
    import copy

    import pyarrow as pa
    import pyarrow.parquet as pq

    from orchardmap.build import DriveSums, finish_maps
    from orchardmap.chunks import ChunkSums, merge_chunk_sums
    from orchardmap.config import BuildConfig
    from orchardmap.farm.merge import merge_files
    from orchardmap.voxels import FORMAT_VERSION, VoxelMap

    res, work = small_chunked
    (v, together), = res.maps.items()
    cfg = BuildConfig.model_validate(together.config)
    files = []
    for k, path in enumerate(sorted(work.glob("chunk-*.npz"))):
        chunk = ChunkSums.load(path)
        half = finish_maps(DriveSums(merge_chunk_sums([chunk], cfg), chunk.terrain,
                                     copy.deepcopy(res.summary),
                                     ray_params=chunk.summary.get("ray_params") or {}),
                           cfg, input_sha256=None).maps[v]
        files.append(half.save(tmp_path / f"half{k}.parquet"))
    assert len(files) == 2
    merge_files(files, tmp_path / "merged.parquet")
    merged = VoxelMap.load(tmp_path / "merged.parquet")
    assert merged.format_version == FORMAT_VERSION == 4
    assert together._columns() == merged._columns() and "intensity_sum" in merged._columns()
    assert len(merged) == len(together) > 1000
    for name in together._columns():
        a, b = getattr(together, name), getattr(merged, name)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    ta, tb = together.ray_voxels(), merged.ray_voxels()
    assert ta.keys() == tb.keys()
    for name in ta:
        assert ta[name].dtype == tb[name].dtype and ta[name].tobytes() == tb[name].tobytes(), name
    assert together.path_m.dtype == np.float64 and not np.all(
        together.path_m == together.path_m.astype(np.float32))  # float64 sums, not float32
    assert together.terrain.to_bytes() == merged.terrain.to_bytes()
    # a format-3 file (path sums stored as float32, no intensity_sum) still loads and merges:
    # intensity_sum from mean_intensity × count, the float32 path sums widened
    table = pq.read_table(files[0])
    meta = json.loads(table.schema.metadata[b"orchardmap"])
    meta["format_version"] = 3
    old = table.drop_columns(["intensity_sum"])
    for c in ("path_m", "path_hit_m"):
        old = old.set_column(old.column_names.index(c), c, old.column(c).cast(pa.float32()))
    pq.write_table(old.replace_schema_metadata({"orchardmap": json.dumps(meta)}),
                   tmp_path / "v3.parquet")
    v3, v4 = VoxelMap.load(tmp_path / "v3.parquet"), VoxelMap.load(files[0])
    assert v3.format_version == 3 and v3.path_m.dtype == np.float64
    assert np.array_equal(v3.path_m, v4.path_m.astype(np.float32).astype(np.float64))
    assert np.array_equal(v3.intensity_sum,
                          v4.mean_intensity.astype(np.float64) * v4.count.astype(np.float64))
    assert np.array_equal(v3.count, v4.count)
    both = merge_files([tmp_path / "v3.parquet", files[1]], tmp_path / "mixed.parquet")
    assert np.array_equal(both.count, together.count)
    np.testing.assert_allclose(both.path_m, together.path_m, rtol=2.0**-23)
