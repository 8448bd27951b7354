"""The recorder node never makes the executor wait for the disk: its subscription callbacks only
queue the message; a writer thread writes the bag. A slow or stalled disk (the bag's ``write``
wrapped to block on a gate and to sleep) shows it: every message is received while the writer is
still inside its first write, overflow beyond ``queue_capacity`` is dropped, counted per topic
and reported, and closing writes everything queued."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from rcl_interfaces.msg import Log
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_utils import spin_until
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.formats.bag import read_bag
from sensorless_impedance.nodes.recorder import Recorder

A, B = "/test_recorder/a", "/test_recorder/b"
BURSTS, BURST = 20, 10  # 1 kHz-like: 10 topics' worth of messages per tick
SLOW_WRITE_S = 0.005  # the slow disk: time per message written [s]
TIMEOUT_S = 30.0  # for anything the graph has to do [s]; never reached when the test passes
PUB_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)


class GatedWrite:
    """Wraps a recorder's ``bag.write``: the first call waits until :meth:`open` (a stalled disk),
    every call then sleeps ``delay_s`` (a slow disk). Records the threads that wrote and the
    writes that returned."""

    def __init__(self, recorder: Recorder, delay_s: float = 0.0):
        self._write = recorder.bag.write
        self.delay_s = delay_s
        self.entered = threading.Event()  # the writer is inside its first write
        self._gate = threading.Event()
        self.threads: set[int] = set()
        self.done = 0  # writes that returned
        recorder.bag.write = self

    def __call__(self, topic, data, t_ns):
        self.threads.add(threading.get_ident())
        self.entered.set()
        assert self._gate.wait(TIMEOUT_S), "the gate was never opened"
        time.sleep(self.delay_s)
        self._write(topic, data, t_ns)
        self.done += 1

    def open(self) -> None:
        self._gate.set()


class Talker(Node):
    """Publishes Float64MultiArray [k] on each topic; listens to /rosout."""

    def __init__(self, context, topics):
        super().__init__("test_recorder_talker", context=context)
        self.pubs = {t: self.create_publisher(Float64MultiArray, t, PUB_QOS) for t in topics}
        self.sent = dict.fromkeys(topics, 0)
        self.logs: list[Log] = []
        self.create_subscription(Log, "/rosout", self.logs.append, QoSProfile(depth=1000))

    def publish(self, topic: str, n: int) -> None:
        for _ in range(n):
            self.pubs[topic].publish(Float64MultiArray(data=[float(self.sent[topic])]))
            self.sent[topic] += 1

    def recorder_logs(self, text: str) -> list[str]:
        return [m.msg for m in self.logs if m.name == "recorder" and text in m.msg]


@pytest.fixture
def make_graph(ros_context, executor, nodes, tmp_path):
    """make_graph(topics, **params) -> (recorder, talker), connected; the bag is tmp_path/bag."""
    gates = []

    def make(topics, delay_s=0.0, **params):
        talker = Talker(ros_context, topics)
        recorder = Recorder(context=ros_context, output=tmp_path / "bag", parameter_overrides=[
            Parameter(k, value=v) for k, v in dict(topics=list(topics), **params).items()])
        gates.append(GatedWrite(recorder, delay_s))
        nodes.add(talker, recorder)
        assert spin_until(executor, lambda: len(recorder.subscribed) == len(topics) and all(
            p.get_subscription_count() for p in talker.pubs.values()), TIMEOUT_S)
        return recorder, talker, gates[-1]

    yield make
    for gate in gates:  # before the recorder is destroyed, or its close would wait TIMEOUT_S
        gate.open()


def _stall_the_writer(executor, talker, gate, topic):
    """Publish message 0 on ``topic`` and wait until the writer is stuck writing it."""
    talker.publish(topic, 1)
    assert spin_until(executor, gate.entered.is_set, TIMEOUT_S)


def _spin_until_received(executor, recorder, talker):
    assert spin_until(executor, lambda: recorder.received == talker.sent, TIMEOUT_S), \
        (recorder.received, talker.sent)


def test_callbacks_never_wait_for_a_slow_disk_and_every_message_is_written(
        make_graph, executor, tmp_path):
    recorder, talker, gate = make_graph([A], delay_s=SLOW_WRITE_S)
    _stall_the_writer(executor, talker, gate, A)
    for _ in range(BURSTS):
        talker.publish(A, BURST)
        _spin_until_received(executor, recorder, talker)
    # Every message was taken by the callbacks while the writer was (and is) inside its first
    # write: the callbacks do not wait for writes, which run in the writer's thread only.
    assert gate.done == 0
    assert recorder.pending == 1 + BURSTS * BURST
    assert gate.threads == {recorder.writer.thread.ident} != {threading.get_ident()}
    gate.open()
    talker.publish(A, BURST)  # more while the disk is busy
    _spin_until_received(executor, recorder, talker)
    recorder.close()
    n = 1 + (BURSTS + 1) * BURST
    assert recorder.counts == {A: n} and recorder.pending == 0
    assert recorder.dropped == {A: 0} and recorder.failed == {}
    bag = read_bag(tmp_path / "bag", strict=True)
    assert bag.counts == {A: n}
    assert bag.topics[A].data[:, 0].tolist() == list(range(n))


def test_a_full_queue_drops_new_messages_counts_and_reports_them(make_graph, executor, tmp_path):
    capacity = 5
    recorder, talker, gate = make_graph([A, B], queue_capacity=capacity)
    _stall_the_writer(executor, talker, gate, A)
    talker.publish(A, 9)
    _spin_until_received(executor, recorder, talker)
    talker.publish(B, 10)
    _spin_until_received(executor, recorder, talker)
    kept = 1 + capacity
    assert recorder.dropped == {A: 10 - kept, B: 10}
    assert recorder.pending == kept
    # Reported by the timer (at most once a second), not once per message.
    assert spin_until(executor, lambda: talker.recorder_logs("dropped"), TIMEOUT_S)
    (report,) = talker.recorder_logs("dropped")
    assert f"'{A}': {10 - kept}" in report and f"'{B}': 10" in report
    gate.open()
    recorder.close()
    summary = recorder.summary()
    assert f"{kept} messages" in summary and "14 dropped" in summary
    assert f"'{A}': {10 - kept}" in summary and f"'{B}': 10" in summary
    assert spin_until(executor, lambda: talker.recorder_logs(summary), TIMEOUT_S)
    bag = read_bag(tmp_path / "bag")
    assert bag.counts == {A: kept, B: 0}
    assert bag.topics[A].data[:, 0].tolist() == list(range(kept))  # the first ones, in order


def test_flush_waits_for_the_writer_and_close_drains_the_queue(make_graph, executor, tmp_path):
    recorder, talker, gate = make_graph([A, B])
    _stall_the_writer(executor, talker, gate, A)
    for _ in range(BURSTS):
        talker.publish(A, BURST)
        talker.publish(B, BURST)
    _spin_until_received(executor, recorder, talker)
    assert not recorder.flush(timeout=0.05)  # the writer is stalled in its first write
    gate.open()
    assert recorder.flush(timeout=TIMEOUT_S)
    assert recorder.counts == talker.sent  # final right after flush()
    talker.publish(A, 3 * BURST)
    talker.publish(B, BURST)
    _spin_until_received(executor, recorder, talker)
    recorder.close()  # drains, without flush()
    assert recorder.counts == talker.sent and recorder.pending == 0
    assert recorder.flush(timeout=0.0)
    recorder.close()  # idempotent
    assert read_bag(tmp_path / "bag").counts == {A: 231, B: 210}


def test_best_effort_streams_are_taken_in_batches_with_their_reception_times(
        ros_context, executor, nodes, tmp_path):
    """A best-effort stream (the realtime streams) is read by the recorder's take timer, not
    dispatched by the executor message by message: every message is in the bag, in order, with
    the middleware's reception time (system clock) as its log time."""
    be = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                    durability=DurabilityPolicy.VOLATILE)
    talker = Node("test_recorder_be_talker", context=ros_context)
    pub = talker.create_publisher(Float64MultiArray, A, be)
    recorder = Recorder(context=ros_context, output=tmp_path / "bag",
                        parameter_overrides=[Parameter("topics", value=[A])])
    nodes.add(talker, recorder)
    assert spin_until(executor, lambda: A in recorder.subscribed
                      and pub.get_subscription_count() == 1, TIMEOUT_S)
    assert not list(recorder.subscriptions)  # no executor-dispatched subscription for it
    t0 = time.time_ns()
    n = 0
    for _burst in range(BURSTS):  # faster than the take period: several per take
        for _ in range(BURST):
            pub.publish(Float64MultiArray(data=[float(n)]))
            n += 1
        executor.spin_once(timeout_sec=0.0005)
    assert spin_until(executor, lambda: recorder.received.get(A) == n, TIMEOUT_S), \
        recorder.received
    t1 = time.time_ns()
    recorder.close()
    bag = read_bag(tmp_path / "bag", strict=True)
    series = bag.topics[A]
    assert bag.counts[A] == n
    assert series.data[:, 0].tolist() == [float(k) for k in range(n)]
    log_ns = series.log_time_ns
    assert t0 <= log_ns[0] and log_ns[-1] <= t1 and (np.diff(log_ns) >= 0).all()


