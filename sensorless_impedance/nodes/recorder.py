"""``recorder``: records topics of the graph to a rosbag2 bag directory (MCAP storage) in the
core's format (:class:`sensorless_impedance.formats.bag.BagWriter`), from the serialized messages,
without ever making the executor wait for the disk.

Each topic of the parameter ``topics`` (default: every topic of the table) is subscribed with
``raw=True`` as soon as a publisher of it appears in the graph, with the reliability and
durability that all its publishers offer (a keep-last queue of
:data:`~sensorless_impedance.nodes.qos.RECORDER_DEPTH` for a reliable stream,
:data:`~sensorless_impedance.nodes.qos.RECORDER_BEST_EFFORT_DEPTH` for a best-effort one), as
``ros2 bag record`` adapts its QoS.
The log time of a message is the node's clock when it is received (the simulated time with
``use_sim_time``). Only the types the bag format supports are recorded (JointState,
WrenchStamped, Float64MultiArray, PoseStamped, Clock); another type is reported once and skipped.

A best-effort stream (the realtime mode's 1 kHz streams) is not dispatched message by message:
its subscription is not handed to the executor, and a steady timer (every
:data:`TAKE_PERIOD_S`) takes all that arrived from the middleware's reader queue. In a realtime
graph that is ~10 000 executor events a second fewer (the recorder's executor thread went from
0.24 to 0.17 of a core); the log time of such a message is its reception time by the middleware
(``received_timestamp``, the system clock), or the node's clock when it is taken under
``use_sim_time``. A reliable stream (lockstep) keeps a subscription callback, whose log time is
the node's clock at the callback.

The subscription callback only appends (topic, bytes, log time) to a bounded queue of
``queue_capacity`` messages; a writer thread of the node takes them off the queue, cuts off what
the middleware may leave after the message's exact CDR length (after an empty trailing array,
:func:`formats.cdr.message_length`, so strict CDR readers accept the bag) and writes them. So in
``bringup`` (every node on one executor) a slow disk does not delay the 1 kHz control loop: when
the queue is full, new messages are dropped and counted per topic (``dropped``); a message the
bag could not take (malformed, or the write raised ``OSError``, e.g. disk full) is counted in
``failed``. Both are reported at most once a second by a timer and listed when the bag is closed.
The writer shares the interpreter lock with the executor's thread: it works in slices of about
100 us and sleeps 50 us after each, so a callback of the 1 kHz loop waits for at most a slice,
not for Python's switch interval (5 ms), and the writer still takes ~26 000 JointStates/s, more
than twice the graph's rate.

The bag is closed (summary, metadata.yaml) when the node is destroyed, which ``main()`` does on
SIGINT and SIGTERM: the queue is drained first, so every message received is in the bag. After a
SIGKILL the bag is readable up to the last chunk written (parameter ``chunk_size``); what was
still queued (normally a few milliseconds of messages) is lost as well.
"""

from __future__ import annotations

import collections
import threading
import time
from pathlib import Path

from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rclpy.type_support import check_is_valid_msg_type
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.formats import cdr
from sensorless_impedance.formats.bag import BagWriter, OfferedQos
from sensorless_impedance.formats.cdr import MsgType
from sensorless_impedance.core.config_file import node_specs

from . import qos
from .parameters import ParameterSet
from .runtime import FastLogger, parse_args, run, take_waiting

NODE = "recorder"
#: Python message class of each type the bag format supports.
MESSAGE_CLASSES = {
    MsgType.JOINT_STATE: JointState,
    MsgType.WRENCH_STAMPED: WrenchStamped,
    MsgType.FLOAT64_MULTI_ARRAY: Float64MultiArray,
    MsgType.POSE_STAMPED: PoseStamped,
    MsgType.CLOCK: ClockMsg,
}
_DISCOVERY_PERIOD_S = 0.05  # wall-clock period of the look for publishers [s]
#: Wall-clock period at which the best-effort streams are taken from their reader queues [s]
#: (~20 messages of a realtime graph per take; their queues hold RECORDER_BEST_EFFORT_DEPTH).
TAKE_PERIOD_S = 0.002
_REPORT_PERIOD_S = 1.0  # wall-clock period of the report of dropped and failed messages [s]
_WRITER_PERIOD_S = 0.01  # longest the writer sleeps with messages queued [s]
# The writer holds the interpreter lock for at most ~_WRITER_SLICE_S of work, then sleeps
# _WRITER_NAP_S so that a thread waiting for the lock (the executor's) takes it. time.sleep(0) is
# not enough: the writer takes the lock back before the waiting thread has woken up.
_WRITER_SLICE_S = 100e-6  # [s]
_WRITER_NAP_S = 50e-6  # [s]


