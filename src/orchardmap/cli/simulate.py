"""``orchardmap simulate``: write a simulated orchard drive (pcap + truth)."""

from __future__ import annotations

from pathlib import Path

import typer

HELP = (
    "Simulate an orchard drive: the pcap a real drive makes, with known truth.\n\n"
    "Examples:\n\n"
    "  orchardmap simulate out/sim --preset small\n\n"
    "  orchardmap simulate out/paper --preset paper --seed 7 --workers 2\n\n"
    "  orchardmap simulate out/dual --preset small --return dual --row-angle 30 --lat 52.1"
    " --lon 5.2\n\n"
    "  orchardmap simulate out/vase --preset vase --seed 3\n\n"
    "  orchardmap simulate out/vines --preset slope --crown vineyard --rows 3\n\n"
    "  orchardmap simulate out/farm --preset farm\n\n"
    "Writes OUTDIR/scan.pcap (RS-16 MSOP on 6699, DIFOP on 7788 once a second, NMEA GGA, HDT or"
    " TRA, RMC, VTG at 10 Hz and ZDA at 1 Hz on 10110), labels.npy (per-return truth: 0 none,"
    " 1 ground, 2 trunk, 3 canopy, 4 weed; shape packets x 384), trees.csv"
    " (tree_id,row,lat,lon,height_m as a field crew measures them), truth.json (origin, row"
    " angle, trees, branches, mount, trajectory at 10 Hz) and poses.npy (the true pose grid,"
    " 200 Hz).\n\n"
    "Presets: small (3 rows x 4 trees, two passes), demo (3 rows x 24 trees, two passes, ~85 s:"
    " what `orchardmap demo` drives), paper (6 rows x 25 trees, every"
    " alley), bumpy (uneven alleys: roll/pitch not in the NMEA), slope (8 % across, 4 % along"
    " the rows; TRA with pitch); one per training system (3 rows of 24 m, every alley): pear,"
    " apple (tall spindle, 1 m apart), v-trellis (two leaders leaning into the alleys), vase"
    " (open-vase peach, hollow centre), citrus (round crowns), hedgerow (crowns touching),"
    " vineyard (1.8 m hedges with posts). --crown NAME gives any preset that training system"
    " (spacing, heights, crown)."
    " farm (three blocks at their own bearings and tree sizes, two drives a day apart, each"
    " driving about half of every block's alleys, transits on a farm track: OUTDIR/drive1/,"
    " drive2/ as above, blocks/<block>/ truth and field sheet, farm.json; docs/farm.md),"
    " farm-small (the same, smaller: tests)."
    " --heading none: a single-antenna receiver (no heading"
    " sentence; the build heads by the course over ground). The same seed gives the same"
    " bytes."
)


def register(app: typer.Typer) -> None:
    app.command("simulate", help=HELP)(simulate)


