"""Run a simulated drive and write its outputs: ``scan.pcap``, ``labels.npy``, ``trees.csv``,
``truth.json`` and ``poses.npy``.

- ``scan.pcap``: the recording layout (``orchardmap.io.pcapwrite``): RS-16 MSOP packets to 6699,
  a DIFOP to 7788 about once a second, NMEA sentences as datagrams to 10110, all in host-time
  order. LiDAR header clock = UTC (PPS-synced); host stamps a little after each packet's last
  firing; NMEA stamped a few ms after its epoch.
- ``labels.npy``: uint8 (n_msop_packets, 384) in MSOP packet order, slot = block*32 + channel;
  0 none, 1 ground, 2 trunk, 3 canopy, 4 weed (``docs/architecture.md``).
- ``trees.csv``: what a field crew measures (``tree_id,row,lat,lon,height_m``; tree base by
  handheld RTK with ~2 cm noise, height by tower ruler with ~5 cm noise), trees that stand only.
- ``truth.json``: origin, row angle, every tree's true position and height, branches, the ground
  model, the mount, the LiDAR and GNSS settings, the trajectory at 10 Hz, counts.
- ``poses.npy``: the true pose grid (200 Hz) that the simulator interpolates linearly at every
  firing time: antenna ENU, heading/pitch/roll, LiDAR origin ENU.

Work is split into chunks of ``chunk_packets`` packets, each with its own random stream derived
from the seed and the chunk number, so the same seed gives the same bytes with any number of
worker processes.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import multiprocessing
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orchardmap.errors import InputError
from orchardmap.io.pcapwrite import (
    DIFOP_PORT,
    HOST_IP,
    LIDAR_IP,
    MSOP_PORT,
    NMEA_PORT,
    PcapWriter,
    udp_frame,
)
from orchardmap.sensors import rs16
from orchardmap.simulate import compiled
from orchardmap.simulate import gnss as _gnss
from orchardmap.simulate.frames import enu2geodetic, row2enu
from orchardmap.simulate.lidar import simulate_packets
from orchardmap.simulate.orchard import LABEL_NAMES, Orchard, make_orchard
from orchardmap.simulate.presets import SimConfig
from orchardmap.simulate.vehicle import PoseGrid, lidar_pose, make_pose_grid

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
POSE_DTYPE = np.dtype([
    ("time_s", "<f8"), ("e", "<f8"), ("n", "<f8"), ("u", "<f8"),
    ("heading_deg", "<f8"), ("pitch_deg", "<f8"), ("roll_deg", "<f8"),
    ("lidar_e", "<f8"), ("lidar_n", "<f8"), ("lidar_u", "<f8"),
])


#: What the simulator models, and how (written into truth.json).
EFFECTS = [
    "crowns: high-spindle ellipsoids cut at the crown base (0.6-0.9 m), widest at 30 % of the "
    "crown, porous: Beer-Lambert free path with extinction 1.6-3.0 /m per tree",
    "trunks: solid vertical cylinders, radius 5-8 cm; planting error 4 cm; a few missing trees",
    "branches of taller trees (> 0.35 m taller) over shorter neighbours, above the neighbour's top",
    "ground: plane (slope preset) + smooth waves (bumpy: short steep waves) + a 4 cm grass layer; "
    "weed domes (porous) in the strip under the rows",
    "vehicle: middle of each alley, alternating direction, semicircular headland turns, "
    "accelerate/brake at row ends, +-2 cm autosteer wobble; roll/pitch from the ground under "
    "four wheels; 45 deg mount with lever arm",
    "RS-16: 600 rpm encoder azimuths, rs_driver slot azimuths/times, DIFOP vertical table, "
    "lens offset RX, Gaussian ranging noise, 0.5 cm wire resolution, intensity from "
    "reflectivity and incidence, link-budget drop-outs, dual return from two footprint halves",
    "clock: header = UTC (PPS); host capture 0.12 ms + jitter after the packet's last firing",
    "RTK: 10 Hz, Gauss-Markov position (1.2 cm h, 2.5 cm v per axis) and heading (0.12 deg) "
    "errors plus white noise, main antenna position, main->slave heading, optional "
    "float/lost spans; NMEA a few ms after the epoch over a 115200 baud line",
]


#: What the training systems add (written into truth.json for any but the plain spindle).
SHAPE_EFFECTS = (
    "training systems: the crown entry is the porous ellipsoid that holds the apex; 'parts' "
    "lists the tree's other ellipsoids (V-trellis: two leaders leaning into the alleys; open "
    "vase: scaffolds around a hollow centre); height_m is the highest point of all of them "
    "above the soil at the trunk; posts are solid cylinders labelled trunk (2) with no tree"
)


@dataclass
class Scene:
    """Everything the packets are simulated from (picklable, shared with worker processes)."""

    cfg: SimConfig
    orchard: Orchard
    grid: PoseGrid
    t0_us: int
    n_packets: int


@dataclass
class DriveSummary:
    """What :func:`simulate_drive` wrote."""

    outdir: Path
    n_msop: int
    n_difop: int
    n_nmea: int
    duration_s: float
    label_counts: dict
    file_bytes: dict


def build_scene(cfg: SimConfig) -> Scene:
    """Draw the orchard and the drive for ``cfg`` (deterministic in ``cfg.seed``)."""
    if cfg.orchard.rows < 1 or cfg.orchard.trees_per_row < 2:
        raise InputError("need at least 1 row of 2 trees")
    if not (0.1 <= cfg.vehicle.speed_m_s <= 5.0):
        raise InputError(f"speed must be within 0.1..5 m/s, got {cfg.vehicle.speed_m_s}")
    if cfg.lidar.return_mode not in ("single", "dual"):
        raise InputError("return mode must be 'single' or 'dual'")
    orchard = make_orchard(cfg.orchard, np.random.default_rng([cfg.seed, 0]))
    grid = make_pose_grid(orchard, cfg.vehicle, cfg.start_time_s,
                          np.random.default_rng([cfg.seed, 1]))
    t0_us = int(round(cfg.start_time_s * 1e6)) + 20_000
    end_us = int(np.floor(grid.time_s[-1] * 1e6))
    n_packets = max(0, (end_us - t0_us) // cfg.lidar.packet_period_us - 1)
    return Scene(cfg, orchard, grid, t0_us, int(n_packets))


_WORKER_SCENE: Scene | None = None


def lidar_frames(payload: np.ndarray, ip_id: np.ndarray, port: int = MSOP_PORT) -> np.ndarray:
    """Ethernet/IPv4/UDP frames for LiDAR datagrams, vectorised; equal to
    :func:`orchardmap.io.pcapwrite.udp_frame` with the sensor's addresses.

    Parameters
    ----------
    payload : (P, L) uint8
        Datagram payloads of equal length.
    ip_id : (P,) int
        IPv4 identification of each datagram (the sensor's counter).
    """
    p, length = payload.shape
    template = np.frombuffer(udp_frame(bytes(length), src_ip=LIDAR_IP, dst_ip=HOST_IP,
                                       src_port=port, dst_port=port, ip_id=0), np.uint8)
    frames = np.empty((p, template.size), np.uint8)
    frames[:] = template
    frames[:, 42:] = payload
    ids = np.asarray(ip_id, np.int64) & 0xFFFF
    frames[:, 18] = ids >> 8
    frames[:, 19] = ids & 0xFF
    # IPv4 header checksum over the 20 header bytes with the checksum field zeroed.
    hdr = template[14:34].astype(np.int64)
    words = hdr[0::2] * 256 + hdr[1::2]
    base = int(words.sum() - words[5] - words[2])  # without checksum and id
    total = base + ids
    total = (total & 0xFFFF) + (total >> 16)
    total = (total & 0xFFFF) + (total >> 16)
    csum = ~total & 0xFFFF
    frames[:, 24] = csum >> 8
    frames[:, 25] = csum & 0xFF
    return frames


def _with_ip_id(frame: np.ndarray, ip_id: int) -> bytes:
    """Frame bytes with the IPv4 id set and the header checksum updated (RFC 1624); ``frame``
    was built with id 0."""
    old = int(frame[24]) << 8 | int(frame[25])
    total = (~old & 0xFFFF) + ip_id
    total = (total & 0xFFFF) + (total >> 16)
    csum = ~total & 0xFFFF
    frame[18] = ip_id >> 8
    frame[19] = ip_id & 0xFF
    frame[24] = csum >> 8
    frame[25] = csum & 0xFF
    return frame.tobytes()


def _chunk(scene: Scene, c: int):
    cfg = scene.cfg
    k0 = c * cfg.chunk_packets
    k = np.arange(k0, min(k0 + cfg.chunk_packets, scene.n_packets))
    rng = np.random.default_rng([cfg.seed, 3, c])
    b = simulate_packets(k, scene.t0_us, cfg.lidar, scene.orchard, scene.grid, cfg.mount, rng)
    return b.host_ns, b.payload, b.labels


def _worker_chunk(c: int):
    assert _WORKER_SCENE is not None
    return _chunk(_WORKER_SCENE, c)


def _side_records(scene: Scene) -> tuple[list[tuple[int, int, bytes]], _gnss.GnssEpochs]:
    """DIFOP and NMEA datagrams: (host ns, port, payload), sorted by time."""
    cfg = scene.cfg
    origin = (cfg.lat_deg, cfg.lon_deg, cfg.h_m)
    ep = _gnss.make_epochs(scene.grid, cfg.row_angle_deg, cfg.gnss,
                           np.random.default_rng([cfg.seed, 2]), cfg.vehicle.heading_offset_deg)
    recs = [(t, NMEA_PORT, s) for t, s in _gnss.nmea_records(ep, origin, cfg.gnss,
                                                         np.random.default_rng([cfg.seed, 4]))]
    lp = cfg.lidar
    t_first = scene.t0_us * 1e-6
    t_last = t_first + scene.n_packets * lp.packet_period_us * 1e-6
    td = np.arange(t_first + 0.37, t_last, lp.difop_period_s)
    if td.size:
        lat, lon, _ = enu2geodetic(ep.enu_true[:, 0], ep.enu_true[:, 1], ep.enu_true[:, 2],
                                   *origin)
    vert = lp.difop_vertical_deg()
    for t in td:
        i = max(0, int(np.searchsorted(ep.time_s, np.floor(t), side="right")) - 1)
        gprmc = _gnss.gprmc_for_difop(float(np.floor(t)), float(lat[i]), float(lon[i]))
        pkt = rs16.encode_difop(time_s=float(t), rpm=lp.rpm, return_mode=lp.return_mode,
                                vertical_deg=vert, distance_resolution_m=lp.distance_resolution_m,
                                gprmc=gprmc, serial=b"\x00\x16\x20\x19\x00\x42")
        recs.append((int(round((t + 0.0002) * 1e9)), DIFOP_PORT, pkt))
    recs.sort(key=lambda r: r[0])
    return recs, ep


#: Most worker processes :func:`default_workers` picks (beyond this the writer, one process
#: interleaving and writing every packet, is the bottleneck).
MAX_DEFAULT_WORKERS = 4


def default_workers() -> int:
    """Worker processes for the ray casting when none are asked for: the CPUs this process may
    run on, at most :data:`MAX_DEFAULT_WORKERS` (2 on a 2-core machine)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(n, MAX_DEFAULT_WORKERS))


