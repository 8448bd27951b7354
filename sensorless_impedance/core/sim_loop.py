"""The simulated robot's per-sample logic, ROS-free: what panda_sim does between receiving a
command and publishing the next joint state.

Per sample k (stamp t_k = k dt) the plant applies a torque and the operator's wrench h(t_k) (the
scenario's, plus a wrench applied from outside while it lasts) over [t_k, t_k+1]; which torque
depends on the mode:

- ``lockstep``: the command for joint state k (the first received after it, one per sample),
  once the estimates of sample k of the awaited observers are in (:meth:`SimLoop.ready`);
- ``realtime``: at each tick of a 1 kHz clock, the newest command received (a zero-order hold).
  A cycle is fresh if a command arrived since the last tick; cycles without one are counted as
  missing, extra commands in a cycle as late. As a Panda does, after ``max_missed_cycles``
  consecutive cycles without a fresh command (counted from the first command) the
  communication_constraints_violation reflex is raised.

In both modes, after every step the true state is checked (:func:`.safety.plant_fault`: a
MuJoCo warning or a non-finite state, simulation_unstable; a joint beyond libfranka's limits
less ``joint_limit_margin``, or faster than its velocity limit). A reflex brakes (holds the
position of that moment with high damping, :meth:`.plant.PandaPlant.brake_torque`) and ignores
commands (in lockstep the plant still takes one per sample, and applies the brake instead) until
:meth:`SimLoop.recover`; then a joint left past a limit may move back inside, not further out,
and the plant holds the torque it applied last until the next command.

A command that is not 7 finite values is refused and the torque applied so far is held; a wrench
applied from outside beyond max_applied_force / max_applied_torque (or not finite) is refused and
the wrench applied before stays. Faults are counted (:class:`.faults.FaultCounter`),
never logged here.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from .conventions import BASE_FRAME, DT, Q_READY
from .faults import FaultCounter
from .operator import Scenario, ScriptedOperator
from .params import PlantConfig, make_config
from .plant import PandaPlant
from .safety import JointLimitMonitor, applied_wrench_fault, command_fault, plant_fault

MODES = ("lockstep", "realtime")
#: Window of the control command success rate [cycles].
SUCCESS_WINDOW = 100


def stamp_ns(k: int, dt: float = DT) -> int:
    """The stamp [ns] of sample k (t_k = k dt), as panda_sim stamps its messages and the runner
    its log."""
    return int(round(k * dt * 1e9))


def plant_config(config: PlantConfig, scenario: Scenario | None) -> PlantConfig:
    """The plant options with the scenario's table, if it has one (as the experiment does)."""
    if scenario is None or not scenario.surface:
        return config
    return make_config("plant", {"surface": True,
                                 "surface_height": float(scenario.surface["height"])},
                       base=config)


