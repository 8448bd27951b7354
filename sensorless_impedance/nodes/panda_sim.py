"""``panda_sim``: the MuJoCo Panda as "hardware" with a franka-like joint torque interface.

Subscribes /effort_command (std_msgs/Float64MultiArray, 7 torques [Nm], from one publisher at a
time: the first to send, or the node ``commander`` names; another's are refused, named, until
the commander leaves the topic or a reflex ends its turn) and
/panda_sim/apply_wrench (geometry_msgs/WrenchStamped, base frame, at the TCP; added to the
scenario's wrench; one in another frame, not finite, or with a force above
``max_applied_force`` or a torque above ``max_applied_torque`` is refused with a throttled
warning, and the wrench applied before stays); publishes /clock
(unless ``publish_clock`` is false, realtime only), /joint_states (q [rad], qd [rad/s], effort =
the torque applied over the last period [Nm]), the ground truth
/panda_sim/external_joint_torques (JointState, effort = tau_ext [Nm], the torque the environment
applies to the joints) and /panda_sim/external_wrench_in_base_frame (WrenchStamped,
the environment's wrench on the robot at the TCP), both of the period [t_k, t_k+1] stamped t_k.

Modes (parameter ``mode``; the stepping and the reflexes are
:mod:`~sensorless_impedance.core.sim_loop`'s): ``lockstep`` publishes /clock t_k and /joint_states
k, waits for the command for k and the estimates stamped t_k of each of ``lockstep_observers``,
steps and publishes the ground truth stamped t_k: the order of
:class:`~sensorless_impedance.core.runner.ClosedLoop`, so a run gives the runner's numbers.
``realtime`` steps at a 1 kHz wall-clock timer with the newest command received (taken from the
subscription's reader at each tick, dispatched or not: :class:`.scheduling.TickScheduler`),
publishes Franka's control_command_success_rate of the last 100 cycles every 100 cycles
(std_msgs/Float64 on /panda_sim/control_command_success_rate) and, with ``autostart``, starts once
the controller is connected (else on a std_srvs/Trigger call of /panda_sim/start).

A reflex (communication_constraints_violation in realtime, joint_position_limits_violation,
joint_velocity_violation, simulation_unstable) brakes the plant, is published on
/panda_sim/status (std_msgs/String, reliable, transient-local: 'ok' or the reflex) and lasts
until a std_srvs/Trigger call of /panda_sim/error_recovery. With ``stats_file`` the per-cycle
times (monotonic clock) are saved there at shutdown. Refused inputs, reflexes and saturated
commands are logged at most once a second.
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from sensorless_impedance.core.config_file import node_specs
from sensorless_impedance.core.conventions import BASE_FRAME, DT, JOINT_NAMES, Topics
from sensorless_impedance.core.sim_loop import SUCCESS_WINDOW, plant_config
from sensorless_impedance.formats import cdr

from . import qos
from .driver_interface import CommanderGuard, read_driver_params
from .parameters import ParameterSet
from .qos_events import WithoutQosEventHandlers
from .runtime import Throttle, parse_args, run, take_waiting
from .scheduling import TickScheduler
from .sim_services import (
    ErrorRecovery,
    Starter,
    apply_wrench_message,
    build_loop,
    check_clock,
    make_reporter,
)
from .streams import raw_subscription
from .timing import SavesTiming, timing_log

NODE = "panda_sim"


class PandaSim(WithoutQosEventHandlers, SavesTiming, Node):
    """The simulated robot node. ``finished`` is a Future done at the end of the run when
    ``exit_when_done`` is set (``main()`` then returns)."""

    def __init__(self, node_name: str = NODE, **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = ParameterSet(self, node_specs(NODE), group="plant", check=check_clock)
        opts, cfg = self.params.active.node, self.params.active.core
        self.mode = opts["mode"]
        #: The plant, its operator and reflexes, stepped per sample (core.sim_loop).
        self.scenario, self.loop = build_loop(opts, cfg)
        self.plant, self.joint_limits = self.loop.plant, self.loop.joint_limits
        n_steps = self.loop.n_steps
        self.finished: Future | None = Future() if opts["exit_when_done"] else None

        stream = qos.stream_qos(self.mode)
        self._publish_clock = opts["publish_clock"]
        self._pub_clock = self.create_publisher(ClockMsg, Topics.CLOCK, stream)
        self._pub_js = self.create_publisher(JointState, Topics.JOINT_STATES, stream)
        self._pub_truth_tau = self.create_publisher(JointState, Topics.TRUTH_TORQUES, stream)
        self._pub_truth_wrench = self.create_publisher(WrenchStamped, Topics.TRUTH_WRENCH, stream)
        #: Commands from one publisher at a time (``commander``).
        self.commander = CommanderGuard(self, Topics.EFFORT_COMMAND,
                                        read_driver_params(self, NODE)["commander"])
        # (The EventsExecutor passes no message info: a callback gets the message alone.)
        self._sub_cmd = raw_subscription(self, Float64MultiArray, Topics.EFFORT_COMMAND,
                                         lambda data: self._on_command(data, None), stream)
        self.create_subscription(WrenchStamped, Topics.APPLY_WRENCH, self._on_apply_wrench,
                                 qos.LOW_RATE)
        self._obs_subs = [raw_subscription(self, JointState, Topics.estimate_torques(o),
                                           lambda data, o=o: self._on_estimate(o, data), stream)
                          for o in self.loop.observers]
        self._js_encoder = cdr.JointStateEncoder(JOINT_NAMES)
        self._wrench_encoder = cdr.WrenchStampedEncoder(BASE_FRAME)
        self._cmd_decoder = cdr.Float64MultiArrayDecoder(len(JOINT_NAMES))
        self._say_wrench_refused = Throttle()
        #: Messages published per topic (the recorder's counts must equal these).
        self.published = {t: 0 for t in (Topics.CLOCK, Topics.JOINT_STATES, Topics.TRUTH_TORQUES,
                                         Topics.TRUTH_WRENCH)}
        #: The commands taken at the tick, and when the ground truth goes out (.scheduling).
        sub = self._sub_cmd
        self.scheduler = TickScheduler(
            self.mode, lambda: list(take_waiting(sub.handle, sub.msg_type)),
            lambda taken: self._on_command(*taken), self._publish_truth)
        #: Per-cycle times for the graph benchmark (None without ``stats_file``).
        self.timing = timing_log(opts["stats_file"],
                                 ("js_pub", "tick", "commands", "cmd_recv", "reflex"),
                                 n_steps + 1 if n_steps is not None else None)
        self._rt_timer = None
        if self.mode == "realtime":
            self._pub_status = self.create_publisher(Float64, Topics.CONTROL_SUCCESS_RATE,
                                                     qos.LOW_RATE)
            self._rt_timer = self.create_timer(DT, self._on_tick, autostart=False,
                                               clock=Clock(clock_type=ClockType.STEADY_TIME))
        #: The reflexes' status and its recovery (joint limits, simulation, the deadline).
        self.recovery = ErrorRecovery(self, self._recover)
        self.starter = Starter(self, self.start, self._connected, opts["autostart"],
                               lambda: self.params.active.node["autostart_delay"])
        self._reporter = make_reporter(self, self.loop)
        self._reporter.watch(lambda: self.commander.refused, self.commander.say)
        self.get_logger().info(
            f"{self.mode}, scenario {opts['scenario']}, "
            f"{'until stopped' if n_steps is None else f'{n_steps} samples'}"
            + (f", waiting for {', '.join(self.loop.observers)}" if self.loop.observers else ""))

    def _connected(self) -> bool:
        return (self._sub_cmd.get_publisher_count() > 0
                and self._pub_js.get_subscription_count()
                >= self.params.active.node["autostart_subscribers"]
                and all(s.get_publisher_count() > 0 for s in self._obs_subs))

    def start(self) -> bool:
        """Publish the first sample (lockstep) or start the 1 kHz timer (realtime); False if
        the run had started already."""
        if self.loop.started:
            return False
        self.loop.started = True
        self.starter.cancel()
        self._publish_sample()
        if self._rt_timer is not None:
            self._rt_timer.reset()
        return True

    # --- inputs ---------------------------------------------------------------------------
    def _recover(self) -> str:
        """Error recovery ends the commander's turn, as a reflex ends an FCI connection: the
        next publisher to send commands."""
        self.commander.release()
        return self.loop.recover()

    def _on_command(self, data: bytes, info=None) -> None:
        if not self.commander.accept(info):
            return  # another publisher's: counted, reported once a second
        tau, reason = None, None
        try:
            tau = self._cmd_decoder.decode(data)
        except ValueError as e:
            reason = f"malformed message: {e}"
        tau = self.loop.check_command(tau, reason)
        if self.mode == "realtime":
            if self.timing is not None:
                self.timing.add("cmd_recv", self.loop.k)
            if self.loop.command_realtime(tau):
                self.scheduler.release_truth()
        elif self.loop.command_lockstep(tau):
            self._advance(self.loop.lockstep_torque())

    def _on_estimate(self, observer: str, data: bytes) -> None:
        try:
            stamp_ns = cdr.header_stamp(data)
        except ValueError as e:
            self.loop.faults.count("estimate", f"{observer} estimate refused: {e}")
            return
        if self.loop.estimate(observer, stamp_ns):
            self._advance(self.loop.lockstep_torque())

    def _on_apply_wrench(self, msg: WrenchStamped) -> None:
        apply_wrench_message(self, self.loop, self.params, msg, self._say_wrench_refused)

    # --- the loop -------------------------------------------------------------------------
    def _on_tick(self) -> None:
        self.scheduler.tick()
        if self.timing is not None:
            self.timing.add("tick", self.loop.k)
            self.timing.add("commands", self.loop.k, self.loop.commands_in_cycle)
        tau = self.loop.tick()
        self._publish_reflex(self.loop.k)
        self._advance(tau)
        if self.loop.k % SUCCESS_WINDOW == 0:
            self._pub_status.publish(Float64(data=self.loop.success_rate()))

    def _advance(self, tau: np.ndarray) -> None:
        """Step the plant over [t_k, t_k+1], publish the truth of k, then sample k+1."""
        settings = self.params.take_pending()
        if settings is not None:
            # Live options (noise, torque limits) are read by the plant at each step; a new
            # noise level applies from the next block of 1000 pre-drawn samples.
            self.plant.config = plant_config(settings.core, self.scenario)
        loop, stamp_ns = self.loop, self.loop.stamp_ns
        loop.advance(tau)
        self._publish_reflex(loop.k - 1)
        # The truth of k after the sample k+1 (the loop waits for the latter; the truth is
        # for the record): both encoded now, from the state of this step.
        truth = None
        if self.params.active.node["publish_ground_truth"]:
            tw = self.plant.truth_wrench
            truth = (self._js_encoder.encode(stamp_ns, None, None, self.plant.truth_tau_ext),
                     self._wrench_encoder.encode(stamp_ns, tw[:3], tw[3:]))
        if not loop.done:
            self._publish_sample()
        self.scheduler.truth(truth, final=loop.done)
        if loop.done:
            self._finish()

    def _publish_reflex(self, k: int) -> None:
        """A reflex raised since the last call (at sample k): its status now."""
        if self.recovery.raised(self.loop.reflexes.counts["reflex"]):
            self.commander.release()  # the commander's turn ends with the reflex
            if self.timing is not None:
                self.timing.add("reflex", k)
            self.recovery.publish(self.loop.reflex)

    def _publish_truth(self, tau_ext: bytes, wrench: bytes) -> None:
        """The ground truth of a step, torques and wrench (when: .scheduling.TickScheduler)."""
        self._pub_truth_tau.publish(tau_ext)
        self._pub_truth_wrench.publish(wrench)
        self.published[Topics.TRUTH_TORQUES] += 1
        self.published[Topics.TRUTH_WRENCH] += 1

    def _publish_sample(self) -> None:
        """/clock t_k, then /joint_states k (the measurement of the current state)."""
        stamp_ns = self.loop.stamp_ns
        self.loop.measured()
        if self._publish_clock:
            self._pub_clock.publish(cdr.encode_clock(stamp_ns))
            self.published[Topics.CLOCK] += 1
        state = self._js_encoder.encode(stamp_ns, *self.plant.measure())
        if self.timing is not None:
            self.timing.add("js_pub", self.loop.k)  # before the call, as the ping-pong's send time
        self._pub_js.publish(state)
        self.published[Topics.JOINT_STATES] += 1

    def _finish(self) -> None:
        if self._rt_timer is not None:
            self._rt_timer.cancel()
        loop = self.loop
        extra = (f", {loop.missing_commands} cycles without a command, {loop.late_commands} late"
                 if self.mode == "realtime" else "")
        self._reporter.report()  # the end of the run: what is left to report, now
        self.get_logger().info(f"done: {loop.k} samples ({loop.k * DT:g} s simulated){extra}")
        if self.finished is not None and not self.finished.done():
            self.finished.set_result(True)


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=(NODE,))
    return run(lambda: [PandaSim()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
