"""``orchardmap build``: a drive → georeferenced 3D voxel prescription map(s)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

HELP = """Build the voxel prescription map from a drive (LiDAR + RTK).

Examples:

  orchardmap build drive.pcap -o map.parquet

  orchardmap build drives/2024-05-*/ -o farm/

  orchardmap build day1.pcap day2.pcap --blocks blocks.geojson -o farm/

  orchardmap build lidar.pcapng --nmea receiver.nmea --voxel 0.1 --voxel 0.25 --voxel 0.5 -o map.parquet

  orchardmap build sim/scan.pcap --truth sim --points cloud.laz --json > summary.json

  orchardmap build drive.pcap --config build.toml --row-angle 12.75 --attitude none

  orchardmap build helios.pcap --nmea receiver.nmea --calibration angles.csv -o map.parquet

  orchardmap build long_drive.pcap --workers 2 -o map.parquet

  orchardmap build long_drive.pcap --scheduler tcp://10.0.0.5:8786 -o map.parquet

  orchardmap build drive2.pcap --register-to drive1/map.parquet -o drive2/map.parquet

Range filter 0.2-20 m, per-frame ground split, every point at the pose of its own time from the
RTK track (RTK-fixed epochs only unless --accept-float), attitude from the ground plane (or the
receiver's pitch/roll), ENU at a fixed origin rotated to the row bearing (heading histogram),
steady driving only, voxels of each --voxel size (one map file each: map_0.10.parquet ...).
--calibration FILE: a RoboSense angle file (vert_deg,horiz_deg per laser, as nebula and
rs_driver read it) instead of the DIFOP's angles.
A drive longer than a chunk (--chunk-s, 60 s) is built in time chunks on --workers local
processes (default: every CPU) or on a Dask cluster (--scheduler); the chunk results wait in
.work/ beside the map, so a killed build re-runs only the unfinished ones (docs/parallel.md).
--register-to MAP: build on the reference map's grid with the poses moved, per
--register-window-s (2 s), by the translation that puts the drive's returns on the reference
(its attenuation and terrain; one extra pass without rays; the summary's "registration").
--max-frames and --register-to build in one process.
Settings: defaults < --config FILE (TOML/YAML/JSON, one table per stage) < flags; the resolved
configuration is stored in every map.
Several drives (files, folders, globs) or -o FOLDER/: a farm (docs/farm.md): blocks found from
the straight passes (or --blocks), one grid per block shared by its drives,
FOLDER/<block>/map_<voxel>.parquet and FOLDER/blocks.gpkg; its parts (a drive in a block)
are built side by side on --workers.
"""


def register(app: typer.Typer) -> None:
    app.command("build", help=HELP)(build)


def _origin(text: str | None):
    if text is None:
        return None
    from orchardmap.errors import InputError

    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) not in (2, 3):
        raise InputError(f"--origin must be LAT,LON[,H]; got {text!r}")
    return {"lat": parts[0], "lon": parts[1], "h": parts[2] if len(parts) == 3 else 0.0}


def build(
    scan: list[str] = typer.Argument(  # noqa: B008
        ..., help="Recording(s): pcap, pcapng or ROS 2 bag; several, folders or globs: a farm."
    ),
    blocks: Path = typer.Option(
        None, "--blocks", help="Farm: block polygons (.gpkg | .geojson) instead of finding them."
    ),
    tile_rows: int = typer.Option(
        None, "--tile-rows", help="Farm: a block map of more rows is written as 50 m tiles."
    ),
    nmea: Path = typer.Option(None, "--nmea", help="A separate NMEA log."),
    config: Path = typer.Option(None, "--config", help="TOML/YAML/JSON settings file."),
    voxel: list[float] = typer.Option(None, "--voxel", help="Voxel size, m (repeatable)."),
    min_points: int = typer.Option(None, "--min-points", help="Drop voxels with fewer points (5)."),
    output: Path = typer.Option(Path("map.parquet"), "-o", "--output", help="Map file."),
    points: Path = typer.Option(
        None, "--points", help="Also write the classified cloud (.laz/.las)."
    ),
    truth: Path = typer.Option(None, "--truth", help="Simulated drive folder: add accuracy."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    row_angle: float = typer.Option(
        None, "--row-angle", help="Row bearing, degrees (else estimated)."
    ),
    origin: str = typer.Option(None, "--origin", help="ENU origin LAT,LON[,H] (else first fix)."),
    attitude: str = typer.Option(None, "--attitude", help="auto | ground | receiver | none"),
    time_source: str = typer.Option(None, "--time-source", help="LiDAR times: auto | lidar | host"),
    lidar_time_offset: float = typer.Option(
        None, "--lidar-time-offset", help="Add to LiDAR times, s."
    ),
    accept_float: bool = typer.Option(False, "--accept-float", help="Also use RTK-float epochs."),
    no_steady: bool = typer.Option(False, "--no-steady", help="Keep turns and speed changes."),
    ground_method: str = typer.Option(None, "--ground-method", help="constrained | paper"),
    max_frames: int = typer.Option(None, "--max-frames", help="Stop after this many frames."),
    calibration: Path = typer.Option(
        None, "--calibration", help="RoboSense angle CSV (vert_deg,horiz_deg per laser)."
    ),
    workers: int = typer.Option(
        None, "--workers", min=1,
        help="Local worker processes for the time chunks, or a farm's parts (all CPUs)."
    ),
    scheduler: str = typer.Option(
        None, "--scheduler", help="Dask scheduler tcp://HOST:PORT: build the chunks there."
    ),
    chunk_s: float = typer.Option(None, "--chunk-s", help="Chunk length, s (60)."),
    keep_work: bool = typer.Option(
        False, "--keep-work", help="Keep the chunk results in .work/ after the build."
    ),
    register_to: Path = typer.Option(
        None, "--register-to",
        help="Reference map: register the drive's poses to it (per time window)."),
    register_window_s: float = typer.Option(
        None, "--register-window-s", help="Registration window, s (2)."),
) -> None:
    from orchardmap.cli.info import cli_errors, estimated_packets, progress_bar

    with cli_errors():
        from orchardmap.cli.farm import farm_build, is_farm_build

        if is_farm_build(scan, output, blocks):
            farm_build(scan, output, config, voxel, min_points, blocks, tile_rows, truth,
                       as_json, attitude=attitude, accept_float=accept_float, workers=workers,
                       scheduler=scheduler)
            return
        scan = Path(scan[0])
        from orchardmap.build import map_path_for, run_build
        from orchardmap.config import load_config

        overrides = {
            "voxels": {"voxel_m": list(voxel) if voxel else None, "min_points": min_points},
            "row_angle": {"row_angle_deg": row_angle},
            "georef": {
                "origin": _origin(origin),
                "fix_qualities": [4, 5] if accept_float else None,
            },
            "attitude": {"source": attitude},
            "decode": {
                "time_source": time_source,
                "lidar_time_offset_s": lidar_time_offset,
                "calibration_csv": None if calibration is None else str(calibration),
            },
            "steady": {"enabled": False if no_steady else None},
            "ground": {"method": ground_method},
        }
        cfg = load_config(config, overrides)
        sizes = [float(v) for v in cfg.voxels.voxel_m]
        paths = {v: map_path_for(output, v, len(sizes) > 1) for v in sizes}
        for p in paths.values():
            p.parent.mkdir(parents=True, exist_ok=True)
        if register_window_s is not None and register_to is None:
            from orchardmap.errors import InputError

            raise InputError("--register-window-s needs --register-to MAP")
        if max_frames is None and register_to is None:
            res = _build_chunked(scan, cfg, nmea, paths, workers, scheduler, chunk_s, keep_work,
                                 truth, points)
            if as_json:
                typer.echo(json.dumps(res.summary, indent=2, default=str))
                return
            _print(res.summary)
            return
        frames_est = max(1, estimated_packets(scan) // 76)
        with progress_bar("building", frames_est) as update:
            res = run_build(
                scan,
                config=cfg,
                nmea_path=nmea,
                map_paths=paths,
                points_path=points,
                truth_dir=truth,
                progress=lambda n, _b: update(n),
                max_frames=max_frames,
                register_to=register_to,
                register_window_s=register_window_s,
            )
        s = res.summary
        if as_json:
            typer.echo(json.dumps(s, indent=2, default=str))
            return
        _print(s)


def _build_chunked(scan, cfg, nmea, paths, workers, scheduler, chunk_s, keep_work, truth=None,
                   points=None):
    """The drive in time chunks (orchardmap.parallel), with one bar: chunks done, failed, ETA."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from orchardmap.chunks import CHUNK_S
    from orchardmap.parallel import build_drive

    console = Console(stderr=True)
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[failed]} failed"), TimeElapsedColumn(),
        TextColumn("ETA"), TimeRemainingColumn(),
        console=console, transient=True, disable=not console.is_terminal,
    ) as prog:
        task = prog.add_task("chunks", total=None, failed=0)

        def update(done: int, failed: int, total: int) -> None:
            prog.update(task, total=total, completed=done + failed, failed=failed)

        res = build_drive(scan, config=cfg, nmea_path=nmea, map_paths=paths, workers=workers,
                          scheduler=scheduler, chunk_s=CHUNK_S if chunk_s is None else chunk_s,
                          keep_work=keep_work, progress=update, truth_dir=truth,
                          points_path=points)
    ch = res.summary.get("chunks", {})
    if ch.get("total", 1) > 1:
        typer.echo(f"chunks: {ch['total']} of {ch['chunk_s']:g} s ({ch['built']} built, "
                   f"{ch['reused']} reused) on {ch['executor']}", err=True)
    return res


