"""Time chunks of a drive: each built on its own (any process, any machine), merged by sums.

A drive is cut into windows of :data:`CHUNK_S` seconds of GNSS time, counted from the first
usable epoch (the first window open to the past, the last to the future), whatever runs them:
one process, local worker processes or a Dask cluster build the same chunks. Before cutting,
the drive-wide steps run once (:func:`plan_drive`): the GNSS track, the trajectory, the row
angle and the origin, which every chunk then takes as given, so all chunks share one grid
and one set of passes. A chunk (:func:`build_chunk`) is :func:`orchardmap.build.
accumulate_drive` over its window (with the warm-up frames before it that the ground tracker
and the attitude smoother need) and hands back its sums (:class:`ChunkSums`): per voxel size
the point sums (count, intensity sum, z range, distinct frames and passes) and the ray sums
(hits, pulses, path lengths), and the terrain grid's counts and µm sums.

Merging (:func:`merge_chunk_sums`) adds the sums voxel by voxel in chunk order. Counts,
intensity sums (integers held exactly in float64), z extremes and the terrain grid's integer
sums are exact in any order; the ray path lengths are float64 sums, which are added in the
fixed chunk order so that every executor gives the same bits (results arrive in any order and
are sorted first). Distinct frames and passes are counted per chunk and added, as
:func:`orchardmap.voxels.merge_maps` adds drives: a pass that crosses a chunk boundary counts
once in each chunk for a voxel seen on both sides of it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchardmap.config import BuildConfig, OriginConfig
from orchardmap.errors import InputError

__all__ = [
    "CHUNK_S",
    "Chunk",
    "ChunkSums",
    "DrivePlan",
    "build_chunk",
    "merge_chunk_sums",
    "plan_drive",
]

#: default chunk length, seconds of GNSS time (independent of the number of workers)
CHUNK_S = 60.0
#: points each pass direction's self-check sampler keeps (run_build's ``two_pass_sample``)
TWO_PASS_SAMPLE = 100_000

# counters of a chunk's summary that add up to the drive's
_SUM_KEYS = {
    "frames": ("used",),
    "points": ("in", "in_range", "kept", "ground", "canopy"),
}


@dataclass(frozen=True)
class Chunk:
    """One time window ``[t0_s, t1_s)`` of a drive (UTC seconds; ±inf at the ends)."""

    index: int
    t0_s: float
    t1_s: float

    def to_dict(self) -> dict:
        return {"index": self.index, "t0_s": _finite(self.t0_s), "t1_s": _finite(self.t1_s)}


@dataclass
class DrivePlan:
    """A drive's drive-wide steps, done once: the chunks and what every chunk shares."""

    scan_path: Path
    nmea_path: Path | None
    config: BuildConfig  # origin and row angle fixed
    chunks: list[Chunk]
    track: Any  # GnssTrack, read once and handed to every chunk
    geometry: dict  # row angle (as estimated), origin, passes: the drive's summary entries
    input_sha256: str
    key: str  # what the chunk results depend on (input, configuration, windows, version)
    truth_dir: Path | None = None  # a simulated drive's folder: the chunks score against it

    def task(self, chunk: Chunk) -> dict:
        """The arguments of :func:`build_chunk` for one chunk (picklable)."""
        return {"scan_path": str(self.scan_path),
                "nmea_path": None if self.nmea_path is None else str(self.nmea_path),
                "config": self.config, "track": self.track,
                "window": (chunk.t0_s, chunk.t1_s), "index": chunk.index,
                "truth_dir": None if self.truth_dir is None else str(self.truth_dir)}


def _finite(x: float):
    return x if math.isfinite(x) else None