def simulate_drive(outdir: str | os.PathLike, cfg: SimConfig, *, workers: int | None = None,
                   progress: Callable[[int, int], None] | None = None) -> DriveSummary:
    """Simulate the drive of ``cfg`` and write its files into ``outdir``.

    Parameters
    ----------
    outdir : path
        Created if needed; existing outputs are overwritten.
    workers : int, optional
        Processes for the ray casting (1 = in this process; default :func:`default_workers`).
        Outputs do not depend on it: every chunk of ``cfg.chunk_packets`` packets has its own
        random stream and the chunks are written in order.
    progress : callable(done, total), optional
        Called after every chunk with packets done and the total.
    """
    global _WORKER_SCENE
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    if workers is None:
        workers = default_workers()
    scene = build_scene(cfg)
    side, ep = _side_records(scene)
    n = scene.n_packets
    n_chunks = -(-n // cfg.chunk_packets)
    labels = np.lib.format.open_memmap(out / "labels.npy", mode="w+", dtype=np.uint8,
                                       shape=(n, 384))
    counts = np.zeros(5, np.int64)
    n_difop = sum(1 for r in side if r[1] == DIFOP_PORT)
    pool = None
    if workers > 1 and n_chunks > 1:
        # Compile (or load) the kernels once here, so the forked workers inherit them.
        compiled.warm_up()
        _WORKER_SCENE = scene
        pool = multiprocessing.get_context("fork").Pool(workers)
        results = pool.imap(_worker_chunk, range(n_chunks))
    else:
        results = (_chunk(scene, c) for c in range(n_chunks))
    si = 0
    last_ns = 0
    done = 0
    lidar_id = 0

    def write_side(w, rec):
        nonlocal last_ns, lidar_id
        ts, port, data = rec
        ts = max(ts, last_ns + 1)
        if port == NMEA_PORT:
            w.write_nmea(ts, data)
        else:
            lidar_id = (lidar_id + 1) & 0xFFFF
            w.write_frame(ts, udp_frame(data, src_ip=LIDAR_IP, dst_ip=HOST_IP, src_port=port,
                                        dst_port=port, ip_id=lidar_id))
        last_ns = ts

    try:
        with PcapWriter(out / "scan.pcap") as w:
            for c, (host_ns, payload, lab) in enumerate(results):
                k0 = c * cfg.chunk_packets
                labels[k0:k0 + lab.shape[0]] = lab
                counts += np.bincount(lab.ravel(), minlength=5)[:5]
                # The sensor numbers every datagram it sends (MSOP and DIFOP alike), so the
                # IPv4 id is set as the packets are interleaved with the DIFOPs.
                frames = lidar_frames(payload, np.zeros(payload.shape[0], np.int64))
                for i in range(payload.shape[0]):  # one pcap record per packet
                    t = max(int(host_ns[i]), last_ns + 1)
                    while si < len(side) and side[si][0] <= t:
                        write_side(w, side[si])
                        si += 1
                    t = max(t, last_ns + 1)
                    lidar_id = (lidar_id + 1) & 0xFFFF
                    w.write_frame(t, _with_ip_id(frames[i], lidar_id))
                    last_ns = t
                done += payload.shape[0]
                if progress is not None:
                    progress(done, n)
            for rec in side[si:]:
                write_side(w, rec)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
            _WORKER_SCENE = None
    labels.flush()
    del labels
    poses = _write_poses(out / "poses.npy", scene)
    trees = tree_table(scene)
    write_field_sheet(out / "trees.csv", trees, scene.cfg)
    sizes = {name: (out / name).stat().st_size for name in
             ("scan.pcap", "labels.npy", "poses.npy", "trees.csv")}
    summary = DriveSummary(out, n, n_difop, sum(1 for r in side if r[1] == NMEA_PORT),
                           float(scene.grid.time_s[-1] - scene.grid.time_s[0]),
                           {LABEL_NAMES[i]: int(counts[i]) for i in range(5)}, sizes)
    _write_truth(out / "truth.json", scene, trees, ep, poses, summary)
    summary.file_bytes["truth.json"] = (out / "truth.json").stat().st_size
    return summary


def _pose_table(scene: Scene, t: np.ndarray) -> np.ndarray:
    cfg = scene.cfg
    q = scene.grid.interp(t)
    e, n, u = row2enu(q["x"], q["y"], q["z"], cfg.row_angle_deg)
    pos, _ = lidar_pose(scene.grid, cfg.mount, t)
    le, ln, lu = row2enu(pos[:, 0], pos[:, 1], pos[:, 2], cfg.row_angle_deg)
    out = np.zeros(t.shape[0], POSE_DTYPE)
    out["time_s"] = t
    out["e"], out["n"], out["u"] = e, n, u
    out["heading_deg"] = (np.degrees(q["heading_row"]) + cfg.row_angle_deg) % 360.0
    out["pitch_deg"] = np.degrees(q["pitch"])
    out["roll_deg"] = np.degrees(q["roll"])
    out["lidar_e"], out["lidar_n"], out["lidar_u"] = le, ln, lu
    return out


def _write_poses(path: Path, scene: Scene) -> np.ndarray:
    poses = _pose_table(scene, scene.grid.time_s)
    np.save(path, poses)
    return poses


def tree_table(scene: Scene) -> dict[str, np.ndarray]:
    """True tree columns: ids, rows, base ENU and geodetic, heights (all slots, gaps included)."""
    cfg = scene.cfg
    o = scene.orchard
    e, n, u = row2enu(o.base_x, o.base_y, o.base_z, cfg.row_angle_deg)
    lat, lon, h = enu2geodetic(e, n, u, cfg.lat_deg, cfg.lon_deg, cfg.h_m)
    return {"tree_id": np.arange(o.n_slots) + 1, "row": o.row + 1, "index": o.index + 1,
            "present": o.present, "x_row": o.base_x, "y_row": o.base_y, "e": e, "n": n, "u": u,
            "lat": lat, "lon": lon, "h": h, "height_m": o.height_m}


def write_field_sheet(path: Path, tt: dict[str, np.ndarray], cfg: SimConfig) -> None:
    """The simulated field crew's sheet (``trees.csv``): the present trees' positions with the
    crew's RTK-pole error and their heights with the crew's measuring error (seeded by
    ``cfg.seed``). ``tt``: the truth arrays of ``_tree_table`` (ENU metres at ``cfg``'s origin)."""
    rng = np.random.default_rng([cfg.seed, 5])
    m = tt["present"]
    k = int(m.sum())
    de, dn = rng.normal(0, cfg.crew_position_sigma_m / np.sqrt(2), (2, k))
    lat, lon, _ = enu2geodetic(tt["e"][m] + de, tt["n"][m] + dn, tt["u"][m],
                               cfg.lat_deg, cfg.lon_deg, cfg.h_m)
    hm = np.round(tt["height_m"][m] + rng.normal(0, cfg.crew_height_sigma_m, k), 2)
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["tree_id", "row", "lat", "lon", "height_m"])
    for i, r, la, lo, hh in zip(tt["tree_id"][m], tt["row"][m], lat, lon, hm, strict=True):
        wr.writerow([int(i), int(r), f"{la:.9f}", f"{lo:.9f}", f"{hh:.2f}"])
    path.write_text(buf.getvalue())


