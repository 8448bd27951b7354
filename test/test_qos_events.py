"""The nodes have no QoS event handlers (whose callback registration with the EventsExecutor can
deadlock a stop in rmw_fastrtps, sensorless_impedance/nodes/qos_events.py), and the graph
check that replaces rclpy's default ones reports an incompatible peer once, a compatible one
never."""

from __future__ import annotations

import rclpy
from rclpy.event_handler import EventHandler
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_utils import spin_until
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.nodes.bringup import make_graph
from sensorless_impedance.nodes.franka_standin import FrankaStandin
from sensorless_impedance.nodes.qos_events import IncompatibleQosWatch, WithoutQosEventHandlers


def _event_handlers(node) -> list:
    return [w for w in node.waitables if isinstance(w, EventHandler)] + [
        h for e in (*node.publishers, *node.subscriptions) for h in e.event_handlers]


def test_no_node_of_the_package_has_a_qos_event_handler(ros_context, executor, nodes, tmp_path):
    graph = make_graph(context=ros_context, momentum=True, commanded_torque_ekf=True,
                       visualize=True, record=str(tmp_path / "bag"))
    recorder = graph[-1]
    nodes.add(*graph, FrankaStandin(context=ros_context))
    # the recorder subscribes as publishers appear; the plant's /clock makes rclpy's TimeSource
    # subscribe too: every kind of entity exists once the recorder has subscribed a few topics
    assert spin_until(executor, lambda: len(list(recorder.subscriptions)) >= 10, timeout_s=30.0)
    for node in nodes:
        assert list(node.publishers), node.get_name()  # rclpy's /parameter_events at least
        assert _event_handlers(node) == [], node.get_name()
    # the negative control: an rclpy node as it comes has them, for the same kind of entities
    plain = nodes.add(Node("plain", context=ros_context))
    plain.create_subscription(Float64MultiArray, "/plain", lambda m: None, 10)
    assert len(_event_handlers(plain)) >= 2


class _Watched(WithoutQosEventHandlers, Node):
    pass


def test_an_incompatible_peer_is_reported_once_and_a_compatible_one_never(ros_context, executor,
                                                                          nodes):
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    ours, peer = nodes.add(_Watched("watched", context=ros_context),
                           rclpy.create_node("peer", context=ros_context))
    for topic, qos in (("/qa", reliable), ("/qb", latched), ("/qd", reliable)):
        ours.create_subscription(Float64MultiArray, topic, lambda m: None, qos)
    ours.create_publisher(Float64MultiArray, "/qc", best_effort)
    peer.create_publisher(Float64MultiArray, "/qa", best_effort)  # RELIABILITY
    peer.create_publisher(Float64MultiArray, "/qb", reliable)  # volatile: DURABILITY
    peer.create_subscription(Float64MultiArray, "/qc", lambda m: None, reliable)  # RELIABILITY
    peer.create_publisher(Float64MultiArray, "/qd", reliable)  # compatible

    watch = IncompatibleQosWatch(ours, period_s=3600.0)  # checked by hand here
    found: list[str] = []
    assert spin_until(executor, lambda: len(found.extend(watch.check()) or found) >= 3,
                      timeout_s=10.0), found
    executor.spin_once(timeout_sec=0.5)  # /qd's publisher is long discovered by now
    found += watch.check()
    assert len(found) == 3, found
    by_topic = {m.split("'")[1]: m for m in found}
    assert set(by_topic) == {"/qa", "/qb", "/qc"}
    assert "New publisher" in by_topic["/qa"] and by_topic["/qa"].endswith("RELIABILITY")
    assert "New publisher" in by_topic["/qb"] and by_topic["/qb"].endswith("DURABILITY")
    assert "New subscription" in by_topic["/qc"] and by_topic["/qc"].endswith("RELIABILITY")
    assert all("/peer" in m for m in found)
    assert watch.check() == []  # once per peer

    # the timer of a watch built as the nodes' runtime builds it reaches the same, one
    # endpoint per tick
    ticking = IncompatibleQosWatch(ours)
    assert spin_until(executor, lambda: len(ticking.reported) >= 3, timeout_s=10.0), \
        ticking.reported
    assert sorted(ticking.reported) == sorted(found)
