"""A drive built in time chunks on local processes or a Dask cluster, resumable.

:func:`build_drive` reads like the job: plan the drive (the drive-wide steps and its chunks,
:func:`orchardmap.chunks.plan_drive`) → reuse the chunk results a killed build left in the
work folder → build the others on the executor → fold each chunk's sums into the drive's
as it arrives, in chunk order (:class:`orchardmap.chunks.ChunkFold`) → finish and save the
maps.

Executors (:func:`run_tasks`): the calling process (one worker), local worker processes
(``workers=N``, a process pool), or a Dask distributed cluster (``scheduler="tcp://HOST:PORT"``
or a ``distributed.Client``). Every executor builds the same chunks, and the merge adds them in
chunk order, so all give the same map bit for bit. A worker lost mid-chunk: a local pool is
restarted and the unfinished chunks are submitted again; Dask reschedules a lost worker's
tasks itself and retries a failed one ``retries`` times. A chunk that still fails is reported
(its error and window) while the others are built and kept for the next run.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from orchardmap.chunks import (
    CHUNK_S,
    ChunkFold,
    ChunkSums,
    DrivePlan,
    build_chunk,
    fold_self_checks,
    merge_summaries,
    plan_drive,
)
from orchardmap.config import BuildConfig
from orchardmap.errors import InputError
from orchardmap.threads import limit_process

__all__ = ["ChunkFailure", "build_drive", "default_workers", "run_tasks"]

logger = logging.getLogger(__name__)

#: called as ``progress(done, failed, total)`` whenever a chunk ends
Progress = Callable[[int, int, int], None]


class ChunkFailure(InputError):
    """Some chunks could not be built (the others were, and are kept in the work folder)."""

    def __init__(self, message: str, failures: list[dict]) -> None:
        super().__init__(message)
        self.failures = failures


def default_workers() -> int:
    """The CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


# ---------------------------------------------------------------------- executors
def run_tasks(fn: Callable[[dict], Any], tasks: list[dict], *, workers: int = 1,
              scheduler: Any = None, retries: int = 2,
              key_prefix: str = "orchardmap-chunk") -> Iterator[tuple[int, Any]]:
    """Run ``fn(task)`` for every task; yields ``(task["index"], result or exception)`` in
    the order they end."""
    if not tasks:
        return
    if scheduler is not None:
        yield from _run_dask(fn, tasks, scheduler, retries, key_prefix)
    elif workers <= 1 or len(tasks) == 1:
        for t in tasks:
            try:
                yield t["index"], fn(t)
            except Exception as exc:  # reported per chunk; the others go on
                yield t["index"], exc
    else:
        yield from _run_pool(fn, tasks, min(workers, len(tasks)), retries)


#: what a local pool's fork server imports before it forks the workers
_PRELOAD = "orchardmap._worker_preload"
#: bytes of capture per second of driving of a 16-beam LiDAR (1.0 MB/s for the paper drive's
#: RS-16 pcap): a guess of a drive's length from its file, before its GNSS track is read
_CAPTURE_BYTES_PER_S = 1.0e6


def pool_context():
    """The start method of local worker processes: a fork server where the platform has one
    (Linux, macOS), else spawn. The fork server is a fresh interpreter that imports the chunk
    build and loads its kernels once (:mod:`orchardmap._worker_preload`), and forks each
    worker from that state: a worker starts in milliseconds instead of ~2 s of imports, and
    the caller's threads (a progress bar's) are not forked into it. Calling this starts the
    server (it loads in the background while the caller goes on, e.g. plans the drive)."""
    import multiprocessing

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    from multiprocessing import forkserver

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([_PRELOAD])
    # the server imports the preload with the environment's PYTHONPATH only (Python 3.11
    # does not hand it this process's sys.path): give it this process's, so that it loads
    # the same orchardmap as the workers will
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(os.path.abspath(p) for p in sys.path if p)
    try:
        forkserver.ensure_running()
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old
    return ctx


