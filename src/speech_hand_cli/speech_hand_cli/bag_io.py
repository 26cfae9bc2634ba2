"""rosbag2 bags with MCAP storage: written with ``mcap``, read with ``rosbags`` (no rclpy).

A bag is what `ros2 bag record -s mcap` makes: a folder with ``metadata.yaml`` and one
``.mcap`` file whose channels carry CDR messages and ``ros2msg`` schemas, so it opens in
`ros2 bag` on a full install, in Foxglove and in PlotJuggler. Messages stay the exact
CDR bytes the middleware delivered: recording never decodes, playing never re-encodes.
Schemas and RIHS01 type hashes come from the installed ``share/<pkg>/msg/`` definitions
(``<Type>.msg`` and the ``.json`` type descriptions), so they are the ones ROS computes.

Bags survive their recorder. The writer closes a chunk at 1 MiB or 0.5 s after its first
message and hands it to the OS, so the file is always a row of complete chunks; only
``close`` adds the summary and metadata.yaml. A bag without them (a killed recorder, a
full disk) is read front to back with ``mcap``'s stream reader, complete chunks only,
and `reindex` rewrites it into a complete one. See docs/toolbox.md (Bags).
"""

from __future__ import annotations

import errno
import json
import os
import time
from collections.abc import Iterator, Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHUNK_SIZE_BYTES = 1 << 20  # an MCAP chunk closes at this size (mcap's and rosbags' default) ...
FLUSH_INTERVAL_S = 0.5  # ... or this long after its first message: what a crash can lose
TEMP_SUFFIX = ".partial"  # a file being written, renamed when whole
MCAP_MAGIC = b"\x89MCAP0\r\n"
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
    """Write raw CDR messages into a new rosbag2 MCAP bag at ``path``, crash-safe.

    Messages go into MCAP chunks that are closed and handed to the OS when they reach
    ``chunk_size_bytes`` or ``flush_interval_s`` after their first message, whichever comes
    first (``poll`` closes a due chunk when no message arrives), so a recorder that dies
    loses at most the chunk in progress: the file is always a row of complete chunks that
    ``summarize`` and ``read_messages`` read without a summary. ``close`` appends the
    summary and writes metadata.yaml. A failed write (disk full) is a `BagError`; the file
    keeps what was written.

    ``replacing``: the name of an .mcap file in the existing bag ``path`` to rewrite
    (`reindex`): written beside it, then renamed over it, and metadata.yaml after it, at
    ``close``; ``abort`` removes the new file and leaves the bag as it was.
    """

    def __init__(self, path: Path, *, chunk_size_bytes: int = CHUNK_SIZE_BYTES,
                 flush_interval_s: float = FLUSH_INTERVAL_S,
                 replacing: str | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self.types = InstalledTypes()
        self.target: Path | None = None
        if replacing is None:
            if self.path.exists():
                raise BagError(f"{self.path} exists already; choose a new -o folder")
            try:
                self.path.mkdir(parents=True)
            except OSError as err:
                raise BagError(f"cannot create {self.path}: {err.strerror}") from None
            self.file = self.path / f"{self.path.name}.mcap"
        else:
            self.target = self.path / replacing
            self.file = self.path / f"{replacing}{TEMP_SUFFIX}"
        self.topics: dict[str, _Topic] = {}
        self.counts: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._start_ns, self._end_ns = INFINITE_NS, 0
        self._chunk_since: float | None = None  # monotonic time of the open chunk's 1st message
        self._done = False
        self._stream: Any = None
        try:
            self._stream = self.file.open("wb")
            self._mcap = Writer(self._stream, chunk_size=chunk_size_bytes,
                                compression=CompressionType.NONE)
            self._mcap.start(profile="ros2", library=f"speech-hand (mcap {_version('mcap')})")
            self._stream.flush()  # the header: even a bag killed at once is an MCAP file
        except OSError as err:
            raise self._failed(err) from None

    def add_topic(self, topic: str, type_name: str, offered_qos: Sequence[Any] = (), *,
                  msgdef: tuple[str, str] | None = None, rihs01: str | None = None) -> None:
        """Declare ``topic`` once; ``offered_qos``: rosbags Qos of its publishers.

        ``msgdef``: (schema encoding, text) to store instead of the installed definition,
        ``rihs01`` the type hash to store (both kept as they are by `reindex`).
        """
        if topic in self.topics:
            return
        if msgdef is None:
            text, installed_hash = self.types.msgdef(type_name)
            msgdef, rihs01 = ("ros2msg", text), rihs01 or installed_hash
        elif rihs01 is None:
            try:
                rihs01 = self.types.msgdef(type_name)[1]
            except BagError:
                rihs01 = ""
        qos = list(offered_qos)
        qos_yaml = _dump_yaml(_dump_qos(qos)) if qos else ""
        meta = {"offered_qos_profiles": qos_yaml, "topic_type_hash": rihs01}

        def register() -> int:
            if type_name not in self._schemas:
                self._schemas[type_name] = self._mcap.register_schema(
                    type_name, msgdef[0], msgdef[1].encode())
            return self._mcap.register_channel(topic, "cdr", self._schemas[type_name], meta)

        self.topics[topic] = _Topic(topic, type_name, self._guard(register), qos, rihs01)
        self.counts[topic] = 0

    def write(self, topic: str, stamp_ns: int, data: bytes,
              publish_ns: int | None = None) -> None:
        """Append one message received at ``stamp_ns`` (ns since the epoch)."""
        stamp_ns = int(stamp_ns)
        channel = self.topics[topic].channel_id
        self._guard(lambda: self._mcap.add_message(
            channel, stamp_ns, bytes(data), stamp_ns if publish_ns is None else int(publish_ns)))
        self.counts[topic] += 1
        self._start_ns, self._end_ns = min(self._start_ns, stamp_ns), max(self._end_ns, stamp_ns)
        if self._chunk_since is None:
            self._chunk_since = time.monotonic()
        else:
            self.poll()

    def poll(self) -> None:
        """Close the open chunk if it is ``flush_interval_s`` old; call it often."""
        if (self._chunk_since is not None
                and time.monotonic() - self._chunk_since >= self.flush_interval_s):
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and hand everything written to the OS (no fsync)."""
        self._guard(self._mcap.flush)
        self._chunk_since = None

    def close(self) -> None:
        """Finish the MCAP file (summary, footer) and write metadata.yaml."""
        if self._done:
            return
        info = self._metadata()
        self._guard(lambda: self._mcap.add_metadata(
            "rosbag2", {"serialized_metadata": _dump_yaml(info)}))
        self._guard(self._mcap.finish)
        self._guard(self._stream.close)
        self._done = True
        try:
            if self.target is not None:
                os.replace(self.file, self.target)
            _write_atomically(self.path / "metadata.yaml",
                              _dump_yaml({"rosbag2_bagfile_information": info}))
        except OSError as err:
            raise BagError(f"cannot write {self.path}: {err.strerror}") from None

    def abort(self) -> None:
        """Stop without a summary: the file keeps its complete chunks (a new bag) or is
        removed (``replacing``)."""
        if self._done:
            return
        self._done = True
        if self._stream is not None:
            with suppress(OSError):
                self._stream.close()
        if self.target is not None:
            with suppress(OSError):
                self.file.unlink()

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return sum(self.counts.values())

    def _guard(self, step: Any) -> Any:
        """Run one write ``step``; an OSError aborts the bag and becomes a BagError."""
        try:
            return step()
        except OSError as err:
            raise self._failed(err) from None

    def _failed(self, err: OSError) -> BagError:
        self.abort()
        if self.target is not None:
            return BagError(f"cannot write {self.file}: {err.strerror}; {self.path} is "
                            "unchanged")
        why = ("the disk is full or the file reached its size limit"
               if err.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT) else "write failed")
        return BagError(
            f"cannot write {self.file} ({err.strerror}: {why}); recording stopped after "
            f"{self.message_count} messages, those of the unfinished chunk lost. The bag "
            f"keeps every complete chunk: `speech-hand bag info {self.path}` reads it, "
            f"`speech-hand bag reindex {self.path}` completes it once there is room")

    def _metadata(self) -> dict[str, Any]:
        """rosbag2's ``rosbag2_bagfile_information`` (version 9), as rosbags writes it."""
        count = self.message_count
        start = self._start_ns if count else 0
        duration = max(0, self._end_ns - self._start_ns) if count else 0
        name = (self.target or self.file).name
        return {
            "version": 9,
            "storage_identifier": "mcap",
            "relative_file_paths": [name],
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.type_name,
                                    "serialization_format": "cdr",
                                    "offered_qos_profiles": _dump_qos(t.offered_qos),
                                    "type_description_hash": t.rihs01},
                 "message_count": self.counts[t.name]}
                for t in self.topics.values()],
            "compression_format": "",
            "compression_mode": "",
            "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": count}],
            "custom_data": None,
            "ros_distro": os.environ.get("ROS_DISTRO", "jazzy"),
        }


