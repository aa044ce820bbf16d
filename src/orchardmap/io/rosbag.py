"""ROS 2 bags as packet sources, read with ``rosbags`` (no ROS install needed).

Topics understood, by message type (the definitions are registered from the text below when a bag
does not carry its own, as the sqlite bags of ROS 2 Humble and older do not):

============================================ ================================================
``robosense_msgs/msg/RobosenseScan``          nebula's RoboSense scans: a list of packets, each
                                              with its own stamp and a fixed 1500-byte buffer
                                              of which the first ``size`` bytes are the datagram
``rslidar_msg/msg/RslidarPacket``             rslidar_sdk (ROS 2): one packet per message
``rslidar_msgs/msg/RslidarScan``              the older RoboSense ROS driver's scans
``velodyne_msgs/msg/VelodyneScan``            the ROS Velodyne driver's scans
``nmea_msgs/msg/Sentence``                    one NMEA sentence per message
============================================ ================================================

Every packet becomes a :class:`~orchardmap.io.packets.Datagram` as if it had been captured in the
recording layout: RoboSense MSOP to port 6699, DIFOP to 7788, Velodyne data to 2368, NMEA to
10110, with the packet's own stamp as ``time_ns`` (the bag's receive time when the stamp is zero).
The first LiDAR topic's packets come from 192.168.1.200, each further LiDAR topic's from an
address of its own (192.168.1.211, .212 …), NMEA from 192.168.1.201.
"""

from __future__ import annotations

import logging
import os
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from orchardmap.errors import RosbagError
from orchardmap.io.packets import (
    DIFOP_PORT,
    MSOP_PORT,
    NMEA_PORT,
    RS_DIFOP_ID,
    VLP16_DATA_PORT,
    Datagram,
    ReadStats,
)
from orchardmap.io.pcapwrite import GNSS_IP, HOST_IP, LIDAR_IP

log = logging.getLogger(__name__)

MESSAGE_DEFINITIONS: dict[str, str] = {
    "robosense_msgs/msg/RobosensePacket": (
        "builtin_interfaces/Time stamp\nuint8 is_difop\nuint8[1500] data\nuint32 size\n"
    ),
    "robosense_msgs/msg/RobosenseScan": (
        "std_msgs/Header header\nrobosense_msgs/RobosensePacket[] packets\n"
    ),
    "rslidar_msg/msg/RslidarPacket": (
        "std_msgs/Header header\nuint8 is_difop\nuint8 is_frame_begin\nuint8[] data\n"
    ),
    "rslidar_msgs/msg/RslidarPacket": "builtin_interfaces/Time stamp\nuint8[1248] data\n",
    "rslidar_msgs/msg/RslidarScan": (
        "std_msgs/Header header\nrslidar_msgs/RslidarPacket[] packets\n"
    ),
    "velodyne_msgs/msg/VelodynePacket": "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    "velodyne_msgs/msg/VelodyneScan": (
        "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n"
    ),
    "nmea_msgs/msg/Sentence": "std_msgs/Header header\nstring sentence\n",
}
PACKET_TYPES = (
    "robosense_msgs/msg/RobosenseScan",
    "rslidar_msg/msg/RslidarPacket",
    "rslidar_msgs/msg/RslidarScan",
    "velodyne_msgs/msg/VelodyneScan",
)
NMEA_TYPES = ("nmea_msgs/msg/Sentence",)
KNOWN_TYPES = PACKET_TYPES + NMEA_TYPES


def typestore(extra: dict | None = None):
    """A rosbags typestore (ROS 2 Humble) with the packet and NMEA message types registered.

    ``extra`` (parsed definitions embedded in a bag) replaces ours for the same names. Stores
    are cached: rosbags compiles a (de)serializer per type and store on first use.
    """
    key = tuple(sorted((k, repr(v)) for k, v in (extra or {}).items()))
    cached = _STORES.get(key)
    if cached is None:
        if len(_STORES) > 16:
            _STORES.clear()
        cached = _STORES[key] = _new_typestore(extra)
    return cached


_STORES: dict = {}


def _new_typestore(extra: dict | None):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in MESSAGE_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    if extra:
        types.update(extra)
    store.register(types)
    return store


def _stamp_ns(stamp, fallback_ns: int) -> int:
    t = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return t if t > 0 else fallback_ns


def _rs_datagram(t: int, data: bytes, src_ip: str) -> Datagram:
    port = DIFOP_PORT if data.startswith(RS_DIFOP_ID) else MSOP_PORT
    return Datagram(t, src_ip, HOST_IP, port, port, data)


