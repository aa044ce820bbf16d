"""Tree-height methods, metrics and the row-angle check (orchardmap.evaluate)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _synth_orchard import (
    ORIGIN,
    ROW_ANGLE_DEG,
    make_orchard,
    write_laz,
    write_trees_csv,
    write_voxel_map,
)

from orchardmap import evaluate as ev
from orchardmap.errors import InputError

GEO = ev.MapGeo(ORIGIN["lat"], ORIGIN["lon"], ORIGIN["h"], ROW_ANGLE_DEG, 0.25)


def _trees(t):
    from orchardmap.geo.frames import row2enu

    e, n, _ = row2enu(t["x"], t["y"], 0.0, ROW_ANGLE_DEG)
    return ev.Trees(np.array(t["tree_id"]), np.array([str(r) for r in t["row"]]),
                    np.asarray(t["height_m"]), np.asarray(t["x"]), np.asarray(t["y"]), e, n)


def test_metrics_formulas_exact():
    m = ev.height_metrics([4.0, 3.0, 5.0, 2.0], [4.3, 2.7, 5.0, np.nan])
    err = np.array([0.3, -0.3, 0.0])
    assert m["n"] == 3 and m["n_missing"] == 1
    assert m["rmse_m"] == pytest.approx(math.sqrt(np.mean(err**2)), abs=1e-12)
    assert m["rrmse_pct"] == pytest.approx(m["rmse_m"] / 4.0 * 100, abs=1e-12)
    assert m["mape_pct"] == pytest.approx((0.3 / 4 + 0.3 / 3) / 3 * 100, abs=1e-12)
    assert m["bias_m"] == pytest.approx(0.0, abs=1e-12)
    assert m["r2"] == pytest.approx(1 - 0.18 / 2.0, abs=1e-12)
    assert ev.height_metrics([1.0], [np.nan])["n"] == 0


def test_row_angle_table1_of_the_paper():
    """Lines through trees at the paper's six row bearings give Table 1's mean and SD."""
    bearings = [12.90, 12.71, 12.60, 12.49, 13.03, 12.77]
    rng = np.random.default_rng(1)
    e, n, row = [], [], []
    for r, b in enumerate(bearings):
        s = np.arange(26) * 1.5
        t = np.deg2rad(b)
        off = r * 4.5
        e.append(off * math.cos(t) + s * math.sin(t))
        n.append(-off * math.sin(t) + s * math.cos(t))
        row += [str(r + 1)] * s.size
    e, n = np.concatenate(e), np.concatenate(n)
    per_row = ev.row_line_bearings(e, n, row)
    assert list(per_row) == ["1", "2", "3", "4", "5", "6"]
    assert np.allclose(list(per_row.values()), bearings, atol=1e-9)
    trees = ev.Trees(np.arange(e.size).astype(str), np.array(row), np.full(e.size, 3.0),
                     e, n, e, n)
    chk = ev.row_angle_check(trees, 12.50)
    assert chk["from_trees_deg"] == pytest.approx(12.75, abs=0.001)
    # Table 1 prints 0.198 from unrounded angles; the sample SD of the printed ones is 0.1965
    # (the population SD would be 0.179)
    assert chk["sd_deg"] == pytest.approx(0.198, abs=0.002)
    assert chk["abs_error_deg"] == pytest.approx(0.25, abs=0.001)
    # the sheet's own uncertainty: the standard error of Table 1's mean, 0.198/sqrt(6)
    assert chk["sem_deg"] == pytest.approx(chk["sd_deg"] / math.sqrt(6), rel=1e-12)
    assert chk["sem_deg"] == pytest.approx(0.0808, abs=0.001)
    # bearings wrap: a row at 179.9° and one at 0.1° average to 0°, not 90°
    m, sd = ev._circular_mean_sd_deg(np.array([179.9, 0.1]))
    assert min(m, 180 - m) == pytest.approx(0.0, abs=1e-9) and sd == pytest.approx(0.1414, abs=1e-3)
    # and pick up RTK noise on the bases only as noise
    pe = e + rng.normal(0, 0.02, e.size)
    assert ev.row_angle_check(ev.Trees(trees.tree_id, trees.row, trees.height_m, pe, n, pe, n),
                              12.5)["from_trees_deg"] == pytest.approx(12.75, abs=0.05)


def test_improved_beats_paper_on_slope_and_overhang():
    t, p = make_orchard(seed=3)
    trees = _trees(t)
    res = ev.tree_heights(trees, p["x"], p["y"], p["z"], p["ground"])
    assert np.allclose(res["ground_z_m"], t["ground_z"], atol=0.03)
    err_imp = res["improved_m"] - t["height_m"]
    err_pap = res["paper_m"] - t["height_m"]
    # the over-hung neighbour: the paper's max − min catches the branch
    r1 = np.flatnonzero(np.asarray(t["row"]) == 1)
    nb = r1[np.argmax(t["height_m"][r1][:-1])] + 1
    assert err_pap[nb] > 0.3
    others = np.delete(np.arange(len(trees)), nb)
    assert np.abs(err_imp[others]).max() < 0.06
    assert abs(err_imp[nb]) < 0.06 and res["overhang_points_dropped"][nb] > 0
    assert (res["overhang_points_dropped"][others] == 0).all()
    m_imp = ev.height_metrics(t["height_m"][others], res["improved_m"][others])
    m_pap = ev.height_metrics(t["height_m"][others], res["paper_m"][others])
    assert m_imp["rmse_m"] < 0.04 < m_pap["rmse_m"]  # slope biases max − min
    # a branch with more points than the core buffer holds is still split off (histogram)
    small = ev.tree_heights(trees, p["x"], p["y"], p["z"], p["ground"],
                            ev.HeightParams(core_buffer=16))
    assert abs(small["improved_m"][nb] - t["height_m"][nb]) < 0.06
    # streaming in chunks gives the same answer as one call
    acc = ev.TreeHeightAccumulator(trees)
    for sl in np.array_split(np.arange(p["x"].size), 7):
        acc.feed(p["x"][sl], p["y"][sl], p["z"][sl], p["ground"][sl])
    r2 = acc.result()
    assert np.allclose(r2["paper_m"], res["paper_m"])
    assert np.allclose(r2["top_z_m"], res["top_z_m"])
    assert np.allclose(r2["ground_z_m"], res["ground_z_m"], atol=0.01)


def test_tree_without_points_is_nan_not_an_error():
    t, p = make_orchard(seed=4, rows=1, per_row=3, overhang=False)
    t["x"] = np.r_[t["x"], 50.0]
    t["y"] = np.r_[t["y"], 50.0]
    t["height_m"] = np.r_[t["height_m"], 3.0]
    t["tree_id"] = t["tree_id"] + ["far"]
    t["row"] = t["row"] + [9]
    res = ev.tree_heights(_trees(t), p["x"], p["y"], p["z"], p["ground"])
    assert np.isnan(res["improved_m"][-1]) and np.isnan(res["paper_m"][-1])
    assert ev.height_metrics(t["height_m"], res["improved_m"])["n"] == 3


def test_laz_round_trip_to_row_frame(tmp_path):
    t, p = make_orchard(seed=5, rows=2, per_row=4)
    path = write_laz(tmp_path / "cloud.laz", p)
    chunks = list(ev.iter_laz_row_frame(path, GEO, chunk_points=20000))
    assert len(chunks) > 1
    x = np.concatenate([c.x_m for c in chunks])
    y = np.concatenate([c.y_m for c in chunks])
    z = np.concatenate([c.z_m for c in chunks])
    g = np.concatenate([c.ground for c in chunks])
    # LAS stores millimetres: the row-frame coordinates come back within 1 mm + rounding
    assert np.abs(x - p["x"]).max() < 2e-3
    assert np.abs(y - p["y"]).max() < 2e-3
    assert np.abs(z - p["z"]).max() < 2e-3
    assert np.array_equal(g, p["ground"])


def test_evaluate_end_to_end_files(tmp_path):
    t, p = make_orchard(seed=6)
    canopy = ~p["ground"]
    mp = write_voxel_map(tmp_path / "map.parquet", p["x"][canopy], p["y"][canopy], p["z"][canopy],
                         0.25)
    tc = write_trees_csv(tmp_path / "trees.csv", t)
    laz = write_laz(tmp_path / "cloud.laz", p)
    res = ev.evaluate(mp, tc, laz)
    s = res.summary()
    assert s["paper"]["n"] == s["improved"]["n"] == len(t["tree_id"])
    # measured: improved 0.008 m, paper 0.10 m (slope and overhang bias max − min)
    assert s["improved"]["rmse_m"] < 0.02 < s["paper"]["rmse_m"]
    # lat/lon written to 1e-9° (0.1 mm) over 10.5 m rows: a few 1e-4° of rounding
    assert s["row_angle"]["from_trees_deg"] == pytest.approx(ROW_ANGLE_DEG, abs=1e-3)
    assert s["row_angle"]["abs_error_deg"] < 1e-3
    # trees given as x/y in the row frame give the same answer
    txy = write_trees_csv(tmp_path / "trees_xy.csv", t, latlon=False)
    s2 = ev.evaluate(mp, txy, laz).summary()
    assert s2["improved"]["rmse_m"] == pytest.approx(s["improved"]["rmse_m"], abs=1e-3)
    # without the cloud, the voxel map alone still gives estimates
    s3 = ev.evaluate(mp, tc).summary()
    assert s3["height_source"] == "voxels" and s3["improved"]["n"] == len(t["tree_id"])


def test_bad_inputs_raise_input_error(tmp_path):
    t, p = make_orchard(seed=7, rows=1, per_row=3, overhang=False)
    mp = write_voxel_map(tmp_path / "map.parquet", p["x"], p["y"], p["z"], 0.25)
    with pytest.raises(InputError):
        ev.evaluate(tmp_path / "nope.parquet", tmp_path / "t.csv")
    (tmp_path / "bad.parquet").write_bytes(b"not parquet")
    with pytest.raises(InputError):
        ev.read_map_meta(tmp_path / "bad.parquet")
    (tmp_path / "t.csv").write_text("a,b\n1,2\n")
    with pytest.raises(InputError):
        ev.evaluate(mp, tmp_path / "t.csv")
    (tmp_path / "t2.csv").write_text(
        "tree_id,row,lat,lon,height_m\n1,1,x,y,3\n2,1,40.18,116.97,-1\n")
    with pytest.raises(InputError):
        ev.evaluate(mp, tmp_path / "t2.csv")
    # one good row among bad ones: skipped and counted
    (tmp_path / "t3.csv").write_text(
        "tree_id,row,lat,lon,height_m\n1,1,x,y,3\n2,1,40.18,116.97,3.5\n")
    trees = ev.read_trees(tmp_path / "t3.csv", GEO)
    assert len(trees) == 1 and trees.skipped == 1
    (tmp_path / "c.laz").write_bytes(b"LASF-but-not-really")
    with pytest.raises(InputError):
        list(ev.iter_laz_row_frame(tmp_path / "c.laz", GEO))


def test_candidate_distances_compiled_equal_numpy():
    """The compiled candidate distances are numpy's bit for bit, padding and NaN included."""
    from orchardmap._evaluate_kernel import candidate_distances

    rng = np.random.default_rng(5)
    xy = rng.uniform(-20, 20, (30, 2))
    x, y = rng.uniform(-25, 25, 5000), rng.uniform(-25, 25, 5000)
    x[::97] = np.nan
    cand = rng.integers(0, 31, (5000, 6))  # 30: no candidate
    xy_pad = np.vstack([xy, [np.inf, np.inf]])
    want = np.hypot(x[:, None] - xy_pad[cand, 0], y[:, None] - xy_pad[cand, 1])
    want[~np.isfinite(want)] = np.inf
    got = candidate_distances(x, y, xy[:, 0].copy(), xy[:, 1].copy(), cand)
    assert np.isinf(got[::97]).all() and np.isinf(got[cand == 30]).all()
    assert np.array_equal(got, want)


