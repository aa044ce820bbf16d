"""The demo pipeline (simulate → build → evaluate → report) and the evaluate/demo commands."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from orchardmap.cli.app import app


@pytest.fixture(scope="module")
def demo_run(sim_small, tmp_path_factory):
    """One ``orchardmap demo`` on the session's small drive, shared by every test here (the
    demo is the suite's slowest single step): its folder, printed output and summary. It also
    writes the cloud (``--cloud``), which the evaluation of it from the file is held to."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    res = CliRunner().invoke(app, ["demo", str(out), "--drive", str(sim_small), "--cloud"],
                             env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    return out, res.output, summary


@pytest.fixture(scope="module")
def demo_out(demo_run):
    out, _, summary = demo_run
    build = out / "build"
    return out, {"summary": summary, "report": out / "report" / "report.html",
                 "paths": {"maps": {v: build / f"map_{v:.2f}.parquet" for v in (0.1, 0.25, 0.5)},
                           "cloud": build / "cloud.las"}}


def test_demo_runs_end_to_end(demo_out):
    out, res = demo_out
    s = res["summary"]
    for method in ("paper", "improved"):
        for key in ("rmse_m", "rrmse_pct", "mape_pct", "n"):
            assert s[method][key] is not None
    # the small drive: 11 measured trees, both methods score them all
    assert s["paper"]["n"] == s["improved"]["n"] == 11
    assert s["improved"]["rmse_m"] < s["paper"]["rmse_m"]
    # measured on this drive (seed 0): improved 0.078 m, 1.5 %; paper 0.20 m
    assert s["improved"]["rmse_m"] < 0.10 and s["improved"]["mape_pct"] < 2.5
    ra = s["row_angle"]
    assert set(ra) >= {"estimated_deg", "from_trees_deg", "abs_error_deg"}
    # the same drive's row angle is held to 0.2° in the build tests (measured 0.158°)
    assert ra["rows"] == 3 and abs(ra["estimated_deg"] - 12.75) < 0.2
    study = {r["voxel_m"]: r for r in s["voxel_study"]}
    assert sorted(study) == [0.1, 0.25, 0.5]
    assert study[0.1]["voxels"] > study[0.25]["voxels"] > study[0.5]["voxels"]
    # the one missing tree of the small orchard shows as an empty column at every size
    assert all(r["missing_trees_total"] == 1 and r["missing_trees_empty"] == 1
               for r in study.values())
    rep = res["report"]
    assert rep.is_file() and rep.stat().st_size > 1_000_000  # plotly.js inlined
    figs = sorted(p.name for p in (out / "report" / "figures").glob("*.png"))
    assert figs == ["fig08_heading_histogram.png", "fig09_opposite_passes.png",
                    "fig10_voxel_maps.png", "fig10b_density.png", "fig11_height_scatter.png",
                    "fig13_error_vs_distance.png", "fig_inventory.png"]
    # the report shows the input's info: the map's and the recording's (sensors, NMEA, fixes)
    import html

    text = html.unescape(rep.read_text())
    inputs = text[text.index("<h2>Inputs</h2>"):]
    assert '"recording"' in inputs and '"fix_quality"' in inputs and '"rpm"' in inputs
    # each voxel size's own work is timed and accounted (no ordering of timings is asserted:
    # the machine may be loaded): its own seconds lie inside its build-alone time, which lies
    # inside the shared run's, which holds every size's own work
    for r in study.values():
        assert 0 < r["voxel_s"] <= r["build_alone_s"] <= r["build_s"]
    assert sum(r["voxel_s"] for r in study.values()) <= study[0.1]["build_s"]
    assert len({r["build_s"] for r in study.values()}) == 1  # one shared run
    # the demo ends with a prescription, its nozzle maps in the report
    rx = s["prescription"]
    assert rx["dose"] == "volume" and 0 < rx["saving_pct"] < 100
    assert (out / "rx" / "TASKDATA" / "TASKDATA.XML").is_file()
    assert "<h2>Prescription</h2>" in text and "nozzle map" in text


def test_evaluate_command_json(demo_out, sim_small):
    out, res = demo_out
    maps = res["paths"]["maps"]
    r = CliRunner().invoke(app, ["evaluate", str(maps[0.25]), "--trees",
                                 str(sim_small / "trees.csv"), "--points",
                                 str(res["paths"]["cloud"]), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    # the demo took the build's points in memory (float64 row frame), the file holds them as
    # millimetres in UTM: the same trees, heights within about a millimetre
    d = res["summary"]
    assert d["inputs"]["points"] == "in memory, from the build"
    assert d["height_source"] == s["height_source"] == "points"
    for method in ("paper", "improved"):
        assert s[method]["n"] == d[method]["n"]
        assert s[method]["rmse_m"] == pytest.approx(d[method]["rmse_m"], abs=1e-3)
        assert s[method]["rmse_m"] != d[method]["rmse_m"]  # two paths, not one read twice
    assert s["paper"]["n"] == 11 and "abs_error_deg" in s["row_angle"]
    ra = s["row_angle"]
    assert ra["sem_deg"] == pytest.approx(ra["sd_deg"] / 3 ** 0.5)
    # the voxel map alone still answers
    r = CliRunner().invoke(app, ["evaluate", str(maps[0.1]), "--trees",
                                 str(sim_small / "trees.csv")])
    assert r.exit_code == 0, r.output
    assert "improved" in r.output and "row angle" in r.output
    # the error against the sheet comes with the sheet's own uncertainty
    flat = " ".join(r.output.split())  # the terminal table wraps long lines
    assert "per-row SD" in flat and "standard error of the mean" in flat


def test_evaluate_command_bad_input(tmp_path, sim_small):
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "none.parquet"), "--trees",
                                 str(sim_small / "trees.csv")])
    assert r.exit_code == 1
    assert "error:" in r.output and "Traceback" not in r.output


def test_demo_command_prints_the_summary_and_the_report_path(demo_run):
    # the small drive keeps the suite quick; the default demo drive is checked by the
    # benchmark (benchmarks/bench_demo.py) and by hand
    folder, out, _ = demo_run
    for text in ("paper", "improved", "voxel size", "row angle", "simulated truth 12.750°",
                 "prescription (tower airblast", "report:", "point cloud:", "CPU s)"):
        assert text in out
    flat = " ".join(out.split())
    for text in ("per-row SD", "standard error of the mean",
                 "drive: preset small (seed 0), 3 rows x 4 trees"):
        assert text in flat
    assert (folder / "report" / "report.html").is_file()
    assert f"report: {folder / 'report' / 'report.html'}" in flat


def test_demo_preset_is_the_default_and_stays_short():
    """The default demo drive: enough trees for representative figures, short enough for the
    one-minute demo (its duration is what the simulator and the build work through)."""
    import inspect

    from orchardmap.demo import run_demo
    from orchardmap.simulate import build_scene, preset

    assert inspect.signature(run_demo).parameters["preset"].default == "demo"
    scene = build_scene(preset("demo"))
    o = scene.orchard
    assert (o.params.rows, o.params.trees_per_row) == (3, 24)
    assert int(o.present.sum()) >= 66
    duration_s = scene.grid.time_s[-1] - scene.grid.time_s[0]
    assert 75.0 < duration_s < 90.0
    # both alleys between the rows are driven, one each way
    assert set(np.unique(scene.grid.alley[scene.grid.alley >= 0])) == {0, 1}
