"""``orchardmap spray RX --simulate SIMDIR``: a simulated drive through the spray loop, scored.

The receiver is a pseudo-terminal the drive's NMEA is written into, the valves a UDP listener on
127.0.0.1; between them runs the same loop as ``orchardmap spray --gnss tty:… --valves udp://…``
(receiver link, controller, valve output, as-applied record). The valve messages as received
are then scored against the simulator's true canopy (:mod:`orchardmap.spray.dose`), beside the
plan's own scores with a perfect controller, and the fix dropout's timing is read from the
as-applied record.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import typer


def simulate_spray(rx_dir, sim_dir, *, speeds: str = "constant", alleys: int | None = None,
                   seed: int = 12, rate_hz: float = 20.0, log_path=None,
                   valve_format: str = "json", hold_s: float = 1.0, min_speed: float = 0.2,
                   jump_m: float = 10.0, status_every: float = 1.0, spray=None,
                   isoxml: bool = False) -> dict:
    """Drive ``sim_dir``'s orchard through ``spray`` (the CLI's loop function) and score it."""
    from orchardmap.errors import InputError
    from orchardmap.prescription import Prescription
    from orchardmap.spray.dose import effective_flows, plan_flows, score_drive, truth_canopy_trees
    from orchardmap.spray.simdrive import SimReceiver, ValveListener, make_drive

    tp = Path(sim_dir) / "truth.json"
    if not tp.is_file():
        raise InputError(f"--simulate {sim_dir}: no truth.json (a folder from "
                         "`orchardmap simulate`)")
    try:
        truth = json.loads(tp.read_text())
    except ValueError as exc:
        raise InputError(f"{tp}: {exc}") from None
    rx = Prescription.load(rx_dir)
    drive = make_drive(truth, speeds=speeds, v_plan_m_s=rx.v_plan, alleys=alleys)
    tmp = None
    if log_path is None:
        tmp = tempfile.TemporaryDirectory(prefix="orchardmap-spray-sim-")
        log_path = Path(tmp.name) / "applied.parquet"
    typer.echo(f"simulated drive: {drive.alleys_x_m.size} alleys, {drive.duration_s:.1f} s, "
               f"speeds {speeds}, fix lost {drive.dropout_s[0]:.1f}-{drive.dropout_s[1]:.1f} s"
               + (f", stop {drive.stop_s[0]:.1f}-{drive.stop_s[1]:.1f} s" if drive.stop_s
                  else ""), err=True)
    try:
        with SimReceiver(drive, truth, seed=seed) as recv, ValveListener(valve_format) as vl:
            recv.start(delay_s=0.5)
            summary = spray(rx_dir, f"tty:{recv.path}@115200", f"udp://127.0.0.1:{vl.port}",
                            115200, valve_format, rate_hz, Path(log_path), hold_s, min_speed,
                            jump_m, drive.duration_s + 0.5 + 0.3, status_every,
                            isoxml=isoxml and tmp is None)
            time.sleep(0.3)  # the last datagrams
            recv.stop()
        msgs = vl.messages
        if not msgs:
            raise InputError("no valve message reached the listener")
        arr = np.array([t for t, _ in msgs]) - recv.t0
        flows = np.array([m["flow_l_min"] for _, m in msgs])
        loop_q = effective_flows(drive, arr, flows, rx.latency)
        ref_q = plan_flows(drive, rx, truth, min_speed_m_s=min_speed)
        hi = max(n["band_high_m"] for n in rx.meta["sprayer"]["nozzles"])
        canopy = truth_canopy_trees(truth, 0.1, z_top_m=float(hi))
        fault = (drive.dropout_s[0], drive.dropout_s[1] + hold_s)
        loop_s = score_drive(drive, loop_q, rx, truth, canopy=canopy, fault_s=fault)
        plan_s = score_drive(drive, ref_q, rx, truth, canopy=canopy, fault_s=fault)
        # the loop against the plan, unit by unit (what the loop alone changes)
        with np.errstate(invalid="ignore", divide="ignore"):  # units the plan left undosed
            ratio = loop_s["_unit_dose"] / plan_s["_unit_dose"]
        vol = loop_s["_unit_volume"]
        ok_u = np.isfinite(ratio) & ~loop_s["_unit_fault"]
        loop_vs_plan = {
            "within_80_120_pct": round(float(100 * vol[ok_u & (ratio >= 0.8) & (ratio <= 1.2)]
                                             .sum() / vol[ok_u].sum()), 2)
            if ok_u.any() else None,
            "median_ratio": round(float(np.median(ratio[ok_u])), 4) if ok_u.any() else None,
            "note": "units outside the fix dropout: loop dose / plan dose (perfect controller)"}
        faults = _fault_timing(Path(log_path), recv, drive, float(rx.latency))
        seq = np.array([m["seq"] for _, m in msgs], np.int64)
        lost = int(np.sum(np.clip(np.diff(seq) - 1, 0, None))) if seq.size > 1 else 0
    finally:
        if tmp is not None:
            tmp.cleanup()
    late = recv.late_s[np.isfinite(recv.late_s)]
    # speeds held on the passes (not the braking to the stop and the start from it)
    steady = np.abs(np.gradient(drive.speed_m_s, drive.t_s)) < 1e-6
    cruise = drive.speed_m_s[steady & (drive.alley >= 0) & (drive.speed_m_s > 0)]
    return {
        "rx": str(rx_dir), "sim": str(sim_dir), "speeds": speeds, "dose": rx.meta["dose"],
        "sprayer": rx.meta["sprayer"]["name"], "alleys": int(drive.alleys_x_m.size),
        "drive_s": round(drive.duration_s, 2),
        "speed_m_s": {"min_on_passes": round(float(np.min(cruise)), 3) if cruise.size else None,
                      "max": round(float(drive.speed_m_s.max()), 3)},
        "stop_s": list(drive.stop_s) if drive.stop_s else None,
        "dropout_s": list(drive.dropout_s),
        "loop": _public(loop_s), "plan": _public(plan_s), "loop_vs_plan": loop_vs_plan,
        "faults": faults,
        "valve_messages": len(msgs), "valve_messages_lost": lost, "valve_bad": vl.bad,
        "receiver_write_late_ms": {"p50": round(float(np.percentile(late, 50)) * 1e3, 3),
                                   "p99": round(float(np.percentile(late, 99)) * 1e3, 3)}
        if late.size else {},
        "applied": {k: summary.get(k) for k in ("commands", "volume_l", "time_on_s",
                                                 "time_off_s", "cycle_ms", "missed_cycles",
                                                 "nmea_sentences", "nmea_bad", "warnings")},
        "log": None if tmp is not None else str(log_path),
        "isoxml": summary.get("isoxml"),
    }


def _public(s: dict) -> dict:
    return {k: v for k, v in s.items() if not k.startswith("_")}


def _fault_timing(log_path: Path, recv, drive, latency_s: float) -> dict:
    """From the as-applied record: the first command off for the fix after the receiver lost
    it, the first command not held off for it (and the first spraying) after it came back."""
    import pyarrow.parquet as pq

    t = pq.read_table(log_path, columns=["time_s", "reason", "on", "lead_s"]).to_pydict()
    ts = np.asarray(t["time_s"])
    lead = np.asarray(t["lead_s"], np.float64)
    reason = np.asarray(t["reason"], dtype=object)
    on = np.asarray(t["on"], bool)
    q = recv.quality
    i_loss = int(np.argmax(q == 0)) if (q == 0).any() else -1
    if i_loss < 0:
        return {}
    after = np.flatnonzero((q == 4) & (np.arange(q.size) > i_loss))
    out: dict = {"fix_lost_utc": float(recv.written_utc[i_loss])}
    t_loss = recv.written_utc[i_loss]
    m = np.flatnonzero((ts >= t_loss) & (reason == "fix"))
    out["off_after_loss_s"] = round(float(ts[m[0]] - t_loss), 3) if m.size else None
    # from the last fixed solution, which the loop bridges for hold_s from its arrival: on a
    # loaded computer the receiver's epochs are written unevenly, so the loss's own time
    # moves against it
    fixed = np.flatnonzero((q == 4) & (np.arange(q.size) < i_loss))
    if m.size and fixed.size:
        out["off_after_last_fixed_s"] = round(float(ts[m[0]] - recv.written_utc[fixed[-1]]),
                                              3)
    if after.size:
        t_ret = recv.written_utc[after[0]]
        out["fix_back_utc"] = float(t_ret)
        if m.size:
            between = (ts > ts[m[0]]) & (ts < t_ret)
            out["sprayed_while_lost"] = bool(on[between].any())
        r = np.flatnonzero((ts >= t_ret) & (reason != "fix"))
        out["resumed_after_return_s"] = round(float(ts[r[0]] - t_ret), 3) if r.size else None
        # the age of the solution that command used (lead_s is its age + the latency): how
        # long the loop itself took to resume once the fix had reached it
        out["resumed_fix_age_s"] = (round(float(lead[r[0]] - latency_s), 3)
                                    if r.size and math.isfinite(lead[r[0]]) else None)
        o = np.flatnonzero((ts >= t_ret) & on)
        out["first_on_after_return_s"] = round(float(ts[o[0]] - t_ret), 3) if o.size else None
    out["hold_s_note"] = "the last fixed solution is extrapolated for --hold-s, then off"
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in out.items()}


def print_scores(s: dict, as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(s, indent=1))
        return
    for who in ("loop", "plan"):
        r = s[who]
        typer.echo(f"{who:5}: dose {r['dose_l_m3']} L/m³ (target {r['target_dose_l_m3']}), "
                   f"80-120 % for {r['within_80_120_pct']} % of the canopy "
                   f"(under {r['under_80_pct']} %, over {r['over_120_pct']} %; outside the "
                   f"dropout {r['within_80_120_pct_outside_fault']} %), "
                   f"gaps sprayed inside edges {r['gaps_sprayed_inside_edges']}/"
                   f"{len(r['gaps'])}, saving {r['saving_pct']} %, into empty "
                   f"{r['into_empty_pct']} %")
    lv = s["loop_vs_plan"]
    typer.echo(f"loop / plan dose per unit outside the dropout: median {lv['median_ratio']}, "
               f"80-120 % for {lv['within_80_120_pct']} % of the canopy")
    f = s["faults"]
    if f:
        typer.echo(f"fix dropout: off {f.get('off_after_loss_s')} s after the loss, resumed "
                   f"{f.get('resumed_after_return_s')} s after its return (first on "
                   f"{f.get('first_on_after_return_s')} s)")
