"""``recorder``: records topics of the graph, of any installed message type, to a rosbag2 bag
directory (MCAP storage), from the serialized messages, without ever making the executor wait
for the disk.

Each topic of the parameter ``topics`` (default: every topic of the table) is subscribed as
``ros2 bag record`` does it: once a publisher appears in the graph, with the type the graph
reports for it (the message class imported from its package, its definition and type hash from
the installed interface files, :mod:`sensorless_impedance.formats.interfaces`), a raw
(serialized) subscription, and the reliability and durability that all its publishers offer (a
keep-last queue of :data:`~sensorless_impedance.nodes.qos.RECORDER_DEPTH` for a reliable stream,
:data:`~sensorless_impedance.nodes.qos.RECORDER_BEST_EFFORT_DEPTH` for a best-effort one). A
topic whose publishers disagree on the type, or whose type is not installed, is reported once
and skipped.

A reliable stream (lockstep) has a subscription callback; the log time of its message is the
node's clock at the callback (the simulated time with ``use_sim_time``). A best-effort stream
(the realtime mode's 1 kHz streams) is not dispatched message by message: a steady timer (every
:data:`TAKE_PERIOD_S`) takes all that arrived from the middleware's reader queue, which saves
the executor one event per message; the log time of such a message is its reception time by
the middleware (``received_timestamp``, the system clock), or the node's clock when it is taken
under ``use_sim_time``.

Both only hand the bytes to a :class:`~sensorless_impedance.formats.bag_queue.QueuedBagWriter`
(a bounded queue of ``queue_capacity`` messages and a writer thread), so in ``bringup`` (every
node on one executor) a slow disk does not delay the 1 kHz loop. Messages dropped because the
queue was full (``dropped``) and messages the bag could not take (``failed``) are reported at
most once a second and listed when the bag is closed.

The bag is closed (summary, metadata.yaml) when the node is destroyed, which ``main()`` does on
SIGINT and SIGTERM: the queue is drained first, so every message received is in the bag. After a
SIGKILL the bag is readable up to the last chunk written (parameter ``chunk_size``); what was
still queued is lost as well.
"""

from __future__ import annotations

import importlib
import time
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rclpy.type_support import check_is_valid_msg_type

from sensorless_impedance.core.config_file import node_specs
from sensorless_impedance.formats.bag import BagWriter, OfferedQos
from sensorless_impedance.formats.bag_queue import QueuedBagWriter
from sensorless_impedance.formats.interfaces import split_type

from . import qos
from .parameters import ParameterSet
from .qos_events import WithoutQosEventHandlers
from .runtime import parse_args, run, take_waiting

NODE = "recorder"
_DISCOVERY_PERIOD_S = 0.05  # wall-clock period of the look for publishers [s]
#: Wall-clock period at which the best-effort streams are taken from their reader queues [s]
#: (their queues hold RECORDER_BEST_EFFORT_DEPTH messages).
TAKE_PERIOD_S = 0.002
_REPORT_PERIOD_S = 1.0  # wall-clock period of the report of dropped and failed messages [s]


def default_bag_name() -> str:
    """rosbag2_YYYY_MM_DD-HH_MM_SS, as ``ros2 bag record`` names a bag."""
    return time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


def message_class(msg_type: str) -> type:
    """The Python message class of ``pkg/msg/Name``, imported from its package.

    Raises:
        ValueError: not a message type name, or no such class installed.
    """
    package, name = split_type(msg_type)
    try:
        cls = getattr(importlib.import_module(f"{package}.msg"), name)
        check_is_valid_msg_type(cls)  # imports its type support
    except (ImportError, AttributeError, TypeError) as err:
        raise ValueError(f"no installed message class {msg_type}: {err}") from err
    return cls


