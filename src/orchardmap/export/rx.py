"""Prescription outputs: plan.parquet/.csv, ISOXML TaskData grid, shapefile, GeoPackage, summary.

``write_prescription(plan, vmap, outdir)`` writes into ``outdir``:

- ``plan.parquet`` + ``plan.csv``: one row per (alley, direction, station, section): ``alley,
  direction, station_m, lat, lon, heading_deg, side, nozzle, band_low_m, band_high_m,
  rate_l_min, on`` plus ``window``, ``section``, ``duty_pct``, ``depth_m``. ``lat``/``lon``: the
  main antenna's position at which to issue the command (lever arm and lead applied);
  ``station_m``: where the nozzle plane meets the canopy window, from the alley's start in the
  driving direction. The parquet's schema metadata ``orchardmap_rx`` holds what
  :meth:`orchardmap.prescription.Prescription.load` needs.
- ``TASKDATA/TASKDATA.XML`` + ``GRD00001.BIN`` (ISOXML v4.3, or v3.3) and ``isoxml.zip``:
  customer, farm, partfield with the block boundary, a device with one section per nozzle
  (offsets DDI 134–136, working width = band height), a type-2 grid with one DDI-1 layer per
  section, zones 0 (outside the field: off), 1 (the grid) and 2 (position lost: full rate).
- ``shapefile.zip`` (``Rx/`` with .shp .shx .dbf .prj, WGS-84) and ``prescription.gpkg``: one
  polygon per plan cell (alley half × canopy window), ``RATE`` and one column per section.
- ``summary.json``.

Rates per area (ISOXML DDI 1, shapefile columns) are litres per hectare of *leaf wall* of the
section's band: ``L/ha = q / (60 · v · h_band) · 10 000``. A task controller that multiplies
the rate by speed and section width (the band height, DDI 67) gives back the flow ``q``.

The grid and shapefile hold rates by position, whatever the direction: a cell in the half of
an alley at lower x carries the flows for the row at lower x (the side whose nozzles pass
there), in the sections' layers of the same nozzle height.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import numpy as np

from orchardmap import __version__
from orchardmap.errors import InputError
from orchardmap.export import isoxml as ix

__all__ = ["plan_table", "summary", "write_prescription"]


def _lha(plan, rate_l_min):
    """Leaf-wall L/ha of flows (..., N) for the sprayer's nozzle bands."""
    sp = plan.sprayer
    h = sp.column("band_high_m") - sp.column("band_low_m")
    return rate_l_min / (60.0 * sp.planned_speed_m_s * h) * 1e4


def _row2geo(vmap, x, y):
    from orchardmap.geo.frames import row2geodetic

    o = vmap.origin
    z = np.zeros(np.shape(x))
    lat, lon, _ = row2geodetic(x, y, z, o["lat"], o["lon"], o["h"], vmap.row_angle_deg)
    return np.asarray(lat, np.float64), np.asarray(lon, np.float64)


