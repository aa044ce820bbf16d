"""How much of a simulated drive's row bearing error its receiver's errors make: the same drive
(shape preset, seed) simulated again with parts of the GNSS error switched off, each built at
0.1 m and scored by ``bearing_budget.budget``.

    python benchmarks/bearing_georef.py --shape citrus --seed 0 --out out/georef
    python benchmarks/bearing_georef.py --shape citrus --seed 0 --parts none vertical --out out/g

The random draws do not depend on the error sizes (``GnssParams.scale_errors``), so every
variant drives the same trees along the same true poses with the same LiDAR returns; only the
NMEA differs, and with it where the build puts each pass. Parts (``--parts``):

- ``all``: the receiver as the preset simulates it;
- ``none``: error-free fixes (the build georeferences with the true poses);
- ``heading``: heading and pitch errors only;
- ``position``: the position errors only (horizontal and vertical);
- ``horizontal``: east and north position errors only;
- ``vertical``: the up error only.

Each variant goes to OUT/<shape>-<seed>-<part>/ (reused when present). Prints one JSON line per
variant (``bearing_budget.budget``'s fields, signed degrees) and a table. Minutes per variant
(a simulation and a build): not part of ``benchmarks/run.py``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bearing_budget as bb  # noqa: E402
import inventory_accuracy as ia  # noqa: E402

#: GnssParams error fields of each group (σ of the Gauss-Markov part and the white part)
ERROR_GROUPS = {
    "horizontal": ("sigma_h_m", "white_h_m"),
    "vertical": ("sigma_v_m", "white_v_m"),
    "heading": ("sigma_heading_deg", "white_heading_deg", "sigma_pitch_deg"),
}
PARTS = {
    "all": ("horizontal", "vertical", "heading"),
    "none": (),
    "heading": ("heading",),
    "position": ("horizontal", "vertical"),
    "horizontal": ("horizontal",),
    "vertical": ("vertical",),
}


def keep_errors(gnss, part: str) -> None:
    """Zero every error σ of ``gnss`` (a ``GnssParams``, changed in place) outside the groups
    ``part`` keeps (:data:`PARTS`); the kept ones stay as they are."""
    if part not in PARTS:
        raise ValueError(f"unknown part {part!r}: one of {', '.join(PARTS)}")
    for group, names in ERROR_GROUPS.items():
        if group not in PARTS[part]:
            for name in names:
                setattr(gnss, name, 0.0)


def variant(shape: str, seed: int, part: str, out: Path) -> Path:
    """Simulate (unless present) and build one variant; returns its folder."""
    from orchardmap.simulate import preset, simulate_drive

    d = out / f"{shape}-{seed}-{part}"
    if not (d / "truth.json").is_file():
        cfg = preset(shape)
        cfg.seed = seed
        keep_errors(cfg.gnss, part)
        simulate_drive(d, cfg)
    ia._ensure_map(d, d / "map.parquet")
    return d


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shape", required=True, help="a shape preset: citrus, vase, apple, ...")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", nargs="*", default=list(PARTS), choices=list(PARTS))
    ap.add_argument("--out", type=Path, default=Path("out/georef"))
    args = ap.parse_args(argv)
    rows = []
    for part in args.parts:
        d = variant(args.shape, args.seed, part, args.out)
        r = bb.budget(d, d / "map.parquet")
        r["part"] = part
        print(json.dumps(r), flush=True)
        rows.append(r)
    print("part | actual ° | bases ° | rtk ° | largest tree (cm, °)")
    for r in rows:
        t = r["top"][0] if r["top"] else {"e_u_cm": float("nan"), "deg": float("nan")}
        print(f"{r['part']} | {r['actual_deg']:+.4f} | {r['bases_deg']:+.4f} | "
              f"{r['rtk_deg']:+.4f} | {t['e_u_cm']:+.1f}, {t['deg']:+.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