def default_bag_name() -> str:
    """rosbag2_YYYY_MM_DD-HH_MM_SS, as ``ros2 bag record`` names a bag."""
    return time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


class Recorder(Node):
    """Records to ``output`` (parameter, or the ``output`` argument, which overrides it).

    Attributes:
        bag: the open :class:`BagWriter` (written by the writer thread only; closed by
            :meth:`destroy_node` / :meth:`close`).
        subscribed: the topics recorded so far (a publisher was found).
        counts: messages written per topic (a snapshot).
        failed: messages taken off the queue but not written per topic: malformed, or the
            write raised (a snapshot).
        dropped: messages received but not queued per topic because the queue was full.
        received: messages the subscriptions handed over per topic (queued or dropped).
        pending: messages queued and not yet written.
    """

    def __init__(self, node_name: str = NODE, output: str | Path | None = None, **kwargs):
        super().__init__(node_name, **kwargs)
        #: The node's logger without rclpy's per-call frame inspection (runtime.FastLogger).
        self.log = FastLogger(self.get_logger())
        self.params = ParameterSet(self, node_specs(NODE))
        opts = self.params.active.node
        self.topics = tuple(dict.fromkeys(opts["topics"]))
        directory = Path(output) if output else Path(opts["output"] or default_bag_name())
        self.bag = BagWriter(directory, compression=opts["compression"],
                             chunk_size=opts["chunk_size"])
        self.subscribed: dict[str, str] = {}
        self._skipped: set[str] = set()
        self._subs = []
        # Best-effort streams: (topic, type name, message class, rcl subscription handle), read
        # by _take (not dispatched by the executor).
        self._taken: list[tuple[str, str, type, object]] = []
        # Queue of (topic, type, bytes, log time [ns]): appended by the subscription callbacks
        # (the executor's thread), popped by the writer; deque appends and pops are atomic.
        self._queue: collections.deque[tuple[str, str, bytes, int]] = collections.deque()
        # Topics (name, type, offered QoS) to add to the bag, appended and popped likewise.
        self._new_topics: collections.deque[tuple[str, str, OfferedQos]] = collections.deque()
        self._capacity = opts["queue_capacity"]
        # The node's clock (ROS time: /clock with use_sim_time) read without building a Time
        # (1.2 us instead of 3.2 us a message).
        self._clock_handle = self.get_clock().handle
        self._closing = False
        self._received: dict[str, int] = {}  # executor thread only
        self._dropped: dict[str, int] = {}  # executor thread only
        self._queued = 0  # messages appended to the queue (executor thread only)
        # Held by the writer while it writes a slice of messages (or while a write is stalled):
        # guards _failed, _done and the bag.
        self._lock = threading.Condition()
        self._failed: dict[str, int] = {}
        self._done = 0  # messages taken off the queue and handled
        self._last_errors: dict[str, str] = {}  # last failure reason per topic
        self._reported = ({}, {})  # (dropped, failed) as last reported
        self._wake = threading.Event()
        self._timer = self.create_timer(_DISCOVERY_PERIOD_S, self._discover,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._report_timer = self.create_timer(_REPORT_PERIOD_S, self._report,
                                               clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._take_timer = self.create_timer(TAKE_PERIOD_S, self._take,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._writer = threading.Thread(target=self._write_loop, name=f"{node_name}_writer",
                                        daemon=True)
        self._writer.start()
        self.log.info(f"recording {len(self.topics)} topics to {directory}")
        self._discover()

    # -- state, from any thread ---------------------------------------------------------------

    # counts and failed wait for the message being written (a consistent snapshot): not for the
    # node's own callbacks, which must never wait for the disk.

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        with self._lock:
            return self.bag.counts

    @property
    def failed(self) -> dict[str, int]:
        """Messages not written per topic (malformed, or the write failed)."""
        with self._lock:
            return dict(self._failed)

    @property
    def dropped(self) -> dict[str, int]:
        """Messages not queued per topic because the queue was full."""
        return dict(self._dropped)

    @property
    def received(self) -> dict[str, int]:
        """Messages received per topic (queued or dropped)."""
        return dict(self._received)

    @property
    def pending(self) -> int:
        """Messages queued and not yet written."""
        return self._queued - self._done

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every message queued so far is written (or failed).

        Args:
            timeout: longest wait [s]; None waits as long as it takes.

        Returns:
            True if they all are, False if the timeout passed first.
        """
        target = self._queued
        deadline = None if timeout is None else time.monotonic() + timeout
        self._wake.set()
        if not self._lock.acquire(timeout=-1 if timeout is None else timeout):
            return False  # a write is stalled
        try:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            return self._lock.wait_for(lambda: self._done >= target, remaining)
        finally:
            self._lock.release()

    # -- executor thread ----------------------------------------------------------------------

    def _discover(self) -> None:
        if not self.context.ok():
            return
        for topic in self.topics:
            if topic in self.subscribed or topic in self._skipped:
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            msg_type = infos[0].topic_type
            if msg_type not in MESSAGE_CLASSES or any(i.topic_type != msg_type for i in infos):
                self._skipped.add(topic)
                self.log.warning(f"not recording {topic}: type "
                                 f"{sorted({i.topic_type for i in infos})} is not one "
                                 f"of {sorted(MESSAGE_CLASSES)}")
                continue
            reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
            latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                          for i in infos)
            # The writer adds the channel (the MCAP writer is not thread-safe), before it writes
            # any message of the topic.
            self._new_topics.append((topic, msg_type, OfferedQos(
                "reliable" if reliable else "best_effort",
                "transient_local" if latched else "volatile")))
            self._received[topic] = self._dropped[topic] = 0
            profile = qos.recorder_qos(reliable, latched)
            cls = MESSAGE_CLASSES[msg_type]
            if reliable:
                self._subs.append(self.create_subscription(
                    cls, topic,
                    lambda data, topic=topic, msg_type=msg_type: self._enqueue(topic, msg_type,
                                                                                data),
                    profile, raw=True))
            else:  # a reader only, taken by _take (rclpy's subscription, without the executor)
                check_is_valid_msg_type(cls)  # imports its type support
                with self.handle:
                    handle = _rclpy.Subscription(self.handle, cls, topic,
                                                 profile.get_c_qos_profile())
                self._taken.append((topic, msg_type, cls, handle))
            self.subscribed[topic] = msg_type
        if len(self.subscribed) + len(self._skipped) == len(self.topics):
            self._timer.cancel()

    def _enqueue(self, topic: str, msg_type: str, data: bytes, t_ns: int | None = None) -> None:
        """The subscription callback: O(1), never waits for the writer. ``t_ns``: the log time
        (default: the node's clock now)."""
        if self._closing:
            return
        self._received[topic] += 1
        if len(self._queue) >= self._capacity:
            self._dropped[topic] += 1
            return
        if t_ns is None:
            clock = self._clock_handle
            with clock:
                t_ns = clock.get_now().nanoseconds
        self._queue.append((topic, msg_type, data, t_ns))
        self._queued += 1

    def _take(self) -> None:
        """Take every message waiting in the best-effort streams' reader queues."""
        if not self._taken or self._closing:
            return
        sim_time = self.get_clock().ros_time_is_active
        enqueue = self._enqueue
        for topic, msg_type, cls, handle in self._taken:
            for data, info in take_waiting(handle, cls):
                enqueue(topic, msg_type, data, None if sim_time else info["received_timestamp"])
        if self._queue:
            self._wake.set()

    def _report(self) -> None:
        """Log what was dropped or failed since the last report (one line each, if any)."""
        # Without the writer's lock, which a stalled write holds: the executor never waits.
        dropped, failed = _nonzero(self._dropped), dict(self._failed)
        last_dropped, last_failed = self._reported
        if dropped != last_dropped:
            self.log.error(
                f"queue full ({self._capacity} messages; the disk is slower than the incoming "
                f"messages): dropped so far {dropped}")
        if failed != last_failed:
            reasons = {t: self._last_errors.get(t, "") for t in failed}
            self.log.error(f"messages not recorded so far {failed}: last reasons "
                           f"{reasons}")
        self._reported = (dropped, failed)

    # -- writer thread ------------------------------------------------------------------------

    def _write_loop(self) -> None:
        while True:
            self._wake.wait(_WRITER_PERIOD_S)
            self._wake.clear()
            stopping = self._closing
            self._drain()
            if stopping:
                return

    def _drain(self) -> None:
        """Write until the queue is empty, in slices of ~_WRITER_SLICE_S with a nap after each."""
        queue, new_topics, lock = self._queue, self._new_topics, self._lock
        clock, write = time.perf_counter, self._write
        while queue or new_topics:
            with lock:
                t_end = clock() + _WRITER_SLICE_S
                while True:
                    while new_topics:  # before any message of the topic, which comes later
                        topic, msg_type, offered = new_topics.popleft()
                        self.bag.add_topic(topic, msg_type, qos=offered)
                    if not queue:
                        break
                    write(*queue.popleft())
                    self._done += 1
                    if clock() >= t_end:
                        break
                lock.notify_all()
            if queue:
                time.sleep(_WRITER_NAP_S)

    def _write(self, topic: str, msg_type: str, data: bytes, t_ns: int) -> None:
        try:
            n = cdr.message_length(msg_type, data)
        except ValueError as e:
            self._fail(topic, f"malformed message: {e}")
            return
        if n != len(data):
            data = data[:n]
        # OSError: disk full, I/O error. Whatever it is, the message is counted and the writer
        # lives on (a dead writer would leave the queue to fill up unseen).
        try:
            self.bag.write(topic, data, t_ns)
        except Exception as e:  # noqa: BLE001
            self._fail(topic, f"write failed: {e!r}")

    def _fail(self, topic: str, reason: str) -> None:
        self._failed[topic] = self._failed.get(topic, 0) + 1
        self._last_errors[topic] = reason

    # -- closing ------------------------------------------------------------------------------

    def summary(self) -> str:
        """One line: the bag, messages written, and any dropped or not recorded, per topic."""
        dropped, failed = _nonzero(self.dropped), self.failed
        return (f"{self.bag.directory}: {sum(self.counts.values())} messages"
                + (f", {sum(dropped.values())} dropped (queue full) {dropped}" if dropped else "")
                + (f", {sum(failed.values())} not recorded {failed}" if failed else ""))

    def close(self) -> None:
        """Write every message received, then close the bag (idempotent)."""
        if self.bag.closed:
            return
        try:
            self._take()  # what the best-effort readers still hold
        except Exception as e:  # noqa: BLE001 (e.g. the context is already shut down)
            self.log.warning(f"the best-effort streams' last messages were not taken: {e!r}")
        self._closing = True
        self._take_timer.cancel()
        self._wake.set()
        self._writer.join()  # drains the queue
        self._drain()  # what a callback running in another thread meanwhile may have queued
        self._timer.cancel()
        self._report_timer.cancel()
        with self._lock:
            self.bag.close()
        for *_, handle in self._taken:
            handle.destroy_when_not_in_use()
        self.log.info(f"closed {self.summary()}")

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def _nonzero(counts: dict[str, int]) -> dict[str, int]:
    return {t: n for t, n in counts.items() if n}


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=(NODE,))
    return run(lambda: [Recorder()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