def _init_worker() -> None:
    """A worker process's start: one thread per numeric library, the chunk build loaded (at
    once when the fork server has loaded it)."""
    from orchardmap.chunks import warm_up

    limit_process(1)
    warm_up()


def _likely_chunked(scan_path, chunk_s: float) -> bool:
    """Whether the capture is likely longer than one chunk (from its size; a guess)."""
    try:
        p = Path(scan_path)
        size = (sum(f.stat().st_size for f in p.iterdir()) if p.is_dir()
                else p.stat().st_size)
    except OSError:
        return False
    return size > 1.5 * chunk_s * _CAPTURE_BYTES_PER_S


def _run_pool(fn, tasks, workers: int, retries: int):
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = pool_context()
    attempts = {t["index"]: 0 for t in tasks}
    todo = list(tasks)
    while todo:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                   initializer=_init_worker)
        broken = False
        try:
            futs = {pool.submit(fn, t): t for t in todo}
            todo = []
            pending = set(futs)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    t = futs[f]
                    try:
                        yield t["index"], f.result()
                    except BrokenProcessPool as exc:
                        # a worker died (killed, out of memory): this chunk and the others in
                        # flight go to a new pool
                        broken = True
                        attempts[t["index"]] += 1
                        if attempts[t["index"]] > retries:
                            yield t["index"], InputError(
                                f"worker lost {attempts[t['index']]} times ({exc})")
                        else:
                            logger.warning("worker lost during chunk %s: retried", t["index"])
                            todo.append(t)
                    except Exception as exc:
                        yield t["index"], exc
        finally:
            pool.shutdown(wait=not broken, cancel_futures=True)


#: task entries a Dask cluster receives once per distinct object
_SHARED_KEYS = ("track", "config")


def _value(x):
    """A shared task entry, as a Dask task of its own."""
    return x


def _run_dask(fn, tasks, scheduler, retries: int, key_prefix: str):
    try:
        from distributed import Client, as_completed
    except ImportError:
        from orchardmap.errors import MissingDependencyError

        raise MissingDependencyError(
            "--scheduler needs Dask distributed: pip install 'dask[distributed]'") from None
    own = not isinstance(scheduler, Client)
    try:
        client = Client(scheduler, timeout="20s") if own else scheduler
    except OSError as exc:
        raise InputError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from None
    try:
        # what tasks share (a drive's GNSS track, the configuration) goes to the cluster once
        # per object, and each task gets its own (a farm's parts have different drives). Each
        # is a task returning it, not scattered data: the scheduler makes it again when the
        # worker holding it is lost, where scattered data lost with its worker (the scheduler
        # may drop a broadcast value's extra copies) cancels every task needing it
        shared: dict[int, Any] = {}
        for t in tasks:
            for k in _SHARED_KEYS:
                if k in t:
                    shared.setdefault(id(t[k]), t[k])
        held = {i: client.submit(_value, v, key=f"{key_prefix}-shared-{n}", pure=False)
                for n, (i, v) in enumerate(shared.items())}
        futs = {}
        for t in tasks:
            tt = dict(t, **{k: held[id(t[k])] for k in _SHARED_KEYS if k in t})
            f = client.submit(fn, tt, key=f"{key_prefix}-{t['index']}", retries=retries,
                              pure=False)
            futs[f] = t["index"]
        for f in as_completed(list(futs)):
            try:
                yield futs[f], f.result()
            except Exception as exc:
                yield futs[f], exc
    finally:
        if own:
            client.close()