@dataclass
class _Topic:
    name: str
    type_name: str
    channel_id: int
    offered_qos: list[Any]
    rihs01: str


def _dump_qos(qos: list[Any]) -> list[dict[str, Any]]:
    from rosbags.rosbag2.metadata import dump_qos_v9

    return [dict(q) for q in dump_qos_v9(qos)]


def _dump_yaml(value: Any) -> str:
    import yaml

    return yaml.safe_dump(value, default_flow_style=False, sort_keys=False)


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + TEMP_SUFFIX)
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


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
    # Why the bag is not complete (no summary, a cut-off last chunk, ...); empty if it is.
    problems: list[str] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        """Seconds from the first to the last message."""
        return max(0, self.end_ns - self.start_ns) / 1e9

    @property
    def complete(self) -> bool:
        """Whether the recording was finished (summary, footer and metadata.yaml)."""
        return not self.problems


def _listed_files(path: Path) -> list[str]:
    """The bag's storage files: metadata.yaml's list if it can be read, else the .mcap."""
    meta = path / "metadata.yaml"
    if meta.is_file():
        import yaml

        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            return [Path(f).name for f in info["relative_file_paths"]]
        except (yaml.YAMLError, KeyError, TypeError, OSError):
            pass
    return sorted(p.name for p in path.glob("*.mcap"))


