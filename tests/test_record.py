"""Recorder pieces in-process: whole-record file and disk-full truncation, loss estimate, GNSS
state, link parsing and reconnects, status warnings."""

from __future__ import annotations

import errno
import math
import socket
import threading
import time

import numpy as np
import pytest

from orchardmap.errors import InputError, RecorderError
from orchardmap.io import nmea_write
from orchardmap.io.packets import ReadStats, iter_datagrams
from orchardmap.io.pcapwrite import PcapWriter
from orchardmap.record import recorder as recorder_mod
from orchardmap.record._testdrive import free_udp_ports, msop_packets
from orchardmap.record.gnss_link import GnssLink, parse_gnss_spec
from orchardmap.record.recorder import DiskFullError, Recorder, WholeRecordFile
from orchardmap.record.status import GnssState, LidarLossEstimator, StatusSnapshot, status_warnings


def test_whole_record_file_round_trips_through_the_reader(tmp_path):
    _, pkts = msop_packets(50)
    path = tmp_path / "a.pcap"
    f = WholeRecordFile(path)
    w = PcapWriter(f)
    for i, p in enumerate(pkts):
        w.write_lidar(1_750_000_000_000_000_000 + i * 1_332_000, p.tobytes())
        if i == 20:
            w.flush()
            assert f.pending == 0 and f.committed == path.stat().st_size
    w.flush()
    f.close()
    got = list(iter_datagrams(path))
    assert [d.payload for d in got] == [p.tobytes() for p in pkts]
    assert got[1].time_ns - got[0].time_ns == 1_332_000


def test_disk_full_truncates_back_to_the_last_whole_record(tmp_path, monkeypatch):
    _, pkts = msop_packets(40)
    path = tmp_path / "full.pcap"
    f = WholeRecordFile(path, fsync=False)
    w = PcapWriter(f)
    for i in range(10):
        w.write_lidar(i, pkts[i].tobytes())
    w.flush()
    good_size = path.stat().st_size
    budget = {"left": 5 * 1300 + 517}  # room for five whole records and part of a sixth
    real_write = recorder_mod.os.write

    def short_write(fd, data):
        if budget["left"] <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = real_write(fd, bytes(data[: budget["left"]]))
        budget["left"] -= n
        return n

    monkeypatch.setattr(recorder_mod.os, "write", short_write)
    for i in range(10, 40):
        w.write_lidar(i, pkts[i].tobytes())
    with pytest.raises(DiskFullError, match="last whole record"):
        w.flush()
    monkeypatch.setattr(recorder_mod.os, "write", real_write)
    with pytest.raises(DiskFullError):
        w.write_lidar(99, pkts[0].tobytes())
    record = 16 + 14 + 20 + 8 + 1248
    assert path.stat().st_size == good_size + 5 * record == f.committed
    assert f.records_lost == 25
    read = ReadStats()
    got = [d.payload for d in iter_datagrams(path, stats=read)]
    assert got == [p.tobytes() for p in pkts[:15]]
    assert read.truncated_at is None and sum(read.problems.values()) == 0


def test_loss_estimate_counts_exactly_the_missing_packets():
    _, pkts = msop_packets(900)
    keep = np.ones(900, bool)
    keep[[100, 101, 102, 300, 640]] = False
    est = LidarLossEstimator()
    rows = [pkts[i].tobytes() for i in np.flatnonzero(keep)]
    for k in range(0, len(rows), 64):  # in batches, as the writer feeds it
        est.feed(rows[k : k + 64] + [b"\x00" * 100])
    assert est.packets == 895 and est.lost == 5 and est.other == len(range(0, len(rows), 64))
    assert est.period_s == pytest.approx(24 * 55.5e-6, rel=1e-3)
    assert est.loss_fraction == pytest.approx(5 / 900)


def test_loss_estimate_falls_back_on_azimuth_without_a_valid_clock():
    _, pkts = msop_packets(400)
    pkts[:, 20:30] = 0  # month 0: no usable header time
    est = LidarLossEstimator()
    kept = [pkts[i].tobytes() for i in range(400) if i not in (50, 51, 200)]
    est.feed(kept[:100])
    est.feed(kept[100:])
    assert est.az_step_cdeg == pytest.approx(480)
    assert est.lost == 3 and est.time_jumps == 0


def test_loss_estimate_ignores_clock_steps():
    _, a = msop_packets(100, start_time_s=1.75e9)
    _, b = msop_packets(100, start_time_s=1.75e9 + 3600.0)
    est = LidarLossEstimator()
    est.feed([p.tobytes() for p in a] + [p.tobytes() for p in b])
    assert est.lost == 0 and est.time_jumps == 1


