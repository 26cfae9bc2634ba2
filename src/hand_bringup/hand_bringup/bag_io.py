"""rosbag2 bags with MCAP storage, written and read through ``rosbags`` (no rclpy here).

A bag is what `ros2 bag record -s mcap` makes: a folder with ``metadata.yaml`` and one
``.mcap`` file whose channels carry CDR messages and ``ros2msg`` schemas, so it opens in
`ros2 bag` on a full install, in Foxglove and in PlotJuggler. Messages stay the exact
CDR bytes the middleware delivered: recording never decodes, playing never re-encodes.

Message definitions come from the installed ``share/<pkg>/msg/<Type>.msg`` files (the
ones the running nodes were built from, this project's hand_msgs included) and type
hashes from the ``.json`` type descriptions next to them, so the bag's schemas and
RIHS01 hashes are the ones ROS itself computes.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

INFINITE_NS = 0x7FFFFFFFFFFFFFFF
INFINITE_TIME = (2147483647, 4294967295)  # how rosbag2 stores an infinite QoS duration


class BagError(Exception):
    """A bag that cannot be written or read; the message says why and what to do."""


def _share_file(type_name: str, suffix: str) -> Path | None:
    """``share/<pkg>/msg/<Type><suffix>`` of an installed interface package."""
    pkg, kind, name = _split_type(type_name)
    try:
        from ament_index_python.packages import (
            PackageNotFoundError,
            get_package_share_directory,
        )

        share = Path(get_package_share_directory(pkg))
    except (ImportError, PackageNotFoundError, LookupError, ValueError):
        return None
    path = share / kind / f"{name}{suffix}"
    return path if path.is_file() else None


def _split_type(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise BagError(f"message type {type_name!r} is not of the form pkg/msg/Type")
    return parts[0], parts[1], parts[2]


def _referenced_types(node: Any) -> Iterator[str]:
    """Type names inside a rosbags field definition tuple."""
    if isinstance(node, str):
        if node.count("/") == 2:
            yield node
    elif isinstance(node, (tuple, list)):
        for item in node:
            yield from _referenced_types(item)


class InstalledTypes:
    """A rosbags typestore filled on demand from the installed .msg files."""

    def __init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore

        # Builtin/std types as a fallback only; installed definitions win.
        self.fallback = get_typestore(Stores.ROS2_JAZZY)
        self.store = get_typestore(Stores.EMPTY)

    def ensure(self, type_name: str) -> None:
        """Register ``type_name`` and everything it references."""
        from rosbags.typesys import get_types_from_msg

        pending = ["/".join(_split_type(type_name))]
        while pending:
            name = pending.pop()
            if name in self.store.fielddefs:
                continue
            path = _share_file(name, ".msg")
            if path is not None:
                types = get_types_from_msg(path.read_text(), name)
            elif name in self.fallback.fielddefs:
                types = {name: self.fallback.fielddefs[name]}
            else:
                raise BagError(f"no definition of {name!r}: is its package built and "
                               "sourced (source env.sh)?")
            self.store.register(types)
            pending += [t for t in _referenced_types(types[name])
                        if t not in self.store.fielddefs]

    def msgdef(self, type_name: str) -> tuple[str, str]:
        """(ros2msg definition with dependencies, RIHS01 hash) of ``type_name``."""
        self.ensure(type_name)
        msgdef, _ = self.store.generate_msgdef(type_name, ros_version=2)
        rihs01 = ""
        path = _share_file(type_name, ".json")
        if path is not None:
            for entry in json.loads(path.read_text()).get("type_hashes", []):
                if entry.get("type_name") == type_name:
                    rihs01 = entry.get("hash_string", "")
        return msgdef, rihs01 or self.store.hash_rihs01(type_name)


def qos_to_bag(profile: Any) -> Any:
    """An rclpy QoSProfile as a rosbags ``Qos`` (metadata's offered_qos_profiles)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    def t(duration: Any) -> Any:
        ns = int(duration.nanoseconds)
        if ns >= INFINITE_NS:  # rosbag2 writes "infinite" as RMW_DURATION_INFINITE's parts
            return QosTime(*INFINITE_TIME)
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    return Qos(QosHistory(int(profile.history)), int(profile.depth),
               QosReliability(int(profile.reliability)), QosDurability(int(profile.durability)),
               t(profile.deadline), t(profile.lifespan), QosLiveliness(int(profile.liveliness)),
               t(profile.liveliness_lease_duration), False)


class BagWriter:
    """Write raw CDR messages into a new rosbag2 MCAP bag at ``path``."""

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path} exists already; choose a new -o folder")
        self.types = InstalledTypes()
        try:
            self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            self.writer.open()
        except WriterError as err:
            raise BagError(str(err)) from None
        self.connections: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def add_topic(self, topic: str, type_name: str, offered_qos: Sequence[Any] = ()) -> None:
        """Declare ``topic`` once; ``offered_qos``: rosbags Qos of its publishers."""
        if topic in self.connections:
            return
        msgdef, rihs01 = self.types.msgdef(type_name)
        self.connections[topic] = self.writer.add_connection(
            topic, type_name, msgdef=msgdef, rihs01=rihs01,
            offered_qos_profiles=list(offered_qos))
        self.counts[topic] = 0

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        """Append one message received at ``stamp_ns`` (ns since the epoch)."""
        self.writer.write(self.connections[topic], int(stamp_ns), data)
        self.counts[topic] += 1

    def close(self) -> None:
        """Finish the MCAP file and write metadata.yaml."""
        self.writer.close()