def _mcap_file(path: Path) -> Path:
    """The one .mcap file of a bag (recorded by this project or by `ros2 bag -s mcap`)."""
    path = Path(path)
    if not path.is_dir():
        raise BagError(f"{path} is not a bag folder; record one with "
                       "`speech-hand bag record -o DIR`")
    files = [f for f in _listed_files(path) if f.endswith(".mcap")]
    if len(files) != 1 or not (path / files[0]).is_file():
        found = ", ".join(files) or "no .mcap file"
        raise BagError(f"{path} is not a one-file MCAP bag ({found}); record one with "
                       "`speech-hand bag record -o DIR`")
    return path / files[0]


def _is_complete(path: Path) -> bool:
    """metadata.yaml is there and every .mcap it names ends with the MCAP footer magic."""
    if not (path / "metadata.yaml").is_file():
        return False
    for name in _listed_files(path):
        if name.endswith(".mcap"):
            try:
                with (path / name).open("rb") as f:
                    f.seek(-len(MCAP_MAGIC), os.SEEK_END)
                    if f.read() != MCAP_MAGIC:
                        return False
            except OSError:
                return False
    return True


class _Scan:
    """An MCAP file read front to back without its summary: every complete chunk.

    What a killed or out-of-space recorder leaves is the header and a row of chunks, the
    last one perhaps cut off: the complete ones are read, the rest is skipped and said in
    ``problems``. A chunk whose CRC does not match is skipped too.
    """

    def __init__(self, file: Path) -> None:
        self.file = file
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Any] = {}
        self.problems: list[str] = []

    def messages(self) -> Iterator[tuple[Any, Any, Any]]:
        """(channel, schema or None, mcap Message) in file order."""
        import struct

        from mcap.exceptions import EndOfFile, McapError
        from mcap.records import Channel, Chunk, Footer, Message, Schema
        from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

        size = self.file.stat().st_size
        if size == 0:
            raise BagError(f"{self.file} is empty: the recorder stopped before it wrote "
                           "anything")
        lost = 0
        footer = False
        with self.file.open("rb") as f:
            records = StreamReader(f, emit_chunks=True, record_size_limit=size).records
            good_end = 0
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except (McapError, struct.error, ValueError, UnicodeDecodeError) as err:
                    if good_end == 0:
                        raise BagError(f"{self.file} is not an MCAP file ({err})") from None
                    if not (isinstance(err, EndOfFile) and f.seek(0, os.SEEK_END) == good_end):
                        f.seek(good_end)
                        what = {b"\x06": "an incomplete chunk, its messages are lost",
                                b"\x07": "a cut-off message index, no message is lost"}.get(
                                    f.read(1), "a cut-off record")
                        self.problems.append(f"the last {size - good_end} bytes ({what}) are "
                                             "skipped")
                    break
                start, good_end = good_end, f.tell()
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except (CRCValidationError, McapError, struct.error, ValueError) as err:
                        self.problems.append(f"a damaged chunk at byte {start} is skipped, "
                                             f"its messages are lost ({err})")
                        continue
                else:
                    inner = [record]
                for r in inner:
                    if isinstance(r, Schema):
                        self.schemas[r.id] = r
                    elif isinstance(r, Channel):
                        self.channels[r.id] = r
                    elif isinstance(r, Message):
                        channel = self.channels.get(r.channel_id)
                        if channel is None:
                            lost += 1
                            continue
                        yield channel, self.schemas.get(channel.schema_id), r
                footer = footer or isinstance(record, Footer)
        if lost:
            self.problems.append(f"{lost} messages of channels whose definition was lost are "
                                 "skipped")
        if not footer:
            self.problems.insert(0, "the file has no summary: the recording did not finish "
                                    "(the recorder was killed or ran out of disk space)")