def simulate(
    outdir: Path = typer.Argument(..., help="Output folder (created)."),  # noqa: B008
    preset: str = typer.Option(
        "small", "--preset",
        help="small | paper | bumpy | slope | pear | apple | v-trellis | vase | citrus |"
             " hedgerow | vineyard | farm | farm-small"),
    crown: str = typer.Option(
        None, "--crown",
        help="Training system on the preset: pear | apple | v-trellis | vase | citrus |"
             " hedgerow | vineyard"),
    seed: int = typer.Option(0, "--seed", help="Random seed."),
    row_angle: float = typer.Option(None, "--row-angle", help="Row bearing, degrees from north."),
    lat: float = typer.Option(None, "--lat", help="Origin latitude, degrees."),
    lon: float = typer.Option(None, "--lon", help="Origin longitude, degrees."),
    rows: int = typer.Option(None, "--rows", help="Tree rows."),
    trees_per_row: int = typer.Option(None, "--trees-per-row", help="Trees in each row."),
    speed: float = typer.Option(None, "--speed", help="Driving speed in the alleys, m/s."),
    return_mode: str = typer.Option(None, "--return", help="single | dual"),
    heading: str = typer.Option(
        None, "--heading", help="Heading sentence: hdt | tra | none (single antenna)"
    ),
    calibration: str = typer.Option(None, "--calibration", help="calibrated | nominal"),
    fix_dropouts: bool = typer.Option(False, "--fix-dropouts",
                                      help="Add an RTK-float span and a lost-fix span."),
    rtk_error_scale: float = typer.Option(
        None, "--rtk-error-scale",
        help="Multiply the receiver's position, heading and pitch errors (0: error-free fixes)."),
    workers: int = typer.Option(None, "--workers", help="Processes for ray casting (default: "
                                "the CPUs available, at most 4; the bytes do not depend on it)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    from orchardmap.cli.info import cli_errors

    with cli_errors():
        import json
        import math

        from orchardmap.errors import ConfigError
        from orchardmap.simulate import preset as make_preset
        from orchardmap.simulate import simulate_drive
        from orchardmap.simulate.farm import FARM_PRESETS

        if preset in FARM_PRESETS:
            _simulate_farm(outdir, preset, seed, workers, as_json)
            return
        cfg = make_preset(preset)
        if crown is not None:
            from orchardmap.simulate.presets import apply_crown

            apply_crown(cfg, crown)
        cfg.seed = seed
        if row_angle is not None:
            if not math.isfinite(row_angle):
                raise ConfigError(f"--row-angle must be a finite bearing, got {row_angle}")
            cfg.row_angle_deg = row_angle
        if lat is not None:
            if not -89.0 <= lat <= 89.0:
                raise ConfigError(f"--lat must be within -89..89, got {lat}")
            cfg.lat_deg = lat
        if lon is not None:
            if not -180.0 <= lon <= 180.0:
                raise ConfigError(f"--lon must be within -180..180, got {lon}")
            cfg.lon_deg = lon
        if rows is not None:
            if rows < 1 or rows > 200:
                raise ConfigError(f"--rows must be within 1..200, got {rows}")
            cfg.orchard.rows = rows
            if cfg.vehicle.alleys is not None:
                cfg.vehicle.alleys = tuple(k for k in cfg.vehicle.alleys if k < rows) or (0,)
        if trees_per_row is not None:
            if trees_per_row < 2 or trees_per_row > 1000:
                raise ConfigError(f"--trees-per-row must be within 2..1000, got {trees_per_row}")
            cfg.orchard.trees_per_row = trees_per_row
        if speed is not None:
            if not 0.1 <= speed <= 5.0:
                raise ConfigError(f"--speed must be within 0.1..5 m/s, got {speed}")
            cfg.vehicle.speed_m_s = speed
            cfg.vehicle.turn_speed_m_s = min(cfg.vehicle.turn_speed_m_s, speed)
        if return_mode is not None:
            if return_mode not in ("single", "dual"):
                raise ConfigError(f"--return must be single or dual, got {return_mode!r}")
            cfg.lidar.return_mode = return_mode
        if heading is not None:
            if heading not in ("hdt", "tra", "none"):
                raise ConfigError(f"--heading must be hdt, tra or none, got {heading!r}")
            cfg.gnss.heading_sentence = heading
        if calibration is not None:
            if calibration not in ("calibrated", "nominal"):
                raise ConfigError(
                    f"--calibration must be calibrated or nominal, got {calibration!r}")
            cfg.lidar.calibration = calibration
        if fix_dropouts:
            cfg.gnss.fix_spans = [(6.0, 10.0, 5), (12.0, 13.5, 0)]
        if rtk_error_scale is not None:
            if not 0.0 <= rtk_error_scale <= 100.0:
                raise ConfigError(f"--rtk-error-scale must be within 0..100, got {rtk_error_scale}")
            cfg.gnss.scale_errors(rtk_error_scale)
        if workers is not None and workers < 1:
            raise ConfigError(f"--workers must be at least 1, got {workers}")
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        console = Console(stderr=True)
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TimeRemainingColumn(), console=console,
                      transient=True, disable=not console.is_terminal) as prog:
            task = prog.add_task(f"simulate {cfg.preset}: packets", total=None)
            summary = simulate_drive(
                outdir, cfg, workers=workers,
                progress=lambda done, total: prog.update(task, completed=done, total=total))
        info = {
            "outdir": str(summary.outdir), "preset": cfg.preset, "seed": cfg.seed,
            "duration_s": round(summary.duration_s, 3), "msop_packets": summary.n_msop,
            "difop_packets": summary.n_difop, "nmea_sentences": summary.n_nmea,
            "labels": summary.label_counts, "file_bytes": summary.file_bytes,
        }
        if as_json:
            typer.echo(json.dumps(info, indent=1))
        else:
            typer.echo(f"{summary.outdir}: {cfg.preset} drive of {summary.duration_s:.1f} s, "
                       f"{summary.n_msop} MSOP + {summary.n_difop} DIFOP packets, "
                       f"{summary.n_nmea} NMEA sentences, "
                       f"{summary.file_bytes['scan.pcap'] / 1e6:.1f} MB scan.pcap")


def _simulate_farm(outdir: Path, preset: str, seed: int, workers: int | None,
                   as_json: bool) -> None:
    """``--preset farm``: every drive of the simulated farm (only --seed and --workers apply)."""
    import json

    from orchardmap.cli.info import progress_bar
    from orchardmap.errors import ConfigError
    from orchardmap.simulate.farm import farm_preset, simulate_farm

    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {workers}")
    cfg = farm_preset(preset)
    cfg.seed = seed
    with progress_bar(f"simulate {preset}: packets", 1) as update:
        farm = simulate_farm(outdir, cfg, workers=workers,
                             progress=lambda done, _total: update(done))
    if as_json:
        typer.echo(json.dumps({k: farm[k] for k in ("preset", "seed", "blocks", "drives")},
                              indent=1))
        return
    for d in farm["drives"]:
        typer.echo(f"{outdir / d['name']}: {d['date']}, {d['end_s'] - d['start_s']:.1f} s, "
                   f"{d['msop_packets']} MSOP packets, blocks "
                   + ", ".join(f"{v['block']} (alleys {v['alleys']})" for v in d["visits"]))
    typer.echo(f"{outdir / 'farm.json'}: " + ", ".join(
        f"block {b['name']} {b['crown']} at {b['row_angle_deg']} deg, {b['trees']} trees"
        for b in farm["blocks"]))
