"""Inner position controller: CLIK (eq. 4), joint PID (eq. 5), dynamics compensation (eq. 7).

At each sample k, with measured (q, qd) and the compliant pose x_imp = (p_c, R_c) and twist
xd_imp from the impedance law:

    e_pc   = [p_c - p(q);  log(R_c R(q)^T)]                 (MEASURED pose, base frame)
    qd_d   = J(q_d)^# (xd_imp + K_pc e_pc) + N (k_null (q_0 - q_d))
    q_d   += dt qd_d ;  int q_d += dt q_d ;  int q += dt q
    tau_PID = Kp (q_d - q) + Kd (qd_d - qd) + Ki (int q_d - int q)
    tau     = tau_PID + C(q, qd) qd + g(q) + tau_f(qd)      (clipped to Franka's limits)

``J^#`` is the damped pseudo-inverse ``J^T (J J^T + lambda^2 I)^-1`` and ``N = I - J^# J``.
The reference (qd_d, q_d, int q_d) is what the EKF takes as input; ``int q`` starts at 0 at the
first sample, as the EKF's does (see :mod:`.ekf`).
"""

from __future__ import annotations

import numpy as np

from .conventions import N_JOINTS, TAU_MAX, TAU_RATE_MAX
from .linalg import spd_solve
from .params import ControllerConfig
from .robot_model import RobotModel
from .rotations import log_so3


_NEG_TAU_MAX = -TAU_MAX


def damped_pinv(J: np.ndarray, damping: float) -> np.ndarray:
    """J^T (J J^T + damping^2 I)^-1 for a (6, n) Jacobian."""
    JJt = J @ J.T
    JJt.flat[:: JJt.shape[0] + 1] += damping * damping
    return spd_solve(JJt, J).T


def clip_torque(tau: np.ndarray, tau_prev: np.ndarray | None, dt: float) -> np.ndarray:
    """Clip to Franka's joint torque limits and, given the previous command, its rate limit."""
    out = np.minimum(tau, TAU_MAX)
    np.maximum(out, _NEG_TAU_MAX, out=out)
    if tau_prev is not None:
        step = TAU_RATE_MAX * dt
        np.minimum(out, tau_prev + step, out=out)
        np.maximum(out, tau_prev - step, out=out)
    return out


class PositionController:
    """CLIK + PID + dynamics compensation. Call :meth:`reset` with the first sample.

    The reference is kept as one (21,) array ``ref = [qd_d; q_d; int q_d]`` and the measured
    state as ``meas = [qd; q; int q]``, so the PID is ``sum of blocks of G (ref - meas)``.
    """

    def __init__(self, model: RobotModel, config: ControllerConfig, dt: float):
        self.model = model
        self.dt = dt
        self.ref = np.zeros(3 * N_JOINTS)
        self.meas = np.zeros(3 * N_JOINTS)
        self.q_null = np.zeros(N_JOINTS)
        self.tau = np.zeros(N_JOINTS)
        self.tau_pid = np.zeros(N_JOINTS)
        self.e_pc = np.zeros(6)
        self.started = False
        self.set_config(config)

    @property
    def qd_d(self) -> np.ndarray:
        return self.ref[:N_JOINTS]

    @property
    def q_d(self) -> np.ndarray:
        return self.ref[N_JOINTS:2 * N_JOINTS]

    @property
    def iq_d(self) -> np.ndarray:
        return self.ref[2 * N_JOINTS:]

    @property
    def iq(self) -> np.ndarray:
        """Integral of the measured q since the first sample (7,) [rad s]."""
        return self.meas[2 * N_JOINTS:]

    def set_config(self, config: ControllerConfig) -> None:
        """New gains, applied from the next sample on (the integrators are kept)."""
        self.config = config
        self._gains = np.concatenate([config.kd, config.kp, config.ki])

    def reset(self, q: np.ndarray) -> None:
        """Start at rest at the measured q: q_d = q, integrals 0."""
        self.ref[:] = 0.0
        self.meas[:] = 0.0
        self.ref[N_JOINTS:2 * N_JOINTS] = q
        self.q_null[:] = q
        self.started = False

    def reference(self) -> np.ndarray:
        """(21,) [qd_d; q_d; int q_d] of the last sample (the EKF's input), a copy."""
        return self.ref.copy()

    def step(self, q: np.ndarray, qd: np.ndarray, p_c: np.ndarray, R_c: np.ndarray,
             twist_c: np.ndarray) -> np.ndarray:
        """Joint torque command (7,) [Nm] for the measured (q, qd) and compliant pose/twist."""
        c = self.config
        dt = self.dt
        n = N_JOINTS
        ref, meas = self.ref, self.meas
        p, R = self.model.forward_kinematics(q)
        self.e_pc[:3] = p_c - p
        self.e_pc[3:] = log_so3(R_c @ R.T)
        q_d = ref[n:2 * n]
        J = self.model.jacobian(q_d)
        Jp = damped_pinv(J, c.pinv_damping)
        qd_d = Jp @ (twist_c + c.k_pc * self.e_pc)
        if c.k_null > 0.0:
            v_null = c.k_null * (self.q_null - q_d)
            qd_d += v_null - Jp @ (J @ v_null)
        ref[:n] = qd_d
        ref[n:2 * n] += dt * qd_d
        ref[2 * n:] += dt * ref[n:2 * n]
        meas[:n] = qd
        meas[n:2 * n] = q
        meas[2 * n:] += dt * q
        e = self._gains * (ref - meas)
        self.tau_pid[:] = e[:n] + e[n:2 * n] + e[2 * n:]
        tau = self.tau_pid + self.model.nonlinear_effects(q, qd)
        if not c.compensate_gravity:
            tau -= self.model.gravity(q)
        if c.compensate_friction:
            tau += self.model.friction(qd)
        self.tau[:] = clip_torque(tau, self.tau if self.started else None, dt)
        self.started = True
        return self.tau