def test_any_installed_type_is_recorded_next_to_the_lockstep_streams(
        ros_context, executor, nodes, tmp_path):
    """sensor_msgs/Imu and std_msgs/String (no codec of this package) recorded with the 1 kHz
    streams of the lockstep graph: the type comes from the graph, the schema and hash from the
    installed interfaces; rosbags' Reader and its own Jazzy typestore read them back field by
    field, and every 1 kHz message published is in the bag."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import Imu
    from std_msgs.msg import String

    from sensorless_impedance.core.config_file import RECORDED_TOPICS
    from sensorless_impedance.core.conventions import Topics
    from sensorless_impedance.nodes.bringup import make_graph

    imu_topic, chatter = "/test_recorder/imu", "/test_recorder/chatter"
    talker = Node("test_recorder_any_talker", context=ros_context)
    imu_pub = talker.create_publisher(Imu, imu_topic, PUB_QOS)
    str_pub = talker.create_publisher(String, chatter, PUB_QOS)
    graph = make_graph(context=ros_context, momentum=False, record=str(tmp_path / "bag"),
                       overrides={"panda_sim": {"scenario": "none", "duration": 0.3},
                                  "recorder": {"topics": [*RECORDED_TOPICS, imu_topic,
                                                          chatter]}})
    sim, *_, recorder = graph
    nodes.add(talker, *graph)
    assert spin_until(executor, lambda: {imu_topic, chatter} <= recorder.subscribed.keys()
                      and imu_pub.get_subscription_count() and str_pub.get_subscription_count(),
                      TIMEOUT_S)
    assert recorder.subscribed[imu_topic] == "sensor_msgs/msg/Imu"
    for k in range(5):
        m = Imu()
        m.header.stamp.sec, m.header.frame_id = k, "imu_link"
        m.orientation.w = 1.0
        m.angular_velocity.x = 0.25 * k
        m.linear_acceleration.z = 9.81
        m.angular_velocity_covariance[4] = 1e-3 * (k + 1)
        imu_pub.publish(m)
        str_pub.publish(String(data=f"message {k} ✓"))
    assert spin_until(executor, lambda: sim.loop.done and recorder.received.get(imu_topic) == 5
                      and recorder.received.get(chatter) == 5, 60.0)
    published = dict(sim.published)
    assert spin_until(executor, lambda: all(recorder.counts.get(t) == c
                                            for t, c in published.items()), TIMEOUT_S)
    recorder.close()
    assert recorder.failed == {} and published[Topics.JOINT_STATES] == 300

    jazzy = get_typestore(Stores.ROS2_JAZZY)
    got: dict[str, list] = {}
    with Reader(tmp_path / "bag") as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types[imu_topic] == "sensor_msgs/msg/Imu"
        assert types[chatter] == "std_msgs/msg/String"
        for c in reader.connections:
            assert c.digest == jazzy.hash_rihs01(c.msgtype)
        for connection, _, data in reader.messages():
            got.setdefault(connection.topic, []).append(
                jazzy.deserialize_cdr(data, connection.msgtype))  # strict: exact lengths
    for topic, count in published.items():
        assert len(got[topic]) == count, topic
    assert [m.data for m in got[chatter]] == [f"message {k} ✓" for k in range(5)]
    for k, m in enumerate(got[imu_topic]):
        assert (m.header.stamp.sec, m.header.frame_id) == (k, "imu_link")
        assert (m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w) == (
            0.0, 0.0, 0.0, 1.0)
        assert (m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z) == (
            0.25 * k, 0.0, 0.0)
        assert m.linear_acceleration.z == 9.81
        expected = np.zeros(9)
        expected[4] = 1e-3 * (k + 1)
        np.testing.assert_array_equal(m.angular_velocity_covariance, expected)
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
              for m in got[Topics.JOINT_STATES]]
    assert stamps == [k * 1_000_000 for k in range(300)]


def test_message_class_is_imported_from_the_type_name_or_refused_by_name():
    from sensor_msgs.msg import Imu

    from sensorless_impedance.nodes.recorder import message_class

    assert message_class("sensor_msgs/msg/Imu") is Imu
    with pytest.raises(ValueError, match="no_such_pkg/msg/Thing"):
        message_class("no_such_pkg/msg/Thing")
    with pytest.raises(ValueError, match="sensor_msgs/msg/NoSuchMessage"):
        message_class("sensor_msgs/msg/NoSuchMessage")
    with pytest.raises(ValueError, match="pkg/msg/Name"):
        message_class("sensor_msgs/srv/SetCameraInfo")
