"""The recording format: a rosbag2 bag directory with MCAP storage, written and read without ROS.

A bag is what ``ros2 bag record -s mcap`` on Jazzy writes::

    DIR/metadata.yaml       rosbag2 metadata, version 9
    DIR/DIR_0.mcap          MCAP, profile "ros2"

Two maintained libraries do the work. rosbags' rosbag2 ``Writer`` keeps the bag: its
connections, message counts and time range, the QoS profiles in the version-9 layout, and
metadata.yaml (also stored in the MCAP file as the metadata record ``rosbag2``, key
``serialized_metadata``, which rosbag2 reads when the .mcap file is opened on its own). The
``mcap`` library writes the MCAP storage under it: one schema per message type (encoding
``ros2msg``, the installed definition with its dependencies, :func:`.interfaces.ros2msg_schema`),
one channel per topic (message encoding ``cdr``, metadata ``offered_qos_profiles`` and
``topic_type_hash``), chunks of ``chunk_size`` bytes compressed with zstd by default, with CRCs,
and any number of further metadata records; this package stores its run configuration as record
``sensorless_impedance``, key ``config_yaml``. (rosbags' own MCAP storage writes neither
metadata records nor ``topic_type_hash``, and has a fixed chunk size.)

Reading goes through the ``mcap`` library (a bag directory, or one .mcap file alone, with its
metadata records). Where a file has its summary (statistics, chunk indexes and message
indexes, as this writer and rosbag2 write them), the counts come from the statistics and only
the chunks holding a wanted topic are read: each is decompressed once and the wanted
messages' payloads are gathered from it in one numpy pass through the message index; the
fixed-layout series (JointState, WrenchStamped, Float64MultiArray) are then decoded for all
rows at once with the layout of the hand-written decoders of :mod:`.cdr`
(:class:`.cdr.FixedLayout`). A topic not all of whose messages have that layout, and a file
without the indexes, are read message by message with those decoders, whose fallback for any
other layout is rosbags' deserialiser built from the bag's own schema; both paths give the same
arrays.

Time stamps are integer nanoseconds: ``log_time_ns`` is the time a message was recorded (the
rosbag2 ``recv_timestamp``), ``publish_time_ns`` when it was published (``send_timestamp``;
defaults to the log time).

No rclpy import here: the ROS-free runner uses this module.
"""

from __future__ import annotations

import contextlib
import functools
import operator
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, ChunkIndex, Schema
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

from sensorless_impedance import __version__
from sensorless_impedance.core.series import (
    ArraySeries,
    Bag,
    JointStateSeries,
    PoseSeries,
    WrenchSeries,
)
from sensorless_impedance.formats import cdr, interfaces
from sensorless_impedance.formats.cdr import MsgType
from sensorless_impedance.formats.interfaces import InstalledTypes, normalise_type

__all__ = [
    "CONFIG_KEY", "CONFIG_RECORD", "DEFAULT_CHUNK_SIZE", "METADATA_VERSION", "REFLEX_RECORD",
    "ROSBAG2_RECORD", "BagWriter", "OfferedQos", "mcap_files", "normalise_type", "raw_messages",
    "read_bag", "topic_types",
]

#: rosbag2 metadata version that Jazzy writes (QoS profiles as YAML lists with named policies).
METADATA_VERSION = 9
STORAGE_IDENTIFIER = "mcap"
PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
LIBRARY = f"sensorless_impedance/{__version__} {LIBRARY_IDENTIFIER}"
#: The metadata record in which rosbag2 stores the bag metadata (key "serialized_metadata").
ROSBAG2_RECORD = "rosbag2"
#: Our run-configuration record and its key.
CONFIG_RECORD = "sensorless_impedance"
CONFIG_KEY = "config_yaml"
#: The record of the reflex that stopped an experiment (reason, sample, t): such a bag ends
#: where the run diverged and has no metrics (:class:`.reflex.Reflex`).
REFLEX_RECORD = "reflex"
#: libmcap's default chunk size [bytes], which rosbag2 uses.
DEFAULT_CHUNK_SIZE = 768 * 1024

