"""CDR wire format of the message types in this package's recordings (no ROS import).

Format
------
Plain CDR (XCDR1) little-endian, as rmw_fastrtps and ``rclpy.serialization`` produce it: a
4-byte encapsulation header ``00 01 00 00`` (CDR_LE, options 0), then the fields in .msg order.
Every primitive is aligned to its own size (8 for float64), counted from the first byte AFTER the
encapsulation header. Strings are a uint32 length that counts the terminating NUL, the UTF-8
bytes and the NUL. Sequences are a uint32 element count, then the elements; an empty float64
sequence has no alignment padding. Padding bytes are written as zeros (Fast-CDR leaves them
uninitialised, so compare encodings with padding masked).

Encoders produce exactly the CDR bytes and nothing after them. (``rclpy.serialization.
serialize_message`` may append trailing bytes after empty sequences; strict readers reject those.)
The encoder classes precompute everything that does not change from one message to the next, so
``encode`` packs only the stamp and the arrays (about a microsecond per message, see
:func:`bench_encoders`).

Decoders return numpy arrays (read-only views into the message bytes) in small named tuples and
raise ``ValueError`` naming what is malformed: truncated buffer, bad encapsulation, a length that
does not fit, a string that is not NUL-terminated or not UTF-8, trailing bytes (``strict=True``).

Schemas
-------
:data:`SCHEMAS` holds, for each supported type, the ``ros2msg`` text that ``ros2 bag record -s
mcap`` stores as the MCAP schema: the type's .msg file, then for each dependency (depth first, in
sorted order, each once) a line of 80 ``=``, a line ``MSG: pkg/Name`` and that type's .msg file.
The .msg texts are Jazzy's, verbatim (comments included) so the schema bytes match rosbag2's.

Time stamps are integer nanoseconds [ns]; ``builtin_interfaces/Time`` is ``sec = floor(t / 1e9)``,
``nanosec = t - 1e9 sec`` (so -1.7 s is ``{sec: -2, nanosec: 3e8}``), ``sec`` an int32.
"""

from __future__ import annotations

import re
import struct
import timeit
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

#: Encapsulation header: CDR little-endian (0x0001), options 0.
ENCAPSULATION = b"\x00\x01\x00\x00"

_F64 = np.dtype("<f8")
_NS_PER_S = 1_000_000_000
_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")


class MsgType:
    """ROS type names of the supported messages (as in channels, schemas and metadata.yaml)."""

    JOINT_STATE = "sensor_msgs/msg/JointState"
    WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
    FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
    POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
    CLOCK = "rosgraph_msgs/msg/Clock"


#: Every type this module encodes and decodes.
SUPPORTED_TYPES: tuple[str, ...] = (
    MsgType.JOINT_STATE,
    MsgType.WRENCH_STAMPED,
    MsgType.FLOAT64_MULTI_ARRAY,
    MsgType.POSE_STAMPED,
    MsgType.CLOCK,
)

#: RIHS01 type description hashes of Jazzy's definitions (rosidl ``type_hashes``), which rosbag2
#: stores as ``type_description_hash`` (metadata.yaml) and ``topic_type_hash`` (channel metadata).
TYPE_DESCRIPTION_HASHES: Mapping[str, str] = MappingProxyType(
    {
        MsgType.JOINT_STATE:
            "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
        MsgType.WRENCH_STAMPED:
            "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77",
        MsgType.FLOAT64_MULTI_ARRAY:
            "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f",
        MsgType.POSE_STAMPED:
            "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
        MsgType.CLOCK:
            "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
    }
)