def chunk_windows(t_lo_s: float, t_hi_s: float, chunk_s: float = CHUNK_S) -> list[Chunk]:
    """Windows of ``chunk_s`` from ``t_lo_s``; the first open to the past, the last to the
    future, so every firing falls in exactly one.

    >>> [(c.t0_s, c.t1_s) for c in chunk_windows(0.0, 130.0, 60.0)]
    [(-inf, 60.0), (60.0, 120.0), (120.0, inf)]
    >>> len(chunk_windows(0.0, 20.0, 60.0))
    1
    """
    if not (chunk_s > 0 and math.isfinite(chunk_s)):
        raise InputError(f"chunk length must be a positive number of seconds; got {chunk_s}")
    n = max(1, math.ceil((t_hi_s - t_lo_s) / chunk_s)) if math.isfinite(t_hi_s - t_lo_s) else 1
    edges = [-math.inf] + [t_lo_s + chunk_s * i for i in range(1, n)] + [math.inf]
    return [Chunk(i, edges[i], edges[i + 1]) for i in range(n)]


def plan_drive(scan_path, config: BuildConfig | None = None, *, nmea_path=None,
               chunk_s: float = CHUNK_S, truth_dir=None) -> DrivePlan:
    """The drive-wide steps: GNSS track → trajectory → row angle, origin, passes → chunks.

    The returned plan's configuration gives the origin and the row angle explicitly, so every
    chunk (and every later build that should share the grid) uses them.
    """
    from orchardmap import __version__
    from orchardmap.build import (
        _check_grid_extent,
        antenna_path_summary,
        input_sha256,
        make_trajectory,
        prepare_geometry,
    )
    from orchardmap.io.scan import open_scan

    cfg = config or BuildConfig()
    scan = open_scan(scan_path, nmea_path=nmea_path, sensor=cfg.decode.sensor)
    track = scan.read_track()
    traj = make_trajectory(track, cfg)
    geo = prepare_geometry(traj, cfg)
    _check_grid_extent(geo.traj, cfg)
    o = traj.origin
    fixed = cfg.model_copy(deep=True)
    if cfg.georef.origin is None:
        fixed.georef.origin = OriginConfig(lat=float(o[0]), lon=float(o[1]), h=float(o[2]))
    fixed.row_angle.row_angle_deg = float(geo.row.row_angle_deg)
    t_lo, t_hi = traj.time_range_s
    chunks = chunk_windows(float(t_lo), float(t_hi), chunk_s)
    geometry = {
        "row_angle": dict(geo.row.to_dict(), alternative=None if geo.row_alternative is None
                          else geo.row_alternative.to_dict()),
        "row_angle_deg": float(geo.row.row_angle_deg),
        "origin": {"lat": o[0], "lon": o[1], "h": o[2]},
        "passes": geo.passes.summary(),
        "path": antenna_path_summary(geo.traj, float(geo.row.row_angle_deg)),
        "gnss": dict(traj.stats, heading_source=traj.heading_source),
    }
    sha = input_sha256(scan_path)
    nmea_sha = None if nmea_path is None else input_sha256(nmea_path)
    key_src = json.dumps({"input": sha, "nmea": nmea_sha, "config": fixed.to_json_dict(),
                          "chunks": [c.to_dict() for c in chunks],
                          "truth": None if truth_dir is None else str(Path(truth_dir).resolve()),
                          "version": __version__}, sort_keys=True, default=str)
    key = hashlib.sha256(key_src.encode()).hexdigest()[:16]
    return DrivePlan(Path(scan_path), None if nmea_path is None else Path(nmea_path), fixed,
                     chunks, track, geometry, sha, key,
                     None if truth_dir is None else Path(truth_dir))


