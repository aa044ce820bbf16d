"""benchmarks/bearing_floor.py: the bearing an ideal trunk finder gets under the receiver's
drift."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bearing_budget as bb  # noqa: E402
import bearing_floor as bf  # noqa: E402

from orchardmap.simulate import preset  # noqa: E402


def _two_passes(row_angle_deg: float, lean: float):
    """A track up the alley at x = -1 m, across the headland at y = 24 m and back down the
    alley at x = +1 m (row frame at ``row_angle_deg``, 1 m/s along the alleys, 10 Hz), its
    across-row error ``lean * y`` metres; ``(t, measured e, n, true e, n)``."""
    from orchardmap.simulate.frames import row2enu

    y = np.arange(0.0, 24.05, 0.1)
    turn = np.linspace(-1.0, 1.0, 41)[1:-1]  # 0.5 m/s across, nothing along
    x = np.r_[np.full(y.size, -1.0), turn, np.full(y.size, 1.0)]
    yy = np.r_[y, np.full(turn.size, y[-1]), y[::-1]]
    t = np.arange(x.size) * 0.1
    e, n, _ = row2enu(x, yy, np.zeros_like(x), row_angle_deg)
    me, mn, _ = row2enu(x + lean * yy, yy, np.zeros_like(x), row_angle_deg)
    return t, me, mn, e, n


@pytest.mark.parametrize("row_angle_deg", [12.75, 151.2])
def test_a_drift_growing_along_the_row_leans_the_trunks_line_by_its_slope(row_angle_deg):
    lean = 1e-3  # 1 mm per metre along the row: atan(0.001) = 0.0573 deg
    passes = bb.track_passes(*_two_passes(row_angle_deg, lean), row_angle_deg)
    assert [round(p[0], 6) for p in passes] == [-1.0, 1.0]
    ty = np.linspace(0.5, 23.5, 8)
    tx = np.zeros_like(ty)
    shift = bb.rtk_shift(tx, ty, passes)
    np.testing.assert_allclose(shift, lean * ty, atol=1e-9)
    row = np.zeros(ty.size, np.int64)
    deg = math.degrees(bb.line_direction(tx + shift, ty, row) - bb.line_direction(tx, ty, row))
    assert deg == pytest.approx(math.degrees(math.atan(lean)), abs=1e-9)


def test_a_receiver_without_errors_leaves_the_ideal_finder_on_the_truth():
    cfg = preset("citrus")
    cfg.seed = 5
    cfg.gnss.scale_errors(0.0)
    r = bf.floor_deg(cfg)
    assert r["passes"] == cfg.orchard.rows + 1
    assert abs(r["floor_deg"]) < 1e-9


def test_the_receivers_drift_leans_a_short_block_by_hundredths_of_a_degree():
    errs = [bf.floor_deg(bf._config("citrus", s, None, None, None, None))["floor_deg"]
            for s in range(10_000, 10_008)]
    rms = math.sqrt(np.mean(np.square(errs)))
    assert 0.005 < rms < 0.05  # 1.2 cm, 3 s over passes of 24 s: ~0.02 deg
    longer = [bf.floor_deg(bf._config("citrus", s, None, 100.0, None, None))["floor_deg"]
              for s in range(10_000, 10_008)]
    assert math.sqrt(np.mean(np.square(longer))) < rms / 2


def test_the_floor_is_the_drives_own_receiver(sim_small):
    # the simulated drive's NMEA, decoded from its scan.pcap, against its poses gives the
    # lean the floor draws from the drive's config without simulating the LiDAR
    truth = json.loads((sim_small / "truth.json").read_text())
    trees = [t for t in truth["trees"] if t["present"]]
    x = np.array([t["x_row"] for t in trees])
    y = np.array([t["y_row"] for t in trees])
    row = np.array([t["row"] for t in trees])
    passes = bb.pass_errors(sim_small, truth["row_angle_deg"], min_s=2.0)
    assert passes
    shift = bb.rtk_shift(x, y, passes)
    nmea = math.degrees(bb.line_direction(x + shift, y, row) - bb.line_direction(x, y, row))
    cfg = preset("small")
    ours = bf.floor_deg(cfg, min_s=2.0)
    assert ours["passes"] == len(passes)
    assert ours["floor_deg"] == pytest.approx(bb.signed_deg(nmea), abs=2e-4)


def test_summarise_counts_the_drives_above_the_target():
    s = bf.summarise([0.01, -0.06, 0.03, 0.051], 0.05)
    assert s["drives"] == 4
    assert s["above_target"] == 0.5
    assert s["max_deg"] == 0.06
    assert s["rms_deg"] == pytest.approx(math.sqrt((0.01**2 + 0.06**2 + 0.03**2 + 0.051**2) / 4))
    assert s["no_pass"] == 0


def test_summarise_leaves_drives_without_a_pass_out_and_counts_them():
    s = bf.summarise([0.01, math.nan, -0.06], 0.05)
    assert (s["drives"], s["no_pass"], s["above_target"], s["max_deg"]) == (2, 1, 0.5, 0.06)
    assert bf.summarise([math.nan], 0.05)["drives"] == 0