# ---------------------------------------------------------------------- the timeline
class _Marks:
    """When the coordinator reached each step of the build and when each chunk came back
    (seconds since the build began), and its CPU folding chunks in."""

    def __init__(self) -> None:
        self.t0_unix = time.time()
        self.cpu0_s = _cpu_s()
        self.steps: dict[str, float] = {}
        self.arrivals: dict[int, float] = {}
        self.fold_cpu_s = 0.0

    def mark(self, step: str) -> None:
        self.steps[step] = round(time.time() - self.t0_unix, 3)
        self.steps[f"{step}_cpu"] = round(_cpu_s() - self.cpu0_s, 3)

    def arrived(self, index: int) -> None:
        self.arrivals[index] = round(time.time() - self.t0_unix, 3)

    def to_dict(self, chunks: list[ChunkSums]) -> dict:
        """``steps``, the coordinator's CPU folding, and per chunk built here: where it ran
        (pid), when it began and ended and came back, its CPU, and the worker's CPU
        before it (its start-up, for a worker's first chunk)."""
        rows = []
        for c in chunks:
            w = c.summary.get("worker")
            if not w or c.index not in self.arrivals:
                continue  # reused from an earlier run
            rows.append({"index": c.index, "pid": w["pid"],
                         "begin_s": round(w["begin_unix"] - self.t0_unix, 3),
                         "end_s": round(w["end_unix"] - self.t0_unix, 3),
                         "arrived_s": self.arrivals[c.index], "cpu_s": w["cpu_s"],
                         "cpu_before_s": w["cpu_before_s"],
                         "max_rss_kb": w.get("max_rss_kb"),
                         "points_kept": c.summary["points"]["kept"],
                         "ray_returns": (c.summary.get("rays") or {}).get("returns")})
        return {"steps": dict(self.steps), "fold_cpu_s": round(self.fold_cpu_s, 3),
                "chunks": rows}


