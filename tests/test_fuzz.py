"""Bad input, property-based: arbitrary and mutated bytes into every reader.

Each reader must either raise an :class:`~orchardmap.errors.OrchardmapError` subclass or skip
and count what it could not use — never any other exception — and the CLI never prints a
traceback.
"""

from __future__ import annotations

import gzip
import shutil
import struct
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from orchardmap.cli.app import app
from orchardmap.errors import OrchardmapError
from orchardmap.io import nmea_write as nw
from orchardmap.io.packets import ReadStats, iter_classified
from orchardmap.io.pcapwrite import PcapWriter
from orchardmap.io.scan import open_scan

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
T0 = 1_700_000_000_000_000_000


def _workdir() -> Path:
    return Path(tempfile.mkdtemp(prefix="orchardmap-fuzz-"))


_TMP = _workdir()


def _recording_bytes() -> bytes:
    from orchardmap.sensors import rs16

    path = _TMP / "base.pcap"
    n = 12
    az = (np.arange(n * 12).reshape(n, 12) * 40) % 36000
    pk = rs16.encode_msop(
        1.7e9 + np.arange(n) * 0.001332, az, np.full((n, 12, 32), 2000), np.full((n, 12, 32), 9)
    )
    with PcapWriter(path) as w:
        w.write_lidar(
            T0, rs16.encode_difop(time_s=1.7e9, vertical_deg=rs16.NOMINAL_VERTICAL_DEG), port=7788
        )
        for i, p in enumerate(pk):
            w.write_lidar(T0 + i * 1_332_000, p.tobytes())
            if i % 4 == 0:
                w.write_nmea(
                    T0 + i * 1_332_000 + 7, nw.gga(1.7e9 + i * 0.1, 48.0, 11.0, 500, 47, 4, 20, 0.6)
                )
                w.write_nmea(T0 + i * 1_332_000 + 8, nw.hdt(10.0 + i))
    return path.read_bytes()


BASE_PCAP = _recording_bytes()


def _pcapng_bytes() -> bytes:
    def block(btype: int, body: bytes) -> bytes:
        body += b"\x00" * (-len(body) % 4)
        return struct.pack("<II", btype, 12 + len(body)) + body + struct.pack("<I", 12 + len(body))

    out = [
        block(0x0A0D0D0A, struct.pack("<IHHq", 0x1A2B3C4D, 1, 0, -1)),
        block(
            1,
            struct.pack("<HHI", 1, 0, 65535)
            + struct.pack("<HH", 9, 1)
            + b"\x09\x00\x00\x00"
            + b"\x00" * 4,
        ),
    ]
    off = 24
    while off < len(BASE_PCAP):
        sec, frac, caplen, _ = struct.unpack_from("<IIII", BASE_PCAP, off)
        frame = BASE_PCAP[off + 16 : off + 16 + caplen]
        ts = sec * 1_000_000_000 + frac
        out.append(
            block(6, struct.pack("<IIIII", 0, ts >> 32, ts & 0xFFFFFFFF, caplen, caplen) + frame)
        )
        off += 16 + caplen
    return b"".join(out)


BASE_PCAPNG = _pcapng_bytes()
BASE_NMEA = (
    '# gpsd comment\n{"class":"VERSION"}\n'
    + "".join(
        f"{1.7e9 + i:.3f} "
        + nw.gga(1.7e9 + i, 48.0, 11.0, 500, 47, 4, 20, 0.6)
        + nw.rmc(1.7e9 + i, 48.0, 11.0, 1.0, 90.0)
        + nw.hdt(5.0 * i)
        + nw.tra(1.7e9 + i, 5.0 * i, 1.0, -1.0, 4, 20, 1.0, 0)
        for i in range(6)
    )
).encode()


@st.composite
def mutated(draw, base: bytes):
    """``base`` with a few random edits: byte flips, cuts, insertions, a truncation."""
    data = bytearray(base)
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "flip", "set", "delete", "insert", "truncate"]))
        if not data:
            break
        pos = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            data[pos] = draw(st.integers(0, 255))
        elif op == "delete":
            del data[pos : pos + draw(st.integers(1, 64))]
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=64))
        else:
            del data[pos:]
    return bytes(data)


