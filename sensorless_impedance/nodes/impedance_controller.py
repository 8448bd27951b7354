"""``impedance_controller``: the sensorless impedance controller (core.controller) as a node.

Subscribes /joint_states, the external wrench estimate (parameter ``wrench_topic``, default the
EKF's /ekf_observer/external_wrench_in_base_frame; '' for none) and
/impedance_controller/equilibrium_pose (geometry_msgs/PoseStamped in the base frame: moves the
equilibrium x^d; a quaternion that is not of unit norm, or another frame, is refused with a
logged reason). Publishes, for each joint state k and stamped with its header.stamp where the
type has one:

- /effort_command (std_msgs/Float64MultiArray, 7 joint torques [Nm]);
- /impedance_controller/reference (Float64MultiArray, 21 values [qd_d; q_d; int q_d], the EKF's
  input);
- /impedance_controller/current_pose (PoseStamped, the TCP pose of the measured q, base frame).

Command k is computed from joint state k and the wrench estimate of sample k-1 (stamped with
the previous joint state's stamp; zero for the first sample): a joint state waits until that
estimate has arrived, as core.runner orders it (lockstep). In realtime mode nothing waits: a
joint state is processed at once with the newest estimate stamped at or before the previous one.
Gains change at a cycle boundary, through the parameters: a change accepted while the node's
clock (the plant's, with use_sim_time) reads t applies from the first joint state stamped after t;
t is the stamp of the /parameter_events message, from which the EKF aligns its model.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.core import kernels
from sensorless_impedance.formats import cdr
from sensorless_impedance.core.config_file import node_specs
from sensorless_impedance.core.controller import ImpedanceController
from sensorless_impedance.core.conventions import (
    BASE_FRAME,
    DT,
    JOINT_NAMES,
    N_JOINTS,
    Q_READY,
    Topics,
)
from sensorless_impedance.core.position_controller import check_pid_stability
from sensorless_impedance.core.stability import (
    LoopGains,
    WorkspaceSampler,
    check_equilibrium,
    check_loop,
    observer_for_wrench_topic,
)
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.safety import (
    EquilibriumLimiter,
    JointStateGate,
    WrenchGate,
    WrenchRateLimiter,
    limit_wrench,
)
from sensorless_impedance.core.rotations import matrix_from_quaternion_xyzw

from . import qos
from .parameters import ParameterSet, Settings
from .runtime import FastLogger, Throttle, TimingLog, parse_args, run

NODE = "impedance_controller"
_STALE_CHECK_S = 0.01  # period of the stale joint state check, on the node's clock [s]


def check_impedance_stability(settings: Settings, dt: float = DT) -> None:
    """Refuse impedance gains whose discretisation is unstable.

    The impedance law integrates M xdd + D xd + K x = h per axis with semi-implicit Euler at dt;
    with d = D/M [1/s] and k = K/M [1/s^2] its update is stable iff dt d < 2 and
    dt^2 k + 2 dt d < 4 (Jury's conditions on its characteristic polynomial).

    Each joint's PID loop (kp, kd, ki, inertia-shaped as :func:`~.position_controller.clik_pid`
    computes it) must be stable with its commands on time and one sample late
    (:func:`~.position_controller.check_pid_stability`). The whole loop at the arm's current
    configuration is checked by the node (:meth:`ImpedanceControllerNode._check_settings`).

    Raises:
        ValueError: naming the axis (or the joint) and the gains.
    """
    c = settings.core
    check_pid_stability(c.kp, c.kd, c.ki, dt)
    d = c.damping / c.mass
    k = c.stiffness / c.mass
    for i in range(6):
        if not (dt * d[i] < 2.0 and dt * dt * k[i] + 2.0 * dt * d[i] < 4.0):
            raise ValueError(
                f"impedance axis {i}: mass {c.mass[i]:g}, stiffness {c.stiffness[i]:g}, damping "
                f"ratio {c.damping_ratio[i]:g} make the {1 / dt:g} Hz impedance update unstable "
                "(need dt D/M < 2 and dt^2 K/M + 2 dt D/M < 4)")


class ImpedanceControllerNode(Node):
    def __init__(self, node_name: str = NODE, **kwargs):
        super().__init__(node_name, **kwargs)
        #: The node's logger without rclpy's per-call frame inspection (runtime.FastLogger).
        self.log = FastLogger(self.get_logger())
        #: Last valid measured q (7,) [rad] (None before one): where the loop is checked.
        self.q_now: np.ndarray | None = None
        self.params = ParameterSet(self, node_specs(NODE), group="controller",
                                   check=self._check_settings)
        settings = self.params.active
        self.mode = settings.node["mode"]
        self.wrench_topic = settings.node["wrench_topic"]
        cfg = settings.core
        self.model = RobotModel(armature=cfg.armature)
        self.controller = ImpedanceController(self.model, cfg, DT)
        self._warm_up(cfg)
        #: The regular workspace's checks for equilibrium moves (collision model loaded once).
        self._workspace = WorkspaceSampler(self.model)
        #: Whether compliance is reduced near a singularity (core.controller.WrenchConditioner).
        self.compliance_reduced = False
        self._pub_status = self.create_publisher(DiagnosticStatus, Topics.CONTROLLER_STATUS,
                                                 qos.LOW_RATE)
        self.create_timer(1.0, self._status_tick)

        stream = qos.stream_qos(self.mode)
        self._pub_cmd = self.create_publisher(Float64MultiArray, Topics.EFFORT_COMMAND, stream)
        self._pub_ref = self.create_publisher(Float64MultiArray, Topics.REFERENCE, stream)
        self._pub_pose = self.create_publisher(PoseStamped, Topics.CURRENT_POSE, stream)
        # The 1 kHz streams travel as CDR bytes (raw=True, and bytes published): rclpy's
        # conversion between its message objects and C structs costs 10-30 us per message here.
        self.create_subscription(JointState, Topics.JOINT_STATES, self._on_joint_state, stream,
                                 raw=True)
        if self.wrench_topic:
            self.create_subscription(WrenchStamped, self.wrench_topic, self._on_wrench, stream,
                                     raw=True)
        self.create_subscription(PoseStamped, Topics.EQUILIBRIUM_POSE, self._on_equilibrium,
                                 qos.LOW_RATE)

        self._js_decoder = cdr.JointStateDecoder(JOINT_NAMES)
        self._wrench_decoder = cdr.WrenchStampedDecoder(BASE_FRAME)
        self._cmd_encoder = cdr.Float64MultiArrayEncoder(N_JOINTS)
        self._ref_encoder = cdr.Float64MultiArrayEncoder(3 * N_JOINTS)
        self._pose_encoder = cdr.PoseStampedEncoder(BASE_FRAME)
        self._quat = np.zeros(4)
        #: Log throttles (one line per second at most from the 1 kHz path).
        self._say_refused = Throttle()
        self._say_dropped = Throttle()
        self._say_limited = Throttle()
        self._say_rate = Throttle()
        #: Wrench estimates that did not decode (malformed), and why the last one did not.
        self.malformed_wrenches = 0
        self.last_wrench_fault = ""
        # Recent wrench estimates (stamp [ns], h (6,) [N, Nm]), oldest first: the one of the
        # previous sample may arrive after the EKF has already sent the next one.
        self._wrenches: deque[tuple[int, np.ndarray]] = deque(maxlen=16)
        self._zero = np.zeros(6)
        self._pending_js: tuple[int, np.ndarray, np.ndarray] | None = None
        self._prev_stamp_ns: int | None = None  # stamp of the joint state processed last
        self._pending_equilibrium = None
        #: Joint states processed; equilibrium poses refused, with the last reason.
        self.cycles = 0
        #: Stamp [ns] of the first joint state the last parameter change was applied to.
        self.config_applied_at_ns: int | None = None
        self.refused_poses = 0
        self.last_refusal = ""
        #: Checks of the joint states and of the wrench estimate (core.safety).
        self.gate = JointStateGate(max_gap_samples=settings.node["max_joint_state_gap"])
        opts = settings.node
        self.wrench_gate = WrenchGate(opts["stale_wrench_samples"], opts["wrench_ramp_time"])
        #: Why the controller is not commanding ('' while it is).
        self.stop_reason = ""
        # Last valid joint state: its stamp and the wall clock (time.time_ns, the ROS system
        # clock) when it came; the stale check compares the node's clock with the first under
        # sim time (/clock follows the stamps), with the second otherwise. (Reading the node's
        # clock per sample costs ~30 us.)
        self._last_js: tuple[int, int] | None = None
        self._stale_ns = int(round(opts["stale_joint_state_samples"] * DT * 1e9))
        self.create_timer(_STALE_CHECK_S, self._check_stale)
        self.limiter = EquilibriumLimiter(
            opts["max_equilibrium_step"], opts["max_equilibrium_rotation"],
            opts["equilibrium_policy"], opts["equilibrium_speed"],
            opts["equilibrium_angular_speed"])
        #: Samples whose wrench estimate was above ``max_wrench_force`` (scaled down), and why.
        self.wrench_limited = 0
        self.wrench_limit_reason: str | None = None
        #: The bound on the wrench's rate of change (after the force limit); its counts.
        self.wrench_rate_limiter = WrenchRateLimiter(opts["max_wrench_force_rate"],
                                                     opts["max_wrench_torque_rate"])
        self.published = {Topics.EFFORT_COMMAND: 0, Topics.REFERENCE: 0, Topics.CURRENT_POSE: 0}
        #: Per-cycle times for the graph benchmark (None without ``stats_file``), keyed by stamp.
        self.timing = TimingLog(settings.node["stats_file"],
                                ("js_recv", "cmd_pub", "wrench_recv")) \
            if settings.node["stats_file"] else None

    def _loop_gains(self, settings: Settings) -> LoopGains:
        return LoopGains(controller=settings.core,
                         observer=observer_for_wrench_topic(settings.node["wrench_topic"]))

    def _check_settings(self, settings: Settings) -> None:
        """A candidate gain set: each joint's PID and the impedance update
        (:func:`check_impedance_stability`), then the whole linearised loop at the arm's current
        configuration (core.stability.check_loop, once a joint state has come; the observer's
        default covariances). Costs ~20-50 ms of this node's executor (three eigenvalue
        computations of the ~120-state loop)."""
        check_impedance_stability(settings)
        if self.q_now is not None:
            reason = check_loop(self.q_now, self._loop_gains(settings), self.model)
            if reason is not None:
                raise ValueError(reason)

    def _warm_up(self, cfg) -> None:
        """Two steps of a throwaway controller and the pose encoding, before the loop: numba
        loads (or compiles) each kernel at its first call, 0.2-0.5 s in all, which must not fall
        in the first cycles of the loop (in realtime mode the plant would hold an old command
        for hundreds of cycles)."""
        q, z = np.array(Q_READY), np.zeros(N_JOINTS)
        c = ImpedanceController(self.model, cfg, DT)
        c.reset(q)
        for _ in range(2):
            c.step(q, z, np.zeros(6))
        kernels.quaternion_xyzw(c.position.R_meas, np.zeros(4))

    # --- inputs ---------------------------------------------------------------------------
    def _on_wrench(self, data: bytes) -> None:
        try:
            msg = self._wrench_decoder.decode(data)
        except ValueError as e:  # the WrenchGate sees no new estimate: stale -> position hold
            self.malformed_wrenches += 1
            self.last_wrench_fault = str(e)
            if self._say_refused():
                self.log.warning(f"wrench estimate refused ({self.malformed_wrenches} "
                                 f"so far): {e}")
            return
        if self.timing is not None:
            self.timing.add("wrench_recv", msg.stamp_ns)
        self._wrenches.append((msg.stamp_ns, np.concatenate((msg.force, msg.torque))))
        self._try_process()

    def _wrench_for(self, stamp_ns: int) -> np.ndarray:
        """The wrench for the impedance law at ``stamp_ns``: the newest estimate stamped at or
        before it, through the WrenchGate (zero while missing, stale or invalid, then ramped)."""
        newest = next(((s, h) for s, h in reversed(self._wrenches) if s <= stamp_ns),
                      (None, None))
        was = self.wrench_gate.fallback
        h = self.wrench_gate(newest[1], newest[0], stamp_ns)
        if self.wrench_gate.fallback and not was:
            self.log.warning(f"{self.wrench_gate.reason}: zero wrench (stiff position "
                             "hold) until valid estimates are back")
        elif was and not self.wrench_gate.fallback:
            self.log.info("wrench estimate back: compliant again")
        return h

    def _check_stale(self) -> None:
        """On the node's clock (the plant's /clock with use_sim_time): no valid joint state
        received for ``stale_joint_state_samples`` samples -> say that (and why) no command is
        sent."""
        if self._last_js is None or self.stop_reason:
            return
        clock = self.get_clock()
        last = self._last_js[0] if clock.ros_time_is_active else self._last_js[1]
        age = clock.now().nanoseconds - last
        if age > self._stale_ns:
            self.stop_reason = (f"no valid joint state for {age * 1e-6:g} ms: not commanding "
                                "(commands resume with the next valid joint state)")
            self.log.error(self.stop_reason)

    def _on_joint_state(self, data: bytes) -> None:
        sample = self.gate.check_message(self._js_decoder, data)
        if sample is None:
            if self._say_refused():
                self.log.warning(self.gate.refusal())
            return
        stamp_ns = self.gate.last_stamp_ns
        if self.timing is not None:
            self.timing.add("js_recv", stamp_ns)
        self._last_js = (stamp_ns, time.time_ns())
        self.q_now = sample[0]
        if self.stop_reason:
            self.log.info("joint states are back: commanding again")
            self.stop_reason = ""
        if self._pending_js is not None and self.mode == "lockstep" and self._say_dropped():
            self.log.warning("joint state received before the previous one was "
                             "processed: dropping the older")
        self._pending_js = (stamp_ns, sample[0], sample[1])
        self._try_process()

    def _refuse_pose(self, reason: str) -> None:
        self.refused_poses += 1
        self.last_refusal = reason
        self.log.warning(f"equilibrium_pose refused: {reason}")

    def _on_equilibrium(self, msg: PoseStamped) -> None:
        if msg.header.frame_id not in ("", BASE_FRAME):
            self._refuse_pose(f"frame {msg.header.frame_id!r} is not {BASE_FRAME!r}")
            return
        p, o = msg.pose.position, msg.pose.orientation
        position = np.array([p.x, p.y, p.z])
        if not np.all(np.isfinite(position)):
            self._refuse_pose(f"position {position.tolist()} is not finite")
            return
        try:
            R = matrix_from_quaternion_xyzw(np.array([o.x, o.y, o.z, o.w]))
        except ValueError as e:
            self._refuse_pose(str(e))
            return
        self._pending_equilibrium = (position, R)
        self.log.info(f"equilibrium target p = {position.round(4).tolist()} m")

    # --- the loop -------------------------------------------------------------------------
    def _try_process(self) -> None:
        msg = self._pending_js
        if msg is None:
            return
        if (self.wrench_topic and self._prev_stamp_ns is not None
                and (not self._wrenches or self._wrenches[-1][0] < self._prev_stamp_ns)
                and self.mode == "lockstep"):
            return  # the estimate of the previous sample is not in yet
        self._pending_js = None
        self._process(msg)

    def _process(self, sample) -> None:
        stamp_ns, q, qd = sample  # validated, in URDF order (JointStateGate)
        # A change applies from the first joint state stamped after the (simulated) time it was
        # accepted at, which /parameter_events announces: so the EKF knows the sample too.
        accepted = self.params.pending_accepted_ns
        if accepted is not None and (stamp_ns > accepted
                                     or not self.get_clock().ros_time_is_active):
            self.controller.set_config(self.params.take_pending().core)
            self.config_applied_at_ns = stamp_ns
        first = self._prev_stamp_ns is None
        if first:
            self.controller.reset(q)
        if self._pending_equilibrium is not None:
            p_d, R_d = self._pending_equilibrium
            self._pending_equilibrium = None
            imp = self.controller.impedance
            # Where the arm would settle must keep the loop's margin (~20-60 ms, once a move).
            why = check_equilibrium(self.model, q, p_d, R_d, self._loop_gains(self.params.active),
                                    self._workspace)
            reason = (f"no margin there: {why}" if why is not None
                      else self.limiter.request(imp.p_d, imp.R_d, p_d, R_d))
            if reason is not None:
                self._refuse_pose(reason)
        if self.limiter.approaching:
            imp = self.controller.impedance
            self.controller.set_equilibrium(*self.limiter.next(imp.p_d, imp.R_d))
        h = (self._zero if first or not self.wrench_topic
             else self._wrench_for(self._prev_stamp_ns))
        h, self.wrench_limit_reason = limit_wrench(h, self.params.active.node["max_wrench_force"])
        if self.wrench_limit_reason is not None:
            self.wrench_limited += 1
            if self._say_limited():
                self.log.warning(self.wrench_limit_reason)
        rate = self.wrench_rate_limiter
        episodes = rate.episodes
        h, reason = rate(h)
        # Logged at the start of an episode, at most once a second (counted in
        # rate.limited_samples and rate.episodes).
        if rate.episodes != episodes and self._say_rate():
            self.log.warning(f"{reason} (episode {rate.episodes})")
        tau = self.controller.step(q, qd, h)
        if self.controller.conditioner.reduced != self.compliance_reduced:
            self.compliance_reduced = not self.compliance_reduced
            self._publish_status(log=True)
        self._prev_stamp_ns = stamp_ns
        self.cycles += 1

        command = self._cmd_encoder.encode(tau)
        if self.timing is not None:
            # Before the call: the plant (another process, a higher priority) may receive the
            # command and log it before publish() returns here (measured: up to 2.8 ms later,
            # the controller preempted), and a receipt must not precede its publication.
            self.timing.add("cmd_pub", stamp_ns)
        self._pub_cmd.publish(command)
        self.published[Topics.EFFORT_COMMAND] += 1
        pc = self.controller.position
        ref = self._ref_encoder.encode(pc.ref)
        pose = self._pose_encoder.encode(stamp_ns, pc.p_meas,
                                         kernels.quaternion_xyzw(pc.R_meas, self._quat))
        executor = self.executor
        if self.mode == "realtime" and executor is not None:
            # The command first: in one process (bringup) the plant's command callback, queued
            # by the command, then runs before these two publications (~50 us each here with
            # the recorder subscribed); the executor runs them at its next turn, long before
            # the next joint state.
            executor.create_task(self._publish_records, ref, pose)
        else:
            self._publish_records(ref, pose)

    def _status_tick(self) -> None:
        if self.compliance_reduced:
            self._publish_status(log=False)

    def _publish_status(self, log: bool) -> None:
        """The compliance status on /impedance_controller/status (and the log at a change)."""
        cond = self.controller.conditioner
        if self.compliance_reduced:
            text, level = cond.status(), DiagnosticStatus.WARN
        else:
            text, level = "full compliance", DiagnosticStatus.OK
        if log:
            (self.log.warning if self.compliance_reduced else self.log.info)(text)
        self._pub_status.publish(DiagnosticStatus(
            level=level, name=self.get_name(), message=text,
            values=[KeyValue(key="sigma_min", value=f"{cond.sigma_min:.6g}"),
                    KeyValue(key="wrench_sigma_threshold", value=f"{cond.sigma_threshold:g}")]))

    def _publish_records(self, ref: bytes, pose: bytes) -> None:
        """The reference (the EKF's input) and the TCP pose of the cycle just commanded."""
        self._pub_ref.publish(ref)
        self._pub_pose.publish(pose)
        self.published[Topics.REFERENCE] += 1
        self.published[Topics.CURRENT_POSE] += 1

    def destroy_node(self) -> None:
        if self.timing is not None:
            self.timing.save()
            self.timing = None
        super().destroy_node()


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=(NODE,))
    return run(lambda: [ImpedanceControllerNode()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
