"""Tests of the recording format: schemas and type hashes of the installed interfaces,
BagWriter and read_bag. (The CDR codecs are tested in test_wire.py.)

Independent oracles: the installed Jazzy .msg and type-description files, rosbags' rosbag2
Reader and its own Jazzy typestore, mcap_ros2's decoder and reader, ``rclpy.serialization``,
PyYAML for metadata.yaml. The rclpy tests are skipped where rclpy is not installed; everything
else runs without ROS.
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from sensorless_impedance.core.conventions import BASE_FRAME, JOINT_NAMES, Topics
from sensorless_impedance.core.series import (
    ArraySeries,
    JointStateSeries,
    PoseSeries,
    WrenchSeries,
)
from sensorless_impedance.formats import cdr, interfaces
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

STAMP_NS = 1_723_456_789_123_456_789  # a wall-clock-like stamp [ns]


# ------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------


def share_dir(package: str) -> Path:
    """The installed share/<package> holding .msg files (skip if ROS interfaces are absent)."""
    prefixes = [*filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep))]
    prefixes += [sys.prefix, "/opt/ros/jazzy"]
    for prefix in prefixes:
        path = Path(prefix) / "share" / package
        if (path / "msg").is_dir():
            return path
    pytest.skip(f"no installed share/{package}/msg")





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
            bag.write(Topics.CURRENT_POSE, encoders["pose"].encode(int(stamp[k]), p[k], quat[k]),
                      ti)
        counts = bag.counts
        types = bag.types
    return {
        "dir": directory,
        "counts": counts,
        "types": types,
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
    "sensor_msgs/msg/Imu": [
        "geometry_msgs/Quaternion", "geometry_msgs/Vector3", "std_msgs/Header",
        "builtin_interfaces/Time",
    ],
    "std_msgs/msg/String": [],
}


def _msg_file(name: str) -> str:
    package, _, msg = name.replace("/msg/", "/").partition("/")
    return (share_dir(package) / "msg" / f"{msg}.msg").read_text()


@pytest.mark.parametrize("msg_type", sorted(SCHEMA_ORDER))
def test_schema_is_installed_msg_text_with_dependencies(msg_type):
    expected = _msg_file(msg_type) + "".join(
        f"\n{'=' * 80}\nMSG: {dep}\n{_msg_file(dep)}" for dep in SCHEMA_ORDER[msg_type]
    )
    assert interfaces.ros2msg_schema(msg_type) == expected
    assert interfaces.ros2msg_schema(msg_type.replace("/msg/", "/")) == expected  # ROS 1 style


@pytest.mark.parametrize("msg_type", sorted(SCHEMA_ORDER))
def test_type_hashes_match_installed_type_descriptions_and_the_definition(msg_type):
    package, _, name = msg_type.partition("/msg/")
    description = json.loads((share_dir(package) / "msg" / f"{name}.json").read_text())
    hashes = {h["type_name"]: h["hash_string"] for h in description["type_hashes"]}
    assert interfaces.type_hash(msg_type) == hashes[msg_type]
    # rosbags computes the RIHS01 hash from the schema text: the same definition.
    types = interfaces.InstalledTypes()
    types.msgdef(msg_type)
    assert types.store.hash_rihs01(msg_type) == hashes[msg_type]


def test_a_type_that_is_not_installed_is_named_in_the_error():
    assert interfaces.is_installed("sensor_msgs/msg/Imu")
    assert not interfaces.is_installed("no_such_pkg/msg/Thing")
    with pytest.raises(ValueError, match="no_such_pkg/msg/Thing.*not installed"):
        interfaces.ros2msg_schema("no_such_pkg/msg/Thing")
    with pytest.raises(ValueError, match="no_such_pkg"):
        interfaces.type_hash("no_such_pkg/msg/Thing")
    with pytest.raises(ValueError, match="pkg/msg/Name"):
        interfaces.ros2msg_schema("just_a_name")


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
    assert sorted(schemas) == sorted(set(recorded["types"].values()))  # one schema per type
    for name, schema in schemas.items():
        assert schema.encoding == "ros2msg"
        assert schema.data.decode() == interfaces.ros2msg_schema(name)
    channels = {c.topic: c for c in summary.channels.values()}
    assert len(channels) == 5
    for channel in channels.values():
        assert channel.message_encoding == "cdr"
        qos = yaml.safe_load(channel.metadata["offered_qos_profiles"])
        schema_name = summary.schemas[channel.schema_id].name
        assert channel.metadata["topic_type_hash"] == interfaces.type_hash(schema_name)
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


def test_rosbags_reader_opens_the_bag_and_its_jazzy_typestore_decodes_every_message(recorded):
    """rosbags reads metadata.yaml and the MCAP storage itself, and its own copy of Jazzy's
    definitions (not the installed files this package uses) decodes every message strictly."""
    r = recorded
    store = get_typestore(Stores.ROS2_JAZZY)
    seen = dict.fromkeys(r["counts"], 0)
    with Reader(r["dir"]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == r["types"]
        for c in reader.connections:
            assert c.digest == store.hash_rihs01(c.msgtype)  # type_description_hash
            assert c.msgcount == r["counts"][c.topic]
        for connection, log_time, data in reader.messages():
            msg = store.deserialize_cdr(data, connection.msgtype)  # rejects trailing bytes
            k = int((log_time - T0_NS) // STEP_NS)
            seen[connection.topic] += 1
            if connection.topic == Topics.JOINT_STATES:
                assert list(msg.name) == list(JOINT_NAMES)
                assert np.array_equal(msg.position, r["q"][k])
                assert np.array_equal(msg.velocity, r["qd"][k])
                assert np.array_equal(msg.effort, r["tau"][k])
            elif connection.topic == Topics.EFFORT_COMMAND:
                assert np.array_equal(msg.data, r["tau"][k])
            elif connection.topic == Topics.CLOCK:
                assert msg.clock.sec * 10**9 + msg.clock.nanosec == log_time
    assert seen == r["counts"]


def test_any_installed_type_is_recorded_with_its_installed_definition(tmp_path, rclpy_ser):
    """Imu and String (no hand-written codec): BagWriter takes their schema and hash from the
    installed interface files; rosbags' Reader decodes them field by field; read_bag lists
    them without decoding."""
    from sensor_msgs.msg import Imu
    from std_msgs.msg import String

    imu = Imu()
    imu.header.frame_id = "imu_link"
    imu.header.stamp.sec, imu.header.stamp.nanosec = 12, 345
    imu.orientation.x, imu.orientation.w = 0.6, 0.8
    imu.angular_velocity.z = -1.5
    imu.linear_acceleration.z = 9.81
    imu.orientation_covariance[0] = 0.01
    directory = tmp_path / "any"
    with BagWriter(directory) as bag:
        bag.add_topic("/imu", "sensor_msgs/msg/Imu", qos=OfferedQos("best_effort"))
        bag.add_topic("/chatter", "std_msgs/msg/String")
        for k in range(3):
            bag.write("/imu", rclpy_ser.serialize_message(imu), 1_000 + k)
            bag.write("/chatter", rclpy_ser.serialize_message(String(data=f"hällo {k}")),
                      1_000 + k)
    store = get_typestore(Stores.ROS2_JAZZY)
    got = {"/imu": [], "/chatter": []}
    with Reader(directory) as reader:
        for c in reader.connections:
            assert c.digest == store.hash_rihs01(c.msgtype) == interfaces.type_hash(c.msgtype)
            assert c.msgdef.data == interfaces.ros2msg_schema(c.msgtype)
        for connection, log_time, data in reader.messages():
            got[connection.topic].append((log_time, store.deserialize_cdr(data,
                                                                            connection.msgtype)))
    assert [t for t, _ in got["/imu"]] == [1_000, 1_001, 1_002]
    for _, m in got["/imu"]:
        assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (
            12, 345, "imu_link")
        assert (m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w) == (
            0.6, 0.0, 0.0, 0.8)
        assert m.angular_velocity.z == -1.5 and m.linear_acceleration.z == 9.81
        assert m.orientation_covariance[0] == 0.01 and m.orientation_covariance[1:].sum() == 0
    assert [m.data for _, m in got["/chatter"]] == ["hällo 0", "hällo 1", "hällo 2"]
    back = read_bag(directory)
    assert back.types == {"/imu": "sensor_msgs/msg/Imu", "/chatter": "std_msgs/msg/String"}
    assert back.counts == {"/imu": 3, "/chatter": 3} and back.topics == {}


def test_metadata_yaml(recorded):
    r = recorded
    document = yaml.safe_load((r["dir"] / "metadata.yaml").read_text())
    info = document["rosbag2_bagfile_information"]
    assert info["version"] == METADATA_VERSION == 9
    assert info["storage_identifier"] == "mcap"
    assert isinstance(info["ros_distro"], str)  # the writer's name (rosbags)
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
        assert meta["type_description_hash"] == interfaces.type_hash(meta["type"])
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
    with pytest.raises(ValueError, match="not installed"):
        bag.add_topic("/s", "std_msgs/msg/NoSuchType")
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
            MsgType.JOINT_STATE, "ros2msg", interfaces.ros2msg_schema(MsgType.JOINT_STATE).encode()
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


def test_queued_writer_cuts_trailing_bytes_counts_malformed_messages_refuses_unknown_types(
        tmp_path, rclpy_ser):
    from sensor_msgs.msg import JointState

    from sensorless_impedance.formats.bag_queue import QueuedBagWriter

    writer = QueuedBagWriter(BagWriter(tmp_path / "q"), capacity=100)
    with pytest.raises(ValueError, match="no_pkg/msg/Thing"):
        writer.add_topic("/x", "no_pkg/msg/Thing")
    writer.add_topic("/j", MsgType.JOINT_STATE)
    data = rclpy_ser.serialize_message(JointState(name=["a"], position=[1.5]))
    assert writer.put("/j", MsgType.JOINT_STATE, data, 5)  # Fast-CDR's trailing bytes
    assert writer.put("/j", MsgType.JOINT_STATE, data[:20], 6)  # truncated
    assert writer.put("/j", MsgType.JOINT_STATE, data, 7)
    writer.close()
    assert not writer.put("/j", MsgType.JOINT_STATE, data, 8)  # closed: refused
    assert writer.counts == {"/j": 2} and writer.failed == {"/j": 1} and writer.pending == 0
    assert writer.received == {"/j": 3} and writer.dropped == {"/j": 0}
    assert "malformed" in writer.last_errors["/j"] and "truncated" in writer.last_errors["/j"]
    assert "1 not recorded" in writer.summary()
    back = read_bag(tmp_path / "q", strict=True)  # the trailing bytes were cut
    assert np.array_equal(back.topics["/j"].position, [[1.5], [1.5]])
    assert np.array_equal(back.topics["/j"].log_time_ns, [5, 7])