def test_gnss_state_reads_fix_heading_satellites_and_counts_bad():
    g = GnssState()
    assert g.feed(1, nmea_write.gga(1.75e9, 39.9, 116.3, 50.0, -8.0, 5, 17, 0.8).encode())
    assert g.feed(2, nmea_write.hdt(123.4).encode())
    assert not g.feed(3, b"$GNHDT,1.0,T*00\r\n")
    assert not g.feed(4, b"$GNGGA,garbage*00\r\n")
    assert g.feed(5, nmea_write.tra(1.75e9, 200.5, 0.1, 0.0, 4, 20, 1.0, 1).encode())
    assert (g.sentences, g.bad, g.fix_quality, g.satellites) == (5, 2, 5, 17)
    assert g.heading_deg == pytest.approx(200.5) and g.last_time_ns == 5
    assert status_warnings(
        StatusSnapshot(
            elapsed_s=3,
            lidar_silent_s=0.0,
            gnss_enabled=True,
            gnss_connected=True,
            gnss_silent_s=0.1,
            fix_quality=g.fix_quality,
        )
    ) == ["fix RTK float (below RTK fixed)"]


def test_status_warnings_for_silence_and_a_lost_link():
    quiet = StatusSnapshot(
        elapsed_s=10,
        lidar_silent_s=math.inf,
        gnss_enabled=True,
        gnss_connected=False,
        fix_quality=4,
    )
    assert status_warnings(quiet) == ["LiDAR silent", "GNSS link down"]
    ok = StatusSnapshot(
        elapsed_s=10,
        lidar_silent_s=0.01,
        gnss_enabled=True,
        gnss_connected=True,
        gnss_silent_s=0.05,
        fix_quality=4,
    )
    assert status_warnings(ok) == []
    assert "disk full" in status_warnings(StatusSnapshot(disk_full=True, lidar_silent_s=0))[0]
    low = StatusSnapshot(elapsed_s=10, lidar_silent_s=0.0, free_bytes=123_000_000)
    assert status_warnings(low) == ["disk nearly full: 123.0 MB left"]


@pytest.mark.parametrize("bad", ["udp://host", "tcp://:2101", "udp://:99999", "ftp://a:1", ""])
def test_gnss_spec_rejects_bad_sources(bad):
    with pytest.raises(InputError):
        parse_gnss_spec(bad)


def test_tcp_link_reconnects_and_reports_the_gap():
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    got, events = [], []
    link = GnssLink(
        parse_gnss_spec(f"tcp://127.0.0.1:{port}"),
        lambda t, ip, s: got.append((t, ip, s)),
        lambda level, msg: events.append((level, msg)),
        retry_s=0.05,
    )
    link.start()
    conn, _ = server.accept()
    conn.sendall(b"$GNHDT,1.0,T*2C\r\n$GNHDT,2.0,T*2F\r\n$GNHD")  # the last one is cut by the drop
    time.sleep(0.2)
    conn.close()
    conn, _ = server.accept()
    conn.sendall(b"T,3.0,T*2E\r\n$GNHDT,3.0,T*2E\r\n")
    deadline = time.monotonic() + 5
    while len(got) < 3 and time.monotonic() < deadline:
        time.sleep(0.02)
    link.stop()
    link.join(3)
    conn.close()
    server.close()
    assert [s for _, _, s in got] == [
        b"$GNHDT,1.0,T*2C\r\n",
        b"$GNHDT,2.0,T*2F\r\n",
        b"$GNHDT,3.0,T*2E\r\n",
    ]
    assert {ip for _, ip, _ in got} == {"127.0.0.1"}
    assert link.stats.opens == 2 and len(link.stats.gaps) == 1 and link.skipped_bytes > 0
    assert any("back after" in m for _, m in events)


def test_recorder_refuses_a_port_in_use(tmp_path):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        rec = Recorder(
            tmp_path / "x.pcap", msop_port=busy.getsockname()[1], difop_port=0, bind_ip="127.0.0.1"
        )
        with pytest.raises(RecorderError, match="cannot listen"):
            rec.start()
    finally:
        busy.close()


def test_recorder_in_process_records_and_stops_cleanly(tmp_path):
    (port,) = free_udp_ports(1)
    rec = Recorder(
        tmp_path / "in.pcap",
        msop_port=port,
        difop_port=0,
        bind_ip="127.0.0.1",
        flush_interval_s=0.2,
    )
    rec.start()
    _, pkts = msop_packets(300)
    _send_and_wait(rec, port, pkts)
    snap = rec.snapshot()
    assert snap.lidar_packets == 300 and snap.file_bytes > 300 * 1248 and not snap.disk_full
    summary = rec.stop("test")
    assert (
        summary.msop_packets == 300 and summary.stop_reason == "test" and summary.kernel_drops == 0
    )
    assert [d.payload for d in iter_datagrams(tmp_path / "in.pcap")] == [p.tobytes() for p in pkts]
    assert summary.bytes_written == (tmp_path / "in.pcap").stat().st_size
    assert threading.active_count() < 10


