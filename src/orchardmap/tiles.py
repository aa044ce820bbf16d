"""Voxel maps too big for one process: a partitioned Parquet dataset of tiles about 50 m square.

A tiled map is a folder (named like a map file, ``map_0.10.parquet/``) that
``pyarrow.dataset.dataset(folder, partitioning="hive")`` reads as one table: every tile is an
ordinary map file (:meth:`orchardmap.voxels.VoxelMap.save`, without the terrain grid) at
``tx=<a>/ty=<b>/part-0.parquet``, where ``a = floor(x / tile_m)`` and ``b = floor(y / tile_m)``
of the voxel's corner in the row frame. ``_map.parquet`` (skipped by the dataset reader, as
every ``_`` file is) holds the map's metadata with no rows, the whole terrain grid, and the
tiling (``tiles`` key: ``tile_m`` and every tile's voxel rows).

:func:`save_map` writes a map as one file, or tiled when it has more than ``tile_threshold``
rows; :func:`load_any_map` reads either into one :class:`VoxelMap`; :class:`TiledMap` answers
the lookups prescribe and evaluate make (``lookup``, ``count_at``, ``occupied``, ``pad_at``,
``state_at``, ``ground_z_at``, their geodetic forms) reading only the tiles the points fall in
(at most ``cache_tiles`` kept). :func:`merge_tiled` merges tiled maps tile by tile, so memory
holds one tile of each input at a time.
"""

from __future__ import annotations

import json
import math
import shutil
from collections import OrderedDict
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError

#: Edge of a tile, metres (row frame).
TILE_M = 50.0
META_FILE = "_map.parquet"
TILES_KEY = "tiles"


def _columns_of(vmap) -> tuple[dict, dict | None]:
    from orchardmap.voxels import COLUMNS, RAY_COLUMNS, SUM_COLUMNS

    names = list(COLUMNS) + list(SUM_COLUMNS)
    names += ["rays_through"] if vmap.rays_through is not None else []
    if vmap.hits is not None:
        names += list(RAY_COLUMNS)
    main = {n: getattr(vmap, n) for n in names}
    return main, vmap.free


def _like(vmap, main: dict, free: dict | None, *, terrain=None, extra=None):
    """A map with ``vmap``'s metadata and the given columns."""
    from orchardmap.voxels import VoxelMap

    return VoxelMap(
        voxel_m=vmap.voxel_m, origin=vmap.origin, row_angle_deg=vmap.row_angle_deg,
        frame_definitions=vmap.frame_definitions, config=vmap.config, version=vmap.version,
        input_sha256=vmap.input_sha256, build_summary=vmap.build_summary,
        voxel_stats=vmap.voxel_stats, extra=dict(vmap.extra if extra is None else extra),
        free=free, ray_params=vmap.ray_params, format_version=vmap.format_version,
        terrain=terrain, **main)


def tile_of(i: np.ndarray, j: np.ndarray, voxel_m: float, tile_m: float = TILE_M):
    """Tile indices (a, b) of voxels (i, j): the tile holding each voxel's corner."""
    a = np.floor(np.asarray(i, np.float64) * voxel_m / tile_m).astype(np.int64)
    b = np.floor(np.asarray(j, np.float64) * voxel_m / tile_m).astype(np.int64)
    return a, b


def split_tiles(vmap, tile_m: float = TILE_M) -> dict[tuple[int, int], object]:
    """``{(a, b): map of the voxels in that tile}`` (no terrain in the tiles)."""
    main, free = _columns_of(vmap)
    am, bm = tile_of(main["i"], main["j"], vmap.voxel_m, tile_m)
    if free is not None:
        af, bf = tile_of(free["i"], free["j"], vmap.voxel_m, tile_m)
    else:
        af = bf = np.zeros(0, np.int64)
    keys = set(zip(am.tolist(), bm.tolist(), strict=True))
    keys |= set(zip(af.tolist(), bf.tolist(), strict=True))
    out = {}
    for key in sorted(keys):  # one map per tile (tens to thousands)
        mm = (am == key[0]) & (bm == key[1])
        sub_main = {n: v[mm] for n, v in main.items()}
        sub_free = None
        if free is not None:
            mf = (af == key[0]) & (bf == key[1])
            sub_free = {n: v[mf] for n, v in free.items()}
        out[key] = _like(vmap, sub_main, sub_free)
    return out


