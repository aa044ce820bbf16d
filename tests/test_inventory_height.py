"""The inventory's tree tops on small synthetic voxel rows (no map, no simulator): a crown
whose highest point stands beyond the apex window (an open vase's rim), a vase's rim at the
window's end next to a taller tree across an empty gap, a taller neighbour's branch resting
on a short tree's apex."""

from __future__ import annotations

import numpy as np
import pytest

from orchardmap.inventory import (
    InventoryParams,
    _crown_reach,
    _tops_with_reach,
    _tops_without_branches,
    _tops_without_overhang,
)

V = 0.1  # voxel edge, metres


def _hump(w_from, w_to, top_m, base_m=0.5, slope=0.0, centre=None):
    """Voxels ``(w, ztop)`` of a crown seen from the side: every along-row slice from
    ``w_from`` to ``w_to`` filled from ``base_m`` up to ``top_m`` (lowered by ``slope`` metres
    per metre away from ``centre``)."""
    w = np.arange(round(w_from / V), round(w_to / V)) * V + V / 2
    c = 0.5 * (w_from + w_to) if centre is None else centre
    ws, zs = [], []
    for wk in w:
        top = top_m - slope * abs(wk - c)
        lev = np.arange(round(base_m / V), round(top / V)) + 1
        ws.append(np.full(lev.size, wk))
        zs.append(lev * V)
    return np.concatenate(ws), np.concatenate(zs)


def _row(*humps):
    w = np.concatenate([h[0] for h in humps])
    z = np.concatenate([h[1] for h in humps])
    return w, z


def test_a_vase_rim_beyond_the_apex_window_is_the_trees_own_top():
    # three trees 5 m apart; the first one's highest scaffold stands 1.7 m off its trunk,
    # beyond the apex window (0.3 spacings = 1.5 m); empty gaps between the crowns
    p = InventoryParams()
    tree_v = np.array([0.0, 5.0, 10.0])
    w, z = _row(_hump(-1.2, 1.6, 2.6), _hump(1.6, 1.9, 3.0),           # tree 0 and its rim
                _hump(3.4, 6.6, 2.8, slope=0.2, centre=5.0),         # tree 1: round, 2.8 m
                _hump(8.6, 11.4, 3.2, slope=0.2, centre=10.0))       # tree 2: round, 3.2 m
    window = p.height_window_fraction * 5.0
    lo, hi = _crown_reach(tree_v, w, z, V, window, p)
    # each pair split in its empty gap, nearest the middle: 2.5 m and 7.5 m
    assert hi[0] == lo[1] and hi[1] == lo[2]
    assert abs(hi[0] - 2.5) <= V and abs(hi[1] - 7.5) <= V
    assert lo[0] == -hi[0] and hi[2] - 10.0 == 10.0 - lo[2]  # the ends reach as far out
    # the window alone misses the rim; with the crown's reach the top is the rim's, 3.0 m
    near = np.abs(w - tree_v[np.clip(np.round(w / 5.0).astype(int), 0, 2)]) <= window
    top = np.full(3, -np.inf)
    np.maximum.at(top, np.clip(np.round(w / 5.0).astype(int), 0, 2)[near], z[near])
    assert top[0] == 2.6
    out = _tops_with_reach(tree_v, w, z, top, np.zeros(3, bool), lo, hi, window)
    np.testing.assert_allclose(out, [3.0, 2.8, 3.2])
    # an empty planting position or a tree with a branch over it is left as it was
    out = _tops_with_reach(tree_v, w, z, top, np.array([True, False, False]), lo, hi, window)
    assert out[0] == 2.6


def test_crowns_that_touch_keep_the_apex_window():
    # spindles 1 m apart whose crowns merge into one hedge (no dip of apex_dip_m between)
    p = InventoryParams()
    tree_v = np.array([0.0, 1.0, 2.0])
    w, z = _row(_hump(-0.5, 2.5, 3.3, slope=0.15, centre=1.0))
    lo, hi = _crown_reach(tree_v, w, z, V, 0.3, p)
    np.testing.assert_allclose(hi - tree_v, 0.3)
    np.testing.assert_allclose(tree_v - lo, 0.3)


def test_no_overhang_is_cut_across_an_empty_gap():
    # tree 0's own rim is the highest slice at its window's end, towards a taller tree 1 5 m
    # away across an empty gap: without the crown's reach the rim was cut off as a branch
    p = InventoryParams()
    tree_v = np.array([0.0, 5.0])
    w, z = _row(_hump(-1.2, 1.2, 2.5), _hump(1.2, 1.5, 3.0), _hump(3.6, 6.4, 3.4))
    window = 1.5
    cell = (w > 2.5).astype(np.int64)
    near = np.abs(w - tree_v[cell]) <= window
    top = np.array([3.0, 3.4])
    miss = np.zeros(2, bool)
    cut = _tops_without_overhang(cell[near], tree_v, w[near], z[near], V, top, miss, window, p)
    assert cut[0] < 2.6  # the old behaviour: the tree's own rim taken for a branch
    lo, hi = _crown_reach(tree_v, w, z, V, window, p)
    kept = _tops_without_overhang(cell[near], tree_v, w[near], z[near], V, top, miss, window, p,
                                  reach=(lo, hi))
    np.testing.assert_allclose(kept, top)


