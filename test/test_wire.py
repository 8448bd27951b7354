"""The wire codecs of the 1 kHz hot path and the CDR lengths the recorder relies on.

The hand-written encoders equal ``rclpy.serialization`` (Fast-CDR, the middleware's own
serializer) byte for byte except padding, which they write as zeros and Fast-CDR leaves
uninitialised, and mcap_ros2's serializer byte for byte; the fast decoders read what rclpy
reads, and every other layout through the library fallback. Also: the diagnostics encoder with a
layout, the compiled quaternion and SPD kernels against their NumPy forms, the log throttle and
the logger that skips rclpy's frame inspection."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from mcap_ros2._dynamic import serialize_dynamic

from sensorless_impedance.core import kernels
from sensorless_impedance.core.conventions import BASE_FRAME, JOINT_NAMES
from sensorless_impedance.core.rotations import exp_so3, quaternion_xyzw_from_matrix
from sensorless_impedance.core.safety import JointStateGate, is_spd
from sensorless_impedance.formats import cdr, interfaces
from sensorless_impedance.formats.cdr import MsgType

RNG = np.random.default_rng(7)
STAMP_NS = 1_723_456_789_123_456_789  # a wall-clock-like stamp [ns]


# ------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------


def cdr_layout(data: bytes, program: list) -> tuple[int, set[int]]:
    """Walk CDR ``data`` by a field program; return (end offset, padding byte positions).

    Independent of the module under test. Ops: "i32"/"u32", "str", "seq_str", "seq_f64",
    ("f64", k) for k fixed float64 fields.
    """
    pos = 4
    padding: set[int] = set()

    def align(n: int) -> None:
        nonlocal pos
        new = pos + (-(pos - 4)) % n
        padding.update(range(pos, new))
        pos = new

    def u32() -> int:
        nonlocal pos
        align(4)
        (value,) = struct.unpack_from("<I", data, pos)
        pos += 4
        return value

    def string() -> None:
        nonlocal pos
        length = u32()  # (not "pos += u32()": that would add to the pos before the count)
        pos += length

    for op in program:
        if op in ("i32", "u32"):
            u32()
        elif op == "str":
            string()
        elif op == "seq_str":
            for _ in range(u32()):
                string()
        elif op == "seq_f64":
            k = u32()
            if k:
                align(8)
                pos += 8 * k
        elif op[0] == "f64":
            for _ in range(op[1]):
                align(8)
                pos += 8
        else:
            raise AssertionError(op)
    return pos, padding


PROGRAMS = {
    MsgType.JOINT_STATE: ["i32", "u32", "str", "seq_str", "seq_f64", "seq_f64", "seq_f64"],
    MsgType.WRENCH_STAMPED: ["i32", "u32", "str", ("f64", 6)],
    MsgType.POSE_STAMPED: ["i32", "u32", "str", ("f64", 7)],
    MsgType.FLOAT64_MULTI_ARRAY: ["u32", "u32", "seq_f64"],  # empty dim list
    MsgType.CLOCK: ["i32", "u32"],
}


def assert_equal_but_padding(ours: bytes, theirs: bytes, msg_type: str) -> None:
    """``ours`` is exactly the CDR of ``theirs``: same bytes except padding (ours zero)."""
    end, padding = cdr_layout(theirs, PROGRAMS[msg_type])
    assert len(ours) == end, f"ours has {len(ours)} bytes, the CDR encoding has {end}"
    assert len(theirs) >= end
    for i in range(end):
        if i in padding:
            assert ours[i] == 0, f"padding byte {i} is {ours[i]}"
        else:
            assert ours[i] == theirs[i], f"byte {i}: ours {ours[i]:#04x}, rclpy {theirs[i]:#04x}"


def mcap_ros2_encode(msg_type: str, message: dict) -> bytes:
    """Encode with mcap_ros2's dynamic serializer, built from our schema text."""
    return bytes(
        serialize_dynamic(msg_type, interfaces.ros2msg_schema(msg_type))[msg_type](message)
    )


def time_dict(stamp_ns: int) -> dict:
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}





