"""``franka_standin``: the MuJoCo Panda behind a franka_ros2 driver's interface, for dry runs of
the nodes with a robot profile (config/franka_ros2.yaml) and for tests.

What a Franka under ros2_control offers, and nothing else:

- /joint_states (sensor_msgs/JointState) as joint_state_broadcaster publishes it: the names of
  ``joint_state_names`` in that order (the finger joints first, then the arm's: not the URDF's
  order; the fingers at 0), position q [rad], velocity qd [rad/s], effort = the measured
  link-side torque [Nm] (the command after Franka's limits plus the gravity the robot adds),
  stamped as a robot's clock runs, with its cycles: the wall clock at the start plus k dt for
  sample k (no /clock), RELIABLE, VOLATILE, keep-last 10;
- ``command_topic`` (default /effort_controller/commands; std_msgs/Float64MultiArray, one torque
  [Nm] per ``command_joints`` entry in that order), as a JointGroupEffortController takes it
  (RELIABLE, VOLATILE, keep-last 10), from one publisher at a time (``commander``); gravity is
  added inside, as a Franka does: a command is the torque on top of g(q);
- a 1 kHz wall-clock loop that never waits for a command (zero-order hold on the newest; after
  ``max_missed_cycles`` cycles without one, the communication reflex brakes until
  ~/error_recovery, std_srvs/Trigger; ~/status says 'ok' or the reflex).

Like panda_sim it plays the operator: a ``scenario`` and pushes on ~/apply_wrench
(geometry_msgs/WrenchStamped, base frame, at the TCP), with the ground truth on
~/external_joint_torques and ~/external_wrench_in_base_frame (stamped as the joint state of the
step's start). The loop is :class:`~sensorless_impedance.core.sim_loop.SimLoop`'s realtime mode.
"""

from __future__ import annotations

import time

import numpy as np
from geometry_msgs.msg import WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.type_support import check_is_valid_msg_type
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.core.conventions import BASE_FRAME, DT, JOINT_NAMES
from sensorless_impedance.core.joint_map import STANDIN_SPECS, CommandOrder, JointMap
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.sim_loop import plant_config
from sensorless_impedance.formats import cdr

from . import qos
from .driver_interface import RELIABLE_DRIVER, CommanderGuard
from .parameters import ParameterSet
from .qos_events import WithoutQosEventHandlers
from .runtime import Throttle, parse_args, run, take_waiting
from .sim_services import ErrorRecovery, apply_wrench_message, build_loop, make_reporter

NODE = "franka_standin"
SPECS = STANDIN_SPECS


