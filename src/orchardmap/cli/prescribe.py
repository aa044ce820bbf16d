"""``orchardmap prescribe``: the spray plan and the files sprayers and terminals read."""

from __future__ import annotations

import json
from pathlib import Path

import typer

HELP = """Turn a voxel map into the spray plan for a sprayer: per alley, direction, side, nozzle and station (the map's voxel, at most 0.25 m), the flow each nozzle sprays, in the formats valve controllers, ISOBUS terminals and GIS read.

Examples:

  orchardmap prescribe map_0.10.parquet --sprayer tower-airblast -o rx/

  orchardmap prescribe map_0.10.parquet --sprayer my-sprayer.toml --dose on-off --direction up -o rx/

  orchardmap prescribe map_0.10.parquet --sprayer low-6 --dose leaf-area --isoxml-version 3 -o rx/

Doses: on-off (spray where the band holds canopy), volume (tree-row-volume: q = 60·v·h·d·k L/min, k = dose_l_m3 of the sprayer file, default 0.094), leaf-area (the volume dose scaled by plant area density; needs a map with ray counts). --sprayer takes a TOML/YAML file or a shipped example: tower-airblast (on/off valves: the on-off dose), tower-pwm, low-6. For the volume and leaf-area doses the plan is checked against the canopy of the map (per metre of row, side and nozzle band: the flow the valves and nozzles give against the flow the dose asks, at the planned speed and over a scan of speeds); where the sprayer cannot meet the dose line (>= 90 % of the canopy within 80-120 %) a warning gives the figures (summary.json "dose_check").

Writes plan.parquet + plan.csv, TASKDATA/ (ISOXML v4.3 grid, one layer per nozzle section) + isoxml.zip, shapefile.zip (Rx/ folder), prescription.gpkg, summary.json, and report.html with a nozzle map per alley (station × nozzle height, per side). The controller lookup: orchardmap.prescription.Prescription.load("rx/").rates_at(lat, lon, heading_deg, speed_m_s).
"""

_DIRECTIONS = {"both": (1, -1), "up": (1,), "down": (-1,)}


def register(app: typer.Typer) -> None:
    app.command("prescribe", help=HELP)(prescribe_cmd)


def prescribe_cmd(
    map_path: Path = typer.Argument(..., metavar="MAP", help="Voxel map (.parquet) from build."),
    sprayer: str = typer.Option(..., "--sprayer", help="Sprayer file (TOML/YAML) or a shipped "
                                "example name (tower-airblast, tower-pwm, low-6)."),
    dose: str = typer.Option("volume", "--dose", help="on-off | volume | leaf-area"),
    outdir: Path = typer.Option(Path("rx"), "-o", "--output", help="Output folder."),
    direction: str = typer.Option("both", "--direction", help="up (along the row bearing) | "
                                  "down | both"),
    isoxml_version: int = typer.Option(4, "--isoxml-version", help="4 (v4.3) or 3 (v3.3, "
                                       "older terminals)."),
    grid_m: float = typer.Option(0.5, "--grid-m", help="ISOXML grid cell size, m."),
    min_canopy: float = typer.Option(0.5, "--min-canopy", help="Canopy starts this far above "
                                     "the ground, m (lower: trunks, weeds)."),
    antenna_height: float = typer.Option(2.0, "--antenna-height", help="Mapping antenna above "
                                         "the soil its wheels stand on, m (the terrain grid's grass height from the map's antenna "
                                         "path; the RTK plane without a grid)."),
    report: bool = typer.Option(True, "--report/--no-report", help="Nozzle maps per alley and "
                                "report.html."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    from orchardmap.cli.info import cli_errors
    from orchardmap.errors import InputError

    with cli_errors():
        if direction not in _DIRECTIONS:
            raise InputError(f"--direction must be up, down or both; got {direction!r}")
        from orchardmap.prescribe import prescribe

        doc = prescribe(map_path, sprayer, outdir, dose=dose,
                        directions=_DIRECTIONS[direction], isoxml_version=isoxml_version,
                        grid_m=grid_m, min_canopy_m=min_canopy,
                        antenna_height_m=antenna_height, report=report)
        check = doc.get("dose_check") or {}
        gwarn = ((doc.get("sources") or {}).get("ground_offset") or {}).get("warning")
        for msg in ([gwarn] if gwarn else []) + check.get("warnings", []):
            typer.secho(f"warning: {msg}", fg=typer.colors.YELLOW, err=True)
        if as_json:
            typer.echo(json.dumps(doc, indent=2))
            return
        typer.echo(f"{doc['sprayer']}, dose {doc['dose']}: {doc['alleys']} alleys × "
                   f"{len(doc['directions'])} direction(s), {doc['stations']} stations of "
                   f"{doc['step_m']} m, {doc['sections']} nozzles")
        typer.echo(f"volume {doc['volume_l']:.2f} L per pass vs uniform "
                   f"{doc['uniform_volume_l']:.2f} L: saving {doc['saving_pct']:.1f} %")
        typer.echo(f"canopy under an on command: {doc['canopy_covered_pct']:.2f} %; volume into "
                   f"cells without canopy: {doc['volume_into_empty_pct']:.2f} %")
        if check:
            meets = check.get("meets_m_s")
            typer.echo(f"dose check (map): {check['within_80_120_pct']:.1f} % of the canopy "
                       f"within 80-120 % of the dose at {check['speed_m_s']:g} m/s "
                       f"({check['dose_ratio']:.2f}x the target in all); "
                       + (f"met from {meets[0]:g} to {meets[1]:g} m/s" if meets else
                          f"not met (the line: >= {check['line_pct']:g} %)"))
        for key in ("ground", "density", "observed"):
            if doc["sources"].get(key):
                typer.echo(f"{key}: {doc['sources'][key]}")
        typer.echo(f"wrote {outdir}/: plan.parquet plan.csv TASKDATA/ isoxml.zip shapefile.zip "
                   f"prescription.gpkg summary.json" + (" report.html" if report else ""))