def plan_table(plan, vmap):
    """The plan as a pandas DataFrame (columns in the module notes)."""
    import pandas as pd

    sp = plan.sprayer
    n_a, n_d, n_s, n_sec = plan.rate_l_min.shape
    a, d, s, sec = (g.ravel() for g in np.meshgrid(np.arange(n_a), np.arange(n_d),
                                                   np.arange(n_s), np.arange(n_sec),
                                                   indexing="ij"))
    dirs = np.asarray(plan.directions)[d]
    w = np.where(dirs > 0, s, n_s - 1 - s)
    step = plan.cells.step_m
    y0 = plan.cells.y0_m
    y_start = np.where(dirs > 0, y0 + w * step, y0 + (w + 1) * step)
    lead = sp.lever_arm_m[1] + sp.planned_speed_m_s * sp.latency_s
    y_issue = y_start - dirs * lead
    x = plan.block.alleys_x_m[a]
    lat, lon = _row2geo(vmap, x, y_issue)
    heading = np.where(dirs > 0, vmap.row_angle_deg, vmap.row_angle_deg + 180.0) % 360.0
    nz = sec % sp.n_nozzles
    side = np.asarray(sp.sides)[sec // sp.n_nozzles]
    rate = plan.rate_l_min[a, d, s, sec]
    vmax = sp.column("flow_max_l_min")[nz]
    halves = np.stack([plan.section_half(i) for i in range(n_d)])[d, sec]
    depth = plan.cells.depth_m[a, halves, w, nz]
    return pd.DataFrame({
        "alley": a.astype(np.int32), "direction": dirs.astype(np.int8),
        "station_m": (s * step).astype(np.float64), "lat": lat, "lon": lon,
        "heading_deg": heading, "side": side, "nozzle": (nz + 1).astype(np.int16),
        "band_low_m": sp.column("band_low_m")[nz], "band_high_m": sp.column("band_high_m")[nz],
        "rate_l_min": rate.astype(np.float64), "on": plan.on[a, d, s, sec],
        "window": w.astype(np.int32), "section": sec.astype(np.int16),
        "duty_pct": sp.valve.duty_for(rate / vmax), "depth_m": depth,
    })


def summary(plan, vmap) -> dict:
    """Volumes, saving and canopy figures of a plan (the ``summary.json`` document).

    ``volume_l`` / ``uniform_volume_l``: one pass through every alley (the mean over the
    planned directions); uniform = every nozzle at full flow at every station of the block.
    ``canopy_covered_pct``: the map's canopy volume in the nozzle bands under an ``on``
    command; ``volume_into_empty_pct``: the share of the volume sprayed into cells whose band
    holds no canopy in the map.
    """
    sp = plan.sprayer
    per_cell = plan.cell_volume_l()  # (A, D, S, sec)
    uni_cell = plan.uniform_l_min / 60.0 * plan.cells.step_m / sp.planned_speed_m_s
    n_a, n_d, n_s, _ = per_cell.shape
    uni_pass = float(uni_cell.sum() * n_s)
    per_alley = []
    for a in range(n_a):
        for d in range(n_d):
            v = float(per_cell[a, d].sum())
            per_alley.append({"alley": a, "direction": plan.directions[d],
                              "volume_l": round(v, 3), "uniform_volume_l": round(uni_pass, 3),
                              "saving_pct": round(100 * (1 - v / uni_pass), 2)})
    vol = float(per_cell.sum() / n_d)
    uni = uni_pass * n_a
    canopy = plan.cells.volume_m3
    covered = float((canopy * plan.half_on).sum())
    total_canopy = float(canopy.sum())
    empty = np.zeros_like(per_cell, bool)
    for d in range(n_d):
        halves = plan.section_half(d)
        w = plan.window_index(d)
        nz = np.arange(sp.n_sections) % sp.n_nozzles
        empty[:, d] = canopy[:, halves[None, :], w[:, None], nz[None, :]] <= 0
    into_empty = float(per_cell[empty].sum() / n_d)
    return {
        "dose": plan.dose, "sprayer": sp.name, "volume_l": round(vol, 3),
        "uniform_volume_l": round(uni, 3),
        "saving_pct": round(100 * (1 - vol / uni), 2) if uni > 0 else 0.0,
        "canopy_volume_m3": round(total_canopy, 3),
        "canopy_covered_pct": round(100 * covered / total_canopy, 3) if total_canopy else None,
        "volume_into_empty_l": round(into_empty, 3),
        "volume_into_empty_pct": round(100 * into_empty / vol, 3) if vol > 0 else 0.0,
        "alleys": n_a, "directions": list(plan.directions), "stations": n_s,
        "step_m": plan.cells.step_m, "sections": sp.n_sections,
        "rows_x_m": [round(float(v), 3) for v in plan.block.rows_x_m],
        "per_alley": per_alley, "sources": dict(plan.info),
        "planned_speed_m_s": sp.planned_speed_m_s, "latency_s": sp.latency_s,
        "lead_m": round(sp.planned_speed_m_s * sp.latency_s, 3),
        # can the sprayer deliver the dose on this canopy (prescribe.dose_check; None on-off)
        "dose_check": plan.dose_check,
    }


def _write_plan(plan, vmap, outdir: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from orchardmap.prescription import prescription_meta

    df = plan_table(plan, vmap)
    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = json.dumps(prescription_meta(plan, vmap))
    table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                           b"orchardmap_rx": meta.encode()})
    pq.write_table(table, outdir / "plan.parquet", compression="zstd")
    df.to_csv(outdir / "plan.csv", index=False, float_format="%.9g")


def _deg_per_m(lat_deg: float) -> tuple[float, float]:
    phi = math.radians(lat_deg)
    m_lat = 111132.92 - 559.82 * math.cos(2 * phi) + 1.175 * math.cos(4 * phi)
    m_lon = 111412.84 * math.cos(phi) - 93.5 * math.cos(3 * phi)
    return 1.0 / m_lat, 1.0 / m_lon


