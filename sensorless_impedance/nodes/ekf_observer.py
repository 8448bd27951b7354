"""``ekf_observer``: an external-torque observer as a node (parameter ``observer``): the paper's
EKF ('ekf'), the momentum observer ('momentum') or the commanded-torque EKF
('ekf_commanded_torque'), each with the model (and optional ``calibration``) the runner gives it.

Run it once per observer, side by side::

    ros2 run sensorless_impedance ekf_observer
    ros2 run sensorless_impedance ekf_observer --ros-args -r __node:=momentum_observer

(a node named after an observer's prefix, e.g. ``momentum_observer``, defaults to that observer
and reads that section of config/panda.yaml). Subscribes the joint states
(``joint_states_topic``, default /joint_states, with the driver's QoS ``driver_qos``; the
model's joints taken by name, any order, extra joints ignored) and, for the EKF,
/impedance_controller/reference (the position controller's [qd_d; q_d; int q_d], its input) and
/parameter_events (the controller's kp, kd, ki are in the EKF's model: :mod:`.controller_gains`
reads them from the controller at start and follows their changes, at its next cycle boundary,
keeping its state, so the estimate does not jump). Publishes under /ekf_observer/ or
/momentum_observer/, stamped with the joint state's header.stamp:

- external_joint_torques (sensor_msgs/JointState, effort = tau_ext [Nm], the torque the
  environment applies to the joints);
- external_wrench_in_base_frame (geometry_msgs/WrenchStamped, J^-T tau_ext, base frame, at the
  TCP [N, Nm]);
- diagnostics (EKFs only; std_msgs/Float64MultiArray, data = [|innovation of qd| [rad/s],
  |innovation of q| [rad], NIS [-]] of one filter step, labelled in layout.dim), published right
  after the estimate of the first step and then of every ``diagnostics_period``-th (default 10);
- health (EKFs only; diagnostic_msgs/DiagnosticStatus, one message per recovery of the filter).

The observers that take the applied torque take the joint state's effort
(``applied_torque_input: effort``; joint states without effort are refused naming the topic and
that key) or the controller's command on ``command_topic`` as published, in ``command_joints``
order, plus g(q) where the robot adds it (``applied_torque_input: command``,
``robot_adds_gravity``): joint state k+1 is processed with the newest command, the one applied
over the period before it; joint states before the first command are not processed.

Each joint state goes through the core's :class:`.core.observer_pipeline.ObserverPipeline`
(joint-state gate, observer, health monitor, restart after a gap keeping tau_ext, wrench); which
joint state is processed with which reference, and when, is :mod:`.scheduling`'s. The faults the
pipeline counts (refused joint states and references, recoveries, restarts) are reported once a
second at most through the node's logger, never from the 1 kHz path.
"""

from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.core.config_file import NODE_GROUPS, NODE_ONLY_PARAMS, node_specs
from sensorless_impedance.core.conventions import (
    BASE_FRAME,
    DT,
    JOINT_NAMES,
    N_JOINTS,
    OBSERVER_PREFIX,
    Q_READY,
    Topics,
)
from sensorless_impedance.core.joint_map import CommandedTorque, CommandOrder
from sensorless_impedance.core.observer_pipeline import ObserverPipeline
from sensorless_impedance.core.observers import REFERENCE, make_observer, observer_entry
from sensorless_impedance.core.safety import EkfHealth, JointStateGate
from sensorless_impedance.formats import cdr

from . import qos
from .controller_gains import ControllerGains
from .driver_interface import MappedJointStateDecoder, driver_qos, read_driver_params
from .parameters import ParameterSet, descriptor
from .qos_events import WithoutQosEventHandlers
from .reporting import Reporter
from .runtime import parse_args, run
from .scheduling import StepScheduler, reader
from .streams import raw_subscription

NODE = "ekf_observer"
#: config/panda.yaml section (= topic prefix) and core group of each observer kind.
SECTION = dict(OBSERVER_PREFIX)
GROUP = {kind: NODE_GROUPS[section] for kind, section in SECTION.items()}
#: layout.dim of the diagnostics message.
DIAGNOSTICS_DIMS = (("innovation_norm_qd,innovation_norm_q,nis", 3, 3),)


