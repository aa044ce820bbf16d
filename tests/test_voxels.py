"""Voxel accumulator and map file: exact statistics against pandas, file round trips, lookups."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import orchardmap.voxels as vx
from orchardmap.errors import InputError
from orchardmap.geo.frames import row2geodetic
from orchardmap.voxels import VoxelAccumulator, VoxelMap, map_info, pack_keys, unpack_keys

ORIGIN = {"lat": 39.95, "lon": 116.30, "h": 52.0}


def _stream(seed=0, frames=40, per_frame=3000, passes=4):
    """Chunks (xyz, intensity, frame_id, pass_id) with overlapping frames and passes."""
    g = np.random.default_rng(seed)
    out = []
    for f in range(frames):
        p = f * passes // frames
        centre = np.array([g.uniform(-3, 3), f * 0.1, 1.5])
        xyz = centre + g.normal(0, 1.0, (per_frame, 3))
        inten = g.integers(0, 256, per_frame)
        # a frame may arrive in two chunks
        h = per_frame // 3
        out.append((xyz[:h], inten[:h], f, p))
        out.append((xyz[h:], inten[h:], f, p))
    return out


def _reference(chunks, voxel_m):
    xyz = np.concatenate([c[0] for c in chunks])
    df = pd.DataFrame({
        "i": np.floor(xyz[:, 0] / voxel_m).astype(np.int64),
        "j": np.floor(xyz[:, 1] / voxel_m).astype(np.int64),
        "k": np.floor(xyz[:, 2] / voxel_m).astype(np.int64),
        "z": xyz[:, 2].astype(np.float32),
        "inten": np.concatenate([c[1] for c in chunks]).astype(np.float64),
        "frame": np.concatenate([np.full(len(c[0]), c[2]) for c in chunks]),
        "pass": np.concatenate([np.full(len(c[0]), c[3]) for c in chunks]),
    })
    return df.groupby(["i", "j", "k"]).agg(
        count=("z", "size"), mean_intensity=("inten", "mean"), frames=("frame", "nunique"),
        passes=("pass", "nunique"), z_min_m=("z", "min"), z_max_m=("z", "max"),
    ).reset_index()


@pytest.mark.parametrize(
    ("merge_min", "inten_dtype", "local_bits"),
    [
        (1 << 16, np.int64, 23),
        (257, np.int64, 23),
        (1 << 16, np.uint8, 23),  # 8-bit intensities: the one-sort reduction
        (257, np.uint8, 23),
        (257, np.uint8, 4),  # chunks too wide for it: the argsort reduction
    ],
)
def test_statistics_match_pandas(monkeypatch, merge_min, inten_dtype, local_bits):
    monkeypatch.setattr(vx, "_MERGE_MIN", merge_min)
    monkeypatch.setattr(vx, "_LOCAL_BITS", local_bits)
    chunks = [(x, i.astype(inten_dtype), f, p) for x, i, f, p in _stream()]
    # signed zeros and negative heights sort by value in the one-sort codes
    chunks[3][0][:4, 2] = [0.0, -0.0, -1e-30, 1e-30]
    acc = VoxelAccumulator(0.25)
    for xyz, inten, f, p in chunks:
        acc.add(xyz, inten, f, p)
    m = acc.finish(min_points=1)
    ref = _reference(chunks, 0.25)
    assert len(m) == len(ref)
    if merge_min == 257:
        assert acc.stats["merges"] > 3
    got = m.to_pandas()
    for c in ("i", "j", "k", "count", "frames", "passes"):
        np.testing.assert_array_equal(got[c].to_numpy(), ref[c].to_numpy(), err_msg=c)
    np.testing.assert_allclose(got["mean_intensity"], ref["mean_intensity"], rtol=1e-6)
    np.testing.assert_array_equal(got["z_min_m"], ref["z_min_m"])
    np.testing.assert_array_equal(got["z_max_m"], ref["z_max_m"])
    assert acc.stats["points_added"] == sum(len(c[0]) for c in chunks)


def test_min_points_and_grid_anchor():
    acc = VoxelAccumulator(0.5)
    pts = np.array([[0.0, 0.0, 0.0]] * 5 + [[-0.01, 0.49, 0.5]] * 4)
    acc.add(pts, None, 0, 0)
    m = acc.finish(min_points=5)
    assert m.occupied_voxels().tolist() == [[0, 0, 0]]
    m4 = acc.finish(min_points=4)
    assert m4.occupied_voxels().tolist() == [[-1, 0, 1], [0, 0, 0]]
    np.testing.assert_allclose(m4.centres(), [[-0.25, 0.25, 0.75], [0.25, 0.25, 0.25]])
    lo, hi = m4.bounds()
    np.testing.assert_allclose(lo, [-0.5, 0, 0])
    np.testing.assert_allclose(hi, [0.5, 0.5, 1.0])


def test_memory_grows_with_voxels_not_points():
    g = np.random.default_rng(1)
    pts = g.uniform(0, 5, (20000, 3))
    acc = VoxelAccumulator(0.5)
    acc.add(pts, None, 0, 0)
    n_vox = len(acc)
    mem = acc.memory_bytes
    for f in range(1, 30):
        acc.add(pts, None, f, 0)
    assert len(acc) == n_vox
    assert acc.memory_bytes == mem
    m = acc.finish(min_points=1)
    assert int(m.count.sum()) == 30 * 20000
    assert set(m.frames.tolist()) == {30}


def test_bad_points_skipped_and_counted():
    acc = VoxelAccumulator(0.1)
    pts = np.array([[0, 0, 0], [np.nan, 0, 0], [np.inf, 1, 1], [1e9, 0, 0], [0.05, 0, 0]])
    assert acc.add(pts, [1, 2, 3, 4, 5], 0, 0) == 2
    assert acc.stats["skipped_nonfinite"] == 2
    assert acc.stats["skipped_out_of_range"] == 1
    m = acc.finish(min_points=1)
    assert m.count.tolist() == [2] and m.mean_intensity.tolist() == [3.0]
    with pytest.raises(InputError):
        acc.add(np.zeros((3, 2)))
    with pytest.raises(InputError):
        acc.add(np.zeros((3, 3)), [1, 2])
    with pytest.raises(InputError):
        VoxelAccumulator(0)
    with pytest.raises(InputError):
        acc.finish(bogus=1)


def test_frame_revisited_warns():
    acc = VoxelAccumulator(1.0)
    acc.add(np.zeros((1, 3)), None, 0, 0)
    acc.add(np.zeros((1, 3)), None, 1, 0)
    with pytest.warns(UserWarning, match="frame 0"):
        acc.add(np.zeros((1, 3)), None, 0, 0)


def test_pack_roundtrip_and_order():
    g = np.random.default_rng(2)
    ijk = g.integers(-vx.KEY_LIMIT, vx.KEY_LIMIT, (1000, 3))
    keys = pack_keys(*ijk.T)
    np.testing.assert_array_equal(np.stack(unpack_keys(keys), 1), ijk)
    order = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))
    np.testing.assert_array_equal(np.argsort(keys), order)


@pytest.fixture()
def small_map():
    chunks = _stream(3, frames=10, per_frame=2000)
    acc = VoxelAccumulator(0.25)
    for c in chunks:
        acc.add(*c)
    return acc.finish(min_points=5, origin=ORIGIN, row_angle_deg=12.75,
                      frames={"row": "ENU rotated"}, config={"voxels": {"min_points": 5}},
                      input_sha256="ab" * 32, build_summary={"frames_used": 10})


def test_save_load_roundtrip_plain_pyarrow(tmp_path, small_map):
    path = small_map.save(tmp_path / "map.parquet")
    table = pq.read_table(path)
    assert table.column_names == list(vx.COLUMNS) + list(vx.SUM_COLUMNS)
    assert [str(t) for t in table.schema.types] == [
        "int32", "int32", "int32", "uint32", "float", "uint32", "uint16", "float", "float",
        "double"]
    meta = json.loads(table.schema.metadata[b"orchardmap"])
    for key in ("voxel_m", "origin", "row_angle_deg", "frames", "config", "version",
                "input_sha256", "build_summary"):
        assert key in meta
    assert meta["voxel_m"] == 0.25 and meta["origin"] == ORIGIN
    assert meta["row_angle_deg"] == 12.75
    df = pd.read_parquet(path)
    assert len(df) == len(small_map)
    back = VoxelMap.load(path)
    for c in list(vx.COLUMNS) + list(vx.SUM_COLUMNS):
        np.testing.assert_array_equal(getattr(back, c), getattr(small_map, c))
    assert back.origin == ORIGIN and back.build_summary == {"frames_used": 10}
    assert back.frame_definitions == {"row": "ENU rotated"}
    assert back.voxel_stats["min_points"] == 5


def test_lookups_row_and_geodetic(small_map):
    c = small_map.centres()
    np.testing.assert_array_equal(small_map.count_at(*c.T), small_map.count)
    assert small_map.occupied(*c.T).all()
    # a point just inside the far face of each voxel is still that voxel
    inner = c + 0.5 * small_map.voxel_m - 1e-6
    np.testing.assert_array_equal(small_map.count_at(*inner.T), small_map.count)
    far = c + np.array([100.0, 0, 0])
    assert not small_map.occupied(*far.T).any()
    assert small_map.count_at(np.nan, 0, 0) == 0
    # 2-D broadcasting
    assert small_map.count_at(c[:6, 0].reshape(2, 3), c[:6, 1].reshape(2, 3),
                              c[:6, 2].reshape(2, 3)).shape == (2, 3)
    lat, lon, h = row2geodetic(c[:, 0], c[:, 1], c[:, 2], ORIGIN["lat"], ORIGIN["lon"],
                               ORIGIN["h"], small_map.row_angle_deg)
    np.testing.assert_array_equal(small_map.count_at_geodetic(lat, lon, h), small_map.count)
    assert small_map.lookup(*c.T, column="passes").tolist() == small_map.passes.tolist()


def test_map_info(tmp_path, small_map):
    path = small_map.save(tmp_path / "m.parquet")
    info = map_info(path)
    assert info["voxel_m"] == 0.25 and info["voxels"] == len(small_map)
    assert info["row_angle_deg"] == 12.75 and info["origin"] == ORIGIN
    assert info["build_summary"] == {"frames_used": 10}
    lo, hi = small_map.bounds()
    b = info["bounds"]
    assert (b["x_min_m"], b["z_max_m"]) == (lo[0], hi[2])
    assert b["lat_min"] < ORIGIN["lat"] + 1e-3 and b["lon_max"] > b["lon_min"]
    json.dumps(info)


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="no such"):
        VoxelMap.load(tmp_path / "missing.parquet")
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet at all")
    with pytest.raises(InputError, match="not a Parquet"):
        VoxelMap.load(junk)
    plain = tmp_path / "plain.parquet"
    pq.write_table(pa.table({"i": [1]}), plain)
    with pytest.raises(InputError, match="metadata"):
        map_info(plain)
    partial = tmp_path / "partial.parquet"
    pq.write_table(pa.table({"i": [1]}).replace_schema_metadata(
        {"orchardmap": json.dumps({"voxel_m": 0.25})}), partial)
    with pytest.raises(InputError, match="lacks columns"):
        VoxelMap.load(partial)


def test_empty_map(tmp_path):
    m = VoxelAccumulator(0.25).finish()
    assert len(m) == 0 and m.centres().shape == (0, 3)
    assert m.count_at([0.0], [0.0], [0.0]).tolist() == [0]
    with pytest.raises(InputError):
        m.bounds()
    back = VoxelMap.load(m.save(tmp_path / "e.parquet"))
    assert len(back) == 0
    assert map_info(tmp_path / "e.parquet")["bounds"] is None


def test_rays_exact_along_axis():
    acc = VoxelAccumulator(1.0)
    origin = np.array([0.5, 0.5, 0.5])
    hits = np.array([[5.5, 0.5, 0.5], [2.5, 0.5, 0.5]])
    n = acc.add_rays(origin, hits)
    assert n == 5 + 2  # voxels 0..4 for the first ray, 0..1 for the second
    acc.add(np.repeat([[2.5, 0.5, 0.5]], 3, axis=0), None, 0, 0)
    acc.add(np.array([[0.5, 0.5, 0.5]]), None, 0, 0)
    m = acc.finish(min_points=1)
    assert m.occupied_voxels().tolist() == [[0, 0, 0], [2, 0, 0]]
    assert m.rays_through.tolist() == [2, 1]
    np.testing.assert_allclose(m.density(), [1 / 3, 3 / 4])
    assert m.lookup(2.2, 0.1, 0.9, column="rays_through") == 1


def test_rays_traversal_matches_dense_walk():
    g = np.random.default_rng(5)
    origin = np.array([0.13, 0.27, 1.5])
    hits = origin + g.normal(0, 1, (40, 3)) * g.uniform(1, 8, (40, 1))
    acc = VoxelAccumulator(0.25)
    acc.add_rays(origin, hits, max_crossings=100)  # several blocks
    ijk, cnt = acc.ray_counts()
    got = dict(zip(pack_keys(*ijk.T).tolist(), cnt.tolist(), strict=True))
    # reference: per ray, every voxel a 0.1 mm-step walk touches, minus the hit's own voxel
    ref: dict[int, int] = {}
    for h in hits:
        length = np.linalg.norm(h - origin)
        t = np.arange(0, length, 1e-4)
        p = origin + (h - origin) / length * t[:, None]
        keys = set(pack_keys(*np.floor(p / 0.25).astype(np.int64).T).tolist())
        keys.discard(int(pack_keys(*np.floor(h / 0.25).astype(np.int64))))
        for k in keys:
            ref[k] = ref.get(k, 0) + 1
    assert got == ref


def test_rays_saved_and_loaded(tmp_path):
    acc = VoxelAccumulator(0.5)
    acc.add_rays(np.zeros(3), np.array([[3.0, 0.1, 0.1]] * 4))
    acc.add(np.array([[1.1, 0.1, 0.1]] * 5), None, 0, 0)
    m = acc.finish()
    back = VoxelMap.load(m.save(tmp_path / "r.parquet"))
    assert back.rays_through.tolist() == [4]
    assert "rays_through" in pq.read_schema(tmp_path / "r.parquet").names
    with pytest.raises(InputError):
        acc.add_rays(np.zeros(2), np.zeros((2, 3)))


def test_real_frame_voxels_match_pandas_and_rays(real_data):
    """nebula's decoded RoboSense frame (real returns): voxel stats equal a pandas group-by."""
    pcd = real_data / "robosense-helios16p-nebula" / "1691031766880833506.pcd"
    data = np.loadtxt(pcd, skiprows=11, usecols=(0, 1, 2, 3))
    xyz, inten = data[:, :3], data[:, 3]
    assert xyz.shape == (15795, 3)
    acc = VoxelAccumulator(0.1)
    h = len(xyz) // 2
    acc.add(xyz[:h], inten[:h], 0, 0)
    acc.add(xyz[h:], inten[h:], 0, 0)
    acc.add_rays(np.zeros(3), xyz)
    m = acc.finish(min_points=1)
    ref = _reference([(xyz, inten, 0, 0)], 0.1)
    got = m.to_pandas()
    for c in ("i", "j", "k", "count", "frames"):
        np.testing.assert_array_equal(got[c].to_numpy(), ref[c].to_numpy(), err_msg=c)
    np.testing.assert_allclose(got["mean_intensity"], ref["mean_intensity"], rtol=1e-6)
    np.testing.assert_array_equal(got["z_max_m"], ref["z_max_m"])
    # every ray starts at the sensor: its voxel is crossed by every ray that leaves it
    ijk, cnt = acc.ray_counts()
    origin_row = np.flatnonzero((ijk == 0).all(axis=1))
    n_out = int(np.count_nonzero((np.floor(xyz / 0.1) != 0).any(axis=1)))
    assert cnt[origin_row].tolist() == [n_out]