def _print(s: dict) -> None:
    fr, pt = s["frames"], s["points"]
    skipped = ", ".join(f"{k} {v}" for k, v in fr["skipped"].items() if v) or "none"
    typer.echo(f"frames: {fr['used']} used of {fr['decoded']} (skipped: {skipped})")
    typer.echo(
        f"points: {pt['in']} in, {pt['kept']} kept ({pt['canopy']} canopy, {pt['ground']} ground)"
    )
    o = s["origin"]
    typer.echo(
        f"origin: {o['lat']:.7f}, {o['lon']:.7f}, {o['h']:.2f} m; "
        f"row angle {s['row_angle_deg']:.3f} deg ({s['row_angle']['method']})"
    )
    typer.echo(f"passes: {s['passes']['passes']}; attitude: {s['attitude']['source']}")
    gnss = s.get("gnss", {})
    if gnss.get("heading_source") == "course":
        typer.secho(
            "heading: course over ground (no HDT/THS/TRA: a single antenna); row angle and "
            "passes come from it",
            fg=typer.colors.YELLOW,
        )
    tp = s["self_checks"]["two_pass"]
    if tp.get("median_nn_m") is not None:
        typer.echo(
            f"two-pass agreement: {100 * tp['median_nn_m']:.1f} cm median NN "
            f"(same-direction floor {100 * tp['same_direction_median_nn_m']:.1f} cm)"
        )
    for size, v in s["voxels"].items():
        typer.echo(f"map {size} m: {v['voxels']} voxels -> {v['path']}")
    if "truth" in s:
        t = s["truth"]
        g = t["ground"]
        typer.echo(f"truth: ground F1 {g['f1']:.4f} (P {g['precision']:.4f}, R {g['recall']:.4f})")
        if "row_angle_error_deg" in t:
            typer.echo(f"truth: row-angle error {t['row_angle_error_deg']:+.4f} deg")
        fs = t.get("row_angle_field_sheet")
        if fs:
            typer.echo(
                f"field sheet: row-angle error {fs['abs_error_deg']:.4f} deg (the sheet's per-row "
                f"SD {fs['sd_deg']:.4f} deg, standard error of the mean {fs['sem_deg']:.4f} deg, "
                f"{fs['rows']} rows)"
            )
        tp = t.get("tree_position", {})
        if tp.get("trees_measured"):
            typer.echo(
                f"truth: tree position median {100 * tp['median_m']:.1f} cm, "
                f"p90 {100 * tp['p90_m']:.1f} cm over {tp['trees_measured']} trees"
            )
    reg = s.get("registration")
    if reg:
        typer.echo(
            f"registration to {reg['reference']}: {reg['windows_estimated']} of "
            f"{reg['windows']} windows of {reg['window_s']:g} s ({reg['axes']}), translation "
            f"median |x, y, z| {', '.join(f'{v:.1f}' for v in reg['median_abs_cm'])} cm, max "
            f"{', '.join(f'{v:.1f}' for v in reg['max_abs_cm'])} cm")
    tm = s["time"]
    typer.echo(
        f"time: {tm['seconds']:.1f} s for {tm['drive_seconds']:.1f} s of drive "
        f"({tm.get('real_time_factor')}x real time)"
    )
    if s["clock"].get("problem"):
        typer.secho(f"warning: {s['clock']['problem']}", fg=typer.colors.YELLOW, err=True)
