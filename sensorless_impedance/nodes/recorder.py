"""``recorder``: records topics of the graph to a rosbag2 bag directory (MCAP storage) in the
core's format (:class:`sensorless_impedance.core.bag.BagWriter`), from the serialized messages.

Each topic of the parameter ``topics`` (default: every topic of the table) is subscribed with
``raw=True`` as soon as a publisher of it appears in the graph, with the reliability and
durability that all its publishers offer (a deep keep-last queue of
:data:`~sensorless_impedance.nodes.qos.RECORDER_DEPTH`), as ``ros2 bag record`` adapts its QoS.
The bytes are written as received, except that what the middleware may leave after the message's
exact CDR length (after an empty trailing array) is cut off (:func:`core.cdr.message_length`),
so strict CDR readers accept the bag. The log time of a message is the node's clock when it is
received (the simulated time with ``use_sim_time``). Only the types the bag format supports are
recorded (JointState, WrenchStamped, Float64MultiArray, PoseStamped, Clock); another type is
reported once and skipped. The bag is closed (summary, metadata.yaml) when the node is destroyed,
which ``main()`` does on SIGINT and SIGTERM.
"""

from __future__ import annotations

import time
from pathlib import Path

from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.core import cdr
from sensorless_impedance.core.bag import BagWriter, OfferedQos
from sensorless_impedance.core.cdr import MsgType
from sensorless_impedance.core.config_file import node_specs

from . import qos
from .parameters import ParameterSet
from .runtime import parse_args, run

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


def default_bag_name() -> str:
    """rosbag2_YYYY_MM_DD-HH_MM_SS, as ``ros2 bag record`` names a bag."""
    return time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


class Recorder(Node):
    """Records to ``output`` (parameter, or the ``output`` argument, which overrides it).

    Attributes:
        bag: the open :class:`BagWriter` (closed by :meth:`destroy_node` / :meth:`close`).
        subscribed: the topics recorded so far (a publisher was found).
    """

    def __init__(self, node_name: str = NODE, output: str | Path | None = None, **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = ParameterSet(self, node_specs(NODE))
        opts = self.params.active.node
        self.topics = tuple(dict.fromkeys(opts["topics"]))
        directory = Path(output) if output else Path(opts["output"] or default_bag_name())
        self.bag = BagWriter(directory, compression=opts["compression"],
                             chunk_size=opts["chunk_size"])
        #: Messages received but not written per topic (malformed, or the write failed).
        self.failed: dict[str, int] = {}
        self.subscribed: dict[str, str] = {}
        self._skipped: set[str] = set()
        self._subs = []
        self._timer = self.create_timer(_DISCOVERY_PERIOD_S, self._discover,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f"recording {len(self.topics)} topics to {directory}")
        self._discover()

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return self.bag.counts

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
                self.get_logger().warning(f"not recording {topic}: type "
                                          f"{sorted({i.topic_type for i in infos})} is not one "
                                          f"of {sorted(MESSAGE_CLASSES)}")
                continue
            reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
            latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                          for i in infos)
            self.bag.add_topic(topic, msg_type, qos=OfferedQos(
                "reliable" if reliable else "best_effort",
                "transient_local" if latched else "volatile"))
            self._subs.append(self.create_subscription(
                MESSAGE_CLASSES[msg_type], topic,
                lambda data, topic=topic, msg_type=msg_type: self._write(topic, msg_type, data),
                qos.recorder_qos(reliable, latched), raw=True))
            self.subscribed[topic] = msg_type
        if len(self.subscribed) + len(self._skipped) == len(self.topics):
            self._timer.cancel()

    def _write(self, topic: str, msg_type: str, data: bytes) -> None:
        if self.bag.closed:
            return
        try:
            n = cdr.message_length(msg_type, data)
        except ValueError as e:
            self._failed(topic, f"malformed message: {e}")
            return
        if n != len(data):
            data = data[:n]
        try:
            self.bag.write(topic, data, self.get_clock().now().nanoseconds)
        except OSError as e:  # disk full, I/O error: counted and reported, never raised
            self._failed(topic, f"write failed: {e}")

    def _failed(self, topic: str, reason: str) -> None:
        self.failed[topic] = self.failed.get(topic, 0) + 1
        self.get_logger().error(f"{topic}: message not recorded ({self.failed[topic]} so far): "
                                f"{reason}", throttle_duration_sec=1.0)

    def close(self) -> None:
        """Close the bag (idempotent)."""
        if not self.bag.closed:
            self.bag.close()
            self.get_logger().info(f"closed {self.bag.directory}: "
                                   f"{sum(self.bag.counts.values())} messages"
                                   + (f", {sum(self.failed.values())} not recorded "
                                      f"({self.failed})" if self.failed else ""))

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=(NODE,))
    return run(lambda: [Recorder()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
