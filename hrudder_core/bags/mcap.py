"""rosbag2-compatible MCAP files (shared/spec/ros.md, "MCAP files"), written
with the plain ``mcap`` Writer and read with ``mcap``; no ROS import.

The conventions, as rosbag2 (jazzy, bag format version 9) writes them:

* header profile ``ros2``; one schema per message type, named
  ``pkg/msg/Type``, encoding ``ros2msg``, data the ``.msg`` text with its
  dependencies (:mod:`hrudder_core.bags.msgdefs`);
* one channel per topic: the fully qualified name, ``message_encoding``
  ``cdr``, metadata ``offered_qos_profiles`` (a YAML list of :class:`~hrudder_core.bags.qos.Qos`
  with string enums) and ``topic_type_hash`` (``RIHS01_…``);
* messages: the CDR bytes as given, ``log_time`` = receive time (ns),
  ``publish_time`` = send time (ns);
* at the end a metadata record ``rosbag2`` whose ``serialized_metadata`` is
  the YAML of rosbag2's ``BagMetadata`` (version 9, ``ros_distro: jazzy``),
  then the summary section with statistics and indexes.

Crash safety: completed chunks go straight to the operating system (the
file is unbuffered: the Writer hands over whole records), so a writer
killed with SIGKILL leaves a file whose complete chunks :func:`read_messages`
recovers with ``recover=True`` (a forward scan that stops at the first
incomplete record).  :meth:`BagWriter.flush` also closes the chunk in
progress, for callers that want a bound in time as well as in bytes.
"""

from __future__ import annotations

import os
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from hrudder_core.bags.msgdefs import MessageDefinition
from hrudder_core.bags.qos import STREAM_QOS, Qos, parse_qos_yaml, qos_yaml, to_yaml

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
METADATA_NAME = "rosbag2"
BAG_VERSION = 9
ROS_DISTRO = "jazzy"
LIBRARY = "hrudder"
COMPRESSIONS = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}


class _Unbuffered:
    """A file the Writer writes to directly (a ``RawIOBase`` it would wrap in
    a buffer): every completed record reaches the operating system at once,
    so SIGKILL loses at most the chunk in progress."""

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


@dataclass
class _Topic:
    channel_id: int
    definition: MessageDefinition
    qos: tuple[Qos, ...]
    count: int = 0


