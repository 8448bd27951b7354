"""``panda_sim``: the MuJoCo Panda as "hardware" with a franka-like joint torque interface.

Subscribes /effort_command (std_msgs/Float64MultiArray, 7 torques [Nm]) and
/panda_sim/apply_wrench (geometry_msgs/WrenchStamped, base frame, at the TCP; added to the
scenario's wrench; one in another frame, not finite, or with a force above
``max_applied_force`` or a torque above ``max_applied_torque`` is refused with a throttled
warning, and the wrench applied before stays); publishes /clock
(unless ``publish_clock`` is false, realtime only), /joint_states (q [rad], qd [rad/s], effort =
the torque applied over the last period [Nm]), the ground truth
/panda_sim/external_joint_torques (JointState, effort = tau_ext [Nm], the torque the environment
applies to the joints) and /panda_sim/external_wrench_in_base_frame (WrenchStamped,
the environment's wrench on the robot at the TCP), both of the period [t_k, t_k+1] stamped t_k.

Modes (parameter ``mode``):

- ``lockstep``: publish /clock t_k, then /joint_states k; wait for the command for k (the first
  command received after publishing k: one per joint state, reliable and in order) and for the
  estimate stamped t_k of each of ``lockstep_observers``; then step the core plant with the
  command and the operator's wrench at t_k (plus any applied wrench), publish the ground truth
  stamped t_k, and go on with k+1. This is :class:`~sensorless_impedance.core.runner.ClosedLoop`'s
  order, so a run gives the runner's numbers for the same seed and scenario, whatever the load.
- ``realtime``: a 1 kHz wall-clock timer steps the plant with a zero-order hold on the last
  command; each tick first takes the commands already in the subscription's reader, whether or
  not the executor has dispatched them yet (a robot uses the newest command that has arrived).
  A cycle is fresh if a command arrived since the last joint state; cycles without one
  are counted as missing, extra commands in a cycle as late. Every 100 cycles the share of the
  last 100 that were fresh (Franka's control_command_success_rate) is published as a
  std_msgs/Float64 on /panda_sim/control_command_success_rate. With ``autostart`` the timer starts
  once the controller is connected. As a Panda does, after ``max_missed_cycles`` consecutive
  cycles without a fresh command (counted from the first command) the plant raises the
  communication_constraints_violation reflex: it brakes (holds the position of that moment
  with high damping, :meth:`PandaPlant.brake_torque`), ignores commands, logs the error and
  publishes it on /panda_sim/status (std_msgs/String, reliable, transient-local: 'ok' or
  'communication_constraints_violation: ...'), and resumes (holding the torque it applied last
  until the next command) only after a std_srvs/Trigger call of /panda_sim/error_recovery.
  With ``stats_file`` the per-cycle times (monotonic clock) are saved there at shutdown.

In both modes, after every step the true joint state is checked against libfranka's limits
(:class:`~sensorless_impedance.core.safety.JointLimitMonitor`): a joint beyond its position
limits less ``joint_limit_margin``, or faster than its velocity limit, raises the
joint_position_limits_violation or joint_velocity_violation reflex, with the same brake, status
and recovery (in lockstep the plant still takes one command per sample, and applies the brake
instead). After the recovery a joint left past a limit may move back inside, not further out.
A MuJoCo warning (mjWARN_BADQACC: the simulation diverged and MuJoCo reset its state) or a
non-finite state raises the same way, as simulation_unstable
(:func:`~sensorless_impedance.core.safety.plant_fault`, the check the ROS-free runner stops on).
"""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np
from geometry_msgs.msg import WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String
from std_srvs.srv import Trigger

from sensorless_impedance.formats import cdr
from sensorless_impedance.core.config_file import node_specs
from sensorless_impedance.core.conventions import (
    BASE_FRAME,
    DT,
    JOINT_NAMES,
    Q_READY,
    Topics,
)
from sensorless_impedance.core.operator import ScriptedOperator, load_scenario
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.plant import PandaPlant
from sensorless_impedance.core.safety import (
    JointLimitMonitor,
    applied_wrench_fault,
    command_fault,
    plant_fault,
)

