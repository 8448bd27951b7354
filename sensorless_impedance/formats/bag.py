"""The recording format: a rosbag2 bag directory with MCAP storage, written and read without ROS.

A bag is what ``ros2 bag record -s mcap`` on Jazzy writes::

    DIR/metadata.yaml       rosbag2 metadata, version 9
    DIR/DIR_0.mcap          MCAP, profile "ros2"

In the MCAP file there is one schema per message type (name ``sensor_msgs/msg/JointState``,
encoding ``ros2msg``, data the .msg text with its dependencies, see :data:`cdr.SCHEMAS`) and one
channel per topic (message encoding ``cdr``, metadata ``offered_qos_profiles`` and
``topic_type_hash``). At close a metadata record ``rosbag2`` holds the bag metadata as YAML under
``serialized_metadata`` (rosbag2 reads it when the .mcap file is opened on its own), and
metadata.yaml is written next to the file. Any number of further metadata records can be added;
this package stores its run configuration as record ``sensorless_impedance``, key
``config_yaml``.

Time stamps are integer nanoseconds: ``log_time_ns`` is the time a message was recorded (the
rosbag2 ``recv_timestamp``), ``publish_time_ns`` when it was published (``send_timestamp``;
defaults to the log time).

Where this differs from rosbag2 (all allowed by the MCAP and rosbag2 formats): the MCAP library
string names this package and mcap-python; chunks are zstd-compressed by default (rosbag2's
default is uncompressed; any MCAP reader decompresses either) and carry CRCs.

No rclpy import here: the ROS-free runner uses this module.
"""

from __future__ import annotations

import json
import operator
import re
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Schema
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from sensorless_impedance import __version__
from sensorless_impedance.formats import cdr
from sensorless_impedance.formats.cdr import MsgType
from sensorless_impedance.core.series import (
    ArraySeries,
    Bag,
    JointStateSeries,
    PoseSeries,
    WrenchSeries,
)

#: rosbag2 metadata version that Jazzy writes (QoS profiles as YAML lists with named policies).
METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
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
_COMPRESSION = MappingProxyType(
    {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
)
# RMW_DURATION_INFINITE as rmw reports it for deadline, lifespan and liveliness lease [s, ns].
_INFINITE = (9223372036, 854775807)
_RELIABILITY = ("reliable", "best_effort")
_DURABILITY = ("volatile", "transient_local")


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
                f"reliability must be one of {_RELIABILITY}, got {self.reliability!r}"
            )
        if self.durability not in _DURABILITY:
            raise ValueError(
                f"durability must be one of {_DURABILITY}, got {self.durability!r}"
            )

    def yaml_lines(self) -> list[str]:
        """The profile as a one-element YAML sequence, in yaml-cpp's layout (no indent)."""
        sec, nsec = _INFINITE
        infinite = [f"    sec: {sec}", f"    nsec: {nsec}"]
        return [
            "- history: unknown",
            "  depth: 0",
            f"  reliability: {self.reliability}",
            f"  durability: {self.durability}",
            "  deadline:",
            *infinite,
            "  lifespan:",
            *infinite,
            "  liveliness: automatic",
            "  liveliness_lease_duration:",
            *infinite,
            "  avoid_ros_namespace_conventions: false",
        ]


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------

_PLAIN_SCALAR = re.compile(r"[A-Za-z_/][A-Za-z0-9_./\-]*\Z")
_YAML_WORDS = frozenset({"true", "false", "yes", "no", "on", "off", "null", "y", "n"})


def _yaml_str(value: str) -> str:
    """A YAML scalar for ``value``: plain when unambiguous, else double-quoted (as JSON)."""
    if _PLAIN_SCALAR.match(value) and value.lower() not in _YAML_WORDS:
        return value
    return json.dumps(value, ensure_ascii=False)