def position_rates_lha(plan, vmap, x, y) -> np.ndarray:
    """Leaf-wall L/ha per section (P, sections) at row-frame points, whatever the direction:
    the alley half the point is in gives the row, the section's nozzle its band; 0 outside."""
    sp = plan.sprayer
    alleys = plan.block.alleys_x_m
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    ai = np.clip(np.searchsorted((alleys[1:] + alleys[:-1]) / 2.0, x), 0, alleys.size - 1)
    ok = np.abs(x - alleys[ai]) <= plan.block.row_spacing_m / 2.0
    half = (x >= alleys[ai]).astype(np.intp)
    w = np.floor((y - plan.cells.y0_m) / plan.cells.step_m)
    ok &= (w >= 0) & (w < plan.n_stations)
    wi = np.where(ok, w, 0).astype(np.intp)
    lha = _lha(plan, plan.half_rate_l_min)  # (A, 2, W, N)
    per_nozzle = lha[ai, half, wi]  # (P, N)
    per_nozzle[~ok] = 0.0
    return np.tile(per_nozzle, (1, len(sp.sides)))


def _boundary_latlon(plan, vmap):
    b = plan.block.boundary_xy_m
    return _row2geo(vmap, b[:, 0], b[:, 1])


def write_isoxml(plan, vmap, outdir: Path, *, version: int = 4, grid_m: float = 0.5) -> Path:
    """TASKDATA folder (validated) and ``isoxml.zip``; returns the folder."""
    from orchardmap.geo.frames import geodetic2row

    sp = plan.sprayer
    blat, blon = _boundary_latlon(plan, vmap)
    dlat, dlon = _deg_per_m(float(blat.mean()))
    cn, ce = grid_m * dlat, grid_m * dlon
    lat0, lon0 = float(blat.min()), float(blon.min())
    rows = int(math.ceil((blat.max() - lat0) / cn))
    cols = int(math.ceil((blon.max() - lon0) / ce))
    if rows * cols * sp.n_sections * 4 > 512 * 2**20:
        raise InputError(f"ISOXML grid of {rows}×{cols} cells × {sp.n_sections} sections is too "
                         f"large; use a coarser --grid-m than {grid_m}")
    clat = lat0 + (np.arange(rows) + 0.5) * cn  # row 0 = south
    clon = lon0 + (np.arange(cols) + 0.5) * ce
    glat, glon = np.meshgrid(clat, clon, indexing="ij")
    o = vmap.origin
    x, y, _ = geodetic2row(glat.ravel(), glon.ravel(), np.full(glat.size, o["h"]), o["lat"],
                           o["lon"], o["h"], vmap.row_angle_deg)
    lha = position_rates_lha(plan, vmap, np.asarray(x), np.asarray(y))
    raw = np.rint(lha * 1e4).astype(np.int64).reshape(rows, cols, sp.n_sections)

    ids = ix.Ids()
    root = ix.taskdata_root(version)
    ctr, frm, pfd = ids("CTR"), ids("FRM"), ids("PFD")
    root.append(ix.customer(ctr, "orchard"))
    root.append(ix.farm(frm, "orchard", ctr))
    root.append(ix.partfield(pfd, "block", blat, blon, customer_ref=ctr, farm_ref=frm))
    offsets = []
    names = []
    widths = []
    for side in sp.sides:
        sign = -1 if side == "left" else 1
        for n, noz in enumerate(sp.nozzles):
            offsets.append([round(sp.lever_arm_m[1] * 1000), round(sign * noz.lateral_m * 1000),
                            round(noz.height_m * 1000)])
            names.append(f"{side} {n + 1}")
            widths.append(round((noz.band_high_m - noz.band_low_m) * 1000))
    dvc, dets = ix.device("DVC1", sp.name, offsets, section_names=names, section_widths_mm=widths,
                          latency_ms=round(sp.latency_s * 1000))
    root.append(dvc)
    root.append(ix.value_presentation("VPN1", 0.0001, 2, "l/ha"))
    full = np.tile(np.rint(_lha(plan, sp.column("flow_max_l_min")) * 1e4).astype(np.int64),
                   len(sp.sides))

    def zone(code, name, values):
        return ix.treatment_zone(code, name, [
            ix.process_data(ix.DDI_SETPOINT_VOLUME_PER_AREA, int(v), det_ref=det,
                            vpn_ref="VPN1") for det, v in zip(dets, values, strict=True)])

    grd, binary = ix.grid_type2(raw, lat0, lon0, cn, ce, 1)
    zones = [zone(0, "outside the field: off", np.zeros(sp.n_sections)),
             zone(1, f"canopy {plan.dose}", np.zeros(sp.n_sections)),
             zone(2, "position lost: full rate", full)]
    root.append(ix.task(ids("TSK"), f"spray {plan.dose}", customer_ref=ctr, farm_ref=frm,
                        partfield_ref=pfd, default_zone=1, position_lost_zone=2,
                        out_of_field_zone=0, children=[*zones, grd]))
    folder = ix.write_taskdata(root, outdir, {"GRD00001": binary})
    ix.zip_taskdata(folder, outdir / "isoxml.zip")
    return folder


