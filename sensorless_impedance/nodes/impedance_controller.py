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

import array
from collections import deque

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.core.config_file import node_specs
from sensorless_impedance.core.controller import ImpedanceController
from sensorless_impedance.core.conventions import BASE_FRAME, DT, Topics
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.safety import (
    EquilibriumLimiter,
    JointStateGate,
    WrenchGate,
    limit_wrench,
)
from sensorless_impedance.core.rotations import (
    matrix_from_quaternion_xyzw,
    quaternion_xyzw_from_matrix,
)

from . import qos
from .parameters import ParameterSet, Settings
from .runtime import TimingLog, parse_args, run, set_stamp, stamp_to_ns

NODE = "impedance_controller"
_STALE_CHECK_S = 0.01  # period of the stale joint state check, on the node's clock [s]


def check_impedance_stability(settings: Settings, dt: float = DT) -> None:
    """Refuse impedance gains whose discretisation is unstable.

    The impedance law integrates M xdd + D xd + K x = h per axis with semi-implicit Euler at dt;
    with d = D/M [1/s] and k = K/M [1/s^2] its update is stable iff dt d < 2 and
    dt^2 k + 2 dt d < 4 (Jury's conditions on its characteristic polynomial).

    Raises:
        ValueError: naming the axis and the gains.
    """
    c = settings.core
    d = c.damping / c.mass
    k = c.stiffness / c.mass
    for i in range(6):
        if not (dt * d[i] < 2.0 and dt * dt * k[i] + 2.0 * dt * d[i] < 4.0):
            raise ValueError(
                f"impedance axis {i}: mass {c.mass[i]:g}, stiffness {c.stiffness[i]:g}, damping "
                f"ratio {c.damping_ratio[i]:g} make the {1 / dt:g} Hz impedance update unstable "
                "(need dt D/M < 2 and dt^2 K/M + 2 dt D/M < 4)")


def _f64(values: np.ndarray) -> array.array:
    return array.array("d", np.ascontiguousarray(values, dtype=float).tobytes())