def _post_truth(scene: Scene, parts) -> list[dict]:
    """Trellis posts for truth.json: base in the row frame, ENU and WGS-84, height, radius."""
    cfg = scene.cfg
    k = np.flatnonzero(parts.post)
    soil = scene.orchard.ground.soil(parts.post_x[k], parts.post_y[k])
    e, n, u = row2enu(parts.post_x[k], parts.post_y[k], soil, cfg.row_angle_deg)
    lat, lon, h = enu2geodetic(e, n, u, cfg.lat_deg, cfg.lon_deg, cfg.h_m)
    return [{"slot_tree_id": int(s) + 1, "x_row": float(parts.post_x[s]),
             "y_row": float(parts.post_y[s]), "e": float(e[i]), "n": float(n[i]),
             "u": float(u[i]), "lat": float(lat[i]), "lon": float(lon[i]), "h": float(h[i]),
             "height_m": float(parts.post_ztop[s] - soil[i]),
             "radius_m": float(parts.post_r[s])} for i, s in enumerate(k)]


def tree_records(tt: dict[str, np.ndarray], o) -> list[dict]:
    """truth.json's per-planting-position records: ids, geodetic/ENU/row-frame trunk base
    (from :func:`tree_table`), height and crown centre (row frame, m); ``None`` for a missing
    tree's height and crown."""
    return [{
        "tree_id": int(tt["tree_id"][s]), "row": int(tt["row"][s]),
        "index": int(tt["index"][s]), "present": bool(tt["present"][s]),
        "lat": float(tt["lat"][s]), "lon": float(tt["lon"][s]), "h": float(tt["h"][s]),
        "e": float(tt["e"][s]), "n": float(tt["n"][s]), "u": float(tt["u"][s]),
        "x_row": float(tt["x_row"][s]), "y_row": float(tt["y_row"][s]),
        "height_m": float(o.height_m[s]) if o.present[s] else None,
        "crown": None if not o.present[s] else {
            "centre_row": [float(o.crown_cx[s]), float(o.crown_cy[s]), float(o.crown_cz[s])]},
    } for s in range(o.n_slots)]