# Jazzy's .msg files (common_interfaces 5.3, rcl_interfaces 2.0), verbatim; keyed as the
# dependency lines of a schema name them ("pkg/Name").
_MSG_FILES: Mapping[str, str] = MappingProxyType(
    {
    "builtin_interfaces/Time": """\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds component.\x20
# e.g.
# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}
# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}
uint32 nanosec
""",
    "std_msgs/Header": """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
""",
    "sensor_msgs/JointState": """\
# This is a message that holds data to describe the state of a set of torque controlled joints.
#
# The state of each joint (revolute or prismatic) is defined by:
#  * the position of the joint (rad or m),
#  * the velocity of the joint (rad/s or m/s) and
#  * the effort that is applied in the joint (Nm or N).
#
# Each joint is uniquely identified by its name
# The header specifies the time at which the joint states were recorded. All the joint states
# in one message have to be recorded at the same time.
#
# This message consists of a multiple arrays, one for each part of the joint state.
# The goal is to make each of the fields optional. When e.g. your joints have no
# effort associated with them, you can leave the effort array empty.
#
# All arrays in this message should have the same size, or be empty.
# This is the only way to uniquely associate the joint name with the correct
# states.

std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort
""",
    "geometry_msgs/Vector3": """\
# This represents a vector in free space.

# This is semantically different than a point.
# A vector is always anchored at the origin.
# When a transform is applied to a vector, only the rotational component is applied.

float64 x
float64 y
float64 z
""",
    "geometry_msgs/Wrench": """\
# This represents force in free space, separated into its linear and angular parts.

Vector3  force
Vector3  torque
""",
    "geometry_msgs/WrenchStamped": """\
# A wrench with reference coordinate frame and timestamp

std_msgs/Header header
Wrench wrench
""",
    "geometry_msgs/Point": """\
# This contains the position of a point in free space
float64 x
float64 y
float64 z
""",
    "geometry_msgs/Quaternion": """\
# This represents an orientation in free space in quaternion form.

float64 x 0
float64 y 0
float64 z 0
float64 w 1
""",
    "geometry_msgs/Pose": """\
# A representation of pose in free space, composed of position and orientation.

Point position
Quaternion orientation
""",
    "geometry_msgs/PoseStamped": """\
# A Pose with reference coordinate frame and timestamp

std_msgs/Header header
Pose pose
""",
    "std_msgs/MultiArrayDimension": """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

string label   # label of given dimension
uint32 size    # size of given dimension (in type units)
uint32 stride  # stride of given dimension
""",
    "std_msgs/MultiArrayLayout": """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

# The multiarray declares a generic multi-dimensional array of a
# particular data type.  Dimensions are ordered from outer most
# to inner most.
#
# Accessors should ALWAYS be written in terms of dimension stride
# and specified outer-most dimension first.
#
# multiarray(i,j,k) = data[data_offset + dim_stride[1]*i + dim_stride[2]*j + k]
#
# A standard, 3-channel 640x480 image with interleaved color channels
# would be specified as:
#
# dim[0].label  = "height"
# dim[0].size   = 480
# dim[0].stride = 3*640*480 = 921600  (note dim[0] stride is just size of image)
# dim[1].label  = "width"
# dim[1].size   = 640
# dim[1].stride = 3*640 = 1920
# dim[2].label  = "channel"
# dim[2].size   = 3
# dim[2].stride = 3
#
# multiarray(i,j,k) refers to the ith row, jth column, and kth channel.

MultiArrayDimension[] dim # Array of dimension properties
uint32 data_offset        # padding bytes at front of data
""",
    "std_msgs/Float64MultiArray": """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

# Please look at the MultiArrayLayout message definition for
# documentation on all multiarrays.

MultiArrayLayout  layout        # specification of data layout
float64[]         data          # array of data
""",
    "rosgraph_msgs/Clock": """\
# This message communicates the current time.
#
# For more information, see https://design.ros2.org/articles/clock_and_time.html.
builtin_interfaces/Time clock
""",
    }
)

_PRIMITIVE_TYPES = frozenset(
    {
        "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
        "int32", "uint32", "int64", "uint64", "string", "wstring",
    }
)
# The type of a field is the first word of a line, with any array suffix ("Foo[] foo").
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_DELIMITER = "=" * 80 + "\n"