def _cells_geometry(plan, vmap):
    """Polygons (WKB) and attributes of the plan cells (alley half × window)."""
    import shapely

    sp = plan.sprayer
    n_a, _, n_w, n_n = plan.half_rate_l_min.shape
    a, h, w = (g.ravel() for g in np.meshgrid(np.arange(n_a), np.arange(2), np.arange(n_w),
                                              indexing="ij"))
    xa = plan.block.alleys_x_m[a]
    xr = plan.block.rows_x_m[a + h]  # half 0 faces row a (lower x), half 1 row a + 1
    x_lo, x_hi = np.minimum(xa, xr), np.maximum(xa, xr)
    y_lo = plan.cells.y0_m + w * plan.cells.step_m
    y_hi = y_lo + plan.cells.step_m
    cx = np.stack([x_lo, x_hi, x_hi, x_lo, x_lo], 1)
    cy = np.stack([y_lo, y_lo, y_hi, y_hi, y_lo], 1)
    lat, lon = _row2geo(vmap, cx.ravel(), cy.ravel())
    coords = np.stack([lon.reshape(-1, 5), lat.reshape(-1, 5)], axis=2)
    polys = shapely.polygons(coords)
    lha = _lha(plan, plan.half_rate_l_min)[a, h, w]  # (C, N)
    hb = sp.column("band_high_m") - sp.column("band_low_m")
    total = plan.half_rate_l_min[a, h, w].sum(1) / (60 * sp.planned_speed_m_s * hb.sum()) * 1e4
    fields = {"ALLEY": a.astype(np.int32), "HALF": h.astype(np.int32),
              "WINDOW": w.astype(np.int32), "RATE": np.round(total, 2)}
    per_sec = np.tile(lha, (1, len(sp.sides)))
    for s in range(sp.n_sections):
        fields[f"S{s + 1:02d}"] = np.round(per_sec[:, s], 2)
    return shapely.to_wkb(polys), fields


def write_gis(plan, vmap, outdir: Path) -> None:
    """``shapefile.zip`` (``Rx/`` folder) and ``prescription.gpkg``, layer ``rx``."""
    import tempfile

    from pyogrio.raw import write

    wkb, fields = _cells_geometry(plan, vmap)
    names = list(fields)
    arrays = [fields[n] for n in names]
    write(outdir / "prescription.gpkg", wkb, arrays, names, layer="rx", driver="GPKG",
          geometry_type="Polygon", crs="EPSG:4326")
    with tempfile.TemporaryDirectory() as tmp:
        shp = Path(tmp) / "Rx" / "rx.shp"
        shp.parent.mkdir()
        write(shp, wkb, arrays, names, driver="ESRI Shapefile", geometry_type="Polygon",
              crs="EPSG:4326")
        with zipfile.ZipFile(outdir / "shapefile.zip", "w", zipfile.ZIP_DEFLATED) as zf:
            for f in sorted(shp.parent.iterdir()):
                zf.write(f, f"Rx/{f.name}")


def write_prescription(plan, vmap, outdir, *, isoxml_version: int = 4,
                       grid_m: float = 0.5) -> dict:
    """Write every output into ``outdir`` (created); returns the summary (also
    ``summary.json``)."""
    if vmap.origin is None:
        raise InputError("the voxel map has no origin: cannot georeference a prescription")
    if not 0.1 <= grid_m <= 10:
        raise InputError(f"--grid-m must be 0.1–10 m; got {grid_m}")
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    _write_plan(plan, vmap, out)
    write_isoxml(plan, vmap, out, version=isoxml_version, grid_m=grid_m)
    write_gis(plan, vmap, out)
    doc = summary(plan, vmap)
    doc["isoxml_version"] = "4.3" if isoxml_version == 4 else "3.3"
    doc["grid_m"] = grid_m
    doc["version"] = __version__
    (out / "summary.json").write_text(json.dumps(doc, indent=1) + "\n")
    return doc