def json_plain(value):
    """``json.dumps`` default: numpy scalars as Python numbers."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _write_truth(path: Path, scene: Scene, tt: dict[str, np.ndarray], ep, poses: np.ndarray,
                 summary: DriveSummary) -> None:
    cfg = scene.cfg
    o = scene.orchard
    lp = cfg.lidar
    trees = tree_records(tt, o)
    for s, rec in enumerate(trees):
        if o.present[s]:
            rec["crown"].update({
                "semi_axes_m": [float(o.crown_ax[s]), float(o.crown_ay[s]),
                                float(o.crown_az[s])],
                "base_z_row": float(o.crown_zcut[s]),
                "extinction_per_m": float(o.crown_mu[s])})
        rec["trunk_radius_m"] = float(o.trunk_r[s]) if o.present[s] else None
        if o.parts is not None and o.present[s]:
            rec["crown"].update(o.parts.truth(s))
    branches = [{
        "owner_tree_id": int(o.branch_owner[s]) + 1, "over_tree_id": int(s) + 1,
        "centre_row": [float(o.branch_cx[s]), float(o.branch_cy[s]), float(o.branch_cz[s])],
        "semi_axes_m": [float(o.branch_ax[s]), float(o.branch_ay[s]), float(o.branch_az[s])],
        "top_above_over_tree_base_m": float(o.branch_cz[s] + o.branch_az[s] - o.base_z[s]),
    } for s in np.flatnonzero(o.branch)]
    posts = [] if o.parts is None else _post_truth(scene, o.parts)
    sub = poses[:: max(1, int(round(0.1 / (scene.grid.time_s[1] - scene.grid.time_s[0]))))]
    traj = {name: [round(float(v), 6) for v in sub[name]] for name in POSE_DTYPE.names}
    truth = {
        "format": "orchardmap-simulate", "version": FORMAT_VERSION,
        "preset": cfg.preset, "seed": cfg.seed,
        "row_angle_deg": cfg.row_angle_deg,
        "origin": {"lat": cfg.lat_deg, "lon": cfg.lon_deg, "h": cfg.h_m},
        "geoid_sep_m": cfg.gnss.geoid_sep_m,
        "frames": {
            "enu": "East-North-Up at origin (WGS-84), metres",
            "row": "ENU rotated about Up: x = e cos(a) - n sin(a), y = e sin(a) + n cos(a), "
                   "a = row_angle_deg; row i at x = i*row_spacing, tree j at y = j*plant_spacing",
            "vehicle": "x right, y forward, z up; origin the main GNSS antenna",
            "tree_id": "row-major, 1-based: (row-1)*trees_per_row + index",
        },
        "mount": {"roll_deg": cfg.mount.roll_deg, "pitch_deg": cfg.mount.pitch_deg,
                  "yaw_deg": cfg.mount.yaw_deg, "lever_arm_m": list(cfg.mount.lever_arm_m),
                  "heading_offset_deg": cfg.vehicle.heading_offset_deg},
        "lidar": {"model": "RS-16", "rpm": lp.rpm, "return_mode": lp.return_mode,
                  "calibration": lp.calibration,
                  "vertical_deg": [float(v) for v in lp.vertical_deg()],
                  "distance_resolution_m": lp.distance_resolution_m,
                  "range_sigma_m": lp.range_sigma_m,
                  "packet_period_us": lp.packet_period_us,
                  "first_packet_time_s": scene.t0_us * 1e-6,
                  "clock": "header time = UTC (PPS-synced); host time = last firing + "
                           f"{lp.host_latency_s * 1e3:.2f} ms + exponential jitter "
                           f"(mean {lp.host_jitter_s * 1e3:.2f} ms)",
                  "n_msop_packets": summary.n_msop, "n_difop_packets": summary.n_difop},
        "gnss": {"rate_hz": cfg.gnss.rate_hz, "heading_sentence": cfg.gnss.heading_sentence,
                 "sigma_h_m": cfg.gnss.sigma_h_m, "sigma_v_m": cfg.gnss.sigma_v_m,
                 "sigma_heading_deg": cfg.gnss.sigma_heading_deg,
                 "fix_spans": [list(s) for s in cfg.gnss.fix_spans],
                 "n_epochs": int(ep.time_s.shape[0]), "n_sentences": summary.n_nmea,
                 "position": "main antenna (vehicle-frame origin)",
                 "heading": "main -> slave bearing = vehicle heading + heading_offset_deg"},
        "orchard": cfg.to_dict()["orchard"],
        "ground": o.ground.to_dict(),
        "trees": trees,
        "branches": branches,
        **({"training": cfg.orchard.training, "posts": posts}
           if cfg.orchard.training != "spindle" or posts else {}),
        "weeds": int(o.weed.sum()),
        "effects": EFFECTS + ([] if o.parts is None else [SHAPE_EFFECTS]),
        "labels": {"file": "labels.npy", "shape": [summary.n_msop, 384],
                   "values": {str(k): v for k, v in LABEL_NAMES.items()},
                   "note": "grass on the soil is ground (1); weed domes 0.15-0.5 m are weed (4)",
                   "counts": summary.label_counts},
        "poses": {"file": "poses.npy", "rate_hz": 1.0 / float(scene.grid.time_s[1]
                                                            - scene.grid.time_s[0]),
                  "columns": list(POSE_DTYPE.names),
                  "note": "the simulator interpolates this grid linearly at every firing time"},
        "trajectory": traj,
        "duration_s": summary.duration_s,
        "config": cfg.to_dict(),
    }
    path.write_text(json.dumps(truth, indent=1, allow_nan=False, default=json_plain) + "\n")
