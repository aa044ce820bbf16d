"""Maps of one block merged by their sums (``orchardmap merge``), with the drives they hold.

Every map of a farm build carries, in its metadata (``VoxelMap.extra``), ``block`` (the block's
name) and ``drives``: one entry per drive it sums, ``{name, date, input_sha256, windows_s}``.
:func:`merge_block_maps` refuses maps of different voxel sizes or grids (naming both), orders
the maps by drive date and name (so the same maps give the same bytes in any order) and sums
them with :func:`orchardmap.voxels.merge_maps`. ``newer_replaces`` keeps only the maps of the
latest date: a new season's drive replaces the old one's voxels of that block.
"""

from __future__ import annotations

from pathlib import Path

from orchardmap.errors import InputError

FARM_META_KEYS = ("block", "drives")


def _label(m, name: str | None) -> str:
    drives = (m.extra or {}).get("drives") or []
    who = ", ".join(d.get("name", "?") for d in drives)
    src = name or getattr(m, "source", None) or "map"
    return f"{src} ({who})" if who else str(src)


def map_dates(m) -> list[str]:
    """The drive dates a map holds (ISO dates; empty for a map without farm metadata)."""
    return sorted(str(d.get("date")) for d in (m.extra or {}).get("drives") or []
                  if d.get("date"))


def newest(maps) -> list[int]:
    """Indices of the maps whose latest drive date is the latest of all (``--newer-replaces``)."""
    last = [map_dates(m)[-1] if map_dates(m) else "" for m in maps]
    top = max(last)
    return [k for k, d in enumerate(last) if d == top]


def check_same_grid(maps, names=None) -> None:
    """Refuse maps that cannot be summed: different voxel sizes, origins or row angles; the
    message names both maps and their drives."""
    names = list(names) if names is not None else [None] * len(maps)
    m0 = maps[0]
    for m, n in zip(maps[1:], names[1:], strict=True):
        if m.voxel_m != m0.voxel_m:
            raise InputError(
                f"{_label(m0, names[0])} has {m0.voxel_m} m voxels and {_label(m, n)} "
                f"{m.voxel_m} m: maps of one block merge only at one voxel size")
        if m.origin != m0.origin or m.row_angle_deg != m0.row_angle_deg:
            raise InputError(
                f"{_label(m0, names[0])} and {_label(m, n)} lie on different grids (origin "
                f"{m0.origin} at {m0.row_angle_deg} deg, origin {m.origin} at "
                f"{m.row_angle_deg} deg): build both with the block's origin and row angle "
                "(--blocks blocks.gpkg of the earlier build)")


def merge_block_maps(maps, names=None, *, newer_replaces: bool = False, block: str | None = None):
    """One map of the sums of ``maps`` (VoxelMap), with the union of their drives.

    Raises
    ------
    InputError
        No maps, or maps of different voxel sizes or grids (both named).
    """
    from orchardmap.voxels import merge_maps

    maps = list(maps)
    if not maps:
        raise InputError("nothing to merge")
    names = list(names) if names is not None else [None] * len(maps)
    check_same_grid(maps, names)
    order = sorted(range(len(maps)), key=lambda k: (map_dates(maps[k]) or [""],
                                                   _drive_names(maps[k]), str(names[k])))
    maps = [maps[k] for k in order]
    if newer_replaces:
        maps = [maps[k] for k in newest(maps)]
    out = merge_maps(maps)
    drives = []
    for m in maps:
        drives += list((m.extra or {}).get("drives") or [])
    blocks = {(m.extra or {}).get("block") for m in maps} - {None}
    out.extra = dict(out.extra or {})
    out.extra["block"] = block or (blocks.pop() if len(blocks) == 1 else None)
    out.extra["drives"] = sorted(drives, key=lambda d: (str(d.get("date")), str(d.get("name"))))
    if newer_replaces:
        out.extra["newer_replaces"] = True
    return out


def _drive_names(m) -> list[str]:
    return sorted(str(d.get("name")) for d in (m.extra or {}).get("drives") or [])


def merge_files(paths, output, *, newer_replaces: bool = False):
    """Merge map files (or tiled map folders) into ``output``; returns the merged map."""
    from orchardmap.tiles import load_any_map, save_map

    paths = [Path(p) for p in paths]
    maps = [load_any_map(p) for p in paths]
    out = merge_block_maps(maps, [str(p) for p in paths], newer_replaces=newer_replaces)
    save_map(out, Path(output))
    return out
