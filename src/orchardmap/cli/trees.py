"""``orchardmap trees``: the orchard inventory (trees, rows, gaps) from a voxel map."""

from __future__ import annotations

import json
from pathlib import Path

import typer

HELP = """Find every tree, row and gap in a voxel map: no field sheet needed.

Examples:

  orchardmap trees map_0.10.parquet -o trees.gpkg

  orchardmap trees map_0.10.parquet -o trees.gpkg --csv trees.csv --json

Trees are found by their trunks (the thinnest height band of each row), rows as lines through the trunks, empty planting positions as missing trees. Per tree: tree_id, row, block, lat, lon, x, y (trunk base; x, y in the map's row frame), height_m above the ground, crown_width_m (across the row), crown_length_m (along it), volume_m3, plant_area_m2 (maps with ray counts), missing, small (below 60 % of its row's median height). trees.gpkg holds the layers trees, rows (fitted lines with bearing, tree count, gaps) and gaps. Trunks need a 0.1 m map (on a map of voxels coarser than 0.15 m the command says so, and rows may not be found). A map with several blocks at different bearings is handled block by block.
"""  # noqa: E501


def register(app: typer.Typer) -> None:
    app.command("trees", help=HELP)(trees_cmd)


def trees_cmd(
    map_path: Path = typer.Argument(..., metavar="MAP", help="Voxel map (.parquet) from build."),
    output: Path = typer.Option(Path("trees.gpkg"), "-o", "--output", help="GeoPackage to write."),
    csv: Path = typer.Option(None, "--csv", help="Also write the trees as CSV."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    from orchardmap.cli.info import cli_errors

    with cli_errors():
        from orchardmap.errors import InputError
        from orchardmap.export.gis import write_gpkg
        from orchardmap.inventory import find_inventory, inventory_layers, write_trees_csv
        from orchardmap.voxels import VoxelMap

        if not map_path.exists():
            raise InputError(f"{map_path}: no such file")
        inv = find_inventory(VoxelMap.load(map_path))
        write_gpkg(output, inventory_layers(inv),
                   geometry_types={"trees": "Point", "rows": "LineString", "gaps": "Point"})
        if csv is not None:
            write_trees_csv(inv, csv)
        s = inv.summary()
        s["outputs"] = {"gpkg": str(output), "csv": str(csv) if csv else None}
        if as_json:
            typer.echo(json.dumps(s, indent=2))
            return
        for m in s["messages"]:
            typer.echo(m)
        typer.echo(f"{s['trees']} trees ({s['missing']} missing, {s['small']} small) in "
                   f"{s['rows']} rows -> {output}" + (f", {csv}" if csv else ""))
        for b in s["blocks"]:
            typer.echo(f"block {b['block']}: bearing {b['bearing_deg']:.3f}°, row spacing "
                       f"{b['row_spacing_m']:.2f} m, tree spacing {b['plant_spacing_m']:.2f} m, "
                       f"{b['rows']} rows")
