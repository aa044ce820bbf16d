"""The volume dose of every shipped sprayer on simulated orchards, the plan with a perfect
controller (no loop): % of the true canopy within 80–120 % of the target, mean dose, gaps,
saving, constant and varied speeds, beside the prescription's own dose check from the map.

    PYTHONPATH=src python benchmarks/spray_dose_matrix.py OUT \\
        demo=out/demo/sim:out/demo/build/map_0.10.parquet \\
        s1=sims/paper-s1:sims/s1/map_0.10.parquet

Each ``NAME=SIMDIR:MAP`` is a simulated drive (its ``truth.json``) and a map built from it;
``--sprayers`` (default every :data:`orchardmap.sprayer.EXAMPLES`). The prescriptions are
written to ``OUT/<name>-<sprayer>/``, the rows to ``OUT/dose_matrix.json``; a markdown table
is printed. The scoring is ``orchardmap spray RX --simulate SIMDIR``'s "plan" row (the same
drive, ``orchardmap.spray.dose``), without running the real-time loop.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv=None) -> int:
    from orchardmap.prescribe import prescribe
    from orchardmap.prescription import Prescription
    from orchardmap.spray.dose import plan_flows, score_drive, truth_canopy_trees
    from orchardmap.spray.simdrive import make_drive
    from orchardmap.sprayer import EXAMPLES

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("orchards", nargs="+", help="NAME=SIMDIR:MAP")
    ap.add_argument("--sprayers", default=",".join(EXAMPLES))
    args = ap.parse_args(argv)
    rows = []
    for spec in args.orchards:
        name, _, paths = spec.partition("=")
        sim, _, map_path = paths.partition(":")
        truth = json.loads((Path(sim) / "truth.json").read_text())
        for sp in args.sprayers.split(","):
            rx_dir = args.out / f"{name}-{sp}"
            doc = prescribe(map_path, sp, rx_dir, dose="volume", report=False)
            check = doc.get("dose_check") or {}
            rx = Prescription.load(rx_dir)
            top = max(n["band_high_m"] for n in rx.meta["sprayer"]["nozzles"])
            canopy = truth_canopy_trees(truth, 0.1, z_top_m=float(top))
            for speeds in ("constant", "varied"):
                drive = make_drive(truth, speeds=speeds, v_plan_m_s=rx.v_plan)
                s = score_drive(drive, plan_flows(drive, rx, truth), rx, truth, canopy=canopy)
                rows.append({
                    "orchard": name, "sprayer": sp, "speeds": speeds,
                    "within_80_120_pct": s["within_80_120_pct"], "under_80_pct": s["under_80_pct"],
                    "over_120_pct": s["over_120_pct"], "dose_l_m3": s["dose_l_m3"],
                    "target_l_m3": s["target_dose_l_m3"],
                    "gaps_sprayed": s["gaps_sprayed_inside_edges"], "gaps": len(s["gaps"]),
                    "saving_pct": s["saving_pct"], "at_max_flow_pct": s["litres_at_max_flow_pct"],
                    "canopy_m3": s["canopy_in_bands_m3"],
                    "check_within_pct": check.get("within_80_120_pct"),
                    "check_meets_m_s": check.get("meets_m_s"),
                    "check_above_bands_pct": check.get("canopy_above_bands_pct"),
                    "warnings": check.get("warnings", [])})
                print(json.dumps({k: v for k, v in rows[-1].items() if k != "warnings"}),
                      flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "dose_matrix.json").write_text(json.dumps(rows, indent=1))
    print("\n| orchard | sprayer | speeds | within 80–120 % | under / over | mean dose L/m³ "
          "(target) | gaps sprayed | saving | map check: within, met m/s, canopy above bands "
          "| warned |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        met = r["check_meets_m_s"]
        print(f"| {r['orchard']} | {r['sprayer']} | {r['speeds']} | {r['within_80_120_pct']:.1f} % "
              f"| {r['under_80_pct']:.1f} / {r['over_120_pct']:.1f} % | {r['dose_l_m3']:.4f} "
              f"({r['target_l_m3']:g}) | {r['gaps_sprayed']} of {r['gaps']} | "
              f"{r['saving_pct']:.1f} % | {r['check_within_pct']} %, "
              f"{'–'.join(f'{v:g}' for v in met) if met else 'not met'}, "
              f"{r['check_above_bands_pct']} % | {'yes' if r['warnings'] else 'no'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
