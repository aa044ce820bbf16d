"""``orchardmap spray`` end to end as a user runs it: a recorded receiver replayed over UDP on
127.0.0.1 (``orchardmap replay``) → ``orchardmap spray`` → a valve listener on 127.0.0.1 → the
as-applied record, the commands checked against the plan. Bounded in time: the replay is
8 s, ``spray --duration`` stops by itself, every socket times out."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from test_prescribe import synthetic_map

from orchardmap.errors import InputError
from orchardmap.geo.frames import row2geodetic
from orchardmap.io import nmea_write
from orchardmap.io.pcapwrite import PcapWriter
from orchardmap.prescribe import make_plan
from orchardmap.prescription import Prescription
from orchardmap.record._testdrive import free_udp_ports
from orchardmap.spray import protocol
from orchardmap.spray.loop import ReceiverFeed, parse_receiver_spec, parse_valve_spec
from orchardmap.sprayer import load_sprayer

# 0.095 m a 20 Hz cycle, not a whole share of the plan's step: the commands fall at every
# phase of the steps, not all at one that may lie within 2 mm of their edges
SPEED = 1.9
NMEA_HZ = 10
Y0, Y1 = -4.0, 12.0  # antenna along the first alley, +y
T0 = 1.75e9
DEGRADED_FROM_S = 6.5  # RTK float from here to the end (1.5 s)


@pytest.fixture(scope="module")
def rx_setup(tmp_path_factory):
    from orchardmap.export.rx import write_prescription

    vmap = synthetic_map()
    plan = make_plan(vmap, load_sprayer("tower-airblast"), "volume")
    out = tmp_path_factory.mktemp("spray_rx")
    write_prescription(plan, vmap, out)
    return out, plan, Prescription.load(out)


def write_drive(path: Path, rx: Prescription) -> None:
    o = rx.meta["origin"]
    n = int((Y1 - Y0) / SPEED * NMEA_HZ)
    t = np.arange(n) / NMEA_HZ
    y = Y0 + SPEED * t
    x = np.full(n, rx.alleys_x[0])
    lat, lon, _ = row2geodetic(x, y, 0.0, o["lat"], o["lon"], o["h"], rx.theta)
    hdg = rx.theta % 360.0
    with PcapWriter(path) as w:
        for k in range(n):
            ts = T0 + t[k]
            q = 5 if t[k] >= DEGRADED_FROM_S else 4
            tns = int(round(ts * 1e9))
            for j, s in enumerate((
                nmea_write.gga(ts, float(lat[k]), float(lon[k]), 300.0, 0.0, q, 20, 0.7),
                nmea_write.hdt(hdg),
                nmea_write.rmc(ts, float(lat[k]), float(lon[k]), SPEED, hdg),
            )):
                w.write_nmea(tns + j * 100_000, s)
            if k == 20:  # line noise on the port
                w.write_nmea(tns + 500_000, b"$GNGGA,12x,garbage*7F")


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "orchardmap", *args]


def test_spray_end_to_end(tmp_path, rx_setup):
    rx_dir, plan, rx = rx_setup
    drive = tmp_path / "drive.pcap"
    write_drive(drive, rx)
    nmea_port, valve_port = free_udp_ports(2)
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", valve_port))
    listener.settimeout(0.5)
    got: list[bytes] = []
    done = threading.Event()

    def listen():
        while not done.is_set():
            try:
                got.append(listener.recv(65535))
            except TimeoutError:
                continue

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    log = tmp_path / "applied.parquet"
    spray = subprocess.Popen(
        _cli("spray", str(rx_dir), "--gnss", f"udp://127.0.0.1:{nmea_port}", "--valves",
             f"udp://127.0.0.1:{valve_port}", "--log", str(log), "--duration", "12"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    err_lines: list[str] = []
    started = threading.Event()

    def read_err():
        for line in spray.stderr:
            err_lines.append(line)
            if line.startswith("spray:"):
                started.set()

    te = threading.Thread(target=read_err, daemon=True)
    te.start()
    try:
        assert started.wait(30), "".join(err_lines)
        rep = subprocess.run(_cli("replay", str(drive), "--nmea-udp", str(nmea_port),
                                  "--to", "127.0.0.1"), env=env, capture_output=True,
                             text=True, timeout=40)
        assert rep.returncode == 0, rep.stderr
        out, _ = spray.communicate(timeout=40)
    finally:
        if spray.poll() is None:
            spray.kill()
        done.set()
        th.join(2)
        listener.close()
    te.join(2)
    err = "".join(err_lines)
    assert spray.returncode == 0, err
    summary = json.loads((tmp_path / "applied.summary.json").read_text())

    import pyarrow.parquet as pq

    tab = pq.read_table(log).to_pandas()
    cols = [c for c in tab.columns if c.startswith("flow_l_min_")]
    assert len(cols) == rx.n_sections == 16
    assert summary["commands"] == len(tab) and len(tab) >= 12 * 20 * 0.9
    # every valve message the listener got is the command recorded with its seq
    msgs = [protocol.decode_json(m) for m in got]
    assert len(msgs) >= 0.95 * len(tab)
    by_seq = {int(s): i for i, s in enumerate(tab["seq"])}
    flows = tab[cols].to_numpy(np.float64)
    for m in msgs[:-1]:
        i = by_seq[m["seq"]]
        np.testing.assert_allclose(m["flow_l_min"], flows[i], atol=1e-3)
        assert m["on"] == bool(tab["on"].iloc[i])
    last = msgs[-1]  # the stop message: all off
    assert not last["on"] and not last["flow_l_min"].any() and last["seq"] not in by_seq

    # the commands against the plan at the position each was for
    lat, lon = tab["lat_deg"].to_numpy(), tab["lon_deg"].to_numpy()
    spraying = tab["reason"].isin(["", "plan"]).to_numpy()
    assert spraying.sum() > 60 and tab["on"].sum() > 30
    x_eff, y_eff = rx.to_row(lat[spraying], lon[spraying])
    assert np.all(np.abs(x_eff - rx.alleys_x[0]) < 0.01)
    v = tab["speed_m_s"].to_numpy()[spraying]
    np.testing.assert_allclose(v, SPEED, rtol=1e-3)
    table = np.zeros_like(plan.rate_l_min)
    table[:, 0, plan.window_index(0)] = plan.rate_l_min[:, 0]
    nz = y_eff + rx.lever_y  # nozzle plane where the command takes effect
    step, y0 = plan.cells.step_m, plan.cells.y0_m

    def at(y):
        w = np.floor((y - y0) / step).astype(int)
        ok = (w >= 0) & (w < plan.n_stations)
        out = np.zeros((y.size, rx.n_sections))
        out[ok] = table[0, 0, w[ok]]
        return out

    # the held stretch's middle
    want = at(nz + v / 40.0)
    # float32 record positions: a command within 2 mm of a window edge may fall either side
    def edge_of(y):
        return np.abs((y - y0) / step - np.rint((y - y0) / step))

    edge = edge_of(nz + v / 40)
    sure = edge * step > 0.002
    np.testing.assert_allclose(flows[spraying][sure], want[sure])
    # how many commands land near a window edge depends on when the cycles fell against the
    # receiver's epochs (the machine's load), so only a floor of compared commands is asserted
    assert sure.sum() >= 20
    # fail-safe: RTK float from 6.5 s -> off within hold_s (1 s) + a cycle, never on after
    t_rel = tab["time_s"].to_numpy() - tab["time_s"].to_numpy()[0]
    fix = tab["reason"].to_numpy() == "fix"
    assert fix.sum() >= 5 and not tab["on"].to_numpy()[fix].any()
    degraded = tab["fix_quality"].to_numpy() == 5
    first_deg = t_rel[degraded][0]
    assert t_rel[fix][0] - first_deg == pytest.approx(1.0, abs=0.2)
    after = t_rel > t_rel[fix][0]
    assert not tab["on"].to_numpy()[after].any()
    # receiver silent after the replay ends: off; the summary accounts every cycle
    assert summary["time_off_s"]["silent"] > 1.0
    total = summary["time_on_s"] + sum(summary["time_off_s"].values())
    assert total == pytest.approx(len(tab) / 20.0, abs=1e-6)
    vol = flows.sum() / 20.0 / 60.0
    assert summary["volume_l"] == pytest.approx(vol, rel=1e-4)
    assert summary["nmea_bad"] == 1 and err.count("does not parse") == 1
    assert err.count("no RTK-fixed solution") == 1
    assert summary["cycle_ms"]["p99"] > 0 and "cycle p99" not in out
    # the same record as CSV and as GeoPackage points
    import pandas as pd
    import pyogrio

    csv = pd.read_csv(tmp_path / "applied.csv")
    assert len(csv) == len(tab)
    np.testing.assert_allclose(csv[cols].to_numpy(), flows, atol=1e-6)
    g = pyogrio.read_dataframe(tmp_path / "applied.gpkg") if _has_gpd() else None
    info = pyogrio.read_info(tmp_path / "applied.gpkg", layer="applied")
    assert info["features"] == int(np.isfinite(lat).sum()) and info["geometry_type"] == "Point"
    if g is not None:
        np.testing.assert_allclose(g.geometry.x, lon[np.isfinite(lat)])


def _has_gpd() -> bool:
    try:
        import geopandas  # noqa: F401
    except ImportError:
        return False
    return True


def test_specs_and_feed():
    assert parse_receiver_spec("tty:/dev/ttyUSB0@921600").baud == 921600
    assert parse_receiver_spec("udp://:10110").port == 10110
    assert parse_valve_spec("tty:/dev/ttyS1@57600").path == "/dev/ttyS1"
    for bad in ("http://x:1", "udp://:5005", "tty:", "udp://h:99999"):
        with pytest.raises(InputError):
            parse_valve_spec(bad)
    with pytest.raises(InputError):
        parse_receiver_spec("tty:/dev/x@fast")
    clock = [10.0]
    events = []
    feed = ReceiverFeed(clock=lambda: clock[0], on_event=lambda lvl, m: events.append(m))
    feed.on_sentence(0, "", nmea_write.rmc(T0, 45.0, 7.0, 1.5, 88.0).encode())
    feed.on_sentence(0, "", nmea_write.gga(T0, 45.0, 7.0, 1.0, 0.0, 4, 20, 0.7).encode())
    s = feed.state
    assert s.fix_quality == 4 and s.speed_m_s == pytest.approx(1.5, abs=1e-3)
    assert s.heading_deg == pytest.approx(88.0)  # course stands in without a heading sentence
    feed.on_sentence(0, "", nmea_write.hdt(90.5).encode())
    feed.on_sentence(0, "", b"$GNGGA,zzz*00\r\n")
    feed.on_sentence(0, "", b"\xff\xfe")
    feed.on_sentence(0, "", nmea_write.gga(T0 + 0.1, 45.0, 7.0, 1.0, 0.0, 5, 20, 0.7).encode())
    assert feed.state.heading_deg == 90.5 and feed.state.fix_quality == 5
    assert feed.bad == 2 and len(events) == 1
    assert feed.state.time_s == pytest.approx(math.fmod(T0 + 0.1, 86400.0), abs=1e-6)