def _consume(path: Path) -> None:
    """Every reader over ``path``; only OrchardmapError may escape."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            stats = ReadStats()
            for _kind, d in iter_classified(path, stats=stats):
                assert isinstance(d.payload, bytes)
            assert stats.datagrams == sum(stats.by_port.values())
        except OrchardmapError:
            pass
        try:
            scan = open_scan(path)
            s = scan.summary(decode=True)
            assert isinstance(s["problems"], list)
            scan.read_track()
        except OrchardmapError:
            pass


def _write(name: str, data: bytes) -> Path:
    p = _TMP / name
    p.write_bytes(data)
    return p


@settings(max_examples=120, **SETTINGS)
@given(mutated(BASE_PCAP))
def test_mutated_pcap(data):
    _consume(_write("m.pcap", data))


@settings(max_examples=40, **SETTINGS)
@given(mutated(gzip.compress(BASE_PCAP, mtime=0)))
def test_mutated_gzip_pcap(data):
    _consume(_write("m.pcap.gz", data))


@settings(max_examples=60, **SETTINGS)
@given(
    st.sampled_from(
        [b"\xd4\xc3\xb2\xa1", b"\xa1\xb2\xc3\xd4", b"\x4d\x3c\xb2\xa1", b"\xa1\xb2\x3c\x4d"]
    ),
    st.binary(max_size=600),
)
def test_arbitrary_bytes_after_pcap_magic(magic, data):
    _consume(_write("a.pcap", magic + data))


@settings(max_examples=80, **SETTINGS)
@given(mutated(BASE_PCAPNG))
def test_mutated_pcapng(data):
    _consume(_write("m.pcapng", data))


@settings(max_examples=60, **SETTINGS)
@given(st.binary(max_size=400))
def test_arbitrary_bytes_after_pcapng_magic(data):
    _consume(_write("a.pcapng", b"\x0a\x0d\x0d\x0a" + data))


@settings(max_examples=60, **SETTINGS)
@given(st.binary(max_size=300))
def test_arbitrary_files(data):
    _consume(_write("any.bin", data))


@settings(max_examples=80, **SETTINGS)
@given(mutated(BASE_NMEA))
def test_mutated_nmea_log(data):
    _consume(_write("m.nmea", data))


# ---- ROS 2 bags --------------------------------------------------------------------------------


def _tiny_bag(raw_messages) -> Path:
    from rosbags.rosbag2 import Writer

    from orchardmap.io.rosbag import typestore

    bag = Path(tempfile.mkdtemp(dir=_TMP)) / "bag"
    store = typestore()
    with Writer(bag, version=9) as w:
        conns = {
            t: w.add_connection(f"/t{i}", t, typestore=store)
            for i, t in enumerate(
                [
                    "robosense_msgs/msg/RobosenseScan",
                    "rslidar_msg/msg/RslidarPacket",
                    "nmea_msgs/msg/Sentence",
                    "velodyne_msgs/msg/VelodyneScan",
                    "rslidar_msgs/msg/RslidarScan",
                ]
            )
        }
        for k, (msgtype, raw) in enumerate(raw_messages):
            w.write(conns[msgtype], T0 + k, raw)
    return bag


_MSGTYPES = [
    "robosense_msgs/msg/RobosenseScan",
    "rslidar_msg/msg/RslidarPacket",
    "nmea_msgs/msg/Sentence",
    "velodyne_msgs/msg/VelodyneScan",
    "rslidar_msgs/msg/RslidarScan",
]


@settings(max_examples=15, **SETTINGS)
@given(st.lists(st.tuples(st.sampled_from(_MSGTYPES), st.binary(max_size=200)), max_size=6))
def test_bag_with_garbage_messages(messages):
    bag = _tiny_bag(messages)
    stats = ReadStats()
    got = list(iter_classified(bag, stats=stats))
    # garbage CDR is skipped and counted, never raised; what does decode lands on a known port
    assert stats.problems.get("bad_message", 0) <= len(messages)
    assert {d.dst_port for _, d in got} <= {6699, 7788, 2368, 10110}
    assert len(got) == sum(stats.by_port.values()) == stats.datagrams
    _consume(bag)
    shutil.rmtree(bag.parent, ignore_errors=True)


def _nebula_sample() -> bytes:
    from orchardmap.io.rosbag import typestore

    store = typestore()
    T = store.types
    pk = T["robosense_msgs/msg/RobosensePacket"]
    buf = np.zeros(1500, np.uint8)
    buf[:8] = np.frombuffer(bytes.fromhex("55aa055a00000000"), np.uint8)
    msg = T["robosense_msgs/msg/RobosenseScan"](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="r"
        ),
        packets=[
            pk(
                stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2),
                is_difop=0,
                data=buf,
                size=1248,
            )
        ]
        * 2,
    )
    return bytes(store.serialize_cdr(msg, "robosense_msgs/msg/RobosenseScan"))


_SCAN_CDR = _nebula_sample()


@settings(max_examples=15, **SETTINGS)
@given(mutated(_SCAN_CDR))
def test_bag_with_mutated_scan_messages(raw):
    bag = _tiny_bag([("robosense_msgs/msg/RobosenseScan", raw)])
    _consume(bag)
    shutil.rmtree(bag.parent, ignore_errors=True)


_BAG_FOR_FILES = _tiny_bag([("nmea_msgs/msg/Sentence", b"")])


@settings(max_examples=25, **SETTINGS)
@given(st.sampled_from(["db3", "metadata.yaml"]), st.data())
def test_mutated_bag_files(which, data):
    folder = Path(tempfile.mkdtemp(dir=_TMP)) / "bag"
    shutil.copytree(_BAG_FOR_FILES, folder)
    target = next(folder.glob("*.db3")) if which == "db3" else folder / "metadata.yaml"
    target.write_bytes(data.draw(mutated(target.read_bytes())))
    _consume(folder)
    _consume(next(folder.glob("*.db3"), folder))
    shutil.rmtree(folder.parent, ignore_errors=True)


# ---- decoders ----------------------------------------------------------------------------------


def _decoder_factories():
    import orchardmap.sensors as sensors

    if hasattr(sensors, "make_decoder"):
        return [lambda s=s: sensors.make_decoder(s) for s in ("rs16", "helios16p", "vlp16")]
    from orchardmap.sensors.rs16 import Rs16Decoder

    out = [Rs16Decoder]
    try:
        from orchardmap.sensors.helios16p import Helios16PDecoder

        out.append(Helios16PDecoder)
    except ImportError:
        pass
    return out


def _sample_packets() -> list[bytes]:
    off, out = 24, []
    while off < len(BASE_PCAP):
        caplen = struct.unpack_from("<I", BASE_PCAP, off + 8)[0]
        out.append(BASE_PCAP[off + 16 + 42 : off + 16 + caplen])
        off += 16 + caplen
    return [p for p in out if len(p) == 1248]


_PACKETS = _sample_packets()
_VLP = b"".join(b"\xff\xee" + bytes([i]) * 98 for i in range(12)) + b"\x00\x00\x00\x00\x37\x22"


@settings(max_examples=60, **SETTINGS)
@given(
    st.lists(
        st.one_of(
            st.binary(max_size=1300),
            mutated(_PACKETS[0]),
            mutated(_PACKETS[3]),
            mutated(_VLP),
            st.sampled_from(_PACKETS + [_VLP]),
        ),
        min_size=1,
        max_size=12,
    ),
    st.floats(allow_nan=True, allow_infinity=True),
)
def test_decoders_feed_anything(packets, t):
    from orchardmap.points import POINT_DTYPE

    for factory in _decoder_factories():
        try:
            dec = factory()
        except OrchardmapError:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            frames = []
            for i, p in enumerate(packets):
                try:
                    frames += dec.feed(1.7e9 + i * 0.001 if i % 2 else t, p)
                except OrchardmapError:
                    pass
            frames += dec.finish()
        assert all(f.dtype == POINT_DTYPE for f in frames)


# ---- the command line --------------------------------------------------------------------------

runner = CliRunner()


@settings(max_examples=50, **SETTINGS)
@given(
    st.one_of(
        mutated(BASE_PCAP), mutated(BASE_PCAPNG), mutated(BASE_NMEA), st.binary(max_size=200)
    ),
    st.sampled_from(["info", "decode"]),
    st.sampled_from([".pcap", ".pcapng", ".nmea", ".parquet", ".laz", ".csv", ""]),
)
def test_cli_never_shows_a_traceback(data, command, suffix):
    path = _write("cli" + suffix, data)
    args = (
        ["info", str(path), "--json"]
        if command == "info"
        else ["decode", str(path), "-o", str(_TMP / "o.parquet")]
    )
    r = runner.invoke(app, args)
    assert r.exit_code in (0, 1), r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "Traceback" not in r.output


def teardown_module(module):
    shutil.rmtree(_TMP, ignore_errors=True)


if __name__ == "__main__":  # pragma: no cover
    pytest.main([__file__, "-q"])
