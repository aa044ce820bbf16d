"""Shared fixtures. The real recordings live read-only in ../shared/data/real beside the clone."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
REAL_DATA = REPO_ROOT.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """Folder of the real recordings (RoboSense bag + pcap, VLP-16 pcap, NMEA logs)."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real recordings not found at {REAL_DATA}")
    return REAL_DATA


@pytest.fixture(scope="session")
def sim_small(tmp_path_factory) -> Path:
    """OUTDIR of one simulated ``small`` drive (seed 0): scan.pcap, labels.npy, trees.csv,
    truth.json, poses.npy. Run once per test session."""
    from orchardmap.simulate import preset, simulate_drive

    out = tmp_path_factory.mktemp("sim_small")
    simulate_drive(out, preset("small"))
    return out