@pytest.mark.parametrize(
    "kwargs",
    [
        {"msop_port": 70000},
        {"msop_port": 0},
        {"difop_port": -1},
        {"lidar_ip": "192.168.1"},
        {"bind_ip": "localhost:6699"},
        {"rotate_mb": 0},
        {"flush_interval_s": 2.0},
    ],
)
def test_recorder_rejects_bad_arguments(tmp_path, kwargs):
    with pytest.raises(InputError):
        Recorder(tmp_path / "x.pcap", **kwargs)


def test_fast_frames_are_byte_identical_to_the_layout_writer():
    from orchardmap.io.pcapwrite import GNSS_MAC, HOST_MAC, LIDAR_MAC, udp_frame
    from orchardmap.record.recorder import _FrameBuilder

    rng = np.random.default_rng(1)
    fb = _FrameBuilder()
    addrs = ["192.168.1.200", "255.255.255.255", "0.0.0.0", "10.255.0.1", "127.0.0.1"]
    for k in range(3000):
        src, dst = (addrs[i] for i in rng.integers(0, len(addrs), 2))
        n = int(rng.choice([0, 1, 17, 1248, 1206, 65507]))
        payload = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        sport, dport = (int(p) for p in rng.integers(0, 65536, 2))
        macs = (LIDAR_MAC, HOST_MAC) if k % 2 else (GNSS_MAC, HOST_MAC)
        ip_id = int(rng.integers(0, 70000))
        expect = udp_frame(
            payload,
            src_ip=src,
            dst_ip=dst,
            src_port=sport,
            dst_port=dport,
            src_mac=macs[0],
            dst_mac=macs[1],
            ip_id=ip_id,
        )
        assert fb.frame(payload, src, dst, sport, dport, macs[0], macs[1], ip_id) == expect
    with pytest.raises(ValueError):
        fb.frame(bytes(65508), "1.1.1.1", "2.2.2.2", 1, 2, LIDAR_MAC, HOST_MAC, 0)


def test_recorder_never_clobbers_an_earlier_drive(tmp_path):
    out = tmp_path / "drive.pcap"
    out.write_bytes(b"yesterday")
    with pytest.raises(RecorderError, match="exists"):
        Recorder(out, msop_port=free_udp_ports(1)[0], difop_port=0, bind_ip="127.0.0.1").start()
    assert out.read_bytes() == b"yesterday"
    (tmp_path / "b-0001.pcap").write_bytes(b"keep")
    (port,) = free_udp_ports(1)
    # 2 kB files: every 1248-byte packet starts a new one.
    rec = Recorder(
        tmp_path / "b.pcap", msop_port=port, difop_port=0, bind_ip="127.0.0.1", rotate_mb=0.002
    )
    rec.start()
    _, pkts = msop_packets(2)
    _send_and_wait(rec, port, pkts)
    files = rec.stop().files
    assert files == [str(tmp_path / "b.pcap"), str(tmp_path / "b-0002.pcap")]
    assert (tmp_path / "b-0001.pcap").read_bytes() == b"keep"
    assert [d.payload for f in files for d in iter_datagrams(f)] == [p.tobytes() for p in pkts]


def _send_and_wait(rec: Recorder, port: int, pkts: np.ndarray) -> None:
    """Send ``pkts`` to ``port`` on loopback; wait (up to 5 s) until the recorder counted them."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for p in pkts:
        s.sendto(p.tobytes(), ("127.0.0.1", port))
    s.close()
    deadline = time.monotonic() + 5
    while rec.msop_packets < len(pkts) and time.monotonic() < deadline:
        time.sleep(0.02)


@pytest.mark.parametrize(
    "args", [["--duration", "-1"], ["--duration", "0"], ["--status-every", "0"]],
    ids=["duration-negative", "duration-zero", "status-every"],
)
def test_cli_rejects_bad_durations_before_recording(tmp_path, args):
    from typer.testing import CliRunner

    from orchardmap.cli.app import app

    out = tmp_path / "r.pcap"
    res = CliRunner().invoke(app, ["record", "-o", str(out), "--msop-port", "9", *args])
    assert res.exit_code == 1, res.output
    assert "error:" in res.output and args[0] in res.output
    assert not out.exists()