def test_candidate_pass_compiled_equal_numpy():
    """The accumulator's compiled pass over each point's candidate trees gives what its numpy
    gives: nearest trees, paper max/min/counts, and the ground pairs in the same order (ties,
    missing candidates, NaN heights and non-finite positions included)."""
    rng = np.random.default_rng(7)
    n_trees, n = 12, 20000
    trees = ev.Trees(np.arange(n_trees).astype(str), np.repeat(["0", "1", "2"], 4),
                     np.full(n_trees, 3.0), np.repeat([0.0, 4.0, 8.0], 4),
                     np.tile([0.0, 1.5, 3.0, 4.5], 3), np.zeros(n_trees), np.zeros(n_trees))
    x = np.round(rng.uniform(-1, 9, n), 2)  # rounded: equal distances to two trees occur
    y = np.round(rng.uniform(-1, 5.5, n), 2)
    z = rng.uniform(-0.2, 3.5, n)
    x[:3], y[:3] = trees.x_m[:3], trees.y_m[:3]
    z[:3] = np.nan
    ground = rng.random(n) < 0.4
    accs = [ev.TreeHeightAccumulator(trees) for _ in range(2)]
    a = accs[0]
    ci = np.floor((x - a._g0[0]) / a._cell).astype(np.int64)
    cj = np.floor((y - a._g0[1]) / a._cell).astype(np.int64)
    cand = a._cand[ci * a._gshape[1] + cj]
    x[::977] = np.inf
    keep = cand[:, 0] < n_trees
    x, y, z, ground, cand = x[keep], y[keep], z[keep], ground[keep], cand[keep]
    got = accs[0]._candidate_pass(x, y, z, ground, cand)
    with np.errstate(invalid="ignore"):  # the NaN heights, in np.maximum.at
        want = accs[1]._candidate_pass_numpy(x, y, z, ground, cand)
    assert (cand == n_trees).any() and want[1].size > 1000
    for g, w in zip(got, want, strict=True):
        assert np.array_equal(g, w)
    for name in ("paper_max", "paper_min", "paper_n"):
        assert np.array_equal(getattr(accs[0], name), getattr(accs[1], name), equal_nan=True)
    assert np.isnan(accs[0].paper_max).any()


