"""A simulated farm: several blocks at their own row bearings and tree sizes, scanned in several
drives on different days, with transits on a farm track between the blocks.

Each block is an orchard of the single-drive simulator (``orchardmap.simulate.orchard``) in its
own row frame at its own origin (the base of its tree 0 of row 0, on flat ground at the farm's
ellipsoidal height). A drive visits blocks in turn, driving some of each block's alleys
(``orchardmap.simulate.vehicle``), and joins the visits by a transit: a smooth track (a cubic
Hermite curve) from where the last visit stopped to where the next starts, expressed in the row
frame of the block it leaves (whose ground the LiDAR sees on the way). Packets, GNSS epochs and
DIFOPs of all the pieces are written into one pcap per drive, in time order, exactly as
:func:`orchardmap.simulate.drive.simulate_drive` writes one drive.

Outputs of :func:`simulate_farm` in ``OUTDIR``:

- ``<drive>/scan.pcap`` (LiDAR + NMEA, the recording layout), ``<drive>/labels.npy`` (per
  return truth, as for one drive) and ``<drive>/truth.json`` (``format`` =
  ``orchardmap-farm-drive``: the trees of every block with their lat/lon, the drive's pieces
  with their times, so ``orchardmap build --truth <drive>`` scores ground and tree positions);
- ``blocks/<block>/truth.json`` + ``trees.csv``: one block's orchard in the single-drive truth
  layout (``orchardmap.simulate.truth.sim_truth`` rebuilds it from its seed) and its field
  sheet;
- ``farm.json``: blocks (name, origin, row bearing, outline as lat/lon, tree counts) and drives
  (name, date, pieces), the truth a farm build is scored against.

Random streams: block ``b``'s orchard from ``[block_seed, 0]`` (``block_seed = 1000 * seed + b +
1``), the same in every drive; drive ``d``'s path of block ``b`` from ``[seed, 50, d, b]``, its
transits from ``[seed, 51, d, i]``, GNSS from ``[seed, 52, d, piece]`` and
``[seed, 53, d, piece]``, LiDAR chunk ``c`` from ``[seed, 54, d, c]``: the bytes do not depend on
the number of worker processes.
"""

from __future__ import annotations

import copy
import dataclasses
import datetime as _dt
import json
import multiprocessing
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orchardmap.errors import ConfigError
from orchardmap.io.pcapwrite import DIFOP_PORT, HOST_IP, LIDAR_IP, NMEA_PORT, PcapWriter, udp_frame
from orchardmap.sensors import rs16
from orchardmap.simulate import compiled
from orchardmap.simulate import gnss as _gnss
from orchardmap.simulate.drive import (
    _with_ip_id,
    default_workers,
    json_plain,
    lidar_frames,
    tree_records,
    write_field_sheet,
)
from orchardmap.simulate.frames import enu2geodetic, enu2row, geodetic2enu, row2enu
from orchardmap.simulate.gnss import GnssParams
from orchardmap.simulate.lidar import LidarParams, simulate_packets
from orchardmap.simulate.orchard import Orchard, make_orchard
from orchardmap.simulate.presets import DEFAULT_START_TIME_S, SimConfig, apply_crown
from orchardmap.simulate.vehicle import Mount, PoseGrid, VehicleParams, make_pose_grid

FARM_FORMAT_VERSION = 1
DAY_S = 86400.0


@dataclass
class FarmBlock:
    """One block: where its tree 0 of row 0 stands (metres east/north of the farm origin), its
    row bearing (degrees clockwise from north), training system (``presets.CROWNS``) and size."""

    name: str
    east_m: float
    north_m: float
    row_angle_deg: float
    crown: str
    rows: int
    trees_per_row: int


@dataclass
class FarmVisit:
    """A drive's visit to block ``block`` (index), driving ``alleys`` (as ``VehicleParams``)."""

    block: int
    alleys: tuple[int, ...]


@dataclass
class FarmDrive:
    """One drive: its folder name, its start (seconds after the farm's start time) and visits."""

    name: str
    start_offset_s: float
    visits: list[FarmVisit]


