"""Tests of the recording format: CDR encoders/decoders, schemas, BagWriter and read_bag.

Independent oracles: ``rclpy.serialization`` (Fast-CDR, the middleware's own serializer),
mcap_ros2's dynamic CDR encoder/decoder (built from our schema texts), the installed Jazzy .msg
and type-description files, PyYAML for metadata.yaml. The rclpy tests are skipped where rclpy is
not installed; everything else runs without ROS.
"""

from __future__ import annotations

import json
import os
import struct
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from sensorless_impedance.formats import cdr
from sensorless_impedance.formats.bag import (
    CONFIG_KEY,
    CONFIG_RECORD,
    METADATA_VERSION,
    ROSBAG2_RECORD,
    BagWriter,
    OfferedQos,
    read_bag,
)
from sensorless_impedance.formats.cdr import MsgType
from sensorless_impedance.core.conventions import BASE_FRAME, JOINT_NAMES, Topics
from sensorless_impedance.core.series import (
    ArraySeries,
    JointStateSeries,
    PoseSeries,
    WrenchSeries,
)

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
    return bytes(serialize_dynamic(msg_type, cdr.SCHEMAS[msg_type])[msg_type](message))


def time_dict(stamp_ns: int) -> dict:
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def share_dir(package: str) -> Path:
    """The installed share/<package> holding .msg files (skip if ROS interfaces are absent)."""
    prefixes = [*filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep))]
    prefixes += [sys.prefix, "/opt/ros/jazzy"]
    for prefix in prefixes:
        path = Path(prefix) / "share" / package
        if (path / "msg").is_dir():
            return path
    pytest.skip(f"no installed share/{package}/msg")


@pytest.fixture
def rclpy_ser():
    return pytest.importorskip("rclpy.serialization")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(42)


@pytest.fixture
def encoders():
    return {
        "js": cdr.JointStateEncoder(JOINT_NAMES),
        "wrench": cdr.WrenchStampedEncoder(BASE_FRAME),
        "array": cdr.Float64MultiArrayEncoder(7),
        "pose": cdr.PoseStampedEncoder(BASE_FRAME),
    }



N_STEPS = 200
STEP_NS = 1_000_000  # 1 kHz [ns]
T0_NS = 5_000_000_000