def _bytes(arr) -> bytes:
    return arr.tobytes() if isinstance(arr, np.ndarray) else bytes(arr)


def _message_datagrams(
    msgtype: str, msg, bag_time_ns: int, src_ip: str = LIDAR_IP
) -> Iterator[Datagram]:
    if msgtype == "robosense_msgs/msg/RobosenseScan":
        for pkt in msg.packets:
            data = _bytes(pkt.data)
            size = int(pkt.size)
            if 0 < size <= len(data):
                data = data[:size]
            yield _rs_datagram(_stamp_ns(pkt.stamp, bag_time_ns), data, src_ip)
    elif msgtype == "rslidar_msg/msg/RslidarPacket":
        yield _rs_datagram(_stamp_ns(msg.header.stamp, bag_time_ns), _bytes(msg.data), src_ip)
    elif msgtype == "rslidar_msgs/msg/RslidarScan":
        for pkt in msg.packets:
            yield _rs_datagram(_stamp_ns(pkt.stamp, bag_time_ns), _bytes(pkt.data), src_ip)
    elif msgtype == "velodyne_msgs/msg/VelodyneScan":
        for pkt in msg.packets:
            yield Datagram(
                _stamp_ns(pkt.stamp, bag_time_ns),
                src_ip,
                "255.255.255.255",
                VLP16_DATA_PORT,
                VLP16_DATA_PORT,
                _bytes(pkt.data),
            )
    elif msgtype == "nmea_msgs/msg/Sentence":
        text = msg.sentence
        data = text.encode("ascii", "replace") if isinstance(text, str) else bytes(text)
        if not data.endswith(b"\r\n"):
            data = data.rstrip(b"\r\n") + b"\r\n"
        yield Datagram(
            _stamp_ns(msg.header.stamp, bag_time_ns), GNSS_IP, HOST_IP, NMEA_PORT, NMEA_PORT, data
        )


def _bag_folder(path: Path) -> Path | None:
    """The folder holding metadata.yaml for ``path``, or None for a bare storage file."""
    if path.is_dir():
        return path if (path / "metadata.yaml").is_file() else None
    if (path.parent / "metadata.yaml").is_file():
        return path.parent
    return None


def list_topics(path: str | os.PathLike[str]) -> dict[str, dict]:
    """Topics of a bag: ``{name: {"type": msgtype, "messages": count}}``."""
    out: dict[str, dict] = {}
    for topic, msgtype, count in _iter_connections(Path(path)):
        entry = out.setdefault(topic, {"type": msgtype, "messages": 0})
        entry["messages"] += count
    return out


def _iter_connections(path: Path) -> Iterator[tuple[str, str, int]]:
    folder = _bag_folder(path)
    if folder is not None:
        from rosbags.rosbag2 import Reader

        try:
            with Reader(folder) as reader:
                for c in reader.connections:
                    yield c.topic, c.msgtype, int(c.msgcount)
        except Exception as exc:  # rosbags raises its own errors, yaml and sqlite errors
            raise RosbagError(f"{path}: cannot read ROS 2 bag ({exc})") from exc
        return
    if path.suffix == ".db3" or path.is_file():
        try:
            con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
            try:
                rows = con.execute(
                    "SELECT t.name, t.type, COUNT(m.id) FROM topics t "
                    "LEFT JOIN messages m ON m.topic_id = t.id GROUP BY t.id"
                ).fetchall()
            finally:
                con.close()
        except sqlite3.Error as exc:
            raise RosbagError(f"{path}: cannot read ROS 2 sqlite bag ({exc})") from exc
        yield from ((str(a), str(b), int(c)) for a, b, c in rows)
        return
    raise RosbagError(f"{path}: no metadata.yaml beside this bag")