def _msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a .msg text as sorted ``pkg/Name`` (own package implied)."""
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        name = match.group(1)
        if name in _PRIMITIVE_TYPES:
            continue
        deps.add(name if "/" in name else f"{package}/{name}")
    return sorted(deps)


def _full_msg_text(msg_type: str) -> str:
    """The ros2msg schema of ``msg_type`` ("pkg/msg/Name"), dependencies appended once each."""
    package, _, name = msg_type.partition("/msg/")
    root = f"{package}/{name}"
    seen: set[str] = set()

    def append(key: str) -> str:
        text = _MSG_FILES[key]
        parts = [text]
        for dep in _msg_dependencies(text, key.split("/")[0]):
            if dep not in seen:
                seen.add(dep)
                parts.append(f"\n{_DELIMITER}MSG: {dep}\n{append(dep)}")
        return "".join(parts)

    return append(root)


#: ros2msg schema text per supported type (what rosbag2 stores as the MCAP schema data).
SCHEMAS: Mapping[str, str] = MappingProxyType({t: _full_msg_text(t) for t in SUPPORTED_TYPES})


# --------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------


def _encode_string(value: str, what: str) -> bytes:
    """CDR string: uint32 length (with the NUL), UTF-8 bytes, NUL. No alignment (see _Builder)."""
    if not isinstance(value, str):
        raise TypeError(f"{what}: expected str, got {type(value).__name__}")
    raw = value.encode("utf-8")
    if b"\x00" in raw:
        raise ValueError(f"{what}: a CDR string cannot contain NUL: {value!r}")
    return _U32.pack(len(raw) + 1) + raw + b"\x00"


class _Builder:
    """Appends CDR fields, aligning relative to the end of the encapsulation header."""

    def __init__(self) -> None:
        self.body = bytearray()

    def align(self, size: int) -> None:
        self.body += bytes(-len(self.body) % size)

    def stamp(self, stamp_ns: int) -> None:
        self.align(4)
        self.body += _pack_stamp(stamp_ns)

    def u32(self, value: int) -> None:
        self.align(4)
        self.body += _U32.pack(value)

    def string(self, value: str, what: str) -> None:
        self.align(4)
        self.body += _encode_string(value, what)

    def f64(self, values: ArrayLike, n: int, what: str) -> None:
        """``n`` float64 in a row (fixed-size fields or sequence data); no padding if n == 0."""
        if n:
            self.align(8)
        self.body += _f64_bytes(values, n, what)

    def message(self) -> bytes:
        return ENCAPSULATION + bytes(self.body)


def _pack_stamp(stamp_ns: int) -> bytes:
    """builtin_interfaces/Time of an integer time [ns]."""
    try:
        sec, nanosec = divmod(stamp_ns, _NS_PER_S)
        return _STAMP.pack(sec, nanosec)
    except (struct.error, TypeError) as err:
        raise ValueError(
            f"stamp_ns must be an integer number of ns with an int32 number of seconds, "
            f"got {stamp_ns!r}"
        ) from err


def _f64_bytes(values: ArrayLike, n: int, what: str) -> bytes:
    """Little-endian float64 bytes of ``values``, which must have shape (n,)."""
    if type(values) is np.ndarray and values.dtype == _F64 and values.shape == (n,):
        return values.tobytes()
    try:
        data = np.asarray(values, dtype=_F64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{what}: not convertible to float64: {err}") from err
    if data.shape != (n,):
        raise ValueError(f"{what}: expected shape ({n},), got {data.shape}")
    return data.tobytes()


def _stamp_ns_at_head(data: bytes) -> int:
    """The builtin_interfaces/Time right after the encapsulation header [ns] (no checks)."""
    sec, nanosec = _STAMP.unpack_from(data, len(ENCAPSULATION))
    return sec * _NS_PER_S + nanosec


def _header_tail(frame_id: str) -> bytes:
    """The bytes after the stamp of a header followed by float64 data: frame_id, then the
    padding to 8-byte alignment."""
    b = _Builder()
    b.stamp(0)
    b.string(frame_id, "frame_id")
    b.align(8)
    return bytes(b.body[_STAMP.size:])


class JointStateEncoder:
    """sensor_msgs/msg/JointState with fixed names and frame.

    Args:
        names: joint names, in the order of the arrays given to :meth:`encode`.
        frame_id: ``header.frame_id`` (usually empty for joint states).
    """

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        self.names: tuple[str, ...] = tuple(names)
        self.frame_id = frame_id
        self.n = len(self.names)
        # Constant byte segments per pattern of present/empty arrays (position, velocity,
        # effort): with n fixed, every offset and padding is fixed too.
        self._segments: dict[tuple[bool, bool, bool], tuple[bytes, ...]] = {}
        self._segments_for((True, True, True))

    def _segments_for(self, pattern: tuple[bool, bool, bool]) -> tuple[bytes, ...]:
        segs = self._segments.get(pattern)
        if segs is not None:
            return segs
        n = self.n
        b = _Builder()
        b.stamp(0)
        b.string(self.frame_id, "frame_id")
        b.u32(n)
        for name in self.names:
            b.string(name, "name")
        out = []
        start = _STAMP.size
        for present in pattern:
            if present:
                b.u32(n)
                if n:
                    b.align(8)
                out.append(bytes(b.body[start:]))
                b.body += bytes(8 * n)
                start = len(b.body)
            else:
                b.u32(0)
        out.append(bytes(b.body[start:]))
        segs = tuple(out)
        self._segments[pattern] = segs
        return segs

    def encode(
        self,
        stamp_ns: int,
        position: ArrayLike | None,
        velocity: ArrayLike | None,
        effort: ArrayLike | None,
    ) -> bytes:
        """One message.

        Args:
            stamp_ns: ``header.stamp`` [ns].
            position: (n,) [rad], or None for an empty array.
            velocity: (n,) [rad/s], or None for an empty array.
            effort: (n,) [Nm], or None for an empty array.

        Returns:
            The CDR bytes, encapsulation header included.
        """
        arrays = (position, velocity, effort)
        segs = self._segments_for((position is not None, velocity is not None,
                                   effort is not None))
        parts = [ENCAPSULATION, _pack_stamp(stamp_ns)]
        i = 0
        for values, what in zip(arrays, ("position", "velocity", "effort")):
            if values is not None:
                parts.append(segs[i])
                parts.append(_f64_bytes(values, self.n, what))
                i += 1
        parts.append(segs[i])
        return b"".join(parts)


class WrenchStampedEncoder:
    """geometry_msgs/msg/WrenchStamped with a fixed frame.

    Args:
        frame_id: ``header.frame_id``, the frame the wrench is expressed in.
    """

    def __init__(self, frame_id: str) -> None:
        self.frame_id = frame_id
        self._tail = _header_tail(frame_id)

    def encode(self, stamp_ns: int, force: ArrayLike, torque: ArrayLike) -> bytes:
        """One message: ``stamp_ns`` [ns], ``force`` (3,) [N], ``torque`` (3,) [Nm]."""
        return b"".join(
            (
                ENCAPSULATION,
                _pack_stamp(stamp_ns),
                self._tail,
                _f64_bytes(force, 3, "force"),
                _f64_bytes(torque, 3, "torque"),
            )
        )


class PoseStampedEncoder:
    """geometry_msgs/msg/PoseStamped with a fixed frame.

    Args:
        frame_id: ``header.frame_id``, the frame the pose is expressed in.
    """

    def __init__(self, frame_id: str) -> None:
        self.frame_id = frame_id
        self._tail = _header_tail(frame_id)

    def encode(
        self, stamp_ns: int, position: ArrayLike, orientation_xyzw: ArrayLike
    ) -> bytes:
        """One message: ``stamp_ns`` [ns], ``position`` (3,) [m], ``orientation_xyzw`` (4,)."""
        return b"".join(
            (
                ENCAPSULATION,
                _pack_stamp(stamp_ns),
                self._tail,
                _f64_bytes(position, 3, "position"),
                _f64_bytes(orientation_xyzw, 4, "orientation_xyzw"),
            )
        )


class Float64MultiArrayEncoder:
    """std_msgs/msg/Float64MultiArray of a fixed length and layout (data_offset 0).

    Args:
        length: number of values of every message.
        dims: layout.dim as (label, size, stride) tuples (default: none).
    """

    def __init__(self, length: int, dims: Sequence[tuple[str, int, int]] = ()) -> None:
        if length < 0:
            raise ValueError(f"length must be >= 0, got {length}")
        self.length = length
        b = _Builder()
        b.u32(len(dims))  # layout.dim
        for i, (label, size, stride) in enumerate(dims):
            b.string(label, f"layout.dim[{i}].label")
            b.u32(size)
            b.u32(stride)
        b.u32(0)  # layout.data_offset
        b.u32(length)
        if length:
            b.align(8)
        self._head = b.message()

    def encode(self, data: ArrayLike) -> bytes:
        """One message of ``data`` (length,)."""
        return self._head + _f64_bytes(data, self.length, "data")


class Float64MultiArrayDecoder:
    """Decodes std_msgs/msg/Float64MultiArray, fast for what ``Float64MultiArrayEncoder(length)``
    writes (no dims, data_offset 0, ``length`` values: one byte comparison and one view); any
    other message through :func:`decode_float64_multi_array` (non-strict), so a message of
    another length decodes too (the caller checks the length) and a malformed one raises
    ``ValueError``."""

    def __init__(self, length: int) -> None:
        self.length = length
        self._head = Float64MultiArrayEncoder(length)._head
        self._length = len(self._head) + 8 * length

    def decode(self, data: bytes) -> np.ndarray:
        """The values (a read-only view into ``data``)."""
        n = len(self._head)
        if len(data) >= self._length and data[:n] == self._head:
            return np.frombuffer(data, _F64, self.length, n)
        return decode_float64_multi_array(data, strict=False).data


def encode_clock(stamp_ns: int) -> bytes:
    """rosgraph_msgs/msg/Clock of ``stamp_ns`` [ns]."""
    return ENCAPSULATION + _pack_stamp(stamp_ns)


# --------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------


class JointStateMsg(NamedTuple):
    """A decoded sensor_msgs/msg/JointState; each array is (n,) or (0,) when empty."""

    stamp_ns: int
    frame_id: str
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


class WrenchStampedMsg(NamedTuple):
    """A decoded geometry_msgs/msg/WrenchStamped: force (3,) [N], torque (3,) [Nm]."""

    stamp_ns: int
    frame_id: str
    force: np.ndarray
    torque: np.ndarray


class PoseStampedMsg(NamedTuple):
    """A decoded geometry_msgs/msg/PoseStamped: position (3,) [m], orientation_xyzw (4,)."""

    stamp_ns: int
    frame_id: str
    position: np.ndarray
    orientation_xyzw: np.ndarray


class Float64MultiArrayMsg(NamedTuple):
    """A decoded std_msgs/msg/Float64MultiArray; ``dims`` are (label, size, stride)."""

    dims: tuple[tuple[str, int, int], ...]
    data_offset: int
    data: np.ndarray


class _Reader:
    """Bounds-checked CDR reader over one message; offsets are absolute, alignment relative."""

    __slots__ = ("data", "pos", "end", "type_name")

    def __init__(self, data: bytes, type_name: str) -> None:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"{type_name}: expected bytes, got {type(data).__name__}")
        self.data = data
        self.type_name = type_name
        self.end = len(data)
        if self.end < 4:
            raise ValueError(
                f"{type_name}: truncated buffer: {self.end} bytes, shorter than the 4-byte "
                "encapsulation header"
            )
        if data[0] != 0 or data[1] != 1:
            raise ValueError(
                f"{type_name}: bad encapsulation {bytes(data[:4]).hex(' ')}: expected "
                "CDR little-endian (00 01 ..)"
            )
        self.pos = 4

    def _need(self, size: int, what: str) -> None:
        if self.pos + size > self.end:
            raise ValueError(
                f"{self.type_name}: truncated buffer reading {what}: need {size} bytes at "
                f"offset {self.pos}, {self.end - self.pos} left"
            )

    def _align(self, size: int) -> None:
        self.pos += -(self.pos - 4) % size

    def u32(self, what: str) -> int:
        self._align(4)
        self._need(4, what)
        (value,) = _U32.unpack_from(self.data, self.pos)
        self.pos += 4
        return value

    def stamp(self, what: str) -> int:
        self._align(4)
        self._need(8, what)
        sec, nanosec = _STAMP.unpack_from(self.data, self.pos)
        self.pos += 8
        return sec * _NS_PER_S + nanosec

    def string(self, what: str) -> str:
        length = self.u32(what)
        if length == 0:  # tolerated by Fast-CDR as ""
            return ""
        self._need(length, what)
        end = self.pos + length
        if self.data[end - 1] != 0:
            raise ValueError(f"{self.type_name}: {what} is not NUL-terminated")
        try:
            value = bytes(self.data[self.pos : end - 1]).decode("utf-8")
        except UnicodeDecodeError as err:
            raise ValueError(f"{self.type_name}: {what} is not UTF-8: {err}") from err
        self.pos = end
        return value

    def count(self, min_element_size: int, what: str) -> int:
        """A sequence length, checked against the bytes left."""
        n = self.u32(f"length of {what}")
        if n * min_element_size > self.end - self.pos:
            raise ValueError(
                f"{self.type_name}: bad length of {what} or truncated buffer: {n} elements "
                f"need at least {n * min_element_size} bytes, {self.end - self.pos} left"
            )
        return n

    def f64(self, n: int, what: str) -> np.ndarray:
        """``n`` float64 in a row, as a read-only view."""
        if n == 0:
            return np.empty(0, _F64)
        self._align(8)
        self._need(8 * n, what)
        values = np.frombuffer(self.data, _F64, n, self.pos)
        self.pos += 8 * n
        return values

    def f64_seq(self, what: str) -> np.ndarray:
        return self.f64(self.count(8, what), what)

    def finish(self, strict: bool) -> None:
        """With ``strict``, reject bytes after the message (beyond the pad the options declare)."""
        left = self.end - self.pos
        if strict and left > (self.data[3] & 0x3):
            raise ValueError(
                f"{self.type_name}: bad length: {left} trailing bytes after the "
                f"{self.pos - 4}-byte message"
            )


def decode_joint_state(data: bytes, *, strict: bool = True) -> JointStateMsg:
    """Decode a sensor_msgs/msg/JointState (``strict``: no trailing bytes allowed)."""
    r = _Reader(data, MsgType.JOINT_STATE)
    stamp_ns = r.stamp("header.stamp")
    frame_id = r.string("header.frame_id")
    names = tuple(r.string(f"name[{i}]") for i in range(r.count(4, "name")))
    position = r.f64_seq("position")
    velocity = r.f64_seq("velocity")
    effort = r.f64_seq("effort")
    r.finish(strict)
    return JointStateMsg(stamp_ns, frame_id, names, position, velocity, effort)


class JointStateDecoder:
    """Decodes sensor_msgs/msg/JointState, fast for the layout a given encoder writes.

    A message whose bytes after the stamp are those of ``JointStateEncoder(names, frame_id)``
    with all three arrays present (the same frame, names, counts and padding) is read with one
    byte comparison and three array views (about 2 us against ~15 us for
    :func:`decode_joint_state`); its ``names`` is then this decoder's tuple itself, so a check
    of the names against it is an identity test. Any other message goes through
    :func:`decode_joint_state` (non-strict: a subscriber may get bytes after the message), so
    every valid JointState decodes and a malformed one raises ``ValueError`` as there.
    """

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        self.names: tuple[str, ...] = tuple(names)
        self.frame_id = frame_id
        n = len(self.names)
        segs = JointStateEncoder(self.names, frame_id)._segments_for((True, True, True))
        head = len(ENCAPSULATION) + _STAMP.size
        self._n = n
        self._head = head
        self._pattern = segs[0]
        self._pos = head + len(segs[0])
        self._vel = self._pos + 8 * n + len(segs[1])
        self._eff = self._vel + 8 * n + len(segs[2])
        self._length = self._eff + 8 * n + len(segs[3])
        self._segs = ((self._pos + 8 * n, segs[1]), (self._vel + 8 * n, segs[2]))

    def decode(self, data: bytes) -> JointStateMsg:
        """The message (arrays are read-only views into ``data``)."""
        if (len(data) >= self._length and data[:2] == ENCAPSULATION[:2]
                and data[self._head:self._pos] == self._pattern
                and all(data[i:i + len(s)] == s for i, s in self._segs)):
            n = self._n
            return JointStateMsg(_stamp_ns_at_head(data), self.frame_id, self.names,
                                 np.frombuffer(data, _F64, n, self._pos),
                                 np.frombuffer(data, _F64, n, self._vel),
                                 np.frombuffer(data, _F64, n, self._eff))
        return decode_joint_state(data, strict=False)


def decode_wrench_stamped(data: bytes, *, strict: bool = True) -> WrenchStampedMsg:
    """Decode a geometry_msgs/msg/WrenchStamped (``strict``: no trailing bytes allowed)."""
    r = _Reader(data, MsgType.WRENCH_STAMPED)
    stamp_ns = r.stamp("header.stamp")
    frame_id = r.string("header.frame_id")
    force = r.f64(3, "wrench.force")
    torque = r.f64(3, "wrench.torque")
    r.finish(strict)
    return WrenchStampedMsg(stamp_ns, frame_id, force, torque)


class WrenchStampedDecoder:
    """Decodes geometry_msgs/msg/WrenchStamped, fast for the frame ``frame_id`` (one byte
    comparison and one view); any other message through :func:`decode_wrench_stamped`
    (non-strict), so every valid message decodes and a malformed one raises ``ValueError``."""

    def __init__(self, frame_id: str) -> None:
        self.frame_id = frame_id
        self._tail = _header_tail(frame_id)
        self._head = len(ENCAPSULATION) + _STAMP.size
        self._data = self._head + len(self._tail)
        self._length = self._data + 48

    def decode(self, data: bytes) -> WrenchStampedMsg:
        if (len(data) >= self._length and data[:2] == ENCAPSULATION[:2]
                and data[self._head:self._data] == self._tail):
            values = np.frombuffer(data, _F64, 6, self._data)
            return WrenchStampedMsg(_stamp_ns_at_head(data), self.frame_id, values[:3],
                                    values[3:])
        return decode_wrench_stamped(data, strict=False)


def decode_pose_stamped(data: bytes, *, strict: bool = True) -> PoseStampedMsg:
    """Decode a geometry_msgs/msg/PoseStamped (``strict``: no trailing bytes allowed)."""
    r = _Reader(data, MsgType.POSE_STAMPED)
    stamp_ns = r.stamp("header.stamp")
    frame_id = r.string("header.frame_id")
    position = r.f64(3, "pose.position")
    orientation = r.f64(4, "pose.orientation")
    r.finish(strict)
    return PoseStampedMsg(stamp_ns, frame_id, position, orientation)


def decode_float64_multi_array(data: bytes, *, strict: bool = True) -> Float64MultiArrayMsg:
    """Decode a std_msgs/msg/Float64MultiArray (``strict``: no trailing bytes allowed)."""
    r = _Reader(data, MsgType.FLOAT64_MULTI_ARRAY)
    dims = []
    for i in range(r.count(12, "layout.dim")):
        label = r.string(f"layout.dim[{i}].label")
        dims.append((label, r.u32(f"layout.dim[{i}].size"), r.u32(f"layout.dim[{i}].stride")))
    data_offset = r.u32("layout.data_offset")
    values = r.f64_seq("data")
    r.finish(strict)
    return Float64MultiArrayMsg(tuple(dims), data_offset, values)


def decode_clock(data: bytes, *, strict: bool = True) -> int:
    """Decode a rosgraph_msgs/msg/Clock to its time [ns] (``strict``: no trailing bytes)."""
    r = _Reader(data, MsgType.CLOCK)
    stamp_ns = r.stamp("clock")
    r.finish(strict)
    return stamp_ns


def header_stamp(data: bytes) -> int:
    """``header.stamp`` [ns] of a serialized message whose first field is a std_msgs/Header
    (JointState, WrenchStamped, PoseStamped), without decoding the rest."""
    if len(data) < len(ENCAPSULATION) + _STAMP.size or data[:2] != ENCAPSULATION[:2]:
        raise ValueError(f"not a CDR little-endian message with a header: {len(data)} bytes "
                         f"starting {bytes(data[:4]).hex(' ')}")
    return _stamp_ns_at_head(data)


#: Decoder per supported type.
DECODERS: Mapping[str, Callable[..., object]] = MappingProxyType(
    {
        MsgType.JOINT_STATE: decode_joint_state,
        MsgType.WRENCH_STAMPED: decode_wrench_stamped,
        MsgType.FLOAT64_MULTI_ARRAY: decode_float64_multi_array,
        MsgType.POSE_STAMPED: decode_pose_stamped,
        MsgType.CLOCK: decode_clock,
    }
)


# --------------------------------------------------------------------------------------------
# Length of a message, without decoding it
# --------------------------------------------------------------------------------------------


def _skip_string(r: _Reader, what: str) -> None:
    n = r.u32(what)
    r._need(n, what)
    r.pos += n


def _skip_f64(r: _Reader, n: int, what: str) -> None:
    if n:
        r._align(8)
        r._need(8 * n, what)
        r.pos += 8 * n


def _skip_header(r: _Reader) -> None:
    r.stamp("header.stamp")
    _skip_string(r, "header.frame_id")


def _walk_joint_state(r: _Reader) -> None:
    _skip_header(r)
    for i in range(r.count(4, "name")):
        _skip_string(r, f"name[{i}]")
    for what in ("position", "velocity", "effort"):
        _skip_f64(r, r.count(8, what), what)


def _walk_wrench_stamped(r: _Reader) -> None:
    _skip_header(r)
    _skip_f64(r, 6, "wrench")


def _walk_pose_stamped(r: _Reader) -> None:
    _skip_header(r)
    _skip_f64(r, 7, "pose")


def _walk_float64_multi_array(r: _Reader) -> None:
    for i in range(r.count(12, "layout.dim")):
        _skip_string(r, f"layout.dim[{i}].label")
        r.u32(f"layout.dim[{i}].size")
        r.u32(f"layout.dim[{i}].stride")
    r.u32("layout.data_offset")
    _skip_f64(r, r.count(8, "data"), "data")


_WALKERS: Mapping[str, Callable[[_Reader], None]] = MappingProxyType(
    {
        MsgType.JOINT_STATE: _walk_joint_state,
        MsgType.WRENCH_STAMPED: _walk_wrench_stamped,
        MsgType.FLOAT64_MULTI_ARRAY: _walk_float64_multi_array,
        MsgType.POSE_STAMPED: _walk_pose_stamped,
        MsgType.CLOCK: lambda r: r.stamp("clock"),
    }
)


def message_length(msg_type: str, data: bytes) -> int:
    """Exact length [bytes] of the CDR message that starts ``data``, header included.

    Walks the field lengths and alignment of ``msg_type`` (one of :data:`SUPPORTED_TYPES`)
    without building any value, and adds the end padding the encapsulation options declare.
    ``data[:message_length(t, data)]`` drops what a serializer left after the message (rclpy and
    Fast-CDR can append bytes after an empty trailing sequence), so strict readers accept it.

    Raises:
        ValueError: unknown type, bad encapsulation, or a buffer too short for its own lengths.
        TypeError: ``data`` is not bytes-like.
    """
    walk = _WALKERS.get(msg_type)
    if walk is None:
        raise ValueError(f"unsupported message type {msg_type!r}; supported: {SUPPORTED_TYPES}")
    r = _Reader(data, msg_type)
    walk(r)
    return min(r.end, r.pos + (data[3] & 0x3))


def bench_encoders(number: int = 100_000) -> dict[str, float]:
    """Mean encode time per message [us] of each encoder, for 7 joints (not a test).

    Args:
        number: messages encoded per encoder.
    """
    rng = np.random.default_rng(0)
    q, qd, tau = rng.standard_normal((3, 7))
    h = rng.standard_normal(6)
    pose = rng.standard_normal(7)
    joint_state = JointStateEncoder([f"panda_joint{i}" for i in range(1, 8)])
    wrench = WrenchStampedEncoder("panda_link0")
    array = Float64MultiArrayEncoder(7)
    pose_stamped = PoseStampedEncoder("panda_link0")
    stamp = 1_234_567_890_123
    cases = {
        "JointState": lambda: joint_state.encode(stamp, q, qd, tau),
        "WrenchStamped": lambda: wrench.encode(stamp, h[:3], h[3:]),
        "Float64MultiArray": lambda: array.encode(tau),
        "PoseStamped": lambda: pose_stamped.encode(stamp, pose[:3], pose[3:]),
        "Clock": lambda: encode_clock(stamp),
    }
    return {
        name: 1e6 * min(timeit.repeat(fn, number=number, repeat=3)) / number
        for name, fn in cases.items()
    }