def _tile_path(root: Path, key) -> Path:
    return root / f"tx={key[0]}" / f"ty={key[1]}" / "part-0.parquet"


def is_tiled(path: str | Path) -> bool:
    """True for a tiled map folder."""
    p = Path(path)
    return p.is_dir() and (p / META_FILE).is_file()


def write_tiled(vmap, path: str | Path, tile_m: float = TILE_M, tiles=None) -> Path:
    """Write ``vmap`` as a tiled map folder (replacing what is there); ``tiles`` may give the
    maps of its tiles already split (:func:`split_tiles`)."""
    root = Path(path)
    if root.is_dir():
        shutil.rmtree(root)
    elif root.exists():
        root.unlink()
    root.mkdir(parents=True)
    tiles = split_tiles(vmap, tile_m) if tiles is None else tiles
    counts = {}
    for key, t in tiles.items():
        p = _tile_path(root, key)
        p.parent.mkdir(parents=True, exist_ok=True)
        t.save(p)
        counts[f"{key[0]},{key[1]}"] = len(t) + (0 if t.free is None else len(t.free["i"]))
    _write_meta(root, vmap, tile_m, counts)
    return root


def _write_meta(root: Path, vmap, tile_m: float, counts: dict) -> None:
    main, free = _columns_of(vmap)
    empty_main = {n: v[:0] for n, v in main.items()}
    empty_free = None if free is None else {n: v[:0] for n, v in free.items()}
    extra = dict(vmap.extra)
    extra[TILES_KEY] = {"tile_m": tile_m, "rows": counts,
                        "voxels": len(vmap), "layout": "hive tx=/ty=/part-0.parquet"}
    _like(vmap, empty_main, empty_free, terrain=vmap.terrain, extra=extra).save(root / META_FILE)