@dataclass
class FarmConfig:
    """Everything a simulated farm depends on (with the seed it fixes every output byte)."""

    preset: str = "farm"
    seed: int = 0
    lat_deg: float = 40.18
    lon_deg: float = 116.97
    h_m: float = 23.0
    start_time_s: float = DEFAULT_START_TIME_S
    blocks: list[FarmBlock] = field(default_factory=list)
    drives: list[FarmDrive] = field(default_factory=list)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    mount: Mount = field(default_factory=Mount)
    lidar: LidarParams = field(default_factory=LidarParams)
    gnss: GnssParams = field(default_factory=GnssParams)
    #: Cruise speed on the farm track between blocks, m/s.
    transit_speed_m_s: float = 2.0
    #: Straight run out of a block and into the next before the track bends, metres.
    transit_straight_m: float = 4.0
    crew_position_sigma_m: float = 0.02
    crew_height_sigma_m: float = 0.05
    chunk_packets: int = 200

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _vehicle() -> VehicleParams:
    return VehicleParams(headland_m=1.5, standstill_start_s=0.6, standstill_end_s=0.3,
                         turn_speed_m_s=1.0, accel_m_s2=0.6, decel_m_s2=0.8)


def _farm() -> FarmConfig:
    # Three blocks of four short rows (~12-14 m): a pear block, an apple block across it and a
    # citrus block of big round crowns; two drives a day apart, each driving three of a block's
    # five alleys (the middle one in both).
    cfg = FarmConfig(preset="farm", vehicle=_vehicle())
    cfg.blocks = [
        FarmBlock("A", 0.0, 0.0, 12.75, "pear", 4, 9),
        FarmBlock("B", 45.0, 40.0, 75.0, "apple", 4, 13),
        FarmBlock("C", 60.0, -45.0, 150.0, "citrus", 4, 5),
    ]
    first, second = (-1, 0, 1), (1, 2, 3)
    cfg.drives = [
        FarmDrive("drive1", 0.0, [FarmVisit(0, first), FarmVisit(1, first), FarmVisit(2, first)]),
        FarmDrive("drive2", DAY_S + 3600.0,
                  [FarmVisit(2, second), FarmVisit(1, second), FarmVisit(0, second)]),
    ]
    return cfg


def _farm_small() -> FarmConfig:
    # A test's farm: two blocks of two rows (a pear block and an apple block across it), two
    # drives a day apart, each driving two of a block's three alleys (the middle one in both),
    # a short quick transit: ~40 s a drive.
    cfg = FarmConfig(preset="farm-small", vehicle=_vehicle(), transit_speed_m_s=3.0)
    cfg.vehicle.headland_m = 0.8
    cfg.vehicle.speed_m_s = 1.5
    cfg.vehicle.turn_speed_m_s = 1.5
    cfg.vehicle.accel_m_s2 = 1.0
    cfg.vehicle.decel_m_s2 = 1.0
    cfg.blocks = [
        FarmBlock("A", 0.0, 0.0, 12.75, "pear", 2, 4),
        FarmBlock("B", 20.0, 14.0, 75.0, "apple", 2, 5),
    ]
    cfg.drives = [
        FarmDrive("drive1", 0.0, [FarmVisit(0, (-1, 0)), FarmVisit(1, (-1, 0))]),
        FarmDrive("drive2", DAY_S + 3600.0, [FarmVisit(1, (0, 1)), FarmVisit(0, (0, 1))]),
    ]
    return cfg


FARM_PRESETS = {"farm": _farm, "farm-small": _farm_small}


def farm_preset(name: str) -> FarmConfig:
    """A fresh configuration of a farm preset (``farm`` or ``farm-small``)."""
    try:
        return FARM_PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown farm preset {name!r}; choose one of "
                          f"{', '.join(FARM_PRESETS)}") from None


