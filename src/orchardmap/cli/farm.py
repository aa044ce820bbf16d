"""The farm side of ``orchardmap build`` (several drives → one map per block; docs/farm.md)."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def is_farm_build(scan: list[str], output: Path, blocks: Path | None) -> bool:
    """A farm build: several drives, a folder or glob of drives, ``--blocks``, or ``-o`` a
    folder (an existing one, a trailing ``/`` or no file suffix). One recording with ``-o
    map.parquet`` is the single-drive build."""
    if len(scan) != 1 or blocks is not None:
        return True
    s = scan[0]
    if any(c in s for c in "*?["):
        return True
    p = Path(s)
    if p.is_dir() and not ((p / "metadata.yaml").is_file() or any(p.glob("*.db3"))
                           or any(p.glob("*.mcap"))):
        return True
    out = str(output)
    return out.endswith(("/", "\\")) or output.is_dir() or output.suffix == ""


def farm_build(scan, output, config, voxel, min_points, blocks, tile_rows, truth, as_json, *,
               attitude=None, accept_float=False, workers=None, scheduler=None) -> None:
    """Run :func:`orchardmap.farm.build.build_farm` under one progress bar for the farm."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from orchardmap.config import load_config
    from orchardmap.errors import InputError
    from orchardmap.farm.build import build_farm
    from orchardmap.parallel import default_workers

    if truth is not None:
        # the per-drive truth labels are numbered from the file's first packet; a windowed
        # build decodes from its window
        raise InputError("--truth scores a single-drive build; score a simulated farm's blocks "
                         "with benchmarks/farm_accuracy.py")
    if tile_rows is not None and tile_rows < 1:
        raise InputError(f"--tile-rows must be at least 1, got {tile_rows}")
    overrides = {
        "voxels": {"voxel_m": list(voxel) if voxel else None, "min_points": min_points},
        "georef": {"fix_qualities": [4, 5] if accept_float else None},
        "attitude": {"source": attitude},
    }
    cfg = load_config(config, overrides)
    console = Console(stderr=True)
    with Progress(TextColumn("{task.description}"), BarColumn(),
                  TextColumn("{task.fields[parts]}"), TimeElapsedColumn(), TextColumn("ETA"),
                  TimeRemainingColumn(), console=console, transient=True,
                  disable=not console.is_terminal) as prog:
        task = prog.add_task("farm", total=None, parts="")

        def progress(st: dict) -> None:
            prog.update(task, total=st["total"], completed=st["done"],
                        description=f"farm: {st['what']}",
                        parts=f"{st['parts_done']}/{st['parts']} parts, "
                              f"{st['parts_failed']} failed")

        res = build_farm(scan, output, config=cfg, blocks_file=blocks, tile_threshold=tile_rows,
                         progress=progress,
                         workers=default_workers() if workers is None else workers,
                         scheduler=scheduler)
    s = res.summary
    if as_json:
        typer.echo(json.dumps(s, indent=1, default=str))
    else:
        for b in s["blocks"]:
            maps = ", ".join(b["maps"].values()) or "no map"
            typer.echo(f"{b['name']}: bearing {b['row_angle_deg']:.3f} deg, {b['passes']} passes,"
                       f" drives {', '.join(b['built']) or 'none'} -> {maps}")
        typer.echo(f"blocks: {Path(output) / 'blocks.gpkg'}")
    for w in s["warnings"]:
        typer.secho(f"warning: {w}", fg=typer.colors.YELLOW, err=True)
    for f in s["failed"]:
        where = f" in {f['block']}" if f.get("block") else ""
        typer.secho(f"failed: {f['drive']}{where} ({f['stage']}): {f['error']}",
                    fg=typer.colors.RED, err=True)