def rclpy_joint_state(data: bytes) -> cdr.JointStateMsg:
    """The oracle: rclpy's deserializer, as a JointStateMsg."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    m = deserialize_message(bytes(data), JointState)
    return cdr.JointStateMsg(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
                             m.header.frame_id, tuple(m.name), np.asarray(m.position),
                             np.asarray(m.velocity), np.asarray(m.effort))


def _same_joint_state(a: cdr.JointStateMsg, b: cdr.JointStateMsg) -> None:
    assert a.stamp_ns == b.stamp_ns and a.frame_id == b.frame_id and a.names == b.names
    for x, y in zip(a[3:], b[3:], strict=True):
        np.testing.assert_array_equal(x, y)


# ------------------------------------------------------------------------------------------
# CDR encoders
# ------------------------------------------------------------------------------------------


def test_joint_state_matches_rclpy(rclpy_ser, rng, encoders):
    from sensor_msgs.msg import JointState

    q, qd, tau = rng.standard_normal((3, 7))
    ours = encoders["js"].encode(STAMP_NS, q, qd, tau)
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(STAMP_NS, 1_000_000_000)
    msg.name = list(JOINT_NAMES)
    msg.position, msg.velocity, msg.effort = q.tolist(), qd.tolist(), tau.tolist()
    theirs = rclpy_ser.serialize_message(msg)
    assert len(theirs) == len(ours)
    assert_equal_but_padding(ours, theirs, MsgType.JOINT_STATE)


def test_wrench_pose_array_clock_match_rclpy(rclpy_ser, rng, encoders):
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64MultiArray

    sec, nanosec = divmod(STAMP_NS, 1_000_000_000)
    h = rng.standard_normal(6)
    w = WrenchStamped()
    w.header.stamp.sec, w.header.stamp.nanosec = sec, nanosec
    w.header.frame_id = BASE_FRAME
    w.wrench.force.x, w.wrench.force.y, w.wrench.force.z = h[:3].tolist()
    w.wrench.torque.x, w.wrench.torque.y, w.wrench.torque.z = h[3:].tolist()
    pose = rng.standard_normal(7)
    ps = PoseStamped()
    ps.header.stamp.sec, ps.header.stamp.nanosec = sec, nanosec
    ps.header.frame_id = BASE_FRAME
    ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = pose[:3].tolist()
    o = ps.pose.orientation
    o.x, o.y, o.z, o.w = pose[3:].tolist()
    fa = Float64MultiArray()
    fa.data = h.tolist() + [0.5]
    clock = Clock()
    clock.clock.sec, clock.clock.nanosec = sec, nanosec
    cases = [
        (MsgType.WRENCH_STAMPED, encoders["wrench"].encode(STAMP_NS, h[:3], h[3:]), w),
        (MsgType.POSE_STAMPED, encoders["pose"].encode(STAMP_NS, pose[:3], pose[3:]), ps),
        (MsgType.FLOAT64_MULTI_ARRAY, cdr.Float64MultiArrayEncoder(7).encode(fa.data), fa),
        (MsgType.CLOCK, cdr.encode_clock(STAMP_NS), clock),
    ]
    for msg_type, ours, msg in cases:
        theirs = rclpy_ser.serialize_message(msg)
        assert len(theirs) == len(ours), msg_type
        assert_equal_but_padding(ours, theirs, msg_type)


def test_rclpy_deserializes_exact_encodings_with_empty_arrays(rclpy_ser):
    """Empty arrays: our bytes are the exact CDR (rclpy may add trailing bytes), still valid."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    names = ["b_joint", "a"]
    ours = cdr.JointStateEncoder(names, "base").encode(-1_700_000_000, [1.0, 2.0], None, None)
    assert len(ours) == cdr_layout(ours, PROGRAMS[MsgType.JOINT_STATE])[0]
    msg = rclpy_ser.deserialize_message(ours, JointState)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (-2, 300_000_000)
    assert msg.header.frame_id == "base"
    assert list(msg.name) == names
    assert list(msg.position) == [1.0, 2.0]
    assert len(msg.velocity) == 0 and len(msg.effort) == 0
    assert_equal_but_padding(ours, rclpy_ser.serialize_message(msg), MsgType.JOINT_STATE)

    empty = cdr.Float64MultiArrayEncoder(0).encode([])
    assert empty == b"\x00\x01\x00\x00" + bytes(12)
    assert len(rclpy_ser.deserialize_message(empty, Float64MultiArray).data) == 0