@dataclass(frozen=True)
class _Topic:
    name: str
    msg_type: str
    qos: OfferedQos
    channel_id: int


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
        self.directory.mkdir(parents=True, exist_ok=True)
        self.file_name = f"{self.directory.resolve().name}_0.mcap"
        #: The .mcap file of the bag.
        self.path = self.directory / self.file_name
        self._stream = open(self.path, "xb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(
            self._stream, chunk_size=chunk_size, compression=_COMPRESSION[compression]
        )
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._schema_ids: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._channel_ids: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._t_min = 2**64
        self._t_max = -1
        self._closed = False
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    # -- setup --------------------------------------------------------------------------------

    def add_topic(self, topic: str, msg_type: str, *, qos: OfferedQos | None = None) -> None:
        """Add a channel (and the schema of its type, once per type).

        Args:
            topic: fully qualified topic name, e.g. "/joint_states".
            msg_type: one of :data:`cdr.SUPPORTED_TYPES`, e.g. "sensor_msgs/msg/JointState".
            qos: the QoS the topic's publisher offers (default reliable, volatile).

        Raises:
            ValueError: bad topic name, unsupported type, topic already added, writer closed.
        """
        self._check_open()
        if not isinstance(topic, str) or not topic.startswith("/") or len(topic) < 2:
            raise ValueError(
                f"topic must be a fully qualified name like '/joint_states', got {topic!r}"
            )
        if msg_type not in cdr.SCHEMAS:
            raise ValueError(
                f"unsupported message type {msg_type!r}; supported: {cdr.SUPPORTED_TYPES}"
            )
        if topic in self._topics:
            raise ValueError(
                f"topic {topic!r} was already added (as {self._topics[topic].msg_type})"
            )
        qos = OfferedQos() if qos is None else qos
        schema_id = self._schema_ids.get(msg_type)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=msg_type, encoding=SCHEMA_ENCODING, data=cdr.SCHEMAS[msg_type].encode()
            )
            self._schema_ids[msg_type] = schema_id
        channel_id = self._writer.register_channel(
            topic=topic,
            message_encoding=MESSAGE_ENCODING,
            schema_id=schema_id,
            metadata={
                "offered_qos_profiles": "\n".join(qos.yaml_lines()),
                "topic_type_hash": cdr.TYPE_DESCRIPTION_HASHES[msg_type],
            },
        )
        self._topics[topic] = _Topic(topic, msg_type, qos, channel_id)
        self._channel_ids[topic] = channel_id
        self._counts[topic] = 0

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
        self._writer.add_metadata(name, record)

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
            channel_id = self._channel_ids[topic]
        except KeyError:
            raise ValueError(f"topic {topic!r} was not added (call add_topic first)") from None
        log_time_ns = operator.index(log_time_ns)
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        else:
            publish_time_ns = operator.index(publish_time_ns)
        if not (0 <= log_time_ns < 2**64 and 0 <= publish_time_ns < 2**64):
            raise ValueError(
                f"{topic}: times must be in [0, 2^64) ns, got log {log_time_ns}, "
                f"publish {publish_time_ns}"
            )
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"{topic}: data must be bytes, got {type(data).__name__}")
        self._writer.add_message(channel_id, log_time_ns, data, publish_time_ns)
        self._counts[topic] += 1
        if log_time_ns < self._t_min:
            self._t_min = log_time_ns
        if log_time_ns > self._t_max:
            self._t_max = log_time_ns

    # -- results ------------------------------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return dict(self._counts)

    @property
    def types(self) -> dict[str, str]:
        """Message type per topic."""
        return {name: t.msg_type for name, t in self._topics.items()}

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Finish the MCAP file (``rosbag2`` record, summary), write metadata.yaml. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            body = self._metadata_lines()
            self._writer.add_metadata(ROSBAG2_RECORD, {"serialized_metadata": "\n".join(body)})
            self._writer.finish()
        finally:
            self._stream.close()
        text = "\n".join(["rosbag2_bagfile_information:", *("  " + line for line in body)])
        (self.directory / "metadata.yaml").write_text(text + "\n", encoding="utf-8")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the bag is closed")

    def _metadata_lines(self) -> list[str]:
        """rosbag2 BagMetadata (version 9) as YAML lines in yaml-cpp's layout, no root key."""
        total = sum(self._counts.values())
        start = self._t_min if total else 0
        duration = self._t_max - self._t_min if total else 0
        lines = [
            f"version: {METADATA_VERSION}",
            f"storage_identifier: {STORAGE_IDENTIFIER}",
            "duration:",
            f"  nanoseconds: {duration}",
            "starting_time:",
            f"  nanoseconds_since_epoch: {start}",
            f"message_count: {total}",
        ]
        if self._topics:
            lines.append("topics_with_message_count:")
            for t in self._topics.values():
                lines += [
                    "  - topic_metadata:",
                    f"      name: {_yaml_str(t.name)}",
                    f"      type: {t.msg_type}",
                    f"      serialization_format: {MESSAGE_ENCODING}",
                    "      offered_qos_profiles:",
                    *("        " + line for line in t.qos.yaml_lines()),
                    f"      type_description_hash: {cdr.TYPE_DESCRIPTION_HASHES[t.msg_type]}",
                    f"    message_count: {self._counts[t.name]}",
                ]
        else:
            lines.append("topics_with_message_count: []")
        file_name = _yaml_str(self.file_name)
        lines += [
            'compression_format: ""',
            'compression_mode: ""',
            "relative_file_paths:",
            f"  - {file_name}",
            "files:",
            f"  - path: {file_name}",
            "    starting_time:",
            f"      nanoseconds_since_epoch: {start}",
            "    duration:",
            f"      nanoseconds: {duration}",
            f"    message_count: {total}",
            "custom_data: ~",
            f"ros_distro: {ROS_DISTRO}",
        ]
        return lines


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def _normalise_type(name: str) -> str:
    """'pkg/Name' (ROS 1 style, used by some writers) -> 'pkg/msg/Name'; others unchanged."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _mcap_files(path: Path) -> list[Path]:
    """The .mcap files of a bag directory (from metadata.yaml if present) or of a file path."""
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
        document = yaml.safe_load(meta_path.read_text(encoding="utf-8"))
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
    """Messages of one topic collected while reading: log times and CDR bytes."""

    __slots__ = ("msg_type", "encoding", "count", "log_times", "payloads")

    def __init__(self, msg_type: str, encoding: str) -> None:
        self.msg_type = msg_type
        self.encoding = encoding
        self.count = 0
        self.log_times: list[int] = []
        self.payloads: list[bytes] = []


def read_bag(
    path: str | Path, *, topics: Iterable[str] | None = None, strict: bool = False
) -> Bag:
    """Read a bag directory (or one .mcap file) into numpy series, without ROS.

    Every topic is listed in ``types`` and ``counts``; the topics of the supported types are
    decoded into ``topics`` (JointState -> :class:`JointStateSeries`, WrenchStamped ->
    :class:`WrenchSeries`, Float64MultiArray -> :class:`ArraySeries`, PoseStamped ->
    :class:`PoseSeries`; Clock and unknown types are counted, not decoded). Samples are in
    log-time order (ties in file order). JointState keeps the joint names as recorded; if later
    messages list the same joints in another order they are reordered to the first message's;
    an empty array (e.g. no effort) becomes NaN. ``metadata`` holds the MCAP metadata records.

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
    files = _mcap_files(Path(path))
    wanted = None if topics is None else set(topics)
    acc: dict[str, _Accumulator] = {}
    metadata: dict[str, dict[str, str]] = {}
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
        log_times = np.asarray(a.log_times, dtype=np.int64)
        order = np.argsort(log_times, kind="stable")
        log_time_ns = log_times[order]
        payloads = [a.payloads[i] for i in order]
        try:
            bag.topics[topic] = _SERIES_BUILDERS[a.msg_type](payloads, log_time_ns, strict)
        except ValueError as err:
            raise ValueError(f"{path}: topic {topic!r}: {err}") from err
    return bag


