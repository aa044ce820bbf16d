"""Prescription: sprayer file, plan on a synthetic map with exactly known canopy, the outputs
read back by independent readers (xmlschema with the official XSDs, the isoxml package, numpy,
pyogrio), and the controller lookup."""

from __future__ import annotations

import json
import math
import tomllib
import zipfile

import numpy as np
import pytest
from test_isoxml import shared_schema

from orchardmap.errors import ConfigError, InputError
from orchardmap.prescribe import make_plan
from orchardmap.prescription import Prescription
from orchardmap.sprayer import EXAMPLES, load_sprayer, parse_sprayer
from orchardmap.voxels import VoxelMap

V = 0.1
ROWS_X = (0.0, 4.5, 9.0)
TREES_Y = np.arange(8) * 1.5
MISSING = (1, 4)  # row 1, tree 4: a 3 m gap between crowns 1 m long
GROUND_Z = -2.0
CROWN = dict(half_x=0.6, half_y=0.5, z_low=0.8, z_high=3.5)  # above the ground


def synthetic_map() -> VoxelMap:
    """Box crowns on a flat ground 2 m below the origin (the antenna's first fix)."""
    ii, jj, kk = [], [], []
    for r, x0 in enumerate(ROWS_X):
        for t, y0 in enumerate(TREES_Y):
            if (r, t) == MISSING:
                continue
            i = np.arange(round((x0 - CROWN["half_x"]) / V), round((x0 + CROWN["half_x"]) / V))
            j = np.arange(round((y0 - CROWN["half_y"]) / V), round((y0 + CROWN["half_y"]) / V))
            k = np.arange(round((GROUND_Z + CROWN["z_low"]) / V),
                          round((GROUND_Z + CROWN["z_high"]) / V))
            g = np.meshgrid(i, j, k, indexing="ij")
            ii.append(g[0].ravel()), jj.append(g[1].ravel()), kk.append(g[2].ravel())
    i, j, k = (np.concatenate(a) for a in (ii, jj, kk))
    n = i.size
    # the points fill every voxel from its bottom to its top
    return VoxelMap(V, i, j, k, np.full(n, 10), np.zeros(n), np.ones(n), np.ones(n), k * V,
                    (k + 1) * V,
                    origin={"lat": 40.18, "lon": 116.97, "h": 25.0}, row_angle_deg=12.75,
                    build_summary={"attitude": {"terrain_gradient": [0.0, 0.0]}})


@pytest.fixture(scope="module")
def vmap():
    return synthetic_map()


@pytest.fixture(scope="module")
def low6():
    return load_sprayer("low-6")


@pytest.fixture(scope="module")
def tower():
    return load_sprayer("tower-airblast")


# ---------------------------------------------------------------------- sprayer file
def test_shipped_sprayers():
    tower = load_sprayer("tower-airblast")
    low = load_sprayer(EXAMPLES["low-6"])
    assert tower.n_nozzles == 8 and tower.valve.kind == "on-off"
    assert tower.nozzles[-1].band_high_m >= 4.0
    assert low.n_nozzles == 6 and low.n_sections == 12 and low.valve.kind == "pwm"
    assert [n.height_m for n in low.nozzles] == [0.3, 0.6, 0.9, 1.2, 1.5, 1.8]
    # a PWM valve's minimum flow: its curve's lowest fraction of max, not zero
    np.testing.assert_allclose(low.min_flow_l_min(), 0.22 * 1.6)
    assert low.valve.duty_for([0.0, 1.0]).tolist() == [0.0, 100.0]