def save_map(vmap, path: str | Path, tile_threshold: int | None = None,
             tile_m: float = TILE_M) -> Path:
    """Write ``vmap`` to ``path``: one file, or a tiled folder when it has more than
    ``tile_threshold`` rows (occupied and ray-only voxels)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = len(vmap) + (0 if vmap.free is None else len(vmap.free["i"]))
    if tile_threshold is not None and rows > tile_threshold:
        return write_tiled(vmap, path, tile_m)
    if path.is_dir():
        shutil.rmtree(path)
    return vmap.save(path)


def _meta_map(root: Path):
    from orchardmap.voxels import VoxelMap

    meta = VoxelMap.load(root / META_FILE)
    tiles = (meta.extra or {}).get(TILES_KEY)
    if not tiles:
        raise InputError(f"{root}: {META_FILE} lacks the tiling ({TILES_KEY!r})")
    return meta, tiles


def _tile_keys(tiles: dict) -> list[tuple[int, int]]:
    return sorted(tuple(int(x) for x in k.split(",")) for k in tiles["rows"])


def _concat(meta, parts: list, terrain) -> object:
    main0, free0 = _columns_of(meta)
    main = {n: np.concatenate([v] + [_columns_of(p)[0][n] for p in parts])
            for n, v in main0.items()}
    free = None
    if free0 is not None:
        from orchardmap.voxels import pack_keys

        free = {n: np.concatenate([v] + [p.free[n] for p in parts]) for n, v in free0.items()}
        # sorted by (i, j, k) as a whole map's are (the tiles come in tile order)
        order = np.argsort(pack_keys(free["i"], free["j"], free["k"]), kind="stable")
        free = {n: v[order] for n, v in free.items()}
    extra = {k: v for k, v in meta.extra.items() if k != TILES_KEY}
    return _like(meta, main, free, terrain=terrain, extra=extra)


def load_tiled(path: str | Path):
    """Every tile of a tiled map folder as one :class:`VoxelMap` (the file's map)."""
    from orchardmap.voxels import VoxelMap

    root = Path(path)
    meta, tiles = _meta_map(root)
    parts = [VoxelMap.load(_tile_path(root, k)) for k in _tile_keys(tiles)]
    out = _concat(meta, parts, meta.terrain)
    out.source = str(root)
    return out


def load_any_map(path: str | Path):
    """A map file or a tiled map folder, as one :class:`VoxelMap`."""
    from orchardmap.voxels import VoxelMap

    return load_tiled(path) if is_tiled(path) else VoxelMap.load(path)


def read_dataset(path: str | Path):
    """The tiles as one ``pyarrow.dataset.Dataset`` (columns of the map file plus the
    partition keys ``tx``, ``ty``)."""
    import pyarrow.dataset as ds

    return ds.dataset(str(path), format="parquet", partitioning="hive")


class TiledMap:
    """Lookups on a tiled map reading tiles on demand (row-frame or geodetic points).

    The answers equal those of the whole map (:func:`load_tiled`): a voxel lies in one tile
    only, so each point is answered by the map of its tile.
    """

    def __init__(self, path: str | Path, cache_tiles: int = 16) -> None:
        root = Path(path)
        self.path = root
        self.meta, tiles = _meta_map(root)
        self.tile_m = float(tiles["tile_m"])
        self.keys = set(_tile_keys(tiles))
        self.voxel_m = self.meta.voxel_m
        self.origin = self.meta.origin
        self.row_angle_deg = self.meta.row_angle_deg
        self.terrain = self.meta.terrain
        self._cache: OrderedDict = OrderedDict()
        self._cache_tiles = int(cache_tiles)
        self.tiles_read = 0

    def _tile(self, key):
        from orchardmap.voxels import VoxelMap

        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        t = VoxelMap.load(_tile_path(self.path, key)) if key in self.keys else None
        self.tiles_read += t is not None
        self._cache[key] = t
        while len(self._cache) > self._cache_tiles:
            self._cache.popitem(last=False)
        return t

    def _each_tile(self, x, y, z, fn, fill, dtype):
        x, y, z = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (x, y, z)))
        out = np.full(x.shape, fill, dtype)
        v = self.voxel_m
        ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
        i = np.floor(np.where(ok, x, 0) / v)
        j = np.floor(np.where(ok, y, 0) / v)
        a, b = tile_of(i, j, v, self.tile_m)
        ab = np.stack([a[ok], b[ok]], axis=1)
        for key in {tuple(r) for r in ab.tolist()}:  # one pass per tile the points touch
            m = ok & (a == key[0]) & (b == key[1])
            t = self._tile(key)
            if t is not None:
                out[m] = fn(t, x[m], y[m], z[m])
        return out

    def lookup(self, x_row, y_row, z_row, column: str = "count", fill=0) -> np.ndarray:
        dtype = np.asarray(getattr(self.meta, column)).dtype
        return self._each_tile(x_row, y_row, z_row,
                               lambda t, x, y, z: t.lookup(x, y, z, column, fill), fill, dtype)

    def count_at(self, x_row, y_row, z_row) -> np.ndarray:
        return self.lookup(x_row, y_row, z_row, "count", 0)

    def occupied(self, x_row, y_row, z_row) -> np.ndarray:
        return self.count_at(x_row, y_row, z_row) > 0

    def pad_at(self, x_row, y_row, z_row) -> np.ndarray:
        return self._each_tile(x_row, y_row, z_row, lambda t, x, y, z: t.pad_at(x, y, z),
                               np.nan, np.float64)

    def state_at(self, x_row, y_row, z_row) -> np.ndarray:
        return self._each_tile(x_row, y_row, z_row, lambda t, x, y, z: t.state_at(x, y, z),
                               0, np.uint8)

    def ground_z_at(self, x_row, y_row) -> np.ndarray:
        return self.meta.ground_z_at(x_row, y_row)

    def geodetic2row(self, lat_deg, lon_deg, h_m):
        return self.meta.geodetic2row(lat_deg, lon_deg, h_m)

    def count_at_geodetic(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        return self.count_at(*self.geodetic2row(lat_deg, lon_deg, h_m))

    def occupied_geodetic(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        return self.occupied(*self.geodetic2row(lat_deg, lon_deg, h_m))

    def pad_at_geodetic(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        return self.pad_at(*self.geodetic2row(lat_deg, lon_deg, h_m))

    def state_at_geodetic(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        return self.state_at(*self.geodetic2row(lat_deg, lon_deg, h_m))


def open_map(path: str | Path, cache_tiles: int = 16):
    """A map for lookups: a :class:`TiledMap` for a tiled folder, else the whole map."""
    from orchardmap.voxels import VoxelMap

    return TiledMap(path, cache_tiles) if is_tiled(path) else VoxelMap.load(path)


def merge_tiled(paths, output: str | Path, merge_fn, tile_m: float | None = None) -> Path:
    """Merge maps tile by tile into a tiled folder: ``merge_fn(list of maps) -> map`` sums one
    tile's maps (a tiled input gives its tile, a single-file input the part of it in that
    tile). Memory: one tile of every input at a time, plus the single-file inputs."""
    from orchardmap.voxels import VoxelMap

    paths = [Path(p) for p in paths]
    tiled = [is_tiled(p) for p in paths]
    metas, singles = [], {}
    for k, p in enumerate(paths):
        if tiled[k]:
            m, t = _meta_map(p)
            metas.append((m, t))
        else:
            m = VoxelMap.load(p)
            metas.append((m, None))
            singles[k] = m
    if tile_m is None:
        tile_m = next((float(t["tile_m"]) for _, t in metas if t), TILE_M)
    split_singles = {k: split_tiles(m, tile_m) for k, m in singles.items()}
    keys = set()
    for k, (_, t) in enumerate(metas):
        if t is not None:
            if not math.isclose(float(t["tile_m"]), tile_m):
                raise InputError(f"{paths[k]}: tiles of {t['tile_m']} m, the others "
                                 f"{tile_m} m")
            keys |= set(_tile_keys(t))
        else:
            keys |= set(split_singles[k])
    root = Path(output)
    if root.exists():
        shutil.rmtree(root) if root.is_dir() else root.unlink()
    root.mkdir(parents=True)
    # the whole-map metadata (and terrain) from merging the inputs' empty metadata maps
    heads = [m for m, _ in metas]
    empties = []
    for m in heads:
        main, free = _columns_of(m)
        empties.append(_like(m, {n: v[:0] for n, v in main.items()},
                             None if free is None else {n: v[:0] for n, v in free.items()},
                             terrain=m.terrain,
                             extra={k: v for k, v in m.extra.items() if k != TILES_KEY}))
    head = merge_fn(empties)
    counts = {}
    total = 0
    for key in sorted(keys):
        part = []
        for k, p in enumerate(paths):
            if tiled[k]:
                tp = _tile_path(p, key)
                if tp.is_file():
                    part.append(VoxelMap.load(tp))
            elif key in split_singles[k]:
                part.append(split_singles[k][key])
        merged = merge_fn(part)
        merged.terrain = None
        merged.extra = dict(head.extra)
        tp = _tile_path(root, key)
        tp.parent.mkdir(parents=True, exist_ok=True)
        merged.save(tp)
        counts[f"{key[0]},{key[1]}"] = len(merged) + (0 if merged.free is None
                                                     else len(merged.free["i"]))
        total += len(merged)
    head.voxel_stats = dict(head.voxel_stats, voxels=total)
    _write_meta(root, head, tile_m, counts)
    return root


def tiles_info(path: str | Path) -> dict:
    """The tiling of a tiled map folder (``tile_m``, ``rows`` per tile)."""
    meta, tiles = _meta_map(Path(path))
    return json.loads(json.dumps(tiles))