def _iter_raw(path: Path, stats: ReadStats) -> Iterator[tuple[str, str, int, bytes, object]]:
    """``(topic, msgtype, bag_time_ns, rawdata, typestore)`` for every message of a known type."""
    folder = _bag_folder(path)
    if folder is not None:
        from rosbags.rosbag2 import Reader
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        try:
            reader = Reader(folder)
            reader.open()
        except Exception as exc:
            raise RosbagError(f"{path}: cannot read ROS 2 bag ({exc})") from exc
        try:
            extra: dict = {}
            for c in reader.connections:
                fmt = getattr(c.msgdef, "format", None)
                data = getattr(c.msgdef, "data", "")
                if not data or c.msgtype not in KNOWN_TYPES:
                    continue
                try:
                    if str(getattr(fmt, "name", fmt)).upper().endswith("IDL"):
                        extra.update(get_types_from_idl(data))
                    else:
                        extra.update(get_types_from_msg(data, c.msgtype))
                except Exception:
                    # our own definition of the type stands in for a damaged embedded one
                    stats.problems["bad_message_definition"] += 1
            store = typestore(extra)
            wanted = [c for c in reader.connections if c.msgtype in KNOWN_TYPES]
            for c in reader.connections:
                if c.msgtype not in KNOWN_TYPES:
                    stats.stray[f"topic {c.topic} ({c.msgtype})"] += int(c.msgcount)
            if not wanted:
                return
            for conn, t, raw in reader.messages(connections=wanted):
                yield conn.topic, conn.msgtype, int(t), raw, store
        except RosbagError:
            raise
        except Exception as exc:
            raise RosbagError(f"{path}: ROS 2 bag damaged ({exc})") from exc
        finally:
            try:
                reader.close()
            except Exception:
                pass
        return
    # A bare sqlite3 storage file: read its tables directly (their layout is stable since Foxy).
    if path.suffix == ".mcap":
        raise RosbagError(
            f"{path}: an .mcap file needs its bag folder (with metadata.yaml) beside it"
        )
    store = typestore()
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise RosbagError(f"{path}: cannot open ROS 2 sqlite bag ({exc})") from exc
    try:
        topics = {
            int(i): (str(n), str(t)) for i, n, t in con.execute("SELECT id, name, type FROM topics")
        }
        for tid, (name, msgtype) in topics.items():
            if msgtype not in KNOWN_TYPES:
                (count,) = con.execute(
                    "SELECT COUNT(*) FROM messages WHERE topic_id=?", (tid,)
                ).fetchone()
                stats.stray[f"topic {name} ({msgtype})"] += int(count)
        ids = [i for i, (_, t) in topics.items() if t in KNOWN_TYPES]
        if not ids:
            return
        q = ",".join("?" * len(ids))
        cur = con.execute(
            f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({q}) "
            "ORDER BY timestamp, id",
            ids,
        )
        for tid, t, raw in cur:
            name, msgtype = topics[int(tid)]
            yield name, msgtype, int(t), bytes(raw), store
    except sqlite3.Error as exc:
        raise RosbagError(f"{path}: ROS 2 sqlite bag damaged ({exc})") from exc
    finally:
        con.close()


def iter_bag_datagrams(
    path: str | os.PathLike[str], *, stats: ReadStats | None = None
) -> Iterator[Datagram]:
    """Every LiDAR packet and NMEA sentence of a ROS 2 bag, as datagrams, in bag order.

    Parameters
    ----------
    path : path
        Bag folder (with ``metadata.yaml``), or its ``.db3`` / ``.mcap`` file.
    stats : ReadStats, optional
        Filled with packets per port, messages of other topics (stray) and messages that do not
        deserialize (problems ``bad_message``, skipped).

    Raises
    ------
    RosbagError
        The bag cannot be opened at all.
    """
    stats = ReadStats(container="rosbag2") if stats is None else stats
    stats.container = "rosbag2"
    p = Path(path)
    records = datagrams = 0
    first = last = None
    by_port = stats.by_port
    lidar_ips: dict[str, str] = {}
    try:
        for topic, msgtype, bag_t, raw, store in _iter_raw(p, stats):
            src_ip = lidar_ips.get(topic, LIDAR_IP)
            if topic not in lidar_ips and msgtype in PACKET_TYPES:
                # Each LiDAR topic gets its own source address (192.168.1.200, then .211, .212 …)
                # so that two sensors in one bag stay two streams, as on the network.
                n = len(lidar_ips)
                src_ip = lidar_ips[topic] = LIDAR_IP if n == 0 else f"192.168.1.{210 + n % 40}"
            try:
                msg = store.deserialize_cdr(raw, msgtype)
                out = list(_message_datagrams(msgtype, msg, bag_t, src_ip))
            except Exception as exc:  # rosbags' SerdeError, struct/index errors on damaged CDR
                stats.problems["bad_message"] += 1
                log.debug("%s: undecodable %s message at %d: %s", p, msgtype, bag_t, exc)
                continue
            for d in out:
                records += 1
                datagrams += 1
                by_port[d.dst_port] += 1
                if first is None or d.time_ns < first:
                    first = d.time_ns
                if last is None or d.time_ns > last:
                    last = d.time_ns
                yield d
    finally:
        stats.records += records
        stats.datagrams += datagrams
        stats.link_types["ROS 2 bag"] += records
        if first is not None and (stats.first_time_ns is None or first < stats.first_time_ns):
            stats.first_time_ns = first
        if last is not None and (stats.last_time_ns is None or last > stats.last_time_ns):
            stats.last_time_ns = last