def test_encoders_byte_exact_against_mcap_ros2_serializer(rng, encoders):
    q, qd, tau = rng.standard_normal((3, 7))
    header = {"stamp": time_dict(STAMP_NS), "frame_id": ""}
    full = {"header": header, "name": list(JOINT_NAMES), "position": q.tolist(),
            "velocity": qd.tolist(), "effort": tau.tolist()}
    assert encoders["js"].encode(STAMP_NS, q, qd, tau) == mcap_ros2_encode(
        MsgType.JOINT_STATE, full
    )
    partial = {**full, "velocity": [], "effort": tau.tolist()}
    assert encoders["js"].encode(STAMP_NS, q, None, tau) == mcap_ros2_encode(
        MsgType.JOINT_STATE, partial
    )
    none = {"header": header, "name": [], "position": [], "velocity": [], "effort": []}
    no_joints = cdr.JointStateEncoder([])
    assert no_joints.encode(STAMP_NS, [], [], []) == mcap_ros2_encode(MsgType.JOINT_STATE, none)
    assert no_joints.encode(STAMP_NS, None, [], None) == mcap_ros2_encode(MsgType.JOINT_STATE, none)

    h = rng.standard_normal(6)
    frame = {"stamp": time_dict(STAMP_NS), "frame_id": BASE_FRAME}
    vec = lambda v: dict(zip("xyz", v.tolist(), strict=True))
    wrench = {"header": frame, "wrench": {"force": vec(h[:3]), "torque": vec(h[3:])}}
    assert encoders["wrench"].encode(STAMP_NS, h[:3], h[3:]) == mcap_ros2_encode(
        MsgType.WRENCH_STAMPED, wrench
    )
    pose = {"header": frame, "pose": {"position": vec(h[:3]),
                                      "orientation": dict(zip("xyzw", [0.1, 0.2, 0.3, 0.9],
                                                              strict=True))}}
    assert encoders["pose"].encode(STAMP_NS, h[:3], [0.1, 0.2, 0.3, 0.9]) == mcap_ros2_encode(
        MsgType.POSE_STAMPED, pose
    )
    for k in (0, 1, 7):
        data = rng.standard_normal(k)
        msg = {"layout": {"dim": [], "data_offset": 0}, "data": data.tolist()}
        assert cdr.Float64MultiArrayEncoder(k).encode(data) == mcap_ros2_encode(
            MsgType.FLOAT64_MULTI_ARRAY, msg
        )
    assert cdr.encode_clock(STAMP_NS) == mcap_ros2_encode(
        MsgType.CLOCK, {"clock": time_dict(STAMP_NS)}
    )


def test_encoders_accept_lists_and_views_but_check_shapes(encoders):
    h = np.arange(12.0).reshape(2, 6)
    assert encoders["wrench"].encode(0, h[1, :3], h[1, 3:]) == encoders["wrench"].encode(
        0, [6, 7, 8], (9.0, 10.0, 11.0)
    )
    strided = np.arange(14.0)[::2]  # non-contiguous (7,)
    assert encoders["array"].encode(strided) == encoders["array"].encode(strided.copy())
    with pytest.raises(ValueError, match=r"position: expected shape \(7,\)"):
        encoders["js"].encode(0, np.zeros(6), np.zeros(7), np.zeros(7))
    with pytest.raises(ValueError, match="torque"):
        encoders["wrench"].encode(0, np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="float64"):
        encoders["array"].encode(["a"] * 7)
    with pytest.raises(ValueError, match="stamp_ns"):
        encoders["pose"].encode(1.5e9, np.zeros(3), np.zeros(4))  # float stamp
    with pytest.raises(ValueError, match="stamp_ns"):
        cdr.encode_clock(2**31 * 1_000_000_000)  # seconds overflow int32
    with pytest.raises(ValueError, match="NUL"):
        cdr.JointStateEncoder(["a\x00b"])
    with pytest.raises(ValueError, match="length"):
        cdr.Float64MultiArrayEncoder(-1)


# ------------------------------------------------------------------------------------------
# Fast decoders
# ------------------------------------------------------------------------------------------


