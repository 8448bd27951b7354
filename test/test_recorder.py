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


from rcl_interfaces.msg import Log  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_utils import spin_until  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from sensorless_impedance.formats.bag import read_bag  # noqa: E402
from sensorless_impedance.nodes.recorder import Recorder  # noqa: E402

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
    assert gate.threads == {recorder._writer.ident} != {threading.get_ident()}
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
    for burst in range(BURSTS):  # faster than the take period: several per take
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
