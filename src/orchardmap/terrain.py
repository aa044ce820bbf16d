"""The ground in the map: a terrain grid of ground-return sums, and the surface derived from it.

Stored (sums only, so grids of chunks, drives and machines merge exactly): for every
*ground bin* — a column cell ``cell_m × cell_m`` (row frame, anchored at the map's origin like
the voxels: ``(gi, gj) = floor((x, y) / cell_m)``) and a height slice
``gk = floor(z / bin_m)`` — the number of ground returns in it (``count``) and the sum of their
heights above the slice's bottom in micrometres (``sum_dz_um``, int64: integer sums add up the
same in any order). A cell's column of slices is its ground-return height histogram with
exact means per slice.

Derived when first asked for (:meth:`TerrainGrid.surface`), never stored:

1. **Per cell**: the ground layer is the lowest run of ``layer_bins`` slices starting at the
   lowest slice that holds at least ``layer_fraction`` of the cell's densest slice (so a few
   stray low returns do not pull it down, and returns off weeds, low leaves and trunks above
   it do not lift it); the cell's height is the mean of the returns in that run.
2. **Surface**: a local plane through the cell heights, weighted by a Gaussian window and by
   the cell's returns (capped, so the densely scanned alley does not drown the sparse strip
   under the trees), at the smallest window scale (``cell_m`` × 1, 2, 4, … up to
   ``fill_reach_m``) that has enough cells around it. The alleys keep the finest scale; under
   the crowns, where the canopy hides the ground, the plane reaches in from the alleys on both
   sides. Cells far above or below the first surface (a weed dome covering a whole cell) are
   dropped and the surface fitted again.
3. **Lookup**: bilinear between cell centres; NaN outside the grid or beyond the fill reach.

The grid travels inside the map's Parquet file (the file's key-value metadata, key
``orchardmap_terrain``: the bin table as an Arrow IPC stream, zstd-compressed, base64; not in
the Arrow schema, whose serialised copy would hold it twice).
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field

import numpy as np

from orchardmap.errors import InputError
from orchardmap.sparse_sums import SparseSums

__all__ = ["TerrainAccumulator", "TerrainGrid", "TerrainSurface", "TERRAIN_META_KEY"]

#: Schema metadata key of the map file holding the terrain grid.
TERRAIN_META_KEY = "orchardmap_terrain"

_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def _pack(gi, gj, gk) -> np.ndarray:
    return (((np.asarray(gi, np.int64) + _OFF) << (2 * _BITS))
            | ((np.asarray(gj, np.int64) + _OFF) << _BITS) | (np.asarray(gk, np.int64) + _OFF))


def _unpack(keys) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    keys = np.asarray(keys, np.int64)
    return (((keys >> (2 * _BITS)) & _MASK) - _OFF, ((keys >> _BITS) & _MASK) - _OFF,
            (keys & _MASK) - _OFF)


def _reduce(keys: np.ndarray, count: np.ndarray, sums: np.ndarray):
    """Sum ``count`` and ``sums`` over equal keys; returns sorted distinct keys and sums."""
    if keys.size == 0:
        return keys, count, sums
    order = np.argsort(keys)  # integer sums: the order within a key does not matter
    ks = keys[order]
    first = np.r_[True, ks[1:] != ks[:-1]]
    starts = np.flatnonzero(first)
    cc = np.add.reduceat(count[order], starts)
    ss = np.add.reduceat(sums[order], starts)
    return ks[starts], cc, ss


class TerrainAccumulator:
    """Streaming sums of ground returns per ground bin; memory grows with the bins, not points.

    Parameters
    ----------
    cell_m : float
        Column cell edge, metres (0.25–0.5 m).
    bin_m : float
        Height slice, metres.
    buffer_points : int
        Returns (or a frame's bins) buffered before they are summed into the bins: the
        summing's temporaries are about 56 bytes each (at 2**16, 3.5 MB; at 2**18 they were
        14 MB, and where they fell on a ray flush they set a long drive's peak).
    """

    def __init__(self, cell_m: float = 0.25, bin_m: float = 0.05,
                 buffer_points: int = 1 << 16) -> None:
        self.buffer_points = int(buffer_points)
        self.cell_m = float(cell_m)
        self.bin_m = float(bin_m)
        if not (self.cell_m > 0 and self.bin_m > 0 and math.isfinite(self.cell_m + self.bin_m)):
            raise InputError(f"terrain cell_m and bin_m must be positive; got {cell_m}, {bin_m}")
        # count and µm sum per bin, in sorted blocks (orchardmap.sparse_sums): a buffer's
        # bins are added in place, with no merge of the whole grid and its temporaries
        self._sums = SparseSums((np.int64, np.int64))
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._pending_n = 0
        self.points = 0
        self.dropped = 0

    def add(self, xyz_row: np.ndarray) -> int:
        """Add ground returns, (N, 3) row frame, metres. Returns how many were taken
        (non-finite points and points past the key range are dropped and counted)."""
        p = np.asarray(xyz_row, np.float64).reshape(-1, 3)
        if p.shape[0] == 0:
            return 0
        g = np.floor(p[:, :2] * (1.0 / self.cell_m))
        k = np.floor(p[:, 2] * (1.0 / self.bin_m))
        lim = float(_OFF - 1)
        # NaN fails every comparison: one min/max per column finds bad points in the common case
        if not (g.min() > -lim and g.max() < lim and k.min() > -lim and k.max() < lim):
            ok = np.all((g > -lim) & (g < lim), axis=1) & (k > -lim) & (k < lim)
            self.dropped += int(p.shape[0] - np.count_nonzero(ok))
            p, g, k = p[ok], g[ok], k[ok]
        if p.shape[0] == 0:
            return 0
        gi, gj, gk = g[:, 0].astype(np.int64), g[:, 1].astype(np.int64), k.astype(np.int64)
        dz_um = np.rint((p[:, 2] - gk * self.bin_m) * 1e6).astype(np.int64)
        lo = (int(gi.min()), int(gj.min()), int(gk.min()))
        span = (int(gi.max()) - lo[0] + 1, int(gj.max()) - lo[1] + 1, int(gk.max()) - lo[2] + 1)
        size = span[0] * span[1] * span[2]
        if size <= max(8 * gi.size, 1 << 16):
            # a frame's returns cover a small box of bins: sum them by counting, no sort
            local = ((gi - lo[0]) * span[1] + (gj - lo[1])) * span[2] + (gk - lo[2])
            cnt = np.bincount(local, minlength=size)
            nz = np.flatnonzero(cnt)
            # µm sums of one frame stay far below 2**53: the float64 bincount is exact
            sums = np.rint(np.bincount(local, weights=dz_um, minlength=size)[nz]).astype(np.int64)
            li, rem = np.divmod(nz, span[1] * span[2])
            lj, lk = np.divmod(rem, span[2])
            keys = _pack(li + lo[0], lj + lo[1], lk + lo[2])
            self._pending.append((keys, cnt[nz].astype(np.int64), sums))
        else:
            # raw returns wait in a bounded buffer: one sort per buffer_points returns
            keys = _pack(gi, gj, gk)
            self._pending.append((keys, np.ones(keys.size, np.int64), dz_um))
        self._pending_n += keys.size
        self.points += int(p.shape[0])
        if self._pending_n >= self.buffer_points:
            self._merge()
        return int(p.shape[0])

    def _merge(self) -> None:
        if not self._pending:
            return
        parts = self._pending
        keys, count, sums = _reduce(
            np.concatenate([a[0] for a in parts]), np.concatenate([a[1] for a in parts]),
            np.concatenate([a[2] for a in parts]))
        self._pending = []
        self._pending_n = 0
        self._sums.add(keys, [count, sums])

    def finish(self) -> TerrainGrid:
        """The terrain grid of everything added."""
        self._merge()
        keys, (count, sums) = self._sums.arrays()
        gi, gj, gk = _unpack(keys)
        return TerrainGrid(self.cell_m, self.bin_m, gi, gj, gk, count.copy(), sums.copy(),
                           stats={"points": self.points, "dropped": self.dropped})


@dataclass
class SurfaceParams:
    """How the surface is derived from the sums (metres, counts)."""

    layer_bins: int = 3
    layer_fraction: float = 0.2
    min_cell_points: int = 3
    weight_cap: int = 50
    fill_reach_m: float = 4.0
    min_support_cells: float = 6.0
    outlier_m: float = 0.06


@dataclass
class TerrainSurface:
    """The filled ground surface on the cell grid (derived, see the module docstring).

    Attributes
    ----------
    cell_m : float
    gi0, gj0 : int
        Cell index of ``z[0, 0]``.
    z : (H, W) float64
        Ground height at the cell centres, row frame metres (NaN: unknown).
    scale_m : (H, W) float64
        Window scale that gave each cell's height (the finest: measured; larger: filled).
    cell_z : (H, W) float64
        Each cell's own ground-layer height (NaN: no usable returns or dropped as an outlier).
    cell_n : (H, W) int64
        Returns in each cell's ground layer.
    """

    cell_m: float
    gi0: int
    gj0: int
    z: np.ndarray
    scale_m: np.ndarray
    cell_z: np.ndarray
    cell_n: np.ndarray

    def z_at(self, x_row, y_row) -> np.ndarray:
        """Ground height at row-frame positions (bilinear between cell centres), metres."""
        x, y = (np.asarray(a, np.float64) for a in np.broadcast_arrays(x_row, y_row))
        u = x / self.cell_m - 0.5 - self.gi0
        v = y / self.cell_m - 0.5 - self.gj0
        h, w = self.z.shape
        with np.errstate(invalid="ignore"):
            inside = (u >= -0.5) & (u <= h - 0.5) & (v >= -0.5) & (v <= w - 0.5)
        uc = np.clip(np.where(inside, u, 0.0), 0.0, h - 1.0)
        vc = np.clip(np.where(inside, v, 0.0), 0.0, w - 1.0)
        i0 = np.minimum(np.floor(uc).astype(np.int64), max(h - 2, 0))
        j0 = np.minimum(np.floor(vc).astype(np.int64), max(w - 2, 0))
        i1 = np.minimum(i0 + 1, h - 1)
        j1 = np.minimum(j0 + 1, w - 1)
        fu = uc - i0
        fv = vc - j0
        z00, z01 = self.z[i0, j0], self.z[i0, j1]
        z10, z11 = self.z[i1, j0], self.z[i1, j1]
        wts = [(1 - fu) * (1 - fv), (1 - fu) * fv, fu * (1 - fv), fu * fv]
        vals = [z00, z01, z10, z11]
        # a corner without a height (the fill's edge) drops out of the blend
        num = sum(np.where(np.isfinite(z_), wt * np.nan_to_num(z_), 0.0)
                  for z_, wt in zip(vals, wts, strict=True))
        den = sum(np.where(np.isfinite(z_), wt, 0.0) for z_, wt in zip(vals, wts, strict=True))
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(den > 1e-9, num / den, np.nan)
        return np.where(inside, out, np.nan)


@dataclass
class TerrainGrid:
    """Ground-return sums per ground bin (see the module docstring); sorted by (gi, gj, gk).

    Attributes
    ----------
    cell_m, bin_m : float
        Column cell edge and height slice, metres.
    gi, gj, gk : ndarray of int32, shape (B,)
        Cell indices ``floor(x / cell_m)``, ``floor(y / cell_m)`` and slice ``floor(z / bin_m)``
        (row frame).
    count : ndarray of uint32, shape (B,)
        Ground returns in the bin.
    sum_dz_um : ndarray of int64, shape (B,)
        Sum of the returns' heights above the bin's bottom ``gk · bin_m``, micrometres.
    stats : dict
        Points taken and dropped by the accumulator (summed on merge).
    """

    cell_m: float
    bin_m: float
    gi: np.ndarray
    gj: np.ndarray
    gk: np.ndarray
    count: np.ndarray
    sum_dz_um: np.ndarray
    stats: dict = field(default_factory=dict)
    params: SurfaceParams = field(default_factory=SurfaceParams)

    def __post_init__(self) -> None:
        self.cell_m = float(self.cell_m)
        self.bin_m = float(self.bin_m)
        self.gi = np.ascontiguousarray(self.gi, np.int32)
        self.gj = np.ascontiguousarray(self.gj, np.int32)
        self.gk = np.ascontiguousarray(self.gk, np.int32)
        self.count = np.ascontiguousarray(self.count, np.uint32)
        self.sum_dz_um = np.ascontiguousarray(self.sum_dz_um, np.int64)
        n = self.gi.shape[0]
        for name in ("gj", "gk", "count", "sum_dz_um"):
            if getattr(self, name).shape != (n,):
                raise InputError(f"terrain column {name!r} has shape "
                                 f"{getattr(self, name).shape}, expected ({n},)")
        keys = _pack(self.gi, self.gj, self.gk)
        if n > 1 and not np.all(keys[1:] > keys[:-1]):
            ks, cc, ss = _reduce(keys, self.count.astype(np.int64), self.sum_dz_um)
            self.gi, self.gj, self.gk = (a.astype(np.int32) for a in _unpack(ks))
            self.count = cc.astype(np.uint32)
            self.sum_dz_um = ss
        self._surface: TerrainSurface | None = None

    def __len__(self) -> int:
        return int(self.gi.shape[0])

    @property
    def points(self) -> int:
        """Ground returns summed in the grid."""
        return int(self.count.sum(dtype=np.int64))

    def merge(self, other: TerrainGrid) -> TerrainGrid:
        """The grid of both grids' returns (sums added; same cell and slice sizes).

        Raises
        ------
        InputError
            Cell or slice sizes differ.
        """
        if other.cell_m != self.cell_m or other.bin_m != self.bin_m:
            raise InputError(f"cannot merge terrain grids of {self.cell_m} m / {self.bin_m} m "
                             f"and {other.cell_m} m / {other.bin_m} m cells")
        keys = np.r_[_pack(self.gi, self.gj, self.gk), _pack(other.gi, other.gj, other.gk)]
        ks, cc, ss = _reduce(keys, np.r_[self.count, other.count].astype(np.int64),
                             np.r_[self.sum_dz_um, other.sum_dz_um])
        gi, gj, gk = _unpack(ks)
        stats = {k: self.stats.get(k, 0) + other.stats.get(k, 0)
                 for k in set(self.stats) | set(other.stats)}
        return TerrainGrid(self.cell_m, self.bin_m, gi, gj, gk, cc, ss, stats=stats,
                           params=self.params)

    # ------------------------------------------------------------------ derived surface
    def cell_layers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Each cell's ground layer (step 1 of the module docstring).

        Returns
        -------
        gi, gj : ndarray of int64, shape (C,)
            Cells holding returns.
        z_m : ndarray of float64, shape (C,)
            Mean height of the returns in the cell's ground layer, row frame metres.
        n : ndarray of int64, shape (C,)
            Returns in that layer.
        """
        p = self.params
        if len(self) == 0:
            e = np.zeros(0, np.int64)
            return e, e, np.zeros(0), e
        cell = (self.gi.astype(np.int64) << 32) | (self.gj.astype(np.int64) & 0xFFFFFFFF)
        first = np.r_[True, cell[1:] != cell[:-1]]
        starts = np.flatnonzero(first)
        cid = np.cumsum(first) - 1
        cnt = self.count.astype(np.int64)
        peak = np.maximum.reduceat(cnt, starts)
        dense = cnt >= np.maximum(p.layer_fraction * peak[cid], 1)
        # lowest dense slice per cell (bins are sorted by gk within a cell)
        big = np.iinfo(np.int64).max
        lowest = np.full(starts.size, big)
        np.minimum.at(lowest, cid, np.where(dense, self.gk.astype(np.int64), big))
        in_layer = (self.gk >= lowest[cid]) & (self.gk < lowest[cid] + p.layer_bins)
        n = np.bincount(cid, weights=np.where(in_layer, cnt, 0), minlength=starts.size)
        zsum = np.bincount(cid, weights=np.where(
            in_layer, self.sum_dz_um * 1e-6 + cnt * self.gk.astype(np.float64) * self.bin_m, 0.0),
            minlength=starts.size)
        with np.errstate(invalid="ignore", divide="ignore"):
            z = zsum / n
        return (self.gi[starts].astype(np.int64), self.gj[starts].astype(np.int64), z,
                n.astype(np.int64))

    def surface(self) -> TerrainSurface:
        """The filled ground surface (derived on first use and cached)."""
        if self._surface is None:
            self._surface = _fit_surface(self)
        return self._surface

    def ground_z_at(self, x_row, y_row) -> np.ndarray:
        """Ground height (row frame, metres) at row-frame positions; NaN where unknown."""
        return self.surface().z_at(x_row, y_row)

    # ------------------------------------------------------------------ file
    def to_bytes(self) -> bytes:
        """The grid as the map file's metadata value (base64 of a zstd Arrow IPC stream)."""
        import pyarrow as pa

        table = pa.table({"gi": self.gi, "gj": self.gj, "gk": self.gk, "count": self.count,
                          "sum_dz_um": self.sum_dz_um})
        import json

        meta = {"cell_m": self.cell_m, "bin_m": self.bin_m, "stats": self.stats,
                "columns": "gi, gj: floor(x, y / cell_m); gk: floor(z / bin_m); count; "
                           "sum_dz_um: sum of (z - gk*bin_m) in micrometres (row frame)"}
        table = table.replace_schema_metadata({"orchardmap_terrain": json.dumps(meta)})
        sink = pa.BufferOutputStream()
        opts = pa.ipc.IpcWriteOptions(compression="zstd")
        with pa.ipc.new_stream(sink, table.schema, options=opts) as w:
            w.write_table(table)
        return base64.b64encode(sink.getvalue().to_pybytes())

    @classmethod
    def from_bytes(cls, raw: bytes) -> TerrainGrid:
        """Inverse of :meth:`to_bytes` (raises ``InputError`` on a damaged value)."""
        import json

        import pyarrow as pa

        try:
            buf = base64.b64decode(raw, validate=True)
            table = pa.ipc.open_stream(buf).read_all()
            meta = json.loads(table.schema.metadata[b"orchardmap_terrain"])
            cols = {c: table.column(c).to_numpy() for c in
                    ("gi", "gj", "gk", "count", "sum_dz_um")}
            return cls(float(meta["cell_m"]), float(meta["bin_m"]), **cols,
                       stats=meta.get("stats") or {})
        except Exception as exc:  # binascii, pyarrow and JSON errors alike
            raise InputError(f"the map's terrain grid is damaged ({exc})") from exc


def _fit_surface(grid: TerrainGrid) -> TerrainSurface:
    from scipy.ndimage import gaussian_filter

    p = grid.params
    s = grid.cell_m
    gi, gj, z, n = grid.cell_layers()
    ok = (n >= p.min_cell_points) & np.isfinite(z)
    if not ok.any():
        return TerrainSurface(s, 0, 0, np.full((1, 1), np.nan), np.full((1, 1), np.nan),
                              np.full((1, 1), np.nan), np.zeros((1, 1), np.int64))
    gi, gj, z, n = gi[ok], gj[ok], z[ok], n[ok]
    pad = int(math.ceil(p.fill_reach_m / s))
    gi0, gj0 = int(gi.min()) - pad, int(gj.min()) - pad
    h = int(gi.max()) - gi0 + 1 + pad
    w = int(gj.max()) - gj0 + 1 + pad
    cz = np.full((h, w), np.nan)
    cn = np.zeros((h, w), np.int64)
    cz[gi - gi0, gj - gj0] = z
    cn[gi - gi0, gj - gj0] = n
    scales = []
    sc = 1.0
    while sc * s <= p.fill_reach_m / 2 + 1e-9:
        scales.append(sc)
        sc *= 2
    if not scales:
        scales = [1.0]
    u, v = np.meshgrid(np.arange(h, dtype=np.float64) - h / 2, np.arange(w, dtype=np.float64)
                       - w / 2, indexing="ij")
    keep = np.isfinite(cz)
    zs = z0 = None
    for _ in range(2):
        wt = np.where(keep, np.minimum(cn, p.weight_cap), 0).astype(np.float64)
        occ = keep.astype(np.float64)
        zz = np.where(keep, cz, 0.0)
        zs = np.full((h, w), np.nan)
        used = np.full((h, w), np.nan)
        for sc in scales:
            def g(a, sc=sc):
                return gaussian_filter(a, sc, mode="constant", truncate=3.0)

            support = g(occ) * 2 * math.pi * sc * sc
            m = [g(wt), g(wt * u), g(wt * v), g(wt * u * u), g(wt * u * v), g(wt * v * v),
                 g(wt * zz), g(wt * u * zz), g(wt * v * zz)]
            s0, su, sv, suu, suv, svv, sz, suz, svz = m
            # local plane z = a + b (u - u0) + c (v - v0), centred at each output cell
            cu = su - u * s0
            cv = sv - v * s0
            cuu = suu - 2 * u * su + u * u * s0
            cuv = suv - u * sv - v * su + u * v * s0
            cvv = svv - 2 * v * sv + v * v * s0
            czu = suz - u * sz
            czv = svz - v * sz
            a_mat = np.stack([np.stack([s0, cu, cv], -1), np.stack([cu, cuu, cuv], -1),
                              np.stack([cv, cuv, cvv], -1)], -2)
            ridge = 1e-3 * np.maximum(s0, 1e-12)
            a_mat[..., 1, 1] += ridge
            a_mat[..., 2, 2] += ridge
            rhs = np.stack([sz, czu, czv], -1)
            todo = np.isnan(zs) & (support >= p.min_support_cells) & (s0 > 1e-9)
            if todo.any():
                sol = np.linalg.solve(a_mat[todo], rhs[todo][..., None])[..., 0]
                zs[todo] = sol[:, 0]
                used[todo] = sc * s
        if z0 is None:
            z0 = zs
            resid = cz - zs
            bad = keep & np.isfinite(resid) & (np.abs(resid) > p.outlier_m)
            if not bad.any():
                break
            keep = keep & ~bad
        else:
            break
    cz_out = np.where(keep, cz, np.nan)
    return TerrainSurface(s, gi0, gj0, zs, used, cz_out, np.where(keep, cn, 0))
