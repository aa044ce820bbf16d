"""``orchardmap spray RX --simulate SIMDIR`` end to end: a sprayer drive with speed changes, a
stop and a fix dropout written into a pseudo-terminal, the spray loop reading it, the valve
messages received on 127.0.0.1 and scored against the true canopy. The orchard is the
ellipsoid-crown truth of test_prescribe with its perfect map, so the plan is known good where
the crowns fill a band and the loop is compared with it. Bounded: one alley, a ~22 s drive,
``spray`` stops by itself, the listener and the receiver thread stop with it."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from test_prescribe import _ellipsoid_orchard
from typer.testing import CliRunner

from orchardmap.spray.simdrive import VARIED_SPEEDS_M_S, make_drive

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="the simulated receiver is a Linux pty")


@pytest.fixture(scope="module")
def orchard(tmp_path_factory):
    from orchardmap.export.rx import write_prescription
    from orchardmap.prescribe import make_plan
    from orchardmap.sprayer import load_sprayer

    out = tmp_path_factory.mktemp("spray_sim")
    vmap, truth = _ellipsoid_orchard()
    (out / "truth.json").write_text(json.dumps(truth))
    write_prescription(make_plan(vmap, load_sprayer("low-6"), "volume"), vmap, out / "rx")
    return out, truth


def test_varied_drive_has_its_speeds_stop_and_dropout(orchard):
    _, truth = orchard
    d = make_drive(truth, speeds="varied", alleys=2)
    on_pass = d.alley >= 0
    steady = np.abs(np.gradient(d.speed_m_s, d.t_s)) < 1e-6
    cruise = np.unique(np.round(d.speed_m_s[on_pass & steady & (d.speed_m_s > 0)], 6))
    assert set(cruise) <= set(VARIED_SPEEDS_M_S)
    assert cruise.min() == 0.8 and cruise.max() == 2.0
    assert np.all(np.abs(np.diff(d.speed_m_s)) <= 0.5 * 0.01 + 1e-9)  # ≤ 0.5 m/s²
    t0, t1 = d.stop_s
    assert t1 - t0 == pytest.approx(3.0, abs=0.02)
    standing = d.speed_m_s == 0
    assert np.all(standing[(d.t_s > t0 + 0.01) & (d.t_s < t1 - 0.01)])
    # the dropout over the canopy, on a pass
    y_lo, y_hi = d.meta["y_canopy_m"]
    q = d.at(np.array(d.dropout_s))
    assert np.all((q["y"] > y_lo) & (q["y"] < y_hi))
    assert d.alley[np.searchsorted(d.t_s, d.dropout_s[0])] >= 0
    c = make_drive(truth, alleys=2)
    assert np.allclose(c.speed_m_s, 1.2) and c.stop_s is None
    # serpentine: the second alley is driven the other way
    mid = (c.y_m > y_lo) & (c.y_m < y_hi)
    assert np.isclose(c.heading_row_deg[mid & (c.alley == 0)], 0.0, atol=1e-6).all()
    assert np.isclose(c.heading_row_deg[mid & (c.alley == 1)], 180.0, atol=1e-6).all()
    assert mid[c.alley == 0].sum() * 0.01 * 1.2 == pytest.approx(y_hi - y_lo, abs=0.02)


@pytest.fixture(scope="module")
def simulated(orchard):
    from orchardmap.cli.app import app

    out, _ = orchard
    r = CliRunner().invoke(app, ["spray", str(out / "rx"), "--simulate", str(out), "--alleys",
                                 "1", "--speeds", "varied", "--json", "--log",
                                 str(out / "applied.parquet"), "--isoxml"])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout), out


def test_loop_delivers_the_plans_dose_through_speed_changes(simulated):
    s, _ = simulated
    loop, plan = s["loop"], s["plan"]
    assert s["speed_m_s"]["min_on_passes"] == 0.8 and s["speed_m_s"]["max"] == 2.0
    # the perfect map's plan gives the target where the crowns fill a band (above 1.05 m;
    # the crowns start at 0.8 m, inside the 0.75-1.05 m band). This map holds the voxels whose
    # centre lies in a crown, so a crown's surface lies on average at its outermost voxels'
    # outer face, half a voxel beyond the centre the plan takes (a LiDAR map's outermost
    # voxels hold the surface itself): 0.05 m of 0.6 m crowns, about 8 % under
    for b in plan["per_band"]:
        if b["band_m"][0] >= 1.05:
            assert 0.85 <= b["dose_l_m3"] / plan["target_dose_l_m3"] <= 1.05, b
    # through the real loop (receiver noise, 10 Hz fixes, extrapolation, the 20 Hz command
    # cycle) every tree side and band outside the dropout gets 80-120 % of the plan's dose
    assert s["loop_vs_plan"]["within_80_120_pct"] >= 90.0
    assert 0.9 <= s["loop_vs_plan"]["median_ratio"] <= 1.1
    # the record and the valve board agree on the volume (each command held one period)
    # (a missed cycle holds the previous command at the valves beyond its one period)
    assert loop["volume_l"] == pytest.approx(s["applied"]["volume_l"], rel=0.05)
    # standing still: off once the valves' latency and the last moving fix have passed
    assert loop["litres_standing_after_0_5_s"] == 0.0
    assert s["applied"]["time_off_s"]["stopped"] >= 2.5
    assert 0 < loop["saving_pct"] < 100
    assert s["valve_messages_lost"] == 0 and s["valve_bad"] == 0


def test_gap_stays_dry_and_fix_dropout_switches_off_and_back(simulated):
    s, _ = simulated
    assert len(s["loop"]["gaps"]) == 1  # the missing tree: 1.6 m between crowns
    assert s["loop"]["gaps_sprayed_inside_edges"] == 0
    f = s["faults"]
    # the last fixed solution is bridged for hold_s (1 s) from its arrival (its receiver's write
    # plus the link's reading): off from then, within one 50 ms cycle and the link's delay
    # (the loss itself is seen 0.1 s after it when the receiver writes on time: ~0.9 s after
    # the loss; on a loaded machine the receiver's epochs come unevenly, so that moves)
    assert 1.0 - 0.005 <= f["off_after_last_fixed_s"] <= 1.0 + 0.15
    assert f["sprayed_while_lost"] is False
    # resumed on the first cycle after the fix reached the loop, spraying within 1 s of its
    # return
    assert f["resumed_fix_age_s"] <= 0.1
    assert f["first_on_after_return_s"] <= 1.0
    assert s["applied"]["time_off_s"]["fix"] >= 1.0
    assert any("RTK-fixed" in w for w in s["applied"]["warnings"])


def test_simulated_drive_timelog_reads_back(simulated):
    from orchardmap.export.isoxml_timelog import L_MIN_TO_MM3_S, read_timelog

    s, _ = simulated
    r = read_timelog(s["isoxml"])
    assert r["values"].shape[0] == s["applied"]["commands"]
    # the TimeLog's litres: each command's flows held one period (the record's volume)
    litres = float(r["values"][:, 3:].sum()) / L_MIN_TO_MM3_S / 60.0 * 0.05
    assert litres == pytest.approx(s["applied"]["volume_l"], rel=1e-3)


def test_bad_simulate_and_option_inputs(orchard, tmp_path):
    from orchardmap.cli.app import app

    out, _ = orchard
    runner = CliRunner()
    cases = [
        (["spray", str(out / "rx")], "give --gnss and --valves"),
        (["spray", str(out / "rx"), "--simulate", str(out), "--isoxml"], "--isoxml needs --log"),
        (["spray", str(out / "rx"), "--simulate", str(tmp_path)], "no truth.json"),
        (["spray", str(out / "rx"), "--simulate", str(out), "--speeds", "fast"],
         "use constant or varied"),
    ]
    for args, msg in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 1, (args, r.output)
        assert msg in r.output and "Traceback" not in r.output
