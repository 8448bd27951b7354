"""Hand-written CDR codecs of the fixed-layout messages of the 1 kHz loop (no ROS import).

The nodes publish and take serialized messages; these classes turn arrays into those bytes and
back without building a message object: sensor_msgs/msg/JointState with fixed names,
geometry_msgs/msg/WrenchStamped and geometry_msgs/msg/PoseStamped with a fixed frame,
std_msgs/msg/Float64MultiArray of a fixed length and rosgraph_msgs/msg/Clock. Every other
message, and any message of these types with another layout, is read by a maintained library
(rosbags' generated deserialisers of the installed definitions, :mod:`.interfaces`). The
benchmark ``sensorless-impedance benchmark`` compares each codec with
``rclpy.serialization`` (:func:`sensorless_impedance.benchmarks.loop.run_codec_benchmark`).

Format
------
Plain CDR (XCDR1) little-endian, as rmw_fastrtps and ``rclpy.serialization`` produce it: a
4-byte encapsulation header ``00 01 00 00`` (CDR_LE, options 0), then the fields in .msg order.
Every primitive is aligned to its own size (8 for float64), counted from the first byte AFTER the
encapsulation header. Strings are a uint32 length that counts the terminating NUL, the UTF-8
bytes and the NUL. Sequences are a uint32 element count, then the elements; an empty float64
sequence has no alignment padding. Padding bytes are written as zeros and never read: Fast-CDR
(rclpy, a C++ driver) leaves them uninitialised.

Encoders produce exactly the CDR bytes and nothing after them (``rclpy.serialization.
serialize_message`` may append bytes after an empty sequence). Each encoder precomputes what
does not change from one message to the next, so ``encode`` packs only the stamp and the arrays.

Decoders return numpy arrays (read-only views into the message bytes) in small named tuples;
a message that does not decode raises ``ValueError`` naming what is wrong.

Time stamps are integer nanoseconds [ns]; ``builtin_interfaces/Time`` is ``sec = floor(t / 1e9)``,
``nanosec = t - 1e9 sec`` (so -1.7 s is ``{sec: -2, nanosec: 3e8}``), ``sec`` an int32.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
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
    """ROS type names of the messages with hand-written codecs (as in channels and metadata)."""

    JOINT_STATE = "sensor_msgs/msg/JointState"
    WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
    FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
    POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
    CLOCK = "rosgraph_msgs/msg/Clock"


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
    """Appends CDR fields, aligning relative to the end of the encapsulation header.

    Attributes:
        body: the bytes after the encapsulation header.
        pads: (start, end) of each run of alignment padding in ``body``.
    """

    def __init__(self) -> None:
        self.body = bytearray()
        self.pads: list[tuple[int, int]] = []

    def align(self, size: int) -> None:
        n = -len(self.body) % size
        if n:
            self.pads.append((len(self.body), len(self.body) + n))
            self.body += bytes(n)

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


class _Fixed:
    """The constant bytes of a layout in a message: ``region`` (start, end, bytes) in message
    offsets, and ``runs``, the same bytes without the alignment padding, which a serializer may
    leave uninitialised (Fast-CDR does). :meth:`matches` compares the whole region first (one
    comparison when the padding is zero, as this module writes it), then the runs."""

    __slots__ = ("region", "runs")

    def __init__(self, b: _Builder, start: int, end: int) -> None:
        body, off = bytes(b.body), len(ENCAPSULATION)
        self.region = (start + off, end + off, body[start:end])
        runs, i = [], start
        for p0, p1 in b.pads:
            if p1 <= start or p0 >= end:
                continue
            if p0 > i:
                runs.append((i + off, p0 + off, body[i:p0]))
            i = max(i, p1)
        if i < end:
            runs.append((i + off, end + off, body[i:end]))
        self.runs = tuple(runs)

    def matches(self, data: bytes) -> bool:
        start, end, seg = self.region
        if data[start:end] == seg:
            return True
        for start, end, seg in self.runs:
            if data[start:end] != seg:
                return False
        return True


class _JointStateLayout:
    """Where everything of a JointState with given names, frame and present arrays lies."""

    def __init__(self, names: tuple[str, ...], frame_id: str,
                 pattern: tuple[bool, bool, bool]) -> None:
        self.names, self.frame_id, self.pattern = names, frame_id, pattern
        n = len(names)
        b = _Builder()
        b.stamp(0)
        start = len(b.body)
        b.string(frame_id, "frame_id")
        b.u32(n)
        for name in names:
            b.string(name, "name")
        fixed, offsets = [], []
        for present in pattern:
            b.u32(n if present else 0)
            if present:
                if n:
                    b.align(8)
                fixed.append(_Fixed(b, start, len(b.body)))
                offsets.append(len(ENCAPSULATION) + len(b.body))
                b.body += bytes(8 * n)
                start = len(b.body)
            else:
                offsets.append(None)
        fixed.append(_Fixed(b, start, len(b.body)))
        self.fixed = tuple(fixed)
        self.offsets = tuple(offsets)
        self.length = len(ENCAPSULATION) + len(b.body)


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
        for values, what in zip(arrays, ("position", "velocity", "effort"), strict=True):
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


def _library(types):
    """The typestore that reads the messages the fast paths do not (default: installed)."""
    if types is not None:
        return types
    from .interfaces import installed_types

    return installed_types()


def _stamp_ns_of(stamp) -> int:
    return stamp.sec * _NS_PER_S + stamp.nanosec


def _f64_array(values) -> np.ndarray:
    return np.asarray(values, dtype=_F64).reshape(-1)


class FixedLayout(NamedTuple):
    """The fixed layout a decoder reads fast, for decoding many messages at once: messages of
    ``length`` bytes whose bytes ``[start, end)`` equal ``constant`` for each of ``checks``
    (after the CDR little-endian encapsulation and the stamp at bytes 4..12; the alignment
    padding is not among them), with float64 arrays starting at ``starts`` (None: an array this
    layout has empty)."""

    length: int
    checks: tuple[tuple[int, int, bytes], ...]
    starts: tuple[int | None, ...]


class JointStateDecoder:
    """Decodes sensor_msgs/msg/JointState, fast for the layout of the messages it reads.

    A message with the current layout (its frame, names, which of position, velocity, effort
    are present, their counts; the padding bytes are not compared) is read with byte
    comparisons and array views; its ``names`` is then this decoder's tuple itself, so a check
    of the names against it is an identity test. Any other message is read by the library
    (:class:`.interfaces.InstalledTypes`), so every valid JointState decodes and a malformed
    one raises ``ValueError``; with ``learn`` its layout becomes the current one, so the
    steady layout of a driver (its joint order, extra joints, arrays left empty) is read on the
    fast path from its second message on.

    Args:
        names: joint names of the initial layout.
        frame_id: ``header.frame_id`` of the initial layout.
        arrays: which of position, velocity, effort the initial layout has (default all).
        types: the typestore of other layouts (default: the installed definitions).
        learn: take the layout of a message read by the library as the current one.

    Attributes:
        names: the joint names of the current layout.
        library_reads: messages read by the library (not on the fast path).
    """

    def __init__(self, names: Sequence[str], frame_id: str = "",
                 arrays: tuple[bool, bool, bool] = (True, True, True), types=None,
                 learn: bool = True) -> None:
        self._types = types
        self._learn = learn
        self.library_reads = 0
        self._empty = np.empty(0, _F64)
        self._use(_JointStateLayout(tuple(names), frame_id, tuple(bool(a) for a in arrays)))

    def _use(self, layout: _JointStateLayout) -> None:
        self._layout = layout
        self.names: tuple[str, ...] = layout.names
        self.frame_id = layout.frame_id
        self._n = len(layout.names)

    @property
    def layout(self) -> FixedLayout:
        """The fast layout: its length, constant bytes and where position, velocity and
        effort start (None: empty in this layout)."""
        lay = self._layout
        return FixedLayout(lay.length, tuple(r for f in lay.fixed for r in f.runs), lay.offsets)

    def decode(self, data: bytes, *, strict: bool = False) -> JointStateMsg:
        """The message (arrays of the fast path are read-only views into ``data``).

        Args:
            strict: reject bytes after the message (beyond the declared padding).
        """
        lay = self._layout
        size = len(data)
        if (size == lay.length or (size > lay.length and not strict)) \
                and data[:2] == ENCAPSULATION[:2]:
            for fixed in lay.fixed:
                if not fixed.matches(data):
                    break
            else:
                n, empty = self._n, self._empty
                p, v, e = lay.offsets
                return JointStateMsg(
                    _stamp_ns_at_head(data), lay.frame_id, lay.names,
                    empty if p is None else np.frombuffer(data, _F64, n, p),
                    empty if v is None else np.frombuffer(data, _F64, n, v),
                    empty if e is None else np.frombuffer(data, _F64, n, e))
        m = _library(self._types).deserialize(data, MsgType.JOINT_STATE, strict=strict)
        self.library_reads += 1
        names = tuple(m.name)
        arrays = (_f64_array(m.position), _f64_array(m.velocity), _f64_array(m.effort))
        if self._learn and all(a.size in (0, len(names)) for a in arrays):
            layout = _JointStateLayout(names, m.header.frame_id,
                                       tuple(a.size > 0 for a in arrays))
            if layout.length <= len(data):
                self._use(layout)
                names = layout.names
        return JointStateMsg(_stamp_ns_of(m.header.stamp), m.header.frame_id, names, *arrays)


class WrenchStampedDecoder:
    """Decodes geometry_msgs/msg/WrenchStamped, fast for the frame ``frame_id`` (byte
    comparisons that skip the padding, and one view); any other message is read by the
    library, so every valid message decodes and a malformed one raises ``ValueError``.

    Args:
        frame_id: ``header.frame_id`` of the fast layout.
        types: the typestore of other layouts (default: the installed definitions).

    Attributes:
        library_reads: messages read by the library (not on the fast path).
    """

    def __init__(self, frame_id: str, types=None) -> None:
        self.frame_id = frame_id
        self._types = types
        b = _Builder()
        b.stamp(0)
        b.string(frame_id, "frame_id")
        b.align(8)
        self._tail = _Fixed(b, _STAMP.size, len(b.body))
        self._data = len(ENCAPSULATION) + len(b.body)
        self._length = self._data + 48
        self.library_reads = 0

    @property
    def layout(self) -> FixedLayout:
        """The fast layout: its length, constant bytes and where force, torque (6 float64)
        start."""
        return FixedLayout(self._length, self._tail.runs, (self._data,))

    def decode(self, data: bytes, *, strict: bool = False) -> WrenchStampedMsg:
        """The message: force (3,) [N], torque (3,) [Nm] (read-only views on the fast path)."""
        size = len(data)
        if ((size == self._length or (size > self._length and not strict))
                and data[:2] == ENCAPSULATION[:2] and self._tail.matches(data)):
            values = np.frombuffer(data, _F64, 6, self._data)
            return WrenchStampedMsg(_stamp_ns_at_head(data), self.frame_id, values[:3],
                                    values[3:])
        m = _library(self._types).deserialize(data, MsgType.WRENCH_STAMPED, strict=strict)
        self.library_reads += 1
        f, t = m.wrench.force, m.wrench.torque
        return WrenchStampedMsg(_stamp_ns_of(m.header.stamp), m.header.frame_id,
                                np.array([f.x, f.y, f.z]), np.array([t.x, t.y, t.z]))


class Float64MultiArrayDecoder:
    """Decodes std_msgs/msg/Float64MultiArray, fast for what ``Float64MultiArrayEncoder(length)``
    writes (no dims, data_offset 0, ``length`` values: byte comparisons that skip the padding,
    and one view); any
    other message is read by the library, so a message of another length decodes too (the
    caller checks the length) and a malformed one raises ``ValueError``.

    Args:
        length: number of values of the fast layout.
        types: the typestore of other layouts (default: the installed definitions).

    Attributes:
        library_reads: messages read by the library (not on the fast path).
    """

    def __init__(self, length: int, types=None) -> None:
        self.length = length
        self._types = types
        b = _Builder()
        b.u32(0)  # layout.dim
        b.u32(0)  # layout.data_offset
        b.u32(length)
        if length:
            b.align(8)
        self._head = _Fixed(b, 0, len(b.body))
        self._data = len(ENCAPSULATION) + len(b.body)
        self._length = self._data + 8 * length
        self.library_reads = 0

    @property
    def layout(self) -> FixedLayout:
        """The fast layout: its length, constant bytes and where the ``length`` values start."""
        return FixedLayout(self._length, self._head.runs, (self._data,))

    def decode(self, data: bytes, *, strict: bool = False) -> np.ndarray:
        """The values (a read-only view into ``data`` on the fast path)."""
        size = len(data)
        if ((size == self._length or (size > self._length and not strict))
                and data[:2] == ENCAPSULATION[:2] and self._head.matches(data)):
            return np.frombuffer(data, _F64, self.length, self._data)
        m = _library(self._types).deserialize(data, MsgType.FLOAT64_MULTI_ARRAY, strict=strict)
        self.library_reads += 1
        return _f64_array(m.data)


def header_stamp(data: bytes) -> int:
    """``header.stamp`` [ns] of a serialized message whose first field is a std_msgs/Header
    (JointState, WrenchStamped, PoseStamped), without decoding the rest."""
    if len(data) < len(ENCAPSULATION) + _STAMP.size or data[:2] != ENCAPSULATION[:2]:
        raise ValueError(f"not a CDR little-endian message with a header: {len(data)} bytes "
                         f"starting {bytes(data[:4]).hex(' ')}")
    return _stamp_ns_at_head(data)