class SimLoop:
    """The plant, its operator and its reflexes, stepped one sample at a time.

    Args:
        plant: the plant, reset at its initial configuration.
        operator: the scenario's wrench, or None for none.
        mode: 'lockstep' or 'realtime' (see the module's docstring).
        n_steps: samples of the run (None: until stopped).
        observers: lockstep: the observers whose estimate of sample k the step waits for.
        max_missed_cycles: realtime: consecutive cycles without a command that raise the
            communication reflex.
        joint_limit_margin: distance inside libfranka's position limits of the reflex [rad].
        dt: sample period [s].

    Attributes:
        k: index of the sample measured last (the next one the plant steps from).
        started: the run has started (commands are awaited).
        done: the run's samples are all stepped.
        reflex: the reflex in force (its message), or None.
        reflexes: the reflexes raised (FaultCounter, kind 'reflex').
        faults: the inputs refused ('command', 'unexpected_command', 'estimate').
        rejected_commands, last_command_fault: commands refused and the last reason.
        ignored_commands: commands received while a reflex held the plant.
        refused_wrenches, last_wrench_refusal: applied wrenches refused and the last reason.
        applied_from: simulated time [s] from which the last applied wrench acts (None: none).
        commands_in_cycle: realtime: commands received since the last tick.
        missing_commands, late_commands: realtime: cycles without a fresh command, surplus
            commands.
        consecutive_missed: realtime: consecutive cycles without a command (once armed).
    """

    def __init__(self, plant: PandaPlant, operator: ScriptedOperator | None, mode: str,
                 n_steps: int | None = None, observers: tuple[str, ...] = (),
                 max_missed_cycles: int = 1, joint_limit_margin: float = 0.0, dt: float = DT):
        if mode not in MODES:
            raise ValueError(f"mode: {mode!r} is not one of {list(MODES)}")
        self.plant, self.operator, self.mode, self.dt = plant, operator, mode, dt
        self.n_steps = n_steps
        self.observers = tuple(observers) if mode == "lockstep" else ()
        self.max_missed_cycles = max_missed_cycles
        #: The joint position and velocity limit reflexes, checked after every step.
        self.joint_limits = JointLimitMonitor(joint_limit_margin)
        self.k = 0
        self.started = self.done = False
        self.reflex: str | None = None
        self.reflexes = FaultCounter()
        self.faults = FaultCounter()
        self.rejected_commands = self.ignored_commands = self.refused_wrenches = 0
        self.last_command_fault = self.last_wrench_refusal = ""
        self.applied_from: float | None = None
        self.commands_in_cycle = self.missing_commands = self.late_commands = 0
        self.consecutive_missed = 0
        self._armed = False
        self._fresh: deque[bool] = deque(maxlen=SUCCESS_WINDOW)
        self._h = np.zeros(6)  # wrench applied over the step [N, Nm]
        self._applied = np.zeros(6)  # wrench applied from outside [N, Nm]
        self._applied_until = -math.inf  # [s] of simulated time
        self._tau = plant.tau_applied.copy()  # realtime: the held command [Nm]
        self._cmd = np.zeros_like(self._tau)  # lockstep: the command for sample k [Nm]
        self._have_cmd = False
        self._missing: set[str] = set(self.observers)
        self._q_hold = plant.q.copy()

    @classmethod
    def for_scenario(cls, scenario: Scenario | None, config: PlantConfig, mode: str,
                     duration: float = 0.0, **kwargs) -> SimLoop:
        """The loop of a scenario (None: no operator, from the ready pose, until stopped):
        its plant (with its table) reset at its initial configuration, its operator bounded by
        the plant's max_applied_force and max_applied_torque; ``duration`` [s] (0: the
        scenario's); ``kwargs`` as the constructor's."""
        dt = kwargs.get("dt", DT)
        operator = (ScriptedOperator(scenario, config.max_applied_force,
                                     config.max_applied_torque, dt) if scenario else None)
        duration = duration or (scenario.duration if scenario else math.inf)
        plant = PandaPlant(plant_config(config, scenario), dt)
        plant.reset(np.array(scenario.initial_configuration if scenario else Q_READY))
        n_steps = int(round(duration / dt)) if math.isfinite(duration) else None
        return cls(plant, operator, mode, n_steps, **kwargs)

    @property
    def stamp_ns(self) -> int:
        """The stamp [ns] of sample k."""
        return stamp_ns(self.k, self.dt)

    @property
    def last(self) -> bool:
        """Sample k is past the run's end (nothing more is measured)."""
        return self.n_steps is not None and self.k >= self.n_steps

    def measured(self) -> None:
        """Sample k has been measured (published): lockstep waits for its inputs again."""
        self._missing = set(self.observers)

    # --- inputs ---------------------------------------------------------------------------
    def check_command(self, tau: np.ndarray | None, reason: str | None) -> np.ndarray:
        """The torque a received command stands for: ``tau`` if ``reason`` (why it did not
        decode) is None and it is 7 finite values, else the torque applied now (refused,
        counted)."""
        if reason is None:
            reason = command_fault(tau)
        if reason is None:
            return tau
        self.rejected_commands += 1
        self.last_command_fault = reason
        self.faults.count("command", f"command refused ({self.rejected_commands} so far), "
                          f"holding the previous one: {reason}")
        return self.plant.tau_applied

    def command_realtime(self, tau: np.ndarray) -> bool:
        """Realtime: the newest command (held from the next tick on); False if a reflex
        ignores it."""
        if self.reflex is not None:
            self.ignored_commands += 1
            return False
        self._tau[:] = tau
        self.commands_in_cycle += 1
        return True

    def command_lockstep(self, tau: np.ndarray) -> bool:
        """Lockstep: the command for sample k; whether the step may now be taken (:meth:`ready`).
        A command while none is awaited is ignored (counted)."""
        if not self.started or self.done or self._have_cmd:
            self.faults.count("unexpected_command", "command received while none was awaited: "
                              "ignored")
            return False
        self._cmd[:] = tau
        self._have_cmd = True
        return self.ready()

    def estimate(self, observer: str, stamp: int) -> bool:
        """Lockstep: an estimate of ``observer`` stamped ``stamp`` [ns]; whether the step may now
        be taken."""
        if stamp == self.stamp_ns:
            self._missing.discard(observer)
        return self.ready()

    def ready(self) -> bool:
        """Lockstep: the command and every awaited estimate of sample k are in."""
        return self._have_cmd and not self._missing

    def apply_wrench(self, h: np.ndarray, frame: str, max_force: float, max_torque: float,
                     duration: float) -> tuple[bool, str]:
        """A wrench h (6,) [N, Nm] at the TCP in ``frame`` (the base frame, '' for it), added to
        the scenario's from sample k for ``duration`` [s] (0: until replaced). Refused if in
        another frame, not finite or beyond ``max_force`` [N] / ``max_torque`` [Nm] (the wrench
        applied before stays). Returns (applied, what to say of it)."""
        reason = (f"frame {frame!r} is not {BASE_FRAME!r} (the wrench must be in the base "
                  "frame, at the TCP)" if frame not in ("", BASE_FRAME)
                  else applied_wrench_fault(h, max_force, max_torque))
        if reason is not None:
            self.refused_wrenches += 1
            self.last_wrench_refusal = reason
            return False, (f"apply_wrench {h.tolist()} [N, Nm] refused ({self.refused_wrenches} "
                           f"so far, the previous wrench stays): {reason}")
        self._applied[:] = h
        t = self.k * self.dt
        self._applied_until = t + duration if duration > 0.0 else math.inf
        self.applied_from = t
        return True, (f"applying {h.tolist()} [N, Nm] from t = {t:.3f} s"
                      + (f" for {duration:g} s" if duration > 0.0 else ""))

    # --- stepping -------------------------------------------------------------------------
    def lockstep_torque(self) -> np.ndarray:
        """Lockstep (once :meth:`ready`): the command for sample k, or the brake while a reflex
        holds the plant (the command consumed but not applied)."""
        self._have_cmd = False
        if self.reflex is not None:
            self.ignored_commands += 1
            return self.plant.brake_torque(self._q_hold)
        return self._cmd

    def tick(self) -> np.ndarray:
        """Realtime: the cycle's accounting (fresh, missing, late, the deadline reflex); the
        torque to apply: the held command, or the brake while a reflex holds the plant."""
        n, self.commands_in_cycle = self.commands_in_cycle, 0
        self._fresh.append(n > 0)
        if n == 0:
            self.missing_commands += 1
            self.consecutive_missed += self._armed
        else:
            self.late_commands += n - 1
            self.consecutive_missed = 0
            self._armed = True
        if self.reflex is None and self.consecutive_missed >= self.max_missed_cycles:
            self.raise_reflex(f"communication_constraints_violation: {self.consecutive_missed} "
                              "consecutive cycles without a command", self.k * self.dt)
        return self._tau if self.reflex is None else self.plant.brake_torque(self._q_hold)

    def success_rate(self) -> float:
        """Share of the last :data:`SUCCESS_WINDOW` cycles that were fresh (Franka's
        control_command_success_rate)."""
        return sum(self._fresh) / len(self._fresh)

    def advance(self, tau: np.ndarray) -> None:
        """Step the plant over [t_k, t_k+1] with tau (7,) [Nm] and the operator's wrench, check
        the state after the step (a reflex is raised on a fault), then k += 1."""
        t = self.k * self.dt
        h = self._h
        if self.operator is not None:
            h[:] = self.operator.wrench(t)
        else:
            h[:] = 0.0
        if t < self._applied_until:
            h += self._applied
        self.plant.step(tau, h)
        if self.reflex is None:
            fault = plant_fault(self.plant, self.joint_limits)
            if fault is not None:
                self.raise_reflex(fault, (self.k + 1) * self.dt)
        self.k += 1
        self.done = self.last

    # --- reflexes -------------------------------------------------------------------------
    def raise_reflex(self, reason: str, t: float) -> None:
        """Brake at the current position and ignore commands until :meth:`recover`; ``reason``
        starts with libfranka's name of the reflex, ``t`` [s] is the time of the state that
        raised it."""
        self.reflex = (f"{reason} at t = {t:.3f} s; braking, commands ignored until "
                       "~/error_recovery")
        self._q_hold = self.plant.q.copy()
        self.reflexes.count("reflex", self.reflex)

    def recover(self) -> str:
        """Error recovery: what was recovered from ('no error to recover from' if nothing)."""
        if self.reflex is None:
            return "no error to recover from"
        message = f"recovered from {self.reflex.split(':')[0]}"
        self.reflex = None
        # A joint braked past a limit may stay there and move back inside, not further out.
        self.joint_limits.recover(self.plant.q)
        self.consecutive_missed = 0
        self._armed = False  # re-armed by the next command
        self._tau[:] = self.plant.tau_applied  # hold the brake's torque until then
        return message

    def warm_up(self) -> None:
        """A few steps of a throwaway plant: numba loads (or compiles) each kernel at its first
        call, a fraction of a second, which must not fall in the first cycles of a 1 kHz loop."""
        warm = PandaPlant(self.plant.config, self.dt)
        q0 = self.plant.q.copy()
        warm.reset(q0)
        for _ in range(2):
            warm.step(warm.brake_torque(q0), np.zeros(6))
            warm.measure()
            plant_fault(warm, JointLimitMonitor())
