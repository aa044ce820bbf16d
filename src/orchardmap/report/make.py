"""From an evaluation to the figures and the HTML report, in one call.

:class:`FigureSampler` rides along the evaluation's single pass over the point cloud (its
``on_chunk``) and keeps, with bounded memory, what the figures need: a random sample of one
row's canopy points with their pass, and each pass's time span. :func:`make_report` draws
Figs. 8–11 and 13 and writes ``report.html``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["FigureSampler", "pass_paths_x", "pass_directions", "make_report", "map_figures",
           "draw_map_figures", "evaluate_and_report", "point_feed"]

log = logging.getLogger(__name__)

#: Fig. 13 per-pass panel: (tree, pass) pairs with fewer crown-core points are left out.
MIN_PASS_CORE_POINTS = 50


class FigureSampler:
    """Collect, while the cloud streams, a bounded sample of one row and per-pass time spans.

    Parameters
    ----------
    row_x_m : float
        Row centre line (row-frame x, m) whose points Fig. 9 shows.
    half_width_m : float
        Points within this distance across the row are kept.
    max_points : int
        Reservoir size (random sample, deterministic for a seed).
    max_passes : int
        Pass ids at or above this are ignored.
    """

    def __init__(self, row_x_m: float, half_width_m: float = 1.5, max_points: int = 150_000,
                 max_passes: int = 256, seed: int = 0):
        self.row_x_m = float(row_x_m)
        self.half_width_m = half_width_m
        self.max_points = max_points
        self.max_passes = max_passes
        self._rng = np.random.default_rng(seed)
        self._key = np.zeros(0)
        self._pts = np.zeros((0, 4))
        self.t_min = np.full(max_passes, np.inf)
        self.t_max = np.full(max_passes, -np.inf)
        self.count = np.zeros(max_passes, np.int64)

    def __call__(self, chunk) -> None:
        pid = chunk.pass_id
        if pid is None:
            pid = np.zeros(chunk.x_m.size, np.int64)
        pid = np.asarray(pid, np.int64)
        ok = pid < self.max_passes
        np.minimum.at(self.t_min, pid[ok], chunk.gps_time[ok])
        np.maximum.at(self.t_max, pid[ok], chunk.gps_time[ok])
        m = ok & ~chunk.ground & (np.abs(chunk.x_m - self.row_x_m) <= self.half_width_m)
        self.count += np.bincount(pid[m], minlength=self.max_passes)
        if not m.any():
            return
        key = self._rng.random(m.sum())
        pts = np.column_stack([chunk.x_m[m], chunk.y_m[m], chunk.z_m[m], pid[m]])
        self._key = np.concatenate([self._key, key])
        self._pts = np.concatenate([self._pts, pts])
        if self._key.size > self.max_points:
            keep = np.argpartition(self._key, self.max_points)[: self.max_points]
            self._key, self._pts = self._key[keep], self._pts[keep]

    @property
    def points(self) -> np.ndarray:
        """Sampled canopy points of the row: columns x, y, z (row frame, m), pass id."""
        return self._pts

    def pass_times_utc(self) -> tuple[np.ndarray, np.ndarray]:
        """Each pass's (start, end) in UTC seconds (NaN for passes not seen)."""
        from orchardmap.io.pointfile import utc2gps_adjusted

        seen = np.isfinite(self.t_min)
        t0 = np.where(seen, self.t_min, np.nan)
        t1 = np.where(seen, self.t_max, np.nan)
        if not seen.any():
            return t0, t1
        # gps_time is adjusted standard GPS time; take the GPS−UTC offset at the data's epoch
        guess = float(np.nanmin(t0)) + 1e9 + 315964800.0 - 18.0
        offset = float(utc2gps_adjusted(np.array([guess]))[0]) - guess
        return t0 - offset, t1 - offset


