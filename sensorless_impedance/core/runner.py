"""Closed loop without ROS: plant, controller, EKF and momentum observers in lockstep at 1 kHz.

Per sample k (stamp t_k = k dt):

1. the plant's measurement y_k = (q_k, qd_k, effort_k);
2. the controller's command tau_k from y_k and the wrench estimate of sample k-1 (stamped
   t_{k-1}), through the impedance_controller node's pipeline (:mod:`.controller_pipeline`: the
   wrench gate and limits, then the ImpedanceController);
3. the EKF (predicted with the reference of k-1, updated with y_k) and the momentum observers
   (with effort_k, the torque applied over [k-1, k]) give the estimates of sample k;
4. the plant applies tau_k and the operator's wrench h(t_k) over [t_k, t_k+1]; the ground
   truth of that period is stamped t_k.

Deterministic for a given seed. Which wrench closes the impedance loop is ``wrench_source``:
'ekf' (default), 'ekf_commanded_torque', 'momentum', 'truth' or 'none' (stiff position control).

Observers: the paper's EKF, the commanded-torque EKF (:mod:`.ekf_commanded`, input effort_k like
the momentum observers) and the momentum observers, built by the registry of :mod:`.observers`
(each loads its ``calibration`` parameter) and each run through the per-sample pipeline the
observer nodes run (:class:`.observer_pipeline.ObserverPipeline`: observer, health monitor,
wrench J^-T tau_ext), so that a lockstep graph gives the runner's numbers. An optional
``reference`` (:class:`.reference.EquilibriumDriver`) moves the impedance equilibrium along a
scenario's trajectory before the controller's step.

Reflexes: as panda_sim checks the true state after every step and brakes, the runner checks it
(:func:`.safety.plant_fault`: a MuJoCo warning such as mjWARN_BADQACC, a non-finite state, a
joint beyond libfranka's position or velocity limits) and the controller's command (finite, 7
values), and stops: :class:`.reflex.Reflex` carries panda_sim's wording of the reason, the
sample and its time, and the log of the samples before it. A diverged run cannot end as if it
were valid: nobody can forget to check a returned status.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from time import perf_counter_ns

import numpy as np

from .controller_pipeline import ControllerPipeline, SafetyOptions
from .conventions import DT
from .observer_pipeline import ObserverPipeline
from .observers import OBSERVERS, make_observer
from .params import (
    ControllerConfig,
    EkfCommandedConfig,
    EkfConfig,
    MomentumConfig,
    PlantConfig,
    make_config,
)
from .plant import PandaPlant
from .reflex import Reflex
from .robot_model import RobotModel
from .safety import JointLimitMonitor, command_fault, plant_fault
from .sim_loop import stamp_ns
from .stability import LoopGains

#: What may close the impedance loop: an observer of the registry, the truth, or nothing.
WRENCH_SOURCES = (*OBSERVERS, "truth", "none")


@dataclass(frozen=True)
class RunSettings:
    """Everything a closed-loop run needs besides the scenario."""

    controller: ControllerConfig = field(default_factory=lambda: make_config("controller"))
    ekf: EkfConfig = field(default_factory=lambda: make_config("ekf"))
    momentum: MomentumConfig = field(default_factory=lambda: make_config("momentum"))
    plant: PlantConfig = field(default_factory=lambda: make_config("plant"))
    wrench_source: str = "ekf"
    momentum_sweep: tuple[float, ...] = (20.0, 50.0, 100.0, 200.0)
    ekf_commanded: EkfCommandedConfig = field(default_factory=lambda: make_config("ekf_commanded"))
    #: Run the commanded-torque EKF (prefix ekf_commanded_torque_observer).
    commanded_torque_ekf: bool = True
    #: Samples by which every command reaches the plant late (the plant holds the previous one
    #: meanwhile, as a robot or panda_sim in realtime mode does when the loop runs behind).
    command_lag: int = 0
    #: The controller's safety layer (wrench gate and limits, equilibrium limiter): the
    #: impedance_controller node's parameters of the same names.
    safety: SafetyOptions = field(default_factory=SafetyOptions.defaults)

    def __post_init__(self):
        if self.wrench_source not in WRENCH_SOURCES:
            raise ValueError(f"wrench_source: {self.wrench_source!r} is not one of "
                             f"{list(WRENCH_SOURCES)}")
        if self.wrench_source == "ekf_commanded_torque" and not self.commanded_torque_ekf:
            raise ValueError("wrench_source: 'ekf_commanded_torque' needs commanded_torque_ekf")
        if not (isinstance(self.command_lag, int) and 0 <= self.command_lag <= 100):
            raise ValueError(f"command_lag: expected 0..100 samples, got {self.command_lag!r}")


@dataclass
class RunLog:
    """Per-sample arrays of a run; row k is sample k (stamp_ns[k] = k dt in ns)."""

    stamp_ns: np.ndarray
    q: np.ndarray  # measured (N, 7) [rad]
    qd: np.ndarray  # measured (N, 7) [rad/s]
    effort: np.ndarray  # (N, 7) [Nm] torque applied over the period before the sample
    command: np.ndarray  # (N, 7) [Nm]
    reference: np.ndarray  # (N, 21) [qd_d, q_d, int q_d]
    truth_tau: np.ndarray  # (N, 7) [Nm]
    truth_wrench: np.ndarray  # (N, 6)
    q_true: np.ndarray  # (N, 7) true joint positions [rad]
    estimates: dict  # prefix -> (tau (N, 7), wrench (N, 6) or None)
    ekf_nis: np.ndarray  # (N,)
    n: int = 0

    @classmethod
    def allocate(cls, n: int, prefixes: dict) -> RunLog:
        """Arrays for n samples; ``prefixes`` maps observer prefix -> whether it has a wrench."""
        z = lambda *s: np.zeros((n,) + s)
        return cls(np.zeros(n, dtype=np.int64), z(7), z(7), z(7), z(7), z(21), z(7), z(6), z(7),
                   {p: (z(7), z(6) if has_w else None) for p, has_w in prefixes.items()}, z())

    def rows(self, start: int, stop: int) -> RunLog:
        """Samples [start, stop) as a RunLog of views."""
        sl = slice(start, stop)
        return RunLog(self.stamp_ns[sl], self.q[sl], self.qd[sl], self.effort[sl],
                      self.command[sl], self.reference[sl], self.truth_tau[sl],
                      self.truth_wrench[sl], self.q_true[sl],
                      {k: (t[sl], None if w is None else w[sl])
                       for k, (t, w) in self.estimates.items()},
                      self.ekf_nis[sl], stop - start)

    def trimmed(self) -> RunLog:
        return self.rows(0, self.n)


#: wrench_source -> the observer the loop's checks analyse (core.stability.LoopGains); the
#: truth of a scripted operator is exogenous: no observer in the loop.
LOOP_OBSERVER = {**{name: name for name in OBSERVERS}, "truth": "none", "none": "none"}


def momentum_prefix(k_o: float) -> str:
    return f"momentum_observer_ko{k_o:g}"


class ClosedLoop:
    """The whole loop; ``wrench_fn(t) -> (6,)`` is the operator's wrench at the TCP [N, Nm];
    ``reference`` (optional) has ``apply(controller, t)``, called each sample before the
    controller's step (e.g. :class:`.reference.EquilibriumDriver`)."""

    def __init__(self, settings: RunSettings, wrench_fn: Callable[[float], np.ndarray],
                 q0: np.ndarray, dt: float = DT, reference=None):
        self.settings = settings
        self.dt = dt
        self.wrench_fn = wrench_fn
        self.reference = reference
        c = settings.controller
        self.model = RobotModel(armature=c.armature)
        self.plant = PandaPlant(settings.plant, dt)
        self.plant.reset(np.asarray(q0, dtype=float))
        #: The controller's per-sample pipeline (safety layer + ImpedanceController), the
        #: node's; ``controller`` is its ImpedanceController.
        self.pipeline = ControllerPipeline(self.model, c, settings.safety, LoopGains(
            controller=c, ekf=settings.ekf, ekf_commanded=settings.ekf_commanded,
            momentum=settings.momentum, observer=LOOP_OBSERVER[settings.wrench_source]), dt,
            uses_wrench=settings.wrench_source != "none")
        self.controller = self.pipeline.controller
        # One pipeline per observer (registry name -> pipeline), in the order they step. The
        # momentum observer is a bank: row 0 the configured gain, rows 1.. the K_O sweep.
        names = ("ekf", "momentum") + (("ekf_commanded_torque",)
                                       if settings.commanded_torque_ekf else ())
        self.observers: dict[str, ObserverPipeline] = {
            name: ObserverPipeline(make_observer(
                name, getattr(settings, OBSERVERS[name].group), dt, controller=c,
                controller_model=self.model, sweep=settings.momentum_sweep),
                kinematics=self.model)
            for name in names}
        ekf_observer = self.observers["ekf"].observer
        #: The paper's EKF (its filter), and with a calibration its output correction d(q, qd).
        self.ekf = ekf_observer.filter
        self.ekf_correction = ekf_observer.correction
        self.momentum = self.observers["momentum"].observer
        self.mo_model = self.momentum.model
        #: The commanded-torque EKF's filter (None when it does not run).
        self.ekf_commanded = (self.observers["ekf_commanded_torque"].observer.filter
                              if "ekf_commanded_torque" in self.observers else None)
        self.sweep = tuple(momentum_prefix(k) for k in settings.momentum_sweep)
        self.k = 0
        self.h_est = np.zeros(6)
        self.u_prev = None
        #: Observer prefix -> whether its wrench is logged (not for the K_O sweep).
        self.prefixes = {OBSERVERS["ekf"].prefix: True, OBSERVERS["momentum"].prefix: True,
                         **{name: False for name in self.sweep},
                         **{OBSERVERS[n].prefix: True for n in names[2:]}}
        #: Optional (n_steps, 4) array: when set, step k writes the wall time [ns] spent in the
        #: controller, the EKF, the momentum observer and the plant (for the benchmark); a 5th
        #: column, if present, gets the commanded-torque EKF's.
        self.timings: np.ndarray | None = None
        self._pending_ekf_gains = None
        #: Commands computed but not applied yet (command_lag of them), oldest first.
        self._late: list[np.ndarray] = []
        #: The joint limit reflexes at libfranka's limits (panda_sim's default margin, 0).
        self.joint_limits = JointLimitMonitor()

    def step(self, log: RunLog | None = None) -> None:
        """One sample (see the module's docstring); raises :class:`.reflex.Reflex` (and logs
        nothing of the sample) if the command is not finite or the state after the step trips
        :func:`.safety.plant_fault`."""
        k, dt = self.k, self.dt
        plant, s = self.plant, self.settings
        timings = self.timings
        q, qd, effort = plant.measure()
        if k == 0:
            self.pipeline.reset(q)
        if self.reference is not None:  # a scripted equilibrium: not bounded by the limiter
            self.reference.apply(self.controller, k * dt)
        t0 = perf_counter_ns()
        # The estimate of sample k-1 stamped t_{k-1}, through the node's gate and limits.
        tau = self.pipeline.step(stamp_ns(k, dt), q, qd, self.h_est, stamp_ns(k - 1, dt))
        t1 = perf_counter_ns()
        fault = command_fault(tau)
        if fault is not None:
            raise Reflex(f"command of the controller {fault}", k, k * dt)
        # Observers of sample k (each pipeline: observer, health monitor, wrench J^-T tau as the
        # observer nodes compute it); the paper's EKF with the reference of k-1.
        observers = self.observers
        J = self.model.jacobian(q)
        observers["ekf"].step(q, qd, effort, self.u_prev, jacobian=J)
        if self._pending_ekf_gains is not None:
            # u_k (below) is the first reference computed with the new gains.
            self.ekf.set_pid_gains(*self._pending_ekf_gains)
            self._pending_ekf_gains = None
        t2 = perf_counter_ns()
        self.u_prev = self.controller.reference()
        observers["momentum"].step(q, qd, effort, jacobian=J)
        t3 = perf_counter_ns()
        for name in tuple(observers)[2:]:  # the commanded-torque EKF, when it runs
            observers[name].step(q, qd, effort, jacobian=J)
        t_cmd = perf_counter_ns() - t3
        t = k * dt
        h_true = self.wrench_fn(t)
        q_true = plant.q.copy()
        t4 = perf_counter_ns()
        applied = tau
        if s.command_lag:
            if k == 0:  # before the first command: the plant holds the torque it had
                self._late = [plant.tau_applied.copy() for _ in range(s.command_lag)]
            self._late.append(tau.copy())
            applied = self._late.pop(0)
        plant.step(applied, h_true)
        if timings is not None and k < len(timings):
            row = (t1 - t0, t2 - t1, t3 - t2, perf_counter_ns() - t4)
            timings[k, :4] = row
            if timings.shape[1] > 4:
                timings[k, 4] = t_cmd
        fault = plant_fault(plant, self.joint_limits)
        if fault is not None:  # the state of sample k + 1 tripped it
            raise Reflex(fault, k + 1, (k + 1) * dt)
        if s.wrench_source in observers:
            self.h_est = observers[s.wrench_source].estimate.wrench.copy()
        elif s.wrench_source == "truth":
            self.h_est = plant.truth_wrench.copy()
        else:
            self.h_est = np.zeros(6)
        if log is not None:
            i = log.n
            log.stamp_ns[i] = int(round(t * 1e9))
            log.q[i], log.qd[i], log.effort[i] = q, qd, effort
            log.command[i] = tau
            log.reference[i] = self.u_prev
            log.truth_tau[i] = plant.truth_tau_ext
            log.truth_wrench[i] = plant.truth_wrench
            log.q_true[i] = q_true
            log.ekf_nis[i] = self.ekf.nis
            for name, pipeline in observers.items():
                tau_log, wrench_log = log.estimates[OBSERVERS[name].prefix]
                tau_log[i] = pipeline.estimate.tau_ext
                wrench_log[i] = pipeline.estimate.wrench
            r_bank = self.momentum.bank
            for j, name in enumerate(self.sweep, start=1):
                log.estimates[name][0][i] = r_bank[j]
            log.n += 1
        self.k += 1

    def set_controller_config(self, config: ControllerConfig) -> None:
        """New controller gains from the next sample on, checked as the node checks them
        (:meth:`.controller_pipeline.ControllerPipeline.check_config`, at the last measured q);
        the EKF's model follows them exactly from the first prediction that spans a command
        computed with them (one sample later).

        Raises:
            ValueError: the gains are refused (with the reason); the ones in force stay.
        """
        reason = self.pipeline.configure(config)
        if reason is not None:
            raise ValueError(f"controller gains refused: {reason}")
        self._pending_ekf_gains = (config.kp, config.kd, config.ki)

    def run(self, n_steps: int, progress: Callable[[int], None] | None = None,
            on_block: Callable[[RunLog], None] | None = None, block: int = 1000) -> RunLog:
        """Run n_steps samples. Every ``block`` samples, ``progress(block)`` is called and
        ``on_block`` gets the block's rows (e.g. to stream them to a bag writer).

        Raises:
            Reflex: the run stopped (see :meth:`step`); the samples before it have been handed
                to ``progress`` and ``on_block`` and are in its ``log``.
        """
        log = RunLog.allocate(n_steps, self.prefixes)
        start = 0
        try:
            for i in range(n_steps):
                self.step(log)
                if (i + 1) % block == 0 or i + 1 == n_steps:
                    if progress is not None:
                        progress(i + 1 - start)
                    if on_block is not None:
                        on_block(log.rows(start, i + 1))
                    start = i + 1
        except Reflex as reflex:
            if log.n > start:
                if progress is not None:
                    progress(log.n - start)
                if on_block is not None:
                    on_block(log.rows(start, log.n))
            reflex.log = log.trimmed()
            raise
        return log.trimmed()
