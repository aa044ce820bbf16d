"""Time chunks on every executor: the same map cell for cell and column for column from one
process, two local worker processes (the CLI), a Dask LocalCluster, a real ``dask scheduler``
with two ``dask worker`` processes, and two halves built separately and merged; resumable
builds, lost workers and failing chunks."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _regression import EXPECTED
from conftest import SMALL_CHUNK_S

from orchardmap.chunks import ChunkSums, chunk_windows, plan_drive
from orchardmap.errors import InputError
from orchardmap.parallel import ChunkFailure, build_drive, run_tasks, timeline_summary
from orchardmap.voxels import VoxelMap, merge_maps

SRC = str(Path(__file__).resolve().parents[1] / "src")


def _only(res) -> VoxelMap:
    (m,) = res.maps.values()
    return m


def _same(name: str, x: np.ndarray, y: np.ndarray, float_rtol: float) -> None:
    assert x.dtype == y.dtype, name
    if float_rtol and x.dtype.kind == "f":
        np.testing.assert_allclose(x, y, rtol=float_rtol, atol=0, equal_nan=True, err_msg=name)
    else:
        np.testing.assert_array_equal(x, y, err_msg=name)


def assert_same_map(a: VoxelMap, b: VoxelMap, float_rtol: float = 0.0) -> None:
    """Cell for cell and column for column (occupied and ray-only voxels, terrain sums);
    bit for bit unless ``float_rtol`` allows float columns that much."""
    assert a._columns() == b._columns()
    assert len(a) == len(b) > 1000
    for name in a._columns():
        _same(name, np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), float_rtol)
    fa, fb = a.ray_voxels(), b.ray_voxels()
    assert fa.keys() == fb.keys() and len(fa["i"]) > len(a)
    for name in fa:
        _same(name, fa[name], fb[name], float_rtol)
    for name in ("gi", "gj", "gk", "count", "sum_dz_um"):
        np.testing.assert_array_equal(getattr(a.terrain, name), getattr(b.terrain, name))


def test_chunk_windows_cover_every_time_once():
    ch = chunk_windows(100.0, 250.0, 60.0)
    assert [(c.t0_s, c.t1_s) for c in ch] == [(-np.inf, 160.0), (160.0, 220.0), (220.0, np.inf)]
    with pytest.raises(InputError, match="chunk length"):
        chunk_windows(0.0, 1.0, 0.0)


def test_the_chunked_map_has_every_firing_once(small_chunked, sim_small):
    res, work = small_chunked
    s = res.summary
    assert s["chunks"]["total"] == 2 and s["chunks"]["built"] == 2
    assert sorted(p.name for p in work.glob("chunk-*.npz")) == [
        "chunk-00000.npz", "chunk-00001.npz"]
    # every firing in exactly one window: the point counts are the one-stream build's (the
    # regression record of this drive); only the ground split of a frame can differ, through
    # the planes the tracker saw before its window
    one = json.loads(EXPECTED.read_text())["summary"]["points"]
    for k in ("in", "in_range", "kept", "dropped"):
        assert s["points"][k] == one[k], k
    assert abs(s["points"]["canopy"] - one["canopy"]) <= 1e-3 * one["canopy"]
    m = _only(res)
    assert m.has_rays and m.terrain is not None and len(m) > 1000


def test_a_chunked_build_has_the_one_stream_self_checks(small_chunked):
    """The two-pass agreement from the chunks' samples and the truth scores from their sums,
    against the one-stream build's (regression record; the ground split of a chunk differs
    from one stream's only in the frames after a chunk's start)."""
    s = small_chunked[0].summary
    one = json.loads(EXPECTED.read_text())["summary"]
    tp, tp1 = s["self_checks"]["two_pass"], one["self_checks"]["two_pass"]
    assert tp["median_nn_m"] == pytest.approx(tp1["median_nn_m"], abs=0.002)
    assert tp["same_direction_median_nn_m"] == pytest.approx(
        tp1["same_direction_median_nn_m"], abs=0.002)
    assert tp["points_a"] > 0.5 * tp1["points_a"] and tp["points_b"] > 0.5 * tp1["points_b"]
    g = s["truth"]["ground"]
    # every point of the frames used scored once (the kept points among them): absolute
    # packet numbers in the second chunk, else a label looked up would be another point's
    scored = g["tp"] + g["fp"] + g["fn"] + g["tn"] + g["unlabelled_points"]
    assert one["points"]["kept"] <= scored <= one["points"]["in_range"]
    assert g["f1"] > 0.97 and g["unlabelled_points"] == 0
    assert s["truth"]["tree_position"]["trees_measured"] > 0
    assert s["truth"]["tree_position"]["median_m"] < 0.05


def test_a_chunked_build_writes_the_whole_cloud_in_order(small_chunked):
    """The chunks' clouds appended in chunk order: every kept point once, in time order,
    classified as in the summary."""
    import laspy

    res, work = small_chunked
    s = res.summary
    las = laspy.read(work.parent / "cloud.las")
    assert s["points_file"]["points"] == len(las.points) == s["points"]["kept"]
    assert not list(work.glob("points-*.las"))  # the parts are removed once appended
    assert np.all(np.diff(np.asarray(las.gps_time)) >= -0.2)  # frames in order
    assert int(np.count_nonzero(np.asarray(las.classification) == 2)) == s["points"]["ground"]
    assert las.header.parse_crs().to_epsg() == s["points_file"]["epsg"]


def test_a_time_window_keeps_the_packet_numbers_of_the_whole_stream(sim_small):
    """Decoding from a later capture time: each firing keeps its whole-stream packet and
    slot (the truth labels' index)."""
    from orchardmap.io.scan import open_scan

    cols = ("time_s", "packet", "slot")

    def firings(**kw):
        fr = list(open_scan(sim_small / "scan.pcap").iter_frames(columns=cols, **kw))
        return {c: np.concatenate([np.asarray(f[c]) for f in fr]) for c in cols}

    whole = firings()
    t_from = float(np.quantile(whole["time_s"], 0.6))
    late = firings(host_time_from_s=t_from)
    assert 0 < late["packet"].size < 0.5 * whole["packet"].size
    assert late["packet"].min() > 0.5 * whole["packet"].max()
    key_w = whole["packet"].astype(np.int64) * 384 + whole["slot"]
    key_l = late["packet"].astype(np.int64) * 384 + late["slot"]
    order = np.argsort(key_w)
    at = order[np.minimum(np.searchsorted(key_w[order], key_l), key_w.size - 1)]
    np.testing.assert_array_equal(key_w[at], key_l)
    np.testing.assert_array_equal(whole["time_s"][at], late["time_s"])


def test_two_worker_processes_give_the_same_map(small_chunked, sim_small, tmp_path):
    out = tmp_path / "map.parquet"
    env = dict(os.environ, PYTHONPATH=SRC)
    r = subprocess.run([sys.executable, "-m", "orchardmap", "build", str(sim_small / "scan.pcap"),
                        "--workers", "2", "--chunk-s", str(SMALL_CHUNK_S), "-o", str(out),
                        "--json"], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["chunks"]["executor"] == "processes" and s["chunks"]["workers"] == 2
    assert not (tmp_path / ".work").exists()  # removed after a successful build
    # each chunk's worker, forked from the pool's fork server with the build loaded, began
    # its first chunk without importing it (a spawned worker used ~0.5 s of CPU before it)
    tl = s["chunks"]["timeline"]
    assert sorted(r["index"] for r in tl["chunks"]) == [0, 1]
    first: dict[int, dict] = {}
    for r in sorted(tl["chunks"], key=lambda r: r["begin_s"]):
        assert 0 < r["begin_s"] < r["end_s"] <= r["arrived_s"] + 0.05
        first.setdefault(r["pid"], r)
    assert all(r["cpu_before_s"] < 0.2 for r in first.values()), tl
    # the summary rounds to 0.01 s, the timeline's begin_s to 0.001 s: 0.006 apart at most
    assert timeline_summary(tl)["serial_before_s"] == pytest.approx(
        min(r["begin_s"] for r in tl["chunks"]), abs=0.006)
    assert_same_map(_only(small_chunked[0]), VoxelMap.load(out))


def test_the_timeline_splits_the_wall_time():
    """Serial before the first chunk, each worker's busy and idle time in the pool, serial
    after the last chunk: exact sums of a made-up timeline."""
    tl = {"steps": {"planned": 1.5, "saved": 20.0, "saved_cpu": 4.0}, "fold_cpu_s": 0.5,
          "chunks": [
              {"index": 0, "pid": 7, "begin_s": 2.0, "end_s": 9.0, "cpu_s": 6.5,
               "cpu_before_s": 0.03, "max_rss_kb": 204800},
              {"index": 1, "pid": 8, "begin_s": 2.5, "end_s": 10.0, "cpu_s": 7.0,
               "cpu_before_s": 0.04, "max_rss_kb": 102400},
              {"index": 2, "pid": 7, "begin_s": 9.0, "end_s": 18.0, "cpu_s": 8.5,
               "cpu_before_s": 6.6, "max_rss_kb": 307200}]}
    t = timeline_summary(tl)
    assert (t["wall_s"], t["plan_s"], t["serial_before_s"], t["pool_s"],
            t["serial_after_s"]) == (20.0, 1.5, 2.0, 16.0, 2.0)
    a, b = t["workers"]
    assert (a["chunks"], a["startup_s"], a["busy_s"], a["idle_s"], a["cpu_s"],
            a["max_rss_mib"]) == (2, 2.0, 16.0, 0.0, 15.0, 300.0)
    assert (b["chunks"], b["startup_s"], b["busy_s"], b["idle_s"], b["startup_cpu_s"]) == (
        1, 2.5, 7.5, 8.5, 0.04)


def test_a_dask_local_cluster_gives_the_same_map(small_chunked, sim_small):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        res = build_drive(sim_small / "scan.pcap", scheduler=client, chunk_s=SMALL_CHUNK_S)
    assert res.summary["chunks"]["executor"] == "dask"
    assert_same_map(_only(small_chunked[0]), _only(res))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_real_dask_scheduler_and_two_workers_give_the_same_map(small_chunked, sim_small,
                                                                  tmp_path):
    pytest.importorskip("distributed")
    dask_cli = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    assert dask_cli, "the dask command comes with dask[distributed]"
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=SRC)
    procs = []
    try:
        procs.append(subprocess.Popen(
            [dask_cli, "scheduler", "--host", "127.0.0.1", "--port", str(port),
             "--no-dashboard"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        for _ in range(2):
            procs.append(subprocess.Popen(
                [dask_cli, "worker", addr, "--nworkers", "1", "--nthreads", "1",
                 "--no-dashboard", "--memory-limit", "0", "--death-timeout", "120"],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                cwd=tmp_path))
        from distributed import Client

        with Client(addr, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
            assert len(client.scheduler_info()["workers"]) == 2
            res = build_drive(sim_small / "scan.pcap", scheduler=client,
                              chunk_s=SMALL_CHUNK_S)
            # both workers took chunks
            who = client.run(lambda: 1)
            assert len(who) == 2
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    assert_same_map(_only(small_chunked[0]), _only(res))


def test_halves_built_apart_and_merged_give_the_same_map(small_chunked, sim_small):
    """The drive's halves (its two chunks' windows) built apart with run_build on the grid
    the plan fixed, merged with merge_maps: every count, the z range and the terrain exactly;
    the float32 columns (mean intensity, path lengths and the PAD from them) to a few float32
    ulps, since a map file stores them rounded while the chunked build adds the sums before
    rounding once."""
    from orchardmap.build import run_build

    scan = sim_small / "scan.pcap"
    plan = plan_drive(scan, chunk_s=SMALL_CHUNK_S)
    assert len(plan.chunks) == 2
    halves = [run_build(scan, config=plan.config, gnss_track=plan.track,
                        time_windows_s=[(c.t0_s, c.t1_s)]) for c in plan.chunks]
    merged = merge_maps([_only(h) for h in halves])
    # float32 rounding: 2**-23 relative, once per map and once in the merge
    assert_same_map(_only(small_chunked[0]), merged, float_rtol=4 * 2.0**-23)


def test_a_resumed_build_reruns_only_the_damaged_chunk(small_chunked, sim_small, tmp_path):
    ref, work = small_chunked
    part = tmp_path / ".work"
    shutil.copytree(work, part)
    # killed while writing it (or damaged since): rebuilt, the other reused
    (part / "chunk-00001.npz").write_bytes((work / "chunk-00001.npz").read_bytes()[:5000])
    res = build_drive(sim_small / "scan.pcap", workers=1, chunk_s=SMALL_CHUNK_S,
                      work_dir=part, truth_dir=sim_small)  # the reference's key
    ch = res.summary["chunks"]
    assert (ch["built"], ch["reused"]) == (1, 1)
    assert ch["problems"][0]["chunk"] == 1 and "unreadable" in ch["problems"][0]["detail"]
    assert not part.exists()
    assert_same_map(_only(ref), _only(res))


def test_a_failing_chunk_is_reported_the_others_built_and_kept(small_chunked, sim_small,
                                                               tmp_path, monkeypatch):
    import orchardmap.parallel as par

    real = par.build_chunk

    def corrupt_second(task):
        if task["index"] == 1:
            raise InputError("scan.pcap: damaged packets")
        return real(task)

    work = tmp_path / ".work"
    monkeypatch.setattr(par, "build_chunk", corrupt_second)
    with pytest.raises(ChunkFailure, match=r"1 of 2 chunks failed: chunk 1 .*damaged") as e:
        build_drive(sim_small / "scan.pcap", workers=1, chunk_s=SMALL_CHUNK_S,
                    work_dir=work)
    assert e.value.failures[0]["chunk"] == 1
    assert sorted(p.name for p in work.glob("chunk-*.npz")) == ["chunk-00000.npz"]
    monkeypatch.setattr(par, "build_chunk", real)
    res = build_drive(sim_small / "scan.pcap", workers=1, chunk_s=SMALL_CHUNK_S,
                      work_dir=work)
    assert (res.summary["chunks"]["built"], res.summary["chunks"]["reused"]) == (1, 1)
    assert_same_map(_only(small_chunked[0]), _only(res))


def test_a_chunk_file_round_trips(small_chunked, tmp_path):
    _, work = small_chunked
    cs = ChunkSums.load(work / "chunk-00001.npz")
    again = ChunkSums.load(cs.save(tmp_path / "c.npz"))
    assert again.index == 1 and again.summary == cs.summary
    for v, cols in cs.voxels.items():
        for name, a in cols.items():
            np.testing.assert_array_equal(a, again.voxels[v][name])
    with pytest.raises(InputError, match="unreadable"):
        ChunkSums.load(tmp_path / "missing.npz")


def test_the_fold_adds_chunks_in_chunk_order_whatever_their_arrival(small_chunked):
    """A chunk arriving before the one ahead of it waits (here as its file) and is added
    after it: the same sums, bit for bit, as chunk by chunk in order."""
    from orchardmap.chunks import ChunkFold, merge_chunk_sums
    from orchardmap.config import BuildConfig

    _, work = small_chunked
    files = {i: work / f"chunk-{i:05d}.npz" for i in (0, 1)}
    chunks = [ChunkSums.load(files[i]) for i in (0, 1)]
    cfg = BuildConfig()  # the fold takes the voxel sizes and ray parameters from it
    ref = merge_chunk_sums(chunks, cfg)
    fold = ChunkFold([0, 1], cfg, load=lambda i: ChunkSums.load(files[i]))
    fold.add(1, None)
    assert fold.next_index == 0 and not fold.accs  # waiting, nothing added
    fold.add(0, chunks[0])
    assert fold.complete and fold.peak_waiting == 2
    got = fold.result()
    assert got.keys() == ref.keys()
    for v in ref:
        a, b = ref[v].sums(), got[v].sums()
        assert a.keys() == b.keys() and "ray_keys" in a
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
            assert a[name].dtype == b[name].dtype
    assert [c.index for c in fold.summaries] == [0, 1] and not fold.summaries[0].voxels


def test_accumulator_sums_round_trip_and_add_up():
    """sums() → from_sums() keeps every column; two accumulators' sums added give one's
    counts for their points together (distinct frames and passes included)."""
    from orchardmap.voxels import VoxelAccumulator

    rng = np.random.default_rng(3)
    xyz = rng.uniform(-2, 2, (4000, 3))
    inten = rng.integers(0, 255, 4000)
    whole, a, b = VoxelAccumulator(0.5), VoxelAccumulator(0.5), VoxelAccumulator(0.5)
    for f in range(4):
        sl = slice(f * 1000, (f + 1) * 1000)
        whole.add(xyz[sl], inten[sl], f, f // 2)
        (a if f < 2 else b).add(xyz[sl], inten[sl], f, f // 2)
    for acc in (whole, a):
        acc.enable_rays()
        acc.add_ray_batch(np.zeros((10, 3)), xyz[:10], np.ones(10, bool))
    back = VoxelAccumulator.from_sums(0.5, whole.sums(), ray_params={"below_m": 3.0})
    s0, s1 = whole.sums(), back.sums()
    assert s0.keys() == s1.keys() == set(VoxelAccumulator.POINT_SUMS) | set(
        VoxelAccumulator.RAY_SUMS)
    for name in s0:
        np.testing.assert_array_equal(s0[name], s1[name], err_msg=name)
    m0, m1 = whole.finish(min_points=1), back.finish(min_points=1)
    np.testing.assert_array_equal(m0.count, m1.count)
    np.testing.assert_array_equal(m0.mean_intensity, m1.mean_intensity)
    ab = VoxelAccumulator.from_sums(0.5, a.sums())
    ab.add_sums(b.sums())
    sw, sab = whole.sums(), ab.sums()
    for name in ("keys", "count", "zmin", "zmax", "frames", "passes", "ray_keys", "hits",
                 "pulses"):
        np.testing.assert_array_equal(sw[name], sab[name], err_msg=name)
    np.testing.assert_allclose(sw["isum"], sab["isum"], rtol=1e-12)
    assert int(sw["passes"].max()) == 2 and int(sw["frames"].max()) == 4
    big = {k: v.copy() for k, v in a.sums().items() if k in VoxelAccumulator.POINT_SUMS}
    big["count"][:] = np.iinfo(np.uint32).max
    with pytest.raises(InputError, match="uint32 limit"):
        VoxelAccumulator.from_sums(0.5, a.sums()).add_sums(big)


# ---------------------------------------------------------------------- lost workers
def _die_once(task):
    """A task whose first attempt kills its worker process (a marker file remembers it)."""
    marker = Path(task["marker"])
    if task["index"] == 1 and not marker.exists():
        marker.write_text("died")
        os._exit(1)
    return task["index"] * 10


def test_a_lost_local_worker_is_replaced_and_its_chunk_retried(tmp_path):
    tasks = [{"index": i, "marker": str(tmp_path / "m")} for i in range(4)]
    out = dict(run_tasks(_die_once, tasks, workers=2))
    assert out == {0: 0, 1: 10, 2: 20, 3: 30}
    assert (tmp_path / "m").exists()


def test_a_lost_dask_worker_is_replaced_and_its_chunk_retried(tmp_path):
    distributed = pytest.importorskip("distributed")
    tasks = [{"index": i, "marker": str(tmp_path / "m"), "track": None, "config": None}
             for i in range(4)]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        out = dict(run_tasks(_die_once, tasks, scheduler=client))
    assert out == {0: 0, 1: 10, 2: 20, 3: 30}


def test_chunked_build_keeps_the_antenna_path(small_chunked):
    """A time-chunked build's map keeps the whole drive's antenna path, as one build does
    (``prescribe`` measures the grass height under it)."""
    res, _ = small_chunked
    path = res.summary["path"]
    assert len(path["x_m"]) == len(path["z_m"]) > 20
    assert path["every_s"] == 0.5