class Recorder(WithoutQosEventHandlers, Node):
    """Records to ``output`` (parameter, or the ``output`` argument, which overrides it).

    Attributes:
        writer: the :class:`QueuedBagWriter` (queue, writer thread, counters).
        bag: the open :class:`BagWriter` (written by the writer thread only).
        subscribed: the topics recorded so far (a publisher was found) and their types.
    """

    def __init__(self, node_name: str = NODE, output: str | Path | None = None, **kwargs):
        super().__init__(node_name, **kwargs)
        self.log = self.get_logger()
        self.params = ParameterSet(self, node_specs(NODE))
        opts = self.params.active.node
        self.topics = tuple(dict.fromkeys(opts["topics"]))
        directory = Path(output) if output else Path(opts["output"] or default_bag_name())
        self.bag = BagWriter(directory, compression=opts["compression"],
                             chunk_size=opts["chunk_size"])
        self.writer = QueuedBagWriter(self.bag, opts["queue_capacity"], f"{node_name}_writer")
        self.subscribed: dict[str, str] = {}
        self._skipped: set[str] = set()
        self._subs = []
        # Best-effort streams (topic, type name, message class, rcl subscription handle), read
        # by _take (not dispatched by the executor).
        self._taken: list[tuple[str, str, type, object]] = []
        # The node's clock (ROS time: /clock with use_sim_time) read without building a Time.
        self._clock_handle = self.get_clock().handle
        self._reported = ({}, {})  # (dropped, failed) as last reported
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = self.create_timer(_DISCOVERY_PERIOD_S, self._discover, clock=steady)
        self._report_timer = self.create_timer(_REPORT_PERIOD_S, self._report, clock=steady)
        self._take_timer = self.create_timer(TAKE_PERIOD_S, self._take, clock=steady)
        self.log.info(f"recording {len(self.topics)} topics to {directory}")
        self._discover()

    # -- state, from any thread (see QueuedBagWriter) -----------------------------------------

    counts = property(lambda self: self.writer.counts, doc="Messages written per topic.")
    failed = property(lambda self: self.writer.failed,
                      doc="Messages not written per topic (malformed, or the write failed).")
    dropped = property(lambda self: self.writer.dropped,
                       doc="Messages not queued per topic because the queue was full.")
    received = property(lambda self: self.writer.received,
                        doc="Messages received per topic (queued or dropped).")
    pending = property(lambda self: self.writer.pending,
                       doc="Messages queued and not yet written.")

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every message queued so far is written; False if ``timeout`` [s] passed
        first (None: no limit)."""
        return self.writer.flush(timeout)

    # -- executor thread ----------------------------------------------------------------------

    def _discover(self) -> None:
        if not self.context.ok():
            return
        for topic in self.topics:
            if topic in self.subscribed or topic in self._skipped:
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if infos:
                self._subscribe(topic, infos)
        if len(self.subscribed) + len(self._skipped) == len(self.topics):
            self._timer.cancel()

    def _subscribe(self, topic: str, infos) -> None:
        """Record ``topic`` as its publishers ``infos`` offer it, or skip it with a warning."""
        types = sorted({i.topic_type for i in infos})
        try:
            if len(types) != 1:
                raise ValueError(f"its publishers disagree on the type {types}")
            msg_type = types[0]
            cls = message_class(msg_type)
            reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                           for i in infos)
            latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                          for i in infos)
            self.writer.add_topic(topic, msg_type, OfferedQos(
                "reliable" if reliable else "best_effort",
                "transient_local" if latched else "volatile"))
        except ValueError as e:
            self._skipped.add(topic)
            self.log.warning(f"not recording {topic}: {e}")
            return
        profile = qos.recorder_qos(reliable, latched)
        if reliable:
            put, clock = self.writer.put, self._clock_handle

            def callback(data, topic=topic, msg_type=msg_type):
                with clock:
                    put(topic, msg_type, data, clock.get_now().nanoseconds)

            self._subs.append(self.create_subscription(cls, topic, callback, profile, raw=True))
        else:  # a reader only, taken by _take (rclpy's subscription, without the executor)
            with self.handle:
                handle = _rclpy.Subscription(self.handle, cls, topic,
                                             profile.get_c_qos_profile())
            self._taken.append((topic, msg_type, cls, handle))
        self.subscribed[topic] = msg_type

    def _take(self) -> None:
        """Take every message waiting in the best-effort streams' reader queues."""
        if not self._taken:
            return
        sim_time = self.get_clock().ros_time_is_active
        put, clock = self.writer.put, self._clock_handle
        for topic, msg_type, cls, handle in self._taken:
            for data, info in take_waiting(handle, cls):
                if sim_time:
                    with clock:
                        t_ns = clock.get_now().nanoseconds
                else:
                    t_ns = info["received_timestamp"]
                put(topic, msg_type, data, t_ns)
        self.writer.wake()

    def _report(self) -> None:
        """Log what was dropped or failed since the last report (one line each, if any)."""
        # Without the writer's lock, which a stalled write holds: the executor never waits.
        dropped = {t: n for t, n in self.writer.dropped.items() if n}
        failed = self.writer.failed_now()
        last_dropped, last_failed = self._reported
        if dropped != last_dropped:
            self.log.error(
                f"queue full ({self.writer.capacity} messages; the disk is slower than the "
                f"incoming messages): dropped so far {dropped}")
        if failed != last_failed:
            reasons = {t: self.writer.last_errors.get(t, "") for t in failed}
            self.log.error(f"messages not recorded so far {failed}: last reasons {reasons}")
        self._reported = (dropped, failed)

    # -- closing ------------------------------------------------------------------------------

    def summary(self) -> str:
        """One line: the bag, messages written, and any dropped or not recorded, per topic."""
        return self.writer.summary()

    def close(self) -> None:
        """Write every message received, then close the bag (idempotent)."""
        if self.bag.closed:
            return
        try:
            self._take()  # what the best-effort readers still hold
        except Exception as e:
            self.log.warning(f"the best-effort streams' last messages were not taken: {e!r}")
        for timer in (self._take_timer, self._timer, self._report_timer):
            timer.cancel()
        self.writer.close()
        for *_, handle in self._taken:
            handle.destroy_when_not_in_use()
        self.log.info(f"closed {self.summary()}")

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=(NODE,))
    return run(lambda: [Recorder()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