_MCAP_MAGIC = b"\x89MCAP0\r\n"
#: libyaml's safe loader where PyYAML has it (metadata.yaml is read on every open).
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_COMPRESSION = MappingProxyType(
    {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
)
# RMW_DURATION_INFINITE as rmw reports it for deadline, lifespan and liveliness lease [s, ns].
_INFINITE = QosTime(9223372036, 854775807)
_RELIABILITY = MappingProxyType(
    {"reliable": QosReliability.RELIABLE, "best_effort": QosReliability.BEST_EFFORT})
_DURABILITY = MappingProxyType(
    {"volatile": QosDurability.VOLATILE, "transient_local": QosDurability.TRANSIENT_LOCAL})


@dataclass(frozen=True)
class OfferedQos:
    """The QoS a publisher offers, as rosbag2 records it from the ROS graph.

    Over DDS discovery the history policy is not visible, so a recorder sees ``history: unknown``,
    ``depth: 0`` and infinite deadline, lifespan and liveliness lease; only reliability and
    durability carry information.
    """

    reliability: str = "reliable"  # reliable | best_effort
    durability: str = "volatile"  # volatile | transient_local

    def __post_init__(self) -> None:
        if self.reliability not in _RELIABILITY:
            raise ValueError(
                f"reliability must be one of {tuple(_RELIABILITY)}, got {self.reliability!r}"
            )
        if self.durability not in _DURABILITY:
            raise ValueError(
                f"durability must be one of {tuple(_DURABILITY)}, got {self.durability!r}"
            )

    def profile(self) -> Qos:
        """The profile as rosbags' ``Qos``."""
        return Qos(QosHistory.UNKNOWN, 0, _RELIABILITY[self.reliability],
                   _DURABILITY[self.durability], _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC,
                   _INFINITE, False)


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


class _McapStorage:
    """rosbags' storage-writer interface, implemented with the ``mcap`` library's writer.

    Args:
        path: the bag directory (rosbags creates it).
        compression_mode: rosbags' bag compression mode (always none here: the chunks are
            compressed by the MCAP writer instead).
        compression: MCAP chunk compression.
        chunk_size: uncompressed size [bytes] at which a chunk is closed.
    """

    def __init__(self, path: Path, compression_mode: object, *, compression: CompressionType,
                 chunk_size: int) -> None:
        self.path = path / f"{path.resolve().name}_0.mcap"
        self._stream = open(self.path, "xb")
        self.mcap = McapWriter(self._stream, chunk_size=chunk_size, compression=compression)
        self.mcap.start(profile=PROFILE, library=LIBRARY)
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[int, int] = {}
        #: Publication time [ns] of the next message written; None: its log time.
        self.publish_time_ns: int | None = None

    def add_msgtype(self, connection) -> None:
        self._schema_ids[connection.msgtype] = self.mcap.register_schema(
            name=connection.msgtype, encoding=SCHEMA_ENCODING,
            data=connection.msgdef.data.encode())

    def add_connection(self, connection, offered_qos_profiles: str) -> None:
        self._channel_ids[connection.id] = self.mcap.register_channel(
            topic=connection.topic,
            message_encoding=connection.ext.serialization_format,
            schema_id=self._schema_ids[connection.msgtype],
            metadata={"offered_qos_profiles": offered_qos_profiles,
                      "topic_type_hash": connection.digest},
        )

    def write(self, connection, timestamp: int, data: bytes) -> None:
        publish = timestamp if self.publish_time_ns is None else self.publish_time_ns
        self.mcap.add_message(self._channel_ids[connection.id], timestamp, data, publish)

    def close(self, version: int, metadata: str) -> None:
        try:
            self.mcap.add_metadata(ROSBAG2_RECORD, {"serialized_metadata": metadata})
            self.mcap.finish()
        finally:
            self._stream.close()

    def abort(self) -> None:
        self._stream.close()


class BagWriter:
    """Writes one rosbag2 bag directory (MCAP storage) as ``ros2 bag record -s mcap`` does.

    Usage::

        with BagWriter("results/run1") as bag:
            bag.add_topic("/joint_states", MsgType.JOINT_STATE)
            bag.add_metadata(CONFIG_RECORD, {CONFIG_KEY: config_text})
            bag.write("/joint_states", encoder.encode(t_ns, q, qd, tau), t_ns)

    Args:
        directory: the bag directory; created if missing, refused if not empty.
        compression: chunk compression, "zstd", "lz4" or "none".
        chunk_size: uncompressed size [bytes] at which a chunk is closed.
        metadata: MCAP metadata records to write at once, name -> {key: value}.

    Raises:
        FileExistsError: ``directory`` exists and is not an empty directory.
        ValueError: bad compression or chunk size.
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        compression: str = "zstd",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
    ) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(
                f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}"
            )
        if not isinstance(chunk_size, int) or chunk_size <= 0:
            raise ValueError(f"chunk_size must be a positive int [bytes], got {chunk_size!r}")
        self.directory = Path(directory)
        if self.directory.exists():
            if not self.directory.is_dir():
                raise FileExistsError(f"cannot write a bag to {self.directory}: not a directory")
            if any(self.directory.iterdir()):
                raise FileExistsError(
                    f"refusing to overwrite {self.directory}: the directory is not empty"
                )
            self.directory.rmdir()  # rosbags creates the bag directory itself
        self._rosbag = Writer(self.directory, version=METADATA_VERSION,
                              storage_plugin=StoragePlugin.MCAP)
        # The storage under rosbags' writer, with this bag's options (an instance attribute
        # in place of rosbags' class-level table of storage plugins).
        self._rosbag.STORAGE_PLUGINS = {StoragePlugin.MCAP: lambda path, mode: _McapStorage(
            path, mode, compression=_COMPRESSION[compression], chunk_size=chunk_size)}
        self._rosbag.open()
        self._storage: _McapStorage = self._rosbag.storage
        #: The .mcap file of the bag.
        self.path = self._storage.path
        self.file_name = self.path.name
        self._connections: dict[str, object] = {}
        self._types: dict[str, str] = {}
        self._closed = False
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    # -- setup --------------------------------------------------------------------------------

    def add_topic(self, topic: str, msg_type: str, *, qos: OfferedQos | None = None,
                  definition: str | None = None, type_hash: str | None = None) -> None:
        """Add a channel (and the schema of its type, once per type).

        Args:
            topic: fully qualified topic name, e.g. "/joint_states".
            msg_type: a message type name, e.g. "sensor_msgs/msg/JointState".
            qos: the QoS the topic's publisher offers (default reliable, volatile).
            definition: the ros2msg schema text (default: the installed definition).
            type_hash: the RIHS01 type hash (default: the installed type description's).

        Raises:
            ValueError: bad topic name, type not installed (and not given), topic already
                added, writer closed.
        """
        self._check_open()
        if not isinstance(topic, str) or not topic.startswith("/") or len(topic) < 2:
            raise ValueError(
                f"topic must be a fully qualified name like '/joint_states', got {topic!r}"
            )
        if topic in self._connections:
            raise ValueError(f"topic {topic!r} was already added (as {self._types[topic]})")
        msg_type = normalise_type(msg_type)
        definition = interfaces.ros2msg_schema(msg_type) if definition is None else definition
        type_hash = interfaces.type_hash(msg_type) if type_hash is None else type_hash
        qos = OfferedQos() if qos is None else qos
        self._connections[topic] = self._rosbag.add_connection(
            topic, msg_type, msgdef=definition, rihs01=type_hash,
            serialization_format=MESSAGE_ENCODING, offered_qos_profiles=[qos.profile()])
        self._types[topic] = msg_type

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record ``name`` with string keys and values.

        Raises:
            ValueError: non-string keys or values, the reserved name "rosbag2", writer closed.
        """
        self._check_open()
        if not isinstance(name, str) or not name:
            raise ValueError(f"metadata name must be a non-empty str, got {name!r}")
        if name == ROSBAG2_RECORD:
            raise ValueError(f"metadata name {ROSBAG2_RECORD!r} is reserved (written at close)")
        record = dict(data)
        for key, value in record.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise ValueError(
                    f"metadata {name!r}: keys and values must be str, got {key!r}: "
                    f"{type(value).__name__}"
                )
        self._storage.mcap.add_metadata(name, record)

    # -- hot path -----------------------------------------------------------------------------

    def write(
        self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Append one message.

        Args:
            topic: a topic added with :meth:`add_topic`.
            data: the CDR bytes (encapsulation header included), e.g. from a ``cdr`` encoder.
            log_time_ns: recording time [ns], >= 0.
            publish_time_ns: publication time [ns]; defaults to ``log_time_ns``.

        Raises:
            ValueError: unknown topic, bad time, writer closed.
            TypeError: ``data`` is not bytes-like, a time is not an integer.
        """
        if self._closed:
            raise ValueError(f"{self.path}: write() after close()")
        try:
            connection = self._connections[topic]
        except KeyError:
            raise ValueError(f"topic {topic!r} was not added (call add_topic first)") from None
        log_time_ns = operator.index(log_time_ns)
        if publish_time_ns is not None:
            publish_time_ns = operator.index(publish_time_ns)
        if not (0 <= log_time_ns < 2**63
                and (publish_time_ns is None or 0 <= publish_time_ns < 2**64)):
            raise ValueError(
                f"{topic}: times must be in [0, 2^63) ns, got log {log_time_ns}, "
                f"publish {publish_time_ns}"
            )
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"{topic}: data must be bytes, got {type(data).__name__}")
        self._storage.publish_time_ns = publish_time_ns
        self._rosbag.write(connection, log_time_ns, data)

    # -- results ------------------------------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        counts = self._rosbag.counts
        return {topic: counts[c.id] for topic, c in self._connections.items()}

    @property
    def types(self) -> dict[str, str]:
        """Message type per topic."""
        return dict(self._types)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Finish the MCAP file (``rosbag2`` record, summary), write metadata.yaml. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._rosbag.close()
        except WriterError as err:
            raise OSError(f"{self.directory}: the bag could not be closed: {err}") from err

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the bag is closed")


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def mcap_files(path: str | Path) -> list[Path]:
    """The .mcap files of a bag directory (from metadata.yaml if present) or of a file path.

    Raises:
        FileNotFoundError: no bag at ``path``, or a listed file is missing.
        ValueError: metadata.yaml is not rosbag2's, or the storage or compression is not
            supported.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no bag at {path}")
    if not path.is_dir():
        return [path]
    meta_path = path / "metadata.yaml"
    if not meta_path.exists():
        files = sorted(path.glob("*.mcap"))
        if not files:
            raise FileNotFoundError(f"{path}: no metadata.yaml and no .mcap file in the directory")
        return files
    try:
        document = yaml.load(meta_path.read_text(encoding="utf-8"), Loader=_YAML_LOADER)
        info = document["rosbag2_bagfile_information"]
        storage = info.get("storage_identifier", "")
        compression_mode = info.get("compression_mode", "") or ""
        relative = list(info["relative_file_paths"])
    except (yaml.YAMLError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{meta_path}: not a rosbag2 metadata file ({err!r})") from err
    if storage != STORAGE_IDENTIFIER:
        raise ValueError(
            f"{path}: storage {storage!r} is not supported, only {STORAGE_IDENTIFIER!r}"
        )
    if compression_mode:
        raise ValueError(
            f"{path}: rosbag2 {compression_mode!r} compression is not supported "
            "(decompress the bag first)"
        )
    files = []
    for rel in relative:
        candidate = path / rel
        if not candidate.exists():  # older rosbag2 stored paths relative to the parent
            candidate = path / Path(rel).name
        if not candidate.exists():
            raise FileNotFoundError(f"{path}: {rel} listed in metadata.yaml is missing")
        files.append(candidate)
    return files


class _Accumulator:
    """Messages of one topic collected while reading: log times and CDR bytes, either one
    ``bytes`` per message (``log_times``, ``payloads``) or, from the indexed reader, blocks of
    messages per chunk (``blocks``: (log times (n,) int64, payloads: (n, length) uint8 when they
    have one length, else a list of bytes), in file order)."""

    __slots__ = ("msg_type", "encoding", "schema", "count", "log_times", "payloads", "blocks")

    def __init__(self, msg_type: str, encoding: str, schema: str) -> None:
        self.msg_type = msg_type
        self.encoding = encoding
        self.schema = schema
        self.count = 0
        self.log_times: list[int] = []
        self.payloads: list[bytes] = []
        self.blocks: list[tuple[np.ndarray, np.ndarray]] = []

    def rows(self) -> tuple[np.ndarray, np.ndarray | None, list[bytes] | None]:
        """(log times (N,) int64 in log-time order (ties in file order), payloads as one
        (N, length) uint8 array if every message has the same length else None, payloads as a
        list of bytes if not)."""
        if self.blocks and not self.log_times:
            log_times = np.concatenate([t for t, _ in self.blocks])
            order = np.argsort(log_times, kind="stable")
            widths = {b.shape[1] if isinstance(b, np.ndarray) else -1 for _, b in self.blocks}
            if len(widths) == 1 and -1 not in widths:
                matrix = np.concatenate([b for _, b in self.blocks])
                return log_times[order], matrix[order], None
            rows = [row.tobytes() if isinstance(b, np.ndarray) else row
                    for _, b in self.blocks for row in b]
            return log_times[order], None, [rows[i] for i in order]
        log_times = np.asarray(self.log_times, dtype=np.int64)
        order = np.argsort(log_times, kind="stable")
        return log_times[order], None, [self.payloads[i] for i in order]


def read_bag(
    path: str | Path, *, topics: Iterable[str] | None = None, strict: bool = False
) -> Bag:
    """Read a bag directory (or one .mcap file) into numpy series, without ROS.

    Every topic is listed in ``types`` and ``counts``; the topics of the series types are
    decoded into ``topics`` (JointState -> :class:`JointStateSeries`, WrenchStamped ->
    :class:`WrenchSeries`, Float64MultiArray -> :class:`ArraySeries`, PoseStamped ->
    :class:`PoseSeries`; other types are counted, not decoded). Samples are in log-time order
    (ties in file order). JointState keeps the joint names as recorded; if later messages list
    the same joints in another order they are reordered to the first message's; an empty array
    (e.g. no effort) becomes NaN. ``metadata`` holds the MCAP metadata records.

    Args:
        path: bag directory or .mcap file.
        topics: decode only these topics (all listed topics must exist).
        strict: reject CDR with trailing bytes (as rclpy's serializer can leave after empty
            arrays); by default such messages are read.

    Raises:
        FileNotFoundError: no bag at ``path``.
        ValueError: not an MCAP file, unsupported bag, malformed message, or a topic whose
            messages cannot form one series (names, frame or length change).
    """
    files = mcap_files(path)
    wanted = None if topics is None else set(topics)
    acc: dict[str, _Accumulator] = {}
    metadata: dict[str, dict[str, str]] = {}
    # Every file through its indexes, or (if one has none) every file record by record, so
    # that the messages of one topic keep the files' order.
    if not all(_read_indexed(file, wanted, acc, metadata) for file in files):
        acc.clear()
        metadata.clear()
        for file in files:
            _read_mcap(file, wanted, acc, metadata)
    if wanted is not None and not wanted <= acc.keys():
        raise ValueError(
            f"{path}: no topic {sorted(wanted - acc.keys())} in the bag; topics: {sorted(acc)}"
        )
    bag = Bag(metadata=metadata)
    for topic, a in acc.items():
        bag.types[topic] = a.msg_type
        bag.counts[topic] = a.count
        if wanted is not None and topic not in wanted:
            continue
        if a.encoding != MESSAGE_ENCODING or a.msg_type not in _SERIES_BUILDERS:
            continue
        log_time_ns, matrix, payloads = a.rows()
        # Layouts the fast decoders do not take are read with the bag's own definition.
        types = _bag_types(a.msg_type, a.schema)
        try:
            series = None
            if matrix is not None and a.msg_type in _BULK_BUILDERS:
                series = _BULK_BUILDERS[a.msg_type](matrix, log_time_ns, types)
            if series is None:  # not every message of the one fixed layout
                if payloads is None:
                    payloads = [row.tobytes() for row in matrix]
                series = _SERIES_BUILDERS[a.msg_type](payloads, log_time_ns, strict, types)
            bag.topics[topic] = series
        except ValueError as err:
            raise ValueError(f"{path}: topic {topic!r}: {err}") from err
    return bag


@functools.lru_cache(maxsize=64)
def _bag_types(msg_type: str, schema: str) -> InstalledTypes:
    """The decoders of a topic of ``msg_type`` whose bag stores its definition as ``schema``
    (ros2msg text; empty: the installed one), its dependencies the installed ones: one per
    (type, schema text) in the process, since building a type's decoders costs tens of ms and
    a replay or a tuner reads the same kind of bag again and again."""
    return InstalledTypes(lambda t: schema if schema and t == msg_type
                          else interfaces.ros2msg_schema(t))


@contextlib.contextmanager
def _open_mcap(file: Path, errors: tuple[type[BaseException], ...]):
    """(stream, reader, summary) of one MCAP file (summary None without one), its magic
    checked; an exception of ``errors`` inside the block (a truncated or corrupt file) becomes
    a ValueError naming the file."""
    with open(file, "rb") as stream:
        if stream.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise ValueError(f"{file} is not an MCAP file (bad magic)")
        stream.seek(0)
        try:
            reader = make_reader(stream)
            yield stream, reader, reader.get_summary()
        except errors as err:  # e.g. truncated: no footer
            raise ValueError(f"{file}: unreadable MCAP ({err})") from err


def _channel_accumulator(acc: dict[str, _Accumulator], file: Path, channel: Channel,
                         schema: Schema | None) -> tuple[_Accumulator, bool]:
    """The accumulator of a channel's topic: the one in ``acc`` (its type checked against the
    channel's: ValueError naming both), or a new one (not put in ``acc``); and whether it is
    new."""
    msg_type = normalise_type(schema.name) if schema is not None else ""
    a = acc.get(channel.topic)
    if a is None:
        text = schema.data.decode("utf-8", "replace") if schema is not None else ""
        return _Accumulator(msg_type, channel.message_encoding, text), True
    if a.msg_type != msg_type:
        raise ValueError(f"{file}: topic {channel.topic!r} has type {msg_type!r} here, "
                         f"{a.msg_type!r} before")
    return a, False


def _read_mcap(
    file: Path,
    wanted: set[str] | None,
    acc: dict[str, _Accumulator],
    metadata: dict[str, dict[str, str]],
) -> None:
    """Add the channels, messages and metadata records of one MCAP file."""
    with _open_mcap(file, (McapError, OSError, struct.error)) as (_, reader, summary):
        by_channel: dict[int, _Accumulator] = {}

        def channel_acc(channel: Channel, schema: Schema | None) -> _Accumulator:
            a, new = _channel_accumulator(acc, file, channel, schema)
            if new:
                acc[channel.topic] = a
            return a

        if summary is not None:
            for channel in summary.channels.values():
                channel_acc(channel, summary.schemas.get(channel.schema_id))
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            a = by_channel.get(message.channel_id)
            if a is None:
                a = by_channel[message.channel_id] = channel_acc(channel, schema)
            a.count += 1
            if wanted is None or channel.topic in wanted:
                a.log_times.append(message.log_time)
                a.payloads.append(message.data)
        for record in reader.iter_metadata():
            metadata[record.name] = dict(record.metadata)


# MCAP Message record: opcode (1), record length (8), channel id (2), sequence (4), log time
# (8), publish time (8), then the payload; the MessageIndex of a channel in a chunk lists
# (log time, offset of the record in the uncompressed chunk) (mcap specification).
_MESSAGE_OPCODE = 0x05
_MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8
_INDEX_HEAD = struct.Struct("<BQHI")  # MessageIndex: opcode, length, channel id, records length


def _u64_column(rows: np.ndarray, start: int) -> np.ndarray:
    """Little-endian uint64 at byte ``start`` of each row of ``rows`` (N, width) uint8: (N,)."""
    return np.ascontiguousarray(rows[:, start:start + 8]).view("<u8")[:, 0]


def _windows(buf: np.ndarray, width: int) -> np.ndarray:
    """Read-only rows of ``width`` bytes of ``buf`` starting at each of its bytes (a view): the
    rows at some offsets, fancy-indexed, copy only those."""
    if width == 0 or buf.size < width:
        return np.empty((max(buf.size, 0), width), np.uint8)
    return np.lib.stride_tricks.sliding_window_view(buf, width)


def _read_indexed(
    file: Path,
    wanted: set[str] | None,
    acc: dict[str, _Accumulator],
    metadata: dict[str, dict[str, str]],
) -> bool:
    """Add the channels, messages and metadata records of one MCAP file through its summary:
    the counts from its statistics, the messages of the wanted topics from each chunk's message
    index, their payloads gathered in bulk (one array per chunk and topic where the messages
    have one length). False (nothing added) if the file has no summary, statistics, chunk
    indexes or message indexes to read it so; :func:`_read_mcap` then reads it record by
    record."""
    with _open_mcap(file, (McapError, OSError, struct.error, IndexError)) as (
            stream, reader, summary):
        if (summary is None or summary.statistics is None or not summary.chunk_indexes
                or any(not c.message_index_offsets for c in summary.chunk_indexes)):
            return False
        counts = summary.statistics.channel_message_counts
        picked: dict[int, _Accumulator] = {}
        added: list[tuple[str, _Accumulator | None]] = []
        for cid, channel in summary.channels.items():
            a, new = _channel_accumulator(acc, file, channel,
                                          summary.schemas.get(channel.schema_id))
            if new:
                added.append((channel.topic, a))
            if wanted is None or channel.topic in wanted:
                picked[cid] = a
        blocks: list[tuple[_Accumulator, np.ndarray, np.ndarray]] = []
        for chunk_index in summary.chunk_indexes:
            found = _chunk_blocks(stream, chunk_index, picked)
            if found is None:
                return False
            blocks.extend(found)
        records = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
    for topic, a in added:
        acc[topic] = a
    for cid, channel in summary.channels.items():
        acc[channel.topic].count += int(counts.get(cid, 0))
    for a, log_times, _, payloads in blocks:
        a.blocks.append((log_times, payloads))
    metadata.update(records)
    return True


def _chunk_blocks(stream, chunk_index: ChunkIndex, picked: dict):
    """The messages of the picked channels (channel id -> key) in one chunk: [(key, log times
    (n,), publish times (n,), payloads (n, length) uint8, or a list of bytes where their lengths
    differ)] in file order, one entry per channel; None if a message index does not match the
    chunk."""
    wanted = [cid for cid in picked if cid in chunk_index.message_index_offsets]
    if not wanted:
        return []
    stream.seek(chunk_index.chunk_start_offset + 1 + 8)
    chunk = Chunk.read(ReadDataStream(stream))
    data_stream, size = get_chunk_data_stream(chunk)
    buf = np.frombuffer(data_stream.read(size), np.uint8)
    heads = _windows(buf, _MESSAGE_HEAD)  # one view a chunk, shared by its channels
    payload_windows: dict[int, np.ndarray] = {}  # by payload length
    out = []
    for cid in wanted:
        stream.seek(chunk_index.message_index_offsets[cid])
        opcode, _, channel_id, length = _INDEX_HEAD.unpack(stream.read(_INDEX_HEAD.size))
        if channel_id != cid or length % 16:
            return None
        offsets = np.frombuffer(stream.read(length), "<u8").reshape(-1, 2)[:, 1].astype(np.int64)
        if offsets.size == 0:
            continue
        offsets.sort(kind="stable")  # file order
        if offsets[-1] + _MESSAGE_HEAD > buf.size:
            return None
        head = heads[offsets]  # (n, _MESSAGE_HEAD): each message record's head
        if np.any(head[:, 0] != _MESSAGE_OPCODE):
            return None
        sizes = _u64_column(head, 1).astype(np.int64) - (_MESSAGE_HEAD - 9)
        log_times = _u64_column(head, 15).astype(np.int64)
        publish_times = _u64_column(head, 23)
        if np.any(sizes < 0) or np.any(offsets + _MESSAGE_HEAD + sizes > buf.size):
            return None
        start = offsets + _MESSAGE_HEAD
        if np.all(sizes == sizes[0]):  # rows of a read-only sliding window: one copy a row
            width = int(sizes[0])
            window = payload_windows.get(width)
            if window is None:
                window = payload_windows[width] = _windows(buf, width)
            payloads = window[start]
        else:
            payloads = [buf[b:b + k].tobytes() for b, k in zip(start, sizes, strict=True)]
        out.append((picked[cid], log_times, publish_times, payloads))
    return out


def raw_messages(path: str | Path, topics: Iterable[str]) -> list[tuple[str, int, int, bytes]]:
    """The messages of ``topics`` undecoded: ``(topic, log_time_ns, publish_time_ns, CDR
    bytes)`` in log-time order (ties in file order), read through the files' message indexes
    where they have them, else record by record."""
    wanted = set(topics)
    out: list[tuple[str, int, int, bytes]] = []
    for file in mcap_files(path):
        with open(file, "rb") as stream:
            try:
                reader = make_reader(stream)
                summary = reader.get_summary()
                blocks = None
                if summary is not None and summary.chunk_indexes and all(
                        c.message_index_offsets for c in summary.chunk_indexes):
                    picked = {cid: c.topic for cid, c in summary.channels.items()
                              if c.topic in wanted}
                    blocks = []
                    for chunk_index in summary.chunk_indexes:
                        found = _chunk_blocks(stream, chunk_index, picked)
                        if found is None:
                            blocks = None
                            break
                        blocks.extend(found)
                if blocks is not None:
                    for topic, log_times, publish_times, payloads in blocks:
                        rows = (payloads if isinstance(payloads, list)
                                else [row.tobytes() for row in payloads])
                        out.extend(zip([topic] * len(rows), log_times.tolist(),
                                       publish_times.tolist(), rows, strict=True))
                else:
                    stream.seek(0)
                    for _, channel, message in make_reader(stream).iter_messages(
                            topics=list(wanted), log_time_order=False):
                        out.append((channel.topic, message.log_time, message.publish_time,
                                    message.data))
            except (McapError, OSError, struct.error, IndexError) as err:
                raise ValueError(f"{file}: unreadable MCAP ({err})") from err
    out.sort(key=lambda m: m[1])
    return out


def topic_types(path: str | Path) -> dict[str, str]:
    """Topic -> message type name of a bag (from the MCAP summaries, else by reading it)."""
    out: dict[str, str] = {}
    for file in mcap_files(path):
        with open(file, "rb") as stream:
            try:
                summary = make_reader(stream).get_summary()
            except (McapError, OSError, struct.error) as err:
                raise ValueError(f"{file}: unreadable MCAP ({err})") from err
        if summary is None:
            return dict(read_bag(path, topics=()).types)
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            out[channel.topic] = normalise_type(schema.name) if schema is not None else ""
    return out


def _layout_rows(matrix: np.ndarray, checks) -> bool:
    """Whether every row of ``matrix`` (N, length) has the CDR little-endian encapsulation and
    the constant bytes ``checks`` [(start, end, bytes)] of a fixed layout."""
    if not np.all(matrix[:, 1] == cdr.ENCAPSULATION[1]) or not np.all(matrix[:, 0] == 0):
        return False
    return all(np.array_equal(matrix[:, start:end],
                              np.broadcast_to(np.frombuffer(seg, np.uint8), (len(matrix),
                                                                              end - start)))
               for start, end, seg in checks)


def _stamp_column(matrix: np.ndarray) -> np.ndarray:
    """(N,) int64 header stamps [ns] at the head of each CDR row (int32 sec, uint32 nanosec)."""
    head = len(cdr.ENCAPSULATION)
    sec = np.ascontiguousarray(matrix[:, head:head + 4]).view("<i4")[:, 0].astype(np.int64)
    nsec = np.ascontiguousarray(matrix[:, head + 4:head + 8]).view("<u4")[:, 0].astype(np.int64)
    return sec * 1_000_000_000 + nsec


def _f64_columns(matrix: np.ndarray, start: int, n: int) -> np.ndarray:
    """(N, n) float64 at byte ``start`` of each row."""
    return np.ascontiguousarray(matrix[:, start:start + 8 * n]).view("<f8")


def _bulk_joint_state(matrix, log_time_ns, types) -> JointStateSeries | None:
    """The series of JointState rows that all have the first message's fixed layout (the
    decoder's byte checks applied to every row at once), else None."""
    first = _first([matrix[0].tobytes()], MsgType.JOINT_STATE, types, False)
    names = tuple(first.name)
    n = len(names)
    present = tuple(len(a) > 0 for a in (first.position, first.velocity, first.effort))
    layout = cdr.JointStateDecoder(names, first.header.frame_id, present, types=types).layout
    if matrix.shape[1] != layout.length or not _layout_rows(matrix, layout.checks):
        return None
    arrays = [np.full((len(matrix), n), np.nan) if start is None
              else _f64_columns(matrix, start, n) for start in layout.starts]
    return JointStateSeries(stamp_ns=_stamp_column(matrix), log_time_ns=log_time_ns,
                            names=names, position=arrays[0], velocity=arrays[1],
                            effort=arrays[2])


def _bulk_wrench(matrix, log_time_ns, types) -> WrenchSeries | None:
    """The series of WrenchStamped rows that all have the first message's frame, else None."""
    first = _first([matrix[0].tobytes()], MsgType.WRENCH_STAMPED, types, False)
    decoder = cdr.WrenchStampedDecoder(first.header.frame_id, types=types)
    layout = decoder.layout
    if matrix.shape[1] != layout.length or not _layout_rows(matrix, layout.checks):
        return None
    values = _f64_columns(matrix, layout.starts[0], 6)
    return WrenchSeries(stamp_ns=_stamp_column(matrix), log_time_ns=log_time_ns,
                        frame_id=decoder.frame_id, force=values[:, :3].copy(),
                        torque=values[:, 3:].copy())


def _bulk_array(matrix, log_time_ns, types) -> ArraySeries | None:
    """The series of Float64MultiArray rows that all have the first message's length and no
    dims, else None."""
    first = _first([matrix[0].tobytes()], MsgType.FLOAT64_MULTI_ARRAY, types, False)
    decoder = cdr.Float64MultiArrayDecoder(len(first.data), types=types)
    layout = decoder.layout
    if matrix.shape[1] != layout.length or not _layout_rows(matrix, layout.checks):
        return None
    return ArraySeries(log_time_ns=log_time_ns,
                       data=_f64_columns(matrix, layout.starts[0], decoder.length))


def _decode_all(decode, payloads: list[bytes], strict: bool) -> list:
    """Decode every payload, naming the message index in errors."""
    out = []
    for i, payload in enumerate(payloads):
        try:
            out.append(decode(payload, strict=strict))
        except ValueError as err:
            raise ValueError(f"message {i}: {err}") from err
    return out


def _first(payloads: list[bytes], msg_type: str, types: InstalledTypes, strict: bool):
    """The first message as a library object (it sets the fast decoder's layout), or None."""
    if not payloads:
        return None
    try:
        return types.deserialize(payloads[0], msg_type, strict=strict)
    except ValueError as err:
        raise ValueError(f"message 0: {err}") from err


def _same_frame(msgs: list, what: str) -> str:
    """The frame_id shared by all messages (ValueError if it changes)."""
    frame_id = msgs[0].frame_id if msgs else ""
    for i, m in enumerate(msgs):
        if m.frame_id != frame_id:
            raise ValueError(
                f"{what} frame_id changes from {frame_id!r} to {m.frame_id!r} at message {i}"
            )
    return frame_id


def _stamps(msgs: list) -> np.ndarray:
    """(N,) int64 header stamps [ns]."""
    return np.fromiter((m.stamp_ns for m in msgs), dtype=np.int64, count=len(msgs))


def _joint_state_series(payloads: list[bytes], log_time_ns: np.ndarray, strict: bool,
                        types: InstalledTypes) -> JointStateSeries:
    first = _first(payloads, MsgType.JOINT_STATE, types, strict)
    names: tuple[str, ...] = tuple(first.name) if first is not None else ()
    n = len(names)
    frame_id = first.header.frame_id if first is not None else ""
    present = ((True, True, True) if first is None
               else tuple(len(a) > 0 for a in (first.position, first.velocity, first.effort)))
    decoder = cdr.JointStateDecoder(names, frame_id, present, types=types)
    msgs = _decode_all(decoder.decode, payloads, strict)
    out = np.full((3, len(msgs), n), np.nan)
    for i, m in enumerate(msgs):
        index = slice(None)
        if m.names != names:
            if sorted(m.names) != sorted(names):
                raise ValueError(f"joint names change from {names} to {m.names} at message {i}")
            index = [m.names.index(name) for name in names]
        for k, values in enumerate((m.position, m.velocity, m.effort)):
            if len(values) == n:
                out[k, i] = values[index]
            elif len(values):
                raise ValueError(f"message {i} has {len(values)} values for {n} joints")
    return JointStateSeries(
        stamp_ns=_stamps(msgs),
        log_time_ns=log_time_ns,
        names=tuple(names),
        position=out[0],
        velocity=out[1],
        effort=out[2],
    )


def _wrench_series(payloads: list[bytes], log_time_ns: np.ndarray, strict: bool,
                   types: InstalledTypes) -> WrenchSeries:
    first = _first(payloads, MsgType.WRENCH_STAMPED, types, strict)
    decoder = cdr.WrenchStampedDecoder(first.header.frame_id if first is not None else "",
                                       types=types)
    msgs = _decode_all(decoder.decode, payloads, strict)
    return WrenchSeries(
        stamp_ns=_stamps(msgs),
        log_time_ns=log_time_ns,
        frame_id=_same_frame(msgs, "WrenchStamped"),
        force=np.array([m.force for m in msgs]).reshape(len(msgs), 3),
        torque=np.array([m.torque for m in msgs]).reshape(len(msgs), 3),
    )


def _pose_series(payloads: list[bytes], log_time_ns: np.ndarray, strict: bool,
                 types: InstalledTypes) -> PoseSeries:
    n = len(payloads)
    stamp_ns = np.zeros(n, np.int64)
    values = np.zeros((n, 7))
    frame_id = ""
    for i, payload in enumerate(payloads):
        try:
            m = types.deserialize(payload, MsgType.POSE_STAMPED, strict=strict)
        except ValueError as err:
            raise ValueError(f"message {i}: {err}") from err
        if i == 0:
            frame_id = m.header.frame_id
        elif m.header.frame_id != frame_id:
            raise ValueError(f"PoseStamped frame_id changes from {frame_id!r} to "
                             f"{m.header.frame_id!r} at message {i}")
        p, o = m.pose.position, m.pose.orientation
        stamp_ns[i] = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        values[i] = (p.x, p.y, p.z, o.x, o.y, o.z, o.w)
    return PoseSeries(
        stamp_ns=stamp_ns,
        log_time_ns=log_time_ns,
        frame_id=frame_id,
        position=values[:, :3],
        orientation_xyzw=values[:, 3:],
    )


def _array_series(payloads: list[bytes], log_time_ns: np.ndarray, strict: bool,
                  types: InstalledTypes) -> ArraySeries:
    first = _first(payloads, MsgType.FLOAT64_MULTI_ARRAY, types, strict)
    k = len(first.data) if first is not None else 0
    decoder = cdr.Float64MultiArrayDecoder(k, types=types)
    rows = _decode_all(decoder.decode, payloads, strict)
    for i, row in enumerate(rows):
        if len(row) != k:
            raise ValueError(f"length changes from {k} to {len(row)} at message {i}")
    data = np.array(rows).reshape(len(rows), k)
    return ArraySeries(log_time_ns=log_time_ns, data=data)


_SERIES_BUILDERS = MappingProxyType(
    {
        MsgType.JOINT_STATE: _joint_state_series,
        MsgType.WRENCH_STAMPED: _wrench_series,
        MsgType.POSE_STAMPED: _pose_series,
        MsgType.FLOAT64_MULTI_ARRAY: _array_series,
    }
)

#: Builders of the series of a topic whose messages all have one fixed layout, from the
#: (N, length) payload array in one pass (None: not that layout; the per-message builders of
#: :data:`_SERIES_BUILDERS` then read them, with the same numbers).
_BULK_BUILDERS = MappingProxyType(
    {
        MsgType.JOINT_STATE: _bulk_joint_state,
        MsgType.WRENCH_STAMPED: _bulk_wrench,
        MsgType.FLOAT64_MULTI_ARRAY: _bulk_array,
    }
)
