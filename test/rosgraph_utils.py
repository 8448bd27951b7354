"""Shared helpers of the ROS graph tests: a probe node that keeps what the graph publishes,
bounded spinning, and the ROS-free runner's log for the same seed and scenario."""

from __future__ import annotations

import array
import time
from collections import defaultdict

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.core.conventions import DT, OBSERVER_PREFIX, Topics
from sensorless_impedance.nodes import qos
from sensorless_impedance.nodes.qos_events import WithoutQosEventHandlers

NS_PER_SAMPLE = int(round(DT * 1e9))


def spin_until(executor, condition, timeout_s: float, step_s: float = 0.01) -> bool:
    """spin_once until ``condition()`` holds or ``timeout_s`` of wall time passed; its value."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        executor.spin_once(timeout_sec=step_s)
    return True


def _arr(values) -> np.ndarray:
    return np.frombuffer(values, dtype=float).copy() if isinstance(values, array.array) \
        else np.asarray(values, dtype=float)


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class Probe(WithoutQosEventHandlers, Node):
    """Subscribes the 1 kHz streams (lockstep QoS) and keeps every sample.

    Attributes (lists in arrival order): ``js`` (stamp, q, qd, effort), ``commands``,
    ``truth_tau`` / ``truth_wrench`` (stamp, array), ``est_tau[prefix]`` / ``est_wrench[prefix]``,
    ``pose`` (stamp, position), ``diagnostics`` (data).
    """

    def __init__(self, context, mode: str = "lockstep"):
        super().__init__("probe", context=context)
        stream = qos.stream_qos(mode)
        self.js, self.commands, self.truth_tau, self.truth_wrench = [], [], [], []
        self.pose, self.diagnostics = [], []
        self.est_tau, self.est_wrench = defaultdict(list), defaultdict(list)
        sub = self.create_subscription
        sub(JointState, Topics.JOINT_STATES, lambda m: self.js.append(
            (_stamp(m), _arr(m.position), _arr(m.velocity), _arr(m.effort))), stream)
        sub(Float64MultiArray, Topics.EFFORT_COMMAND,
            lambda m: self.commands.append(_arr(m.data)), stream)
        sub(JointState, Topics.TRUTH_TORQUES,
            lambda m: self.truth_tau.append((_stamp(m), _arr(m.effort))), stream)
        sub(WrenchStamped, Topics.TRUTH_WRENCH,
            lambda m: self.truth_wrench.append((_stamp(m), _wrench(m))), stream)
        sub(PoseStamped, Topics.CURRENT_POSE, lambda m: self.pose.append(
            (_stamp(m), np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z]))),
            stream)
        sub(Float64MultiArray, Topics.diagnostics(OBSERVER_PREFIX["ekf"]),
            lambda m: self.diagnostics.append(_arr(m.data)), stream)
        for prefix in OBSERVER_PREFIX.values():
            sub(JointState, Topics.estimate_torques(prefix),
                lambda m, p=prefix: self.est_tau[p].append((_stamp(m), _arr(m.effort))), stream)
            sub(WrenchStamped, Topics.estimate_wrench(prefix),
                lambda m, p=prefix: self.est_wrench[p].append((_stamp(m), _wrench(m))), stream)

    def complete(self, n: int, observers=("ekf_observer",)) -> bool:
        """Whether ``n`` samples of the joint states, command, pose, truth and estimates are in."""
        lists = [self.js, self.commands, self.pose, self.truth_tau, self.truth_wrench]
        lists += [self.est_tau[p] for p in observers] + [self.est_wrench[p] for p in observers]
        return all(len(x) >= n for x in lists)

    @property
    def t(self) -> float:
        """Simulated time of the last joint state received [s] (-1 before the first)."""
        return self.js[-1][0] * 1e-9 if self.js else -1.0


def _wrench(m) -> np.ndarray:
    f, t = m.wrench.force, m.wrench.torque
    return np.array([f.x, f.y, f.z, t.x, t.y, t.z])


def stacked(samples) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (N,), values (N, k)) of a list of (stamp, array)."""
    return np.array([s for s, _ in samples]), np.array([v for _, v in samples])


def runner_log(scenario: str, n_steps: int, seed: int = 0, controller_changes=None):
    """The ROS-free runner's log of ``n_steps`` samples of ``scenario`` (config/panda.yaml).

    ``controller_changes``: {sample k: controller values}, applied from sample k on.
    """
    from sensorless_impedance.core.operator import ScriptedOperator, load_scenario
    from sensorless_impedance.core.params import make_config
    from sensorless_impedance.core.runner import ClosedLoop, RunLog
    from sensorless_impedance.studies.experiment import build_settings

    sc = load_scenario(scenario)
    settings = build_settings(seed=seed, scenario=sc)
    op = ScriptedOperator(sc)
    loop = ClosedLoop(settings, lambda t: op.wrench(t).copy(), np.array(sc.initial_configuration))
    if not controller_changes:
        return loop.run(n_steps), settings
    log = RunLog.allocate(n_steps, loop.prefixes)
    for k in range(n_steps):
        if k in controller_changes:
            loop.set_controller_config(make_config("controller", controller_changes[k],
                                                   base=loop.controller.config))
        loop.step(log)
    return log.trimmed(), settings


def params_of(**values):
    return [Parameter(k, value=v) for k, v in values.items()]


class FaultyController(WithoutQosEventHandlers, Node):
    """Answers each joint state k with ``commands(k)`` (any list of floats)."""

    def __init__(self, context, commands):
        super().__init__("faulty_controller", context=context)
        self.commands = commands
        self.k = 0
        self.js = []
        self._pub = self.create_publisher(Float64MultiArray, Topics.EFFORT_COMMAND,
                                          qos.LOCKSTEP_STREAM)
        self.create_subscription(JointState, Topics.JOINT_STATES, self._on_js, qos.LOCKSTEP_STREAM)

    def _on_js(self, msg):
        self.js.append((np.array(msg.position), np.array(msg.velocity), np.array(msg.effort)))
        out = Float64MultiArray()
        out.data = [float(v) for v in self.commands(self.k)]
        self.k += 1
        self._pub.publish(out)