def block_config(cfg: FarmConfig, b: int) -> SimConfig:
    """Block ``b`` as a single-drive configuration (its origin, bearing, orchard, seed)."""
    blk = cfg.blocks[b]
    lat, lon, _ = enu2geodetic(blk.east_m, blk.north_m, 0.0, cfg.lat_deg, cfg.lon_deg, cfg.h_m)
    sc = SimConfig(preset=f"{cfg.preset}-{blk.name}", seed=1000 * cfg.seed + b + 1,
                   lat_deg=float(lat), lon_deg=float(lon), h_m=cfg.h_m,
                   row_angle_deg=blk.row_angle_deg, start_time_s=cfg.start_time_s,
                   vehicle=copy.deepcopy(cfg.vehicle), mount=copy.deepcopy(cfg.mount),
                   lidar=copy.deepcopy(cfg.lidar), gnss=copy.deepcopy(cfg.gnss),
                   crew_position_sigma_m=cfg.crew_position_sigma_m,
                   crew_height_sigma_m=cfg.crew_height_sigma_m, chunk_packets=cfg.chunk_packets)
    apply_crown(sc, blk.crown)
    sc.orchard.rows = blk.rows
    sc.orchard.trees_per_row = blk.trees_per_row
    return sc


@dataclass
class Piece:
    """A stretch of one drive in one row frame: a block visit or a transit."""

    kind: str              # "block" or "transit"
    block: int             # the visited block, or the block whose frame a transit uses
    frame: SimConfig       # origin and row bearing of the frame (and the block's orchard)
    orchard: Orchard
    grid: PoseGrid


def _geo_of(frame: SimConfig, x, y, z):
    e, n, u = row2enu(x, y, z, frame.row_angle_deg)
    return enu2geodetic(e, n, u, frame.lat_deg, frame.lon_deg, frame.h_m)


def _transit(cfg: FarmConfig, frame: SimConfig, orchard: Orchard, a: PoseGrid,
             to: SimConfig, b: PoseGrid, t_start: float, rng: np.random.Generator) -> PoseGrid:
    """The farm track from the end of ``a`` (in ``frame``) to the start of ``b`` (in ``to``),
    as a pose grid in ``frame`` starting at ``t_start``."""
    dt = float(a.time_s[1] - a.time_s[0])
    p0 = np.array([a.x[-1], a.y[-1]])
    h0 = float(a.heading_row[-1])
    lat, lon, h = _geo_of(to, b.x[0], b.y[0], b.z[0])
    e, n, u = geodetic2enu(lat, lon, h, frame.lat_deg, frame.lon_deg, frame.h_m)
    x1, y1, z1 = enu2row(e, n, u, frame.row_angle_deg)
    p1 = np.array([float(x1), float(y1)])
    h1 = float(b.heading_row[0]) + np.radians(to.row_angle_deg - frame.row_angle_deg)
    d0 = np.array([np.sin(h0), np.cos(h0)])
    d1 = np.array([np.sin(h1), np.cos(h1)])
    ls = cfg.transit_straight_m
    q0, q1 = p0 + ls * d0, p1 - ls * d1
    span = float(np.hypot(*(q1 - q0)))
    # points along: straight out, a Hermite curve, straight in
    u_ = np.linspace(0.0, 1.0, 4001)[:, None]
    h00, h10 = 2 * u_**3 - 3 * u_**2 + 1, u_**3 - 2 * u_**2 + u_
    h01, h11 = -2 * u_**3 + 3 * u_**2, u_**3 - u_**2
    curve = h00 * q0 + h10 * span * d0 + h01 * q1 + h11 * span * d1
    w = np.linspace(0.0, 1.0, 201)[:, None]
    pts = np.vstack([p0 + w * (q0 - p0), curve[1:], q1 + w[1:] * (p1 - q1)])
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    total = float(s[-1])
    # the track's gentle wander (a few cm) is the autosteer's: none on a farm track
    vp = cfg.vehicle
    ds = 0.01
    sg = np.linspace(0.0, total, int(np.ceil(total / ds)) + 1)
    v = np.full(sg.size, cfg.transit_speed_m_s)
    v[0] = 0.0
    for i in range(1, v.size):  # 1 cm steps of the track
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * vp.accel_m_s2 * ds))
    v[-1] = 0.0
    for i in range(v.size - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * vp.decel_m_s2 * ds))
    seg_dt = 2 * np.diff(sg) / np.maximum(v[1:] + v[:-1], 1e-9)
    t_path = np.r_[0.0, np.cumsum(seg_dt)]
    t = np.arange(0.0, t_path[-1] + dt / 2, dt)
    st = np.interp(t, t_path, sg)
    px = np.interp(st, s, pts[:, 0])
    py = np.interp(st, s, pts[:, 1])
    tx = np.gradient(np.interp(sg, s, pts[:, 0]), sg)
    ty = np.gradient(np.interp(sg, s, pts[:, 1]), sg)
    hd = np.unwrap(np.arctan2(tx, ty))
    hd += np.round((h0 - hd[0]) / (2 * np.pi)) * 2 * np.pi
    heading = np.interp(st, sg, hd)
    z0 = float(a.z[-1])
    frac = st / max(total, 1e-9)
    z = z0 + (float(z1) - z0) * frac
    speed = np.interp(t, t_path, v, left=0.0, right=0.0)
    zeros = np.zeros_like(t)
    del rng  # the track has no random part; the stream is reserved for one
    return PoseGrid(time_s=t_start + t, x=px, y=py, z=z, heading_row=heading, pitch=zeros,
                    roll=zeros.copy(), speed_m_s=speed, alley=np.full(t.size, -1, np.int64))


