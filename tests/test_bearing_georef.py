"""benchmarks/bearing_georef.py: the receiver's error groups switched off one at a time."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bearing_georef as bg  # noqa: E402

from orchardmap.simulate.gnss import GnssParams  # noqa: E402

FIELDS = ("sigma_h_m", "white_h_m", "sigma_v_m", "white_v_m", "sigma_heading_deg",
          "white_heading_deg", "sigma_pitch_deg")


def _errors(g) -> dict:
    return {n: getattr(g, n) for n in FIELDS}


def test_none_is_the_simulators_error_free_receiver():
    # the same fields scale_errors(0) zeroes (the CLI's --rtk-error-scale 0), no more
    ours, ref = GnssParams(), GnssParams()
    bg.keep_errors(ours, "none")
    ref.scale_errors(0.0)
    assert _errors(ours) == _errors(ref)
    assert all(v == 0.0 for v in _errors(ours).values())
    assert ours.latency_s == GnssParams().latency_s


def test_each_part_keeps_only_its_own_errors():
    full = _errors(GnssParams())
    assert all(v > 0 for v in full.values())
    kept = {"all": set(FIELDS), "none": set(),
            "vertical": {"sigma_v_m", "white_v_m"}, "horizontal": {"sigma_h_m", "white_h_m"},
            "position": {"sigma_h_m", "white_h_m", "sigma_v_m", "white_v_m"},
            "heading": {"sigma_heading_deg", "white_heading_deg", "sigma_pitch_deg"}}
    assert set(kept) == set(bg.PARTS)
    for part, names in kept.items():
        g = GnssParams()
        bg.keep_errors(g, part)
        assert _errors(g) == {n: (full[n] if n in names else 0.0) for n in FIELDS}, part


def test_unknown_part():
    with pytest.raises(ValueError, match="unknown part"):
        bg.keep_errors(GnssParams(), "latency")
