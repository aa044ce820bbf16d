"""The drives of a farm build: found among files, folders and globs, and their GNSS tracks."""

from __future__ import annotations

import datetime as _dt
import glob
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError, OrchardmapError
from orchardmap.farm.blocks import DriveTrack

#: Recordings a folder may hold (a ROS 2 bag is a folder of its own).
RECORDING_SUFFIXES = (".pcap", ".pcapng", ".pcap.gz", ".pcapng.gz")


def _is_recording(p: Path) -> bool:
    return p.is_file() and p.name.lower().endswith(RECORDING_SUFFIXES)


def _is_bag(p: Path) -> bool:
    return p.is_dir() and ((p / "metadata.yaml").is_file()
                           or any(p.glob("*.db3")) or any(p.glob("*.mcap")))


def _in_folder(d: Path) -> list[Path]:
    if _is_bag(d):
        return [d]
    found = sorted(p for p in d.iterdir() if _is_recording(p))
    if found:
        return found
    out: list[Path] = []
    for sub in sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith(".")):
        out += _in_folder(sub)
    return out


def resolve_drives(args: list[str | Path]) -> list[Path]:
    """Every drive among ``args``: recordings, folders (their recordings, else their
    subfolders' recordings; a ROS 2 bag folder is one drive) and glob patterns, in the order
    given, each once.

    Raises
    ------
    InputError
        An argument that names nothing, or no drive at all.
    """
    out: list[Path] = []
    for a in args:
        s = str(a)
        if any(c in s for c in "*?["):
            hits = [Path(h) for h in sorted(glob.glob(s, recursive=True))]
            if not hits:
                raise InputError(f"{s}: the pattern matches nothing")
            paths = []
            for h in hits:
                paths += _in_folder(h) if h.is_dir() else ([h] if h.is_file() else [])
        else:
            p = Path(s)
            if p.is_dir():
                paths = _in_folder(p)
                if not paths:
                    raise InputError(f"{p}: no recordings (.pcap, .pcapng, ROS 2 bag) in it")
            elif p.is_file():
                paths = [p]
            else:
                raise InputError(f"{p}: no such file or folder")
        for q in paths:
            if q.resolve() not in {x.resolve() for x in out}:
                out.append(q)
    if not out:
        raise InputError("no drives given")
    return out


def drive_names(paths: list[Path]) -> list[str]:
    """A short unique name per drive: the file stem, or the folder's name for ``scan.pcap``
    (the recorder's and simulator's file name) and bags."""
    names = []
    for p in paths:
        stem = p.name.split(".")[0]
        name = p.parent.name if (p.is_file() and stem in ("scan", "capture", "drive")) else stem
        if p.is_dir():
            name = p.name
        base, k = name, 2
        while name in names:
            name = f"{base}-{k}"
            k += 1
        names.append(name)
    return names


def read_track(path: Path, name: str, cfg, origin=None, track=None) -> DriveTrack:
    """One drive's usable GNSS epochs (the build's fix qualities) in ENU at ``origin`` (None:
    its own first fix, rounded). Raises :class:`OrchardmapError` for an unreadable drive."""
    from orchardmap.build import make_trajectory
    from orchardmap.geo.frames import enu2geodetic
    from orchardmap.io.scan import open_scan

    if origin is not None:
        cfg = cfg.model_copy(deep=True)
        cfg.georef.origin = {"lat": origin[0], "lon": origin[1], "h": origin[2]}
    if track is None:
        try:
            track = open_scan(path, sensor=cfg.decode.sensor).read_track()
        except OrchardmapError as exc:
            msg = str(exc)
            raise InputError(msg if str(path) in msg else f"{path}: {msg}") from exc
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: cannot read ({exc})") from exc
    traj = make_trajectory(track, cfg)
    hd = traj.heading_at_epochs()
    lat, lon, h = enu2geodetic(traj.enu_m[:, 0], traj.enu_m[:, 1], traj.enu_m[:, 2],
                               *traj.origin)
    date = _dt.datetime.fromtimestamp(float(traj.time_s[0]), _dt.UTC).date().isoformat()
    tr = DriveTrack(name, Path(path), np.asarray(traj.time_s, float), np.asarray(traj.enu_m),
                    np.asarray(hd, float), np.asarray(traj.speed_m_s, float), np.asarray(lat),
                    np.asarray(lon), np.asarray(h), date)
    tr.origin = traj.origin
    tr.track = track
    return tr