class FrankaStandin(WithoutQosEventHandlers, Node):
    """The stand-in driver node.

    Attributes:
        loop: the plant, operator and reflexes (core.sim_loop.SimLoop, realtime).
        plant: the loop's plant.
        commander: whose commands are taken (:class:`.driver_interface.CommanderGuard`).
        published: joint states published.
    """

    def __init__(self, node_name: str = NODE, **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = ParameterSet(self, SPECS, group="plant")
        opts = self.params.active.node
        cfg = make_config("plant", {"gravity_compensation": True}, base=self.params.active.core)
        self.scenario, self.loop = build_loop(
            {"scenario": opts["scenario"], "mode": "realtime", "duration": 0.0,
             "lockstep_observers": (), "max_missed_cycles": opts["max_missed_cycles"],
             "joint_limit_margin": 0.0}, cfg)
        self.plant = self.loop.plant
        names = tuple(opts["joint_state_names"])
        #: Model joint i at position index[i] of the published joint state.
        self._index = JointMap(f"{NODE} joint_state_names", JOINT_NAMES).indices(names)
        self._q, self._qd, self._effort = (np.zeros(len(names)) for _ in range(3))
        self._js_encoder = cdr.JointStateEncoder(names)
        self._order = CommandOrder(opts["command_joints"])
        self._cmd_decoder = cdr.Float64MultiArrayDecoder(self._order.size)
        self._truth_tau_encoder = cdr.JointStateEncoder(JOINT_NAMES)
        self._wrench_encoder = cdr.WrenchStampedEncoder(BASE_FRAME)

        self._pub_js = self.create_publisher(JointState, "/joint_states", RELIABLE_DRIVER)
        self._pub_truth_tau = self.create_publisher(JointState, "~/external_joint_torques",
                                                    qos.REALTIME_STREAM)
        self._pub_truth_wrench = self.create_publisher(
            WrenchStamped, "~/external_wrench_in_base_frame", qos.REALTIME_STREAM)
        self.command_topic = opts["command_topic"]
        self.commander = CommanderGuard(self, self.command_topic, opts["commander"])
        # A reader the 1 kHz loop takes from (with each message's info, which names its
        # publisher's numbering), outside the executor: a robot reads its command at its cycle.
        check_is_valid_msg_type(Float64MultiArray)  # imports its type support
        with self.handle:
            self._cmd_reader = _rclpy.Subscription(self.handle, Float64MultiArray,
                                                   self.command_topic,
                                                   RELIABLE_DRIVER.get_c_qos_profile())
        self.create_subscription(WrenchStamped, "~/apply_wrench", self._on_apply_wrench,
                                 qos.LOW_RATE)
        self.recovery = ErrorRecovery(self, self._recover)
        self._reporter = make_reporter(self, self.loop)
        self._reporter.watch(lambda: self.commander.refused, self.commander.say)
        self._say_wrench_refused = Throttle()
        self.published = 0
        #: The stamps' origin [ns]: the wall clock (the ROS system clock) at the start; joint
        #: state k is stamped origin + k dt, the robot's clock advancing with its cycles.
        self.stamp_origin_ns = time.time_ns()
        self._stamp_ns = self.stamp_origin_ns  # of the joint state published last [ns]
        self.loop.started = True  # a robot runs whether or not anyone commands it
        self._publish_state()
        self.create_timer(DT, self._on_tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f"stand-in Franka: /joint_states {list(names)}, commands on {self.command_topic} "
            f"{list(self._order.command_joints)} (gravity added inside), scenario "
            f"{opts['scenario']}")

    # --- inputs ---------------------------------------------------------------------------
    def _on_command(self, data: bytes, info) -> None:
        if not self.commander.accept(info):
            return  # another publisher's: counted, reported once a second
        tau, reason = None, None
        try:
            tau = self._order.from_command(self._cmd_decoder.decode(data))
        except ValueError as e:
            reason = f"malformed message: {e}"
        self.loop.command_realtime(self.loop.check_command(tau, reason))

    def _on_apply_wrench(self, msg: WrenchStamped) -> None:
        apply_wrench_message(self, self.loop, self.params, msg, self._say_wrench_refused)

    def _recover(self) -> str:
        """Error recovery ends the commander's turn: the next publisher to send commands."""
        self.commander.release()
        return self.loop.recover()

    # --- the 1 kHz loop -------------------------------------------------------------------
    def _on_tick(self) -> None:
        """The newest command (those waiting in the reader first), one step of the plant, the
        truth of the step, the next joint state."""
        settings = self.params.take_pending()
        if settings is not None:  # live plant options (noise, torque limits), gravity still added
            self.plant.config = plant_config(make_config(
                "plant", {"gravity_compensation": True}, base=settings.core), self.scenario)
        for data, info in take_waiting(self._cmd_reader, Float64MultiArray):
            self._on_command(data, info)
        loop = self.loop
        tau = loop.tick()
        stamp_ns = self._stamp_ns
        loop.advance(tau)
        if self.recovery.raised(loop.reflexes.counts["reflex"]):
            self.commander.release()  # the commander's turn ends with the reflex
            self.recovery.publish(loop.reflex)
        self._publish_state()
        if self.params.active.node["publish_ground_truth"]:
            tw = self.plant.truth_wrench
            self._pub_truth_tau.publish(
                self._truth_tau_encoder.encode(stamp_ns, None, None, self.plant.truth_tau_ext))
            self._pub_truth_wrench.publish(self._wrench_encoder.encode(stamp_ns, tw[:3], tw[3:]))

    def _publish_state(self) -> None:
        """The joint state of now, in the interface order, stamped origin + t_k."""
        q, qd, effort = self.plant.measure()
        i = self._index
        self._q[i], self._qd[i], self._effort[i] = q, qd, effort
        self._stamp_ns = self.stamp_origin_ns + self.loop.stamp_ns
        self._pub_js.publish(self._js_encoder.encode(self._stamp_ns, self._q, self._qd,
                                                     self._effort))
        self.published += 1


    def destroy_node(self):
        self._cmd_reader.destroy_when_not_in_use()
        return super().destroy_node()


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=())
    return run(lambda: [FrankaStandin()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
