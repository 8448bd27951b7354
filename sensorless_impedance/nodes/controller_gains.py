"""The controller's PID gains in an observer's model, followed from the controller node.

The paper's EKF models the position controller's PID (kp [1/s^2], kd [1/s], ki [1/s^3], (7,)
each) and, under a calibrated model, its compensation (armature, compensate_gravity,
compensate_friction). :class:`ControllerGains` reads them from the controller node at start
(rclpy's AsyncParameterClient, asked again until the controller answers) and follows the
changes of the gains the controller announces on /parameter_events: the controller applies a
change from its first joint state stamped after the event (sample m); command m is the first
computed with it, and the EKF's prediction over [m, m+1] (when processing joint state m+1) is the
first to use it, so the gains change in the EKF when the joint state to process is stamped more
than one sample after the event.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from rcl_interfaces.msg import ParameterEvent
from rclpy.clock import Clock, ClockType
from rclpy.parameter import parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient

from sensorless_impedance.core.conventions import DT
from sensorless_impedance.core.params import CONTROLLER_SPECS, ControllerConfig, make_config

from . import qos

PID_NAMES = ("kp", "kd", "ki")
#: What the paper's EKF reads from the controller: its PID gains (in the filter's model) and
#: what its compensation error under a calibrated model depends on (read once).
CONTROLLER_NAMES = PID_NAMES + ("armature", "compensate_gravity", "compensate_friction")
_PID_SPECS = {s.name: s for s in CONTROLLER_SPECS if s.name in PID_NAMES}
_DT_NS = int(round(DT * 1e9))
_SERVICE_POLL_S = 0.05  # wall-clock period of the look for the controller's parameters [s]


def absolute(name: str) -> str:
    """A node name with its leading '/' ('' stays '')."""
    return name if not name or name.startswith("/") else "/" + name


class ControllerGains:
    """The controller's gains as ``node`` (an rclpy Node) learns them from ``controller_node``.

    Args:
        node: the observer node (its subscriptions, client, timer and logger).
        controller_node: the controller node's name; '' for none: the controller's defaults.
        on_config: called once with the controller's configuration when it is known (its
            armature and compensation switches; the gains come through :meth:`take`).
        on_known: called when the gains become known (the node may step from then on).

    Attributes:
        known: whether the gains are known.
        pid: the gains in the EKF's model now, name -> (7,).
    """

    def __init__(self, node, controller_node: str,
                 on_config: Callable[[ControllerConfig], None], on_known: Callable[[], None]):
        self.node = node
        self.controller_node = absolute(controller_node)
        self.pid = {n: np.array(s.default) for n, s in _PID_SPECS.items()}
        self._pending: dict[str, np.ndarray] = {}
        # Announced changes: (stamp [ns] of the event, {name: gains}), applied when the joint
        # state to process is stamped more than one sample after the event.
        self._changes: list[tuple[int, dict[str, np.ndarray]]] = []
        self._from_events: set[str] = set()
        self._last_stamp_ns = 0
        self._on_config, self._on_known = on_config, on_known
        self.known = not self.controller_node
        if self.known:
            on_config(make_config("controller"))
            return
        node.create_subscription(ParameterEvent, "/parameter_events", self._on_parameter_event,
                                 qos.PARAMETER_EVENTS)
        self._client = AsyncParameterClient(node, self.controller_node)
        self._request = None
        self._timer = node.create_timer(_SERVICE_POLL_S, self._ask,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    @property
    def pid_gains(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(kp, kd, ki) in the EKF's model now."""
        return tuple(self.pid[n].copy() for n in PID_NAMES)

    def take(self, stamp_ns: int) -> tuple | None:
        """At the cycle boundary before the joint state stamped ``stamp_ns``: (kp, kd, ki) to
        set in the EKF now, or None when they have not changed."""
        changes = self._changes
        while changes and stamp_ns > changes[0][0] + _DT_NS:
            self._pending.update(changes.pop(0)[1])
        self._last_stamp_ns = stamp_ns
        if not self._pending:
            return None
        self.pid.update(self._pending)
        self._pending = {}
        return tuple(self.pid[n] for n in PID_NAMES)

    # --- the controller's answers and announcements ---------------------------------------
    def _ask(self) -> None:
        if self._request is not None or not self._client.services_are_ready():
            return
        self._request = self._client.get_parameters(list(CONTROLLER_NAMES))
        self._request.add_done_callback(self._on_answer)

    def _on_answer(self, future) -> None:
        log = self.node.get_logger()
        try:
            values = future.result().values
        except Exception as e:
            log.warning(f"reading the PID gains of {self.controller_node} failed: {e!r}; "
                        "retrying")
            self._request = None
            return
        try:
            if len(values) != len(CONTROLLER_NAMES):
                raise ValueError(f"{len(values)} values answered for the "
                                 f"{len(CONTROLLER_NAMES)} parameters asked")
            given = {n: parameter_value_to_python(v)
                     for n, v in zip(CONTROLLER_NAMES, values, strict=True)}
            config = make_config("controller", given, where=self.controller_node)
        except ValueError as e:
            log.error(f"the parameters of {self.controller_node} are not usable: {e}")
            return
        self._timer.cancel()
        self._on_config(config)
        for name in PID_NAMES:
            if name not in self._from_events:  # else a change announced since is newer
                self._set(name, given[name], self._pending)
        self.known = True
        log.info(f"PID gains of {self.controller_node}: " + ", ".join(
            f"{n} {self._pending.get(n, self.pid[n]).tolist()}" for n in PID_NAMES))
        self._on_known()

    def _set(self, name: str, value, into: dict) -> None:
        try:
            into[name] = np.array(_PID_SPECS[name].validate(value))
        except ValueError as e:
            self.node.get_logger().error(f"ignoring {self.controller_node}'s {e}")

    def _on_parameter_event(self, event: ParameterEvent) -> None:
        if event.node != self.controller_node:
            return
        change: dict[str, np.ndarray] = {}
        for p in list(event.new_parameters) + list(event.changed_parameters):
            if p.name in _PID_SPECS:
                self._from_events.add(p.name)
                self._set(p.name, parameter_value_to_python(p.value), change)
        if change:
            stamp = event.stamp.sec * 1_000_000_000 + event.stamp.nanosec
            if stamp > self._last_stamp_ns + 1_000_000_000:
                stamp = -1  # not on the plant's clock: apply at the next sample
            self._changes.append((stamp, change))
