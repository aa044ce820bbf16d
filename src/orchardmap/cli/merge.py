"""``orchardmap merge``: maps of one block (drives, days, machines) → one map, by their sums."""

from __future__ import annotations

from pathlib import Path

import typer

HELP = """Merge voxel maps of one block by their sums (counts and ray columns).

Examples:

  orchardmap merge day1/A/map_0.25.parquet day2/A/map_0.25.parquet -o A_map_0.25.parquet

  orchardmap merge spring/A/map_0.25.parquet autumn/A/map_0.25.parquet --newer-replaces -o A.parquet

  orchardmap merge big/A/map_0.10.parquet more/A/map_0.10.parquet --tile-rows 2000000 -o A/

The maps must share voxel size, origin and row bearing (a farm build's blocks.gpkg given to
the next build with --blocks keeps them); others are refused, naming both. The drives' names
and dates stay in the metadata; --newer-replaces keeps only the maps of the latest drive date
(a new season). Tiled maps (folders) merge tile by tile.
"""


def register(app: typer.Typer) -> None:
    app.command("merge", help=HELP)(merge)


def merge(
    maps: list[Path] = typer.Argument(..., help="Map files or tiled map folders."),  # noqa: B008
    output: Path = typer.Option(..., "-o", "--output", help="Merged map file (or folder)."),  # noqa: B008
    newer_replaces: bool = typer.Option(
        False, "--newer-replaces", help="Keep only the latest drive date's maps."
    ),
    tile_rows: int = typer.Option(
        None, "--tile-rows", help="Write tiles when the merged map has more rows."
    ),
) -> None:
    from orchardmap.cli.info import cli_errors

    with cli_errors():
        from orchardmap.errors import InputError
        from orchardmap.farm.merge import merge_block_maps
        from orchardmap.tiles import is_tiled, merge_tiled, save_map
        from orchardmap.voxels import read_map_meta

        for p in maps:
            if not (p.is_file() or is_tiled(p)):
                raise InputError(f"{p}: no map file or tiled map folder")
        if len(maps) < 1:
            raise InputError("give at least one map")
        rows = sum(int(read_map_meta(p / "_map.parquet" if is_tiled(p) else p)
                       .get("voxels") or 0) for p in maps)
        if any(is_tiled(p) for p in maps) or (tile_rows is not None and rows > tile_rows):
            from orchardmap.farm.merge import check_same_grid, newest
            from orchardmap.tiles import _meta_map, load_any_map

            # the grids first (metadata only), so a mismatch is named before any work
            heads = [(_meta_map(p)[0] if is_tiled(p) else load_any_map(p)) for p in maps]
            check_same_grid(heads, [str(p) for p in maps])
            if newer_replaces:
                # the latest date over all maps, not per tile
                maps = [maps[k] for k in newest(heads)]
            merge_tiled(maps, output, merge_block_maps)
            typer.echo(f"{output}: tiled map of {len(maps)} maps")
            return
        from orchardmap.voxels import VoxelMap

        loaded = [VoxelMap.load(p) for p in maps]
        out = merge_block_maps(loaded, [str(p) for p in maps], newer_replaces=newer_replaces)
        save_map(out, output, tile_rows)
        drives = ", ".join(f"{d.get('name')} ({d.get('date')})" for d in out.extra["drives"])
        typer.echo(f"{output}: {len(out)} voxels from {len(maps)} maps"
                   + (f"; drives {drives}" if drives else ""))