def _scan_summary(path: Path) -> BagSummary:
    """`summarize` for a bag without (usable) summary: counts from a full read."""
    file = _mcap_file(path)
    scan = _Scan(file)
    counts: dict[int, int] = {}
    start, end = INFINITE_NS, 0
    for channel, _, msg in scan.messages():
        counts[channel.id] = counts.get(channel.id, 0) + 1
        start, end = min(start, msg.log_time), max(end, msg.log_time)
    topics = [TopicSummary(c.topic, _schema_name(scan, c), counts.get(c.id, 0), _channel_qos(c))
              for c in scan.channels.values()]
    problems = list(scan.problems)
    if not problems and not (path / "metadata.yaml").is_file():
        problems.append("the bag has no metadata.yaml")
    return BagSummary(Path(path), _bag_files(path), _files_size(path), "mcap", start, end,
                      sum(counts.values()), sorted(topics, key=lambda t: t.topic), problems)


def _schema_name(scan: _Scan, channel: Any) -> str:
    schema = scan.schemas.get(channel.schema_id)
    return schema.name if schema is not None else ""


def _channel_qos(channel: Any) -> list[Any]:
    from rosbags.rosbag2 import ReaderError
    from rosbags.rosbag2.metadata import parse_qos

    try:
        return parse_qos(channel.metadata.get("offered_qos_profiles", ""))
    except (ReaderError, KeyError, TypeError):
        return []


def _bag_files(path: Path) -> list[str]:
    return sorted(p.name for p in Path(path).iterdir()
                  if p.name != "metadata.yaml" and not p.name.endswith(TEMP_SUFFIX))


def _files_size(path: Path) -> int:
    return sum(os.path.getsize(Path(path) / f) for f in _bag_files(path))


def _open(path: Path) -> Any:
    from rosbags.rosbag2 import Reader, ReaderError

    try:
        reader = Reader(Path(path))
        reader.open()
    except ReaderError as err:
        raise BagError(f"cannot read {path}: {err}") from None
    return reader


