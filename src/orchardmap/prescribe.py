"""From the voxel map to the spray plan: per alley, direction, side, nozzle and station.

The sprayer drives each alley (the centre line between two rows fitted to the map's canopy) in
the direction(s) asked for; each side's nozzles face the near half of that side's row (the
canopy between the row's centre line and the alley). Per nozzle and per step along the alley
(``Sprayer.step_m``, by default the map's voxel, ≤ 0.25 m), the canopy it faces in its band
above the ground comes from the map alone:

- its *depth* ``d``: the envelope of the canopy from the row centre towards the alley, averaged
  over the band's layers and the step's slices (m). The envelope of a layer ends at the centre
  of its outermost voxel (the canopy's surface lies somewhere inside it); a layer counts the
  part of the band its canopy fills: the whole layer, except at the crown's base or top in
  that slice (no canopy in the layer below or above, anywhere across the half), where it ends
  at the voxel's lowest or highest point (``z_min_m``/``z_max_m``);
- its *volume*: occupied voxel volume in the cell (m³), for the coverage and waste figures;
- its *density*: the mean plant-area density of the cell's voxels (``leaf-area`` dose only).

Doses (``DOSES``):

- ``on-off``: the nozzle sprays its full flow where the band holds canopy, nothing elsewhere
  (the paper's minimum);
- ``volume``: tree-row-volume practice, ``q = 60·v·h·d·k`` L/min (v planned speed m/s, h band
  height m, d depth m, k dose L/m³);
- ``leaf-area``: the volume dose × ``min(1, PAD / PAD_ref)`` (needs a map with density).

A nozzle also opens for canopy within ``band_margin_m`` of its band (default 0 on a map with
its terrain grid, 0.1 m on the RTK plane's rougher ground). Flows are clamped to the nozzle's
range; under its minimum the nozzle is off (or at the minimum,
``Sprayer.below_min``); an on/off valve sprays its max flow whenever the dose asks for any flow
(any canopy in its band). Cells the map did not observe are sprayed at the uniform (full) rate.
Each command is issued a lead ``v·latency`` ahead of the canopy it is for (the plan's
``lat``/``lon`` are the antenna's position at the moment to issue it; ``station_m`` is where the
nozzle plane meets the canopy, from the alley's start in the driving direction).

Frames: the map's row frame (x across the rows, y along them, z up; metres). Direction ``+1``
drives towards +y (the row bearing), ``-1`` the other way; on ``+1`` the left side faces the row
at lower x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orchardmap.errors import InputError
from orchardmap.sprayer import Sprayer

__all__ = ["DOSES", "DOSE_LINE_PCT", "Block", "Plan", "canopy_cells", "dose_check", "fit_block",
           "ground_model", "make_plan"]

DOSES = ("on-off", "volume", "leaf-area")


@dataclass
class Block:
    """The block's rows and alleys in the map's row frame (metres).

    ``rows_x_m`` (R,) row centre lines; ``alleys_x_m`` (R−1,) alley centre lines (between
    neighbouring rows); ``y_min_m``/``y_max_m`` the canopy's extent along the rows;
    ``boundary_xy_m`` (4, 2) the block outline (half a row spacing beyond the outer rows,
    ``headland_m`` beyond the canopy's ends).
    """

    rows_x_m: np.ndarray
    y_min_m: float
    y_max_m: float
    headland_m: float = 1.0

    @property
    def alleys_x_m(self) -> np.ndarray:
        return (self.rows_x_m[1:] + self.rows_x_m[:-1]) / 2.0

    @property
    def row_spacing_m(self) -> float:
        return float(np.median(np.diff(self.rows_x_m))) if self.rows_x_m.size > 1 else 4.0

    @property
    def boundary_xy_m(self) -> np.ndarray:
        half = self.row_spacing_m / 2.0
        x0, x1 = self.rows_x_m[0] - half, self.rows_x_m[-1] + half
        y0, y1 = self.y_min_m - self.headland_m, self.y_max_m + self.headland_m
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


#: the plausible height of the ground cover over the soil (m): the terrain grid under the
#: mapping vehicle's path less its wheels' level; outside it the grid is used as it is
GRASS_RANGE_M = (0.0, 0.3)


def ground_model(vmap, antenna_height_m: float = 2.0):
    """The ground height ``z(x_row, y_row)`` (m, row frame) under the map, and where it is from.

    The map's own terrain grid (``VoxelMap.ground_z_at``) when it has one: the top of the
    ground returns, i.e. the grass. The sprayer's nozzle heights are above the soil its wheels
    stand on, so the grid is lowered by the grass height the map measures where the mapping
    vehicle drove: the median over the build's antenna path (``build_summary["path"]``) of the
    grid under it less the wheels' level (the antenna less ``antenna_height_m``). An offset
    outside :data:`GRASS_RANGE_M` is not applied (a wrong antenna height, most likely) and
    warned about. Without a terrain grid, the plane the RTK path drove on, lowered by the
    antenna's height: the map's origin is its first fix (z = 0 at the antenna) and the
    build's ``attitude.terrain_gradient`` gives the plane's slope.

    Returns
    -------
    (callable, str, dict)
        ``z_ground(x, y) -> ndarray`` (broadcast shape), a one-line description, and the
        offset's record: ``offset_m`` (applied, m; 0 when none), ``measured_m`` (or None),
        ``samples``, ``source``, ``warning`` (or None).
    """
    fn = getattr(vmap, "ground_z_at", None)
    if callable(fn):
        try:
            probe = np.asarray(fn(np.zeros(1), np.zeros(1)), np.float64)
        except InputError:
            probe = None
        if probe is not None and probe.shape == (1,):
            def z_grid(xq, yq, _fn=fn):
                z = np.asarray(_fn(xq, yq), np.float64)
                if np.isnan(z).any():  # outside the grid's filled extent: nearest plane value
                    z = np.where(np.isnan(z), _plane(xq, yq), z)
                return z

            _plane = _path_plane(vmap, antenna_height_m)
            rec = _grass_offset(vmap, fn, antenna_height_m)
            off = rec["offset_m"]
            if off == 0.0:
                desc = "the map's terrain grid" + (
                    f" (not lowered: {rec['warning']})" if rec["warning"] else
                    f" (not lowered: {rec['source']})")
                return z_grid, desc, rec

            def z_soil(xq, yq, _off=off):
                return z_grid(xq, yq) - _off

            return z_soil, (
                f"the map's terrain grid lowered by {100 * off:.1f} cm to the soil: "
                f"{rec['source']}"), rec
    rec = {"offset_m": 0.0, "measured_m": None, "samples": 0, "warning": None,
           "source": "no terrain grid"}
    return _path_plane(vmap, antenna_height_m), (
        f"no terrain grid in the map: the RTK path's plane {antenna_height_m:g} m below the "
        f"antenna"), rec


def _grass_offset(vmap, grid_z_at, antenna_height_m: float) -> dict:
    """The terrain grid's height over the mapping vehicle's wheels along its path (m)."""
    path = (vmap.build_summary or {}).get("path") or {}
    try:
        xyz = np.array([path.get("x_m") or [], path.get("y_m") or [], path.get("z_m") or []],
                       np.float64)
    except (TypeError, ValueError):
        xyz = np.zeros((3, 0))
    rec = {"offset_m": 0.0, "measured_m": None, "samples": 0, "warning": None,
           "source": "the map holds no antenna path (built before it was kept, or merged)"}
    if xyz.ndim != 2 or xyz.shape[1] == 0:
        return rec
    zg = np.asarray(grid_z_at(xyz[0], xyz[1]), np.float64)
    d = zg - (xyz[2] - antenna_height_m)
    d = d[np.isfinite(d)]
    rec["samples"] = int(d.size)
    if d.size == 0:
        rec["source"] = "the antenna path lies outside the terrain grid"
        return rec
    med = float(np.median(d))
    rec["measured_m"] = round(med, 4)
    src = (f"the grid {100 * med:.1f} cm above the mapping vehicle's wheels (median over "
           f"{d.size} samples of its RTK path less the antenna's {antenna_height_m:g} m)")
    lo, hi = GRASS_RANGE_M
    if not lo <= med <= hi:
        rec["warning"] = (f"{src}, outside {100 * lo:g}-{100 * hi:g} cm: is the antenna height "
                          f"({antenna_height_m:g} m, --antenna-height) right? the grid is used "
                          f"as it is")
        rec["source"] = src
        return rec
    rec["offset_m"], rec["source"] = med, src
    return rec


def _path_plane(vmap, antenna_height_m: float):
    grad = ((vmap.build_summary or {}).get("attitude") or {}).get("terrain_gradient") or [0, 0]
    try:
        gx, gy = (float(grad[0]), float(grad[1]))
    except (TypeError, ValueError, IndexError):
        gx = gy = 0.0
    if not (math.isfinite(gx) and math.isfinite(gy)):
        gx = gy = 0.0

    def z_plane(xq, yq):
        xq, yq = np.broadcast_arrays(np.asarray(xq, np.float64), np.asarray(yq, np.float64))
        return gx * xq + gy * yq - antenna_height_m

    return z_plane


def fit_block(vmap, ground, *, min_canopy_m: float = 0.5, gap_m: float = 1.0) -> Block:
    """Rows from the canopy's voxels: clusters of occupied x columns separated by ≥ ``gap_m``
    of empty ones; each row's centre line from its crowns' extent across the row
    (:func:`_row_lines`; the rows run along y).

    Raises
    ------
    InputError
        No canopy above ``min_canopy_m``, or fewer than two rows (no alley).
    """
    v = vmap.voxel_m
    x = (vmap.i.astype(np.float64) + 0.5) * v
    y = (vmap.j.astype(np.float64) + 0.5) * v
    z = (vmap.k.astype(np.float64) + 0.5) * v
    zag = z - ground(x, y)
    canopy = zag >= min_canopy_m
    if not canopy.any():
        raise InputError(f"the map holds no canopy {min_canopy_m} m or more above the ground")
    xc = np.sort(x[canopy])
    breaks = np.flatnonzero(np.diff(xc) >= gap_m)
    parts = np.split(xc, breaks + 1)
    rows = np.array([float(np.median(p)) for p in parts if p.size >= 10])
    if rows.size < 2:
        raise InputError(f"found {rows.size} tree row(s) in the map; a prescription needs two "
                         f"or more (an alley between them)")
    layer = np.floor(zag[canopy] / v).astype(np.int64)
    rows = _row_lines(x[canopy], vmap.j[canopy].astype(np.int64), layer, rows, v)
    yc = y[canopy]
    return Block(rows, float(yc.min() - v / 2), float(yc.max() + v / 2))


def _row_lines(x: np.ndarray, j: np.ndarray, layer: np.ndarray, rough_x_m: np.ndarray,
               v: float, one_sided_m: float | None = None) -> np.ndarray:
    """Each row's centre line (x, m) from its canopy voxels' extent across the row.

    ``x`` (P,) voxel centres (m), ``j`` (P,) their slice along the row, ``layer`` (P,) their
    0.1 m layer above the ground, ``rough_x_m`` (R,) the rows' first estimate (the voxels'
    median x). Per slice and layer the crown spans ``lo``…``hi`` (outermost voxel centres);
    the line is the mean of ``(lo + hi) / 2``, a continuous estimate (a median of voxel
    centres sits on the voxel grid, up to half a voxel off).

    A row the drive saw from one side only (the block's first or last row when the alley
    outside it was not driven: its crowns narrower than the inner rows' by more than
    ``one_sided_m``, default half a voxel, their far side in their own shadow) takes its line from
    its seen edge, one crown half-width in (the inner rows' mean half-width of the same layer).
    The depth the sprayer doses is measured from the line: on the demo, the outer rows' lines
    from the midpoint were 6–8 cm towards the alley, a quarter of the depth at the crown's top.
    """
    one_sided_m = v / 2.0 if one_sided_m is None else one_sided_m
    n = rough_x_m.size
    bounds = (rough_x_m[1:] + rough_x_m[:-1]) / 2.0
    r = np.searchsorted(bounds, x)
    spacing = float(np.median(np.diff(rough_x_m)))
    near = np.abs(x - rough_x_m[r]) <= spacing / 2.0
    r, x, j, layer = r[near], x[near], j[near], layer[near]
    key = (r * (int(j.max() - j.min()) + 1) + (j - j.min())) * (int(layer.max() - layer.min()) + 1
                                                                ) + (layer - layer.min())
    order = np.lexsort((x, key))
    ks = key[order]
    start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    lo = x[order][start]
    hi = x[order][np.r_[start[1:], ks.size] - 1]
    row_of, lay_of = r[order][start], layer[order][start]
    lines = rough_x_m.astype(np.float64).copy()
    width = np.full(n, np.nan)
    for q in range(n):
        m = row_of == q
        if m.any():
            lines[q] = float(np.mean((lo[m] + hi[m]) / 2.0))
            width[q] = float(np.mean(hi[m] - lo[m]))
    if n < 3:
        return lines
    inner = (row_of > 0) & (row_of < n - 1)
    lays = np.unique(lay_of[inner])
    half_w = np.bincount(np.searchsorted(lays, lay_of[inner]),
                         weights=(hi[inner] - lo[inner]) / 2.0, minlength=lays.size) / np.maximum(
        np.bincount(np.searchsorted(lays, lay_of[inner]), minlength=lays.size), 1)
    if np.isnan(width[1:-1]).all():
        return lines
    inner_w = float(np.nanmedian(width[1:-1]))
    for q, seen_hi in ((0, True), (n - 1, False)):
        m = (row_of == q) & np.isin(lay_of, lays)
        if not m.any() or not width[q] < inner_w - one_sided_m:
            continue
        hw = half_w[np.searchsorted(lays, lay_of[m])]
        lines[q] = float(np.mean(hi[m] - hw)) if seen_hi else float(np.mean(lo[m] + hw))
    return lines


@dataclass
class Cells:
    """The canopy each nozzle faces, arrays (A alleys, 2 halves, S stations, N nozzles).

    Half 0 faces the row at the alley's lower x, half 1 the row at higher x. Station ``s``
    spans ``y0_m + [s, s + 1) · step_m``. ``near``: canopy in the band or within the
    sprayer's ``band_margin_m`` of it (the nozzle opens for it).
    """

    depth_m: np.ndarray
    volume_m3: np.ndarray
    pad: np.ndarray
    observed: np.ndarray
    near: np.ndarray
    y0_m: float
    step_m: float
    density_source: str | None = None
    observed_source: str = ""
    #: the map's canopy (above ``min_canopy_m``, in the rows) in all, and the part of it
    #: wholly above the highest band or below the lowest (m³): what no nozzle faces
    canopy_m3: float = 0.0
    above_bands_m3: float = 0.0
    below_bands_m3: float = 0.0

    @property
    def n_stations(self) -> int:
        return self.depth_m.shape[2]


def _density(vmap) -> tuple[np.ndarray | None, str | None]:
    """Plant area density per occupied voxel (m²/m³; NaN where not known) and its source, or
    (None, None) when the map has no density."""
    if getattr(vmap, "has_rays", False) and callable(getattr(vmap, "pad_at", None)):
        c = vmap.centres()
        return (np.asarray(vmap.pad_at(c[:, 0], c[:, 1], c[:, 2]), np.float64),
                "the map's plant area density (ray sums)")
    for name in ("pad_m2_m3", "pad"):
        col = getattr(vmap, name, None)
        if col is not None and not callable(col) and np.shape(col) == (len(vmap),):
            return np.asarray(col, np.float64), f"map column {name}"
    if getattr(vmap, "rays_through", None) is not None:
        p = np.clip(vmap.density(), 0.0, 0.999)
        # Beer–Lambert through one voxel, G = 0.5 (spherical leaf angles)
        return -np.log1p(-p) / (0.5 * vmap.voxel_m), "hits / (hits + pass-throughs)"
    return None, None


def _ray_states(vmap):
    """(i, j, k, state) of every voxel rays reached (state 0 unobserved, 1 observed empty,
    2 plant), or None for a map without ray sums."""
    if not getattr(vmap, "has_rays", False) or not callable(getattr(vmap, "ray_voxels", None)):
        return None
    rv = vmap.ray_voxels()
    try:
        return (np.asarray(rv["i"]), np.asarray(rv["j"]), np.asarray(rv["k"]),
                np.asarray(rv["state"]))
    except (KeyError, TypeError):
        return None


def canopy_cells(vmap, block: Block, sprayer: Sprayer, ground, *,
                 min_canopy_m: float = 0.5, need_density: bool = False,
                 band_margin_m: float = 0.0) -> Cells:
    """Depth, volume, density and observed state of every (alley, half, station, nozzle) cell.

    Voxels below ``min_canopy_m`` above the ground (trunks, weeds, grass) are not canopy.
    """
    v = vmap.voxel_m
    step = sprayer.plan_step_m(v)
    x = (vmap.i.astype(np.float64) + 0.5) * v
    y = (vmap.j.astype(np.float64) + 0.5) * v
    z = (vmap.k.astype(np.float64) + 0.5) * v
    zag = z - ground(x, y)
    rows = block.rows_x_m
    r = np.clip(np.searchsorted((rows[1:] + rows[:-1]) / 2.0, x), 0, rows.size - 1)
    dx = x - rows[r]
    east = dx >= 0  # canopy on the row's +x side faces the alley after it
    alley = np.where(east, r, r - 1)
    half = np.where(east, 0, 1)
    n_alleys = rows.size - 1
    keep = (zag >= min_canopy_m) & (alley >= 0) & (alley < n_alleys) & (
        np.abs(dx) <= block.row_spacing_m / 2.0)
    y0 = math.floor(block.y_min_m / step) * step
    n_st = max(1, math.ceil((block.y_max_m - y0) / step))
    pad_all, dsrc = _density(vmap)
    if need_density and pad_all is None:
        raise InputError("the leaf-area dose needs plant area density in the map (ray counts: "
                         "rays_through or a PAD column); this map has point counts only")
    n_noz = sprayer.n_nozzles
    lo, hi = sprayer.column("band_low_m"), sprayer.column("band_high_m")
    # first per voxel slice along y (index j), then slices -> stations: a slice belongs to the
    # station holding its centre; a station holding no slice centre (voxels longer than the
    # step) takes the slice under its own centre
    j_lo = math.floor(y0 / v)
    n_j = math.ceil((y0 + n_st * step) / v) - j_lo + 1
    jj = vmap.j.astype(np.int64) - j_lo
    keep &= (jj >= 0) & (jj < n_j)
    sel = np.flatnonzero(keep)
    a, h, jsel = alley[sel], half[sel], jj[sel]
    # the canopy's surface lies somewhere inside the outermost voxel of a layer: its centre is
    # the unbiased estimate of where (its outer face overstates the depth by half a voxel)
    ext = np.abs(dx[sel])
    k = vmap.k[sel].astype(np.int64)
    k -= k.min() if k.size else 0
    n_k = int(k.max()) + 1 if k.size else 1
    flat_n = n_alleys * 2 * n_j
    d_slice = np.zeros((n_alleys, 2, n_j, n_noz))
    v_slice = np.zeros_like(d_slice)
    near_slice = np.zeros_like(d_slice)
    margin = band_margin_m
    p_sum = np.zeros_like(d_slice)
    p_vol = np.zeros_like(d_slice)
    pad_sel = None if pad_all is None else pad_all[sel]
    zs = zag[sel]
    p_lo, p_hi = _point_heights(vmap, sel, zs, v)
    f_lo, f_hi = _filled_heights((a * 2 + h) * n_j + jsel, k, zs, v, p_lo, p_hi)
    for n in range(n_noz):  # a handful of nozzles; every voxel of the band at once
        # a voxel is in a band where its points are: voxels straddle band edges, and at a
        # crown's base or top the points often fill only part of the outer voxel
        # (1 µm: points that only touch the band's edge are not in it)
        near = (p_hi > lo[n] - margin + 1e-6) & (p_lo < hi[n] + margin - 1e-6)
        near_slice[..., n] = np.bincount((a[near] * 2 + h[near]) * n_j + jsel[near],
                                         minlength=flat_n).reshape(n_alleys, 2, n_j)
        # the part of each voxel's height inside the band that its points span (for the depth
        # and volume): a crown's base or top fills only part of its outer voxels
        part = np.clip(np.minimum(f_hi, hi[n]) - np.maximum(f_lo, lo[n]), 0.0, v)
        part = np.where((p_hi > lo[n] + 1e-6) & (p_lo < hi[n] - 1e-6), part, 0.0)
        inb = part > 1e-6
        if not inb.any():
            continue
        part = part[inb]
        cell = (a[inb] * 2 + h[inb]) * n_j + jsel[inb]
        # envelope per (slice, layer k): the outermost voxel from the row centre
        key = cell * n_k + k[inb]
        order = np.lexsort((ext[inb], key))
        ks = key[order]
        last = np.flatnonzero(np.r_[ks[1:] != ks[:-1], True])
        pick = order[last]
        area = np.bincount(cell[pick], weights=ext[inb][pick] * part[pick], minlength=flat_n)
        d_slice[..., n] = (area / (hi[n] - lo[n])).reshape(n_alleys, 2, n_j)
        v_slice[..., n] = (np.bincount(cell, weights=part, minlength=flat_n) * v * v
                           ).reshape(n_alleys, 2, n_j)
        if pad_sel is not None:
            pv = pad_sel[inb]
            fin = np.isfinite(pv)  # voxels without a density leave the mean
            p_sum[..., n] = np.bincount(cell[fin], weights=pv[fin] * part[fin] * v * v,
                                        minlength=flat_n).reshape(n_alleys, 2, n_j)
            p_vol[..., n] = np.bincount(cell[fin], weights=part[fin] * v * v,
                                        minlength=flat_n).reshape(n_alleys, 2, n_j)
    yc = (np.arange(n_j) + j_lo + 0.5) * v
    st_of_j = np.floor((yc - y0) / step).astype(np.int64)
    inside = (st_of_j >= 0) & (st_of_j < n_st)
    weights = np.zeros((n_st, n_j))
    weights[st_of_j[inside], np.flatnonzero(inside)] = 1.0
    per_st = weights.sum(1)
    vol_w = weights.copy()
    empty = per_st == 0
    if empty.any():
        yw = y0 + (np.flatnonzero(empty) + 0.5) * step
        jw = np.clip(np.floor(yw / v).astype(np.int64) - j_lo, 0, n_j - 1)
        weights[np.flatnonzero(empty), jw] = 1.0
        vol_w[np.flatnonzero(empty), jw] = step / v
    depth = np.einsum("sj,ahjn->ahsn", weights / weights.sum(1, keepdims=True), d_slice)
    vol = np.einsum("sj,ahjn->ahsn", vol_w, v_slice)
    near = np.einsum("sj,ahjn->ahsn", weights, near_slice) > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        pad = np.einsum("sj,ahjn->ahsn", weights, p_sum) / np.einsum(
            "sj,ahjn->ahsn", weights, p_vol)
    observed, osrc = _observed(vmap, block, ground, lo, hi, y0, step, n_st)
    vox = v ** 3
    return Cells(depth, vol, pad, observed, near, y0, step, dsrc, osrc,
                 canopy_m3=float(sel.size * vox),
                 above_bands_m3=float(np.count_nonzero(p_lo >= hi.max()) * vox),
                 below_bands_m3=float(np.count_nonzero(p_hi <= lo.min()) * vox))


def _filled_heights(cell: np.ndarray, k: np.ndarray, zag_centre: np.ndarray, v: float,
                    p_lo: np.ndarray, p_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bottom and top of the canopy inside each selected voxel above the ground (m).

    ``cell`` (P,): the voxel's (alley, half, slice) index, ``k`` (P,) its layer. Where the
    slice's canopy goes on in the layer above (below), anywhere across the half, the voxel's
    layer is filled through its top (bottom); where it does not, the layer is the crown's top
    (base) in that slice and the canopy ends at the voxel's highest (lowest) point.

    The layer, not the voxel's own column, decides: above its widest level a crown narrows,
    so the outermost voxel of each layer (the one the envelope takes) has no voxel over it
    though the crown goes on above, further in. Cutting that voxel at its highest point took
    a quarter to a half of the depth off the crown's upper layers (the envelope's volume
    0.84, 0.74, 0.60 of the true canopy in the demo's three top bands); per layer, the
    envelope is the midpoint rule of the crown's section across the row.
    """
    if cell.size == 0:
        return p_lo, p_hi
    n_k = int(k.max()) + 3  # a free layer above and below: no wrap to the next slice
    key = cell.astype(np.int64) * n_k + (k.astype(np.int64) + 1)
    ks = np.unique(key)

    def has(q):
        pos = np.clip(np.searchsorted(ks, q), 0, ks.size - 1)
        return ks[pos] == q

    above, below = has(key + 1), has(key - 1)
    return (np.where(below, zag_centre - v / 2, p_lo),
            np.where(above, zag_centre + v / 2, p_hi))


def _point_heights(vmap, sel: np.ndarray, zag_centre: np.ndarray, v: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest point of each selected voxel above the ground (m): the map's
    ``z_min_m``/``z_max_m`` moved by the same ground as the voxel centre, clipped to the
    voxel; the voxel's own bottom and top where the map does not hold them."""
    bot, top = zag_centre - v / 2, zag_centre + v / 2
    zmin, zmax = getattr(vmap, "z_min_m", None), getattr(vmap, "z_max_m", None)
    if zmin is None or zmax is None or np.shape(zmin) != (len(vmap),):
        return bot, top
    zc = (vmap.k[sel].astype(np.float64) + 0.5) * v
    lo = np.asarray(zmin, np.float64)[sel] - zc + zag_centre
    hi = np.asarray(zmax, np.float64)[sel] - zc + zag_centre
    ok = np.isfinite(lo) & np.isfinite(hi) & (hi >= lo)
    lo = np.where(ok, np.clip(lo, bot, top), bot)
    hi = np.where(ok, np.clip(hi, bot, top), top)
    return lo, hi


def _observed(vmap, block: Block, ground, lo, hi, y0: float, step: float, n_st: int,
              slab_m: float = 1.0, min_seen: float = 0.5) -> tuple[np.ndarray, str]:
    """Observed state per (alley, half, station, nozzle) cell.

    With ray sums in the map a cell is observed when it holds plant, or when at least
    ``min_seen`` of the voxels of its slab (from the row centre ``slab_m`` towards the alley,
    the band's height, the station's length) were seen (observed empty or plant); voxels the
    file does not hold are unobserved. Without ray sums every cell counts as observed.
    """
    n_alleys = block.rows_x_m.size - 1
    shape = (n_alleys, 2, n_st, lo.size)
    states = _ray_states(vmap)
    if states is None:
        return np.ones(shape, bool), ("no observed-state in the map (point counts only): a "
                                      "cell without canopy voxels is taken as seen empty")
    v = vmap.voxel_m
    i, j, k, state = states
    x, y, z = ((a.astype(np.float64) + 0.5) * v for a in (i, j, k))
    zag = z - ground(x, y)
    rows = block.rows_x_m
    r = np.clip(np.searchsorted((rows[1:] + rows[:-1]) / 2.0, x), 0, rows.size - 1)
    dx = x - rows[r]
    east = dx >= 0
    alley = np.where(east, r, r - 1)
    half = np.where(east, 0, 1)
    slab = min(slab_m, block.row_spacing_m / 2.0)
    st = np.floor((y - y0) / step).astype(np.int64)
    keep = (alley >= 0) & (alley < n_alleys) & (np.abs(dx) < slab) & (st >= 0) & (st < n_st)
    seen = np.zeros(shape)
    plant = np.zeros(shape, bool)
    for n in range(lo.size):
        m = keep & (zag >= lo[n]) & (zag < hi[n])
        flat = ((alley[m] * 2 + half[m]) * n_st + st[m])
        seen[..., n] = np.bincount(flat, weights=(state[m] >= 1).astype(float),
                                   minlength=n_alleys * 2 * n_st).reshape(n_alleys, 2, n_st)
        plant[..., n] = np.bincount(flat, weights=(state[m] == 2).astype(float),
                                    minlength=n_alleys * 2 * n_st).reshape(n_alleys, 2,
                                                                            n_st) > 0
    total = (slab / v) * ((hi - lo) / v) * max(step / v, 1.0)
    observed = plant | (seen >= min_seen * total[None, None, None, :])
    return observed, (f"the map's ray states: a cell is observed with plant in it or "
                      f"{min_seen:.0%} of its voxels seen")


@dataclass
class Plan:
    """The spray plan: flows per (alley, direction, station, section) and its geometry.

    ``half_rate_l_min`` / ``half_on`` (A, 2, W, N): the same flows by alley half and canopy
    window, whatever the direction (what the ISOXML grid and shapefile hold).
    ``rate_l_min`` (A, D, S, 2·N) float64 and ``on`` (A, D, S, 2·N) bool; sections are the
    sprayer's sides in ``sprayer.sides`` order, each its nozzles lowest first. ``directions``
    (D,) of ±1. Station ``s`` of direction ``+1`` is canopy window ``y0_m + [s, s+1)·step_m``;
    of ``-1`` the same window index counted from the other end (``rate_l_min[:, d, s]`` is the
    window met s-th in that direction).
    """

    sprayer: Sprayer
    dose: str
    block: Block
    cells: Cells
    directions: tuple[int, ...]
    rate_l_min: np.ndarray
    on: np.ndarray
    uniform_l_min: np.ndarray
    half_rate_l_min: np.ndarray
    half_on: np.ndarray
    info: dict = field(default_factory=dict)
    #: (A, 2, W, N) the flow the dose asks for at the planned speed before the nozzles'
    #: range and valves are applied (L/min; 0 without canopy); None for the on-off dose
    want_l_min: np.ndarray | None = None
    #: :func:`dose_check`'s figures and warnings (None for the on-off dose)
    dose_check: dict | None = None

    @property
    def n_stations(self) -> int:
        return self.rate_l_min.shape[2]

    def window_index(self, d: int) -> np.ndarray:
        """Canopy window index of each station in direction ``directions[d]`` (S,)."""
        s = np.arange(self.n_stations)
        return s if self.directions[d] > 0 else self.n_stations - 1 - s

    def section_half(self, d: int) -> np.ndarray:
        """For direction ``directions[d]``: the alley half (0 low x, 1 high x) each section
        faces (2·N,)."""
        n = self.sprayer.n_nozzles
        left = 0 if self.directions[d] > 0 else 1
        halves = [left if side == "left" else 1 - left for side in self.sprayer.sides]
        return np.repeat(np.array(halves), n)

    def cell_volume_l(self) -> np.ndarray:
        """Litres each (alley, direction, station, section) command sprays over its step."""
        return self.rate_l_min / 60.0 * self.cells.step_m / self.sprayer.planned_speed_m_s


def _flows(sprayer: Sprayer, dose: str, cells: Cells, ref_pad: float | None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Flow (L/min), on-state and the flow the dose asks for (None for on-off) per cell
    (A, 2, S, N)."""
    vmax = sprayer.column("flow_max_l_min")
    vmin = sprayer.min_flow_l_min()
    has = cells.near
    asked = None
    if dose == "on-off":
        want = np.where(has, vmax, 0.0)
    else:
        h = sprayer.column("band_high_m") - sprayer.column("band_low_m")
        want = 60.0 * sprayer.planned_speed_m_s * h * cells.depth_m * sprayer.dose_l_m3
        if dose == "leaf-area":
            factor = np.where(np.isfinite(cells.pad), np.minimum(1.0, cells.pad / ref_pad), 1.0)
            want = want * factor
        # canopy only at the band's margin asks for the least the nozzle gives
        want = np.where(has, np.maximum(want, 1e-6), 0.0)
        asked = want
    if sprayer.valve.kind == "on-off":
        # an on/off valve cannot modulate: any canopy gets the full flow (never underdosed)
        on = want > 0
        rate = np.where(on, vmax, 0.0)
    else:
        rate = np.minimum(want, vmax)
        under = (rate > 0) & (rate < vmin)
        rate = np.where(under, vmin if sprayer.below_min == "min" else 0.0, rate)
        on = rate > 0
    # what the map did not see is sprayed at the uniform rate
    rate = np.where(cells.observed, rate, vmax)
    on = on | ~cells.observed
    return rate, on, asked


#: The delivered-dose line a modulated plan is checked against (docs/spray.md): this share of
#: the canopy volume dosed within 80–120 % of the target.
DOSE_LINE_PCT = 90.0
#: The speeds a volume dose should hold over (a drive's speed changes), m/s.
SPEED_RANGE_M_S = (0.8, 2.0)
_SPEED_SCAN_M_S = tuple(round(0.4 + 0.1 * i, 1) for i in range(27))  # 0.4 … 3.0 m/s


def _units(plan: Plan, unit_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plan's units, alley × half × ``unit_m`` of row × nozzle band: where each starts
    along the stations, the flow the dose asks (L/min at the planned speed) and the canopy
    volume (m³) per unit; the same at every speed."""
    per_unit = max(1, int(round(unit_m / plan.cells.step_m)))
    starts = np.arange(0, plan.half_rate_l_min.shape[2], per_unit)
    asked = np.add.reduceat(plan.want_l_min, starts, axis=2)
    vol = np.add.reduceat(plan.cells.volume_m3, starts, axis=2)
    return starts, asked, vol


def _unit_doses(plan: Plan, speed_m_s: float, units
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """The dose the plan delivers at ``speed_m_s`` over the dose it asks for, and the canopy
    volume (m³), per unit (:func:`_units`, flattened); and the litres delivered over the
    litres asked in all.

    The flows are the controller's at that speed (a modulated plan scaled by speed / planned
    speed within the nozzles' range at the pressure the speed allows; on/off valves as
    planned), in litres per metre of row (flow / speed) against what the dose asks at the
    planned speed."""
    from orchardmap.prescription import scale_flows

    sp = plan.sprayer
    starts, asked, vol = units
    f = speed_m_s / sp.planned_speed_m_s
    rate = plan.half_rate_l_min
    if plan.dose != "on-off" and sp.valve.kind == "pwm":
        rate = scale_flows(rate, f, sp.min_flow_l_min(), sp.column("flow_max_l_min"),
                           sp.flow_scale_max, sp.below_min)
    got = np.add.reduceat(rate / f, starts, axis=2)
    ok = (asked > 0) & (vol > 0)
    return np.where(ok, got / np.where(ok, asked, 1.0), np.nan).ravel(), \
        np.where(ok, vol, 0.0).ravel(), float(got[ok].sum() / asked[ok].sum()) if ok.any() \
        else float("nan")


def _within_pct(ratio: np.ndarray, vol: np.ndarray) -> float:
    total = vol.sum()
    inside = (ratio >= 0.8) & (ratio <= 1.2)
    return float(100 * vol[inside].sum() / total) if total > 0 else float("nan")


def _span(values: np.ndarray, digits: int = 2) -> str:
    lo, hi = float(np.min(values)), float(np.max(values))
    return f"{lo:.{digits}f}" if round(lo, digits) == round(hi, digits) else \
        f"{lo:.{digits}f}–{hi:.{digits}f}"


def dose_check(plan: Plan, unit_m: float = 1.0) -> dict:
    """Can this sprayer deliver the plan's dose on this map's canopy? Figures and warnings.

    From the map alone (the plan's cells, not a simulator's truth): per ``unit_m`` of row
    (about a tree's side), alley half and nozzle band, the dose the plan's flows deliver
    against the dose asked — the flow the dose asks for, ``60·v·h·d·k`` at the planned speed,
    against the flow the valves and nozzles give (an on/off valve its full flow for any canopy;
    a PWM valve within its range, scaled with the speed as the controller does). The figures,
    each the share of the map's canopy volume in the bands: ``within_80_120_pct`` at the
    planned speed and at every speed of a scan, ``meets_m_s`` the speeds around the planned one
    at which at least :data:`DOSE_LINE_PCT` % is within 80–120 %, ``asks_above_max_pct`` /
    ``asks_below_min_pct`` the canopy whose flow lies past the nozzles' largest / under their
    least at the planned speed, ``canopy_above_bands_pct`` the map's canopy above the highest
    band (no nozzle faces it). ``warnings``: one line each, with the figures, where the line
    cannot be met (on/off valves under a modulated dose, nozzles too small or too large for the
    canopy, a speed range narrower than :data:`SPEED_RANGE_M_S`, canopy out of the bands).
    """
    sp, cells = plan.sprayer, plan.cells
    v_plan, k = sp.planned_speed_m_s, sp.dose_l_m3
    h = sp.column("band_high_m") - sp.column("band_low_m")
    fmax, fmin = sp.column("flow_max_l_min"), sp.min_flow_l_min()
    pwm = sp.valve.kind == "pwm"
    units = _units(plan, unit_m)
    scan = {}
    for v in _SPEED_SCAN_M_S:
        r, w, _ = _unit_doses(plan, v, units)
        scan[round(float(v), 2)] = round(_within_pct(r, w), 2)
    ratio, vol, mean_ratio = _unit_doses(plan, v_plan, units)
    scan[round(float(v_plan), 2)] = round(_within_pct(ratio, vol), 2)
    total = vol.sum()
    within = scan[round(v_plan, 2)]
    cv = cells.volume_m3
    asked = plan.want_l_min
    has = cv > 0
    cv_tot = float(cv[has].sum())
    above = float(cv[has & (asked > fmax)].sum() / cv_tot * 100) if cv_tot else 0.0
    below = float(cv[has & (asked < fmin)].sum() / cv_tot * 100) if (cv_tot and pwm) else 0.0
    d_map = float((cells.depth_m * cv)[has].sum() / cv_tot) if cv_tot else 0.0
    d_full = fmax / (60.0 * v_plan * h * k)
    d_least = fmin / (60.0 * v_plan * h * k)
    met = [v for v in sorted(scan) if scan[v] >= DOSE_LINE_PCT]
    lo_m = hi_m = None
    if within >= DOSE_LINE_PCT:
        speeds = sorted(scan)
        i = speeds.index(round(v_plan, 2))
        j0 = j1 = i
        while j0 > 0 and scan[speeds[j0 - 1]] >= DOSE_LINE_PCT:
            j0 -= 1
        while j1 < len(speeds) - 1 and scan[speeds[j1 + 1]] >= DOSE_LINE_PCT:
            j1 += 1
        lo_m, hi_m = speeds[j0], speeds[j1]
    canopy = cells.canopy_m3
    above_bands = 100 * cells.above_bands_m3 / canopy if canopy > 0 else 0.0
    below_bands = 100 * cells.below_bands_m3 / canopy if canopy > 0 else 0.0
    v_lo, v_hi = SPEED_RANGE_M_S
    at_lo, at_hi = (scan[min(scan, key=lambda s, t=t: abs(s - t))] for t in (v_lo, v_hi))
    warnings = []
    line = f"the line: ≥ {DOSE_LINE_PCT:g} % of the canopy within 80–120 % of {k:g} L/m³"
    if not pwm:
        warnings.append(
            f"{sp.name}: on/off valves cannot follow the {plan.dose} dose. A nozzle sprays its "
            f"full {_span(fmax)} L/min wherever its band holds canopy, which is {k:g} L/m³ at "
            f"{v_plan:g} m/s only for canopy {_span(d_full)} m deep in its band; this map's "
            f"canopy is {d_map:.2f} m deep on average. At {v_plan:g} m/s the plan doses "
            f"{mean_ratio:.2f}× the target, {within:.1f} % of the canopy within 80–120 % "
            f"({line}); at other speeds the dose changes as {v_plan:g} m/s ÷ speed "
            f"({at_lo:.1f} % within at {v_lo:g} m/s). For this dose use a sprayer with PWM "
            f"valves (the shipped tower-pwm or low-6), or prescribe --dose on-off.")
    elif within < DOSE_LINE_PCT:
        warnings.append(
            f"{sp.name}, {plan.dose} dose at {v_plan:g} m/s: the plan doses {within:.1f} % of "
            f"this map's canopy within 80–120 % ({line}; {mean_ratio:.2f}× the target on "
            f"average): {above:.1f} % of the canopy asks for more than the nozzles' largest "
            f"flow ({_span(fmax)} L/min: canopy deeper than {_span(d_full)} m), {below:.1f} % "
            f"for less than their least ({_span(fmin)} L/min: shallower than "
            f"{_span(d_least)} m). Nozzles sized for this canopy, or another planned speed, "
            f"are needed to meet the dose.")
    elif lo_m is not None and (lo_m > v_lo or hi_m < v_hi):
        warnings.append(
            f"{sp.name}, {plan.dose} dose: on this map the dose holds (≥ {DOSE_LINE_PCT:g} % "
            f"of the canopy within 80–120 %) "
            + (f"from {lo_m:g} m/s up" if hi_m >= _SPEED_SCAN_M_S[-1] else
               f"from {lo_m:g} to {hi_m:g} m/s") + f" only ({at_lo:.1f} % at "
            f"{v_lo:g} m/s, {at_hi:.1f} % at {v_hi:g} m/s): "
            + "; ".join(([f"slower, the nozzles' least flow ({_span(fmin)} L/min) is more than "
                          "thin canopy asks"] if lo_m > v_lo else [])
                        + ([f"faster, their largest flow (×{sp.flow_scale_max:.2f} at most with "
                            "the boom pressure) is less than deep canopy asks"]
                           if hi_m < v_hi else [])) + ".")
    if above_bands > 5.0:
        warnings.append(
            f"{sp.name}: {above_bands:.1f} % of this map's canopy lies above its highest band "
            f"({float(sp.column('band_high_m').max()):g} m): no nozzle faces it and the dose "
            f"figures leave it out.")
    return {
        "line_pct": DOSE_LINE_PCT, "unit_m": unit_m, "speed_m_s": v_plan,
        "within_80_120_pct": within, "dose_ratio": round(mean_ratio, 3),
        "under_80_pct": round(float(100 * vol[ratio < 0.8].sum() / total), 2) if total else None,
        "over_120_pct": round(float(100 * vol[ratio > 1.2].sum() / total), 2) if total else None,
        "asks_above_max_pct": round(above, 2), "asks_below_min_pct": round(below, 2),
        "canopy_depth_m": round(d_map, 3),
        "full_flow_depth_m": [round(float(x), 3) for x in d_full],
        "least_flow_depth_m": [round(float(x), 3) for x in d_least],
        "meets_m_s": [lo_m, hi_m] if lo_m is not None else None,
        "within_80_120_pct_by_speed": {f"{v:g}": scan[v] for v in sorted(scan)},
        "speeds_meeting_m_s": met,
        "canopy_above_bands_pct": round(above_bands, 2),
        "canopy_below_bands_pct": round(below_bands, 2),
        "warnings": warnings,
        "note": (f"from the map: per {unit_m:g} m of row, alley half and nozzle band, the "
                 "plan's flows as the controller gives them at each speed against the flow "
                 "the dose asks for; shares of the map's canopy volume in the bands"),
    }


def make_plan(vmap, sprayer: Sprayer, dose: str = "volume", *, directions=(1, -1),
              min_canopy_m: float = 0.5, antenna_height_m: float = 2.0) -> Plan:
    """The spray plan for ``vmap`` (a :class:`~orchardmap.voxels.VoxelMap`).

    Parameters
    ----------
    dose : ``on-off`` | ``volume`` | ``leaf-area``
    directions : tuple of ±1
        Driving directions to plan (+1 along the row bearing).
    min_canopy_m : float
        Voxels lower than this above the ground are not canopy (trunks, weeds, grass).
    antenna_height_m : float
        The mapping vehicle's antenna above the soil its wheels stand on: the terrain grid's
        grass height from the build's antenna path, or the RTK plane without a grid.

    Raises
    ------
    InputError
        Unknown dose, a dose the map cannot serve (``leaf-area`` without density), no rows.
    """
    if dose not in DOSES:
        raise InputError(f"unknown dose {dose!r}; one of {', '.join(DOSES)}")
    directions = tuple(int(d) for d in directions)
    if not directions or any(d not in (1, -1) for d in directions):
        raise InputError(f"directions must be +1 and/or -1; got {directions}")
    ground, gsrc, grec = ground_model(vmap, antenna_height_m)
    block = fit_block(vmap, ground, min_canopy_m=min_canopy_m)
    margin = sprayer.band_margin_m
    if margin is None:  # the RTK plane's ground is a few cm off: let the bands overlap
        margin = 0.0 if gsrc.startswith("the map's terrain grid") else 0.1
    cells = canopy_cells(vmap, block, sprayer, ground, min_canopy_m=min_canopy_m,
                         need_density=dose == "leaf-area", band_margin_m=margin)
    ref_pad = sprayer.reference_pad_m2_m3
    if dose == "leaf-area" and ref_pad is None:
        finite = cells.pad[np.isfinite(cells.pad)]
        ref_pad = float(np.percentile(finite, 90)) if finite.size else 1.0
    rate, on, asked = _flows(sprayer, dose, cells, ref_pad)
    n_alleys, _, n_st, n_noz = rate.shape
    nd = len(directions)
    n_sec = sprayer.n_sections
    out_rate = np.zeros((n_alleys, nd, n_st, n_sec))
    out_on = np.zeros((n_alleys, nd, n_st, n_sec), bool)
    plan = Plan(sprayer, dose, block, cells, directions, out_rate, out_on,
                np.tile(sprayer.column("flow_max_l_min"), len(sprayer.sides)), rate, on,
                info={"ground": gsrc, "ground_offset_m": round(grec["offset_m"], 4),
                      "ground_offset": grec, "density": cells.density_source,
                      "observed": cells.observed_source, "reference_pad_m2_m3": ref_pad,
                      "min_canopy_m": min_canopy_m, "band_margin_m": margin,
                      "unobserved_cells_pct": round(100 * float(1 - cells.observed.mean()), 3)},
                want_l_min=asked)
    for d in range(nd):
        w = plan.window_index(d)
        halves = plan.section_half(d)
        for si, hv in enumerate(halves):
            nz = si % n_noz
            out_rate[:, d, :, si] = rate[:, hv, w, nz]
            out_on[:, d, :, si] = on[:, hv, w, nz]
    if asked is not None:
        plan.dose_check = dose_check(plan)
    return plan


def prescribe(map_path, sprayer, outdir, *, dose: str = "volume", directions=(1, -1),
              isoxml_version: int = 4, grid_m: float = 0.5, min_canopy_m: float = 0.5,
              antenna_height_m: float = 2.0, report: bool = True, progress=None) -> dict:
    """Map file + sprayer (file, name or :class:`Sprayer`) → every output in ``outdir``.

    Returns the summary (``summary.json``) with ``paths`` (and, with ``report``, the nozzle
    maps in ``figures`` and ``report.html``). ``progress(step_name)`` is called before each
    step when given.
    """
    from pathlib import Path

    from orchardmap.export.rx import write_prescription
    from orchardmap.sprayer import load_sprayer
    from orchardmap.voxels import VoxelMap

    if isoxml_version not in (3, 4):
        raise InputError(f"--isoxml-version must be 3 or 4; got {isoxml_version}")
    sp = sprayer if isinstance(sprayer, Sprayer) else load_sprayer(sprayer)
    if progress:
        progress("map")
    vmap = map_path if hasattr(map_path, "voxel_m") else VoxelMap.load(map_path)
    if progress:
        progress("plan")
    plan = make_plan(vmap, sp, dose, directions=directions, min_canopy_m=min_canopy_m,
                     antenna_height_m=antenna_height_m)
    if progress:
        progress("write")
    doc = write_prescription(plan, vmap, outdir, isoxml_version=isoxml_version, grid_m=grid_m)
    out = Path(outdir)
    if report:
        if progress:
            progress("report")
        from orchardmap.report.rx import nozzle_maps, write_rx_report

        figs = nozzle_maps(plan, out / "figures")
        doc["figures"] = {k: str(v) for k, v in figs.items()}
        doc["report"] = str(write_rx_report(out, doc, figs))
    doc["paths"] = {k: str(out / v) for k, v in (
        ("plan", "plan.parquet"), ("csv", "plan.csv"), ("taskdata", "TASKDATA/TASKDATA.XML"),
        ("isoxml_zip", "isoxml.zip"), ("shapefile_zip", "shapefile.zip"),
        ("gpkg", "prescription.gpkg"), ("summary", "summary.json"))}
    return doc