def drive_pieces(cfg: FarmConfig, d: int, orchards: list[Orchard],
                 frames: list[SimConfig]) -> list[Piece]:
    """The pieces of drive ``d`` in time order, on one regular time grid without overlap."""
    drive = cfg.drives[d]
    t = cfg.start_time_s + drive.start_offset_s
    pieces: list[Piece] = []
    for i, visit in enumerate(drive.visits):
        b = visit.block
        vp = copy.deepcopy(cfg.vehicle)
        vp.alleys = tuple(visit.alleys)
        grid = make_pose_grid(orchards[b], vp, t, np.random.default_rng([cfg.seed, 50, d, b]))
        if pieces:
            prev = pieces[-1]
            dt = float(grid.time_s[1] - grid.time_s[0])
            tr = _transit(cfg, prev.frame, prev.orchard, prev.grid, frames[b], grid,
                          float(prev.grid.time_s[-1]) + dt,
                          np.random.default_rng([cfg.seed, 51, d, i]))
            pieces.append(Piece("transit", prev.block, prev.frame, prev.orchard, tr))
            # the visit starts right after the transit
            grid = make_pose_grid(orchards[b], vp, float(tr.time_s[-1]) + dt,
                                  np.random.default_rng([cfg.seed, 50, d, b]))
        pieces.append(Piece("block", b, frames[b], orchards[b], grid))
        t = float(grid.time_s[-1])
    return pieces


@dataclass
class _DriveScene:
    cfg: FarmConfig
    d: int
    pieces: list[Piece]
    t0_us: int
    n_packets: int
    #: first packet of each piece (packets by header time, piece by piece)
    first_packet: np.ndarray


_WORKER: _DriveScene | None = None


