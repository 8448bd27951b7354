"""The stand-in Franka (nodes/franka_standin.py) behind franka_ros2's interface, and the nodes
run against it with the franka_ros2 profile only (config/franka_ros2.yaml): its joint states in
the interface order with the fingers, reliable and volatile, no /clock; one commander at a time;
and, in realtime, the controller and the commanded-torque EKF holding a 20 N push and returning
when it is released.

The realtime test's tolerances are physical, not timed: the impedance (M = 10 kg, K = 2000 N/m,
critically damped) settles to 2 % in 4 / (zeta omega) = 4 / sqrt(K / M) = 0.28 s, and each
window is read from 1.5 s after a step; 10 % of F / K = 1 mm is also the displacement a 2 N error
of the estimate makes at K.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rosgraph_utils import spin_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.core.conventions import JOINT_NAMES
from sensorless_impedance.core.joint_map import STANDIN_JOINT_STATE_NAMES
from sensorless_impedance.core.resources import config_dir
from sensorless_impedance.nodes import qos
from sensorless_impedance.nodes.driver_interface import RELIABLE_DRIVER

PROFILE = config_dir() / "franka_ros2.yaml"
COMMANDS = "/effort_controller/commands"
PUSH = 20.0  # [N], downwards
STIFFNESS = 2000.0  # [N/m], the controller's default translational stiffness
SETTLE_S, WINDOW_S = 1.5, 1.0  # a window [s] starts SETTLE_S after a step and lasts WINDOW_S


def _standin(context, **overrides):
    from sensorless_impedance.nodes.franka_standin import FrankaStandin

    return FrankaStandin(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()])


def test_the_standin_offers_franka_ros2s_interface(ros_context, nodes, executor):
    nodes.add(_standin(ros_context))
    probe = nodes.add(__import__("rclpy").create_node("interface_probe", context=ros_context))
    states = []
    probe.create_subscription(JointState, "/joint_states", states.append, RELIABLE_DRIVER)
    assert spin_until(executor, lambda: len(states) >= 5, timeout_s=30.0)
    m = states[-1]
    assert tuple(m.name) == STANDIN_JOINT_STATE_NAMES and tuple(m.name) != JOINT_NAMES
    assert {"panda_finger_joint1", "panda_finger_joint2"} <= set(m.name)
    assert len(m.position) == len(m.velocity) == len(m.effort) == len(m.name)
    # effort = the measured link-side torque: with no command, the gravity the robot adds
    arm = [m.name.index(j) for j in JOINT_NAMES]
    from sensorless_impedance.core.robot_model import RobotModel

    g = RobotModel().gravity(np.array(m.position)[arm])
    assert np.abs(g).max() > 1.0  # [Nm]: a gravity torque worth telling apart
    np.testing.assert_allclose(np.array(m.effort)[arm], g, atol=0.5)
    (info,) = probe.get_publishers_info_by_topic("/joint_states")
    assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
    assert info.qos_profile.durability == DurabilityPolicy.VOLATILE
    assert probe.get_publishers_info_by_topic("/clock") == []  # no /clock: a robot's own time
    (sub,) = probe.get_subscriptions_info_by_topic(COMMANDS)
    assert sub.qos_profile.reliability == ReliabilityPolicy.RELIABLE  # as the effort controller
    stamps = np.array([s.header.stamp.sec + 1e-9 * s.header.stamp.nanosec for s in states])
    assert abs(stamps[0] - time.time()) < 60.0  # the wall clock's origin, not 0
    cycles = np.diff(stamps) * 1e3  # a robot's clock: whole 1 ms cycles (a slow reader drops)
    assert np.all(cycles > 0.5) and np.allclose(cycles, np.round(cycles), atol=1e-3), cycles


class _Commander:
    """Publishes ``tau`` (7,) [Nm] on the command topic every ``period_s`` of the wall clock."""

    def __init__(self, node, tau, period_s=0.002):
        self.pub = node.create_publisher(Float64MultiArray, COMMANDS, RELIABLE_DRIVER)
        self.msg = Float64MultiArray()
        self.msg.data = [float(v) for v in tau]
        node.create_timer(period_s, lambda: self.pub.publish(self.msg))


def _q2_moved_with_an_intruder(ros_context, nodes, executor, commander: str,
                               first_period_s: float = 0.002):
    """The stand-in commanded by one node holding 0 Nm (every ``first_period_s``), and a second
    one publishing 30 Nm on joint 2 every 2 ms (what moved a Panda's joint 2 0.11 rad within
    3 s next to the controller): how far joint 2 went in 1 s of the second, and the stand-in."""
    import rclpy

    standin = nodes.add(_standin(ros_context, commander=commander, max_missed_cycles=100000))
    first = nodes.add(rclpy.create_node("first_commander", context=ros_context))
    _Commander(first, np.zeros(7), period_s=first_period_s)
    assert spin_until(executor, lambda: standin.loop.k - standin.loop.missing_commands > 10,
                      timeout_s=30.0)  # fresh cycles: the first commands
    if commander != "*":  # named once the graph has it
        assert spin_until(executor, lambda: standin.commander.commander == "/first_commander",
                          timeout_s=10.0)
    q2 = standin.plant.q[1]
    intruder = nodes.add(rclpy.create_node("intruder", context=ros_context))
    bad = _Commander(intruder, [0.0, 30.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert spin_until(executor, lambda: bad.pub.get_subscription_count() > 0, timeout_s=30.0)
    k = standin.loop.k
    spin_until(executor, lambda: standin.loop.k >= k + 1000, timeout_s=60.0, step_s=0.001)
    return abs(standin.plant.q[1] - q2), standin


def test_the_standin_takes_commands_from_one_publisher_and_names_another(ros_context, nodes,
                                                                         executor):
    moved, standin = _q2_moved_with_an_intruder(ros_context, nodes, executor, commander="")
    assert standin.commander.refused > 0
    assert "/intruder" in standin.commander.last_refusal
    assert standin.commander.commander == "/first_commander"
    assert moved < 0.01, moved  # [rad]
    assert standin.loop.reflex is None


def test_without_the_guard_the_intruder_moves_the_arm(ros_context, nodes, executor):
    """Negative control of the test above: every publisher's commands taken. (The holding node
    publishes every 10 ms here: with both timers at one period on one executor, which command is
    the newest at a tick depends on their order, and could be the holding one at every tick.)"""
    moved, standin = _q2_moved_with_an_intruder(ros_context, nodes, executor, commander="*",
                                                first_period_s=0.01)
    assert standin.commander.refused == 0
    assert moved > 0.05 or standin.loop.reflex is not None, moved


# --- realtime, with the profile only ----------------------------------------------------------
@pytest.fixture(params=["effort", "command"])
def profile_context(ros_domain, request):
    """A Context whose nodes take their parameters from the franka_ros2 profile only, as
    ``--ros-args --params-file config/franka_ros2.yaml`` gives them; with 'command', the
    observers take the controller's command as published (plus the gravity the robot adds) as
    the applied torque instead of the joint state's effort
    (``-p applied_torque_input:=command``)."""
    import rclpy

    extra = [] if request.param == "effort" else ["-p", "applied_torque_input:=command"]
    context = rclpy.Context()
    rclpy.init(args=["--ros-args", "--params-file", str(PROFILE), *extra], context=context,
               domain_id=ros_domain)
    context.applied_torque_input = request.param
    yield context
    context.try_shutdown()


@pytest.fixture
def robot_graph(profile_context):
    """franka_standin, impedance_controller and the commanded-torque EKF on one executor."""
    from sensorless_impedance.nodes.ekf_observer import ObserverNode
    from sensorless_impedance.nodes.impedance_controller import ImpedanceControllerNode
    from sensorless_impedance.nodes.runtime import make_executor

    executor = make_executor(profile_context)
    created = [_standin(profile_context), ImpedanceControllerNode(context=profile_context),
               ObserverNode("ekf_commanded_torque_observer", context=profile_context)]
    for node in created:
        executor.add_node(node)
    # The profile leaves the controller unconfigured (autostart false): the operator's
    # `ros2 lifecycle set /impedance_controller configure`, then `activate`.
    controller = created[1]
    assert not controller.active
    controller.trigger_configure()
    controller.trigger_activate()
    assert controller.active, controller.refusal
    yield executor, created
    for node in reversed(created):
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()


def _stamp_s(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def _spin_for(executor, seconds: float) -> None:
    """Spin ``seconds`` of wall time (the executor dispatches in C++ meanwhile)."""
    from rclpy.task import Future

    executor.spin_until_future_complete(Future(), timeout_sec=seconds)


def test_controller_and_ekf_hold_a_push_on_the_standin_with_the_profile_only(
        robot_graph, profile_context):
    """The realtime loop runs in one process: a stall of this shared machine then stalls the
    stand-in with the nodes, as a robot's own deadline (the FCI's 1 ms, enforced by its
    communication reflex) never lets it happen on a robot; nothing waits for anything."""
    import rclpy

    executor, (standin, controller, ekf) = robot_graph
    assert controller.command_topic == COMMANDS and not controller.controller.config \
        .compensate_gravity  # the profile is in force
    assert ekf.driver["applied_torque_input"] == profile_context.applied_torque_input
    assert (ekf.commanded is not None) == (profile_context.applied_torque_input == "command")
    probe = rclpy.create_node("push_probe", context=profile_context)
    executor.add_node(probe)
    # Every sample, by its stamp (the stand-in's wall clock): the TCP of the measured q (the
    # controller's current pose), the EKF's wrench (the controller's input) and the truth.
    # Rows [stamp [s], x, y, z [m]] and [stamp [s], fx, fy, fz [N]].
    tcp, est, truth = [], [], []
    stream = qos.REALTIME_STREAM

    def force(rows):
        return lambda m: rows.append((_stamp_s(m), m.wrench.force.x, m.wrench.force.y,
                                      m.wrench.force.z))

    probe.create_subscription(PoseStamped, "/impedance_controller/current_pose", lambda m: tcp
                              .append((_stamp_s(m), m.pose.position.x, m.pose.position.y,
                                       m.pose.position.z)), stream)
    probe.create_subscription(WrenchStamped,
                              "/ekf_commanded_torque_observer/external_wrench_in_base_frame",
                              force(est), stream)
    probe.create_subscription(WrenchStamped, "/franka_standin/external_wrench_in_base_frame",
                              force(truth), stream)
    push = probe.create_publisher(WrenchStamped, "/franka_standin/apply_wrench", qos.LOW_RATE)
    try:
        def window(t0, rows):
            a = np.array(rows)
            sel = (a[:, 0] >= t0 + SETTLE_S) & (a[:, 0] < t0 + SETTLE_S + WINDOW_S)
            assert sel.sum() >= 10, f"{sel.sum()} samples in the window"  # not a timing check
            return a[sel, 1:].mean(axis=0)

        def step(force_z):
            """Apply a push; the stamp [s] of the sample it acts from (the stand-in's clock)."""
            applied_from = standin.loop.applied_from
            msg = WrenchStamped()
            msg.header.frame_id = "panda_link0"
            msg.wrench.force.z = force_z
            push.publish(msg)
            deadline = time.monotonic() + 120.0
            while standin.loop.applied_from == applied_from and time.monotonic() < deadline:
                _spin_for(executor, 0.05)
            t = standin.stamp_origin_ns * 1e-9 + standin.loop.applied_from
            while not (tcp and tcp[-1][0] >= t + SETTLE_S + WINDOW_S) \
                    and time.monotonic() < deadline:
                _spin_for(executor, 0.5)
            return t

        while len(tcp) < 10 or tcp[-1][0] - tcp[0][0] < SETTLE_S + WINDOW_S:
            _spin_for(executor, 0.5)
        assert push.get_subscription_count() > 0
        p0 = window(tcp[-1][0] - SETTLE_S - WINDOW_S, tcp)  # the window that ends now
        t_push = step(-PUSH)
        t_release = step(0.0)
        loop = standin.loop
        report = (f"reflex {loop.reflex}; {loop.k} cycles, {loop.missing_commands} without a "
                  f"command; controller refused {dict(controller.gate.rejected)}")
        assert loop.reflex is None, report

        # The push acted (the test's own check of the stand-in's truth).
        np.testing.assert_allclose(window(t_push, truth), [0.0, 0.0, -PUSH], atol=0.1)
        # The TCP yields F/K within 10 % along the push, and less than that across it.
        d = window(t_push, tcp) - p0
        assert d[2] == pytest.approx(-PUSH / STIFFNESS, rel=0.10), (d, report)
        assert np.hypot(d[0], d[1]) < 0.1 * PUSH / STIFFNESS, (d, report)
        # The EKF's wrench within 2 N of the truth, on every axis.
        np.testing.assert_allclose(window(t_push, est), window(t_push, truth), atol=2.0,
                                   err_msg=report)
        # Released: back at the equilibrium within 10 % of the displacement, no force left.
        d = window(t_release, tcp) - p0
        assert np.linalg.norm(d) < 0.1 * PUSH / STIFFNESS, (d, report)
        np.testing.assert_allclose(window(t_release, est), 0.0, atol=2.0, err_msg=report)
    finally:
        executor.remove_node(probe)
        probe.destroy_node()


# --- faults a real driver brings ---------------------------------------------------------------
def test_a_command_topic_without_subscriber_is_said_once_and_the_controller_runs_on(
        ros_context, nodes, executor):
    import rclpy
    from rcl_interfaces.msg import Log

    from sensorless_impedance.nodes.impedance_controller import ImpedanceControllerNode

    standin = nodes.add(_standin(ros_context))
    controller = nodes.add(ImpedanceControllerNode(context=ros_context, parameter_overrides=[
        Parameter(k, value=v) for k, v in dict(
            mode="realtime", driver_qos="reliable", compensate_gravity=False, wrench_topic="",
            command_topic="/unloaded_controller/commands").items()]))
    probe = nodes.add(rclpy.create_node("log_probe", context=ros_context))
    logs = []
    probe.create_subscription(Log, "/rosout", logs.append, 100)
    assert spin_until(executor, lambda: controller.pipeline.cycles > 100, timeout_s=60.0)
    cycles = controller.pipeline.cycles
    deadline = time.monotonic() + 3.5  # three reports of the controller's reporter
    spin_until(executor, lambda: time.monotonic() > deadline, timeout_s=10.0)
    said = [m.msg for m in logs if "no node subscribes" in m.msg]
    assert len(said) == 1 and "/unloaded_controller/commands" in said[0], said
    assert controller.pipeline.cycles > cycles  # still running
    assert standin.loop.k > 0


def test_the_controller_takes_wrench_estimates_only_from_its_observer(ros_context, nodes,
                                                                      executor):
    import rclpy

    from sensorless_impedance.nodes.impedance_controller import ImpedanceControllerNode

    controller = nodes.add(ImpedanceControllerNode(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime")]))
    impostor = nodes.add(rclpy.create_node("impostor", context=ros_context))
    pub = impostor.create_publisher(WrenchStamped, controller.wrench_topic, qos.REALTIME_STREAM)
    msg = WrenchStamped()
    msg.header.frame_id = "panda_link0"
    msg.wrench.force.z = -50.0

    def sent():
        pub.publish(msg)
        return controller.wrench_guard.refused > 0

    assert spin_until(executor, sent, timeout_s=30.0)
    assert "/impostor" in controller.wrench_guard.last_refusal
    assert "/ekf_observer" in controller.wrench_guard.last_refusal
    assert controller._wrenches.newest_stamp_ns is None  # none taken


class _FakeDriver:
    """Publishes joint states as a driver does (the stand-in's names and order, reliable), each
    stamped as given: at rest at the ready pose, effort = g(q)."""

    def __init__(self, node):
        from sensorless_impedance.core.conventions import Q_READY
        from sensorless_impedance.core.robot_model import RobotModel

        self.pub = node.create_publisher(JointState, "/joint_states", RELIABLE_DRIVER)
        names = STANDIN_JOINT_STATE_NAMES
        arm = [names.index(j) for j in JOINT_NAMES]
        self.msg = JointState()
        self.msg.name = list(names)
        q, tau = np.zeros(len(names)), np.zeros(len(names))
        q[arm], tau[arm] = Q_READY, RobotModel().gravity(np.array(Q_READY))
        self.msg.position, self.msg.velocity = q.tolist(), [0.0] * len(names)
        self.msg.effort = tau.tolist()

    def publish(self, stamp_ns: int) -> None:
        self.msg.header.stamp.sec, self.msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
        self.pub.publish(self.msg)


def test_a_restarted_driver_restarts_the_controller_and_the_observer(ros_context, nodes,
                                                                     executor):
    """A burst of joint states, a pause, then the driver back with a new clock origin: the
    bursts are taken in order, the first state of the new origin is refused as such, and both
    nodes go on from the next (the controller reset at the measured state, the observer
    restarted)."""
    import rclpy

    from sensorless_impedance.nodes.ekf_observer import ObserverNode
    from sensorless_impedance.nodes.impedance_controller import ImpedanceControllerNode

    realtime = [Parameter("mode", value="realtime"), Parameter("driver_qos", value="reliable")]
    controller = nodes.add(ImpedanceControllerNode(context=ros_context, parameter_overrides=[
        *realtime, Parameter("wrench_topic", value=""),
        Parameter("compensate_gravity", value=False)]))
    observer = nodes.add(ObserverNode("momentum_observer", context=ros_context,
                                      parameter_overrides=realtime))
    driver_node = nodes.add(rclpy.create_node("fake_driver", context=ros_context))
    driver = _FakeDriver(driver_node)
    assert spin_until(executor, lambda: driver.pub.get_subscription_count() == 2,
                      timeout_s=30.0)
    t0 = 5_000 * 10**9

    def send(stamps, n_after):
        for s in stamps:  # a burst: published back to back
            driver.publish(s)
        assert spin_until(executor, lambda: controller.pipeline.cycles >= n_after
                          and observer.cycles >= n_after, timeout_s=30.0), (
            controller.pipeline.cycles, observer.cycles, dict(controller.gate.rejected))

    send([t0 + k * 10**6 for k in range(5)], 5)
    send([t0 + k * 10**6 for k in range(5, 10)], 10)
    restart = [(k + 1) * 10**6 for k in range(5)]  # the new origin: 1 ms on
    send(restart, 14)  # the first of the new origin refused, the next four taken
    assert controller.gate.rejected == {"new_origin": 1}, dict(controller.gate.rejected)
    assert observer.pipeline.gate.rejected == {"new_origin": 1}
    assert observer.pipeline.faults.counts["restart"] == 1  # restarted at the next one
    assert controller.pipeline.prev_stamp_ns == restart[-1]
    # Negative control: a state stamped in the past by less than a gap is only refused.
    send([restart[-1] - 10**6], 14)
    spin_until(executor, lambda: controller.gate.rejected["stamp"] == 1, timeout_s=10.0)
    assert controller.gate.rejected["stamp"] == 1 and controller.pipeline.cycles == 14
