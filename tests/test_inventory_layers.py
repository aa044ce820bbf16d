"""Thick trunks placed in their own voxel layers, not in a fixed band that a crown's skirt or
a weed at the trunk's foot reaches into (inventory._trunk_layer_centres)."""

from __future__ import annotations

import math

import numpy as np
from _synth_inventory import disc_footprint

from orchardmap.inventory import InventoryParams, _ring_centres, _trunk_layer_centres, _trunk_layers

V_M = 0.1


def _disc_layer(axis_uv, h_m, radius_m=0.1):
    """One voxel layer (0.1 m columns) of a solid trunk of ``radius_m`` at ``axis_uv``: each
    voxel's solidity is the share of its footprint the trunk fills. ``(u, w, h, s)``."""
    cu, cw, fill = disc_footprint(axis_uv, radius_m, V_M)
    return cu, cw, np.full(cu.size, h_m), fill


def _side_layer(h_m, u_lo, u_hi, solidity):
    """A porous layer (a crown's skirt, a weed) filling the columns with centres between
    ``u_lo`` and ``u_hi`` across, within 0.3 m along: ``(u, w, h, s)``."""
    g = np.arange(-0.45, 0.46, V_M) + 0.05
    cu, cw = [a.ravel() for a in np.meshgrid(g, g, indexing="ij")]
    keep = (cu >= u_lo) & (cu <= u_hi) & (np.abs(cw) <= 0.3)
    return cu[keep], cw[keep], np.full(keep.sum(), h_m), np.full(keep.sum(), solidity)


def _scene(parts):
    u, w, h, s = (np.concatenate([q[k] for q in parts]) for k in range(4))
    lev = np.floor(h / V_M).astype(np.int64)
    return u, w, h, s, lev


def _old_and_new(axis, parts, start=(0.0, 0.0)):
    p = InventoryParams()
    u, w, h, s, lev = _scene(parts)
    tu, tv = np.array([start[0]]), np.array([start[1]])
    ou, ov, _, _ = _ring_centres(tu, tv, u, w, h, s, p, min_fraction=p.ring_solid_min_fraction)
    nu, nv = _trunk_layer_centres(ou, ov, u, w, h, s, lev, p, voxel_m=V_M)
    return (math.hypot(ou[0] - axis[0], ov[0] - axis[1]),
            math.hypot(nu[0] - axis[0], nv[0] - axis[1]))


def test_skirt_in_the_ring_band_does_not_draw_the_trunk():
    """A low round crown's skirt in the ring band's top layer (0.35 m, on the side towards
    one alley, the trunk hidden behind it): the band's ring is drawn towards it, the trunk's
    own layers below it are not."""
    axis = (0.02, -0.01)
    parts = [_disc_layer(axis, 0.15), _disc_layer(axis, 0.25),
             _side_layer(0.35, 0.1, 0.3, 0.45)]
    old, new = _old_and_new(axis, parts)
    assert old > 0.03
    assert new < 0.01


def test_weed_at_the_trunks_foot_is_left_below_its_layers():
    """A weed filling the lowest layer beside the trunk (0.15 m): the trunk's layers are
    those above it, up to the crown's skirt (0.65 m), which the band does not reach."""
    axis = (-0.03, 0.02)
    parts = [_disc_layer(axis, 0.15), _side_layer(0.15, -0.35, -0.15, 0.5),
             _side_layer(0.25, -0.35, -0.15, 0.5)]
    parts += [_disc_layer(axis, h) for h in (0.25, 0.35, 0.45, 0.55)]
    parts += [_side_layer(0.65, -0.3, 0.3, 0.4)]
    old, new = _old_and_new(axis, parts)
    assert old > 0.03
    assert new < 0.015


