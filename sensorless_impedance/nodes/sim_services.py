"""panda_sim's set-up and ROS-only control: the check of its parameters, the simulated loop built
from its options, its fault reports, the start of the run (the ~/start service and the autostart
once the graph is connected) and the ~/error_recovery service with the reflex status."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger

from sensorless_impedance.core.operator import Scenario, load_scenario
from sensorless_impedance.core.sim_loop import SimLoop

from . import qos
from .reporting import Reporter

_START_POLL_S = 0.01  # wall-clock period of the autostart check [s]


def check_clock(settings) -> None:
    """Lockstep's nodes follow the plant's /clock: it cannot be switched off there."""
    if settings.node["mode"] == "lockstep" and not settings.node["publish_clock"]:
        raise ValueError("publish_clock: false is refused in lockstep mode, whose nodes follow "
                         "the plant's /clock (use mode: realtime with the nodes on the wall "
                         "clock)")


def build_loop(opts, cfg) -> tuple[Scenario | None, SimLoop]:
    """The scenario named by ``opts['scenario']`` ('none': None) and the SimLoop of the node's
    options ``opts`` and plant config ``cfg``, warmed up (its kernels loaded before the first
    cycle)."""
    name = opts["scenario"]
    scenario = None if name == "none" else load_scenario(name)
    loop = SimLoop.for_scenario(
        scenario, cfg, opts["mode"], opts["duration"],
        observers=tuple(o for o in opts["lockstep_observers"] if o),
        max_missed_cycles=opts["max_missed_cycles"],
        joint_limit_margin=opts["joint_limit_margin"])
    loop.warm_up()
    return scenario, loop


def apply_wrench_message(node: Node, loop: SimLoop, params, msg,
                         say_refused: Callable[[], bool]) -> None:
    """A geometry_msgs/WrenchStamped on a plant's ~/apply_wrench: applied at the TCP within the
    plant's bounds (``max_applied_force`` [N], ``max_applied_torque`` [Nm]) for
    ``apply_wrench_duration`` [s] (:meth:`.SimLoop.apply_wrench`), said at info; a refusal is
    said as a warning when ``say_refused()`` (a throttle) allows."""
    f, m = msg.wrench.force, msg.wrench.torque
    cfg, opts = params.active.core, params.active.node
    applied, text = loop.apply_wrench(
        np.array([f.x, f.y, f.z, m.x, m.y, m.z]), msg.header.frame_id, cfg.max_applied_force,
        cfg.max_applied_torque, opts["apply_wrench_duration"])
    if applied:
        node.get_logger().info(text)
    elif say_refused():
        node.get_logger().warning(text)


def make_reporter(node: Node, loop: SimLoop) -> Reporter:
    """Once a second: the loop's faults (warnings), its reflexes (errors) and the commands
    saturated by the plant, when they changed."""
    plant, reporter = loop.plant, Reporter(node)
    reporter.counter(loop.faults)
    reporter.counter(loop.reflexes, "error")
    reporter.watch(lambda: plant.n_rate_limited + plant.n_torque_limited,
                   lambda old, new: ("warning", f"commands saturated: {plant.n_rate_limited} at "
                                     f"the torque-rate limit, {plant.n_torque_limited} at the "
                                     "torque limit"))
    return reporter


class Starter:
    """Starts a run: on a std_srvs/Trigger call of ~/start, or with ``autostart`` once
    :meth:`connected` has held for ``delay`` [s] of the wall clock.

    Args:
        node: the plant's node.
        start: starts the run (idempotent).
        connected: whether the graph the run needs is connected.
        autostart: start by itself.
        delay: [s] of the wall clock between the graph connected and the start.

    Attributes:
        connected_at: time.monotonic() when the graph was first seen connected (None before).
    """

    def __init__(self, node: Node, start: Callable[[], bool], connected: Callable[[], bool],
                 autostart: bool, delay: Callable[[], float]):
        self._start, self.connected, self._delay = start, connected, delay
        self.connected_at: float | None = None
        node.create_service(Trigger, "~/start", self._on_start)
        self._timer = (node.create_timer(_START_POLL_S, self._poll,
                                         clock=Clock(clock_type=ClockType.STEADY_TIME))
                       if autostart else None)

    def cancel(self) -> None:
        """No autostart any more (the run has started)."""
        if self._timer is not None:
            self._timer.cancel()

    def _poll(self) -> None:
        now = time.monotonic()
        if self.connected_at is None and self.connected():
            self.connected_at = now
        if self.connected_at is not None and now - self.connected_at >= self._delay():
            self._start()

    def _on_start(self, request, response):
        response.success = self._start()
        response.message = "started" if response.success else "already running"
        return response


class ErrorRecovery:
    """The reflexes' status on ~/status (std_msgs/String, reliable, transient-local: 'ok' or the
    reflex's message) and their recovery by a std_srvs/Trigger call of ~/error_recovery.

    Args:
        node: the plant's node.
        recover: recovers (core.sim_loop.SimLoop.recover): the message of the recovery; a
            message starting with 'no error' says there was nothing to recover from.
    """

    def __init__(self, node: Node, recover: Callable[[], str]):
        self._recover = recover
        self._raised = 0  # reflexes whose status is published
        self._log = node.get_logger()
        self._pub = node.create_publisher(String, "~/status", qos.STATUS)
        node.create_service(Trigger, "~/error_recovery", self._on_call)
        self.publish("ok")

    def raised(self, count: int) -> bool:
        """Whether ``count``, the reflexes raised so far, changed since the last call (then the
        caller publishes the new status)."""
        changed, self._raised = count != self._raised, count
        return changed

    def publish(self, text: str) -> None:
        msg = String()
        msg.data = text
        self._pub.publish(msg)

    def _on_call(self, request, response):
        response.success = True
        response.message = self._recover()
        if not response.message.startswith("no error"):
            self._log.info(f"error recovery: {response.message}")
            self.publish("ok")
        return response
