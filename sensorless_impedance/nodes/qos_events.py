"""The nodes' publishers and subscriptions without QoS event handlers, and the check of
incompatible peers that replaces rclpy's default ones.

rclpy gives every publisher and subscription default event handlers, whose only act is a
warning when a peer with incompatible QoS appears. With the EventsExecutor
(:func:`.runtime.make_executor`) each handler's callback is registered with the middleware when
the executor takes the node and cleared when it lets it go. rmw_fastrtps (Jazzy) does that while
holding the event's mutex and then asks the DataReader or DataWriter for its status, while Fast
DDS's threads, on a peer that matches or leaves, hold the reader's (or writer's) mutex and then
take the event's: a lock-order inversion (ros2/rmw_fastrtps#890) that can deadlock a node's stop
when its peers stop at the same moment (every node of a graph stopped by one Ctrl-C). So the
nodes of this package create their publishers and subscriptions without handlers
(:class:`WithoutQosEventHandlers`), and :class:`IncompatibleQosWatch` reports an incompatible peer
from the graph instead: the same warning, once per peer, from a steady timer that looks at one
of the node's publishers or subscriptions per tick (a graph query costs tens of microseconds, so
that a node with many topics, the recorder, never stalls its executor for long).

Compatibility is checked as DDS matches (requested against offered) for the two policies this
package's profiles set: reliability (a RELIABLE subscription does not match a BEST_EFFORT
publisher) and durability (a TRANSIENT_LOCAL subscription does not match a VOLATILE publisher).
"""

from __future__ import annotations

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

#: Period of the graph check for incompatible peers, one publisher or subscription per tick [s]
#: (steady clock).
WATCH_PERIOD_S = 0.1


class WithoutQosEventHandlers:
    """Mixin for an rclpy ``Node`` (first among the bases): every publisher and subscription it
    creates, rclpy's own (``/parameter_events``, ``/clock``) included, gets no QoS event handler
    unless the caller passes ``event_callbacks``. See the module docstring for why."""

    def create_publisher(self, *args, event_callbacks=None, **kwargs):
        return super().create_publisher(
            *args, event_callbacks=event_callbacks or PublisherEventCallbacks(
                use_default_callbacks=False), **kwargs)

    def create_subscription(self, *args, event_callbacks=None, **kwargs):
        return super().create_subscription(
            *args, event_callbacks=event_callbacks or SubscriptionEventCallbacks(
                use_default_callbacks=False), **kwargs)


def incompatible_policy(offered, requested) -> str | None:
    """The first policy by which a publisher offering QoS ``offered`` does not match a
    subscription requesting ``requested`` ('RELIABILITY' or 'DURABILITY'), or None."""
    if (requested.reliability == ReliabilityPolicy.RELIABLE
            and offered.reliability == ReliabilityPolicy.BEST_EFFORT):
        return "RELIABILITY"
    if (requested.durability == DurabilityPolicy.TRANSIENT_LOCAL
            and offered.durability == DurabilityPolicy.VOLATILE):
        return "DURABILITY"
    return None


class IncompatibleQosWatch:
    """Warns once per peer when a publisher or subscription of the graph does not match one of
    ``node``'s own by QoS, as rclpy's default event handlers would.

    :meth:`check` compares each of the node's subscriptions with the publishers of its topic and
    each of its publishers with the subscriptions of its topic (the graph's endpoint QoS); the
    constructor's steady timer of the node does the same for one of them every ``period_s``
    (:meth:`check_next`, round robin).

    Attributes:
        reported: the warnings given so far, in order.
    """

    def __init__(self, node, period_s: float = WATCH_PERIOD_S):
        self.node = node
        self.reported: list[str] = []
        self._seen: set = set()
        self._queue: list = []
        self.timer = node.create_timer(period_s, self.check_next,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _endpoints(self) -> list:
        return [(True, s) for s in self.node.subscriptions] + \
            [(False, p) for p in self.node.publishers]

    def check(self) -> list[str]:
        """The warnings of peers not seen before, for every publisher and subscription of the
        node (each also logged)."""
        return [m for is_sub, e in self._endpoints() for m in self._check_one(is_sub, e)]

    def check_next(self) -> list[str]:
        """:meth:`check` of the next of the node's publishers and subscriptions."""
        if not self._queue:
            self._queue = self._endpoints()[::-1]
            if not self._queue:
                return []
        return self._check_one(*self._queue.pop())

    def _check_one(self, is_sub: bool, endpoint) -> list[str]:
        node, new = self.node, []
        try:
            topic = endpoint.topic_name
        except _rclpy.InvalidHandle:  # destroyed since the list was made: nothing to check
            return new
        peers = (node.get_publishers_info_by_topic(topic) if is_sub
                 else node.get_subscriptions_info_by_topic(topic))
        for info in peers:
            offered, requested = (info.qos_profile, endpoint.qos_profile) if is_sub else \
                (endpoint.qos_profile, info.qos_profile)
            policy = incompatible_policy(offered, requested)
            if policy is None:
                continue
            peer = f"{info.node_namespace.rstrip('/')}/{info.node_name}"
            if is_sub:
                text = (f"New publisher discovered on topic '{topic}' (node {peer}), offering "
                        f"incompatible QoS. No messages will be received from it. Last "
                        f"incompatible policy: {policy}")
            else:
                text = (f"New subscription discovered on topic '{topic}' (node {peer}), "
                        f"requesting incompatible QoS. No messages will be sent to it. Last "
                        f"incompatible policy: {policy}")
            new += self._once((is_sub, topic, tuple(info.endpoint_gid)), text)
        return new

    def _once(self, key, message: str) -> list[str]:
        if key in self._seen:
            return []
        self._seen.add(key)
        self.reported.append(message)
        self.node.get_logger().warning(message)
        return [message]