def test_joint_state_decoder_fast_path_equals_rclpy():
    pytest.importorskip("rclpy")
    dec = cdr.JointStateDecoder(JOINT_NAMES)
    q, qd, tau = RNG.standard_normal((3, 7))
    data = cdr.JointStateEncoder(JOINT_NAMES).encode(-1_700_000_001, q, qd, tau)
    fast = dec.decode(data)
    _same_joint_state(fast, rclpy_joint_state(data))
    assert fast.names is dec.names  # the fast path: the gate's name check is an identity test
    # bytes after the message (as a subscriber may get them) change nothing
    _same_joint_state(dec.decode(data + bytes(4)), fast)
    with pytest.raises(ValueError, match="trailing bytes"):
        dec.decode(data + bytes(4), strict=True)


@pytest.mark.parametrize("case", ["reordered", "frame", "no_effort", "only_effort", "rclpy"])
def test_joint_state_decoder_reads_every_layout_as_rclpy(case):
    pytest.importorskip("rclpy")
    dec = cdr.JointStateDecoder(JOINT_NAMES)
    q, qd, tau = RNG.standard_normal((3, 7))
    if case == "reordered":
        data = cdr.JointStateEncoder(JOINT_NAMES[::-1]).encode(5, q, qd, tau)
    elif case == "frame":
        data = cdr.JointStateEncoder(JOINT_NAMES, "elsewhere").encode(5, q, qd, tau)
    elif case == "no_effort":
        data = cdr.JointStateEncoder(JOINT_NAMES).encode(5, q, qd, None)
    elif case == "only_effort":
        data = cdr.JointStateEncoder(JOINT_NAMES).encode(5, None, None, tau)
        only_effort = cdr.JointStateDecoder(JOINT_NAMES, arrays=(False, False, True))
        fast = only_effort.decode(data)
        assert fast.names is only_effort.names  # its fast path
        _same_joint_state(fast, rclpy_joint_state(data))
    else:  # what a plain rclpy publisher of a JointState message sends
        from rclpy.serialization import serialize_message
        from sensor_msgs.msg import JointState

        m = JointState(name=list(JOINT_NAMES), position=q.tolist(), velocity=qd.tolist(),
                       effort=tau.tolist())
        m.header.stamp.nanosec = 5
        data = serialize_message(m)
    got = dec.decode(data)
    _same_joint_state(got, rclpy_joint_state(data))
    assert got.stamp_ns == 5


def _with_padding(data: bytes, msg_type: str, fill: int) -> bytes:
    """``data`` with every alignment padding byte (found by the independent walker) = fill."""
    _, padding = cdr_layout(data, PROGRAMS[msg_type])
    assert padding, "the case must have padding"
    return bytes(fill if i in padding else b for i, b in enumerate(data))


def test_fast_decoders_ignore_what_a_serializer_leaves_in_the_padding():
    """Fast-CDR (rclpy, a C++ driver) leaves padding bytes uninitialised: the fast paths must
    not fall back to the library for them, and must still fall back for any other byte."""
    q, qd, tau = RNG.standard_normal((3, 7))
    h = RNG.standard_normal(6)
    cases = [
        (cdr.JointStateDecoder(JOINT_NAMES, learn=False), MsgType.JOINT_STATE,
         cdr.JointStateEncoder(JOINT_NAMES).encode(5, q, qd, tau)),
        (cdr.WrenchStampedDecoder("panda_hand"), MsgType.WRENCH_STAMPED,  # 1 byte of padding
         cdr.WrenchStampedEncoder("panda_hand").encode(5, h[:3], h[3:])),
        (cdr.Float64MultiArrayDecoder(7), MsgType.FLOAT64_MULTI_ARRAY,
         cdr.Float64MultiArrayEncoder(7).encode(q)),
    ]
    types = interfaces.installed_types()
    for dec, msg_type, data in cases:
        dirty = _with_padding(data, msg_type, 0xA5)
        a, b = dec.decode(data), dec.decode(dirty)
        assert dec.library_reads == 0, msg_type
        for x, y in zip(a if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,),
                        strict=True):
            np.testing.assert_array_equal(x, y)
        # Negative control: a changed byte of the constant part (a name, a frame, a count)
        # is not the fast layout any more; the library reads it (or refuses it).
        _, padding = cdr_layout(data, PROGRAMS[msg_type])
        i = next(i for i in range(12, len(data)) if i not in padding)
        changed = data[:i] + bytes([data[i] ^ 0x01]) + data[i + 1:]
        try:
            types.deserialize(changed, msg_type)
        except ValueError:
            with pytest.raises(ValueError):
                dec.decode(changed)
        else:
            dec.decode(changed)
            assert dec.library_reads == 1, msg_type


