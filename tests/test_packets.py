"""Packet sources: pcap/pcapng in every byte order, resolution and link type; classification;
truncation; cross-checks against dpkt on the real captures."""

from __future__ import annotations

import io
import struct
import warnings

import dpkt
import pytest

from orchardmap.errors import OrchardmapError, PcapError, UnknownFormatError
from orchardmap.io.packets import (
    RS16_MSOP_ID,
    RS_DIFOP_ID,
    Datagram,
    ReadStats,
    classify,
    detect_container,
    iter_classified,
    iter_datagrams,
)
from orchardmap.io.pcapwrite import PcapWriter, udp_frame

T0 = 1_700_000_000_123_456_789

MSOP = RS16_MSOP_ID + bytes(range(256)) * 4 + bytes(1248 - 8 - 1024)
HELIOS = bytes.fromhex("55aa055a") + bytes(1244)
DIFOP = RS_DIFOP_ID + bytes(1240)
VLP = b"".join(b"\xff\xee" + bytes([i]) * 98 for i in range(12)) + bytes(6)
VLP_POS = bytes(512)
NMEA = b"$GNHDT,244.17,T*1C\r\n"


def ip_udp(
    payload: bytes, sport: int, dport: int, src="192.168.1.200", dst="192.168.1.102"
) -> bytes:
    """An IPv4/UDP packet (no link header)."""
    return udp_frame(payload, src_ip=src, dst_ip=dst, src_port=sport, dst_port=dport)[14:]


def ipv4_other(proto: int, body: bytes = b"\x00" * 20, frag: int = 0x4000) -> bytes:
    tot = 20 + len(body)
    return (
        struct.pack(
            "!BBHHHBBH4s4s",
            0x45,
            0,
            tot,
            1,
            frag,
            64,
            proto,
            0,
            bytes([10, 0, 0, 1]),
            bytes([10, 0, 0, 2]),
        )
        + body
    )


def ethernet(ip: bytes, ethertype: int = 0x0800, vlan: int = 0) -> bytes:
    head = b"\x02\x00\x00\x00\xa0\x01" + b"\x40\xec\xfa\x00\x00\x01"
    tags = b"".join(struct.pack("!HH", 0x8100, 7) for _ in range(vlan))
    return head + tags + struct.pack("!H", ethertype) + ip


def link_wrap(linktype: int, ip: bytes) -> bytes:
    if linktype == 1:
        return ethernet(ip)
    if linktype == 113:  # SLL: type, arphrd, addr len, addr[8], protocol
        return struct.pack("!HHH8sH", 0, 1, 6, b"\x40\xec\xfa\x00\x00\x01\x00\x00", 0x0800) + ip
    if linktype == 276:  # SLL2: protocol, reserved, ifindex, arphrd, pkttype, addr len, addr[8]
        return (
            struct.pack("!HHIHBB8s", 0x0800, 0, 2, 1, 0, 6, b"\x40\xec\xfa\x00\x00\x01\x00\x00")
            + ip
        )
    if linktype in (0, 108):  # loopback: AF_INET as a 4-byte word
        return struct.pack("<I" if linktype == 0 else "!I", 2) + ip
    return ip  # raw IP


def classic_pcap(records, *, order="<", nano=True, linktype=1) -> bytes:
    magic = 0xA1B23C4D if nano else 0xA1B2C3D4
    out = [struct.pack(order + "IHHiIII", magic, 2, 4, 0, 0, 65535, linktype)]
    for t_ns, frame in records:
        sec, ns = divmod(t_ns, 1_000_000_000)
        frac = ns if nano else ns // 1000
        out.append(struct.pack(order + "IIII", sec, frac, len(frame), len(frame)) + frame)
    return b"".join(out)


def pcapng_block(order: str, btype: int, body: bytes) -> bytes:
    body = body + b"\x00" * (-len(body) % 4)
    n = 12 + len(body)
    return struct.pack(order + "II", btype, n) + body + struct.pack(order + "I", n)