# ---------------------------------------------------------------------- one chunk
@dataclass
class ChunkSums:
    """A chunk's sums: per voxel size ``{name: array}`` (point and ray sums, sorted keys),
    the terrain grid (or None) and the chunk's summary."""

    index: int
    voxels: dict[float, dict[str, np.ndarray]]
    terrain: Any
    summary: dict
    stats: dict[float, dict] = field(default_factory=dict)
    #: the self-checks' sums (:func:`check_arrays`)
    checks: dict[str, np.ndarray] = field(default_factory=dict)

    # ---- files (the build's .work/ folder): one .npz per chunk, written atomically
    def save(self, path: Path) -> Path:
        arrays: dict[str, np.ndarray] = {}
        for j, (_v, cols) in enumerate(sorted(self.voxels.items())):
            for name, a in cols.items():
                arrays[f"v{j}__{name}"] = a
        meta = {"index": self.index, "voxel_m": sorted(self.voxels), "summary": self.summary,
                "stats": {f"{v!r}": s for v, s in self.stats.items()}}
        for name, a in self.checks.items():
            arrays[f"c__{name}"] = a
        arrays["meta_json"] = np.frombuffer(json.dumps(meta, default=str).encode(), np.uint8)
        if self.terrain is not None:
            arrays["terrain"] = np.frombuffer(self.terrain.to_bytes(), np.uint8)
        path = Path(path)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        with tmp.open("wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: Path) -> ChunkSums:
        """Read a chunk file; :class:`InputError` naming it when it is damaged."""
        from orchardmap.terrain import TerrainGrid

        try:
            with np.load(Path(path), allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
            meta = json.loads(bytes(data.pop("meta_json")).decode())
            terrain = data.pop("terrain", None)
            checks = {k[3:]: data.pop(k) for k in [k for k in data if k.startswith("c__")]}
            voxels: dict[float, dict[str, np.ndarray]] = {}
            for j, v in enumerate(meta["voxel_m"]):
                pre = f"v{j}__"
                voxels[float(v)] = {k[len(pre):]: a for k, a in data.items() if k.startswith(pre)}
            stats = {float(k): s for k, s in meta.get("stats", {}).items()}
            return cls(int(meta["index"]), voxels,
                       None if terrain is None else TerrainGrid.from_bytes(bytes(terrain)),
                       meta["summary"], stats, checks)
        except (OSError, ValueError, KeyError, EOFError, json.JSONDecodeError) as exc:
            raise InputError(f"chunk result {path} is unreadable ({exc})") from None
        except Exception as exc:  # zipfile.BadZipFile and the like
            raise InputError(f"chunk result {path} is unreadable ({exc})") from None


def accumulator_sums(acc) -> tuple[dict[str, np.ndarray], dict]:
    """A :class:`~orchardmap.voxels.VoxelAccumulator`'s sums (:meth:`~orchardmap.voxels.
    VoxelAccumulator.sums`) and its counters."""
    stats = {"voxels": dict(acc.stats)}
    if acc.rays is not None:
        stats["rays"] = dict(acc.rays.stats)
    return acc.sums(), stats


_GROUND_SCORE = ("tp", "fp", "fn", "tn", "unlabelled", "weeds", "weed_as_ground")


def check_arrays(checks) -> dict[str, np.ndarray]:
    """A :class:`~orchardmap.build.SelfCheckSums` as arrays: each pass direction's sample
    (``two_pass_{1,-1}_{pts,h,threshold}``), and with a truth the ground split's counts
    (``ground_score``, in :data:`_GROUND_SCORE` order) and the trunk sums
    (``tree_sums`` (T, 8), ``tree_n`` (T,))."""
    out: dict[str, np.ndarray] = {}
    for side, smp in checks.samplers.items():
        pts, h, thr = smp.sample()
        out[f"two_pass_{side}_pts"] = np.ascontiguousarray(pts, np.float32)
        out[f"two_pass_{side}_h"] = np.ascontiguousarray(h, np.float64)
        out[f"two_pass_{side}_threshold"] = np.array(thr, np.float64)
    if checks.ground_score is not None:
        out["ground_score"] = np.array([getattr(checks.ground_score, k) for k in _GROUND_SCORE],
                                       np.int64)
    if checks.trees is not None:
        out["tree_sums"] = np.ascontiguousarray(checks.trees.sums, np.float64)
        out["tree_n"] = np.ascontiguousarray(checks.trees.n, np.int64)
    return out


def build_chunk(task: dict) -> ChunkSums:
    """Build one chunk (the task of :meth:`DrivePlan.task`): its sums. One thread per
    numeric library (:func:`orchardmap.threads.single_threaded`) whatever the executor: a
    build scales by running chunks side by side, one per core."""
    begin_unix = time.time()
    cpu_before = process_cpu_s()
    from orchardmap.build import accumulate_drive
    from orchardmap.threads import single_threaded

    with single_threaded():
        sums = accumulate_drive(task["scan_path"], config=task["config"],
                                nmea_path=task["nmea_path"], time_windows_s=[task["window"]],
                                gnss_track=task["track"], truth_dir=task.get("truth_dir"),
                                points_path=task.get("points_path"))
    voxels, stats = {}, {}
    for v, acc in sums.accs.items():
        voxels[float(v)], stats[float(v)] = accumulator_sums(acc)
    summary = {k: sums.summary.get(k) for k in ("frames", "points", "ground", "rays", "clock",
                                                 "attitude", "decoder", "decoder_stats",
                                                 "lidar_time_range_s", "time")}
    summary["ray_params"] = sums.ray_params
    summary["points_file"] = sums.points_file
    # where and when it ran (the build's timeline, parallel.timeline_summary); the worker's
    # CPU before this chunk is its start-up (imports, kernels) when it is its first
    import resource

    summary["worker"] = {"pid": os.getpid(), "begin_unix": begin_unix, "end_unix": time.time(),
                         "cpu_before_s": round(cpu_before, 3),
                         "cpu_s": round(process_cpu_s() - cpu_before, 3),
                         "max_rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}
    return ChunkSums(int(task["index"]), voxels, sums.terrain, summary, stats,
                     check_arrays(sums.checks))


def warm_up() -> None:
    """Import what building a chunk imports and load the ray walk's compiled kernel (the C
    extension, or numba's disk cache without it), so that a worker process's first chunk
    costs what its others do (a local pool's fork server calls it once, before it forks the
    workers). Best effort: whatever fails here is loaded by the first chunk, as without it."""
    import importlib

    try:
        for name in ("orchardmap.build", "orchardmap.ground", "orchardmap.io.scan",
                     "orchardmap.sensors.rs16", "orchardmap.sensors.vlp16",
                     "orchardmap.sensors.helios16p", "orchardmap.terrain", "orchardmap.voxels",
                     "orchardmap.rays", "pyarrow", "pykdtree.kdtree", "threadpoolctl"):
            importlib.import_module(name)
        from orchardmap.rays import RaySums

        RaySums(0.25).add_timed(np.zeros(1), 0.0, 1.0, np.zeros((2, 3)), np.ones((1, 3)),
                                np.ones(1, bool))
    except Exception:  # noqa: BLE001 - only a head start; the chunk loads what it needs
        pass


def process_cpu_s() -> float:
    """CPU seconds (user + system, every thread) this process has used."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# ---------------------------------------------------------------------- merge
class ChunkFold:
    """The drive's sums, each chunk added as it arrives, in chunk order: a chunk that
    arrives before those ahead of it waits (in memory, or as its file in the work folder
    when ``load`` reads it back), and is added, then dropped, once they are in. The
    coordinating process so holds the map's sums and the waiting chunks, not every chunk;
    the fixed order makes the float sums the same bits whatever the executor.

    Parameters
    ----------
    order : list of int
        The chunk indices, in the order they are added.
    cfg : BuildConfig
        The plan's configuration (voxel sizes and ray parameters).
    load : callable, optional
        ``load(index) -> ChunkSums`` for a chunk handed in as ``None`` (its file).
    then : callable, optional
        Called with each chunk after its sums are added (in chunk order).
    """

    def __init__(self, order: list[int], cfg: BuildConfig,
                 load: Callable[[int], ChunkSums] | None = None,
                 then: Callable[[ChunkSums], None] | None = None) -> None:
        self.cfg = cfg
        self.accs: dict[float, Any] = {}
        self.terrain = None
        self.summaries: list[ChunkSums] = []  # each chunk's summary and counters (no sums)
        self._order = list(order)
        self._next = 0
        self._waiting: dict[int, ChunkSums | None] = {}
        self._load = load
        self._then = then
        self.peak_waiting = 0
        from orchardmap.build import TileSampler

        self.samplers = {1: TileSampler(TWO_PASS_SAMPLE), -1: TileSampler(TWO_PASS_SAMPLE)}
        self.ground_score: np.ndarray | None = None
        self.tree_sums: np.ndarray | None = None
        self.tree_n: np.ndarray | None = None

    @property
    def next_index(self) -> int | None:
        """The chunk the fold waits for (None when complete)."""
        return None if self.complete else self._order[self._next]

    @property
    def complete(self) -> bool:
        return self._next == len(self._order)

    def add(self, index: int, chunk: ChunkSums | None) -> None:
        """Hand in chunk ``index`` (``None``: read it with ``load`` when its turn comes)."""
        self._waiting[index] = chunk
        self.peak_waiting = max(self.peak_waiting, len(self._waiting))
        while self._next < len(self._order) and self._order[self._next] in self._waiting:
            i = self._order[self._next]
            c = self._waiting.pop(i)
            self._fold(c if c is not None else self._load(i))
            self._next += 1

    def _fold(self, c: ChunkSums) -> None:
        from orchardmap.voxels import VoxelAccumulator

        vc = self.cfg.voxels
        ray_params = {"below_m": vc.ray_below_m, "above_m": vc.ray_above_m,
                      "reach_m": vc.ray_reach_m}
        for v in sorted(c.voxels):
            acc = self.accs.get(v)
            if acc is None:
                acc = self.accs[v] = VoxelAccumulator(v)
            acc.add_sums(c.voxels[v], ray_params=ray_params)
            st = c.stats.get(v, {})
            for name, n in st.get("voxels", {}).items():
                acc.stats[name] = acc.stats.get(name, 0) + n
            if acc.rays is not None:
                for name, n in st.get("rays", {}).items():
                    acc.rays.stats[name] = acc.rays.stats.get(name, 0) + int(n)
        if c.terrain is not None:
            self.terrain = c.terrain if self.terrain is None else self.terrain.merge(c.terrain)
        ch = c.checks
        for side, smp in self.samplers.items():
            if f"two_pass_{side}_h" in ch:
                smp.add_sample(ch[f"two_pass_{side}_pts"], ch[f"two_pass_{side}_h"],
                               float(ch[f"two_pass_{side}_threshold"]))
        if "ground_score" in ch:
            self.ground_score = (ch["ground_score"].copy() if self.ground_score is None
                                 else self.ground_score + ch["ground_score"])
        if "tree_sums" in ch:
            if self.tree_sums is None:
                self.tree_sums, self.tree_n = ch["tree_sums"].copy(), ch["tree_n"].copy()
            else:
                self.tree_sums += ch["tree_sums"]
                self.tree_n += ch["tree_n"]
        self.summaries.append(ChunkSums(c.index, {}, None, c.summary, c.stats))
        if self._then is not None:
            self._then(c)

    def result(self) -> dict[float, Any]:
        """One accumulator per voxel size (every size of the configuration)."""
        if not self.complete:
            missing = self._order[self._next:]
            raise InputError(f"chunks not merged yet: {missing[:10]}")
        from orchardmap.voxels import VoxelAccumulator

        out = dict(self.accs)
        for v in self.cfg.voxels.voxel_m:
            out.setdefault(float(v), VoxelAccumulator(float(v)))
        return dict(sorted(out.items()))


def fold_self_checks(fold: ChunkFold, plan: DrivePlan) -> dict:
    """The summary's ``self_checks`` and, with a truth, ``truth``, from the folded sums, as
    a one-stream build computes them."""
    from orchardmap.build import tree_centroids, truth_summary, two_pass_check

    out: dict[str, Any] = {"self_checks": {"two_pass": two_pass_check(fold.samplers)}}
    if plan.truth_dir is not None:
        from orchardmap.truth import GroundScore, load_truth

        truth = load_truth(plan.truth_dir)
        gs = GroundScore()
        if fold.ground_score is not None:
            for k, n in zip(_GROUND_SCORE, fold.ground_score.tolist(), strict=True):
                setattr(gs, k, int(n))
        o = plan.geometry["origin"]
        origin = (o["lat"], o["lon"], o["h"])
        row = plan.geometry["row_angle_deg"]
        tc = tree_centroids(truth, origin, row)
        if tc is not None and fold.tree_sums is not None:
            tc.sums, tc.n = fold.tree_sums, fold.tree_n
        out["truth"] = truth_summary(truth, plan.truth_dir, gs, tc, row, origin,
                                     plan.geometry["row_angle"].get("alternative"))
    return out


def merge_chunk_sums(chunks: list[ChunkSums], cfg: BuildConfig) -> dict[float, Any]:
    """One accumulator per voxel size holding every chunk's sums, added in chunk order
    (:meth:`VoxelAccumulator.finish` then makes the map exactly as for one stream)."""
    chunks = sorted(chunks, key=lambda c: c.index)
    fold = ChunkFold([c.index for c in chunks], cfg)
    for c in chunks:
        fold.add(c.index, c)
    return fold.result()


def merge_terrain(chunks: list[ChunkSums]):
    """The chunks' terrain grids added (exact integer sums), or None."""
    grids = [c.terrain for c in sorted(chunks, key=lambda c: c.index) if c.terrain is not None]
    if not grids:
        return None
    g = grids[0]
    for other in grids[1:]:
        g = g.merge(other)
    return g


def merge_summaries(plan: DrivePlan, chunks: list[ChunkSums]) -> dict:
    """The drive's summary: the drive-wide entries of the plan and the chunks' counters
    added."""
    from collections import Counter

    from orchardmap import __version__

    chunks = sorted(chunks, key=lambda c: c.index)
    s: dict[str, Any] = {"version": __version__, "input": str(plan.scan_path),
                         "nmea": None if plan.nmea_path is None else str(plan.nmea_path)}
    frames: dict[str, Any] = {"decoded": 0, "used": 0}
    skipped: Counter[str] = Counter()
    points: dict[str, Any] = dict.fromkeys(_SUM_KEYS["points"], 0)
    dropped: Counter[str] = Counter()
    ground = {"frames": 0, "failed": 0}
    rays: Counter[str] = Counter()
    lo, hi = math.inf, -math.inf
    for c in chunks:
        cs = c.summary
        frames["used"] += cs["frames"]["used"]
        skipped.update(cs["frames"]["skipped"])
        for k in points:
            points[k] += cs["points"][k]
        dropped.update(cs["points"]["dropped"])
        ground["frames"] += cs["ground"]["frames"]
        ground["failed"] += cs["ground"]["failed"]
        if cs.get("rays", {}).get("enabled"):
            for k in ("returns", "no_return", "skipped_unknown_pose"):
                rays[k] += cs["rays"][k]
        if cs.get("lidar_time_range_s"):
            lo = min(lo, cs["lidar_time_range_s"][0])
            hi = max(hi, cs["lidar_time_range_s"][1])
    frames["decoded"] = frames["used"] + sum(skipped.values())
    frames["skipped"] = dict(skipped)
    points["dropped"] = dict(sorted(dropped.items()))
    s["frames"], s["points"] = frames, points
    s.update(plan.geometry)
    s["lidar_time_range_s"] = [lo, hi] if math.isfinite(lo) else None
    first = chunks[0].summary if chunks else {}
    for k in ("clock", "decoder", "decoder_stats"):
        if first.get(k) is not None:
            s[k] = first[k]
    s["attitude"] = {"source": (first.get("attitude") or {}).get("source")}
    s["ground"] = dict(ground, method=plan.config.ground.method)
    r0 = first.get("rays") or {"enabled": False}
    s["rays"] = dict(r0, **rays) if r0.get("enabled") else r0
    drive_s = max(hi - lo, 0.0) if math.isfinite(lo) else 0.0
    s["time"] = {"drive_seconds": round(drive_s, 3),
                 "chunk_cpu_seconds": round(sum((c.summary.get("time") or {}).get(
                     "cpu_seconds", 0.0) for c in chunks), 3)}
    return s
