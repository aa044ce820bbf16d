"""The orchard inventory from a voxel map alone: blocks, rows, trees, gaps.

Everything is found from the map's occupied voxels (no field sheet):

1. **Ground**: the map's terrain (``VoxelMap.ground_z_at`` where the map has one); otherwise
   a lower envelope of the lowest non-ground returns in 1 m cells, lowered by the build's
   ground-split threshold (the returns that close to the ground were split off as ground).
2. **Blocks**: occupied columns above ``crown_min_m`` on a 1 m grid, grown by
   ``block_join_m``, fall into connected parts; each part is a block with its own bearing
   (the projection direction whose across-row profile is sharpest, refined by the trunks).
3. **Rows**: peaks of the across-row profile of the low band (``row_band_m``: trunks,
   the crowns' lowest parts), the canopy's where that band is empty.
4. **Trunks**: in each row, the height band between the weeds and the crowns where the row is
   thinnest (``trunk_band_m`` windows tried, the one with the fewest occupied along-row bins),
   peaks of the along-row occupancy of that band. A tree is found by its trunk, never by its
   crown's apex, so hedgerows whose crowns touch and crowns whose top is off the trunk work.
   The planting spacing is the median trunk spacing; a gap of about ``k`` spacings holds
   ``k − 1`` missing trees (empty planting positions). Thick trunks (a vase's, a citrus's:
   rings of ``ring_min_columns`` voxel columns or more in the lowest ``ring_band_m``) are
   placed at their rings' centres (:func:`_ring_centres`), then in their own voxel layers
   where the map is fine enough (:func:`_trunk_layer_centres`), or at their solid columns where
   those bases line up straighter (:func:`_straighter_bases`: thin trunks in weeds); a find
   with no voxel at all near it down by the ground (``grounded_band_m``) is no tree.
5. **Row lines**: a total-least-squares line through each row's trunks; the block bearing is
   the direction all its rows share, fitted by total least squares of every row at once (one
   angle, an offset per row, trunks off their row's line left out):
   :func:`common_direction`; once the trees are all placed (those found under their crowns,
   finds moved back onto their row's lattice), fitted again through every tree reported.
6. **Per tree**: height above the ground at the trunk (the highest voxel top in the tree's
   cell: half-way to each neighbour along the row and ``crown_half_width_m`` across), crown
   width across and length along the row (extent of the cell's crown voxels), volume (occupied
   crown voxels × voxel volume), plant area (``Σ PAD·voxel volume`` where the map has
   ray sums), ``small`` (height below ``small_fraction`` of the row's median).

Frames: ``x_m, y_m`` are the map's row frame (docs/architecture.md); ``e_m, n_m`` ENU at the
map's origin; bearings clockwise from true north in degrees, folded to [0°, 180°).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from orchardmap.errors import InputError

__all__ = ["InventoryParams", "Inventory", "Block", "common_direction", "find_inventory",
           "map_ground_z", "match_trees"]

log = logging.getLogger(__name__)


#: voxels coarser than this (m) do not show trunks one by one (find_inventory says so)
COARSE_FOR_TRUNKS_M = 0.15


@dataclass
class InventoryParams:
    """Tunables of :func:`find_inventory` (metres, degrees)."""

    crown_min_m: float = 0.8
    crown_max_m: float = 6.0
    block_join_m: float = 3.0
    block_min_area_m2: float = 4.0
    row_min_separation_m: float = 1.2
    row_min_trees: int = 2
    row_band_m: tuple[float, float] = (0.2, 0.8)
    trunk_half_width_m: float = 0.3
    trunk_band_m: float = 0.3
    trunk_band_range_m: tuple[float, float] = (0.15, 1.3)
    trunk_band_weeds_m: float = 0.3
    trunk_band_max_fill: float = 0.5
    trunk_peak_separation_m: float = 0.2
    trunk_min_separation_m: float = 0.45
    crown_half_width_m: float = 1.5
    gap_factor: float = 1.55
    min_spacing_fraction: float = 0.6
    min_level_fraction: float = 0.5
    crown_reach_m: float = 0.3
    crown_check_from_m: float = 0.55
    lattice_tolerance: float = 0.3
    crown_mass_fraction: float = 0.25
    small_fraction: float = 0.6
    branch_max_thickness_m: float = 0.6
    height_window_fraction: float = 0.3
    apex_dip_m: float = 0.3
    branch_min_offset_m: float = 0.15
    branch_touch_fraction: float = 0.2
    overhang_step_m: float = 0.25
    bearing_step_deg: float = 0.05
    bearing_repeat_deg: float = 0.1
    trunk_refine_m: float = 0.25
    crown_period_factor: float = 1.25
    crown_period_prominence: float = 0.3
    trunk_refine_fraction: float = 0.2
    ring_band_m: tuple[float, float] = (0.05, 0.4)
    ring_radius_m: float = 0.25
    ring_min_fraction: float = 0.3
    ring_max_shift_m: float = 0.2
    ring_min_columns: float = 5.0
    ring_solid_min_fraction: float = 0.2
    ring_min_side_fraction: float = 0.2
    ring_side_radius_m: float = 0.2
    ring_side_gap_m: float = 0.03
    ring_core_m: float = 0.15
    ring_layer_max_outer: float = 0.5
    ring_layer_min_core: float = 0.5
    grounded_radius_m: float = 0.15
    grounded_band_m: tuple[float, float] = (0.05, 0.3)
    recentre_min_dev: float = 0.2
    column_band_m: tuple[float, float] = (0.05, 1.0)
    column_half_along_m: float = 0.2
    column_half_across_m: float = 0.25
    column_prominence: float = 2.0
    column_min_layers: int = 3
    column_max_shift_m: float = 0.15
    column_search_along_m: float = 0.4
    column_search_fraction: float = 0.3
    column_unbroken_band_m: tuple[float, float] = (0.3, 0.6)
    column_min_solidity: float = 0.08

    def __post_init__(self):
        band = tuple(self.column_unbroken_band_m)
        if len(band) != 2 or not self.column_band_m[0] <= band[0] < band[1] \
                <= self.column_band_m[1]:
            raise ValueError(f"column_unbroken_band_m {self.column_unbroken_band_m} must be a "
                             f"band within column_band_m {self.column_band_m}")


@dataclass
class Block:
    """One block: rows at one bearing. ``u`` across, ``v`` along the rows (ENU rotated)."""

    block_id: int
    bearing_deg: float
    row_spacing_m: float
    plant_spacing_m: float
    rows: list[dict] = field(default_factory=list)
    #: the bearing the trees were chosen in (the trunk band's centres); ``bearing_deg`` is
    #: the rows' own, from the refined trunk bases
    frame_bearing_deg: float = math.nan


@dataclass
class Inventory:
    """Trees, rows and gaps found in a map (columns as numpy arrays) and what was said."""

    trees: dict[str, np.ndarray]
    rows: list[dict]
    gaps: list[dict]
    blocks: list[Block]
    messages: list[str]
    origin: dict
    map_row_angle_deg: float
    ground_source: str

    @property
    def n_trees(self) -> int:
        return int(np.count_nonzero(~self.trees["missing"])) if len(self.trees["tree_id"]) else 0

    def summary(self) -> dict:
        return {
            "trees": self.n_trees,
            "missing": int(np.count_nonzero(self.trees["missing"])),
            "small": int(np.count_nonzero(self.trees["small"])),
            "rows": len(self.rows),
            "blocks": [{"block": b.block_id, "bearing_deg": round(b.bearing_deg, 4),
                        "row_spacing_m": round(b.row_spacing_m, 3),
                        "plant_spacing_m": round(b.plant_spacing_m, 3), "rows": len(b.rows)}
                       for b in self.blocks],
            "ground_source": self.ground_source,
            "messages": list(self.messages),
        }


TREE_COLUMNS = ("tree_id", "row", "block", "lat", "lon", "x", "y", "e", "n", "height_m",
                "crown_width_m", "crown_length_m", "volume_m3", "plant_area_m2", "missing",
                "small")


# --------------------------------------------------------------------------- ground


def map_ground_z(vmap):
    """A function ``(x_row, y_row) -> z_row`` of the ground under the map, and its source.

    Uses the map's own terrain (``VoxelMap.ground_z_at``) where the map has one (filled from
    the lower envelope where the terrain grid does not reach); otherwise the lower envelope
    described in the module docstring.
    """
    envelope = _envelope_ground(vmap)
    fn = getattr(vmap, "ground_z_at", None)
    if fn is None or getattr(vmap, "terrain", None) is None:
        return envelope, "lowest returns"

    def ground(x, y):
        z = np.asarray(fn(x, y), np.float64)
        bad = ~np.isfinite(z)
        if np.any(bad):
            z = np.where(bad, envelope(x, y), z)
        return z

    return ground, "map terrain"


def _envelope_ground(vmap, cell_m: float = 1.0, window: int = 2):
    from scipy.interpolate import RegularGridInterpolator
    from scipy.ndimage import distance_transform_edt, minimum_filter, uniform_filter

    v = vmap.voxel_m
    zmin = np.asarray(vmap.z_min_m, np.float64)
    thr = float(((vmap.config or {}).get("ground") or {}).get("distance_threshold_m", 0.2))
    if zmin.size == 0:
        return lambda x, y: np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape)
    x = (np.asarray(vmap.i) + 0.5) * v
    y = (np.asarray(vmap.j) + 0.5) * v
    x0, y0 = x.min() - cell_m, y.min() - cell_m
    ci = ((x - x0) // cell_m).astype(np.int64)
    cj = ((y - y0) // cell_m).astype(np.int64)
    nx, ny = ci.max() + 2, cj.max() + 2
    grid = np.full((nx, ny), np.inf)
    np.minimum.at(grid, (ci, cj), zmin)
    env = minimum_filter(grid, size=2 * window + 1, mode="nearest")
    empty = ~np.isfinite(env)
    if empty.all():
        env[:] = 0.0
    elif empty.any():
        idx = distance_transform_edt(empty, return_distances=False, return_indices=True)
        env = env[tuple(idx)]
    # the minimum filter follows the lowest cell; a mean over the same window smooths it
    env = uniform_filter(env, size=2 * window + 1, mode="nearest") - thr
    gx = x0 + (np.arange(nx) + 0.5) * cell_m
    gy = y0 + (np.arange(ny) + 0.5) * cell_m
    interp = RegularGridInterpolator((gx, gy), env, bounds_error=False, fill_value=None)

    def ground(xq, yq):
        xq, yq = np.broadcast_arrays(np.asarray(xq, np.float64), np.asarray(yq, np.float64))
        return interp(np.column_stack([xq.ravel(), yq.ravel()])).reshape(xq.shape)

    return ground


# --------------------------------------------------------------------------- helpers


def _fold180(a):
    return np.mod(a, 180.0)


def _rotate(e, n, bearing_deg):
    """ENU → (u across, v along) for rows at ``bearing_deg`` (the row frame's formula)."""
    t = math.radians(bearing_deg)
    c, s = math.cos(t), math.sin(t)
    return e * c - n * s, e * s + n * c


def _unrotate(u, v, bearing_deg):
    t = math.radians(bearing_deg)
    c, s = math.cos(t), math.sin(t)
    return u * c + v * s, -u * s + v * c


def _smooth(h, sigma_bins):
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(h.astype(np.float64), sigma_bins, mode="constant")


def _profile_sharpness(u, w, bin_m=0.1):
    lo = u.min()
    b = ((u - lo) / bin_m).astype(np.int64)
    h = np.bincount(b, weights=w)
    return float(np.sum(h * h))


def _best_bearing(e, n, w, start_deg=None):
    """Bearing whose across-row profile of (e, n) columns is sharpest (degrees, [0, 180))."""
    if start_deg is None:
        cand = np.arange(0.0, 180.0, 1.0)
    else:
        cand = start_deg + np.arange(-3.0, 3.01, 0.5)
    score = [_profile_sharpness(_rotate(e, n, a)[0], w) for a in cand]
    best = float(cand[int(np.argmax(score))])
    for step in (0.2, 0.05):
        cand = best + np.arange(-4, 5) * step
        score = [_profile_sharpness(_rotate(e, n, a)[0], w) for a in cand]
        best = float(cand[int(np.argmax(score))])
    return float(_fold180(best))


def _tls_line(u, v):
    """Total-least-squares line through points: (centre_u, centre_v, angle of the direction
    from +v towards +u, radians)."""
    cu, cv = u.mean(), v.mean()
    m = np.cov(np.vstack([u - cu, v - cv])) if u.size > 1 else np.eye(2)
    w, vec = np.linalg.eigh(m)
    du, dv = vec[:, int(np.argmax(w))]
    if dv < 0:
        du, dv = -du, -dv
    return cu, cv, math.atan2(du, dv)


# --------------------------------------------------------------------------- main


def find_inventory(vmap, params: InventoryParams | None = None, ground_fn=None,
                   ground_source: str | None = None) -> Inventory:
    """Find blocks, rows, trees and gaps in a :class:`~orchardmap.voxels.VoxelMap`.

    Returns an :class:`Inventory`; a bare field or a map too small for rows gives empty tables
    and a message saying so (never an exception for an empty orchard).
    """
    from orchardmap.geo.frames import enu2geodetic, row2enu

    p = params or InventoryParams()
    if vmap.origin is None:
        raise InputError("voxel map has no origin; cannot place trees")
    if ground_fn is None:
        ground_fn, ground_source = map_ground_z(vmap)
    v = float(vmap.voxel_m)
    xr = (np.asarray(vmap.i, np.float64) + 0.5) * v
    yr = (np.asarray(vmap.j, np.float64) + 0.5) * v
    z_top = (np.asarray(vmap.k, np.float64) + 1.0) * v
    z_mid = (np.asarray(vmap.k, np.float64) + 0.5) * v
    zmax = np.asarray(vmap.z_max_m, np.float64) if len(vmap) else np.zeros(0)
    z_top = np.minimum(z_top, zmax + 0.0) if zmax.size else z_top
    gz = ground_fn(xr, yr) if xr.size else np.zeros(0)
    counts = np.asarray(vmap.count, np.float64)
    hz = z_mid - gz
    e, n, _ = row2enu(xr, yr, z_mid, vmap.row_angle_deg)
    e = np.asarray(e, np.float64)
    n = np.asarray(n, np.float64)
    density = _plant_area_density(vmap, xr, yr, z_mid)
    solid = _solidity(vmap)
    messages: list[str] = []
    if v > COARSE_FOR_TRUNKS_M:
        # trunks 5-15 cm thick are one voxel column at 0.1 m; at 0.25 m and coarser a trunk
        # and the weeds and skirt around it fall in the same voxels, and rows may not be found
        messages.append(f"this map's voxels are {v:g} m: trees are found by their trunks, which "
                        f"need voxels of {COARSE_FOR_TRUNKS_M:g} m or finer; build a 0.1 m map "
                        "for the inventory (orchardmap build ... --voxel 0.1)")
    blocks: list[Block] = []
    trees: list[dict] = []
    rows_out: list[dict] = []
    gaps: list[dict] = []

    canopy = (hz >= p.crown_min_m) & (hz <= p.crown_max_m)
    labels = _block_labels(e[canopy], n[canopy], p)
    n_blocks = int(labels.max()) + 1 if labels.size else 0
    if n_blocks == 0:
        messages.append("no trees: the map holds no canopy above "
                        f"{p.crown_min_m:.1f} m (a bare field)")
    ce, cn = e[canopy], n[canopy]
    for b in range(n_blocks):
        sel = labels == b
        be, bn = ce[sel], cn[sel]
        bearing = _best_bearing(be, bn, np.ones(be.size), start_deg=None)
        # every voxel (trunks too) near this block's canopy belongs to it
        lo_e, hi_e = be.min() - 1.0, be.max() + 1.0
        lo_n, hi_n = bn.min() - 1.0, bn.max() + 1.0
        inb = (e >= lo_e) & (e <= hi_e) & (n >= lo_n) & (n <= hi_n)
        if n_blocks > 1:
            # a voxel of the box goes to the block whose canopy is nearest
            from scipy.spatial import cKDTree

            kd = cKDTree(np.column_stack([ce, cn]))
            _, near = kd.query(np.column_stack([e[inb], n[inb]]))
            own = labels[near] == b
            idx_b = np.flatnonzero(inb)[own]
        else:
            idx_b = np.flatnonzero(inb)
        # the canopy's profile gives the bearing to a few tenths of a degree where crowns
        # spread wide (a vase's scaffolds), and rows looked for in a frame that far off are
        # smeared across their trunk windows: the block is analysed again in the bearing its
        # trunks give until that changes by less than bearing_repeat_deg
        said: list[str] = []
        blk = None
        for _ in range(3):
            said = []
            nxt = _analyse_block(b, bearing, idx_b, e, n, hz, z_top, counts, ground_fn,
                                 float(vmap.row_angle_deg), density, v, p, said, solid=solid,
                                 pulses=getattr(vmap, "pulses", None),
                                 layer=np.asarray(vmap.k) if len(vmap) else None)
            if nxt is None:
                break
            blk = nxt
            frame = blk[0].frame_bearing_deg
            frame = blk[0].bearing_deg if not math.isfinite(frame) else frame
            turn = abs(((frame - bearing) + 90.0) % 180.0 - 90.0)
            if turn < p.bearing_repeat_deg:
                break
            bearing = frame
        messages.extend(said)
        if blk is None:
            continue
        block, btrees, bgaps = blk
        off = len(rows_out)
        for item in (*btrees, *bgaps, *block.rows):
            item["row"] = off + item.pop("_row_local", item.get("row_local"))
        blocks.append(block)
        trees.extend(btrees)
        gaps.extend(bgaps)
        rows_out.extend(block.rows)
    if len(blocks) > 1:
        messages.append(f"the map holds {len(blocks)} blocks at bearings "
                        + ", ".join(f"{b.bearing_deg:.2f}°" for b in blocks)
                        + "; each is handled on its own")

    # number trees and rows in one sequence over all blocks
    cols = {c: [] for c in TREE_COLUMNS}
    for tid, t in enumerate(trees, start=1):
        t["tree_id"] = tid
        for c in TREE_COLUMNS:
            cols[c].append(t.get(c, math.nan))
    out = {c: np.asarray(cols[c]) for c in TREE_COLUMNS}
    if len(trees) == 0:
        out = {c: np.zeros(0, np.float64) for c in TREE_COLUMNS}
        for c in ("tree_id", "row", "block"):
            out[c] = np.zeros(0, np.int64)
        out["missing"] = np.zeros(0, bool)
        out["small"] = np.zeros(0, bool)
    else:
        for c in ("tree_id", "row", "block"):
            out[c] = out[c].astype(np.int64)
        out["missing"] = out["missing"].astype(bool)
        out["small"] = out["small"].astype(bool)
        o = vmap.origin
        lat, lon, _ = enu2geodetic(out["e"], out["n"], np.zeros(len(trees)), o["lat"], o["lon"],
                                   o["h"])
        out["lat"] = np.asarray(lat, np.float64)
        out["lon"] = np.asarray(lon, np.float64)
    for r in rows_out:
        o = vmap.origin
        lat, lon, _ = enu2geodetic(np.array(r["end_e"]), np.array(r["end_n"]), np.zeros(2),
                                   o["lat"], o["lon"], o["h"])
        r["end_lat"] = [float(a) for a in lat]
        r["end_lon"] = [float(a) for a in lon]
    for g in gaps:
        o = vmap.origin
        lat, lon, _ = enu2geodetic(g["e"], g["n"], 0.0, o["lat"], o["lon"], o["h"])
        g["lat"], g["lon"] = float(lat), float(lon)
    if n_blocks and not trees:
        messages.append("no rows: the canopy forms no row with at least "
                        f"{p.row_min_trees} trunks")
    return Inventory(out, rows_out, gaps, blocks, messages, dict(vmap.origin),
                     float(vmap.row_angle_deg), ground_source or "given")


def _plant_area_density(vmap, x, y, z):
    """Plant area density (m²/m³) at the voxel centres where the map has ray sums (0 where
    unobserved), else None."""
    if not getattr(vmap, "has_rays", False) or not hasattr(vmap, "pad_at"):
        return None
    pad = np.asarray(vmap.pad_at(x, y, z), np.float64)
    return np.where(np.isfinite(pad), pad, 0.0)


def _block_labels(e, n, p: InventoryParams) -> np.ndarray:
    """Connected parts of the canopy on a 1 m grid grown by ``block_join_m`` (label per
    point, −1 for parts smaller than ``block_min_area_m2``)."""
    from scipy.ndimage import binary_dilation, label

    if e.size == 0:
        return np.zeros(0, np.int64)
    cell = 1.0
    e0, n0 = e.min() - p.block_join_m - 1, n.min() - p.block_join_m - 1
    ci = ((e - e0) // cell).astype(np.int64)
    cj = ((n - n0) // cell).astype(np.int64)
    grid = np.zeros((ci.max() + int(p.block_join_m) + 3, cj.max() + int(p.block_join_m) + 3),
                    bool)
    grid[ci, cj] = True
    r = int(math.ceil(p.block_join_m / cell / 2))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    grown = binary_dilation(grid, structure=(xx * xx + yy * yy) <= r * r)
    lab, nlab = label(grown)
    pt = lab[ci, cj] - 1
    area = np.bincount(lab[grid], minlength=nlab + 1)[1:] * cell * cell
    keep = np.flatnonzero(area >= p.block_min_area_m2)
    remap = np.full(nlab, -1, np.int64)
    remap[keep] = np.arange(keep.size)
    return np.where(pt >= 0, remap[pt], -1)


def find_peaks(h: np.ndarray, distance: int = 1, height: float = 0.0):
    """Indices of local maxima of ``h`` at least ``height`` high, the highest first kept when
    two lie closer than ``distance`` bins (sorted; scipy.signal's rule, without its import
    cost). Returns ``(indices, {})``."""
    h = np.asarray(h, np.float64)
    if h.size < 3:
        return np.zeros(0, np.int64), {}
    mid = h[1:-1]
    # plateaus: the first bin of a run of equal values that rises and then falls
    cand = np.flatnonzero((mid > h[:-2]) & (mid >= h[2:]) & (mid >= height)) + 1
    keep = np.zeros(cand.size, bool)
    taken: list[int] = []
    for c in cand[np.argsort(-h[cand], kind="stable")]:  # a few dozen peaks per profile
        if all(abs(c - t) >= distance for t in taken):
            taken.append(int(c))
    keep = np.isin(cand, taken)
    return cand[keep], {}


def _find_rows_u(u, p: InventoryParams):
    """Across-row positions of the rows: peaks of the canopy's across-row profile."""
    bin_m = 0.05
    lo = u.min() - 1.0
    h = np.bincount(((u - lo) / bin_m).astype(np.int64))
    hs = _smooth(np.r_[h, np.zeros(40)], 0.25 / bin_m)
    peaks, _ = find_peaks(hs, distance=max(1, int(p.row_min_separation_m / bin_m)),
                          height=0.15 * hs.max())
    return lo + (peaks + 0.5) * bin_m


def _trunk_band(vq, hq, p: InventoryParams, v_m):
    """Lower edge (m above ground) of the trunk band: the window where the row is thinnest,
    above the weeds (from ``trunk_band_weeds_m``) unless the crowns come down that far."""
    lo, hi = p.trunk_band_range_m
    starts = np.arange(lo, hi - p.trunk_band_m + 1e-9, v_m)
    if vq.size == 0 or starts.size == 0:
        return lo
    bins = np.floor(vq / 0.1).astype(np.int64)
    bins -= bins.min()
    n_bins = int(bins.max()) + 1
    occ = np.full(starts.size, np.inf)
    for k, s0 in enumerate(starts):  # a dozen windows
        m = (hq >= s0) & (hq < s0 + p.trunk_band_m)
        n = np.unique(bins[m]).size
        if n >= 2:  # a band with nothing at all is no trunk band (trunks must show in it)
            occ[k] = n
    if not np.isfinite(occ).any():
        return lo
    above = starts >= p.trunk_band_weeds_m - 1e-9
    if above.any() and np.isfinite(occ[above]).any():
        k = int(np.flatnonzero(above)[np.argmin(occ[above])])
        if occ[k] <= p.trunk_band_max_fill * n_bins:
            return float(starts[k])
    return float(starts[int(np.argmin(occ))])


def _trunk_scores(tu, tv, uq, vq, hq, band_lo, p: InventoryParams, v_m, w_all, u_all, h_all,
                  ru) -> np.ndarray:
    """How much each trunk candidate looks like a trunk (0: not a tree).

    A trunk is a narrow column through every level from the ground band up to the trunk
    band's top; a weed a wider, lower dome. Score = levels filled / sqrt(columns it covers),
    and 0 where no crown stands within ``crown_reach_m`` along the row above the band (a weed
    in an empty planting position)."""
    if tv.size == 0:
        return np.zeros(0)
    top = band_lo + p.trunk_band_m
    col = (hq >= p.trunk_band_range_m[0]) & (hq < top)
    dv = np.abs(vq[col][:, None] - tv[None, :])
    du = np.abs(uq[col][:, None] - tu[None, :])
    near = dv.argmin(axis=1)
    rr = np.arange(near.size)
    ok = (dv[rr, near] <= 0.1) & (du[rr, near] <= 0.15)
    lev = np.floor(hq[col][ok] / v_m).astype(np.int64)
    lev -= lev.min() if lev.size else 0
    levels = np.bincount(np.unique(near[ok] * 100_000 + lev) // 100_000,
                         minlength=tv.size).astype(np.float64)
    ci = np.floor(uq[col][ok] / v_m).astype(np.int64)
    cj = np.floor(vq[col][ok] / v_m).astype(np.int64)
    key = (near[ok] * 1_000_000 + (ci - (ci.min() if ci.size else 0)) * 1000
           + (cj - (cj.min() if cj.size else 0)) % 1000)
    ncol = np.bincount(np.unique(key) // 1_000_000, minlength=tv.size).astype(np.float64)
    score = levels / np.sqrt(np.maximum(ncol, 1.0))
    # crown above: occupied along-row bins within the reach, over the band, near the row line
    # (from above the weeds' tops: a weed is no crown over itself)
    c_lo = max(top, p.crown_check_from_m)
    cm = (np.abs(u_all - ru) <= 0.5) & (h_all >= c_lo) & (h_all < c_lo + 1.0)
    cv = np.sort(w_all[cm])
    lo = np.searchsorted(cv, tv - p.crown_reach_m)
    hi = np.searchsorted(cv, tv + p.crown_reach_m)
    return np.where(hi - lo >= 3, score, 0.0)


def _trunk_centres(tu, tv, band, half_m):
    """Each chosen trunk at the centroid (count-weighted) of its row's trunk-band voxels
    within ``half_m`` along and ``0.15 m`` across it (metres, the block frame): a thick trunk
    seen from both alleys shows its two edges as two peaks of the along-row profile, and the
    candidate at one peak sits a trunk radius off its centre."""
    if band is None or tv.size == 0:
        return tu, tv
    ub, vb, wb = band
    d = np.abs(vb[:, None] - tv[None, :])
    near = d.argmin(axis=1)
    rr = np.arange(vb.size)
    ok = (d[rr, near] <= half_m) & (np.abs(ub - tu[near]) <= 0.15)
    sw = np.bincount(near[ok], weights=wb[ok], minlength=tv.size)
    sv = np.bincount(near[ok], weights=wb[ok] * vb[ok], minlength=tv.size)
    has = sw > 0
    return tu, np.where(has, sv / np.where(has, sw, 1.0), tv)


def _solidity(vmap) -> np.ndarray | None:
    """How solid each voxel of ``vmap`` is: the fraction of the rays entering it that ended
    there on a plant return (``hits / pulses``, (n,), 0-1); None for a map without ray sums.

    A voxel's point count grows with how often and how closely it was looked at: a trunk
    seen from two alleys at different ranges, or half hidden from one by weeds, has most of
    its returns on one side, and a count-weighted centre leans that way by up to its radius.
    Its voxels stop the rays in proportion to how much of them the trunk fills, from either
    side."""
    hits = getattr(vmap, "hits", None)
    pulses = getattr(vmap, "pulses", None)
    if hits is None or pulses is None:
        return None
    hits = np.asarray(hits, np.float64)
    pulses = np.asarray(pulses, np.float64)
    return np.where(pulses > 0, np.minimum(hits / np.maximum(pulses, 1.0), 1.0), 0.0)


def _ring_centres(tu, tv, u, w, h, c, p: InventoryParams, iterations: int = 3,
                  min_fraction: float | None = None, band_m: tuple[float, float] | None = None):
    """Each trunk ``(tu, tv)`` (metres, the block frame) at the centre of its trunk's ring
    in the lowest voxels: a trunk is a solid column from the ground up, and the scanner, seen
    from both alleys, fills a ring of voxel columns around its (hollow) axis. The voxels
    ``(u, w, h, c)`` (across, along, height above ground, weight: the point count, or the
    voxel's solidity, :func:`_solidity`) within ``ring_band_m`` above
    the ground and ``ring_radius_m`` of the estimate are summed per voxel column; the columns
    holding at least ``ring_min_fraction`` of the strongest one's returns (the trunk's solid
    surface, not the thin weeds beside it, not scaffold limbs leaning out above) give the
    centre, their count-weighted mean; repeated from the new centre ``iterations`` times.
    Where no column is found, or the centre would move more than ``ring_max_shift_m``, the
    estimate stays. Also returns which trees moved (n,) bool and how many columns each ring
    has (n,) int.

    With ``min_fraction`` given (the pass weighted by solidity, from estimates already on
    their rings) the centre may move as far as the ring's search radius ``ring_radius_m``:
    the estimate it starts from is the count-weighted centre, which a weed at the trunk's foot
    or the side seen more often has already drawn up to ``ring_max_shift_m`` off the axis,
    and a centre within the search radius is that of the ring the estimate stands on.

    ``band_m``: the heights above the ground summed (metres; ``ring_band_m`` when None)."""
    frac = p.ring_min_fraction if min_fraction is None else min_fraction
    max_shift = p.ring_max_shift_m if min_fraction is None else max(p.ring_max_shift_m,
                                                                    p.ring_radius_m)
    tu = np.array(tu, np.float64)
    tv = np.array(tv, np.float64)
    moved = np.zeros(tv.size, bool)
    ncols = np.zeros(tv.size, np.int64)
    if tv.size == 0:
        return tu, tv, moved, ncols
    r = p.ring_radius_m
    near_rows = (u >= tu.min() - 2 * r) & (u <= tu.max() + 2 * r)
    # one entry per voxel column (every voxel of a column has the same centre (u, w))
    columns = _ring_columns(u[near_rows], w[near_rows], h[near_rows], c[near_rows], p,
                            band_m=band_m)
    if columns is None:
        return tu, tv, moved, ncols
    cw, cu, cs = columns
    for t in range(tv.size):  # a few dozen trees per row; each touches a few dozen columns
        u0, v0 = tu[t], tv[t]
        ok = False
        for _ in range(iterations):
            lo, hi = np.searchsorted(cw, [v0 - r, v0 + r])
            du, dw = cu[lo:hi] - u0, cw[lo:hi] - v0
            near = du * du + dw * dw <= r * r
            s = cs[lo:hi][near]
            if s.size == 0 or s.max() <= 0:
                ok = False
                break
            strong = s >= frac * s.max()
            wgt = s[strong]
            u0 = float(np.sum(cu[lo:hi][near][strong] * wgt) / wgt.sum())
            v0 = float(np.sum(cw[lo:hi][near][strong] * wgt) / wgt.sum())
            ok = True
        if ok:
            ncols[t] = np.count_nonzero(strong)
        if ok and math.hypot(u0 - tu[t], v0 - tv[t]) <= max_shift:
            tu[t], tv[t] = u0, v0
            moved[t] = True
    return tu, tv, moved, ncols


def _trunk_layers(r, lev, hh, ss, p: InventoryParams, top_m: float) -> np.ndarray:
    """Which voxels round one thick trunk lie in its trunk's own layers: (n,) bool.

    ``r``: each voxel's distance from the trunk's ring centre (metres, within
    ``ring_radius_m``), ``lev`` its voxel layer (int), ``hh`` its height above the ground
    (metres), ``ss`` its solidity. A layer counts as a whole (its voxels' median height from
    ``ring_band_m``'s foot up to ``top_m``): it is the trunk's own where the solidity within
    ``ring_core_m`` of the centre (the trunk's reach) is at least ``ring_layer_min_core`` of
    the most solid such layer's and the solidity farther out, to ``ring_radius_m``, at most
    ``ring_layer_max_outer`` of it; the trunk's layers are the run of such layers from the
    lowest one up to the first layer above it that is not (the crown's skirt). Below them a
    weed at the trunk's foot, above them the skirt, fill the outer ring; a faint lowest
    layer (the trunk's foot in the grass) is not the trunk's shape either."""
    out = np.zeros(r.size, bool)
    if r.size == 0:
        return out
    levels, li = np.unique(lev, return_inverse=True)
    li = li.ravel()
    nl = levels.size
    order = np.lexsort((hh, li))
    cnt = np.bincount(li, minlength=nl)
    start = np.r_[0, np.cumsum(cnt)[:-1]]
    med_h = 0.5 * (hh[order][start + (cnt - 1) // 2] + hh[order][start + cnt // 2])
    core = np.bincount(li, weights=np.where(r <= p.ring_core_m, ss, 0.0), minlength=nl)
    outer = np.bincount(li, weights=np.where(r > p.ring_core_m, ss, 0.0), minlength=nl)
    inside = (med_h >= p.ring_band_m[0]) & (med_h < top_m)
    if not inside.any():
        return out
    core_ref = core[inside].max()
    if core_ref <= 0:
        return out
    own = (inside & (core > 0) & (core >= p.ring_layer_min_core * core_ref)
           & (outer <= p.ring_layer_max_outer * core))
    # the run from the lowest such layer up to the first layer within the band that is not
    # (layers are whole voxel layers, consecutive indices; a layer with no voxel near the
    # trunk is no trunk layer and ends the run)
    lo = levels[inside].min()
    full = np.zeros(int(levels[inside].max() - lo) + 1, bool)
    full[(levels[own] - lo).astype(np.int64)] = True
    if not full.any():
        return out
    first = int(np.argmax(full))
    stop = np.flatnonzero(~full[first:])
    last = first + (int(stop[0]) if stop.size else full.size - first)
    return np.isin(lev, lo + np.arange(first, last))


def _own_layer_voxels(centre_uv, u, w, h, s, lev, p: InventoryParams, top_m: float):
    """Indices into the window's voxels ``(u, w, h, s, lev)`` (across, along, height above the
    ground, solidity, voxel layer) of the trunk's own layers (:func:`_trunk_layers`) round
    ``centre_uv`` (metres, the block frame), within ``ring_radius_m`` of it (empty where no
    layer has the trunk's shape), and those voxels' distances from it (metres)."""
    r = np.hypot(u - centre_uv[0], w - centre_uv[1])
    near = np.flatnonzero(r <= p.ring_radius_m)
    k = near[_trunk_layers(r[near], lev[near], h[near], s[near], p, top_m)]
    return k, r[k]


def _most_solid_core_column(centre_uv, win, p: InventoryParams, top_m: float):
    """Of the voxel columns within ``ring_core_m`` of ``centre_uv`` (metres, the block frame)
    in the window ``win`` (across, along, height above the ground, solidity, voxel layer:
    the voxels of :func:`_own_layer_voxels`), the one whose own layers hold the most solid
    core (solidity summed within ``ring_core_m``), the trunk's own column: ``(indices of its
    own-layer voxels into win, its (across, along))``; no indices and ``centre_uv`` where no
    column has such layers."""
    wu, ww, wsol = win[0], win[1], win[3]
    cand = np.unique(np.column_stack([wu, ww])[
        np.hypot(wu - centre_uv[0], ww - centre_uv[1]) <= p.ring_core_m], axis=0)
    best, k, c0 = -1.0, np.zeros(0, np.int64), centre_uv
    for cand_uv in cand:  # the columns within 0.15 m: 9 at 0.1 m voxels
        kk, rk = _own_layer_voxels(cand_uv, *win, p, top_m)
        if kk.size == 0:
            continue
        core = float(np.sum(wsol[kk][rk <= p.ring_core_m]))
        if core > best:
            best, k, c0 = core, kk, (cand_uv[0], cand_uv[1])
    return k, c0


def _trunk_layer_centres(tu, tv, u, w, h, s, lev, p: InventoryParams, *, voxel_m: float):
    """Each thick trunk ``(tu, tv)`` (metres, the block frame, at its ring's centre weighted
    by solidity, :func:`_ring_centres`) at the centre of its ring in its own layers
    (:func:`_trunk_layers`) from ``ring_band_m``'s foot up to ``column_band_m``'s top, where
    it has such layers: the voxels ``(u, w, h)`` (across, along, height above the ground,
    metres), solidity ``s`` and voxel layer ``lev`` (int). Returns ``(u, v)`` (n,).

    A fixed band above the map's ground (``ring_band_m``) holds 3-4 voxel layers of a thick
    trunk, the lowest of them often in the grass and the top one in a low crown's skirt or a
    weed; each pass's vertical receiver error (a few centimetres, drifting along the row)
    moves the ground and the skirt against the voxel layers, so the skirt's voxels come into
    the band or leave it tree by tree, whole or in part, and each ring's centre moves with
    them by up to a few centimetres, across the row as well (citrus 0 with the vertical
    error alone: +0.032 deg, against +0.012 deg with true fixes). The trunk's own layers are
    a solid core with nothing round it, which a shift of a few centimetres does not change;
    a layer is in or out as a whole.

    Where no layer round the estimate has the trunk's shape (weeds on one side drew the ring's
    centre towards them, and the trunk's far face falls outside the core), the voxel columns
    within ``ring_core_m`` of it are tried as the centre and the one whose own layers hold the
    most solid core is taken: the base may then move by up to ``ring_core_m`` plus the ring's
    search radius. Where the estimate has such layers the centre is what it was before that
    fallback, to the bit.

    ``voxel_m``: the map's voxel edge (metres). Coarser than ``COARSE_FOR_TRUNKS_M`` nothing
    moves: a trunk's core (``ring_core_m``) then holds one voxel column at most, and a weed at
    its foot can pass for its only layer."""
    tu = np.array(tu, np.float64)
    tv = np.array(tv, np.float64)
    if tv.size == 0 or voxel_m > COARSE_FOR_TRUNKS_M:
        return tu, tv
    r0 = p.ring_radius_m
    top = p.column_band_m[1]
    m = (u >= tu.min() - r0) & (u <= tu.max() + r0) & (h < top + p.ring_band_m[1])
    order = np.argsort(w[m])
    ws, us, hs, ss = w[m][order], u[m][order], h[m][order], np.asarray(s, np.float64)[m][order]
    ls = np.asarray(lev)[m][order]

    def window(t, half_along_m):
        a, b = np.searchsorted(ws, [tv[t] - half_along_m, tv[t] + half_along_m])
        return us[a:b], ws[a:b], hs[a:b], ss[a:b], ls[a:b]

    for t in range(tv.size):  # a few dozen trees per row
        # the first try over the voxels within r0 along (as the window always was)
        win = window(t, r0)
        c0 = (tu[t], tv[t])
        k, _ = _own_layer_voxels(c0, *win, p, top)
        if k.size == 0:
            # no layer of the trunk's shape round the estimate: weeds on one side drew the
            # ring's centre towards them, and the trunk's far face is out of the core
            win = window(t, 2 * r0)
            k, c0 = _most_solid_core_column(c0, win, p, top)
        if k.size == 0:
            continue
        wu, ww, wh, wsol, _ = win
        cu, cv, moved, _ = _ring_centres(np.array([c0[0]]), np.array([c0[1]]), wu[k], ww[k],
                                         wh[k], wsol[k], p,
                                         min_fraction=p.ring_solid_min_fraction,
                                         band_m=(-math.inf, math.inf))
        if moved[0]:
            tu[t], tv[t] = cu[0], cv[0]
    return tu, tv


def _one_sided(tu, tv, u, w, h, pulses, p: InventoryParams):
    """Which thick trunks ``(tu, tv)`` (metres, the block frame, at their rings' centres) were
    seen from one side only: (n,) bool. The rays entering the ring band's voxels (``pulses``
    per voxel, ``(u, w, h)`` their centres) within ``ring_side_radius_m`` of the centre and
    more than ``ring_side_gap_m`` from it across the row are summed on each side; a trunk is
    one-sided where the side seen less got under ``ring_min_side_fraction`` of the other's.
    Such a ring is half a ring, its far face barely solid, and its centre drawn towards the
    side seen by up to the trunk's radius (a row's end near where a drive starts, an outer
    row's far side)."""
    tu = np.asarray(tu, np.float64)
    tv = np.asarray(tv, np.float64)
    out = np.zeros(tv.size, bool)
    m = (h >= p.ring_band_m[0]) & (h < p.ring_band_m[1])
    if tv.size == 0 or not m.any():
        return out
    order = np.argsort(w[m])
    ws, us, ps = w[m][order], u[m][order], np.asarray(pulses, np.float64)[m][order]
    r = p.ring_side_radius_m
    edge = p.ring_side_gap_m
    for t in range(tv.size):  # a few dozen trees per row
        a, b = np.searchsorted(ws, [tv[t] - r, tv[t] + r])
        du, dw = us[a:b] - tu[t], ws[a:b] - tv[t]
        near = du * du + dw * dw <= r * r
        neg = float(ps[a:b][near & (du < -edge)].sum())
        pos = float(ps[a:b][near & (du > edge)].sum())
        big = max(neg, pos)
        out[t] = big > 0 and min(neg, pos) < p.ring_min_side_fraction * big
    return out


def _ring_pull(tu, tv, u, w, h, s, p: InventoryParams):
    """How far each base ``(tu, tv)`` (metres, the block frame, at its ring's centre) stands
    across the row from the most solid voxel column of its ring band (``ring_band_m``,
    solidity ``s`` of the voxels ``(u, w, h)`` summed per column) within ``ring_radius_m`` of
    it: ``tu`` minus that column's across place (metres, (n,), signed; 0 where no column).

    A ring's centre and its most solid column are two estimates of one trunk's axis. Round
    a thick trunk seen from both alleys they differ by up to its radius (the most solid
    column is one of the ring's), in no direction of its error. Where weeds or a V-trellis'
    leader bases fill the band beside a thin trunk (columns of solidity 0.4-0.6 against the
    trunk's own 0.8-0.9 summed over the band), the ring's centre is drawn towards them by up
    to 10 cm while the trunk stays the band's most solid column: the centre then stands off
    the trunk by about its pull (V-trellis 123: the bases 10.7, 9.6, 8.9 and 5.4 cm off their
    trunks are pulled 12.9, 12.2, 4.9 and 8.6 cm, each on the side of its error; one 7.5 cm
    off only 0.5 cm, its weed's column as solid as its trunk's).
    :func:`_direction_weights` tells the two cases apart by the block's residuals."""
    return _pull_from_columns(tu, tv, _ring_columns(u, w, h, s, p), p)


def _ring_columns(u, w, h, s, p: InventoryParams, band_m: tuple[float, float] | None = None):
    """The ring band's voxel columns of a block in one frame (``ring_band_m`` over the
    ground, or ``band_m``; voxels ``(u, w, h)`` metres, weight ``s``: solidity, or a point
    count): ``(w, u, weight summed)`` per column, sorted by ``w`` (along the row); None with
    no voxel in the band. Made once per frame of the block for every
    :func:`_pull_from_columns` of its rows; :func:`_ring_centres` makes its own from the
    voxels near its trees."""
    lo, hi = p.ring_band_m if band_m is None else band_m
    m = (h >= lo) & (h < hi)
    if not m.any():
        return None
    cols, inv = np.unique(np.column_stack([u[m], w[m]]), axis=0, return_inverse=True)
    csum = np.bincount(inv.ravel(), weights=np.asarray(s, np.float64)[m],
                       minlength=cols.shape[0])
    order = np.argsort(cols[:, 1])
    return cols[order, 1], cols[order, 0], csum[order]


def _pull_from_columns(tu, tv, columns, p: InventoryParams):
    """:func:`_ring_pull` of the bases ``(tu, tv)`` on :func:`_ring_columns` of their frame."""
    tu = np.asarray(tu, np.float64)
    tv = np.asarray(tv, np.float64)
    out = np.zeros(tv.size)
    if tv.size == 0 or columns is None:
        return out
    cw, cu, cs = columns
    r = p.ring_radius_m
    for t in range(tv.size):  # a few dozen trees per row; each touches a few dozen columns
        a, b = np.searchsorted(cw, [tv[t] - r, tv[t] + r])
        du, dw = cu[a:b] - tu[t], cw[a:b] - tv[t]
        near = np.flatnonzero(du * du + dw * dw <= r * r)
        if near.size and cs[a:b][near].max() > 0:
            out[t] = -float(du[near[int(np.argmax(cs[a:b][near]))]])
    return out


def _layer_column_centre(uu, ww, ll, sv, reach_m, p: InventoryParams,
                         along: bool) -> tuple[float, float]:
    """Where one trunk's solid column stands: ``(across, along)``, the medians over height
    layers of each layer's centre (metres, the block frame; nan where fewer than
    ``column_min_layers`` layers count). ``(uu, ww, ll, sv)``: the voxels of its
    search window (across, along, layer index from 0, solidity). A layer's peak is its most
    solid voxel; it counts where that stands out (at least ``column_prominence`` times the
    median solidity of the layer's voxels away from it, the background), and the layer's
    centre is the mean place of the voxels near the peak, weighted by their solidity above
    the background: near is within ``reach_m`` across (``along`` False: the across place of
    a window already short along the row), or within ``reach_m`` both ways (``along`` True:
    the trunk's own column, not a crown's skirt level with it)."""
    nl = int(ll.max()) + 1
    o = np.lexsort((-sv, ll))
    first = np.r_[True, ll[o][1:] != ll[o][:-1]]
    pk_l = ll[o][first]
    peak_u = np.full(nl, np.nan)
    peak_w = np.full(nl, np.nan)
    peak_s = np.zeros(nl)
    peak_u[pk_l], peak_w[pk_l], peak_s[pk_l] = uu[o][first], ww[o][first], sv[o][first]
    near = np.abs(uu - peak_u[ll]) <= reach_m
    if along:
        near &= np.abs(ww - peak_w[ll]) <= reach_m
    # background: the layer's median solidity away from its peak (0 where nothing else)
    bg = np.zeros(nl)
    far = ~near
    if far.any():
        fo = np.lexsort((sv[far], ll[far]))
        fl, fs = ll[far][fo], sv[far][fo]
        starts = np.searchsorted(fl, np.arange(nl))
        ends = np.searchsorted(fl, np.arange(nl), side="right")
        has = ends > starts
        mid = (starts + ends - 1) // 2
        mid2 = (starts + ends) // 2
        bg[has] = 0.5 * (fs[np.minimum(mid[has], fs.size - 1)]
                         + fs[np.minimum(mid2[has], fs.size - 1)])
    stands = (peak_s > 0) & (peak_s >= p.column_prominence * bg)
    wgt = np.where(near, np.maximum(sv - bg[ll], 0.0), 0.0)
    sw = np.bincount(ll, weights=wgt, minlength=nl)
    su = np.bincount(ll, weights=wgt * uu, minlength=nl)
    sx = np.bincount(ll, weights=wgt * ww, minlength=nl)
    good = stands & (sw > 0)
    if np.count_nonzero(good) < p.column_min_layers:
        return math.nan, math.nan
    return float(np.median(su[good] / sw[good])), float(np.median(sx[good] / sw[good]))


class ColumnCentres(NamedTuple):
    """Thin trunks at their solid columns (:func:`_column_centres`): ``u``, ``v`` (n,)
    (metres, the block frame), which ``moved`` (n,) bool, which stand on a solid column in
    their along-row window (``columned``, (n,) bool) and whether that window was searched at
    all (``searched``: a planting spacing given, a window longer than 0, and a trunk band
    holding ``column_min_layers`` voxel layers); where it was not, ``columned`` is all False
    and says nothing of the finds. ``trunk`` (n,) bool: which of the columned stand on a
    column unbroken through ``column_unbroken_band_m`` (:func:`_column_unbroken`), a
    trunk's and not a weed's tuft."""

    u: np.ndarray
    v: np.ndarray
    moved: np.ndarray
    columned: np.ndarray
    searched: bool
    trunk: np.ndarray


def _column_unbroken(cu, cv, us, ws, ls, ss, reach_m, v_m, p: InventoryParams) -> bool:
    """Whether the solid column at ``(cu, cv)`` (metres, the block frame) is unbroken, as a
    trunk's is from the ground up into its crown: in every voxel layer of
    ``column_unbroken_band_m`` above the ground (0.3-0.6 m: the layers a weed's top leaves
    open under the crowns over an empty planting position, whose edges stand above the
    crowns' bases), a voxel within ``reach_m`` of it both ways stops at least
    ``column_min_solidity`` of the rays entering it. ``(us, ws, ls, ss)``: the trunk layers'
    voxels sorted along the row (across, along, layer index ``floor(h / v_m)``, solidity).
    A weed taller than the band passes; the band lies within ``column_band_m``
    (:class:`InventoryParams` checks it), whose voxels are the ones given."""
    a, b = np.searchsorted(ws, [cv - reach_m, cv + reach_m])
    near = np.abs(us[a:b] - cu) <= reach_m
    lo = int(math.floor(p.column_unbroken_band_m[0] / v_m + 1e-9))
    hi = int(math.ceil(p.column_unbroken_band_m[1] / v_m - 1e-9))
    ll, sv = ls[a:b][near], ss[a:b][near]
    inside = (ll >= lo) & (ll < hi)
    peak = np.zeros(max(hi - lo, 0))
    np.maximum.at(peak, ll[inside] - lo, sv[inside])
    return bool(np.all(peak >= p.column_min_solidity))


def _column_search_m(spacing_m: float | None, v_m: float, p: InventoryParams) -> float:
    """Half the along-row window (metres) a thin trunk's solid column is looked for in: 0
    (no search) without a finite planting spacing, or where the trunk's layers
    (``column_band_m``) are fewer than ``column_min_layers`` voxels (a coarse map: no find
    could count as a column there)."""
    lo_h, hi_h = p.column_band_m
    if spacing_m is None or not math.isfinite(spacing_m) \
            or (hi_h - lo_h) / v_m < p.column_min_layers:
        return 0.0
    return max(min(p.column_search_along_m, p.column_search_fraction * spacing_m), 0.0)


def _column_centres(tu, tv, u, w, h, s, v_m, p: InventoryParams,
                    spacing_m: float | None = None) -> ColumnCentres:
    """Each thin trunk ``(tu, tv)`` (metres, the block frame) moved to where its solid column
    stands: a trunk is one column of voxels that stop most of the rays entering them
    (solidity ``s``, hits over pulses, :func:`_solidity`) through every layer from the ground
    up into the crown's base; weeds at its foot are shorter and more porous, a crown's skirt
    is porous and wide. The layers are those of ``column_band_m`` above the ground, and each
    place is the median of the layers' centres (:func:`_layer_column_centre`).

    With ``spacing_m`` (the planting spacing) given, the trunk first moves to its column
    (along the row and across it) among the voxels ``(u, w, h)`` within
    ``column_half_across_m`` across and ``min(column_search_along_m, column_search_fraction
    * spacing_m)`` along it: the estimate is the trunk band's peak, which a weed beside a
    thin trunk (wider, so more voxels in the band) draws off it along the row as well as
    across; the window stays short of the neighbouring trunks a spacing away; whether the
    column found there is a trunk's (``trunk``) is judged by :func:`_column_unbroken` (a
    weed's tuft alone in an empty planting position is solid too, in its own layers). Then,
    from the voxels within ``column_half_along_m`` along and ``column_half_across_m`` across
    it, across the row, where the median is within ``column_max_shift_m``. The along step runs
    only where :func:`_column_search_m` gives a window (``searched``)."""
    tu = np.array(tu, np.float64)
    tv = np.array(tv, np.float64)
    moved = np.zeros(tv.size, bool)
    columned = np.zeros(tv.size, bool)
    trunk = np.zeros(tv.size, bool)
    along_m = _column_search_m(spacing_m, v_m, p)
    if tv.size == 0:
        return ColumnCentres(tu, tv, moved, columned, along_m > 0, trunk)
    lo_h, hi_h = p.column_band_m
    m = (h >= lo_h) & (h < hi_h) & (s > 0)
    m &= (u >= tu.min() - 1.0) & (u <= tu.max() + 1.0)
    order = np.argsort(w[m])
    ws, us, ss = w[m][order], u[m][order], s[m][order]
    ls = np.floor(h[m][order] / v_m).astype(np.int64)
    reach = v_m * 1.05

    def window(t, half_along_m):
        a, b = np.searchsorted(ws, [tv[t] - half_along_m, tv[t] + half_along_m])
        sel = np.abs(us[a:b] - tu[t]) <= p.column_half_across_m
        ll = ls[a:b][sel]
        return us[a:b][sel], ws[a:b][sel], ll - (ll.min() if ll.size else 0), ss[a:b][sel]

    for t in range(tv.size):  # a few dozen trees per row; each touches a few dozen voxels
        if along_m > 0:
            uu, ww, ll, sv = window(t, along_m)
            if uu.size:
                cu, cv = _layer_column_centre(uu, ww, ll, sv, reach, p, along=True)
                if math.isfinite(cv):
                    # the column's own across place is where the across step starts from
                    tu[t], tv[t] = cu, cv
                    columned[t] = moved[t] = True
                    trunk[t] = _column_unbroken(cu, cv, us, ws, ls, ss, reach, v_m, p)
        uu, ww, ll, sv = window(t, p.column_half_along_m)
        if uu.size == 0:
            continue
        c = _layer_column_centre(uu, ww, ll, sv, reach, p, along=False)[0]
        if math.isfinite(c) and abs(c - tu[t]) <= p.column_max_shift_m:
            tu[t] = c
            moved[t] = True
    return ColumnCentres(tu, tv, moved, columned, along_m > 0, trunk)


def _columns_along(tu, tv, u, w, h, s, v_m, p: InventoryParams, spacing_m: float):
    """One row's trunks ``(tu, tv)`` (metres, the block frame) at their solid columns along the
    row and across it (:func:`_column_centres` with the planting spacing): ``(u, v)``, the same
    trees in the same order. Finds placed within ``min_spacing_fraction`` spacings of each
    other (a weed's find and its trunk's own moved onto one column) are placed across the row
    only, from their own places along it, until no two are that close: every tree stays, one
    per find."""
    tu, tv = np.asarray(tu, np.float64), np.asarray(tv, np.float64)
    c = _column_centres(tu, tv, u, w, h, s, v_m, p, spacing_m=spacing_m)
    cu, cv = np.array(c.u), np.array(c.v)
    reverted = np.zeros(cv.size, bool)
    for _ in range(cv.size):  # a pass or two: finds start that far apart
        order = np.argsort(cv, kind="stable")
        close = np.diff(cv[order]) < p.min_spacing_fraction * spacing_m
        twin = np.zeros(cv.size, bool)
        twin[order[1:][close]] = twin[order[:-1][close]] = True
        twin &= ~reverted
        if not twin.any():
            break
        # the across step alone for those (from the find's own along place)
        c1 = _column_centres(tu[twin], tv[twin], u, w, h, s, v_m, p)
        cu[twin], cv[twin] = c1.u, c1.v
        reverted |= twin
    return cu, cv


def _on_solid_columns(placed, spacing_m, p: InventoryParams, messages, b):
    """Rows ``(ru, tu, tv, band_lo)`` of thin trunks from ``placed``, rows ``(ru,
    ColumnCentres, band_lo)``: where the along-row window was searched, a find with no trunk's
    solid column near it (``trunk``: a porous weed under the neighbours' touching crowns, in
    an empty planting position, or a weed's tuft solid in its own layers only) is no trunk,
    and of finds moved onto one column (a weed and its trunk's own find) one stays: the kept
    are ``min_spacing_fraction`` spacings apart. Rows left with fewer than ``row_min_trees``
    trunks are no rows. Where no window was searched (no planting spacing, a coarse map)
    every find is kept where it was placed."""
    out, n_bare, n_twin, n_rows = [], 0, 0, 0
    for ru, c, band_lo in placed:
        if not c.searched:
            out.append((ru, c.u, c.v, band_lo))
            continue
        n_bare += int(np.count_nonzero(~c.trunk))
        k = np.flatnonzero(c.trunk)
        k = k[_best_apart(c.v[k], np.ones(k.size), p.min_spacing_fraction * spacing_m)]
        n_twin += int(np.count_nonzero(c.trunk)) - k.size
        if k.size < p.row_min_trees:
            n_rows += 1
            continue
        out.append((ru, c.u[k], c.v[k], band_lo))
    if n_bare:
        messages.append(f"block {b}: {n_bare} find(s) with no solid column unbroken through "
                        "the trunk's layers are no trees")
    if n_twin:
        messages.append(f"block {b}: {n_twin} find(s) moved onto a solid column another find "
                        "stands on are no second tree")
    if n_rows:
        messages.append(f"block {b}: {n_rows} row(s) left with fewer than {p.row_min_trees} "
                        "trunks on solid columns are no rows")
    return out


def _grounded(rows, u, w, h, p: InventoryParams, messages, b):
    """``rows`` (``(ru, tu, tv, band_lo)`` per row, the block frame) without the trees that
    have no voxel within ``grounded_radius_m`` of them and ``grounded_band_m`` above the
    ground."""
    m = (h >= p.grounded_band_m[0]) & (h < p.grounded_band_m[1])
    order = np.argsort(w[m])
    ws, us = w[m][order], u[m][order]
    r = p.grounded_radius_m
    out, dropped = [], 0
    for ru, tu, tv, band_lo in rows:
        keep = np.ones(tv.size, bool)
        for t in range(tv.size):  # a few dozen trees per row
            lo, hi = np.searchsorted(ws, [tv[t] - r, tv[t] + r])
            keep[t] = bool(np.any((us[lo:hi] - tu[t]) ** 2 + (ws[lo:hi] - tv[t]) ** 2 <= r * r))
        dropped += int(np.count_nonzero(~keep))
        out.append((ru, tu[keep], tv[keep], band_lo))
    if dropped:
        messages.append(f"block {b}: {dropped} find(s) with nothing under them down to the "
                        "ground are no trees")
    return out


def _on_lattice(u, v, spacing_m, k_sigma: float = 3.0):
    """The trunks ``(u, v)`` of one row (metres) within ``k_sigma`` robust sigmas (at least
    2 cm) of its planting lattice along the row; all of them where no lattice is fitted."""
    if not math.isfinite(spacing_m):
        return u, v
    dev = _lattice_dev(v, np.ones(v.size, bool), spacing_m)
    if dev is None:
        return u, v
    dev = dev * spacing_m
    keep = dev <= k_sigma * max(1.4826 * float(np.median(dev)), 0.02)
    return u[keep], v[keep]


def _crown_period(rows_u, u_all, w_all, h_all, p: InventoryParams):
    """The along-row period (metres) of the crowns where they stand apart, and every lag
    (metres) where their profile repeats at all: the first clear peak of the rows' summed
    autocorrelation of the crown voxels' along-row profile (0.1 m bins, mean removed, 1 at lag
    0), rising ``crown_period_prominence`` above the lowest value before it, and all its local
    maxima. The period is NaN where the crowns touch (hedgerows, vineyards: no clear peak)."""
    bin_m = 0.1
    ac = None
    for ru in rows_u:
        m = (np.abs(u_all - ru) <= p.crown_half_width_m) & (h_all >= p.crown_min_m) \
            & (h_all <= p.crown_max_m)
        if np.count_nonzero(m) < 50:
            continue
        v = w_all[m]
        h = np.bincount(((v - v.min()) / bin_m).astype(np.int64)).astype(np.float64)
        h -= h.mean()
        n = h.size
        f = np.fft.rfft(h, 2 * n)
        a = np.fft.irfft(f * np.conj(f))[:n]
        ac = a if ac is None else (ac[:min(ac.size, n)] + a[:min(ac.size, n)])
    if ac is None or ac.size < 4 or ac[0] <= 0:
        return math.nan, np.zeros(0)
    ac = ac / ac[0]
    lo = max(int(p.trunk_min_separation_m / bin_m), 1)
    peaks, _ = find_peaks(ac)
    for k in peaks[peaks >= lo]:
        if ac[k] - float(ac[:k].min()) >= p.crown_period_prominence and ac[k] > 0:
            return float(k * bin_m), peaks * bin_m
    return math.nan, peaks * bin_m


def _near(x, ref, lo=0.8, hi=1.25) -> bool:
    """Whether any of ``x`` lies within ``lo``-``hi`` times ``ref``."""
    x = np.atleast_1d(np.asarray(x, np.float64))
    return bool(np.any((x >= lo * ref) & (x <= hi * ref)))


def _planting_spacing(trunks_per_row, min_sep_m: float) -> float:
    """Median spacing of the strong trunk candidates (strongest first, ``min_sep_m`` apart,
    then once more at 0.6 of that first estimate), over all rows; NaN with too few."""
    est = math.nan
    for sep in (min_sep_m, None):
        diffs = []
        for t in trunks_per_row:
            tv, sc = t[2], t[4]
            if tv.size < 2:
                continue
            k = _strongest_apart(tv, sc, sep if sep is not None else 0.6 * est) & (sc > 0)
            if np.count_nonzero(k) >= 2:
                diffs.append(np.diff(np.sort(tv[k])))
        if not diffs:
            return math.nan
        est = float(np.median(np.concatenate(diffs)))
    return est


def _lattice_dev(v, keep, spacing_m, iterations: int = 3) -> np.ndarray | None:
    """Distance of every position ``v`` (metres along the row) from the row's planting lattice
    ``a + s·k``, in spacings; the lattice fitted (least squares, positions more than 0.15
    spacing off it left out and fitted again) to the kept positions. None with fewer than 4
    kept.

    The lattice's phase is the one most kept positions agree with (each kept position tried
    as the anchor), not the first position's: a post or weed at the row's start, half a
    spacing off the trees, must not set the phase of the whole row."""
    fit = _lattice_fit(v, keep, spacing_m, iterations)
    if fit is None:
        return None
    a, s = fit
    return np.abs((v - a) / s - np.round((v - a) / s))


def _lattice_fit(v, keep, spacing_m, iterations: int = 3) -> tuple[float, float] | None:
    """The planting lattice ``(a, s)`` (metres: positions ``a + s·k``) of :func:`_lattice_dev`;
    None with fewer than 4 kept or no positive spacing."""
    kv = np.sort(v[keep])
    if kv.size < 4:
        return None
    ph = (kv[None, :] - kv[:, None]) / spacing_m  # (anchor, position), in spacings
    off = np.abs(ph - np.round(ph))
    inl = off <= 0.15
    # most positions within 0.15 spacing of the anchor's lattice; ties: the smallest offsets
    best = int(np.lexsort((np.sum(np.where(inl, off, 0.15) ** 2, axis=1),
                           -np.count_nonzero(inl, axis=1)))[0])
    k = np.round(ph[best])
    use = inl[best]
    s, a = spacing_m, kv[best]
    for _ in range(iterations):
        if np.count_nonzero(use) < 3 or np.unique(k[use]).size < 2:
            break
        s, a = np.polyfit(k[use], kv[use], 1)
        if not s > 0:
            return None
        use = np.abs((kv - a) / s - k) <= 0.15
    return float(a), float(s)


def _line_dev(u, v, keep) -> np.ndarray:
    """Across-row distance of every candidate from the line through the kept ones (least
    squares ``u = c + d·v``, metres); from their median where fewer than 3 are kept."""
    if np.count_nonzero(keep) < 3:
        return np.abs(u - (float(np.median(u[keep])) if keep.any() else float(np.median(u))))
    d, c = np.polyfit(v[keep], u[keep], 1)
    r = u[keep] - (c + d * v[keep])
    good = np.abs(r) <= 3.0 * _robust_sigma(r)
    if np.count_nonzero(good) >= 3:
        d, c = np.polyfit(v[keep][good], u[keep][good], 1)
    return np.abs(u - (c + d * v))


def _best_apart(v, score, min_sep_m) -> np.ndarray:
    """Indices of the subset of positions, pairwise ``min_sep_m`` apart, with the highest total
    score (weighted interval scheduling on a line: O(n log n); n = candidates of one row)."""
    if v.size == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(v, kind="stable")
    vs, sc = v[order], score[order]
    prev = np.searchsorted(vs, vs - min_sep_m, side="right") - 1  # last one far enough back
    best = np.zeros(vs.size + 1)
    take = np.zeros(vs.size, bool)
    for i in range(vs.size):
        with_i = sc[i] + best[prev[i] + 1]
        take[i] = with_i > best[i]
        best[i + 1] = max(best[i], with_i)
    chosen = []
    i = vs.size - 1
    while i >= 0:
        if take[i]:
            chosen.append(i)
            i = prev[i]
        else:
            i -= 1
    return np.sort(order[np.array(chosen, np.int64)]) if chosen else np.zeros(0, np.int64)


def _strongest_apart(v, strength, min_sep_m):
    """Mask of the candidates kept when each, strongest first (ties: in order), must lie
    ``min_sep_m`` from every stronger one kept (a few dozen per row: the loop is over
    candidates, not points)."""
    keep = np.zeros(v.size, bool)
    for k in np.argsort(-strength, kind="stable"):
        if not np.any(keep & (np.abs(v - v[k]) < min_sep_m)):
            keep[k] = True
    return keep


def _robust_sigma(r) -> float:
    return max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-3) if r.size else 1.0


#: the least robust sigma of the trunks' residuals about their rows' lines (metres) below
#: which no trunk is an outlier of the direction: the lines to find are those of the planted
#: trunks, which stand ~4 cm about them, so a residual within a few times that is a trunk
#: where it was planted, not a misplaced find (a tighter cut drops real trunks and turns the
#: line: vase-21 0.012 -> 0.102 deg at a 5 mm floor)
_DIRECTION_MIN_SIGMA_M = 0.04

#: how many robust sigmas (at least ``_DIRECTION_MIN_SIGMA_M``) off its row's line a trunk is
#: left out of the direction: 4, a 16 cm cut. At 3 (12 cm) true trunks planted 9-11 cm off
#: their short rows' lines were cut (citrus 303: 0.058 deg, vase 200: 0.061 deg, 0.016 and
#: 0.008 deg with them kept), and a trunk at a row's end turns a short row most; the misplaced
#: finds the cut was for (bases 8-13 cm off in weeds) are now placed on their trunks' solid
#: columns or own layers (docs/inventory-accuracy.md: 50 drives, misses 2 -> 0 with the cut)
_DIRECTION_CUT_SIGMAS = 4.0


def common_direction(rows, iterations: int = 4,
                     pulls=None) -> tuple[float, list[np.ndarray]]:
    """The one direction shared by several rows' lines: total least squares of all rows
    together, each row through its own centroid (one offset per row, one angle for all).

    ``rows``: ``(u, v)`` arrays per row (metres; ``v`` roughly along the rows). The pooled
    scatter of every row's points about its centroid gives the direction (its principal
    axis), so each row counts by its points' spread along it (a long row more than a short
    one) and neither coordinate is privileged (no regression of ``u`` on ``v``). Points more
    than ``_DIRECTION_CUT_SIGMAS`` robust sigmas (at least ``_DIRECTION_MIN_SIGMA_M``) of the
    pooled perpendicular residuals off their row's line are left out, first about a robust
    line (the weighted median of within-row pair directions), and the fit repeated
    (``iterations`` fits in all; 1: plain TLS, nothing left out). Rows with fewer than 2
    points count for nothing.

    ``pulls``: per row, each point's signed across-row offset from a second estimate of it
    (metres, as ``u``; :func:`_ring_pull`; None: all points alike). Where the block's residuals
    lean with them, a point counts by ``1 / (s0² + pull²)`` (:func:`_direction_weights`):
    weighted total least squares, each base by its own
    uncertainty, so that a base its own voxels say may be 10 cm off turns the line by a fraction
    of what a well-found one does, whatever its residual (among trunks planted 4 cm about their
    line, a base 10 cm off does not stand out by its residual; the fit is to the planted trunks'
    line, so no residual alone tells a misplaced base from a trunk planted off the line). Not
    used with ``iterations`` 1 (the plain TLS).

    Returns the angle (radians, from +v towards +u) and each row's inlier mask; 0.0 with no
    usable row."""
    rows = [(np.asarray(u, np.float64), np.asarray(v, np.float64)) for u, v in rows]
    masks = [np.ones(u.size, bool) for u, _ in rows]
    if not rows or not any(u.size >= 2 for u, _ in rows):
        return 0.0, masks
    uu = np.concatenate([u for u, _ in rows])
    vv = np.concatenate([v for _, v in rows])
    rid = np.concatenate([np.full(u.size, r) for r, (u, _) in enumerate(rows)])
    nr = len(rows)
    good = np.ones(uu.size, bool)
    ang = 0.0
    if iterations > 1:
        # the first outliers from a robust line, not from the least squares one they tilt:
        # one trunk 10 cm off at a row's end turns a short row's TLS line enough to hide
        # itself inside the cut's sigmas of residuals that tilt has widened
        good = _inliers(uu, vv, rid, nr, _pairwise_angle(rows))
    wt = np.ones(uu.size)
    if pulls is not None and iterations > 1:
        pl = np.concatenate([np.broadcast_to(np.asarray(q, np.float64), u.shape)
                             for q, (u, _) in zip(pulls, rows, strict=True)])
        wt = _direction_weights(uu, vv, rid, nr, _pairwise_angle(rows), good, pl)
    for it in range(max(iterations, 1)):
        n = np.bincount(rid[good], minlength=nr).astype(np.float64)
        use = good & (n[rid] >= 2)
        if not use.any():
            break
        # the weighted centroid of each row (all weights 1: the plain one, to the bit)
        sw = np.bincount(rid[use], weights=wt[use], minlength=nr)
        nu = np.where(sw > 0, sw, 1.0)
        cu = np.bincount(rid[use], weights=wt[use] * uu[use], minlength=nr) / nu
        cv = np.bincount(rid[use], weights=wt[use] * vv[use], minlength=nr) / nu
        du, dv = uu - cu[rid], vv - cv[rid]
        suu = float(np.sum(wt[use] * du[use] ** 2))
        svv = float(np.sum(wt[use] * dv[use] ** 2))
        suv = float(np.sum(wt[use] * du[use] * dv[use]))
        ang = 0.5 * math.atan2(2.0 * suv, svv - suu)
        if it == iterations - 1:
            break
        # residuals about each row's median line (an outlier pulls its row's centroid)
        r = uu * math.cos(ang) - vv * math.sin(ang)
        med = np.array([float(np.median(r[use & (rid == k)])) if n[k] >= 2 else 0.0
                        for k in range(nr)])  # a loop over rows, not points
        r = r - med[rid]
        cut_m = _DIRECTION_CUT_SIGMAS * max(_robust_sigma(r[use]), _DIRECTION_MIN_SIGMA_M)
        nxt = np.abs(r) <= cut_m
        if np.array_equal(nxt, good):
            break
        good = nxt
    bounds = np.cumsum([0] + [u.size for u, _ in rows])
    masks = [good[bounds[k]:bounds[k + 1]] for k in range(nr)]
    return float(ang), masks


#: the significance (standard errors of the slope) at which a block's residuals are taken to
#: lean with its bases' pulls (:func:`_direction_weights`): the usual two-sided 5 % level
#: (t >= 2); below it the pulls are not shown to say anything about the bases' errors. On
#: citrus and vase rings they do not (slopes -0.35..0.32 over 17 drives, one of them past
#: the test by chance: citrus 123, 0.31 at t 2.2), while every V-trellis block's slope is
#: 0.30-0.50 at t 2.5-4.7 (6 drives)
_PULL_MIN_T = 2.0


def _direction_weights(uu, vv, rid, nr, ang, good, pull) -> np.ndarray:
    """Each point's weight in :func:`common_direction`'s fit, from ``pull`` (n,) metres: the
    signed across-row offset of each point from a second estimate of it (:func:`_ring_pull`).

    The residuals about the rows' lines at ``ang`` (through each row's median; ``good``
    points) are regressed on the pulls. Where they lean with them (slope positive at
    ``_PULL_MIN_T`` standard errors or more), the pulls hold the bases' errors: a point's
    pull is its own error scale, and it counts by ``1 / (s0² + pull²)``, its total
    across-row variance about its line, with ``s0`` the scatter every point has (the
    residuals' robust sigma, at least ``_DIRECTION_MIN_SIGMA_M``: the planted trunks' own
    scatter, which the truth keeps). A base pulled 13 cm off by a weed counts about 1/9 of
    a well-found one pulled 1 cm (``s0`` 4.5 cm), whatever its residual (among trunks
    planted 4 cm about their line it does not stand out by its residual). Elsewhere every
    point counts alike (weights 1: where the pulls do not show in the residuals, as round a
    thick trunk's ring, they say nothing of the errors, and weighting by them would only
    turn the line away from the one through the trunks). Scaled so that the median weight
    is 1."""
    wt = np.ones(uu.size)
    pull = np.where(np.isfinite(pull), pull, 0.0)
    if np.count_nonzero(good) < 4:
        return wt
    r = uu * math.cos(ang) - vv * math.sin(ang)
    med = np.array([float(np.median(r[good & (rid == k)])) if np.any(good & (rid == k))
                    else 0.0 for k in range(nr)])  # a loop over rows, not points
    r = (r - med[rid])[good]
    x = pull[good] - float(np.mean(pull[good]))
    sxx = float(np.sum(x * x))
    if not sxx > 0:
        return wt
    y = r - float(np.mean(r))
    slope = float(np.sum(x * y)) / sxx
    se = math.sqrt(float(np.sum((y - slope * x) ** 2)) / (x.size - 2) / sxx)
    if not (slope > 0 and slope >= _PULL_MIN_T * se):
        return wt
    s0 = max(_robust_sigma(r), _DIRECTION_MIN_SIGMA_M)
    wt = 1.0 / (s0 * s0 + pull * pull)
    return wt / float(np.median(wt))


def _refit_to_reported(block: Block, reported, bearing_deg: float) -> None:
    """The block's bearing fitted again (:func:`common_direction`) through the trees it
    reports, where it reports them; its rows' ``block_bearing_deg``, ``u_m`` and
    ``v_start_m``/``v_end_m`` re-expressed in it (the trees' own places do not change). In
    place.

    ``reported``: per row of ``block.rows``, ``(u, v, tu, tv, fit, pull)``: the row's reported
    trees, its trunks found (metres, the frame at ``bearing_deg``), which reported trees the
    fit uses (bool, as ``u``; a thick trunk seen from one side only is left out,
    :func:`_one_sided`) and each reported tree's pull (metres, as ``u``, :func:`_ring_pull`;
    None: all alike, in :func:`common_direction`). The first fit is made before
    every tree is placed: a tree found under its crown (on its trunk's ring) or a find moved
    back onto its row's lattice joins its row only afterwards, and the rows planted run
    through every one of their trees."""
    if not any(u.size >= 2 for u, *_ in reported):
        return
    pulls = None
    if any(r[5] is not None for r in reported):
        pulls = [np.zeros(u.size)[f] if q is None else np.asarray(q, np.float64)[f]
                 for u, _, _, _, f, q in reported]
    ang, _ = common_direction([(u[f], v[f]) for u, v, _, _, f, _ in reported], pulls=pulls)
    new = float(_fold180(bearing_deg + math.degrees(ang)))
    block.bearing_deg = new
    for row, (u, v, tu, tv, *_) in zip(block.rows, reported, strict=True):
        row["block_bearing_deg"] = new
        row["u_m"] = float(np.mean(_rotate(*_unrotate(tu, tv, bearing_deg), new)[0]))
        if v.size:
            v_new = _rotate(*_unrotate(u, v, bearing_deg), new)[1]
            row["v_start_m"] = float(v_new.min() - (v.min() - row["v_start_m"]))
            row["v_end_m"] = float(v_new.max() + (row["v_end_m"] - v.max()))
            row["length_m"] = row["v_end_m"] - row["v_start_m"]


def _straighter_bases(ring_rows, column_rows, spacing_m, left_out=None):
    """Of two sets of bases for the same trees, per row ``(ru, tu, tv, band_lo)`` (metres, the
    block frame; the same trees in the same order, ``tv`` alike): the rings' centres
    (:func:`_ring_centres`) and the solid columns' (:func:`_column_centres`), the one whose
    trees on their rows' planting lattice (:func:`_on_lattice`) stand closer to their rows'
    lines (:func:`_line_scatter` over each set's inliers of the direction), those
    ``left_out`` of the direction (per row, bool as ``tv``: trunks seen from one side only,
    :func:`_one_sided`) not counted. Returns
    ``(rows, columns_chosen, rms_rings_m, rms_columns_m)``; the rings' on a tie.

    Both sets share the trunks' planting scatter about their lines; what differs is each
    estimate's own error, and the one with the smaller mean square off the lines has the
    smaller error variance (with independent errors, ``E[r_ring² - r_col²] = var(e_ring) -
    var(e_col)``). Round a thick trunk seen from both alleys the most solid column is one of
    the ring's faces, a trunk's radius across from its axis (8-12 cm on citrus and vase); a
    thin trunk among weeds and low leaders (a V-trellis': 4-6 cm) fills a ring as wide,
    whose centre they draw off the trunk by up to 15 cm, while the trunk stays the layers'
    most solid column."""
    if left_out is None:
        left_out = [np.zeros(t[2].size, bool) for t in ring_rows]
    sc_ring, sc_col = (_line_scatter([_on_lattice(t[1][~o], t[2][~o], spacing_m)
                                      for t, o in zip(rows, left_out, strict=True)])
                       for rows in (ring_rows, column_rows))
    if sc_col < sc_ring:
        return column_rows, True, sc_ring, sc_col
    return ring_rows, False, sc_ring, sc_col


def _line_scatter(rows) -> float:
    """RMS distance (metres) of the points ``rows`` (``(u, v)`` per row) that
    :func:`common_direction` keeps from their rows' lines at its shared angle, each line
    through its row's inliers' centroid (one base 20-30 cm off, a ring on a weed, left out of
    the direction, does not decide it); inf with no row of 2 points or more."""
    ang, masks = common_direction(rows)
    rows = [(u[m], v[m]) for (u, v), m in zip(rows, masks, strict=True)]
    r = [u * math.cos(ang) - v * math.sin(ang) for u, v in rows if u.size >= 2]
    if not r:
        return math.inf
    return float(np.sqrt(np.mean(np.concatenate([x - np.mean(x) for x in r]) ** 2)))


def _pairwise_angle(rows, min_apart_m: float = 1.0) -> float:
    """A robust shared direction of several rows (radians, from +v towards +u): the median of
    the directions between every two points of one row at least ``min_apart_m`` apart along
    it, each pair weighted by its squared separation (as in least squares, a long baseline
    fixes an angle better); 0.0 with no such pair. ``rows``: ``(u, v)`` arrays (metres)."""
    ang, wgt = [], []
    for u, v in rows:
        if u.size < 2:
            continue
        i, j = np.triu_indices(u.size, 1)  # a few dozen trunks per row
        dv, du = v[j] - v[i], u[j] - u[i]
        far = np.abs(dv) >= min_apart_m
        s = np.sign(dv[far])
        ang.append(np.arctan2(du[far] * s, dv[far] * s))
        wgt.append(dv[far] ** 2)
    if not ang or not np.concatenate(ang).size:
        return 0.0
    a, w = np.concatenate(ang), np.concatenate(wgt)
    order = np.argsort(a)
    cw = np.cumsum(w[order])
    return float(a[order][np.searchsorted(cw, 0.5 * cw[-1])])


def _inliers(uu, vv, rid, nr, ang) -> np.ndarray:
    """Points within ``_DIRECTION_CUT_SIGMAS`` robust sigmas of their row's line at ``ang``
    through the row's median (the pooled residuals' sigma, at least
    ``_DIRECTION_MIN_SIGMA_M``); rows given by ``rid`` (0..nr-1)."""
    r = uu * math.cos(ang) - vv * math.sin(ang)
    med = np.array([float(np.median(r[rid == k])) if np.any(rid == k) else 0.0
                    for k in range(nr)])  # a loop over rows, not points
    r = r - med[rid]
    return np.abs(r) <= _DIRECTION_CUT_SIGMAS * max(_robust_sigma(r), _DIRECTION_MIN_SIGMA_M)


def _crown_mass(tv, ru, u_all, w_all, h_all, band_lo, spacing_m, p: InventoryParams,
                half_width_m: float | None = None):
    """Crown voxels over each trunk candidate: above the trunk band, within a quarter of the
    planting spacing along the row and ``half_width_m`` (default ``crown_half_width_m``)
    across it (counts, (n,))."""
    return _mass_near(_crown_along(ru, u_all, w_all, h_all, band_lo, p, half_width_m), tv,
                      spacing_m)


def _crown_along(ru, u_all, w_all, h_all, band_lo, p: InventoryParams,
                 half_width_m: float | None = None) -> np.ndarray:
    """The along-row positions (metres, sorted) of the crown voxels of the row at ``ru``:
    above the trunk band, within ``half_width_m`` (default ``crown_half_width_m``) across."""
    top = band_lo + p.trunk_band_m
    hw = p.crown_half_width_m if half_width_m is None else half_width_m
    cm = (np.abs(u_all - ru) <= hw) & (h_all >= top) & (h_all <= p.crown_max_m)
    return np.sort(w_all[cm])


def _mass_near(crown_v, tv, spacing_m) -> np.ndarray:
    """How many of the sorted ``crown_v`` lie within a quarter spacing of each ``tv`` ((n,))."""
    half = 0.25 * spacing_m
    return (np.searchsorted(crown_v, tv + half)
            - np.searchsorted(crown_v, tv - half)).astype(np.float64)


def _recentre_off_lattice(tu, tv, u_all, w_all, h_all, band_lo, spacing_m,
                          p: InventoryParams):
    """The trees ``(tu, tv)`` of one row (metres, the block frame, sorted along it) with each
    find more than ``recentre_min_dev`` spacings off the row's planting lattice, whose crown
    centre (:func:`_crown_centres`) stands nearer the lattice position than the find, moved
    to that lattice position, on the line through the row's other trees.

    Trees are planted on the lattice to a few centimetres (a fifth of a spacing is five times
    that); a find that far off it, with its crown centred elsewhere, is a weed or a low limb
    beside a trunk the band did not show, at a row's end most often (a tree there has a
    neighbour on one side only, and the band's peaks and refinements are one-sided), and its
    across-row position is no better. The crown only confirms it: a crown grows lopsided by
    10-20 cm, while the lattice, fitted to the row's trunks, stands within a few centimetres
    of where each was planted. A trunk truly planted off the lattice stays where its crown's
    centre is no nearer the lattice than the trunk; one whose crown leans towards the lattice
    is moved (the rule takes the lattice for where trees are planted). Rows of fewer than 4
    trees, or without a lattice, are left as found. Returns
    ``(tu, tv, moved)``, sorted along the row."""
    tu = np.array(tu, np.float64)
    tv = np.array(tv, np.float64)
    moved = np.zeros(tv.size, bool)
    if not math.isfinite(spacing_m) or tv.size < 4:
        return tu, tv, moved
    fit = _lattice_fit(tv, np.ones(tv.size, bool), spacing_m)
    if fit is None:
        return tu, tv, moved
    a, s = fit
    lat = a + s * np.round((tv - a) / s)
    off = np.abs(tv - lat) / s > p.recentre_min_dev
    if not off.any() or np.count_nonzero(~off) < 2:
        return tu, tv, moved
    _, cv = _crown_centres(tu, tv, u_all, w_all, h_all, band_lo + p.trunk_band_m,
                           p.crown_half_width_m, spacing_m)
    moved = off & np.isfinite(cv) & (np.abs(cv - lat) < np.abs(tv - lat))
    # no two trees in one planting position
    moved &= ~np.isin(lat, lat[~moved])
    if not moved.any():
        return tu, tv, moved
    d, c = np.polyfit(tv[~off], tu[~off], 1)
    log.debug("%d find(s) off the planting lattice moved onto it", int(moved.sum()))
    tv = np.where(moved, lat, tv)
    tu = np.where(moved, c + d * tv, tu)
    order = np.argsort(tv, kind="stable")
    return tu[order], tv[order], moved[order]


def _crowned_positions(tv, miss_v, ru, u_all, w_all, h_all, band_lo, spacing_m,
                       p: InventoryParams, half_width_m: float | None = None, max_end: int = 3,
                       trunk_at=None):
    """Planting positions of one row that hold a tree although no trunk was found there:
    ``(crowned, still_missing)``, lists of along-row positions (metres, the block frame).

    ``tv``: the row's trunks (sorted), ``miss_v``: the positions called missing in its gaps.
    An empty planting position has only its neighbours' crown edges over it (a few percent of
    a tree's crown within a quarter spacing of it), a tree far more: a position whose crown
    mass (:func:`_crown_mass`) reaches ``crown_mass_fraction`` of the row's trees' median is
    a tree whose trunk the band missed (hidden in weeds, its candidate dropped), not a
    missing one. The same holds one spacing beyond each end of the row (up to ``max_end``
    positions on): a row's last tree lost this way has no gap to be called missing in. Each
    such tree stands at its crown's centre along the row (:func:`_crown_centres`, in its cell
    between its neighbours), kept within a quarter spacing of the planting position. Crowns
    are looked for within ``half_width_m`` of the row line (default ``crown_half_width_m``;
    less than half the row spacing, so that a longer neighbouring row's crowns are not taken
    for trees beyond this row's end). With ``trunk_at`` given (a function of along-row
    positions (n,) giving (n,) bool: a trunk's solid column stands there, unbroken through
    its layers, :func:`_solid_column_on_line`), a position needs one as well: a thin trunk
    hidden in weeds is still the solid column the band missed, while touching crowns (a
    hedgerow's) can put a tree's crown mass over an empty position."""
    hw = p.crown_half_width_m if half_width_m is None else half_width_m
    if not math.isfinite(spacing_m) or tv.size < 2:
        return [], list(miss_v)
    crown_v = _crown_along(ru, u_all, w_all, h_all, band_lo, p, hw)  # once for the row
    ref = float(np.median(_mass_near(crown_v, tv, spacing_m)))
    if not ref > 0:
        return [], list(miss_v)

    def crowned(pos):
        pos = np.atleast_1d(np.asarray(pos, np.float64))
        out = _mass_near(crown_v, pos, spacing_m) >= p.crown_mass_fraction * ref
        if trunk_at is not None and out.any():
            out[out] = trunk_at(pos[out])
        return out

    miss = np.asarray(miss_v, np.float64)
    has = crowned(miss) if miss.size else np.zeros(0, bool)
    found = list(miss[has])
    for end, step in ((tv[0], -spacing_m), (tv[-1], spacing_m)):
        for q in range(1, max_end + 1):
            pos = end + q * step
            if not crowned(pos)[0]:
                break
            found.append(float(pos))
    if not found:
        return [], list(miss[~has])
    allv = np.sort(np.r_[tv, miss[~has], found])
    _, cvv = _crown_centres(np.full(allv.size, ru), allv, u_all, w_all, h_all,
                            band_lo + p.trunk_band_m, hw, spacing_m)
    out = []
    for f in found:
        k = int(np.argmin(np.abs(allv - f)))
        c = cvv[k]
        out.append(float(c) if math.isfinite(c) and abs(c - f) <= 0.25 * spacing_m else f)
    return out, list(miss[~has])


def _solid_column_on_line(a_r, cv, ang, u, w, h, s, v_m, p: InventoryParams, spacing_m):
    """The ``trunk_at`` of :func:`_crowned_positions` for a row of thin trunks: a function of
    along-row positions ``pos`` (n,) giving (n,) bool, a trunk's solid column stands there
    (:func:`_column_centres`' ``trunk``) on the row's line, across at ``a_r + (pos - cv) *
    tan(ang)`` (the row's mean across ``a_r`` at ``cv`` along, its direction ``ang`` radians
    off the block frame's), where a tree found there is placed."""
    def trunk_at(pos):
        pos = np.asarray(pos, np.float64)
        on_line = a_r + (pos - cv) * math.tan(ang)
        return _column_centres(on_line, pos, u, w, h, s, v_m, p, spacing_m=spacing_m).trunk
    return trunk_at


def _crown_centres(tu, tv, u_all, w_all, h_all, from_h_m, half_width_m, spacing_m):
    """Each tree's crown centre ``(u, v)`` (metres, the block frame): the middle of its crown
    voxels' extent (2nd to 98th percentile) across and along the row, in the cell half-way to
    each neighbour along the row and ``half_width_m`` across the row line; NaN without crown.
    A hollow vase and a round citrus crown are centred over the trunk even where the trunk is
    hidden."""
    n = tv.size
    cu = np.full(n, np.nan)
    cv = np.full(n, np.nan)
    if n == 0:
        return cu, cv
    order = np.argsort(tv)
    vs = tv[order]
    mid = (vs[1:] + vs[:-1]) / 2
    half = 0.5 * spacing_m
    lo = np.r_[vs[0] - half, mid]
    hi = np.r_[mid, vs[-1] + half]
    ru = float(np.median(tu))
    m = (np.abs(u_all - ru) <= half_width_m) & (h_all >= from_h_m) & (w_all >= lo[0]) \
        & (w_all < hi[-1])
    uu, ww = u_all[m], w_all[m]
    cell = np.minimum(np.searchsorted(hi, ww, side="right"), n - 1)
    srt = np.argsort(cell, kind="stable")
    bounds = np.searchsorted(cell[srt], np.arange(n + 1))
    for c in range(n):  # one pass per tree
        sel = srt[bounds[c]:bounds[c + 1]]
        if sel.size < 10:
            continue
        qu = np.percentile(uu[sel], (2, 98))
        qv = np.percentile(ww[sel], (2, 98))
        cu[order[c]] = 0.5 * (qu[0] + qu[1])
        cv[order[c]] = 0.5 * (qv[0] + qv[1])
    return cu, cv


def _grid_scatter(rows, spacing_m) -> float:
    """Robust scatter (metres) of positions about their rows' lines (across) and planting
    lattices (along), over rows of ``(u, v)``; inf when no row has 4 positions."""
    res = []
    for u, v in rows:
        ok = np.isfinite(u) & np.isfinite(v)
        if np.count_nonzero(ok) < 4:
            continue
        u, v = u[ok], v[ok]
        keep = np.ones(u.size, bool)
        res.append(_line_dev(u, v, keep))
        dev = _lattice_dev(v, keep, spacing_m)
        if dev is not None:
            res.append(dev * spacing_m)
    if not res:
        return math.inf
    r = np.concatenate(res)
    return 1.4826 * float(np.median(r))


def _analyse_block(b, bearing, idx, e, n, hz, z_top, counts, ground_fn, map_angle, density,
                   v_m, p: InventoryParams, messages, solid=None, pulses=None, layer=None):
    from orchardmap.geo.frames import enu2row

    u_all, w_all = _rotate(e[idx], n[idx], bearing)
    h_all = hz[idx]
    c_all = counts[idx]
    crown = (h_all >= p.crown_min_m) & (h_all <= p.crown_max_m)
    # rows stand where the trunks are: the across-row profile of the low band (a vase's
    # scaffolds lean out into the alleys and split its canopy's profile in two)
    low = (h_all >= p.row_band_m[0]) & (h_all < p.row_band_m[1])
    rows_u = _find_rows_u(u_all[low] if np.count_nonzero(low) >= 50 else u_all[crown], p)
    if rows_u.size == 0:
        return None
    trunks_per_row = []
    fills: list[float] = []
    for ru in rows_u:
        m = (np.abs(u_all - ru) <= p.trunk_half_width_m) & (h_all < p.trunk_band_range_m[1])
        vq, hq, uq, cq = w_all[m], h_all[m], u_all[m], c_all[m]
        band_lo = _trunk_band(vq, hq, p, v_m)
        tb = (hq >= band_lo) & (hq < band_lo + p.trunk_band_m)
        if vq.size:
            # how much of the row's length the trunk band is occupied over
            vb = np.floor(vq / 0.1).astype(np.int64)
            fills.append(np.unique(vb[tb]).size / max(np.unique(vb).size, 1))
        if np.count_nonzero(tb) < 2:
            trunks_per_row.append((ru, np.zeros(0), np.zeros(0), band_lo, np.zeros(0), None))
            continue
        vt, ut, wt = vq[tb], uq[tb], cq[tb]
        bin_m = 0.05
        lo = vt.min() - 1.0
        hb = np.bincount(((vt - lo) / bin_m).astype(np.int64))
        hs = _smooth(np.r_[hb, np.zeros(40)], 0.05 / bin_m)
        peaks, _ = find_peaks(hs, distance=max(1, int(p.trunk_peak_separation_m / bin_m)),
                              height=max(1.0, 0.2 * np.median(hs[hs > 0]) if np.any(hs > 0)
                                         else 1.0))
        pv = lo + (peaks + 0.5) * bin_m
        if pv.size == 0:
            trunks_per_row.append((ru, np.zeros(0), np.zeros(0), band_lo, np.zeros(0), None))
            continue
        # each candidate: centroid of the band voxels within 0.1 m of its peak
        d = np.abs(vt[:, None] - pv[None, :])
        near = d.argmin(axis=1)
        ok = d[np.arange(vt.size), near] <= 0.1
        cnt = np.bincount(near[ok], minlength=pv.size)
        sw = np.bincount(near[ok], weights=wt[ok], minlength=pv.size)
        su = np.bincount(near[ok], weights=wt[ok] * ut[ok], minlength=pv.size)
        sv = np.bincount(near[ok], weights=wt[ok] * vt[ok], minlength=pv.size)
        good = cnt >= 2
        tu, tv = su[good] / sw[good], sv[good] / sw[good]
        score = _trunk_scores(tu, tv, uq, vq, hq, band_lo, p, v_m, w_all, u_all, h_all, ru)
        trunks_per_row.append((ru, tu, tv, band_lo, score, (ut, vt, wt)))

    # planting spacing from all rows, then in each row a trunk closer than
    # min_spacing_fraction of it to a stronger one is a weed or a post beside a trunk
    spacing0 = _planting_spacing(trunks_per_row, p.trunk_min_separation_m)
    # crowns standing apart repeat at the planting spacing; where that period is longer than
    # the trunk candidates' spacing by more than crown_period_factor (beyond what _near calls
    # the same), those were two peaks per trunk (a thick trunk's edges, a low crown's skirt
    # beside it) or a mix of those and gaps, and the trees are chosen at the crowns' period
    period, repeats = _crown_period(rows_u, u_all, w_all, h_all, p)
    if math.isfinite(period) and math.isfinite(spacing0) \
            and period > p.crown_period_factor * spacing0 and not _near(repeats, spacing0):
        messages.append(f"block {b}: the crowns repeat every {period:.2f} m, the trunk "
                        f"candidates every {spacing0:.2f} m; the trees are chosen at the "
                        "crowns' period")
        spacing0 = _planting_spacing(trunks_per_row, p.min_spacing_fraction * period)
    thick_trunks = False
    one_sided = None
    if math.isfinite(spacing0):
        cleaned = []
        rings = []
        ring_cols = []
        for ru, tu, tv, band_lo, lv, band in trunks_per_row:
            # no crown over it (score 0): a weed in an empty planting position; a trunk
            # scores about as high as the row's other trunks, a weed lower
            ref = _strongest_apart(tv, lv, p.min_spacing_fraction * spacing0) & (lv > 0)
            ok = lv >= p.min_level_fraction * float(np.median(lv[ref])) if ref.any() else ref
            ok &= lv > 0
            # of the rest, the set of trunks at least min_spacing apart with the highest total
            # score (a weed between two trunks does not push both out)
            sep = p.min_spacing_fraction * spacing0

            def choose(ok, sc, tv=tv, sep=sep):
                keep = np.zeros(tv.size, bool)
                sub = np.flatnonzero(ok)
                keep[sub[_best_apart(tv[sub], sc[sub], sep)]] = True
                return keep

            keep = choose(ok, lv)
            # a weed in an empty planting position has only the neighbours' crown edges over
            # it: far less crown than over the row's trees
            mass = _crown_mass(tv, ru, u_all, w_all, h_all, band_lo, spacing0, p)
            if keep.any():
                low = mass < p.crown_mass_fraction * float(np.median(mass[keep]))
                if np.any(keep & low):
                    ok &= ~low
                    keep = choose(ok, lv)
            # trees stand on the row's planting lattice and its line: a candidate far off
            # the lattice (a post half-way between two vines, a weed) goes, and of two in
            # one planting position the one nearer the lattice and the row line is the trunk
            dev = _lattice_dev(tv, keep, spacing0)
            if dev is not None:
                du = _line_dev(tu, tv, keep)
                eff = (lv * np.clip(1.0 - (dev / p.lattice_tolerance) ** 2, 0.0, None)
                       * np.clip(1.0 - (du / p.trunk_half_width_m) ** 2, 0.0, None))
                ok &= eff > 0
                keep = choose(ok, eff)
            tu_k, tv_k = _trunk_centres(tu[keep], tv[keep], band,
                                        min(p.trunk_refine_m, p.trunk_refine_fraction * spacing0))
            ru_k, rv_k, moved, nc = _ring_centres(tu_k, tv_k, u_all, w_all, h_all, c_all, p)
            cleaned.append((ru, tu_k, tv_k, band_lo))
            rings.append((ru, ru_k, rv_k, band_lo))
            ring_cols.append(nc[moved])
        trunks_per_row = cleaned
        # thick trunks (a vase's, a citrus's) show as rings of voxel columns around their axis;
        # the trunk band's peaks sit on one edge of such a trunk, or among the scaffold limbs
        # and weeds at its height. A thin trunk fills a column or two, and the centre of so
        # few is no finer than the trunk band's: rings are taken where the block's trunks are
        # thick (their rings' median column count at least ring_min_columns).
        nc_all = np.concatenate(ring_cols) if ring_cols else np.zeros(0)
        thick = float(np.median(nc_all)) if nc_all.size else 0.0
        log.debug("block %d: ring columns median %.1f", b, thick)
        thick_trunks = thick >= p.ring_min_columns
        if thick_trunks:
            messages.append(f"block {b}: thick trunks (rings of {thick:.0f} voxel columns): "
                            "each placed at its ring's centre")
            trunks_per_row = rings
    else:
        trunks_per_row = [t[:4] for t in trunks_per_row]

    counts = np.array([t[1].size for t in trunks_per_row])
    keep_rows = [t for t in trunks_per_row if t[1].size >= p.row_min_trees]
    if len(keep_rows) < len(trunks_per_row):
        messages.append(f"block {b}: {len(trunks_per_row) - len(keep_rows)} canopy band(s) "
                        f"with fewer than {p.row_min_trees} trunks are no rows")
    if not keep_rows:
        return None
    del counts
    # where the trunk band is occupied over more than trunk_band_max_fill of the rows' length
    # (trunks hidden under low crowns, weeds at their foot), the crowns stand apart at the
    # planting spacing and their centres sit closer to the planting grid than the trunks
    # found, the trees stand at their crown centres; crowns that touch (a hedgerow) have no
    # centre of their own, and trunks seen clearly are better than any crown centre
    hidden = bool(fills) and float(np.median(fills)) > p.trunk_band_max_fill
    if math.isfinite(spacing0) and math.isfinite(period) and _near(period, spacing0) and hidden:
        centres = []
        for _ru, tu, tv, band_lo in keep_rows:
            cw = p.crown_half_width_m
            centres.append(_crown_centres(tu, tv, u_all, w_all, h_all, band_lo + p.trunk_band_m,
                                          cw, spacing0))
        s_trunk = _grid_scatter([(t[1], t[2]) for t in keep_rows], spacing0)
        s_crown = _grid_scatter(centres, spacing0)
        log.debug("block %d: grid scatter crowns %.4f m, trunks %.4f m", b, s_crown, s_trunk)
        if s_crown < s_trunk:
            messages.append(f"block {b}: trees placed at their crown centres (they sit "
                            f"{s_crown * 100:.0f} cm from the planting grid, the trunks found "
                            f"{s_trunk * 100:.0f} cm)")
            keep_rows = [(ru, np.where(np.isfinite(cu), cu, tu), np.where(np.isfinite(cv), cv, tv),
                          band_lo)
                         for (ru, tu, tv, band_lo), (cu, cv) in zip(keep_rows, centres,
                                                                    strict=True)]
            if thick_trunks:
                # a round crown's centre is within a few centimetres of its trunk, the trunk
                # band's peak under a low crown often on a weed beside it: from the crown's
                # centre, the trunk's own ring
                keep_rows = [(ru, *_ring_centres(tu, tv, u_all, w_all, h_all, c_all, p)[:2],
                              band_lo) for ru, tu, tv, band_lo in keep_rows]
                messages.append(f"block {b}: from each crown centre, the trunk's ring below it")
    # a trunk stands on the ground: a find with no voxel at all in the lowest band near it
    # (a weed or a neighbour's limb above an empty planting position) is no tree
    keep_rows = _grounded(keep_rows, u_all, w_all, h_all, p, messages, b)
    keep_rows = [t for t in keep_rows if t[1].size >= p.row_min_trees]
    if not keep_rows:
        return None
    # one bearing for the block from all its trunks: the rows' lines fitted together with one
    # direction (total least squares, an offset per row, outliers out)
    # (a trunk far off its row's planting lattice along the row is a misplaced find, and its
    # across-row position is no better: it is left out of the direction)
    ang_b, _ = common_direction([_on_lattice(t[1], t[2], spacing0) for t in keep_rows])
    frame_bearing = float(_fold180(bearing + math.degrees(ang_b)))
    columns = False  # thick-looking rings whose bases go to their solid columns
    if thick_trunks and solid is not None:
        # the trees are chosen; their bases, and the rows' lines through them, from the rings
        # weighted by how solid each voxel is (not by how often it was seen)
        s_all = solid[idx]
        keep_rows = [(ru, *_ring_centres(tu, tv, u_all, w_all, h_all, s_all, p,
                                         min_fraction=p.ring_solid_min_fraction)[:2], band_lo)
                     for ru, tu, tv, band_lo in keep_rows]
        if layer is not None:
            # each ring again in its trunk's own voxel layers (not the skirt, weeds at its foot)
            lev_all = np.asarray(layer)[idx]
            keep_rows = [(ru, *_trunk_layer_centres(tu, tv, u_all, w_all, h_all, s_all,
                                                    lev_all, p, voxel_m=v_m), band_lo)
                         for ru, tu, tv, band_lo in keep_rows]
        if pulses is not None:
            # a trunk seen from one side only stays a tree but is left out of the direction
            pu_all = np.asarray(pulses)[idx]
            one_sided = [_one_sided(t[1], t[2], u_all, w_all, h_all, pu_all, p)
                         for t in keep_rows]
        out = one_sided if one_sided is not None else [np.zeros(t[2].size, bool)
                                                       for t in keep_rows]
        # a thin trunk among weeds and low leaders (a V-trellis') shows a ring as wide as a
        # thick one's, whose centre those draw off the trunk, and its solid column is the
        # trunk; round a thick trunk the solid column is the ring's most solid face. The
        # bases of the two that line up along straighter rows are taken (compared across the
        # row only, both at the rings' places along it); solid columns taken are then placed
        # along the row as well, as thin trunks are (the ring's centre, drawn along by a weed,
        # left the base off its planting lattice)
        col_rows = [(ru, _column_centres(tu, tv, u_all, w_all, h_all, s_all, v_m, p).u, tv,
                     band_lo) for ru, tu, tv, band_lo in keep_rows]
        ring_rows = keep_rows
        keep_rows, columns, sc_ring, sc_col = _straighter_bases(keep_rows, col_rows, spacing0,
                                                                out)
        if columns:
            keep_rows = [(ru, *_columns_along(tu, tv, u_all, w_all, h_all, s_all, v_m, p,
                                              spacing0), band_lo)
                         for ru, tu, tv, band_lo in ring_rows]
        log.debug("block %d: bases about their rows' lines: rings %.4f m, solid columns "
                  "%.4f m (RMS)", b, sc_ring, sc_col)
        if columns and one_sided is not None:
            # seen from one side or both where the base now stands (a ring's centre drawn
            # into the weeds can look one-sided where its trunk's column is not)
            one_sided = [_one_sided(t[1], t[2], u_all, w_all, h_all, pu_all, p)
                         for t in keep_rows]
            out = one_sided
        if one_sided is not None and any(o.any() for o in one_sided):
            messages.append(f"block {b}: {sum(int(o.sum()) for o in one_sided)} trunk(s) "
                            "seen from one side only, left out of the block's direction")
        fit_rows = [_on_lattice(t[1][~o], t[2][~o], spacing0)
                    for t, o in zip(keep_rows, out, strict=True)]
        if columns:
            messages.append(f"block {b}: each base at its trunk's solid column (across the "
                            f"row they stand {sc_col * 100:.1f} cm about their rows' lines, the "
                            f"rings' centres {sc_ring * 100:.1f} cm)")
            ang_b, _ = common_direction(fit_rows)
        elif pulses is not None:
            # each base by its own uncertainty (weeds beside a thin trunk in its ring)
            cols_b = _ring_columns(u_all, w_all, h_all, s_all, p)  # this frame's, once
            ang_b, _ = common_direction(fit_rows, pulls=[
                _pull_from_columns(fu, fv, cols_b, p) for fu, fv in fit_rows])
        else:
            ang_b, _ = common_direction(fit_rows)
    elif solid is not None:
        # thin trunks: each base where its solid column stands, layer by layer, along the row
        # (off the weed that drew the band's peak) and then across it
        s_all = solid[idx]
        placed = [(ru, _column_centres(tu, tv, u_all, w_all, h_all, s_all, v_m, p,
                                       spacing_m=spacing0), band_lo)
                  for ru, tu, tv, band_lo in keep_rows]
        keep_rows = _on_solid_columns(placed, spacing0, p, messages, b)
        if not keep_rows:
            return None
        ang_b, _ = common_direction([_on_lattice(t[1], t[2], spacing0) for t in keep_rows])
    bearing2 = float(_fold180(bearing + math.degrees(ang_b)))
    if len(keep_rows) == 1:
        messages.append(f"block {b}: a single row; no alleys between rows (its bearing comes "
                        "from its own trunks)")
    # re-express the block in the refined bearing
    u_all, w_all = _rotate(e[idx], n[idx], bearing2)
    # each thick-trunk base's pull by weeds in its ring (its own uncertainty in the last fit),
    # from the ring band's columns in this frame, made once for every row
    pulled = thick_trunks and solid is not None and pulses is not None and not columns
    cols_2 = _ring_columns(u_all, w_all, h_all, solid[idx], p) if pulled else None
    # thin trunks on a map with ray sums: every tree stands on a solid column
    thin_columns = solid is not None and not thick_trunks
    s_2 = solid[idx] if thin_columns else None
    rows = []
    for k, (_ru, tu, tv, band_lo) in enumerate(keep_rows):
        te, tn = _unrotate(tu, tv, bearing)
        tu2, tv2 = _rotate(te, tn, bearing2)
        order = np.argsort(tv2)
        out_fit = one_sided[k] if one_sided is not None else np.zeros(tv.size, bool)
        rows.append((tu2[order], tv2[order], band_lo, out_fit[order]))
    rows.sort(key=lambda r: float(np.median(r[0])))
    sp = [np.diff(r[1]) for r in rows if r[1].size >= 2]
    plant_spacing = float(np.median(np.concatenate(sp))) if sp else math.nan
    row_u = np.array([float(np.mean(r[0])) for r in rows])
    row_spacing = float(np.median(np.diff(row_u))) if row_u.size >= 2 else math.nan

    block = Block(b, bearing2, row_spacing, plant_spacing, frame_bearing_deg=frame_bearing)
    out_trees: list[dict] = []
    out_gaps: list[dict] = []
    reported: list[tuple] = []
    for tu, tv, band_lo, out_fit in rows:
        tu, tv, _ = _recentre_off_lattice(tu, tv, u_all, w_all, h_all, band_lo, plant_spacing,
                                          p)
        # per-row TLS line
        cu, cv, ang = _tls_line(tu, tv)
        row_bearing = float(_fold180(bearing2 + math.degrees(ang)))
        a_r = float(np.mean(tu))
        # planting positions: trunks plus the missing ones in the gaps
        pos_v = list(tv)
        miss_v: list[float] = []
        if math.isfinite(plant_spacing) and tv.size >= 2:
            dv = np.diff(tv)
            for k in np.flatnonzero(dv > p.gap_factor * plant_spacing):
                n_miss = int(round(dv[k] / plant_spacing)) - 1
                for q in range(1, max(n_miss, 0) + 1):
                    miss_v.append(float(tv[k] + dv[k] * q / (n_miss + 1)))
        # a planting position in a gap, or one beyond a row's end, with a crown over it like
        # the row's trees holds a tree whose trunk was not found (hidden in weeds, its
        # candidate dropped): no missing tree there, a tree at its crown's centre
        reach = (min(p.crown_half_width_m, 0.45 * row_spacing) if math.isfinite(row_spacing)
                 else p.crown_half_width_m)
        trunk_at = None
        if thin_columns and _column_search_m(plant_spacing, v_m, p) > 0:
            trunk_at = _solid_column_on_line(a_r, cv, ang, u_all, w_all, h_all, s_2, v_m, p,
                                             plant_spacing)
        crowned_v, miss_v = _crowned_positions(tv, miss_v, a_r, u_all, w_all, h_all, band_lo,
                                               plant_spacing, p, reach, trunk_at=trunk_at)
        pos_v += crowned_v
        all_v = np.array(sorted(pos_v + miss_v))
        is_miss = np.isin(all_v, np.array(miss_v)) if miss_v else np.zeros(all_v.size, bool)
        is_crowned = (np.isin(all_v, np.array(crowned_v)) if crowned_v
                      else np.zeros(all_v.size, bool))
        on_line = a_r + (all_v - cv) * math.tan(ang)
        all_u = np.where(is_miss | is_crowned, on_line, 0.0)
        all_u[~(is_miss | is_crowned)] = tu
        if crowned_v and thick_trunks:
            # a thick trunk under the crown shows its ring even where its band peak was lost
            ring_u, ring_v = _ring_centres(all_u[is_crowned], all_v[is_crowned], u_all, w_all,
                                           h_all, c_all, p)[:2]
            all_u[is_crowned], all_v[is_crowned] = ring_u, ring_v
        row_id = len(block.rows) + 1
        fit = np.ones(all_v.size, bool)
        fit[~(is_miss | is_crowned)] = ~out_fit
        pull = _pull_from_columns(all_u[~is_miss], all_v[~is_miss], cols_2, p) if pulled else None
        reported.append((all_u[~is_miss], all_v[~is_miss], tu, tv, fit[~is_miss], pull))
        # tree cells: half-way to each neighbour along the row, crown_half_width across
        mid = (all_v[1:] + all_v[:-1]) / 2
        half = plant_spacing / 2 if math.isfinite(plant_spacing) else 0.75
        lo_c = np.r_[all_v[0] - half, mid]
        hi_c = np.r_[mid, all_v[-1] + half]
        cw = min(p.crown_half_width_m, 0.45 * row_spacing) if math.isfinite(row_spacing) \
            else p.crown_half_width_m
        inrow = np.abs(u_all - float(np.mean(tu))) <= cw
        cand = np.flatnonzero(inrow & (w_all >= lo_c[0]) & (w_all < hi_c[-1]))
        cell = np.searchsorted(hi_c, w_all[cand], side="right")
        cell = np.minimum(cell, all_v.size - 1)
        gi = idx[cand]
        is_crown = hz[gi] >= band_lo + p.trunk_band_m
        stats = _cell_stats(cell, all_v.size, gi, is_crown, u_all[cand], w_all[cand], z_top,
                            density, v_m)
        # the top: only near the trunk along the row (a taller neighbour's crown reaches past
        # the half-way line over a short tree), across the row the whole crown (a V-trellis
        # leans its leaders into the alleys)
        near = np.abs(w_all[cand] - all_v[cell]) <= p.height_window_fraction * half * 2
        top_near = np.full(all_v.size, -np.inf)
        np.maximum.at(top_near, cell[near], z_top[gi][near])
        stats["top_z"] = np.where(np.isfinite(top_near), top_near, np.nan)
        # where the row's canopy dips between two trees (crowns that stand apart: a vase's
        # rim far off its trunk), each tree's crown reaches on to the dip
        ext_lo, ext_hi = _crown_reach(all_v, w_all[cand], z_top[gi], v_m,
                                      p.height_window_fraction * half * 2, p)
        top_window = stats["top_z"]
        stats["top_z"] = _tops_without_branches(cell[near], all_v, u_all[cand][near],
                                                w_all[cand][near], z_top[gi][near], v_m,
                                                stats["top_z"], is_miss, p,
                                                reach=(ext_lo, ext_hi))
        # a neighbour's branch found floating over a tree may float on past its window: such a
        # tree's crown is not taken beyond the window
        branched = stats["top_z"] < top_window - 1e-9
        stats["top_z"] = _tops_without_overhang(cell[near], all_v, w_all[cand][near],
                                                z_top[gi][near], v_m, stats["top_z"], is_miss,
                                                p.height_window_fraction * half * 2, p,
                                                reach=(ext_lo, ext_hi))
        stats["top_z"] = _tops_with_reach(all_v, w_all[cand], z_top[gi], stats["top_z"],
                                          is_miss | branched, ext_lo, ext_hi,
                                          p.height_window_fraction * half * 2)
        base_e, base_n = _unrotate(all_u, all_v, bearing2)
        base_x, base_y, _ = enu2row(base_e, base_n, np.zeros(all_v.size), map_angle)
        heights = stats["top_z"] - ground_fn(base_x, base_y)
        heights = np.where(is_miss, math.nan, heights)
        med = float(np.nanmedian(heights)) if np.any(np.isfinite(heights)) else math.nan
        small = np.isfinite(heights) & (heights < p.small_fraction * med)
        for k in range(all_v.size):
            out_trees.append({
                "row": 0, "block": b, "x": float(base_x[k]), "y": float(base_y[k]),
                "e": float(base_e[k]), "n": float(base_n[k]),
                "height_m": float(heights[k]),
                "crown_width_m": math.nan if is_miss[k] else float(stats["width"][k]),
                "crown_length_m": math.nan if is_miss[k] else float(stats["length"][k]),
                "volume_m3": 0.0 if is_miss[k] else float(stats["volume"][k]),
                "plant_area_m2": (math.nan if density is None else
                                  0.0 if is_miss[k] else float(stats["plant_area"][k])),
                "missing": bool(is_miss[k]), "small": bool(small[k]),
                "_row_local": row_id,
            })
        for k in np.flatnonzero(is_miss):
            out_gaps.append({"block": b, "row_local": row_id, "e": float(base_e[k]),
                             "n": float(base_n[k]), "x": float(base_x[k]),
                             "y": float(base_y[k])})
        v0 = float(np.min(all_v[~is_miss])) - half
        v1 = float(np.max(all_v[~is_miss])) + half
        ends_u = cu + (np.array([v0, v1]) - cv) * math.tan(ang)
        ee, en = _unrotate(ends_u, np.array([v0, v1]), bearing2)
        block.rows.append({
            "row_local": row_id, "block": b, "bearing_deg": row_bearing,
            "block_bearing_deg": bearing2, "trees": int(np.count_nonzero(~is_miss)),
            "missing": int(np.count_nonzero(is_miss)), "u_m": float(np.mean(tu)),
            "spacing_m": float(np.median(np.diff(tv))) if tv.size >= 2 else math.nan,
            "v_start_m": v0, "v_end_m": v1, "length_m": v1 - v0,
            "end_e": [float(a) for a in ee], "end_n": [float(a) for a in en],
            "median_height_m": med,
            "rms_residual_m": float(np.sqrt(np.mean(
                ((tu - cu) * math.cos(ang) - (tv - cv) * math.sin(ang)) ** 2))),
        })
    _refit_to_reported(block, reported, bearing2)
    return block, out_trees, out_gaps


def _crown_reach(tree_v, w, ztop, v_m, window_m, p: InventoryParams):
    """How far each tree's own crown reaches along the row, for its top: ``(lo, hi)`` (n,)
    metres in the block frame, at least ``window_m`` either side of ``tree_v`` (sorted).

    The row's along-row top profile (the highest voxel top ``ztop`` of the voxels at ``w`` per
    voxel-wide slice, over the whole crown across the row, widened by a slice each way so
    that a porous crown's missed slice is no gap) is searched between two neighbouring
    planting positions, from ``window_m`` of each towards the other, for its lowest slice
    (nearest the middle where several are as low). Where that slice is empty or at least
    ``apex_dip_m`` below the highest slice on each side of it, the crowns stand apart there
    and each reaches to it (a vase's rim stands far off its trunk, an apex off the trunk is
    still the tree's own). Where the canopy does not dip (crowns merged into a hedge, a taller
    neighbour's branch lying over a short tree), the reach stays ``window_m``. The row's end
    trees reach as far outwards as inwards."""
    n = tree_v.size
    lo = tree_v - window_m
    hi = tree_v + window_m
    if n < 2 or w.size == 0:
        return lo, hi
    w0 = float(w.min()) - v_m
    q = np.floor((w - w0) / v_m).astype(np.int64)
    prof = np.full(int(q.max()) + 3, -np.inf)
    np.maximum.at(prof, q + 1, ztop)
    prof = np.maximum(np.maximum(prof[:-2], prof[1:-1]), prof[2:])  # slice k at prof[k]
    centre = w0 + (np.arange(prof.size) + 0.5) * v_m
    for k in range(n - 1):  # one search per pair of neighbours
        a, b = np.searchsorted(centre, [tree_v[k] + window_m, tree_v[k + 1] - window_m])
        if b <= a:
            continue
        seg = prof[a:b]
        low = np.flatnonzero(seg <= seg.min())
        s = a + low[np.argmin(np.abs(centre[a:b][low] - 0.5 * (tree_v[k] + tree_v[k + 1])))]
        ka, kb = np.searchsorted(centre, [tree_v[k], tree_v[k + 1]])
        left = prof[min(ka, s):s + 1].max()
        right = prof[s:max(kb, s) + 1].max()
        if not np.isfinite(prof[s]) or min(left, right) - prof[s] >= p.apex_dip_m:
            hi[k] = lo[k + 1] = float(centre[s])
    lo[0] = tree_v[0] - (hi[0] - tree_v[0])
    hi[-1] = tree_v[-1] + (tree_v[-1] - lo[-1])
    return lo, hi


def _tops_with_reach(tree_v, w, ztop, top, skip, reach_lo, reach_hi, window_m):
    """Each tree's top ``top`` (n,) raised to the highest voxel top ``ztop`` of the voxels at
    ``w`` beyond its window (``window_m`` either side of ``tree_v``) within its crown's reach
    ``(reach_lo, reach_hi)`` (:func:`_crown_reach`); not where ``skip`` (n,) bool (empty
    planting positions; trees with a neighbour's branch over them, which may float on past
    the window and dip before its own tree's crown)."""
    out = top.copy()
    if w.size == 0 or tree_v.size == 0:
        return out
    k = np.clip(np.searchsorted(reach_hi, w, side="right"), 0, tree_v.size - 1)
    d = w - tree_v[k]
    beyond = (w >= reach_lo[k]) & (w < reach_hi[k]) & (np.abs(d) > window_m) & ~skip[k]
    ext = np.full(tree_v.size, -np.inf)
    np.maximum.at(ext, k[beyond], ztop[beyond])
    raise_ = np.isfinite(ext) & (~np.isfinite(out) | (ext > out))
    out[raise_] = ext[raise_]
    return out


def _tops_without_branches(cell, tree_v, u, w, ztop, v_m, top, is_miss, p: InventoryParams,
                           reach=None):
    """Each tree cell's top, leaving out a taller neighbour's branch reaching over it.

    A branch over a shorter tree floats: in the voxel columns under it, its voxels stand
    above an empty level with the tree's own crown below. When the cell's highest voxels
    float, lie off the trunk towards a neighbour whose own top is higher, and are thinner than
    ``branch_max_thickness_m``, the cell's top is the highest voxel that does not float. One
    pass per tree (a few dozen per row)."""
    out = top.copy()
    order = np.argsort(cell, kind="stable")
    bounds = np.searchsorted(cell[order], np.arange(tree_v.size + 1))
    for c in range(tree_v.size):
        if is_miss[c] or not np.isfinite(top[c]):
            continue
        sel = order[bounds[c]:bounds[c + 1]]
        if sel.size < 5:
            continue
        lev = np.round(ztop[sel] / v_m).astype(np.int64)
        ci = np.floor(u[sel] / v_m).astype(np.int64)
        cj = np.floor(w[sel] / v_m).astype(np.int64)
        col = ci * 1_000_003 + cj
        o = np.lexsort((-lev, col))
        cs, ls = col[o], lev[o]
        first = np.r_[True, cs[1:] != cs[:-1]]
        brk = ~first & (ls - np.r_[ls[:1], ls[:-1]] < -1)  # an empty level above this voxel
        # voxels below the first break of their column are the column's lower part
        run = np.cumsum(first)
        below = np.zeros(o.size, bool)
        seen = np.maximum.accumulate(np.where(brk, np.arange(o.size), -1))
        start = np.maximum.accumulate(np.where(first, np.arange(o.size), -1))
        below = seen >= start
        has_lower = np.zeros(run.max() + 1, bool)
        has_lower[run[below]] = True
        floating = np.zeros(sel.size, bool)
        floating[o] = ~below & has_lower[run]
        topl = lev.max()
        near_top = lev >= topl - 1
        if np.mean(floating[near_top]) < 0.5:
            continue
        cluster = floating & (lev >= topl - round(p.branch_max_thickness_m / v_m))
        if not np.any(~floating):
            continue
        offset = float(np.mean(w[sel][cluster])) - float(tree_v[c])
        nb = c + (1 if offset > 0 else -1)
        if nb < 0 or nb >= tree_v.size or not np.isfinite(top[nb]) or top[nb] <= top[c] - v_m:
            continue
        # the branch: what floats from its lowest level up
        lowest = lev[cluster].min()
        # and a column standing wholly at the branch's levels, nothing under it in the cell,
        # on the branch's side of the tree next to the floating part or out past the tree's
        # own crown at those levels (the branch's end over the window's edge): no crown of
        # the tree's own comes up to it from below. One on the far side is the tree's own
        # (a leader leaning away from the neighbour)
        bottom = np.full(run.max() + 1, np.iinfo(np.int64).max)
        np.minimum.at(bottom, run, ls)
        hanging = np.zeros(sel.size, bool)
        hanging[o] = bottom[run] >= lowest
        out_w = (w[sel] - float(tree_v[c])) * (1.0 if offset > 0 else -1.0)
        hanging &= out_w > 0
        if hanging.any():
            fl = floating & (lev >= lowest)
            d = np.arange(-1, 2)
            around = ((ci[fl][:, None, None] + d[None, :, None]) * 1_000_003
                      + cj[fl][:, None, None] + d[None, None, :])
            next_to = np.isin(col, around.ravel())
            own_there = ~floating & ~hanging & (lev >= lowest) & (out_w > 0)
            beyond = out_w > float(np.max(out_w[own_there], initial=0.0))
            hanging &= next_to | beyond
        drop = (floating | hanging) & (lev >= lowest)
        if not np.any(~drop):
            continue
        own = float(np.max(ztop[sel][~drop]))
        at = lev >= lowest
        # the share that touches is of the voxels under the branch (the along-row reach of
        # its floating part), not of the tree's own crown elsewhere at those levels
        cw = w[sel][cluster]
        under = at & (w[sel] >= cw.min() - v_m) & (w[sel] <= cw.max() + v_m)
        touching = round(own / v_m) >= lowest and np.mean(~drop[under]) < p.branch_touch_fraction
        # a branch resting on the apex lies over it, one going on past the window's end is cut
        # there: the part of either in the window is centred nearer the trunk than that of
        # one floating beside the apex
        side_w = w[sel][cluster] - float(tree_v[c])
        past = float(np.max(np.abs(side_w[side_w * offset > 0]), initial=0.0)) \
            >= float(np.max(np.abs(w[sel] - float(tree_v[c])))) - v_m
        if past and reach is not None:
            # not where the canopy dips towards that neighbour (a round crown's own dome)
            far = reach[1][c] - tree_v[c] if offset > 0 else tree_v[c] - reach[0][c]
            past = far <= float(np.max(np.abs(w[sel] - float(tree_v[c])))) + v_m
        if abs(offset) < (p.branch_min_offset_m / 2 if touching or past
                          else p.branch_min_offset_m):
            continue
        if touching:
            # no empty level between the branch and the apex in the few columns where they
            # touch: what joins the floating part at its levels is the branch
            drop = _joined(u[sel], w[sel], lev, drop, at, v_m)
            if np.any(~drop):
                own = float(np.max(ztop[sel][~drop]))
        out[c] = own
    return out


def _joined(u, w, lev, seed, among, v_m):
    """The voxels (``u, w`` metres, ``lev`` integer levels) of ``among`` (bool) joined to the
    ``seed`` (bool) voxels through face, edge or corner neighbours within ``among`` (bool,
    ``seed`` included)."""
    from scipy.ndimage import generate_binary_structure, label

    m = among | seed
    iu = np.floor(u[m] / v_m).astype(np.int64)
    iw = np.floor(w[m] / v_m).astype(np.int64)
    il = lev[m]
    iu, iw, il = iu - iu.min(), iw - iw.min(), il - il.min()
    grid = np.zeros((iu.max() + 1, iw.max() + 1, il.max() + 1), bool)
    grid[iu, iw, il] = True
    lab, _ = label(grid, structure=generate_binary_structure(3, 3))
    vox = lab[iu, iw, il]
    hit = np.unique(vox[seed[m]])
    out = seed.copy()
    out[np.flatnonzero(m)] = np.isin(vox, hit)
    return out


def _tops_without_overhang(cell, tree_v, w, ztop, v_m, top, is_miss, window_m,
                           p: InventoryParams, reach=None):
    """Each tree's top, leaving out a taller neighbour's branch resting on its crown.

    A branch lying on a shorter tree's crown (too close to it for an empty voxel level between)
    shows in the tree's along-row top profile (the highest voxel top per voxel-wide slice, over
    the whole crown across the row): the profile's highest slice is at the window's end towards
    the taller neighbour and stays high from there, then drops by more than
    ``overhang_step_m`` from one slice to the next; the tree's own top is the highest slice
    beyond that drop. Not from a side where the tree's crown ``reach`` ``(lo, hi)`` goes past
    the window (the canopy dips between the two trees). One pass per tree."""
    out = top.copy()
    order = np.argsort(cell, kind="stable")
    bounds = np.searchsorted(cell[order], np.arange(tree_v.size + 1))
    nb_bins = int(round(window_m / v_m))
    if nb_bins < 2:
        return out
    for c in range(tree_v.size):
        if is_miss[c] or not np.isfinite(top[c]):
            continue
        sel = order[bounds[c]:bounds[c + 1]]
        if sel.size < 5:
            continue
        q = np.clip(np.round((w[sel] - tree_v[c]) / v_m).astype(np.int64), -nb_bins, nb_bins)
        prof = np.full(2 * nb_bins + 1, -np.inf)
        np.maximum.at(prof, q + nb_bins, ztop[sel])
        prof = prof[np.isfinite(prof)]  # the window's ends: its last slices with voxels
        if prof.size < 3:
            continue
        hi = prof >= prof.max() - 1e-6
        if hi[0] == hi[-1]:
            continue  # the highest slices inside the window (or at both ends): its own top
        side = 1 if hi[-1] else -1
        if reach is not None and (reach[1][c] > tree_v[c] + window_m + 1e-9 if side > 0
                                  else reach[0][c] < tree_v[c] - window_m - 1e-9):
            continue  # the canopy dips towards that neighbour: nothing of it rests on this one
        nb = c + side
        if nb < 0 or nb >= tree_v.size or not np.isfinite(top[nb]) or top[nb] <= top[c] - v_m:
            continue
        seq = prof[::-1] if side > 0 else prof  # from the neighbour's end inwards
        steps = np.flatnonzero(seq[:-1] - seq[1:] > p.overhang_step_m)
        if steps.size == 0 or seq.size - steps[0] - 1 < 2:
            continue
        out[c] = float(np.max(seq[steps[0] + 1:]))
    return out


def _cell_stats(cell, n_cells, gi, is_crown, u, w, z_top, density, v_m):
    """Per tree cell: top, crown width/length, volume and plant area from its voxels."""
    top = np.full(n_cells, -np.inf)
    np.maximum.at(top, cell, z_top[gi])
    cc = cell[is_crown]
    vol = np.bincount(cc, minlength=n_cells) * v_m ** 3
    wmin = np.full(n_cells, np.inf)
    wmax = np.full(n_cells, -np.inf)
    lmin = np.full(n_cells, np.inf)
    lmax = np.full(n_cells, -np.inf)
    np.minimum.at(wmin, cc, u[is_crown])
    np.maximum.at(wmax, cc, u[is_crown])
    np.minimum.at(lmin, cc, w[is_crown])
    np.maximum.at(lmax, cc, w[is_crown])
    width = np.where(np.isfinite(wmin), wmax - wmin + v_m, 0.0)
    length = np.where(np.isfinite(lmin), lmax - lmin + v_m, 0.0)
    pa = None
    if density is not None:
        # plant area = ∫ PAD dV over the crown's voxels (m²)
        pa = np.bincount(cc, weights=density[gi][is_crown], minlength=n_cells) * v_m ** 3
    top = np.where(np.isfinite(top), top, np.nan)
    return {"top_z": top, "width": width, "length": length, "volume": vol,
            "plant_area": pa}


def match_trees(true_xy: np.ndarray, found_xy: np.ndarray, radius_m: float) -> np.ndarray:
    """One-to-one matching of found trees to true ones (nearest pairs first, within
    ``radius_m``). Returns ``match`` (n_true,) int: index into ``found_xy`` or −1."""
    from scipy.spatial import cKDTree

    true_xy = np.asarray(true_xy, np.float64).reshape(-1, 2)
    found_xy = np.asarray(found_xy, np.float64).reshape(-1, 2)
    match = np.full(true_xy.shape[0], -1, np.int64)
    if true_xy.shape[0] == 0 or found_xy.shape[0] == 0:
        return match
    kd = cKDTree(found_xy)
    pairs = kd.sparse_distance_matrix(cKDTree(true_xy), radius_m, output_type="ndarray")
    if pairs.size == 0:
        return match
    order = np.argsort(pairs["v"], kind="stable")
    used_f = np.zeros(found_xy.shape[0], bool)
    for k in order:  # pairs within the radius only: a handful per tree
        f, t = int(pairs["i"][k]), int(pairs["j"][k])
        if match[t] < 0 and not used_f[f]:
            match[t] = f
            used_f[f] = True
    return match


# --------------------------------------------------------------------------- outputs

ROW_COLUMNS = ("row", "block", "bearing_deg", "block_bearing_deg", "trees", "missing",
               "length_m", "median_height_m", "rms_residual_m")


def inventory_layers(inv: Inventory) -> dict:
    """The ``trees``, ``rows`` and ``gaps`` layers (shapely geometries in lon/lat and columns)
    for :func:`orchardmap.export.gis.write_gpkg`."""
    import shapely

    t = inv.trees
    tree_geoms = [shapely.Point(lo, la) for lo, la in zip(t["lon"], t["lat"], strict=True)]
    tree_cols = {c: t[c] for c in TREE_COLUMNS if c not in ("e", "n")}
    row_geoms = [shapely.LineString(list(zip(r["end_lon"], r["end_lat"], strict=True)))
                 for r in inv.rows]
    row_cols = {c: np.asarray([r[c] for r in inv.rows],
                              np.int64 if c in ("row", "block", "trees", "missing")
                              else np.float64) for c in ROW_COLUMNS}
    gap_geoms = [shapely.Point(g["lon"], g["lat"]) for g in inv.gaps]
    gap_cols = {"row": np.asarray([g["row"] for g in inv.gaps], np.int64),
                "block": np.asarray([g["block"] for g in inv.gaps], np.int64),
                "x": np.asarray([g["x"] for g in inv.gaps], np.float64),
                "y": np.asarray([g["y"] for g in inv.gaps], np.float64)}
    return {"trees": (tree_geoms, tree_cols), "rows": (row_geoms, row_cols),
            "gaps": (gap_geoms, gap_cols)}


def write_trees_csv(inv: Inventory, path) -> None:
    """The trees table as CSV (``TREE_COLUMNS`` but ENU; lat/lon with 9 decimals)."""
    import pandas as pd

    cols = [c for c in TREE_COLUMNS if c not in ("e", "n")]
    df = pd.DataFrame({c: inv.trees[c] for c in cols})
    for c in cols:
        if df[c].dtype.kind == "f":
            df[c] = df[c].round(9 if c in ("lat", "lon") else 4)
    df.to_csv(path, index=False, na_rep="")
