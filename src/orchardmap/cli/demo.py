"""``orchardmap demo``: the whole pipeline on a simulated drive, in one command."""

from __future__ import annotations

import json
from pathlib import Path

import typer

HELP = """Simulate an orchard drive (3 rows of 24 trees, both alleys between them, about 85 s), build its voxel maps at 0.1, 0.25 and 0.5 m (rays walked at 0.25 m), score them against the simulated field sheet, and write the HTML report. The summary is also written to OUTDIR/summary.json.

Examples:

  orchardmap demo

  orchardmap demo out/demo --seed 3

  orchardmap demo out/quick --preset small

  orchardmap demo out/paper --preset paper --seed 2 --json

  orchardmap demo out/again --drive out/demo/sim

  orchardmap demo out/demo --cloud    # also write build/cloud.las (about 630 MB)
"""


def register(app: typer.Typer) -> None:
    app.command("demo", help=HELP)(demo)


def demo(
    outdir: Path = typer.Argument(Path("out/demo"), help="Output folder."),
    preset: str = typer.Option("demo", "--preset",
                               help="demo | small | paper | bumpy | slope"),
    seed: int = typer.Option(0, "--seed", help="Simulator seed."),
    attitude: str = typer.Option(None, "--attitude", help="Build attitude: auto | ground | "
                                 "receiver | none"),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    drive: Path = typer.Option(None, "--drive", help="Use this simulated drive (an "
                               "`orchardmap simulate` folder) instead of simulating one."),
    cloud: bool = typer.Option(False, "--cloud", help="Also write the georeferenced point "
                               "cloud as OUTDIR/build/cloud.las (the evaluation takes the "
                               "points in memory and does not need it)."),
) -> None:
    import os

    # One BLAS thread: the pipeline's BLAS calls are short dot products and 3x3 eigenproblems,
    # where a second OpenBLAS thread only spins (on a loaded 2-core machine it doubled the
    # build's CPU time). Read when numpy loads, which the command line has not done yet.
    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from orchardmap.cli.info import cli_errors

    with cli_errors():
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        from orchardmap.demo import run_demo

        err = Console(stderr=True)
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[n]}"),
                      TimeElapsedColumn(), console=err, transient=True,
                      disable=not err.is_terminal) as prog:
            def step(name):
                task = prog.add_task(name, total=None, n="")

                def update(done, total):
                    prog.update(task, completed=done, total=total or None, n=f"{done:,}")
                return update

            out = run_demo(outdir, preset=preset, seed=seed, attitude=attitude, step=step,
                           sim_dir=drive, cloud=cloud)
        s = out["summary"]
        if as_json:
            typer.echo(json.dumps(s, indent=2, default=str))
            return
        _print(s, out.get("report"), out["paths"].get("cloud"))


def _print(s: dict, report, cloud=None) -> None:
    from rich.console import Console
    from rich.table import Table

    from orchardmap.cli.evaluate import fmt as f
    from orchardmap.cli.evaluate import height_table, row_angle_line

    con = Console()
    con.print(height_table(s, "tree height vs the simulated field sheet", ("paper", "improved"),
                           r2=False))
    v = Table(title="voxel size")
    for c in ("voxel m", "voxels", "file kB", "rays", "voxel work s", "height RMSE m",
              "gaps empty", "missing empty"):
        v.add_column(c, justify="right")
    for r in s.get("voxel_study", []):
        rays = r.get("rays")
        v.add_row(f(r["voxel_m"], 2), f(r["voxels"]), f(r["file_bytes"] / 1000, 1),
                  "–" if rays is None else ("yes" if rays else "no"),
                  f(r.get("voxel_s"), 2), f(r["height_rmse_m"]),
                  f"{f(r['gaps_empty'])}/{f(r['gaps_total'])}",
                  f"{f(r['missing_trees_empty'])}/{f(r['missing_trees_total'])}")
    con.print(v)
    con.print(row_angle_line(s["row_angle"]))
    truth = (s.get("build") or {}).get("truth") or {}
    if truth.get("row_angle_true_deg") is not None:
        # a simulated drive knows the true bearing: the field sheet's own fit is noisy on short rows
        line = (f"  simulated truth {f(truth['row_angle_true_deg'])}°: map error "
                f"{f(abs(truth.get('row_angle_error_deg', float('nan'))))}°")
        if (truth.get("ground") or {}).get("f1") is not None:
            line += f", ground F1 {f(truth['ground']['f1'])}"
        if (truth.get("tree_position") or {}).get("median_m") is not None:
            line += f", tree position error {f(truth['tree_position']['median_m'] * 100, 1)} cm"
        con.print(line)
    rx = s.get("prescription")
    if rx:
        con.print(f"prescription ({rx['sprayer']}, {rx['dose']}): {f(rx['volume_l'])} L against "
                  f"{f(rx['uniform_volume_l'])} L uniform, saving {f(rx['saving_pct'])} %"
                  + (f"; dose check {f(rx['dose_within_80_120_pct'])} % of the canopy within "
                     f"80-120 %" if rx.get("dose_within_80_120_pct") is not None else ""))
        for msg in rx.get("dose_warnings") or []:
            con.print(f"[yellow]warning: {msg}[/yellow]")
    tm = s["timing_s"]
    d = s.get("drive") or {}
    if d.get("rows"):
        con.print(f"drive: preset {d['preset']} (seed {d['seed']}), {d['rows']} rows x "
                  f"{d['trees_per_row']} trees, {d['duration_s']:.0f} s")
    # wall and CPU seconds per step: on a loaded machine the wall time is what else runs
    cpu = s.get("timing_cpu_s") or {}
    con.print("time: " + ", ".join(
        f"{k} {v:.1f} s" + (f" ({cpu[k]:.1f} CPU s)" if k in cpu else "") for k, v in tm.items()))
    if cloud:
        con.print(f"point cloud: {cloud}")
    if report:
        con.print(f"report: {report}")
