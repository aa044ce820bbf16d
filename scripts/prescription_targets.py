"""The prescription targets on a simulated whole-orchard drive, per sprayer and dose.

Usage::

    python scripts/prescription_targets.py MAP SIM_DIR OUT_DIR [--sprayer NAME ...] [--dose D ...]
        [--step M]

MAP: the drive's voxel map (``orchardmap build SIM_DIR/scan.pcap --voxel 0.1``); SIM_DIR: the
simulated drive (``truth.json``). For each sprayer × dose it writes the prescription into
OUT_DIR/<sprayer>_<dose>/ and sprays it on the truth (:func:`orchardmap.spray_check.check_drive`),
then prints one JSON line per run and a table: worst band's coverage (target ≥ 99 %), missing-tree
gaps wider than 1 m with a command for a window wholly inside the gap (target 0) and how far
the delivered spray ran past the crowns' edges into a gap, volume into cells without canopy
(target ≤ 10 %), saving against uniform.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("map")
    ap.add_argument("sim_dir")
    ap.add_argument("out_dir")
    ap.add_argument("--sprayer", action="append")
    ap.add_argument("--dose", action="append")
    ap.add_argument("--step", type=float, help="plan step along the alley, m (else the "
                    "sprayer file's)")
    a = ap.parse_args()
    from orchardmap.errors import InputError
    from orchardmap.prescribe import prescribe
    from orchardmap.spray_check import check_drive
    from orchardmap.sprayer import load_sprayer

    rows = []
    for sp in a.sprayer or ["tower-airblast", "low-6"]:
        for dose in a.dose or ["on-off", "volume", "leaf-area"]:
            out = Path(a.out_dir) / f"{sp}_{dose}"
            try:
                sprayer = load_sprayer(sp)
                if a.step:
                    sprayer = sprayer.model_copy(update={"step_m": a.step})
                s = prescribe(a.map, sprayer, out, dose=dose, report=False)
            except InputError as exc:
                print(json.dumps({"sprayer": sp, "dose": dose, "error": str(exc)}))
                continue
            r = check_drive(out, a.sim_dir)
            r["map_saving_pct"] = s["saving_pct"]
            print(json.dumps({"sprayer": sp, **r}))
            rows.append((sp, dose, r))
    print(f"{'sprayer':16} {'dose':10} {'worst band %':>12} {'gaps cmd':>9} {'reach m':>8} "
          f"{'into empty %':>12} {'saving %':>9}")
    for sp, dose, r in rows:
        print(f"{sp:16} {dose:10} {r['coverage_pct_worst_band']:12.2f} "
              f"{r['gaps_with_command']:>4}/{r['gaps']:<4} {r['gap_spray_reach_max_m']:8.3f} "
              f"{r['into_empty_pct']:12.2f} {r['saving_pct']:9.2f}")


if __name__ == "__main__":
    main()
