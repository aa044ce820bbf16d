"""The row bearing a trunk finder with no error of its own gets from a map: every true trunk
where the receiver's horizontal drift puts it, over many simulated drives. No LiDAR is
simulated (hundreds of drives a minute), so it shows how often the drift alone leans a block
of a given size past a bearing target.

    python benchmarks/bearing_floor.py --seeds 300
    python benchmarks/bearing_floor.py --shapes citrus hedgerow --lengths-m 24 40 100 --rows 3 4
    python benchmarks/bearing_floor.py --sigma-h-m 0.008 --tau-s 30     # another receiver

A map holds each trunk where the passes beside its row put it: the true trunk moved across
the row by the RTK position error of those passes at its place along the row (the mean of the
nearest pass on either side, :func:`bearing_budget.rtk_shift`). The error drifts
(Gauss-Markov: 1.2 cm, 3 s in the simulator, ``GnssParams``), so a pass of 24 s leans by a few
hundredths of a degree and nothing in the map tells that lean from the trunks' own. The
direction through the moved trunks (plain total least squares: one direction shared by the
rows, an offset per row) less the direction through the true ones is the bearing error of a
finder that places every trunk where its passes put it. It counts the horizontal drift only
(the receiver's vertical and heading errors move bases too) and is a floor in RMS over many
drives: on one drive other errors may cancel part of it. ``bearing_budget.py`` gives the same
figure (``rtk_deg``) for a drive simulated in full, from its decoded NMEA.

Each drive is a shape preset's orchard (``--shapes``) with ``--rows`` rows about
``--lengths-m`` long, seeds ``--first-seed`` on, each at a row bearing drawn from the seed
(the error is the same in every direction). Prints, per shape and block size, the drives, the
bearing error's RMS, 95th percentile and largest value, and the share of drives above
``--target-deg``; ``--jsonl`` writes one line per drive.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bearing_budget as bb  # noqa: E402

SHAPES = ("pear", "apple", "v-trellis", "vase", "citrus", "hedgerow", "vineyard")


def floor_deg(cfg, min_s: float = 5.0) -> dict:
    """The drift-only block bearing error of the drive ``cfg`` (a ``SimConfig``) describes:
    ``{"floor_deg": signed degrees, clockwise positive (NaN without a pass), "passes": the
    passes driven along the rows for ``min_s`` or longer, "trees": present trees}``."""
    from orchardmap.simulate.drive import build_scene
    from orchardmap.simulate.gnss import make_epochs

    scene = build_scene(cfg)
    ep = make_epochs(scene.grid, cfg.row_angle_deg, cfg.gnss,
                     np.random.default_rng([cfg.seed, 2]), cfg.vehicle.heading_offset_deg)
    passes = bb.track_passes(ep.time_s, ep.enu_reported[:, 0], ep.enu_reported[:, 1],
                             ep.enu_true[:, 0], ep.enu_true[:, 1], cfg.row_angle_deg,
                             min_s=min_s)
    o = scene.orchard
    m = o.present
    x, y, row = o.base_x[m], o.base_y[m], o.row[m]
    shift = bb.rtk_shift(x, y, passes)
    # in the simulator's row frame: a direction fitted in any other turns with it
    err = math.degrees(bb.line_direction(x + shift, y, row) - bb.line_direction(x, y, row))
    return {"floor_deg": bb.signed_deg(err), "passes": len(passes), "trees": int(m.sum())}


def _config(shape: str, seed: int, rows: int | None, length_m: float | None,
            sigma_h_m: float | None, tau_s: float | None):
    """The shape preset's ``SimConfig`` with ``seed``, ``rows`` rows about ``length_m`` long
    (the preset's where None, as ``inventory_accuracy.py --rows --length-m``), a row bearing
    drawn from the seed (degrees, uniform in [0, 180)) and the receiver's drift (σ per
    horizontal axis, metres; correlation time, seconds) where given."""
    from orchardmap.simulate import preset

    cfg = preset(shape, seed=seed, rows=rows, length_m=length_m)
    cfg.row_angle_deg = float(np.random.default_rng([seed, 99]).uniform(0.0, 180.0))
    if sigma_h_m is not None:
        cfg.gnss.sigma_h_m = sigma_h_m
    if tau_s is not None:
        cfg.gnss.tau_s = tau_s
    return cfg


def summarise(errors_deg, target_deg: float) -> dict:
    """RMS, 95th percentile and largest of ``|errors_deg|`` (degrees) and the share above
    ``target_deg``, over the drives with a figure (``drives``); ``no_pass`` counts the NaN
    ones (no pass long enough)."""
    a = np.abs(np.asarray(errors_deg, np.float64))
    no_pass = int(np.count_nonzero(~np.isfinite(a)))
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"drives": 0, "no_pass": no_pass, "rms_deg": math.nan, "p95_deg": math.nan,
                "max_deg": math.nan, "above_target": math.nan}
    return {"drives": int(a.size), "no_pass": no_pass, "rms_deg": float(np.sqrt(np.mean(a ** 2))),
            "p95_deg": float(np.percentile(a, 95)), "max_deg": float(a.max()),
            "above_target": float(np.mean(a > target_deg))}


def _table_line(label: str, rows: int, length_m: float, s: dict) -> str:
    line = (f"{label} | {rows} x {length_m:g} m | {s['drives']} | {s['rms_deg']:.4f} | "
            f"{s['p95_deg']:.4f} | {s['max_deg']:.4f} | {100 * s['above_target']:.1f} %")
    return line + (f" ({s['no_pass']} without a pass)" if s["no_pass"] else "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", nargs="*", default=list(SHAPES), choices=SHAPES)
    ap.add_argument("--seeds", type=int, default=100, help="drives per shape and block size")
    ap.add_argument("--first-seed", type=int, default=10_000)
    ap.add_argument("--rows", nargs="*", type=int, default=[3])
    ap.add_argument("--lengths-m", nargs="*", type=float, default=[24.0, 40.0, 100.0])
    ap.add_argument("--sigma-h-m", type=float, default=None,
                    help="σ of the receiver's drifting horizontal error per axis, metres "
                         "(simulator: 0.012; its 3 mm white part stays)")
    ap.add_argument("--tau-s", type=float, default=None,
                    help="the drift's correlation time, seconds (simulator: 3)")
    ap.add_argument("--target-deg", type=float, default=0.05)
    ap.add_argument("--jsonl", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be at least 1")
    out = args.jsonl.open("w") if args.jsonl else None
    print(f"shape | rows x length | drives | RMS ° | p95 ° | max ° | above {args.target_deg}°")
    for rows in args.rows:
        for length in args.lengths_m:
            every = []
            for shape in args.shapes:
                errs = []
                for seed in range(args.first_seed, args.first_seed + args.seeds):
                    cfg = _config(shape, seed, rows, length, args.sigma_h_m, args.tau_s)
                    r = floor_deg(cfg)
                    errs.append(r["floor_deg"])
                    if out:
                        out.write(json.dumps({"shape": shape, "seed": seed, "rows": rows,
                                              "length_m": length,
                                              "row_angle_deg": cfg.row_angle_deg, **r}) + "\n")
                every += errs
                print(_table_line(shape, rows, length, summarise(errs, args.target_deg)),
                      flush=True)
            if len(args.shapes) > 1:
                print(_table_line("all", rows, length, summarise(every, args.target_deg)),
                      flush=True)
    if out:
        out.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
