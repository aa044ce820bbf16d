"""The as-applied record as an ISOXML TimeLog: TASKDATA.XML valid against the official schema
(the shared copy), the TLG header's structure against the same schema, read back through the
isoxml package and the binary decoded by its header to the record's own values."""

from __future__ import annotations

import math

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_isoxml import shared_schema

from orchardmap.errors import InputError
from orchardmap.export.isoxml_timelog import (
    L_MIN_TO_MM3_S,
    header_for_schema,
    read_timelog,
    write_timelog,
)
from orchardmap.spray.applied import AppliedLog
from orchardmap.spray.controller import Command
from orchardmap.sprayer import load_sprayer

T0 = 1_797_465_599.0  # 23:59:59 UTC: the log crosses midnight


@pytest.fixture(scope="module")
def applied(tmp_path_factory):
    sp = load_sprayer("low-6")
    sections = [f"{side} {n + 1}" for side in sp.sides for n in range(sp.n_nozzles)]
    meta = {"sections": sections, "sprayer": sp.model_dump(mode="json"), "latency_s": 0.15}
    out = tmp_path_factory.mktemp("tlg")
    log = AppliedLog(out / "applied.parquet", sections, 0.05, chunk=7)
    g = np.random.default_rng(3)
    for k in range(60):
        flows = np.where(g.random(12) < 0.4, 0.0, np.round(g.uniform(0.3, 1.6, 12), 3))
        silent = k < 3
        cmd = Command(T0 + 0.05 * k, k + 1, flows if not silent else np.zeros(12),
                      bool(flows.any()) and not silent,
                      math.nan if silent else 40.18 + 1e-6 * k,
                      math.nan if silent else 116.97 + 2e-6 * k, 12.75, 1.2 + 0.01 * k,
                      -1 if silent else (5 if k == 30 else 4), 0.2,
                      "silent" if silent else "")
        log.add(cmd, 0.1)
    log.close()
    return out / "applied.parquet", meta, out


def test_timelog_valid_and_reads_back(applied):
    path, meta, out = applied
    folder = write_timelog(path, meta, out / "taskdata")
    # TASKDATA.XML against the shared official schema; the header's structure too (its empty
    # attributes, the standard's "in the binary", given typed placeholders; its DET
    # references point into TASKDATA.XML)
    schema = shared_schema(4)
    schema.validate(str(folder / "TASKDATA.XML"))
    errs = [e for e in schema.iter_errors(header_for_schema((folder / "TLG00001.XML")
                                                            .read_bytes()))
            if "IDREF" not in str(e.reason)]
    assert errs == []
    r = read_timelog(folder)
    t = pq.read_table(path).to_pydict()
    n = len(t["time_s"])
    assert r["values"].shape == (n, 3 + 12)
    assert r["task"].status.value == "4"
    assert [d for d, _ in r["dlv"]] == [141, 161, 397] + [37] * 12
    assert r["dlv"][3][1] == "DET2" and r["dlv"][-1][1] == "DET13"
    np.testing.assert_allclose(r["time_s"], t["time_s"], atol=5e-4)
    flows = np.column_stack([t[c] for c in t if c.startswith("flow_l_min_")])
    np.testing.assert_allclose(r["values"][:, 3:] / L_MIN_TO_MM3_S, flows, atol=1e-4)
    on = flows > 0
    np.testing.assert_array_equal(r["values"][:, 0], on.any(axis=1))
    # condensed work state: 2 bits a section, section 1 lowest, 13-16 not installed (11)
    cond = r["values"][:, 1] & 0xFFFFFFFF
    for s in range(16):
        bits = (cond >> (2 * s)) & 3
        np.testing.assert_array_equal(bits, on[:, s].astype(int) if s < 12 else 3)
    np.testing.assert_allclose(r["values"][:, 2], np.rint(np.array(t["speed_m_s"]) * 1000),
                               atol=1)
    # positions: the record's where known; before the first, status 15 (not available)
    lat = np.array(t["lat_deg"], float)
    ok = np.isfinite(lat)
    np.testing.assert_allclose(r["lat_deg"][ok], lat[ok], atol=6e-8)
    assert list(r["status"][:3]) == [15, 15, 15] and r["status"][3] == 4
    assert r["status"][30] == 5 and r["status"][29] == 4  # the float epoch


def test_timelog_refuses_a_record_of_another_sprayer(applied):
    path, meta, out = applied
    with pytest.raises(InputError, match="flow columns"):
        write_timelog(path, {**meta, "sections": meta["sections"][:6]}, out / "bad")