def test_joint_state_decoder_takes_a_drivers_steady_layout_onto_the_fast_path(rclpy_ser):
    """joint_state_broadcaster's shape: the hardware's order, finger joints, garbage padding.
    The first message is read by the library, the next ones on the fast path, all as rclpy
    reads them; the names are then one tuple (the gate's check is an identity test)."""
    from sensor_msgs.msg import JointState

    names = [*JOINT_NAMES[3:], "panda_finger_joint1", *JOINT_NAMES[:3], "panda_finger_joint2"]
    dec = cdr.JointStateDecoder(JOINT_NAMES)
    got = []
    for k in range(4):
        m = JointState(name=names)
        m.header.stamp.sec, m.header.stamp.nanosec = 1, 1000 * k
        m.position, m.velocity, m.effort = RNG.standard_normal((3, len(names))).tolist()
        data = _with_padding(rclpy_ser.serialize_message(m), MsgType.JOINT_STATE, 0x5A)
        got.append(dec.decode(data))
        _same_joint_state(got[-1], rclpy_joint_state(data))
    assert dec.library_reads == 1
    assert got[1].names is got[3].names is dec.names
    # A layout change (the driver restarted without efforts) is read, then learnt.
    m = JointState(name=names, position=[0.0] * len(names), velocity=[0.0] * len(names))
    for _ in range(2):
        data = rclpy_ser.serialize_message(m)
        assert dec.decode(data).effort.size == 0
    assert dec.library_reads == 2


def test_malformed_joint_state_is_refused_by_the_gate_with_the_decoder_reason():
    dec = cdr.JointStateDecoder(JOINT_NAMES)
    gate = JointStateGate()
    good = cdr.JointStateEncoder(JOINT_NAMES).encode(1, *RNG.standard_normal((3, 7)))
    assert gate.check_message(dec, good[:40]) is None
    assert gate.rejected["malformed"] == 1 and "truncated" in gate.last_reason
    q, qd, tau = gate.check_message(dec, good)
    assert q.flags.writeable and q.base is None  # a copy, not a view into the message bytes


def test_wrench_and_array_decoders_fast_path_and_fallback():
    h = RNG.standard_normal(6)
    wd = cdr.WrenchStampedDecoder(BASE_FRAME)
    data = cdr.WrenchStampedEncoder(BASE_FRAME).encode(42, h[:3], h[3:])
    m = wd.decode(data)
    assert m.stamp_ns == 42 and m.frame_id == BASE_FRAME
    np.testing.assert_array_equal(np.concatenate((m.force, m.torque)), h)
    other = cdr.WrenchStampedEncoder("tool").encode(43, h[:3], h[3:])
    m = wd.decode(other)  # the library: the caller sees the frame
    assert (m.stamp_ns, m.frame_id) == (43, "tool")
    np.testing.assert_array_equal(np.concatenate((m.force, m.torque)), h)
    with pytest.raises(ValueError):
        wd.decode(data[:20])

    ad = cdr.Float64MultiArrayDecoder(7)
    np.testing.assert_array_equal(ad.decode(cdr.Float64MultiArrayEncoder(7).encode(h[:6].tolist()
                                                                                   + [1.0])),
                                  np.append(h, 1.0))
    assert ad.decode(cdr.Float64MultiArrayEncoder(3).encode(h[:3])).size == 3  # caller checks
    with pytest.raises(ValueError):
        ad.decode(b"\x00\x01\x00\x00\x05")
    assert cdr.header_stamp(data) == 42
    with pytest.raises(ValueError):
        cdr.header_stamp(b"\x00\x01")