@dataclass
class BagWriter:
    """Writes one rosbag2-compatible ``.mcap`` file; use as a context manager.

    Args:
        path: the output file (replaced).
        chunk_size: a chunk is compressed and written once it holds this many bytes.
        compression: ``none``, ``zstd`` or ``lz4`` (per chunk).

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from hrudder_core.bags import cdr, msgdefs, qos
        >>> folder = tempfile.TemporaryDirectory()
        >>> with BagWriter(Path(folder.name) / "run.mcap", compression="none") as bag:
        ...     bag.add_topic("/latched", msgdefs.load("std_msgs/msg/Float64MultiArray"), [qos.RETURNS_QOS])
        ...     bag.write("/latched", cdr.encode_float64_multiarray([7, 1.0, 32]), log_time=1_000)
        ...     counts = bag.metadata()["topics_with_message_count"]
        >>> [(c["topic_metadata"]["name"], c["message_count"]) for c in counts]
        [('/latched', 1)]
        >>> scan(bag.path).qos["/latched"].splitlines()[3]
        '  durability: transient_local'
        >>> folder.cleanup()
    """

    path: str | os.PathLike
    chunk_size: int = 1024 * 1024
    compression: str = "zstd"
    _topics: dict[str, _Topic] = field(default_factory=dict, init=False)
    _schemas: dict[str, int] = field(default_factory=dict, init=False)
    _first: int | None = field(default=None, init=False)
    _last: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression={self.compression!r}: must be one of {', '.join(COMPRESSIONS)}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size={self.chunk_size!r} must be >= 1 byte")
        self.path = Path(self.path)
        self._file = _Unbuffered(self.path)
        self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=COMPRESSIONS[self.compression])
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._closed = False

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def topics(self) -> dict[str, MessageDefinition]:
        return {name: t.definition for name, t in self._topics.items()}

    def add_topic(self, topic: str, definition: MessageDefinition, qos: Iterable[Qos] | str = (STREAM_QOS,)) -> None:
        """Register ``topic`` (fully qualified, e.g. ``/state_action``) with its type and offered
        QoS (profiles, or an ``offered_qos_profiles`` string copied from another bag)."""
        if not topic.startswith("/"):
            raise ValueError(f"topic {topic!r} must be fully qualified (start with '/')")
        if topic in self._topics:
            raise ValueError(f"topic {topic!r} is registered already")
        if definition.name not in self._schemas:
            self._schemas[definition.name] = self._writer.register_schema(
                definition.name, SCHEMA_ENCODING, definition.schema.encode()
            )
        qos_text = qos if isinstance(qos, str) else qos_yaml(qos)
        qos = tuple(parse_qos_yaml(qos)) if isinstance(qos, str) else tuple(qos)
        channel_id = self._writer.register_channel(
            topic,
            MESSAGE_ENCODING,
            self._schemas[definition.name],
            {"offered_qos_profiles": qos_text, "topic_type_hash": definition.type_hash},
        )
        self._topics[topic] = _Topic(channel_id, definition, qos)

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None) -> None:
        """One message: its CDR bytes as they are; times in ns since the epoch."""
        t = self._topics.get(topic)
        if t is None:
            raise KeyError(f"topic {topic!r} is not registered (add_topic first)")
        self._writer.add_message(t.channel_id, log_time, data, log_time if publish_time is None else publish_time, t.count)
        t.count += 1
        if self._first is None or log_time < self._first:
            self._first = log_time
        if log_time > self._last:
            self._last = log_time

    def flush(self) -> None:
        """Write the chunk in progress now (a bound in time on what a crash can lose)."""
        self._writer.flush()

    def metadata(self) -> dict:
        """rosbag2's ``BagMetadata`` (version 9) of what was written so far."""
        start = self._first or 0
        duration = self._last - start if self._first is not None else 0
        total = sum(t.count for t in self._topics.values())
        return {
            "version": BAG_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": name,
                        "type": t.definition.name,
                        "serialization_format": MESSAGE_ENCODING,
                        "offered_qos_profiles": [q.as_dict() for q in t.qos],
                        "type_description_hash": t.definition.type_hash,
                    },
                    "message_count": t.count,
                }
                for name, t in self._topics.items()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [
                {
                    "path": self.path.name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": total,
                }
            ],
            "custom_data": None,
            "ros_distro": ROS_DISTRO,
        }

    def close(self) -> None:
        """The ``rosbag2`` metadata record, then the summary; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.add_metadata(METADATA_NAME, {"serialized_metadata": to_yaml(self.metadata()) + "\n"})
            self._writer.finish()
        finally:
            self._file.close()


class BagMessage(NamedTuple):
    topic: str
    type_name: str
    log_time: int
    publish_time: int
    data: bytes


@dataclass
class BagContents:
    """What :func:`scan` found: per topic its definition and offered QoS YAML, the
    ``rosbag2`` metadata YAML (None if absent), and whether the file was cut short."""

    definitions: dict[str, MessageDefinition] = field(default_factory=dict)
    qos: dict[str, str] = field(default_factory=dict)
    counts: Counter = field(default_factory=Counter)
    serialized_metadata: str | None = None
    truncated: bool = False
    error: str = ""


def _definition(schema: Schema | None, channel: Channel) -> MessageDefinition:
    if schema is None:
        return MessageDefinition("", "", channel.metadata.get("topic_type_hash", ""))
    return MessageDefinition(schema.name, schema.data.decode(), channel.metadata.get("topic_type_hash", ""))


def read_messages(
    path: str | os.PathLike,
    topics: Iterable[str] | Callable[[str], bool] | None = None,
    recover: bool = False,
    contents: BagContents | None = None,
) -> Iterator[BagMessage]:
    """The messages of ``path`` in log-time order: of ``topics`` (fully qualified
    names, or a test of a name; all if None).

    A complete file is read through its index.  With ``recover`` the file is
    scanned forward record by record instead, in file order, stopping
    cleanly at the first incomplete record (a file cut short by a crash);
    ``contents.truncated`` then says whether that happened.  ``contents``, if
    given, is filled with the topics' definitions and QoS as they are seen
    (from the summary, before the first message, when the file is complete).

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from hrudder_core.bags import cdr, msgdefs
        >>> folder = tempfile.TemporaryDirectory()
        >>> path = Path(folder.name) / "run.mcap"
        >>> with BagWriter(path) as bag:
        ...     bag.add_topic("/numbers", msgdefs.load("std_msgs/msg/Float64MultiArray"))
        ...     bag.write("/numbers", cdr.encode_float64_multiarray([7, 0, 0.5]), log_time=2_000)
        ...     bag.write("/numbers", cdr.encode_float64_multiarray([7, 1, 1.5]), log_time=1_000)
        >>> [(m.topic, m.log_time, cdr.decode_float64_multiarray(m.data)[1].tolist()) for m in read_messages(path)]
        [('/numbers', 1000, [7.0, 1.0, 1.5]), ('/numbers', 2000, [7.0, 0.0, 0.5])]
        >>> folder.cleanup()
    """
    if topics is None:
        keep: Callable[[str], bool] = lambda topic: True  # noqa: E731
    elif callable(topics):
        keep = topics
    else:
        keep = set(topics).__contains__
    contents = contents if contents is not None else BagContents()
    with open(path, "rb") as f:
        if recover:
            yield from _read_forward(f, keep, contents)
        else:
            yield from _read_indexed(f, path, keep, contents)


def _note(contents: BagContents, schema: Schema | None, channel: Channel) -> None:
    if channel.topic not in contents.definitions:
        contents.definitions[channel.topic] = _definition(schema, channel)
        contents.qos[channel.topic] = channel.metadata.get("offered_qos_profiles", "")


def _read_indexed(f, path, keep: Callable[[str], bool], contents: BagContents) -> Iterator[BagMessage]:
    """A complete file through its summary and chunk indexes, in log-time order."""
    reader = make_reader(f)
    try:
        summary = reader.get_summary()
    except McapError:  # no footer where it should be: garbage from the middle of a chunk
        summary = None
    if summary is None:
        raise ValueError(f"{path}: no summary section (cut short?); read it with recover=True")
    for channel in summary.channels.values():
        _note(contents, summary.schemas.get(channel.schema_id), channel)
    for meta in reader.iter_metadata():
        if meta.name == METADATA_NAME:
            contents.serialized_metadata = meta.metadata.get("serialized_metadata")
    names = {c.id: (c.topic, summary.schemas[c.schema_id].name if c.schema_id else "")
             for c in summary.channels.values() if keep(c.topic)}
    chunks = sorted(summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset))
    if any(b.message_start_time < a.message_end_time for a, b in zip(chunks, chunks[1:])):
        # Chunks overlap in time (not a file of ours): let mcap merge them.
        wanted = sorted({topic for topic, _ in names.values()})
        for schema, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
            contents.counts[channel.topic] += 1
            yield BagMessage(channel.topic, schema.name if schema else "", message.log_time,
                             message.publish_time, message.data)
        return
    # Chunks one after the other in time: sort within each (3x faster than mcap's merge heap).
    for index in chunks:
        f.seek(index.chunk_start_offset + 1 + 8)  # past the opcode and the record length
        records = breakup_chunk(Chunk.read(ReadDataStream(f)))
        messages = [r for r in records if isinstance(r, McapMessage) and r.channel_id in names]
        messages.sort(key=lambda m: m.log_time)
        for m in messages:
            topic, type_name = names[m.channel_id]
            contents.counts[topic] += 1
            yield BagMessage(topic, type_name, m.log_time, m.publish_time, m.data)


def _read_forward(f, keep: Callable[[str], bool], contents: BagContents) -> Iterator[BagMessage]:
    """Record by record in file order, up to the first incomplete one (``contents.truncated``)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[Channel, bool]] = {}  # id -> (channel, kept)
    records = StreamReader(f, emit_chunks=False).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except (McapError, EOFError, ValueError, IndexError, struct.error) as err:  # noqa: B014 - what a cut-short file raises
            contents.truncated = True
            contents.error = str(err) or type(err).__name__
            return
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = (record, keep(record.topic))
            _note(contents, schemas.get(record.schema_id), record)
        elif isinstance(record, McapMessage):
            channel, kept = channels[record.channel_id]
            if kept:
                schema = schemas.get(channel.schema_id)
                contents.counts[channel.topic] += 1
                yield BagMessage(channel.topic, schema.name if schema else "", record.log_time, record.publish_time, record.data)
        elif getattr(record, "name", None) == METADATA_NAME and hasattr(record, "metadata"):
            contents.serialized_metadata = record.metadata.get("serialized_metadata")


def scan(path: str | os.PathLike, recover: bool = False) -> BagContents:
    """Topics, definitions, QoS, counts and metadata of ``path`` (reads every message)."""
    contents = BagContents()
    for _ in read_messages(path, recover=recover, contents=contents):
        pass
    return contents
