"""``ekf_observer``: an external-torque observer as a node (parameter ``observer``): the paper's
EKF ('ekf'), the momentum observer ('momentum') or the commanded-torque EKF
('ekf_commanded_torque'), each with the model (and optional ``calibration``) the runner gives it.

Run it once per observer, side by side::

    ros2 run sensorless_impedance ekf_observer
    ros2 run sensorless_impedance ekf_observer --ros-args -r __node:=momentum_observer

(a node named after an observer's prefix, e.g. ``momentum_observer``, defaults to that observer
and reads that section of config/panda.yaml). Subscribes /joint_states and, for the EKF,
/impedance_controller/reference
(the position controller's [qd_d; q_d; int q_d], its input) and /parameter_events (the
controller's kp, kd, ki are in the EKF's model: it reads them from the controller at start and
follows their changes, at its next cycle boundary, keeping its state, so the estimate does not
jump). Publishes under /ekf_observer/ or /momentum_observer/, stamped with the joint state's
header.stamp:

- external_joint_torques (sensor_msgs/JointState, effort = tau_ext [Nm], the torque the
  environment applies to the joints);
- external_wrench_in_base_frame (geometry_msgs/WrenchStamped, J^-T tau_ext, base frame, at the
  TCP [N, Nm]);
- diagnostics (EKFs only; std_msgs/Float64MultiArray, data = [|innovation of qd| [rad/s],
  |innovation of q| [rad], NIS [-]] of one filter step, labelled in layout.dim), published right
  after the estimate of the first step and then of every ``diagnostics_period``-th (default 10).

The paper's EKF processes joint state k with the reference of sample k-1: in lockstep it takes
the references in order (one per joint state, reliable), in realtime the newest one. A filter
that starts after the controller (realtime) takes its int q from the reference's int q_d. With a
calibration, its estimate is corrected by the controller's compensation error
(core.observers.CompensationResidual), for which it also reads the controller's armature and
compensation switches. The momentum observer and the commanded-torque EKF take the effort of the
joint state (the torque applied over the last period) instead.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import ParameterEvent
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.formats import cdr
from sensorless_impedance.core.config_file import NODE_GROUPS, NODE_ONLY_PARAMS, node_specs
from sensorless_impedance.core.controller import wrench_from_joint_torques
from sensorless_impedance.core.conventions import (
    BASE_FRAME,
    DT,
    JOINT_NAMES,
    N_JOINTS,
    OBSERVER_PREFIX,
    Q_READY,
    Topics,
)
from sensorless_impedance.core.ekf import PaperEKF
from sensorless_impedance.core.ekf_commanded import CommandedTorqueEKF
from sensorless_impedance.core.momentum_observer import MomentumObserver, momentum_terms
from sensorless_impedance.core.observers import CompensationResidual, observer_model
from sensorless_impedance.core.params import CONTROLLER_SPECS, make_config
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.safety import EkfHealth, JointStateGate

from . import qos
from .parameters import ParameterSet, descriptor
from .runtime import FastLogger, Throttle, parse_args, run, take_waiting

NODE = "ekf_observer"
#: config/panda.yaml section (= topic prefix) and core group of each observer kind.
SECTION = dict(OBSERVER_PREFIX)
GROUP = {kind: NODE_GROUPS[section] for kind, section in SECTION.items()}
PID_NAMES = ("kp", "kd", "ki")
#: What the paper's EKF reads from the controller: its PID gains (in the filter's model) and
#: what its compensation error under a calibrated model depends on (read once).
CONTROLLER_NAMES = PID_NAMES + ("armature", "compensate_gravity", "compensate_friction")
_CONTROLLER_SPECS = {s.name: s for s in CONTROLLER_SPECS}
_PID_SPECS = {n: _CONTROLLER_SPECS[n] for n in PID_NAMES}
_DT_NS = int(round(DT * 1e9))
_SERVICE_POLL_S = 0.05  # wall-clock period of the look for the controller's parameters [s]
#: layout.dim of the diagnostics message.
DIAGNOSTICS_DIMS = (("innovation_norm_qd,innovation_norm_q,nis", 3, 3),)


def _absolute(name: str) -> str:
    return name if not name or name.startswith("/") else "/" + name


class ObserverNode(Node):
    """The observer node. The default of ``observer`` comes from the node's name."""

    def __init__(self, node_name: str = NODE, **kwargs):
        super().__init__(node_name, **kwargs)
        #: The node's logger without rclpy's per-call frame inspection (runtime.FastLogger).
        self.log = FastLogger(self.get_logger())
        default_kind = next((k for k, v in SECTION.items() if v == self.get_name()), "ekf")
        kind_spec = next(s for s in NODE_ONLY_PARAMS[SECTION[default_kind]] if s.name == "observer")
        self.declare_parameter("observer", kind_spec.default, descriptor(kind_spec))
        kind = self.get_parameter("observer").value
        if kind not in OBSERVER_PREFIX:
            raise ValueError(f"{self.get_fully_qualified_name()}: observer: {kind!r} is not one "
                             f"of {list(OBSERVER_PREFIX)}")
        self.kind = kind
        self.prefix = OBSERVER_PREFIX[kind]
        specs = tuple(s for s in node_specs(SECTION[kind]) if s.name != "observer")
        self.params = ParameterSet(self, specs, group=GROUP[kind])
        settings = self.params.active
        self.mode = settings.node["mode"]
        cfg = settings.core
        self.model = observer_model(cfg.armature, cfg.calibration)

        stream = qos.stream_qos(self.mode)
        self._pub_tau = self.create_publisher(JointState, Topics.estimate_torques(self.prefix),
                                              stream)
        self._pub_wrench = self.create_publisher(WrenchStamped,
                                                 Topics.estimate_wrench(self.prefix), stream)
        self.published = {Topics.estimate_torques(self.prefix): 0,
                          Topics.estimate_wrench(self.prefix): 0}
        self._js: deque[JointState] = deque()
        self._refs: deque[np.ndarray] = deque()
        self._first = True
        self.cycles = 0
        #: Checks of the joint states (refusals counted by reason).
        self.gate = JointStateGate(need_effort=kind != "ekf",
                                   max_gap_samples=settings.node["max_joint_state_gap"])
        #: Restarts of the filter at the first sample after a gap in the joint states.
        self.restarts = 0
        #: Realtime, paper EKF: joint state k is processed when the reference of k arrives
        #: (process_on_reference; 'auto' is decided at the first joint state, see _decide_deferred).
        choice = settings.node.get("process_on_reference", "never")  # the paper EKF's only
        self._deferred = kind == "ekf" and self.mode == "realtime" and choice == "always"
        self._deferred_decided = choice != "auto"

        self.ekf: PaperEKF | None = None
        self.ekf_commanded: CommandedTorqueEKF | None = None
        self.momentum: MomentumObserver | None = None
        self._correction: CompensationResidual | None = None
        self.gains_known = True
        if kind == "ekf":
            self._setup_ekf(cfg, settings.node["controller_node"], stream)
        elif kind == "ekf_commanded_torque":
            self.ekf_commanded = CommandedTorqueEKF(self.model, cfg, DT)
            self._setup_diagnostics(stream)
        else:
            self.momentum = MomentumObserver(self.model, cfg.k_o, DT)
        # The 1 kHz streams travel as CDR bytes (raw=True, and bytes published): rclpy's
        # conversion between its message objects and C structs costs 10-30 us per message here.
        self._sub_js = self.create_subscription(JointState, Topics.JOINT_STATES,
                                                self._on_joint_state, stream, raw=True)
        #: Realtime with ``process_on_reference``: steps postponed to the next reference (the
        #: next joint state was already out, see _on_reference and _on_joint_state), and the
        #: steps waiting there now: (sample, input), in order.
        self.postponed_steps = 0
        self._postponed: list[tuple] = []
        self._warm_up(cfg)
        self._js_decoder = cdr.JointStateDecoder(JOINT_NAMES)
        self._tau_encoder = cdr.JointStateEncoder(JOINT_NAMES)
        self._wrench_encoder = cdr.WrenchStampedEncoder(BASE_FRAME)
        #: Log throttles (one line per second at most from the 1 kHz path).
        self._say_refused = Throttle()
        self._say_health = Throttle()
        #: References that did not decode or had the wrong length, and why the last one.
        self.refused_references = 0
        self.last_reference_fault = ""
        self._h = np.zeros(6)  # the wrench estimate of the sample [N, Nm] (encoded at once)

    # --- set-up ---------------------------------------------------------------------------
    def _setup_ekf(self, cfg, controller_node: str, stream) -> None:
        self._pid = {s.name: np.array(s.default) for s in _PID_SPECS.values()}
        self._pid_pending: dict[str, np.ndarray] = {}
        # Announced changes: (stamp [ns] of the event, {name: gains}), applied when the joint
        # state to process is stamped more than one sample after the event.
        self._pid_changes: list[tuple[int, dict[str, np.ndarray]]] = []
        self._last_stamp_ns = 0
        self._pid_from_events: set[str] = set()
        self.ekf = PaperEKF(self.model, cfg, tuple(self._pid[n] for n in PID_NAMES), DT)
        self._setup_diagnostics(stream)
        self.create_subscription(Float64MultiArray, Topics.REFERENCE, self._on_reference, stream,
                                 raw=True)
        self._ref_decoder = cdr.Float64MultiArrayDecoder(3 * N_JOINTS)
        self.controller_node = _absolute(controller_node)
        if not self.controller_node:
            self._set_controller(make_config("controller"))
        else:
            self.gains_known = False
            self.create_subscription(ParameterEvent, "/parameter_events", self._on_parameter_event,
                                     qos.PARAMETER_EVENTS)
            self._param_client = AsyncParameterClient(self, self.controller_node)
            self._gains_timer = self.create_timer(
                _SERVICE_POLL_S, self._request_gains, clock=Clock(clock_type=ClockType.STEADY_TIME))
            self._gains_request = None

    def _warm_up(self, cfg) -> None:
        """A few steps of a throwaway observer (and its health check), before the loop: numba
        loads (or compiles) each kernel at its first call, 0.2-0.5 s in all, which must not fall
        in the first cycles of the loop (in realtime mode the plant would hold an old command
        for hundreds of cycles)."""
        q, z = np.array(Q_READY), np.zeros(N_JOINTS)
        if self.ekf is not None or self.ekf_commanded is not None:
            kf = PaperEKF(self.model, cfg, tuple(self._pid[n] for n in PID_NAMES), DT) \
                if self.ekf is not None else CommandedTorqueEKF(self.model, cfg, DT)
            u = np.concatenate((z, q, z)) if self.ekf is not None else z
            health = EkfHealth()
            for _ in range(3):
                kf.step(z, q, u)
                health.check(kf, z, q)
        else:
            observer = MomentumObserver(self.model, self.momentum.k_o, DT)
            for _ in range(2):
                observer.step(*momentum_terms(self.model, q, z), z)
        wrench_from_joint_torques(self.model.jacobian(q), z)

    def _setup_diagnostics(self, stream) -> None:
        opts = self.params.active.node
        #: The filter's health monitor (core.safety.EkfHealth).
        self.health = EkfHealth(opts["nis_window"], opts["nis_false_alarm"], opts["nis_scale"])
        self._pub_health = self.create_publisher(DiagnosticStatus, Topics.health(self.prefix),
                                                 qos.LOW_RATE)
        self._pub_diag = self.create_publisher(Float64MultiArray,
                                               Topics.diagnostics(self.prefix), stream)
        self.published[Topics.diagnostics(self.prefix)] = 0
        self._diag_encoder = cdr.Float64MultiArrayEncoder(3, DIAGNOSTICS_DIMS)
        self._diag = np.zeros(3)
        self._diag_period = opts["diagnostics_period"]
        self._diag_countdown = 1  # filter steps until the next diagnostics message

    def _set_controller(self, config) -> None:
        """The controller's configuration is known: its model (whose B(q) shapes its PID) and
        its compensation error model, if needed."""
        controller_model = RobotModel(armature=config.armature)
        if self.ekf is not None:
            self.ekf.set_pid_model(controller_model)
        if self.model.calibration is not None:
            self._correction = CompensationResidual(controller_model, self.model, config)

    def _request_gains(self) -> None:
        if self._gains_request is not None or not self._param_client.services_are_ready():
            return
        self._gains_request = self._param_client.get_parameters(list(CONTROLLER_NAMES))
        self._gains_request.add_done_callback(self._on_gains)

    def _on_gains(self, future) -> None:
        try:
            values = future.result().values
        except Exception as e:  # noqa: BLE001 (a failed service call: ask again)
            self.log.warning(f"reading the PID gains of {self.controller_node} failed: "
                             f"{e!r}; retrying")
            self._gains_request = None
            return
        given = {n: parameter_value_to_python(v) for n, v in zip(CONTROLLER_NAMES, values)}
        try:
            config = make_config("controller", given, where=self.controller_node)
        except ValueError as e:
            self.log.error(f"the parameters of {self.controller_node} are not usable: {e}")
            return
        self._gains_timer.cancel()
        self._set_controller(config)
        for name in PID_NAMES:
            if name in self._pid_from_events:
                continue  # a change announced since is newer
            self._set_gain(name, given[name])
        self.gains_known = True
        self.log.info(f"PID gains of {self.controller_node}: "
                      + ", ".join(f"{n} {self._pending_or_active(n).tolist()}"
                                  for n in PID_NAMES))
        self._try_process()

    def _pending_or_active(self, name: str) -> np.ndarray:
        return self._pid_pending.get(name, self._pid[name])

    def _set_gain(self, name: str, value, into: dict | None = None) -> None:
        try:
            gains = np.array(_PID_SPECS[name].validate(value))
        except ValueError as e:
            self.log.error(f"ignoring {self.controller_node}'s {e}")
            return
        (self._pid_pending if into is None else into)[name] = gains

    def _on_parameter_event(self, event: ParameterEvent) -> None:
        """The controller applies a change from its first joint state stamped after the event
        (sample m); command m is the first computed with it, and the EKF's prediction over
        [m, m+1] (when processing joint state m+1) is the first to use it."""
        if event.node != self.controller_node:
            return
        change: dict[str, np.ndarray] = {}
        for p in list(event.new_parameters) + list(event.changed_parameters):
            if p.name in _PID_SPECS:
                self._pid_from_events.add(p.name)
                self._set_gain(p.name, parameter_value_to_python(p.value), into=change)
        if change:
            stamp = event.stamp.sec * 1_000_000_000 + event.stamp.nanosec
            if stamp > self._last_stamp_ns + 1_000_000_000:
                stamp = -1  # not on the plant's clock: apply at the next sample
            self._pid_changes.append((stamp, change))

    # --- inputs ---------------------------------------------------------------------------
    def _on_reference(self, data: bytes) -> None:
        try:
            u = self._ref_decoder.decode(data)
            if u.size != 3 * N_JOINTS:
                raise ValueError(f"{u.size} values (expected {3 * N_JOINTS})")
            if not np.isfinite(u).all():
                raise ValueError("not finite")
        except ValueError as e:
            self.refused_references += 1
            self.last_reference_fault = str(e)
            if self._say_refused():
                self.log.warning(f"reference refused ({self.refused_references} so "
                                 f"far): {e}")
            return
        u = u.copy()
        newer = []
        if self.mode == "realtime":
            if self._deferred and self._js and self._refs:
                # This is (normally) the reference of the pending joint state k, published right
                # after its command (so in one process after the plant's receipt of it): process
                # k now, with the reference of k-1. If joint state k+1 is already out (this
                # reference came late in the cycle), the controller's callback for k+1 and then
                # the plant's for its command are still to come: step k at the next reference,
                # not in front of them (in one process, ~150-300 us on the command's path).
                newer = list(take_waiting(self._sub_js.handle, self._sub_js.msg_type))
                self._process_pending(self._refs[0], postpone=len(newer) == 1)
            elif self._deferred and self._postponed:
                self._run_postponed()
            self._refs.clear()
        self._refs.append(u)
        for data, _ in newer:  # k+1 pending (or, two or more behind, processed)
            self._on_joint_state(data)
        if not self._deferred:
            self._try_process()

    def _decide_deferred(self) -> None:
        """process_on_reference 'auto': on when the controller node is on this node's executor
        (one process, one thread of callbacks), where the filter's step would otherwise run
        between the controller's command and the plant's receipt of it."""
        self._deferred_decided = True
        executor = self.executor
        if not (self.ekf is not None and self.mode == "realtime" and executor is not None
                and self.controller_node):
            return
        local = {n.get_fully_qualified_name() for n in executor.get_nodes()}
        self._deferred = self.controller_node in local
        if self._deferred:
            self.log.info(f"{self.controller_node} shares this executor: each joint state is "
                          "processed when its reference arrives (process_on_reference 'auto')")

    def _on_joint_state(self, data: bytes) -> None:
        if not self._deferred_decided:
            self._decide_deferred()
        sample = self.gate.check_message(self._js_decoder, data)
        if sample is None:
            if self._say_refused():
                self.log.warning(self.gate.refusal())
            return
        if self.mode == "realtime":
            if self._js:
                if self._deferred and self._refs:
                    # Its reference has not come (yet, or lost): with the input it has, at the
                    # next reference, not here, where in one process the controller's callback
                    # for this joint state and the plant's for its command may still be queued.
                    self._process_pending(self._refs[0], postpone=True)
                self._js.clear()  # never process behind time
            if self.ekf is not None and not self._refs:
                return  # no reference of a previous sample yet: the filter starts later
        self._js.append((self.gate.last_stamp_ns, *sample, self.gate.after_gap))
        if self._deferred:
            return
        self._try_process()

    # --- the loop -------------------------------------------------------------------------
    def _try_process(self) -> None:
        while self._js and self.gains_known:
            # In realtime the first sample has a reference too (a joint state that comes
            # before any is dropped): a filter that starts after the controller takes its int q
            # from it (see _process).
            if self.ekf is not None and (not self._first or self.mode == "realtime"):
                if not self._refs:
                    return  # the reference of the previous sample is not in yet
                u = self._refs[0] if self.mode == "realtime" else self._refs.popleft()
            else:
                u = None
            self._process(self._js.popleft(), u)

    def _process_pending(self, u: np.ndarray, postpone: bool = False) -> None:
        """Realtime with ``process_on_reference``: the pending joint state, with input u, after
        the steps postponed before it; with ``postpone``, at the next reference (or the next step
        not postponed). At most one step waits: a second one runs the first now."""
        if not self.gains_known:
            return
        sample = self._js.popleft()
        if postpone:
            self.postponed_steps += 1
            if self._postponed:
                self._run_postponed()  # two behind: the older one now
            self._postponed.append((sample, u))
        else:
            self._run_postponed()
            self._process(sample, u)

    def _run_postponed(self) -> None:
        while self._postponed:
            self._process(*self._postponed.pop(0))

    def _apply_pending(self) -> None:
        """At a cycle boundary: new parameters, and the PID gains now in the commands."""
        settings = self.params.take_pending()
        if self.ekf is not None:
            if settings is not None:
                self.ekf.set_config(settings.core)
            while self._pid_changes and self._stamp_ns > self._pid_changes[0][0] + _DT_NS:
                self._pid_pending.update(self._pid_changes.pop(0)[1])
            if self._pid_pending:
                self._pid.update(self._pid_pending)
                self._pid_pending = {}
                self.ekf.set_pid_gains(*(self._pid[n] for n in PID_NAMES))
        elif settings is not None and self.ekf_commanded is not None:
            self.ekf_commanded.set_config(settings.core)
        elif settings is not None:
            self.momentum.set_gain(settings.core.k_o)

    def _process(self, sample, u_prev: np.ndarray | None) -> None:
        # validated, in URDF order (JointStateGate); after_gap: the first sample after a gap
        self._stamp_ns, q, qd, effort, after_gap = sample
        self._apply_pending()
        self._last_stamp_ns = self._stamp_ns
        if after_gap:
            # No prediction over the gap as one step: restart at this sample, keeping the
            # external-torque estimate (the best guess of it across the gap).
            self.restarts += 1
            self.log.warning(f"joint states resume after a gap: filter restarted at the "
                             f"measurement (restart {self.restarts})")
        if self.ekf is not None:
            if (after_gap or not self.ekf.initialized) and u_prev is not None:
                # Started (or restarted) after the controller: the filter's int q must be the
                # controller's, which integrates q since ITS first sample; take it equal to the
                # reference's int q_d (zero integral error assumed), else Ki times the missed
                # integral (hundreds of Nm after a few seconds) would appear as tau_ext.
                self.ekf.reset(qd, q, int_q=u_prev[2 * N_JOINTS:] + DT * q,
                               tau_ext=self.ekf.tau_ext.copy() if after_gap else None)
            else:
                self.ekf.step(qd, q, u_prev)
            self._check_health(self.ekf, qd, q)
            tau = self.ekf.tau_ext
            if self._correction is not None:
                tau = tau - self._correction(q, qd)
        elif self.ekf_commanded is not None:
            if after_gap:
                self.ekf_commanded.reset(qd, q, tau_ext=self.ekf_commanded.tau_ext.copy())
            else:
                self.ekf_commanded.step(qd, q, effort)
            self._check_health(self.ekf_commanded, qd, q)
            tau = self.ekf_commanded.tau_ext
        else:
            if after_gap:
                self.momentum.reset()  # its momentum integral has a hole: start it again
            p, beta = momentum_terms(self.model, q, qd)
            tau = self.momentum.step(p, beta, effort)
        self._first = False
        h = wrench_from_joint_torques(self.model.jacobian(q), tau, out=self._h)
        self.cycles += 1

        stamp_ns = self._stamp_ns
        # The wrench first: the controller waits for it, the torques are for the record.
        self._pub_wrench.publish(self._wrench_encoder.encode(stamp_ns, h[:3], h[3:]))
        self._pub_tau.publish(self._tau_encoder.encode(stamp_ns, None, None, tau))
        self.published[Topics.estimate_torques(self.prefix)] += 1
        self.published[Topics.estimate_wrench(self.prefix)] += 1
        kf = self.ekf if self.ekf is not None else self.ekf_commanded
        if kf is None:
            return
        self._diag_countdown -= 1
        if self._diag_countdown == 0:  # the first step's, then every diagnostics_period-th
            self._diag_countdown = self._diag_period
            y, d = kf.y, self._diag
            d[0] = np.sqrt(y[:N_JOINTS] @ y[:N_JOINTS])
            d[1] = np.sqrt(y[N_JOINTS:] @ y[N_JOINTS:])
            d[2] = kf.nis
            self._pub_diag.publish(self._diag_encoder.encode(d))
            self.published[Topics.diagnostics(self.prefix)] += 1

    def _check_health(self, kf, qd: np.ndarray, q: np.ndarray) -> None:
        """After the filter's step: recover it if it diverged or its covariance went bad, and
        say so (throttled log, one DiagnosticStatus on the health topic per recovery)."""
        reason = self.health.check(kf, qd, q)
        if reason is None:
            return
        if self._say_health():
            self.log.warning(reason)
        h = self.health
        status = DiagnosticStatus(level=DiagnosticStatus.WARN, name=self.get_name(),
                                  message=reason, hardware_id=self.prefix)
        status.values = [KeyValue(key="stamp_ns", value=str(self._stamp_ns)),
                         KeyValue(key="divergences", value=str(h.divergences)),
                         KeyValue(key="repairs", value=str(h.repairs)),
                         KeyValue(key="resets", value=str(h.resets))]
        self._pub_health.publish(status)

    @property
    def pid_gains(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(kp, kd, ki) in the EKF's model now."""
        return tuple(self._pid[n].copy() for n in PID_NAMES)


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=tuple(SECTION.values()))
    return run(lambda: [ObserverNode()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
