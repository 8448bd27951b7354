"""The controller's per-sample pipeline, ROS-free: the one path from a joint state and a wrench
estimate to a torque command, shared by the impedance_controller node and the ROS-free runner.

Per sample (stamp t_k, measured q_k, qd_k, the wrench estimate of sample k-1):

1. the first sample (or the first after :meth:`ControllerPipeline.restart`) resets the
   controller at q_k (equilibrium x^d = the TCP pose there) and uses zero wrench;
2. a requested equilibrium is checked (:func:`.stability.check_equilibrium`: the loop keeps its
   margin where the arm would settle) and bounded (:class:`.safety.EquilibriumLimiter`: refused,
   or approached at bounded speed);
3. the wrench estimate passes the :class:`.safety.WrenchGate` (invalid or stale -> zero, then
   ramped back), the force limit (:func:`.safety.limit_wrench`) and the rate limit
   (:class:`.safety.WrenchRateLimiter`);
4. the impedance law, the CLIK/PID and the compensation
   (:class:`.controller.ImpedanceController`) give the command tau_k (7,) [Nm].

The wrench is the environment's on the robot at the TCP, base frame [N, Nm]
(:mod:`.conventions`). Faults are counted (:class:`.faults.FaultCounter`), never logged here:
the caller reports them at a low rate. Buffers are allocated once; a sample allocates no
arrays beyond what the controller's kernels do.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import kernels
from .config_file import NODE_ONLY_PARAMS
from .controller import ImpedanceController
from .conventions import BASE_FRAME, DT, N_JOINTS
from .faults import FaultCounter
from .params import ControllerConfig
from .position_controller import check_pid_stability
from .robot_model import RobotModel
from .rotations import matrix_from_quaternion_xyzw
from .safety import EquilibriumLimiter, WrenchGate, WrenchRateLimiter, limit_wrench
from .stability import LoopGains, WorkspaceSampler, check_equilibrium, check_loop

#: Fault kinds the pipeline counts (:attr:`.faults.FaultCounter.counts` keys).
FAULT_KINDS = ("wrench_fallback", "wrench_force_limited", "wrench_rate_limited",
               "equilibrium_refused", "config_refused")


@dataclass(frozen=True)
class SafetyOptions:
    """Options of the controller's safety layer; each field is the impedance_controller
    parameter of the same name (its description gives the unit), the defaults are theirs."""

    stale_wrench_samples: int
    wrench_ramp_time: float
    max_wrench_force: float
    max_wrench_force_rate: float
    max_wrench_torque_rate: float
    max_equilibrium_step: float
    max_equilibrium_rotation: float
    equilibrium_policy: str
    equilibrium_speed: float
    equilibrium_angular_speed: float

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> SafetyOptions:
        """The fields taken from a node's parameter values (extra keys are ignored)."""
        return cls(**{f.name: options[f.name] for f in dataclasses.fields(cls)})

    @classmethod
    def defaults(cls) -> SafetyOptions:
        """The impedance_controller parameters' defaults (config/panda.yaml's values)."""
        return cls.from_options({s.name: s.default for s in NODE_ONLY_PARAMS[
            "impedance_controller"]})


def equilibrium_from_pose(frame_id: str, position, quaternion_xyzw) -> tuple[np.ndarray,
                                                                            np.ndarray]:
    """An equilibrium x^d from a pose message's fields: (p (3,) [m], R (3, 3)) in the base frame.

    Raises:
        ValueError: another frame ('' is the base frame), a position not finite, or a
            quaternion not of unit norm (the reason).
    """
    if frame_id not in ("", BASE_FRAME):
        raise ValueError(f"frame {frame_id!r} is not {BASE_FRAME!r}")
    p = np.array(position, dtype=float)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"position {p.tolist()} is not finite")
    return p, matrix_from_quaternion_xyzw(np.array(quaternion_xyzw, dtype=float))


def check_impedance_stability(config: ControllerConfig, dt: float = DT) -> None:
    """Refuse gains whose discretisation is unstable.

    The impedance law integrates M xdd + D xd + K x = h per axis with semi-implicit Euler at dt;
    with d = D/M [1/s] and k = K/M [1/s^2] its update is stable iff dt d < 2 and
    dt^2 k + 2 dt d < 4 (Jury's conditions on its characteristic polynomial). Each joint's PID
    loop (kp, kd, ki) must be stable with its commands on time and one sample late
    (:func:`.position_controller.check_pid_stability`).

    Raises:
        ValueError: naming the axis (or the joint) and the gains.
    """
    check_pid_stability(config.kp, config.kd, config.ki, dt)
    d = config.damping / config.mass
    k = config.stiffness / config.mass
    for i in range(6):
        if not (dt * d[i] < 2.0 and dt * dt * k[i] + 2.0 * dt * d[i] < 4.0):
            raise ValueError(
                f"impedance axis {i}: mass {config.mass[i]:g}, stiffness {config.stiffness[i]:g}, "
                f"damping ratio {config.damping_ratio[i]:g} make the {1 / dt:g} Hz impedance "
                "update unstable (need dt D/M < 2 and dt^2 K/M + 2 dt D/M < 4)")