def test_decoders_read_rclpy_bytes_with_layouts_and_trailing_bytes(rclpy_ser):
    """rclpy's bytes: garbage padding is ignored, trailing bytes only rejected when strict."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    msg = JointState()
    msg.name = ["j2", "j1"]
    msg.position = [0.5, -0.5]
    data = rclpy_ser.serialize_message(msg)
    dec = cdr.JointStateDecoder(["j2", "j1"], arrays=(True, False, False))
    assert len(data) > cdr_layout(data, PROGRAMS[MsgType.JOINT_STATE])[0]  # trailing bytes
    with pytest.raises(ValueError, match="trailing bytes"):
        dec.decode(data, strict=True)
    m = dec.decode(data)
    assert m.names == ("j2", "j1") and list(m.position) == [0.5, -0.5] and m.effort.size == 0

    fa = Float64MultiArray()
    fa.layout.dim = [MultiArrayDimension(label="rows", size=2, stride=4),
                     MultiArrayDimension(label="cols", size=2, stride=2)]
    fa.layout.data_offset = 1
    fa.data = [1.0, 2.0, 3.0, 4.0, 5.0]
    assert list(cdr.Float64MultiArrayDecoder(5).decode(rclpy_ser.serialize_message(fa))) == \
        fa.data.tolist()


def test_truncated_and_malformed_messages_raise_value_error(encoders):
    q = RNG.standard_normal(7)
    cases = [
        (cdr.JointStateDecoder(JOINT_NAMES).decode, encoders["js"].encode(1, q, q, q)),
        (cdr.WrenchStampedDecoder(BASE_FRAME).decode, encoders["wrench"].encode(1, q[:3], q[3:6])),
        (cdr.Float64MultiArrayDecoder(7).decode, encoders["array"].encode(q)),
    ]
    for decode, data in cases:
        decode(data)
        for cut in range(len(data)):
            with pytest.raises(ValueError, match="truncated|encapsulation"):
                decode(data[:cut])
    decode = cdr.JointStateDecoder(JOINT_NAMES).decode
    good = encoders["js"].encode(1, np.zeros(7), np.zeros(7), np.zeros(7))
    with pytest.raises(ValueError, match="encapsulation"):
        decode(b"\x00\x00\x00\x00" + good[4:])  # big-endian CDR
    bad_count = good[:20] + struct.pack("<I", 2**31) + good[24:]  # 2**31 names
    with pytest.raises(ValueError, match="sensor_msgs/msg/JointState"):
        decode(bad_count)
    frame = encoders["wrench"].encode(0, np.zeros(3), np.zeros(3))
    not_utf8 = frame[:16] + b"\xff" + frame[17:]  # "panda_link0" at 16
    with pytest.raises(ValueError, match="geometry_msgs/msg/WrenchStamped"):
        cdr.WrenchStampedDecoder(BASE_FRAME).decode(not_utf8)
    with pytest.raises(TypeError):
        cdr.JointStateDecoder(["x"]).decode("not bytes")


def test_float64_multi_array_encoder_with_a_layout_reads_in_rclpy():
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    dims = (("innovation_norm_qd,innovation_norm_q,nis", 3, 3),)
    data = cdr.Float64MultiArrayEncoder(3, dims).encode([1.0, 2.0, 3.5])
    msg = deserialize_message(data, Float64MultiArray)
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == list(dims)
    assert list(msg.data) == [1.0, 2.0, 3.5]
    decoded = interfaces.installed_types().deserialize(data, MsgType.FLOAT64_MULTI_ARRAY,
                                                       strict=True)  # exactly the CDR bytes
    assert [(d.label, d.size, d.stride) for d in decoded.layout.dim] == list(dims)


# ------------------------------------------------------------------------------------------
# Exact CDR lengths (the recorder cuts what a serializer left after the message)
# ------------------------------------------------------------------------------------------


def _exact_encodings():
    js = cdr.JointStateEncoder(JOINT_NAMES)
    q = np.linspace(-1.0, 1.0, 7)
    return [
        (MsgType.JOINT_STATE, js.encode(5, q, q, q)),
        (MsgType.JOINT_STATE, js.encode(5, None, None, q)),
        (MsgType.JOINT_STATE, js.encode(5, q, None, None)),
        (MsgType.JOINT_STATE, cdr.JointStateEncoder([]).encode(5, None, None, None)),
        (MsgType.WRENCH_STAMPED, cdr.WrenchStampedEncoder(BASE_FRAME).encode(5, q[:3], q[3:6])),
        (MsgType.POSE_STAMPED, cdr.PoseStampedEncoder("").encode(5, q[:3], q[3:])),
        (MsgType.FLOAT64_MULTI_ARRAY, cdr.Float64MultiArrayEncoder(21).encode(np.zeros(21))),
        (MsgType.FLOAT64_MULTI_ARRAY, cdr.Float64MultiArrayEncoder(0).encode(np.zeros(0))),
        (MsgType.CLOCK, cdr.encode_clock(5)),
    ]


@pytest.mark.parametrize("msg_type, data", _exact_encodings())
def test_cdr_length_of_exact_encodings_and_with_trailing_bytes(msg_type, data):
    types = interfaces.installed_types()
    assert types.cdr_length(msg_type, data) == len(data)
    assert types.cdr_length(msg_type, data + bytes(8)) == len(data)


def test_cdr_length_cuts_rclpy_trailing_bytes_for_strict_readers(rclpy_ser):
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import Imu, JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

    jazzy = get_typestore(Stores.ROS2_JAZZY)  # an independent strict reader
    types = interfaces.installed_types()
    q = np.linspace(-1.0, 1.0, 7)
    a = Float64MultiArray()
    a.layout.dim = [MultiArrayDimension(label="abc", size=2, stride=2)]
    cases = [
        (MsgType.JOINT_STATE, JointState(name=list(JOINT_NAMES), effort=q.tolist())),
        (MsgType.FLOAT64_MULTI_ARRAY, a),
        ("sensor_msgs/msg/Imu", Imu()),
        ("std_msgs/msg/String", String(data="abc")),
    ]
    trailing = 0
    for msg_type, msg in cases:
        data = rclpy_ser.serialize_message(msg)
        n = types.cdr_length(msg_type, data)
        if n < len(data):
            trailing += 1
            with pytest.raises(Exception, match="size mismatch"):  # the negative control
                jazzy.deserialize_cdr(data, msg_type)
        jazzy.deserialize_cdr(data[:n], msg_type)
        assert rclpy_ser.deserialize_message(data[:n], type(msg)) == msg  # nothing of it cut
    assert trailing == 2  # JointState and Float64MultiArray end with an empty sequence
    exact = cdr.JointStateEncoder(JOINT_NAMES).encode(0, None, None, q)
    data = rclpy_ser.serialize_message(cases[0][1])
    assert types.cdr_length(MsgType.JOINT_STATE, data) == len(exact) < len(data)


def test_cdr_length_of_malformed_buffers_is_refused():
    types = interfaces.installed_types()
    data = cdr.JointStateEncoder(JOINT_NAMES).encode(5, np.ones(7), np.ones(7), np.ones(7))
    with pytest.raises(ValueError, match="truncated"):
        types.cdr_length(MsgType.JOINT_STATE, data[:-8])
    with pytest.raises(ValueError, match="encapsulation"):
        types.cdr_length(MsgType.JOINT_STATE, b"\x01\x00\x00\x00" + data[4:])
    with pytest.raises(ValueError, match="not installed"):
        types.cdr_length("no_such_pkg/msg/Thing", data)


# ------------------------------------------------------------------------------------------
# Hot-path kernels and logging
# ------------------------------------------------------------------------------------------


def test_quaternion_kernel_equals_the_numpy_formula_on_every_branch():
    out = np.zeros(4)
    rotations = [exp_so3(RNG.standard_normal(3) * s) for s in (0.1, 1.0, 3.0) for _ in range(30)]
    rotations += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                  np.diag([-1.0, -1.0, 1.0])]  # trace -1: each diagonal branch
    for R in rotations:
        np.testing.assert_allclose(kernels.quaternion_xyzw(R, out),
                                   quaternion_xyzw_from_matrix(R), atol=1e-15)


def test_spd_kernel_agrees_with_numpy_cholesky():
    A = RNG.standard_normal((28, 28))
    P = A @ A.T + 1e-3 * np.eye(28)
    assert is_spd(P)
    assert not is_spd(-P)
    bad = P.copy()
    bad[3, 5] += 1e-3 * np.abs(P).max()  # not symmetric
    assert not is_spd(bad)
    singular = P.copy()
    singular[:, 0] = singular[0, :] = 0.0
    assert not is_spd(singular)
    nan = P.copy()
    nan[1, 1] = np.nan
    assert not is_spd(nan)
    assert not is_spd(np.ones((2, 3)))


def test_throttle_lets_one_call_through_per_period():
    from sensorless_impedance.nodes.runtime import Throttle

    t = Throttle(60.0)
    assert t() and not t() and not t()
    assert Throttle(0.0)() and Throttle(0.0)()