def test_trunk_layers_run_from_the_lowest_clean_one_to_the_skirt():
    p = InventoryParams()
    axis = (0.0, 0.0)
    parts = [_disc_layer(axis, 0.05 + 0.1 * k) for k in range(1, 6)]  # 0.15-0.55 m
    parts[0] = (*parts[0][:3], parts[0][3] * 0.2)  # a faint foot in the grass
    parts += [_side_layer(0.35 + 0.001, 0.15, 0.25, 0.05)]  # a little weed: still clean
    parts += [_side_layer(0.65, -0.3, 0.3, 0.4), _disc_layer(axis, 0.75)]  # skirt, trunk above
    u, w, h, s, lev = _scene(parts)
    r = np.hypot(u - axis[0], w - axis[1])
    near = r <= p.ring_radius_m
    own = _trunk_layers(r[near], lev[near], h[near], s[near], p, p.column_band_m[1])
    kept = np.unique(lev[near][own])
    assert kept.tolist() == [2, 3, 4, 5]  # 0.25-0.55 m: not the faint foot, not from the skirt up
    # no layer of its own (all in the skirt): nothing kept, the ring stays as it was
    sk = _scene([_side_layer(0.15, -0.3, 0.3, 0.4), _side_layer(0.25, -0.3, 0.3, 0.4)])
    r2 = np.hypot(sk[0], sk[1])
    assert not _trunk_layers(r2, sk[4], sk[2], sk[3], p, p.column_band_m[1]).any()
    tu, tv = _trunk_layer_centres(np.array([0.01]), np.array([0.0]), *sk[:4], sk[4], p,
                                  voxel_m=V_M)
    assert (tu[0], tv[0]) == (0.01, 0.0)


def test_coarse_maps_leave_the_rings_as_they_were():
    """On voxels coarser than COARSE_FOR_TRUNKS_M the trunk's core holds one column at most:
    the rings stay where the band put them (the same scene moves them at 0.1 m)."""
    p = InventoryParams()
    axis = (0.02, -0.01)
    u, w, h, s, lev = _scene([_disc_layer(axis, 0.15), _disc_layer(axis, 0.25),
                              _side_layer(0.35, 0.1, 0.3, 0.45)])
    ou, ov, _, _ = _ring_centres(np.array([0.0]), np.array([0.0]), u, w, h, s, p,
                                 min_fraction=p.ring_solid_min_fraction)
    fine = _trunk_layer_centres(ou, ov, u, w, h, s, lev, p, voxel_m=V_M)
    coarse = _trunk_layer_centres(ou, ov, u, w, h, s, lev, p, voxel_m=0.25)
    assert abs(fine[0][0] - ou[0]) > 0.02
    assert (coarse[0][0], coarse[1][0]) == (ou[0], ov[0])


def test_ring_drawn_into_weeds_finds_the_trunks_layers_beside_it():
    """Weeds on one side of a thick trunk (0.15-0.35 m, solidity 0.35), as solid summed over
    the ring band as the trunk's faces, draw the ring's centre 12 cm towards them (vase 200's
    first tree): round that centre no layer has the trunk's shape (its far face is out of the
    core), and the step used to leave it there. The columns near it are tried as the centre
    and the trunk's own layers found round its axis."""
    p = InventoryParams()
    axis = (0.0, 0.0)
    parts = [_disc_layer(axis, 0.05 + 0.1 * k) for k in range(1, 6)]  # 0.15-0.55 m
    parts += [_side_layer(h, 0.15, 0.35, 0.35) for h in (0.15, 0.25, 0.35)]
    parts += [_side_layer(0.65, -0.3, 0.3, 0.4)]  # the crown's skirt
    u, w, h, s, lev = _scene(parts)
    ou, ov, _, _ = _ring_centres(np.array([0.05]), np.array([0.0]), u, w, h, s, p,
                                 min_fraction=p.ring_solid_min_fraction)
    assert math.hypot(ou[0] - axis[0], ov[0] - axis[1]) > 0.1
    r = np.hypot(u - ou[0], w - ov[0])
    near = r <= p.ring_radius_m
    assert not _trunk_layers(r[near], lev[near], h[near], s[near], p, p.column_band_m[1]).any()
    nu, nv = _trunk_layer_centres(ou, ov, u, w, h, s, lev, p, voxel_m=V_M)
    assert math.hypot(nu[0] - axis[0], nv[0] - axis[1]) < 0.05