def test_overhang_split_needs_a_real_gap():
    """Two spindles 1.5 m apart on flat ground. Tree 0's core is sparse (two points per 2 cm
    of height, a dense crown's top seen past its shoulder): its chance 5 cm gap, with the cap
    above leaning 0.15 m to one side, is no floating branch. Tree 1's core is dense up to
    2.36 m with a sparse apex, and three points 0.45 m above it lean 0.28 m towards tree 0 (the
    tip of tree 0's branch, below tree 0's own top): they are split off although the sparse
    apex bins lie between."""
    rng = np.random.default_rng(0)
    trees = ev.Trees(np.array(["a", "b"]), np.array(["0", "0"]), np.array([3.0, 3.0]),
                     np.array([0.0, 0.0]), np.array([0.0, 1.5]), np.zeros(2), np.zeros(2))
    gx, gy = np.meshgrid(np.linspace(-2, 2, 41), np.linspace(-2, 3.5, 56))
    gz = rng.normal(0.0, 0.005, gx.size)
    # tree 0: 2 cm steps from 2.0 to 3.0 m, a 5 cm gap below the top 0.3 m, which leans +x
    za = np.repeat(np.r_[np.arange(2.0, 2.65, 0.02), np.arange(2.70, 3.001, 0.02)], 2)
    xa = np.where(za > 2.67, 0.15, 0.0) + rng.normal(0, 0.03, za.size)
    ya = rng.normal(0, 0.03, za.size)
    # tree 1: 60 points per 2 cm bin up to 2.36 m, two per bin to 2.4 m, three strays above
    zb = np.r_[np.repeat(np.arange(1.4, 2.36, 0.02), 60), np.repeat([2.37, 2.39], 2),
               [2.80, 2.84, 2.88]]
    xb = np.r_[rng.normal(0, 0.08, zb.size - 3), [0.0, 0.02, -0.01]]
    yb = 1.5 + np.r_[rng.normal(0, 0.08, zb.size - 3), [-0.28, -0.29, -0.27]]
    x = np.r_[gx.ravel(), xa, xb]
    y = np.r_[gy.ravel(), ya, yb]
    z = np.r_[gz, za, zb]
    ground = np.r_[np.ones(gx.size, bool), np.zeros(za.size + zb.size, bool)]
    res = ev.tree_heights(trees, x, y, z, ground)
    assert res["overhang_points_dropped"][0] == 0
    assert abs(res["improved_m"][0] - 2.98) < 0.03  # the 3rd highest of the sparse cap
    assert res["overhang_points_dropped"][1] == 3
    assert abs(res["improved_m"][1] - 2.37) < 0.03