def test_bad_sprayer_fields_each_named(tmp_path):
    data = tomllib.loads(EXAMPLES["low-6"].read_text())
    data["nozzles"][0]["height_m"] = 12.0
    data["nozzles"][2]["flow_min_l_min"] = 2.0
    data["latency_s"] = -0.2
    del data["planned_speed_m_s"]
    with pytest.raises(ConfigError) as exc:
        parse_sprayer(data, "bad.toml")
    msg = str(exc.value)
    assert "4 bad fields" in msg
    assert "nozzles.0.height_m" in msg and "12.0" in msg
    assert "nozzles.2: flow_min_l_min (2.0) is above flow_max_l_min (1.6)" in msg
    assert "latency_s" in msg and "-0.2" in msg
    assert "planned_speed_m_s: missing" in msg
    bad = tmp_path / "s.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="s.yaml"):
        load_sprayer(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_sprayer(tmp_path / "none.toml")
    data = tomllib.loads(EXAMPLES["low-6"].read_text())
    data["pressure_max_bar"] = 2.0
    with pytest.raises(ConfigError, match=r"pressure_max_bar \(2.0\) is below pressure_bar"):
        parse_sprayer(data, "bad.toml")
    del data["pressure_bar"]
    with pytest.raises(ConfigError, match="pressure_max_bar needs pressure_bar"):
        parse_sprayer(data, "bad.toml")


# ---------------------------------------------------------------------- plan
def test_plan_depth_and_volume_dose_exact(vmap, low6):
    plan = make_plan(vmap, low6, "volume")
    np.testing.assert_allclose(plan.block.rows_x_m, ROWS_X, atol=V)
    np.testing.assert_allclose(plan.block.alleys_x_m, [2.25, 6.75], atol=V)
    c = plan.cells
    # a window inside tree 2's crown, bands 0.75-1.95 m: the crown's surface lies somewhere in
    # its outermost voxels (0.5-0.6 m from the row centre; a map holds no across-row point
    # extent), so the depth is their centre, 0.55 m: what a surface anywhere in that voxel
    # gives on average
    depth = CROWN["half_x"] - V / 2
    w = int((TREES_Y[2] - c.y0_m) // c.step_m)
    d = c.depth_m[0, :, w, 3:]
    np.testing.assert_allclose(d, depth, atol=1e-9)
    q = 60 * low6.planned_speed_m_s * 0.3 * depth * low6.dose_l_m3
    np.testing.assert_allclose(plan.half_rate_l_min[0, :, w, 3:], q)
    # the lowest band (0.15-0.45 m) is off; 0.45-0.75 m holds no canopy but the crowns' base
    # (0.8 m) lies within its 0.1 m margin: the least flow the valve gives (below_min = min)
    np.testing.assert_array_equal(plan.half_on[0, :, w, 0], False)
    np.testing.assert_allclose(plan.half_rate_l_min[0, :, w, 1], low6.min_flow_l_min()[1])
    # band 0.75-1.05 holds canopy from 0.8 m: depth 0.55 × (0.25 / 0.3)
    np.testing.assert_allclose(c.depth_m[0, :, w, 2], depth * 0.25 / 0.3, atol=1e-9)
    # driving +y the left side faces the row at lower x; -y the other one
    assert plan.section_half(0)[0] == 0 and plan.section_half(1)[0] == 1


def test_band_from_the_points_not_the_whole_voxel(low6):
    """A crown base whose points fill only the upper part of its voxels: the band below the
    voxels' bottom edge stays off, the band the points are in opens."""
    m = synthetic_map()
    base = m.k == m.k.min()  # the crowns' lowest layer, 0.8-0.9 m above the ground
    zmin = np.where(base, m.k * V + 0.06, m.z_min_m)
    m2 = VoxelMap(V, m.i, m.j, m.k, m.count, m.mean_intensity, m.frames, m.passes, zmin,
                  m.z_max_m, origin=m.origin, row_angle_deg=m.row_angle_deg,
                  build_summary=m.build_summary)
    # band 0.45-0.75 m with a margin of 0.1 m reaches 0.85 m: the full voxel (0.8-0.9)
    # touches it, points from 0.86 m do not
    sp = low6.model_copy(update={"band_margin_m": 0.1})
    c_full = make_plan(m, sp, "on-off").cells
    c_pts = make_plan(m2, sp, "on-off").cells
    w = int((TREES_Y[2] - c_full.y0_m) // c_full.step_m)
    assert c_full.near[0, :, w, 1].all() and not c_pts.near[0, :, w, 1].any()
    assert c_pts.near[0, :, w, 2:].all()  # the bands with the crown stay open
    # the depth (volume dose) counts the canopy's part of its band: from the crown base's
    # lowest point (0.86 m) up, not from the base voxel's bottom (0.8 m)
    depth = CROWN["half_x"] - V / 2
    np.testing.assert_allclose(c_full.depth_m[0, :, w, 2], depth * 0.25 / 0.3, atol=1e-9)
    np.testing.assert_allclose(c_pts.depth_m[0, :, w, 2], depth * 0.19 / 0.3, atol=1e-9)
    # inside a crown the canopy goes through each voxel whatever the span of its few points:
    # points 2 cm inside every voxel's bottom and top change only the crown's base and top
    m3 = VoxelMap(V, m.i, m.j, m.k, m.count, m.mean_intensity, m.frames, m.passes,
                  m.z_min_m + 0.02, m.z_max_m - 0.02, origin=m.origin,
                  row_angle_deg=m.row_angle_deg, build_summary=m.build_summary)
    c_in = make_plan(m3, sp, "volume").cells
    np.testing.assert_allclose(c_in.depth_m[0, :, w, 3:], depth, atol=1e-9)
    np.testing.assert_allclose(c_in.depth_m[0, :, w, 2], depth * 0.23 / 0.3, atol=1e-6)  # float32


def test_plan_off_in_missing_tree_gap_and_saving(vmap, tower):
    plan = make_plan(vmap, tower, "on-off")
    c = plan.cells
    y_gap = TREES_Y[4]
    w_lo = int(math.ceil((TREES_Y[3] + CROWN["half_y"] - c.y0_m) / c.step_m))
    w_hi = int((TREES_Y[5] - CROWN["half_y"] - c.y0_m) // c.step_m)
    assert w_lo <= (y_gap - c.y0_m) / c.step_m < w_hi
    # row 1 faces alley 0 (half 1) and alley 1 (half 0): all off through the 2 m gap
    assert not plan.half_on[0, 1, w_lo:w_hi].any()
    assert not plan.half_on[1, 0, w_lo:w_hi].any()
    w_tree = int((y_gap - c.y0_m) // c.step_m)
    assert plan.half_on[0, 0, w_tree, 1:6].all()  # row 0 has its tree 4 there
    from orchardmap.export.rx import summary

    s = summary(plan, vmap)
    assert s["canopy_covered_pct"] == 100.0
    # 7 nozzles open per station in a crown: 0.8-3.3 m, 3.3-3.8 m (top at 3.5 m) and 0.3-0.8 m,
    # whose band holds no canopy but has the crowns' base within its 0.1 m margin
    assert s["volume_into_empty_pct"] == pytest.approx(100 / 7, abs=1e-3)
    assert 0 < s["saving_pct"] < 100
    # uniform: every nozzle at full flow through every station of every alley
    uni = tower.column("flow_max_l_min").sum() * 2 / 60 * c.step_m / tower.planned_speed_m_s
    assert s["uniform_volume_l"] == pytest.approx(uni * plan.n_stations * 2, abs=1e-3)


def test_leaf_area_needs_density(vmap, low6):
    with pytest.raises(InputError, match="leaf-area dose needs plant area density"):
        make_plan(vmap, low6, "leaf-area")
    with pytest.raises(InputError, match="unknown dose"):
        make_plan(vmap, low6, "litres")


def test_leaf_area_scales_with_density(low6):
    m = synthetic_map()
    # pass-throughs: the first tree of each row twice as open as the others
    open_tree = np.abs((m.j + 0.5) * V - TREES_Y[0]) < 0.6
    m.rays_through = np.where(open_tree, 40, 10).astype(np.uint32)
    vol = make_plan(m, low6, "volume")
    leaf = make_plan(m, low6, "leaf-area")
    c = vol.cells
    w0 = int((TREES_Y[0] - c.y0_m) // c.step_m)
    w2 = int((TREES_Y[2] - c.y0_m) // c.step_m)
    np.testing.assert_allclose(leaf.half_rate_l_min[0, 0, w2, 3:],
                               vol.half_rate_l_min[0, 0, w2, 3:])
    pad_open = -math.log(1 - 10 / 50) / (0.5 * V)
    pad_dense = -math.log(1 - 10 / 20) / (0.5 * V)
    np.testing.assert_allclose(leaf.half_rate_l_min[0, 0, w0, 3:],
                               vol.half_rate_l_min[0, 0, w0, 3:] * pad_open / pad_dense)


# ---------------------------------------------------------------------- outputs
@pytest.fixture(scope="module", params=[4, 3])
def rx_dir(request, tmp_path_factory, vmap, low6):
    from orchardmap.export.rx import write_prescription

    out = tmp_path_factory.mktemp(f"rx_v{request.param}")
    plan = make_plan(vmap, low6, "volume")
    write_prescription(plan, vmap, out, isoxml_version=request.param, grid_m=0.5)
    return out, plan, request.param


def test_outputs_present(rx_dir):
    out, plan, version = rx_dir
    names = {p.name for p in out.iterdir()}
    assert {"plan.parquet", "plan.csv", "TASKDATA", "isoxml.zip", "shapefile.zip",
            "prescription.gpkg", "summary.json"} <= names
    s = json.loads((out / "summary.json").read_text())
    assert s["isoxml_version"] == ("4.3" if version == 4 else "3.3")
    import pandas as pd

    df = pd.read_csv(out / "plan.csv")
    assert list(df.columns[:12]) == ["alley", "direction", "station_m", "lat", "lon",
                                     "heading_deg", "side", "nozzle", "band_low_m",
                                     "band_high_m", "rate_l_min", "on"]
    assert len(df) == plan.rate_l_min.size
    # the step defaults to the map's voxel (0.1 m), never over 0.25 m
    steps = np.diff(np.unique(df.station_m))
    np.testing.assert_allclose(steps, V, atol=1e-6)
    assert s["step_m"] == pytest.approx(V)
    assert s["volume_l"] == pytest.approx(
        (df.rate_l_min / 60 * V / plan.sprayer.planned_speed_m_s).sum() / 2, abs=1e-3)


def test_isoxml_valid_read_back_and_decoded(rx_dir):
    from isoxml.converter.np_grid import to_numpy_array
    from isoxml.models.ddi_entities import DDEntity
    from isoxml.util.isoxml_io import isoxml_from_path

    out, plan, version = rx_dir
    folder = out / "TASKDATA"
    shared_schema(version).validate(str(folder / "TASKDATA.XML"))
    td, bins = isoxml_from_path(folder)
    tsk = td.tasks[0]
    grid = tsk.grids[0]
    zone = {int(z.code): z for z in tsk.treatment_zones}[int(grid.treatment_zone_code)]
    pdvs = zone.process_data_variables
    n_sec = plan.sprayer.n_sections
    assert len(pdvs) == n_sec and {p.process_data_ddi.hex() for p in pdvs} == {"0001"}
    dev = td.devices[0]
    dets = {d.id: d for d in dev.elements}
    assert all(p.device_element_id_ref in dets for p in pdvs)
    # each section's height (DDI 136, mm) read back in section order
    props = {int(p.object_id): p for p in dev.properties}
    z_mm = [next(int(props[int(r.device_object_id)].value) for r in dets[p.device_element_id_ref]
                 .device_object_references if props[int(r.device_object_id)].ddi.hex() == "0088")
            for p in pdvs]
    assert z_mm == [round(nz.height_m * 1000) for nz in plan.sprayer.nozzles] * 2
    ddis = [DDEntity.from_id(1)] * n_sec
    via_isoxml = to_numpy_array(bins["GRD00001"], grid, ddis, scale=False)
    rows, cols = int(grid.maximum_row), int(grid.maximum_column)
    raw = (folder / "GRD00001.BIN").read_bytes()
    assert len(raw) == rows * cols * n_sec * 4 == int(grid.filelength)
    mine = np.frombuffer(raw, "<i4").reshape(rows, cols, n_sec)
    np.testing.assert_array_equal(via_isoxml, mine)
    # independently: cell centres (row 0 south) -> the map's row frame -> the plan's L/ha
    from pymap3d import geodetic2enu

    lat0, lon0 = float(grid.minimum_north_position), float(grid.minimum_east_position)
    dn, de = float(grid.cell_north_size), float(grid.cell_east_size)
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    lat, lon = lat0 + (r + 0.5) * dn, lon0 + (c + 0.5) * de
    o = {"lat": 40.18, "lon": 116.97, "h": 25.0}
    e, n, _ = geodetic2enu(lat, lon, o["h"], o["lat"], o["lon"], o["h"])
    th = math.radians(12.75)
    x, y = e * math.cos(th) - n * math.sin(th), e * math.sin(th) + n * math.cos(th)
    sp = plan.sprayer
    band = np.array([nz.band_high_m - nz.band_low_m for nz in sp.nozzles])
    checked = 0
    for alley, xa in enumerate((2.25, 6.75)):
        for half, sel_x in ((0, (x > xa - 2.0) & (x < xa - 0.3)),
                            (1, (x > xa + 0.3) & (x < xa + 2.0))):
            w = np.floor((y - plan.cells.y0_m) / plan.cells.step_m)
            # away from window edges, so rounding cannot pick the neighbour
            frac = (y - plan.cells.y0_m) / plan.cells.step_m - w
            sel = sel_x & (w >= 0) & (w < plan.n_stations) & (frac > 0.05) & (frac < 0.95)
            want = plan.half_rate_l_min[alley, half, w[sel].astype(int)] / (
                60 * sp.planned_speed_m_s * band) * 1e4
            got = mine[sel] / 1e4
            np.testing.assert_allclose(got[:, :6], want, atol=1e-4)
            np.testing.assert_allclose(got[:, 6:], want, atol=1e-4)
            checked += sel.sum()
    assert checked > 100
    assert mine.max() > 0
    with zipfile.ZipFile(out / "isoxml.zip") as zf:
        assert sorted(zf.namelist()) == ["TASKDATA/GRD00001.BIN", "TASKDATA/TASKDATA.XML"]


def test_shapefile_and_gpkg_read_back(rx_dir, tmp_path):
    import pyogrio

    out, plan, _ = rx_dir
    with zipfile.ZipFile(out / "shapefile.zip") as zf:
        names = zf.namelist()
        assert {"Rx/rx.shp", "Rx/rx.shx", "Rx/rx.dbf", "Rx/rx.prj"} <= set(names)
        zf.extractall(tmp_path)
    n_cells = plan.half_rate_l_min.shape[0] * 2 * plan.n_stations
    for path in (tmp_path / "Rx" / "rx.shp", out / "prescription.gpkg"):
        info = pyogrio.read_info(path)
        assert info["features"] == n_cells
        assert info["geometry_type"] == "Polygon"
        assert "4326" in info["crs"]
        meta, _, geom, fields = pyogrio.raw.read(path)
        cols = dict(zip(meta["fields"], fields, strict=True))
        a, h, w = cols["ALLEY"], cols["HALF"], cols["WINDOW"]
        sp = plan.sprayer
        band = np.array([nz.band_high_m - nz.band_low_m for nz in sp.nozzles])
        want = plan.half_rate_l_min[a, h, w] / (60 * sp.planned_speed_m_s * band) * 1e4
        got = np.stack([cols[f"S{s + 1:02d}"] for s in range(sp.n_sections)], 1)
        np.testing.assert_allclose(got[:, :6], want, atol=0.006)
        assert (cols["RATE"] >= 0).all() and cols["RATE"].max() > 0


# ---------------------------------------------------------------------- controller lookup
def _positions(rx: Prescription, alley: int, direction: int, y_canopy, speed):
    """Antenna lat/lon whose command is for canopy at ``y_canopy`` (row frame)."""
    from orchardmap.geo.frames import row2geodetic

    y_ant = np.asarray(y_canopy) - direction * (rx.lever_y + speed * rx.latency)
    x = np.full(np.shape(y_ant), rx.alleys_x[alley])
    o = rx.meta["origin"]
    lat, lon, _ = row2geodetic(x, y_ant, 0.0, o["lat"], o["lon"], o["h"], rx.theta)
    return np.asarray(lat), np.asarray(lon)


def test_rates_at_matches_plan_lead_and_off(rx_dir):
    out, plan, _ = rx_dir
    rx = Prescription.load(out)
    v = plan.sprayer.planned_speed_m_s
    c = plan.cells
    y_mid = c.y0_m + (np.arange(plan.n_stations) + 0.5) * c.step_m
    for d, direction in enumerate(plan.directions):
        hdg = 12.75 if direction > 0 else 192.75
        for alley in range(2):
            lat, lon = _positions(rx, alley, direction, y_mid, v)
            got = rx.rates_at(lat, lon, np.full(lat.shape, hdg), np.full(lat.shape, v))
            want = plan.rate_l_min[alley, d, plan.window_index(d)]
            np.testing.assert_allclose(got, want)
            one = rx.rates_at(float(lat[10]), float(lon[10]), hdg, v)
            np.testing.assert_allclose(one, want[10])
    lat, lon = _positions(rx, 0, 1, y_mid, v)
    k = int(np.argmax(plan.rate_l_min[0, 0, :, 9]))  # a station with canopy at nozzle 4
    # against the row direction, across it, standing, far away: off
    assert not rx.rates_at(lat[k], lon[k], 102.75, v).any()
    assert not rx.rates_at(lat[k], lon[k], 12.75, 0.0).any()
    assert not rx.rates_at(lat[k] + 0.01, lon[k], 12.75, v).any()
    assert not rx.rates_at(np.array([lat[k] + 1.0]), np.array([lon[k]]), 12.75, v).any()
    # half the speed: half the flow (same litres per m³), lead from the actual speed
    la, lo = _positions(rx, 0, 1, y_mid[k:k + 1], v / 2)
    half = rx.rates_at(la, lo, 12.75, v / 2)[0]
    full = plan.rate_l_min[0, 0, k]
    # below the least flow: the minimum, as the low sprayer's file says (below_min = min)
    want = np.where(full > 0, np.maximum(full / 2, rx.fmin), 0.0)
    np.testing.assert_allclose(half, want)
    # faster than planned the boom pressure rises (3 -> 10 bar at most in low-6's file): the
    # flows follow the speed past the nozzles' 3-bar max, up to √(10/3) of it
    assert rx.flow_scale_max == pytest.approx(math.sqrt(10 / 3))
    for f in (1.5, 3.0):
        la, lo = _positions(rx, 0, 1, y_mid[k:k + 1], f * v)
        fast = rx.rates_at(la, lo, 12.75, f * v)[0]
        g = min(f, math.sqrt(10 / 3))
        want = np.where(full > 0, np.minimum(full * f, rx.fmax * g), 0.0)
        np.testing.assert_allclose(fast, want)
        np.testing.assert_allclose(rx.rates_at(float(la[0]), float(lo[0]), 12.75, f * v), want)
    assert (full * 3.0 > rx.fmax * math.sqrt(10 / 3)).any()  # the ceiling was reached


# ---------------------------------------------------------------------- command line
def test_cli_prescribe_and_bad_inputs(tmp_path, vmap):
    from typer.testing import CliRunner

    from orchardmap.cli.app import app

    path = vmap.save(tmp_path / "map.parquet")
    runner = CliRunner()
    res = runner.invoke(app, ["prescribe", str(path), "--sprayer", "tower-airblast", "--dose",
                              "on-off", "-o", str(tmp_path / "rx"), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.output)
    assert doc["canopy_covered_pct"] == 100.0 and doc["saving_pct"] > 0
    res = runner.invoke(app, ["prescribe", str(path), "--sprayer", "low-6", "--dose",
                              "leaf-area", "-o", str(tmp_path / "rx2")])
    assert res.exit_code == 1
    assert "leaf-area dose needs plant area density" in res.output
    assert "Traceback" not in res.output
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLES["low-6"].read_text().replace("latency_s = 0.15", "latency_s = -1"))
    res = runner.invoke(app, ["prescribe", str(path), "--sprayer", str(bad), "-o",
                              str(tmp_path / "rx3")])
    assert res.exit_code == 1 and "latency_s" in res.output and "-1" in res.output


# ---------------------------------------------------------------------- sprayed on the truth
def _ellipsoid_orchard():
    """A truth (simulator layout) of ellipsoid crowns and the perfect map of it: every voxel
    whose centre lies in a crown. The map's origin is the antenna 2 m above the truth's."""
    trees, ii, jj, kk = [], [], [], []
    axes = np.array([0.6, 0.7, 1.4])
    for r, x0 in enumerate(ROWS_X):
        for t, y0 in enumerate(TREES_Y):
            here = (r, t) != MISSING
            centre = np.array([x0, y0, 0.8 + 0.3 * 2 * axes[2]])
            base = 0.8
            trees.append({"tree_id": len(trees) + 1, "row": r + 1, "x_row": x0, "y_row": y0,
                          "present": here, "crown": {"centre_row": centre.tolist(),
                                                     "semi_axes_m": axes.tolist(),
                                                     "base_z_row": base}})
            if not here:
                continue
            lo = np.floor((centre - axes) / V).astype(int)
            hi = np.ceil((centre + axes) / V).astype(int)
            g = np.meshgrid(*(np.arange(lo[d], hi[d]) for d in range(3)), indexing="ij")
            c = [(g[d] + 0.5) * V for d in range(3)]
            inside = (sum(((c[d] - centre[d]) / axes[d]) ** 2 for d in range(3)) <= 1) & (
                c[2] >= base)
            ii.append(g[0][inside]), jj.append(g[1][inside]), kk.append(g[2][inside] - 20)
    i, j, k = (np.concatenate(a) for a in (ii, jj, kk))
    n = i.size
    vmap = VoxelMap(V, i, j, k, np.full(n, 10), np.zeros(n), np.ones(n), np.ones(n), k * V,
                    (k + 1) * V,
                    origin={"lat": 40.18, "lon": 116.97, "h": 25.0}, row_angle_deg=12.75,
                    build_summary={"attitude": {"terrain_gradient": [0.0, 0.0]}})
    truth = {"origin": {"lat": 40.18, "lon": 116.97, "h": 23.0}, "row_angle_deg": 12.75,
             "trees": trees, "branches": [],
             "ground": {"sx": 0.0, "sy": 0.0, "offset": 0.0, "waves": []}}
    return vmap, truth


def test_spray_check_on_a_perfect_map(tmp_path, tower):
    from orchardmap.export.rx import write_prescription
    from orchardmap.spray_check import check_drive

    vmap, truth = _ellipsoid_orchard()
    (tmp_path / "truth.json").write_text(json.dumps(truth))
    # no band margin: on a perfect map a nozzle opens only for canopy inside its band
    plan = make_plan(vmap, tower.model_copy(update={"band_margin_m": 0.0}), "on-off")
    write_prescription(plan, vmap, tmp_path / "rx")
    r = check_drive(tmp_path / "rx", tmp_path)
    assert r["alleys"] == 2 and r["gaps"] == 1 and r["gap_halves"] == 2
    # the map is the truth on a 0.1 m grid: every band's canopy gets sprayed
    assert r["coverage_pct_worst_band"] >= 99.0
    # the missing tree's gap: between the neighbours' crown edges (1.5 m apart, 0.7 m
    # semi-axes), no command for a window inside it; the spray that runs past the edges
    # stays within a window and one 20 Hz hold (1.5 m/s · 0.05 s)
    g = r["gap_detail"][0]
    assert g["y_lo_m"] == pytest.approx(TREES_Y[3] + 0.7, abs=0.01)
    assert g["y_hi_m"] == pytest.approx(TREES_Y[5] - 0.7, abs=0.01)
    assert r["gaps_with_command"] == 0 and r["gap_commands"] == 0
    assert 0 < r["gap_spray_reach_max_m"] <= 0.25 + 1.5 * 0.05 + 1e-9
    assert 0 < r["saving_pct"] < 100
    # what goes into cells without canopy on a perfect map: the 20 Hz hold (up to 7.5 cm past
    # each end of a crown) and the voxels' parts outside the ellipsoid in the next band
    assert 0 < r["into_empty_pct"] < 5.0


def test_truth_gaps_between_the_crowns_edges():
    """A missing tree's gap runs from one neighbour's crown edge to the other's, whatever the
    crowns' sizes; two missing neighbours make one stretch; a branch into the gap shortens it
    (in the half it reaches)."""
    from orchardmap.spray_check import truth_gaps

    def slot(n, y, present=True, half_y=0.6, x=0.0):
        t = {"row": 1, "x_row": x, "y_row": y, "present": present}
        if present:
            t["crown"] = {"centre_row": [x, y, 1.5], "semi_axes_m": [0.5, half_y, 1.5],
                          "base_z_row": 0.7}
        return t

    trees = [slot(0, 0.0), slot(1, 1.5, False), slot(2, 3.0, half_y=0.4), slot(3, 4.5),
             slot(4, 6.0, False), slot(5, 7.5, False), slot(6, 9.0, half_y=0.7)]
    trees += [dict(t, row=2, x_row=4.5) for t in (slot(0, 0.0, x=4.5), slot(1, 9.0, x=4.5))]
    for t in trees[-2:]:
        t["crown"] = dict(t["crown"], centre_row=[4.5, t["y_row"], 1.5])
    # a branch of tree 3 reaching into the two-slot gap on the row's +x side only
    branch = {"centre_row": [0.3, 5.2, 3.0], "semi_axes_m": [0.25, 0.3, 0.2]}
    truth = {"trees": trees, "branches": [branch]}
    from orchardmap.spray_check import truth_bodies

    b = truth_bodies(truth)
    bm = {**b, "centre_sim": b["centre"]}
    gaps = truth_gaps(truth, bm, np.array([0.0, 4.5]), np.array([t["y_row"] for t in trees]))
    got = {(g["slot"], g["half"]): (g["y_lo_m"], g["y_hi_m"]) for g in gaps}
    # row 1 only has a faced +x half (half 0) towards the one alley
    assert set(got) == {(1, 0), (4, 0), (5, 0)}
    np.testing.assert_allclose(got[(1, 0)], (0.6, 2.6))  # 0 + 0.6 .. 3.0 - 0.4
    # slots 4 and 5 share the stretch from the branch's edge (5.2 + 0.3) to 9.0 - 0.7
    np.testing.assert_allclose(got[(4, 0)], (5.5, 8.3))
    np.testing.assert_allclose(got[(5, 0)], (5.5, 8.3))


def test_truth_cells_exact_against_fine_sampling():
    """The cells an envelope reaches (ellipsoid against box) equal those that 1 cm samples of
    it reach, except cells only a sliver thinner than the samples enters."""
    from orchardmap.spray_check import truth_cells

    truth = {"ground": {"sx": 0.01, "sy": -0.02, "offset": 0.0, "waves": [[0.03, 0.9, 0.4, 1.0]]}}
    centre = np.array([[0.05, 1.13, 1.6], [4.43, 2.71, 1.9], [0.1, 3.0, 3.3]])
    axes = np.array([[0.55, 0.64, 1.9], [0.7, 0.8, 2.1], [0.25, 0.4, 0.2]])
    base = np.array([0.75, 0.62, -np.inf])
    bodies = {"centre": centre, "centre_sim": centre, "axes": axes, "base_z": base}
    rows = np.array([0.0, 4.5, 9.0])
    lo = np.array([0.3, 0.8, 1.3, 1.8, 2.3, 2.8, 3.3])
    hi = np.r_[lo[1:], 3.8]
    w_m, w0, n_w = 0.25, -8, 40
    occ = truth_cells(truth, bodies, rows, lo, hi, w_m, w0, n_w)
    g = 0.01
    fine = np.zeros_like(occ)
    for c, a, b in zip(centre, axes, base, strict=True):
        ax = [np.arange(c[d] - a[d] + g / 2, c[d] + a[d], g) for d in range(3)]
        x, y, z = (v.ravel() for v in np.meshgrid(*ax, indexing="ij"))
        ins = (((x - c[0]) / a[0]) ** 2 + ((y - c[1]) / a[1]) ** 2 + ((z - c[2]) / a[2]) ** 2
               <= 1) & (z >= b)
        x, y, z = x[ins], y[ins], z[ins]
        g0 = truth["ground"]
        zag = z - (g0["sx"] * x + g0["sy"] * y + 0.03 * np.sin(0.9 * x + 0.4 * y + 1.0))
        r = np.clip(np.searchsorted((rows[1:] + rows[:-1]) / 2, x), 0, 2)
        east = x >= rows[r]
        al, h = np.where(east, r, r - 1), np.where(east, 0, 1)
        w = np.floor(y / w_m).astype(int) - w0
        for n in range(lo.size):
            m = (zag >= lo[n]) & (zag < hi[n]) & (al >= 0) & (al < 2)
            fine[al[m], h[m], w[m], n] = True
    assert fine.sum() > 100
    assert not (fine & ~occ).any()  # nothing the samples reach is missed
    assert (occ & ~fine).sum() <= 0.03 * fine.sum()  # only slivers under 1 cm are added


def test_unobserved_canopy_sprayed_at_uniform_rate(low6):
    """A map with ray states (observed empty vs unobserved): where rays never reached, the
    nozzles spray at their full rate; where they saw empty space, off."""
    full = synthetic_map()
    # drop the voxels of row 0's trees 5 and 6 (y 7.5 and 9 m)
    y = (full.j + 0.5) * V
    x = (full.i + 0.5) * V
    gone = (np.abs(x) < 1.0) & ((np.abs(y - TREES_Y[5]) < 0.6) | (np.abs(y - TREES_Y[6]) < 0.6))
    keep = ~gone
    cols = {c: getattr(full, c)[keep] for c in ("i", "j", "k", "count", "mean_intensity",
                                                "frames", "passes", "z_min_m", "z_max_m")}
    # observed empty around tree 5, nothing known around tree 6; plant where voxels are
    gi, gj, gk = np.meshgrid(np.arange(-10, 11), np.arange(round(TREES_Y[5] / V) - 6,
                                                          round(TREES_Y[5] / V) + 6),
                             np.arange(-20, 20), indexing="ij")
    empty = {"i": gi.ravel(), "j": gj.ravel(), "k": gk.ravel()}

    class RayMap(VoxelMap):
        has_rays = True

        def ray_voxels(self):
            return {"i": np.r_[self.i, empty["i"]], "j": np.r_[self.j, empty["j"]],
                    "k": np.r_[self.k, empty["k"]],
                    "state": np.r_[np.full(len(self), 2), np.full(empty["i"].size, 1)]}

        def pad_at(self, x, y, z):
            return np.full(np.shape(x), 3.0)

    m = RayMap(V, **cols, origin=full.origin, row_angle_deg=full.row_angle_deg,
               build_summary=full.build_summary)
    plan = make_plan(m, low6, "leaf-area")
    assert "ray states" in plan.info["observed"] and "ray sums" in plan.info["density"]
    c = plan.cells
    w5 = int((TREES_Y[5] - c.y0_m) // c.step_m)
    w6 = int((TREES_Y[6] - c.y0_m) // c.step_m)
    vmax = low6.column("flow_max_l_min")
    # row 0's east half faces alley 0 (half 0)
    assert not plan.half_on[0, 0, w5].any()  # seen empty: off
    np.testing.assert_allclose(plan.half_rate_l_min[0, 0, w6], vmax)  # never seen: full rate
    # a uniform density: leaf-area equals the volume dose where the trees are
    w2 = int((TREES_Y[2] - c.y0_m) // c.step_m)
    vol = make_plan(m, low6, "volume")
    np.testing.assert_allclose(plan.half_rate_l_min[0, 0, w2], vol.half_rate_l_min[0, 0, w2])


def test_depth_of_a_narrowing_crown_top_counts_each_layer_full():
    """Above 2.8 m the crowns narrow by a voxel a layer (a stepped dome); the points fill each
    voxel 2 cm short of its bottom and top. Each layer's outermost voxel has no voxel over it
    though the crown goes on above, further in: the layer is still filled through its top,
    so the band's depth is the mean of its layers' extents (0.55 … 0.15 m: 0.35 m). The old
    rule cut those voxels at their highest point (0.08 of 0.1 m: 0.28 m)."""
    m = synthetic_map()
    zag = m.k * V - GROUND_Z  # voxel bottom above the ground
    x = (m.i + 0.5) * V
    dx = np.abs(x - np.asarray(ROWS_X)[np.argmin(np.abs(x[:, None] - np.asarray(ROWS_X)), 1)])
    layer = np.round((zag - 2.8) / V).astype(int)
    width = np.where(zag >= 3.3 - 1e-9, 0.05, 0.55 - V * layer)  # centre extent kept
    keep = (zag < 2.8 - 1e-9) | (dx <= width + 1e-9)
    sel = np.flatnonzero(keep)
    m2 = VoxelMap(V, m.i[sel], m.j[sel], m.k[sel], m.count[sel], m.mean_intensity[sel],
                  m.frames[sel], m.passes[sel], m.z_min_m[sel] + 0.02, m.z_max_m[sel] - 0.02,
                  origin=m.origin, row_angle_deg=m.row_angle_deg, build_summary=m.build_summary)
    sp = load_sprayer("tower-pwm")
    lo = sp.column("band_low_m")
    n = int(np.flatnonzero(np.isclose(lo, 2.8))[0])
    c = make_plan(m2, sp, "volume").cells
    w = int((TREES_Y[2] - c.y0_m) // c.step_m)
    np.testing.assert_allclose(c.depth_m[0, :, w, n], 0.35, atol=1e-6)
    np.testing.assert_allclose(c.depth_m[0, :, w, n - 1], 0.55, atol=1e-6)  # the full box


def _subset(m: VoxelMap, keep: np.ndarray) -> VoxelMap:
    s = np.flatnonzero(keep)
    return VoxelMap(V, m.i[s], m.j[s], m.k[s], m.count[s], m.mean_intensity[s], m.frames[s],
                    m.passes[s], m.z_min_m[s], m.z_max_m[s], origin=m.origin,
                    row_angle_deg=m.row_angle_deg, build_summary=m.build_summary)


def test_row_lines_from_the_crowns_extent_off_the_voxel_grid_and_seen_from_one_side():
    """Row 1's crowns reach one voxel further east in their lower half (their extent's
    midpoint 0.025 m east of the row, a median of voxel centres lands on the grid); rows 0
    and 2, seen from the block's alleys only, lack the two voxel columns of their far side
    (the midpoint would be 0.1 m towards the alley): their line is their seen edge, the inner
    row's half-width in."""
    from orchardmap.prescribe import fit_block, ground_model

    m = synthetic_map()
    x = (m.i + 0.5) * V
    far0 = (np.abs(x - ROWS_X[0]) < 1.0) & (x < ROWS_X[0] - 0.35)
    far2 = (np.abs(x - ROWS_X[2]) < 1.0) & (x > ROWS_X[2] + 0.35)
    m = _subset(m, ~(far0 | far2))
    # row 1: one more voxel column at +0.65 m in the lower half of the crowns' layers
    one = np.abs((m.i + 0.5) * V - ROWS_X[1] - 0.55) < 1e-6
    k_mid = (m.k.min() + m.k.max()) / 2
    add = np.flatnonzero(one & (m.k < k_mid))
    grown = VoxelMap(V, np.r_[m.i, m.i[add] + 1], np.r_[m.j, m.j[add]], np.r_[m.k, m.k[add]],
                     np.r_[m.count, m.count[add]], np.r_[m.mean_intensity, m.mean_intensity[add]],
                     np.r_[m.frames, m.frames[add]], np.r_[m.passes, m.passes[add]],
                     np.r_[m.z_min_m, m.z_min_m[add]], np.r_[m.z_max_m, m.z_max_m[add]],
                     origin=m.origin, row_angle_deg=m.row_angle_deg,
                     build_summary=m.build_summary)
    g, _, _ = ground_model(grown)
    rows = fit_block(grown, g).rows_x_m
    n_low = np.unique(m.k[m.k < k_mid]).size / np.unique(m.k).size
    np.testing.assert_allclose(rows[1], ROWS_X[1] + 0.05 * n_low, atol=1e-9)
    # the inner row's half-width per layer is 0.55 m, 0.6 m in its lower half; the outer rows'
    # seen edge is 0.55 m out: their lines 0.05 m off the row in the lower half, none above
    # (the old median of voxel centres: 0.1 m towards the alley)
    np.testing.assert_allclose(rows[[0, 2]], np.array([ROWS_X[0], ROWS_X[2]])
                               + np.array([-1, 1]) * 0.05 * n_low, atol=1e-9)


def _grass_map(grass_m: float) -> VoxelMap:
    """The synthetic map with a terrain grid from ground returns on a sward ``grass_m`` over
    the soil (at ``GROUND_Z``) and the antenna path of a vehicle driving the two alleys with
    its antenna 2 m over the soil."""
    from orchardmap.terrain import TerrainAccumulator

    m = synthetic_map()
    gx, gy = np.meshgrid(np.arange(-3.0, 12.0, 0.1), np.arange(-3.0, 14.0, 0.1), indexing="ij")
    acc = TerrainAccumulator()
    acc.add(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, GROUND_Z + grass_m)]))
    m.terrain = acc.finish()
    y = np.arange(-1.0, 12.0, 0.5)
    m.build_summary = dict(m.build_summary, path={
        "every_s": 0.5, "x_m": np.repeat([2.25, 6.75], y.size).tolist(),
        "y_m": np.tile(y, 2).tolist(), "z_m": np.full(2 * y.size, GROUND_Z + 2.0).tolist()})
    return m


def test_ground_lowered_from_the_grass_top_to_the_soil_under_the_wheels(low6):
    """The terrain grid is the grass top (5 cm over the soil); the antenna path less its 2 m
    is the soil: the plan's bands stand on the soil, as the plane-ground map's do (band
    0.75-1.05 m holds canopy from the crown base at 0.8 m). On the grass top the crown base
    would be 0.75 m up and the band full."""
    from orchardmap.prescribe import ground_model

    m = _grass_map(0.05)
    g, desc, rec = ground_model(m)
    assert rec["samples"] == 52 and rec["warning"] is None
    grid = m.ground_z_at(np.array([2.25]), np.array([5.0]))[0]
    np.testing.assert_allclose(rec["offset_m"], grid - GROUND_Z, atol=1e-12)
    assert 0.04 <= rec["offset_m"] <= 0.06
    np.testing.assert_allclose(g(np.array([2.25, 4.5]), np.array([5.0, 3.0])), GROUND_Z,
                               atol=1e-9)
    assert desc.startswith("the map's terrain grid lowered by ")
    sp = low6.model_copy(update={"band_margin_m": 0.0})
    plan = make_plan(m, sp, "volume")
    c = plan.cells
    w = int((TREES_Y[2] - c.y0_m) // c.step_m)
    depth = CROWN["half_x"] - V / 2
    np.testing.assert_allclose(c.depth_m[0, :, w, 2], depth * 0.25 / 0.3, atol=1e-6)
    assert plan.info["ground_offset_m"] == round(rec["offset_m"], 4)
    # an antenna height that puts the wheels 1.05 m under the grid: warned, grid kept
    g3, desc3, rec3 = ground_model(m, antenna_height_m=3.0)
    assert rec3["offset_m"] == 0.0 and "outside 0-30 cm" in rec3["warning"]
    np.testing.assert_allclose(g3(np.array([2.25]), np.array([5.0])), grid, atol=1e-12)