def _read_mcap(
    file: Path,
    wanted: set[str] | None,
    acc: dict[str, _Accumulator],
    metadata: dict[str, dict[str, str]],
) -> None:
    """Add the channels, messages and metadata records of one MCAP file."""
    with open(file, "rb") as stream:
        if stream.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise ValueError(f"{file} is not an MCAP file (bad magic)")
        stream.seek(0)
        try:
            reader = make_reader(stream)
            summary = reader.get_summary()
            by_channel: dict[int, _Accumulator] = {}

            def channel_acc(channel: Channel, schema: Schema | None) -> _Accumulator:
                msg_type = _normalise_type(schema.name) if schema is not None else ""
                a = acc.get(channel.topic)
                if a is None:
                    a = acc[channel.topic] = _Accumulator(msg_type, channel.message_encoding)
                elif a.msg_type != msg_type:
                    raise ValueError(
                        f"{file}: topic {channel.topic!r} has type {msg_type!r} here, "
                        f"{a.msg_type!r} before"
                    )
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
        except (McapError, OSError, struct.error) as err:  # e.g. truncated: no footer
            raise ValueError(f"{file}: unreadable MCAP ({err})") from err


def _decode_all(decode: Callable[..., Any], payloads: list[bytes], strict: bool) -> list:
    """Decode every payload, naming the message index in errors."""
    out = []
    for i, payload in enumerate(payloads):
        try:
            out.append(decode(payload, strict=strict))
        except ValueError as err:
            raise ValueError(f"message {i}: {err}") from err
    return out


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


