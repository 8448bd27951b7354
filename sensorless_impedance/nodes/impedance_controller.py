"""``impedance_controller``: the sensorless impedance controller as a node (transport only).

Subscribes the joint states (``joint_states_topic``, default /joint_states; the model's joints
taken by name, any order, extra joints ignored, with the driver's QoS ``driver_qos``), the
external wrench estimate (parameter ``wrench_topic``, default the EKF's
/ekf_observer/external_wrench_in_base_frame, taken only from the node ``wrench_publisher``
names; '' for none) and
/impedance_controller/equilibrium_pose (geometry_msgs/PoseStamped in the base frame: moves the
equilibrium x^d; a quaternion that is not of unit norm, or another frame, is refused with a
logged reason). Publishes, for each joint state k and stamped with its header.stamp where the
type has one:

- the command on ``command_topic`` (default /effort_command; std_msgs/Float64MultiArray, one
  joint torque [Nm] per ``command_joints`` entry, in that order, as a JointGroupEffortController
  takes it);
- /impedance_controller/reference (Float64MultiArray, 21 values [qd_d; q_d; int q_d], the EKF's
  input);
- /impedance_controller/current_pose (PoseStamped, the TCP pose of the measured q, base frame).

Command k is computed from joint state k and the wrench estimate of sample k-1 (stamped with
the previous joint state's stamp; zero for the first sample); whether a joint state waits for
that estimate (lockstep) or is processed at once with the newest (realtime), and when the
reference and the pose go out after the command, is :class:`.scheduling.CommandScheduler`'s.
Gains change at a cycle boundary, through the parameters: a change accepted while the node's
clock (the plant's, with use_sim_time) reads t applies from the first joint state stamped after t;
t is the stamp of the /parameter_events message, from which the EKF aligns its model.
Faults (refused inputs, limited wrenches, refused poses or gains) are counted by the pipeline and
logged at most once a second, from a wall-clock timer, as are a command topic that no node
subscribes and wrench estimates from a node other than the configured observer (refused). A
driver that restarts (joint states from a new clock origin) restarts the controller at the
measured state.

A lifecycle node (:mod:`.lifecycle`, ``ros2 lifecycle``): ``configure`` builds the model, the
pipeline with the gains and the publishers and subscriptions; it commands only while active
(joint states received while inactive are checked and kept, nothing is published);
``activate`` starts from the measured state (:meth:`ImpedanceControllerNode.activate_node`);
``deactivate``, and SIGINT or SIGTERM, stop the commands: the driver's hold or brake takes over.
``autostart`` (true in config/panda.yaml, simulation) configures and activates it when built.
"""

from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, WrenchStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.core.config_file import node_specs
from sensorless_impedance.core.controller_pipeline import (
    ControllerPipeline,
    PausedInput,
    SafetyOptions,
    WrenchBuffer,
    check_impedance_stability,
    equilibrium_from_pose,
)
from sensorless_impedance.core.conventions import (
    BASE_FRAME,
    DT,
    N_JOINTS,
    Q_READY,
    Topics,
)
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.safety import JointStateGate
from sensorless_impedance.core.stability import (
    LoopGains,
    WorkspaceSampler,
    observer_for_wrench_topic,
)
from sensorless_impedance.formats import cdr

from . import qos
from .controller_status import compliance_status, controller_reporter
from .driver_interface import (
    CommandEncoder,
    CommanderGuard,
    MappedJointStateDecoder,
    UnheardCommands,
    driver_qos,
    read_driver_params,
)
from .lifecycle import ManagedNode
from .parameters import ParameterSet, Settings
from .runtime import parse_args, run
from .scheduling import CommandScheduler
from .streams import StaleWatch, raw_subscription
from .timing import SavesTiming, timing_log

NODE = "impedance_controller"
_STALE_CHECK_S = 0.01  # period of the stale joint state check, on the node's clock [s]