class WrenchBuffer:
    """The last ``size`` wrench estimates received (stamp [ns], h (6,) [N, Nm]), preallocated:
    the estimate of the previous sample may arrive after the observer has already sent the
    next one, so the controller looks one up by stamp.

    Attributes:
        newest_stamp_ns: stamp of the estimate received last (None before one).
    """

    def __init__(self, size: int = 16):
        self._h = np.zeros((size, 6))
        self._stamps = np.zeros(size, dtype=np.int64)
        self._n = 0  # estimates received
        self.newest_stamp_ns: int | None = None

    def add(self, stamp_ns: int, force: np.ndarray, torque: np.ndarray) -> None:
        """Keep the estimate [force (3,) [N]; torque (3,) [Nm]] stamped ``stamp_ns``."""
        i = self._n % len(self._stamps)
        self._h[i, :3] = force
        self._h[i, 3:] = torque
        self._stamps[i] = stamp_ns
        self._n += 1
        self.newest_stamp_ns = stamp_ns

    def newest_at(self, stamp_ns: int) -> tuple[np.ndarray | None, int | None]:
        """The newest estimate received stamped at or before ``stamp_ns`` and its stamp
        ((None, None) if there is none); the array is a row of the buffer."""
        size = len(self._stamps)
        for j in range(self._n - 1, max(self._n - size, 0) - 1, -1):
            s = int(self._stamps[j % size])
            if s <= stamp_ns:
                return self._h[j % size], s
        return None, None


class PausedInput:
    """The joint states a paused controller receives (a lifecycle node while inactive), for
    :meth:`ControllerPipeline.activate`: the newest valid one is kept, and dt q of each older
    one is summed, as the EKF's int q state integrates them all.

    Attributes:
        held: the newest sample (stamp [ns], q (7,) [rad], qd (7,) [rad/s]), or None.
        iq: dt q summed over the samples before it [rad s].
    """

    def __init__(self, dt: float = DT):
        self.dt = dt
        self.held: tuple[int, np.ndarray, np.ndarray] | None = None
        self.iq = np.zeros(N_JOINTS)

    def add(self, stamp_ns: int, q: np.ndarray, qd: np.ndarray) -> None:
        """A valid joint state received while paused (copied)."""
        if self.held is not None:  # a sample the controller will not step: int q goes on
            self.iq += self.dt * self.held[1]
        self.held = (stamp_ns, q.copy(), qd.copy())


