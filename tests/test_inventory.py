"""Inventory (trees, rows, gaps) and guidance (alleys, ISOXML, AgOpenGPS, gpkg) on synthetic
voxel maps with known trees, and on the simulated small drive."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from _synth_inventory import GROUND_U, block_trees, disc_footprint, points_of, voxel_map

from orchardmap.inventory import find_inventory, match_trees

XSD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "isoxml-xsd"


def _found_vs_true(inv, trees):
    t = inv.trees
    f = ~t["missing"]
    pres = trees["present"]
    match = match_trees(np.column_stack([trees["e"][pres], trees["n"][pres]]),
                        np.column_stack([t["e"][f], t["n"][f]]), 0.5)
    return t, f, pres, match


@pytest.fixture(scope="module")
def two_blocks():
    a = block_trees(12.75, missing=(5, 20), small=(30,))
    b = block_trees(57.0, rows=3, per_row=10, offset_en=(60, 10), seed=3, missing=(14,))
    both = {k: (np.r_[a[k], b[k]] if isinstance(a[k], np.ndarray) else a[k]) for k in a}
    vmap = voxel_map(np.vstack([points_of(a), points_of(b, seed=2)]), 13.0)
    return a, b, both, vmap, find_inventory(vmap)


def test_one_block_trees_rows_gaps():
    trees = block_trees(12.75, missing=(5, 20), small=(30,))
    inv = find_inventory(voxel_map(points_of(trees), 13.0))
    t, f, pres, match = _found_vs_true(inv, trees)
    assert np.all(match >= 0) and f.sum() == pres.sum()  # precision = recall = 1
    d = np.hypot(trees["e"][pres] - t["e"][f][match], trees["n"][pres] - t["n"][f][match])
    assert np.median(d) < 0.04
    dh = t["height_m"][f][match] - trees["height_m"][pres]
    assert math.sqrt(np.mean(dh ** 2)) < 0.05
    # both empty planting positions found, where they are, and none invented
    miss = np.column_stack([t["e"][t["missing"]], t["n"][t["missing"]]])
    true_miss = np.column_stack([trees["e"][~pres], trees["n"][~pres]])
    assert miss.shape == (2, 2)
    assert np.all(match_trees(true_miss, miss, 0.3) >= 0)
    # the small tree, and only it
    small = np.column_stack([t["e"][t["small"]], t["n"][t["small"]]])
    assert small.shape[0] == 1
    assert np.hypot(*(small[0] - [trees["e"][30], trees["n"][30]])) < 0.1
    assert len(inv.rows) == 4 and [r["missing"] for r in inv.rows] == [1, 1, 0, 0]
    assert abs(inv.blocks[0].bearing_deg - 12.75) < 0.15
    assert abs(inv.blocks[0].row_spacing_m - 4.5) < 0.05
    assert abs(inv.blocks[0].plant_spacing_m - 1.5) < 0.02
    # crown across the row 1.2 m, along 1.3 m (the synthetic ellipsoid), within a voxel or two
    assert np.nanmedian(t["crown_width_m"][f]) == pytest.approx(1.2, abs=0.2)
    assert np.nanmedian(t["crown_length_m"][f]) == pytest.approx(1.3, abs=0.2)
    big = f & ~t["small"]
    assert np.all((t["volume_m3"][big] > 1.0) & (t["volume_m3"][big] < 3.0))
    assert t["volume_m3"][t["small"]][0] < 0.6


def test_two_blocks_each_handled(two_blocks):
    a, b, both, vmap, inv = two_blocks
    assert len(inv.blocks) == 2
    assert any("2 blocks" in m for m in inv.messages)
    bearings = sorted(blk.bearing_deg for blk in inv.blocks)
    assert bearings[0] == pytest.approx(12.75, abs=0.15)
    assert bearings[1] == pytest.approx(57.0, abs=0.15)
    t, f, pres, match = _found_vs_true(inv, both)
    assert np.all(match >= 0) and f.sum() == pres.sum()
    assert int(t["missing"].sum()) == 3
    assert [len(blk.rows) for blk in inv.blocks] == [4, 3]


def test_single_row_and_bare_field():
    one = block_trees(12.75, rows=1)
    inv = find_inventory(voxel_map(points_of(one), 13.0))
    assert len(inv.rows) == 1 and inv.n_trees == 12
    assert any("single row" in m for m in inv.messages)
    from orchardmap.guidance import GuidanceParams, plan_guidance

    g = plan_guidance(inv)
    assert g.alleys == [] and g.boundaries == [] and len(g.plan_en) == 0
    assert any("row spacing is unknown" in m for m in g.messages)
    g = plan_guidance(inv, GuidanceParams(row_spacing_m=4.5))
    assert len(g.alleys) == 2
    # both start at the same place along the row: 4.5 m apart across it
    assert math.dist(g.alleys[1].a_en, g.alleys[0].a_en) == pytest.approx(4.5, abs=1e-6)
    # a bare field: only weeds and grass tufts below the crown height
    bare = block_trees(12.75, rows=2, missing=tuple(range(24)))
    inv = find_inventory(voxel_map(points_of(bare), 13.0))
    assert inv.n_trees == 0 and inv.rows == [] and inv.gaps == []
    assert any("bare field" in m for m in inv.messages)
    assert len(inv.trees["tree_id"]) == 0


def test_a_coarse_map_says_trunks_need_fine_voxels():
    pts = points_of(block_trees(12.75, rows=2))
    fine = find_inventory(voxel_map(pts, 13.0, voxel_m=0.1))
    coarse = find_inventory(voxel_map(pts, 13.0, voxel_m=0.25))
    assert not any("need voxels of" in m for m in fine.messages)
    assert any("voxels are 0.25 m" in m and "need voxels of 0.15 m or finer" in m
               and "--voxel 0.1" in m for m in coarse.messages)


def test_match_trees_one_to_one():
    true = np.array([[0.0, 0.0], [1.5, 0.0], [3.0, 0.0]])
    found = np.array([[0.1, 0.0], [0.2, 0.0], [3.05, 0.0], [9.0, 0.0]])
    assert match_trees(true, found, 0.5).tolist() == [0, -1, 2]
    assert match_trees(true, found[:0], 0.5).tolist() == [-1, -1, -1]


def test_trees_gpkg_and_csv(tmp_path, two_blocks):
    import pandas as pd

    from orchardmap.export.gis import read_gpkg_layer, write_gpkg
    from orchardmap.inventory import TREE_COLUMNS, inventory_layers, write_trees_csv

    *_, inv = two_blocks
    p = write_gpkg(tmp_path / "trees.gpkg", inventory_layers(inv))
    import pyogrio

    assert [tuple(x) for x in pyogrio.list_layers(p)] == [
        ("trees", "Point"), ("rows", "LineString"), ("gaps", "Point")]
    geoms, cols = read_gpkg_layer(p, "trees")
    assert len(geoms) == len(inv.trees["tree_id"])
    assert np.allclose([g.x for g in geoms], inv.trees["lon"], atol=1e-12)
    assert np.allclose(cols["height_m"], inv.trees["height_m"], equal_nan=True)
    assert pyogrio.read_info(p, layer="trees")["crs"] == "EPSG:4326"
    geoms, cols = read_gpkg_layer(p, "rows")
    assert len(geoms) == 7 and np.all(cols["trees"] >= 9)
    geoms, cols = read_gpkg_layer(p, "gaps")
    assert len(geoms) == 3
    write_trees_csv(inv, tmp_path / "trees.csv")
    df = pd.read_csv(tmp_path / "trees.csv")
    assert list(df.columns) == [c for c in TREE_COLUMNS if c not in ("e", "n")]
    assert np.allclose(df["lat"], inv.trees["lat"], atol=1e-9)


# --------------------------------------------------------------------------- guidance


def _true_alley_centres(trees, bearing_deg, rows):
    """Alley centre offsets (across-row u of the block frame) from the nominal row positions."""
    t = math.radians(bearing_deg)
    u = trees["e"] * math.cos(t) - trees["n"] * math.sin(t)
    ru = np.array([np.mean(u[trees["row"] == r]) for r in range(1, rows + 1)])
    return np.r_[ru[0] - 2.25, (ru[1:] + ru[:-1]) / 2, ru[-1] + 2.25]


def test_alley_lines_and_plan(two_blocks):
    from orchardmap.guidance import plan_guidance

    a, b, both, vmap, inv = two_blocks
    g = plan_guidance(inv)
    assert len(g.alleys) == 5 + 4 and len(g.boundaries) == 2 and len(g.headlands) == 4
    for blk_trees, blk_id, rows in ((a, 0, 4), (b, 1, 3)):
        true_u = _true_alley_centres(blk_trees, blk_trees["bearing_deg"], rows)
        th = math.radians(blk_trees["bearing_deg"])
        al = [x for x in g.alleys if x.block == blk_id]
        got = [np.mean([p[0] * math.cos(th) - p[1] * math.sin(th) for p in (x.a_en, x.b_en)])
               for x in al]
        assert np.sqrt(np.mean((np.array(got) - true_u) ** 2)) < 0.05
    # the serpentine drives every alley once, alternating, and the row on both sides
    order = [p["alley"] for p in g.plan_order]
    assert sorted(order) == [x.alley_id for x in g.alleys]
    sides, dirs = {}, {}
    for p in g.plan_order:
        al = g.alleys[p["alley"] - 1]
        for r, side in ((al.left_row, "+u"), (al.right_row, "-u")):
            if r is not None:
                sides.setdefault(r, set()).add(side)
                dirs.setdefault(r, set()).add(p["direction"])
    assert sorted(sides) == [r["row"] for r in inv.rows]
    # every row driven past on both its sides and in both directions
    assert all(v == {"+u", "-u"} for v in sides.values())
    assert all(v == {"forward", "reverse"} for v in dirs.values())
    assert g.summary()["plan_length_m"] > 9 * 16


def read_agopengps_field(folder: Path) -> dict:
    """An AgOpenGPS field folder read from the format alone (docs: prescription-formats §3)."""
    field = (folder / "Field.txt").read_text().splitlines()
    assert field[1] == "$FieldDir" and field[3] == "$Offsets" and field[5] == "Convergence"
    assert field[7] == "StartFix"
    lat0, lon0 = (float(v) for v in field[8].split(","))
    lines = (folder / "Boundary.txt").read_text().splitlines()
    assert lines[0] == "$Boundary"
    rings, k = [], 1
    while k < len(lines):
        assert lines[k] in ("True", "False")
        n = int(lines[k + 1])
        rings.append(np.array([[float(v) for v in s.split(",")]
                               for s in lines[k + 2:k + 2 + n]]))
        k += 2 + n
    lines = (folder / "TrackLines.txt").read_text().splitlines()
    assert lines[0] == "$TrackLines"
    tracks, k = [], 1
    while k < len(lines):
        name, heading = lines[k], float(lines[k + 1])
        a = [float(v) for v in lines[k + 2].split(",")]
        b = [float(v) for v in lines[k + 3].split(",")]
        assert lines[k + 4] == "0" and lines[k + 5] == "2" and lines[k + 6] == "True"
        n = int(lines[k + 7])
        tracks.append({"name": name, "heading": heading, "a": a, "b": b})
        k += 8 + n
    return {"start": (lat0, lon0), "rings": rings, "tracks": tracks}


def test_guidance_files(tmp_path, two_blocks):
    import shapely
    import xmlschema
    from isoxml.util.isoxml_io import isoxml_from_text

    from orchardmap.export.gis import read_gpkg_layer
    from orchardmap.guidance import plan_guidance, write_guidance

    *_, vmap, inv = two_blocks
    g = plan_guidance(inv)
    paths = write_guidance(g, tmp_path / "lines", field_name="pears")
    # ISOXML: valid against the official schema and read by the isoxml package
    xml = Path(paths["isoxml"])
    assert xml.name == "TASKDATA.XML"
    xmlschema.XMLSchema(str(XSD / "ISO11783_TaskFile_V4-3.xsd")).validate(str(xml))
    td = isoxml_from_text(xml.read_text())
    assert len(td.partfields) == 2
    gpns = [gp for pf in td.partfields for gg in pf.guidance_groups
            for gp in gg.guidance_patterns]
    assert len(gpns) == len(g.alleys)
    for gp, al in zip(gpns, g.alleys, strict=True):
        assert gp.type.value == "1" and gp.gnss_method.value == "4"
        ls = gp.line_strings[0]
        assert ls.type.value == "5" and ls.width == round(al.width_m * 1000)
        assert [p.type.value for p in ls.points] == ["6", "7"]
        lat, lon = g.to_geodetic(np.array([al.a_en, al.b_en]))
        assert float(ls.points[0].north) == pytest.approx(lat[0], abs=1e-9)
        assert float(ls.points[1].east) == pytest.approx(lon[1], abs=1e-9)
        assert float(gp.heading) == pytest.approx(al.bearing_deg, abs=0.01)
    # AgOpenGPS, read back from the format; E/N against an independent local plane
    f = read_agopengps_field(tmp_path / "lines" / "agopengps" / "pears")
    assert f["start"] == pytest.approx((vmap.origin["lat"], vmap.origin["lon"]), abs=1e-9)
    assert len(f["rings"]) == 2 and len(f["tracks"]) == len(g.alleys)
    phi = math.radians(f["start"][0])
    m_lat = 111132.92 - 559.82 * math.cos(2 * phi) + 1.175 * math.cos(4 * phi) \
        - 0.0023 * math.cos(6 * phi)
    m_lon = 111412.84 * math.cos(phi) - 93.5 * math.cos(3 * phi) + 0.118 * math.cos(5 * phi)
    for tr, al in zip(f["tracks"], g.alleys, strict=True):
        lat, lon = g.to_geodetic(np.array([al.a_en, al.b_en]))
        assert tr["a"][0] == pytest.approx((lon[0] - f["start"][1]) * m_lon, abs=1e-3)
        assert tr["b"][1] == pytest.approx((lat[1] - f["start"][0]) * m_lat, abs=1e-3)
        # the local plane is ENU to a few mm over these distances
        assert tr["a"] == pytest.approx(list(al.a_en), abs=0.01)
        h = math.atan2(tr["b"][0] - tr["a"][0], tr["b"][1] - tr["a"][1]) % (2 * math.pi)
        assert tr["heading"] == pytest.approx(h, abs=1e-4)
        assert math.degrees(tr["heading"]) == pytest.approx(al.bearing_deg, abs=0.01)
    ring = f["rings"][0]
    assert ring.shape == (4, 3)
    assert abs(shapely.Polygon(ring[:, :2]).area - g.boundaries[0]["area_m2"]) < 0.5
    # gpkg and GeoJSON carry the same alleys
    geoms, cols = read_gpkg_layer(paths["gpkg"], "alleys")
    assert len(geoms) == len(g.alleys) and sorted(cols["order"]) == list(
        range(1, len(g.alleys) + 1))
    gj = json.loads(Path(paths["geojson_alleys"]).read_text())
    assert len(gj["features"]) == len(g.alleys)
    assert gj["features"][0]["geometry"]["coordinates"][0] == pytest.approx(
        list(geoms[0].coords[0]), abs=1e-12)
    plan = json.loads(Path(paths["drive_plan"]).read_text())
    assert [p["alley"] for p in plan["alleys_in_order"]] == [p["alley"] for p in g.plan_order]


def test_guidance_without_rows(tmp_path):
    from orchardmap.guidance import plan_guidance, write_guidance

    bare = block_trees(12.75, rows=2, missing=tuple(range(24)))
    inv = find_inventory(voxel_map(points_of(bare), 13.0))
    g = plan_guidance(inv)
    assert g.alleys == [] and any("no rows" in m for m in g.messages)
    paths = write_guidance(g, tmp_path / "lines")
    import xmlschema

    xmlschema.XMLSchema(str(XSD / "ISO11783_TaskFile_V4-3.xsd")).validate(paths["isoxml"])


def test_cli_trees_and_guidance(tmp_path, sim_small):
    from typer.testing import CliRunner

    from orchardmap.cli.app import app

    runner = CliRunner()
    m = tmp_path / "map.parquet"
    r = runner.invoke(app, ["build", str(sim_small / "scan.pcap"), "-o", str(m), "--voxel",
                            "0.1"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["trees", str(m), "-o", str(tmp_path / "t.gpkg"), "--csv",
                            str(tmp_path / "t.csv"), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    assert s["rows"] == 3 and 9 <= s["trees"] <= 12
    truth = json.loads((sim_small / "truth.json").read_text())
    assert s["missing"] == sum(not t["present"] for t in truth["trees"])
    r = runner.invoke(app, ["guidance", str(m), "-o", str(tmp_path / "lines"), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["alleys"] == 4
    # evaluate: the trees found beside the height metrics, and the inventory in the report
    r = runner.invoke(app, ["evaluate", str(m), "--trees", str(sim_small / "trees.csv"),
                            "--json", "-o", str(tmp_path / "report")])
    assert r.exit_code == 0, r.output
    det = json.loads(r.output)["detection"]
    assert det["measured"] == len((sim_small / "trees.csv").read_text().splitlines()) - 1
    assert det["matched"] == s["trees"] - det["false_found"]
    assert det["recall"] >= 0.8 and det["precision"] >= 0.9
    assert det["base_offset_median_m"] < 0.08
    html = (tmp_path / "report" / "report.html").read_text()
    assert "Trees found in the map" in html and "Inventory —" in html
    assert (tmp_path / "report" / "figures" / "fig_inventory.png").stat().st_size > 10_000
    r = runner.invoke(app, ["trees", str(tmp_path / "nope.parquet")])
    assert r.exit_code == 1 and "no such file" in r.output


def _grid(slope, rows=6, per_row=25, spacing_m=1.5, row_spacing_m=4.5, sigma_m=0.0, seed=0,
          stagger=False, drop=()):
    """Trunks (u, v) per row of a rectangular planting grid turned by ``slope`` (u = a + s·v)."""
    rng = np.random.default_rng(seed)
    out = []
    for r in range(rows):
        k = np.arange(per_row, dtype=np.float64)
        k = np.delete(k, [d for d in drop if d < per_row]) if r == 1 else k
        big_u = r * row_spacing_m + rng.normal(0, sigma_m, k.size)
        big_v = (k + (0.5 if stagger and r % 2 else 0.0)) * spacing_m + rng.normal(0, sigma_m,
                                                                                  k.size)
        # small rotation by atan(slope): u = U + s·V, v = V − s·U (to first order, exactly
        # rotated here)
        t = math.atan(slope)
        out.append((big_u * math.cos(t) + big_v * math.sin(t),
                    big_v * math.cos(t) - big_u * math.sin(t)))
    return out


def test_common_direction_exact_outliers_and_independent_fit():
    from scipy.optimize import minimize_scalar

    from orchardmap.inventory import common_direction

    a0 = math.radians(0.3)
    # noise-free rows (one missing two trees, staggered or not): the direction exactly
    for kw in ({"drop": (4, 11)}, {"stagger": True}):
        ang, masks = common_direction(_grid(math.tan(a0), **kw))
        assert ang == pytest.approx(a0, abs=1e-12) and all(m.all() for m in masks)
    # a trunk half a metre off its row changes nothing (it is left out); one 0.6 m along it
    # is still on the line
    rows = _grid(math.tan(a0))
    rows[2][0][7] += 0.5
    rows[4][0][3] += 0.6 * math.sin(a0)
    rows[4][1][3] += 0.6 * math.cos(a0)
    ang, masks = common_direction(rows)
    assert ang == pytest.approx(a0, abs=1e-12)
    assert not masks[2][7] and int(sum(np.count_nonzero(~m) for m in masks)) == 1
    # with planting noise and rows of unequal length: the angle minimising the sum of squared
    # perpendicular distances, every row through its own centroid (a 1-D search, not the
    # closed form)
    rows = _grid(math.tan(a0), rows=4, per_row=12, sigma_m=0.04, seed=3)
    rows[1] = (rows[1][0][:5], rows[1][1][:5])

    def cost(t):
        return sum(float(np.sum(((u - u.mean()) * math.cos(t) - (v - v.mean()) * math.sin(t))
                                ** 2)) for u, v in rows)

    ref = minimize_scalar(cost, bounds=(-0.05, 0.05), method="bounded",
                          options={"xatol": 1e-12}).x
    ang, _ = common_direction(rows, iterations=1)
    assert ang == pytest.approx(ref, abs=1e-8)
    assert abs(ang - a0) > 1e-4  # the planted rows are not the design direction


def test_trunk_off_its_lattice_is_out_of_the_direction():
    from orchardmap.inventory import _on_lattice

    v = np.arange(12) * 1.5 + np.random.default_rng(1).normal(0, 0.03, 12)
    u = 0.01 * v
    v[5] += 0.35  # a misplaced find: 0.35 m along the row off its planting position
    ku, kv = _on_lattice(u, v, 1.5)
    assert kv.size == 11 and not np.any(np.isclose(kv, v[5]))
    assert _on_lattice(u[:3], v[:3], 1.5)[1].size == 3  # too few for a lattice: all kept


def _ring_voxels(axis_uv, radius_m=0.1, v_m=0.1):
    """Voxel centres (u, w, h, count) of a thick trunk's ring of columns about ``axis_uv``
    (the scanner's solid surface, a hollow inside) from 0.1 to 0.3 m, thin weeds beside it
    and a scaffold limb leaning out above (0.5 m)."""
    g = (np.arange(-6, 7) + 0.5) * v_m
    uu, ww = np.meshgrid(g, g, indexing="ij")
    uu, ww = uu.ravel(), ww.ravel()
    d = np.hypot(uu - axis_uv[0], ww - axis_uv[1])
    ring = (d >= radius_m - 0.6 * v_m) & (d <= radius_m + 0.6 * v_m)
    weed = (ww > axis_uv[1] + 0.2) & (ww < axis_uv[1] + 0.45) & (np.abs(uu - axis_uv[0]) < 0.2)
    out = []
    for h in (0.15, 0.25):
        out += [(uu[ring], ww[ring], np.full(ring.sum(), h), np.full(ring.sum(), 80.0)),
                (uu[weed], ww[weed], np.full(weed.sum(), h), np.full(weed.sum(), 12.0))]
    limb = (ww > axis_uv[1] + 0.1) & (ww < axis_uv[1] + 0.5)
    out.append((uu[limb], ww[limb], np.full(limb.sum(), 0.55), np.full(limb.sum(), 90.0)))
    return tuple(np.concatenate([o[k] for o in out]) for k in range(4))


def test_thick_trunk_at_its_ring_centre_not_at_its_edge():
    from orchardmap.inventory import InventoryParams, _ring_centres

    axis = (0.03, 0.04)
    u, w, h, c = _ring_voxels(axis)
    start_u, start_v = np.array([0.0]), np.array([0.16])  # a peak on the trunk's far edge
    tu, tv, moved, ncols = _ring_centres(start_u, start_v, u, w, h, c, InventoryParams())
    assert moved[0] and ncols[0] >= 5
    assert math.hypot(tu[0] - axis[0], tv[0] - axis[1]) < 0.03
    assert math.hypot(start_u[0] - axis[0], start_v[0] - axis[1]) > 0.1


def test_find_with_nothing_down_by_the_ground_is_no_tree():
    from orchardmap.inventory import InventoryParams, _grounded

    u, w, h, _ = _ring_voxels((0.0, 0.0))
    # a second find 1.5 m along the row over an empty planting position: only a limb above
    u = np.r_[u, 0.0, 0.1]
    w = np.r_[w, 1.5, 1.5]
    h = np.r_[h, 0.6, 0.9]
    said: list[str] = []
    rows = _grounded([(0.0, np.array([0.0, 0.0]), np.array([0.0, 1.5]), 0.3)], u, w, h,
                     InventoryParams(), said, 0)
    assert rows[0][2].tolist() == [0.0]
    assert any("no trees" in m for m in said)


def test_lattice_phase_from_most_trunks_not_a_post_at_the_row_start():
    from orchardmap.inventory import _lattice_dev

    rng = np.random.default_rng(3)
    trees = 0.6 + 1.2 * np.arange(15) + rng.normal(0, 0.03, 15)
    # vineyard posts half a spacing off the vines: at the row's start and every 5 vines
    posts = np.array([0.0, 6.0, 12.0, 18.0])
    v = np.r_[posts, trees]
    keep = np.ones(v.size, bool)
    keep[[4, 9]] = False  # two vines lost to their posts in the first choice
    dev = _lattice_dev(v, keep, 1.2)
    assert np.all(dev[4:] < 0.1)  # every vine on the lattice, even those not kept
    assert np.all(dev[:4] > 0.4)  # the posts half a spacing off it


def test_vineyard_posts_half_a_spacing_off_the_vines_do_not_shift_the_lattice():
    """Posts (solid, as tall as the vines) half a spacing before each row's first vine and
    every few vines: the vines are the trees, the posts none, the one gap is found."""
    trees = block_trees(0.0, rows=2, per_row=14, spacing_m=1.2, row_spacing_m=2.5,
                        missing=(6,))
    rng = np.random.default_rng(5)
    posts = []
    for r in (1, 2):
        first = np.flatnonzero(trees["row"] == r)[0]
        for k in (-0.5, 4.5, 9.5, 13.5):
            a = rng.uniform(0, 2 * np.pi, 1500)
            posts.append(np.column_stack([trees["e"][first] + 0.05 * np.cos(a),
                                          trees["n"][first] + k * 1.2 + 0.05 * np.sin(a),
                                          rng.uniform(0.2, 1.8, 1500) + GROUND_U]))
    inv = find_inventory(voxel_map(np.vstack([points_of(trees)] + posts), 0.0))
    t, f, pres, match = _found_vs_true(inv, trees)
    assert np.count_nonzero(f) == np.count_nonzero(pres) == np.count_nonzero(match >= 0)
    gaps = np.column_stack([t["e"][~f], t["n"][~f]])
    assert gaps.shape[0] == 1
    assert math.hypot(*(gaps[0] - [trees["e"][6], trees["n"][6]])) < 0.2


def _disc_columns(axis_uv, radius_m=0.1, v_m=0.1):
    """Voxel columns (centres on a 0.1 m grid, 0.05-0.35 m above the ground) around a solid
    trunk of ``radius_m`` at ``axis_uv``: each voxel's solidity is the share of its footprint
    the trunk fills; its point count that share times the rays it got, five times as many on
    the +u side (the nearer alley) as on the -u side."""
    cu, cw, fill = disc_footprint(axis_uv, radius_m, v_m)
    rays = np.where(cu > axis_uv[0], 500.0, 100.0)
    hs = np.array([0.1, 0.2, 0.3])
    u, w = np.repeat(cu, hs.size), np.repeat(cw, hs.size)
    h = np.tile(hs, cu.size)
    return u, w, h, np.repeat(np.round(fill * rays), hs.size), np.repeat(fill, hs.size)


def test_ring_weighted_by_solidity_not_by_how_often_seen():
    from types import SimpleNamespace

    from orchardmap.inventory import InventoryParams, _ring_centres, _solidity

    p = InventoryParams()
    for axis in [(0.03, -0.02), (-0.04, 0.045), (0.0, 0.0)]:
        u, w, h, counts, fill = _disc_columns(axis)
        start_u, start_v = np.array([0.08]), np.array([0.0])
        cu, cv, _, _ = _ring_centres(start_u, start_v, u, w, h, counts, p,
                                     min_fraction=p.ring_solid_min_fraction)
        su, sv, moved, _ = _ring_centres(start_u, start_v, u, w, h, fill, p,
                                         min_fraction=p.ring_solid_min_fraction)
        # counted points lean to the side seen more often; the trunk's filled share does not
        assert math.hypot(cu[0] - axis[0], cv[0] - axis[1]) > 0.015
        assert moved[0] and math.hypot(su[0] - axis[0], sv[0] - axis[1]) < 0.01
    vm = SimpleNamespace(hits=np.array([0, 3, 8, 5]), pulses=np.array([0, 4, 8, 20]))
    assert _solidity(vm).tolist() == [0.0, 0.75, 1.0, 0.25]
    assert _solidity(SimpleNamespace(hits=None, pulses=None)) is None


def test_common_direction_rejects_row_end_trunks_that_tilt_a_short_row():
    from orchardmap.inventory import common_direction

    ang = math.radians(0.3)
    rows = []
    scatter = np.array([[0.008, -0.01, 0.004, 0.01, -0.006, 0.0],
                        [-0.004, 0.006, -0.01, 0.0, 0.01, -0.008]])  # metres, across
    for k in range(2):  # two rows of six trunks 3.5 m apart (a citrus drive's)
        v = np.arange(6) * 3.5 + 0.02 * np.cos(np.arange(6) + k)
        u = 6.0 * k + v * math.tan(ang) + scatter[k]
        rows.append((u, v))
    # two misplaced finds (a ring on a weed) 20 cm off to either side at one row's ends
    # (beyond the 16 cm cut): they turn its least squares line so far that neither stands out
    # of the residuals that turn has widened
    rows[0][0][0] += 0.20
    rows[0][0][-1] -= 0.20
    clean = [(rows[0][0][1:-1], rows[0][1][1:-1]), rows[1]]
    want, _ = common_direction(clean, iterations=1)
    got, masks = common_direction(rows)
    plain, _ = common_direction(rows, iterations=1)
    assert masks[0].tolist() == [False] + [True] * 4 + [False] and masks[1].all()
    assert got == pytest.approx(want, abs=1e-12)
    assert abs(math.degrees(plain - want)) > 0.1
    assert abs(math.degrees(got - ang)) < 0.05


def test_common_direction_keeps_a_trunk_planted_off_its_short_rows_line():
    """A trunk found 13 cm off its row's line at the row's end (citrus 303's: planted 11 cm
    off, and 2 cm of base error), among trunks a few centimetres about their lines: the line
    to find runs through it, so it stays in the fit (the 12 cm cut, 3 sigmas at the 4 cm
    floor, left it out and turned that block's direction by 0.07 deg)."""
    from orchardmap.inventory import common_direction

    ang = math.radians(0.3)
    scatter = np.array([[0.0, -0.02, 0.01, 0.025, -0.015, 0.0, -0.01],
                        [-0.015, 0.02, -0.025, 0.0, 0.03, -0.02, 0.01]])  # metres, across
    rows = []
    for k in range(2):  # two rows of seven trunks 3.5 m apart
        v = np.arange(7) * 3.5
        u = 6.0 * k + v * math.tan(ang) + scatter[k]
        rows.append((u, v))
    rows[0][0][0] += 0.13
    plain, _ = common_direction(rows, iterations=1)
    got, masks = common_direction(rows)
    assert all(m.all() for m in masks)
    assert got == pytest.approx(plain, abs=1e-12)


def test_solid_ring_pass_brings_back_a_find_drawn_off_by_a_weed():
    """A thick trunk whose count-weighted centre a weed at its foot drew 21 cm off the axis
    (a citrus row's first tree): the pass weighted by solidity finds the trunk's ring within
    its search radius and takes its centre; the count pass keeps its shorter reach."""
    from orchardmap.inventory import InventoryParams, _ring_centres

    p = InventoryParams()
    axis = (0.03, -0.02)
    u, w, h, _counts, fill = _disc_columns(axis)
    start_u, start_v = np.array([axis[0] - 0.21]), np.array([axis[1] + 0.02])
    su, sv, moved, _ = _ring_centres(start_u, start_v, u, w, h, fill, p,
                                     min_fraction=p.ring_solid_min_fraction)
    assert moved[0] and math.hypot(su[0] - axis[0], sv[0] - axis[1]) < 0.01
    cu, cv, moved_c, _ = _ring_centres(start_u, start_v, u, w, h, fill, p)
    assert not moved_c[0] and (cu[0], cv[0]) == (start_u[0], start_v[0])


def _crown_row(centres_v, spacing_m=1.0, v_m=0.1, top_m=3.0):
    """Voxel centres ``(u, w, h)`` (metres, the block frame) of round crowns (radius 0.4
    spacing, from 0.6 m up to ``top_m``) at ``centres_v`` along a row at u = 0."""
    g = np.arange(-0.4 * spacing_m, 0.4 * spacing_m + 1e-9, v_m)
    hh = np.arange(0.6, top_m, v_m)
    uu, dv, zz = np.meshgrid(g, g, hh, indexing="ij")
    inside = uu ** 2 + dv ** 2 <= (0.4 * spacing_m) ** 2
    u = np.concatenate([uu[inside]] * len(centres_v))
    w = np.concatenate([dv[inside] + c for c in centres_v])
    h = np.concatenate([zz[inside]] * len(centres_v))
    return u, w, h


def test_crowned_planting_positions_hold_trees_not_missing_ones():
    from orchardmap.inventory import InventoryParams, _crowned_positions

    # trees at 0..9 m, 1 m apart; position 4 is empty, the trunk under the crown at 7 and
    # the row's last one (9) were not found
    crowns = [k for k in range(10) if k != 4]
    u, w, h = _crown_row(crowns)
    tv = np.array([0.0, 1.0, 2.0, 3.0, 5.0, 6.0, 8.0])
    crowned, missing = _crowned_positions(tv, [4.0, 7.0], 0.0, u, w, h, 0.3, 1.0,
                                          InventoryParams())
    assert missing == [4.0]
    assert sorted(np.round(crowned, 2).tolist()) == [7.0, 9.0]
    # no crown beyond either end: nothing added there, and a row with every gap empty keeps
    # its missing trees
    u, w, h = _crown_row([0, 1, 2, 3, 5, 6])
    crowned, missing = _crowned_positions(np.array([0.0, 1.0, 2.0, 3.0, 5.0, 6.0]), [4.0],
                                          0.0, u, w, h, 0.3, 1.0, InventoryParams())
    assert crowned == [] and missing == [4.0]


def test_a_crowned_position_of_thin_trunks_needs_a_solid_column():
    """Touching crowns put a tree's crown mass over an empty planting position (a hedgerow's);
    on a map with ray sums a tree the band missed still stands on a solid column: only the
    positions where one stands are trees; the others stay missing, and beyond the row's end
    none is added."""
    from orchardmap.inventory import InventoryParams, _crowned_positions

    u, w, h = _crown_row(list(range(10)))  # a crown over every position
    tv = np.array([0.0, 1.0, 2.0, 3.0, 5.0, 6.0, 8.0])
    asked = []

    def trunk_at(pos):
        asked.extend(np.round(pos, 6).tolist())
        return np.isclose(pos, 7.0)  # a solid column under position 7 only

    crowned, missing = _crowned_positions(tv, [4.0, 7.0], 0.0, u, w, h, 0.3, 1.0,
                                          InventoryParams(), trunk_at=trunk_at)
    assert missing == [4.0]
    assert np.round(crowned, 2).tolist() == [7.0]
    assert sorted(asked) == [4.0, 7.0, 9.0]  # only where a crown stands (none at -1)
    crowned, missing = _crowned_positions(tv, [4.0, 7.0], 0.0, u, w, h, 0.3, 1.0,
                                          InventoryParams())
    assert missing == [] and sorted(np.round(crowned, 2).tolist()) == [4.0, 7.0, 9.0]


def test_row_end_find_off_the_lattice_moves_onto_it_where_its_crown_says_so():
    from orchardmap.inventory import InventoryParams, _recentre_off_lattice

    p = InventoryParams()
    tv = np.arange(8.0)
    tu = np.full(8, 0.02)
    # the last tree's find caught a weed 0.4 m past its trunk; its crown stands over the trunk
    u, w, h = _crown_row(list(tv))
    found = np.r_[tv[:-1], 7.4]
    nu, nv, moved = _recentre_off_lattice(tu, found, u, w, h, 0.3, 1.0, p)
    assert moved.tolist() == [False] * 7 + [True]
    assert nv[-1] == pytest.approx(7.0, abs=1e-9) and nu[-1] == pytest.approx(0.02, abs=1e-9)
    assert np.array_equal(nv[:-1], tv[:-1])
    # a tree planted off the lattice, under its own crown, stays where it was found
    u, w, h = _crown_row(list(found))
    nu, nv, moved = _recentre_off_lattice(tu, found, u, w, h, 0.3, 1.0, p)
    assert not moved.any() and np.array_equal(nv, found)


def test_a_longer_neighbouring_row_is_no_tree_beyond_this_rows_end():
    from orchardmap.inventory import InventoryParams, _crowned_positions

    # this row (u = 0) ends at 5 m; the next row, 1.8 m across (a narrow block), runs on to
    # 9 m with crowns 0.6 m wide across, reaching to 1.2 m from this row's line
    u, w, h = _crown_row(list(range(6)))
    g = np.arange(-0.6, 0.6 + 1e-9, 0.1)
    gu, gw, gh = np.meshgrid(g, np.arange(-0.4, 0.4 + 1e-9, 0.1), np.arange(0.6, 3.0, 0.1),
                             indexing="ij")
    disc = (gu / 0.6) ** 2 + (gw / 0.4) ** 2 <= 1.0
    u = np.r_[u, np.tile(gu[disc] + 1.8, 10)]
    w = np.r_[w, np.concatenate([gw[disc] + k for k in range(10)])]
    h = np.r_[h, np.tile(gh[disc], 10)]
    tv = np.arange(6.0)
    p = InventoryParams()
    assert _crowned_positions(tv, [], 0.0, u, w, h, 0.3, 1.0, p, 0.45 * 1.8) == ([], [])
    # looked for across the whole crown_half_width_m, the neighbours' crowns pass for trees
    assert len(_crowned_positions(tv, [], 0.0, u, w, h, 0.3, 1.0, p)[0]) > 0


def test_block_bearing_runs_through_every_tree_it_reports():
    from orchardmap.inventory import _rotate, common_direction

    # a tree whose trunk does not show (hidden in the band, its crown there) is found under
    # its crown after the rows' first direction fit; the block's bearing is that of the rows
    # through every tree reported, not of the trunks seen first
    trees = block_trees(12.75, rows=3, per_row=10, seed=5)
    pts = points_of(trees)
    hide = 14  # row 2, fifth tree
    d = np.hypot(pts[:, 0] - trees["e"][hide], pts[:, 1] - trees["n"][hide])
    pts = pts[~((d < 0.1) & (pts[:, 2] - GROUND_U < 0.75))]
    inv = find_inventory(voxel_map(pts, 13.0))
    t, f, pres, match = _found_vs_true(inv, trees)
    assert np.all(match >= 0) and not t["missing"].any()
    (blk,) = inv.blocks
    u, v = _rotate(t["e"], t["n"], blk.bearing_deg)
    rows = [(u[t["row"] == r], v[t["row"] == r]) for r in np.unique(t["row"])]
    assert common_direction(rows)[0] == pytest.approx(0.0, abs=1e-9)
    assert all(r["block_bearing_deg"] == blk.bearing_deg for r in inv.rows)
    for r in inv.rows:  # each row's place across, the mean of its trunks in the block's frame
        k = t["row"] == r["row"]
        assert r["u_m"] == pytest.approx(float(np.mean(u[k])), abs=0.05)


def _weedy_thin_row_map(trees, weed_side, seed=4, voxel_m=0.1, tuft=False):
    """A voxel map (``voxel_m`` edges) with ray sums of thin trunks (radius 5 cm, 0-0.7 m)
    under porous crowns from 0.45 m, with a dense weed clump (radius 0.12 m, 0.05-0.4 m, as
    many returns as the trunk, centred 0.17 m across: touching it) beside the trunks where
    ``weed_side`` is +1 or -1. Each return stands for one ray ended there: a ray entering a
    voxel the trunk passes through ends on it as often as the trunk's part in it shadows the
    voxel's width along the row, one entering weeds a fifth, crown an eighth of the time
    (hits over pulses). A tree not ``present`` has no trunk: its crown (the neighbours'
    meeting over its planting position) and its weed only. With ``tuft``, that weed has a
    solid core (radius 4 cm, 0.05-0.3 m, stopping 0.35 of the rays) and the crowns over the
    empty position start at 0.7 m (the neighbours' edges, above their bases)."""
    from orchardmap.geo.frames import enu2row
    from orchardmap.voxels import COLUMNS, RAY_COLUMNS, SUM_COLUMNS

    rng = np.random.default_rng(seed)
    t = math.radians(trees["bearing_deg"])
    across = np.array([math.cos(t), -math.sin(t)])
    pts, stop = [], []
    for e, n, h, side, present in zip(trees["e"], trees["n"], trees["height_m"], weed_side,
                                      trees["present"], strict=True):
        a = rng.uniform(0, 2 * np.pi, 1400)
        pts.append(np.column_stack([e + 0.05 * np.cos(a), n + 0.05 * np.sin(a),
                                    rng.uniform(0.0, 0.7, a.size)]))
        # a ray from the alley (across the row) that enters a voxel column the trunk passes
        # through ends on it with the share of the column's width along the row that the
        # trunk's part in it shadows (map frame, the map's voxels)
        r = 0.05 * np.sqrt(rng.uniform(0, 1, 20000))
        b = rng.uniform(0, 2 * np.pi, r.size)
        dx, dy, _ = enu2row(e + r * np.cos(b), n + r * np.sin(b), 0.0 * r, 13.0)
        col, ci = np.unique(np.floor(np.column_stack([dx, dy]) / voxel_m).astype(np.int64),
                            axis=0, return_inverse=True)
        _, along = _rotate_en({"e": e + r * np.cos(b), "n": n + r * np.sin(b),
                               "row": np.ones(r.size), "bearing_deg": trees["bearing_deg"]}, 1)
        lo = np.full(col.shape[0], np.inf)
        hi = np.full(col.shape[0], -np.inf)
        np.minimum.at(lo, ci.ravel(), along)
        np.maximum.at(hi, ci.ravel(), along)
        fill = np.clip((hi - lo) / voxel_m, 0.05, 1.0)
        sx, sy, _ = enu2row(pts[-1][:, 0], pts[-1][:, 1], pts[-1][:, 2], 13.0)
        pc = np.floor(np.column_stack([sx, sy]) / voxel_m).astype(np.int64)
        hit = (pc[:, None, :] == col[None, :, :]).all(axis=2)
        stop.append(np.where(hit.any(axis=1), (hit * fill[None, :]).sum(axis=1), 0.02))
        if not present:
            pts.pop()
            stop.pop()
        p = rng.normal(size=(4000, 3))
        p /= np.linalg.norm(p, axis=1)[:, None]
        p *= rng.uniform(0.5, 1.0, p.shape[0])[:, None] ** (1 / 3)
        base = 0.7 if tuft and not present else 0.45
        pts.append(np.column_stack([e + 0.6 * p[:, 0], n + 0.6 * p[:, 1],
                                    (base + h) / 2 + (h - base) / 2 * p[:, 2]]))
        stop.append(np.full(p.shape[0], 0.12))
        if side:
            c = np.array([e, n]) + side * 0.17 * across
            r = 0.12 * np.sqrt(rng.uniform(0, 1, 1200))
            b = rng.uniform(0, 2 * np.pi, r.size)
            pts.append(np.column_stack([c[0] + r * np.cos(b), c[1] + r * np.sin(b),
                                        rng.uniform(0.05, 0.4, r.size)]))
            stop.append(np.full(r.size, 0.2))
        if tuft and not present:
            r = 0.04 * np.sqrt(rng.uniform(0, 1, 1400))
            b = rng.uniform(0, 2 * np.pi, r.size)
            pts.append(np.column_stack([e + r * np.cos(b), n + r * np.sin(b),
                                        rng.uniform(0.05, 0.3, r.size)]))
            stop.append(np.full(r.size, 0.35))
    pts, stop = np.vstack(pts), np.concatenate(stop)
    pts[:, 2] += GROUND_U
    vmap = voxel_map(pts, 13.0, voxel_m=voxel_m)
    x, y, z = enu2row(pts[:, 0], pts[:, 1], pts[:, 2], 13.0)
    ijk = np.floor(np.column_stack([x, y, z]) / vmap.voxel_m).astype(np.int64)
    keys, inv = np.unique(ijk, axis=0, return_inverse=True)
    pulses = np.bincount(inv.ravel(), weights=1.0 / stop)
    # voxel_map keeps every voxel, in the same sorted order as np.unique
    assert np.array_equal(keys[:, 0], vmap.i) and np.array_equal(keys[:, 2], vmap.k)
    vmap.hits = np.asarray(vmap.count, np.uint32)
    vmap.pulses = np.round(pulses).astype(np.uint32)
    vmap.path_m = vmap.pulses * vmap.voxel_m
    vmap.path_hit_m = vmap.hits * vmap.voxel_m * 0.5
    names = list(COLUMNS) + list(SUM_COLUMNS) + list(RAY_COLUMNS)
    vmap.free = {n: np.asarray(getattr(vmap, n))[:0] for n in names}  # no free voxels
    vmap.ray_params = {"leaf_projection_g": 0.5, "pad_max_m2_m3": 5.0, "min_pulses": 5}
    return vmap


def test_thin_trunks_in_weeds_placed_at_their_solid_column_keep_the_bearing():
    """Dense weeds beside the first trunks of every row on one side and beside the last ones
    on the other (a farm block's thin trunks in weeds): the trunk band's count-weighted
    centroids lean 8-9 cm towards them and turn the rows; each trunk's solid column, layer by
    layer up into the crown, stays on its axis."""
    from orchardmap.inventory import common_direction

    trees = block_trees(12.75, rows=3, per_row=12, spacing_m=1.5, row_spacing_m=4.5, seed=8,
                        height_m=(2.2, 2.6))
    k = np.tile(np.arange(12), 3)
    side = np.where(k < 3, 1, np.where(k >= 9, -1, 0))
    vmap = _weedy_thin_row_map(trees, side)
    inv = find_inventory(vmap)
    t, f, pres, match = _found_vs_true(inv, trees)
    assert np.count_nonzero(f) == 36 and np.all(match >= 0)
    # the truth: the same fit through the planted trunks (one direction, an offset per row)
    rows = [(*np.array(_rotate_en(trees, r)),) for r in (1, 2, 3)]
    ang, _ = common_direction(rows, iterations=1)
    true_bearing = 12.75 + math.degrees(ang)
    err = abs(inv.rows[0]["block_bearing_deg"] - true_bearing)
    assert err < 0.05, err  # 0.64 deg from the trunk band's centroids
    # every base within 2 cm of its trunk across the row, the weedy ones too
    a = math.radians(true_bearing)
    du = ((t["e"][f][match] - trees["e"]) * math.cos(a) - (t["n"][f][match] - trees["n"])
          * math.sin(a))
    assert np.max(np.abs(du)) < 0.03, np.round(du * 100, 1)  # 8-9 cm from the centroids


def _rotate_en(trees, row):
    """(across, along) metres of one row's true trunks in the frame of the block's bearing."""
    t = math.radians(trees["bearing_deg"])
    s = trees["row"] == row
    e, n = trees["e"][s], trees["n"][s]
    return e * math.cos(t) - n * math.sin(t), e * math.sin(t) + n * math.cos(t)


def test_a_thick_trunk_seen_from_one_side_only_is_told_from_ones_seen_from_both():
    """The rays entering a thick trunk's ring band on each side across the row: a trunk
    seen from both alleys has about as many on either side, one seen from one alley only
    far fewer on its far side; only that one is flagged (it stays a tree)."""
    from orchardmap.inventory import InventoryParams, _one_sided

    p = InventoryParams()
    v_m = 0.1
    # three trunks 3 m apart on a row along +w, centres at u = 0; ring-band voxel centres
    # within 0.25 m of each
    g = np.arange(-0.25, 0.26, v_m)
    gu, gw = np.meshgrid(g, g)
    us, ws, hs, ps = [], [], [], []
    far_side = [1.0, 0.5, 0.1]  # the share of the -u side's rays against the +u side's
    for k, share in enumerate(far_side):
        for z in (0.1, 0.2, 0.3):
            us.append(gu.ravel())
            ws.append(gw.ravel() + 3.0 * k)
            hs.append(np.full(gu.size, z))
            ps.append(np.where(gu.ravel() < 0, 40.0 * share, 40.0))
    u, w, h, pulses = (np.concatenate(x) for x in (us, ws, hs, ps))
    tu = np.array([0.004, -0.006, 0.0])
    tv = np.array([0.0, 3.0, 6.0])
    assert _one_sided(tu, tv, u, w, h, pulses, p).tolist() == [False, False, True]
    # a voxel grid seen only above the ring band tells nothing: no trunk is flagged
    assert not _one_sided(tu, tv, u, w, h + 1.0, pulses, p).any()


def _weedy_block(seed, weeds=True):
    """Three rows of 24 trunks 1 m apart, planted 4 cm about their lines (the truth is the
    line through them), their bases found 1 cm off each and 0-3 cm from their rings' most
    solid columns; with ``weeds``, the two end trunks of two rows have a weed beside them that
    pulls the ring's centre 10-13 cm towards it (the base 85 % of that off its trunk), each
    so as to turn the block the same way (V-trellis 123's trees 26, 31, 54, 73)."""
    rng = np.random.default_rng(seed)
    a0 = math.radians(0.2)
    planted, bases, pulls = [], [], []
    for r in range(3):
        v = np.arange(24.0)
        u = 5.0 * r + v * math.tan(a0) + rng.normal(0, 0.04, v.size)
        pull = rng.uniform(-0.03, 0.03, v.size)
        err = rng.normal(0, 0.01, v.size)
        if weeds and r < 2:
            for k, sgn in ((0, -1.0), (23, 1.0)):
                pull[k] = sgn * rng.uniform(0.10, 0.13)
                err[k] = 0.85 * pull[k]
        planted.append((u, v))
        bases.append((u + err, v))
        pulls.append(pull)
    return planted, bases, pulls


def test_common_direction_weights_bases_their_rings_say_are_pulled_off():
    """Bases pulled off their trunks by weeds in their rings hide among trunks planted 4 cm
    about their line (their residuals are no larger than a planted trunk's), so the trimmed
    fit keeps them; weighted by their own pulls, the block's direction through every seed's
    trunks is held to half the error (RMS over 10 blocks: 0.062 -> 0.031 degrees). Where the
    pulls do not lean with the residuals (a thick trunk's ring, its most solid column a
    radius off its centre in any direction), the fit is the plain one, to the bit."""
    from orchardmap.inventory import common_direction

    plain, weighted, same = [], [], 0
    for seed in range(10):
        planted, bases, pulls = _weedy_block(seed)
        truth = common_direction(planted, iterations=1)[0]
        plain.append(math.degrees(common_direction(bases)[0] - truth))
        weighted.append(math.degrees(common_direction(bases, pulls=pulls)[0] - truth))
        _, bases, pulls = _weedy_block(seed, weeds=False)
        same += common_direction(bases, pulls=pulls)[0] == common_direction(bases)[0]
    rms_plain = math.sqrt(np.mean(np.square(plain)))
    rms_weighted = math.sqrt(np.mean(np.square(weighted)))
    assert rms_plain > 0.05
    assert rms_weighted < 0.55 * rms_plain
    assert same >= 8  # the slope test's 5 % level: one block of 10 passes it by chance


def test_ring_pull_is_the_rings_centre_off_its_most_solid_column():
    """A thin trunk (one column of solidity 0.9 per level) with a weed beside it (columns of
    0.5 one and two columns off across the row): a base at the ring's centre 8 cm towards
    the weed is pulled -0.08 m; one on its trunk 0; nothing in the ring band, 0."""
    from orchardmap.inventory import InventoryParams, _ring_pull

    p = InventoryParams()
    cu = np.array([0.05, -0.05, -0.15, -0.05, -0.15])
    cw = np.array([0.05, 0.05, 0.05, -0.05, -0.05])
    cs = np.array([0.9, 0.5, 0.5, 0.5, 0.5])
    u, w = np.tile(cu, 2), np.tile(cw, 2)
    h, s = np.repeat([0.25, 0.35], cu.size), np.tile(cs, 2)
    pull = _ring_pull(np.array([-0.03, 0.05]), np.array([0.05, 0.05]), u, w, h, s, p)
    assert pull == pytest.approx([-0.08, 0.0], abs=1e-12)
    assert not _ring_pull(np.array([-0.03]), np.array([0.05]), u, w, h + 1.0, s, p).any()


def test_line_scatter_is_the_rms_distance_from_each_rows_line():
    from orchardmap.inventory import _line_scatter

    ang = math.radians(0.4)
    d = 0.02
    rows = []
    for k in range(3):
        t = np.arange(4) * 3.5 + 0.7 * k  # along the rows
        # off their line by +d, -d, -d, +d: no lean along it, so the shared line is exact
        off = 6.0 * k + d * np.array([1, -1, -1, 1])
        rows.append((t * math.sin(ang) + off * math.cos(ang),
                     t * math.cos(ang) - off * math.sin(ang)))
    assert _line_scatter(rows) == pytest.approx(d, abs=1e-12)
    assert _line_scatter([(np.array([1.0]), np.array([0.0]))]) == math.inf


def _voxel_block(thick: bool, seed: int = 0):
    """Voxels ``(u, w, h, solidity)`` of 3 rows of 8 trunks 1 m apart, 5 m between rows, each
    trunk on a voxel column's centre (0.1 m grid) planted up to 4 cm off its row's line, and
    the trunks ``(u, v)``; voxel centres 0.15 m and up above the ground. Thin (``thick``
    False): one column of solidity 0.9 up to 0.8 m with a weed two voxels long (solidity
    0.5, up to 0.4 m) 0.15-0.25 m to one side across. Thick: a ring of radius 0.1 m (up to
    0.4 m), the faces towards the alleys the most solid (0.9 and 0.7, on a side drawn at
    random), the rest 0.3."""
    rng = np.random.default_rng(seed)
    vu, vw, vh, vs, trunks = [], [], [], [], []
    for r in range(3):
        for k in range(8):
            cu = round((5.0 * r + rng.uniform(-0.04, 0.04)) / 0.1) * 0.1 + 0.05
            cv = k * 1.0 + 0.05
            trunks.append((cu, cv))
            if thick:
                near = 0.9 if rng.random() < 0.5 else 0.7
                cols = [(-0.1, 0.0, near), (0.1, 0.0, 1.6 - near), (0.0, -0.1, 0.3),
                        (0.0, 0.1, 0.3), (-0.1, -0.1, 0.3), (-0.1, 0.1, 0.3),
                        (0.1, -0.1, 0.3), (0.1, 0.1, 0.3)]
                levels = (0.15, 0.25, 0.35)
            else:
                side = 1.0 if rng.random() < 0.5 else -1.0
                cols = [(0.0, 0.0, 0.9)] + [(side * du, dw, 0.5) for du in (0.2,)
                                             for dw in (0.0, 0.1)]
                levels = (0.15, 0.25, 0.35, 0.45, 0.55, 0.65, 0.75)
            for du, dw, s in cols:
                for h in levels:
                    if s == 0.5 and h > 0.4:
                        continue
                    vu.append(cu + du)
                    vw.append(cv + dw)
                    vh.append(h)
                    vs.append(s)
    return (np.array(vu), np.array(vw), np.array(vh), np.array(vs)), np.array(trunks)


@pytest.mark.parametrize("thick", [False, True])
def test_bases_from_rings_or_solid_columns_whichever_line_up_straighter(thick):
    """A thin trunk in weeds: the ring's centre is drawn towards the weed, the solid column
    stays on the trunk, and the columns are taken. A thick trunk: the most solid column is
    the ring's face nearer an alley, the ring's centre its axis, and the rings are taken."""
    from orchardmap.inventory import (
        InventoryParams,
        _column_centres,
        _ring_centres,
        _straighter_bases,
    )

    p = InventoryParams()
    (u, w, h, s), trunks = _voxel_block(thick)
    ring_rows, col_rows = [], []
    for r in range(3):
        tu, tv = trunks[r * 8:(r + 1) * 8].T
        su, sv = _ring_centres(tu + 0.03, tv, u, w, h, s, p,
                               min_fraction=p.ring_solid_min_fraction)[:2]
        ring_rows.append((5.0 * r, su, sv, 0.3))
        col_rows.append((5.0 * r, _column_centres(su, sv, u, w, h, s, 0.1, p).u, sv, 0.3))
    rows, columns, rms_ring, rms_col = _straighter_bases(ring_rows, col_rows, 1.0)
    ring_off = np.concatenate([t[1] for t in ring_rows]) - trunks[:, 0]
    col_off = np.concatenate([t[1] for t in col_rows]) - trunks[:, 0]
    assert columns is not thick
    assert rows is (ring_rows if thick else col_rows)
    if thick:
        assert np.abs(ring_off).max() < 0.01 and np.abs(col_off).min() > 0.05
        assert rms_ring < rms_col
    else:
        assert np.abs(col_off).max() < 0.01 and np.abs(ring_off).min() > 0.05
        assert rms_col < rms_ring


def test_one_ring_on_a_weed_does_not_decide_rings_against_solid_columns():
    """Thick trunks whose rings' centres stand ~1 cm from their axes but one of them, drawn
    30 cm off into weeds (citrus 314's), against solid columns each a face off its axis
    (~3 cm about the lines): the rings stand closer to their lines once that one base, which
    the direction leaves out, is left out of the comparison as well (its 30 cm alone made the
    rings' RMS 6 cm, and the faces were taken for every tree)."""
    from orchardmap.inventory import _straighter_bases

    rng = np.random.default_rng(3)
    ring_rows, col_rows = [], []
    for r in range(3):
        v = np.arange(8) * 3.5
        ring_u = 5.0 * r + rng.normal(0.0, 0.01, v.size)
        col_u = 5.0 * r + rng.choice([-0.03, 0.03], v.size) + rng.normal(0.0, 0.005, v.size)
        if r == 1:
            ring_u[0] -= 0.30
        ring_rows.append((5.0 * r, ring_u, v, 0.3))
        col_rows.append((5.0 * r, col_u, v, 0.3))
    rows, columns, sc_ring, sc_col = _straighter_bases(ring_rows, col_rows, 3.5)
    assert not columns and rows is ring_rows
    assert sc_ring < 0.015 < sc_col


def _voxel_lists():
    """``(add, voxels)``: ``add(u, w, h, s)`` appends one voxel, ``voxels()`` gives the four
    arrays ``(u, w, h, solidity)`` so far."""
    cols: tuple[list, list, list, list] = ([], [], [], [])

    def add(u, w, h, s):
        for c, x in zip(cols, (u, w, h, s), strict=True):
            c.append(x)

    return add, lambda: tuple(np.array(c) for c in cols)


def _trunk_and_weed_along(trunk_w, weed_w, split=False):
    """Voxels ``(u, w, h, solidity)`` of one thin trunk at ``trunk_w`` along the row (u 0.05,
    solidity 0.9 from 0.15 m up to 0.75 m; ``split``: straddling two voxel columns, 0.6
    each, the trunk between them) under a porous skirt (0.2, 0.65-0.95 m, 0.5 m along
    either way), and a wide porous weed (0.3, up to 0.35 m, three columns along and three
    across) centred at ``weed_w``: the weed has more voxels in the trunk band than the
    trunk."""
    add, voxels = _voxel_lists()

    cols = [(trunk_w - 0.05, 0.6), (trunk_w + 0.05, 0.6)] if split else [(trunk_w, 0.9)]
    for cw, s in cols:
        for h in (0.15, 0.25, 0.35, 0.45, 0.55, 0.65, 0.75):
            add(0.05, cw, h, s)
    for dw in np.arange(-0.5, 0.51, 0.1):
        for du in (-0.15, -0.05, 0.05, 0.15, 0.25):
            for h in (0.65, 0.75, 0.85, 0.95):
                if not (du == 0.05 and any(abs(trunk_w + dw - c) < 1e-6 for c, _ in cols)):
                    add(du, trunk_w + dw, h, 0.2)
    for dw in (-0.1, 0.0, 0.1):
        for du in (-0.05, 0.05, 0.15):
            for h in (0.15, 0.25, 0.35):
                add(du, weed_w + dw, h, 0.3)
    return voxels()


@pytest.mark.parametrize(("split", "off_across_m"), [(False, 0.0), (True, 0.0), (False, 0.17)])
def test_thin_trunk_base_moves_along_the_row_off_a_weed_to_its_solid_column(split, off_across_m):
    """The trunk band's peak on a weed 0.25-0.3 m along the row from a thin trunk (the weed
    has more voxels in the band): with the planting spacing given, the base moves along the
    row to the trunk's solid column (between its two columns where it straddles them);
    without it (the thick-trunk blocks' call), or with a spacing whose window (0.3 spacings,
    at most 0.4 m) stops short of the trunk, it stays where it was found; a weed alone, with
    no solid column, moves nothing. A find off across as well (by more than the across
    step's ``column_max_shift_m``) goes to the column's across place too."""
    from orchardmap.inventory import InventoryParams, _column_centres

    p = InventoryParams()
    trunk_w = 2.10 if split else 2.15
    u, w, h, s = _trunk_and_weed_along(trunk_w, 2.40, split=split)
    tu, tv = np.array([0.05 + off_across_m]), np.array([2.40])
    cu, cv, moved, columned, searched, _ = _column_centres(tu, tv, u, w, h, s, 0.1, p,
                                                        spacing_m=1.5)
    assert searched
    assert cv[0] == pytest.approx(trunk_w, abs=1e-9)
    assert cu[0] == pytest.approx(0.05, abs=1e-9) and moved[0] and columned[0]
    assert tv[0] == 2.40  # the caller's array is not changed
    for kw in ({"spacing_m": 0.7}, {}):  # a 0.21 m window; no window at all
        cu2, cv2, _, columned2, searched2, _ = _column_centres(tu, tv, u, w, h, s, 0.1, p,
                                                               **kw)
        assert cv2[0] == 2.40 and not columned2[0] and searched2 == bool(kw)
        if not off_across_m:
            assert cu2[0] == pytest.approx(0.05, abs=1e-9)
    weed = w > 2.3
    _, cv_weed, moved_weed, col_weed, _, _ = _column_centres(
        np.array([0.05]), tv, u[weed], w[weed], h[weed], s[weed], 0.1, p, spacing_m=1.5)
    assert cv_weed[0] == 2.40 and not moved_weed[0] and not col_weed[0]  # no tree there


def test_solid_columns_of_a_thick_looking_block_placed_along_the_row_too():
    """A thin trunk whose ring looked thick (a V-trellis' in weeds and low leaders): where
    its solid column is taken, the base moves along the row to it as a thin trunk's does
    (the ring's centre and the trunk band's peak sit on the weed 0.25 m along), so that it
    is not left off its planting lattice; two finds moved onto one column (the weed's and
    the trunk's own) each keep their place along the row, so no tree is lost or doubled."""
    from orchardmap.inventory import InventoryParams, _columns_along

    p = InventoryParams()
    u, w, h, s = _trunk_and_weed_along(2.15, 2.40)
    cu, cv = _columns_along(np.array([0.05]), np.array([2.40]), u, w, h, s, 0.1, p, 1.5)
    assert cv[0] == pytest.approx(2.15, abs=1e-9) and cu[0] == pytest.approx(0.05, abs=1e-9)
    cu2, cv2 = _columns_along(np.array([0.05, 0.05]), np.array([2.15, 2.40]), u, w, h, s,
                              0.1, p, 1.5)
    assert cv2.tolist() == [2.15, 2.40]
    assert cu2 == pytest.approx([0.05, 0.05], abs=1e-9)


def _weedy_thin_block(missing=(), tuft=False):
    """Three rows of twelve thin trunks (1.5 m apart) in weeds (:func:`_weedy_thin_row_map`:
    beside the first three of each row on one side, the last three on the other, and at
    each ``missing`` planting position, which has no trunk)."""
    trees = block_trees(12.75, rows=3, per_row=12, spacing_m=1.5, row_spacing_m=4.5, seed=8,
                        height_m=(2.2, 2.6), missing=missing)
    k = np.tile(np.arange(12), 3)
    side = np.where(k < 3, 1, np.where(k >= 9, -1, 0))
    side[list(missing)] = 0 if tuft else 1
    return trees, _weedy_thin_row_map(trees, side, tuft=tuft)


@pytest.mark.parametrize("tuft", [False, True])
def test_a_bare_weed_in_an_empty_thin_trunk_position_stays_missing(tuft):
    """Row 2's sixth planting position is empty: a weed clump there (which the trunk band
    finds) and the neighbours' crowns over it, but no trunk. The find has no solid column
    and is no tree, and the crown over the gap is no tree either (it stands on no column):
    the position is the one missing tree. With a ``tuft`` (hedgerow 313's weed) instead,
    a solid column through its own three layers with air above it under the crowns, the
    crown over the gap stands on no trunk either: the column is not unbroken into it."""
    trees, vmap = _weedy_thin_block(missing=(17,), tuft=tuft)
    inv = find_inventory(vmap)
    t, f, pres, match = _found_vs_true(inv, trees)
    assert np.count_nonzero(f) == 35 and np.all(match >= 0)
    gap = t["missing"]
    assert np.count_nonzero(gap) == 1
    d = np.hypot(t["e"][gap] - trees["e"][17], t["n"][gap] - trees["n"][17])
    assert d[0] < 0.3, d
    if not tuft:  # the tuft is too small for the trunk band: only the crown over it is asked
        assert any("1 find(s) with no solid column" in m for m in inv.messages), inv.messages


@pytest.mark.parametrize("how", ["no spacing", "no along window", "too few layers"])
def test_thin_trunks_are_kept_where_no_solid_column_was_looked_for(how, monkeypatch):
    """Where the along-row search for a thin trunk's solid column does not run (no planting
    spacing from the candidates, a window of 0, or a trunk band of fewer voxel layers than
    ``column_min_layers``, as on a coarse map), no find is dropped for standing on no
    column: every tree is still found."""
    import orchardmap.inventory as inventory
    from orchardmap.inventory import InventoryParams

    trees, vmap = _weedy_thin_block()
    p = InventoryParams()
    if how == "no spacing":
        monkeypatch.setattr(inventory, "_planting_spacing", lambda *a, **k: math.nan)
    elif how == "no along window":
        p = InventoryParams(column_search_along_m=0.0)
    else:
        p = InventoryParams(column_min_layers=10)  # the band holds 9.5 layers of 0.1 m
    inv = find_inventory(vmap, p)
    t, f, pres, match = _found_vs_true(inv, trees)
    assert np.count_nonzero(f) == 36 and np.all(match >= 0)
    assert not any("no solid column" in m for m in inv.messages), inv.messages


def test_column_search_window_and_coarse_voxels():
    from orchardmap.inventory import InventoryParams, _column_centres, _column_search_m

    p = InventoryParams()
    assert _column_search_m(1.5, 0.1, p) == pytest.approx(0.4)
    assert _column_search_m(1.0, 0.25, p) == pytest.approx(0.3)  # 3.8 layers of 0.25 m
    for spacing_m, v_m in ((1.5, 0.35), (1.5, 0.5), (math.nan, 0.1), (None, 0.1)):
        assert _column_search_m(spacing_m, v_m, p) == 0.0
    u, w, h, s = _trunk_and_weed_along(2.15, 2.40)
    c = _column_centres(np.array([0.05]), np.array([2.40]), u, w, h, s, 0.5, p, spacing_m=1.5)
    assert not c.searched and not c.columned[0] and c.v[0] == 2.40


def _column_under_skirt(top_m, gap_solidity):
    """Voxels ``(u, w, h, solidity)`` of a planting position at 0.75 m along the row (u 0.05):
    one voxel column (0.3) from 0.15 m up to ``top_m`` in a porous tuft (0.1, three columns
    along and three across, up to 0.35 m), its 0.5-0.6 m layer ``gap_solidity`` instead,
    under the porous skirt (0.2, 0.65-0.95 m, 0.5 m along either way) of the neighbours'
    touching crowns."""
    add, voxels = _voxel_lists()

    for h in np.arange(0.15, top_m + 1e-6, 0.1):
        add(0.05, 0.75, h, gap_solidity if abs(h - 0.55) < 1e-6 else 0.3)
    if top_m < 0.55:  # the column stops below the layer: a faint voxel there all the same
        add(0.05, 0.75, 0.55, gap_solidity)
    for dw in (-0.1, 0.0, 0.1):
        for du in (-0.05, 0.05, 0.15):
            for h in (0.15, 0.25, 0.35):
                if du != 0.05 or dw != 0.0:
                    add(du, 0.75 + dw, h, 0.1)
    for dw in np.arange(-0.5, 0.51, 0.1):
        for du in (-0.15, -0.05, 0.05, 0.15, 0.25):
            for h in (0.65, 0.75, 0.85, 0.95):
                if not (du == 0.05 and abs(dw) < 1e-6 and h <= top_m + 1e-6):
                    add(du, 0.75 + dw, h, 0.2)
    return voxels()


@pytest.mark.parametrize(("top_m", "gap_solidity", "trunk"), [
    (0.45, 0.05, False),  # a weed: solid in its own layers, open air above it
    (0.95, 0.3, True),  # a trunk: solid from the ground into the crown
    (0.95, 0.07, False),  # a layer in the band below column_min_solidity: broken
    (0.95, 0.09, True),  # just above it
])
def test_a_solid_column_is_a_trunk_only_unbroken_into_the_crown(top_m, gap_solidity, trunk):
    """At an empty planting position under touching crowns (a hedgerow), a weed's tuft holds
    a solid voxel column through 4 layers that stand out of their background: it is a trunk
    only where the column stops at least ``column_min_solidity`` of the rays in every layer
    of ``column_unbroken_band_m`` (0.3-0.6 m), up to where the crowns start."""
    from dataclasses import replace

    from orchardmap.inventory import InventoryParams, _column_centres, _on_solid_columns

    p = InventoryParams()
    assert p.column_unbroken_band_m == (0.3, 0.6) and p.column_min_solidity == 0.08
    u, w, h, s = _column_under_skirt(top_m, gap_solidity)
    c = _column_centres(np.array([0.05]), np.array([0.85]), u, w, h, s, 0.1, p, spacing_m=1.5)
    # a solid column is found either way, and the find placed at it; a trunk's only unbroken
    assert c.searched and c.columned[0] and c.v[0] == pytest.approx(0.75, abs=1e-9)
    assert bool(c.trunk[0]) == trunk
    messages: list[str] = []
    rows = _on_solid_columns([(0.05, c, 0.3)], 1.5, replace(p, row_min_trees=1), messages, 0)
    assert len(rows) == int(trunk)
    assert messages == ([] if trunk else [
        "block 0: 1 find(s) with no solid column unbroken through the trunk's layers are no "
        "trees", "block 0: 1 row(s) left with fewer than 1 trunks on solid columns are no rows"])


def test_solid_columns_of_a_thick_looking_block_are_placed_whether_unbroken_or_not():
    """On a thick-looking block the solid columns only place the bases (the trees are
    chosen): a column broken in the 0.3-0.6 m layers (a trunk inside a low crown gets no rays
    there) still takes its find along the row, as a whole one does."""
    from orchardmap.inventory import InventoryParams, _columns_along

    p = InventoryParams()
    for top_m, gap_solidity in ((0.45, 0.05), (0.95, 0.3)):
        u, w, h, s = _column_under_skirt(top_m, gap_solidity)
        cu, cv = _columns_along(np.array([0.05]), np.array([0.85]), u, w, h, s, 0.1, p, 1.5)
        assert cv[0] == pytest.approx(0.75, abs=1e-9) and cu[0] == pytest.approx(0.05, abs=1e-9)


def test_the_unbroken_band_lies_within_the_trunk_layers():
    """Outside ``column_band_m`` no voxel reaches the test and every find would fail it."""
    from orchardmap.inventory import InventoryParams

    for band in ((0.3, 1.2), (0.0, 0.6), (0.6, 0.3), (0.4, 0.4), (0.3, 0.4, 0.6)):
        with pytest.raises(ValueError, match="within column_band_m"):
            InventoryParams(column_unbroken_band_m=band)
    InventoryParams(column_unbroken_band_m=(0.05, 1.0))


def test_finds_moved_onto_one_solid_column_are_one_tree():
    """A trunk's find and a weed's beside it (0.55 m apart, more than the spacing's
    ``min_spacing_fraction`` when chosen) both move to the trunk's solid column: one tree
    stays there. A row left with fewer than ``row_min_trees`` trunks so is no row, and says
    so."""
    from orchardmap.inventory import InventoryParams, _column_centres, _on_solid_columns

    p = InventoryParams()
    u, w, h, s = _trunk_and_weed_along(2.15, 2.40)
    u2, w2, h2, s2 = _trunk_and_weed_along(3.65, 10.0)  # a second trunk; its weed far off
    u, w, h, s = np.r_[u, u2], np.r_[w, w2], np.r_[h, h2], np.r_[s, s2]
    finds = [np.array([1.85, 2.40, 3.65]), np.array([1.85, 2.40])]
    placed = [(0.05, _column_centres(np.full(v.size, 0.05), v, u, w, h, s, 0.1, p,
                                     spacing_m=1.5), 0.3) for v in finds]
    assert placed[0][1].v.tolist() == [2.15, 2.15, 3.65]  # both moved onto one column
    messages: list[str] = []
    rows = _on_solid_columns(placed, 1.5, p, messages, 0)
    assert len(rows) == 1
    assert rows[0][2].tolist() == [2.15, 3.65]
    np.testing.assert_allclose(rows[0][1], [0.05, 0.05], atol=1e-9)
    assert messages == [
        "block 0: 2 find(s) moved onto a solid column another find stands on are no second "
        "tree",
        "block 0: 1 row(s) left with fewer than 2 trunks on solid columns are no rows"]
    # not searched (a coarse map): every find kept where it was placed
    coarse = [(0.05, _column_centres(np.full(v.size, 0.05), v, u, w, h, s, 0.5, p,
                                     spacing_m=1.5), 0.3) for v in finds]
    messages = []
    rows = _on_solid_columns(coarse, 1.5, p, messages, 0)
    assert [r[2].tolist() for r in rows] == [f.tolist() for f in finds] and messages == []


def test_a_crowned_position_is_asked_for_its_column_on_the_rows_line():
    """A row standing 6 degrees off the block frame's direction: its trunks' solid columns
    are 0.1 m further across per metre along. The column under a planting position is looked
    for on the row's line there, where a tree found there is placed, not at the row's mean
    across place (0.45 m off it at the row's ends)."""
    from orchardmap.inventory import InventoryParams, _solid_column_on_line

    p = InventoryParams()
    pos = np.arange(0.0, 10.0, 1.5)
    vox = [_trunk_and_weed_along(v, 50.0) for v in pos]
    u = np.concatenate([x[0] + 0.1 * v for x, v in zip(vox, pos, strict=True)])
    w, h, s = (np.concatenate([x[k] for x in vox]) for k in (1, 2, 3))
    a_r, cv = 0.05 + 0.1 * float(np.mean(pos)), float(np.mean(pos))
    trunk_at = _solid_column_on_line(a_r, cv, math.atan(0.1), u, w, h, s, 0.1, p, 1.5)
    assert trunk_at(pos).all()
    assert not trunk_at(pos + 0.75).any()  # half-way between the trunks: no column