def _track_row_frame(track, geo) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A GNSS track's times (UTC s) and antenna positions ``x, y`` in the map's row frame (m);
    ``None`` without a track."""
    from orchardmap.geo.frames import geodetic2row

    if track is None or len(track) == 0:
        return None
    x, y, _ = geodetic2row(track.lat_deg, track.lon_deg, track.height_m, geo.lat0_deg,
                           geo.lon0_deg, geo.h0_m, geo.row_angle_deg)
    return np.asarray(track.time_s, np.float64), x, y


def pass_paths_x(track, geo, t0_utc: np.ndarray, t1_utc: np.ndarray) -> np.ndarray:
    """Row-frame x (m) of the antenna's path during each pass (median over the pass's span)."""
    out = np.full(t0_utc.shape, np.nan)
    row = _track_row_frame(track, geo)
    if row is None:
        return out
    t, x, _ = row
    for p in np.flatnonzero(np.isfinite(t0_utc)):  # one slice per pass
        m = (t >= t0_utc[p]) & (t <= t1_utc[p]) & np.isfinite(x)
        if m.any():
            out[p] = float(np.median(x[m]))
    return out


def _headings(track) -> np.ndarray:
    """Headings of moving, RTK-fixed epochs (the samples a row angle is taken from)."""
    if track is None or len(track) == 0:
        return np.zeros(0)
    h = np.asarray(track.heading_deg, np.float64)
    ok = np.isfinite(h)
    q = np.asarray(track.fix_quality)
    if np.any(q == 4):
        ok &= q == 4
    v = np.asarray(track.speed_m_s, np.float64)
    if np.isfinite(v).any():
        ok &= np.nan_to_num(v, nan=1.0) > 0.3
    return h[ok]


def pass_directions(track, geo, t0_utc: np.ndarray, t1_utc: np.ndarray) -> np.ndarray:
    """+1 where a pass drove along +y of the row frame, −1 against it, 0 unknown."""
    out = np.zeros(t0_utc.shape, np.int64)
    row = _track_row_frame(track, geo)
    if row is None:
        return out
    t, _, y = row
    ok = np.isfinite(y) & np.isfinite(t)
    t, y = t[ok], y[ok]
    if t.size < 2:
        return out
    seen = np.isfinite(t0_utc)
    y0 = np.interp(np.where(seen, t0_utc, t[0]), t, y)
    y1 = np.interp(np.where(seen, t1_utc, t[0]), t, y)
    return np.where(seen, np.sign(y1 - y0), 0).astype(np.int64)


def _opposite_pair(counts: np.ndarray, direction: np.ndarray) -> tuple[int, int] | None:
    """The pass with the most points in the row for each driving direction (or the top two)."""
    counts = np.asarray(counts)
    fwd = np.flatnonzero((direction > 0) & (counts > 0))
    back = np.flatnonzero((direction < 0) & (counts > 0))
    if fwd.size and back.size:
        return int(fwd[np.argmax(counts[fwd])]), int(back[np.argmax(counts[back])])
    order = np.argsort(-counts)
    if counts[order[1]] == 0:
        return None
    return int(order[0]), int(order[1])


def map_figures(figdir: str | Path, geo, trees, maps: list[dict] | None, *, track=None,
                gaps=None) -> dict:
    """The report's figures that need no evaluation: Fig. 8 (the track's headings), Fig. 10
    (the voxel maps of one row) and Fig. 10b (its ray density), drawn into ``figdir``. They
    read the maps, the field sheet and the drive only, so they can be drawn while the
    evaluation runs (the demo draws them in a second process).

    Parameters
    ----------
    geo : MapGeo
        The evaluated map's frame (:func:`orchardmap.evaluate.map_geo`).
    trees : FieldSheet
        The field sheet in that frame (:func:`orchardmap.evaluate.read_trees`).
    maps : list of dict
        ``{"path"}`` per voxel size.
    track : GnssTrack, optional
    gaps : optional
        The true gaps (:func:`orchardmap.voxel_study.gaps_from_truth`): Fig. 10 shows the row
        of a missing tree.

    Returns
    -------
    dict
        ``before`` and ``after`` (Fig. 9's place in the report): each ``(figures, notes)``,
        caption → PNG path and the notes on figures left out.
    """
    from orchardmap.evaluate import read_map_meta, read_map_voxels
    from orchardmap.report import figures as F

    figdir = Path(figdir)
    figdir.mkdir(parents=True, exist_ok=True)
    figs: dict[str, Path] = {}
    notes: list[str] = []
    heads = _headings(track)
    if heads.size:
        figs["Fig. 8 — heading histogram of moving RTK-fixed epochs; red: the map's row angle"] = (
            F.heading_histogram(heads, geo.row_angle_deg, figdir / "fig08_heading_histogram.png"))
    else:
        notes.append("Fig. 8 left out: no GNSS track given (pass the drive to draw it).")
    before = (figs, notes)
    figs, notes = {}, []
    loaded = []
    for mp in maps:
        meta = read_map_meta(mp["path"])
        loaded.append((float(meta["voxel_m"]), read_map_voxels(mp["path"])))
    loaded.sort(key=lambda t: t[0])
    row_x = trees.row_centres_x()
    rows = list(row_x)
    mid_row = rows[len(rows) // 2]
    if gaps is not None and len(gaps) and (gaps.kind == "missing").any():
        # show the row of a missing tree, centred on it, as in the paper's Fig. 10e
        miss = gaps.kind == "missing"
        gx, gy = float(gaps.x_m[miss][0]), float(gaps.y_m[miss][0])
        mid_row = min(rows, key=lambda r: abs(row_x[r] - gx))
    else:
        gy = None
    rx = row_x[mid_row]
    ys = trees.y_m[trees.row == mid_row]
    y0 = float(ys.min()) - 1.0
    y_win = (y0, min(float(ys.max()) + 1.0, y0 + 16.0))
    if gy is not None and abs(row_x[mid_row] - gx) < 1.5:
        y_win = (max(gy - 8.0, y0), min(gy + 8.0, float(ys.max()) + 1.0))
    figs[f"Fig. 10 — voxel maps of row {mid_row} at {', '.join(f'{s:g}' for s, _ in loaded)} m, "
         "coloured by point count"] = F.voxel_views(
        loaded, figdir / "fig10_voxel_maps.png", y_range_m=y_win, x_range_m=(rx - 1.5, rx + 1.5))
    _density_figure(maps, figs, notes, figdir, y_win, rx, mid_row)
    return {"before": before, "after": (figs, notes)}


def _map_for_3d(maps: list[dict]) -> tuple[float, object]:
    """The report's 3D view: the 0.25 m map's voxels (else the middle size's)."""
    from orchardmap.evaluate import read_map_meta, read_map_voxels

    sizes = sorted((float(read_map_meta(m["path"])["voxel_m"]), m["path"]) for m in maps)
    s, path = next(((s, p) for s, p in sizes if math.isclose(s, 0.25)), sizes[len(sizes) // 2])
    return s, read_map_voxels(path)


def make_report(
    outdir: str | Path,
    evaluation,
    *,
    maps: list[dict] | None = None,
    sampler: FigureSampler | None = None,
    track=None,
    study: list[dict] | None = None,
    config: dict | None = None,
    info: dict | None = None,
    gaps=None,
    title: str = "orchardmap accuracy report",
    predrawn: dict | None = None,
) -> dict:
    """Draw the figures and write ``report.html`` into ``outdir``.

    Parameters
    ----------
    outdir : path
        Output folder (created).
    evaluation : orchardmap.evaluate.Evaluation
        Result of :func:`orchardmap.evaluate.evaluate`.
    maps : list of dict, optional
        ``{"path", "voxel_m"}`` per voxel size (Fig. 10, the 3D view); default the evaluated map.
    sampler : FigureSampler, optional
        Filled during the evaluation (Fig. 9, pass times for Fig. 13).
    track : GnssTrack, optional
        The drive's GNSS track (Fig. 8, the LiDAR path for Fig. 13).
    study : list of dict, optional
        :func:`orchardmap.voxel_study.voxel_study` rows.
    predrawn : dict, optional
        :func:`map_figures` drawn already into this ``outdir`` (drawn here when omitted).

    Returns
    -------
    dict
        ``report`` (path of the HTML) and ``figures`` (caption → PNG path).
    """
    from orchardmap.report import figures as F
    from orchardmap.report.html import write_report

    out = Path(outdir)
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    ev = evaluation
    geo = ev.geo
    trees = ev.trees
    pt = ev.per_tree
    summary = ev.summary()
    figs: dict[str, Path] = {}
    notes: list[str] = []

    maps = maps or [{"path": ev.inputs["map"], "voxel_m": geo.voxel_m}]
    if predrawn is None:
        predrawn = map_figures(figdir, geo, trees, maps, track=track, gaps=gaps)
    figs.update(predrawn["before"][0])
    notes.extend(predrawn["before"][1])

    pair = None
    if sampler is not None:
        t0, t1 = sampler.pass_times_utc()
        if sampler.points.size:
            pair = _opposite_pair(sampler.count, pass_directions(track, geo, t0, t1))
    if pair is not None:
        pts = sampler.points
        m = np.isin(pts[:, 3].astype(np.int64), pair)
        # a 12 m stretch of the row, as in the paper's figure (a whole row is a thin strip)
        if m.any():
            yc = float(np.median(pts[m, 1]))
            m &= np.abs(pts[:, 1] - yc) <= 6.0
        figs[f"Fig. 9 — row at x = {sampler.row_x_m:.1f} m from passes {pair[0]} (red) and "
             f"{pair[1]} (blue), driven in opposite directions"] = F.opposite_passes(
            pts[m, 0], pts[m, 1], pts[m, 2], pts[m, 3].astype(np.int64) == pair[0],
            figdir / "fig09_opposite_passes.png", row_x_m=sampler.row_x_m,
            labels=(f"pass {pair[0]}", f"pass {pair[1]}"))
    else:
        notes.append("Fig. 9 left out: no point cloud with two passes over one row.")

    figs.update(predrawn["after"][0])
    notes.extend(predrawn["after"][1])

    figs["Fig. 11 — measured vs estimated tree height, both methods, 1:1 line"] = (
        F.height_scatter(trees.height_m, pt["paper_m"], pt["improved_m"],
                         figdir / "fig11_height_scatter.png", summary))

    pass_d = pass_e = None
    if "pass_height_m" in pt and sampler is not None and track is not None:
        px = pass_paths_x(track, geo, t0, t1)[: pt["pass_height_m"].shape[1]]
        d = np.abs(trees.x_m[:, None] - px[None, :])
        e = pt["pass_height_m"][:, : px.size] - trees.height_m[:, None]
        # a pass that saw only a few points of the crown core (far rows, occluded) says
        # nothing about its top
        seen = pt["pass_core_points"][:, : px.size] >= MIN_PASS_CORE_POINTS
        ok = np.isfinite(d) & np.isfinite(e) & seen
        pass_d, pass_e = d[ok], e[ok]
    figs["Fig. 13 — tree-height error vs distance from the LiDAR's path"] = F.error_vs_distance(
        pt["path_distance_m"], pt["paper_m"] - trees.height_m, pt["improved_m"] - trees.height_m,
        figdir / "fig13_error_vs_distance.png", pass_distance_m=pass_d, pass_err_m=pass_e)

    if getattr(ev, "inventory", None) is not None:
        from orchardmap.geo.frames import enu2row

        inv = ev.inventory
        rows_xy = []
        for r in inv.rows:
            rx_, ry_, _ = enu2row(np.array(r["end_e"]), np.array(r["end_n"]), np.zeros(2),
                                  geo.row_angle_deg)
            rows_xy.append({"end_x": rx_, "end_y": ry_})
        det = summary.get("detection") or {}
        figs[f"Inventory — {inv.n_trees} trees found in the map, "
             f"{int(inv.trees['missing'].sum())} missing, {int(inv.trees['small'].sum())} small; "
             f"precision {_f3(det.get('precision'))}, recall {_f3(det.get('recall'))} "
             "against the field sheet"] = F.inventory_map(
            inv.trees, rows_xy, figdir / "fig_inventory.png", measured_x=trees.x_m,
            measured_y=trees.y_m, title="Inventory from the map")

    s3d, v3d = _map_for_3d(maps)
    path = write_report(out / "report.html", summary=summary,
                        per_tree={"tree_id": trees.tree_id, "row": trees.row, **{
                            k: v for k, v in pt.items() if np.ndim(v) == 1}},
                        figures=figs, voxel_study=study, config=config, info=info,
                        voxels_3d=(s3d, v3d), title=title, notes=notes)
    return {"report": path, "figures": figs}


def _f3(v) -> str:
    return "–" if v is None or not math.isfinite(float(v)) else f"{float(v):.3f}"


def _against_true_heights(truth: dict, res) -> dict | None:
    """Both methods against the simulator's true heights (the field sheet adds ruler noise)."""
    from orchardmap.evaluate import height_metrics

    true = {str(t.get("tree_id")): t.get("height_m") for t in truth.get("trees", [])}
    h = np.array([np.nan if true.get(str(i)) is None else float(true[str(i)])
                  for i in res.trees.tree_id])
    if not np.isfinite(h).any():
        return None
    return {m: height_metrics(h, res.per_tree[f"{m}_m"]) for m in ("paper", "improved")}


def _density_figure(maps, figs, notes, figdir, y_win, rx, mid_row) -> None:
    """Fig. 10b (density beside counts) from the map nearest 0.25 m that has ray sums."""
    from orchardmap.errors import InputError
    from orchardmap.report import figures as F
    from orchardmap.voxels import VoxelMap

    best = None
    for mp in sorted(maps, key=lambda m: abs(float(m.get("voxel_m") or 0.25) - 0.25)):
        try:
            vm = VoxelMap.load(mp["path"])
        except InputError:
            continue
        if vm.has_rays:
            best = vm
            break
    if best is None:
        notes.append("Fig. 10b left out: the map has no ray sums (built before rays or with "
                     "voxels.rays off).")
        return
    figs[f"Fig. 10b — plant area density of row {mid_row} from rays beside the point counts, "
         f"{best.voxel_m:g} m voxels; unobserved voxels apart (grey)"] = F.density_views(
        best.ray_voxels(), best.voxel_m, figdir / "fig10b_density.png", y_range_m=y_win,
        x_range_m=(rx - 1.5, rx + 1.5))


#: Passes whose per-pass heights the report's Fig. 13 panel reads (ids at or above: ignored).
REPORT_PASSES = 128


def _sampler_for(trees) -> FigureSampler:
    """Fig. 9's sample: the middle row's points."""
    row_x = list(trees.row_centres_x().values())
    return FigureSampler(row_x[len(row_x) // 2])


def point_feed(trees_path: str | Path, params=None, progress=None):
    """A :class:`~orchardmap.evaluate.PointFeed` for :func:`evaluate_and_report` (``feed``):
    the build's points scored and sampled for the figures while the build runs
    (``run_build(point_sink=...)``), with no points file in between."""
    from orchardmap.evaluate import PointFeed

    return PointFeed(trees_path, params, n_passes=REPORT_PASSES, on_trees=_sampler_for,
                     progress=progress)


def evaluate_and_report(
    map_path: str | Path,
    trees_path: str | Path,
    *,
    points_path: str | Path | None = None,
    scan_path: str | Path | None = None,
    truth_dir: str | Path | None = None,
    maps: list[dict] | None = None,
    outdir: str | Path | None = None,
    params=None,
    progress=None,
    predrawn: Callable[[], dict] | None = None,
    feed=None,
) -> dict:
    """Evaluate a map, run the voxel-size study, and (with ``outdir``) draw the report.

    Parameters
    ----------
    map_path : path
        The map to score (its origin and row angle define the frame).
    trees_path : path
        Field sheet.
    points_path : path, optional
        The build's LAZ (ground and canopy classified).
    scan_path : path, optional
        The drive itself, for its GNSS track (Fig. 8; the LiDAR's path for Fig. 13).
    truth_dir : path, optional
        A simulated drive's folder: its ``truth.json`` gives the true gaps for the study.
    maps : list of dict, optional
        ``{"path", "build_s"}`` per voxel size for the study and Fig. 10 (default: ``map_path``).
    outdir : path, optional
        Where ``report.html`` and ``figures/`` go; no report without it.
    predrawn : callable, optional
        Returns :func:`draw_map_figures` of the same inputs and ``outdir``, drawn elsewhere
        while this evaluates (called once the evaluation is done).
    feed : PointFeed, optional
        The build's points, accumulated while it ran (:func:`point_feed`), instead of
        ``points_path``.

    Returns
    -------
    dict
        ``evaluation`` (:class:`~orchardmap.evaluate.Evaluation`), ``summary`` (JSON-able,
        with ``voxel_study``), and with ``outdir`` also ``report`` and ``figures``.
    """
    from orchardmap.errors import InputError
    from orchardmap.evaluate import HeightParams, evaluate, map_geo, read_map_meta, read_trees
    from orchardmap.voxel_study import voxel_study

    params = params or HeightParams()
    geo = map_geo(read_map_meta(map_path))
    track = None
    scan = None
    if scan_path is not None:
        from orchardmap.io.scan import open_scan

        scan = open_scan(scan_path)
        track = scan.read_track()
    path_xy = None
    track_row = _track_row_frame(track, geo)
    if track_row is not None:
        _, x, y = track_row
        ok = np.isfinite(x) & np.isfinite(y)
        path_xy = (x[ok], y[ok])
    if feed is not None:
        trees, sampler = feed.trees, feed.chunk_callback
    else:
        trees = read_trees(trees_path, geo)
        sampler = _sampler_for(trees)
    # the trees are found in the finest map at hand (trunks show best at 0.1 m)
    finest = min(maps or [{"path": map_path}],
                 key=lambda m: float(read_map_meta(m["path"]).get("voxel_m") or 1e9))["path"]
    res = evaluate(map_path, trees_path, points_path, trees=trees, params=params,
                   detect_map_path=finest,
                   path_xy_m=path_xy,
                   n_passes=REPORT_PASSES if points_path is not None else 0,
                   on_chunk=sampler if points_path is not None else None, progress=progress,
                   feed=feed)
    truth, gaps = _truth_gaps(truth_dir, geo)
    vs_truth = None
    if truth is not None:
        try:
            vs_truth = _against_true_heights(truth, res)
        except (ValueError, KeyError, TypeError, InputError) as exc:
            log.warning("%s: no true heights read (%s)", truth_dir, exc)
    maps = maps or [{"path": map_path}]
    ground = res.per_tree.get("ground_z_m")
    study = voxel_study(maps, res.trees, ground if ground is not None else
                        np.full(len(res.trees), np.nan), gaps)
    summary = res.summary()
    summary["voxel_study"] = study
    if vs_truth is not None:
        summary["vs_true_heights"] = vs_truth
    out = {"evaluation": res, "summary": summary}
    if outdir is not None:
        drawn = predrawn() if predrawn is not None else None
        info = drawn["info"] if drawn is not None else _inputs_info(map_path, scan)
        with_points = points_path is not None or feed is not None
        rep = make_report(outdir, res, maps=maps, sampler=sampler if with_points else None,
                          track=track, study=study, config=res.meta.get("config"), info=info,
                          gaps=gaps, predrawn=drawn)
        out.update(rep)
        summary["report"] = str(rep["report"])
    return out


def _truth_gaps(truth_dir, geo) -> tuple[dict | None, object]:
    """A simulated drive's ``truth.json`` and its true gaps in the map's frame (``None``s
    without one)."""
    import json

    from orchardmap.errors import InputError
    from orchardmap.voxel_study import gaps_from_truth

    if truth_dir is None:
        return None, None
    tj = Path(truth_dir) / "truth.json"
    if not tj.is_file():
        return None, None
    try:
        truth = json.loads(tj.read_text())
        return truth, gaps_from_truth(truth, geo)
    except (ValueError, KeyError, TypeError, InputError) as exc:
        log.warning("%s: no gaps read (%s)", tj, exc)
        return None, None


def _inputs_info(map_path, scan) -> dict:
    """The report's inputs: the map's info and the recording's (headers only)."""
    from orchardmap.voxels import map_info

    try:
        info = {"map": map_info(map_path)}
    except Exception as exc:  # info is decoration; never fail the report for it
        info = {"map": {"error": str(exc)}}
    if scan is not None:
        # what `orchardmap info --quick` shows of the drive: headers only, no LiDAR decode
        try:
            info["recording"] = scan.summary(decode=False)
        except Exception as exc:  # decoration, as above
            info["recording"] = {"error": str(exc)}
    return info


def draw_map_figures(outdir: str | Path, map_path: str | Path, trees_path: str | Path, *,
                     maps: list[dict] | None = None, scan_path: str | Path | None = None,
                     truth_dir: str | Path | None = None) -> dict:
    """:func:`map_figures` and the inputs' info from the files :func:`evaluate_and_report`
    reads (same parameters), without the evaluation: what a second process draws while the
    evaluation runs. Returns :func:`map_figures`' dict plus ``info``."""
    from orchardmap.evaluate import map_geo, read_map_meta, read_trees

    geo = map_geo(read_map_meta(map_path))
    scan = track = None
    if scan_path is not None:
        from orchardmap.io.scan import open_scan

        scan = open_scan(scan_path)
        track = scan.read_track()
    _, gaps = _truth_gaps(truth_dir, geo)
    out = map_figures(Path(outdir) / "figures", geo, read_trees(trees_path, geo),
                      maps or [{"path": map_path}], track=track, gaps=gaps)
    out["info"] = _inputs_info(map_path, scan)
    return out