def summarize(path: Path) -> BagSummary:
    """The bag's files, size, time span and per-topic counts.

    A bag the recorder did not finish (no summary or metadata.yaml) is read chunk by chunk
    instead; ``problems`` then says what is missing.
    """
    path = Path(path)
    if not _is_complete(path):
        return _scan_summary(path)
    reader = _open(path)
    try:
        files = _bag_files(path)
        topics = [TopicSummary(c.topic, c.msgtype, c.msgcount,
                               list(getattr(c.ext, "offered_qos_profiles", []) or []))
                  for c in reader.connections]
        return BagSummary(path, files, _files_size(path), "mcap" if any(
            f.endswith(".mcap") for f in files) else "sqlite3", reader.start_time,
            reader.end_time, reader.message_count, sorted(topics, key=lambda t: t.topic))
    finally:
        reader.close()


def read_messages(path: Path, topics: Sequence[str] = ()) -> Iterator[BagMessage]:
    """The bag's messages in time order, optionally only ``topics``.

    An unfinished bag (see `summarize`) gives its complete chunks' messages in the order
    they were written, which is the order they were received.
    """
    path = Path(path)
    if not _is_complete(path):
        if topics:
            _check_topics(path, {t.topic for t in _scan_summary(path).topics}, topics)
        for channel, schema, msg in _Scan(_mcap_file(path)).messages():
            if not topics or channel.topic in topics:
                yield BagMessage(channel.topic, schema.name if schema else "", msg.log_time,
                                 bytes(msg.data))
        return
    reader = _open(path)
    try:
        _check_topics(path, {c.topic for c in reader.connections}, topics)
        conns = [c for c in reader.connections if not topics or c.topic in topics]
        for conn, stamp, data in reader.messages(connections=conns):
            yield BagMessage(conn.topic, conn.msgtype, int(stamp), bytes(data))
    finally:
        reader.close()


def _check_topics(path: Path, known: set[str], topics: Sequence[str]) -> None:
    missing = [t for t in topics if t not in known]
    if missing:
        raise BagError(f"{path} has no topic {', '.join(missing)}; it has "
                       f"{', '.join(sorted(known))}")


def reindex(path: Path) -> tuple[list[str], BagSummary]:
    """Rewrite the bag at ``path`` into a complete one: summary, footer, metadata.yaml.

    Every complete chunk's messages are kept, with their schemas, QoS and type hashes
    (from the channels, else the old metadata.yaml, else the installed types); the new
    .mcap replaces the old one under its name only once it is whole. Returns what was
    wrong with the bag and the new bag's summary.
    """
    path = Path(path)
    file = _mcap_file(path)
    hashes = _metadata_hashes(path)
    scan = _Scan(file)
    writer = BagWriter(path, replacing=file.name, flush_interval_s=float("inf"))

    def declare(channel: Any) -> None:
        schema = scan.schemas.get(channel.schema_id)
        msgdef = (schema.encoding, schema.data.decode()) if schema is not None else None
        writer.add_topic(channel.topic, schema.name if schema else "", _channel_qos(channel),
                         msgdef=msgdef, rihs01=channel.metadata.get("topic_type_hash")
                         or hashes.get(channel.topic))

    try:
        for channel, _, msg in scan.messages():
            if channel.topic not in writer.topics:
                declare(channel)
            writer.write(channel.topic, msg.log_time, msg.data, msg.publish_time)
        for channel in scan.channels.values():
            declare(channel)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    problems = list(scan.problems)
    if not problems and not hashes:
        problems.append("the bag had no readable metadata.yaml")
    return problems, summarize(path)


def _metadata_hashes(path: Path) -> dict[str, str]:
    """topic -> type_description_hash from a readable metadata.yaml, else {}."""
    import yaml

    try:
        info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return {t["topic_metadata"]["name"]: t["topic_metadata"].get("type_description_hash", "")
                for t in info["topics_with_message_count"]}
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return {}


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
        *_problem_lines(s),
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


def _problem_lines(s: BagSummary) -> list[str]:
    """``Indexed: no`` with what is missing and the fix, for a bag not finished."""
    if s.complete:
        return []
    lines = [f"{'Indexed:' if i == 0 else '':19}{'no, ' if i == 0 else ''}{p}"
             for i, p in enumerate(s.problems)]
    return [*lines, f"{'':19}every complete chunk is read; `speech-hand bag reindex {s.path}` "
                    "makes it a complete bag"]
