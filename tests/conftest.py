"""Shared fixtures. The real recordings live read-only in ../shared/data/real beside the clone,
the peer references in ../shared/data/reference.

Outside CI a missing reference, browser or dev dependency skips what needs it; with ``CI=true``
it fails the run (:func:`missing`), so a CI job cannot pass with a feature's checks silently off.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
REAL_DATA = SHARED / "data" / "real"
REFERENCE_DATA = SHARED / "data" / "reference"
IN_CI = os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def missing(reason: str):
    """Skip with ``reason`` outside CI; fail under ``CI=true`` (nothing may be silently off)."""
    if IN_CI:
        pytest.fail(f"{reason} (CI=true: what the tests need must be present)", pytrace=False)
    pytest.skip(reason)


def require_module(name: str):
    """``pytest.importorskip`` that fails under ``CI=true`` (a declared dev dependency)."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        missing(f"{name} not importable ({exc}); `pip install -e .[dev]` installs it")


def require_path(path: Path, what: str) -> Path:
    """``path`` if it exists, else :func:`missing`."""
    if not path.exists():
        missing(f"{what} not found at {path}")
    return path


@pytest.fixture(scope="session")
def real_data() -> Path:
    """Folder of the real recordings (RoboSense bag + pcap, VLP-16 pcap, NMEA logs)."""
    return require_path(REAL_DATA, "real recordings")


@pytest.fixture(scope="session")
def reference_data() -> Path:
    """Folder of the peer references (points decoded by other projects' software)."""
    return require_path(REFERENCE_DATA, "peer references")


@pytest.fixture(scope="session")
def sim_small(tmp_path_factory) -> Path:
    """OUTDIR of one simulated ``small`` drive (seed 0): scan.pcap, labels.npy, trees.csv,
    truth.json, poses.npy. Run once per test session."""
    from orchardmap.simulate import preset, simulate_drive

    out = tmp_path_factory.mktemp("sim_small")
    simulate_drive(out, preset("small"))
    return out


@pytest.fixture(scope="session")
def farm_small(tmp_path_factory) -> Path:
    """OUTDIR of the simulated ``farm-small`` farm (seed 0): drive1/, drive2/ (scan.pcap,
    labels.npy, truth.json), blocks/A, blocks/B (truth.json, trees.csv), farm.json."""
    from orchardmap.simulate.farm import farm_preset, simulate_farm

    out = tmp_path_factory.mktemp("farm_small")
    simulate_farm(out, farm_preset("farm-small"))
    return out


@pytest.fixture(scope="session")
def farm_small_built(farm_small, tmp_path_factory) -> Path:
    """``orchardmap build`` of both farm-small drives together into one farm folder, its four
    parts on two worker processes, the first part ending last (tests/_farm_order.py; the
    order they ended in is in ``parts_order.json`` beside the folder)."""
    import json

    import _farm_order

    import orchardmap.parallel as par
    from orchardmap.farm.build import build_farm

    out = tmp_path_factory.mktemp("farm_small_built") / "farm"
    order: list[int] = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(par, "run_tasks", _farm_order.first_part_last(par.run_tasks, order))
        build_farm([farm_small], out, workers=2)
    (out.parent / "parts_order.json").write_text(json.dumps(order))
    return out


#: chunk length of the time-chunk tests: the small drive (21.6 s) in two chunks
SMALL_CHUNK_S = 11.0


@pytest.fixture(scope="session")
def small_chunked(sim_small, tmp_path_factory):
    """The small drive built in time chunks in this process (``orchardmap.parallel``), its
    chunk results kept, scored against its truth and its cloud written (``cloud.las``
    beside the work folder): ``(BuildResult, work folder)``, the reference of the
    executors."""
    from orchardmap.parallel import build_drive

    work = tmp_path_factory.mktemp("small_chunked") / ".work"
    res = build_drive(sim_small / "scan.pcap", workers=1, chunk_s=SMALL_CHUNK_S,
                      work_dir=work, keep_work=True, truth_dir=sim_small,
                      points_path=work.parent / "cloud.las")
    return res, work