def pcapng_file(order: str, interfaces, packets) -> bytes:
    """interfaces: [(linktype, tsresol byte or None)], packets: [(iface, ts_units, frame)]."""
    shb = pcapng_block(order, 0x0A0D0D0A, struct.pack(order + "IHHq", 0x1A2B3C4D, 1, 0, -1))
    out = [shb]
    for linktype, tsresol in interfaces:
        opts = b""
        if tsresol is not None:
            opts = (
                struct.pack(order + "HH", 9, 1)
                + bytes([tsresol, 0, 0, 0])
                + struct.pack(order + "HH", 0, 0)
            )
        out.append(pcapng_block(order, 1, struct.pack(order + "HHI", linktype, 0, 65535) + opts))
    out.append(pcapng_block(order, 4, b"\x00" * 8))  # a name-resolution block, to be skipped
    for iface, ts, frame in packets:
        body = (
            struct.pack(order + "IIIII", iface, ts >> 32, ts & 0xFFFFFFFF, len(frame), len(frame))
            + frame
        )
        out.append(pcapng_block(order, 6, body))
    return b"".join(out)


def write(tmp_path, name, data: bytes):
    p = tmp_path / name
    p.write_bytes(data)
    return p


# ------------------------------------------------------------------------------------------


def test_recording_layout_kinds_times_and_stray(tmp_path):
    path = tmp_path / "rec.pcap"
    with PcapWriter(path) as w:
        w.write_lidar(T0, DIFOP, port=7788)
        w.write_lidar(T0 + 1, MSOP)
        w.write_nmea(T0 + 2, NMEA)
        w.write_frame(T0 + 3, ethernet(b"\x00" * 28, ethertype=0x0806))  # ARP
        w.write_frame(T0 + 4, ethernet(ipv4_other(6)))  # TCP
        w.write_frame(T0 + 5, ethernet(b"\x60" + b"\x00" * 39, ethertype=0x86DD))  # IPv6
        w.write_frame(T0 + 6, ethernet(ipv4_other(17, b"\x00" * 16, frag=0x2000)))  # first fragment
        w.write_udp(
            T0 + 7,
            VLP_POS,
            src_ip="192.168.1.201",
            dst_ip="255.255.255.255",
            src_port=8308,
            dst_port=8308,
        )
        w.write_udp(
            T0 + 8, b"hello", src_ip="10.0.0.9", dst_ip="10.0.0.1", src_port=5353, dst_port=5353
        )
        w.write_lidar(T0 + 9, HELIOS)
        w.write_udp(
            T0 + 10,
            VLP,
            src_ip="192.168.1.201",
            dst_ip="255.255.255.255",
            src_port=2368,
            dst_port=2368,
        )
    stats = ReadStats()
    got = list(iter_classified(path, stats=stats))
    assert [k for k, _ in got] == [
        "rs_difop",
        "rs16_msop",
        "nmea",
        "vlp16_position",
        "stray",
        "helios_msop",
        "vlp16_data",
    ]
    assert [d.time_ns for _, d in got] == [T0, T0 + 1, T0 + 2, T0 + 7, T0 + 8, T0 + 9, T0 + 10]
    d = got[1][1]
    assert d == Datagram(T0 + 1, "192.168.1.200", "192.168.1.102", 6699, 6699, MSOP)
    assert d.time_s == pytest.approx(1_700_000_000.123456789, abs=1e-6)
    assert got[2][1].payload == NMEA
    assert stats.records == 11 and stats.datagrams == 7
    assert stats.stray == {"arp": 1, "tcp": 1, "ipv6": 1, "ip_fragment": 1, "udp": 1}
    assert stats.by_port == {7788: 1, 6699: 2, 10110: 1, 8308: 1, 5353: 1, 2368: 1}
    assert stats.first_time_ns == T0 and stats.last_time_ns == T0 + 10
    assert stats.problems == {} and stats.truncated_at is None
    # plain iter_datagrams counts the same kinds
    plain = ReadStats()
    assert len(list(iter_datagrams(path, stats=plain))) == 7
    assert plain.by_kind == stats.by_kind and plain.stray == stats.stray