class ImpedanceControllerNode(Node):
    def __init__(self, node_name: str = NODE, **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = ParameterSet(self, node_specs(NODE), group="controller",
                                   check=check_impedance_stability)
        settings = self.params.active
        self.mode = settings.node["mode"]
        self.wrench_topic = settings.node["wrench_topic"]
        cfg = settings.core
        self.model = RobotModel(armature=cfg.armature)
        self.controller = ImpedanceController(self.model, cfg, DT)

        stream = qos.stream_qos(self.mode)
        self._pub_cmd = self.create_publisher(Float64MultiArray, Topics.EFFORT_COMMAND, stream)
        self._pub_ref = self.create_publisher(Float64MultiArray, Topics.REFERENCE, stream)
        self._pub_pose = self.create_publisher(PoseStamped, Topics.CURRENT_POSE, stream)
        self.create_subscription(JointState, Topics.JOINT_STATES, self._on_joint_state, stream)
        if self.wrench_topic:
            self.create_subscription(WrenchStamped, self.wrench_topic, self._on_wrench, stream)
        self.create_subscription(PoseStamped, Topics.EQUILIBRIUM_POSE, self._on_equilibrium,
                                 qos.LOW_RATE)

        self._cmd_msg = Float64MultiArray()
        self._ref_msg = Float64MultiArray()
        self._pose_msg = PoseStamped()
        self._pose_msg.header.frame_id = BASE_FRAME
        # Recent wrench estimates (stamp [ns], h (6,) [N, Nm]), oldest first: the one of the
        # previous sample may arrive after the EKF has already sent the next one.
        self._wrenches: deque[tuple[int, np.ndarray]] = deque(maxlen=16)
        self._zero = np.zeros(6)
        self._pending_js: JointState | None = None
        self._prev_stamp_ns: int | None = None  # stamp of the joint state processed last
        self._pending_equilibrium = None
        #: Joint states processed; equilibrium poses refused, with the last reason.
        self.cycles = 0
        #: Stamp [ns] of the first joint state the last parameter change was applied to.
        self.config_applied_at_ns: int | None = None
        self.refused_poses = 0
        self.last_refusal = ""
        #: Checks of the joint states and of the wrench estimate (core.safety).
        self.gate = JointStateGate()
        opts = settings.node
        self.wrench_gate = WrenchGate(opts["stale_wrench_samples"], opts["wrench_ramp_time"])
        #: Why the controller is not commanding ('' while it is).
        self.stop_reason = ""
        self._last_js_ns: int | None = None
        self._stale_ns = int(round(opts["stale_joint_state_samples"] * DT * 1e9))
        self.create_timer(_STALE_CHECK_S, self._check_stale)
        self.limiter = EquilibriumLimiter(
            opts["max_equilibrium_step"], opts["max_equilibrium_rotation"],
            opts["equilibrium_policy"], opts["equilibrium_speed"],
            opts["equilibrium_angular_speed"])
        #: Samples whose wrench estimate was above ``max_wrench_force`` (scaled down), and why.
        self.wrench_limited = 0
        self.wrench_limit_reason: str | None = None
        self.published = {Topics.EFFORT_COMMAND: 0, Topics.REFERENCE: 0, Topics.CURRENT_POSE: 0}
        #: Per-cycle times for the graph benchmark (None without ``stats_file``), keyed by stamp.
        self.timing = TimingLog(settings.node["stats_file"],
                                ("js_recv", "cmd_pub", "wrench_recv")) \
            if settings.node["stats_file"] else None

    # --- inputs ---------------------------------------------------------------------------
    def _on_wrench(self, msg: WrenchStamped) -> None:
        if self.timing is not None:
            self.timing.add("wrench_recv", stamp_to_ns(msg.header.stamp))
        f, m = msg.wrench.force, msg.wrench.torque
        self._wrenches.append((stamp_to_ns(msg.header.stamp),
                               np.array((f.x, f.y, f.z, m.x, m.y, m.z))))
        self._try_process()

    def _wrench_for(self, stamp_ns: int) -> np.ndarray:
        """The wrench for the impedance law at ``stamp_ns``: the newest estimate stamped at or
        before it, through the WrenchGate (zero while missing, stale or invalid, then ramped)."""
        newest = next(((s, h) for s, h in reversed(self._wrenches) if s <= stamp_ns),
                      (None, None))
        was = self.wrench_gate.fallback
        h = self.wrench_gate(newest[1], newest[0], stamp_ns)
        if self.wrench_gate.fallback and not was:
            self.get_logger().warning(f"{self.wrench_gate.reason}: zero wrench (stiff position "
                                      "hold) until valid estimates are back",
                                      throttle_duration_sec=1.0)
        elif was and not self.wrench_gate.fallback:
            self.get_logger().info("wrench estimate back: compliant again",
                                   throttle_duration_sec=1.0)
        return h

    def _check_stale(self) -> None:
        """On the node's clock (the plant's /clock with use_sim_time): no valid joint state
        received for ``stale_joint_state_samples`` samples -> say that (and why) no command is
        sent."""
        last = self._last_js_ns
        if last is None or self.stop_reason:
            return
        age = self.get_clock().now().nanoseconds - last
        if age > self._stale_ns:
            self.stop_reason = (f"no valid joint state for {age * 1e-6:g} ms: not commanding "
                                "(commands resume with the next valid joint state)")
            self.get_logger().error(self.stop_reason)

    def _on_joint_state(self, msg: JointState) -> None:
        if self.timing is not None:
            self.timing.add("js_recv", stamp_to_ns(msg.header.stamp))
        sample = self.gate.check(msg.name, msg.position, msg.velocity, msg.effort,
                                 stamp_to_ns(msg.header.stamp))
        if sample is None:
            self.get_logger().warning(
                f"joint state refused ({sum(self.gate.rejected.values())} so far), keeping the "
                f"last valid state: {self.gate.last_reason}", throttle_duration_sec=1.0)
            return
        self._last_js_ns = self.get_clock().now().nanoseconds  # when it came, on our clock
        if self.stop_reason:
            self.get_logger().info("joint states are back: commanding again")
            self.stop_reason = ""
        msg = (msg, sample[0], sample[1])
        if self._pending_js is not None and self.mode == "lockstep":
            self.get_logger().warning("joint state received before the previous one was "
                                      "processed: dropping the older", throttle_duration_sec=1.0)
        self._pending_js = msg
        self._try_process()

    def _refuse_pose(self, reason: str) -> None:
        self.refused_poses += 1
        self.last_refusal = reason
        self.get_logger().warning(f"equilibrium_pose refused: {reason}")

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
        self.get_logger().info(f"equilibrium target p = {position.round(4).tolist()} m")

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
        msg, q, qd = sample  # validated, in URDF order (JointStateGate)
        stamp_ns = stamp_to_ns(msg.header.stamp)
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
            reason = self.limiter.request(imp.p_d, imp.R_d, p_d, R_d)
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
            self.get_logger().warning(self.wrench_limit_reason, throttle_duration_sec=1.0)
        tau = self.controller.step(q, qd, h)
        self._prev_stamp_ns = stamp_ns
        self.cycles += 1

        self._cmd_msg.data = _f64(tau)
        self._pub_cmd.publish(self._cmd_msg)
        if self.timing is not None:
            self.timing.add("cmd_pub", stamp_ns)
        self._ref_msg.data = _f64(self.controller.reference())
        self._pub_ref.publish(self._ref_msg)
        p, R = self.model.forward_kinematics(q)
        pose = self._pose_msg
        set_stamp(pose.header.stamp, stamp_ns)
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(v) for v in p)
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in quaternion_xyzw_from_matrix(R))
        self._pub_pose.publish(pose)
        for topic in self.published:
            self.published[topic] += 1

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