def _joint_state_series(
    payloads: list[bytes], log_time_ns: np.ndarray, strict: bool
) -> JointStateSeries:
    msgs = _decode_all(cdr.decode_joint_state, payloads, strict)
    names = msgs[0].names if msgs else ()
    n = len(names)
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


def _wrench_series(payloads: list[bytes], log_time_ns: np.ndarray, strict: bool) -> WrenchSeries:
    msgs = _decode_all(cdr.decode_wrench_stamped, payloads, strict)
    return WrenchSeries(
        stamp_ns=_stamps(msgs),
        log_time_ns=log_time_ns,
        frame_id=_same_frame(msgs, "WrenchStamped"),
        force=np.array([m.force for m in msgs]).reshape(len(msgs), 3),
        torque=np.array([m.torque for m in msgs]).reshape(len(msgs), 3),
    )


def _pose_series(payloads: list[bytes], log_time_ns: np.ndarray, strict: bool) -> PoseSeries:
    msgs = _decode_all(cdr.decode_pose_stamped, payloads, strict)
    return PoseSeries(
        stamp_ns=_stamps(msgs),
        log_time_ns=log_time_ns,
        frame_id=_same_frame(msgs, "PoseStamped"),
        position=np.array([m.position for m in msgs]).reshape(len(msgs), 3),
        orientation_xyzw=np.array([m.orientation_xyzw for m in msgs]).reshape(len(msgs), 4),
    )


def _array_series(payloads: list[bytes], log_time_ns: np.ndarray, strict: bool) -> ArraySeries:
    msgs = _decode_all(cdr.decode_float64_multi_array, payloads, strict)
    k = len(msgs[0].data) if msgs else 0
    for i, m in enumerate(msgs):
        if len(m.data) != k:
            raise ValueError(f"length changes from {k} to {len(m.data)} at message {i}")
    data = np.array([m.data for m in msgs]).reshape(len(msgs), k)
    return ArraySeries(log_time_ns=log_time_ns, data=data)


_SERIES_BUILDERS = MappingProxyType(
    {
        MsgType.JOINT_STATE: _joint_state_series,
        MsgType.WRENCH_STAMPED: _wrench_series,
        MsgType.POSE_STAMPED: _pose_series,
        MsgType.FLOAT64_MULTI_ARRAY: _array_series,
    }
)
