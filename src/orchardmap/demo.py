"""The one-command demo: simulate a small drive, build maps at 0.1/0.25/0.5 m, evaluate, report,
and end with a prescription (the tower sprayer's, from the 0.1 m map).

The simulator's ``demo`` preset (or another) is run through the whole pipeline — RS-16 packets
and NMEA in a pcap, decoding, georeferencing, ground split, voxels, tree heights and the
report — end to end, on both cores of a small machine: the simulator casts rays in its worker
pool; the build walks the rays on a thread of its own and hands its points, in memory, to the
height accumulator on another (no point-cloud file unless asked for); while this process
finishes the evaluation a second one draws the figures that need only the maps and the
drive and a third writes the prescription. The ``demo`` drive (3 rows of 24 trees, both alleys
between them, about 85 s) is long enough that its figures are the tool's, not the noise of a
few trees: the field sheet's own row-bearing uncertainty is a few hundredths of a degree and
some 70 trees are measured.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

__all__ = ["VOXEL_SIZES_M", "RAY_VOXEL_M", "run_demo", "warm_up"]

log = logging.getLogger(__name__)

VOXEL_SIZES_M = (0.1, 0.25, 0.5)
#: Sizes whose maps get the ray sums: the report's density figure reads the 0.25 m map; at
#: 0.1 m the walk costs four times the 0.25 m one and the demo reads no density from it.
RAY_VOXEL_M = (0.25,)
#: The demo's point cloud, written only when asked for (``cloud=True``): the evaluation takes
#: the build's points in memory while the build runs (``orchardmap.evaluate.PointFeed``);
#: uncompressed LAS, since LAZ's compression was a third of the writer's CPU time.
CLOUD_NAME = "cloud.las"


def warm_up() -> None:
    """Compile the numba kernels the demo runs (the simulator's, the ray walk, the height
    accumulator's distances), or load them from numba's on-disk cache: ``make`` calls it once
    after installing, so the first demo does not spend its time compiling."""
    import numpy as np

    from orchardmap._evaluate_kernel import candidate_distances
    from orchardmap.rays import RaySums
    from orchardmap.simulate import compiled

    compiled.warm_up()
    candidate_distances(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1),
                        np.zeros((1, 1), np.int64))
    RaySums(0.25).add_timed(np.zeros(1), 0.0, 1.0, np.zeros((2, 3)), np.ones((1, 3)),
                            np.ones(1, bool))


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its children that have ended (the
    simulator's joined workers)."""
    import resource

    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _drive_info(sim_dir: Path) -> dict:
    """What was driven: preset, seed, rows x trees, duration (from the drive's truth.json)."""
    try:
        t = json.loads((sim_dir / "truth.json").read_text())
    except (OSError, ValueError):
        return {}
    o = t.get("orchard") or {}
    return {"preset": t.get("preset"), "seed": t.get("seed"), "rows": o.get("rows"),
            "trees_per_row": o.get("trees_per_row"),
            "duration_s": round(float(t.get("duration_s") or 0.0), 1)}


def run_demo(
    outdir: str | Path = "out/demo",
    *,
    preset: str = "demo",
    seed: int = 0,
    attitude: str | None = None,
    report: bool = True,
    sim_dir: str | Path | None = None,
    step: Callable[[str], Callable[[int, int], None]] | None = None,
    cloud: bool = False,
) -> dict:
    """Simulate → build (three voxel sizes, one pass) → evaluate → report.

    Parameters
    ----------
    outdir : path
        Output folder: ``sim/`` (the drive), ``build/`` (maps; the cloud if asked), ``report/``.
    preset, seed : str, int
        Simulator preset and seed.
    attitude : str, optional
        Build attitude source (``auto``, ``ground``, ``receiver``, ``none``); default the build's.
    report : bool
        Draw the figures and the HTML report.
    sim_dir : path, optional
        Use this existing simulated drive instead of simulating one.
    step : callable, optional
        ``step(name)`` returns a ``progress(done, total)`` callback for that step (progress bars).
    cloud : bool
        Also write the georeferenced point cloud (``build/cloud.las``, about 630 MB for the
        ``demo`` drive). The evaluation does not read it: it takes the points in memory.

    Returns
    -------
    dict
        ``summary`` (the evaluation JSON plus ``timing_s``, wall seconds per step, and
        ``timing_cpu_s``, CPU seconds per step; also written to ``outdir/summary.json``),
        ``report`` path (if drawn), ``paths`` (sim, maps, cloud or None).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from orchardmap.build import map_path_for, run_build
    from orchardmap.config import load_config
    from orchardmap.report.make import draw_map_figures, evaluate_and_report, point_feed
    from orchardmap.simulate.drive import simulate_drive
    from orchardmap.simulate.presets import preset as sim_preset

    def progress(name):
        return step(name) if step is not None else None

    out = Path(outdir)
    build_dir = out / "build"
    timing: dict[str, float] = {}
    cpu: dict[str, float] = {}
    t0, c0 = time.perf_counter(), _cpu_s()
    mark = [t0, c0]

    def step_done(name: str) -> None:
        t, c = time.perf_counter(), _cpu_s()
        timing[name], cpu[name] = t - mark[0], c - mark[1]
        mark[:] = [t, c]

    if sim_dir is None:
        sim_dir = out / "sim"
        cfg = sim_preset(preset)
        cfg.seed = seed
        simulate_drive(sim_dir, cfg, progress=progress("simulate"))
        step_done("simulate")
    sim_dir = Path(sim_dir)

    mark[:] = [time.perf_counter(), _cpu_s()]
    overrides: dict = {"voxels": {"voxel_m": list(VOXEL_SIZES_M),
                                  "ray_voxel_m": list(RAY_VOXEL_M)}}
    if attitude is not None:
        overrides["attitude"] = {"source": attitude}
    bcfg = load_config(None, overrides)
    build_dir.mkdir(parents=True, exist_ok=True)
    paths = {v: map_path_for(build_dir / "map.parquet", v, True) for v in VOXEL_SIZES_M}
    cloud_path = build_dir / CLOUD_NAME if cloud else None
    trees_csv, scan = sim_dir / "trees.csv", sim_dir / "scan.pcap"
    bprog = progress("build")
    eprog = progress("evaluate")
    done = [0]

    def on_points(n):
        done[0] += n
        if eprog is not None:
            eprog(done[0], 0)

    # the heights are accumulated from the build's points on a thread of their own while the
    # build runs (no points file written and read back)
    feed = point_feed(trees_csv, progress=on_points)
    res = run_build(scan, config=bcfg, map_paths=paths, points_path=cloud_path,
                    truth_dir=sim_dir, point_sink=feed,
                    progress=(lambda n, _b: bprog(n, 0)) if bprog is not None else None)
    step_done("build")
    w0 = time.perf_counter()
    feed.close()
    feed_wait_s = time.perf_counter() - w0

    maps = [{"path": paths[v], "build_s": round(timing["build"], 2), "build_shared": True}
            for v in VOXEL_SIZES_M]
    report_dir = out / "report" if report else None
    # The evaluation ends in this process; a second one draws the figures that need only the
    # maps and the drive, and a third writes the prescription (from the 0.1 m map), both
    # while the evaluation runs (one after the other in one process, the two side jobs were
    # the step's critical path: 13 CPU s against the evaluation's 7); their CPU seconds are
    # added to their steps.
    side_cpu: dict[str, float] = {}
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        figs = None
        if report_dir is not None:
            figs = pool.submit(_timed, draw_map_figures, report_dir, paths[0.25], trees_csv,
                               maps=maps, scan_path=scan, truth_dir=sim_dir)
        rx_job = pool.submit(_timed, _prescribe, paths[0.1], out / "rx", report,
                             _antenna_height_m(sim_dir))

        def predrawn():
            d, side_cpu["evaluate_and_report"] = figs.result()
            return d

        rx_prog = progress("prescribe")
        ev = evaluate_and_report(paths[0.25], trees_csv, feed=feed, scan_path=scan,
                                 truth_dir=sim_dir, maps=maps, outdir=report_dir,
                                 predrawn=predrawn if figs is not None else None)
        step_done("evaluate_and_report")
        if rx_prog is not None:
            rx_prog(0, 0)
        doc, side_cpu["prescribe"] = rx_job.result()
        if ev.get("report") and doc.get("figures"):
            from orchardmap.report.rx import append_to_report

            append_to_report(ev["report"], doc, {k: Path(v) for k, v in doc["figures"].items()})
        rx = {k: doc[k] for k in ("sprayer", "dose", "volume_l", "uniform_volume_l",
                                  "saving_pct", "canopy_covered_pct", "volume_into_empty_pct")}
        check = doc.get("dose_check") or {}
        rx["dose_within_80_120_pct"] = check.get("within_80_120_pct")
        rx["dose_warnings"] = check.get("warnings", [])
        step_done("prescribe")
    for k, v in side_cpu.items():
        cpu[k] += v
    # the total holds the side processes whole (their start-up too), ended with the pool
    timing["total"], cpu["total"] = time.perf_counter() - t0, _cpu_s() - c0
    summary = ev["summary"]
    summary["prescription"] = rx
    summary["timing_s"] = {k: round(v, 2) for k, v in timing.items()}
    # CPU seconds per step (user + system, the simulator's workers included): the measure that
    # holds on a loaded machine, where wall time depends on what else runs
    summary["timing_cpu_s"] = {k: round(v, 2) for k, v in cpu.items()}
    # of which the side processes' (run beside the evaluation: the step's wall time on
    # free cores is about the larger of the two shares)
    summary["timing_side_cpu_s"] = {k: round(v, 2) for k, v in side_cpu.items()}
    # the height accumulator's thread, which ran beside the build (its CPU is in the build's
    # step), and how long the evaluation waited for it after the build had ended
    summary["timing_point_feed"] = {"points": feed.points, "thread_cpu_s": round(feed.cpu_s, 2),
                                    "wait_after_build_s": round(feed_wait_s, 2)}
    summary["build"] = {k: res.summary.get(k) for k in ("row_angle_deg", "passes", "attitude",
                                                        "truth", "time")}
    summary["drive"] = _drive_info(sim_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return {"summary": summary, "report": ev.get("report"),
            "paths": {"sim": sim_dir, "maps": paths, "cloud": cloud_path, "rx": out / "rx"}}


def _timed(fn, *args, **kwargs):
    """``(fn(*args, **kwargs), CPU seconds it took)``, for calls run in a side process."""
    c0 = time.process_time()
    return fn(*args, **kwargs), time.process_time() - c0


#: The demo's sprayer: a tower for its 4 m high-spindle pears with PWM valves, which can
#: follow the volume dose (``tower-airblast``'s on/off valves spray their full flow for any
#: canopy: 2.3x the dose on this orchard, 4 % of the canopy within 80-120 %).
SPRAYER = "tower-pwm"


def _prescribe(map_path, rx_dir, report: bool, antenna_height_m: float = 2.0) -> dict:
    """The demo's last step: the tower sprayer's volume prescription from the 0.1 m map (its
    nozzle maps drawn when ``report``, for the report), with the simulated vehicle's antenna
    height over the soil."""
    from orchardmap.prescribe import prescribe

    return prescribe(map_path, SPRAYER, rx_dir, dose="volume", report=report,
                     antenna_height_m=antenna_height_m)


def _antenna_height_m(sim_dir) -> float:
    """The simulated vehicle's antenna height over the soil (m), from the drive's truth.json
    (the simulator's default when the file does not say)."""
    from orchardmap.simulate.vehicle import VehicleParams

    try:
        doc = json.loads((Path(sim_dir) / "truth.json").read_text())
        return float(doc["config"]["vehicle"]["antenna_height_m"])
    except (OSError, ValueError, KeyError, TypeError):
        return float(VehicleParams().antenna_height_m)