class ControllerPipeline:
    """The controller's safety layer and ImpedanceController, one call per sample.

    Args:
        model: the controller's robot model.
        config: the controller's gains (checked by the caller at start-up:
            :func:`check_impedance_stability`).
        options: the safety layer's options.
        loop_gains: the observers' configurations and the observer whose wrench closes the loop
            ('none': no wrench, stiff position control), for the checks of a new configuration
            or equilibrium (its ``controller`` field is replaced by the gains checked).
        dt: sample period [s].
        workspace: the regular workspace's checks for equilibrium moves (its collision model
            takes a while to load: a node passes one built at start-up; None: loaded at the
            first request).
        uses_wrench: whether a wrench estimate closes the loop (False: zero wrench, stiff
            position control); default: whether ``loop_gains`` has an observer.

    Attributes:
        controller: the ImpedanceController (its ``impedance`` holds the equilibrium x^d).
        wrench_gate, wrench_rate_limiter, limiter: the safety layer's parts (core.safety).
        faults: the faults counted (:data:`FAULT_KINDS`; a caller may count its own kinds there,
            e.g. inputs that did not decode).
        wrench_limit_reason: why the last sample's wrench was scaled down (None: it was not).
        prev_stamp_ns: stamp of the sample stepped last (None before one, or after a restart).
        q_now: the last measured q (7,) [rad] stepped with (None before one): where a new
            configuration is checked.
        compliance_reduced: the last sample reduced compliance near a singularity.
        compliance_changed: the last sample changed ``compliance_reduced``.
        cycles: samples stepped.
    """

    def __init__(self, model: RobotModel, config: ControllerConfig, options: SafetyOptions,
                 loop_gains: LoopGains, dt: float = DT,
                 workspace: WorkspaceSampler | None = None, uses_wrench: bool | None = None):
        self.model = model
        self.dt = dt
        self.options = options
        self.loop_gains = dataclasses.replace(loop_gains, controller=config)
        self.uses_wrench = (loop_gains.observer != "none" if uses_wrench is None
                            else bool(uses_wrench))
        self.controller = ImpedanceController(model, config, dt)
        self.wrench_gate = WrenchGate(options.stale_wrench_samples, options.wrench_ramp_time, dt)
        self.wrench_rate_limiter = WrenchRateLimiter(options.max_wrench_force_rate,
                                                     options.max_wrench_torque_rate, dt)
        self.limiter = EquilibriumLimiter(
            options.max_equilibrium_step, options.max_equilibrium_rotation,
            options.equilibrium_policy, options.equilibrium_speed,
            options.equilibrium_angular_speed, dt)
        self.max_wrench_force = float(options.max_wrench_force)  # [N]
        self.faults = FaultCounter()
        self.wrench_limit_reason: str | None = None
        self.prev_stamp_ns: int | None = None
        self.q_now: np.ndarray | None = None
        self._q_now = np.zeros(N_JOINTS)
        self.compliance_reduced = False
        self.compliance_changed = False
        self.cycles = 0
        self._reset_pending = True
        self._requested: tuple[np.ndarray, np.ndarray] | None = None
        self._workspace = workspace
        self._zero = np.zeros(6)
        self._quat = np.zeros(4)

    # --- configuration and equilibrium ---------------------------------------------------
    def check_config(self, config: ControllerConfig) -> str | None:
        """Why ``config`` is refused (counted as 'config_refused'), or None: each joint's PID and
        the impedance update (:func:`check_impedance_stability`), then the whole linearised
        loop at :attr:`q_now` (:func:`.stability.check_loop`, once a sample has been stepped;
        three eigenvalue computations of the ~120-state loop: tens of milliseconds)."""
        try:
            check_impedance_stability(config, self.dt)
        except ValueError as e:
            reason = str(e)
        else:
            reason = None
            if self.q_now is not None:
                gains = dataclasses.replace(self.loop_gains, controller=config)
                reason = check_loop(self.q_now, gains, self.model)
        if reason is not None:
            self.faults.count("config_refused", reason)
        return reason

    def set_config(self, config: ControllerConfig, max_wrench_force: float | None = None) -> None:
        """Apply gains (already checked) from the next sample on, and optionally a new force
        limit [N]."""
        self.controller.set_config(config)
        self.loop_gains = dataclasses.replace(self.loop_gains, controller=config)
        if max_wrench_force is not None:
            self.max_wrench_force = float(max_wrench_force)

    def configure(self, config: ControllerConfig) -> str | None:
        """:meth:`check_config`, then :meth:`set_config` if it passed; the reason of a refusal
        (the configuration in force stays) or None."""
        reason = self.check_config(config)
        if reason is None:
            self.set_config(config)
        return reason

    def request_equilibrium(self, p_d: np.ndarray, R_d: np.ndarray) -> None:
        """A new equilibrium x^d (p_d (3,) [m], R_d (3, 3), base frame), checked and taken (or
        refused, counted as 'equilibrium_refused') at the next sample."""
        self._requested = (np.array(p_d, dtype=float), np.array(R_d, dtype=float))

    def refuse_equilibrium(self, reason: str) -> None:
        """Count an equilibrium the caller refused before requesting it (e.g. not decodable)."""
        self.faults.count("equilibrium_refused", reason)

    def restart(self) -> None:
        """The next sample starts afresh: the controller resets at its q, with zero wrench."""
        self._reset_pending = True

    def activate(self, paused: PausedInput, steps_held: bool) -> tuple | None:
        """Start commanding from the measured state, so the first command holds the arm where
        it is (gravity and friction compensated, no PID error): before any sample was stepped
        (or with nothing received while paused), at the next joint state, integrals 0 (the
        EKF takes its int q from the controller's first reference); else :meth:`resume` at the
        held sample, the integrals being the last active sample's int q plus dt q of every
        sample received while paused (and of the held one unless ``steps_held``: the caller
        then steps it, lockstep's plant waiting for its command). ``paused`` is emptied.

        Returns:
            the held sample (stamp [ns], q, qd), or None.
        """
        held = paused.held
        if not self.cycles or held is None:
            self.restart()
        else:
            iq = self.controller.position.iq + paused.iq
            if not steps_held:
                iq += self.dt * held[1]
            self.resume(held[1], iq)
        paused.held, paused.iq[:] = None, 0.0
        return held

    def resume(self, q: np.ndarray, iq: np.ndarray) -> None:
        """Start commanding again at q (7,) [rad] after a pause (a lifecycle node's
        re-activation): reset at q (equilibrium x^d = its TCP pose, q_d = q, qd_d = 0), the PID
        integrals int q_d = int q = iq (7,) [rad s] (no integral action; the EKF's int q, which
        integrated the same joint states, agrees), no equilibrium approach in progress, and the
        wrench estimate ramped in again from zero over ``wrench_ramp_time``."""
        o = self.options
        self.limiter = EquilibriumLimiter(
            o.max_equilibrium_step, o.max_equilibrium_rotation, o.equilibrium_policy,
            o.equilibrium_speed, o.equilibrium_angular_speed, self.dt)
        self.wrench_gate(None, None, 0)  # into its fallback: ramped in from zero
        self.reset(q)
        position = self.controller.position
        position.iq_d[:] = iq
        position.iq[:] = iq

    def reset(self, q: np.ndarray) -> None:
        """Reset the controller at q (7,) [rad] now; the next sample is a first one (zero
        wrench)."""
        self.controller.reset(q)
        self.wrench_rate_limiter.reset()
        self.prev_stamp_ns = None
        self._reset_pending = False

    # --- one sample -----------------------------------------------------------------------
    def step(self, stamp_ns: int, q: np.ndarray, qd: np.ndarray, h: np.ndarray | None = None,
             h_stamp_ns: int | None = None) -> np.ndarray:
        """The command tau (7,) [Nm] for the sample stamped ``stamp_ns`` with measured q (7,)
        [rad], qd (7,) [rad/s] and the newest wrench estimate h (6,) [N, Nm] stamped
        ``h_stamp_ns`` at or before the previous sample (None: none has come). The gate judges
        the estimate's age at the previous sample's stamp, the time it estimates."""
        if self._reset_pending:
            self.reset(q)
        first = self.prev_stamp_ns is None
        self._q_now[:] = q
        self.q_now = self._q_now
        if self._requested is not None:
            self._take_equilibrium(q)
        if self.limiter.approaching:
            imp = self.controller.impedance
            self.controller.set_equilibrium(*self.limiter.next(imp.p_d, imp.R_d))
        if first or not self.uses_wrench:
            w = self._zero
        else:
            gate = self.wrench_gate
            was = gate.fallback
            w = gate(h, h_stamp_ns, self.prev_stamp_ns)
            if gate.fallback and not was:
                self.faults.count("wrench_fallback", f"{gate.reason}: zero wrench (stiff "
                                  "position hold) until valid estimates are back")
        w, self.wrench_limit_reason = limit_wrench(w, self.max_wrench_force)
        if self.wrench_limit_reason is not None:
            self.faults.count("wrench_force_limited", self.wrench_limit_reason)
        w, reason = self.wrench_rate_limiter(w)
        if reason is not None:
            self.faults.count("wrench_rate_limited", reason)
        tau = self.controller.step(q, qd, w)
        reduced = self.controller.conditioner.reduced
        self.compliance_changed = reduced != self.compliance_reduced
        self.compliance_reduced = reduced
        self.prev_stamp_ns = stamp_ns
        self.cycles += 1
        return tau

    def _take_equilibrium(self, q: np.ndarray) -> None:
        p_d, R_d = self._requested
        self._requested = None
        if self._workspace is None:
            self._workspace = WorkspaceSampler(self.model)
        imp = self.controller.impedance
        why = check_equilibrium(self.model, q, p_d, R_d, self.loop_gains, self._workspace)
        reason = (f"no margin there: {why}" if why is not None
                  else self.limiter.request(imp.p_d, imp.R_d, p_d, R_d))
        if reason is not None:
            self.refuse_equilibrium(reason)

    # --- records of the sample just stepped ----------------------------------------------
    @property
    def reference(self) -> np.ndarray:
        """[qd_d; q_d; int q_d] (21,) [rad/s, rad, rad s] of the last sample (the EKF's input;
        the controller's own buffer: read it before the next step)."""
        return self.controller.position.ref

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The TCP pose of the last measured q: position (3,) [m] and quaternion (x, y, z, w),
        base frame (buffers of the controller and the pipeline)."""
        pc = self.controller.position
        return pc.p_meas, kernels.quaternion_xyzw(pc.R_meas, self._quat)

    def compliance_status(self) -> str:
        """Why compliance is reduced ('' when it is not): WrenchConditioner.status()."""
        return self.controller.conditioner.status()

    def warm_up(self, q: np.ndarray) -> None:
        """Two steps of a throwaway controller and the pose encoding: numba loads (or
        compiles) each kernel at its first call, a fraction of a second, which must not fall
        in the first cycles of a 1 kHz loop."""
        c = ImpedanceController(self.model, self.controller.config, self.dt)
        c.reset(q)
        z = np.zeros(N_JOINTS)
        for _ in range(2):
            c.step(q, z, np.zeros(6))
        kernels.quaternion_xyzw(c.position.R_meas, np.zeros(4))
