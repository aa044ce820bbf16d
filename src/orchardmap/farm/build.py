"""A farm build: several drives → blocks → one map per block and voxel size, and blocks.gpkg.

Stages, top to bottom (:func:`build_farm`):

1. ``read_tracks``: every drive's GNSS track in ENU at one farm origin (the earliest drive's
   first fix); a drive that cannot be read is reported and left out.
2. ``find_blocks`` (:mod:`orchardmap.farm.blocks`): blocks from the straight passes, or the
   polygons of ``--blocks``; each with a row bearing, an origin and per drive its time windows.
3. ``build_parts``: each drive's part of each block by :func:`orchardmap.build.run_build` with
   the block's grid (``georef.origin``, ``row_angle.row_angle_deg``) and the drive's windows
   (``time_windows_s``), saved under ``farm/.work/<block>/<drive>/`` with the drive's name
   and date in the map metadata. A part that fails is reported; the rest build. With
   ``workers`` > 1 (or a Dask ``scheduler``) the parts are tasks of the chunk executor
   (:func:`orchardmap.parallel.run_tasks`: a spawn pool, a lost worker's part retried), each
   built as in one process, so the maps are the same bytes.
4. ``merge_parts``: per block and voxel size the parts' sums (:mod:`orchardmap.farm.merge`,
   the same function ``orchardmap merge`` uses, so building drives together or separately and
   merging gives the same map) → ``farm/<block>/map_<voxel>.parquet``, tiled
   (:mod:`orchardmap.tiles`) when it has more than ``tile_threshold`` rows.
5. ``write_blocks``: ``farm/blocks.gpkg`` (layer ``blocks``: outline, bearing, origin, voxel
   sizes, drives, dates) and ``farm/farm.json`` (the summary).
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError, OrchardmapError
from orchardmap.farm.blocks import Block, BlockParams, DriveTrack, find_blocks, read_blocks_file
from orchardmap.farm.drives import drive_names, read_track, resolve_drives

log = logging.getLogger(__name__)

#: Where the parts of the blocks are kept until merged (inside the build's ``.work``).
WORK_DIR = Path(".work") / "blocks"
#: Frames per second of an RS-16 at 600 rpm (the progress bar's estimate of a window's work).
FRAMES_PER_S = 10.0


@dataclass
class FarmResult:
    """What :func:`build_farm` made: the summary (``farm.json``) and the map paths
    ``{block: {voxel_m: path}}``."""

    summary: dict
    maps: dict[str, dict[float, Path]] = field(default_factory=dict)


def voxel_file_name(voxel_m: float) -> str:
    """``map_0.10.parquet`` for 0.1 m (the single-drive build's naming of several sizes)."""
    from orchardmap.build import map_path_for

    return map_path_for(Path("map.parquet"), voxel_m, True).name


def read_tracks(paths: list[Path], names: list[str], cfg, failed: list[dict]):
    """The readable drives' tracks at one farm origin, in time order."""
    first = []
    for p, n in zip(paths, names, strict=True):
        try:
            first.append(read_track(p, n, cfg))
        except (OrchardmapError, OSError, ValueError) as exc:
            failed.append({"drive": n, "path": str(p), "stage": "read", "error": str(exc)})
    if not first:
        return [], None
    first.sort(key=lambda t: float(t.time_s[0]))
    origin = first[0].origin
    tracks = [first[0]]
    for tr in first[1:]:
        tracks.append(read_track(tr.path, tr.name, cfg, origin, tr.track))
    return tracks, origin


def _block_config(cfg, blk: Block):
    c = cfg.model_copy(deep=True)
    c.georef.origin = dict(blk.origin)
    c.row_angle.row_angle_deg = float(blk.row_angle_deg)
    return c


def _part_dir(outdir: Path, blk: Block, tr: DriveTrack) -> Path:
    return outdir / WORK_DIR / blk.name / tr.name


def build_part(tr: DriveTrack, blk: Block, cfg, windows, out: Path, *, truth_dir=None,
               progress=None) -> dict:
    """One drive's part of one block: maps saved into ``out`` with the drive in their
    metadata. Returns the build summary."""
    from orchardmap.build import run_build

    bc = _block_config(cfg, blk)
    res = run_build(tr.path, config=bc, time_windows_s=windows, gnss_track=tr.track,
                    truth_dir=truth_dir, progress=progress)
    out.mkdir(parents=True, exist_ok=True)
    drive = {"name": tr.name, "date": tr.date, "path": str(tr.path),
             "windows_s": [[float(a), float(b)] for a, b in windows]}
    for v, m in res.maps.items():
        drive["input_sha256"] = m.input_sha256
        m.extra = dict(m.extra or {}, block=blk.name, drives=[dict(drive)])
        m.save(out / voxel_file_name(v))
    (out / "summary.json").write_text(json.dumps(res.summary, indent=1, default=str) + "\n")
    return res.summary


def _track_task(tr: DriveTrack) -> dict:
    """A drive's track as plain values (the GNSS track already read, so a worker process
    does not read it again)."""
    return {k: getattr(tr, k) for k in (
        "name", "path", "time_s", "enu_m", "heading_deg", "speed_m_s", "lat_deg", "lon_deg",
        "h_m", "date", "origin", "track")}


def _part_task(index: int, track: dict, blk: Block, config: dict, windows, out: Path) -> dict:
    """A part as a task of :func:`orchardmap.parallel.run_tasks`: ``track`` of
    :func:`_track_task` and ``config`` (``BuildConfig.to_json_dict``), the same objects for
    every part that shares them (a Dask cluster receives each once)."""
    return {"index": index, "track": track, "block": blk, "config": config,
            "windows": [list(w) for w in windows], "out": str(out)}


def _tasks_key(jobs: list[dict]) -> str:
    """What the parts' results depend on, hashed: their Dask task names, so that two farm
    builds on one cluster never take each other's results."""
    import hashlib

    src = json.dumps([{"drive": str(j["track"]["path"]), "block": j["block"].name,
                       "origin": j["block"].origin, "bearing": j["block"].row_angle_deg,
                       "windows": j["windows"], "out": j["out"], "config": j["config"]}
                      for j in jobs], sort_keys=True, default=str)
    return hashlib.sha256(src.encode()).hexdigest()[:16]


def build_part_task(task: dict) -> dict:
    """Build the part ``task`` (:func:`_part_task`) in this process: its summary."""
    from orchardmap.config import BuildConfig

    tr = DriveTrack(**task["track"])
    cfg = BuildConfig.model_validate(task["config"])
    return build_part(tr, task["block"], cfg, [tuple(w) for w in task["windows"]],
                      Path(task["out"]))


def merge_parts(parts: list[Path], voxel_m: float, out: Path, block: str,
                tile_threshold: int | None = None, newer_replaces: bool = False) -> Path:
    """The block's map of one voxel size from its parts' files (see :func:`merge_files`)."""
    from orchardmap.farm.merge import merge_block_maps
    from orchardmap.tiles import merge_tiled, save_map
    from orchardmap.voxels import read_map_meta

    files = [p / voxel_file_name(voxel_m) for p in parts]
    rows = sum(int(read_map_meta(f).get("voxels") or 0) for f in files)
    if tile_threshold is not None and rows > tile_threshold:
        return merge_tiled(files, out, lambda ms: merge_block_maps(
            ms, newer_replaces=newer_replaces, block=block))
    from orchardmap.voxels import VoxelMap

    maps = [VoxelMap.load(f) for f in files]
    merged = merge_block_maps(maps, [str(f) for f in files], newer_replaces=newer_replaces,
                              block=block)
    return save_map(merged, out, tile_threshold)


def write_blocks_gpkg(path: Path, blocks: list[Block], tracks: list[DriveTrack],
                      voxel_sizes: list[float], built: dict[str, list[str]]) -> Path:
    """``blocks.gpkg``, layer ``blocks``: one polygon per block (WGS-84) with ``name``,
    ``bearing_deg``, ``origin_lat``, ``origin_lon``, ``origin_h``, ``voxel_m`` (sizes, comma
    separated), ``drives``, ``dates`` (of the drives built into it), ``passes``, ``source``
    (found | given) and ``warning``."""
    import shapely

    from orchardmap.export.gis import write_gpkg

    geoms = [shapely.Polygon(b.outline_lonlat) for b in blocks]
    names = [b.name for b in blocks]
    drv = [[tracks[d].name for d in sorted(b.windows) if tracks[d].name in built.get(b.name, [])]
           for b in blocks]
    dates = [sorted({tracks[d].date for d in sorted(b.windows)
                     if tracks[d].name in built.get(b.name, [])}) for b in blocks]
    cols = {
        "name": np.array(names, object),
        "bearing_deg": np.array([b.row_angle_deg for b in blocks], float),
        "origin_lat": np.array([b.origin["lat"] for b in blocks], float),
        "origin_lon": np.array([b.origin["lon"] for b in blocks], float),
        "origin_h": np.array([b.origin["h"] for b in blocks], float),
        "voxel_m": np.array([",".join(f"{v:g}" for v in voxel_sizes)] * len(blocks), object),
        "drives": np.array([",".join(x) for x in drv], object),
        "dates": np.array([",".join(x) for x in dates], object),
        "passes": np.array([b.passes for b in blocks], np.int64),
        "source": np.array([b.source for b in blocks], object),
        "warning": np.array(["; ".join(b.warnings) for b in blocks], object),
    }
    return write_gpkg(path, {"blocks": (geoms, cols)}, geometry_types={"blocks": "Polygon"})


def build_farm(drives, outdir: str | Path, *, config=None, blocks_file=None,
               block_params: BlockParams | None = None, tile_threshold: int | None = None,
               truth=None, progress: Callable[[dict], None] | None = None,
               keep_work: bool = False, workers: int = 1, scheduler=None) -> FarmResult:
    """Build every block of the farm the ``drives`` (files, folders, globs) scanned.

    Parameters
    ----------
    config : BuildConfig, optional
        Every drive's settings; each block replaces ``georef.origin`` and
        ``row_angle.row_angle_deg`` with its own.
    blocks_file : path, optional
        Block polygons (GeoPackage / GeoJSON); a ``blocks.gpkg`` of an earlier farm build
        also fixes each block's origin and bearing, so its maps merge with this build's.
    tile_threshold : int, optional
        A block map of more rows than this is written as a tiled dataset.
    truth : path, optional
        A simulated farm folder (``orchardmap simulate DIR --preset farm``): each drive's
        part is scored against ``truth/<drive>`` (ground split, tree positions).
    progress : callable, optional
        Called with ``{done, total, parts_done, parts_failed, parts, what}`` (frames as the
        unit of ``done``/``total``).
    workers : int
        Local worker processes building parts side by side (1: one after the other in this
        process, the only way with ``truth``).
    scheduler : str or distributed.Client, optional
        A Dask scheduler: the parts are built there (the workers must see ``outdir`` and the
        drives at the same paths).

    Raises
    ------
    InputError
        No drive could be read, or no block was found.
    """
    from orchardmap.config import BuildConfig

    cfg = config or BuildConfig()
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(f"-o {outdir}: a farm build writes a folder, and this is a file")
    paths = resolve_drives(list(drives))
    names = drive_names(paths)
    failed: list[dict] = []
    tracks, origin = read_tracks(paths, names, cfg, failed)
    if not tracks:
        raise InputError("no drive could be read: " + "; ".join(
            f"{f['drive']}: {f['error']}" for f in failed))
    given = read_blocks_file(blocks_file) if blocks_file is not None else None
    if block_params is None:
        ra = cfg.row_angle
        block_params = BlockParams(row_angle_method=ra.method, bin_deg=ra.bin_deg,
                                   refine_halfwidth_deg=ra.refine_halfwidth_deg)
    blocks, warnings = find_blocks(tracks, origin, block_params, given)
    for w in warnings:
        log.warning(w)
    if not blocks:
        raise InputError("no block found: no drive has straight passes side by side")
    outdir.mkdir(parents=True, exist_ok=True)
    sizes = [float(v) for v in cfg.voxels.voxel_m]
    tasks = [(blk, d) for blk in blocks for d in sorted(blk.windows)]
    est = [max(1, int(sum(b - a for a, b in blk.windows[d]) * FRAMES_PER_S)) for blk, d in tasks]
    state = {"done": 0, "total": int(sum(est)), "parts_done": 0, "parts_failed": 0,
             "parts": len(tasks), "what": ""}

    def report():
        if progress is not None:
            progress(dict(state))

    built: dict[str, list[str]] = {}
    part_dirs: dict[str, list[Path]] = {}
    summaries: dict[str, dict] = {}
    def count(out) -> None:
        state["parts_failed" if isinstance(out, BaseException) else "parts_done"] += 1

    def record(k: int, out) -> None:
        blk, d = tasks[k]
        tr = tracks[d]
        if isinstance(out, BaseException):
            failed.append({"drive": tr.name, "path": str(tr.path), "block": blk.name,
                           "stage": "build", "error": str(out)})
            log.warning("%s in %s: %s", tr.name, blk.name, out)
        else:
            built.setdefault(blk.name, []).append(tr.name)
            part_dirs.setdefault(blk.name, []).append(_part_dir(outdir, blk, tr))
            summaries[f"{blk.name}/{tr.name}"] = _part_summary(out)

    if (workers > 1 or scheduler is not None) and truth is None and len(tasks) > 1:
        from orchardmap.parallel import run_tasks

        plain = {d: _track_task(tracks[d]) for d in sorted({d for _, d in tasks})}
        config = cfg.to_json_dict()
        jobs = [_part_task(k, plain[d], blk, config, blk.windows[d],
                           _part_dir(outdir, blk, tracks[d]))
                for k, (blk, d) in enumerate(tasks)]
        where = "a Dask cluster" if scheduler is not None else f"{workers} workers"
        state["what"] = f"{len(jobs)} parts on {where}"
        report()
        results = {}
        # the parts end in any order; they are recorded, and so merged, in task order
        for k, out in run_tasks(build_part_task, jobs, workers=workers, scheduler=scheduler,
                                key_prefix=f"orchardmap-farm-{_tasks_key(jobs)}"):
            results[k] = out
            state["done"] += est[k]
            count(out)
            report()
        for k in sorted(results):  # in task order, as one process records them
            record(k, results[k])
        report()
    else:
        for k, ((blk, d), n_est) in enumerate(zip(tasks, est, strict=True)):
            tr = tracks[d]
            state["what"] = f"{blk.name} / {tr.name}"
            base = state["done"]
            report()

            def step(n, _b, base=base, n_est=n_est):
                state["done"] = base + min(int(n), n_est)
                report()

            tdir = None if truth is None else Path(truth) / tr.name
            try:
                out = build_part(tr, blk, cfg, blk.windows[d], _part_dir(outdir, blk, tr),
                                 truth_dir=tdir, progress=step)
            except (OrchardmapError, OSError, ValueError) as exc:
                out = exc
            count(out)
            record(k, out)
            state["done"] = base + n_est
            report()
    maps: dict[str, dict[float, Path]] = {}
    for blk in blocks:
        if blk.name not in part_dirs:
            continue
        maps[blk.name] = {}
        for v in sizes:
            p = merge_parts(part_dirs[blk.name], v, outdir / blk.name / voxel_file_name(v),
                            blk.name, tile_threshold)
            maps[blk.name][v] = p
    write_blocks_gpkg(outdir / "blocks.gpkg", blocks, tracks, sizes, built)
    summary = {
        "format": "orchardmap-farm-build", "origin": list(origin),
        "drives": [{"name": t.name, "path": str(t.path), "date": t.date,
                    "start_s": float(t.time_s[0]), "end_s": float(t.time_s[-1])}
                   for t in tracks],
        "blocks": [{"name": b.name, "row_angle_deg": b.row_angle_deg, "origin": b.origin,
                    "source": b.source, "passes": b.passes,
                    "drives": {tracks[d].name: [[float(a), float(c)] for a, c in w]
                               for d, w in sorted(b.windows.items())},
                    "built": built.get(b.name, []), "warnings": b.warnings,
                    "maps": {f"{v:g}": str(p) for v, p in maps.get(b.name, {}).items()}}
                   for b in blocks],
        "parts": summaries, "failed": failed, "warnings": warnings,
        "voxel_m": sizes, "tile_threshold": tile_threshold,
    }
    (outdir / "farm.json").write_text(json.dumps(summary, indent=1, default=str) + "\n")
    if not keep_work:
        shutil.rmtree(outdir / WORK_DIR, ignore_errors=True)
        if (outdir / ".work").is_dir() and not any((outdir / ".work").iterdir()):
            (outdir / ".work").rmdir()
    return FarmResult(summary, maps)


def _part_summary(s: dict) -> dict:
    """The figures of a part's build summary a farm summary keeps."""
    out = {"frames_used": s.get("frames", {}).get("used"),
           "points_kept": s.get("points", {}).get("kept"),
           "row_angle_deg": s.get("row_angle_deg")}
    if "truth" in s:
        t = s["truth"]
        out["truth"] = {k: t.get(k) for k in ("tree_position", "row_angle_error_deg")
                        if k in t}
        if "ground" in t:
            out["truth"]["ground_f1"] = t["ground"].get("f1")
    mem = s.get("time", {}).get("peak_rss_mb") or s.get("memory")
    if mem is not None:
        out["memory"] = mem
    return out