class ObserverNode(WithoutQosEventHandlers, Node):
    """The observer node. The default of ``observer`` comes from the node's name.

    Attributes:
        pipeline: the core's per-sample pipeline (its ``gate``, ``health``, ``faults``).
        scheduler: when each joint state is processed (:class:`.scheduling.StepScheduler`).
        gains: the controller's PID gains (:class:`.controller_gains.ControllerGains`), for
            an observer whose input is the controller's reference, else None.
        cycles: joint states processed.
        published: messages published per topic.
    """

    def __init__(self, node_name: str = NODE, **kwargs):
        super().__init__(node_name, **kwargs)
        default_kind = next((k for k, v in SECTION.items() if v == self.get_name()), "ekf")
        kind_spec = next(s for s in NODE_ONLY_PARAMS[SECTION[default_kind]] if s.name == "observer")
        self.declare_parameter("observer", kind_spec.default, descriptor(kind_spec))
        kind = self.get_parameter("observer").value
        try:
            entry = observer_entry(kind)
        except ValueError as e:
            raise ValueError(f"{self.get_fully_qualified_name()}: {e}") from None
        self.kind, self.prefix = kind, entry.prefix
        specs = tuple(s for s in node_specs(SECTION[kind]) if s.name != "observer")
        self.params = ParameterSet(self, specs, group=GROUP[kind])
        opts, cfg = self.params.active.node, self.params.active.core
        #: The driver's interface (core/joint_map.py DRIVER_SPECS): topics, QoS, joint orders,
        #: which torque is the applied one.
        self.driver = driver = read_driver_params(self, SECTION[kind])
        self.mode = opts["mode"]
        observer = make_observer(kind, cfg, DT)
        self.model = observer.model
        takes_reference = entry.input == REFERENCE
        #: The applied torque from the controller's command (applied_torque_input 'command'),
        #: else None (the joint state's effort, or the reference for the paper's EKF).
        self.commanded: CommandedTorque | None = None
        if not takes_reference and driver["applied_torque_input"] == "command":
            self.commanded = CommandedTorque(self.model, driver["robot_adds_gravity"])
        need_effort = not takes_reference and self.commanded is None
        kalman = observer.filter is not None
        self.pipeline = ObserverPipeline(
            observer, gate=JointStateGate(need_effort=need_effort,
                                          max_gap_samples=opts["max_joint_state_gap"]),
            health=EkfHealth(opts["nis_window"], opts["nis_false_alarm"], opts["nis_scale"])
            if kalman else None, diagnostics_period=opts["diagnostics_period"] if kalman else 0)
        self.cycles = 0
        self._warm_up(cfg)

        stream = qos.stream_qos(self.mode)
        js_topic, robot_qos = driver["joint_states_topic"], driver_qos(driver["driver_qos"],
                                                                      self.mode)
        if self.commanded is not None:
            self._command_order = CommandOrder(driver["command_joints"],
                                               driver["driver_joint_names"])
            self._cmd_decoder = cdr.Float64MultiArrayDecoder(self._command_order.size)
            raw_subscription(self, Float64MultiArray, driver["command_topic"], self._on_command,
                             robot_qos)
        t_tau, t_wrench = Topics.estimate_torques(self.prefix), Topics.estimate_wrench(self.prefix)
        self._pub_tau = self.create_publisher(JointState, t_tau, stream)
        self._pub_wrench = self.create_publisher(WrenchStamped, t_wrench, stream)
        self.published = {t_tau: 0, t_wrench: 0}
        if kalman:
            self._pub_health = self.create_publisher(DiagnosticStatus, Topics.health(self.prefix),
                                                     qos.LOW_RATE)
            self._pub_diag = self.create_publisher(Float64MultiArray,
                                                   Topics.diagnostics(self.prefix), stream)
            self.published[Topics.diagnostics(self.prefix)] = 0
            self._diag_encoder = cdr.Float64MultiArrayEncoder(3, DIAGNOSTICS_DIMS)
        self.gains: ControllerGains | None = None
        if takes_reference:
            raw_subscription(self, Float64MultiArray, Topics.REFERENCE, self._on_reference,
                             stream)
            self._ref_decoder = cdr.Float64MultiArrayDecoder(3 * N_JOINTS)
            self.gains = ControllerGains(self, opts["controller_node"], observer.set_controller,
                                         lambda: self.scheduler.flush())
        self._sub_js = raw_subscription(self, JointState, js_topic, self._on_joint_state,
                                        robot_qos)
        self.scheduler = StepScheduler(
            self.mode, takes_reference, opts.get("process_on_reference", "never"), self._process,
            ready=lambda: self.gains is None or self.gains.known,
            waiting=reader(self._sub_js), resubmit=self._on_joint_state)
        self._js_decoder = MappedJointStateDecoder(js_topic, driver["driver_joint_names"],
                                                   need_effort=need_effort)
        self._tau_encoder = cdr.JointStateEncoder(JOINT_NAMES)
        self._wrench_encoder = cdr.WrenchStampedEncoder(BASE_FRAME)
        self._reporter = Reporter(self)
        self._reporter.counter(self.pipeline.faults)
        self._reporter.watch(lambda: self.scheduler.deferred, lambda _, on: (
            "info", "the controller shares this executor: each joint state is processed when its "
            "reference arrives (process_on_reference 'auto')") if on else None)

    def _warm_up(self, cfg) -> None:
        """A few samples through a throwaway pipeline, before the loop: numba loads (or
        compiles) each kernel at its first call, 0.2-0.5 s in all, which must not fall in the
        first cycles of the loop (in realtime mode the plant would hold an old command for
        hundreds of cycles)."""
        q, z = np.array(Q_READY), np.zeros(N_JOINTS)
        warm = ObserverPipeline(make_observer(self.kind, cfg, DT, model=self.model))
        for _ in range(3):
            warm.step(q, z, z, np.concatenate((z, q, z)))

    # --- inputs ---------------------------------------------------------------------------
    def _on_reference(self, data: bytes) -> None:
        try:
            u = self._ref_decoder.decode(data)
            if u.size != 3 * N_JOINTS:
                raise ValueError(f"{u.size} values (expected {3 * N_JOINTS})")
            if not np.isfinite(u).all():
                raise ValueError("not finite")
        except ValueError as e:
            self.pipeline.faults.count("reference", f"reference refused: {e}")
            return
        self.scheduler.reference(u.copy())

    def _on_command(self, data: bytes) -> None:
        """The controller's command as published: the applied torque of the next joint state."""
        try:
            tau = self._command_order.from_command(self._cmd_decoder.decode(data))
            if not np.isfinite(tau).all():
                raise ValueError("not finite")
        except ValueError as e:
            self.pipeline.faults.count("command", f"command refused as the applied torque: {e}")
            return
        self.commanded.command(tau)

    def _on_joint_state(self, data: bytes) -> None:
        if not self.scheduler.decided:
            self._decide()
        sample = self.pipeline.admit_message(self._js_decoder, data)
        if sample is None:
            return
        if self.commanded is not None:
            if not self.commanded.received:
                return  # the applied torque is known from the first command on
            stamp_ns, q, qd, _, after_gap = sample
            sample = (stamp_ns, q, qd, self.commanded.applied(q), after_gap)
        self.scheduler.joint_state(sample)

    def _decide(self) -> None:
        """process_on_reference 'auto': on when the controller node is on this node's executor."""
        ex, controller = self.executor, self.gains.controller_node if self.gains else ""
        local = None if ex is None else [n.get_fully_qualified_name() for n in ex.get_nodes()]
        self.scheduler.decide(local, controller)

    # --- one step -------------------------------------------------------------------------
    def _process(self, sample, reference: np.ndarray | None) -> None:
        """Apply what changed at this cycle boundary (parameters, the controller's gains now in
        its commands), step the pipeline, publish."""
        stamp_ns = sample[0]
        observer = self.pipeline.observer
        settings = self.params.take_pending()
        if settings is not None:
            observer.set_config(settings.core)
        gains = None if self.gains is None else self.gains.take(stamp_ns)
        if gains is not None:
            observer.set_pid_gains(*gains)
        est = self.pipeline.process(sample, reference)
        self.cycles += 1
        # The wrench first: the controller waits for it, the torques are for the record.
        h = est.wrench
        self._pub_wrench.publish(self._wrench_encoder.encode(stamp_ns, h[:3], h[3:]))
        self._pub_tau.publish(self._tau_encoder.encode(stamp_ns, None, None, est.tau_ext))
        published = self.published
        published[Topics.estimate_torques(self.prefix)] += 1
        published[Topics.estimate_wrench(self.prefix)] += 1
        if est.diagnostics is not None:
            self._pub_diag.publish(self._diag_encoder.encode(est.diagnostics))
            published[Topics.diagnostics(self.prefix)] += 1
        if est.health is not None:
            self._publish_health(est.health, stamp_ns)

    def _publish_health(self, reason: str, stamp_ns: int) -> None:
        """One DiagnosticStatus on the health topic per recovery of the filter."""
        h = self.pipeline.health
        status = DiagnosticStatus(level=DiagnosticStatus.WARN, name=self.get_name(),
                                  message=reason, hardware_id=self.prefix)
        status.values = [KeyValue(key="stamp_ns", value=str(stamp_ns)),
                         KeyValue(key="divergences", value=str(h.divergences)),
                         KeyValue(key="repairs", value=str(h.repairs)),
                         KeyValue(key="resets", value=str(h.resets))]
        self._pub_health.publish(status)


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=tuple(SECTION.values()))
    return run(lambda: [ObserverNode()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