class ImpedanceControllerNode(SavesTiming, ManagedNode):
    """The controller, lifecycle-managed (:mod:`.lifecycle`): parameters declared when built;
    ``configure`` builds the model, the pipeline (gains) and the publishers and subscriptions;
    it commands only while active; ``autostart`` true configures and activates it at once."""

    deactivated_text = ("not commanding (no more commands on its command_topic): the driver's "
                        "hold or brake takes over")

    def __init__(self, node_name: str = NODE, **kwargs):
        super().__init__(node_name, **kwargs)
        self.pipeline: ControllerPipeline | None = None  # built once the parameters are read
        self.params = ParameterSet(self, node_specs(NODE), group="controller",
                                   check=self._check_settings)
        #: The driver's interface (core/joint_map.py DRIVER_SPECS): topics, QoS, joint orders.
        self.driver = read_driver_params(self, NODE)
        self.autostart()

    def configure_node(self) -> None:
        """The model, the pipeline with the gains in force, publishers, subscriptions, timers."""
        opts, cfg, driver = self.params.active.node, self.params.active.core, self.driver
        self.mode = opts["mode"]
        self.wrench_topic = opts["wrench_topic"]
        self.model = RobotModel(armature=cfg.armature)
        gains = LoopGains(controller=cfg, observer=observer_for_wrench_topic(self.wrench_topic))
        #: Safety layer + controller, one call per joint state (core.controller_pipeline).
        self.pipeline = ControllerPipeline(self.model, cfg, SafetyOptions.from_options(opts),
                                           gains, DT, WorkspaceSampler(self.model))
        self.pipeline.warm_up(np.array(Q_READY))
        #: The pipeline's ImpedanceController.
        self.controller = self.pipeline.controller

        stream = qos.stream_qos(self.mode)
        self._pub_status = self.create_publisher(DiagnosticStatus, Topics.CONTROLLER_STATUS,
                                                 qos.LOW_RATE)
        js_topic, robot_qos = driver["joint_states_topic"], driver_qos(driver["driver_qos"],
                                                                      self.mode)
        self.command_topic = driver["command_topic"]
        self._pub_cmd = self.create_publisher(Float64MultiArray, self.command_topic, robot_qos)
        #: The command in the driver's order (command_joints).
        self._cmd_encoder = CommandEncoder(driver["command_joints"], driver["driver_joint_names"])
        self.unheard_commands = UnheardCommands(self._pub_cmd, self.command_topic)
        self._pub_ref = self.create_publisher(Float64MultiArray, Topics.REFERENCE, stream)
        self._pub_pose = self.create_publisher(PoseStamped, Topics.CURRENT_POSE, stream)
        raw_subscription(self, JointState, js_topic, self._on_joint_state, robot_qos)
        #: Wrench estimates taken only from the configured observer's node.
        self.wrench_guard: CommanderGuard | None = None
        if self.wrench_topic:
            self.wrench_guard = CommanderGuard(
                self, self.wrench_topic, driver["wrench_publisher"]
                or "/" + self.wrench_topic.strip("/").split("/")[0], "wrench estimates")
            raw_subscription(self, WrenchStamped, self.wrench_topic, self._on_wrench, stream)
        self.create_subscription(PoseStamped, Topics.EQUILIBRIUM_POSE, self._on_equilibrium,
                                 qos.LOW_RATE)
        self._js_decoder = MappedJointStateDecoder(js_topic, driver["driver_joint_names"])
        self._wrench_decoder = cdr.WrenchStampedDecoder(BASE_FRAME)
        self._ref_encoder = cdr.Float64MultiArrayEncoder(3 * N_JOINTS)
        self._pose_encoder = cdr.PoseStampedEncoder(BASE_FRAME)
        self._wrenches = WrenchBuffer()
        #: When a joint state is processed and its records published (.scheduling).
        self.scheduler = CommandScheduler(
            self.mode, bool(self.wrench_topic), self._process,
            prev_stamp_ns=lambda: self.pipeline.prev_stamp_ns,
            newest_estimate_ns=lambda: self._wrenches.newest_stamp_ns,
            dropped=lambda: self.pipeline.faults.count(
                "joint_state_dropped",
                "joint state received before the previous one was processed: dropping the older"),
            executor=lambda: self.executor, publish_records=self._publish_records)
        #: The joint states received while inactive, for the activation.
        self.paused = PausedInput(DT)
        #: Stamp [ns] of the first joint state the last parameter change was applied to.
        self.config_applied_at_ns: int | None = None
        #: Checks of the joint states (core.safety).
        self.gate = JointStateGate(max_gap_samples=opts["max_joint_state_gap"])
        #: Says why no command is sent once valid joint states stopped coming.
        self.stale = StaleWatch(self, int(round(opts["stale_joint_state_samples"] * DT * 1e9)),
                                _STALE_CHECK_S)
        self.published = {self.command_topic: 0, Topics.REFERENCE: 0, Topics.CURRENT_POSE: 0}
        self._reporter = controller_reporter(self)
        self._reporter.every_report(self._status_tick)  # the status, once a second
        #: Per-cycle times for the graph benchmark (None without ``stats_file``), keyed by stamp.
        self.timing = timing_log(opts["stats_file"], ("js_recv", "cmd_pub", "wrench_recv"))

    def activate_node(self) -> None:
        """Start from the measured state (:meth:`.ControllerPipeline.activate`: the first
        command holds the arm where it is; the PID integrals consistent with the EKF's int q)."""
        self._held = self.pipeline.activate(self.paused, steps_held=self.mode == "lockstep")
        self.get_logger().info("active: commanding from the measured state (holding the arm "
                               "where it is)")

    def activated(self) -> None:
        """Lockstep: the plant waits for the command of the joint state it published last, which
        came while the node was inactive: process that one now."""
        held, self._held = self._held, None
        if held is not None and self.mode == "lockstep":
            self.scheduler.joint_state(*held)

    def _check_settings(self, settings: Settings) -> None:
        """A candidate gain set: the pipeline's checks (each joint's PID, the impedance update,
        the whole loop at the arm's current configuration); before the pipeline exists, at
        start-up, those that need no configuration."""
        if self.pipeline is None:
            check_impedance_stability(settings.core)
            return
        reason = self.pipeline.check_config(settings.core)
        if reason is not None:
            raise ValueError(reason)

    # --- inputs ---------------------------------------------------------------------------
    def _on_wrench(self, data: bytes) -> None:
        if not self.wrench_guard.accept():
            return  # another node's estimate: counted, reported once a second
        try:
            msg = self._wrench_decoder.decode(data)
        except ValueError as e:  # the WrenchGate sees no new estimate: stale -> position hold
            self.pipeline.faults.count("wrench_malformed", f"wrench estimate refused: {e}")
            return
        if self.timing is not None:
            self.timing.add("wrench_recv", msg.stamp_ns)
        self._wrenches.add(msg.stamp_ns, msg.force, msg.torque)
        self.scheduler.estimate()

    @property
    def stop_reason(self) -> str:
        """Why the controller is not commanding ('' while it is)."""
        return self.stale.stop_reason

    def _on_joint_state(self, data: bytes) -> None:
        sample = self.gate.check_message(self._js_decoder, data)
        if sample is None:
            if self.gate.last_kind == "new_origin":  # the driver restarted: start afresh
                self.pipeline.restart()
                self._wrenches = WrenchBuffer()
            return  # counted in gate.rejected, reported by _report
        stamp_ns = self.gate.last_stamp_ns
        if self.timing is not None:
            self.timing.add("js_recv", stamp_ns)
        self.stale.received(stamp_ns)
        if not self.active:  # kept for activation (lockstep: the plant waits for its command)
            self.paused.add(stamp_ns, sample[0], sample[1])
            return
        self.scheduler.joint_state(stamp_ns, sample[0], sample[1])

    def _on_equilibrium(self, msg: PoseStamped) -> None:
        if not self.active:  # activation starts at the measured pose
            self.pipeline.refuse_equilibrium("not active: an equilibrium pose is taken only "
                                             "while commanding")
            return
        p, o = msg.pose.position, msg.pose.orientation
        try:
            position, R = equilibrium_from_pose(msg.header.frame_id, (p.x, p.y, p.z),
                                                (o.x, o.y, o.z, o.w))
        except ValueError as e:
            self.pipeline.refuse_equilibrium(str(e))
            return
        self.pipeline.request_equilibrium(position, R)
        self.get_logger().info(f"equilibrium target p = {position.round(4).tolist()} m")

    # --- the loop -------------------------------------------------------------------------
    def _process(self, stamp_ns: int, q: np.ndarray, qd: np.ndarray) -> None:
        if not self.active:
            return  # commands only while active (lifecycle)
        pipeline, settings = self.pipeline, self.params.take_due(stamp_ns)
        if settings is not None:  # so the EKF knows the sample too (ParameterSet.take_due)
            pipeline.set_config(settings.core, settings.node["max_wrench_force"])
            self.config_applied_at_ns = stamp_ns
        prev = pipeline.prev_stamp_ns  # the newest estimate stamped at or before it
        h, h_stamp_ns = (None, None) if prev is None else self._wrenches.newest_at(prev)
        tau = pipeline.step(stamp_ns, q, qd, h, h_stamp_ns)
        if pipeline.compliance_changed:
            self._publish_status()
        command = self._cmd_encoder.encode(tau)
        if self.timing is not None:
            # Before the call: the plant (another process, a higher priority) may receive the
            # command and log it before publish() returns (when the controller is
            # preempted), and a receipt must not precede its publication.
            self.timing.add("cmd_pub", stamp_ns)
        self._pub_cmd.publish(command)
        self.published[self.command_topic] += 1
        self.scheduler.records(self._ref_encoder.encode(pipeline.reference),
                               self._pose_encoder.encode(stamp_ns, *pipeline.tcp_pose()))

    def _publish_records(self, ref: bytes, pose: bytes) -> None:
        """The reference (the EKF's input) and the TCP pose of the cycle just commanded."""
        if not self.active:
            return  # deactivated since the command
        self._pub_ref.publish(ref)
        self._pub_pose.publish(pose)
        self.published[Topics.REFERENCE] += 1
        self.published[Topics.CURRENT_POSE] += 1

    # --- status and reports (low rate): .controller_status ----------------------------------
    def _status_tick(self) -> None:
        if self.pipeline.compliance_reduced:
            self._publish_status()

    def _publish_status(self) -> None:
        self._pub_status.publish(compliance_status(self.get_name(), self.pipeline))


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=(NODE,))
    return run(lambda: [ImpedanceControllerNode()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