def _cpu_s() -> float:
    """CPU seconds of this process (every thread)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def timeline_summary(timeline: dict) -> dict:
    """The build's timeline (``summary["chunks"]["timeline"]``) as the parts of its wall
    time, seconds: ``serial_before_s`` (build start → the first chunk begins: the drive plan
    and the workers' start-up), per worker its ``startup_s`` (build start → its first chunk)
    and ``busy_s`` / ``idle_s`` between the first chunk's start and the last one's end
    (``pool_s``), ``serial_after_s`` (the last chunk's end → the map saved: the last folds,
    finishing and writing the map), and the CPU of the coordinator and of the workers'
    start-up."""
    rows = timeline.get("chunks") or []
    steps = timeline.get("steps", {})
    end = steps.get("saved", steps.get("folded"))
    if not rows or end is None:
        return {}
    first = min(r["begin_s"] for r in rows)
    last = max(r["end_s"] for r in rows)
    pool = last - first
    per: dict[int, dict] = {}
    for r in sorted(rows, key=lambda r: r["begin_s"]):
        w = per.setdefault(r["pid"], {"chunks": 0, "startup_s": r["begin_s"],
                                      "startup_cpu_s": r["cpu_before_s"], "busy_s": 0.0,
                                      "cpu_s": 0.0, "max_rss_mib": 0.0})
        w["chunks"] += 1
        w["busy_s"] += r["end_s"] - r["begin_s"]
        w["cpu_s"] += r["cpu_s"]
        w["max_rss_mib"] = max(w["max_rss_mib"], (r.get("max_rss_kb") or 0) / 1024)
    for w in per.values():
        w["idle_s"] = pool - w["busy_s"]
        for k in ("startup_s", "startup_cpu_s", "busy_s", "cpu_s", "idle_s", "max_rss_mib"):
            w[k] = round(w[k], 2)
    return {"wall_s": round(end, 2), "plan_s": steps.get("planned"),
            "serial_before_s": round(first, 2), "pool_s": round(pool, 2),
            "serial_after_s": round(end - last, 2),
            "coordinator_cpu_s": steps.get("saved_cpu"),
            "coordinator_fold_cpu_s": timeline.get("fold_cpu_s"),
            "workers": list(per.values())}


# ---------------------------------------------------------------------- the build
def work_dir_for(map_path: Path) -> Path:
    """Where the chunk results of a one-drive build live: ``.work/<map stem>/`` beside it."""
    map_path = Path(map_path)
    return map_path.parent / ".work" / map_path.stem


def _chunk_path(work: Path, plan: DrivePlan, index: int) -> Path:
    return work / f"chunk-{index:05d}.npz"


def _load_done(work: Path, plan: DrivePlan, events: list[dict], points: bool) -> set[int]:
    """The chunks whose results a previous run of the same build left, readable (others are
    removed); read again when the merge comes to them."""
    done: set[int] = set()
    manifest = work / "manifest.json"
    same = False
    if manifest.is_file():
        try:
            same = json.loads(manifest.read_text()).get("key") == plan.key
        except (OSError, ValueError):
            same = False
    if not same:
        if work.exists():
            for f in [*work.glob("chunk-*.npz*"), *work.glob("points-*.las")]:
                f.unlink()
        work.mkdir(parents=True, exist_ok=True)
        manifest.write_text(json.dumps({"key": plan.key, "input": str(plan.scan_path),
                                        "chunks": [c.to_dict() for c in plan.chunks]}, indent=1))
        return done
    for c in plan.chunks:
        p = _chunk_path(work, plan, c.index)
        if not p.is_file() or (points and not _points_part(work, c.index).is_file()):
            continue
        try:
            _load_chunk(p, c.index)
            done.add(c.index)
        except InputError as exc:
            events.append({"chunk": c.index, "problem": "unreadable result, rebuilt",
                           "detail": str(exc)})
            logger.warning("%s: rebuilt", exc)
            p.unlink(missing_ok=True)
    return done


def _points_part(work: Path, index: int) -> Path:
    return work / f"points-{index:05d}.las"


class _PointsJoin:
    """The chunks' point files (uncompressed LAS, one header) appended in chunk order into
    one LAZ/LAS file, each part removed once copied."""

    def __init__(self, path: Path, work: Path) -> None:
        self.path, self.work = Path(path), work
        self._w = None
        self.points = 0
        self.epsg = None

    def __call__(self, chunk: ChunkSums) -> None:
        import laspy

        part = _points_part(self.work, chunk.index)
        with laspy.open(str(part)) as r:
            if self._w is None:
                self._w = laspy.open(str(self.path), mode="w", header=r.header,
                                     do_compress=self.path.suffix.lower() == ".laz")
            for pts in r.chunk_iterator(1_000_000):
                self._w.write_points(pts)
                self.points += len(pts)
        self.epsg = (chunk.summary.get("points_file") or {}).get("epsg", self.epsg)
        part.unlink()

    def close(self) -> dict:
        if self._w is not None:
            self._w.close()
        return {"path": str(self.path), "points": self.points, "epsg": self.epsg}


def _load_chunk(path: Path, index: int) -> ChunkSums:
    cs = ChunkSums.load(path)
    if cs.index != index:
        raise InputError(f"chunk result {path} holds chunk {cs.index}")
    return cs


def _check_used(summary: dict, plan: DrivePlan) -> None:
    """A drive none of whose frames could be used is an error, as in a one-stream build."""
    from orchardmap.build import _fmt_range
    from orchardmap.errors import TimeRangeError

    fr = summary["frames"]
    if fr["used"]:
        return
    sk = {k: v for k, v in fr["skipped"].items() if v}
    if sk and set(sk) == {"outside_gnss_time"}:
        lo, hi = summary.get("lidar_time_range_s") or (float("nan"), float("nan"))
        t = plan.track.time_s
        raise TimeRangeError(f"LiDAR and GNSS do not overlap in time: LiDAR {_fmt_range([lo, hi])}"
                             f", GNSS {_fmt_range([float(t.min()), float(t.max())])}")
    raise InputError(f"{plan.scan_path}: no usable LiDAR frame (skipped: {sk or 'none'})")


def build_drive(
    scan_path,
    *,
    config: BuildConfig | None = None,
    nmea_path=None,
    map_paths: dict[float, Path] | None = None,
    work_dir: Path | None = None,
    workers: int | None = None,
    scheduler: Any = None,
    chunk_s: float = CHUNK_S,
    retries: int = 2,
    keep_work: bool = False,
    progress: Progress | None = None,
    truth_dir=None,
    points_path=None,
):
    """Build a drive's map(s) in time chunks (see the module docstring).

    Parameters
    ----------
    scan_path, config, nmea_path, map_paths
        As for :func:`orchardmap.build.run_build`.
    work_dir : path, optional
        Folder for the chunk results (resumable builds); default
        :func:`work_dir_for` of the first map path, or none (results in memory) without one.
    workers : int, optional
        Local worker processes (default: every CPU); 1 builds in this process.
    scheduler : str or distributed.Client, optional
        A Dask scheduler address (``tcp://HOST:PORT``) or client: build there instead.
    chunk_s : float
        Chunk length, seconds (the same chunks whatever the executor).
    retries : int
        Times a failed (or lost) chunk is run again.
    keep_work : bool
        Keep the chunk results after a successful build (else removed).
    progress : callable, optional
        ``progress(done, failed, total)`` as chunks end.
    truth_dir : path, optional
        A simulated drive's folder: the summary's ``truth`` (as :func:`run_build`'s), the
        chunks' scores added.
    points_path : path, optional
        Also write the classified cloud (.laz/.las): each chunk writes its part in the work
        folder, appended in chunk order (a temporary work folder without one).

    Returns
    -------
    BuildResult
        Its summary has ``chunks``: total, built, reused, failed, the executor.

    Raises
    ------
    ChunkFailure
        Chunks failed (named with their windows and errors); the others are kept.
    """
    from orchardmap.threads import single_threaded

    # this process plans, folds and writes with one thread per library too: OpenBLAS's idle
    # threads would spin on the cores the workers (and their fork server) build on
    with single_threaded():
        return _build_drive(scan_path, config=config, nmea_path=nmea_path,
                            map_paths=map_paths, work_dir=work_dir, workers=workers,
                            scheduler=scheduler, chunk_s=chunk_s, retries=retries,
                            keep_work=keep_work, progress=progress, truth_dir=truth_dir,
                            points_path=points_path)


def _build_drive(scan_path, *, config, nmea_path, map_paths, work_dir, workers, scheduler,
                 chunk_s, retries, keep_work, progress, truth_dir, points_path):
    from orchardmap.build import DriveSums, finish_maps, run_build

    t0 = time.perf_counter()
    marks = _Marks()
    cfg = config or BuildConfig()
    workers = default_workers() if workers is None else max(1, int(workers))
    if scheduler is None and workers > 1 and _likely_chunked(scan_path, chunk_s):
        # the workers' fork server loads the build while this process plans the drive
        pool_context()
    plan = plan_drive(scan_path, cfg, nmea_path=nmea_path, chunk_s=chunk_s,
                      truth_dir=truth_dir)
    marks.mark("planned")
    executor = ("dask" if scheduler is not None else
                "processes" if workers > 1 else "this process")
    total = len(plan.chunks)
    if total == 1:
        # shorter than a chunk: the plain build (the same map as ever)
        res = run_build(scan_path, config=cfg, nmea_path=nmea_path, map_paths=map_paths,
                        gnss_track=plan.track, truth_dir=truth_dir, points_path=points_path)
        res.summary["chunks"] = {"total": 1, "built": 1, "reused": 0, "failed": 0,
                                 "chunk_s": chunk_s, "executor": "this process"}
        if progress:
            progress(1, 0, 1)
        return res
    if work_dir is None and map_paths:
        work_dir = work_dir_for(next(iter(map_paths.values())))
    tmp_work = None
    if work_dir is None and points_path is not None:
        import tempfile

        tmp_work = tempfile.TemporaryDirectory(prefix="orchardmap-work-")
        work_dir = tmp_work.name
    events: list[dict] = []
    done: set[int] = set()
    work = None if work_dir is None else Path(work_dir)
    if work is not None:
        done = _load_done(work, plan, events, points_path is not None)
    reused = len(done)
    # the sums are folded in as the chunks arrive, in chunk order; a chunk ahead of its turn
    # waits as its file when there is a work folder, else in memory
    join = None if points_path is None else _PointsJoin(Path(points_path), work)
    fold = ChunkFold([c.index for c in plan.chunks], plan.config,
                     load=None if work is None else
                     (lambda i: _load_chunk(_chunk_path(work, plan, i), i)), then=join)
    for c in plan.chunks:
        if c.index in done:
            fold.add(c.index, None)
    todo = [plan.task(c) for c in plan.chunks if c.index not in done]
    if points_path is not None:
        for t in todo:
            t["points_path"] = str(_points_part(work, t["index"]))
    failures: list[dict] = []
    if progress:
        progress(len(done), 0, total)
    by_index = {c.index: c for c in plan.chunks}
    marks.mark("submitted")
    for index, out in run_tasks(build_chunk, todo, workers=workers, scheduler=scheduler,
                                retries=retries, key_prefix=f"orchardmap-{plan.key}"):
        marks.arrived(index)
        c0 = time.thread_time()
        if isinstance(out, BaseException):
            c = by_index[index]
            failures.append({"chunk": index, "window_s": [c.to_dict()["t0_s"],
                                                          c.to_dict()["t1_s"]],
                             "error": f"{type(out).__name__}: {out}"})
            logger.warning("chunk %s failed: %s", index, out)
        else:
            done.add(index)
            if work is not None:
                out.save(_chunk_path(work, plan, index))
            fold.add(index, out if work is None or fold.next_index == index else None)
            del out
        marks.fold_cpu_s += time.thread_time() - c0
        if progress:
            progress(len(done), len(failures), total)
    marks.mark("folded")
    if failures:
        failures.sort(key=lambda f: f["chunk"])
        lines = "; ".join(f"chunk {f['chunk']} {f['window_s']}: {f['error']}" for f in failures)
        kept = f" (the {len(done)} built are kept in {work}; run again to finish)" if work else ""
        raise ChunkFailure(f"{len(failures)} of {total} chunks failed: {lines}{kept}", failures)
    accs = fold.result()
    points_file = None if join is None else join.close()
    chunks = fold.summaries
    summary = merge_summaries(plan, chunks)
    _check_used(summary, plan)
    summary.update(fold_self_checks(fold, plan))
    marks.mark("summarised")
    summary["chunks"] = {"total": total, "built": total - reused, "reused": reused,
                         "failed": 0, "chunk_s": chunk_s, "executor": executor,
                         "workers": workers if scheduler is None else None,
                         "waiting_max": fold.peak_waiting, "problems": events}
    ray_params = next((c.summary.get("ray_params") for c in chunks
                       if c.summary.get("ray_params")), {})
    terrain = fold.terrain
    if terrain is not None:
        summary["terrain"] = {"cell_m": terrain.cell_m, "bin_m": terrain.bin_m,
                              "bins": len(terrain), "points": terrain.points,
                              "max_range_m": plan.config.terrain.max_range_m}
    elapsed = time.perf_counter() - t0
    tm = summary["time"]
    tm["seconds"] = round(elapsed, 3)
    tm["real_time_factor"] = round(tm["drive_seconds"] / elapsed, 2) if elapsed > 0 else None
    summary["chunks"]["timeline"] = marks.to_dict(chunks)
    res = finish_maps(DriveSums(accs, terrain, summary, ray_params=ray_params or {},
                                points_file=points_file),
                      plan.config, input_sha256=plan.input_sha256, map_paths=map_paths)
    marks.mark("saved")
    res.summary["chunks"]["timeline"] = marks.to_dict(chunks)
    if tmp_work is not None:
        tmp_work.cleanup()
    elif work is not None and not keep_work:
        shutil.rmtree(work, ignore_errors=True)
        try:
            work.parent.rmdir()  # .work/ when it holds nothing else
        except OSError:
            pass
    return res