@pytest.fixture
def recorded(tmp_path: Path, rng: np.random.Generator, encoders) -> dict:
    """A bag written by BagWriter, as the runner would: interleaved topics, one step per ms."""
    q, qd, tau = rng.standard_normal((3, N_STEPS, 7))
    h = rng.standard_normal((N_STEPS, 6))
    p = rng.standard_normal((N_STEPS, 3))
    quat = rng.standard_normal((N_STEPS, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    t = T0_NS + STEP_NS * np.arange(N_STEPS, dtype=np.int64)
    stamp = t - 250_000  # header stamps differ from log times
    config = "gains:\n  K: [1.0, 2.0]  # [N/m]\nname: 'Prüfstand'\n"
    directory = tmp_path / "run"
    with BagWriter(directory, metadata={"extra": {"a": "1"}}) as bag:
        bag.add_topic(Topics.JOINT_STATES, MsgType.JOINT_STATE)
        bag.add_topic(Topics.TRUTH_WRENCH, MsgType.WRENCH_STAMPED, qos=OfferedQos("best_effort"))
        bag.add_topic(Topics.EFFORT_COMMAND, MsgType.FLOAT64_MULTI_ARRAY)
        bag.add_topic(Topics.CURRENT_POSE, MsgType.POSE_STAMPED)
        bag.add_topic(Topics.CLOCK, MsgType.CLOCK)
        bag.add_metadata(CONFIG_RECORD, {CONFIG_KEY: config})
        for k in range(N_STEPS):
            ti = int(t[k])
            bag.write(Topics.CLOCK, cdr.encode_clock(ti), ti)
            bag.write(Topics.JOINT_STATES, encoders["js"].encode(ti, q[k], qd[k], tau[k]), ti)
            if k % 2 == 0:  # a slower topic
                bag.write(
                    Topics.TRUTH_WRENCH,
                    encoders["wrench"].encode(int(stamp[k]), h[k, :3], h[k, 3:]),
                    ti,
                    publish_time_ns=ti + 7,
                )
            bag.write(Topics.EFFORT_COMMAND, encoders["array"].encode(tau[k]), ti)
            bag.write(Topics.CURRENT_POSE, encoders["pose"].encode(int(stamp[k]), p[k], quat[k]), ti)
        counts = bag.counts
    return {
        "dir": directory,
        "counts": counts,
        "t": t,
        "stamp": stamp,
        "q": q,
        "qd": qd,
        "tau": tau,
        "h": h,
        "p": p,
        "quat": quat,
        "config": config,
    }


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
    assert encoders["js"].encode(STAMP_NS, q, qd, tau) == mcap_ros2_encode(MsgType.JOINT_STATE, full)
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
    vec = lambda v: dict(zip("xyz", v.tolist()))  # noqa: E731
    wrench = {"header": frame, "wrench": {"force": vec(h[:3]), "torque": vec(h[3:])}}
    assert encoders["wrench"].encode(STAMP_NS, h[:3], h[3:]) == mcap_ros2_encode(
        MsgType.WRENCH_STAMPED, wrench
    )
    pose = {"header": frame, "pose": {"position": vec(h[:3]),
                                      "orientation": dict(zip("xyzw", [0.1, 0.2, 0.3, 0.9]))}}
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
# CDR decoders
# ------------------------------------------------------------------------------------------


def test_decoders_round_trip(rng, encoders):
    q, qd, tau = rng.standard_normal((3, 7))
    m = cdr.decode_joint_state(encoders["js"].encode(STAMP_NS, q, qd, tau))
    assert m.stamp_ns == STAMP_NS and m.frame_id == "" and m.names == JOINT_NAMES
    assert np.array_equal(m.position, q) and np.array_equal(m.velocity, qd)
    assert np.array_equal(m.effort, tau)
    m = cdr.decode_joint_state(cdr.JointStateEncoder(["x"]).encode(-1, [1.0], None, [2.0]))
    assert m.stamp_ns == -1 and m.velocity.shape == (0,) and list(m.effort) == [2.0]

    h = rng.standard_normal(6)
    w = cdr.decode_wrench_stamped(encoders["wrench"].encode(STAMP_NS, h[:3], h[3:]))
    assert (w.stamp_ns, w.frame_id) == (STAMP_NS, BASE_FRAME)
    assert np.array_equal(np.r_[w.force, w.torque], h)
    p = cdr.decode_pose_stamped(encoders["pose"].encode(7, h[:3], np.r_[h[3:], 1.0]))
    assert p.stamp_ns == 7 and np.array_equal(np.r_[p.position, p.orientation_xyzw], np.r_[h, 1])
    a = cdr.decode_float64_multi_array(encoders["array"].encode(np.r_[h, 3.0]))
    assert a.dims == () and a.data_offset == 0 and np.array_equal(a.data, np.r_[h, 3.0])
    assert cdr.decode_clock(cdr.encode_clock(STAMP_NS)) == STAMP_NS


def test_decoders_read_foreign_encodings(rclpy_ser):
    """rclpy's bytes: garbage padding is ignored, trailing bytes only rejected when strict."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    msg = JointState()
    msg.name = ["j2", "j1"]
    msg.position = [0.5, -0.5]
    data = rclpy_ser.serialize_message(msg)
    assert len(data) > cdr_layout(data, PROGRAMS[MsgType.JOINT_STATE])[0]  # trailing bytes
    with pytest.raises(ValueError, match="trailing bytes"):
        cdr.decode_joint_state(data)
    m = cdr.decode_joint_state(data, strict=False)
    assert m.names == ("j2", "j1") and list(m.position) == [0.5, -0.5] and m.effort.size == 0

    fa = Float64MultiArray()
    fa.layout.dim = [MultiArrayDimension(label="rows", size=2, stride=4),
                     MultiArrayDimension(label="cols", size=2, stride=2)]
    fa.layout.data_offset = 1
    fa.data = [1.0, 2.0, 3.0, 4.0, 5.0]
    a = cdr.decode_float64_multi_array(rclpy_ser.serialize_message(fa))
    assert a.dims == (("rows", 2, 4), ("cols", 2, 2)) and a.data_offset == 1
    assert list(a.data) == fa.data.tolist()


def test_truncated_messages_raise_value_error(rng, encoders):
    q = rng.standard_normal(7)
    cases = [
        (cdr.decode_joint_state, encoders["js"].encode(1, q, q, q)),
        (cdr.decode_wrench_stamped, encoders["wrench"].encode(1, q[:3], q[3:6])),
        (cdr.decode_pose_stamped, encoders["pose"].encode(1, q[:3], q[3:])),
        (cdr.decode_float64_multi_array, encoders["array"].encode(q)),
        (cdr.decode_clock, cdr.encode_clock(1)),
    ]
    for decode, data in cases:
        decode(data)
        for cut in range(len(data)):
            with pytest.raises(ValueError, match="truncated"):
                decode(data[:cut])


def test_malformed_messages_raise_value_error(encoders):
    good = encoders["js"].encode(1, np.zeros(7), np.zeros(7), np.zeros(7))
    with pytest.raises(ValueError, match="encapsulation"):
        cdr.decode_joint_state(b"\x00\x00\x00\x00" + good[4:])  # big-endian CDR
    with pytest.raises(ValueError, match="encapsulation"):
        cdr.decode_clock(b"\x00\x07\x00\x00" + bytes(8))
    with pytest.raises(ValueError, match="trailing bytes"):
        cdr.decode_joint_state(good + bytes(8))
    with pytest.raises(ValueError, match="trailing bytes"):
        cdr.decode_clock(cdr.encode_clock(1) + b"\x00")
    # name count claims 2**31 strings
    bad_count = good[:20] + struct.pack("<I", 2**31) + good[24:]
    with pytest.raises(ValueError, match="bad length of name"):
        cdr.decode_joint_state(bad_count)
    # frame_id length larger than the message
    with pytest.raises(ValueError, match="truncated buffer reading header.frame_id"):
        cdr.decode_wrench_stamped(cdr.ENCAPSULATION + bytes(8) + struct.pack("<I", 1000))
    frame = encoders["wrench"].encode(0, np.zeros(3), np.zeros(3))
    no_nul = frame[:27] + b"X" + frame[28:]  # length 12 at 12, "panda_link0" at 16, NUL at 27
    with pytest.raises(ValueError, match="not NUL-terminated"):
        cdr.decode_wrench_stamped(no_nul)
    not_utf8 = frame[:16] + b"\xff" + frame[17:]
    with pytest.raises(ValueError, match="not UTF-8"):
        cdr.decode_wrench_stamped(not_utf8)
    with pytest.raises(TypeError):
        cdr.decode_clock("not bytes")


# ------------------------------------------------------------------------------------------
# Schemas and type hashes
# ------------------------------------------------------------------------------------------

SCHEMA_ORDER = {
    MsgType.JOINT_STATE: ["std_msgs/Header", "builtin_interfaces/Time"],
    MsgType.WRENCH_STAMPED: [
        "geometry_msgs/Wrench", "geometry_msgs/Vector3", "std_msgs/Header",
        "builtin_interfaces/Time",
    ],
    MsgType.FLOAT64_MULTI_ARRAY: ["std_msgs/MultiArrayLayout", "std_msgs/MultiArrayDimension"],
    MsgType.POSE_STAMPED: [
        "geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
        "std_msgs/Header", "builtin_interfaces/Time",
    ],
    MsgType.CLOCK: ["builtin_interfaces/Time"],
}


def _msg_file(name: str) -> str:
    package, _, msg = name.replace("/msg/", "/").partition("/")
    return (share_dir(package) / "msg" / f"{msg}.msg").read_text()


@pytest.mark.parametrize("msg_type", cdr.SUPPORTED_TYPES)
def test_schema_is_installed_msg_text_with_dependencies(msg_type):
    expected = _msg_file(msg_type) + "".join(
        f"\n{'=' * 80}\nMSG: {dep}\n{_msg_file(dep)}" for dep in SCHEMA_ORDER[msg_type]
    )
    assert cdr.SCHEMAS[msg_type] == expected


@pytest.mark.parametrize("msg_type", cdr.SUPPORTED_TYPES)
def test_type_hashes_match_installed_type_descriptions(msg_type):
    package, _, name = msg_type.partition("/msg/")
    description = json.loads((share_dir(package) / "msg" / f"{name}.json").read_text())
    hashes = {h["type_name"]: h["hash_string"] for h in description["type_hashes"]}
    assert cdr.TYPE_DESCRIPTION_HASHES[msg_type] == hashes[msg_type]


# ------------------------------------------------------------------------------------------
# BagWriter: what other tools see
# ------------------------------------------------------------------------------------------


def test_bag_layout_and_mcap_records(recorded):
    directory = recorded["dir"]
    assert sorted(p.name for p in directory.iterdir()) == ["metadata.yaml", "run_0.mcap"]
    with open(directory / "run_0.mcap", "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        records = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == "ros2"
    assert header.library.startswith("sensorless_impedance/")
    schemas = {s.name: s for s in summary.schemas.values()}
    assert sorted(schemas) == sorted(cdr.SUPPORTED_TYPES)  # one schema per type
    for name, schema in schemas.items():
        assert schema.encoding == "ros2msg"
        assert schema.data.decode() == cdr.SCHEMAS[name]
    channels = {c.topic: c for c in summary.channels.values()}
    assert len(channels) == 5
    for channel in channels.values():
        assert channel.message_encoding == "cdr"
        qos = yaml.safe_load(channel.metadata["offered_qos_profiles"])
        schema_name = summary.schemas[channel.schema_id].name
        assert channel.metadata["topic_type_hash"] == cdr.TYPE_DESCRIPTION_HASHES[schema_name]
        assert len(qos) == 1 and qos[0]["durability"] == "volatile"
        assert qos[0]["deadline"] == {"sec": 9223372036, "nsec": 854775807}
    wrench_qos = yaml.safe_load(channels[Topics.TRUTH_WRENCH].metadata["offered_qos_profiles"])
    assert wrench_qos[0]["reliability"] == "best_effort"
    counts = {summary.channels[i].topic: n
              for i, n in summary.statistics.channel_message_counts.items()}
    assert counts == recorded["counts"]
    assert records[CONFIG_RECORD] == {CONFIG_KEY: recorded["config"]}
    assert records["extra"] == {"a": "1"}
    assert set(records[ROSBAG2_RECORD]) == {"serialized_metadata"}


def test_mcap_ros2_decodes_every_message(recorded):
    r = recorded
    seen = {topic: 0 for topic in r["counts"]}
    with open(r["dir"] / "run_0.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            k = int((message.log_time - T0_NS) // STEP_NS)
            topic = channel.topic
            seen[topic] += 1
            if topic == Topics.JOINT_STATES:
                assert schema.name == MsgType.JOINT_STATE
                assert msg.name == list(JOINT_NAMES)
                assert msg.position == r["q"][k].tolist() and msg.effort == r["tau"][k].tolist()
                assert msg.velocity == r["qd"][k].tolist()
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == r["t"][k]
            elif topic == Topics.TRUTH_WRENCH:
                f_, t_ = msg.wrench.force, msg.wrench.torque
                assert [f_.x, f_.y, f_.z, t_.x, t_.y, t_.z] == r["h"][k].tolist()
                assert msg.header.frame_id == BASE_FRAME
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == r["stamp"][k]
                assert message.publish_time == message.log_time + 7
            elif topic == Topics.EFFORT_COMMAND:
                assert msg.data == r["tau"][k].tolist()
                assert msg.layout.dim == [] and msg.layout.data_offset == 0
            elif topic == Topics.CURRENT_POSE:
                pos, o = msg.pose.position, msg.pose.orientation
                assert [pos.x, pos.y, pos.z] == r["p"][k].tolist()
                assert [o.x, o.y, o.z, o.w] == r["quat"][k].tolist()
            else:
                assert msg.clock.sec * 10**9 + msg.clock.nanosec == message.log_time
    assert seen == r["counts"]


def test_mcap_ros2_reader_sees_topics_types_and_counts(recorded):
    with warnings.catch_warnings():  # the module warns that it is deprecated, on first import
        warnings.simplefilter("ignore", DeprecationWarning)
        from mcap_ros2.reader import read_ros2_messages
    counts: dict[str, int] = {}
    types: dict[str, str] = {}
    for m in read_ros2_messages(str(recorded["dir"] / "run_0.mcap")):
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
        types[m.channel.topic] = m.schema.name
    assert counts == recorded["counts"]
    assert counts[Topics.TRUTH_WRENCH] == N_STEPS // 2 and counts[Topics.CLOCK] == N_STEPS
    assert types == {
        Topics.JOINT_STATES: MsgType.JOINT_STATE,
        Topics.TRUTH_WRENCH: MsgType.WRENCH_STAMPED,
        Topics.EFFORT_COMMAND: MsgType.FLOAT64_MULTI_ARRAY,
        Topics.CURRENT_POSE: MsgType.POSE_STAMPED,
        Topics.CLOCK: MsgType.CLOCK,
    }


def test_metadata_yaml(recorded):
    r = recorded
    document = yaml.safe_load((r["dir"] / "metadata.yaml").read_text())
    info = document["rosbag2_bagfile_information"]
    assert info["version"] == METADATA_VERSION == 9
    assert info["storage_identifier"] == "mcap"
    assert info["ros_distro"] == "jazzy"
    assert info["message_count"] == sum(r["counts"].values())
    assert info["starting_time"] == {"nanoseconds_since_epoch": int(r["t"][0])}
    assert info["duration"] == {"nanoseconds": int(r["t"][-1] - r["t"][0])}
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert info["relative_file_paths"] == ["run_0.mcap"]
    assert info["files"] == [{
        "path": "run_0.mcap",
        "starting_time": {"nanoseconds_since_epoch": int(r["t"][0])},
        "duration": {"nanoseconds": int(r["t"][-1] - r["t"][0])},
        "message_count": info["message_count"],
    }]
    assert info["custom_data"] is None
    counts = {}
    for entry in info["topics_with_message_count"]:
        meta = entry["topic_metadata"]
        counts[meta["name"]] = entry["message_count"]
        assert meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"] == cdr.TYPE_DESCRIPTION_HASHES[meta["type"]]
        (qos,) = meta["offered_qos_profiles"]
        assert set(qos) == {
            "history", "depth", "reliability", "durability", "deadline", "lifespan",
            "liveliness", "liveliness_lease_duration", "avoid_ros_namespace_conventions",
        }
    assert counts == r["counts"]
    # The copy inside the MCAP file says the same.
    with open(r["dir"] / "run_0.mcap", "rb") as f:
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert yaml.safe_load(records[ROSBAG2_RECORD]["serialized_metadata"]) == info


def test_writer_counts_and_empty_bag(tmp_path):
    with BagWriter(tmp_path / "empty", compression="none") as bag:
        bag.add_topic("/j", MsgType.JOINT_STATE)
        assert bag.counts == {"/j": 0}
        assert bag.types == {"/j": MsgType.JOINT_STATE}
    info = yaml.safe_load((tmp_path / "empty" / "metadata.yaml").read_text())
    info = info["rosbag2_bagfile_information"]
    assert info["message_count"] == 0 and info["topics_with_message_count"][0]["message_count"] == 0
    back = read_bag(tmp_path / "empty")
    assert back.counts == {"/j": 0} and back.topics["/j"].position.shape == (0, 0)


# ------------------------------------------------------------------------------------------
# BagWriter: misuse
# ------------------------------------------------------------------------------------------


def test_refuses_to_overwrite_non_empty_directory(tmp_path):
    directory = tmp_path / "run"
    directory.mkdir()
    (directory / "keep.txt").write_text("precious")
    with pytest.raises(FileExistsError, match="not empty"):
        BagWriter(directory)
    assert [p.name for p in directory.iterdir()] == ["keep.txt"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError, match="not a directory"):
        BagWriter(tmp_path / "file")
    (tmp_path / "fresh").mkdir()  # an existing empty directory is fine
    BagWriter(tmp_path / "fresh").close()
    assert (tmp_path / "fresh" / "fresh_0.mcap").exists()


def test_writer_rejects_misuse(tmp_path):
    with pytest.raises(ValueError, match="compression"):
        BagWriter(tmp_path / "a", compression="gzip")
    with pytest.raises(ValueError, match="chunk_size"):
        BagWriter(tmp_path / "b", chunk_size=0)
    bag = BagWriter(tmp_path / "c")
    with pytest.raises(ValueError, match="unsupported message type"):
        bag.add_topic("/s", "std_msgs/msg/String")
    with pytest.raises(ValueError, match="fully qualified"):
        bag.add_topic("joint_states", MsgType.JOINT_STATE)
    bag.add_topic("/j", MsgType.JOINT_STATE)
    with pytest.raises(ValueError, match="already added"):
        bag.add_topic("/j", MsgType.JOINT_STATE)
    with pytest.raises(ValueError, match="not added"):
        bag.write("/k", b"", 0)
    with pytest.raises(ValueError, match="times"):
        bag.write("/j", cdr.encode_clock(0), -1)
    with pytest.raises(TypeError):
        bag.write("/j", cdr.encode_clock(0), 1.5)
    with pytest.raises(TypeError, match="bytes"):
        bag.write("/j", "text", 0)
    with pytest.raises(ValueError, match="reserved"):
        bag.add_metadata(ROSBAG2_RECORD, {})
    with pytest.raises(ValueError, match="must be str"):
        bag.add_metadata("x", {"k": 1})
    with pytest.raises(ValueError, match="reliability"):
        OfferedQos("sometimes")
    assert bag.counts == {"/j": 0}  # rejected writes are not counted
    bag.close()
    bag.close()  # idempotent
    with pytest.raises(ValueError, match="after close"):
        bag.write("/j", cdr.encode_clock(0), 0)
    with pytest.raises(ValueError, match="closed"):
        bag.add_topic("/k", MsgType.CLOCK)


def test_bag_is_complete_after_exception_in_with_block(tmp_path):
    with pytest.raises(RuntimeError, match="controller diverged"):
        with BagWriter(tmp_path / "crash") as bag:
            bag.add_topic(Topics.CLOCK, MsgType.CLOCK)
            for k in range(3):
                bag.write(Topics.CLOCK, cdr.encode_clock(k), k)
            raise RuntimeError("controller diverged")
    assert read_bag(tmp_path / "crash").counts == {Topics.CLOCK: 3}
    info = yaml.safe_load((tmp_path / "crash" / "metadata.yaml").read_text())
    assert info["rosbag2_bagfile_information"]["message_count"] == 3


# ------------------------------------------------------------------------------------------
# read_bag
# ------------------------------------------------------------------------------------------


def test_read_bag_round_trips_values_and_stamps(recorded):
    r = recorded
    bag = read_bag(r["dir"])
    assert bag.counts == r["counts"]
    assert bag.types[Topics.CLOCK] == MsgType.CLOCK and Topics.CLOCK not in bag.topics
    js = bag.topics[Topics.JOINT_STATES]
    assert isinstance(js, JointStateSeries) and js.names == JOINT_NAMES
    assert np.array_equal(js.stamp_ns, r["t"]) and js.stamp_ns.dtype == np.int64
    assert np.array_equal(js.log_time_ns, r["t"])
    assert np.array_equal(js.position, r["q"]) and np.array_equal(js.velocity, r["qd"])
    assert np.array_equal(js.effort, r["tau"])
    w = bag.topics[Topics.TRUTH_WRENCH]
    assert isinstance(w, WrenchSeries) and w.frame_id == BASE_FRAME
    assert np.array_equal(w.stamp_ns, r["stamp"][::2])
    assert np.array_equal(w.log_time_ns, r["t"][::2])
    assert np.array_equal(w.wrench, r["h"][::2])
    a = bag.topics[Topics.EFFORT_COMMAND]
    assert isinstance(a, ArraySeries) and np.array_equal(a.data, r["tau"])
    assert np.array_equal(a.log_time_ns, r["t"])
    p = bag.topics[Topics.CURRENT_POSE]
    assert isinstance(p, PoseSeries) and p.frame_id == BASE_FRAME
    assert np.array_equal(p.stamp_ns, r["stamp"])
    assert np.array_equal(p.position, r["p"]) and np.array_equal(p.orientation_xyzw, r["quat"])
    assert bag.metadata[CONFIG_RECORD] == {CONFIG_KEY: r["config"]}
    assert yaml.safe_load(bag.metadata[CONFIG_RECORD][CONFIG_KEY])["name"] == "Prüfstand"

    from_file = read_bag(r["dir"] / "run_0.mcap")  # the .mcap file alone
    assert from_file.counts == bag.counts
    assert np.array_equal(from_file.topics[Topics.JOINT_STATES].position, r["q"])


def test_read_bag_topic_filter(recorded):
    bag = read_bag(recorded["dir"], topics=[Topics.TRUTH_WRENCH])
    assert list(bag.topics) == [Topics.TRUTH_WRENCH]
    assert bag.counts == recorded["counts"]  # all topics still listed
    assert len(bag.types) == 5
    with pytest.raises(ValueError, match="/nope"):
        read_bag(recorded["dir"], topics=["/nope"])


def test_read_bag_of_a_foreign_recording(tmp_path, rclpy_ser):
    """Written by plain mcap + rclpy (like rosbag2_py would): out-of-order log times, trailing
    bytes after empty arrays, joint order not ours and changing, an unknown type, no
    metadata.yaml."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    directory = tmp_path / "foreign"
    directory.mkdir()
    with open(directory / "whatever.mcap", "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="someone else")
        js_schema = w.register_schema(
            MsgType.JOINT_STATE, "ros2msg", cdr.SCHEMAS[MsgType.JOINT_STATE].encode()
        )
        str_schema = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        js_channel = w.register_channel("/arm/joint_states", "cdr", js_schema)
        str_channel = w.register_channel("/chatter", "cdr", str_schema)
        order = [0, 3, 1, 2, 4]  # log-time order of the five written messages
        for i, k in enumerate(order):
            msg = JointState()
            msg.header.stamp.sec = 100 + k
            names = ["elbow", "shoulder"] if k != 2 else ["shoulder", "elbow"]
            values = {"elbow": 1.0 + k, "shoulder": -1.0 - k}
            msg.name = names
            msg.position = [values[n] for n in names]
            msg.velocity = [10 * values[n] for n in names]  # effort left empty
            w.add_message(js_channel, 1_000 + k, rclpy_ser.serialize_message(msg), 1_000 + k)
            w.add_message(str_channel, 1_000 + i, rclpy_ser.serialize_message(String(data="hi")),
                          0)
        w.finish()

    bag = read_bag(directory)
    assert bag.types == {"/arm/joint_states": MsgType.JOINT_STATE,
                         "/chatter": "std_msgs/msg/String"}
    assert bag.counts == {"/arm/joint_states": 5, "/chatter": 5}
    assert list(bag.topics) == ["/arm/joint_states"]
    js = bag.topics["/arm/joint_states"]
    assert js.names == ("elbow", "shoulder")  # as recorded, not reordered to anything
    k = np.arange(5)
    assert np.array_equal(js.log_time_ns, 1_000 + k)
    assert np.array_equal(js.stamp_ns, (100 + k) * 1_000_000_000)
    assert np.array_equal(js.position, np.c_[1.0 + k, -1.0 - k])
    assert np.array_equal(js.velocity, 10 * np.c_[1.0 + k, -1.0 - k])
    assert js.effort.shape == (5, 2) and np.isnan(js.effort).all()
    with pytest.raises(ValueError, match="trailing bytes"):
        read_bag(directory, strict=True)


def test_read_bag_errors_name_the_path(tmp_path):
    missing = tmp_path / "no_such_bag"
    with pytest.raises(FileNotFoundError, match="no_such_bag"):
        read_bag(missing)
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_bytes(b"hello, this is not an MCAP file at all")
    with pytest.raises(ValueError, match=r"notes\.mcap is not an MCAP file"):
        read_bag(not_mcap)
    empty_dir = tmp_path / "empty_dir"
    empty_dir.mkdir()
    with pytest.raises(FileNotFoundError, match="empty_dir"):
        read_bag(empty_dir)
    sqlite = tmp_path / "sqlite_bag"
    sqlite.mkdir()
    (sqlite / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n"
        "  relative_file_paths: [sqlite_bag_0.db3]\n"
    )
    with pytest.raises(ValueError, match="sqlite3"):
        read_bag(sqlite)