from . import qos
from .parameters import ParameterSet, Settings
from .runtime import FastLogger, Throttle, TimingLog, parse_args, run, take_waiting

NODE = "panda_sim"
#: Window of the control command success rate [cycles].
SUCCESS_WINDOW = 100
_START_POLL_S = 0.01  # wall-clock period of the start check in lockstep [s]


def _check_clock(settings) -> None:
    """Lockstep's nodes follow the plant's /clock: it cannot be switched off there."""
    if settings.node["mode"] == "lockstep" and not settings.node["publish_clock"]:
        raise ValueError("publish_clock: false is refused in lockstep mode, whose nodes follow "
                         "the plant's /clock (use mode: realtime with the nodes on the wall "
                         "clock)")


class PandaSim(Node):
    """The simulated robot node. ``finished`` is a Future done at the end of the run when
    ``exit_when_done`` is set (``main()`` then returns)."""

    def __init__(self, node_name: str = NODE, **kwargs):
        super().__init__(node_name, **kwargs)
        #: The node's logger without rclpy's per-call frame inspection (runtime.FastLogger).
        self.log = FastLogger(self.get_logger())
        self.params = ParameterSet(self, node_specs(NODE), group="plant",
                                   check=_check_clock)
        opts = self.params.active.node
        self.mode = opts["mode"]
        self._publish_clock = opts["publish_clock"]
        name = opts["scenario"]
        self.scenario = None if name == "none" else load_scenario(name)
        cfg = self.params.active.core
        self._operator = (ScriptedOperator(self.scenario, cfg.max_applied_force,
                                           cfg.max_applied_torque)
                          if self.scenario is not None else None)
        q0 = np.array(self.scenario.initial_configuration if self.scenario else Q_READY)
        duration = opts["duration"] or (self.scenario.duration if self.scenario else math.inf)
        #: Samples of the run (None: until stopped).
        self.n_steps = int(round(duration / DT)) if math.isfinite(duration) else None
        self.plant = PandaPlant(self._plant_config(self.params.active), DT)
        self.plant.reset(q0)
        # A few steps of a throwaway plant before the loop: numba loads (or compiles) each
        # kernel at its first call, ~0.5 s, which must not fall in the first cycles.
        # The same for the joint limit check of every step.
        warm = PandaPlant(self.plant.config, DT)
        warm.reset(q0)
        for _ in range(2):
            warm.step(warm.brake_torque(q0), np.zeros(6))
            warm.measure()
            plant_fault(warm, JointLimitMonitor())
        del warm
        self.finished: Future | None = Future() if opts["exit_when_done"] else None

        stream = qos.stream_qos(self.mode)
        self._pub_clock = self.create_publisher(ClockMsg, Topics.CLOCK, stream)
        self._pub_js = self.create_publisher(JointState, Topics.JOINT_STATES, stream)
        self._pub_truth_tau = self.create_publisher(JointState, Topics.TRUTH_TORQUES, stream)
        self._pub_truth_wrench = self.create_publisher(WrenchStamped, Topics.TRUTH_WRENCH, stream)
        # The 1 kHz streams travel as CDR bytes (raw=True, and bytes published): rclpy's
        # conversion between its message objects and C structs costs 10-30 us per message here.
        self._sub_cmd = self.create_subscription(Float64MultiArray, Topics.EFFORT_COMMAND,
                                                 self._on_command, stream, raw=True)
        self.create_subscription(WrenchStamped, Topics.APPLY_WRENCH, self._on_apply_wrench,
                                 qos.LOW_RATE)
        self.create_service(Trigger, "~/start", self._on_start)
        self._observers = tuple(o for o in opts["lockstep_observers"] if o) \
            if self.mode == "lockstep" else ()
        self._obs_subs = [
            self.create_subscription(JointState, Topics.estimate_torques(o),
                                     lambda data, o=o: self._on_estimate(o, data), stream,
                                     raw=True)
            for o in self._observers]

        # Encoders and decoders of the 1 kHz streams, buffers.
        self._js_encoder = cdr.JointStateEncoder(JOINT_NAMES)
        self._wrench_encoder = cdr.WrenchStampedEncoder(BASE_FRAME)
        self._cmd_decoder = cdr.Float64MultiArrayDecoder(len(JOINT_NAMES))
        self._say_refused = Throttle()
        self._say_unexpected = Throttle()
        self._say_wrench_refused = Throttle()
        #: Messages of /panda_sim/apply_wrench refused (another frame, not finite, beyond
        #: max_applied_force or max_applied_torque) and the last reason.
        self.refused_wrenches = 0
        self.last_wrench_refusal = ""
        self._h = np.zeros(6)
        self._applied = np.zeros(6)  # wrench from /panda_sim/apply_wrench [N, Nm]
        self._applied_until = -math.inf  # [s] of simulated time
        #: Simulated time [s] from which the last applied wrench acts (None before any).
        self.applied_from: float | None = None
        self._tau = self.plant.tau_applied.copy()  # held command (realtime), [Nm]

        #: Index of the sample published last (its command is awaited in lockstep).
        self.k = 0
        self.started = False
        self.done = False
        self._stamp_ns = 0
        self._cmd: np.ndarray | None = None
        self._missing: set[str] = set()
        #: Messages published per topic (the recorder's counts must equal these).
        self.published = {t: 0 for t in (Topics.CLOCK, Topics.JOINT_STATES, Topics.TRUTH_TORQUES,
                                         Topics.TRUTH_WRENCH)}
        #: Realtime statistics: cycles without a fresh command, surplus (late) commands.
        self.missing_commands = 0
        self.late_commands = 0
        self._commands_in_cycle = 0
        #: Realtime: the encoded ground truth of the last step, published once the command for
        #: the joint state after it is in (or at the next tick), not between that joint state
        #: and its command.
        self._truth_pending: tuple[bytes, bytes] | None = None
        self._fresh = deque(maxlen=SUCCESS_WINDOW)
        #: Realtime deadline: consecutive cycles without a command (counted once armed by a
        #: first command), the active reflex (None, or its message) and commands it ignored.
        self.max_missed_cycles = opts["max_missed_cycles"]
        self.consecutive_missed = 0
        self._armed = False
        self.reflex: str | None = None
        self.ignored_commands = 0
        self._q_hold = self.plant.q.copy()
        #: The joint position and velocity limit reflexes (both modes), checked every step.
        self.joint_limits = JointLimitMonitor(opts["joint_limit_margin"])
        #: Per-cycle times for the graph benchmark (None without ``stats_file``).
        self.timing = TimingLog(opts["stats_file"],
                                ("js_pub", "tick", "commands", "cmd_recv", "reflex"),
                                self.n_steps + 1 if self.n_steps is not None else None) \
            if opts["stats_file"] else None
        #: Commands refused (non-finite, wrong length; the previous one held) and the last reason.
        self.rejected_commands = 0
        self.last_command_fault = ""
        self._saturated_reported = 0
        self._saturation_log_k = 0  # sample from which saturation may be logged again

        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self._connected_at: float | None = None  # time.monotonic() when connected (autostart)
        self._start_timer = None
        self._rt_timer = None
        if self.mode == "realtime":
            self._pub_status = self.create_publisher(Float64, Topics.CONTROL_SUCCESS_RATE,
                                                     qos.LOW_RATE)
            self._rt_timer = self.create_timer(DT, self._on_tick, clock=wall, autostart=False)
        # The reflexes' status and recovery (joint limits in both modes, the deadline in realtime).
        self._pub_error = self.create_publisher(String, "~/status", qos.STATUS)
        self.create_service(Trigger, "~/error_recovery", self._on_error_recovery)
        self._publish_status("ok")
        if opts["autostart"]:
            self._start_timer = self.create_timer(_START_POLL_S, self._poll_start, clock=wall)
        self.log.info(
            f"{self.mode}, scenario {name}, "
            f"{'until stopped' if self.n_steps is None else f'{self.n_steps} samples'}"
            + (f", waiting for {', '.join(self._observers)}" if self._observers else ""))

    # --- configuration --------------------------------------------------------------------
    def _plant_config(self, settings: Settings):
        """The plant options, with the scenario's table (as the experiment does)."""
        cfg = settings.core
        if self.scenario is not None and self.scenario.surface:
            cfg = make_config("plant", {"surface": True,
                                        "surface_height": float(self.scenario.surface["height"])},
                              base=cfg)
        return cfg

    def _apply_pending_parameters(self) -> None:
        settings = self.params.take_pending()
        if settings is not None:
            # Live options (noise, torque limits) are read by the plant at each step; a new
            # noise level applies from the next block of 1000 pre-drawn samples.
            self.plant.config = self._plant_config(settings)

    # --- start ----------------------------------------------------------------------------
    def _connected(self) -> bool:
        return (self._sub_cmd.get_publisher_count() > 0
                and self._pub_js.get_subscription_count()
                >= self.params.active.node["autostart_subscribers"]
                and all(s.get_publisher_count() > 0 for s in self._obs_subs))

    def _poll_start(self) -> None:
        now = time.monotonic()
        if self._connected_at is None and self._connected():
            self._connected_at = now
        if (self._connected_at is not None
                and now - self._connected_at >= self.params.active.node["autostart_delay"]):
            self.start()

    def _on_start(self, request, response):
        response.success = not self.started
        response.message = "started" if response.success else "already running"
        self.start()
        return response

    def start(self) -> None:
        """Publish the first sample (lockstep) or start the 1 kHz timer (realtime)."""
        if self.started:
            return
        self.started = True
        if self._start_timer is not None:
            self._start_timer.cancel()
        self._publish_sample()
        if self._rt_timer is not None:
            self._rt_timer.reset()

    # --- inputs ---------------------------------------------------------------------------
    def _on_command(self, data: bytes) -> None:
        try:
            tau = self._cmd_decoder.decode(data)
            reason = command_fault(tau)
        except ValueError as e:
            reason = f"malformed message: {e}"
        if reason is not None:
            # Refused: the plant holds the torque it applies now (the previous command).
            self.rejected_commands += 1
            self.last_command_fault = reason
            if self._say_refused():
                self.log.warning(f"command refused ({self.rejected_commands} so far), "
                                 f"holding the previous one: {reason}")
            tau = self.plant.tau_applied
        if self.mode == "realtime":
            if self.timing is not None:
                self.timing.add("cmd_recv", self.k)
            if self.reflex is not None:
                self.ignored_commands += 1
                return
            self._tau = tau.copy()
            self._commands_in_cycle += 1
            self._publish_truth()
            return
        if not self.started or self.done or self._cmd is not None:
            if self._say_unexpected():
                self.log.warning("command received while none was awaited: ignored")
            return
        self._cmd = tau.copy()
        self._maybe_step()

    def _on_estimate(self, observer: str, data: bytes) -> None:
        try:
            stamp_ns = cdr.header_stamp(data)
        except ValueError as e:
            self.log.warning(f"{observer} estimate refused: {e}")
            return
        if stamp_ns == self._stamp_ns:
            self._missing.discard(observer)
            self._maybe_step()

    def _on_apply_wrench(self, msg: WrenchStamped) -> None:
        f, m = msg.wrench.force, msg.wrench.torque
        h = np.array([f.x, f.y, f.z, m.x, m.y, m.z])
        if msg.header.frame_id not in ("", BASE_FRAME):
            reason = (f"frame {msg.header.frame_id!r} is not {BASE_FRAME!r} (the wrench must be "
                      "in the base frame, at the TCP)")
        else:
            cfg = self.params.active.core
            reason = applied_wrench_fault(h, cfg.max_applied_force, cfg.max_applied_torque)
        if reason is not None:  # the wrench applied so far stays in force
            self.refused_wrenches += 1
            self.last_wrench_refusal = reason
            if self._say_wrench_refused():
                self.log.warning(f"apply_wrench {h.tolist()} [N, Nm] refused "
                                 f"({self.refused_wrenches} so far, the previous wrench stays): "
                                 f"{reason}")
            return
        duration = self.params.active.node["apply_wrench_duration"]
        self._applied[:] = h
        t = self.k * DT
        self._applied_until = t + duration if duration > 0.0 else math.inf
        self.applied_from = t
        self.log.info(f"applying {h.tolist()} [N, Nm] from t = {t:.3f} s"
                      + (f" for {duration:g} s" if duration > 0.0 else ""))

    # --- the loop -------------------------------------------------------------------------
    def _maybe_step(self) -> None:
        if self._cmd is not None and not self._missing:
            cmd, self._cmd = self._cmd, None
            if self.reflex is not None:  # consumed (one per sample, as always) but not applied
                self.ignored_commands += 1
                cmd = self.plant.brake_torque(self._q_hold)
            self._advance(cmd)

    def _take_waiting_commands(self) -> None:
        """Realtime: hand every command already in the subscription's reader queue to
        :meth:`_on_command` now. At its tick the plant uses the newest command that has
        arrived, as a robot does, whether or not the executor has dispatched its event yet: in
        one process (bringup) the command's event can sit behind the timer's in the executor's
        queue, and the plant would hold the previous command although the new one is there.
        (An event whose message was taken here finds none and calls nothing.)"""
        for data, _ in take_waiting(self._sub_cmd.handle, self._sub_cmd.msg_type):
            self._on_command(data)

    def _on_tick(self) -> None:
        self._take_waiting_commands()
        self._publish_truth()  # no command came for the last joint state: the truth now
        n = self._commands_in_cycle
        self._commands_in_cycle = 0
        if self.timing is not None:
            self.timing.add("tick", self.k)
            self.timing.add("commands", self.k, n)
        self._fresh.append(n > 0)
        if n == 0:
            self.missing_commands += 1
            self.consecutive_missed += self._armed
        else:
            self.late_commands += n - 1
            self.consecutive_missed = 0
            self._armed = True
        if self.reflex is None and self.consecutive_missed >= self.max_missed_cycles:
            self._raise_reflex(f"communication_constraints_violation: {self.consecutive_missed} "
                               "consecutive cycles without a command", self.k * DT)
        self._advance(self._tau if self.reflex is None
                      else self.plant.brake_torque(self._q_hold))
        if self.k % SUCCESS_WINDOW == 0:
            rate = Float64()
            rate.data = sum(self._fresh) / len(self._fresh)
            self._pub_status.publish(rate)

    def _advance(self, tau: np.ndarray) -> None:
        """Step the plant over [t_k, t_k+1], publish the truth of k, then sample k+1."""
        self._apply_pending_parameters()
        t = self.k * DT
        h = self._h
        if self._operator is not None:
            h[:] = self._operator.wrench(t)
        else:
            h[:] = 0.0
        if t < self._applied_until:
            h += self._applied
        self.plant.step(tau, h)
        if self.reflex is None:  # the joint limit reflexes, on the true state after the step
            fault = plant_fault(self.plant, self.joint_limits)
            if fault is not None:
                self._raise_reflex(fault, (self.k + 1) * DT)
        saturated = self.plant.n_rate_limited + self.plant.n_torque_limited
        # At most once per 1000 samples (a line a second at 1 kHz), with the node's FastLogger.
        if saturated != self._saturated_reported and self.k >= self._saturation_log_k:
            self._saturated_reported = saturated
            self._saturation_log_k = self.k + 1000
            self.log.warning(
                f"commands saturated: {self.plant.n_rate_limited} at the torque-rate limit, "
                f"{self.plant.n_torque_limited} at the torque limit")
        # The truth of k after the sample k+1 (the loop waits for the latter; the truth is
        # for the record): both encoded now, from the state of this step.
        truth = None
        if self.params.active.node["publish_ground_truth"]:
            stamp_ns, tw = self._stamp_ns, self.plant.truth_wrench
            truth = (self._js_encoder.encode(stamp_ns, None, None, self.plant.truth_tau_ext),
                     self._wrench_encoder.encode(stamp_ns, tw[:3], tw[3:]))
        self.k += 1
        last = self.n_steps is not None and self.k >= self.n_steps
        if not last:
            self._publish_sample()
        self._truth_pending = truth
        if last or self.mode != "realtime":
            self._publish_truth()
        if last:
            self._finish()

    def _publish_truth(self) -> None:
        """Publish the pending ground truth (torques, wrench), if any. Lockstep: right after
        the joint state. Realtime: once the command for that joint state is in (or at the next
        tick): two publications (~50 us each here with the recorder subscribed) less between a
        joint state and its command, which in one process (bringup) delayed the controller's
        callback, and in the graph the plant's receipt of the command."""
        truth, self._truth_pending = self._truth_pending, None
        if truth is None:
            return
        self._pub_truth_tau.publish(truth[0])
        self._pub_truth_wrench.publish(truth[1])
        self.published[Topics.TRUTH_TORQUES] += 1
        self.published[Topics.TRUTH_WRENCH] += 1

    def _publish_sample(self) -> None:
        """/clock t_k, then /joint_states k (the measurement of the current state)."""
        t = self.k * DT
        self._stamp_ns = stamp_ns = int(round(t * 1e9))
        self._missing = set(self._observers)
        if self._publish_clock:
            self._pub_clock.publish(cdr.encode_clock(stamp_ns))
            self.published[Topics.CLOCK] += 1
        q, qd, effort = self.plant.measure()
        state = self._js_encoder.encode(stamp_ns, q, qd, effort)
        if self.timing is not None:
            self.timing.add("js_pub", self.k)  # before the call, as the ping-pong's send time
        self._pub_js.publish(state)
        self.published[Topics.JOINT_STATES] += 1

    # --- the reflexes: joint limits (both modes), deadline (realtime) ---------------------
    def _publish_status(self, text: str) -> None:
        msg = String()
        msg.data = text
        self._pub_error.publish(msg)

    def _raise_reflex(self, reason: str, t: float) -> None:
        """Brake at the current position and ignore commands until ~/error_recovery; ``reason``
        starts with libfranka's name of the reflex, ``t`` [s] is the time of the state that
        raised it."""
        self.reflex = (f"{reason} at t = {t:.3f} s; braking, commands ignored until "
                       "~/error_recovery")
        self._q_hold = self.plant.q.copy()
        if self.timing is not None:
            self.timing.add("reflex", self.k)
        self.log.error(self.reflex)
        self._publish_status(self.reflex)

    def _on_error_recovery(self, request, response):
        response.success = True
        if self.reflex is None:
            response.message = "no error to recover from"
            return response
        response.message = f"recovered from {self.reflex.split(':')[0]}"
        self.reflex = None
        # A joint braked past a limit may stay there and move back inside, not further out.
        self.joint_limits.recover(self.plant.q)
        self.consecutive_missed = 0
        self._armed = False  # re-armed by the next command
        self._tau = self.plant.tau_applied.copy()  # hold the brake's torque until then
        self.log.info(f"error recovery: {response.message}")
        self._publish_status("ok")
        return response

    def destroy_node(self) -> None:
        if self.timing is not None:
            self.timing.save()
            self.timing = None
        super().destroy_node()

    def _finish(self) -> None:
        self.done = True
        if self._rt_timer is not None:
            self._rt_timer.cancel()
        extra = ""
        if self.mode == "realtime":
            extra = f", {self.missing_commands} cycles without a command, {self.late_commands} late"
        self.log.info(f"done: {self.k} samples ({self.k * DT:g} s simulated){extra}")
        if self.finished is not None and not self.finished.done():
            self.finished.set_result(True)


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=(NODE,))
    return run(lambda: [PandaSim()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