LINKTYPES = [1, 113, 276, 101, 12, 14, 228, 0, 108]


@pytest.mark.parametrize("linktype", LINKTYPES, ids=lambda v: f"dlt{v}")
@pytest.mark.parametrize("order", ["<", ">"], ids=["le", "be"])
@pytest.mark.parametrize("nano", [True, False], ids=["ns", "us"])
def test_classic_pcap_variants(tmp_path, linktype, order, nano):
    payloads = [MSOP, DIFOP, NMEA, VLP]
    times = [T0 + i * 1_332_000 for i in range(4)]
    recs = [
        (t, link_wrap(linktype, ip_udp(p, 6699 + i, 6699 + i)))
        for i, (t, p) in enumerate(zip(times, payloads, strict=True))
    ]
    path = write(tmp_path, "v.pcap", classic_pcap(recs, order=order, nano=nano, linktype=linktype))
    assert detect_container(path) == "pcap"
    got = list(iter_datagrams(path))
    assert [d.payload for d in got] == payloads
    assert [d.dst_port for d in got] == [6699, 6700, 6701, 6702]
    want = times if nano else [t // 1000 * 1000 for t in times]
    assert [d.time_ns for d in got] == want


def test_ethernet_vlan_tags(tmp_path):
    recs = [
        (T0, ethernet(ip_udp(MSOP, 6699, 6699), vlan=1)),
        (T0 + 5, ethernet(ip_udp(NMEA, 10110, 10110), vlan=2)),
    ]
    got = list(iter_datagrams(write(tmp_path, "vlan.pcap", classic_pcap(recs))))
    assert [(d.payload, d.time_ns) for d in got] == [(MSOP, T0), (NMEA, T0 + 5)]


def test_pcap_fcs_flag_strips_trailing_checksum(tmp_path):
    # link-type word with the FCS-present bit and a 4-byte FCS (pcap spec: F bit, 2 FCS words)
    lt = 1 | 0x04000000 | (2 << 28)
    recs = [(T0, ethernet(ip_udp(NMEA, 10110, 10110)) + b"\xde\xad\xbe\xef")]
    got = list(iter_datagrams(write(tmp_path, "fcs.pcap", classic_pcap(recs, linktype=lt))))
    assert [d.payload for d in got] == [NMEA]


def test_pcapng_two_interfaces_both_byte_orders(tmp_path):
    for order in "<>":
        ip1, ip2 = ip_udp(MSOP, 6699, 6699), ip_udp(NMEA, 10110, 10110)
        data = pcapng_file(
            order,
            [(1, 9), (276, None), (101, 0x80 | 20)],  # ns, default µs, 2^-20 s
            [
                (0, T0, ethernet(ip1)),
                (1, (T0 + 5000) // 1000, link_wrap(276, ip2)),
                (2, (T0 // 1_000_000_000) << 20 | 1 << 19, ip1),
            ],
        )
        path = write(tmp_path, f"x{order == '<'}.pcapng", data)
        assert detect_container(path) == "pcapng"
        stats = ReadStats()
        got = list(iter_datagrams(path, stats=stats))
        assert [d.payload for d in got] == [MSOP, NMEA, MSOP]
        assert [d.time_ns for d in got] == [
            T0,
            T0 + 5000 - 789,
            T0 // 1_000_000_000 * 1_000_000_000 + 500_000_000,
        ]
        assert stats.records == 3 and stats.container == "pcapng"
        assert stats.link_types == {"Ethernet": 1, "Linux cooked v2 (SLL2)": 1, "raw IP": 1}


def test_pcapng_written_by_dpkt(tmp_path):
    buf = io.BytesIO()
    w = dpkt.pcapng.Writer(buf)
    frames = [ethernet(ip_udp(p, 6699, 6699)) for p in (MSOP, HELIOS)]
    for i, f in enumerate(frames):
        w.writepkt(f, ts=1_700_000_000.25 + i)
    path = write(tmp_path, "dpkt.pcapng", buf.getvalue())
    got = list(iter_datagrams(path))
    assert [d.payload for d in got] == [MSOP, HELIOS]
    assert [d.time_ns for d in got] == [1_700_000_000_250_000_000, 1_700_000_001_250_000_000]


@pytest.mark.parametrize(
    "name",
    [
        "vlp16-rust-lidar-utils/velodyne_vlp16.pcap",
        "robosense-helios16p-nebula/helios_from_nebula_bag.DERIVED.pcap",
    ],
    ids=["vlp16", "helios"],
)
def test_real_captures_agree_with_dpkt(real_data, name):
    path = real_data / name
    ours = list(iter_datagrams(path))
    ref = []
    with open(path, "rb") as f:
        for ts, frame in dpkt.pcap.UniversalReader(f):
            eth = dpkt.ethernet.Ethernet(frame)
            udp = eth.data.data
            ref.append((round(float(ts) * 1e6), udp.sport, udp.dport, bytes(udp.data)))
    assert len(ours) == len(ref)
    assert [(d.time_ns // 1000, d.src_port, d.dst_port, d.payload) for d in ours] == ref


def test_real_counts(real_data):
    stats = ReadStats()
    kinds = [
        k
        for k, _ in iter_classified(
            real_data / "vlp16-rust-lidar-utils/velodyne_vlp16.pcap", stats=stats
        )
    ]
    assert kinds.count("vlp16_data") == 84 and kinds.count("vlp16_position") == 16
    assert stats.by_port == {2368: 84, 8308: 16}
    # VLP-16 position packets claim an IP length of 1234 in a 554-byte frame
    assert stats.problems == {"ip_length_exceeds_frame": 16}
    stats = ReadStats()
    kinds = [
        k
        for k, _ in iter_classified(
            real_data / "robosense-helios16p-nebula/helios_from_nebula_bag.DERIVED.pcap",
            stats=stats,
        )
    ]
    assert stats.by_kind == {"helios_msop": 750, "rs_difop": 1}
    assert (stats.last_time_ns - stats.first_time_ns) == 1691031767180811000 - 1691031766681512000


def _record_offsets(data: bytes) -> list[int]:
    offs, o = [], 24
    while o < len(data):
        offs.append(o)
        o += 16 + struct.unpack_from("<I", data, o + 8)[0]
    return offs


@pytest.mark.parametrize(
    "cut_into", [0, 7, 16, 500], ids=["at_record", "in_header", "after_header", "in_payload"]
)
def test_truncated_pcap_keeps_every_complete_packet(tmp_path, cut_into):
    payloads = [MSOP, NMEA, DIFOP, MSOP]
    data = classic_pcap([(T0 + i, ethernet(ip_udp(p, 6699, 6699))) for i, p in enumerate(payloads)])
    last = _record_offsets(data)[-1]
    cut = last + cut_into
    path = write(tmp_path, "cut.pcap", data[:cut])
    stats = ReadStats()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = list(iter_datagrams(path, stats=stats))
    assert [d.payload for d in got] == payloads[:3]
    if cut_into == 0:
        assert not caught and stats.truncated_at is None
    else:
        assert stats.truncated_at == last and stats.problems["truncated"] == 1
        assert len(caught) == 1 and f"byte offset {last}" in str(caught[0].message)


def test_truncated_pcapng(tmp_path):
    data = pcapng_file(
        "<",
        [(1, 9)],
        [(0, T0 + i, ethernet(ip_udp(p, 6699, 6699))) for i, p in enumerate([MSOP, NMEA])],
    )
    last_len = struct.unpack_from("<I", data, len(data) - 4)[0]
    start = len(data) - last_len
    path = write(tmp_path, "cut.pcapng", data[:-10])
    stats = ReadStats()
    with pytest.warns(UserWarning, match=f"byte offset {start}"):
        got = list(iter_datagrams(path, stats=stats))
    assert [d.payload for d in got] == [MSOP] and stats.truncated_at == start


def test_corrupt_record_length_stops_with_warning(tmp_path):
    data = bytearray(
        classic_pcap(
            [(T0, ethernet(ip_udp(MSOP, 6699, 6699))), (T0 + 1, ethernet(ip_udp(NMEA, 1, 2)))]
        )
    )
    second = _record_offsets(bytes(data))[1]
    data[second + 8 : second + 12] = struct.pack("<I", 0x7FFFFFFF)
    stats = ReadStats()
    with pytest.warns(UserWarning, match=f"byte offset {second}"):
        got = list(iter_datagrams(write(tmp_path, "bad.pcap", bytes(data)), stats=stats))
    assert [d.payload for d in got] == [MSOP] and stats.problems["corrupt_record"] == 1


def test_damaged_ip_and_udp_headers_are_counted(tmp_path):
    good = ip_udp(NMEA, 10110, 10110)
    bad_udp_len = bytearray(good)
    bad_udp_len[24:26] = struct.pack("!H", 5000)
    recs = [
        (T0, ethernet(b"\x45\x00")),
        (T0 + 1, ethernet(bytes(bad_udp_len))),
        (T0 + 2, ethernet(b"\x75" + good[1:])),
        (T0 + 3, b"\x00" * 6),
        (T0 + 4, ethernet(good)),
    ]
    stats = ReadStats()
    got = list(iter_datagrams(write(tmp_path, "d.pcap", classic_pcap(recs)), stats=stats))
    assert [d.payload for d in got] == [NMEA]
    assert stats.problems == {
        "short_ip_header": 1,
        "bad_udp_length": 1,
        "bad_ip_header": 1,
        "short_frame": 1,
    }


def test_classify_rules():
    def c(payload, port=6699):
        return classify(Datagram(0, "a", "b", port, port, payload))

    assert c(MSOP) == "rs16_msop" and c(HELIOS) == "helios_msop" and c(DIFOP) == "rs_difop"
    assert c(MSOP[:-1]) == "stray" and c(bytes(1248)) == "stray"
    assert c(VLP, 2368) == "vlp16_data" and c(b"\x00" + VLP[1:]) == "stray"
    assert c(VLP_POS, 8308) == "vlp16_position" and c(VLP_POS, 9999) == "stray"
    assert c(NMEA, 10110) == "nmea" and c(b"$\xff\xfe junk\r\n", 10110) == "stray"


def test_bad_files_raise_project_errors(tmp_path):
    with pytest.raises(UnknownFormatError):
        list(iter_datagrams(write(tmp_path, "junk.bin", b"hello world, not a capture")))
    with pytest.raises(UnknownFormatError):
        list(iter_datagrams(tmp_path / "missing.pcap"))
    with pytest.raises(PcapError, match="link type 147"):
        list(iter_datagrams(write(tmp_path, "lt.pcap", classic_pcap([], linktype=147))))
    with pytest.raises(PcapError, match="global header"):
        list(
            iter_datagrams(
                write(tmp_path, "short.pcap", struct.pack("<I", 0xA1B2C3D4) + b"\x00" * 4)
            )
        )
    with pytest.raises(OrchardmapError):
        list(iter_datagrams(write(tmp_path, "ng.pcapng", b"\x0a\x0d\x0d\x0a" + b"\xff" * 40)))


def test_memory_stays_flat(tmp_path, monkeypatch):
    import tracemalloc

    import orchardmap.io.packets as packets

    monkeypatch.setattr(packets, "_CHUNK", 1 << 16)
    path = tmp_path / "big.pcap"
    with PcapWriter(path) as w:
        for i in range(6000):
            w.write_lidar(T0 + i * 1_332_000, MSOP)
    assert path.stat().st_size > 7_000_000
    tracemalloc.start()
    n = sum(1 for _ in iter_datagrams(path))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert n == 6000
    assert peak < 1_000_000  # a few 64 KiB chunks, not the 7.9 MB file


def test_damaged_record_mid_file_is_skipped_and_reading_goes_on(tmp_path):
    payloads = [MSOP, NMEA, DIFOP, NMEA, MSOP]
    data = bytearray(
        classic_pcap([(T0 + i, ethernet(ip_udp(p, 6699, 6699))) for i, p in enumerate(payloads)])
    )
    offs = _record_offsets(bytes(data))
    data[offs[1] + 8 : offs[1] + 12] = struct.pack("<I", 0x7FFFFFFF)
    stats = ReadStats()
    with pytest.warns(
        UserWarning, match=f"byte offset {offs[1]}; skipped {offs[2] - offs[1]} bytes"
    ):
        got = list(iter_datagrams(write(tmp_path, "mid.pcap", bytes(data)), stats=stats))
    assert [d.payload for d in got] == [MSOP, DIFOP, NMEA, MSOP]
    assert [d.time_ns for d in got] == [T0, T0 + 2, T0 + 3, T0 + 4]
    assert stats.problems["resync"] == 1 and stats.problems["skipped_bytes"] == offs[2] - offs[1]
    assert stats.truncated_at is None


@pytest.mark.parametrize("where", ["length", "trailer"])
def test_damaged_pcapng_block_is_skipped(tmp_path, where):
    payloads = [MSOP, NMEA, DIFOP, MSOP]
    frames = [(0, T0 + i, ethernet(ip_udp(p, 6699, 6699))) for i, p in enumerate(payloads)]
    data = bytearray(pcapng_file("<", [(1, 9)], frames))
    # find the second packet block (type 6) and damage it
    off, seen = 0, 0
    while True:
        btype, blen = struct.unpack_from("<II", data, off)
        if btype == 6:
            seen += 1
            if seen == 2:
                break
        off += blen
    if where == "length":
        data[off + 4 : off + 8] = struct.pack("<I", 0xFFFFFFF0)
    else:
        data[off + blen - 4 : off + blen] = struct.pack("<I", blen + 4)
    stats = ReadStats()
    with pytest.warns(UserWarning, match=f"byte offset {off}; skipped {blen} bytes"):
        got = list(iter_datagrams(write(tmp_path, "mid.pcapng", bytes(data)), stats=stats))
    assert [d.payload for d in got] == [MSOP, DIFOP, MSOP]
    assert stats.problems["resync"] == 1


def test_damaged_length_pointing_past_the_end_is_not_mistaken_for_truncation(tmp_path):
    payloads = [MSOP, NMEA, DIFOP, NMEA]
    data = bytearray(
        classic_pcap([(T0 + i, ethernet(ip_udp(p, 6699, 6699))) for i, p in enumerate(payloads)])
    )
    offs = _record_offsets(bytes(data))
    data[offs[1] + 8 : offs[1] + 12] = struct.pack("<I", 200_000)  # plausible, but past the end
    stats = ReadStats()
    with pytest.warns(UserWarning, match=f"byte offset {offs[1]}; skipped"):
        got = list(iter_datagrams(write(tmp_path, "len.pcap", bytes(data)), stats=stats))
    assert [d.payload for d in got] == [MSOP, DIFOP, NMEA]
    assert stats.truncated_at is None and stats.problems["resync"] == 1


def test_gzip_compressed_captures(tmp_path):
    import gzip

    payloads = [MSOP, NMEA, DIFOP, NMEA]
    raw = classic_pcap([(T0 + i, ethernet(ip_udp(p, 6699, 6699))) for i, p in enumerate(payloads)])
    path = write(tmp_path, "rec.pcap.gz", gzip.compress(raw))
    assert detect_container(path) == "pcap"
    stats = ReadStats()
    assert [d.payload for d in iter_datagrams(path, stats=stats)] == payloads
    assert stats.container == "pcap.gz"
    ng = pcapng_file("<", [(1, 9)], [(0, T0, ethernet(ip_udp(MSOP, 6699, 6699)))])
    assert [
        d.payload for d in iter_datagrams(write(tmp_path, "x.pcapng.gz", gzip.compress(ng)))
    ] == [MSOP]
    # a cut-off gzip stream: every record decompressed before the cut is kept, with warnings
    big = classic_pcap(
        [
            (T0 + i, ethernet(ip_udp(MSOP[:-8] + i.to_bytes(8, "big"), 6699, 6699)))
            for i in range(3000)
        ]
    )
    packed = gzip.compress(big)
    cut = write(tmp_path, "cut.pcap.gz", packed[: len(packed) // 2])
    stats = ReadStats()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = list(iter_datagrams(cut, stats=stats))
    assert 1000 < len(got) < 3000
    assert [int.from_bytes(d.payload[-8:], "big") for d in got] == list(range(len(got)))
    assert stats.problems["gzip_damaged"] == 1
    assert any("gzip stream damaged" in str(w.message) for w in caught)
    with pytest.raises(UnknownFormatError, match="gzip"):
        detect_container(write(tmp_path, "text.gz", gzip.compress(b"hello")))


def test_mapped_recording_resident_pages_stay_few(tmp_path):
    # the walk hands the mapped file's pages back as it goes: whether the file is in the
    # page cache in small pages (just written) or in large folios (read from the disk, mapped
    # 2 MiB a fault), its resident part stays within a few MB however long the file
    import os
    import sys

    from orchardmap.io import packets
    from orchardmap.io.packets import ReadStats, _iter_raw

    if not sys.platform.startswith("linux") or not hasattr(os, "posix_fadvise"):
        pytest.skip("resident pages of a mapping are read from /proc/self/smaps")
    path = tmp_path / "long.pcap"
    with PcapWriter(path) as w:
        for i in range(40_000):  # 51 MB, an NMEA sentence every 100 records as in a drive
            w.write_lidar(T0 + i * 1_332_000, MSOP)
            if i % 100 == 99:
                w.write_nmea(T0 + i * 1_332_000 + 1000, NMEA)
            if i % 750 == 749:  # a DIFOP a second ends a run of data records
                w.write_lidar(T0 + i * 1_332_000 + 2000, DIFOP, port=7788)
    os.utime(path, (1e9, 1e9))  # a settled recording: mapped, not read

    def resident_mb() -> float:
        kb, here = 0, False
        with open("/proc/self/smaps") as f:
            for line in f:
                if line[0] in "0123456789abcdef" and " " in line and "-" in line.split()[0]:
                    here = line.rstrip().endswith(str(path))
                elif here and line.startswith("Rss:"):
                    kb += int(line.split()[1])
        return kb / 1024

    for evict in (False, True):
        if evict:  # read from the disk: large folios where the file system has them
            fd = os.open(path, os.O_RDONLY)
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            os.close(fd)
        most = n = 0
        for i, d in enumerate(_iter_raw(path, ReadStats(), runs=True)):
            n += len(d) if hasattr(d, "payloads") else 1
            if i % 4 == 0:
                most = max(most, resident_mb())
        assert n == 40_453
        # what is walked since the last hand-back, and up to a 2 MiB folio mapped whole on
        # either side of it: 4.0 MB measured (ext4) both ways, 4.9 MB just written when the
        # pages went back every 4 MiB
        assert 0 < most <= packets._RELEASE_BYTES / 2**20 + 4.0 + 0.5, (evict, most)
    assert packets._RELEASE_BYTES <= 1 << 20
