"""Can the sprayer deliver the plan's dose on the map's canopy (prescribe.dose_check)?

On the synthetic map of box crowns (tests/test_prescribe.py: 0.55 m deep from the row centre to
the outermost voxel centre, 0.8–3.5 m above the ground) every figure is known: an on/off
tower sprays its full flow for any canopy, so its volume plan doses a multiple of the target
and the check says so; the same tower with PWM valves delivers what the dose asks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_prescribe import synthetic_map

from orchardmap.prescribe import make_plan
from orchardmap.prescription import Prescription
from orchardmap.sprayer import EXAMPLES, load_sprayer

DEPTH_M = 0.55  # crown half width 0.6 m: the outermost voxel's centre
K = 0.094
V_PLAN = 1.5


@pytest.fixture(scope="module")
def vmap():
    return synthetic_map()


def _asked(h_m: float, depth_m: float, v_m_s: float = V_PLAN) -> float:
    return 60.0 * v_m_s * h_m * depth_m * K


def test_on_off_tower_under_a_volume_dose_is_flagged_with_its_figures(vmap):
    plan = make_plan(vmap, load_sprayer("tower-airblast"), "volume")
    c = plan.dose_check
    assert c is not None
    # five full 0.5 m bands (0.8-3.3 m) and 0.2 m of the 3.3-3.8 m band: each nozzle's
    # 3.2 L/min against what the dose asks
    asked = 5 * _asked(0.5, DEPTH_M) + _asked(0.5, DEPTH_M * 0.2 / 0.5)
    assert c["dose_ratio"] == pytest.approx(6 * 3.2 / asked, rel=2e-3)
    assert c["within_80_120_pct"] == 0.0 and c["meets_m_s"] is None
    # at 2 m/s the full bands get 3.2 / asked(2 m/s) = 1.03x: 2.5 of the 2.7 m of canopy
    assert 3.2 / _asked(0.5, DEPTH_M, 2.0) == pytest.approx(1.0316, abs=1e-4)
    assert c["within_80_120_pct_by_speed"]["2"] == pytest.approx(100 * 2.5 / 2.7, abs=0.05)
    np.testing.assert_allclose(c["full_flow_depth_m"][:7], 3.2 / (60 * V_PLAN * 0.5 * K),
                               atol=1e-3)
    (msg,) = c["warnings"]
    assert "on/off valves cannot follow the volume dose" in msg
    assert "3.20 L/min" in msg and "0.0 % of the canopy within 80–120 %" in msg
    # the prescription carries it to the sprayer (spray prints it when it starts)
    rx = Prescription.from_plan(plan, vmap)
    assert rx.meta["dose_check"]["warnings"] == [msg]
    json.dumps(rx.meta)


def test_pwm_tower_meets_the_dose_over_the_speed_changes(vmap):
    plan = make_plan(vmap, load_sprayer("tower-pwm"), "volume")
    c = plan.dose_check
    assert c["within_80_120_pct"] == 100.0 and c["warnings"] == []
    assert c["dose_ratio"] == pytest.approx(1.0, abs=1e-3)
    lo, hi = c["meets_m_s"]
    assert lo <= 0.8 and hi >= 2.0
    assert c["asks_above_max_pct"] == 0.0 and c["canopy_above_bands_pct"] == 0.0


def test_canopy_above_the_bands_and_the_cli_warning(vmap, tmp_path):
    from typer.testing import CliRunner

    from orchardmap.cli.app import app

    plan = make_plan(vmap, load_sprayer("low-6"), "volume")
    c = plan.dose_check
    # the canopy from 1.95 to 3.5 m of 0.8-3.5 m lies above low-6's highest band
    assert c["canopy_above_bands_pct"] == pytest.approx(100 * 1.5 / 2.7, abs=0.5)
    assert any("above its highest band (1.95 m)" in w for w in c["warnings"])
    path = vmap.save(tmp_path / "map.parquet")
    res = CliRunner().invoke(app, ["prescribe", str(path), "--sprayer", "tower-airblast",
                                   "-o", str(tmp_path / "rx"), "--no-report"])
    assert res.exit_code == 0, res.output
    assert "warning: tower airblast" in res.output and "on/off valves" in res.output
    doc = json.loads((tmp_path / "rx" / "summary.json").read_text())
    assert doc["dose_check"]["within_80_120_pct"] == 0.0
    # the on-off dose has nothing to check
    assert make_plan(vmap, load_sprayer("tower-airblast"), "on-off").dose_check is None
    assert set(EXAMPLES) == {"tower-airblast", "tower-pwm", "low-6"}


def test_controller_warns_once_per_speed_outside_the_checked_range(vmap):
    from orchardmap.spray.controller import Controller

    rx = Prescription.from_plan(make_plan(vmap, load_sprayer("tower-pwm"), "volume"), vmap)
    rx.meta["dose_check"] = dict(rx.meta["dose_check"], meets_m_s=[0.9, 2.5])
    events = []
    ctrl = Controller(rx, on_event=lambda level, msg: events.append((level, msg)))
    for v in (1.2, 0.8, 0.7, 0.88, 1.0, 2.6, 2.7):
        ctrl._check_dose_speed(v)
    assert [lv for lv, _ in events] == ["warning", "info", "warning"]
    assert events[0][1].startswith("speed 0.80 m/s: the nozzles hold the dose from 0.9 to 2.5")
    assert "% of the map's canopy within 80–120 % at 0.8 m/s" in events[0][1]