@dataclass
class BagMessage:
    """One stored message: its topic, type, receive time and CDR bytes."""

    topic: str
    type_name: str
    stamp_ns: int
    data: bytes


@dataclass
class TopicSummary:
    """A topic as ``bag info`` lists it."""

    topic: str
    type_name: str
    count: int
    offered_qos: list[Any]


@dataclass
class BagSummary:
    """What ``bag info`` prints."""

    path: Path
    files: list[str]
    size_bytes: int
    storage: str
    start_ns: int
    end_ns: int
    messages: int
    topics: list[TopicSummary]

    @property
    def duration_s(self) -> float:
        """Seconds from the first to the last message."""
        return max(0, self.end_ns - self.start_ns) / 1e9


def _open(path: Path) -> Any:
    from rosbags.rosbag2 import Reader, ReaderError

    if not (Path(path) / "metadata.yaml").is_file():
        raise BagError(f"{path} is not a rosbag2 bag (no metadata.yaml); "
                       "record one with `speech-hand bag record -o DIR`")
    try:
        reader = Reader(Path(path))
        reader.open()
    except ReaderError as err:
        raise BagError(f"cannot read {path}: {err}") from None
    return reader


def summarize(path: Path) -> BagSummary:
    """The bag's files, size, time span and per-topic counts."""
    reader = _open(path)
    try:
        files = sorted(p.name for p in Path(path).iterdir() if p.name != "metadata.yaml")
        size = sum(os.path.getsize(Path(path) / f) for f in files)
        topics = [TopicSummary(c.topic, c.msgtype, c.msgcount,
                               list(getattr(c.ext, "offered_qos_profiles", []) or []))
                  for c in reader.connections]
        return BagSummary(Path(path), files, size, "mcap" if any(
            f.endswith(".mcap") for f in files) else "sqlite3", reader.start_time,
            reader.end_time, reader.message_count, sorted(topics, key=lambda t: t.topic))
    finally:
        reader.close()


def read_messages(path: Path, topics: Sequence[str] = ()) -> Iterator[BagMessage]:
    """The bag's messages in time order, optionally only ``topics``."""
    reader = _open(path)
    try:
        known = {c.topic for c in reader.connections}
        missing = [t for t in topics if t not in known]
        if missing:
            raise BagError(f"{path} has no topic {', '.join(missing)}; it has "
                           f"{', '.join(sorted(known))}")
        conns = [c for c in reader.connections if not topics or c.topic in topics]
        for conn, stamp, data in reader.messages(connections=conns):
            yield BagMessage(conn.topic, conn.msgtype, int(stamp), bytes(data))
    finally:
        reader.close()


def format_summary(s: BagSummary) -> str:
    """``ros2 bag info``'s layout."""
    import datetime as dt

    def when(ns: int) -> str:
        t = dt.datetime.fromtimestamp(ns / 1e9, tz=dt.UTC)
        return f"{t:%b %d %Y %H:%M:%S.%f}"[:-3] + f" UTC ({ns / 1e9:.3f})"

    size = s.size_bytes
    unit = next(u for u, lim in (("B", 1 << 10), ("KiB", 1 << 20), ("MiB", 1 << 30),
                                 ("GiB", 1 << 62)) if size < lim)
    scale = {"B": 1, "KiB": 1 << 10, "MiB": 1 << 20, "GiB": 1 << 30}[unit]
    lines = [
        f"Files:             {', '.join(s.files)}",
        f"Bag size:          {size / scale:.1f} {unit}",
        f"Storage id:        {s.storage}",
        f"Duration:          {s.duration_s:.3f}s",
        f"Start:             {when(s.start_ns)}" if s.messages else "Start:             -",
        f"End:               {when(s.end_ns)}" if s.messages else "End:               -",
        f"Messages:          {s.messages}",
    ]
    for i, t in enumerate(s.topics):
        label = "Topic information: " if i == 0 else "                   "
        lines.append(f"{label}Topic: {t.topic} | Type: {t.type_name} | Count: {t.count} | "
                     "Serialization Format: cdr")
    if not s.topics:
        lines.append("Topic information: ")
    return "\n".join(lines)