def _drive_scene(cfg: FarmConfig, d: int, orchards, frames) -> _DriveScene:
    pieces = drive_pieces(cfg, d, orchards, frames)
    t0_us = int(round((cfg.start_time_s + cfg.drives[d].start_offset_s) * 1e6)) + 20_000
    period = cfg.lidar.packet_period_us
    end_us = int(np.floor(pieces[-1].grid.time_s[-1] * 1e6))
    n = max(0, (end_us - t0_us) // period - 1)
    starts = np.array([p.grid.time_s[0] for p in pieces])
    first = np.ceil((starts * 1e6 - t0_us) / period).astype(np.int64)
    first[0] = 0
    return _DriveScene(cfg, d, pieces, t0_us, int(n), first)


def _chunk(ds: _DriveScene, c: int):
    cfg = ds.cfg
    k0 = c * cfg.chunk_packets
    k = np.arange(k0, min(k0 + cfg.chunk_packets, ds.n_packets))
    rng = np.random.default_rng([cfg.seed, 54, ds.d, c])
    which = np.searchsorted(ds.first_packet, k, side="right") - 1
    host, pay, lab = [], [], []
    for p in np.unique(which):
        piece = ds.pieces[p]
        b = simulate_packets(k[which == p], ds.t0_us, cfg.lidar, piece.orchard, piece.grid,
                             cfg.mount, rng)
        host.append(b.host_ns)
        pay.append(b.payload)
        lab.append(b.labels)
    return np.concatenate(host), np.concatenate(pay), np.concatenate(lab)


def _worker_chunk(c: int):
    assert _WORKER is not None
    return _chunk(_WORKER, c)


def _side_records(ds: _DriveScene):
    """NMEA and DIFOP datagrams of the whole drive (host ns, port, payload), in time order, and
    each piece's GNSS epochs."""
    cfg = ds.cfg
    recs = []
    epochs = []
    lat_all, lon_all, t_all = [], [], []
    for i, piece in enumerate(ds.pieces):
        f = piece.frame
        ep = _gnss.make_epochs(piece.grid, f.row_angle_deg, cfg.gnss,
                               np.random.default_rng([cfg.seed, 52, ds.d, i]),
                               cfg.vehicle.heading_offset_deg)
        origin = (f.lat_deg, f.lon_deg, f.h_m)
        recs += [(t, NMEA_PORT, s) for t, s in _gnss.nmea_records(
            ep, origin, cfg.gnss, np.random.default_rng([cfg.seed, 53, ds.d, i]))]
        lat, lon, _ = enu2geodetic(ep.enu_true[:, 0], ep.enu_true[:, 1], ep.enu_true[:, 2],
                                   *origin)
        lat_all.append(lat)
        lon_all.append(lon)
        t_all.append(ep.time_s)
        epochs.append(ep)
    lat, lon, te = np.concatenate(lat_all), np.concatenate(lon_all), np.concatenate(t_all)
    lp = cfg.lidar
    t_first = ds.t0_us * 1e-6
    t_last = t_first + ds.n_packets * lp.packet_period_us * 1e-6
    vert = lp.difop_vertical_deg()
    for t in np.arange(t_first + 0.37, t_last, lp.difop_period_s):
        i = max(0, int(np.searchsorted(te, np.floor(t), side="right")) - 1)
        gprmc = _gnss.gprmc_for_difop(float(np.floor(t)), float(lat[i]), float(lon[i]))
        pkt = rs16.encode_difop(time_s=float(t), rpm=lp.rpm, return_mode=lp.return_mode,
                                vertical_deg=vert, distance_resolution_m=lp.distance_resolution_m,
                                gprmc=gprmc, serial=b"\x00\x16\x20\x19\x00\x42")
        recs.append((int(round((t + 0.0002) * 1e9)), DIFOP_PORT, pkt))
    recs.sort(key=lambda r: r[0])
    return recs, epochs


def _write_drive(out: Path, ds: _DriveScene, workers: int, progress) -> dict:
    """One drive's scan.pcap and labels.npy; returns counts."""
    global _WORKER
    cfg = ds.cfg
    out.mkdir(parents=True, exist_ok=True)
    side, epochs = _side_records(ds)
    n = ds.n_packets
    n_chunks = -(-n // cfg.chunk_packets)
    labels = np.lib.format.open_memmap(out / "labels.npy", mode="w+", dtype=np.uint8,
                                       shape=(n, 384))
    pool = None
    if workers > 1 and n_chunks > 1:
        compiled.warm_up()
        _WORKER = ds
        pool = multiprocessing.get_context("fork").Pool(workers)
        results = pool.imap(_worker_chunk, range(n_chunks))
    else:
        results = (_chunk(ds, c) for c in range(n_chunks))
    state = {"last": 0, "id": 0, "si": 0}

    def write_side(w, rec):
        ts, port, data = rec
        ts = max(ts, state["last"] + 1)
        if port == NMEA_PORT:
            w.write_nmea(ts, data)
        else:
            state["id"] = (state["id"] + 1) & 0xFFFF
            w.write_frame(ts, udp_frame(data, src_ip=LIDAR_IP, dst_ip=HOST_IP, src_port=port,
                                        dst_port=port, ip_id=state["id"]))
        state["last"] = ts

    try:
        with PcapWriter(out / "scan.pcap") as w:
            for c, (host_ns, payload, lab) in enumerate(results):
                k0 = c * cfg.chunk_packets
                labels[k0:k0 + lab.shape[0]] = lab
                frames = lidar_frames(payload, np.zeros(payload.shape[0], np.int64))
                for i in range(payload.shape[0]):  # one pcap record per packet
                    t = max(int(host_ns[i]), state["last"] + 1)
                    while state["si"] < len(side) and side[state["si"]][0] <= t:
                        write_side(w, side[state["si"]])
                        state["si"] += 1
                    t = max(t, state["last"] + 1)
                    state["id"] = (state["id"] + 1) & 0xFFFF
                    w.write_frame(t, _with_ip_id(frames[i], state["id"]))
                    state["last"] = t
                if progress is not None:
                    progress(payload.shape[0])
            for rec in side[state["si"]:]:
                write_side(w, rec)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
            _WORKER = None
    labels.flush()
    del labels
    return {"msop_packets": n, "nmea_sentences": sum(1 for r in side if r[1] == NMEA_PORT),
            "epochs": epochs}


def _tree_rows(frame: SimConfig, orchard: Orchard) -> dict[str, np.ndarray]:
    o = orchard
    e, n, u = row2enu(o.base_x, o.base_y, o.base_z, frame.row_angle_deg)
    lat, lon, h = enu2geodetic(e, n, u, frame.lat_deg, frame.lon_deg, frame.h_m)
    return {"tree_id": np.arange(o.n_slots) + 1, "row": o.row + 1, "index": o.index + 1,
            "present": o.present, "x_row": o.base_x, "y_row": o.base_y, "e": e, "n": n, "u": u,
            "lat": lat, "lon": lon, "h": h, "height_m": o.height_m}


def block_outline(frame: SimConfig, orchard: Orchard, margin_m: float | None = None):
    """The block's outline as (lat, lon) corners (5, 2), closed: the outer rows ± half a row
    spacing and the row ends ± half a plant spacing (``margin_m`` replaces both margins)."""
    p = orchard.params
    mx = p.row_spacing_m / 2 if margin_m is None else margin_m
    my = p.plant_spacing_m / 2 if margin_m is None else margin_m
    x0, x1 = -mx, (p.rows - 1) * p.row_spacing_m + mx
    y0, y1 = -my, orchard.row_length_m + my
    xs = np.array([x0, x1, x1, x0, x0])
    ys = np.array([y0, y0, y1, y1, y0])
    lat, lon, _ = _geo_of(frame, xs, ys, np.zeros(5))
    return np.column_stack([lat, lon])


def _write_block_truth(folder: Path, frame: SimConfig, orchard: Orchard,
                       tt: dict[str, np.ndarray]) -> None:
    """A block's truth.json (the single-drive layout's orchard part) and its field sheet."""
    folder.mkdir(parents=True, exist_ok=True)
    o = orchard
    trees = tree_records(tt, o)
    truth = {"format": "orchardmap-simulate", "version": 1, "preset": frame.preset,
             "seed": frame.seed, "row_angle_deg": frame.row_angle_deg,
             "origin": {"lat": frame.lat_deg, "lon": frame.lon_deg, "h": frame.h_m},
             "orchard": frame.orchard.to_dict(), "ground": o.ground.to_dict(), "trees": trees,
             "config": frame.to_dict()}
    (folder / "truth.json").write_text(json.dumps(truth, indent=1, default=json_plain) + "\n")
    write_field_sheet(folder / "trees.csv", tt, frame)


def _date(t: float) -> str:
    return _dt.datetime.fromtimestamp(t, _dt.UTC).date().isoformat()


def simulate_farm(outdir: str | os.PathLike, cfg: FarmConfig, *, workers: int | None = None,
                  progress: Callable[[int, int], None] | None = None) -> dict:
    """Simulate every drive of the farm ``cfg`` into ``outdir`` (see the module docstring).

    Returns the contents of ``farm.json``. ``progress(done, total)`` is called with packets
    done over all drives.
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    if workers is None:
        workers = default_workers()
    if not cfg.blocks or not cfg.drives:
        raise ConfigError("a farm needs at least one block and one drive")
    frames = [block_config(cfg, b) for b in range(len(cfg.blocks))]
    orchards = [make_orchard(f.orchard, np.random.default_rng([f.seed, 0])) for f in frames]
    scenes = [_drive_scene(cfg, d, orchards, frames) for d in range(len(cfg.drives))]
    total = sum(s.n_packets for s in scenes)
    done = [0]

    def step(n):
        done[0] += n
        if progress is not None:
            progress(done[0], total)

    all_trees = []
    blocks = []
    for blk, f, o in zip(cfg.blocks, frames, orchards, strict=True):
        tt = _tree_rows(f, o)
        _write_block_truth(out / "blocks" / blk.name, f, o, tt)
        for s in range(o.n_slots):
            all_trees.append({"block": blk.name, "tree_id": int(tt["tree_id"][s]),
                              "row": int(tt["row"][s]), "present": bool(tt["present"][s]),
                              "lat": float(tt["lat"][s]), "lon": float(tt["lon"][s]),
                              "h": float(tt["h"][s]), "height_m": float(o.height_m[s])
                              if o.present[s] else None})
        blocks.append({"name": blk.name, "crown": blk.crown, "row_angle_deg": blk.row_angle_deg,
                       "origin": {"lat": f.lat_deg, "lon": f.lon_deg, "h": f.h_m},
                       "rows": blk.rows, "trees_per_row": blk.trees_per_row,
                       "row_spacing_m": o.params.row_spacing_m,
                       "plant_spacing_m": o.params.plant_spacing_m,
                       "trees": int(o.present.sum()),
                       "outline_latlon": block_outline(f, o).round(9).tolist(),
                       "truth": f"blocks/{blk.name}"})
    drives = []
    for d, ds in enumerate(scenes):
        drv = cfg.drives[d]
        info = _write_drive(out / drv.name, ds, workers, step)
        pieces = []
        for p in ds.pieces:
            pieces.append({"kind": p.kind, "block": cfg.blocks[p.block].name,
                           "t0_s": float(p.grid.time_s[0]), "t1_s": float(p.grid.time_s[-1])})
        t_start = float(ds.pieces[0].grid.time_s[0])
        drive_truth = {
            "format": "orchardmap-farm-drive", "version": FARM_FORMAT_VERSION,
            "preset": cfg.preset, "seed": cfg.seed, "drive": drv.name, "date": _date(t_start),
            "origin": {"lat": cfg.lat_deg, "lon": cfg.lon_deg, "h": cfg.h_m},
            "pieces": pieces, "trees": all_trees,
            "labels": {"file": "labels.npy", "shape": [info["msop_packets"], 384]},
            "lidar": {"first_packet_time_s": ds.t0_us * 1e-6,
                      "packet_period_us": cfg.lidar.packet_period_us,
                      "n_msop_packets": info["msop_packets"]},
            "mount": {"roll_deg": cfg.mount.roll_deg, "pitch_deg": cfg.mount.pitch_deg,
                      "yaw_deg": cfg.mount.yaw_deg, "lever_arm_m": list(cfg.mount.lever_arm_m),
                      "heading_offset_deg": cfg.vehicle.heading_offset_deg},
        }
        (out / drv.name / "truth.json").write_text(
            json.dumps(drive_truth, indent=1, default=json_plain) + "\n")
        drives.append({"name": drv.name, "date": _date(t_start), "start_s": t_start,
                       "end_s": float(ds.pieces[-1].grid.time_s[-1]),
                       "msop_packets": info["msop_packets"],
                       "nmea_sentences": info["nmea_sentences"],
                       "visits": [{"block": cfg.blocks[v.block].name, "alleys": list(v.alleys)}
                                  for v in drv.visits],
                       "pieces": pieces})
    farm = {"format": "orchardmap-farm", "version": FARM_FORMAT_VERSION, "preset": cfg.preset,
            "seed": cfg.seed, "origin": {"lat": cfg.lat_deg, "lon": cfg.lon_deg, "h": cfg.h_m},
            "blocks": blocks, "drives": drives, "config": cfg.to_dict()}
    (out / "farm.json").write_text(json.dumps(farm, indent=1, default=json_plain) + "\n")
    return farm


__all__ = ["FARM_PRESETS", "FarmBlock", "FarmConfig", "FarmDrive", "FarmVisit", "Piece",
           "block_config", "block_outline", "drive_pieces", "farm_preset", "simulate_farm"]