def _spindle_with_branch_on_its_apex(apex_lev=32):
    """Voxels (u, w, ztop) of a short spindle at w = 0 (apex 3.2 m over its trunk column)
    and a taller neighbour's branch (3.3-3.6 m, along w from -0.1 to 0.3) resting on that
    apex: in the trunk column no empty level between them, elsewhere an empty gap."""
    us, ws, zs = [], [], []
    for iu in (-1, 0, 1):
        for iw in range(-3, 3):
            u, w = (iu + 0.5) * V, (iw + 0.5) * V
            d = max(abs(iu + 0.5) - 0.5, abs(iw + 0.5) - 0.5)  # 0 in the trunk column
            top = apex_lev if d == 0 and iu == 0 else min(30, apex_lev) - 2 * int(d)
            lev = np.arange(15, top + 1)
            if -1 <= iw <= 2:
                lev = np.r_[lev, np.arange(33, 37)]  # the branch
            us.append(np.full(lev.size, u))
            ws.append(np.full(lev.size, w))
            zs.append(lev * V)
    return np.concatenate(us), np.concatenate(ws), np.concatenate(zs)


def test_a_branch_resting_on_the_apex_is_left_out():
    p = InventoryParams()
    u, w, z = _spindle_with_branch_on_its_apex()
    tree_v = np.array([-1.0, 0.0, 1.0])
    cell = np.ones(w.size, np.int64)
    top = np.array([3.3, z.max(), 3.7])  # the right neighbour is the taller one
    out = _tops_without_branches(cell, tree_v, u, w, z, V, top, np.zeros(3, bool), p)
    assert out[1] == 3.2  # the apex under the branch
    assert out[0] == top[0] and out[2] == top[2]
    # with no taller neighbour on the branch's side it is the tree's own top
    top2 = np.array([3.3, z.max(), 3.4])
    out = _tops_without_branches(cell, tree_v, u, w, z, V, top2, np.zeros(3, bool), p)
    assert out[1] == z.max()


def test_a_branch_going_on_past_the_window_is_left_out():
    # the branch floats 0.2 m over the apex everywhere, but its part inside the apex window
    # (it goes on past the window's end) is centred under branch_min_offset_m off the trunk
    p = InventoryParams()
    u, w, z = _spindle_with_branch_on_its_apex(apex_lev=31)
    tree_v = np.array([-1.0, 0.0, 1.0])
    cell = np.ones(w.size, np.int64)
    top = np.array([3.3, z.max(), 3.7])
    out = _tops_without_branches(cell, tree_v, u, w, z, V, top, np.zeros(3, bool), p)
    assert out[1] == 3.1
    # across a dip of the canopy towards that neighbour (crowns standing apart) it is no
    # branch of that neighbour's: the tree's own floating dome stays
    reach = (tree_v - 0.3, tree_v + np.array([0.3, 0.8, 0.3]))
    out = _tops_without_branches(cell, tree_v, u, w, z, V, top, np.zeros(3, bool), p,
                                 reach=reach)
    assert out[1] == z.max()


def test_a_branch_column_with_nothing_under_it_is_part_of_the_branch():
    # the branch of the taller right neighbour goes on past the short tree's crown: in the
    # window's last column it stands alone at its levels, no crown below it in the cell (not
    # floating over anything); it is the branch's end, not the tree's top
    p = InventoryParams()
    u, w, z = _spindle_with_branch_on_its_apex()
    lev = np.arange(33, 37)
    u = np.r_[u, np.full(lev.size, 0.5 * V)]
    w = np.r_[w, np.full(lev.size, 3.5 * V)]
    z = np.r_[z, lev * V]
    tree_v = np.array([-1.0, 0.0, 1.0])
    cell = np.ones(w.size, np.int64)
    top = np.array([3.3, z.max(), 3.7])
    out = _tops_without_branches(cell, tree_v, u, w, z, V, top, np.zeros(3, bool), p)
    assert out[1] == 3.2  # the apex under the branch (was the branch's end, 3.6 m)
    # a column of the tree's own crown reaching down from those levels is no branch's end
    lev2 = np.arange(15, 37)
    u2 = np.r_[u, np.full(lev2.size, 0.5 * V)]
    w2 = np.r_[w, np.full(lev2.size, -3.5 * V)]
    z2 = np.r_[z, lev2 * V]
    out = _tops_without_branches(np.ones(w2.size, np.int64), tree_v, u2, w2, z2, V, top,
                                 np.zeros(3, bool), p)
    assert out[1] == 3.6


@pytest.mark.parametrize("leader_top_lev", [33, 34, 35])
def test_a_leader_leaning_away_from_the_taller_neighbour_is_the_trees_own_top(leader_top_lev):
    # the taller right neighbour's branch over the short tree's apex, as above, and the
    # tree's own leader leaning out to the left (away from that neighbour): in the window its
    # top stands alone from the branch's lowest level up, nothing under it in the cell, on
    # the far side of the trunk from the branch. It is the tree's top, not the branch's end;
    # nor does it make the branch, which rests on the apex, any less touching there
    p = InventoryParams()
    u, w, z = _spindle_with_branch_on_its_apex()
    lev = np.arange(33, leader_top_lev + 1)
    u = np.r_[u, np.full(lev.size, 0.5 * V)]
    w = np.r_[w, np.full(lev.size, -3.5 * V)]
    z = np.r_[z, lev * V]
    tree_v = np.array([-1.0, 0.0, 1.0])
    top = np.array([3.3, 3.6, 3.7])
    out = _tops_without_branches(np.ones(w.size, np.int64), tree_v, u, w, z, V, top,
                                 np.zeros(3, bool), p)
    assert out[1] == pytest.approx(leader_top_lev * V, abs=1e-9)  # was 3.2 m, the apex
